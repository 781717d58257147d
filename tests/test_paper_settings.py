"""The paper's two settings (issue 13): the mechanism detectors, the settings' missions, the start of the
authors' experiment, the firmware pieces they use (MIS_F8_RISE, MIS_F8_CTRL, a servo without slew limit)
and the independent re-implementation of the authors' closed loop (bench/authors_model.py)."""

from __future__ import annotations

import dataclasses
import importlib.util
import logging
import math
import sys
from pathlib import Path

import numpy as np
import pytest

from firmware_py.interface.airframe import AirframeError, load_airframe, reference_airframe
from gcs.events import failure_reason, flight_events, gear_heights_m
from gcs.flight import FlightOutcome, measured_window
from gcs.missions import MissionOptionError, figure8_items, figure8_spec
from gcs.paper import PaperConfig
from gcs.settings import (
    AUTHORS_ORIGIN_ALTITUDE_M, PAPER_RISE_M, airframe_file, authors_setting, make_setting, realistic_setting,
    refine_start, start_state,
)

REPO = Path(__file__).resolve().parents[1]
DT = 0.02


def _hover_table(duration_s: float = 40.0, altitude_m: float = 1.5) -> dict[str, np.ndarray]:
    t = np.arange(0.0, duration_s, DT)
    n = t.size
    zeros = np.zeros(n)
    return {"time_s": t, "truth_x_m": zeros.copy(), "truth_y_m": zeros.copy(), "truth_z_m": np.full(n, -altitude_m),
            "truth_vx_m_s": zeros.copy(), "truth_vy_m_s": zeros.copy(), "truth_vz_m_s": zeros.copy(),
            "truth_roll_rad": zeros.copy(), "truth_pitch_rad": zeros.copy(), "truth_yaw_rad": zeros.copy(),
            "ref_x_m": zeros.copy(), "ref_y_m": zeros.copy(), "ref_z_m": np.full(n, -altitude_m),
            "chi_m": zeros.copy(), "upsilon_m": zeros.copy()}


def _crash_table() -> dict[str, np.ndarray]:
    """Figure-8 starting at t = 5 s: sinks to the ground (strike at 23.4 s), masses on stops at 23.9 s, flip at 25."""
    tab = _hover_table()
    t = tab["time_s"]
    gear = 0.12
    down = np.where(t < 23.4, -(1.5 - (1.5 - gear) * np.clip((t - 5.0) / 18.4, 0.0, 1.0)), -gear + 0.001)
    tab["truth_z_m"] = down
    tab["upsilon_m"] = np.where(t >= 23.9, 0.2, 0.01)
    tab["truth_roll_rad"] = np.where(t >= 25.0, 2.0, 0.0)
    return tab


# ------------------------------------------------------------------------------------ detectors
def test_gear_height_of_a_level_and_a_tilted_frame():
    level = gear_heights_m(np.array([[0.0, 0.0, -0.12]]), np.zeros((1, 3)), 0.2, 0.12)
    assert level[0] == pytest.approx(0.0, abs=1e-12)
    roll = math.radians(30.0)
    tilted = gear_heights_m(np.array([[0.0, 0.0, -1.0]]), np.array([[roll, 0.0, 0.3]]), 0.2, 0.12)
    # The lower side's feet: 0.2 sin 30 deg below the centre's level, plus 0.12 cos 30 deg.
    assert tilted[0] == pytest.approx(1.0 - 0.2 * math.sin(roll) - 0.12 * math.cos(roll), abs=1e-12)


def test_detectors_name_a_ground_strike_then_stops_then_a_flip():
    events = flight_events(_crash_table(), t_start=5.0, t_end=40.0)
    assert events.first_contact_s == pytest.approx(23.4, abs=0.1)  # within 5 mm of the ground
    assert events.ground_contact_s == pytest.approx(40.0 - 23.4, abs=0.1)  # upside down, a frame corner touches
    assert events.gear_min_height_m < 0.005
    assert events.first_stop_s == pytest.approx(23.9, abs=DT)
    assert events.stop_share == pytest.approx((40.0 - 23.9) / 35.0, abs=0.01)
    assert events.flipped and events.flip_s == pytest.approx(25.0, abs=DT)
    text = failure_reason(events, "flying the figure-8: failsafe: estimator unhealthy", t_zero=5.0)
    assert text.startswith("ground strike at t = 18.3 s")
    assert text.index("ground strike") < text.index("masses on stops at t = 18.9 s") < text.index("flip at t = 20.0 s")
    assert text.endswith("the flight ended: flying the figure-8: failsafe: estimator unhealthy")


