"""The compiled control law: generated from the Python law, bit-identical to it."""

from __future__ import annotations

import dataclasses
import math
import os
import random
import shutil
import sysconfig
from array import array

import pytest

from firmware_py.commander import MissionLeg
from firmware_py.control import law
from firmware_py.control.allocation import INVALID_INPUT, SAT_THRUST
from firmware_py.control.controller import Controller
from firmware_py.estimation.state import EstimatorState
from firmware_py.interface.airframe import reference_airframe
from firmware_py.navigation import Hover, TrajectoryPoint, paper_figure8

from support.flight import fly_figure8, make_flight, paper_case, take_off_to_centre

AF = reference_airframe()
native = pytest.mark.skipif(law.NATIVE is None, reason="firmware_py.control._native is not built here")
STEPS = [law.step_python] + ([law.NATIVE.step] if law.NATIVE is not None else [])


def test_native_law_is_built_where_a_compiler_exists():
    compiler = (sysconfig.get_config_var("CC") or "cc").split()[0]
    if os.environ.get("MMC_NATIVE") == "0" or shutil.which(compiler) is None:
        pytest.skip("no C compiler, or MMC_NATIVE=0: the interpreted path is the one in use")
    assert law.NATIVE is not None, "a C compiler exists but firmware_py.control._native was not built or is stale"
    assert law.step is law.NATIVE.step


def _fly_recorded() -> list:
    """Take off, fly the w = 1 figure-8 (cond3), then a 3 m reference step; log every control step."""
    flight = make_flight(condition="cond3", seed=2)
    ap = flight.autopilot
    ctl = ap.controller
    log = []
    update = ctl.update

    def recording(est, ref, dt_s):
        cmd = update(est, ref, dt_s)
        st = ctl.status
        log.append((cmd, st.flags, st.thrust_cmd_n, st.torque_cmd_n_m, st.position_error_m, ctl.integrals))
        return cmd

    ctl.update = recording
    take_off_to_centre(flight)
    fly_figure8(flight, paper_case(1.0))
    ap.commander.hold()

    def step(start):
        return Hover((start.position[0] + 3.0, start.position[1] - 2.0, start.position[2] + 1.0), yaw_rad=start.yaw)

    assert ap.commander.set_mission([MissionLeg(0, "3 m step", step)])
    assert ap.commander.start_mission()
    flight.sim.run(6.0)
    return log


@pytest.fixture(scope="module")
def flights():
    compiled = _fly_recorded()
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(law, "step", law.step_python)
        interpreted = _fly_recorded()
    return compiled, interpreted


@pytest.mark.slow
@native
def test_compiled_and_interpreted_controller_are_bit_identical_in_flight(flights):
    compiled, interpreted = flights
    assert len(compiled) == len(interpreted) > 10000
    flags = [entry[1] for entry in compiled]
    assert any(f & SAT_THRUST for f in flags), "the step should saturate the thrust"
    assert max(abs(entry[0].mass_position_m[1]) for entry in compiled) > 0.05  # the w = 1 figure-8 uses the masses
    for a, b in zip(compiled, interpreted):
        assert a == b  # commands, flags, status and integrals, exactly


def _random_inputs(rng: random.Random, reference):
    q = [rng.gauss(0.0, 1.0) for _ in range(4)]
    n = math.sqrt(sum(c * c for c in q))
    est = EstimatorState(0, tuple(rng.uniform(-5, 5) for _ in range(3)), tuple(rng.uniform(-3, 3) for _ in range(3)),
                         tuple(c / n for c in q), (0.0, 0.0, 0.0), tuple(rng.uniform(-2, 2) for _ in range(3)),
                         (rng.uniform(-0.2, 0.2), rng.uniform(-0.2, 0.2)), (rng.uniform(0, 280), rng.uniform(0, 280)))
    dt = rng.choice([0.004, 0.004, 0.004, 0.0, -1.0, 2.0, math.nan])
    return est, reference.sample(rng.uniform(0.0, reference.duration_s)), dt


