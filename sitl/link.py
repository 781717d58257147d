"""The hardware-in-the-loop link: MAVLink 2 over UDP, in lockstep (see docs/protocol.md).

The vehicle (:mod:`sitl.vehicle_main`) sends one *frame datagram* per IMU period: the
optional HIL_GPS, ATT_POS_MOCAP and HIL_STATE_QUATERNION of that frame, an
ACTUATOR_OUTPUT_STATUS with the servo and rotor-speed feedback, and the HIL_SENSOR last.
The autopilot (:mod:`firmware_py.hil_link`) answers each new HIL_SENSOR with exactly one
HIL_ACTUATOR_CONTROLS carrying the same ``time_usec``; the vehicle advances only then.
A datagram is the unit of loss: it arrives whole or not at all, so a frame is never
half-delivered, and a lost one is simply sent again.

This module is shared by both ends and by the in-process mode. It holds

* the codec: :func:`frame_messages` / :func:`frame_from_messages` and
  :func:`command_message` / :func:`command_from_message`. :func:`quantise_frame` and
  :func:`quantise_command` return what the other end rebuilds from the wire (float32
  fields, integer units), so the in-process mode gives the autopilot bit-identical
  inputs and the plant bit-identical commands. A message is ``(message id, wire
  values)``, the field values in payload order; :class:`Packer` frames messages and
  :class:`DatagramParser` takes datagrams apart with ``struct`` and pymavlink's CRC, the
  frames byte for byte what pymavlink packs (pymavlink objects cost about 10 us per
  message and frame, this about 1 us; :func:`pymavlink_message` converts for the
  ground-station links);
* the transport: :class:`DatagramParser` (one datagram at a time, every bad input
  counted in :class:`LinkStats`), :class:`UdpEndpoint` (loopback socket, spin-then-block
  receive, test-only injected loss) and :class:`VehicleLink` (the vehicle's lockstep
  with re-send, duplicate detection and the peer watchdog);
* :func:`pin_cpus` (``--cpu``): CPU placement of the programs.

It imports only :mod:`sitl.messages`, :mod:`sitl.geodesy` and pymavlink, never the plant,
so the autopilot may use it.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import random
import re
import signal
import socket
import struct
import time
from array import array
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Callable, Iterable, Sequence

from pymavlink.dialects.v20 import common as mavlink2
from pymavlink.generator import mavcrc

from .codegen import load_native
from .geodesy import Home, geodetic_to_ned, ned_to_geodetic
from .messages import ActuatorCommand, GpsFix, PoseFix, SensorFrame, TruthState
from .sensor_kernel import wire_command_of, wire_frame

__all__ = [
    "ActuatorScale", "add_link_options", "AUTOPILOT_COMPONENT", "command_from_message", "command_message",
    "format_spin", "parse_spin", "SPIN_AUTO_S",
    "DatagramParser", "EXIT_ERROR", "EXIT_OK", "EXIT_PEER_ABORTED", "EXIT_PEER_TIMEOUT", "EXIT_USAGE",
    "frame_from_messages", "frame_messages", "heartbeat_message", "heartbeat_status", "HilTruth", "HOST",
    "install_stop_handlers", "LinkError", "LinkStats", "LinkTimeout", "nonnegative_float", "notice_messages", "Packer",
    "parse_cpus", "parse_home", "PeerAborted", "pin_cpus", "positive_float", "pymavlink_message", "quantise_command",
    "quantise_frame", "QuantisedAutopilot", "sim_port", "SIM_PORT", "statustext_text", "StopRequested", "system_id",
    "truth_from_message", "truth_message", "UdpEndpoint", "VEHICLE_COMPONENT", "VehicleLink", "WIRE_MESSAGE_IDS",
    "write_stats",
]

log = logging.getLogger(__name__)

#: Every socket of the project binds and sends on loopback only.
HOST = "127.0.0.1"
#: Sim-link UDP port of instance 0 (the vehicle binds it, as PX4's simulator does 4560).
SIM_PORT = 4560
#: Component id of the autopilot (both ends share the system id 1 + instance).
AUTOPILOT_COMPONENT = mavlink2.MAV_COMP_ID_AUTOPILOT1
#: Component id of the simulated vehicle hardware (a peripheral without parameters).
VEHICLE_COMPONENT = mavlink2.MAV_COMP_ID_PERIPHERAL

#: Process exit statuses shared by mmc-vehicle, mmc-autopilot and mmc-sitl.
EXIT_OK = 0
EXIT_ERROR = 1
EXIT_USAGE = 2
EXIT_PEER_TIMEOUT = 3
EXIT_PEER_ABORTED = 4

#: HIL_SENSOR.fields_updated bits.
FIELDS_IMU = 0x3F  # accelerometer and gyroscope, x y z
FIELDS_MAG = 0x1C0
FIELDS_BARO = 0x200 | 0x800 | 0x1000  # abs_pressure, pressure_alt, temperature

#: HIL_ACTUATOR_CONTROLS.controls channels (see docs/protocol.md).
CH_ROTOR1, CH_ROTOR2, CH_CHI, CH_UPSILON = 0, 1, 2, 3
#: ACTUATOR_OUTPUT_STATUS.actuator entries of the feedback (SI units).
FB_ROTOR1, FB_ROTOR2, FB_CHI, FB_UPSILON = 0, 1, 2, 3
FEEDBACK_ACTIVE = 0b1111

_MODE_ARMED = mavlink2.MAV_MODE_FLAG_SAFETY_ARMED | mavlink2.MAV_MODE_FLAG_HIL_ENABLED
_MODE_DISARMED = mavlink2.MAV_MODE_FLAG_HIL_ENABLED
_STANDARD_GRAVITY = 9.80665
_ZEROS28 = (0.0,) * 28
_UINT16_UNKNOWN = 65535
_RECV_BUFFER = 2048
_TIMEVAL = struct.Struct("@ll")  # struct timeval of SO_RCVTIMEO

ID_HEARTBEAT = mavlink2.MAVLINK_MSG_ID_HEARTBEAT
ID_STATUSTEXT = mavlink2.MAVLINK_MSG_ID_STATUSTEXT
ID_HIL_SENSOR = mavlink2.MAVLINK_MSG_ID_HIL_SENSOR
ID_HIL_GPS = mavlink2.MAVLINK_MSG_ID_HIL_GPS
ID_ATT_POS_MOCAP = mavlink2.MAVLINK_MSG_ID_ATT_POS_MOCAP
ID_ACTUATOR_OUTPUT_STATUS = mavlink2.MAVLINK_MSG_ID_ACTUATOR_OUTPUT_STATUS
ID_HIL_STATE_QUATERNION = mavlink2.MAVLINK_MSG_ID_HIL_STATE_QUATERNION
ID_HIL_ACTUATOR_CONTROLS = mavlink2.MAVLINK_MSG_ID_HIL_ACTUATOR_CONTROLS

#: Wire values: index of ACTUATOR_OUTPUT_STATUS.actuator[0], HIL_ACTUATOR_CONTROLS.controls[0]
#: and .mode, HEARTBEAT.system_status, STATUSTEXT.text (payload order, see :class:`Packer`).
_FEEDBACK_ACTUATOR = 2
_ROTOR_FEEDBACK = _FEEDBACK_ACTUATOR + FB_ROTOR1  # rotors 1 and 2, then chi and upsilon
_SERVO_FEEDBACK = _FEEDBACK_ACTUATOR + FB_CHI
_CONTROLS = 2
_CONTROLS_MODE = 18
_HEARTBEAT_STATUS = 4
_STATUSTEXT_TEXT = 1

#: MAVLink 2 framing: magic, then length, incompatibility and compatibility flags, sequence,
#: system, component, 24-bit message id; payload; CRC-16/MCRF4XX over all but the magic and
#: the message's CRC extra byte; a signature if flagged.
_MAGIC_V2 = mavlink2.PROTOCOL_MARKER_V2
_MAGIC_V1 = mavlink2.PROTOCOL_MARKER_V1
_HEADER_V2_LEN = mavlink2.HEADER_LEN_V2
_HEADER_V1_LEN = mavlink2.HEADER_LEN_V1
_CRC = struct.Struct("<H")
_CRC_LEN = 2
_SIGNATURE_LEN = mavlink2.MAVLINK_SIGNATURE_BLOCK_LEN
_IFLAG_SIGNED = mavlink2.MAVLINK_IFLAG_SIGNED
_MIN_FRAME_V2 = _HEADER_V2_LEN + _CRC_LEN
_MIN_FRAME_V1 = _HEADER_V1_LEN + _CRC_LEN
#: Payload layout and CRC extra byte of every message of the dialect (pymavlink's tables).
_LAYOUTS = {msg_id: cls.unpacker for msg_id, cls in mavlink2.mavlink_map.items()}
_CRC_EXTRA = {msg_id: bytes((cls.crc_extra,)) for msg_id, cls in mavlink2.mavlink_map.items()}
#: The messages :class:`Packer` can frame (the common dialect's).
WIRE_MESSAGE_IDS = frozenset(_LAYOUTS)
_TRUNCATED: dict[int, list] = {}


def _load_codec():
    """The compiled framing (``sitl._link_native``) with the dialect's layouts, or None."""
    module = load_native("sitl._link_native", Path(__file__).with_name("_link_native.c"), "codec_version",
                         "the sim link's framing")
    if module is not None:
        module.init({msg_id: (layout.format, _CRC_EXTRA[msg_id][0]) for msg_id, layout in _LAYOUTS.items()})
    return module


