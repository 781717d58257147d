"""The ground station's ULog: ``flight.ulg`` from the MAVLink messages it receives.

The same topics and fields as the autopilot's flight log (:mod:`firmware_py.interface.ulog_topics`)
where a message carries the same data: LOCAL_POSITION_NED -> vehicle_local_position,
ATTITUDE (or ATTITUDE_QUATERNION) -> vehicle_attitude and vehicle_angular_velocity,
POSITION_TARGET_LOCAL_NED -> trajectory_setpoint, HIL_STATE_QUATERNION -> the ``*_groundtruth``
topics, ACTUATOR_OUTPUT_STATUS (commanded [0:4], measured [4:8]) -> actuator_outputs,
moving_mass and rotor_speed, HEARTBEAT -> vehicle_status, SYS_STATUS -> battery_status,
GPS_RAW_INT -> vehicle_gps_position, STATUSTEXT -> logged messages, PARAM_VALUE ->
parameter changes. Timestamps are the messages' vehicle time (``time_boot_ms`` /
``time_usec``); messages without one take the latest. Fields a message does not carry are
NaN. The file is created at the first message with a vehicle time.
"""

from __future__ import annotations

import logging
import math
import struct
from pathlib import Path
from typing import Any

from firmware_py.interface.geodesy import Home, geodetic_to_ned
from firmware_py.interface.ulog import Topic, UlogWriter
from firmware_py.interface.ulog_topics import TOPICS

__all__ = ["GcsUlog"]

log = logging.getLogger(__name__)

_NAN = math.nan
_EPOCH_USEC = 10**15
#: MAV_PARAM_TYPE values sent bytewise as integers.
_INT_TYPES = {1: "<B", 2: "<b", 3: "<H", 4: "<h", 5: "<I", 6: "<i"}
#: vehicle_status.nav_state of each PX4 (main, sub) mode.
_NAV_STATE = {(4, 1): 4, (4, 2): 17, (4, 3): 4, (4, 4): 3, (4, 5): 5, (4, 6): 18, (6, 0): 14}
_TOPICS = ("vehicle_local_position", "vehicle_attitude", "vehicle_angular_velocity", "trajectory_setpoint",
           "vehicle_local_position_groundtruth", "vehicle_attitude_groundtruth",
           "vehicle_angular_velocity_groundtruth", "actuator_outputs", "moving_mass", "rotor_speed", "vehicle_status",
           "battery_status", "vehicle_gps_position")


def _quaternion(roll: float, pitch: float, yaw: float) -> tuple[float, float, float, float]:
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return (cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy, cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy)


