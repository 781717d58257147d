"""The HIL codec: sensor frames, actuator commands and ground truth as MAVLink wire values.

A message is ``(message id, wire values)``, the field values in payload order (see
:class:`~firmware_py.interface.framing.Packer`). :func:`frame_messages` /
:func:`frame_from_messages` and :func:`command_message` / :func:`command_from_message`
are the two directions of the sim link (docs/protocol.md); :func:`quantise_frame` and
:func:`quantise_command` return what the other end rebuilds from the wire (float32
fields, integer units), so that the in-process mode gives the autopilot bit-identical
inputs and the plant bit-identical commands.
"""

from __future__ import annotations

import math
import struct
from array import array
from dataclasses import dataclass
from typing import Iterable

from pymavlink.dialects.v20 import common as mavlink2

from .faults import command_params
from .geodesy import Home, geodetic_to_ned, ned_to_geodetic
from .ids import (
    ID_COMMAND_LONG, VEHICLE_COMPONENT,
    AUTOPILOT_COMPONENT, CH_CHI, CH_ROTOR1, CH_ROTOR2, CH_UPSILON, FB_CHI, FB_ROTOR1, FEEDBACK_ACTIVE, FIELDS_BARO,
    FIELDS_IMU, FIELDS_MAG, ID_ACTUATOR_OUTPUT_STATUS, ID_ATT_POS_MOCAP, ID_HEARTBEAT, ID_HIL_ACTUATOR_CONTROLS,
    ID_HIL_GPS, ID_HIL_SENSOR, ID_HIL_STATE_QUATERNION, ID_STATUSTEXT,
)
from .messages import ActuatorCommand, GpsFix, PoseFix, SensorFrame, TruthState
from .wire import wire_command_of, wire_frame

__all__ = [
    "ActuatorScale", "HilTruth", "command_from_message", "command_message", "failure_message", "frame_from_messages", "frame_messages",
    "heartbeat_message", "heartbeat_status", "notice_messages", "quantise_command", "quantise_frame",
    "statustext_text", "truth_from_message", "truth_message",
]

_MODE_ARMED = mavlink2.MAV_MODE_FLAG_SAFETY_ARMED | mavlink2.MAV_MODE_FLAG_HIL_ENABLED
_MODE_DISARMED = mavlink2.MAV_MODE_FLAG_HIL_ENABLED
_STANDARD_GRAVITY = 9.80665
_ZEROS28 = (0.0,) * 28
_UINT16_UNKNOWN = 65535

#: Wire values: index of ACTUATOR_OUTPUT_STATUS.actuator[0], HIL_ACTUATOR_CONTROLS.controls[0]
#: and .mode, HEARTBEAT.system_status, STATUSTEXT.text (payload order).
_FEEDBACK_ACTUATOR = 2
_ROTOR_FEEDBACK = _FEEDBACK_ACTUATOR + FB_ROTOR1  # rotors 1 and 2, then chi and upsilon
_SERVO_FEEDBACK = _FEEDBACK_ACTUATOR + FB_CHI
_CONTROLS = 2
_CONTROLS_MODE = 18
_HEARTBEAT_STATUS = 4
_STATUSTEXT_TEXT = 1


def _f32(values: Iterable[float]) -> list[float]:
    """Round to float32 as the wire does (overflow becomes +-inf, as a C cast does)."""
    return array("f", values).tolist()


#: Float32 rounding of a fixed number of floats in two C calls (``unpack(pack(...))``); ``pack``
#: raises OverflowError where the C cast gives +-inf, and then :func:`_f32` takes over.
_F4 = struct.Struct("<4f")
_F7 = struct.Struct("<7f")
_F9 = struct.Struct("<9f")
_F16 = struct.Struct("<16f")


def _to_int(value: float, scale: float, low: int, high: int, invalid: int) -> int:
    """``value * scale`` rounded and clamped to ``[low, high]``; NaN becomes ``invalid``."""
    x = value * scale
    if low < x < high:
        return round(x)
    if x != x:
        return invalid
    return low if x <= low else high


