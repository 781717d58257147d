"""Campaign specs, dispersions, run seeds, row analysis, summary and the folder, without flying (unit tier)."""

from __future__ import annotations

import json
import math

import numpy as np
import pandas as pd
import pytest

from firmware_py.interface.flight_record import AUTOPILOT_COLUMNS, MODE_CODES, VEHICLE_COLUMNS, FlightRecord
from firmware_py.interface.scenario import Scenario
from gcs.campaign.analysis import ROW_COLUMNS, analyse
from gcs.campaign.sampling import Dispersion, run_seed, sample_run, sample_runs
from gcs.campaign.spec import DEFAULT_SPEC, SpecError, default_spec, diff, parse_spec
from gcs.campaign.store import ResultStore, SpecChanged
from gcs.campaign.summary import summarise, wilson_interval
from gcs.campaign.table import results_frame, table_columns

SMALL = """\
[campaign]
name = "small"
runs = 10
seed = 3

[mission]
kind = "figure8"
omega_rad_s = 0.8
amplitude_lateral_m = 0.5
amplitude_second_m = 0.5
ramp_s = 4.0

[vehicle]
sensors = "mocap"

[dispersions.plant]
body_mass_kg = { dist = "uniform", low = 0.8, high = 1.2, apply = "factor" }
"""


def _spec(extra: str = "", text: str = SMALL):
    return parse_spec(text + extra, "t.toml")


# ---------------------------------------------------------------------------------- the default campaign
def test_the_default_campaign_is_the_issues():
    spec = default_spec()
    assert spec.runs == 200 and spec.mission.kind == "paper" and spec.base["controller"] == "lqr"
    factors = {d.name: (d.dist, d.params, d.apply) for d in spec.dispersions}
    expected = ("body_mass_kg", "moving_mass_kg", "body_inertia_xx_kg_m2", "body_inertia_yy_kg_m2",
                "body_inertia_zz_kg_m2", "thrust_coeff_n_s2", "servo_time_constant_s", "rotor_time_constant_s")
    assert factors == {f"plant.{k}": ("uniform", {"low": 0.8, "high": 1.2}, "factor") for k in expected}
    assert spec.base["sensors"]["preset"] == "mocap"
    assert spec.base["wind"]["turbulence_sigma_ned_m_s"] == [0.3, 0.3, 0.15]
    assert 45.0 < spec.mission.planned_s < 60.0  # the paper mission: about 55 s with arming and landing
    assert spec.base["window"]["skip_s"] == pytest.approx(2 * math.pi / 0.4)  # after the one-period ramp
    run = sample_run(spec, 0)
    assert set(run.inputs) == {f"plant.{k}" for k in expected}
    assert all(0.8 <= v <= 1.2 for v in run.inputs.values())
    nominal = Scenario().design_airframe()
    assert run.scenario.plant_airframe().body_mass_kg == pytest.approx(nominal.body_mass_kg
                                                                       * run.inputs["plant.body_mass_kg"])
    assert run.scenario.design_airframe() == nominal  # the autopilot keeps the nominal airframe
    assert table_columns(list(run.inputs))[:2] == ["run_id", "seed"]