#: The compiled :meth:`Packer.pack` and fast path of :meth:`DatagramParser.parse`, or None
#: (then both run in Python, with the same results).
NATIVE_CODEC = _load_codec()
#: Headers a :class:`Packer` keeps per message id (4 payload lengths' worth of sequence numbers).
_HEADERS_KEPT = 1024
_FIELD = re.compile(r"(\d*)([a-zA-Z?])")


def _truncated_layouts(layout: struct.Struct) -> list[tuple[struct.Struct | None, tuple | bytes]]:
    """How to unpack each length ``n`` of a payload cut short (``0 <= n <= layout.size``).

    Entry ``n`` is ``(prefix layout, zero values of the fields after it)`` when the first
    ``n`` bytes unpack by a layout to the leading values: ``n`` ends a field, or cuts an
    integer field to 1, 2 or 4 bytes (the cut bytes are zero, so the shorter unsigned
    integer has its value; HIL_SENSOR.fields_updated usually comes so). Otherwise it is
    ``(None, zero bytes to pad the payload with)``. Either way the values equal
    ``layout.unpack(payload + bytes(layout.size - n))``.
    """
    size = layout.size
    zeros = layout.unpack(bytes(size))
    out: list = [(None, bytes(size - n)) for n in range(size + 1)]
    fmt, values = "<", 0
    out[0] = (struct.Struct(fmt), zeros)
    for count, code in _FIELD.findall(layout.format[1:]):
        count = int(count or 1)
        for field in [f"{count}s"] if code == "s" else [code] * count:
            offset = struct.calcsize(fmt)
            width = struct.calcsize("<" + field)
            if code not in "sfd":
                for cut, short in ((1, "B"), (2, "H"), (4, "I")):
                    if cut < width:
                        out[offset + cut] = (struct.Struct(fmt + short), zeros[values + 1:])
            fmt += field
            values += 1
            out[offset + width] = (struct.Struct(fmt), zeros[values:])
    if struct.calcsize(fmt) != size:
        raise ValueError(f"payload layout {layout.format!r} not understood")
    return out


