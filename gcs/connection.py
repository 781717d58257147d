"""A MAVLink 2 ground-station session with one vehicle over UDP.

:class:`Connection` binds (``udpin``) or sends to (``udpout``) a UDP port, finds the
autopilot by its HEARTBEAT, heartbeats as a ground station once per second of wall clock,
and offers what a mission script needs: commands with retries and ack matching
(COMMAND_LONG), modes, arming, mission upload / download / clear, parameters, and waits
in the style of ArduPilot's autotest (``wait_altitude``, ``wait_mode``,
``wait_mission_item``, ``wait_landed``, ``wait_disarmed``) whose timeouts are in
*vehicle* time (``time_boot_ms``), so a test means the same at any speed-up.

A background thread reads the socket continuously (a lockstep SITL at full speed sends
several hundred messages per second of wall clock), hands every message to an optional
:class:`gcs.recorder.Recorder` and keeps the vehicle's latest state. Every wait also
watches the link: no telemetry for ``stall_timeout_s`` seconds of wall clock, a vehicle
that announces its power-off, or an ``alive`` callback reporting a dead SITL process
raise :class:`VehicleLost` at once instead of waiting for the vehicle-time timeout.
Protocol retries (commands, missions, parameters) are timed in wall clock, as in MAVSDK.
"""

from __future__ import annotations

import contextlib
import dataclasses
import errno
import logging
import math
import select
import socket
import struct
import threading
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Iterable, Mapping, Sequence

from firmware_py.mavlink.dialect import FORCE_MAGIC, mavlink, reset_parser
from firmware_py.mavlink.mission_items import MissionItem

__all__ = [
    "CommandFailed",
    "Connection",
    "FlightAborted",
    "Endpoint",
    "GcsError",
    "MODES",
    "MissionTransferError",
    "ParamError",
    "VehicleLost",
    "VehicleNotFound",
    "VehicleState",
    "WaitTimeout",
    "parse_endpoint",
]

log = logging.getLogger(__name__)
vehicle_log = logging.getLogger("gcs.vehicle")

#: Default ground-station identity (MAVSDK's and QGroundControl's system id is 245/255).
GCS_SYSTEM_ID = 245
GCS_COMPONENT_ID = mavlink.MAV_COMP_ID_MISSIONPLANNER

#: Mode name -> PX4 (main, sub) mode, as the autopilot encodes HEARTBEAT.custom_mode (docs/gcs.md).
MODES: dict[str, tuple[int, int]] = {
    "ready": (4, 1),
    "takeoff": (4, 2),
    "hold": (4, 3),
    "mission": (4, 4),
    "return": (4, 5),
    "land": (4, 6),
    "offboard": (6, 0),
}
_MODE_NAMES = {v: k for k, v in MODES.items()}

_MAX_DATAGRAM = 8192
_TEXTS_KEPT = 500
_PARAM_INT_FORMATS = {
    mavlink.MAV_PARAM_TYPE_UINT8: "<B", mavlink.MAV_PARAM_TYPE_INT8: "<b",
    mavlink.MAV_PARAM_TYPE_UINT16: "<H", mavlink.MAV_PARAM_TYPE_INT16: "<h",
    mavlink.MAV_PARAM_TYPE_UINT32: "<I", mavlink.MAV_PARAM_TYPE_INT32: "<i",
}


def _enum_name(enum: str, value: int) -> str:
    entry = mavlink.enums.get(enum, {}).get(value)
    return entry.name if entry is not None else f"{enum} {value}"


# ---------------------------------------------------------------------------------- errors
class GcsError(Exception):
    """Base of the ground-station errors; the message is meant for the user."""


class VehicleNotFound(GcsError):
    """No autopilot heartbeat arrived in time (SITL not running, wrong port)."""


class VehicleLost(GcsError):
    """The vehicle stopped talking (SITL killed, crashed or ended) during the session."""


class WaitTimeout(GcsError):
    """A wait's condition did not hold within its vehicle-time timeout."""


class FlightAborted(GcsError):
    """A wait gave up because the vehicle did something else (e.g. a failsafe left the mission)."""


class CommandFailed(GcsError):
    """A command was refused or never acknowledged.

    Attributes
    ----------
    command : int
    result : int or None
        The MAV_RESULT, None if no ack came.
    """

    def __init__(self, message: str, command: int, result: int | None) -> None:
        super().__init__(message)
        self.command = command
        self.result = result


class MissionTransferError(GcsError):
    """A mission upload, download or clear failed.

    Attributes
    ----------
    result : int or None
        The MAV_MISSION_RESULT of the vehicle's NACK, None on a timeout.
    """

    def __init__(self, message: str, result: int | None = None) -> None:
        super().__init__(message)
        self.result = result


class ParamError(GcsError):
    """A parameter is unknown, or a PARAM_SET was refused or not confirmed."""


