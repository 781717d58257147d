"""The estimator kernel's flat buffers: the fields of ``consts`` and ``state`` and their offsets.

:mod:`firmware_py.estimation.kernel` (the compiled and interpreted entry points),
:mod:`.attitude_kernel` and :mod:`.position_kernel` (the traced arithmetic) share them.
"""

from __future__ import annotations

from array import array

__all__ = ["ACC_LIMIT", "ACC_PREV", "B", "BG", "CONST_FIELDS", "F_NED", "GYRO_LIMIT", "GYRO_PREV", "N_CONSTS",
           "N_FRAME", "N_STATE", "OFFSET", "Q", "RATE", "STATE_FIELDS", "XD", "XO", "initial_state", "pack_consts"]

#: The constants: gravity, the IMU position (FRD) and whether it is not the frame centre (1.0 or 0.0).
CONST_FIELDS = ("gravity", "lever_x", "lever_y", "lever_z", "has_lever")

#: The state: attitude, gyro bias, previous gyro sample, previous NED acceleration (gravity
#: compensated), output position/velocity per axis, NED acceleration bias, NED specific force,
#: bias-corrected body rate, then the delayed filter's position/velocity per axis and the barometer offset.
STATE_FIELDS = (
    "qw", "qx", "qy", "qz", "bgx", "bgy", "bgz", "gyro_prev_x", "gyro_prev_y", "gyro_prev_z",
    "acc_prev_n", "acc_prev_e", "acc_prev_d", "pn", "vn", "pe", "ve", "pd", "vd", "bn", "be", "bd",
    "f_n", "f_e", "f_d", "rate_x", "rate_y", "rate_z", "dpn", "dvn", "dpe", "dve", "dpd", "dvd", "baro_offset",
)

N_CONSTS = len(CONST_FIELDS)
N_STATE = len(STATE_FIELDS)
#: Offsets of the state's groups.
Q, BG, GYRO_PREV, ACC_PREV, XO, B, F_NED, RATE, XD, OFFSET = (STATE_FIELDS.index(f) for f in (
    "qw", "bgx", "gyro_prev_x", "acc_prev_n", "pn", "bn", "f_n", "rate_x", "dpn", "baro_offset"))
N_FRAME = 7  # dt, accelerometer, gyro
ACC_LIMIT = 400.0  #: m/s^2: an accelerometer sample beyond it (either sign), or not finite, is garbage
GYRO_LIMIT = 70.0  #: rad/s: the same for the gyro


def initial_state(g: float) -> array:
    """A ``state`` buffer: level attitude, everything else zero but the specific force ``(0, 0, -g)``."""
    s = array("d", bytes(8 * N_STATE))
    s[Q] = 1.0
    s[F_NED + 2] = -g
    return s


def pack_consts(g: float, lever: tuple[float, float, float]) -> array:
    """The ``consts`` buffer."""
    return array("d", (g, *lever, 1.0 if any(v != 0.0 for v in lever) else 0.0))