# ---------------------------------------------------------------------------------- errors
@pytest.mark.parametrize("extra, where", [
    ("\n[vehicle2]\nx = 1\n", "t.toml:19: vehicle2: unknown key"),
    ("\n[criteria]\nmax_rms_m = -1\n", "t.toml:20: criteria.max_rms_m: -1"),
    ("\n[dispersions.plant.moving_mass_kg]\ndist = \"gauss\"\n", "t.toml:20: dispersions.plant.moving_mass_kg.dist"),
    ("\n[dispersions.plant.moving_mass_kg]\ndist = \"normal\"\nmean = 0.1\nstd = 0.02\n",
     "t.toml:19: dispersions.plant.moving_mass_kg: draws plant.moving_mass_kg unbounded"),
    ("\n[dispersions.plant.gear]\ndist = \"fixed\"\nvalue = 1\n", "dispersions.plant.gear: 'plant.gear' cannot be"),
    ("\n[dispersions.x]\ndist = \"uniform\"\nlow = 1\nhigh = 0.5\ntargets = [\"initial.north_m\"]\n",
     "t.toml:22: dispersions.x.high: must be above low"),
    ("\n[dispersions.conditions]\ndist = \"choice\"\nvalues = [\"cond7\"]\n", "dispersions.conditions.values: unknown"),
    ("\n[params]\nMPC_NOPE = 1\n", "t.toml:20: params.MPC_NOPE: no such autopilot parameter"),
    ("\n[params]\nMPC_TKO_SPEED = 99\n", "t.toml:20: params.MPC_TKO_SPEED"),
    ("\n[timeouts]\nwall_s = 0\n", "t.toml:20: timeouts.wall_s"),
    ("\n[dispersions.wind.gust_peak_m_s]\ndist = \"uniform\"\nlow = 0\nhigh = 3\n",
     "dispersions.wind.gust_peak_m_s: a dispersed gust needs wind.gust_start_s"),
])
def test_a_spec_error_names_its_line_and_field(extra, where):
    with pytest.raises(SpecError) as info:
        _spec(extra)
    assert where in str(info.value)


@pytest.mark.parametrize("text, where", [
    (SMALL.replace("omega_rad_s = 0.8", "omega_rad_s = 3.0"), "t.toml:6: mission: the autopilot would refuse"),
    (SMALL.replace("kind = \"figure8\"", "kind = \"spiral\""), "t.toml:7: mission.kind"),
    (SMALL.replace("runs = 10", "runs = 0"), "t.toml:3: campaign.runs: 0 is outside"),
    (SMALL.replace("[vehicle]", "[vehicle]\nwind = { mean_ned_m_s = [1, 2] }"), "t.toml:14: vehicle.wind.mean_ned_m_s"),
    (SMALL.replace("sensors = \"mocap\"", "conditions = [\"cond5\"]"), "t.toml:14: vehicle.conditions"),
    (SMALL + "runs = = 2\n", "t.toml: not valid TOML"),
])
def test_errors_anywhere_in_the_spec_are_located(text, where):
    with pytest.raises(SpecError) as info:
        parse_spec(text, "t.toml")
    assert where in str(info.value)


# ---------------------------------------------------------------------------------- runs
def test_a_run_depends_on_the_campaign_seed_and_its_number_only():
    spec = _spec()
    runs = sample_runs(spec)
    more = sample_runs(spec.with_runs(40), [3, 9, 37])
    assert more[0] == runs[3] and more[1] == runs[9]
    assert runs[3].seed == run_seed(3, 3) and len({r.seed for r in runs}) == len(runs)
    other_seed = parse_spec(SMALL.replace("seed = 3", "seed = 4"), "t.toml")
    assert sample_run(other_seed, 3).inputs != runs[3].inputs
    # adding a dispersion leaves the others' draws as they were
    wider = _spec("\n[dispersions.initial.yaw_deg]\ndist = \"uniform\"\nlow = -30\nhigh = 30\n")
    again = sample_run(wider, 3)
    assert again.inputs["plant.body_mass_kg"] == runs[3].inputs["plant.body_mass_kg"]
    assert -30 <= again.inputs["initial.yaw_deg"] <= 30 and again.scenario.initial.yaw_deg == again.inputs[
        "initial.yaw_deg"]