# ---------------------------------------------------------------------------------- endpoint
@dataclass(frozen=True)
class Endpoint:
    """Where the session's socket lives.

    Attributes
    ----------
    mode : {"in", "out"}
        ``in``: bind ``host:port`` and answer whoever sends (the vehicle sends first, as
        to QGroundControl and MAVSDK); ``out``: bind any port and send to ``host:port``.
    host : str
    port : int
    """

    mode: str
    host: str
    port: int

    def __str__(self) -> str:
        return f"udp{self.mode}:{self.host}:{self.port}"


def parse_endpoint(text: str | int) -> Endpoint:
    """An :class:`Endpoint` from ``udpin:HOST:PORT``, ``udpin://HOST:PORT``, ``udpout:…``,
    ``udp:…`` (= udpin), ``HOST:PORT`` or ``PORT`` (udpin on 127.0.0.1).

    Raises
    ------
    ValueError
        For anything else.
    """
    raw = str(text).strip()
    mode = "in"
    rest = raw
    for prefix, kind in (("udpin", "in"), ("udpout", "out"), ("udp", "in")):
        if raw.startswith(prefix + ":"):
            mode, rest = kind, raw[len(prefix) + 1:]
            break
    rest = rest[2:] if rest.startswith("//") else rest
    host, _, port_text = rest.rpartition(":")
    host = host or "127.0.0.1"
    if host == "0.0.0.0" and mode == "out":
        raise ValueError(f"cannot send to 0.0.0.0 ({raw!r}); give the vehicle's address")
    try:
        port = int(port_text)
    except ValueError:
        raise ValueError(f"bad endpoint {raw!r}: expected udpin:HOST:PORT, udpout:HOST:PORT or PORT") from None
    if not 0 < port < 65536:
        raise ValueError(f"bad endpoint {raw!r}: port {port} outside 1-65535")
    return Endpoint(mode, host, port)


# ---------------------------------------------------------------------------------- state
@dataclass
class VehicleState:
    """What the session knows about the vehicle (updated by the reader thread).

    Positions are the vehicle's estimate: ``local_ned_m`` from LOCAL_POSITION_NED,
    ``relative_alt_m`` (above home) from GLOBAL_POSITION_INT, ``home_ned_m`` from
    HOME_POSITION. ``time_s`` is the vehicle time of the newest timed message.
    """

    time_s: float | None = None
    heartbeats: int = 0
    custom_mode: int | None = None
    base_mode: int = 0
    system_status: int | None = None
    landed_state: int | None = None
    relative_alt_m: float | None = None
    local_ned_m: tuple[float, float, float] | None = None
    home_ned_m: tuple[float, float, float] | None = None
    prearm_ok: bool = False
    mission_seq: int | None = None
    mission_total: int | None = None
    mission_state: int | None = None
    reached: dict[int, float] = field(default_factory=dict)
    seq_started: dict[int, float] = field(default_factory=dict)
    texts: list[tuple[float, int, str]] = field(default_factory=list)
    messages: int = 0
    truth_messages: int = 0

    @property
    def armed(self) -> bool:
        """SAFETY_ARMED in the last heartbeat."""
        return bool(self.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)

    @property
    def mode(self) -> str | None:
        """Mode name (a key of :data:`MODES`), ``custom 0x…`` if unknown, None before a heartbeat."""
        if self.custom_mode is None:
            return None
        key = ((self.custom_mode >> 16) & 0xFF, (self.custom_mode >> 24) & 0xFF)
        return _MODE_NAMES.get(key, f"custom 0x{self.custom_mode:08x}")

    @property
    def landed(self) -> bool:
        """EXTENDED_SYS_STATE says on the ground."""
        return self.landed_state == mavlink.MAV_LANDED_STATE_ON_GROUND


