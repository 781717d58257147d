"""The compiled estimator kernel: generated from the Python kernel, bit-identical to it."""

from __future__ import annotations

import dataclasses
import math
import os
import random
import shutil
import sysconfig
from array import array
from collections import deque

import pytest

from firmware_py.commander import MissionLeg
from firmware_py.estimation import Estimator, kernel
from firmware_py.navigation import Hover

from support.flight import make_flight, take_off_to_centre

native = pytest.mark.skipif(kernel.NATIVE is None, reason="firmware_py.estimation._native is not built here")

#: The kernel's entry points: compiled (as the module exports them) and interpreted.
_PYTHON = {"step": kernel.step_python, "output_step": kernel.output_step_python,
           "accel_bias_step": kernel.accel_bias_python, "rotate_step": kernel.rotate_python,
           "pose_attitude_step": kernel.pose_attitude_python, "advance": kernel.advance_python,
           "history_attitude": kernel.history_attitude_python, "pose_step": kernel.pose_python,
           "mag_step": kernel.mag_python, "h_pos_step": kernel.h_pos_python,
           "h_vel_step": kernel.h_vel_python, "v_pos_step": kernel.v_pos_python, "v_vel_step": kernel.v_vel_python,
           "baro_step": kernel.baro_python}
_FUNCTIONS = tuple(_PYTHON)


def _interpreted(mp: pytest.MonkeyPatch) -> None:
    for name, function in _PYTHON.items():
        mp.setattr(kernel, name, function)


def test_native_kernel_is_built_where_a_compiler_exists():
    compiler = (sysconfig.get_config_var("CC") or "cc").split()[0]
    if os.environ.get("MMC_NATIVE") == "0" or shutil.which(compiler) is None:
        pytest.skip("no C compiler, or MMC_NATIVE=0: the interpreted path is the one in use")
    assert kernel.NATIVE is not None, "a C compiler exists but firmware_py.estimation._native was not built or is stale"
    for name in _FUNCTIONS:
        assert getattr(kernel, name) is getattr(kernel.NATIVE, name)


def _record(sensors: str, seconds: float) -> list:
    """The sensor frames of a closed-loop flight: alignment, take-off, hold, then ``seconds`` of a 3 m step."""
    flight = make_flight(sensors=sensors, seed=4)
    ap = flight.autopilot
    frames = []
    step = ap.step

    def recording(frame):
        frames.append(frame)
        return step(frame)

    ap.step = recording
    take_off_to_centre(flight)
    ap.commander.hold()

    def step_leg(start):
        return Hover((start.position[0] + 3.0, start.position[1] - 2.0, start.position[2] + 1.0), yaw_rad=start.yaw)

    assert ap.commander.set_mission([MissionLeg(0, "3 m step", step_leg)])
    assert ap.commander.start_mission()
    flight.sim.run(seconds)
    return frames


@pytest.fixture(scope="module")
def recorded():
    return {name: _record(name, 8.0) for name in ("gps", "mocap")}


def _replay(frames, params=None) -> tuple:
    est = Estimator(params)
    states = [dataclasses.astuple(est.update(f)) for f in frames]
    return states, est.status()


