"""The sim link's transport: a loopback datagram socket with a spin-then-block receive, and its errors.

Two kinds of socket carry the same datagrams (:data:`SIM_LINKS`): ``udp`` on 127.0.0.1, the
port scheme of PX4 and ArduPilot SITL (the vehicle on 4560 + N), which any MAVLink simulator
or autopilot can join; and ``unix``, a datagram socket in Linux's abstract namespace named
after the same port (:func:`unix_name`: ``@mmc-sitl-4560``), for the two programs on one
machine: no IP stack on the way, about a third of a lockstep hand-over's system time.
"""

from __future__ import annotations

import logging
import math
import os
import random
import socket
import struct
import sys
import time

from .framing import LinkStats
from .ids import HOST

__all__ = ["DEFAULT_SIM_LINK", "SIM_LINKS", "UNIX_AVAILABLE", "CoreWatch", "DatagramEndpoint", "LinkError", "LinkTimeout", "PeerAborted",
           "describe_address", "runnable_tasks", "sim_address", "unix_name"]

log = logging.getLogger(__name__)

_RECV_BUFFER = 2048
#: An adaptive receive that stopped spinning probes on every this many receives: it spins
#: :data:`PROBE_SPINS` times longer, long enough for a peer that blocks to wake and answer (on
#: some virtual machines a blocking hand-over between cores takes longer than the spin itself).
PROBE_EVERY = 32
#: A probe spins this many times the spin time.
PROBE_SPINS = 10
_TIMEVAL = struct.Struct("@ll")  # struct timeval of SO_RCVTIMEO

#: The sim link's kinds of socket.
SIM_LINKS = ("udp", "unix")
#: Whether this platform has datagram sockets in an abstract namespace (Linux).
UNIX_AVAILABLE = sys.platform.startswith("linux") and hasattr(socket, "AF_UNIX")
#: What ``mmc-sitl`` uses: ``unix`` where the platform has it.
DEFAULT_SIM_LINK = "unix" if UNIX_AVAILABLE else "udp"


def unix_name(port: int) -> bytes:
    """The abstract unix-socket name of sim port ``port`` (``b"\\0mmc-sitl-4560"``, shown as ``@mmc-sitl-4560``)."""
    return b"\0mmc-sitl-%d" % port


def sim_address(kind: str, port: int):
    """The address of sim port ``port`` on a ``kind`` link: ``(HOST, port)`` or :func:`unix_name`."""
    if kind == "udp":
        return (HOST, port)
    if kind == "unix":
        return unix_name(port)
    raise ValueError(f"sim link must be one of {', '.join(SIM_LINKS)}, got {kind!r}")


def describe_address(address) -> str:
    """An address as the logs and messages give it: ``udp 127.0.0.1:4560`` or ``unix @mmc-sitl-4560``."""
    if isinstance(address, tuple):
        return f"udp {address[0]}:{address[1]}"
    if isinstance(address, bytes):
        address = address.decode("utf-8", "replace")
    return f"unix @{address.lstrip(chr(0))}"


class LinkError(RuntimeError):
    """The sim link cannot go on (the message says why, for the log and the user)."""


class LinkTimeout(LinkError):
    """The peer stopped answering within the configured wall-clock timeout."""


class PeerAborted(LinkError):
    """The peer announced that it is stopping before the end of the run."""



def runnable_tasks(fd: int) -> int | None:
    """Tasks runnable on the machine now, from the open ``/proc/loadavg`` ``fd`` (None: unknown).

    The fourth field of ``/proc/loadavg`` is ``running/total``; the count includes the reader.
    """
    try:
        fields = os.pread(fd, 128, 0).split()
        return int(fields[3].split(b"/")[0])
    except (OSError, IndexError, ValueError):
        return None