def test_distributions_stay_within_their_bounds():
    rng = np.random.default_rng(1)
    normal = Dispersion("x", ("x",), "normal", {"mean": 1.0, "std": 1.0, "low": 0.5, "high": 1.2})
    draws = [normal.sample(rng) for _ in range(2000)]
    assert min(draws) >= 0.5 and max(draws) <= 1.2 and 0.8 < np.mean(draws) < 0.9
    log = Dispersion("x", ("x",), "loguniform", {"low": 0.01, "high": 1.0})
    draws = np.array([log.sample(rng) for _ in range(4000)])
    assert draws.min() >= 0.01 and draws.max() <= 1.0 and abs(np.mean(draws < 0.1) - 0.5) < 0.05
    choice = Dispersion("c", ("conditions",), "choice", {"values": ["a", "b"], "weights": [3.0, 1.0]})
    assert abs(np.mean([choice.sample(rng) == "a" for _ in range(4000)]) - 0.75) < 0.03


def test_every_kind_of_target_reaches_the_scenario():
    spec = _spec("""
[dispersions.conditions]
dist = "choice"
values = ["cond1+cond3"]
[dispersions.wind.mean_speed_m_s]
dist = "fixed"
value = 2.0
[dispersions.wind.mean_from_deg]
dist = "fixed"
value = 90.0
[dispersions.gust]
targets = ["wind.gust_peak_m_s"]
dist = "fixed"
value = 1.5
[dispersions.wind.gust_start_s]
dist = "fixed"
value = 10.0
[dispersions.wind.gust_duration_s]
dist = "fixed"
value = 2.0
[dispersions.sensors.noise_scale.gyro]
dist = "fixed"
value = 3.0
[dispersions.disturbance.time_s]
dist = "fixed"
value = 12.0
[dispersions.disturbance.roll_deg]
dist = "fixed"
value = 5.0
[dispersions.controller]
dist = "choice"
values = ["paper"]
[dispersions.params.MPC_XY_CRUISE]
dist = "fixed"
value = 0.7
""")
    s = sample_run(spec, 0).scenario
    assert s.conditions == ("cond1", "cond3") and s.controller == "paper" and s.params["MPC_XY_CRUISE"] == 0.7
    assert s.wind.mean_ned_m_s == pytest.approx((0.0, -2.0, 0.0), abs=1e-12)  # from the east
    assert s.wind.gusts[0].peak_ned_m_s == pytest.approx((-1.5, 0.0, 0.0)) and s.wind.gusts[0].start_s == 10.0
    assert s.sensors.noise_scale == {"gyro": 3.0}
    assert (s.disturbance.time_s, s.disturbance.roll_deg) == (12.0, 5.0)
    assert s.mission_checked is False  # a dispersed parameter: the autopilot checks its mission per run


def test_mission_files_and_waypoints(tmp_path):
    wp = tmp_path / "square.toml"
    wp.write_text("waypoints = [[0, 0, 1.5], [1, 0, 1.5], [1, 1, 1.5]]\nspeed_m_s = 0.5\nhold_s = 1.0\n")
    spec = parse_spec(SMALL.replace('kind = "figure8"', 'kind = "waypoints"\nfile = "square.toml"')
                      .replace("omega_rad_s = 0.8\namplitude_lateral_m = 0.5\namplitude_second_m = 0.5\nramp_s = 4.0\n",
                               ""), "t.toml", tmp_path)
    assert [i.command for i in spec.mission.items] == [22, 178, 16, 16, 16, 21]
    assert (spec.mission.window.from_item, spec.mission.window.to_item) == (1, 5)
    plan = tmp_path / "m.plan"
    home = (47.397742, 8.545594)
    items = [{"type": "SimpleItem", "command": 22, "frame": 3, "params": [0, 0, 0, None, home[0], home[1], 2.0],
              "autoContinue": True},
             {"type": "SimpleItem", "command": 16, "frame": 3, "params": [0, 0, 0, None, home[0] + 1e-5, home[1], 2.0],
              "autoContinue": True},
             {"type": "SimpleItem", "command": 21, "frame": 3, "params": [0, 0, 0, None, 0, 0, 0],
              "autoContinue": True}]
    plan.write_text(json.dumps({"fileType": "Plan", "mission": {"items": items}}))
    text = SMALL.split("[mission]")[0] + '[mission]\nkind = "plan"\nfile = "m.plan"\n'
    spec = parse_spec(text, "t.toml", tmp_path)
    assert spec.mission.items[1].x == round((home[0] + 1e-5) * 1e7) and spec.mission.items[1].frame == 3
    changed = parse_spec(text, "t.toml", tmp_path)
    assert changed.digest() == spec.digest()
    items[1]["params"][6] = 2.5
    plan.write_text(json.dumps({"fileType": "Plan", "mission": {"items": items}}))
    assert parse_spec(text, "t.toml", tmp_path).digest() != spec.digest()  # the file's content is the spec
    items[1]["type"] = "ComplexItem"
    plan.write_text(json.dumps({"fileType": "Plan", "mission": {"items": items}}))
    with pytest.raises(SpecError, match="t.toml:6: mission: .*m.plan: mission item 2: 'ComplexItem'"):
        parse_spec(text, "t.toml", tmp_path)