class GcsUlog:
    """Writes the received telemetry of one vehicle as a ULog file.

    Parameters
    ----------
    path : path-like
        The file (overwritten).
    home : Home
        NED origin of the ground truth (HIL_STATE_QUATERNION carries geodetic positions).
    thrust_coeff_n_s2 : float
        ``b`` of the nominal airframe, for rotor_speed.thrust_n.

    Raises
    ------
    OSError
        From :meth:`record`, :meth:`flush` or :meth:`close` when the file cannot be written.
    """

    def __init__(self, path: str | Path, home: Home | None = None, thrust_coeff_n_s2: float = 2.5e-4) -> None:
        self.path = Path(path)
        self.home = home if home is not None else Home()
        self.b = thrust_coeff_n_s2
        self.messages_written = 0
        self._file = None
        self._writer: UlogWriter | None = None
        self._topics: dict[str, Topic] = {}
        self._subscribed: set[str] = set()
        self._t_us: int | None = None
        self._quaternion_seen = False
        self._yaw = _NAN
        self._last_mass: tuple | None = None
        self._closed = False

    # ------------------------------------------------------------------ public
    def record(self, msg: Any) -> None:
        """Log one received message (ignored if it maps to no topic)."""
        if self._closed:
            return
        handler = _HANDLERS.get(msg.get_type())
        if handler is None:
            return
        t = self._vehicle_time(msg)
        if t is not None:
            self._t_us = t
        if self._t_us is None:
            return
        if self._writer is None:
            self._open(self._t_us)
        handler(self, msg, self._t_us)

    def flush(self) -> None:
        """Push the file to the operating system."""
        if self._file is not None:
            self._file.flush()

    def close(self) -> None:
        """Close the file (idempotent)."""
        self._closed = True
        f, self._file, self._writer = self._file, None, None
        if f is not None:
            try:
                self._writer_sync(f)
            finally:
                f.close()

    # ------------------------------------------------------------------ internals
    @staticmethod
    def _writer_sync(f) -> None:
        from firmware_py.interface.ulog import sync_message

        f.write(sync_message())
        f.flush()

    def _open(self, t_us: int) -> None:
        self._file = open(self.path, "wb")
        self._writer = UlogWriter(self._file)
        self._topics = {name: Topic(name, TOPICS[name].topic.fields[1:], TOPICS[name].topic.description)
                        for name in _TOPICS}
        info = [("sys_name", "mmc-birotor", "char[]"), ("ver_hw", "SITL", "char[]"),
                ("log_source", "mmc-gcs recorder (from MAVLink telemetry)", "char[]"),
                ("home_lat_deg", float(self.home.lat_deg), "double"),
                ("home_lon_deg", float(self.home.lon_deg), "double"),
                ("home_alt_m", float(self.home.alt_m), "double")]
        self._writer.start(t_us, info, self._topics.values())

    def _vehicle_time(self, msg: Any) -> int | None:
        ms = getattr(msg, "time_boot_ms", None)
        if ms is not None:
            return int(ms) * 1000
        usec = getattr(msg, "time_usec", None)
        if usec is None or usec >= _EPOCH_USEC:
            return None
        return int(usec)

    def _write(self, name: str, t_us: int, *values) -> None:
        topic = self._topics[name]
        if name not in self._subscribed:
            self._subscribed.add(name)
            self._writer.add_topic(topic)
        self._writer.write(topic.pack(t_us, *values))
        self.messages_written += 1

    # one per message type
    def _on_local_position(self, m, t: int) -> None:
        self._write("vehicle_local_position", t, m.x, m.y, m.z, m.vx, m.vy, m.vz, self._yaw, _NAN, True, True, True,
                    True)

    def _on_attitude(self, m, t: int) -> None:
        self._yaw = m.yaw
        if not self._quaternion_seen:
            self._write("vehicle_attitude", t, *_quaternion(m.roll, m.pitch, m.yaw))
        self._write("vehicle_angular_velocity", t, m.rollspeed, m.pitchspeed, m.yawspeed)

    def _on_attitude_quaternion(self, m, t: int) -> None:
        self._quaternion_seen = True
        self._write("vehicle_attitude", t, m.q1, m.q2, m.q3, m.q4)

    def _on_position_target(self, m, t: int) -> None:
        mask = m.type_mask

        def pick(bits, values):
            return tuple(_NAN if mask & b else float(v) for b, v in zip(bits, values))

        pos = pick((1, 2, 4), (m.x, m.y, m.z))
        vel = pick((8, 16, 32), (m.vx, m.vy, m.vz))
        acc = pick((64, 128, 256), (m.afx, m.afy, m.afz))
        yaw = _NAN if mask & 1024 else m.yaw
        yaw_rate = _NAN if mask & 2048 else m.yaw_rate
        self._write("trajectory_setpoint", t, *pos, *vel, *acc, _NAN, _NAN, _NAN, yaw, yaw_rate)

    def _on_hil_state(self, m, t: int) -> None:
        n, e, d = geodetic_to_ned(self.home, m.lat * 1e-7, m.lon * 1e-7, m.alt * 1e-3)
        qw, qx, qy, qz = m.attitude_quaternion
        heading = math.atan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))
        self._write("vehicle_local_position_groundtruth", t, n, e, d, m.vx * 0.01, m.vy * 0.01, m.vz * 0.01, heading)
        self._write("vehicle_attitude_groundtruth", t, qw, qx, qy, qz)
        self._write("vehicle_angular_velocity_groundtruth", t, m.rollspeed, m.pitchspeed, m.yawspeed)

    def _on_actuator_output(self, m, t: int) -> None:
        a = [float(v) for v in m.actuator]
        self._write("actuator_outputs", t, 4, *a[0:4], *(0.0,) * 12)
        chi, ups = a[6], a[7]
        last = self._last_mass
        if last is None or t <= last[0]:
            vc = vu = _NAN
        else:
            k = 1e6 / (t - last[0])
            vc, vu = (chi - last[1]) * k, (ups - last[2]) * k
        self._last_mass = (t, chi, ups)
        self._write("moving_mass", t, a[2], a[3], chi, ups, vc, vu)
        self._write("rotor_speed", t, a[0], a[1], a[4], a[5], self.b * (a[4] * a[4] + a[5] * a[5]))

    def _on_heartbeat(self, m, t: int) -> None:
        if m.type == 6 or m.autopilot == 8:  # a ground station, not the vehicle
            return
        main, sub = (m.custom_mode >> 16) & 0xFF, (m.custom_mode >> 24) & 0xFF
        armed = bool(m.base_mode & 128)
        self._write("vehicle_status", t, 2 if armed else 1, _NAV_STATE.get((main, sub), 4), False, 2,
                    m.get_srcSystem() & 0xFF)

    def _on_sys_status(self, m, t: int) -> None:
        volts = m.voltage_battery * 1e-3 if m.voltage_battery != 0xFFFF else _NAN
        amps = m.current_battery * 0.01 if m.current_battery >= 0 else _NAN
        remaining = m.battery_remaining * 0.01 if m.battery_remaining >= 0 else _NAN
        self._write("battery_status", t, volts, amps, _NAN, remaining, _NAN, 0, True)

    def _on_gps(self, m, t: int) -> None:
        speed = m.vel * 0.01 if m.vel != 0xFFFF else _NAN
        cog = math.radians(m.cog * 0.01) if m.cog != 0xFFFF else _NAN
        eph = m.eph * 0.01 if m.eph != 0xFFFF else _NAN
        epv = m.epv * 0.01 if m.epv != 0xFFFF else _NAN
        self._write("vehicle_gps_position", t, int(m.time_usec), m.lat * 1e-7, m.lon * 1e-7, m.alt * 1e-3, eph, epv,
                    speed * math.cos(cog), speed * math.sin(cog), _NAN, m.fix_type, m.satellites_visible)

    def _on_statustext(self, m, t: int) -> None:
        text = m.text if isinstance(m.text, str) else bytes(m.text).decode("utf-8", "replace")
        self._writer.log(max(0, min(7, int(m.severity))), t, text.rstrip("\0"))

    def _on_param_value(self, m, t: int) -> None:
        name = m.param_id if isinstance(m.param_id, str) else bytes(m.param_id).decode("ascii", "replace")
        name = name.rstrip("\0")
        if not name or not name.replace("_", "").isalnum():
            return
        code = _INT_TYPES.get(m.param_type)
        if code is not None:
            value = struct.unpack(code, struct.pack("<f", m.param_value)[:struct.calcsize(code)])[0]
            self._writer.parameter_changed(name, value, True)
        else:
            self._writer.parameter_changed(name, m.param_value, False)


_HANDLERS = {
    "LOCAL_POSITION_NED": GcsUlog._on_local_position,
    "ATTITUDE": GcsUlog._on_attitude,
    "ATTITUDE_QUATERNION": GcsUlog._on_attitude_quaternion,
    "POSITION_TARGET_LOCAL_NED": GcsUlog._on_position_target,
    "HIL_STATE_QUATERNION": GcsUlog._on_hil_state,
    "ACTUATOR_OUTPUT_STATUS": GcsUlog._on_actuator_output,
    "HEARTBEAT": GcsUlog._on_heartbeat,
    "SYS_STATUS": GcsUlog._on_sys_status,
    "GPS_RAW_INT": GcsUlog._on_gps,
    "STATUSTEXT": GcsUlog._on_statustext,
    "PARAM_VALUE": GcsUlog._on_param_value,
}
