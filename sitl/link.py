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
  inputs and the plant bit-identical commands;
* the transport: :class:`DatagramParser` (one datagram at a time, every bad input
  counted in :class:`LinkStats`), :class:`UdpEndpoint` (loopback socket, spin-then-poll
  receive, test-only injected loss) and :class:`VehicleLink` (the vehicle's lockstep
  with re-send, duplicate detection and the peer watchdog).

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
import select
import signal
import socket
import time
from array import array
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Iterable, Sequence

from pymavlink.dialects.v20 import common as mavlink2

from .geodesy import Home, geodetic_to_ned, ned_to_geodetic
from .messages import ActuatorCommand, GpsFix, PoseFix, SensorFrame, TruthState

__all__ = [
    "ActuatorScale", "add_link_options", "AUTOPILOT_COMPONENT", "command_from_message", "command_message",
    "DatagramParser", "EXIT_ERROR", "EXIT_OK", "EXIT_PEER_ABORTED", "EXIT_PEER_TIMEOUT", "EXIT_USAGE",
    "frame_from_messages", "frame_messages", "heartbeat_message", "HilTruth", "HOST", "install_stop_handlers",
    "LinkError", "LinkStats", "LinkTimeout", "nonnegative_float", "notice_messages", "pack_messages", "parse_home",
    "PeerAborted", "positive_float", "quantise_command", "quantise_frame", "QuantisedAutopilot", "sim_port",
    "SIM_PORT", "StopRequested", "system_id", "truth_from_message", "truth_message", "UdpEndpoint",
    "VEHICLE_COMPONENT", "VehicleLink", "write_stats",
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
_ZEROS12 = [0.0] * 12
_ZEROS15 = [0.0] * 15
_ZEROS28 = [0.0] * 28
_UINT16_UNKNOWN = 65535
_RECV_BUFFER = 2048

ID_HEARTBEAT = mavlink2.MAVLINK_MSG_ID_HEARTBEAT
ID_STATUSTEXT = mavlink2.MAVLINK_MSG_ID_STATUSTEXT
ID_HIL_SENSOR = mavlink2.MAVLINK_MSG_ID_HIL_SENSOR
ID_HIL_GPS = mavlink2.MAVLINK_MSG_ID_HIL_GPS
ID_ATT_POS_MOCAP = mavlink2.MAVLINK_MSG_ID_ATT_POS_MOCAP
ID_ACTUATOR_OUTPUT_STATUS = mavlink2.MAVLINK_MSG_ID_ACTUATOR_OUTPUT_STATUS
ID_HIL_STATE_QUATERNION = mavlink2.MAVLINK_MSG_ID_HIL_STATE_QUATERNION
ID_HIL_ACTUATOR_CONTROLS = mavlink2.MAVLINK_MSG_ID_HIL_ACTUATOR_CONTROLS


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


def _to_int(value: float, scale: float, low: int, high: int, invalid: int) -> int:
    x = value * scale
    if x != x:
        return invalid
    if x <= low:
        return low
    if x >= high:
        return high
    return int(round(x))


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


def frame_messages(frame: SensorFrame) -> list:
    """The MAVLink messages of one frame, HIL_SENSOR last.

    Float fields are already rounded to float32 and integer fields scaled and clamped,
    so packing them is exact and :func:`frame_from_messages` on the receiving end sees
    the same numbers as on this end.

    Returns
    -------
    list of MAVLink_message
        [HIL_GPS], [ATT_POS_MOCAP], ACTUATOR_OUTPUT_STATUS, HIL_SENSOR.
    """
    ax, ay, az = frame.accel_frd_m_s2
    gx, gy, gz = frame.gyro_frd_rad_s
    mx, my, mz = frame.mag_frd_gauss
    chi, ups = frame.servo_position_m
    o1, o2 = frame.rotor_speed_rad_s
    v = _f32((ax, ay, az, gx, gy, gz, mx, my, mz, frame.baro_pressure_pa / 100.0, frame.baro_altitude_m,
              frame.temperature_c, o1, o2, chi, ups))
    updated = FIELDS_IMU | (FIELDS_MAG if frame.mag_updated else 0) | (FIELDS_BARO if frame.baro_updated else 0)
    t = frame.time_us
    out = []
    if frame.gps is not None:
        out.append(_gps_message(frame.gps))
    if frame.pose is not None:
        out.append(_pose_message(frame.pose))
    out.append(mavlink2.MAVLink_actuator_output_status_message(t, FEEDBACK_ACTIVE, v[12:16] + _ZEROS28))
    out.append(mavlink2.MAVLink_hil_sensor_message(t, v[0], v[1], v[2], v[3], v[4], v[5], v[6], v[7], v[8], v[9],
                                                   0.0, v[10], v[11], updated, 0))
    return out


def _gps_message(fix: GpsFix):
    vn, ve, vd = fix.vel_ned_m_s
    speed = math.hypot(vn, ve)
    if speed > 0.05:
        cog = _to_int(math.degrees(math.atan2(ve, vn)) % 360.0, 100.0, 0, 35999, _UINT16_UNKNOWN)
    else:
        cog = _UINT16_UNKNOWN
    return mavlink2.MAVLink_hil_gps_message(
        fix.time_us, int(fix.fix_type),
        _to_int(fix.lat_deg, 1e7, -900000000, 900000000, 0),
        _to_int(fix.lon_deg, 1e7, -1800000000, 1800000000, 0),
        _to_int(fix.alt_m, 1000.0, -2**31, 2**31 - 1, 0),
        _to_int(fix.eph_m, 100.0, 0, 65534, _UINT16_UNKNOWN),
        _to_int(fix.epv_m, 100.0, 0, 65534, _UINT16_UNKNOWN),
        _to_int(speed, 100.0, 0, 65534, _UINT16_UNKNOWN),
        _to_int(vn, 100.0, -32767, 32767, 0),
        _to_int(ve, 100.0, -32767, 32767, 0),
        _to_int(vd, 100.0, -32767, 32767, 0),
        cog, min(max(int(fix.satellites_visible), 0), 254), 0, 0,
    )


def _pose_message(pose: PoseFix):
    pn, pe, pd = pose.position_ned_m
    v = _f32((*pose.quaternion_wxyz, pn, pe, pd, pose.position_std_m ** 2, pose.attitude_std_rad ** 2))
    pv, av = v[7], v[8]
    # Upper triangle of the 6x6 pose covariance (x y z roll pitch yaw), row-major.
    cov = [pv, 0.0, 0.0, 0.0, 0.0, 0.0, pv, 0.0, 0.0, 0.0, 0.0, pv, 0.0, 0.0, 0.0, av, 0.0, 0.0, av, 0.0, av]
    return mavlink2.MAVLink_att_pos_mocap_message(pose.time_us, v[0:4], v[4], v[5], v[6], cov)


def _gps_from_message(m) -> GpsFix:
    eph = m.eph / 100.0 if m.eph != _UINT16_UNKNOWN else math.nan
    epv = m.epv / 100.0 if m.epv != _UINT16_UNKNOWN else math.nan
    return GpsFix(m.time_usec, m.lat / 1e7, m.lon / 1e7, m.alt / 1000.0, (m.vn / 100.0, m.ve / 100.0, m.vd / 100.0),
                  eph, epv, m.fix_type, m.satellites_visible)


def _pose_from_message(m) -> PoseFix:
    q = m.q
    cov = m.covariance
    pos_std = math.sqrt(cov[0]) if cov[0] >= 0 else math.nan
    att_std = math.sqrt(cov[15]) if cov[15] >= 0 else math.nan
    return PoseFix(m.time_usec, (m.x, m.y, m.z), (q[0], q[1], q[2], q[3]), pos_std, att_std)


def frame_from_messages(sensor, feedback, gps=None, pose=None) -> SensorFrame:
    """Rebuild the :class:`SensorFrame` of one frame datagram.

    Parameters
    ----------
    sensor : MAVLink_hil_sensor_message
    feedback : MAVLink_actuator_output_status_message
        Servo and rotor-speed feedback of the same ``time_usec``.
    gps : MAVLink_hil_gps_message, optional
    pose : MAVLink_att_pos_mocap_message, optional
    """
    s = sensor
    act = feedback.actuator
    updated = s.fields_updated
    return SensorFrame(
        s.time_usec, (s.xacc, s.yacc, s.zacc), (s.xgyro, s.ygyro, s.zgyro), (s.xmag, s.ymag, s.zmag),
        s.abs_pressure * 100.0, s.pressure_alt, s.temperature, (act[FB_CHI], act[FB_UPSILON]),
        (act[FB_ROTOR1], act[FB_ROTOR2]), bool(updated & FIELDS_MAG), bool(updated & FIELDS_BARO),
        _gps_from_message(gps) if gps is not None else None, _pose_from_message(pose) if pose is not None else None,
    )


def quantise_frame(frame: SensorFrame) -> SensorFrame:
    """The frame exactly as the autopilot rebuilds it from the wire."""
    msgs = frame_messages(frame)
    gps = pose = None
    for m in msgs[:-2]:
        if m._header.msgId == ID_HIL_GPS:
            gps = m
        else:
            pose = m
    return frame_from_messages(msgs[-1], msgs[-2], gps, pose)


def command_message(command: ActuatorCommand, time_usec: int, scale: ActuatorScale):
    """HIL_ACTUATOR_CONTROLS answering the frame of ``time_usec`` (normalised channels)."""
    o1, o2 = command.rotor_speed_rad_s
    chi, ups = command.mass_position_m
    c = _f32((o1 / scale.rotor_max_rad_s, o2 / scale.rotor_max_rad_s, chi / scale.mass_travel_m,
              ups / scale.mass_travel_m))
    mode = _MODE_ARMED if command.armed else _MODE_DISARMED
    return mavlink2.MAVLink_hil_actuator_controls_message(time_usec, c + _ZEROS12, mode,
                                                          mavlink2.HIL_ACTUATOR_CONTROLS_FLAGS_LOCKSTEP)


def command_from_message(msg, scale: ActuatorScale) -> ActuatorCommand:
    """The :class:`ActuatorCommand` an HIL_ACTUATOR_CONTROLS carries (SI units)."""
    c = msg.controls
    rmax, travel = scale.rotor_max_rad_s, scale.mass_travel_m
    return ActuatorCommand((c[CH_ROTOR1] * rmax, c[CH_ROTOR2] * rmax), (c[CH_CHI] * travel, c[CH_UPSILON] * travel),
                           bool(msg.mode & mavlink2.MAV_MODE_FLAG_SAFETY_ARMED))


def quantise_command(command: ActuatorCommand, scale: ActuatorScale) -> ActuatorCommand:
    """The command exactly as the vehicle rebuilds it from the wire."""
    return command_from_message(command_message(command, 0, scale), scale)


@dataclass(frozen=True, slots=True)
class HilTruth:
    """Ground truth as HIL_STATE_QUATERNION carries it (for logs and comparison only)."""

    time_us: int
    position_ned_m: tuple[float, float, float]
    velocity_ned_m_s: tuple[float, float, float]
    quaternion_wxyz: tuple[float, float, float, float]
    angular_velocity_frd_rad_s: tuple[float, float, float]


def truth_message(truth: TruthState, home: Home):
    """HIL_STATE_QUATERNION of a :class:`TruthState` (positions via ``home``)."""
    lat, lon, alt = ned_to_geodetic(home, *truth.position_ned_m)
    vn, ve, vd = truth.velocity_ned_m_s
    wn, we, wd = truth.wind_ned_m_s
    airspeed = math.sqrt((vn - wn) ** 2 + (ve - we) ** 2 + (vd - wd) ** 2)
    fx, fy, fz = truth.specific_force_imu_frd_m_s2
    v = _f32((*truth.quaternion_wxyz, *truth.angular_velocity_frd_rad_s))
    mg = 1000.0 / _STANDARD_GRAVITY
    return mavlink2.MAVLink_hil_state_quaternion_message(
        round(truth.time_s * 1e6), v[0:4], v[4], v[5], v[6],
        _to_int(lat, 1e7, -900000000, 900000000, 0), _to_int(lon, 1e7, -1800000000, 1800000000, 0),
        _to_int(alt, 1000.0, -2**31, 2**31 - 1, 0),
        _to_int(vn, 100.0, -32767, 32767, 0), _to_int(ve, 100.0, -32767, 32767, 0),
        _to_int(vd, 100.0, -32767, 32767, 0),
        _to_int(airspeed, 100.0, 0, 65534, 0), _to_int(airspeed, 100.0, 0, 65534, 0),
        _to_int(fx, mg, -32767, 32767, 0), _to_int(fy, mg, -32767, 32767, 0), _to_int(fz, mg, -32767, 32767, 0),
    )


def truth_from_message(msg, home: Home) -> HilTruth:
    """The :class:`HilTruth` of an HIL_STATE_QUATERNION."""
    q = msg.attitude_quaternion
    return HilTruth(msg.time_usec, geodetic_to_ned(home, msg.lat / 1e7, msg.lon / 1e7, msg.alt / 1000.0),
                    (msg.vx / 100.0, msg.vy / 100.0, msg.vz / 100.0), (q[0], q[1], q[2], q[3]),
                    (msg.rollspeed, msg.pitchspeed, msg.yawspeed))


def heartbeat_message(component: int, system_status: int):
    """HEARTBEAT of one end; ``system_status`` POWEROFF ends the run, FLIGHT_TERMINATION aborts it."""
    if component == AUTOPILOT_COMPONENT:
        kind, autopilot = mavlink2.MAV_TYPE_COAXIAL, mavlink2.MAV_AUTOPILOT_GENERIC
    else:
        kind, autopilot = mavlink2.MAV_TYPE_GENERIC, mavlink2.MAV_AUTOPILOT_INVALID
    return mavlink2.MAVLink_heartbeat_message(kind, autopilot, mavlink2.MAV_MODE_FLAG_HIL_ENABLED, 0, system_status, 3)


def notice_messages(component: int, finished: bool, text: str) -> list:
    """STATUSTEXT + HEARTBEAT telling the peer the run ended (``finished``) or was aborted."""
    severity = mavlink2.MAV_SEVERITY_INFO if finished else mavlink2.MAV_SEVERITY_CRITICAL
    status = mavlink2.MAV_STATE_POWEROFF if finished else mavlink2.MAV_STATE_FLIGHT_TERMINATION
    raw = text.encode("utf-8", "replace")[:50]
    return [mavlink2.MAVLink_statustext_message(severity, raw, 0, 0), heartbeat_message(component, status)]


def pack_messages(mav, messages: Sequence) -> bytes:
    """Pack messages into one datagram with ``mav``'s ids and sequence numbers."""
    parts = []
    for m in messages:
        parts.append(m.pack(mav))
        mav.seq = (mav.seq + 1) & 0xFF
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


def add_link_options(parser: argparse.ArgumentParser) -> None:
    """Sim-link options shared by ``mmc-vehicle`` and ``mmc-autopilot``."""
    parser.add_argument("-i", "--instance", type=int, default=0,
                        help="instance N: sim port 4560+N, system id 1+N")
    parser.add_argument("--peer-timeout", type=positive_float, default=1.5,
                        help="wall-clock seconds without the peer before giving up with an error (default 1.5)")
    parser.add_argument("--start-timeout", type=positive_float, default=30.0,
                        help="wall-clock seconds to wait for the peer to appear")
    parser.add_argument("--spin", type=nonnegative_float, default=0.0,
                        help="seconds to busy-poll the socket before blocking (0: never spin)")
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
    """Parse one datagram at a time with a bare pymavlink object; keep only valid input.

    The parser state is reset before each datagram, so a truncated frame never
    swallows the start of the next datagram.

    Parameters
    ----------
    system : int
        System id the peer must use.
    component : int
        Component id the peer must use.
    accepted : iterable of int
        Message ids taken on this end; any other valid message is counted and dropped.
    stats : LinkStats
    """

    def __init__(self, system: int, component: int, accepted: Iterable[int], stats: LinkStats) -> None:
        self.mav = mavlink2.MAVLink(None, system, component)
        self.mav.robust_parsing = True
        self.system = system
        self.component = component
        self.accepted = frozenset(accepted)
        self.stats = stats

    def parse(self, data: bytes | bytearray | memoryview) -> list:
        """The valid, accepted messages of one datagram, in order (bad input counted)."""
        mav = self.mav
        mav.buf = bytearray()
        mav.buf_index = 0
        mav.expected_length = mavlink2.HEADER_LEN_V1 + 2
        mav.have_prefix_error = False
        stats = self.stats
        try:
            msgs = mav.parse_buffer(data) or []
            malformed = mav.buf_len() > 0
        except Exception as exc:  # a parser fault on hostile bytes must not stop the link
            log.debug("sim link: unparseable datagram (%s)", exc)
            msgs, malformed = [], True
        out = []
        for m in msgs:
            header = m._header
            mid = header.msgId
            if mid == mavlink2.MAVLINK_MSG_ID_BAD_DATA:
                malformed = True
                continue
            if m._msgbuf[0] != mavlink2.PROTOCOL_MARKER_V2:
                stats.not_mavlink2 += 1
                continue
            if mid == mavlink2.MAVLINK_MSG_ID_UNKNOWN:
                stats.unexpected_message += 1
                continue
            if header.srcSystem != self.system or header.srcComponent != self.component:
                stats.wrong_system += 1
                continue
            if mid not in self.accepted:
                stats.unexpected_message += 1
                continue
            out.append(m)
        if malformed:
            stats.malformed += 1
        return out


class UdpEndpoint:
    """A loopback UDP socket with a spin-then-poll receive and test-only loss injection.

    Parameters
    ----------
    port : int
        Local port to bind on 127.0.0.1 (0: any free port).
    stats : LinkStats
    spin_s : float
        Busy-poll this long before blocking in ``poll`` (cuts the wake-up latency when
        the peer answers quickly; 0 disables spinning).
    drop_rate : float
        Test only: probability of dropping each outgoing datagram.
    drop_seed : int
        Test only: seed of the drop decisions (they do not depend on wall time).
    """

    def __init__(self, port: int, stats: LinkStats, spin_s: float = 0.0, drop_rate: float = 0.0,
                 drop_seed: int = 0) -> None:
        if not 0.0 <= drop_rate < 1.0:
            raise ValueError(f"drop rate must be within [0, 1), got {drop_rate!r}")
        if not 0.0 <= spin_s <= 1.0:
            raise ValueError(f"spin time must be within [0, 1] s, got {spin_s!r}")
        self.stats = stats
        self.spin_s = spin_s
        self.drop_rate = drop_rate
        self._drop = random.Random(drop_seed) if drop_rate > 0.0 else None
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self.sock.bind((HOST, port))
        except OSError as exc:
            self.sock.close()
            raise LinkError(f"cannot bind udp {HOST}:{port}: {exc.strerror or exc} "
                            f"(another instance running? use -i N for another port)") from exc
        self.sock.setblocking(False)
        self.address = self.sock.getsockname()
        self._poll = select.poll()
        self._poll.register(self.sock, select.POLLIN)
        self._buf = bytearray(_RECV_BUFFER)
        self._view = memoryview(self._buf)

    def send(self, data: bytes, address: tuple[str, int]) -> None:
        """Send one datagram (or drop it, when loss injection is on)."""
        if self._drop is not None and self._drop.random() < self.drop_rate:
            self.stats.injected_drops += 1
            return
        try:
            self.sock.sendto(data, address)
            self.stats.datagrams_out += 1
        except OSError as exc:
            self.stats.send_errors += 1
            log.debug("sim link: send to %s:%d failed: %s", address[0], address[1], exc)

    def _try_recv(self):
        try:
            n, address = self.sock.recvfrom_into(self._buf)
        except (BlockingIOError, InterruptedError):
            return None
        except OSError as exc:  # e.g. an ICMP error reported on the socket
            log.debug("sim link: receive error ignored: %s", exc)
            return None
        self.stats.datagrams_in += 1
        if n >= _RECV_BUFFER:
            self.stats.malformed += 1  # oversized: truncated by the kernel
            return None
        return bytes(self._view[:n]), address

    def receive(self, timeout_s: float):
        """One datagram as ``(bytes, address)``, or None after ``timeout_s`` wall-clock seconds.

        Always tries once without waiting, even with a zero timeout.
        """
        got = self._try_recv()
        if got is not None or timeout_s <= 0.0:
            return got
        clock = time.perf_counter
        start = clock()
        deadline = start + timeout_s
        if self.spin_s > 0.0:
            spin_end = start + min(self.spin_s, timeout_s)
            yield_cpu = os.sched_yield
            while clock() < spin_end:
                got = self._try_recv()
                if got is not None:
                    return got
                yield_cpu()  # let ksoftirqd deliver loopback packets when both ends spin
        while True:
            remaining = deadline - clock()
            if remaining <= 0.0:
                return self._try_recv()
            if self._poll.poll(remaining * 1000.0):
                got = self._try_recv()
                if got is not None:
                    return got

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
    spin_s : float
        Busy-poll time of each receive (see :class:`UdpEndpoint`).
    drop_rate, drop_seed : float, int
        Test only: injected loss of outgoing datagrams.
    """

    def __init__(self, instance: int = 0, port: int | None = None, resend_s: float = 0.005,
                 timeout_s: float = 1.5, start_timeout_s: float = 30.0, spin_s: float = 0.0, drop_rate: float = 0.0,
                 drop_seed: int = 0) -> None:
        for name, value in (("resend_s", resend_s), ("timeout_s", timeout_s), ("start_timeout_s", start_timeout_s)):
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"{name} must be positive, got {value!r}")
        self.instance = instance
        self.system = system_id(instance)
        self.resend_s = resend_s
        self.timeout_s = timeout_s
        self.start_timeout_s = start_timeout_s
        self.stats = LinkStats()
        self.mav = mavlink2.MAVLink(None, self.system, VEHICLE_COMPONENT)
        self.parser = DatagramParser(self.system, AUTOPILOT_COMPONENT,
                                     (ID_HIL_ACTUATOR_CONTROLS, ID_HEARTBEAT, ID_STATUSTEXT), self.stats)
        self.endpoint = UdpEndpoint(sim_port(instance) if port is None else port, self.stats, spin_s,
                                    drop_rate, drop_seed)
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
                for m in self.parser.parse(data):
                    if m._header.msgId == ID_HEARTBEAT and m.system_status not in (mavlink2.MAV_STATE_POWEROFF,
                                                                         mavlink2.MAV_STATE_FLIGHT_TERMINATION):
                        self.peer = address
                        log.info("autopilot connected from udp %s:%d", *address)
                        return address
            if time.perf_counter() >= deadline:
                raise LinkTimeout(f"no autopilot heartbeat on udp {self.address[0]}:{self.address[1]} within "
                                  f"{self.start_timeout_s:g} s: is mmc-autopilot running with -i {self.instance}?")

    def exchange(self, messages: Sequence, time_usec: int):
        """Send one frame datagram and return the HIL_ACTUATOR_CONTROLS answering it.

        Re-sends the same datagram every ``resend_s`` until the answer with this
        ``time_usec`` arrives; older answers (to re-sends) are counted and ignored.

        Raises
        ------
        LinkTimeout
            If no answer arrives within ``timeout_s``.
        PeerAborted
            If the autopilot announces it is stopping.
        """
        if self.peer is None:
            raise LinkError("exchange before the autopilot connected")
        data = pack_messages(self.mav, messages)
        peer = self.peer
        endpoint = self.endpoint
        stats = self.stats
        clock = time.perf_counter
        endpoint.send(data, peer)
        start = clock()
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
        for m in msgs:
            mid = m._header.msgId
            if mid == ID_HIL_ACTUATOR_CONTROLS:
                t = m.time_usec
                if t == time_usec:
                    if answer is None:
                        answer = m
                    else:
                        self.stats.duplicates += 1
                elif t < time_usec:
                    self.stats.stale += 1
                else:
                    self.stats.unexpected_message += 1
            elif mid == ID_STATUSTEXT:
                self._peer_text = m.text if isinstance(m.text, str) else m.text.decode("utf-8", "replace")
            elif mid == ID_HEARTBEAT:
                if m.system_status == mavlink2.MAV_STATE_POWEROFF:
                    self.peer_finished = self._peer_text
                elif m.system_status == mavlink2.MAV_STATE_FLIGHT_TERMINATION:
                    raise PeerAborted(f"autopilot aborted the run: {self._peer_text or 'no reason given'}")
        if answer is None and self.peer_finished is not None:
            raise PeerAborted(f"autopilot ended the run outside the lockstep: {self.peer_finished or 'no reason'}")
        return answer

    def notify(self, finished: bool, text: str, repeats: int = 3) -> None:
        """Tell the autopilot the run ended (``finished``) or is aborted; sent a few times."""
        if self.peer is None:
            return
        data = pack_messages(self.mav, notice_messages(VEHICLE_COMPONENT, finished, text))
        for _ in range(repeats):
            self.endpoint.send(data, self.peer)

    def close(self) -> None:
        """Close the socket."""
        self.endpoint.close()