def _garbage(frames: list) -> list:
    """Every 97th frame damaged: a NaN or absurd IMU sample, a backwards time, a bad pose or fix."""
    nan = math.nan
    out = list(frames)
    for i in range(500, len(out), 97):
        f = out[i]
        kind = (i // 97) % 5
        if kind == 0:
            f = dataclasses.replace(f, accel_frd_m_s2=(nan, 0.0, -9.8))
        elif kind == 1:
            f = dataclasses.replace(f, gyro_frd_rad_s=(0.0, 1e3, 0.0))
        elif kind == 2:
            f = dataclasses.replace(f, time_us=f.time_us - 10_000)
        elif kind == 3 and f.pose is not None:
            f = dataclasses.replace(f, pose=dataclasses.replace(f.pose, position_ned_m=(50.0, 0.0, -1.5)))
        else:
            f = dataclasses.replace(f, servo_position_m=(nan, 0.0), baro_altitude_m=nan, baro_updated=True)
        out[i] = f
    return out


@pytest.mark.slow
@native
@pytest.mark.parametrize("sensors, params, damaged", [
    ("gps", None, False), ("mocap", None, False), ("gps", {"EKF_IMU_POS_Z": 0.0}, False), ("mocap", None, True),
])
def test_compiled_and_interpreted_estimator_are_bit_identical_over_a_flight(recorded, sensors, params, damaged):
    frames = _garbage(recorded[sensors]) if damaged else recorded[sensors]
    compiled = _replay(frames, params)
    with pytest.MonkeyPatch.context() as mp:
        _interpreted(mp)
        interpreted = _replay(frames, params)
    assert len(compiled[0]) == len(frames) > 3000
    status = compiled[1]
    assert status["converged"] or damaged
    assert status["attitude_aiding"] == ("pose" if sensors == "mocap" else "velocity")
    if damaged:
        assert status["counters"]["imu_rejected"] > 10 and status["counters"]["baro_invalid"] > 5
    assert compiled == interpreted  # every estimate, the counters and the filter's status, exactly


def _same(a, b) -> bool:
    """Equal sequences of numbers, NaN matching NaN."""
    return len(a) == len(b) and all((x == y) or (math.isnan(x) and math.isnan(y)) for x, y in zip(a, b))


def _flat(out) -> list:
    x = []
    for item in out:
        x += _flat(item) if isinstance(item, tuple) else [float(item)]
    return x


def _random_state(rng: random.Random) -> array:
    s = array("d", (rng.uniform(-3.0, 3.0) for _ in range(kernel.N_STATE)))
    q = [rng.gauss(0.0, 1.0) for _ in range(4)]
    n = math.sqrt(sum(c * c for c in q))
    s[kernel.Q:kernel.Q + 4] = array("d", (c / n for c in q))
    if rng.random() < 0.05:
        s[rng.randrange(kernel.N_STATE)] = rng.choice([math.nan, math.inf, -math.inf])
    return s


@pytest.mark.slow
@native
def test_every_kernel_function_is_bit_identical_on_random_inputs():
    rng = random.Random(7)
    for _ in range(2000):
        s = _random_state(rng)
        lever = rng.choice([(0.0, 0.0, 0.0), (0.01, -0.02, -0.03)])
        consts = kernel.pack_consts(rng.uniform(9.7, 9.9), lever)
        x = [rng.uniform(-20.0, 20.0) for _ in range(6)]
        if rng.random() < 0.1:
            x[rng.randrange(6)] = rng.choice([400.0, -70.0, 1e3, math.nan, math.inf, "x", None, 10**400])
        dt = rng.choice([0.004, 0.004, rng.uniform(0.0, 0.1)])
        corr = tuple(rng.uniform(-1.0, 1.0) for _ in range(4))
        rot = [rng.uniform(-0.01, 0.01) for _ in range(3)] + [rng.uniform(0.0, 0.1)] + \
            [rng.uniform(-0.1, 0.1) for _ in range(3)] + [rng.choice([0.0, 1.0])]
        qm = tuple(rng.uniform(-1.0, 1.0) for _ in range(4))
        pose = [*qm, *s[:4], rng.uniform(0.0, 0.05), rng.uniform(0.0, 0.1), rng.uniform(0.0, 0.1), *corr,
                rng.choice([-1.0, rng.uniform(0.0, 0.01)]), rng.uniform(0.0, 0.5)]
        u3 = _covariance(rng, 3)
        u4 = _covariance(rng, 4)
        d = rng.choice([0.0, -0.004, rng.uniform(0.0, 0.3)])
        noise = [rng.uniform(0.0, 0.1) for _ in range(3)]
        z = [rng.gauss(0.0, 1.0) for _ in range(4)]
        tau = rng.uniform(-0.01, 0.1)
        gate2 = rng.choice([0.5, 25.0, 1e6])
        flag = rng.choice([0.0, 1.0])
        big_t = rng.uniform(0.0, 0.2)
        calls = [("step", (consts, "s", dt, tuple(x[:3]), x[3:])), ("output_step", ("s",)), ("accel_bias_step", ("s",)),
                 ("rotate_step", ("s", *rot, *corr)), ("pose_attitude_step", ("s", *pose)),
                 ("mag_step", ("s", *[rng.uniform(-0.5, 0.5) for _ in range(3)], 0.07, rng.choice([0.05, 3.0]),
                               flag, rng.uniform(0.0, 0.5), 5.0, 0.01, *corr)),
                 ("h_pos_step", ("s", *u3, d, *noise[:2], z[0], z[1], 0.3, tau, z[2], z[3], gate2, flag, big_t)),
                 ("h_vel_step", ("s", *u3, z[0], z[1], 0.01, tau, z[2], z[3], gate2, big_t)),
                 ("v_pos_step", ("s", *u4, d, *noise, z[0], 0.3, tau, z[2], gate2, flag, big_t)),
                 ("v_vel_step", ("s", *u4, z[0], 0.01, tau, z[2], gate2, big_t)),
                 ("baro_step", ("s", *u4, d, *noise, 488.0 + z[0], 488.0, 0.01, tau, z[2], gate2, flag, big_t))]
        for name, args in calls:
            results = []
            for function in (getattr(kernel.NATIVE, name), _PYTHON[name]):
                state = array("d", s)
                out = function(*[state if a == "s" else a for a in args])
                results.append((_flat(out if isinstance(out, tuple) else (out,)) if out is not None else None,
                                list(state)))
            (out_c, state_c), (out_p, state_p) = results
            assert (out_c is None) == (out_p is None) and _same(out_c or [], out_p or []), name
            assert _same(state_c, state_p) and (out_c is not None or _same(state_c, s)), name


def _covariance(rng: random.Random, n: int) -> tuple:
    """An upper triangle, row by row, of a random symmetric positive definite n x n matrix."""
    a = [[rng.gauss(0.0, 0.5) for _ in range(n)] for _ in range(n)]
    p = [[sum(a[i][k] * a[j][k] for k in range(n)) + (0.01 if i == j else 0.0) for j in range(n)] for i in range(n)]
    return tuple(p[i][j] for i in range(n) for j in range(i, n))


@native
def test_history_attitude_interpolates_and_carries_corrections_forward():
    rng = random.Random(3)
    corrections = [tuple(rng.uniform(-1.0, 1.0) for _ in range(4)) for _ in range(3)]
    hist = deque()
    for i in range(20):
        q = tuple(rng.uniform(-1.0, 1.0) for _ in range(4))
        hist.append((1000 + 4000 * i, q, corrections[min(i // 7, 2)]))
    for t_us in [0, 999, 1000, 1001, 3000, 5000, 29_000, 40_000, 77_000, 78_999, 79_000, 90_000]:
        for corr in (corrections[2], corrections[0], tuple(list(corrections[2]))):
            compiled = kernel.NATIVE.history_attitude(hist, t_us, corr)
            assert compiled == kernel.history_attitude_python(hist, t_us, corr)
            assert (compiled is None) == (t_us < 1000)
            pose = (0.9, 0.1, -0.2, 0.3, 0.01, 0.05, 0.02, corr, 0.001, 0.02)
            states = [kernel.initial_state(9.81), kernel.initial_state(9.81)]
            results = [f(s, hist, t_us, *pose) for f, s in zip((kernel.NATIVE.pose_step, kernel.pose_python), states)]
            assert results[0] == results[1] and states[0] == states[1]
    assert kernel.NATIVE.history_attitude(deque(), 5000, corrections[0]) is None


@native
def test_advance_runs_and_removes_the_steps_it_may_and_adjusts_for_the_moved_bias():
    moved_then, moved_now = (0.0, 0.0), (0.01, -0.02)
    steps = [(1000 * i, 1000 * (i + 1), 0.001, 0.1 * i, -0.2, 0.05, moved_then if i < 5 else moved_now)
             for i in range(10)]
    for horizon, t_next, ran in [(10_000, None, 10), (6_500, None, 6), (10_000, 4_000, 4), (10_000, 3_999, 3),
                                 (500, None, 0), (10_000, 500, 0)]:
        states = []
        for function in (kernel.NATIVE.advance, kernel.advance_python):
            state = array("d", range(kernel.N_STATE))
            inputs = deque(steps)
            assert function(state, inputs, horizon, t_next, moved_now) == (1000 * ran if ran else None)
            assert list(inputs) == steps[ran:]
            states.append(state)
        assert states[0] == states[1]
        assert (states[0] != array("d", range(kernel.N_STATE))) == (ran > 0)


@pytest.mark.parametrize("name", _FUNCTIONS)
def test_functions_refuse_bad_buffers_and_arguments(name):
    functions = [_PYTHON[name]] + ([getattr(kernel.NATIVE, name)] if kernel.NATIVE is not None else [])
    consts, state = kernel.pack_consts(9.81, (0.0, 0.0, -0.03)), kernel.initial_state(9.81)
    u3, u4 = (1.0, 0.0, 0.0, 1.0, 0.0, 0.1), (1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.1, 0.0, 0.25)
    args = {"step": (consts, state, 0.004, (0.0, 0.0, -9.81), (0.0, 0.0, 0.0)), "output_step": (state,),
            "rotate_step": (state, 0.0, 0.0, 0.01, 0.1, 0.0, 0.0, 0.1, 1.0, 1.0, 0.0, 0.0, 0.0),
            "pose_attitude_step": (state, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.01, 0.1, 0.1, 1.0, 0.0, 0.0, 0.0,
                                   -1.0, 0.01),
            "advance": (state, deque([(0, 4000, 0.004, 0.0, 0.0, 0.0, (0.0, 0.0))]), 4000, None, (0.0, 0.0)),
            "accel_bias_step": (state,),
            "mag_step": (state, 0.2, 0.0, 0.4, 0.07, 0.5, 1.0, 0.02, 5.0, 0.01, 1.0, 0.0, 0.0, 0.0),
            "history_attitude": (deque([(0, (1.0, 0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0))]), 100,
                                 (1.0, 0.0, 0.0, 0.0)),
            "pose_step": (state, deque([(0, (1.0, 0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0))]), 100, 1.0, 0.0, 0.0, 0.0,
                          0.01, 0.1, 0.1, (1.0, 0.0, 0.0, 0.0), -1.0, 0.01),
            "h_pos_step": (state, *u3, 0.1, 0.01, 0.001, 1.0, 2.0, 0.3, 0.007, 0.0, 0.0, 25.0, 1.0, 0.1),
            "h_vel_step": (state, *u3, 1.0, 2.0, 0.01, 0.007, 0.0, 0.0, 25.0, 0.1),
            "v_pos_step": (state, *u4, 0.1, 0.01, 0.001, 0.001, 1.0, 0.3, 0.007, 0.0, 25.0, 1.0, 0.1),
            "v_vel_step": (state, *u4, 1.0, 0.01, 0.007, 0.0, 25.0, 0.1),
            "baro_step": (state, *u4, 0.1, 0.01, 0.001, 0.001, 489.0, 488.0, 0.01, 0.007, 0.0, 25.0, 1.0, 0.1)}[name]
    for function in functions:
        function(*args)
        if name == "pose_step":
            continue  # pose_attitude_step's and history_attitude's checks, composed
        if name == "history_attitude":
            if function is not _PYTHON[name]:
                with pytest.raises(TypeError):
                    function(deque([(0, (1.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0))]), 100, args[2])
                with pytest.raises(TypeError):
                    function(*args, 1.0)
            continue
        i = 1 if name == "step" else 0
        with pytest.raises((ValueError, TypeError, IndexError)):
            function(*args[:i], state[:-1], *args[i + 1:])
        if function is not _PYTHON[name]:
            with pytest.raises((TypeError, BufferError)):
                function(*args[:i], bytes(8 * kernel.N_STATE), *args[i + 1:])  # read-only state
            if name == "step":
                assert function(*args[:-1], "fast") is None  # not a sample: rejected, as out of range
                with pytest.raises(TypeError):
                    function(consts, state, "fast", *args[3:])
            else:
                with pytest.raises(TypeError):
                    function(*args[:-1], "fast")
            with pytest.raises(TypeError):
                function(*args, 1.0)


def test_field_tables_match_the_buffers():
    assert len(kernel.initial_state(9.81)) == kernel.N_STATE == len(set(kernel.STATE_FIELDS))
    assert len(kernel.pack_consts(9.81, (0.0, 0.0, 0.0))) == kernel.N_CONSTS
    source = kernel.generate_c()
    assert f"#define IMU_STEP_IN {kernel.N_CONSTS + kernel.N_STATE + 7}" in source
    assert f"#define IMU_STEP_OUT {kernel.N_STATE + 7}" in source