def _truncated(msg_id: int) -> list:
    """:func:`_truncated_layouts` of a message, built once."""
    out = _TRUNCATED.get(msg_id)
    if out is None:
        out = _TRUNCATED[msg_id] = _truncated_layouts(_LAYOUTS[msg_id])
    return out


def _crc16_python(data: bytes, crc: int) -> int:
    """pymavlink's pure-Python CRC-16/MCRF4XX (when fastcrc is not installed)."""
    acc = mavcrc.x25crc()
    acc.crc = crc
    acc.accumulate(data)
    return acc.crc


#: CRC-16/MCRF4XX of ``(data, initial value)``: fastcrc's, as pymavlink uses it.
_crc16 = mavcrc.mcrf4xx or _crc16_python


def _crc_steps(byte: int) -> list[int]:
    """The CRC of one more byte: ``crc >> 8 ^ steps[crc & 0xFF]`` is ``_crc16(bytes((byte,)), crc)``."""
    out = []
    for low in range(256):
        tmp = low ^ byte
        tmp = (tmp ^ tmp << 4) & 0xFF
        out.append(tmp << 8 ^ tmp << 3 ^ tmp >> 4)
    return out


def sim_port(instance: int) -> int:
    """Sim-link UDP port of an instance (4560 + N)."""
    return SIM_PORT + instance


def system_id(instance: int) -> int:
    """MAVLink system id of an instance (1 + N)."""
    if not 0 <= instance <= 253:
        raise ValueError(f"instance must be within [0, 253], got {instance!r}")
    return 1 + instance


# ---------------------------------------------------------------------------------- codec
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
    one float32 rounding of all float fields (:data:`sitl.sensor_kernel.wire_frame`, compiled
    with the sensor arithmetic), no wire tuples.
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
    (:data:`sitl.sensor_kernel.wire_command_of`).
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


def pymavlink_message(msg_id: int, values: tuple):
    """The pymavlink message object of wire values (to hand them on to pymavlink users).

    Parameters
    ----------
    msg_id : int
    values : tuple
        Field values in wire order (see :class:`Packer`).

    Returns
    -------
    MAVLink_message
    """
    cls = mavlink2.mavlink_map[msg_id]
    fields_by_name = {}
    i = 0
    for name, length in zip(cls.ordered_fieldnames, cls.array_lengths):
        value = values[i]
        if isinstance(value, bytes):
            fields_by_name[name] = value.rstrip(b"\0")
            i += 1
        elif length:
            fields_by_name[name] = list(values[i:i + length])
            i += length
        else:
            fields_by_name[name] = value
            i += 1
    return cls(**fields_by_name)


class Packer:
    """MAVLink 2 framing for one sender: its system and component id and sequence number.

    A message is ``(message id, wire values)``: the field values in the order of the
    message's MAVLink 2 payload (pymavlink's ``unpacker`` layout: fields sorted by type
    size, extensions last, arrays flattened, a char array as one ``bytes``). Frames are
    unsigned, with the payload's trailing zero bytes cut as MAVLink 2 prescribes: byte
    for byte what pymavlink packs for the same message and sequence number.

    Per message id, payload length and sequence number it keeps the header bytes and
    their CRC, so that a message costs one ``pack`` of its payload, one CRC over the
    payload alone and a table step for the CRC extra byte.

    Parameters
    ----------
    system : int
    component : int
    cache_headers : bool
        Keep the headers (up to 1024 per message id). Off for a sender of many kinds of
        message, each sent seldom (a ground-station link): there the cache would fill
        for an hour and save little.
    native : bool
        Frame with :data:`NATIVE_CODEC` where it is built (same bytes; False: Python only,
        for tests). A message the compiled code refuses is framed in Python, which gives
        struct's result or error.
    """

    def __init__(self, system: int, component: int, cache_headers: bool = True, native: bool = True) -> None:
        for name, value in (("system", system), ("component", component)):
            if not 0 <= value <= 255:
                raise ValueError(f"{name} id must be within [0, 255], got {value!r}")
        self._system = system
        self._component = component
        self._cache_headers = cache_headers
        self._codec = NATIVE_CODEC if native else None
        self.seq = 0
        #: Per message id: (layout, CRC steps of its extra byte, {payload length << 8 |
        #: sequence number: (header bytes, CRC of the header without the magic byte)}).
        self._encodings: dict[int, tuple] = {}

    @property
    def system(self) -> int:
        """System id of the sender."""
        return self._system

    @property
    def component(self) -> int:
        """Component id of the sender."""
        return self._component

    def _encoding(self, msg_id: int) -> tuple:
        enc = self._encodings[msg_id] = (_LAYOUTS[msg_id], _crc_steps(_CRC_EXTRA[msg_id][0]), {})
        return enc

    def _header(self, msg_id: int, key: int) -> tuple[bytes, int]:
        headers = self._encodings[msg_id][2]
        if len(headers) >= _HEADERS_KEPT:
            headers.clear()  # a message of many lengths (text): keep the memory bounded
        head = bytes((_MAGIC_V2, key >> 8, 0, 0, key & 0xFF, self._system, self._component, msg_id & 0xFF,
                      (msg_id >> 8) & 0xFF, msg_id >> 16))
        out = (head, _crc16(head[1:], 0xFFFF))
        if self._cache_headers:
            headers[key] = out
        return out

    def pack(self, messages: Iterable[tuple[int, tuple]]) -> bytes:
        """Pack messages into one datagram, one sequence number each."""
        codec = self._codec
        if codec is not None and messages.__class__ in (list, tuple):
            try:
                data, self.seq = codec.pack(self._system, self._component, self.seq & 0xFF, messages)
                return data
            except Exception:  # noqa: BLE001 - a value the compiled code does not take: struct decides
                pass
        return self._pack_python(messages)

    def _pack_python(self, messages: Iterable[tuple[int, tuple]]) -> bytes:
        parts = []
        seq = self.seq & 0xFF
        encodings = self._encodings
        for msg_id, values in messages:
            layout, extra_steps, headers = encodings.get(msg_id) or self._encoding(msg_id)
            payload = layout.pack(*values).rstrip(b"\0") or b"\0"
            key = len(payload) << 8 | seq
            head, crc = headers.get(key) or self._header(msg_id, key)
            crc = _crc16(payload, crc)
            parts += (head, payload, _CRC.pack(crc >> 8 ^ extra_steps[crc & 0xFF]))
            seq = (seq + 1) & 0xFF
        self.seq = seq
        return b"".join(parts)


