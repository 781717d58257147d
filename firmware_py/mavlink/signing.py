"""MAVLink 2 message signing, verified by this module rather than by pymavlink.

pymavlink's parser stores a stream's timestamp *before* it compares the signature, so a
forged packet with a high timestamp can lock the genuine sender out. Here the parser runs
without a key and :meth:`Signing.check` verifies every frame in this order:

1. signed at all (else rejected as *unsigned*, unless its message id is whitelisted);
2. the 48-bit SHA-256 signature over key + frame (else *bad signature*);
3. only then the timestamp against the stream ``(link_id, sysid, compid)``: it must
   exceed the stream's last one, and a new stream may be at most 60 s behind the local
   clock (else *replay*); after that the stream and the local timestamp advance.

Timestamps count 10 microseconds since 2015-01-01 00:00 UTC. The local timestamp follows
the wall clock (never the GPS or the simulation clock, so a spoofed time cannot rewind
it) and is raised to any newer verified timestamp, as the signing specification asks.
"""

from __future__ import annotations

import hashlib
import hmac
import logging
import os
import struct
from dataclasses import dataclass, field
from pathlib import Path

__all__ = ["Signing", "SigningError", "signing_timestamp", "load_key", "save_key", "key_from_passphrase"]

log = logging.getLogger(__name__)

#: Seconds between the Unix epoch and the signing epoch (2015-01-01 00:00 UTC).
SIGNING_EPOCH_S = 1420070400
#: A new stream may start at most this far (10 us units) behind the local timestamp.
NEW_STREAM_WINDOW = 60 * 100_000
_SIGNED_FLAG = 0x01
_SIG_LEN = 13


class SigningError(ValueError):
    """A key or a key file is unusable."""


def signing_timestamp(unix_time_s: float) -> int:
    """The signing timestamp (10 us units since 2015) of a Unix time."""
    return max(int((unix_time_s - SIGNING_EPOCH_S) * 100_000), 0)


def key_from_passphrase(passphrase: str) -> bytes:
    """The 32-byte key QGroundControl and MAVProxy derive: SHA-256 of the passphrase."""
    return hashlib.sha256(passphrase.encode("utf-8")).digest()


def load_key(path: str | Path) -> bytes:
    """Read a key file: 32 raw bytes, or 64 hexadecimal characters (whitespace ignored)."""
    data = Path(path).read_bytes()
    if len(data) == 32:
        return data
    text = data.decode("ascii", errors="replace").strip()
    try:
        key = bytes.fromhex(text)
    except ValueError:
        raise SigningError(f"key file {path}: neither 32 raw bytes nor 64 hex digits") from None
    if len(key) != 32:
        raise SigningError(f"key file {path}: the key must be 32 bytes, got {len(key)}")
    return key


def save_key(path: str | Path, key: bytes) -> None:
    """Write a key as 64 hex digits, readable by the owner only."""
    path = Path(path)
    tmp = path.with_suffix(path.suffix + ".tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w", encoding="ascii") as f:
        f.write(key.hex() + "\n")
    tmp.replace(path)


@dataclass
class SigningCounters:
    """What :meth:`Signing.check` accepted and rejected."""

    accepted: int = 0
    unsigned_allowed: int = 0
    unsigned_rejected: int = 0
    bad_signature: int = 0
    replayed: int = 0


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
        by SETUP_SIGNING is stored.
    link_id : int
        Link id stamped on outgoing frames.
    allow_unsigned_ids : frozenset of int
        Message ids accepted unsigned even when a key is set (RADIO_STATUS by default).
    """

    key: bytes | None = None
    key_file: str | Path | None = None
    link_id: int = 0
    allow_unsigned_ids: frozenset = frozenset({109})
    timestamp: int = 0
    streams: dict = field(default_factory=dict)
    counters: SigningCounters = field(default_factory=SigningCounters)

    def __post_init__(self) -> None:
        if self.key is None and self.key_file is not None and Path(self.key_file).exists():
            self.key = load_key(self.key_file)
            log.info("signing key loaded from %s", self.key_file)
        self.key = self._normalise(self.key)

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
        """True when incoming frames must be signed."""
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
            if self.key is None:
                Path(self.key_file).unlink(missing_ok=True)
            else:
                save_key(self.key_file, self.key)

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
