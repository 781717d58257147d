"""The envelope and design studies (gcs.study): bisection, specs, predictions, and both studies end to end."""

from __future__ import annotations

import json
import math

import pytest

from gcs.study.bisection import Bisection, BisectionError, bisect_threshold
from gcs.study.design import Design, DesignSpecError, default_design_spec, parse_design_spec
from gcs.study.flights import ProbeConfig, Shape, probe_scenarios, probe_verdict, thrust_ceiling


# ---------------------------------------------------------------------------------- bisection
@pytest.mark.parametrize("threshold", [0.37, 1.0, 1.083, 2.9])
def test_bisection_finds_the_threshold_of_a_stand_in_objective(threshold):
    calls = []

    def passes(x):
        calls.append(x)
        return x <= threshold

    b = bisect_threshold(passes, start=0.6, tolerance=0.02, low=0.1, high=4.0)
    assert b.lo <= threshold < b.hi
    assert b.hi - b.lo <= 0.02 + 1e-9
    assert len(calls) == len(set(calls)) < 20  # no probe twice, and few of them


def test_bisection_limits():
    assert bisect_threshold(lambda x: True, 0.6, 0.02, 0.1, 4.0).answer == 4.0  # the high end passes
    b = bisect_threshold(lambda x: False, 0.6, 0.02, 0.1, 4.0)
    assert b.answer is None and b.hi == 0.1  # the low end fails
    with pytest.raises(BisectionError, match="tolerance"):
        Bisection(0.6, 0.0, 0.1, 4.0)
    with pytest.raises(BisectionError, match="start"):
        Bisection(5.0, 0.02, 0.1, 4.0)


def test_bisection_replays_recorded_verdicts_and_asks_only_for_the_missing_probe():
    threshold = 1.234
    full = bisect_threshold(lambda x: x <= threshold, 0.6, 0.02, 0.1, 4.0)
    probes = list(full.verdicts)
    known = {x: full.verdicts[x] for x in probes[:4]}
    resumed = Bisection(0.6, 0.02, 0.1, 4.0)
    assert resumed.replay(known) == probes[4]
    assert resumed.replay(full.verdicts) is None
    assert (resumed.lo, resumed.hi) == (full.lo, full.hi)


# ---------------------------------------------------------------------------------- probes
@pytest.mark.slow  # over 1.5 s: out of the unit tier
def test_probe_scenarios_are_seeded_flights_of_the_shape_measured_over_its_loops():
    scenarios = probe_scenarios(Shape("vertical", 2.0), 0.8, ProbeConfig(seeds=3))
    assert len({s.seed for s in scenarios}) == 3
    s = scenarios[0]
    fig8 = next(i for i in s.mission if i[2] == 31010)
    assert fig8[5] == 0.8 and fig8[6] == fig8[7] == 2.0 and fig8[9] == 0  # omega, A1, A2, vertical
    assert s.mission_checked and s.window.skip_s == pytest.approx(3 * 2 * math.pi / 0.8)
    assert s.wind.turbulence_sigma_ned_m_s == (0.3, 0.3, 0.15)
    # the same seeds at every omega (the verdicts change with omega only)
    assert [x.seed for x in probe_scenarios(Shape("vertical", 2.0), 1.1, ProbeConfig(seeds=3))] == [
        x.seed for x in scenarios]
    assert not probe_verdict([{"success": True}, {"success": False}]) and probe_verdict([{"success": True}])
    assert not probe_verdict([])
    assert thrust_ceiling(Shape("vertical", 1.0), 9.81) == pytest.approx(math.sqrt(9.81 / 4))
    assert thrust_ceiling(Shape("horizontal", 1.0)) is None


