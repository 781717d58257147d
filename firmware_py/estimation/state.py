"""The estimator's output: the autopilot's belief about the vehicle, consumed by control."""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["EstimatorState"]


@dataclass(slots=True)
class EstimatorState:
    """State estimate at one instant (NED world, FRD body, origin at the frame centre).

    Attributes
    ----------
    time_us : int
        Vehicle time of the IMU frame this estimate includes.
    position_ned_m, velocity_ned_m_s : tuple of float
        Frame-centre position and velocity.
    quaternion_wxyz : tuple of float
        Body (FRD) to NED rotation, scalar first.
    euler_rad : tuple of float
        Roll, pitch, yaw (ZYX) of the same rotation.
    angular_velocity_frd_rad_s : tuple of float
        Body rates with the gyro bias removed.
    mass_position_m : tuple of float
        (chi, upsilon) from the servo feedback.
    rotor_speed_rad_s : tuple of float
        Rotor speeds from the ESC telemetry.
    gyro_bias_rad_s, accel_bias_m_s2 : tuple of float
        Estimated sensor biases (FRD).
    position_std_m : float
        One-sigma horizontal position uncertainty.
    converged : bool
        True once attitude and position have settled (an arming check).
    healthy : bool
        False if the filter has diverged or its inputs have stopped (a failsafe trigger).
    """

    time_us: int
    position_ned_m: tuple[float, float, float]
    velocity_ned_m_s: tuple[float, float, float]
    quaternion_wxyz: tuple[float, float, float, float]
    euler_rad: tuple[float, float, float]
    angular_velocity_frd_rad_s: tuple[float, float, float]
    mass_position_m: tuple[float, float]
    rotor_speed_rad_s: tuple[float, float]
    gyro_bias_rad_s: tuple[float, float, float] = (0.0, 0.0, 0.0)
    accel_bias_m_s2: tuple[float, float, float] = (0.0, 0.0, 0.0)
    position_std_m: float = 0.0
    converged: bool = True
    healthy: bool = True
