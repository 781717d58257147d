"""One MAVLink 2 UDP endpoint of the autopilot: non-blocking, loopback by default.

A :class:`UdpLink` binds a local UDP socket, sends first to a configured remote (the
ground station or API port: both QGroundControl and MAVSDK wait to hear the vehicle
first) and answers every peer that talks to it. Each received datagram is parsed on its
own (a frame cut at the end of a datagram is dropped, never glued to the next sender's
bytes); a datagram larger than :data:`MAX_DATAGRAM` is dropped unparsed, and reading stops
after a per-poll budget of datagrams and time, so a flood cannot starve the control loop
(the kernel drops what does not fit in the socket buffer). Every drop is counted in
:attr:`UdpLink.counters`.
"""

from __future__ import annotations

import errno
import ipaddress
import logging
import select
import socket
import sys
import time
from dataclasses import dataclass, field

from firmware_py.interface.framing import WIRE_MESSAGE_IDS, Packer

from .dialect import mavlink, reset_parser
from .signing import Signing

__all__ = ["BUNDLE_BYTES", "MAX_DATAGRAM", "LinkConfig", "LinkCounters", "UdpLink"]

log = logging.getLogger(__name__)

#: Largest datagram parsed (bytes); MAVLink over UDP keeps datagrams below the MTU.
MAX_DATAGRAM = 8192
#: Largest datagram a bundle is cut into (bytes): below a typical path MTU, as PX4's
#: MAVLink module batches the frames of one cycle.
BUNDLE_BYTES = 1400
#: A destination the kernel reported nobody listens at (ICMP port unreachable, through
#: ``IP_RECVERR``) gets nothing for this long (wall clock), then one datagram again: a ground
#: station that starts later hears the link within this time (short against the 1 s between
#: HEARTBEATs it waits for), and nobody costs 4 datagrams per second instead of 20 per vehicle second.
REFUSED_HOLD_S = 0.25
_IP_RECVERR = getattr(socket, "IP_RECVERR", 11) if hasattr(socket, "IPPROTO_IP") else None


_NOT_WIRE = object()
_WIRE_LAYOUTS: dict[type, object] = {}


def wire_values(msg) -> tuple | None:
    """The wire values (:class:`firmware_py.interface.framing.Packer`) of a pymavlink message, or None.

    None for a message outside the common dialect or with a character field (those go
    through pymavlink). The layout of each message class is worked out once.
    """
    cls = type(msg)
    layout = _WIRE_LAYOUTS.get(cls)
    if layout is None:
        known = cls.id in WIRE_MESSAGE_IDS and "s" not in cls.unpacker.format
        layout = _WIRE_LAYOUTS[cls] = (tuple(zip(cls.ordered_fieldnames, cls.array_lengths)) if known
                                       else _NOT_WIRE)
    if layout is _NOT_WIRE:
        return None
    values = []
    for name, length in layout:
        if length:
            values.extend(getattr(msg, name))
        else:
            values.append(getattr(msg, name))
    return tuple(values)


@dataclass
class LinkConfig:
    """Where one link listens and whom it talks to first.

    Attributes
    ----------
    name : str
        ``"gcs"``, ``"api"``, ... (for logs and counters).
    local : (str, int)
        Bind address; port 0 picks a free port (see :attr:`UdpLink.local_address`).
    remote : (str, int) or None
        Peer sent to from the start (QGroundControl on 14550, MAVSDK on 14540).
    signing : Signing, optional
        Signing state; None means this link never signs and ignores SETUP_SIGNING.
    max_peers : int
        Peers remembered besides ``remote``; the one heard least recently is dropped.
    peer_timeout_s : float
        A learnt peer silent this long (wall clock) is forgotten.
    """

    name: str
    local: tuple[str, int] = ("127.0.0.1", 0)
    remote: tuple[str, int] | None = None
    signing: Signing | None = None
    max_peers: int = 8
    peer_timeout_s: float = 30.0

    @property
    def loopback(self) -> bool:
        """True if the link is bound to a loopback address."""
        try:
            return ipaddress.ip_address(self.local[0]).is_loopback
        except ValueError:
            return self.local[0] == "localhost"


