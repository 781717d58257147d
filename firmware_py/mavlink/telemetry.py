"""Telemetry: what each message reports, and the per-link stream schedule.

Streams are timed by *vehicle* time, so a log has evenly spaced samples at any speed-up;
HEARTBEAT alone is also sent every wall-clock second, because ground stations declare a
vehicle lost after 3-3.5 s of wall clock. Every link has its own rates, changed with
MAV_CMD_SET_MESSAGE_INTERVAL (``-1`` off, ``0`` default) and read with
MAV_CMD_GET_MESSAGE_INTERVAL; any message listed in :attr:`Telemetry.builders` can also be
requested once with MAV_CMD_REQUEST_MESSAGE.

The simulator's ground truth (HIL_STATE_QUATERNION, :data:`FORWARDED`) is not built here but
forwarded as the vehicle sends it, and only on a link that asked for it with
MAV_CMD_SET_MESSAGE_INTERVAL: nothing goes to a client that did not ask (PX4 sends no ground
truth on its links either); ``mmc-gcs``'s recorder asks for it.

ACTUATOR_OUTPUT_STATUS carries the paper's actuator variables (Figs. 7 and 9):
``actuator[0:4]`` = commanded Omega_1, Omega_2 (rad/s), chi, upsilon (m); ``[4:8]`` = the
same measured (ESC telemetry, servo feedback). SERVO_OUTPUT_RAW gives the commands as
PWM for generic displays: rotors 1000 + 1000 Omega / Omega_max, masses
1500 + 500 x / travel.
"""

from __future__ import annotations

import math
import time

from firmware_py.commander import Mode
from firmware_py.interface.framing import pymavlink_message
from firmware_py.interface.geodesy import ned_to_geodetic
from firmware_py.navigation.trajectory import Land

from .dialect import mavlink
from .link import wire_values
from .modes import MODES, custom_mode_of, mode_info

__all__ = ["Telemetry", "DEFAULT_RATES_HZ", "CAPABILITIES", "FLIGHT_SW_VERSION", "FORWARDED"]

M = mavlink
#: Default stream rates (Hz of vehicle time) on every link.
DEFAULT_RATES_HZ = {
    M.MAVLINK_MSG_ID_SYS_STATUS: 1.0,
    M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 1.0,
    M.MAVLINK_MSG_ID_ATTITUDE: 20.0,
    M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: 20.0,
    M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 10.0,
    M.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 10.0,
    M.MAVLINK_MSG_ID_GPS_RAW_INT: 5.0,
    M.MAVLINK_MSG_ID_VFR_HUD: 4.0,
    M.MAVLINK_MSG_ID_BATTERY_STATUS: 1.0,
    M.MAVLINK_MSG_ID_HOME_POSITION: 0.2,
    M.MAVLINK_MSG_ID_MISSION_CURRENT: 1.0,
    M.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED: 10.0,
    M.MAVLINK_MSG_ID_ACTUATOR_OUTPUT_STATUS: 20.0,
    M.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW: 5.0,
}
#: AUTOPILOT_VERSION.capabilities.
CAPABILITIES = (M.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | M.MAV_PROTOCOL_CAPABILITY_MISSION_INT
                | M.MAV_PROTOCOL_CAPABILITY_COMMAND_INT | M.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
                | M.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED)
#: flight_sw_version: 0.1.0, release (major << 24 | minor << 16 | patch << 8 | type 255).
FLIGHT_SW_VERSION = (0 << 24) | (1 << 16) | (0 << 8) | 255
_MIN_INTERVAL_US = 1000
#: Messages forwarded from the vehicle as they arrive (not built here), each on the links that asked.
FORWARDED = frozenset({M.MAVLINK_MSG_ID_HIL_STATE_QUATERNION})
_ZEROS24 = (0.0,) * 24
_UINT16_MAX = 65535

_SENSORS = (M.MAV_SYS_STATUS_SENSOR_3D_GYRO | M.MAV_SYS_STATUS_SENSOR_3D_ACCEL | M.MAV_SYS_STATUS_SENSOR_3D_MAG
            | M.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE | M.MAV_SYS_STATUS_AHRS)
