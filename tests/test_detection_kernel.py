"""The failure detector's actuator models: compiled and interpreted alike, and equal to the code they replaced."""

from __future__ import annotations

import math
import random
from array import array

import pytest

from firmware_py import detection_kernel as dk
from firmware_py.interface.messages import ActuatorCommand, SensorFrame


def _frame(t_us, servo, rotor) -> SensorFrame:
    return SensorFrame(t_us, (0.0, 0.0, -9.8), (0.0, 0.0, 0.0), (0.2, 0.0, 0.4), 101325.0, 0.0, 15.0, servo, rotor,
                       False, False, None, None)


def _old_step(models, servo_fb, rotor_fb, cmd, consts):
    """The detector's models as written by hand before the kernel (the reference): new models, behind, w, ratio."""
    gain, decay, slew, travel = consts
    out_models, behind_of, w_of, ratio_of = list(models), [0.0, 0.0], [0.0, 0.0], [1.0, 1.0]
    for axis in (0, 1):
        fb = servo_fb[axis]
        if not (-1e3 < fb < 1e3):
            continue
        u = cmd.mass_position_m[axis]
        u = travel if u > travel else (-travel if u < -travel else u)
        x = fb if models[axis] is None else models[axis]
        step = (u - x) * gain
        x += slew if step > slew else (-slew if step < -slew else step)
        behind = abs(u - fb) - abs(u - x)
        out_models[axis] = fb if behind <= 0.0 else x
        behind_of[axis] = behind
    for i in (0, 1):
        fb = rotor_fb[i]
        if not (-1e6 < fb < 1e6):
            continue
        u = cmd.rotor_speed_rad_s[i] if cmd.armed else 0.0
        w = fb if models[2 + i] is None else models[2 + i]
        w = u - (u - w) * decay
        out_models[2 + i] = fb if abs(u - fb) <= abs(u - w) else w
        w_of[i] = w
        if w >= 50.0:
            ratio_of[i] = fb / w
    return out_models, behind_of, w_of, ratio_of


def _state(consts, thresholds) -> array:
    st = array("d", bytes(8 * dk.N_STATE))
    st[0:4] = array("d", consts)
    st[4], st[5] = thresholds
    for k in range(4):
        st[dk.WATCHED + k] = 1.0
    return st


def _walk(check, seed: int, frames: int = 400):
    """A random walk of feedback and commands (with slips, stops and non-finite samples) through ``check``."""
    rng = random.Random(seed)
    consts = (1.0 - math.exp(-0.004 / 0.1), math.exp(-0.004 / 0.125), 0.36 / 2.5 * 0.004, 0.2)
    st = _state(consts, (0.02, 0.93))
    models = [None] * 4
    servo, rotor = [0.0, 0.0], [0.0, 0.0]
    seen = []
    for k in range(frames):
        armed = k > 20 and rng.random() > 0.02
        cmd = ActuatorCommand((rng.uniform(300, 700), rng.uniform(300, 700)), (rng.uniform(-0.3, 0.3),
                              rng.uniform(-0.3, 0.3)), armed)
        for a in (0, 1):
            servo[a] += rng.choice((0.0, 0.0, 0.3)) * (cmd.mass_position_m[a] - servo[a])
            rotor[a] += rng.choice((0.0, 0.2, 0.5)) * (cmd.rotor_speed_rad_s[a] - rotor[a])
        fb_servo = tuple(math.nan if rng.random() < 0.02 else v for v in servo)
        fb_rotor = tuple(math.inf if rng.random() < 0.02 else v for v in rotor)
        suspicious = check(st, _frame(4000 * k, fb_servo, fb_rotor), cmd)
        models, behind, w, ratio = _old_step(models, fb_servo, fb_rotor, cmd, consts)
        seen.append((suspicious, tuple(st)))
        for a in (0, 1):
            if -1e3 < fb_servo[a] < 1e3:
                assert st[dk.SERVO_MODEL + a] == models[a] and st[dk.BEHIND + a] == behind[a]
        for i in (0, 1):
            if -1e6 < fb_rotor[i] < 1e6:
                assert st[dk.ROTOR_MODEL + i] == models[2 + i] and st[dk.ROTOR_NOW + i] == w[i]
                if w[i] >= 50.0:
                    assert st[dk.RATIO + i] == ratio[i]
        late = any(-1e3 < fb_servo[a] < 1e3 and behind[a] > 0.02 for a in (0, 1))
        slow = any(-1e6 < fb_rotor[i] < 1e6 and w[i] >= 50.0 and ratio[i] < 0.93 for i in (0, 1))
        assert suspicious == (late or slow)
    return seen


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_the_interpreted_models_are_the_hand_written_ones(seed):
    _walk(dk.actuator_check_python, seed)


@pytest.mark.skipif(dk.NATIVE is None, reason="no compiled detector kernel")
@pytest.mark.parametrize("seed", [1, 2, 3])
def test_compiled_and_interpreted_models_are_bit_identical(seed):
    assert _walk(dk.NATIVE.actuator_check, seed) == _walk(dk.actuator_check_python, seed)


def test_a_channel_no_longer_watched_keeps_its_model():
    st = _state((0.5, 0.5, 1.0, 0.2), (0.02, 0.93))
    st[dk.WATCHED] = 0.0  # servo 1 declared failed
    st[dk.WATCHED + 2] = 0.0  # rotor 1 lost
    cmd = ActuatorCommand((400.0, 400.0), (0.1, 0.0), True)  # the unwatched ones far behind, the others on it
    assert dk.actuator_check(st, _frame(0, (0.0, 0.0), (0.0, 400.0)), cmd) is False
    assert st[dk.SERVO_MODELLED] == 0.0 and st[dk.SERVO_MODELLED + 1] == 1.0
    assert st[dk.ROTOR_MODELLED] == 0.0 and st[dk.ROTOR_MODELLED + 1] == 1.0
    assert st[dk.BEHIND] == 0.0


def test_bad_arguments_are_refused():
    cmd = ActuatorCommand((400.0, 400.0), (0.1, 0.1), True)
    with pytest.raises(ValueError, match="actuator_check"):
        dk.actuator_check(array("d", [0.0] * 3), _frame(0, (0.0, 0.0), (0.0, 0.0)), cmd)
    with pytest.raises((TypeError, AttributeError)):
        dk.actuator_check(_state((0.5, 0.5, 1.0, 0.2), (0.02, 0.93)), object(), cmd)