def test_a_changed_spec_shows_what_changed():
    a, b = _spec().canonical(), parse_spec(SMALL.replace("high = 1.2", "high = 1.3"), "t.toml").canonical()
    assert diff(a, b) == ["dispersions[0].params.high: 1.2 -> 1.3"]
    assert _spec().with_runs(99).canonical() == a  # the run count is not part of it


# ---------------------------------------------------------------------------------- analysis
def _record(n: int = 2000, **changes) -> FlightRecord:
    t = np.arange(n) * 0.004
    v = {c: np.zeros(n) for c in VEHICLE_COLUMNS}
    a = {c: np.zeros(n) for c in AUTOPILOT_COLUMNS}
    v["time_s"] = a["ap_time_s"] = t
    v["armed"][100:1900] = 1.0
    v["on_ground"][:300] = v["on_ground"][1700:] = 1.0
    v["truth_z_m"][:] = a["ref_z_m"][:] = -1.0
    v["truth_y_m"][:] = 0.01 * np.sin(t)
    a["mode"][100:1700], a["mode"][1700:1900] = MODE_CODES["mission"], MODE_CODES["land"]
    a["mission_seq"][:] = -1
    a["mission_seq"][100:400], a["mission_seq"][400:1600], a["mission_seq"][1600:1700] = 0, 1, 2
    for k, value in changes.items():
        (v if k in v else a)[k][value[0]:value[1]] = value[2]
    return FlightRecord.join(v, a, ended_by="autopilot", reason="done", ok=True)


def _scenario(**window) -> Scenario:
    items = [{"seq": k, "frame": 1, "command": c, "current": 0, "autocontinue": 1, "param1": 0.0, "param2": 0.0,
              "param3": 0.0, "param4": None, "x": 0, "y": 0, "z": -1.0} for k, c in enumerate((22, 16, 21))]
    return Scenario.from_dict({"mission": items, "window": {"from_item": 1, **window}})


def test_a_rows_metrics_come_from_the_window_and_its_outcome_from_the_record():
    row = analyse(_scenario(skip_s=0.4), _record(), {"max_rms_m": 0.01})
    assert set(ROW_COLUMNS) <= set(row)
    assert row["outcome"] == "ok" and row["window_complete"]
    assert row["window_s"] == pytest.approx(1200 * 0.004 - 0.4, abs=0.005)
    t = np.arange(2000) * 0.004
    inside = (t >= 1.6 + 0.4) & (t <= 6.4 - 0.004 + 1e-9)
    assert row["rms_m"] == pytest.approx(np.sqrt(np.mean((0.01 * np.sin(t[inside])) ** 2)), rel=1e-9)
    assert row["success"] and row["flight_s"] == pytest.approx(1800 * 0.004)
    assert not analyse(_scenario(), _record(), {"max_rms_m": 1e-4})["success"]
    assert "rms_m" in analyse(_scenario(), _record(), {"max_rms_m": 1e-4})["criteria"]


