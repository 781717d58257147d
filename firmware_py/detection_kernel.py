"""The per-frame arithmetic of the failure detector's actuator checks, interpreted or compiled.

:func:`actuator_step` advances the models of the slowest healthy servos and rotors
(:mod:`firmware_py.failure_detection`) by one frame and says whether any channel looks
suspicious: a servo farther behind its command than that model by more than ``FD_SRV_ERR``, or
a rotor judged (model at 50 rad/s or more) whose speed is below ``max(FD_MOT_OFF, FD_MOT_DEG)``
of the model. Most frames are not, and the detector's Python then has nothing to do; on the
others it reads the channel values the step stored and times and declares the failures.

It is plain scalar Python; :mod:`firmware_py.codegen` traces it into
``firmware_py/_detection_native.c``, compiled into ``firmware_py._detection_native``. Both paths
perform the same floating-point operations in the same order (bit-identical verdicts); without
a C compiler, or with ``MMC_NATIVE=0``, :func:`actuator_check_python` runs.

``state`` (``array('d')``, :data:`N_STATE` values, :data:`STATE_FIELDS`) holds the per-frame
constants (set by the detector when the frame interval or a parameter changes), which channels
are still watched, the models, and the channel values of the last step.
"""

from __future__ import annotations

import logging
from pathlib import Path

from firmware_py.codegen import FLOAT_OPS
from firmware_py.codegen import bindings as b

__all__ = ["EXTENSION", "N_STATE", "NATIVE", "STATE_FIELDS", "actuator_check", "actuator_check_python",
           "actuator_step", "generate_c"]

log = logging.getLogger(__name__)

STATE_FIELDS = (
    # constants of the step
    "servo_gain", "rotor_decay", "slew_step_m", "travel_m", "servo_error_m", "rotor_ratio",
    # 1: the channel is watched (not declared failed for good)
    "servo1_watched", "servo2_watched", "rotor1_watched", "rotor2_watched",
    # written by the step
    "servo1_model_m", "servo2_model_m", "servo1_modelled", "servo2_modelled",
    "rotor1_model_rad_s", "rotor2_model_rad_s", "rotor1_modelled", "rotor2_modelled",
    "servo1_behind_m", "servo2_behind_m", "servo1_command_m", "servo2_command_m",
    "rotor1_model_now_rad_s", "rotor2_model_now_rad_s", "rotor1_ratio", "rotor2_ratio",
)
N_STATE = len(STATE_FIELDS)
#: Where the step's outputs start in the state (it writes all of them).
OUTPUTS = STATE_FIELDS.index("servo1_model_m")
SERVO_GAIN, ROTOR_DECAY, SLEW_STEP, TRAVEL, SERVO_ERROR, ROTOR_RATIO = range(6)
WATCHED, SERVO_MODEL, SERVO_MODELLED = 6, 10, 12
ROTOR_MODEL, ROTOR_MODELLED, BEHIND, COMMAND, ROTOR_NOW, RATIO = 14, 16, 18, 20, 22, 24
#: Rotor models below this speed are not judged (idle, spinning up from rest), rad/s.
ROTOR_JUDGED_RAD_S = 50.0


