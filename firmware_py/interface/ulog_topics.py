"""The topics the flight logger writes: PX4's where a PX4 topic means the same, else this vehicle's.

Every topic starts with ``timestamp`` (``uint64_t``, microseconds of vehicle time: the
``time_us`` of the IMU frame it was logged in). Frames are NED (world) and FRD (body) as
everywhere in the stack; PX4 topics keep PX4's field names and units (SI unless the name
says otherwise), this vehicle's own topics carry the unit in each field name.

:data:`TOPICS` maps each name to its :class:`~firmware_py.interface.ulog.Topic` and its
*rate group*: ``"fast"`` topics are logged at ``SDLOG_RATE``, ``"medium"`` ones at a fifth
of it, ``"slow"`` ones at a twenty-fifth (at least every 2 s), ``"event"`` ones when a new
sample arrives (a GNSS fix) at most at ``SDLOG_RATE``. ``profile`` is the SDLOG_PROFILE bit
that enables the topic. docs/logs.md describes every field; a test keeps the two in step.
"""

from __future__ import annotations

from dataclasses import dataclass

from firmware_py.interface.ulog import Topic

__all__ = ["PROFILE_DEFAULT", "PROFILE_ESTIMATOR", "PROFILE_GROUNDTRUTH", "PROFILE_HIGH_RATE", "TOPICS",
           "TopicSpec", "NAV_STATE", "topics_for"]

#: SDLOG_PROFILE bits.
PROFILE_DEFAULT, PROFILE_ESTIMATOR, PROFILE_HIGH_RATE, PROFILE_GROUNDTRUTH = 1, 2, 4, 8

#: PX4 vehicle_status.nav_state of each commander mode (PX4's NAVIGATION_STATE_* values).
NAV_STATE = {"disarmed": 4, "armed-idle": 4, "takeoff": 17, "hold": 4, "mission": 3, "offboard": 14, "land": 18,
             "return": 5}


@dataclass(frozen=True)
class TopicSpec:
    """A topic and when it is logged."""

    topic: Topic
    group: str
    profile: int = PROFILE_DEFAULT


def _t(name: str, group: str, fields: str, description: str, profile: int = PROFILE_DEFAULT) -> TopicSpec:
    pairs = tuple(tuple(f.split()) for f in fields.split(";") if f.strip())
    return TopicSpec(Topic(name, pairs, description), group, profile)


