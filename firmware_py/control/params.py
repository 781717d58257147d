"""Parameters of the position/attitude controller, its LQR design, the baseline and the
pre-flight feasibility check (declared once, see :mod:`firmware_py.params`).

LQR weights are the diagonal entries of Q and R of each channel (Bryson style: a weight
``1 / x_max^2`` says "an error of ``x_max`` is as costly as one unit"). Channels and
their states are documented in docs/control.md and :mod:`firmware_py.control.design`.
"""

from __future__ import annotations

from firmware_py.params import ParamDef

__all__ = ["PARAMS", "defaults"]


def _lqr(name, default, low, high, unit, description):
    return ParamDef(name, default, low, high, unit, description, group="LQR")


def _ctl(name, default, low, high, unit, description, kind="float"):
    return ParamDef(name, default, low, high, unit, description, kind=kind, group="Control")


def _base(name, default, low, high, unit, description, kind="float"):
    return ParamDef(name, default, low, high, unit, description, kind=kind, group="Baseline")


def _feas(name, default, low, high, unit, description):
    return ParamDef(name, default, low, high, unit, description, group="Feasibility")


PARAMS: tuple[ParamDef, ...] = (
    # Horizontal channels (lateral: right <-> roll <-> upsilon; longitudinal: forward <-> pitch <-> chi).
    _lqr("LQR_Q_POS_XY", 40.0, 0.0, 1e6, "1/m^2", "LQR weight on the horizontal position error"),
    _lqr("LQR_Q_VEL_XY", 4.0, 0.0, 1e6, "s^2/m^2", "LQR weight on the horizontal velocity error"),
    _lqr("LQR_Q_INT_XY", 40.0, 0.0, 1e6, "1/(m^2 s^2)", "LQR weight on the integral of the horizontal position error"),
    _lqr("LQR_Q_ATT", 10.0, 0.0, 1e6, "1/rad^2", "LQR weight on the roll/pitch attitude error"),
    _lqr("LQR_Q_RATE", 1.0, 0.0, 1e6, "s^2/rad^2", "LQR weight on the roll/pitch rate error"),
    _lqr("LQR_Q_TRQ_XY", 0.0, 0.0, 1e6, "1/(N^2 m^2)", "LQR weight on the moving-mass torque state (servo lag)"),
    _lqr("LQR_R_TRQ_XY", 400.0, 1e-9, 1e9, "1/(N^2 m^2)", "LQR weight on the roll/pitch torque command"),
    _lqr("LQR_SERVO_TAU", 0.3, 0.0, 2.0, "s",
         "Mass-servo time constant of the design model (at least the airframe's; larger = robust to the slew limit)"),
    # Vertical channel (down <-> collective thrust).
    _lqr("LQR_Q_POS_Z", 100.0, 0.0, 1e6, "1/m^2", "LQR weight on the vertical position error"),
    _lqr("LQR_Q_VEL_Z", 10.0, 0.0, 1e6, "s^2/m^2", "LQR weight on the vertical velocity error"),
    _lqr("LQR_Q_INT_Z", 50.0, 0.0, 1e6, "1/(m^2 s^2)", "LQR weight on the integral of the vertical position error"),
    _lqr("LQR_Q_THR", 0.0, 0.0, 1e6, "1/N^2", "LQR weight on the thrust state (rotor lag)"),
    _lqr("LQR_R_THR", 0.1, 1e-9, 1e9, "1/N^2", "LQR weight on the collective thrust command"),
    # Yaw channel (yaw <-> d (Omega2^2 - Omega1^2)).
    _lqr("LQR_Q_YAW", 20.0, 0.0, 1e6, "1/rad^2", "LQR weight on the yaw error"),
    _lqr("LQR_Q_YAWRATE", 1.0, 0.0, 1e6, "s^2/rad^2", "LQR weight on the yaw-rate error"),
    _lqr("LQR_Q_INT_YAW", 5.0, 0.0, 1e6, "1/(rad^2 s^2)", "LQR weight on the integral of the yaw error"),
    _lqr("LQR_Q_TRQ_Z", 0.0, 0.0, 1e6, "1/(N^2 m^2)", "LQR weight on the yaw-torque state (rotor lag)"),
    _lqr("LQR_R_TRQ_Z", 1e4, 1e-9, 1e12, "1/(N^2 m^2)", "LQR weight on the yaw torque command"),
    # Tracking law.
    _ctl("CTL_FF_EN", 1, 0, 1, "", "Feed-forward from the reference derivatives (flatness) on", "int"),
    _ctl("CTL_DRAG_FF", 1, 0, 1, "", "Include the airframe's nominal body drag (still air) in the feed-forward", "int"),
    _ctl("CTL_LAG_COMP", 1, 0, 1, "", "Compensate the servo and rotor lags in the feed-forward", "int"),
    _ctl("CTL_INT_EN", 1, 0, 1, "", "Integral action on", "int"),
    _ctl("CTL_INT_LIM_XY", 3.0, 0.0, 100.0, "m s", "Clamp of each horizontal position-error integral"),
    _ctl("CTL_INT_LIM_Z", 1.0, 0.0, 100.0, "m s", "Clamp of the vertical position-error integral"),
    _ctl("CTL_INT_LIM_YAW", 1.0, 0.0, 100.0, "rad s", "Clamp of the yaw-error integral"),
    _ctl("CTL_ERR_XY_MAX", 1.0, 0.01, 100.0, "m", "Horizontal position error seen by the feedback is clipped to this"),
    _ctl("CTL_ERR_Z_MAX", 1.0, 0.01, 100.0, "m", "Vertical position error seen by the feedback is clipped to this"),
    _ctl("CTL_ERR_V_MAX", 2.0, 0.01, 100.0, "m/s", "Velocity errors seen by the feedback are clipped to this"),
    _ctl("CTL_VEL_MAX", 1.0, 0.01, 10.0, "m/s",
         "Largest horizontal velocity correction the position loop may ask (nested saturation)"),
    _ctl("CTL_TILT_MAX", 0.15, 0.01, 1.0, "rad",
         "Largest tilt correction the position loop may ask (nested saturation)"),
    _ctl("CTL_RATE_MAX", 0.5, 0.01, 5.0, "rad/s", "Largest roll/pitch rate correction the attitude loop may ask"),
    _ctl("CTL_TRQ_FB_MAX", 0.6, 0.01, 2.0, "",
         "Largest roll/pitch feedback torque, as a fraction of the hover torque at full travel"),
    _ctl("CTL_TRQ_LPF_HZ", 15.0, 0.0, 500.0, "Hz",
         "Low-pass on the roll/pitch feedback torque (0: off); keeps sensor noise from using up the servo slew"),
    _ctl("CTL_THR_MIN", 0.3, 0.0, 1.0, "",
         "Smallest collective thrust command (fraction of the weight): keeps the moving masses' authority"),
    _ctl("CTL_THR_MAX", 0.95, 0.1, 1.0, "",
         "Largest collective thrust command (fraction of the rotors' maximum): keeps yaw headroom"),
    _ctl("CTL_THR_FLOOR", 0.2, 0.01, 1.0, "",
         "Smallest thrust (fraction of the weight) used to convert torque into mass displacement"),
    # Baseline (the paper's controller).
    _base("BASE_PITCH_MODE", 1, 0, 1, "",
          "Baseline pitch: 0 the published PID (limit-cycles with the servo lag), 1 the roll LQR row mirrored", "int"),
    _base("BASE_YAW_KP", 0.05, 0.0, 10.0, "N m/rad", "Baseline yaw hold, proportional gain"),
    _base("BASE_YAW_KD", 0.04, 0.0, 10.0, "N m s/rad", "Baseline yaw hold, rate gain"),
    # Pre-flight feasibility margins.
    _feas("FEAS_THR_MIN", 0.3, 0.0, 1.0, "", "Smallest collective thrust a reference may need (fraction of weight)"),
    _feas("FEAS_THR_MAX", 0.9, 0.1, 1.0, "", "Largest collective thrust a reference may need (fraction of maximum)"),
    _feas("FEAS_TILT_MAX", 0.8, 0.05, 1.5, "rad", "Largest tilt a reference may need"),
    _feas("FEAS_TRAVEL", 0.8, 0.1, 1.0, "", "Fraction of the mass travel a reference may use"),
    _feas("FEAS_SLEW", 0.9, 0.1, 1.0, "", "Fraction of the servo slew a reference may use"),
    _feas("FEAS_YAW", 0.8, 0.1, 1.0, "", "Fraction of the rotor-speed headroom the yaw torque may use"),
    _feas("FEAS_SHAPE_DEV", 0.03, 0.0, 0.5, "m",
          "Reference governor: largest RMS path deviation the planner may add to a vertical paper figure-8 (31010) "
          "the actuators cannot fly exactly (harmonic corrections within the margins above); 0: never reshape"),
)


def defaults() -> dict[str, float | int]:
    """Name -> default value of every parameter declared here."""
    return {p.name: p.default for p in PARAMS}