@dataclass(frozen=True, slots=True)
class ActuatorScale:
    """Full-scale values of the normalised HIL_ACTUATOR_CONTROLS channels.

    Attributes
    ----------
    rotor_max_rad_s : float
        Rotor speed of a control value of 1.
    mass_travel_m : float
        Mass displacement of a control value of +-1.
    """

    rotor_max_rad_s: float
    mass_travel_m: float

    def __post_init__(self) -> None:
        for name in ("rotor_max_rad_s", "mass_travel_m"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0.0):
                raise ValueError(f"ActuatorScale.{name} must be finite and positive, got {value!r}")

    @classmethod
    def from_airframe(cls, airframe) -> "ActuatorScale":
        """The scale of an airframe: its largest rotor speed and mass travel."""
        return cls(float(airframe.rotor_speed_max_rad_s), float(airframe.mass_travel_m))


def frame_messages(frame: SensorFrame) -> list[tuple[int, tuple]]:
    """The messages of one frame, HIL_SENSOR last, as ``(message id, wire values)``.

    Float fields are already rounded to float32 and integer fields scaled and clamped,
    so packing them is exact and :func:`frame_from_messages` on the receiving end sees
    the same numbers as on this end.

    Returns
    -------
    list of (int, tuple)
        [HIL_GPS], [ATT_POS_MOCAP], ACTUATOR_OUTPUT_STATUS, HIL_SENSOR.
    """
    v = _frame_f32(frame)
    t = frame.time_us
    updated = FIELDS_IMU | (FIELDS_MAG if frame.mag_updated else 0) | (FIELDS_BARO if frame.baro_updated else 0)
    sensor = (ID_HIL_SENSOR, (t, *v[0:10], 0.0, v[10], v[11], updated, 0))
    feedback = (ID_ACTUATOR_OUTPUT_STATUS, (t, FEEDBACK_ACTIVE) + v[12:16] + _ZEROS28)
    if frame.gps is None and frame.pose is None:
        return [feedback, sensor]
    out = []
    if frame.gps is not None:
        out.append(_gps_message(frame.gps))
    if frame.pose is not None:
        out.append(_pose_message(frame.pose))
    out += (feedback, sensor)
    return out


def _frame_f32(frame: SensorFrame) -> tuple:
    """The 16 float fields of a frame as the wire rounds them.

    Order: accelerometer, gyroscope, magnetometer (x y z each), pressure (hPa), pressure
    altitude, temperature, rotor speeds 1 and 2, servo positions chi and upsilon.
    """
    ax, ay, az = frame.accel_frd_m_s2
    gx, gy, gz = frame.gyro_frd_rad_s
    mx, my, mz = frame.mag_frd_gauss
    chi, ups = frame.servo_position_m
    o1, o2 = frame.rotor_speed_rad_s
    pressure_hpa = frame.baro_pressure_pa / 100.0
    try:
        return _F16.unpack(_F16.pack(ax, ay, az, gx, gy, gz, mx, my, mz, pressure_hpa, frame.baro_altitude_m,
                                     frame.temperature_c, o1, o2, chi, ups))
    except OverflowError:
        return tuple(_f32((ax, ay, az, gx, gy, gz, mx, my, mz, pressure_hpa, frame.baro_altitude_m,
                           frame.temperature_c, o1, o2, chi, ups)))


def _gps_message(fix: GpsFix) -> tuple[int, tuple]:
    vn, ve, vd = fix.vel_ned_m_s
    speed = math.hypot(vn, ve)
    if speed > 0.05:
        cog = _to_int(math.degrees(math.atan2(ve, vn)) % 360.0, 100.0, 0, 35999, _UINT16_UNKNOWN)
    else:
        cog = _UINT16_UNKNOWN
    return ID_HIL_GPS, (
        fix.time_us,
        _to_int(fix.lat_deg, 1e7, -900000000, 900000000, 0),
        _to_int(fix.lon_deg, 1e7, -1800000000, 1800000000, 0),
        _to_int(fix.alt_m, 1000.0, -2**31, 2**31 - 1, 0),
        _to_int(fix.eph_m, 100.0, 0, 65534, _UINT16_UNKNOWN),
        _to_int(fix.epv_m, 100.0, 0, 65534, _UINT16_UNKNOWN),
        _to_int(speed, 100.0, 0, 65534, _UINT16_UNKNOWN),
        _to_int(vn, 100.0, -32767, 32767, 0),
        _to_int(ve, 100.0, -32767, 32767, 0),
        _to_int(vd, 100.0, -32767, 32767, 0),
        cog, int(fix.fix_type), min(max(int(fix.satellites_visible), 0), 254), 0, 0,
    )