def actuator_step(s, servo_fb, rotor_fb, mass_cmd, rotor_cmd, armed, ops=FLOAT_OPS) -> tuple:
    """One frame of the actuator models.

    Parameters
    ----------
    s : sequence
        The state (:data:`STATE_FIELDS`).
    servo_fb, rotor_fb : sequence
        The frame's servo positions (m) and rotor speeds (rad/s), two each.
    mass_cmd, rotor_cmd : sequence
        The command held since the previous frame, two each.
    armed : float
        1 if the command is armed (the rotors' command counts), else 0.

    Returns
    -------
    tuple
        The 16 values of :data:`STATE_FIELDS` from ``servo1_model_m``, then 1 if a channel looks
        suspicious, else 0.
    """
    where = ops.where
    gain, decay, slew, travel, err_max, ratio_min = s[0], s[1], s[2], s[3], s[4], s[5]
    models, modelled, behinds, commands = [], [], [], []
    suspicious = None
    for a in (0, 1):
        fb = servo_fb[a]
        watched = (s[WATCHED + a] > 0.5) & (fb > -1e3) & (fb < 1e3)
        u = mass_cmd[a]
        u = where(u > travel, travel, where(u < -travel, -travel, u))
        x = where(s[SERVO_MODELLED + a] > 0.5, s[SERVO_MODEL + a], fb)
        step = (u - x) * gain
        x = x + where(step > slew, slew, where(step < -slew, -slew, step))
        behind = abs(u - fb) - abs(u - x)
        models.append(where(watched, where(behind <= 0.0, fb, x), s[SERVO_MODEL + a]))
        modelled.append(where(watched, 1.0, s[SERVO_MODELLED + a]))
        behinds.append(where(watched, behind, 0.0))
        commands.append(u)
        late = watched & (behind > err_max)
        suspicious = late if suspicious is None else suspicious | late
    rotor_models, rotor_modelled, nows, ratios = [], [], [], []
    for i in (0, 1):
        fb = rotor_fb[i]
        watched = (s[WATCHED + 2 + i] > 0.5) & (fb > -1e6) & (fb < 1e6)
        u = where(armed > 0.5, rotor_cmd[i], 0.0)
        w = where(s[ROTOR_MODELLED + i] > 0.5, s[ROTOR_MODEL + i], fb)
        w = u - (u - w) * decay
        rotor_models.append(where(watched, where(abs(u - fb) <= abs(u - w), fb, w), s[ROTOR_MODEL + i]))
        rotor_modelled.append(where(watched, 1.0, s[ROTOR_MODELLED + i]))
        judged = watched & (w >= ROTOR_JUDGED_RAD_S)
        ratio = fb / where(judged, w, 1.0)
        nows.append(w)
        ratios.append(ratio)
        suspicious = suspicious | (judged & (ratio < ratio_min))
    return (*models, *modelled, *rotor_models, *rotor_modelled, *behinds, *commands, *nows, *ratios,
            where(suspicious, 1.0, 0.0))


def actuator_check_python(state, frame, command) -> bool:
    """Interpreted :func:`actuator_check`."""
    if len(state) != N_STATE:
        raise ValueError("actuator_check: buffer sizes do not match (state)")
    out = actuator_step(state, frame.servo_position_m, frame.rotor_speed_rad_s, command.mass_position_m,
                        command.rotor_speed_rad_s, float(command.armed))
    for k in range(16):
        state[OUTPUTS + k] = out[k]
    return out[16] != 0.0


# ---------------------------------------------------------------------- the compiled extension
_FRAME_READ = (("servo_position_m", 2), ("rotor_speed_rad_s", 2))
_COMMAND_READ = (("mass_position_m", 2), ("rotor_speed_rad_s", 2), ("armed", 1))


def _step_flat(v, ops):
    n = N_STATE
    return actuator_step(v, v[n:n + 2], v[n + 2:n + 4], v[n + 4:n + 6], v[n + 6:n + 8], v[n + 8], ops)


EXTENSION = b.Extension(
    module="firmware_py._detection_native", source=Path(__file__).with_name("_detection_native.c"),
    what="the failure detector's actuator models",
    header="""Generated by `python -m firmware_py.codegen` from firmware_py/detection_kernel.py: do not
edit. Compile without floating-point contraction (-ffp-contract=off) so that the results are
bit-identical to the interpreted detector arithmetic.""",
    kernels=(b.Kernel("actuators", _step_flat, N_STATE + 9),),
    functions=(b.Function(
        "actuator_check", "actuator_check(state, frame, command) -> bool\n\n"
        "firmware_py.detection_kernel.actuator_step on the frame's servo and rotor feedback and the\n"
        "command's set-points; the channel values go into state; True if a channel looks suspicious.",
        params=(b.Buffer("state", N_STATE, writable=True), b.Attributes("frame", _FRAME_READ),
                b.Attributes("command", _COMMAND_READ)),
        calls=(b.Call("actuators", (b.Part("state"), *(b.Attr("frame", name) for name, _ in _FRAME_READ),
                                    *(b.Attr("command", name) for name, _ in _COMMAND_READ)),
                      stores=(("state", OUTPUTS, b.Out("actuators", 0, 16)),)),),
        result=b.Bool(b.Out("actuators", 16))),),
)
"""The compiled extension: its traced function and its Python function (see :mod:`firmware_py.codegen.bindings`)."""

NATIVE = EXTENSION.load()
"""The compiled detector arithmetic, or None (then :func:`actuator_check` is interpreted)."""

actuator_check = NATIVE.actuator_check if NATIVE is not None else actuator_check_python
"""``actuator_check(state, frame, command) -> bool``: :func:`actuator_step`, its channel values stored in ``state``."""


def generate_c() -> str:
    """The C source of ``firmware_py._detection_native`` for the current detector arithmetic."""
    return EXTENSION.generate_c()