@pytest.mark.parametrize("changes, outcome", [
    ({"on_ground": (900, 950, 1.0)}, "ground_strike"),
    ({"failsafes": (800, 2000, 8)}, "failsafe"),
    ({"truth_roll_rad": (1000, 1010, 2.0)}, "flip"),
])
def test_outcomes_are_read_from_the_record(changes, outcome):
    row = analyse(_scenario(), _record(**changes))
    assert row["outcome"] == outcome, row["reason"]
    if outcome == "failsafe":
        assert row["failsafes"] == "estimator" and "t=3.200s" in row["reason"]


def test_the_end_of_the_run_decides_first():
    base = _record()
    for ended_by, reason, outcome in (("vehicle", "crash: hit the ground at 3 m/s", "ground_strike"),
                                      ("vehicle", "timeout: wall clock 1 s passed", "timeout"),
                                      ("duration", "", "timeout"), ("aborted", "mission refused: x", "aborted"),
                                      ("exception", "ZeroDivisionError: y", "exception")):
        rec = FlightRecord(base.columns, ended_by, reason, ok=ended_by == "autopilot")
        assert analyse(_scenario(), rec)["outcome"] == outcome


# ---------------------------------------------------------------------------------- summary and folder
def test_the_wilson_interval():
    low, high = wilson_interval(20, 20)
    assert low == pytest.approx(0.8389, abs=1e-4) and high == 1.0
    assert all(math.isnan(v) for v in wilson_interval(0, 0))


def test_the_summary_agrees_with_the_rows():
    rows = [{"run_id": k, "seed": k, **{c: math.nan for c in ROW_COLUMNS}, "outcome": "ok" if k % 4 else "flip",
             "success": bool(k % 4), "rms_m": 0.01 * (k + 1), "max_m": 0.02 * (k + 1), "wall_s": 1.0}
            for k in range(12)]
    frame = results_frame(rows, table_columns([]))
    s = summarise(frame, None, {"wall_s": 10.0, "workers": 2, "runs_flown": 12, "run_wall_s": 12.0})
    assert s["success"]["count"] == 9 and s["outcomes"]["flip"] == 3 and s["finished"] == 12
    assert s["rms_m"]["p50"] == pytest.approx(np.percentile(frame["rms_m"], 50)) and s["rms_m"]["max"] == 0.12
    assert [w["run_id"] for w in s["worst"][:3]] == [8, 4, 0]  # failures first, then by error
    assert s["execution"]["runs_per_s"] == 1.2 and s["execution"]["overhead_share"] == pytest.approx(0.4)


def test_the_journal_survives_a_torn_line_and_refuses_another_spec(tmp_path):
    store = ResultStore(tmp_path)
    assert store.open({"spec": {"a": 1}}, diff) == {}
    store.append([{"run_id": 0, "rms_m": math.nan, "outcome": "ok"}, {"run_id": 1, "rms_m": 0.1}])
    store.close()
    with open(store.journal_path, "a") as f:
        f.write('{"run_id": 2, "rms')  # killed while writing
    again = ResultStore(tmp_path)
    rows = again.open({"spec": {"a": 1}}, diff)
    assert sorted(rows) == [0, 1] and rows[0]["rms_m"] is None
    again.close()
    with pytest.raises(SpecChanged, match=r"spec.a: 1 -> 2"):
        ResultStore(tmp_path).open({"spec": {"a": 2}}, diff)
    frame = again.write_tables(rows.values(), table_columns([]))
    assert pd.read_parquet(again.parquet_path).shape == frame.shape
    assert list(pd.read_csv(again.csv_path)["run_id"]) == [0, 1]


def test_the_default_spec_text_is_what_the_docs_show():
    assert "max_error_m = 0.03" in DEFAULT_SPEC and parse_spec(DEFAULT_SPEC).runs == 200