# ---------------------------------------------------------------------------------- session
class Connection:
    """A ground-station session with one autopilot.

    Parameters
    ----------
    endpoint : str or Endpoint
        Default ``udpin:127.0.0.1:14540`` (the autopilot's API link sends there first).
    recorder : gcs.recorder.Recorder, optional
        Gets every received message and every message sent. If it fails (disk full), the
        next wait or request raises its error once; the session then goes on unrecorded.
    sock : socket.socket, optional
        An already bound UDP socket to use instead of opening ``endpoint`` (the session
        owns it from then on).
    source_system, source_component : int
        This ground station's identity.
    target_system : int, optional
        Talk only to this system id (default: the first autopilot heard).
    stall_timeout_s : float
        Wall-clock seconds without any vehicle message (or, in a wait, without the vehicle
        clock advancing) before :class:`VehicleLost`.
    heartbeat_period_s : float
        Wall-clock period of this ground station's HEARTBEAT.
    alive : callable, optional
        Returns None while the vehicle's process is healthy, else a description of its
        end (e.g. ``"SITL exited with status 3"``); checked by every wait.

    Raises
    ------
    GcsError
        If the port cannot be bound.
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
        self.state = VehicleState()
        #: Called from the waiting thread about ten times per second of wall clock with the state.
        self.on_tick: Callable[[VehicleState], None] | None = None
        self._mav = mavlink.MAVLink(None, srcSystem=source_system, srcComponent=source_component)
        self._rx = mavlink.MAVLink(None)
        self._rx.robust_parsing = True
        self._cond = threading.Condition()
        self._send_lock = threading.Lock()
        self._subscribers: list[tuple[Callable[[Any], bool], list]] = []
        self._address: tuple[str, int] | None = None
        if self.endpoint.mode == "out":
            self._address = (self.endpoint.host, self.endpoint.port)
        self._last_rx_wall = time.monotonic()
        self._last_clock_wall = time.monotonic()
        self._error: BaseException | None = None
        self._error_raised = False
        self._lost: str | None = None
        self._param_types: dict[str, int] = {}
        self._text_chunks: dict[int, list[str]] = {}
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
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

    # ------------------------------------------------------------------ lifecycle
    def __enter__(self) -> "Connection":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def local_port(self) -> int:
        """The UDP port this session receives on."""
        return self.sock.getsockname()[1]

    def start(self) -> None:
        """Start the reader thread (done by :meth:`connect`)."""
        if self._thread is None:
            self._thread = threading.Thread(target=self._reader, name="gcs-reader", daemon=True)
            self._thread.start()

    def connect(self, timeout_s: float = 10.0) -> "Connection":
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
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
        self.sock.close()

    # ------------------------------------------------------------------ reading
    def _reader(self) -> None:
        next_heartbeat = 0.0
        while not self._stop.is_set():
            try:
                ready, _, _ = select.select([self.sock], [], [], 0.05)
            except (OSError, ValueError):
                break
            if ready:
                batch = self._read_batch()
                if batch:
                    with self._cond:
                        for msg, addr in batch:
                            self._handle(msg, addr)
                        self._cond.notify_all()
            now = time.monotonic()
            if now >= next_heartbeat and (self._address is not None):
                next_heartbeat = now + self.heartbeat_period_s
                self._send_heartbeat()

    def _read_batch(self) -> list:
        out = []
        for _ in range(512):
            try:
                data, addr = self.sock.recvfrom(65536)
            except BlockingIOError:
                break
            except OSError as exc:
                if exc.errno in (errno.ECONNREFUSED, errno.EHOSTUNREACH, errno.ENETUNREACH):
                    continue
                break
            if len(data) > _MAX_DATAGRAM:
                continue
            reset_parser(self._rx)
            try:
                msgs = self._rx.parse_buffer(data) or []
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

    def _handle(self, msg, addr) -> None:
        """Under the lock: record, find the target, update the state, feed subscribers."""
        if self.recorder is not None and self._error is None:
            try:
                self.recorder.record(msg)
            except Exception as exc:  # RecorderError or a bad frame: stop the session with it
                self._error = exc
        mtype = msg.get_type()
        sysid = msg.get_srcSystem()
        if self.state.heartbeats == 0 and mtype == "HEARTBEAT":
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
        self._update_state(mtype, msg)
        for match, box in self._subscribers:
            if match(msg):
                box.append(msg)

    def _update_state(self, mtype: str, msg) -> None:
        s = self.state
        s.messages += 1
        t = None
        ms = getattr(msg, "time_boot_ms", None)
        if ms is not None:
            t = ms * 1e-3
        elif mtype == "HIL_STATE_QUATERNION":
            t = msg.time_usec * 1e-6
        if t is not None and (s.time_s is None or t > s.time_s):
            s.time_s = t
            self._last_clock_wall = time.monotonic()
        if mtype == "HEARTBEAT":
            if msg.get_srcComponent() != self.target_component:
                return
            s.heartbeats += 1
            s.custom_mode, s.base_mode, s.system_status = int(msg.custom_mode), int(msg.base_mode), int(msg.system_status)
            if s.system_status in (mavlink.MAV_STATE_POWEROFF, mavlink.MAV_STATE_FLIGHT_TERMINATION):
                self._lost = f"the vehicle announced {_enum_name('MAV_STATE', s.system_status)}"
        elif mtype == "EXTENDED_SYS_STATE":
            s.landed_state = int(msg.landed_state)
        elif mtype == "GLOBAL_POSITION_INT":
            s.relative_alt_m = msg.relative_alt * 1e-3
        elif mtype == "LOCAL_POSITION_NED":
            s.local_ned_m = (msg.x, msg.y, msg.z)
        elif mtype == "HOME_POSITION":
            s.home_ned_m = (msg.x, msg.y, msg.z)
        elif mtype == "SYS_STATUS":
            s.prearm_ok = bool(msg.onboard_control_sensors_health & mavlink.MAV_SYS_STATUS_PREARM_CHECK)
        elif mtype == "MISSION_CURRENT":
            if (msg.seq != s.mission_seq or msg.seq not in s.seq_started) and s.time_s is not None:
                s.seq_started[int(msg.seq)] = s.time_s
            s.mission_seq, s.mission_total = int(msg.seq), int(msg.total)
            s.mission_state = int(getattr(msg, "mission_state", 0))
        elif mtype == "MISSION_ITEM_REACHED":
            s.reached.setdefault(int(msg.seq), s.time_s if s.time_s is not None else math.nan)
        elif mtype == "STATUSTEXT":
            self._on_text(msg)
        elif mtype == "HIL_STATE_QUATERNION":
            s.truth_messages += 1

    def _on_text(self, msg) -> None:
        text = msg.text if isinstance(msg.text, str) else bytes(msg.text).decode("ascii", "replace")
        text = text.rstrip("\x00")
        text_id = int(getattr(msg, "id", 0))
        if text_id:
            parts = self._text_chunks.setdefault(text_id, [])
            parts.append(text)
            if len(text) == 50:
                return
            text = "".join(self._text_chunks.pop(text_id))
        t = self.state.time_s if self.state.time_s is not None else 0.0
        self.state.texts.append((t, int(msg.severity), text))
        del self.state.texts[:-_TEXTS_KEPT]
        level = logging.WARNING if msg.severity <= mavlink.MAV_SEVERITY_WARNING else logging.INFO
        vehicle_log.log(level, "vehicle t=%.2f s: %s", t, text)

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

    # ------------------------------------------------------------------ waiting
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
        if self._lost:
            raise VehicleLost(f"{self._lost}{at}")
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
        """Raise at once if the link is lost or recording failed (see :meth:`wait_until`)."""
        with self._cond:
            self._raise_pending()

    def wait_until(self, predicate: Callable[[VehicleState], Any], timeout_s: float, what: str = "condition",
                   on_timeout: Callable[[VehicleState], str] | None = None,
                   abort: Callable[[VehicleState], str | None] | None = None, abort_grace_s: float = 0.5) -> Any:
        """Wait until ``predicate(state)`` is truthy; return its value.

        Parameters
        ----------
        predicate : callable
            Called with :attr:`state` under the session's lock: keep it short.
        timeout_s : float
            Vehicle-time limit (seconds of ``time_boot_ms``) from the call.
        what : str
            For the error message.
        on_timeout : callable, optional
            Extra detail for the timeout message, from the state.
        abort : callable, optional
            Returns a reason to give up (e.g. the vehicle left the mission), else None; the
            wait gives up once the reason has held for ``abort_grace_s`` of vehicle time (so
            that messages reporting one event in a different order do not trip it).
        abort_grace_s : float

        Raises
        ------
        WaitTimeout
            If the vehicle clock passes the limit first.
        FlightAborted
            If ``abort`` gives a reason.
        VehicleLost
            If the vehicle stops (see the class notes); also after ``stall_timeout_s`` without
            the vehicle clock advancing.
        """
        next_tick = 0.0
        abort_since: float | None = None
        with self._cond:
            start = self.state.time_s
            while True:
                value = predicate(self.state)
                if value:
                    return value
                if abort is not None:
                    reason = abort(self.state)
                    t = self.state.time_s if self.state.time_s is not None else 0.0
                    if not reason:
                        abort_since = None
                    elif abort_since is None:
                        abort_since = t
                    elif t - abort_since >= abort_grace_s:
                        raise FlightAborted(f"{what}: {reason} (t = {t:.2f} s)")
                self._raise_pending(clock=True)
                now_t = self.state.time_s
                if start is None:
                    start = now_t
                if now_t is not None and start is not None and now_t - start > timeout_s:
                    detail = on_timeout(self.state) if on_timeout is not None else ""
                    raise WaitTimeout(f"{what}: not within {timeout_s:g} s of vehicle time "
                                      f"(t = {now_t:.2f} s{'; ' + detail if detail else ''})")
                if self.on_tick is not None and time.monotonic() >= next_tick:
                    next_tick = time.monotonic() + 0.1
                    self.on_tick(self.state)
                self._cond.wait(0.1)

    def wait_time(self, t_s: float, timeout_s: float | None = None) -> float:
        """Wait until the vehicle clock reaches ``t_s``; return it."""
        limit = timeout_s if timeout_s is not None else max(0.0, t_s - (self.state.time_s or 0.0)) + 5.0
        return self.wait_until(lambda s: s.time_s is not None and s.time_s >= t_s and s.time_s, limit,
                               f"vehicle time {t_s:g} s")

    def wait_for(self, seconds: float) -> float:
        """Let ``seconds`` of vehicle time pass."""
        with self._cond:
            now = self.state.time_s or 0.0
        return self.wait_time(now + seconds, seconds + 5.0)

    def wait_heartbeat(self, timeout_s: float = 5.0) -> None:
        """Wait for the next autopilot heartbeat (vehicle time)."""
        count = self.state.heartbeats
        self.wait_until(lambda s: s.heartbeats > count, timeout_s, "heartbeat")

    def wait_ready(self, timeout_s: float = 30.0) -> None:
        """Wait until home is set and the pre-arm checks pass (SYS_STATUS PREARM_CHECK)."""
        self.wait_until(lambda s: s.home_ned_m is not None and s.prearm_ok, timeout_s, "ready to arm",
                        lambda s: f"home {'set' if s.home_ned_m else 'not set'}, pre-arm "
                                  f"{'ok' if s.prearm_ok else 'failing'}")

    def wait_mode(self, mode: str, timeout_s: float = 10.0) -> None:
        """Wait for ``mode`` (a key of :data:`MODES`) in the heartbeat."""
        if mode not in MODES:
            raise ValueError(f"unknown mode {mode!r}; known: {', '.join(MODES)}")
        self.wait_until(lambda s: s.mode == mode, timeout_s, f"mode {mode}", lambda s: f"mode {s.mode}")

    def wait_armed(self, timeout_s: float = 5.0) -> None:
        """Wait until the heartbeat says armed."""
        self.wait_until(lambda s: s.armed, timeout_s, "armed")

    def wait_disarmed(self, timeout_s: float = 30.0) -> None:
        """Wait until the heartbeat says disarmed."""
        self.wait_until(lambda s: s.heartbeats and not s.armed, timeout_s, "disarmed", lambda s: f"mode {s.mode}")

    def wait_landed(self, timeout_s: float = 60.0) -> None:
        """Wait until EXTENDED_SYS_STATE reports the vehicle on the ground."""
        self.wait_until(lambda s: s.landed, timeout_s, "landed",
                        lambda s: f"landed state {s.landed_state}, altitude {s.relative_alt_m}")

    def wait_altitude(self, altitude_m: float, tolerance_m: float = 0.1, timeout_s: float = 30.0,
                      hold_s: float = 0.0) -> float:
        """Wait until the altitude above home is within ``tolerance_m`` of ``altitude_m``.

        Parameters
        ----------
        altitude_m, tolerance_m : float
            Target and tolerance (GLOBAL_POSITION_INT.relative_alt, the estimate).
        timeout_s : float
            Vehicle-time limit.
        hold_s : float
            It must stay within the tolerance this long (vehicle time).

        Returns
        -------
        float
            The altitude reached.
        """
        since: list[float] = []

        def inside(s: VehicleState):
            alt = s.relative_alt_m
            if alt is None or abs(alt - altitude_m) > tolerance_m:
                since.clear()
                return None
            if not since:
                since.append(s.time_s or 0.0)
            return (s.time_s or 0.0) - since[0] >= hold_s and alt

        return self.wait_until(inside, timeout_s, f"altitude {altitude_m:g} ± {tolerance_m:g} m",
                               lambda s: f"altitude {s.relative_alt_m}")

    def left_mission(self, state: VehicleState) -> str | None:
        """Why the vehicle is no longer flying its mission (mode and the latest warning), else None."""
        if state.mode in ("mission", None) and state.armed:
            return None
        if state.reached and state.mission_total and max(state.reached) >= state.mission_total - 1:
            return None
        warnings = [text for _, severity, text in state.texts[-10:] if severity <= mavlink.MAV_SEVERITY_WARNING]
        why = f"; last warning: {warnings[-1]}" if warnings else ""
        return f"the vehicle left the mission (mode {state.mode}, {'armed' if state.armed else 'disarmed'}){why}"

    def wait_mission_item(self, seq: int, timeout_s: float = 60.0, in_mission: bool = True) -> float:
        """Wait for MISSION_ITEM_REACHED of item ``seq``; return the vehicle time it came.

        With ``in_mission``, give up (:class:`FlightAborted`) as soon as the vehicle leaves
        the mission (a failsafe, another ground station).
        """
        return self.wait_until(lambda s: s.reached.get(seq), timeout_s, f"mission item {seq} reached",
                               lambda s: f"current item {s.mission_seq}, mode {s.mode}",
                               abort=self.left_mission if in_mission else None)

    def wait_mission_current(self, seq: int, timeout_s: float = 30.0, in_mission: bool = True) -> float:
        """Wait until MISSION_CURRENT reports item ``seq`` (or a later one) as current; return the
        vehicle time item ``seq`` became current."""
        return self.wait_until(lambda s: s.seq_started.get(seq) if s.mission_seq is not None and s.mission_seq >= seq
                               else None, timeout_s, f"mission item {seq} current",
                               lambda s: f"current item {s.mission_seq}",
                               abort=self.left_mission if in_mission else None)

    def wait_mission_complete(self, timeout_s: float = 60.0) -> None:
        """Wait for MISSION_CURRENT's mission_state COMPLETE."""
        self.wait_until(lambda s: s.mission_state == mavlink.MISSION_STATE_COMPLETE, timeout_s, "mission complete",
                        lambda s: f"current item {s.mission_seq}, mode {s.mode}")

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

    def command_long(self, command: int, *params: float, retry_s: float = 1.0, retries: int = 3) -> int:
        """Send COMMAND_LONG, retrying until its COMMAND_ACK; return the MAV_RESULT.

        Retries carry an increasing ``confirmation``; IN_PROGRESS acks are waited through.

        Raises
        ------
        CommandFailed
            If the result is not ACCEPTED (with the vehicle's STATUSTEXT reason), or no ack
            came after the retries.
        """
        p = [float(v) for v in params] + [0.0] * (7 - len(params))
        if len(p) != 7:
            raise ValueError("COMMAND_LONG takes at most 7 parameters")
        name = _enum_name("MAV_CMD", command)
        texts_before = len(self.state.texts)

        def send(attempt: int) -> None:
            self.send(mavlink.MAVLink_command_long_message(self.target_system, self.target_component, command,
                                                           min(attempt, 255), *p))

        def match(m) -> bool:
            return m.get_type() == "COMMAND_ACK" and m.command == command and self._from_target(m) and self._for_us(m)

        with self._subscribe(match) as box:
            ack = self._exchange(send, box, lambda m: m.result != mavlink.MAV_RESULT_IN_PROGRESS, name, retry_s,
                                 retries)
        if ack is None:
            raise CommandFailed(f"{name}: no COMMAND_ACK after {retries + 1} tries", command, None)
        if ack.result != mavlink.MAV_RESULT_ACCEPTED:
            reason = self._reason(texts_before)
            raise CommandFailed(f"{name} refused: {_enum_name('MAV_RESULT', ack.result)}"
                                f"{': ' + reason if reason else ''}", command, int(ack.result))
        return int(ack.result)

    # ------------------------------------------------------------------ commands
    def arm(self, force: bool = False) -> None:
        """Arm (``force``: skip the pre-arm checks)."""
        self.command_long(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1.0, FORCE_MAGIC if force else 0.0)

    def disarm(self, force: bool = False) -> None:
        """Disarm (``force``: also in flight)."""
        self.command_long(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0.0, FORCE_MAGIC if force else 0.0)

    def takeoff(self, altitude_m: float = math.nan) -> None:
        """Take off to ``altitude_m`` above home (NaN: the MIS_TAKEOFF_ALT parameter)."""
        self.command_long(mavlink.MAV_CMD_NAV_TAKEOFF, 0.0, 0.0, 0.0, math.nan, math.nan, math.nan, altitude_m)

    def land(self) -> None:
        """Land here."""
        self.command_long(mavlink.MAV_CMD_NAV_LAND, 0.0, 0.0, 0.0, math.nan, math.nan, math.nan, math.nan)

    def return_to_launch(self) -> None:
        """Return to launch: climb to RTL_RETURN_ALT, fly home, land."""
        self.command_long(mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH)

    def set_mode(self, mode: str) -> None:
        """Select ``mode`` (a key of :data:`MODES`) with MAV_CMD_DO_SET_MODE."""
        if mode not in MODES:
            raise ValueError(f"unknown mode {mode!r}; known: {', '.join(MODES)}")
        main, sub = MODES[mode]
        self.command_long(mavlink.MAV_CMD_DO_SET_MODE, float(mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), float(main),
                          float(sub))

    def hold(self) -> None:
        """Hold position (AUTO.LOITER)."""
        self.set_mode("hold")

    def set_message_rate(self, message: str | int, rate_hz: float) -> None:
        """Stream ``message`` (name or id) at ``rate_hz`` of vehicle time (0: off) with SET_MESSAGE_INTERVAL."""
        msg_id = message if isinstance(message, int) else getattr(mavlink, f"MAVLINK_MSG_ID_{message}")
        interval = -1.0 if rate_hz <= 0.0 else 1e6 / rate_hz
        self.command_long(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, float(msg_id), interval)

    def start_mission(self, first: int = 0) -> None:
        """MAV_CMD_MISSION_START from item ``first`` (forgets the items reached before)."""
        with self._cond:
            self.state.reached.clear()
            self.state.seq_started = {k: v for k, v in self.state.seq_started.items() if k == first}
        self.command_long(mavlink.MAV_CMD_MISSION_START, float(first), 0.0)

    # ------------------------------------------------------------------ parameters
    @staticmethod
    def _decode_param(msg) -> float | int:
        fmt = _PARAM_INT_FORMATS.get(msg.param_type)
        if fmt is None:
            return float(msg.param_value)
        raw = struct.pack("<f", msg.param_value)
        return struct.unpack(fmt, raw[:struct.calcsize(fmt)])[0]

    @staticmethod
    def _encode_param(value: float, param_type: int) -> float:
        fmt = _PARAM_INT_FORMATS.get(param_type)
        if fmt is None:
            return float(value)
        if float(value) != int(value):
            raise ParamError(f"an integer parameter cannot take {value!r}")
        raw = struct.pack(fmt, int(value)).ljust(4, b"\x00")
        return struct.unpack("<f", raw)[0]

    def _param_exchange(self, name: str, send: Callable[[int], None], retry_s: float, retries: int):
        def match(m) -> bool:
            if not self._from_target(m):
                return False
            if m.get_type() == "PARAM_VALUE":
                return m.param_id == name
            return m.get_type() == "PARAM_ERROR" and m.param_id == name and self._for_us(m)

        with self._subscribe(match) as box:
            return self._exchange(send, box, lambda m: True, f"parameter {name}", retry_s, retries)

    def get_param(self, name: str, retry_s: float = 1.0, retries: int = 3) -> float | int:
        """Read parameter ``name`` (bytewise-encoded integers decoded).

        Raises
        ------
        ParamError
            Unknown to the vehicle, or no answer.
        """
        if len(name) > 16:
            raise ParamError(f"parameter names have at most 16 characters: {name!r}")

        def send(attempt: int) -> None:
            self.send(mavlink.MAVLink_param_request_read_message(self.target_system, self.target_component,
                                                                 name.encode("ascii"), -1))

        reply = self._param_exchange(name, send, retry_s, retries)
        if reply is None:
            raise ParamError(f"parameter {name}: no answer from the vehicle")
        if reply.get_type() == "PARAM_ERROR":
            raise ParamError(f"parameter {name}: {_enum_name('MAV_PARAM_ERROR', reply.error)}")
        self._param_types[name] = int(reply.param_type)
        return self._decode_param(reply)

    def set_param(self, name: str, value: float, retry_s: float = 1.0, retries: int = 3) -> float | int:
        """Set parameter ``name`` and confirm the vehicle's PARAM_VALUE; return the new value.

        Raises
        ------
        ParamError
            Unknown, refused (out of range, wrong type: with the vehicle's reason), or not confirmed.
        """
        if name not in self._param_types:
            self.get_param(name, retry_s, retries)
        ptype = self._param_types[name]
        wire = self._encode_param(value, ptype)
        texts_before = len(self.state.texts)

        def send(attempt: int) -> None:
            self.send(mavlink.MAVLink_param_set_message(self.target_system, self.target_component, name.encode("ascii"),
                                                        wire, ptype))

        reply = self._param_exchange(name, send, retry_s, retries)
        if reply is None:
            raise ParamError(f"parameter {name}: PARAM_SET not confirmed by the vehicle")
        if reply.get_type() == "PARAM_ERROR":
            reason = self._reason(texts_before)
            raise ParamError(f"parameter {name} = {value!r} refused: {_enum_name('MAV_PARAM_ERROR', reply.error)}"
                             f"{': ' + reason if reason else ''}")
        got = self._decode_param(reply)
        if not math.isclose(float(got), float(value), rel_tol=1e-6, abs_tol=1e-9):
            reason = self._reason(texts_before)
            raise ParamError(f"parameter {name} = {value!r} refused (still {got!r}){': ' + reason if reason else ''}")
        return got

    def set_params(self, values: Mapping[str, float]) -> None:
        """:meth:`set_param` each entry, in order."""
        for name, value in values.items():
            self.set_param(name, value)

    # ------------------------------------------------------------------ missions
    def _mission_reply(self, types: Iterable[str]) -> Callable[[Any], bool]:
        wanted = set(types)
        return lambda m: m.get_type() in wanted and self._from_target(m) and self._for_us(m)

    def upload_mission(self, items: Sequence[MissionItem], mission_type: int = mavlink.MAV_MISSION_TYPE_MISSION,
                       retry_s: float = 2.0, retries: int = 5) -> None:
        """Upload ``items`` (replacing the vehicle's mission) with the MISSION_INT protocol.

        Raises
        ------
        MissionTransferError
            On a NACK (with its MAV_MISSION_RESULT and the vehicle's reason) or a timeout.
        """
        items = list(items)
        for k, item in enumerate(items):
            if item.seq != k:
                raise MissionTransferError(f"item {k} has sequence number {item.seq}: items must be numbered 0..n-1")
        count = len(items)
        texts_before = len(self.state.texts)
        pending = [mavlink.MAVLink_mission_count_message(self.target_system, self.target_component, count,
                                                         mission_type)]
        requested: set[int] = set()

        def send(attempt: int) -> None:
            self.send(pending[0])

        def accept(m) -> bool:
            return getattr(m, "mission_type", 0) == mission_type

        match = self._mission_reply(("MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_ACK"))
        with self._subscribe(match) as box:
            while True:
                reply = self._exchange(send, box, accept, "mission upload", retry_s, retries)
                if reply is None:
                    raise MissionTransferError(f"mission upload of {count} items: the vehicle stopped answering "
                                               f"({len(requested)} items requested)")
                if reply.get_type() == "MISSION_ACK":
                    if reply.type == mavlink.MAV_MISSION_ACCEPTED:
                        log.info("mission of %d items uploaded", count)
                        return
                    reason = self._reason(texts_before)
                    raise MissionTransferError(f"mission upload refused: "
                                               f"{_enum_name('MAV_MISSION_RESULT', reply.type)}"
                                               f"{': ' + reason if reason else ''}", int(reply.type))
                seq = int(reply.seq)
                if not 0 <= seq < count:
                    raise MissionTransferError(f"mission upload: the vehicle asked for item {seq} of {count}")
                requested.add(seq)
                msg = items[seq].to_message(self.target_system, self.target_component, bool(items[seq].current))
                msg.mission_type = mission_type
                pending[0] = msg

    def download_mission(self, mission_type: int = mavlink.MAV_MISSION_TYPE_MISSION, retry_s: float = 2.0,
                         retries: int = 5) -> list[MissionItem]:
        """Download the vehicle's mission.

        Raises
        ------
        MissionTransferError
            On a NACK or a timeout.
        """
        def of_type(m) -> bool:
            return getattr(m, "mission_type", 0) == mission_type

        def send_list(attempt: int) -> None:
            self.send(mavlink.MAVLink_mission_request_list_message(self.target_system, self.target_component,
                                                                   mission_type))

        with self._subscribe(self._mission_reply(("MISSION_COUNT", "MISSION_ITEM_INT", "MISSION_ACK"))) as box:
            reply = self._exchange(send_list, box, lambda m: m.get_type() != "MISSION_ITEM_INT" and of_type(m),
                                   "mission download", retry_s, retries)
            if reply is None:
                raise MissionTransferError("mission download: no MISSION_COUNT from the vehicle")
            if reply.get_type() == "MISSION_ACK":
                raise MissionTransferError(f"mission download refused: "
                                           f"{_enum_name('MAV_MISSION_RESULT', reply.type)}", int(reply.type))
            count = int(reply.count)
            items = []
            for seq in range(count):
                def send_request(attempt: int, seq=seq) -> None:
                    self.send(mavlink.MAVLink_mission_request_int_message(self.target_system, self.target_component,
                                                                          seq, mission_type))

                def accept(m, seq=seq) -> bool:
                    return of_type(m) and (m.get_type() == "MISSION_ACK"
                                           or (m.get_type() == "MISSION_ITEM_INT" and m.seq == seq))

                item = self._exchange(send_request, box, accept, f"mission item {seq}", retry_s, retries)
                if item is None:
                    raise MissionTransferError(f"mission download: no item {seq} of {count}")
                if item.get_type() == "MISSION_ACK":
                    raise MissionTransferError(f"mission download aborted by the vehicle at item {seq}: "
                                               f"{_enum_name('MAV_MISSION_RESULT', item.type)}", int(item.type))
                items.append(MissionItem.from_message(item))
        self.send(mavlink.MAVLink_mission_ack_message(self.target_system, self.target_component,
                                                      mavlink.MAV_MISSION_ACCEPTED, mission_type))
        return items

    def clear_mission(self, mission_type: int = mavlink.MAV_MISSION_TYPE_MISSION, retry_s: float = 2.0,
                      retries: int = 3) -> None:
        """MISSION_CLEAR_ALL.

        Raises
        ------
        MissionTransferError
            On a NACK or a timeout.
        """
        def send(attempt: int) -> None:
            self.send(mavlink.MAVLink_mission_clear_all_message(self.target_system, self.target_component,
                                                                mission_type))

        with self._subscribe(self._mission_reply(("MISSION_ACK",))) as box:
            reply = self._exchange(send, box, lambda m: getattr(m, "mission_type", 0) == mission_type,
                                   "mission clear", retry_s, retries)
        if reply is None:
            raise MissionTransferError("mission clear: no MISSION_ACK from the vehicle")
        if reply.type != mavlink.MAV_MISSION_ACCEPTED:
            raise MissionTransferError(f"mission clear refused: {_enum_name('MAV_MISSION_RESULT', reply.type)}",
                                       int(reply.type))

    # ------------------------------------------------------------------ snapshot
    def snapshot(self) -> VehicleState:
        """A copy of the current state (safe to keep)."""
        with self._cond:
            s = self.state
            return dataclasses.replace(s, reached=dict(s.reached), seq_started=dict(s.seq_started),
                                       texts=list(s.texts))