# ---------------------------------------------------------------------------------- design specs
def test_the_default_sweep_and_its_infeasible_designs():
    spec = default_design_spec()
    designs = spec.designs()
    assert len(designs) == 2 * 4 * 3 * 2
    outside = [d for d in designs if d.travel_m > 0.2]
    assert outside and all("half the frame side" in d.infeasible() for d in outside)
    assert all(d.infeasible() is None for d in designs if d.travel_m <= 0.2)
    heavy = Design(0, "fixed_body", 0.6, 0.2, 0.04, 0.4)
    assert "cannot hover" in heavy.infeasible()
    ref = Design(0, "fixed_total", 0.1, 0.2, 0.04, 0.4).overrides()
    assert ref["body_mass_kg"] == pytest.approx(1.8) and ref["moving_mass_kg"] == pytest.approx(0.05)
    grown = Design(0, "fixed_body", 0.2, 0.2, 0.04, 0.4).overrides()
    assert grown["body_mass_kg"] == pytest.approx(1.8) and grown["moving_mass_kg"] == pytest.approx(0.1125)


@pytest.mark.parametrize("text, field", [
    ("[sweep]\nmu = [0.1, 1.5]\n", "sweep.mu"),
    ("[sweep]\nfamilies = [\"fixed_wing\"]\n", "sweep.families"),
    ("[sweep]\nservos = [{ time_constant_s = -1 }]\n", "sweep.servos.time_constant_s"),
    ("[envelope]\nseeds = 0\n", "envelope.seeds"),
    ("[robustness]\nspred = 0.1\n", "robustness.spred"),
    ("[sweeps]\n", "sweeps"),
])
def test_design_spec_errors_name_the_field_and_line(text, field):
    with pytest.raises(DesignSpecError, match=rf"my.toml:\d+: {field}"):
        parse_design_spec(text, "my.toml")


# ---------------------------------------------------------------------------------- on the real stack
@pytest.fixture(scope="module")
def client():
    from distributed import Client, LocalCluster

    cluster = LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                           dashboard_address=None)
    c = Client(cluster)
    yield c
    c.close()
    cluster.close()


@pytest.mark.slow
@pytest.mark.process
def test_a_two_point_envelope_on_the_real_stack_agrees_with_the_feasibility_check(client, tmp_path):
    from gcs.study.envelope import EnvelopeConfig, run_envelope

    config = EnvelopeConfig(shapes=(Shape("vertical", 1.0),), probe=ProbeConfig(seeds=1), tolerance_rad_s=0.2,
                            start_rad_s=1.1, low_rad_s=0.5, high_rad_s=1.25)
    doc = run_envelope(config, client, out_dir=tmp_path)
    entry = doc["shapes"][0]
    assert [p["omega_rad_s"] for p in entry["probes"]] == [1.1, 1.25]
    assert entry["max_omega_rad_s"] == 1.1 and entry["first_failure_rad_s"] == 1.25
    passed, failed = entry["probes"]  # 1.1 flies with the governor's reshaped reference, 1.25 does not
    assert passed["passed"] and passed["rms_m"] + passed["reference_deviation_m"] < 0.05 and not failed["passed"]
    # the check refuses what failed and is conservative within 15 % of what flew
    assert 0.85 * 1.1 <= entry["checker_max_omega_rad_s"] < 1.25 and entry["checker_agreement"]["conservative"]
    assert entry["travel_ceiling_rad_s"] == pytest.approx(1.08, abs=0.02)
    assert entry["thrust_ceiling_rad_s"] == pytest.approx(math.sqrt(9.81 / 4))
    assert json.loads((tmp_path / "envelope.json").read_text())["shapes"][0]["max_omega_rad_s"] == 1.1
    assert (tmp_path / "plots" / "envelope.png").stat().st_size > 0
    journal = (tmp_path / "runs" / "runs.jsonl").read_text().splitlines()
    assert len(journal) == 2
    again = run_envelope(config, client, out_dir=tmp_path)  # resumed: nothing flown again
    assert (tmp_path / "runs" / "runs.jsonl").read_text().splitlines() == journal
    assert again["shapes"][0]["max_omega_rad_s"] == 1.1