def _pose_f32(pose: PoseFix) -> tuple:
    """Quaternion (w x y z), position (n e d) and the two variances of a pose as the wire rounds them."""
    qw, qx, qy, qz = pose.quaternion_wxyz
    pn, pe, pd = pose.position_ned_m
    pos_var, att_var = pose.position_std_m ** 2, pose.attitude_std_rad ** 2
    try:
        return _F9.unpack(_F9.pack(qw, qx, qy, qz, pn, pe, pd, pos_var, att_var))
    except OverflowError:
        return tuple(_f32((qw, qx, qy, qz, pn, pe, pd, pos_var, att_var)))


def _pose_message(pose: PoseFix) -> tuple[int, tuple]:
    v = _pose_f32(pose)
    pv, av = v[7], v[8]
    # Upper triangle of the 6x6 pose covariance (x y z roll pitch yaw), row-major.
    cov = (pv, 0.0, 0.0, 0.0, 0.0, 0.0, pv, 0.0, 0.0, 0.0, 0.0, pv, 0.0, 0.0, 0.0, av, 0.0, 0.0, av, 0.0, av)
    return ID_ATT_POS_MOCAP, (pose.time_us, *v[0:7], *cov)


def _pose_variance_std(variance: float) -> float:
    return math.sqrt(variance) if variance >= 0 else math.nan


def _gps_from_message(values: tuple) -> GpsFix:
    t, lat, lon, alt, eph, epv, _vel, vn, ve, vd, _cog, fix_type, satellites, _id, _yaw = values
    return GpsFix(t, lat / 1e7, lon / 1e7, alt / 1000.0, (vn / 100.0, ve / 100.0, vd / 100.0),
                  eph / 100.0 if eph != _UINT16_UNKNOWN else math.nan,
                  epv / 100.0 if epv != _UINT16_UNKNOWN else math.nan, fix_type, satellites)


def _pose_from_message(values: tuple) -> PoseFix:
    return PoseFix(values[0], values[5:8], values[1:5], _pose_variance_std(values[8]),
                   _pose_variance_std(values[8 + 15]))


def frame_from_messages(sensor: tuple, feedback: tuple, gps: tuple | None = None,
                        pose: tuple | None = None) -> SensorFrame:
    """Rebuild the :class:`SensorFrame` of one frame datagram from wire values.

    Parameters
    ----------
    sensor : tuple
        HIL_SENSOR.
    feedback : tuple
        ACTUATOR_OUTPUT_STATUS with the servo and rotor-speed feedback, same ``time_usec``.
    gps : tuple, optional
        HIL_GPS.
    pose : tuple, optional
        ATT_POS_MOCAP.
    """
    updated = sensor[14]
    return SensorFrame(
        sensor[0], sensor[1:4], sensor[4:7], sensor[7:10], sensor[10] * 100.0, sensor[12], sensor[13],
        feedback[_SERVO_FEEDBACK:_SERVO_FEEDBACK + 2], feedback[_ROTOR_FEEDBACK:_ROTOR_FEEDBACK + 2],
        bool(updated & FIELDS_MAG), bool(updated & FIELDS_BARO),
        _gps_from_message(gps) if gps is not None else None, _pose_from_message(pose) if pose is not None else None,
    )