#: SYS_STATUS bits a declared failure clears, by sensor or actuator (firmware_py.failure_detection).
_FAILURE_BITS = {
    "gyro": M.MAV_SYS_STATUS_SENSOR_3D_GYRO, "accel": M.MAV_SYS_STATUS_SENSOR_3D_ACCEL,
    "mag": M.MAV_SYS_STATUS_SENSOR_3D_MAG, "baro": M.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE,
    "gps": M.MAV_SYS_STATUS_SENSOR_GPS, "vio": M.MAV_SYS_STATUS_SENSOR_VISION_POSITION,
    "motor": M.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS,
    "servo": M.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS | M.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION,
}
_CONTROL = (M.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL | M.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
            | M.MAV_SYS_STATUS_SENSOR_YAW_POSITION | M.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
            | M.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL | M.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS)


def _clamp_int(value: float, low: int, high: int) -> int:
    if not -math.inf < value < math.inf:
        return low
    v = round(value)
    return low if v < low else (high if v > high else v)


#: The streams whose builder (a method of :class:`Telemetry`) gives the pymavlink constructor's
#: arguments, or None when the message is unavailable.
_ARGS_BUILDERS = {
    M.MAVLINK_MSG_ID_SYS_STATUS: "_sys_status_args",
    M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: "_extended_sys_state_args",
    M.MAVLINK_MSG_ID_GPS_RAW_INT: "_gps_raw_int_args",
    M.MAVLINK_MSG_ID_VFR_HUD: "_vfr_hud_args",
    M.MAVLINK_MSG_ID_BATTERY_STATUS: "_battery_status_args",
    M.MAVLINK_MSG_ID_HOME_POSITION: "_home_position_args",
    M.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW: "_servo_output_raw_args",
}
_ARG_ORDER: dict[int, tuple] = {}


def _message_of(msg_id: int, args: tuple | None):
    """The pymavlink message of its constructor's arguments (None: None)."""
    return None if args is None else M.mavlink_map[msg_id](*args)


def _wire_of(msg_id: int, args: tuple | None) -> tuple | None:
    """The wire values (:class:`firmware_py.interface.framing.Packer` order) of a message given as the
    arguments of its pymavlink constructor (omitted trailing extension fields: zeros)."""
    if args is None:
        return None
    order = _ARG_ORDER.get(msg_id)
    if order is None:
        cls = M.mavlink_map[msg_id]
        index = {name: k for k, name in enumerate(cls.fieldnames)}
        order = _ARG_ORDER[msg_id] = tuple((index[name], length)
                                           for name, length in zip(cls.ordered_fieldnames, cls.array_lengths))
    out = []
    n = len(args)
    for k, length in order:
        if length:
            out.extend(args[k] if k < n else (0,) * length)
        else:
            out.append(args[k] if k < n else 0)
    return tuple(out)


