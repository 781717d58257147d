"""The compiled plant kernel: generated from the Python equations, bit-identical to them."""

from __future__ import annotations

import math
import os
import shutil
import sysconfig
from array import array

import numpy as np
import pytest

from firmware_py.codegen import TRACE_OPS, Trace, TraceError, Value, trace
from firmware_py.interface.airframe import reference_airframe
from firmware_py.interface.messages import ActuatorCommand
from sitl import kernel
from sitl.environment import Gust, WindConfig
from sitl.plant import BatchPlant, Plant, PlantError

AF = reference_airframe()
native = pytest.mark.skipif(kernel.NATIVE is None, reason="sitl._native is not built here")


def test_native_kernel_is_built_where_a_compiler_exists():
    compiler = (sysconfig.get_config_var("CC") or "cc").split()[0]
    if os.environ.get("MMC_NATIVE") == "0" or shutil.which(compiler) is None:
        pytest.skip("no C compiler, or MMC_NATIVE=0: the interpreted path is the one in use")
    assert kernel.NATIVE is not None, "a C compiler exists but sitl._native was not built or is stale"


def _fly(plant: Plant) -> list:
    """Take off, fly mass steps past the servo slew limit through turbulence and a gust, land."""
    om = AF.hover_rotor_speed_rad_s
    log = []
    for k in range(1500):
        t = k * 0.004
        if t < 0.5:
            cmd = ActuatorCommand((om * 1.1, om * 1.1), (0.0, 0.0))
        elif t < 2.6:
            step = 0.03 if (k // 10) % 2 else -0.03  # steps beyond the servo's linear range (tau * slew)
            cmd = ActuatorCommand((om + 3.0 * math.sin(t), om), (step, -step))
        else:
            cmd = ActuatorCommand((om * 0.85, om * 0.85), (0.0, 0.0))  # sink back onto the ground
        log.append(plant.step(cmd, 0.004))
    return log


def _plant() -> Plant:
    wind = WindConfig(steady_ned_m_s=(1.5, -0.5, 0.0), turbulence_sigma_m_s=(0.4, 0.4, 0.2),
                      gusts=(Gust(start_s=1.5, duration_s=0.6, peak_ned_m_s=(0.0, 4.0, 0.0)),))
    return Plant(wind=wind, seed=7, condition=["cond3"])


@pytest.mark.slow
@native
def test_compiled_and_interpreted_plant_are_bit_identical(monkeypatch):
    compiled = _fly(_plant())
    monkeypatch.setattr(kernel, "run", kernel.run_python)
    monkeypatch.setattr(kernel, "truth", kernel.truth_python)
    interpreted = _fly(_plant())
    assert any(t.on_ground for t in compiled[:50]) and not compiled[400].on_ground and compiled[-1].on_ground
    assert max(abs(v) for t in compiled for v in t.mass_velocity_m_s) == pytest.approx(AF.servo_slew_m_s)
    for a, b in zip(compiled, interpreted):
        assert a == b  # every field, exactly


def test_interpreted_batch_agrees_with_the_compiled_one(monkeypatch):
    def fly(batch):
        om = AF.hover_rotor_speed_rad_s
        for k in range(50):
            batch.step(np.array([[om + 2.0, om], [om, om - 1.0]]), np.array([[0.03, 0.0], [0.0, -0.15]]), 0.004)
        return batch.cog_position_ned_m, batch.quaternion_wxyz

    first = fly(BatchPlant([AF, AF]))
    monkeypatch.setattr(kernel, "NATIVE", None)
    second = fly(BatchPlant([AF, AF]))
    for a, b in zip(first, second):
        assert np.allclose(a, b, rtol=0.0, atol=1e-12)


@pytest.mark.parametrize("run", [kernel.run_python] + ([kernel.NATIVE.run] if kernel.NATIVE else []))
def test_run_refuses_mismatched_buffers_and_stops_at_a_non_finite_state(run):
    plant = Plant(on_ground=False)
    consts, state = array("d", plant._consts), array("d", plant._state)
    with pytest.raises((ValueError, TypeError)):
        run(consts[:-1], state, array("d", [0.0] * 3), 2)
    with pytest.raises((ValueError, TypeError)):
        run(consts, state, array("d", [0.0] * 5), 2)
    if run is not kernel.run_python:
        with pytest.raises((TypeError, BufferError)):
            run(consts, bytes(8 * len(state)), array("d", [0.0] * 3), 2)  # read-only state
    assert run(consts, state, array("d", [0.0] * 3), 3) == 3
    good = array("d", state)
    winds = array("d", [0.0] * 6 + [math.nan] * 3)
    assert run(consts, state, winds, 3) == 2  # the third step's wind is NaN
    assert all(map(math.isfinite, state)) and state != good


def test_a_diverging_plant_raises_and_keeps_its_last_finite_state(monkeypatch):
    plant = Plant(on_ground=False)
    plant.step(None, 0.004)
    monkeypatch.setattr(plant._wind, "constant_ned_m_s", None)
    monkeypatch.setattr(plant._wind, "at", lambda t: (math.nan, 0.0, 0.0) if t > 0.0055 else (0.0, 0.0, 0.0))
    with pytest.raises(PlantError, match="diverged at t = 0.006 s"):
        plant.step(None, 0.004)
    assert all(map(math.isfinite, plant.state_vector)) and plant.time_s == pytest.approx(0.006)


def test_absurd_wind_is_refused_with_a_reason():
    with pytest.raises(ValueError, match="limited to 100 m/s"):
        WindConfig(steady_ned_m_s=(1e308, 0.0, 0.0))


def test_tracer_records_python_arithmetic_in_evaluation_order():
    lines, n = trace(lambda v, ops: (v[0] + v[1] + v[2], 2.0 * v[0] - v[1] / 3.0, ops.minimum(v[0], 1.0)), 3)
    assert n == 3
    text = "\n".join(lines)
    assert "const double t0 = in[0] + in[1];" in text and "t0 + in[2]" in text
    assert "2.0 * in[0]" in text and "in[1] / 3.0" in text
    assert "in[0] > 1.0;" in text and "? 1.0 : in[0];" in text  # Python's min keeps its first argument on ties


def test_tracer_shares_common_subexpressions_and_scopes_branches():
    def f(v, ops):
        a = v[0] * v[1]
        b = v[0] * v[1]
        inside = ops.cond(v[2] > 0.0, lambda: (v[0] * v[1] + 1.0,), lambda: (0.0,))
        return a + b, inside[0], v[0] * v[1] + 1.0

    lines, _ = trace(f, 3)
    text = "\n".join(lines)
    assert text.count("in[0] * in[1]") == 1
    assert text.count("+ 1.0") == 2  # the branch's temporaries are not visible after it
    assert "if (" in text and "} else {" in text


def test_tracer_refuses_what_c_would_compute_differently():
    t = Trace()
    x = Value(t, "in[0]")
    with pytest.raises(TraceError, match="ops.where or ops.cond"):
        bool(x > 0.0)
    with pytest.raises(TraceError):
        x ** 2
    with pytest.raises(TraceError):
        float(x)
    with pytest.raises(TraceError, match="boolean"):
        (x > 0.0) + 1.0
    with pytest.raises(TraceError):
        TRACE_OPS.where(1.0 + x, x, 0.0)


def test_truth_groups_are_the_fields_of_truth_state():
    from dataclasses import fields

    from firmware_py.interface.messages import TruthState

    names = [f.name for f in fields(TruthState)]
    assert names[0] == "time_s" and names[-2:] == ["on_ground", "extra"]
    assert [name for name, _ in kernel.TRUTH_GROUPS] == names[1:-2]


@pytest.mark.parametrize("truth", [kernel.truth_python] + ([kernel.NATIVE.truth] if kernel.NATIVE else []))
def test_truth_state_is_assembled_from_the_outputs_and_the_state(truth):
    from firmware_py.interface.messages import TruthState
    from sitl.plant import euler_from_quaternion

    plant = _plant()
    log = _fly(plant)
    s, w = plant._state, plant._winds
    j = plant._wind_row
    out = kernel.truth_outputs(plant.params, s[:13], s[kernel.N_STATE:kernel.N_STATE_ROW], w[3 * j:3 * j + 3])
    k = kernel.N_STATE
    expected = TruthState(
        time_s=plant.time_s, position_ned_m=out[0:3], velocity_ned_m_s=out[3:6], quaternion_wxyz=tuple(s[6:10]),
        euler_rad=euler_from_quaternion(*s[6:10]), angular_velocity_frd_rad_s=out[6:9],
        angular_acceleration_frd_rad_s2=out[9:12], specific_force_imu_frd_m_s2=out[12:15],
        cog_position_ned_m=tuple(s[0:3]), cog_velocity_ned_m_s=tuple(s[3:6]), mass_position_m=(s[k], s[k + 3]),
        mass_velocity_m_s=(s[k + 1], s[k + 4]), rotor_speed_rad_s=(s[k + 6], s[k + 8]), thrust_n=out[15],
        wind_ned_m_s=tuple(w[3 * j:3 * j + 3]), on_ground=out[16] > -1e-3)
    got = truth(plant._consts, s, w, j, plant.time_s, TruthState)
    assert got == expected and log[-1] == expected and got.on_ground
    assert all(type(v) is tuple for v in (got.position_ned_m, got.euler_rad, got.wind_ned_m_s))
    assert type(got.thrust_n) is float and type(got.on_ground) is bool
    with pytest.raises((ValueError, TypeError)):
        truth(plant._consts, s, w, len(w) // 3, plant.time_s, TruthState)  # no such wind row
