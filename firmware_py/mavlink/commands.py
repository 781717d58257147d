"""COMMAND_LONG and COMMAND_INT: every command is acked to its sender.

The handlers call the commander's requests and turn each :class:`Result` into a
MAV_RESULT (a refusal also goes out as STATUSTEXT with the reason). Unknown commands get
MAV_RESULT_UNSUPPORTED, which ends a QGroundControl request at once.

Retries: a client re-sends a command whose ACK it did not get (MAVSDK: 3 retries 0.5 s
apart; COMMAND_LONG counts them in ``confirmation``). A retry of the command last
executed for that sender (same command and parameters; COMMAND_LONG with
``confirmation > 0``, COMMAND_INT within 1.5 s) is answered with the cached result
without executing it again, and every handler is idempotent besides (arming an armed
vehicle, selecting the current mode: ACCEPTED, nothing done).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

from firmware_py.commander import Mode, Result
from firmware_py.interface.geodesy import geodetic_to_ned

from .dialect import FORCE_MAGIC, mavlink
from .modes import MODES, decode_custom_mode, decode_standard_mode

__all__ = ["CommandService", "FORCE_MAGIC"]

log = logging.getLogger(__name__)

_RETRY_WINDOW_S = 1.5
_INT32_MAX = 2**31 - 1
_CONFIRMATION_WINDOW_S = 5.0
_ACCEPTED = mavlink.MAV_RESULT_ACCEPTED
_DENIED = mavlink.MAV_RESULT_DENIED
_UNSUPPORTED = mavlink.MAV_RESULT_UNSUPPORTED
_TEMP = mavlink.MAV_RESULT_TEMPORARILY_REJECTED
#: Commands answered afresh every time (they only ask for data).
_ALWAYS_RUN = {
    mavlink.MAV_CMD_REQUEST_MESSAGE,
    mavlink.MAV_CMD_SET_MESSAGE_INTERVAL,
    mavlink.MAV_CMD_GET_MESSAGE_INTERVAL,
    mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES,
    mavlink.MAV_CMD_GET_HOME_POSITION,
}
_GLOBAL_AMSL = (mavlink.MAV_FRAME_GLOBAL, mavlink.MAV_FRAME_GLOBAL_INT)
_GLOBAL_REL = (mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT)


@dataclass
class Command:
    """A command with its parameters normalised (x/y as degrees for COMMAND_INT)."""

    command: int
    params: tuple  # param1..param7 (param5/6 in degrees or NaN, param7 altitude)
    frame: int | None  # COMMAND_INT frame, None for COMMAND_LONG
    sysid: int
    compid: int
    link: object
    addr: tuple

    def p(self, i: int) -> float:
        """Parameter ``i`` (1-based)."""
        return self.params[i - 1]


class CommandService:
    """Dispatches commands to handlers and acks them.

    Parameters
    ----------
    service : GcsService
    """

    def __init__(self, service) -> None:
        self.service = service
        self._last: dict[tuple, tuple] = {}
        self.counts: dict[int, int] = {}
        self.on_reboot = None
        self.reboot_request: str | None = None
        self._handlers = {
            mavlink.MAV_CMD_COMPONENT_ARM_DISARM: self._arm_disarm,
            mavlink.MAV_CMD_NAV_TAKEOFF: self._takeoff,
            mavlink.MAV_CMD_NAV_LAND: self._land,
            mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH: self._rtl,
            mavlink.MAV_CMD_NAV_LOITER_UNLIM: lambda c: self._mode(MODES[2]),
            mavlink.MAV_CMD_DO_SET_MODE: self._set_mode,
            mavlink.MAV_CMD_DO_SET_STANDARD_MODE: self._set_standard_mode,
            mavlink.MAV_CMD_MISSION_START: self._mission_start,
            mavlink.MAV_CMD_DO_SET_MISSION_CURRENT: self._set_mission_current,
            mavlink.MAV_CMD_DO_PAUSE_CONTINUE: self._pause_continue,
            mavlink.MAV_CMD_DO_REPOSITION: self._reposition,
            mavlink.MAV_CMD_DO_CHANGE_SPEED: self._change_speed,
            mavlink.MAV_CMD_DO_SET_HOME: self._set_home,
            mavlink.MAV_CMD_REQUEST_MESSAGE: self._request_message,
            mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: self._request_capabilities,
            mavlink.MAV_CMD_SET_MESSAGE_INTERVAL: self._set_interval,
            mavlink.MAV_CMD_GET_MESSAGE_INTERVAL: self._get_interval,
            mavlink.MAV_CMD_GET_HOME_POSITION: lambda c: self._request_message_id(c, mavlink.MAVLINK_MSG_ID_HOME_POSITION),
            mavlink.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN: self._reboot,
            mavlink.MAV_CMD_INJECT_FAILURE: self._inject_failure,
        }

    @property
    def commander(self):
        return self.service.autopilot.commander

    # ------------------------------------------------------------------ entry
    def handle(self, link, addr, msg, now_wall_s: float) -> None:
        """Execute (or recognise as a retry) and ack one COMMAND_LONG or COMMAND_INT."""
        is_int = msg.get_type() == "COMMAND_INT"
        if is_int:
            if msg.frame == mavlink.MAV_FRAME_LOCAL_NED:
                lat, lon = msg.x * 1e-4, msg.y * 1e-4
            elif _INT32_MAX in (msg.x, msg.y) or (msg.x == 0 and msg.y == 0):
                lat = lon = math.nan
            else:
                lat, lon = msg.x * 1e-7, msg.y * 1e-7
            params = (msg.param1, msg.param2, msg.param3, msg.param4, lat, lon, msg.z)
            frame = msg.frame
        else:
            params = (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7)
            frame = None
        cmd = Command(msg.command, params, frame, msg.get_srcSystem(), msg.get_srcComponent(), link, addr)
        key = (link.name, addr, cmd.sysid, cmd.compid, cmd.command)
        signature = (frame, tuple(_hashable(v) for v in params))
        cached = self._last.get(key)
        if cmd.command not in _ALWAYS_RUN and cached is not None and cached[0] == signature:
            window = _CONFIRMATION_WINDOW_S if not is_int else _RETRY_WINDOW_S
            is_retry = (msg.confirmation > 0) if not is_int else True
            if is_retry and now_wall_s - cached[2] <= window:
                self._ack(cmd, cached[1])
                return
        self.counts[cmd.command] = self.counts.get(cmd.command, 0) + 1
        handler = self._handlers.get(cmd.command)
        if handler is None:
            result = _UNSUPPORTED
        else:
            try:
                result = handler(cmd)
            except Exception:  # a handler bug is a FAILED ack, not a dead autopilot
                log.exception("command %d failed", cmd.command)
                result = mavlink.MAV_RESULT_FAILED
        if isinstance(result, tuple):
            result, after = result
        else:
            after = None
        if len(self._last) > 256:
            self._last.clear()
        self._last[key] = (signature, result, now_wall_s)
        self._ack(cmd, result)
        if after is not None:
            after()

    def _ack(self, cmd: Command, result: int) -> None:
        cmd.link.send(mavlink.MAVLink_command_ack_message(cmd.command, result, 0, 0, cmd.sysid, cmd.compid), cmd.addr)

    def _result(self, outcome: Result, cmd: Command | None = None) -> int:
        if outcome:
            return _ACCEPTED
        self.service.statustext(mavlink.MAV_SEVERITY_WARNING, outcome.reason,
                                link=cmd.link if cmd else None, addr=cmd.addr if cmd else None)
        return _DENIED

    # ------------------------------------------------------------------ flight
    def _arm_disarm(self, cmd: Command):
        force = cmd.p(2) == FORCE_MAGIC
        if cmd.p(1) == 1.0:
            return self._result(self.commander.arm(force=force), cmd)
        if cmd.p(1) == 0.0:
            return self._result(self.commander.disarm(force=force), cmd)
        return _DENIED

    def _relative_altitude(self, cmd: Command, value: float) -> float:
        """An altitude parameter as height above home (COMMAND_INT frames honoured)."""
        if math.isnan(value) or cmd.frame is None or cmd.frame in _GLOBAL_REL:
            return value
        home = self.commander.home_ned_m or self.commander.point.position
        if cmd.frame in _GLOBAL_AMSL:
            return value - (self.service.autopilot.home.alt_m - home[2])
        if cmd.frame == mavlink.MAV_FRAME_LOCAL_NED:
            return home[2] - value
        return math.nan

    def _takeoff(self, cmd: Command):
        c = self.commander
        if c.mode is Mode.TAKEOFF:
            return _ACCEPTED
        altitude = self._relative_altitude(cmd, cmd.p(7))
        ceiling = float(c.params["GF_MAX_VER_DIST"])
        if not math.isnan(altitude) and ceiling > 0.0 and altitude > ceiling:
            return self._result(Result(False, f"take-off altitude {altitude:g} m above the geofence "
                                              f"ceiling {ceiling:g} m"), cmd)
        return self._result(c.takeoff(None if math.isnan(altitude) else altitude), cmd)

    def _land(self, cmd: Command):
        if self.commander.mode is Mode.LAND:
            return _ACCEPTED
        return self._result(self.commander.land(), cmd)

    def _rtl(self, cmd: Command):
        if self.commander.mode is Mode.RETURN:
            return _ACCEPTED
        return self._result(self.commander.return_to_launch(), cmd)

    def mode_request(self, info) -> Result:
        """Enter a mode of :data:`MODES` (the current one: accepted, nothing done)."""
        c = self.commander
        name = info.name
        if name == "Ready":
            return Result(c.mode in (Mode.DISARMED, Mode.IDLE), "the vehicle enters Ready by itself")
        target = {"Takeoff": Mode.TAKEOFF, "Hold": Mode.HOLD, "Mission": Mode.MISSION, "Return": Mode.RETURN,
                  "Land": Mode.LAND, "Offboard": Mode.OFFBOARD}[name]
        if c.mode is target:
            return Result(True)
        if target is Mode.TAKEOFF:
            return c.takeoff(None)
        if target is Mode.HOLD:
            return c.hold()
        if target is Mode.MISSION:
            return self.service.missions.start()
        if target is Mode.RETURN:
            return c.return_to_launch()
        if target is Mode.LAND:
            return c.land()
        return c.start_offboard()

    def _mode(self, info, cmd: Command | None = None):
        if info is None:
            return _DENIED
        return self._result(self.mode_request(info), cmd)

    def _set_mode(self, cmd: Command):
        if not int(cmd.p(1)) & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            self.service.statustext(mavlink.MAV_SEVERITY_WARNING, "only custom (PX4-encoded) modes are supported",
                                    link=cmd.link, addr=cmd.addr)
            return _DENIED
        return self._mode(decode_custom_mode(cmd.p(2), cmd.p(3)), cmd)

    def _set_standard_mode(self, cmd: Command):
        return self._mode(decode_standard_mode(cmd.p(1)), cmd)

    def _mission_start(self, cmd: Command):
        first = cmd.p(1)
        first_item = int(first) if math.isfinite(first) and first >= 0 and int(first) == first else None
        if first_item is not None and not 0 <= first_item < max(len(self.service.missions.items), 1):
            return _DENIED
        if self.commander.mode is Mode.MISSION and first_item in (None, self.service.missions.current_seq()):
            return _ACCEPTED
        return self._result(self.service.missions.start(first_item), cmd)

    def _set_mission_current(self, cmd: Command):
        missions = self.service.missions
        seq = cmd.p(1)
        if cmd.p(2) == 1.0:
            missions.current = 0
            missions.send_current(force=True)
            return _ACCEPTED
        if seq == -1.0:
            return _ACCEPTED
        if not math.isfinite(seq) or int(seq) != seq or not missions.set_current(int(seq)):
            return _DENIED
        return _ACCEPTED

    def _pause_continue(self, cmd: Command):
        if cmd.p(1) == 0.0:
            return self._mode(MODES[2], cmd)
        if cmd.p(1) == 1.0:
            return self._mode(MODES[3], cmd)
        return _DENIED

    def _reposition(self, cmd: Command):
        c = self.commander
        if not c.flying:
            return self._result(Result(False, "reposition denied: not flying"), cmd)
        here = c.point
        lat, lon, alt = cmd.p(5), cmd.p(6), cmd.p(7)
        origin = self.service.autopilot.home
        if cmd.frame == mavlink.MAV_FRAME_LOCAL_NED:
            north, east = (here.position[0], here.position[1]) if math.isnan(lat) else (lat, lon)
        elif math.isnan(lat) or math.isnan(lon):
            north, east = here.position[0], here.position[1]
        else:
            if abs(lat) > 90.0 or abs(lon) > 180.0:
                return _DENIED
            north, east, _ = geodetic_to_ned(origin, lat, lon, origin.alt_m)
        if math.isnan(alt):
            down = here.position[2]
        elif cmd.frame in _GLOBAL_REL:
            home = c.home_ned_m or here.position
            down = home[2] - alt
        elif cmd.frame == mavlink.MAV_FRAME_LOCAL_NED:
            down = alt
        else:
            down = origin.alt_m - alt
        target = (north, east, down)
        if not all(math.isfinite(v) for v in target):
            return _DENIED
        reason = self.service.outside_fence(target)
        if reason:
            return self._result(Result(False, f"reposition denied: {reason}"), cmd)
        speed = cmd.p(1) if math.isfinite(cmd.p(1)) and cmd.p(1) > 0.0 else self.cruise_speed()
        yaw = here.yaw if math.isnan(cmd.p(4)) else math.radians(cmd.p(4))
        return self._result(c.reposition(target, yaw, min(speed, 10.0)), cmd)

    def cruise_speed(self) -> float:
        """The horizontal speed of guided moves: the DO_CHANGE_SPEED override or MPC_XY_CRUISE."""
        override = self.service.missions.speed_override
        return override if override is not None else float(self.commander.params["MPC_XY_CRUISE"])

    def _change_speed(self, cmd: Command):
        kind, speed = cmd.p(1), cmd.p(2)
        if kind not in (0.0, 1.0):
            return _UNSUPPORTED
        if speed == -1.0:
            return _ACCEPTED
        if speed == -2.0:
            self.service.missions.speed_override = None
            return _ACCEPTED
        if not (math.isfinite(speed) and 0.05 <= speed <= 10.0):
            return _DENIED
        self.service.missions.speed_override = float(speed)
        return _ACCEPTED

    def _set_home(self, cmd: Command):
        c = self.commander
        est = self.service.autopilot.estimate
        if cmd.p(1) == 1.0:
            if est is None:
                return _TEMP
            outcome = c.set_home(est.position_ned_m, manual=False)
        else:
            lat, lon, alt = cmd.p(5), cmd.p(6), cmd.p(7)
            if cmd.frame == mavlink.MAV_FRAME_LOCAL_NED:
                ned = (lat, lon, alt)
            elif not (math.isfinite(lat) and math.isfinite(lon) and math.isfinite(alt)) or abs(lat) > 90 or abs(lon) > 180:
                return _DENIED
            else:
                origin = self.service.autopilot.home
                if cmd.frame in _GLOBAL_REL:
                    alt = alt + (origin.alt_m - (c.home_ned_m or c.point.position)[2])
                ned = geodetic_to_ned(origin, lat, lon, alt)
            if math.hypot(ned[0], ned[1]) > 10000.0:
                return _DENIED
            outcome = c.set_home(ned)
        result = self._result(outcome, cmd)
        if result == _ACCEPTED:
            self.service.home_changed()
        return result

    # ------------------------------------------------------------------ data requests
    def _request_message(self, cmd: Command):
        msg_id = cmd.p(1)
        if not math.isfinite(msg_id) or int(msg_id) != msg_id:
            return _DENIED
        return self._request_message_id(cmd, int(msg_id))

    def _request_message_id(self, cmd: Command, msg_id: int):
        svc = self.service
        if msg_id == mavlink.MAVLINK_MSG_ID_AVAILABLE_MODES:
            index = cmd.p(2)
            if not math.isfinite(index) or not 0 <= index <= len(MODES):
                return _DENIED
            which = range(1, len(MODES) + 1) if index == 0 else [int(index)]
            return _ACCEPTED, lambda: [cmd.link.send(svc.telemetry.available_mode(i), cmd.addr) for i in which]
        if msg_id == mavlink.MAVLINK_MSG_ID_HOME_POSITION and self.commander.home_ned_m is None:
            return _TEMP
        msg = svc.telemetry.build(msg_id)
        if msg is None:
            return _UNSUPPORTED
        return _ACCEPTED, lambda: cmd.link.send(msg, cmd.addr)

    def _request_capabilities(self, cmd: Command):
        if cmd.p(1) != 1.0:
            return _ACCEPTED
        return self._request_message_id(cmd, mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION)

    def _set_interval(self, cmd: Command):
        msg_id, interval = cmd.p(1), cmd.p(2)
        if not (math.isfinite(msg_id) and math.isfinite(interval)):
            return _DENIED
        if not self.service.telemetry.set_interval(cmd.link, int(msg_id), interval):
            return _UNSUPPORTED
        return _ACCEPTED

    def _get_interval(self, cmd: Command):
        if not math.isfinite(cmd.p(1)):
            return _DENIED
        msg_id = int(cmd.p(1))
        interval = self.service.telemetry.get_interval(cmd.link, msg_id)
        return _ACCEPTED, lambda: cmd.link.send(mavlink.MAVLink_message_interval_message(msg_id, interval), cmd.addr)

    def _inject_failure(self, cmd: Command):
        """MAV_CMD_INJECT_FAILURE with PX4's semantics (firmware_py.failure_injection); the reason goes out as
        STATUSTEXT whatever the result."""
        from firmware_py.interface.faults import FaultError, fault_from_command

        failures = getattr(self.service.autopilot, "failures", None)
        if failures is None:
            result, text = _UNSUPPORTED, "failure injection not available in this autopilot"
        else:
            try:
                fault = fault_from_command(cmd.p(1), cmd.p(2), cmd.p(3))
            except FaultError as exc:
                result, text = _UNSUPPORTED, f"injection refused: {exc}"
            else:
                result, text = failures.request(fault, self.service.vehicle_time_us * 1e-6)
        severity = mavlink.MAV_SEVERITY_WARNING if result == _ACCEPTED else mavlink.MAV_SEVERITY_ERROR
        self.service.statustext(severity, text, link=cmd.link if result != _ACCEPTED else None,
                                addr=cmd.addr if result != _ACCEPTED else None)
        return result

    def _reboot(self, cmd: Command):
        what = cmd.p(1)
        if what == 0.0 or math.isnan(what):
            return _ACCEPTED
        if what not in (1.0, 2.0):
            return _UNSUPPORTED
        if self.commander.armed:
            return self._result(Result(False, "reboot/shutdown denied: armed"), cmd)
        if self.on_reboot is None:
            return _UNSUPPORTED
        kind = "reboot" if what == 1.0 else "shutdown"
        self.reboot_request = kind
        self.service.statustext(mavlink.MAV_SEVERITY_NOTICE, f"{kind} requested")
        return _ACCEPTED, lambda: self.on_reboot(kind)


def _hashable(value: float):
    return "nan" if isinstance(value, float) and math.isnan(value) else value