class QuantisedAutopilot:
    """An in-process autopilot that sees and answers exactly what it would over the link.

    Wrap the autopilot (anything with ``step(frame) -> ActuatorCommand``) before handing
    it to :class:`sitl.inprocess.InProcessSim`, so that the in-process and two-process
    modes give bit-identical trajectories.

    Parameters
    ----------
    autopilot : object
    scale : ActuatorScale
        Full scale of the normalised actuator channels (the nominal airframe's).
    """

    def __init__(self, autopilot, scale: ActuatorScale) -> None:
        self.autopilot = autopilot
        self.scale = scale

    def step(self, frame: SensorFrame) -> ActuatorCommand:
        """Quantise the frame, step the autopilot, quantise its command."""
        return quantise_command(self.autopilot.step(quantise_frame(frame)), self.scale)


# ---------------------------------------------------------------------------------- command line
def parse_home(spec: str) -> Home:
    """``"lat,lon,alt"`` (degrees, degrees, metres AMSL) as a :class:`Home`."""
    try:
        lat, lon, alt = (float(v) for v in spec.split(","))
    except ValueError:
        raise ValueError(f"home must be 'lat,lon,alt', got {spec!r}") from None
    return Home(lat, lon, alt)


def positive_float(text: str) -> float:
    """argparse type: a finite positive number."""
    value = float(text)
    if not (math.isfinite(value) and value > 0.0):
        raise argparse.ArgumentTypeError(f"must be positive, got {text}")
    return value


def nonnegative_float(text: str) -> float:
    """argparse type: a finite number >= 0."""
    value = float(text)
    if not (math.isfinite(value) and value >= 0.0):
        raise argparse.ArgumentTypeError(f"must be >= 0, got {text}")
    return value


def parse_cpus(text: str) -> frozenset[int]:
    """argparse type: a CPU list such as ``0``, ``0,1`` or ``0-3`` (as ``taskset -c`` takes it)."""
    cpus = set()
    try:
        for part in text.split(","):
            first, _, last = part.partition("-")
            low, high = int(first), int(last or first)
            if not 0 <= low <= high:
                raise ValueError
            cpus.update(range(low, high + 1))
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a CPU list such as 0, 0,1 or 0-3, got {text!r}") from None
    return frozenset(cpus)


def pin_cpus(cpus: Iterable[int] | None) -> None:
    """Restrict this process to ``cpus`` (None: leave the placement to the scheduler).

    The lockstep hands over twice per frame; within one CPU a hand-over is a context
    switch, across two it is the wake-up of an idle virtual CPU, which on the project's
    VMs goes through the host (vehicle and autopilot pinned to different CPUs ran 30-40 %
    slower). Left alone, the scheduler mostly keeps the two together by itself; pinning
    pays when several simulations share the machine: give each pair its own CPU.

    Raises
    ------
    LinkError
        If the CPUs do not exist, are not allowed to this process or the platform cannot pin.
    """
    if cpus is None:
        return
    wanted = sorted(cpus)
    try:
        os.sched_setaffinity(0, wanted)
    except (OSError, ValueError, AttributeError) as exc:
        raise LinkError(f"cannot pin to CPU {','.join(map(str, wanted))}: {getattr(exc, 'strerror', None) or exc}"
                        f" (CPUs allowed: {_allowed_cpus()})") from exc
    log.debug("pinned to CPU %s", ",".join(map(str, wanted)))


#: The busy-poll of ``--spin auto`` (the default): longer than a lockstep round trip at
#: ``--speedup 0`` (about 100 µs), short against a 4 ms frame.
SPIN_AUTO_S = 0.0002


