"""Fault campaigns: one random fault per run at a random time, and the share of safe outcomes."""

from __future__ import annotations

import pandas as pd
import pytest

from firmware_py.interface.faults import Fault
from gcs.campaign import default_spec, fly_runs
from gcs.campaign.faults import DEFAULT_FAULTS, fault_runs, safe_outcomes
from sitl.scenario import check


def test_fault_runs_are_drawn_from_each_runs_stream():
    spec = default_spec().with_runs(30)
    runs = fault_runs(spec)
    again = fault_runs(spec, run_ids=[7, 3])
    assert [r.inputs for r in again] == [runs[7].inputs, runs[3].inputs]
    assert len({r.inputs["fault"] for r in runs}) > 5
    for run in runs:
        fault = run.scenario.faults[-1]
        assert 10.0 <= fault.at_s <= run.scenario.timeouts.vehicle_s - 60.0
        assert run.inputs["fault_at_s"] == fault.at_s
        check(run.scenario)  # every drawn fault is one the vehicle simulates
    assert {r.inputs["fault"] for r in fault_runs(spec, faults=[Fault("gps", "off")])} == {"gps:off"}


def test_bad_fault_campaigns_are_refused():
    spec = default_spec().with_runs(2)
    with pytest.raises(ValueError, match="at least one fault"):
        fault_runs(spec, faults=[])
    with pytest.raises(ValueError, match="does not support"):
        fault_runs(spec, faults=[Fault("gps", "slow")])
    with pytest.raises(ValueError, match="empty"):
        fault_runs(spec, window_s=(30.0, 20.0))


def test_safe_outcomes_count_flips_and_ground_strikes_as_unsafe():
    frame = pd.DataFrame({"fault": ["gps:off", "gps:off", "motor1:off", "servo1:stuck"],
                          "outcome": ["ok", "failsafe", "ground_strike", "flip"]})
    s = safe_outcomes(frame)
    assert (s["runs"], s["safe"], s["share"]) == (4, 2, 0.5)
    assert s["by_fault"]["gps:off"]["share"] == 1.0 and s["by_fault"]["motor1:off"]["safe"] == 0
    assert 0.0 < s["ci95"][0] < 0.5 < s["ci95"][1] < 1.0


@pytest.mark.slow
@pytest.mark.process
def test_a_small_fault_campaign_flies_and_reports(tmp_path):
    from distributed import Client, LocalCluster

    spec = default_spec().with_runs(2)
    runs = fault_runs(spec, faults=[Fault("motor", "off", 1), Fault("servo", "slow", 2)])
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=True, host="127.0.0.1",
                      dashboard_address=None) as cluster, Client(cluster) as client:
        frame = fly_runs(runs, client, out_dir=tmp_path)
    assert list(frame["fault"]) == [r.inputs["fault"] for r in runs]
    by = dict(zip(frame["fault"], frame["outcome"]))
    if "motor1:off" in by:
        assert by["motor1:off"] == "ground_strike"  # disarmed in the air: it falls
    assert safe_outcomes(frame)["runs"] == 2
    assert set(DEFAULT_FAULTS) >= {Fault("motor", "off", 1)}
