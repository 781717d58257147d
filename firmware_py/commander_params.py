"""Parameters of the commander: take-off, landing, return, failsafes, geofence, scheduling."""

from firmware_py.params import ParamDef

PARAMS = (
    ParamDef("MIS_TAKEOFF_ALT", 1.5, 0.3, 50.0, "m", "Default take-off altitude above home", group="Mission"),
    ParamDef("MIS_F8_RISE", 0.0, 0.0, 50.0, "m",
             "The paper's figure-8 item (31010) is centred this far above where it starts: 1.5 starts it at the "
             "paper's origin, at rest below the curve (y = sin w t, z = 1.5 + sin 2w t); 0 at its centre",
             group="Mission"),
    ParamDef("MIS_F8_CTRL", -1, -1, 1, "",
             "Controller of the paper's figure-8 item (31010) from its first sample: -1 SYS_CTRL_MODE's, 0 LQR, "
             "1 the paper's baseline (another controller takes off and settles)", kind="int", group="Mission"),
    ParamDef("MPC_TKO_SPEED", 0.5, 0.1, 3.0, "m/s", "Climb speed during take-off", group="Multicopter"),
    ParamDef("MPC_LAND_SPEED", 0.3, 0.1, 2.0, "m/s", "Descent speed during landing", group="Multicopter"),
    ParamDef("MPC_XY_CRUISE", 1.0, 0.1, 5.0, "m/s", "Horizontal speed between waypoints", group="Multicopter"),
    ParamDef("MPC_ACC_MAX", 0.5, 0.05, 3.0, "m/s^2", "Acceleration limit of generated paths", group="Multicopter"),
    ParamDef("RTL_RETURN_ALT", 3.0, 0.5, 50.0, "m", "Altitude above home of the return leg", group="Return"),
    ParamDef("COM_DISARM_LAND", 1.0, 0.0, 20.0, "s", "Disarm this long after landing is detected (0: never)",
             group="Commander"),
    ParamDef("COM_DL_LOSS_T", 10.0, 1.0, 300.0, "s", "Ground-station link loss timeout", group="Commander"),
    ParamDef("NAV_DLL_ACT", 2, 0, 3, "", "Link-loss action: 0 none, 1 hold, 2 return, 3 land", kind="int",
             group="Commander"),
    ParamDef("COM_OF_LOSS_T", 0.5, 0.1, 10.0, "s", "Offboard set-point timeout (then hold)", group="Commander"),
    ParamDef("COM_LOW_BAT_ACT", 2, 0, 3, "", "Low-battery action: 0 warn, 1 hold, 2 return, 3 land", kind="int",
             group="Battery"),
    ParamDef("BAT_LOW_THR", 0.15, 0.05, 0.5, "", "Low-battery threshold (remaining fraction)", group="Battery"),
    ParamDef("BAT_CRIT_THR", 0.07, 0.01, 0.3, "", "Critical battery threshold: land", group="Battery"),
    ParamDef("GF_ACTION", 2, 0, 3, "", "Geofence action: 0 warn, 1 hold, 2 return, 3 land", kind="int",
             group="Geofence"),
    ParamDef("GF_MAX_HOR_DIST", 50.0, 0.0, 10000.0, "m", "Geofence radius about home (0: none)", group="Geofence"),
    ParamDef("GF_MAX_VER_DIST", 30.0, 0.0, 1000.0, "m", "Geofence ceiling above home (0: none)", group="Geofence"),
    ParamDef("COM_EST_ACT", 3, 0, 3, "", "Estimator-failure action: 0 warn, 1 hold, 2 return, 3 land", kind="int",
             group="Commander"),
    ParamDef("SYS_CTRL_RATE", 250, 50, 1000, "Hz", "Control loop rate (a divisor of the IMU rate)", kind="int",
             group="System"),
    ParamDef("SYS_CTRL_MODE", 0, 0, 1, "", "Position controller: 0 this autopilot's LQR, 1 the paper's baseline",
             kind="int", group="System"),
)