def parse_spin(text: str) -> tuple[float, bool]:
    """argparse type of ``--spin``: ``auto`` or seconds >= 0, as ``(seconds, adaptive)``.

    ``auto`` busy-polls :data:`SPIN_AUTO_S` while the peer answers within it (see
    :class:`UdpEndpoint`); seconds busy-poll that long before every blocking receive.
    """
    if text.strip().lower() == "auto":
        return SPIN_AUTO_S, True
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not (math.isfinite(value) and 0.0 <= value <= 1.0):
        raise argparse.ArgumentTypeError(f"must be 'auto' or seconds within [0, 1], got {text!r}")
    return value, False


def format_spin(spin: tuple[float, bool]) -> str:
    """The ``--spin`` text of a :func:`parse_spin` value."""
    return "auto" if spin[1] else repr(spin[0])


def _allowed_cpus() -> str:
    try:
        return ",".join(map(str, sorted(os.sched_getaffinity(0))))
    except (OSError, AttributeError):
        return "unknown"


def add_link_options(parser: argparse.ArgumentParser) -> None:
    """Sim-link options shared by ``mmc-vehicle`` and ``mmc-autopilot``."""
    parser.add_argument("-i", "--instance", type=int, default=0,
                        help="instance N: sim port 4560+N, system id 1+N")
    parser.add_argument("--peer-timeout", type=positive_float, default=1.5,
                        help="wall-clock seconds without the peer before giving up with an error (default 1.5)")
    parser.add_argument("--start-timeout", type=positive_float, default=30.0,
                        help="wall-clock seconds to wait for the peer to appear")
    parser.add_argument("--spin", type=parse_spin, default=(SPIN_AUTO_S, True), metavar="auto|S",
                        help="busy-poll the socket before blocking: auto (default: 0.2 ms while the peer answers "
                             "within it, as at --speedup 0), S seconds before every receive, 0 never")
    parser.add_argument("--cpu", type=parse_cpus,
                        help="pin the program to these CPUs, e.g. 0 (give both programs the same ones: a hand-over "
                             "between two CPUs costs a wake-up; default: the scheduler places them)")
    parser.add_argument("--stats-json", help="write the link counters and the outcome to this JSON file at exit")
    parser.add_argument("--test-drop-rate", type=float, default=0.0,
                        help="TEST ONLY: drop this fraction of outgoing sim-link datagrams")
    parser.add_argument("--test-drop-seed", type=int, default=1, help="TEST ONLY: seed of the dropped datagrams")


def write_stats(path: str | None, payload: dict) -> None:
    """Write the outcome of a run as JSON (no-op without a path)."""
    if path:
        try:
            Path(path).write_text(json.dumps(payload, indent=1, sort_keys=True), encoding="utf-8")
        except OSError as exc:
            log.error("cannot write %s: %s", path, exc)


# ---------------------------------------------------------------------------------- transport
class StopRequested(Exception):
    """SIGTERM or SIGINT asked the program to stop (raised in the main thread)."""

    def __init__(self, signum: int) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


def install_stop_handlers() -> None:
    """Make SIGTERM and SIGINT raise :class:`StopRequested` in the main thread."""
    def handler(signum, _frame):
        raise StopRequested(signum)

    signal.signal(signal.SIGTERM, handler)
    signal.signal(signal.SIGINT, handler)


class LinkError(RuntimeError):
    """The sim link cannot go on (the message says why, for the log and the user)."""


class LinkTimeout(LinkError):
    """The peer stopped answering within the configured wall-clock timeout."""


class PeerAborted(LinkError):
    """The peer announced that it is stopping before the end of the run."""


@dataclass
class LinkStats:
    """Counters of one end of the sim link (bad input is counted, never fatal).

    Attributes
    ----------
    datagrams_in, datagrams_out : int
        Datagrams received and sent (re-sends included, injected drops excluded).
    malformed : int
        Datagrams with bytes that are no valid MAVLink frame: garbage, bad CRC,
        truncated or oversized frames.
    not_mavlink2 : int
        MAVLink 1 frames.
    wrong_system : int
        Valid frames from another system or component.
    unexpected_message : int
        Valid frames with a message id this end does not take on the sim link.
    foreign_source : int
        Datagrams with valid frames from an address that is not the peer.
    incomplete : int
        Frame datagrams without the parts of a frame (autopilot end).
    duplicates : int
        Frames or answers seen again (re-sends), detected by ``time_usec``.
    stale : int
        Frames or answers older than the current one.
    resent : int
        Datagrams sent again after the re-send timeout (vehicle end) or answers sent
        again for a duplicate frame (autopilot end).
    injected_drops : int
        Outgoing datagrams dropped on purpose (test-only loss injection).
    send_errors : int
        Sends the operating system refused.
    """

    datagrams_in: int = 0
    datagrams_out: int = 0
    malformed: int = 0
    not_mavlink2: int = 0
    wrong_system: int = 0
    unexpected_message: int = 0
    foreign_source: int = 0
    incomplete: int = 0
    duplicates: int = 0
    stale: int = 0
    resent: int = 0
    injected_drops: int = 0
    send_errors: int = 0

    @property
    def bad_input(self) -> int:
        """Everything ignored as bad input."""
        return (self.malformed + self.not_mavlink2 + self.wrong_system + self.unexpected_message
                + self.foreign_source + self.incomplete)

    def as_dict(self) -> dict:
        """All counters, plus ``bad_input``."""
        out = {f.name: getattr(self, f.name) for f in fields(self)}
        out["bad_input"] = self.bad_input
        return out