class CoreWatch:
    """Whether a busy-poll would take a core nobody else wants: no more runnable tasks than CPUs.

    The lockstep's two programs each need a core to spin; a third busy program (a client
    parsing the telemetry, another simulation, a test suite) that finds both cores spinning
    waits for a spin to end. The count of runnable tasks is read every ``every`` calls of
    :meth:`free` (a ``pread`` of ``/proc/loadavg``, about 2 µs), and the answer is yes only if
    none of the last ``window`` readings found more runnable tasks than the machine has CPUs.

    Parameters
    ----------
    cpus : int
        CPUs of the machine (``os.cpu_count()``).
    read : callable, optional
        Returns the runnable tasks now, or None if unknown (default: :func:`runnable_tasks`
        on ``/proc/loadavg``; without it the answer is always yes).
    every, window : int
    """

    def __init__(self, cpus: int, read=None, every: int = 8, window: int = 4) -> None:
        self.cpus = max(1, int(cpus))
        self._fd = None
        if read is None:
            try:
                self._fd = os.open("/proc/loadavg", os.O_RDONLY)
            except OSError:
                self._fd = None
            read = (lambda: runnable_tasks(self._fd)) if self._fd is not None else (lambda: None)
        self._read = read
        self.every = every
        self.window = window
        self._calls = 0
        self._busy_readings = 0  # readings since the last one that found more tasks than CPUs, capped
        self._free = True

    def free(self) -> bool:
        """True while the recent readings found a core free (or could not tell)."""
        self._calls += 1
        if self._calls >= self.every:
            self._calls = 0
            running = self._read()
            if running is not None and running > self.cpus:
                self._busy_readings = self.window
            elif self._busy_readings:
                self._busy_readings -= 1
            self._free = self._busy_readings == 0
        return self._free

    def close(self) -> None:
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None


