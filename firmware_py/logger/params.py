"""Parameters of the flight logger (PX4's SDLOG_* where they mean the same)."""

from firmware_py.params import ParamDef

PARAMS = (
    ParamDef("SDLOG_MODE", 0, -1, 2, "", "When to log: -1 never, 0 from arming to disarming, 1 from boot to "
             "disarming, 2 from boot to shutdown (one ULog file each)", kind="int", group="SD Logging"),
    ParamDef("SDLOG_PROFILE", 11, 1, 15, "", "Topic sets (bits): 1 default, 2 estimator innovations, 4 high rate "
             "(fast topics every frame), 8 SITL ground truth", kind="int", group="SD Logging"),
    ParamDef("SDLOG_RATE", 25, 1, 250, "Hz", "Rate of the fast topics (a fifth of it for the medium ones, a "
             "twenty-fifth for the slow ones)", kind="int", group="SD Logging"),
)