class DatagramParser:
    """Parse one datagram at a time; keep only valid input from the peer, count the rest.

    Each datagram is parsed on its own, so a truncated frame never swallows the start of
    the next datagram. The checks are pymavlink's robust parsing, in its order: bytes
    that start no frame, a bad CRC, unknown incompatibility flags or a frame cut short
    make the datagram ``malformed`` (once); a valid MAVLink 1 frame is ``not_mavlink2``;
    a message id outside the dialect or not taken on this end is ``unexpected_message``;
    a valid frame from another system or component is ``wrong_system``. Signatures are
    not checked (the sim link does not sign).

    A datagram of unsigned MAVLink 2 frames that are all valid, from the peer and taken
    on this end (what the peer sends every frame) takes a fast path: one lookup of the
    header's system, component and message id per frame, the CRC, and an unpack of the
    payload as it came (compiled, :data:`NATIVE_CODEC`, where it is built). Anything else
    is parsed again from its start by the checks above, so every result and counter is
    theirs.

    Parameters
    ----------
    system : int
        System id the peer must use.
    component : int
        Component id the peer must use.
    accepted : iterable of int
        Message ids taken on this end; any other valid message is counted and dropped.
    stats : LinkStats
    native : bool
        Take the fast path in compiled code where it is built (False: Python only, for tests).
    """

    def __init__(self, system: int, component: int, accepted: Iterable[int], stats: LinkStats,
                 native: bool = True) -> None:
        self._system = system
        self._component = component
        self._accepted = frozenset(accepted)
        self._codec = NATIVE_CODEC if native and 0 <= system <= 255 and 0 <= component <= 255 else None
        unknown = self._accepted - _LAYOUTS.keys()
        if unknown:
            raise ValueError(f"message ids {sorted(unknown)} are not in the MAVLink dialect")
        self.stats = stats
        #: Header bytes 5-9 (system, component, message id) of a frame the fast path takes:
        #: (message id, layout, CRC extra byte, how to unpack each of the 256 payload lengths:
        #: :func:`_truncated_layouts`, then the layout itself for payloads longer than it).
        #: Only the Python fast path uses it.
        self._fast: dict[bytes, tuple] = {}
        if self._codec is None and 0 <= system <= 255 and 0 <= component <= 255:
            for msg_id in self._accepted:
                layout = _LAYOUTS[msg_id]
                truncated = _truncated(msg_id)
                key = bytes((system, component, msg_id & 0xFF, (msg_id >> 8) & 0xFF, msg_id >> 16))
                self._fast[key] = (msg_id, layout, _CRC_EXTRA[msg_id],
                                   truncated + [(layout, ())] * (256 - len(truncated)))

    @property
    def system(self) -> int:
        """System id the peer must use."""
        return self._system

    @property
    def component(self) -> int:
        """Component id the peer must use."""
        return self._component

    @property
    def accepted(self) -> frozenset[int]:
        """Message ids taken on this end."""
        return self._accepted

    def parse(self, data: bytes) -> list[tuple[int, tuple]]:
        """The valid, accepted messages of one datagram as ``(message id, wire values)``, in order."""
        if data.__class__ is not bytes:
            data = bytes(data)
        codec = self._codec
        if codec is not None:
            out = codec.parse(data, self._system, self._component, self._accepted)
            return out if out is not None else self._parse(data)
        fast = self._fast
        out = []
        end = len(data)
        pos = 0
        while pos < end:
            entry = fast.get(data[pos + 5:pos + 10])
            if entry is None or data[pos] != _MAGIC_V2 or data[pos + 2]:
                return self._parse(data)
            start = pos + _HEADER_V2_LEN
            crc_at = start + data[pos + 1]
            pos = crc_at + _CRC_LEN
            if pos > end:
                return self._parse(data)
            msg_id, layout, extra, truncated = entry
            if _crc16(data[start - 9:crc_at] + extra, 0xFFFF) != data[crc_at] | data[crc_at + 1] << 8:
                return self._parse(data)
            prefix, rest = truncated[crc_at - start]
            if prefix is None:
                out.append((msg_id, layout.unpack(data[start:crc_at] + rest)))
            else:
                out.append((msg_id, prefix.unpack_from(data, start) + rest))
        return out

    def _parse(self, data: bytes) -> list[tuple[int, tuple]]:
        """:meth:`parse` by the general checks, counting every bad input."""
        stats = self.stats
        accepted = self._accepted
        out = []
        end = len(data)
        pos = 0
        malformed = False
        while pos < end:
            magic = data[pos]
            if magic == _MAGIC_V2:
                if pos + _MIN_FRAME_V2 > end:
                    malformed = True
                    break
                length, flags = data[pos + 1], data[pos + 2]
                crc_at = pos + _HEADER_V2_LEN + length
                after = crc_at + _CRC_LEN + (_SIGNATURE_LEN if flags & _IFLAG_SIGNED else 0)
                if after > end:
                    malformed = True
                    break
                msg_id = data[pos + 7] | data[pos + 8] << 8 | data[pos + 9] << 16
                extra = _CRC_EXTRA.get(msg_id)
                if flags & ~_IFLAG_SIGNED:
                    malformed = True
                elif extra is None:
                    stats.unexpected_message += 1
                elif _crc16(data[pos + 1:crc_at] + extra, 0xFFFF) != data[crc_at] | data[crc_at + 1] << 8:
                    malformed = True
                elif data[pos + 5] != self._system or data[pos + 6] != self._component:
                    stats.wrong_system += 1
                elif msg_id not in accepted:
                    stats.unexpected_message += 1
                else:
                    layout = _LAYOUTS[msg_id]
                    payload = data[pos + _HEADER_V2_LEN:crc_at]
                    if length < layout.size:
                        payload += bytes(layout.size - length)
                    out.append((msg_id, layout.unpack_from(payload)))
                pos = after
            elif magic == _MAGIC_V1:
                if pos + _MIN_FRAME_V1 > end:
                    malformed = True
                    break
                crc_at = pos + _HEADER_V1_LEN + data[pos + 1]
                if crc_at + _CRC_LEN > end:
                    malformed = True
                    break
                extra = _CRC_EXTRA.get(data[pos + 5])
                crc = data[crc_at] | data[crc_at + 1] << 8
                if extra is None or _crc16(data[pos + 1:crc_at] + extra, 0xFFFF) == crc:
                    stats.not_mavlink2 += 1
                else:
                    malformed = True
                pos = crc_at + _CRC_LEN
            else:
                malformed = True
                pos += 1
                while pos < end and data[pos] != _MAGIC_V2 and data[pos] != _MAGIC_V1:
                    pos += 1
        if malformed:
            stats.malformed += 1
        return out


