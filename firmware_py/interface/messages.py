"""The hardware-in-the-loop contract between the simulated vehicle and the autopilot.

These records are what crosses the vehicle/autopilot boundary, in-process as objects and
between processes as MAVLink HIL messages (see docs/protocol.md). Treat them as immutable:
they are plain slotted dataclasses, not frozen ones, only because a frozen dataclass costs
about 3 µs more to build and several are built per 4 ms frame. Frames:
NED (north, east, down) for the world, FRD (forward, right, down) for the body, with the
origin at the frame centre where the thrust acts. Quaternions are scalar-first
``(w, x, y, z)`` and rotate body vectors into NED.

They live in :mod:`firmware_py.interface`, under both the simulator (``sitl``) and the flight
software, which never imports the simulator (docs/architecture.md).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

__all__ = ["ActuatorCommand", "AutopilotLike", "GpsFix", "PoseFix", "SensorFrame", "TruthState"]


@dataclass(slots=True)
class ActuatorCommand:
    """Set-points for the four actuators.

    Attributes
    ----------
    rotor_speed_rad_s : tuple of float
        (Omega_1, Omega_2). Rotor 1 turns clockwise seen from above (positive about FRD z),
        rotor 2 counter-clockwise.
    mass_position_m : tuple of float
        (chi, upsilon): displacement of masses 1 and 3 along body x, and of masses 2 and 4
        along body y, from the frame-side centres.
    armed : bool
        False commands the rotors to stop whatever the speeds say.
    """

    rotor_speed_rad_s: tuple[float, float] = (0.0, 0.0)
    mass_position_m: tuple[float, float] = (0.0, 0.0)
    armed: bool = True


@dataclass(slots=True)
class GpsFix:
    """One GNSS solution, as HIL_GPS carries it (SI units here)."""

    time_us: int
    lat_deg: float
    lon_deg: float
    alt_m: float  # above mean sea level
    vel_ned_m_s: tuple[float, float, float]
    eph_m: float
    epv_m: float
    fix_type: int  # GPS_FIX_TYPE: 3 = 3D, 6 = RTK fixed
    satellites_visible: int


@dataclass(slots=True)
class PoseFix:
    """An external pose (motion capture or vision), as ATT_POS_MOCAP carries it."""

    time_us: int
    position_ned_m: tuple[float, float, float]
    quaternion_wxyz: tuple[float, float, float, float]
    position_std_m: float
    attitude_std_rad: float


@dataclass(slots=True)
class SensorFrame:
    """Everything the flight controller reads in one IMU period.

    ``gps`` and ``pose`` are present only in the frame in which a new solution arrives;
    ``baro_*`` and ``mag_*`` hold the latest sample and ``baro_updated``/``mag_updated``
    say whether it is new (HIL_SENSOR's fields_updated).
    """

    time_us: int
    accel_frd_m_s2: tuple[float, float, float]
    gyro_frd_rad_s: tuple[float, float, float]
    mag_frd_gauss: tuple[float, float, float]
    baro_pressure_pa: float
    baro_altitude_m: float
    temperature_c: float
    servo_position_m: tuple[float, float]
    rotor_speed_rad_s: tuple[float, float]
    mag_updated: bool = True
    baro_updated: bool = True
    gps: GpsFix | None = None
    pose: PoseFix | None = None


@dataclass(slots=True)
class TruthState:
    """Ground truth of the plant at one instant (for sensors, logs and metrics).

    Position, velocity and attitude are those of the body frame (origin at the frame
    centre); ``cog_*`` are those of the system's centre of gravity.
    """

    time_s: float
    position_ned_m: tuple[float, float, float]
    velocity_ned_m_s: tuple[float, float, float]
    quaternion_wxyz: tuple[float, float, float, float]
    euler_rad: tuple[float, float, float]  # roll, pitch, yaw (ZYX)
    angular_velocity_frd_rad_s: tuple[float, float, float]
    angular_acceleration_frd_rad_s2: tuple[float, float, float]
    specific_force_imu_frd_m_s2: tuple[float, float, float]
    cog_position_ned_m: tuple[float, float, float]
    cog_velocity_ned_m_s: tuple[float, float, float]
    mass_position_m: tuple[float, float]
    mass_velocity_m_s: tuple[float, float]
    rotor_speed_rad_s: tuple[float, float]
    thrust_n: float
    wind_ned_m_s: tuple[float, float, float]
    on_ground: bool
    extra: dict = field(default_factory=dict, compare=False)


class AutopilotLike(Protocol):
    """Anything that answers a sensor frame with an actuator command: the autopilot's side of the contract."""

    def step(self, frame: SensorFrame) -> ActuatorCommand: ...