@native
@pytest.mark.parametrize("params", [
    {}, {"CTL_FF_EN": 0}, {"CTL_DRAG_FF": 0}, {"CTL_LAG_COMP": 0}, {"CTL_INT_EN": 0}, {"CTL_TRQ_LPF_HZ": 0.0},
    {"CTL_TRQ_FB_MAX": 0.05, "CTL_TILT_MAX": 0.02, "CTL_THR_MAX": 0.5},
])
def test_every_configuration_runs_the_same_law_compiled_and_interpreted(params, monkeypatch):
    reference = paper_figure8(omega_rad_s=1.0, centre_altitude_m=1.5)

    def run():
        rng = random.Random(5)
        ctl = Controller(AF, params)
        out = []
        for _ in range(400):
            cmd = ctl.update(*_random_inputs(rng, reference))
            st = ctl.status
            out.append((cmd, st.flags, st.thrust_cmd_n, st.torque_cmd_n_m, st.position_error_m, ctl.integrals))
        return out

    compiled = run()
    monkeypatch.setattr(law, "step", law.step_python)
    assert compiled == run()


@pytest.mark.parametrize("step", STEPS)
def test_bad_input_gives_the_safe_output_and_keeps_the_state(step, monkeypatch):
    monkeypatch.setattr(law, "step", step)
    ctl = Controller(AF)
    hover = AF.hover_rotor_speed_rad_s
    good = EstimatorState(0, (0.1, 0.0, -1.5), (0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0),
                          (0.0, 0.0, 0.0), (0.0, 0.0), (hover, hover))
    ref = Hover((0.0, 0.0, -1.5)).sample(0.0)
    before = ctl.update(good, ref, 0.004)
    assert ctl.status.flags & INVALID_INPUT == 0
    state, status = array("d", ctl._state), (ctl.status.thrust_cmd_n, ctl.status.position_error_m)
    bad = [(dataclasses.replace(good, position_ned_m=(math.nan, 0.0, -1.5)), ref),
           (dataclasses.replace(good, rotor_speed_rad_s=(math.inf, hover)), ref),
           (dataclasses.replace(good, velocity_ned_m_s=(1e308, 1e308, 0.0)), ref),  # finite, but the sum overflows
           (good, ref._replace(snap=(0.0, 0.0, -math.inf))),
           (good, ref._replace(yaw_rate=math.nan))]
    for est, r in bad:
        cmd = ctl.update(est, r, 0.004)
        assert ctl.status.flags == INVALID_INPUT
        speed = math.sqrt(0.5 * state[-1])  # the last valid collective
        assert cmd.rotor_speed_rad_s == (speed, speed) and cmd.mass_position_m == (0.0, 0.0)
        assert all(map(math.isfinite, cmd.rotor_speed_rad_s))
    assert ctl.status.invalid_inputs == len(bad)
    assert ctl._state == state and (ctl.status.thrust_cmd_n, ctl.status.position_error_m) == status
    assert ctl.update(good, ref, 0.004).rotor_speed_rad_s == pytest.approx(before.rotor_speed_rad_s, rel=1e-3)
    ctl.reset()
    cmd = ctl.update(dataclasses.replace(good, quaternion_wxyz=(math.nan, 0.0, 0.0, 0.0)), ref, 0.004)
    assert cmd.rotor_speed_rad_s == (AF.hover_rotor_speed_rad_s,) * 2  # no collective yet: hover speed


@pytest.mark.parametrize("step", STEPS)
def test_step_refuses_bad_buffers_and_inputs(step):
    ctl = Controller(AF)
    consts, state = ctl._consts, array("d", ctl._state)
    x = [0.004, (0.0, 0.0, -1.5), (0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0), (200.0, 200.0),
         *TrajectoryPoint((0.0, 0.0, -1.5))]
    assert len(step(consts, state, *x)) == law.N_RESULTS
    with pytest.raises(ValueError):
        step(consts[:-1], state, *x)
    with pytest.raises(ValueError):
        step(consts, state[:-1], *x)
    with pytest.raises(ValueError):
        step(consts, state, *x[:-1])
    with pytest.raises(ValueError):
        step(consts, state, *x, 1.0)
    with pytest.raises(TypeError):
        step(consts, state, *x[:-1], "fast")
    if step is not law.step_python:
        with pytest.raises((TypeError, BufferError)):
            step(consts, bytes(8 * law.N_STATE), *x)  # read-only state
        with pytest.raises((TypeError, ValueError)):
            step(array("f", [0.0] * law.N_CONSTS), state, *x)


def test_field_tables_match_the_buffers():
    assert law.N_INPUTS == 36 and law.N_RESULTS == len(law.RESULT_FIELDS)
    assert len(law.initial_state()) == law.N_STATE
    assert f"#define STEP_IN {law.N_CONSTS + law.N_STATE + law.N_INPUTS}" in law.generate_c()
    assert f"#define STEP_OUT {law.N_STATE + law.N_RESULTS}" in law.generate_c()
