"""MAVLink 2 message signing: verified by this module rather than by pymavlink, and applied as frames leave.

pymavlink's parser stores a stream's timestamp *before* it compares the signature, so a
forged packet with a high timestamp can lock the genuine sender out. Here the parser runs
without a key and :meth:`Signing.check` verifies every frame in this order:

1. signed at all (else rejected as *unsigned*, unless its message id is whitelisted);
2. the 48-bit SHA-256 signature over key + frame (else *bad signature*);
3. only then the timestamp against the stream ``(link_id, sysid, compid)``: it must
   exceed the stream's last one, and a new stream may be at most 60 s behind the local
   clock (else *replay*); after that the stream and the local timestamp advance.

Outgoing frames are packed unsigned and signed by :meth:`Signing.sign` at the moment they
are sent (:class:`~firmware_py.mavlink.link.UdpLink`), in send order, so every frame of a
link carries a timestamp strictly above the previous one's, whatever was held in a bundle.

Timestamps count 10 microseconds since 2015-01-01 00:00 UTC. The local timestamp follows
the wall clock (never the GPS or the simulation clock, so a spoofed time cannot rewind
it) and is raised to any newer verified timestamp, as the signing specification asks.
When that puts it ahead of the wall clock (a ground station whose clock is ahead), a
reservation 10 s beyond it is written next to the key file (``<key file>.timestamp``) and
read at the next start, so the timestamps never go back across a restart either.
"""

from __future__ import annotations

import hashlib
import hmac
import logging
import os
import stat
import struct
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from firmware_py.interface.framing import crc16

__all__ = [
    "Signing",
    "SigningError",
    "key_from_passphrase",
    "load_key",
    "save_key",
    "sign_frame",
    "signing_timestamp",
]

log = logging.getLogger(__name__)

#: Seconds between the Unix epoch and the signing epoch (2015-01-01 00:00 UTC).
SIGNING_EPOCH_S = 1420070400
#: A new stream may start at most this far (10 us units) behind the local timestamp.
NEW_STREAM_WINDOW = 60 * 100_000
#: Outgoing timestamps this far (10 us units) ahead of the wall clock are reserved on disk.
RESERVE_LEAD = 10_000
#: How far beyond the timestamp sent a reservation reaches (10 us units).
RESERVE_AHEAD = 10 * 100_000
_SIGNED_FLAG = 0x01
_SIG_LEN = 13
_TRAILER = struct.Struct("<HBIH")  # CRC, link id, timestamp (48 bit, little-endian)


class SigningError(ValueError):
    """A key or a key file is unusable."""


def signing_timestamp(unix_time_s: float) -> int:
    """The signing timestamp (10 us units since 2015) of a Unix time."""
    return max(int((unix_time_s - SIGNING_EPOCH_S) * 100_000), 0)


def key_from_passphrase(passphrase: str) -> bytes:
    """The 32-byte key QGroundControl and MAVProxy derive: SHA-256 of the passphrase."""
    return hashlib.sha256(passphrase.encode("utf-8")).digest()


def load_key(path: str | Path) -> bytes:
    """Read a key file: 32 raw bytes, or 64 hexadecimal characters (whitespace ignored).

    Raises
    ------
    SigningError
        If the file is missing, not a regular file, unreadable, accessible to other users
        than its owner (any group or other permission bit, as ssh refuses private keys), or
        holds no 32-byte key.
    """
    path = Path(path)
    try:
        info = path.stat()
    except FileNotFoundError:
        raise SigningError(f"key file {path}: no such file") from None
    except OSError as exc:
        raise SigningError(f"key file {path}: {exc.strerror or exc}") from None
    if not stat.S_ISREG(info.st_mode):
        raise SigningError(f"key file {path}: not a regular file")
    if info.st_mode & 0o077:
        raise SigningError(f"key file {path} is accessible to other users (mode {stat.S_IMODE(info.st_mode):04o}): "
                           f"make it private with `chmod 600 {path}`")
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise SigningError(f"key file {path}: cannot read it ({exc.strerror or exc})") from None
    if len(data) == 32:
        return data
    text = data.decode("ascii", errors="replace").strip()
    try:
        key = bytes.fromhex(text)
    except ValueError:
        raise SigningError(f"key file {path}: neither 32 raw bytes nor 64 hex digits ({len(data)} bytes)") from None
    if len(key) != 32:
        raise SigningError(f"key file {path}: the key must be 32 bytes (64 hex digits), got {len(key)}")
    return key


def save_key(path: str | Path, key: bytes) -> None:
    """Write a key as 64 hex digits, readable by the owner only (its folder is created owner-only)."""
    path = Path(path)
    _write_private(path, key.hex() + "\n")