@pytest.mark.slow
@pytest.mark.process
def test_a_two_by_two_design_grid_end_to_end(client, tmp_path):
    from gcs.study.design import run_design

    spec = parse_design_spec("[sweep]\nfamilies = [\"fixed_total\"]\nmu = [0.1, 0.2]\ntravel_m = [0.2, 0.3]\n"
                             "servos = [{ time_constant_s = 0.04, slew_m_s = 0.4 }]\n"
                             "[envelope]\ntolerance_rad_s = 0.2\nstart_rad_s = 0.9\n[robustness]\nruns = 1\n",
                             "grid.toml")
    table = run_design(spec, client, out_dir=tmp_path)
    assert len(table) == 4
    infeasible = table[~table["feasible"]]
    assert list(infeasible["travel_m"]) == [0.3, 0.3]
    assert all("half the frame side" in r for r in infeasible["infeasible_reason"])
    flown = table[table["feasible"]].set_index("mu")
    assert (flown["max_omega_rad_s"] >= 0.9).all()
    assert (flown["paper_rms_m"] < 0.03).all() and (flown["figure8_energy_j"] > 0).all()
    assert flown.loc[0.2, "roll_authority_rad_s2"] > flown.loc[0.1, "roll_authority_rad_s2"]
    assert (flown["robust_runs"] == 1).all()
    for name in ("designs.parquet", "designs.csv", "report.md", "plots/pareto.png"):
        assert (tmp_path / name).stat().st_size > 0
    assert "Why:" in (tmp_path / "report.md").read_text()


def test_the_command_lines_check_specs_and_shapes(tmp_path, capsys):
    from gcs.cli import EXIT_OK, EXIT_USAGE, main

    spec = tmp_path / "d.toml"
    spec.write_text("[sweep]\nmu = [0.1, 0.2]\ntravel_m = [0.2]\nfamilies = [\"fixed_body\"]\n"
                    "servos = [{ time_constant_s = 0.04, slew_m_s = 0.4 }]\n")
    assert main(["design", str(spec), "--check"]) == EXIT_OK
    out = capsys.readouterr().out
    assert "2 designs" in out and "fixed_body-mu0.2-t0.2-s0.04" in out
    spec.write_text("[sweep]\ntravel_m = \"far\"\n")
    assert main(["design", str(spec), "--check"]) == EXIT_USAGE
    assert f"{spec}:2: sweep.travel_m" in capsys.readouterr().err
    assert main(["design", "--print-default"]) == EXIT_OK
    assert parse_design_spec(capsys.readouterr().out).designs() == default_design_spec().designs()
    assert main(["envelope", "--shapes", "diagonal-1", "--out", str(tmp_path / "e")]) == EXIT_USAGE
    assert "diagonal-1" in capsys.readouterr().err


def test_a_study_that_fails_gets_the_exit_status_of_its_failure(tmp_path, capsys):
    from gcs.campaign.engine import CampaignError
    from gcs.campaign.store import SpecChanged, StoreError
    from gcs.cli import EXIT_FLIGHT, EXIT_OUTPUT, EXIT_USAGE
    from gcs.study.cli import _run_study

    assert _run_study(tmp_path, lambda: {"shapes": []}) == ({"shapes": []}, None)
    for error, status in ((SpecChanged(tmp_path, ["omega: 0.4 -> 0.5"]), EXIT_USAGE), (CampaignError("a batch failed"),
                          EXIT_FLIGHT), (StoreError("cannot write"), EXIT_OUTPUT), (KeyboardInterrupt(), EXIT_FLIGHT)):
        def study(error=error):
            raise error
        assert _run_study(tmp_path, study) == (None, status)
    err = capsys.readouterr().err
    assert "omega: 0.4 -> 0.5" in err and "error: cannot write" in err and "error: a batch failed" in err
    assert f"{tmp_path / 'runs' / 'runs.jsonl'}: rerun the same command to go on" in err