def quantise_frame(frame: SensorFrame) -> SensorFrame:
    """The frame exactly as the autopilot rebuilds it from the wire.

    Equal to :func:`frame_from_messages` of the :func:`frame_messages`, computed directly:
    one float32 rounding of all float fields (:data:`firmware_py.interface.wire.wire_frame`, compiled), no wire tuples.
    """
    gps, pose = frame.gps, frame.pose
    if pose is not None:
        p = _pose_f32(pose)
        pose = PoseFix(pose.time_us, p[4:7], p[0:4], _pose_variance_std(p[7]), _pose_variance_std(p[8]))
    if gps is not None:
        gps = _gps_from_message(_gps_message(gps)[1])
    return wire_frame(frame, gps, pose)


def command_message(command: ActuatorCommand, time_usec: int, scale: ActuatorScale) -> tuple[int, tuple]:
    """HIL_ACTUATOR_CONTROLS answering the frame of ``time_usec`` (normalised channels)."""
    return ID_HIL_ACTUATOR_CONTROLS, ((time_usec, _LOCKSTEP) + _controls_f32(command, scale)
                                      + (_CONTROLS_ARMED if command.armed else _CONTROLS_DISARMED))


_LOCKSTEP = mavlink2.HIL_ACTUATOR_CONTROLS_FLAGS_LOCKSTEP
#: HIL_ACTUATOR_CONTROLS.controls[4:16] and .mode, armed and disarmed.
_CONTROLS_ARMED = (0.0,) * 12 + (_MODE_ARMED,)
_CONTROLS_DISARMED = (0.0,) * 12 + (_MODE_DISARMED,)


def _controls_f32(command: ActuatorCommand, scale: ActuatorScale) -> tuple:
    """The four normalised channels of a command as the wire rounds them."""
    o1, o2 = command.rotor_speed_rad_s
    chi, ups = command.mass_position_m
    rmax, travel = scale.rotor_max_rad_s, scale.mass_travel_m
    c1, c2, c3, c4 = o1 / rmax, o2 / rmax, chi / travel, ups / travel
    try:
        return _F4.unpack(_F4.pack(c1, c2, c3, c4))
    except OverflowError:
        return tuple(_f32((c1, c2, c3, c4)))


def command_from_message(values: tuple, scale: ActuatorScale) -> ActuatorCommand:
    """The :class:`ActuatorCommand` of HIL_ACTUATOR_CONTROLS wire values (SI units)."""
    rmax, travel = scale.rotor_max_rad_s, scale.mass_travel_m
    return ActuatorCommand((values[_CONTROLS + CH_ROTOR1] * rmax, values[_CONTROLS + CH_ROTOR2] * rmax),
                           (values[_CONTROLS + CH_CHI] * travel, values[_CONTROLS + CH_UPSILON] * travel),
                           bool(values[_CONTROLS_MODE] & mavlink2.MAV_MODE_FLAG_SAFETY_ARMED))


def quantise_command(command: ActuatorCommand, scale: ActuatorScale) -> ActuatorCommand:
    """The command exactly as the vehicle rebuilds it from the wire.

    Equal to :func:`command_from_message` of the :func:`command_message`, computed directly
    (:data:`firmware_py.interface.wire.wire_command_of`).
    """
    return wire_command_of(command, scale.rotor_max_rad_s, scale.mass_travel_m)


@dataclass(frozen=True, slots=True)
class HilTruth:
    """Ground truth as HIL_STATE_QUATERNION carries it (for logs and comparison only)."""

    time_us: int
    position_ned_m: tuple[float, float, float]
    velocity_ned_m_s: tuple[float, float, float]
    quaternion_wxyz: tuple[float, float, float, float]
    angular_velocity_frd_rad_s: tuple[float, float, float]