def test_a_clean_flight_has_no_failure_even_with_a_brief_saturation():
    tab = _hover_table()
    tab["upsilon_m"][100:105] = 0.2  # 0.1 s on a stop
    events = flight_events(tab, t_start=0.0, t_end=40.0)
    assert not events.flipped and events.ground_contact_s == 0.0 and events.gear_min_height_m == pytest.approx(1.38)
    assert events.stop_share == pytest.approx(5 / tab["time_s"].size)
    assert failure_reason(events, "ok") == ""
    assert failure_reason(events, "SITL died").endswith("; the flight ended: SITL died")


def test_no_truth_gives_nan_events():
    tab = _hover_table()
    for name in ("truth_x_m", "truth_y_m", "truth_z_m"):
        tab[name] = np.full_like(tab[name], np.nan)
    events = flight_events(tab)
    assert math.isnan(events.gear_min_height_m) and not events.flipped


# ------------------------------------------------------------------------------------ settings
def test_authors_setting_mission_starts_at_rest_below_the_curve():
    setting = authors_setting()
    spec = setting.spec
    assert spec.ramp_s == 0.0 and spec.rise_m == PAPER_RISE_M and spec.end == "hold"
    assert spec.takeoff_altitude_m == pytest.approx(AUTHORS_ORIGIN_ALTITUDE_M)
    items = figure8_items(spec)
    assert [i.command for i in items] == [22, 19, 31010]
    assert items[0].z == pytest.approx(-AUTHORS_ORIGIN_ALTITUDE_M) and items[1].param1 == pytest.approx(4.0)
    assert items[2].z == 0.0  # no ramp
    assert setting.window_s == pytest.approx((20.0, 20.0 + 2 * math.pi / 0.4))
    assert measured_window(spec, setting.window_s)[1] < spec.loops * spec.period_s
    assert setting.takeoff_controller == "lqr" and setting.stop_after_window
    assert load_airframe(setting.airframe).servo_slew_m_s == 0.0
    realistic = realistic_setting()
    assert realistic.airframe is None and realistic.takeoff_controller is None
    assert realistic.window_s == pytest.approx((2 * math.pi / 0.4, 4 * math.pi / 0.4))


def test_bad_setting_names_and_options_are_refused():
    with pytest.raises(ValueError, match="unknown setting"):
        make_setting("lab")
    with pytest.raises(ValueError, match="unknown setting.*known: authors, realistic"):
        PaperConfig(settings=("authors", "lab")).validate()
    with pytest.raises(ValueError, match="none given"):
        PaperConfig(settings=()).validate()
    with pytest.raises(MissionOptionError, match="rise"):
        figure8_spec(centre_altitude_m=1.5, rise_m=1.4)
    with pytest.raises(MissionOptionError, match="item 'mmc'"):
        figure8_spec(item="standard", plane="horizontal", rise_m=1.0)
    with pytest.raises(ValueError, match="window"):
        measured_window(figure8_spec(loops=1, ramp_s=0.0), (20.0, 40.0))


def test_refine_start_finds_the_reference_jump_and_the_state_at_rest():
    setting = authors_setting()
    tab = _hover_table(altitude_m=10.0)
    t = tab["time_s"]
    t0 = 15.291  # the item started between two samples
    after = t >= t0
    tau = t[after] - t0
    tab["ref_z_m"][after] = -(10.0 + 1.5 + np.sin(0.8 * tau))
    tab["ref_y_m"][after] = np.sin(0.4 * tau)
    tab["truth_vz_m_s"][:] = 0.01
    outcome = FlightOutcome(manoeuvre=(15.42, 15.42 + 47.1), window=(35.42, 51.12))
    refined = refine_start(tab, outcome, setting)
    assert refined.manoeuvre[0] == pytest.approx(t0, abs=1e-4)
    assert refined.window[0] - refined.manoeuvre[0] == pytest.approx(20.0)
    assert outcome.manoeuvre[0] == 15.42  # not changed in place
    state = start_state(tab, refined.manoeuvre[0])
    assert state == {"start_speed_m_s": pytest.approx(0.01), "start_offset_m": pytest.approx(0.0)}
    assert refine_start(tab, outcome, realistic_setting()) is outcome