class UdpEndpoint:
    """A loopback UDP socket with a spin-then-block receive and test-only loss injection.

    A waiting receive is one blocking ``recvfrom`` bounded by the kernel's receive
    timeout (``SO_RCVTIMEO``, set in whole milliseconds and only when it changes), not a
    ``poll`` and then a ``recvfrom``: one system call instead of two or three per frame
    and end, which the lockstep pays twice per frame.

    Parameters
    ----------
    port : int
        Local port to bind on 127.0.0.1 (0: any free port).
    stats : LinkStats
    spin_s : float
        Busy-poll this long before blocking (cuts the wake-up latency when the peer
        answers quickly; 0 disables spinning).
    spin_adaptive : bool
        Spin only while the peer answers within ``spin_s``: a receive that waited longer
        (real-time pacing, a paused peer) turns spinning off until one completes within
        ``spin_s`` again, so a program waiting out a 4 ms frame does not busy-poll.
    drop_rate : float
        Test only: probability of dropping each outgoing datagram.
    drop_seed : int
        Test only: seed of the drop decisions (they do not depend on wall time).
    """

    def __init__(self, port: int, stats: LinkStats, spin_s: float = 0.0, drop_rate: float = 0.0,
                 drop_seed: int = 0, spin_adaptive: bool = False) -> None:
        if not 0.0 <= drop_rate < 1.0:
            raise ValueError(f"drop rate must be within [0, 1), got {drop_rate!r}")
        if not 0.0 <= spin_s <= 1.0:
            raise ValueError(f"spin time must be within [0, 1] s, got {spin_s!r}")
        self.stats = stats
        self.spin_s = spin_s
        self.spin_adaptive = spin_adaptive
        #: Whether the next waiting receive spins first (adaptive: the last one was quick).
        self.spinning = spin_s > 0.0
        self.drop_rate = drop_rate
        self._drop = random.Random(drop_seed) if drop_rate > 0.0 else None
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self.sock.bind((HOST, port))
        except OSError as exc:
            self.sock.close()
            raise LinkError(f"cannot bind udp {HOST}:{port}: {exc.strerror or exc} "
                            f"(another instance running? use -i N for another port)") from exc
        self.sock.setblocking(True)
        self.address = self.sock.getsockname()
        self._timeout_ms = 0  # the SO_RCVTIMEO set; 0 (block forever) is never set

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
        if self.spinning:
            spin_end = start + min(self.spin_s, timeout_s)
            yield_cpu = os.sched_yield
            while clock() < spin_end:
                got = self._try_recv()
                if got is not None:
                    return got
                yield_cpu()  # let ksoftirqd deliver loopback packets when both ends spin
        got = self._blocking_receive(deadline)
        if self.spin_adaptive:
            self.spinning = got is not None and clock() - start <= self.spin_s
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