@dataclass
class LinkCounters:
    """Traffic and rejection counts of one link."""

    rx_datagrams: int = 0
    rx_bytes: int = 0
    rx_messages: int = 0
    rx_bad: int = 0
    rx_truncated: int = 0
    rx_oversized: int = 0
    rx_mavlink1: int = 0
    rx_rejected_signing: int = 0
    rx_budget_deferred: int = 0
    tx_messages: int = 0
    tx_datagrams: int = 0
    tx_errors: int = 0
    tx_held: int = 0  # datagrams not sent to a destination nobody listens at (REFUSED_HOLD_S)
    by_reason: dict = field(default_factory=dict)

    def reject(self, reason: str) -> None:
        """Count one rejected message under ``reason``."""
        self.by_reason[reason] = self.by_reason.get(reason, 0) + 1


class UdpLink:
    """A non-blocking MAVLink 2 UDP endpoint.

    Parameters
    ----------
    config : LinkConfig
    system_id, component_id : int
        Identity stamped on outgoing frames.
    """

    def __init__(self, config: LinkConfig, system_id: int, component_id: int = 1) -> None:
        self.config = config
        self.name = config.name
        self.signing = config.signing
        self.counters = LinkCounters()
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 18)
            try:
                self.sock.bind(config.local)
            except OSError as exc:
                if config.local[1] == 0:
                    raise
                # The link sends first, so its clients answer whatever port it has: a busy
                # fixed port (another instance, a stale process) costs only udpout clients.
                log.warning("link %s: local port %d busy (%s); using a free port instead",
                            config.name, config.local[1], exc.strerror or exc)
                self.sock.bind((config.local[0], 0))
        except OSError:
            self.sock.close()
            raise
        self.sock.setblocking(False)
        #: Destinations nobody listens at, and until when (monotonic s) they get nothing.
        self.refused: dict[tuple[str, int], float] = {}
        self._recverr = False
        if _IP_RECVERR is not None:
            try:  # the kernel tells which destination refused a datagram (loopback: nobody bound the port)
                self.sock.setsockopt(socket.IPPROTO_IP, _IP_RECVERR, 1)
                self._recverr = True
            except OSError:
                pass
        self.local_address: tuple[str, int] = self.sock.getsockname()
        self._readable = select.poll()
        self._readable.register(self.sock, select.POLLIN)
        self._tx = mavlink.MAVLink(None, srcSystem=system_id, srcComponent=component_id)
        self._packer = Packer(system_id, component_id, cache_headers=False)
        self._rx = mavlink.MAVLink(None)
        self._rx.robust_parsing = True
        self.peers: dict[tuple[str, int], float] = {}
        self._bundle: list[bytes] | None = None
        self._bundle_extra = 0  # frames held beyond one per element (send_wires packs several in one)
        self._closed = False
        log.info("MAVLink link %s on udp://%s:%d, first peer %s", self.name, *self.local_address, config.remote)

    # ------------------------------------------------------------------ receive
    def receive(self, now_wall_s: float, max_datagrams: int = 64, max_time_s: float = 0.003,
                ready: bool | int = False):
        """Read what is waiting, within the budget.

        ``ready``: the caller has just polled the socket (see :meth:`fileno`): True, or the poll's
        events (``POLLERR``: refusals to read first, :meth:`take_errors`).

        Returns
        -------
        list of (message, (host, port), frame bytes)
            Decoded messages that passed the signing check, in arrival order.
        """
        out = []
        if self._closed:
            return out
        if not ready:
            events = self._readable.poll(0)  # polled every frame: mostly nothing there
            if not events:
                return out
            ready = events[0][1]
        if ready & select.POLLERR:  # refused datagrams reported: which destinations
            self.take_errors()
        deadline = time.perf_counter() + max_time_s
        c = self.counters
        for _ in range(max_datagrams):
            if time.perf_counter() > deadline:
                c.rx_budget_deferred += 1
                return out
            try:
                data, addr = self.sock.recvfrom(65536)
            except BlockingIOError:
                return out
            except OSError as exc:  # ICMP port unreachable of an earlier send, etc.
                if exc.errno not in (errno.ECONNREFUSED, errno.EHOSTUNREACH, errno.ENETUNREACH):
                    log.debug("link %s: recv error %s", self.name, exc)
                continue
            c.rx_datagrams += 1
            c.rx_bytes += len(data)
            if len(data) > MAX_DATAGRAM:
                c.rx_oversized += 1
                c.reject("datagram too large")
                continue
            if self._parse(data, addr, out):
                self._remember(addr, now_wall_s)
        c.rx_budget_deferred += 1
        return out

    def _remember(self, addr: tuple[str, int], now_wall_s: float) -> None:
        if addr not in self.peers and len(self.peers) >= self.config.max_peers:
            del self.peers[min(self.peers, key=self.peers.get)]
        self.peers[addr] = now_wall_s

    def _parse(self, data: bytes, addr, out: list) -> bool:
        """Parse one datagram; return True if it held at least one accepted message."""
        c = self.counters
        rx = self._rx
        reset_parser(rx)
        try:
            msgs = rx.parse_buffer(data) or []
        except Exception as exc:  # a parser bug must not take the autopilot down
            c.rx_bad += 1
            c.reject("parser error")
            log.debug("link %s: parser error %s", self.name, exc)
            return False
        if rx.buf_len() > 0:
            c.rx_truncated += 1
            c.reject("truncated frame")
        good = False
        for msg in msgs:
            msg_id = msg.get_msgId()
            if msg_id < 0:  # BAD_DATA or UNKNOWN
                c.rx_bad += 1
                c.reject("bad data" if msg_id == mavlink.MAVLINK_MSG_ID_BAD_DATA else "unknown message")
                continue
            frame = msg.get_msgbuf()
            if frame[0] != 0xFD:
                c.rx_mavlink1 += 1
            if self.signing is not None:
                why = self.signing.check(frame, msg_id)
                if why is not None:
                    c.rx_rejected_signing += 1
                    c.reject(why)
                    continue
            if frame[1] > type(msg).unpacker.size:
                c.rx_oversized += 1
            c.rx_messages += 1
            good = True
            out.append((msg, addr, frame))
        return good

    # ------------------------------------------------------------------ send
    def destinations(self) -> list[tuple[str, int]]:
        """The configured remote plus every peer heard recently."""
        dests = list(self.peers)
        remote = self.config.remote
        if remote is not None and remote not in self.peers:
            dests.append(remote)
        return dests

    def expire_peers(self, now_wall_s: float) -> None:
        """Forget learnt peers silent longer than ``peer_timeout_s``."""
        limit = now_wall_s - self.config.peer_timeout_s
        for addr in [a for a, t in self.peers.items() if t < limit]:
            del self.peers[addr]

    def pack(self, msg) -> bytes:
        """Encode ``msg`` as this link's next unsigned frame (sequence number); a signing link
        signs it when it leaves (:meth:`Signing.sign <firmware_py.mavlink.signing.Signing.sign>`).

        A message without character fields is framed from its wire values (the same bytes,
        about 3 µs against pymavlink's 25-30 µs: heartbeats, acks, mission progress)."""
        tx = self._tx
        values = wire_values(msg)
        if values is not None:
            packer = self._packer
            packer.seq = tx.seq
            buf = packer.pack(((type(msg).id, values),))  # not msg.id: some messages have a field "id"
            tx.seq = packer.seq
            return buf
        buf = msg.pack(tx)
        tx.seq = (tx.seq + 1) & 0xFF
        return buf

    def send(self, msg, addr: tuple[str, int] | None = None) -> None:
        """Send ``msg`` to ``addr``, or to every destination."""
        if self._closed:
            return
        self._send_frame(self.pack(msg), addr)

    def send_wire(self, msg_id: int, values: tuple) -> None:
        """Send a message given as wire values (:class:`firmware_py.interface.framing.Packer`) to every destination.

        It is framed directly (about 1 us, against about 10 us through a pymavlink object),
        continuing the link's sequence numbers; a signing link signs it as it leaves.
        """
        if self._closed:
            return
        tx, packer = self._tx, self._packer
        packer.seq = tx.seq
        buf = packer.pack(((msg_id, values),))
        tx.seq = packer.seq
        self._send_frame(buf, None)

    def send_wires(self, messages: list[tuple[int, tuple]]) -> None:
        """:meth:`send_wire` of several messages (``(msg_id, values)``), framed in one call."""
        if self._closed or not messages:
            return
        if self._bundle is None or (self.signing is not None and self.signing.key is not None):
            for msg_id, values in messages:  # each frame on its own: sent now, or signed one by one
                self.send_wire(msg_id, values)
            return
        tx, packer = self._tx, self._packer
        packer.seq = tx.seq
        self._bundle.append(packer.pack(messages))
        self._bundle_extra += len(messages) - 1
        tx.seq = packer.seq

    def fileno(self) -> int:
        """The socket's file descriptor (for polling several links in one system call)."""
        return self.sock.fileno()

    def begin_bundle(self) -> None:
        """Hold the frames sent to every destination until :meth:`flush_bundle`.

        The held ones leave in as few datagrams of at most :data:`BUNDLE_BYTES` as they fit
        in, in order (several MAVLink frames per datagram, which QGroundControl, MAVSDK and
        pymavlink parse). A frame addressed to one peer goes out at once, after the frames
        held so far, so frames always leave in the order they were packed.
        """
        if self._bundle is None:
            self._bundle = []

    def flush_bundle(self) -> None:
        """Send the frames held since :meth:`begin_bundle` and stop holding."""
        frames, self._bundle = self._bundle, None
        if frames and not self._closed:
            self._emit(frames, None)

    def _send_frame(self, buf: bytes, addr: tuple[str, int] | None) -> None:
        held = self._bundle
        if held is not None:
            if addr is None:
                held.append(buf)
                return
            if held:  # a reply to one peer: what was packed before it leaves first
                self._bundle = []
                self._emit(held, None)
        if self.signing is not None and self.signing.key is not None:
            buf = self.signing.sign(buf)
        self._send_datagram(buf, 1, addr)

    def _emit(self, frames: list[bytes], addr: tuple[str, int] | None) -> None:
        """Send ``frames`` in order (signed now on a signing link), several per datagram."""
        sig = self.signing
        if sig is not None and sig.key is not None:
            frames = sig.sign_frames(frames)
        extra, self._bundle_extra = self._bundle_extra, 0  # frames in elements of several (send_wires)
        if len(frames) == 1:
            self._send_datagram(frames[0], 1 + extra, addr)
            return
        datagram, size = [], 0
        for frame in frames:
            if size + len(frame) > BUNDLE_BYTES and datagram:
                self._send_datagram(b"".join(datagram), len(datagram) + extra, addr)
                datagram, size, extra = [], 0, 0
            datagram.append(frame)
            size += len(frame)
        self._send_datagram(b"".join(datagram), len(datagram) + extra, addr)

    def _send_datagram(self, data: bytes, frames: int, addr: tuple[str, int] | None) -> None:
        c = self.counters
        refused = self.refused
        for dest in ([addr] if addr is not None else self.destinations()):
            if refused and dest in refused:
                if time.monotonic() < refused[dest]:
                    c.tx_held += 1
                    continue
                del refused[dest]  # try again: the one datagram tells whether someone listens now
            for attempt in (0, 1):
                try:
                    self.sock.sendto(data, dest)
                    c.tx_messages += frames
                    c.tx_datagrams += 1
                except ConnectionRefusedError:  # an earlier datagram's refusal, reported now: this one is not sent
                    self.take_errors()
                    if attempt == 0 and dest not in self.refused:
                        continue
                    c.tx_held += 1
                except OSError as exc:
                    c.tx_errors += 1
                    log.debug("link %s: send to %s failed: %s", self.name, dest, exc)
                break

    def take_errors(self) -> None:
        """Read the refusals the kernel queued (``IP_RECVERR``): their destinations are held off.

        Each refused destination gets nothing for :data:`REFUSED_HOLD_S` (wall clock), then one
        datagram to try again. Called when the socket polls with ``POLLERR`` or a send reports
        an earlier refusal.
        """
        if not self._recverr or self._closed:
            return
        until = time.monotonic() + REFUSED_HOLD_S
        while True:
            try:
                _, ancillary, _, dest = self.sock.recvmsg(1, 256, socket.MSG_ERRQUEUE)
            except (BlockingIOError, InterruptedError):
                return
            except OSError as exc:
                log.debug("link %s: reading the error queue: %s", self.name, exc)
                return
            for level, kind, data in ancillary:
                # struct sock_extended_err begins with ee_errno (native uint32)
                if level == socket.IPPROTO_IP and kind == _IP_RECVERR and len(data) >= 4 and \
                        int.from_bytes(data[:4], sys.byteorder) == errno.ECONNREFUSED:
                    if dest not in self.refused:
                        log.debug("link %s: nobody listens at %s:%d; holding its datagrams for %g s",
                                  self.name, dest[0], dest[1], REFUSED_HOLD_S)
                    self.refused[dest] = until

    def close(self) -> None:
        """Close the socket (idempotent)."""
        if not self._closed:
            self._closed = True
            self.sock.close()