class DatagramEndpoint:
    """A loopback datagram socket (UDP or unix) with a spin-then-block receive and test-only loss injection.

    A waiting receive is one blocking ``recvfrom`` bounded by the kernel's receive
    timeout (``SO_RCVTIMEO``, set in whole milliseconds and only when it changes), not a
    ``poll`` and then a ``recvfrom``: one system call instead of two or three per frame
    and end, which the lockstep pays twice per frame.

    Parameters
    ----------
    port : int
        Local port to bind on 127.0.0.1, or whose :func:`unix_name` to bind (0: any free
        port, or an automatic abstract name).
    stats : LinkStats
    spin_s : float
        Busy-poll this long before blocking (cuts the wake-up latency when the peer
        answers quickly; 0 disables spinning).
    spin_adaptive : bool
        Spin only while the peer answers within ``spin_s``: a receive that waited longer
        (real-time pacing, a paused peer) turns spinning off until one completes within
        ``spin_s`` again, so a program waiting out a 4 ms frame does not busy-poll; and only
        while a core is free (:class:`CoreWatch`): with more runnable tasks than CPUs (a
        client, another simulation) a spin would hold up the task that needs the core.
    core_watch : CoreWatch, optional
        The adaptive spin's check of a free core (default: one on ``/proc/loadavg``).
    drop_rate : float
        Test only: probability of dropping each outgoing datagram.
    drop_seed : int
        Test only: seed of the drop decisions (they do not depend on wall time).
    kind : {"udp", "unix"}
        The socket (:data:`SIM_LINKS`); addresses are ``(host, port)`` tuples on ``udp`` and
        abstract names (bytes) on ``unix``.
    """

    def __init__(self, port: int, stats: LinkStats, spin_s: float = 0.0, drop_rate: float = 0.0,
                 drop_seed: int = 0, spin_adaptive: bool = False, core_watch: CoreWatch | None = None,
                 kind: str = "udp") -> None:
        if not 0.0 <= drop_rate < 1.0:
            raise ValueError(f"drop rate must be within [0, 1), got {drop_rate!r}")
        if not 0.0 <= spin_s <= 1.0:
            raise ValueError(f"spin time must be within [0, 1] s, got {spin_s!r}")
        self.stats = stats
        self.spin_s = spin_s
        self.spin_adaptive = spin_adaptive
        self.core_watch = core_watch if core_watch is not None or not spin_adaptive else CoreWatch(os.cpu_count() or 1)
        #: Whether the next waiting receive spins first (adaptive: the last one was quick).
        self.spinning = spin_s > 0.0
        self._probe_in = PROBE_EVERY  # adaptive, not spinning: receives until one spins long, to try again
        self._grace = 0  # receives left that spin after a probe found the peer answering
        self.drop_rate = drop_rate
        self._drop = random.Random(drop_seed) if drop_rate > 0.0 else None
        if kind == "unix" and not UNIX_AVAILABLE:
            raise LinkError("the unix sim link needs Linux (abstract socket names); use --sim-link udp")
        local = sim_address(kind, port) if port else ((HOST, 0) if kind == "udp" else "")
        self.sock = socket.socket(socket.AF_INET if kind == "udp" else socket.AF_UNIX, socket.SOCK_DGRAM)
        try:
            self.sock.bind(local)
        except OSError as exc:
            self.sock.close()
            raise LinkError(f"cannot bind {describe_address(local)}: {exc.strerror or exc} "
                            f"(another instance running? use -i N for another port)") from exc
        self.sock.setblocking(True)
        self.address = self.sock.getsockname()
        self._timeout_ms = 0  # the SO_RCVTIMEO set; 0 (block forever) is never set

    def set_spin(self, spin_s: float) -> None:
        """Busy-poll ``spin_s`` before every waiting receive from now on, whatever the load (0: never).

        For a placement that gives this program a CPU of its own
        (:class:`firmware_py.interface.placement.AdaptivePlacement`); the adaptive spin is off.
        """
        if not 0.0 <= spin_s <= 1.0:
            raise ValueError(f"spin time must be within [0, 1] s, got {spin_s!r}")
        self.spin_s = spin_s
        self.spin_adaptive = False
        self.spinning = spin_s > 0.0

    def send(self, data: bytes, address: tuple[str, int]) -> None:
        """Send one datagram (or drop it, when loss injection is on)."""
        if self._drop is not None and self._drop.random() < self.drop_rate:
            self.stats.injected_drops += 1
            return
        try:
            self.sock.sendto(data, socket.MSG_DONTWAIT, address)
            self.stats.datagrams_out += 1
        except OSError as exc:
            self.stats.send_errors += 1
            log.debug("sim link: send to %s:%d failed: %s", address[0], address[1], exc)

    def _try_recv(self, flags: int = socket.MSG_DONTWAIT):
        """One datagram: at once (``MSG_DONTWAIT``) or within ``SO_RCVTIMEO`` (flags 0), else None."""
        try:
            data, address = self.sock.recvfrom(_RECV_BUFFER, flags)  # bytes at once: cheaper than recvfrom_into
        except (BlockingIOError, InterruptedError):
            return None
        except OSError as exc:  # e.g. an ICMP error reported on the socket
            log.debug("sim link: receive error ignored: %s", exc)
            return None
        self.stats.datagrams_in += 1
        if len(data) >= _RECV_BUFFER:
            self.stats.malformed += 1  # oversized: truncated by the kernel
            return None
        return data, address

    def receive(self, timeout_s: float):
        """One datagram as ``(bytes, address)``, or None after ``timeout_s`` wall-clock seconds.

        Always tries once, even with a zero timeout; may wait up to a millisecond longer
        than ``timeout_s`` (the kernel's timeout is set in whole milliseconds).
        """
        if timeout_s <= 0.0:
            return self._try_recv()
        clock = time.perf_counter
        start = clock()
        deadline = start + timeout_s
        probe = False
        if self.spin_adaptive and not self.spinning and self.spin_s > 0.0:
            self._probe_in -= 1
            if self._probe_in <= 0:  # a probe: spin long enough for a peer that blocks to wake and answer
                self._probe_in = PROBE_EVERY
                probe = True
        if (self.spinning or probe) and (not self.spin_adaptive or self.core_watch is None or self.core_watch.free()):
            spin_end = start + min(self.spin_s * (PROBE_SPINS if probe else 1), timeout_s)
            yield_cpu = os.sched_yield
            while clock() < spin_end:
                got = self._try_recv()
                if got is not None:
                    if probe:  # the probe found the peer answering: spin for a while, so that its
                        self.spinning = True  # own probe finds this end spinning too
                        self._grace = PROBE_EVERY
                    return got
                yield_cpu()  # let ksoftirqd deliver loopback packets when both ends spin
        got = self._blocking_receive(deadline)
        if self.spin_adaptive:
            quick = got is not None and clock() - start <= self.spin_s
            if self._grace > 0 and got is not None:
                self._grace -= 1
                quick = True
            self.spinning = quick
        return got

    def _blocking_receive(self, deadline: float):
        clock = time.perf_counter
        remaining = deadline - clock()
        while remaining > 0.0:
            timeout_ms = math.ceil(remaining * 1000.0)
            if timeout_ms != self._timeout_ms:
                self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVTIMEO,
                                     _TIMEVAL.pack(timeout_ms // 1000, timeout_ms % 1000 * 1000))
                self._timeout_ms = timeout_ms
            got = self._try_recv(0)
            if got is not None:
                return got
            remaining = deadline - clock()
        return self._try_recv()

    def close(self) -> None:
        """Close the socket."""
        self.sock.close()
        if self.core_watch is not None:
            self.core_watch.close()
