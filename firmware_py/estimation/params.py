"""Parameters of the state estimator (declared once; see :mod:`firmware_py.params`).

Noise figures are the filter's assumptions (tuning), not the simulator's truth; measurement
noise is taken from each fix's own accuracy fields (``eph_m``, ``epv_m``,
``position_std_m``) floored by the ``*_MIN`` values here.
"""

from __future__ import annotations

import math

from firmware_py.params import ParamDef

__all__ = ["PARAMS"]

_G = "Estimator"

#: Declination of the simulator's default earth field (0.21, 0.015, 0.43) gauss NED.
_DEFAULT_DECLINATION_DEG = math.degrees(math.atan2(0.015, 0.21))

PARAMS: tuple[ParamDef, ...] = (
    # process model of the per-axis position/velocity filters
    ParamDef("EKF_ACC_NOISE", 0.1, 0.001, 10.0, "m/s^2/sqrt(Hz)",
             "Process noise: white acceleration error of the rotated specific force", group=_G),
    ParamDef("EKF_ABIAS_NOISE", 0.1, 1e-5, 1.0, "m/s^3/sqrt(Hz)",
             "Process noise: random walk of the NED acceleration bias (accel bias and tilt error)", group=_G),
    ParamDef("EKF_GRAVITY", 9.81, 9.7, 9.9, "m/s^2", "Local gravity", group=_G),
    ParamDef("EKF_IMU_POS_X", 0.0, -1.0, 1.0, "m", "IMU position from the frame centre, FRD x", group=_G),
    ParamDef("EKF_IMU_POS_Y", 0.0, -1.0, 1.0, "m", "IMU position from the frame centre, FRD y", group=_G),
    ParamDef("EKF_IMU_POS_Z", -0.03, -1.0, 1.0, "m", "IMU position from the frame centre, FRD z", group=_G),
    # GNSS
    ParamDef("EKF_GPS_P_MIN", 0.01, 0.001, 10.0, "m", "Floor on the GNSS position noise (eph/epv used above it)",
             group=_G),
    ParamDef("EKF_GPS_V_NOISE", 0.1, 0.005, 5.0, "m/s", "GNSS velocity noise per axis", group=_G),
    ParamDef("EKF_GPS_DELAY", 0.1, 0.0, 0.5, "s",
             "GNSS delay assumed when a fix carries no earlier time of validity", group=_G),
    ParamDef("EKF_GPS_GATE", 5.0, 1.0, 100.0, "SD", "GNSS innovation gate", group=_G),
    ParamDef("EKF_GPS_WITH_EV", 0, 0, 1, "", "Fuse GNSS position/velocity while external pose is active (1)",
             kind="int", group=_G),
    # external pose (motion capture)
    ParamDef("EKF_EV_P_MIN", 0.002, 0.0001, 1.0, "m", "Floor on the external-pose position noise", group=_G),
    ParamDef("EKF_EV_DELAY", 0.007, 0.0, 0.5, "s",
             "External-pose delay assumed when a fix carries no earlier time of validity", group=_G),
    ParamDef("EKF_EV_AVG", 2, 1, 10, "",
             "External-pose positions averaged into one fusion (halves the cost at 100 Hz)", kind="int", group=_G),
    ParamDef("EKF_EV_GATE", 5.0, 1.0, 100.0, "SD", "External-pose position innovation gate", group=_G),
    ParamDef("EKF_EV_ATT_GATE", 10.0, 0.5, 180.0, "deg", "External-pose attitude innovation gate", group=_G),
    ParamDef("EKF_ATT_TAU_EV", 0.5, 0.01, 100.0, "s", "Attitude correction time constant from external pose",
             group=_G),
    ParamDef("EKF_GB_KI_EV", 0.4, 0.0, 100.0, "1/s^2", "Gyro-bias integral gain from external-pose attitude",
             group=_G),
    # barometer
    ParamDef("EKF_BARO_NOISE", 0.15, 0.001, 10.0, "m", "Barometric altitude noise", group=_G),
    ParamDef("EKF_BARO_DRIFT", 0.05, 1e-5, 10.0, "m/sqrt(s)", "Random walk of the barometer offset", group=_G),
    ParamDef("EKF_BARO_AVG", 2, 1, 10, "", "Barometer samples averaged into one fusion", kind="int", group=_G),
    ParamDef("EKF_BARO_GATE", 5.0, 1.0, 100.0, "SD", "Barometer innovation gate", group=_G),
    ParamDef("EKF_BARO_TOUT", 0.5, 0.05, 10.0, "s",
             "Barometer fault (height falls back to GNSS) after this long without an accepted sample", group=_G),
    # height reference (as PX4's EKF2_HGT_REF; 2, range finder, is not fitted)
    ParamDef("EKF_HGT_REF", -1, -1, 3, "",
             "Height reference: -1 auto (vision if present, else RTK GNSS, else baro), 0 baro, 1 GNSS, 3 vision",
             kind="int", group=_G, values=(-1, 0, 1, 3)),
    ParamDef("EKF_GPS_HGT", 1, 0, 1, "",
             "Fuse GNSS height, its bias estimated, while it is not the height reference (1), and fall back to it",
             kind="int", group=_G),
    ParamDef("EKF_GPS_HB_DRIFT", 0.3, 1e-4, 10.0, "m/sqrt(s)",
             "Random walk of the GNSS height bias (GNSS height aiding)", group=_G),
    ParamDef("EKF_EV_HB_DRIFT", 0.01, 1e-5, 10.0, "m/sqrt(s)",
             "Random walk of the external-pose height bias (pose height aiding)", group=_G),
    # magnetometer and tilt aiding (without external pose)
    ParamDef("EKF_MAG_DECL", _DEFAULT_DECLINATION_DEG, -180.0, 180.0, "deg",
             "Magnetic declination at home (east positive)", group=_G),
    ParamDef("EKF_ATT_TAU_MAG", 2.0, 0.05, 100.0, "s", "Heading correction time constant from the magnetometer",
             group=_G),
    ParamDef("EKF_GB_KI_MAG", 0.05, 0.0, 100.0, "1/s^2", "Gyro-bias (yaw) integral gain from the magnetometer",
             group=_G),
    ParamDef("EKF_MAG_GATE", 30.0, 1.0, 180.0, "deg", "Magnetometer heading innovation gate", group=_G),
    ParamDef("EKF_TILT_TAU", 1.0, 0.05, 100.0, "s",
             "Time constant moving the velocity-aided NED acceleration bias into the tilt", group=_G),
    ParamDef("EKF_GB_KI_TILT", 0.2, 0.0, 100.0, "1/s^2", "Gyro-bias (roll/pitch) integral gain from tilt aiding",
             group=_G),
    ParamDef("EKF_GRAV_TAU", 5.0, 0.05, 1000.0, "s",
             "Tilt time constant of the gravity-vector fallback (no position aiding)", group=_G),
    ParamDef("EKF_GRAV_GATE", 0.5, 0.01, 5.0, "m/s^2",
             "Fallback tilt correction only while | |f| - g | is below this", group=_G),
    # latency, health, convergence
    ParamDef("EKF_DELAY_MAX", 0.5, 0.0, 2.0, "s", "Longest measurement delay handled; older fixes are rejected",
             group=_G),
    ParamDef("EKF_IMU_TOUT", 0.1, 0.005, 10.0, "s", "Unhealthy after this long without a valid IMU sample",
             group=_G),
    ParamDef("EKF_POS_TOUT", 1.0, 0.05, 60.0, "s",
             "Unhealthy after this long without an accepted position (or height) measurement", group=_G),
    ParamDef("EKF_RST_TOUT", 3.0, 0.1, 120.0, "s",
             "Reset a state to the measurement after this long of rejected measurements", group=_G),
    ParamDef("EKF_CONV_POS", 1.0, 0.001, 100.0, "m", "Converged once the horizontal position SD is below this",
             group=_G),
    ParamDef("EKF_CONV_ATT", 2.0, 0.01, 90.0, "deg", "Converged once the filtered attitude innovation is below this",
             group=_G),
    ParamDef("EKF_CONV_TIME", 2.0, 0.0, 600.0, "s", "Converged no earlier than this after alignment", group=_G),
)