_SPECS = (
    # ---- PX4 topics
    _t("vehicle_local_position", "fast",
       "float x; float y; float z; float vx; float vy; float vz; float heading; float eph; "
       "bool xy_valid; bool z_valid; bool v_xy_valid; bool v_z_valid",
       "estimated frame-centre position (m) and velocity (m/s) NED about home, heading (rad), one-sigma "
       "horizontal position uncertainty eph (m), validity (the estimator's health)"),
    _t("vehicle_attitude", "fast", "float[4] q",
       "estimated attitude: FRD-to-NED quaternion, scalar first (w, x, y, z)"),
    _t("vehicle_angular_velocity", "fast", "float[3] xyz",
       "estimated body rates (FRD, rad/s), gyro bias removed"),
    _t("sensor_combined", "fast",
       "float[3] gyro_rad; uint32_t gyro_integral_dt; int32_t accelerometer_timestamp_relative; "
       "float[3] accelerometer_m_s2; uint32_t accelerometer_integral_dt",
       "the IMU sample of the frame: gyro (FRD, rad/s), specific force (FRD, m/s^2), sample period (us)"),
    _t("actuator_outputs", "medium", "uint32_t noutputs; float[16] output",
       "commanded outputs in SI units: output[0], [1] rotor 1, 2 speed (rad/s), output[2] chi, output[3] "
       "upsilon mass displacement (m); noutputs = 4"),
    _t("trajectory_setpoint", "fast",
       "float[3] position; float[3] velocity; float[3] acceleration; float[3] jerk; float yaw; float yawspeed",
       "the flat reference the controller tracks (NED m, m/s, m/s^2, m/s^3; yaw rad, rad/s)"),
    _t("vehicle_local_position_setpoint", "medium",
       "float x; float y; float z; float yaw; float yawspeed; float vx; float vy; float vz; float[3] acceleration; "
       "float[3] thrust",
       "the reference position (m), yaw (rad), velocity (m/s), acceleration (m/s^2) and the commanded thrust "
       "vector NED normalised by the maximum thrust"),
    _t("vehicle_attitude_setpoint", "medium", "float yaw_sp_move_rate; float[4] q_d; float[3] thrust_body",
       "attitude the reference's acceleration and yaw call for (differential flatness), as a FRD-to-NED "
       "quaternion; yaw rate (rad/s); commanded thrust along body z normalised by the maximum thrust"),
    _t("vehicle_status", "slow",
       "uint8_t arming_state; uint8_t nav_state; bool failsafe; uint8_t vehicle_type; uint8_t system_id",
       "arming_state 1 disarmed, 2 armed; nav_state PX4's navigation state (3 mission, 4 hold/ready, 5 return, "
       "14 offboard, 17 take-off, 18 land); failsafe active; vehicle_type 2 rotary wing; logged also on change"),
    _t("battery_status", "slow",
       "float voltage_v; float current_a; float discharged_mah; float remaining; float time_remaining_s; "
       "uint8_t cell_count; bool connected",
       "the battery model of the ground-station service (absent without it): pack voltage (V), current (A), "
       "charge drawn (mAh), state of charge (0-1), time remaining at this current (s)"),
    _t("vehicle_gps_position", "event",
       "uint64_t timestamp_sample; double latitude_deg; double longitude_deg; double altitude_msl_m; float eph; "
       "float epv; float vel_n_m_s; float vel_e_m_s; float vel_d_m_s; uint8_t fix_type; uint8_t satellites_used",
       "each GNSS solution as received (deg, m AMSL, m/s NED; fix_type 3 = 3D, 6 = RTK fixed)"),
    _t("vehicle_local_position_groundtruth", "fast",
       "float x; float y; float z; float vx; float vy; float vz; float heading",
       "SITL only: the plant's true frame-centre position (m) and velocity (m/s) NED, heading (rad)",
       PROFILE_GROUNDTRUTH),
    _t("vehicle_attitude_groundtruth", "fast", "float[4] q",
       "SITL only: the plant's true attitude quaternion (FRD to NED, w x y z)", PROFILE_GROUNDTRUTH),
    _t("vehicle_angular_velocity_groundtruth", "medium", "float[3] xyz",
       "SITL only: the plant's true body rates (FRD, rad/s)", PROFILE_GROUNDTRUTH),
    _t("estimator_innovations", "event",
       "float[2] gps_hpos; float gps_vpos; float[2] ev_hpos; float ev_vpos; float baro_vpos",
       "latest innovation (measurement - prediction at the measurement's time, m) of each position aiding "
       "source: GNSS and external vision (motion capture) north/east and down, barometer down; NaN until that "
       "source is fused", PROFILE_ESTIMATOR),
    # ---- this vehicle's own topics
    _t("moving_mass", "fast",
       "float chi_cmd_m; float upsilon_cmd_m; float chi_m; float upsilon_m; float chi_vel_m_s; float upsilon_vel_m_s",
       "mass servos: commanded and measured displacement of masses 1/3 along body x (chi) and 2/4 along body y "
       "(upsilon), m; velocity from the measured displacement between logged samples, m/s"),
    _t("rotor_speed", "fast",
       "float omega1_cmd_rad_s; float omega2_cmd_rad_s; float omega1_rad_s; float omega2_rad_s; float thrust_n",
       "rotors: commanded and measured (ESC) speed, rad/s; total thrust b (omega1^2 + omega2^2) of the measured "
       "speeds with the nominal airframe, N"),
    _t("control_allocation", "medium",
       "float thrust_cmd_n; float[3] torque_cmd_n_m; uint32_t flags; uint32_t invalid_inputs",
       "the wrench the controller asked the allocation for: thrust (N) and FRD torque (N m); allocation flags "
       "(saturations, see firmware_py.control.allocation); count of refused non-finite inputs"),
    _t("lqr_error", "medium",
       "float[3] pos_err_frd_m; float int_fwd_m_s; float int_right_m_s; float int_down_m_s; float int_yaw_rad_s",
       "LQR tracking errors: position error actual - reference in the heading frame (forward, right, down), m, "
       "and the error integrals (m s, rad s; 0 for the paper's baseline)"),
    _t("figure8_reference", "medium",
       "float t_s; float envelope; float[3] centre_ned_m; float a1_m; float a2_m; float omega_rad_s; "
       "float heading_rad; uint8_t plane; uint8_t active",
       "the figure-8 being flown: time into the manoeuvre (s), amplitude envelope (0-1), centre (NED m), "
       "amplitudes A1 (lateral) and A2 (m), omega (rad/s), heading (rad), plane 0 vertical / 1 horizontal; "
       "active 0 when another reference is flown (the other fields then NaN)"),
)

#: Every topic the flight logger can write, by name.
TOPICS: dict[str, TopicSpec] = {s.topic.name: s for s in _SPECS}

#: Rate divisor of each group relative to SDLOG_RATE.
GROUP_DIVISOR = {"fast": 1, "medium": 5, "slow": 25, "event": 1}


def topics_for(profile: int) -> list[TopicSpec]:
    """The topics SDLOG_PROFILE ``profile`` enables, in declaration order."""
    return [s for s in _SPECS if s.profile & profile]