class Telemetry:
    """Builds telemetry messages from the autopilot's state and schedules the streams.

    Parameters
    ----------
    service : GcsService
    """

    def __init__(self, service) -> None:
        self.service = service
        self.streams: dict[str, dict[int, list]] = {}
        #: Per link, the forwarded messages it asked for: ``[interval_us, next due or None]``.
        self.forwarded: dict[str, dict[int, list]] = {}
        #: The forwarded messages some link asked for (one check per frame while none did).
        self.forwarding: frozenset[int] = frozenset()
        self._cache: dict[int, object] = {}
        self._wire: dict[int, tuple] = {}  # (wire values or None, message or None) of those built this poll
        self._last_t_us: int | None = None
        #: Earliest vehicle time any stream is due (-inf: unknown, scan the streams).
        self._next_due_us = -math.inf
        self.builders = {
            M.MAVLINK_MSG_ID_HEARTBEAT: self.heartbeat,
            M.MAVLINK_MSG_ID_ATTITUDE: self.attitude,
            M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: self.attitude_quaternion,
            M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: self.global_position_int,
            M.MAVLINK_MSG_ID_LOCAL_POSITION_NED: self.local_position_ned,
            M.MAVLINK_MSG_ID_MISSION_CURRENT: lambda: service.missions.current_message(),
            M.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED: self.position_target_local_ned,
            M.MAVLINK_MSG_ID_ACTUATOR_OUTPUT_STATUS: self.actuator_output_status,
            M.MAVLINK_MSG_ID_AUTOPILOT_VERSION: self.autopilot_version,
            M.MAVLINK_MSG_ID_CURRENT_MODE: self.current_mode,
            M.MAVLINK_MSG_ID_SYSTEM_TIME: self.system_time,
        }
        #: The streams, built straight as wire values (:class:`firmware_py.interface.framing.Packer` order): no
        #: pymavlink object on the way to a link.
        self.wire_builders = {
            M.MAVLINK_MSG_ID_ATTITUDE: self._attitude_wire,
            M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: self._attitude_quaternion_wire,
            M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: self._global_position_int_wire,
            M.MAVLINK_MSG_ID_LOCAL_POSITION_NED: self._local_position_ned_wire,
            M.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED: self._position_target_local_ned_wire,
            M.MAVLINK_MSG_ID_ACTUATOR_OUTPUT_STATUS: self._actuator_output_status_wire,
        }
        for msg_id, name in _ARGS_BUILDERS.items():  # built as constructor arguments, then reordered
            args = getattr(self, name)
            self.builders[msg_id] = lambda msg_id=msg_id, args=args: _message_of(msg_id, args())
            self.wire_builders[msg_id] = lambda msg_id=msg_id, args=args: _wire_of(msg_id, args())

    # ------------------------------------------------------------------ schedule
    def add_link(self, link) -> None:
        """Give ``link`` the default streams."""
        self.streams[link.name] = {mid: [int(round(1e6 / hz)), None] for mid, hz in DEFAULT_RATES_HZ.items()}
        self.forwarded[link.name] = {}
        self._next_due_us = -math.inf

    def set_interval(self, link, msg_id: int, interval_us: float) -> bool:
        """MAV_CMD_SET_MESSAGE_INTERVAL; False if the message is not available."""
        if msg_id in FORWARDED:  # its default is off
            table = self.forwarded[link.name]
            if interval_us > 0:
                table[msg_id] = [max(int(interval_us), _MIN_INTERVAL_US), None]
            else:
                table.pop(msg_id, None)
            self.forwarding = frozenset(mid for t in self.forwarded.values() for mid in t)
            return True
        if msg_id not in self.builders or msg_id in (M.MAVLINK_MSG_ID_HEARTBEAT, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION):
            return False
        table = self.streams[link.name]
        if interval_us == 0:
            hz = DEFAULT_RATES_HZ.get(msg_id)
            if hz is None:
                table.pop(msg_id, None)
            else:
                table[msg_id] = [int(round(1e6 / hz)), None]
        elif interval_us < 0:
            table.pop(msg_id, None)
        else:
            table[msg_id] = [max(int(interval_us), _MIN_INTERVAL_US), None]
        self._next_due_us = -math.inf
        return True

    def get_interval(self, link, msg_id: int) -> int:
        """MESSAGE_INTERVAL.interval_us: > 0 streaming, -1 off, 0 not available."""
        if msg_id in FORWARDED:
            entry = self.forwarded[link.name].get(msg_id)
            return entry[0] if entry else -1
        if msg_id not in self.builders:
            return 0
        if msg_id == M.MAVLINK_MSG_ID_HEARTBEAT:
            return 1_000_000
        entry = self.streams[link.name].get(msg_id)
        return entry[0] if entry else -1

    def forward_links(self, msg_id: int, t_us: int) -> list:
        """The links to forward a sample of ``msg_id`` taken at vehicle time ``t_us`` to: those that
        asked for it, each at most once per interval (on the interval's grid, as the streams)."""
        out = []
        for link in self.service.links:
            entry = self.forwarded[link.name].get(msg_id)
            if entry is None:
                continue
            period, due = entry
            if due is None or t_us >= due or t_us < due - period:  # due, new, or the vehicle restarted
                entry[1] = t_us - t_us % period + period
                out.append(link)
        return out

    def build(self, msg_id: int):
        """The message ``msg_id`` now (built once per poll), or None if unavailable."""
        if msg_id in self._cache:
            return self._cache[msg_id]
        builder = self.builders.get(msg_id)
        msg = builder() if builder is not None else None
        self._cache[msg_id] = msg
        return msg

    def poll(self, t_us: int | None) -> None:
        """Send what is due at vehicle time ``t_us`` on every link.

        Called every frame; returns at once while no stream is due (most frames).
        """
        if self._cache:
            self._cache.clear()
        if self._wire:
            self._wire.clear()
        if t_us is None:
            return
        if self._last_t_us is not None and t_us < self._last_t_us:  # the vehicle restarted
            for table in self.streams.values():
                for entry in table.values():
                    entry[1] = None
            self._next_due_us = -math.inf
        self._last_t_us = t_us
        if t_us < self._next_due_us:
            return
        next_due = math.inf
        for link in self.service.links:
            wires = []  # this link's due messages given as wire values, framed together
            for msg_id, entry in self.streams[link.name].items():
                due = entry[1]
                if due is not None and t_us < due:
                    if due < next_due:
                        next_due = due
                    continue
                # Due (or new: sent now): next on the following multiple of the interval, which
                # skips any missed while frames came late.
                period = entry[0]
                entry[1] = due = t_us - t_us % period + period
                if due < next_due:
                    next_due = due
                built = self._wire.get(msg_id)
                if built is None:
                    built = self._wire[msg_id] = self._frame_values(msg_id)
                wire, msg = built
                if wire is not None:
                    wires.append((msg_id, wire))
                elif msg is not None:
                    link.send_wires(wires)
                    wires = []
                    link.send(msg)
            link.send_wires(wires)
        self._next_due_us = next_due

    def _frame_values(self, msg_id: int) -> tuple:
        """``(wire values, message)`` of ``msg_id`` now: either may be None (both: unavailable)."""
        wire_builder = self.wire_builders.get(msg_id)
        if wire_builder is not None:
            return wire_builder(), None
        msg = self.build(msg_id)
        return (wire_values(msg) if msg is not None else None), msg

    # ------------------------------------------------------------------ state helpers
    @property
    def _ap(self):
        return self.service.autopilot

    def _time_boot_ms(self) -> int:
        return int(self.service.vehicle_time_us // 1000) & 0xFFFFFFFF

    def _home_ned(self):
        c = self._ap.commander
        return c.home_ned_m if c.home_ned_m is not None else None

    def landed_state(self) -> int:
        """MAV_LANDED_STATE of the vehicle."""
        c = self._ap.commander
        if c.mode in (Mode.DISARMED, Mode.IDLE) or c.landed:
            return M.MAV_LANDED_STATE_ON_GROUND
        if c.mode is Mode.TAKEOFF:
            return M.MAV_LANDED_STATE_TAKEOFF
        if c.mode is Mode.LAND or (c.mode in (Mode.MISSION, Mode.RETURN) and isinstance(c.reference, Land)):
            return M.MAV_LANDED_STATE_LANDING
        return M.MAV_LANDED_STATE_IN_AIR

    def sys_status(self):
        """SYS_STATUS: sensor presence and health, the pre-arm check bit, battery."""
        return self.builders[M.MAVLINK_MSG_ID_SYS_STATUS]()

    # ------------------------------------------------------------------ builders
    def heartbeat(self):
        """HEARTBEAT: MAV_TYPE_COAXIAL, MAV_AUTOPILOT_GENERIC, PX4-encoded custom mode."""
        c = self._ap.commander
        base = M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if c.armed:
            base |= M.MAV_MODE_FLAG_SAFETY_ARMED | M.MAV_MODE_FLAG_STABILIZE_ENABLED | M.MAV_MODE_FLAG_GUIDED_ENABLED
            if c.mode in (Mode.TAKEOFF, Mode.MISSION, Mode.RETURN, Mode.LAND):
                base |= M.MAV_MODE_FLAG_AUTO_ENABLED
        return M.MAVLink_heartbeat_message(M.MAV_TYPE_COAXIAL, M.MAV_AUTOPILOT_GENERIC, base, custom_mode_of(c.mode),
                                           self.service.system_status(), 3)

    def _sys_status_args(self):
        """SYS_STATUS: sensor presence and health, the pre-arm check bit, battery."""
        svc = self.service
        est = self._ap.estimate
        c = self._ap.commander
        present = _SENSORS | _CONTROL | M.MAV_SYS_STATUS_PREARM_CHECK | M.MAV_SYS_STATUS_SENSOR_BATTERY
        gps, pose = svc.position_sources()
        if gps:
            present |= M.MAV_SYS_STATUS_SENSOR_GPS
        if pose:
            present |= M.MAV_SYS_STATUS_SENSOR_VISION_POSITION
        params = self._ap.params
        if float(params["GF_MAX_HOR_DIST"]) > 0.0 or float(params["GF_MAX_VER_DIST"]) > 0.0:
            present |= M.MAV_SYS_STATUS_GEOFENCE
        enabled = present if c.armed else present & ~_CONTROL
        health = 0
        failsafes = svc.active_failsafes()
        if est is not None and est.healthy:
            health |= _SENSORS | _CONTROL
            if getattr(getattr(self._ap, "estimator", None), "baro_fault", False):
                health &= ~M.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE  # the height falls back to GNSS
            gps_ok, pose_ok = svc.position_sources(healthy=True)
            if gps_ok:
                health |= M.MAV_SYS_STATUS_SENSOR_GPS
            if pose_ok:
                health |= M.MAV_SYS_STATUS_SENSOR_VISION_POSITION
        if svc.prearm_ok():
            health |= M.MAV_SYS_STATUS_PREARM_CHECK
        if "geofence" not in failsafes:
            health |= M.MAV_SYS_STATUS_GEOFENCE
        if not any(f.startswith("battery") for f in failsafes):
            health |= M.MAV_SYS_STATUS_SENSOR_BATTERY
        failed = getattr(getattr(self._ap, "detector", None), "failed", None)
        if failed:  # the failure detector's verdicts (docs/faults.md)
            for name in failed:
                health &= ~_FAILURE_BITS.get(name.split("-")[0].rstrip("12"), 0)  # motor1-degraded: motor
        failures = getattr(self._ap, "failures", None)
        if failures is not None and failures.is_active("battery"):
            health &= ~M.MAV_SYS_STATUS_SENSOR_BATTERY
        bat = svc.battery.state
        rx = sum(link.counters.rx_datagrams for link in svc.links)
        bad = sum(link.counters.rx_bad + link.counters.rx_truncated + link.counters.rx_rejected_signing
                  for link in svc.links)
        return (
            present, enabled, health & present, 0, _clamp_int(bat.voltage_v * 1000.0, 0, _UINT16_MAX - 1),
            _clamp_int(bat.current_a * 100.0, -1, 32767), _clamp_int(bat.remaining * 100.0, 0, 100),
            _clamp_int(10000.0 * bad / rx, 0, 10000) if rx else 0, min(bad, _UINT16_MAX), 0, 0, 0, 0)

    def _extended_sys_state_args(self):
        """EXTENDED_SYS_STATE: the landed state (MAVSDK in_air, QGC flying)."""
        return (M.MAV_VTOL_STATE_UNDEFINED, self.landed_state())

    def attitude(self):
        """ATTITUDE (Euler angles, body rates)."""
        return self._message(M.MAVLINK_MSG_ID_ATTITUDE)

    def _message(self, msg_id: int):
        wire = self.wire_builders[msg_id]()
        return pymavlink_message(msg_id, wire) if wire is not None else None

    def _attitude_wire(self):
        est = self._ap.estimate
        if est is None:
            return None
        r, p, y = est.euler_rad
        wx, wy, wz = est.angular_velocity_frd_rad_s
        return (self._time_boot_ms(), r, p, y, wx, wy, wz)

    def attitude_quaternion(self):
        """ATTITUDE_QUATERNION (body to NED, scalar first)."""
        return self._message(M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION)

    def _attitude_quaternion_wire(self):
        est = self._ap.estimate
        if est is None:
            return None
        qw, qx, qy, qz = est.quaternion_wxyz
        wx, wy, wz = est.angular_velocity_frd_rad_s
        return (self._time_boot_ms(), qw, qx, qy, qz, wx, wy, wz, 0.0, 0.0, 0.0, 0.0)

    def global_position_int(self):
        """GLOBAL_POSITION_INT from the estimate about the NED origin."""
        return self._message(M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT)

    def _global_position_int_wire(self):
        est = self._ap.estimate
        if est is None:
            return None
        n, e, d = est.position_ned_m
        lat, lon, alt = ned_to_geodetic(self._ap.home, n, e, d)
        home = self._home_ned()
        rel = (home[2] - d) if home is not None else -d
        vn, ve, vd = est.velocity_ned_m_s
        hdg = math.degrees(est.euler_rad[2]) % 360.0
        return (self._time_boot_ms(), _clamp_int(lat * 1e7, -900000000, 900000000),
                _clamp_int(lon * 1e7, -1800000000, 1800000000), _clamp_int(alt * 1000.0, -2**31, 2**31 - 1),
                _clamp_int(rel * 1000.0, -2**31, 2**31 - 1), _clamp_int(vn * 100.0, -32768, 32767),
                _clamp_int(ve * 100.0, -32768, 32767), _clamp_int(vd * 100.0, -32768, 32767),
                _clamp_int(hdg * 100.0, 0, 35999))

    def local_position_ned(self):
        """LOCAL_POSITION_NED about the NED origin."""
        return self._message(M.MAVLINK_MSG_ID_LOCAL_POSITION_NED)

    def _local_position_ned_wire(self):
        est = self._ap.estimate
        if est is None:
            return None
        return (self._time_boot_ms(), *est.position_ned_m, *est.velocity_ned_m_s)

    def _gps_raw_int_args(self):
        """GPS_RAW_INT of the latest GNSS fix the autopilot received (None without GNSS)."""
        fix = self.service.last_gps
        if fix is None:
            return None
        vn, ve, _ = fix.vel_ned_m_s
        ground = math.hypot(vn, ve)
        cog = (math.degrees(math.atan2(ve, vn)) % 360.0) if ground > 0.05 else 0.0
        # eph/epv are dilutions (x100); with no constellation model, report accuracy in m as 1 m per unit.
        return (
            fix.time_us, fix.fix_type, _clamp_int(fix.lat_deg * 1e7, -900000000, 900000000),
            _clamp_int(fix.lon_deg * 1e7, -1800000000, 1800000000), _clamp_int(fix.alt_m * 1000.0, -2**31, 2**31 - 1),
            _clamp_int(fix.eph_m * 100.0, 0, _UINT16_MAX - 1), _clamp_int(fix.epv_m * 100.0, 0, _UINT16_MAX - 1),
            _clamp_int(ground * 100.0, 0, _UINT16_MAX - 1), _clamp_int(cog * 100.0, 0, 35999),
            min(fix.satellites_visible, 254), 0, _clamp_int(fix.eph_m * 1000.0, 0, 2**32 - 1),
            _clamp_int(fix.epv_m * 1000.0, 0, 2**32 - 1), 0, 0, 0)

    def _vfr_hud_args(self):
        """VFR_HUD: ground speed (also as airspeed: there is no air-data sensor), climb, throttle."""
        est = self._ap.estimate
        if est is None:
            return None
        vn, ve, vd = est.velocity_ned_m_s
        ground = math.hypot(vn, ve)
        n, e, d = est.position_ned_m
        alt = ned_to_geodetic(self._ap.home, n, e, d)[2]
        cmd = self._ap.command
        w_max = self._ap.airframe.rotor_speed_max_rad_s
        throttle = 0.0
        if cmd.armed:
            throttle = 100.0 * sum(w * w for w in cmd.rotor_speed_rad_s) / (2.0 * w_max * w_max)
        hdg = _clamp_int(math.degrees(est.euler_rad[2]) % 360.0, 0, 359)
        return (ground, ground, hdg, _clamp_int(throttle, 0, 100), alt, -vd)

    def _battery_status_args(self):
        """BATTERY_STATUS of the simulated pack (QGroundControl's only battery source)."""
        bat = self.service.battery.state
        voltages = [_UINT16_MAX] * 10
        mv = _clamp_int(bat.voltage_v * 1000.0, 0, 2 * (_UINT16_MAX - 1))
        voltages[0] = min(mv, _UINT16_MAX - 1)
        if mv > _UINT16_MAX - 1:
            voltages[1] = mv - (_UINT16_MAX - 1)
        params = self._ap.params
        if bat.remaining <= float(params["BAT_CRIT_THR"]):
            charge = M.MAV_BATTERY_CHARGE_STATE_CRITICAL
        elif bat.remaining <= float(params["BAT_LOW_THR"]):
            charge = M.MAV_BATTERY_CHARGE_STATE_LOW
        else:
            charge = M.MAV_BATTERY_CHARGE_STATE_OK
        time_left = 0 if not math.isfinite(bat.time_remaining_s) else _clamp_int(bat.time_remaining_s, 0, 2**31 - 1)
        return (
            0, M.MAV_BATTERY_FUNCTION_ALL, M.MAV_BATTERY_TYPE_LIPO, 32767, voltages,
            _clamp_int(bat.current_a * 100.0, -1, 32767), _clamp_int(bat.consumed_mah, 0, 2**31 - 1),
            _clamp_int(bat.consumed_wh * 36.0, 0, 2**31 - 1), _clamp_int(bat.remaining * 100.0, 0, 100),
            time_left, charge, [0, 0, 0, 0], 0, 0)

    def _home_position_args(self):
        """HOME_POSITION (None until home is set)."""
        home = self._home_ned()
        if home is None:
            return None
        lat, lon, alt = ned_to_geodetic(self._ap.home, *home)
        return (
            _clamp_int(lat * 1e7, -900000000, 900000000), _clamp_int(lon * 1e7, -1800000000, 1800000000),
            _clamp_int(alt * 1000.0, -2**31, 2**31 - 1), home[0], home[1], home[2], [1.0, 0.0, 0.0, 0.0],
            0.0, 0.0, 0.0, int(self.service.vehicle_time_us))

    def position_target_local_ned(self):
        """POSITION_TARGET_LOCAL_NED: the reference being flown."""
        return self._message(M.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED)

    def _position_target_local_ned_wire(self):
        ref = self._ap.reference
        if ref is None:
            return None
        # Wire order: the floats, then type_mask (uint16) and coordinate_frame (uint8).
        return (self._time_boot_ms(), *ref.position, *ref.velocity, *ref.acceleration, ref.yaw, ref.yaw_rate, 0,
                M.MAV_FRAME_LOCAL_NED)

    def actuator_output_status(self):
        """ACTUATOR_OUTPUT_STATUS: commanded then measured Omega_1, Omega_2, chi, upsilon."""
        return self._message(M.MAVLINK_MSG_ID_ACTUATOR_OUTPUT_STATUS)

    def _actuator_output_status_wire(self):
        ap = self._ap
        cmd = ap.command
        est = ap.estimate
        rotors = cmd.rotor_speed_rad_s if cmd.armed else (0.0, 0.0)
        measured = (*est.rotor_speed_rad_s, *est.mass_position_m) if est is not None else (0.0, 0.0, 0.0, 0.0)
        return (int(self.service.vehicle_time_us), 0xFF, *rotors, *cmd.mass_position_m, *measured, *_ZEROS24)

    def _servo_output_raw_args(self):
        """SERVO_OUTPUT_RAW: the actuator commands as PWM."""
        ap = self._ap
        cmd = ap.command
        af = ap.airframe
        w_max, travel = af.rotor_speed_max_rad_s, af.mass_travel_m
        rotors = [_clamp_int(1000.0 + 1000.0 * (w / w_max if cmd.armed else 0.0), 1000, 2000)
                  for w in cmd.rotor_speed_rad_s]
        masses = [_clamp_int(1500.0 + 500.0 * x / travel, 1000, 2000) for x in cmd.mass_position_m]
        return (int(self.service.vehicle_time_us) & 0xFFFFFFFF, 0, *rotors, *masses, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0,
                0)

    def autopilot_version(self):
        """AUTOPILOT_VERSION with the protocol capabilities."""
        return M.MAVLink_autopilot_version_message(
            CAPABILITIES, FLIGHT_SW_VERSION, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0,
            self.service.system_id, [0] * 18)

    def available_mode(self, index: int):
        """AVAILABLE_MODES entry ``index`` (1-based)."""
        info = MODES[index - 1]
        props = 0 if info.selectable else M.MAV_MODE_PROPERTY_NOT_USER_SELECTABLE
        return M.MAVLink_available_modes_message(len(MODES), index, info.standard, info.custom_mode, props,
                                                 info.name.encode("ascii"))

    def current_mode(self):
        """CURRENT_MODE."""
        info = mode_info(self._ap.commander.mode)
        return M.MAVLink_current_mode_message(info.standard, info.custom_mode, info.custom_mode)

    def system_time(self):
        """SYSTEM_TIME: the host's Unix time and the vehicle time."""
        return M.MAVLink_system_time_message(int(time.time() * 1e6), self._time_boot_ms())