def test_packaged_authors_airframe():
    path = airframe_file("authors")
    authors, reference = load_airframe(path), reference_airframe()
    assert authors.servo_slew_m_s == 0.0 and not authors.servo_slew_limited
    assert (authors.drag_x_n_s2_m2, authors.drag_y_n_s2_m2, authors.drag_z_n_s2_m2) == (0.0, 0.0, 0.0)
    same = [f for f in ("total_mass_kg", "mass_travel_m", "servo_time_constant_s", "gear_height_m",
                        "thrust_coeff_n_s2", "rotor_time_constant_s")]
    assert all(getattr(authors, f) == getattr(reference, f) for f in same)
    with pytest.raises(FileNotFoundError):
        airframe_file("nonesuch")


# ------------------------------------------------------------------------------------ firmware pieces
def test_airframe_slew_is_optional_and_zero_means_none(tmp_path):
    text = (REPO / "firmware_py/interface/airframes/reference.toml").read_text()
    lines = [line for line in text.splitlines() if not line.startswith("slew_m_s")]
    path = tmp_path / "noslew.toml"
    path.write_text("\n".join(lines))
    assert load_airframe(path).servo_slew_m_s == 0.0
    path.write_text(text.replace("slew_m_s = { value = 0.4", "slew_m_s = { value = -1"))
    with pytest.raises(AirframeError, match="slew_m_s"):
        load_airframe(path)


def test_a_servo_without_slew_limit_is_a_plain_first_order_lag():
    from firmware_py.interface.messages import ActuatorCommand
    from sitl.plant import Plant

    airframe = load_airframe(airframe_file("authors"))
    plant = Plant(airframe=airframe, on_ground=False, position_ned_m=(0.0, 0.0, -10.0))
    hover = airframe.hover_rotor_speed_rad_s
    dt = 0.001
    for _ in range(20):
        truth = plant.step(ActuatorCommand((hover, hover), (0.0, 0.2)), dt)
    tau = airframe.servo_time_constant_s
    # 20 ms of a 0.2 m step: exponential, faster than the reference airframe's 0.4 m/s slew allows.
    assert truth.mass_position_m[1] == pytest.approx(0.2 * (1.0 - math.exp(-0.02 / tau)), rel=1e-6)
    assert truth.mass_position_m[1] > 0.02 * reference_airframe().servo_slew_m_s


def test_paper_figure8_item_rises_and_names_its_controller():
    from firmware_py.interface.geodesy import Home
    from firmware_py.navigation.mission_plan import PlanContext, plan_mission
    from firmware_py.navigation.trajectory import TrajectoryPoint
    from firmware_py.params import ParamStore

    params = ParamStore()
    params.set("MIS_F8_RISE", 1.5)
    params.set("MIS_F8_CTRL", 1)
    ctx = PlanContext(Home(), params, reference_airframe(), lambda: (0.0, 0.0, 0.0))
    items = figure8_items(authors_setting().spec)
    legs = plan_mission(items, ctx, TrajectoryPoint((0.0, 0.0, 0.0)))
    figure = [leg for leg in legs if leg.index == 2]
    assert figure and all(leg.controller == 1 for leg in figure)
    assert all(leg.controller is None for leg in legs if leg.index != 2)
    start = TrajectoryPoint((0.0, 0.0, -10.0))
    ref = figure[0].build(start)
    first = ref.sample(1e-9)  # (at 0 exactly: the point at rest it starts from)
    assert first.position[2] == pytest.approx(-11.5)  # 1.5 m above the vehicle at rest
    assert first.velocity[1] == pytest.approx(0.4) and first.velocity[2] == pytest.approx(-0.8)
    params.set("MIS_F8_RISE", 0.0)
    params.set("MIS_F8_CTRL", -1)
    legs = plan_mission(figure8_items(realistic_setting().spec), ctx, TrajectoryPoint((0.0, 0.0, 0.0)))
    assert all(leg.controller is None for leg in legs)