class VehicleLink:
    """The vehicle end of the lockstep: send a frame, wait for its answer, recover losses.

    Parameters
    ----------
    instance : int
        Instance number N: binds UDP 127.0.0.1:4560+N, expects system id 1+N.
    port : int, optional
        Overrides the sim port (0: any free port, for tests).
    resend_s : float
        Wall-clock time after which an unanswered frame is sent again.
    timeout_s : float
        Wall-clock time without the answer after which the autopilot is declared gone.
    start_timeout_s : float
        Wall-clock time to wait for the autopilot's first heartbeat.
    spin_s, spin_adaptive : float, bool
        Busy-poll time of each receive, and whether only while the peer answers within it
        (see :class:`UdpEndpoint`).
    drop_rate, drop_seed : float, int
        Test only: injected loss of outgoing datagrams.
    """

    def __init__(self, instance: int = 0, port: int | None = None, resend_s: float = 0.005,
                 timeout_s: float = 1.5, start_timeout_s: float = 30.0, spin_s: float = 0.0, drop_rate: float = 0.0,
                 drop_seed: int = 0, spin_adaptive: bool = False) -> None:
        for name, value in (("resend_s", resend_s), ("timeout_s", timeout_s), ("start_timeout_s", start_timeout_s)):
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"{name} must be positive, got {value!r}")
        self.instance = instance
        self.system = system_id(instance)
        self.resend_s = resend_s
        self.timeout_s = timeout_s
        self.start_timeout_s = start_timeout_s
        self.stats = LinkStats()
        self.packer = Packer(self.system, VEHICLE_COMPONENT)
        self.parser = DatagramParser(self.system, AUTOPILOT_COMPONENT,
                                     (ID_HIL_ACTUATOR_CONTROLS, ID_HEARTBEAT, ID_STATUSTEXT), self.stats)
        self.endpoint = UdpEndpoint(sim_port(instance) if port is None else port, self.stats, spin_s,
                                    drop_rate, drop_seed, spin_adaptive)
        self.address = self.endpoint.address
        self.peer: tuple[str, int] | None = None
        #: Set when the autopilot announced the end of the run: its STATUSTEXT, or "".
        self.peer_finished: str | None = None
        self._peer_text = ""

    def wait_for_autopilot(self) -> tuple[str, int]:
        """Wait for the autopilot's HEARTBEAT and lock onto its address.

        Raises
        ------
        LinkTimeout
            If no heartbeat arrives within ``start_timeout_s``.
        """
        log.info("waiting for the autopilot on udp %s:%d (system id %d)", *self.address, self.system)
        deadline = time.perf_counter() + self.start_timeout_s
        while True:
            got = self.endpoint.receive(max(0.0, deadline - time.perf_counter()))
            if got is not None:
                data, address = got
                for msg_id, values in self.parser.parse(data):
                    if msg_id == ID_HEARTBEAT and heartbeat_status(values) not in (
                            mavlink2.MAV_STATE_POWEROFF, mavlink2.MAV_STATE_FLIGHT_TERMINATION):
                        self.peer = address
                        log.info("autopilot connected from udp %s:%d", *address)
                        return address
            if time.perf_counter() >= deadline:
                raise LinkTimeout(f"no autopilot heartbeat on udp {self.address[0]}:{self.address[1]} within "
                                  f"{self.start_timeout_s:g} s: is mmc-autopilot running with -i {self.instance}?")

    def exchange(self, messages: Sequence[tuple[int, tuple]], time_usec: int,
                 while_waiting: Callable[[], None] | None = None) -> tuple:
        """Send one frame datagram and return the wire values of the HIL_ACTUATOR_CONTROLS answering it.

        Re-sends the same datagram every ``resend_s`` until the answer with this
        ``time_usec`` arrives; older answers (to re-sends) are counted and ignored.
        ``while_waiting``, if given, is called once right after the first send (work that
        can overlap the autopilot's step).

        Raises
        ------
        LinkTimeout
            If no answer arrives within ``timeout_s``.
        PeerAborted
            If the autopilot announces it is stopping.
        """
        if self.peer is None:
            raise LinkError("exchange before the autopilot connected")
        data = self.packer.pack(messages)
        peer = self.peer
        endpoint = self.endpoint
        stats = self.stats
        clock = time.perf_counter
        endpoint.send(data, peer)
        start = clock()
        if while_waiting is not None:
            while_waiting()
        deadline = start + self.timeout_s
        next_resend = start + self.resend_s
        while True:
            got = endpoint.receive(max(0.0, min(next_resend, deadline) - clock()))
            if got is not None:
                answer = self._handle(got, time_usec)
                if answer is not None:
                    return answer
            now = clock()
            if now >= deadline:
                got = endpoint.receive(0.0)
                if got is not None and (answer := self._handle(got, time_usec)) is not None:
                    return answer
                raise LinkTimeout(
                    f"autopilot at udp {peer[0]}:{peer[1]} stopped answering: no HIL_ACTUATOR_CONTROLS for the frame "
                    f"of t = {time_usec * 1e-6:.3f} s (time_usec {time_usec}) within {self.timeout_s:g} s wall clock "
                    f"({stats.resent} re-sends so far)")
            if now >= next_resend:
                endpoint.send(data, peer)
                stats.resent += 1
                next_resend = now + self.resend_s

    def _handle(self, got, time_usec: int):
        data, address = got
        msgs = self.parser.parse(data)
        if not msgs:
            return None
        if address != self.peer:
            self.stats.foreign_source += 1
            return None
        answer = None
        for msg_id, values in msgs:
            if msg_id == ID_HIL_ACTUATOR_CONTROLS:
                t = values[0]
                if t == time_usec:
                    if answer is None:
                        answer = values
                    else:
                        self.stats.duplicates += 1
                elif t < time_usec:
                    self.stats.stale += 1
                else:
                    self.stats.unexpected_message += 1
            elif msg_id == ID_STATUSTEXT:
                self._peer_text = statustext_text(values)
            elif msg_id == ID_HEARTBEAT:
                status = heartbeat_status(values)
                if status == mavlink2.MAV_STATE_POWEROFF:
                    self.peer_finished = self._peer_text
                elif status == mavlink2.MAV_STATE_FLIGHT_TERMINATION:
                    raise PeerAborted(f"autopilot aborted the run: {self._peer_text or 'no reason given'}")
        if answer is None and self.peer_finished is not None:
            raise PeerAborted(f"autopilot ended the run outside the lockstep: {self.peer_finished or 'no reason'}")
        return answer

    def notify(self, finished: bool, text: str, repeats: int = 3) -> None:
        """Tell the autopilot the run ended (``finished``) or is aborted; sent a few times."""
        if self.peer is None:
            return
        data = self.packer.pack(notice_messages(VEHICLE_COMPONENT, finished, text))
        for _ in range(repeats):
            self.endpoint.send(data, self.peer)

    def close(self) -> None:
        """Close the socket."""
        self.endpoint.close()