def truth_message(truth: TruthState, home: Home) -> tuple[int, tuple]:
    """HIL_STATE_QUATERNION of a :class:`TruthState` (positions via ``home``)."""
    lat, lon, alt = ned_to_geodetic(home, *truth.position_ned_m)
    vn, ve, vd = truth.velocity_ned_m_s
    wn, we, wd = truth.wind_ned_m_s
    airspeed = _to_int(math.sqrt((vn - wn) ** 2 + (ve - we) ** 2 + (vd - wd) ** 2), 100.0, 0, 65534, 0)
    fx, fy, fz = truth.specific_force_imu_frd_m_s2
    qw, qx, qy, qz = truth.quaternion_wxyz
    p, q, r = truth.angular_velocity_frd_rad_s
    try:
        v = _F7.unpack(_F7.pack(qw, qx, qy, qz, p, q, r))
    except OverflowError:
        v = _f32((qw, qx, qy, qz, p, q, r))
    mg = 1000.0 / _STANDARD_GRAVITY
    return ID_HIL_STATE_QUATERNION, (
        round(truth.time_s * 1e6), *v,
        _to_int(lat, 1e7, -900000000, 900000000, 0), _to_int(lon, 1e7, -1800000000, 1800000000, 0),
        _to_int(alt, 1000.0, -2**31, 2**31 - 1, 0),
        _to_int(vn, 100.0, -32767, 32767, 0), _to_int(ve, 100.0, -32767, 32767, 0),
        _to_int(vd, 100.0, -32767, 32767, 0), airspeed, airspeed,
        _to_int(fx, mg, -32767, 32767, 0), _to_int(fy, mg, -32767, 32767, 0), _to_int(fz, mg, -32767, 32767, 0),
    )


def truth_from_message(values: tuple, home: Home) -> HilTruth:
    """The :class:`HilTruth` of HIL_STATE_QUATERNION wire values."""
    t, qw, qx, qy, qz, p, q, r, lat, lon, alt, vn, ve, vd = values[:14]
    return HilTruth(t, geodetic_to_ned(home, lat / 1e7, lon / 1e7, alt / 1000.0),
                    (vn / 100.0, ve / 100.0, vd / 100.0), (qw, qx, qy, qz), (p, q, r))


def failure_message(fault, system: int) -> tuple[int, tuple]:
    """COMMAND_LONG MAV_CMD_INJECT_FAILURE forwarding ``fault`` (:mod:`firmware_py.interface.faults`) to the
    vehicle (system ``system``, its hardware component)."""
    return ID_COMMAND_LONG, (*command_params(fault), 0.0, 0.0, 0.0, 0.0, mavlink2.MAV_CMD_INJECT_FAILURE, system,
                             VEHICLE_COMPONENT, 0)


def heartbeat_message(component: int, system_status: int) -> tuple[int, tuple]:
    """HEARTBEAT of one end; ``system_status`` POWEROFF ends the run, FLIGHT_TERMINATION aborts it."""
    if component == AUTOPILOT_COMPONENT:
        kind, autopilot = mavlink2.MAV_TYPE_COAXIAL, mavlink2.MAV_AUTOPILOT_GENERIC
    else:
        kind, autopilot = mavlink2.MAV_TYPE_GENERIC, mavlink2.MAV_AUTOPILOT_INVALID
    return ID_HEARTBEAT, (0, kind, autopilot, mavlink2.MAV_MODE_FLAG_HIL_ENABLED, system_status, 3)


def heartbeat_status(values: tuple) -> int:
    """``system_status`` of HEARTBEAT wire values."""
    return values[_HEARTBEAT_STATUS]


def notice_messages(component: int, finished: bool, text: str) -> list[tuple[int, tuple]]:
    """STATUSTEXT + HEARTBEAT telling the peer the run ended (``finished``) or was aborted."""
    severity = mavlink2.MAV_SEVERITY_INFO if finished else mavlink2.MAV_SEVERITY_CRITICAL
    status = mavlink2.MAV_STATE_POWEROFF if finished else mavlink2.MAV_STATE_FLIGHT_TERMINATION
    raw = text.encode("utf-8", "replace")[:50]
    return [(ID_STATUSTEXT, (severity, raw, 0, 0)), heartbeat_message(component, status)]


def statustext_text(values: tuple) -> str:
    """The text of STATUSTEXT wire values."""
    return values[_STATUSTEXT_TEXT].rstrip(b"\0").decode("utf-8", "replace")