def _write_private(path: Path, text: str) -> None:
    """Replace ``path`` atomically with ``text``, mode 0600 (a new folder: 0700)."""
    path.parent.mkdir(mode=0o700, parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    try:
        os.fchmod(fd, 0o600)  # a stale temporary file keeps its mode through O_CREAT
        with os.fdopen(fd, "w", encoding="ascii") as f:
            fd = -1
            f.write(text)
    finally:
        if fd >= 0:
            os.close(fd)
    tmp.replace(path)


def _flag_crc_deltas() -> list[int]:
    """Per frame length: what setting the signed flag changes in the CRC.

    The CRC is linear over GF(2): CRC(init, m ^ d) = CRC(init, m) ^ CRC(0, d), and the flag
    is one bit at a fixed place (the second byte summed), so the change depends on the
    frame's length only; no CRC is computed again per frame.
    """
    out = [0] * (_MAX_UNSIGNED_FRAME + 1)
    for length in range(12, _MAX_UNSIGNED_FRAME + 1):
        out[length] = crc16(b"\x00\x01" + bytes(length - 4), 0)  # the summed bytes: all but magic and CRC, + extra
    return out


_MAX_UNSIGNED_FRAME = 10 + 255 + 2
_FLAG_CRC = _flag_crc_deltas()
_FLAGS = [bytes((f | _SIGNED_FLAG,)) for f in range(256)]


def sign_frame(frame: bytes, key: bytes, link_id: int, timestamp: int) -> bytes:
    """The signed form of one unsigned MAVLink 2 frame.

    Sets the incompatibility flag, corrects the CRC for it and appends link id, timestamp
    and the first 48 bits of SHA-256(key + frame + link id + timestamp): byte for byte what
    pymavlink packs with the same sequence number, link id and timestamp.

    Parameters
    ----------
    frame : bytes
        A whole unsigned MAVLink 2 frame (header, payload, CRC).
    key : bytes
        The 32-byte secret.
    link_id : int
    timestamp : int
        10 us units since 2015-01-01.
    """
    return _sign(frame, hashlib.sha256(key), link_id, timestamp)


def _sign(frame: bytes, keyed, link_id: int, timestamp: int) -> bytes:
    """:func:`sign_frame` with the SHA-256 state of the key already made (``keyed`` is copied)."""
    length = len(frame)
    if length < 12 or length > _MAX_UNSIGNED_FRAME or frame[0] != 0xFD or frame[2] & _SIGNED_FLAG:
        raise ValueError("not an unsigned MAVLink 2 frame")
    crc = (frame[-2] | frame[-1] << 8) ^ _FLAG_CRC[length]
    body = b"".join((frame[:2], _FLAGS[frame[2]], frame[3:-2],
                     _TRAILER.pack(crc, link_id, timestamp & 0xFFFFFFFF, timestamp >> 32)))
    h = keyed.copy()
    h.update(body)
    return body + h.digest()[:6]


def _read_reservation(path: Path | None) -> int:
    """The timestamp reserved in ``path`` (0: none or unreadable, with a warning)."""
    if path is None:
        return 0
    try:
        return max(int(path.read_text(encoding="ascii").strip()), 0)
    except FileNotFoundError:
        return 0
    except (OSError, ValueError) as exc:
        log.warning("signing timestamp file %s unusable (%s): starting from the wall clock", path, exc)
        return 0


@dataclass
class SigningCounters:
    """What :meth:`Signing.check` accepted and rejected, and what :meth:`Signing.sign` signed."""

    accepted: int = 0
    unsigned_allowed: int = 0
    unsigned_rejected: int = 0
    bad_signature: int = 0
    replayed: int = 0
    signed: int = 0


@dataclass
class Signing:
    """Signing state of one link.

    Parameters
    ----------
    key : bytes, optional
        The 32-byte secret; None means signing is not (yet) required on this link. An
        all-zero key is treated as None (it switches signing off, as in ArduPilot).
    key_file : str or Path, optional
        Where the key is read from (if it exists and ``key`` is None) and where a key set
        by SETUP_SIGNING is stored; ``<key_file>.timestamp`` holds the timestamp reservation.
    link_id : int
        Link id stamped on outgoing frames.
    allow_unsigned_ids : frozenset of int
        Message ids accepted unsigned even when a key is set (RADIO_STATUS by default).
    clock : callable
        Unix time in seconds (the wall clock) that outgoing timestamps never fall behind.
    """

    key: bytes | None = None
    key_file: str | Path | None = None
    link_id: int = 0
    allow_unsigned_ids: frozenset = frozenset({109})
    timestamp: int = 0
    streams: dict = field(default_factory=dict)
    counters: SigningCounters = field(default_factory=SigningCounters)
    clock: Callable[[], float] = time.time

    def __post_init__(self) -> None:
        self._stamp_file: Path | None = None
        if self.key_file is not None:
            self.key_file = Path(self.key_file)
            if self.key is None and self.key_file.exists():
                self.key = load_key(self.key_file)
                log.info("signing key loaded from %s", self.key_file)
            self._stamp_file = self.key_file.with_name(self.key_file.name + ".timestamp")
        self._reserved = _read_reservation(self._stamp_file)
        self.timestamp = max(int(self.timestamp), self._reserved)
        self.key = self._normalise(self.key)
        self._keyed = self._keyed_for = None  # SHA-256 state after the key, for self.key

    @staticmethod
    def _normalise(key: bytes | None) -> bytes | None:
        if key is None:
            return None
        key = bytes(key)
        if len(key) != 32:
            raise SigningError(f"a signing key must be 32 bytes, got {len(key)}")
        return None if key == bytes(32) else key

    @property
    def required(self) -> bool:
        """True when incoming frames must be signed (and outgoing ones are)."""
        return self.key is not None

    def tick(self, unix_time_s: float) -> None:
        """Advance the local timestamp to the wall clock (it never goes back)."""
        self.timestamp = max(self.timestamp, signing_timestamp(unix_time_s))

    def set_key(self, key: bytes | None, initial_timestamp: int = 0, persist: bool = True) -> None:
        """Install a new key (None or all zeros: signing off) and forget the streams."""
        self.key = self._normalise(key)
        self.streams.clear()
        self.timestamp = max(self.timestamp, int(initial_timestamp))
        if persist and self.key_file is not None:
            try:
                if self.key is None:
                    Path(self.key_file).unlink(missing_ok=True)
                else:
                    save_key(self.key_file, self.key)
            except OSError as exc:
                log.error("signing %s, but the key file %s could not be %s (%s): a restart will not know it",
                          "off" if self.key is None else "on", self.key_file,
                          "deleted" if self.key is None else "written", exc.strerror or exc)

    def sign(self, frame: bytes) -> bytes:
        """Sign one unsigned frame now, with the link's next timestamp (:meth:`sign_frames`)."""
        return self.sign_frames((frame,))[0]

    def sign_frames(self, frames) -> list[bytes]:
        """Sign unsigned frames now, in order, each with the link's next timestamp.

        A timestamp is the previous one plus one, or the wall clock if that is later: strictly
        increasing in the order frames are signed, and never behind the wall clock. One that runs
        ahead of the wall clock (raised by a peer's) is first reserved in the timestamp file.
        """
        now = int((self.clock() - SIGNING_EPOCH_S) * 100_000)
        stamp = self.timestamp
        if stamp < now:
            stamp = now - 1
        last = stamp + len(frames)
        if last > self._reserved and last > now + RESERVE_LEAD:
            self._reserve(last + RESERVE_AHEAD)
        self.timestamp = last
        self.counters.signed += len(frames)
        keyed = self._keyed
        if keyed is None or self._keyed_for is not self.key:
            keyed = self._keyed = hashlib.sha256(self.key)
            self._keyed_for = self.key
        link_id = self.link_id
        out = []
        for frame in frames:
            stamp += 1
            out.append(_sign(frame, keyed, link_id, stamp))
        return out

    def _reserve(self, stamp: int) -> None:
        """Record that timestamps up to ``stamp`` may be used (read at the next start)."""
        self._reserved = stamp
        if self._stamp_file is None:
            return
        try:
            stamp = max(stamp, _read_reservation(self._stamp_file))  # a key file shared by several instances
            _write_private(self._stamp_file, f"{stamp}\n")
        except OSError as exc:
            log.warning("cannot write the signing timestamp file %s (%s): after a restart within %.0f s the "
                        "timestamps could go back", self._stamp_file, exc.strerror or exc,
                        (stamp - signing_timestamp(self.clock())) / 100_000)

    def check(self, frame: bytes | bytearray, msg_id: int) -> str | None:
        """Verify one received frame; return None if accepted, else why it was rejected.

        Parameters
        ----------
        frame : bytes
            The whole frame as received (header to signature).
        msg_id : int
            Its message id (for the unsigned whitelist).

        Returns
        -------
        str or None
            ``"unsigned"``, ``"bad signature"`` or ``"replay"`` when rejected.
        """
        if self.key is None:
            return None
        signed = len(frame) > _SIG_LEN and frame[0] == 0xFD and frame[2] & _SIGNED_FLAG
        if not signed:
            if msg_id in self.allow_unsigned_ids:
                self.counters.unsigned_allowed += 1
                return None
            self.counters.unsigned_rejected += 1
            return "unsigned"
        digest = hashlib.sha256(self.key + bytes(frame[:-6])).digest()[:6]
        if not hmac.compare_digest(digest, bytes(frame[-6:])):
            self.counters.bad_signature += 1
            return "bad signature"
        link_id = frame[-13]
        low, high = struct.unpack_from("<IH", frame, len(frame) - 12)
        stamp = low | (high << 32)
        stream = (link_id, frame[5], frame[6])
        last = self.streams.get(stream)
        if (last is not None and stamp <= last) or (last is None and stamp + NEW_STREAM_WINDOW < self.timestamp):
            self.counters.replayed += 1
            return "replay"
        self.streams[stream] = stamp
        self.timestamp = max(self.timestamp, stamp)
        self.counters.accepted += 1
        return None
