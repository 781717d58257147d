"""The receive thread of a ground-station session.

A lockstep SITL at full speed sends several hundred messages per second of wall clock, so
the socket is read continuously by a thread of its own: :class:`Reader` waits for
datagrams (``select``, 50 ms at most), reads what is waiting (up to 512 datagrams a
batch), parses each datagram on its own (a truncated frame is dropped with its datagram,
not glued to the next one; :func:`gcs.connection.decode.decode_datagram`, pymavlink's messages
at half pymavlink's cost) and hands the batch to the session. After every wake-up it
calls the session's ``on_wake`` (the ground station's heartbeat is sent from there).
"""

from __future__ import annotations

import errno
import logging
import select
import socket
import threading
import time
from typing import Any, Callable

from firmware_py.mavlink.dialect import mavlink

from .decode import decode_datagram

__all__ = ["MAX_DATAGRAM", "Reader"]

log = logging.getLogger(__package__)

#: Larger datagrams are dropped unparsed (a MAVLink 2 frame is at most 280 bytes).
MAX_DATAGRAM = 8192
#: Datagrams read per batch at most (then the session gets the batch).
_BATCH_DATAGRAMS = 512
#: Longest wait for a datagram before ``on_wake`` is called anyway, s of wall clock.
_POLL_S = 0.05


class Reader:
    """Reads a non-blocking UDP socket on a thread of its own and delivers the messages.

    Parameters
    ----------
    sock : socket.socket
        Bound and non-blocking; the reader ends when it is closed.
    deliver : callable
        Called on the reader thread with each non-empty batch, a list of ``(message,
        address)`` in arrival order (``message._timestamp`` set to the wall-clock time of
        its datagram, as pymavlink's own reader does).
    on_wake : callable
        Called on the reader thread after every wait (at least every 50 ms).
    """

    def __init__(self, sock: socket.socket, deliver: Callable[[list[tuple[Any, tuple[str, int]]]], None],
                 on_wake: Callable[[], None]) -> None:
        self.sock = sock
        self.deliver = deliver
        self.on_wake = on_wake
        self._parser = mavlink.MAVLink(None)
        self._parser.robust_parsing = True
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def start(self) -> None:
        """Start the thread (once)."""
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name="gcs-reader", daemon=True)
            self._thread.start()

    def stop(self, timeout_s: float = 5.0) -> None:
        """Ask the thread to end and wait up to ``timeout_s`` for it."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=timeout_s)

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                ready, _, _ = select.select([self.sock], [], [], _POLL_S)
            except (OSError, ValueError):
                break
            if ready:
                batch = self.read_batch()
                if batch:
                    self.deliver(batch)
            self.on_wake()

    def read_batch(self) -> list[tuple[Any, tuple[str, int]]]:
        """The messages of the datagrams waiting now (none if nothing is waiting)."""
        out = []
        for _ in range(_BATCH_DATAGRAMS):
            try:
                data, addr = self.sock.recvfrom(65536)
            except BlockingIOError:
                break
            except OSError as exc:
                if exc.errno in (errno.ECONNREFUSED, errno.EHOSTUNREACH, errno.ENETUNREACH):
                    continue
                break
            if len(data) > MAX_DATAGRAM:
                continue
            try:
                msgs = decode_datagram(data, self._parser)
            except Exception:  # a malformed datagram must not end the session
                log.debug("unparsable datagram from %s", addr)
                continue
            now = time.time()
            for msg in msgs:
                if msg.get_msgId() < 0:
                    continue
                msg._timestamp = now
                out.append((msg, addr))
        return out
