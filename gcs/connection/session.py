"""The core of a ground-station session: socket, reader, vehicle state, sending, request and reply.

:class:`Session` binds (``udpin``) or sends to (``udpout``) a UDP port, finds the
autopilot by its HEARTBEAT, heartbeats as a ground station once per second of wall clock,
hands every message to an optional :class:`gcs.recorder.Recorder` and keeps the vehicle's
latest state (:class:`~gcs.connection.state.StateTracker`). It also holds the plumbing the
protocols are built on: subscriptions to the target's replies, a wall-clock
send-and-retry exchange (as MAVSDK times its retries), and the checks every wait makes
(a failed recorder, a lost vehicle). The protocols themselves (waits, commands,
parameters, missions) are subclasses in the modules beside this one, joined in
:class:`gcs.connection.Connection`.

Threads: the reader thread (:mod:`.reader`) updates the state and the subscriptions under
the session's condition ``_cond``; the caller's thread waits on it.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import socket
import threading
import time
from typing import Any, Callable, Self

from firmware_py.mavlink.dialect import mavlink

from .endpoint import Endpoint, parse_endpoint
from .errors import GcsError, VehicleLost, VehicleNotFound
from .reader import Reader
from .state import StateTracker, VehicleState

__all__ = ["GCS_COMPONENT_ID", "GCS_SYSTEM_ID", "Session"]

log = logging.getLogger(__package__)

#: Default ground-station identity (MAVSDK's and QGroundControl's system id is 245/255).
GCS_SYSTEM_ID = 245
GCS_COMPONENT_ID = mavlink.MAV_COMP_ID_MISSIONPLANNER


class Session:
    """The link to one autopilot, without the protocols (see :class:`gcs.connection.Connection`).

    The parameters are :class:`gcs.connection.Connection`'s.
    """

    def __init__(self, endpoint: str | Endpoint = "udpin:127.0.0.1:14540", *, recorder=None,
                 sock: socket.socket | None = None, source_system: int = GCS_SYSTEM_ID,
                 source_component: int = GCS_COMPONENT_ID, target_system: int | None = None,
                 stall_timeout_s: float = 5.0, heartbeat_period_s: float = 1.0,
                 alive: Callable[[], str | None] | None = None) -> None:
        self.endpoint = endpoint if isinstance(endpoint, Endpoint) else parse_endpoint(endpoint)
        self.recorder = recorder
        self.stall_timeout_s = float(stall_timeout_s)
        self.heartbeat_period_s = float(heartbeat_period_s)
        self.alive = alive
        self.target_system = target_system
        self.target_component = mavlink.MAV_COMP_ID_AUTOPILOT1
        self._tracker = StateTracker(self.target_component)
        self.state: VehicleState = self._tracker.state
        #: Called from the waiting thread about ten times per second of wall clock with the state.
        self.on_tick: Callable[[VehicleState], None] | None = None
        self._mav = mavlink.MAVLink(None, srcSystem=source_system, srcComponent=source_component)
        self._cond = threading.Condition()
        self._send_lock = threading.Lock()
        self._subscribers: list[tuple[Callable[[Any], bool], list]] = []
        self._address: tuple[str, int] | None = None
        if self.endpoint.mode == "out":
            self._address = (self.endpoint.host, self.endpoint.port)
        self._last_rx_wall = time.monotonic()
        self._last_clock_wall = time.monotonic()
        self._next_heartbeat_wall = 0.0
        self._error: BaseException | None = None
        self._error_raised = False
        #: Parameter name -> MAV_PARAM_TYPE, as the vehicle last reported it (the parameter protocol's memory).
        self._param_types: dict[str, int] = {}
        self._closed = False
        if sock is not None:
            self.sock = sock
        else:
            self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            try:
                self.sock.bind((self.endpoint.host, self.endpoint.port) if self.endpoint.mode == "in" else ("", 0))
            except OSError as exc:
                self.sock.close()
                raise GcsError(f"cannot bind {self.endpoint}: {exc.strerror or exc} (is another ground station "
                               "or MAVSDK using the port?)") from exc
        try:
            self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
        except OSError:
            pass
        self.sock.setblocking(False)
        self._reader = Reader(self.sock, self._deliver, self._on_wake)

    # ------------------------------------------------------------------ lifecycle
    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def local_port(self) -> int:
        """The UDP port this session receives on."""
        return self.sock.getsockname()[1]

    def start(self) -> None:
        """Start the reader thread (done by :meth:`connect`)."""
        self._reader.start()

    def connect(self, timeout_s: float = 10.0) -> Self:
        """Start reading and wait (wall clock) for the autopilot's HEARTBEAT.

        Raises
        ------
        VehicleNotFound
            If none arrives within ``timeout_s``.
        """
        self.start()
        end = time.monotonic() + timeout_s
        with self._cond:
            while self.state.heartbeats == 0:
                self._raise_pending(check_stall=False)
                remaining = end - time.monotonic()
                if remaining <= 0.0:
                    where = "from" if self.endpoint.mode == "out" else "on"
                    raise VehicleNotFound(
                        f"no autopilot HEARTBEAT {where} {self.endpoint} within {timeout_s:g} s: is the SITL running "
                        f"(e.g. `mmc-sitl`) and sending to this port? Its API link sends to UDP 14540 + instance, "
                        f"its QGroundControl link to 14550.")
                self._cond.wait(min(remaining, 0.1))
        log.info("connected to system %d on %s (%s)", self.target_system, self.endpoint, self._address)
        return self

    def close(self) -> None:
        """Stop the reader thread and close the socket (the recorder stays open)."""
        if self._closed:
            return
        self._closed = True
        self._reader.stop()
        self.sock.close()

    # ------------------------------------------------------------------ receiving (reader thread)
    def _deliver(self, batch: list) -> None:
        with self._cond:
            for msg, addr in batch:
                self._handle(msg, addr)
            self._cond.notify_all()

    def _on_wake(self) -> None:
        now = time.monotonic()
        if now >= self._next_heartbeat_wall and self._address is not None:
            self._next_heartbeat_wall = now + self.heartbeat_period_s
            self._send_heartbeat()

    def _handle(self, msg, addr) -> None:
        """Under the lock: record, find the target, update the state, feed subscribers."""
        if self.recorder is not None and self._error is None:
            try:
                self.recorder.record(msg)
            except Exception as exc:  # RecorderError or a bad frame: stop the session with it
                self._error = exc
        sysid = msg.get_srcSystem()
        if self.state.heartbeats == 0 and msg.get_type() == "HEARTBEAT":
            if (msg.type != mavlink.MAV_TYPE_GCS and msg.autopilot != mavlink.MAV_AUTOPILOT_INVALID
                    and msg.get_srcComponent() == self.target_component
                    and (self.target_system is None or sysid == self.target_system)):
                self.target_system = sysid
                if self.endpoint.mode == "in":
                    self._address = addr
        if self.target_system is None or sysid != self.target_system:
            return
        if self.endpoint.mode == "in" and addr != self._address and msg.get_srcComponent() == self.target_component:
            self._address = addr
        self._last_rx_wall = time.monotonic()
        if self._tracker.update(msg):
            self._last_clock_wall = time.monotonic()
        for match, box in self._subscribers:
            if match(msg):
                box.append(msg)

    # ------------------------------------------------------------------ sending
    def send(self, msg) -> None:
        """Pack ``msg`` with this ground station's identity, send it to the vehicle and record it.

        Raises
        ------
        VehicleNotFound
            Before the vehicle's address is known (``udpin`` before its first message).
        """
        if self._address is None:
            raise VehicleNotFound(f"no vehicle heard on {self.endpoint} yet: nothing to send to")
        with self._send_lock:
            buf = msg.pack(self._mav)
            self._mav.seq = (self._mav.seq + 1) & 0xFF
            try:
                self.sock.sendto(buf, self._address)
            except OSError as exc:
                log.debug("send to %s failed: %s", self._address, exc)
        if self.recorder is not None:
            with self._cond:
                if self._error is None:
                    try:
                        self.recorder.record(msg, outgoing=True)
                    except Exception as exc:  # reported by the next wait
                        self._error = exc

    def _send_heartbeat(self) -> None:
        try:
            self.send(mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0,
                                                        mavlink.MAV_STATE_ACTIVE, 3))
        except (GcsError, OSError):
            pass

    # ------------------------------------------------------------------ link checks
    def _raise_pending(self, check_stall: bool = True, clock: bool = False) -> None:
        """Under the lock: raise a recorder error (once: the session goes on unrecorded) or a lost vehicle."""
        if self._error is not None and not self._error_raised:
            self._error_raised = True
            raise self._error
        why = self.alive() if self.alive is not None else None
        t = self.state.time_s
        at = f" at vehicle time t = {t:.2f} s" if t is not None else ""
        if why:
            raise VehicleLost(f"{why}{at}")
        if self._tracker.lost:
            raise VehicleLost(f"{self._tracker.lost}{at}")
        if check_stall:
            now = time.monotonic()
            silent_rx = now - self._last_rx_wall
            silent = max(silent_rx, now - self._last_clock_wall) if clock else silent_rx
            if silent > self.stall_timeout_s:
                if silent_rx >= silent - 0.5:
                    raise VehicleLost(f"no message from the vehicle for {silent_rx:.1f} s of wall clock{at}: the "
                                      "SITL stopped, died or stopped sending to this ground station")
                raise VehicleLost(f"the vehicle clock has not advanced for {silent:.1f} s of wall clock{at} "
                                  "although messages still arrive: the simulation is stalled")

    def check(self) -> None:
        """Raise at once if the link is lost or recording failed (see :meth:`~gcs.connection.Connection.wait_until`)."""
        with self._cond:
            self._raise_pending()

    # ------------------------------------------------------------------ request / reply
    @contextlib.contextmanager
    def _subscribe(self, match: Callable[[Any], bool]):
        """Collect the target's messages that ``match`` (from now until the block ends)."""
        box: list = []
        entry = (match, box)
        with self._cond:
            self._subscribers.append(entry)
        try:
            yield box
        finally:
            with self._cond:
                self._subscribers.remove(entry)

    def _await(self, box: list, accept: Callable[[Any], bool], timeout_s: float) -> Any:
        """The first message in ``box`` that is ``accept``ed within ``timeout_s`` wall seconds, else None."""
        end = time.monotonic() + timeout_s
        with self._cond:
            while True:
                while box:
                    msg = box.pop(0)
                    if accept(msg):
                        return msg
                self._raise_pending()
                remaining = end - time.monotonic()
                if remaining <= 0.0:
                    return None
                self._cond.wait(min(remaining, 0.1))

    def _exchange(self, send: Callable[[int], None], box: list, accept: Callable[[Any], bool], what: str,
                  retry_s: float, retries: int) -> Any:
        """``send(attempt)`` and wait ``retry_s`` for an accepted reply in ``box``; resend ``retries`` times."""
        for attempt in range(retries + 1):
            send(attempt)
            reply = self._await(box, accept, retry_s)
            if reply is not None:
                return reply
            if attempt < retries:
                log.debug("%s: no answer, retrying (%d/%d)", what, attempt + 1, retries)
        return None

    def _from_target(self, msg) -> bool:
        return msg.get_srcSystem() == self.target_system and msg.get_srcComponent() == self.target_component

    def _for_us(self, msg) -> bool:
        target = getattr(msg, "target_system", 0)
        return target in (0, self._mav.srcSystem)

    def _reason(self, text_index: int, wait_s: float = 0.3) -> str:
        """STATUSTEXTs that arrived since ``text_index`` (waiting briefly for one)."""
        end = time.monotonic() + wait_s
        with self._cond:
            while len(self.state.texts) <= text_index and time.monotonic() < end:
                self._cond.wait(0.05)
            return "; ".join(text for _, _, text in self.state.texts[text_index:])

    # ------------------------------------------------------------------ snapshot
    def snapshot(self) -> VehicleState:
        """A copy of the current state (safe to keep)."""
        with self._cond:
            s = self.state
            return dataclasses.replace(s, reached=dict(s.reached), seq_started=dict(s.seq_started),
                                       texts=list(s.texts))