def test_autopilot_flies_a_leg_with_the_controller_it_names():
    from firmware_py.autopilot import Autopilot
    from firmware_py.commander import MissionLeg, Mode
    from firmware_py.navigation.trajectory import Hover

    ap = Autopilot(controller="lqr")
    ap.commander.mission = [MissionLeg(0, "a", lambda p: Hover(p.position)),
                            MissionLeg(0, "b", lambda p: Hover(p.position), controller=1)]
    ap.commander.mode = Mode.MISSION
    ap.commander.mission_leg = 0
    assert ap.commander.leg_controller is None
    ap.commander.mission_leg = 1
    assert ap.commander.leg_controller == 1
    ap.commander.mode = Mode.HOLD
    assert ap.commander.leg_controller is None


# ------------------------------------------------------------------------------------ re-implementation
def _authors_model():
    spec = importlib.util.spec_from_file_location("authors_model", REPO / "bench" / "authors_model.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules["authors_model"] = module
    spec.loader.exec_module(module)
    return module


@pytest.mark.slow
def test_reimplementation_sags_by_the_thrust_deficit_over_the_altitude_gain():
    model = _authors_model()
    nominal = model.rms_error(model.simulate("nominal"))
    cond1 = model.rms_error(model.simulate("cond1"))
    k_z = model.K[0][1]
    deficit_n = 0.18 * 9.81  # M_b + 10 %
    assert cond1["sag_m"] == pytest.approx(deficit_n / k_z, rel=0.01)
    assert abs(nominal["sag_m"]) < 0.005
    # A low-gain, feedback-only design that lags the reference (airframe-reference.md: ~0.3 m RMS, 0.45 m max).
    assert 0.25 < nominal["rmse_m"] < 0.4 and 0.4 < nominal["max_error_m"] < 0.5
    assert nominal["tilt_max_rad"] < 0.2


def test_each_paper_worker_and_its_sitls_run_on_a_cpu_of_its_own(monkeypatch, tmp_path):
    import multiprocessing
    import queue

    import gcs.paper as paper
    from firmware_py.interface.process import pair_cpu

    seen, pinned = [], []

    class Stop(Exception):
        pass

    def capture(instance, options, **_):
        seen.append(list(options))
        raise Stop

    monkeypatch.setattr(paper, "SitlProcess", capture)
    monkeypatch.setattr(paper, "_worker_cpu", None)  # _worker_init sets these globals: restored after the test
    monkeypatch.setattr(paper, "_progress_queue", None)
    monkeypatch.setattr(paper.os, "sched_setaffinity", lambda pid, cpus: pinned.append((pid, set(cpus))))
    monkeypatch.setattr(paper.signal, "signal", lambda *a: None)
    monkeypatch.setattr(logging.getLogger(), "handlers", list(logging.getLogger().handlers))
    level = logging.getLogger().level
    config = PaperConfig(settings=("realistic",), conditions=("nominal",), controllers=("lqr",))
    setting = config.make_settings()["realistic"]
    case = paper._Case("realistic", "nominal", "lqr")
    slots = multiprocessing.Value("i", 0)
    try:
        for _ in range(2):
            paper._worker_init(logging.INFO, None, queue.Queue(), slots)
            with pytest.raises(Stop):
                paper._fly_case(case, str(tmp_path), config, setting)
    finally:
        logging.getLogger().setLevel(level)
    assert slots.value == 2
    cpus = [options[options.index("--cpu") + 1] for options in seen]
    assert cpus == [str(pair_cpu(0)), str(pair_cpu(1))]
    assert pinned == [(0, {pair_cpu(0)}), (0, {pair_cpu(1)})]  # each worker on its SITLs' CPU
    assert all("--inprocess" in options for options in seen)  # vehicle and autopilot in one process
    with pytest.raises(Stop):
        paper._fly_case(case, str(tmp_path), dataclasses.replace(config, two_programs=True), setting)
    assert "--inprocess" not in seen[-1]
    monkeypatch.setattr(paper, "_worker_cpu", None)  # outside a worker pool: the launcher's own placement
    with pytest.raises(Stop):
        paper._fly_case(case, str(tmp_path), config, setting)
    assert "--cpu" not in seen[-1]
