"""Campaigns on dask.distributed: a complete 20-run campaign, resume after a kill, a killed worker, a
scheduler and workers started apart, replay, hung runs and the default campaign's schema.

Every process a test starts is started in its own session and killed by its group at teardown.
"""

from __future__ import annotations

import json
import logging
import math
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from support.processes import kill_groups

from firmware_py.interface.scenario import Scenario
from gcs.campaign import default_spec, fly_runs, parse_spec, run_campaign, sample_runs
from gcs.campaign.analysis import OUTCOMES, ROW_COLUMNS
from gcs.campaign.replay import WALL_CLOCK_COLUMNS, compare, replay
from gcs.campaign.sampling import run_seed
from gcs.campaign.table import table_columns

pytestmark = [pytest.mark.process, pytest.mark.slow]

ROOT = Path(__file__).resolve().parent.parent
BIN = Path(sys.executable).parent

#: A short figure-8 (about 26 s of vehicle time a run) with dispersions of every kind of value.
SPEC = """\
[campaign]
name = "test"
runs = 20
seed = 7

[mission]
kind = "figure8"
omega_rad_s = 0.8
amplitude_lateral_m = 0.5
amplitude_second_m = 0.5
ramp_s = 4.0

[params]
MPC_TKO_SPEED = 1.5
MPC_LAND_SPEED = 1.0
COM_DISARM_LAND = 0.5

[vehicle]
sensors = "mocap"
wind = { turbulence_sigma_ned_m_s = [0.3, 0.3, 0.15], turbulence_length_m = 20.0 }

[criteria]
max_rms_m = 0.05

[dispersions.plant]
body_mass_kg = { dist = "uniform", low = 0.8, high = 1.2, apply = "factor" }
servo_slew_m_s = { dist = "loguniform", low = 0.2, high = 0.6 }

[dispersions.conditions]
dist = "choice"
values = ["nominal", "cond1", "cond3", "cond1+cond3"]

[dispersions.wind.turbulence_sigma_m_s]
dist = "normal"
mean = 0.3
std = 0.1
low = 0.0
high = 0.6
"""

FLIGHT_COLUMNS = [c for c in ROW_COLUMNS if c not in WALL_CLOCK_COLUMNS]


def _bits_equal(a: pd.DataFrame, b: pd.DataFrame, columns) -> list[str]:
    bad = []
    for c in columns:
        x, y = a[c].to_numpy(), b[c].to_numpy()
        if x.dtype.kind == "f" and y.dtype.kind == "f":
            same = np.array_equal(x.view(np.uint64), y.view(np.uint64))
        else:
            same = list(x) == list(y)
        if not same:
            bad.append(c)
    return bad


@pytest.fixture(scope="module")
def client():
    from gcs.campaign.engine import cluster

    with cluster(2) as c:  # the engine's own local cluster: its workers' settings too
        yield c


def _worker_profiles() -> bool:
    import dask

    return bool(dask.config.get("distributed.worker.profile.enabled"))


def _flight_log_levels() -> tuple:
    import logging

    return tuple(logging.getLogger(name).getEffectiveLevel() for name in ("firmware_py.commander", "sitl.plant"))


def test_the_local_clusters_workers_do_not_profile_and_keep_flight_warnings_in_the_rows(client):
    # the profiler samples the flight's stack every 10 ms and keeps a call tree per second: it
    # slowed the runs by about a third and grew each worker by about 90 MB over 1000 runs
    assert set(client.run(_worker_profiles).values()) == {False}
    # a worker has no log handler: each failsafe of each run would be printed bare on the terminal
    from gcs.campaign.worker import warm_up

    client.run(warm_up, "sitl.scenario")
    assert set(client.run(_flight_log_levels).values()) == {(logging.ERROR, logging.ERROR)}


@pytest.fixture(scope="module")
def campaign(client, tmp_path_factory):
    folder = tmp_path_factory.mktemp("campaign")
    spec = parse_spec(SPEC, "test.toml")
    return run_campaign(spec, client, out_dir=folder), folder, spec


def test_a_twenty_run_campaign_writes_a_complete_table(campaign):
    frame, folder, spec = campaign
    runs = sample_runs(spec)
    inputs = list(runs[0].inputs)
    assert list(frame.columns) == table_columns(inputs)
    assert list(frame["run_id"]) == list(range(20))
    assert list(frame["seed"]) == [run_seed(7, i) for i in range(20)]
    for name in inputs:
        assert list(frame[name]) == [r.inputs[name] for r in runs]
    assert set(frame["outcome"]) <= set(OUTCOMES)
    ok = frame[frame["outcome"] == "ok"]
    assert len(ok) >= 15, frame[["outcome", "reason"]]
    for column in ("rms_m", "max_m", "rms_east_m", "mass_peak_m", "stop_share", "rotor_saturation_share", "energy_j",
                   "flight_s", "window_s", "wall_s"):
        assert ok[column].notna().all(), column
    assert (ok["window_complete"]).all() and (ok["frames"] > 5000).all()
    assert (frame["success"] == ((frame["outcome"] == "ok") & (frame["rms_m"] <= 0.05))).all()
    # the folder: the journal, the tables and the summary say the same
    journal = [json.loads(line) for line in (folder / "runs.jsonl").read_text().splitlines()]
    assert sorted(r["run_id"] for r in journal) == list(range(20))
    parquet = pd.read_parquet(folder / "results.parquet")
    csv = pd.read_csv(folder / "results.csv")
    assert _bits_equal(parquet, frame, FLIGHT_COLUMNS) == []
    assert list(csv.columns) == [c for c in frame.columns if c != "scenario"]
    assert np.allclose(csv["rms_m"], frame["rms_m"], rtol=1e-12, equal_nan=True)
    summary = json.loads((folder / "summary.json").read_text())
    assert summary["finished"] == 20 and summary["success"]["count"] == int(frame["success"].sum())
    assert summary["outcomes"] == {k: int((frame["outcome"] == k).sum()) for k in OUTCOMES}
    finite = frame["rms_m"].dropna()
    assert summary["rms_m"]["p95"] == pytest.approx(float(np.percentile(finite, 95)))
    assert summary["rms_m"]["max"] == pytest.approx(float(finite.max()))
    assert summary["worst"][0]["run_id"] in list(frame["run_id"]) and len(summary["worst"]) == 10
    assert summary["execution"]["runs_flown"] == 20 and summary["execution"]["workers"] == 2
    report = (folder / "report.md").read_text()
    for line in report.splitlines():
        if line.startswith("!["):
            assert (folder / line.split("(")[1].rstrip(")")).exists()
    assert "plots/rms-vs-plant.body_mass_kg.png" in report


def test_the_same_runs_fly_the_same_flights(campaign, client, tmp_path):
    frame, _, spec = campaign
    again = run_campaign(spec.with_runs(5), client, out_dir=tmp_path)
    assert _bits_equal(again, frame.head(5), FLIGHT_COLUMNS) == []


def test_replay_in_two_processes_reproduces_every_metric(campaign, tmp_path):
    frame, folder, _ = campaign
    run_id = int(frame.loc[frame["outcome"] == "ok", "run_id"].iloc[-1])
    result = replay(folder, run_id, tmp_path / "replay")
    assert result.equal, result.differences
    assert result.replayed["rms_m"] == frame.loc[run_id, "rms_m"]
    for name in ("tlog", "csv", "fig5_states", "fig6_trajectory", "fig7_mass"):
        assert Path(result.files[name]).exists(), name
    assert json.loads((tmp_path / "replay" / "replay.json").read_text())["equal"] is True
    changed = dict(result.recorded, rms_m=result.recorded["rms_m"] * (1 + 1e-15))
    assert compare(changed, result.replayed) and not compare(result.recorded, result.replayed)


def test_a_killed_worker_loses_only_its_runs_in_flight(campaign, client, tmp_path):
    frame, _, spec = campaign
    pids = client.run(os.getpid)
    killed = {}

    def kill_one_busy_worker() -> None:
        deadline = time.monotonic() + 120.0
        journal = tmp_path / "runs.jsonl"
        while time.monotonic() < deadline:
            if journal.exists() and journal.read_text().count("\n") >= 2:
                busy = [w for w, keys in client.processing().items() if keys and w in pids]
                if busy:
                    killed["pid"] = pids[busy[0]]
                    os.kill(pids[busy[0]], signal.SIGKILL)
                    return
            time.sleep(0.02)

    killer = threading.Thread(target=kill_one_busy_worker, daemon=True)
    killer.start()
    survived = run_campaign(spec.with_runs(12), client, out_dir=tmp_path, batch=1)
    killer.join(5.0)
    assert "pid" in killed, "no worker was busy to kill"
    assert list(survived["run_id"]) == list(range(12))
    assert _bits_equal(survived, frame.head(12), FLIGHT_COLUMNS) == []
    lines = (tmp_path / "runs.jsonl").read_text().splitlines()
    assert sorted(json.loads(line)["run_id"] for line in lines) == list(range(12))  # none lost, none twice
    assert f":{killed['pid']}" not in " ".join(survived["worker"].iloc[-4:])  # the last runs flew elsewhere
    client.wait_for_workers(2, timeout=60)  # the nanny restarted it


def _cli(args, **kwargs) -> subprocess.CompletedProcess:
    return subprocess.run([str(BIN / "mmc-gcs"), *args], cwd=ROOT, capture_output=True, text=True, timeout=600,
                          **kwargs)


def test_a_killed_campaign_resumes_where_it_stopped(tmp_path):
    spec = tmp_path / "c.toml"
    spec.write_text(SPEC.replace("runs = 20", "runs = 12"))
    out = tmp_path / "out"
    argv = [str(BIN / "mmc-gcs"), "campaign", str(spec), "--out", str(out), "--batch-size", "1", "--no-progress"]
    first = subprocess.Popen(argv, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                             start_new_session=True)
    journal = out / "runs.jsonl"
    try:
        deadline = time.monotonic() + 300.0
        while not (journal.exists() and journal.read_text().count("\n") >= 3):
            assert first.poll() is None and time.monotonic() < deadline, "the campaign ended or stalled"
            time.sleep(0.05)
        os.killpg(first.pid, signal.SIGKILL)  # the campaign, its scheduler and its workers at once
        first.wait(10)
    finally:
        kill_groups([first])
    kept = journal.read_text()
    kept = kept[:kept.rfind("\n") + 1]
    assert 3 <= kept.count("\n") < 12
    second = _cli(["campaign", str(spec), "--out", str(out), "--no-progress"])
    assert second.returncode == 0, second.stderr[-3000:]
    text = journal.read_text()
    assert text.startswith(kept)  # every run finished before the kill was kept as it was
    ids = [json.loads(line)["run_id"] for line in text.splitlines() if line.strip().endswith("}")]
    assert sorted(set(ids)) == list(range(12))
    assert len(pd.read_csv(out / "results.csv")) == 12
    assert f"{kept.count(chr(10))} resumed" in second.stdout
    # the same folder with a changed spec is refused, naming the change
    spec.write_text(SPEC.replace("runs = 20", "runs = 12").replace("high = 0.6\n", "high = 0.7\n"))
    refused = _cli(["campaign", str(spec), "--out", str(out), "--no-progress"])
    assert refused.returncode == 2
    assert "dispersions[3].params.high: 0.6 -> 0.7" in refused.stderr


def test_a_scheduler_and_workers_started_as_separate_processes(tmp_path):
    scheduler_file = tmp_path / "scheduler.json"
    started = []

    def start(name: str, argv: list[str], env: dict | None = None) -> subprocess.Popen:
        log = open(tmp_path / f"{name}.log", "wb")
        try:
            p = subprocess.Popen(argv, cwd=ROOT, stdout=log, stderr=subprocess.STDOUT, start_new_session=True,
                                 env=env)
        finally:
            log.close()
        started.append(p)
        return p

    try:
        start("scheduler", [str(BIN / "dask"), "scheduler", "--host", "127.0.0.1", "--port", "0",
                            "--scheduler-file", str(scheduler_file), "--no-dashboard"])
        deadline = time.monotonic() + 60.0
        while not scheduler_file.exists():
            assert time.monotonic() < deadline, (tmp_path / "scheduler.log").read_text()
            time.sleep(0.1)
        address = json.loads(scheduler_file.read_text())["address"]
        assert address.startswith("tcp://127.0.0.1:")
        for k in range(2):  # one as docs/campaigns.md says, one with Dask's defaults
            env = dict(os.environ, DASK_DISTRIBUTED__WORKER__PROFILE__ENABLED="False") if k == 0 else None
            start(f"worker{k}", [str(BIN / "dask"), "worker", address, "--nthreads", "1", "--host", "127.0.0.1",
                                 "--no-dashboard"], env)
        spec = tmp_path / "c.toml"
        spec.write_text(SPEC)
        run = _cli(["campaign", str(spec), "--runs", "6", "--scheduler", address, "--out", str(tmp_path / "out"),
                    "--no-progress"])
        assert run.returncode == 0, run.stderr[-3000:]
        frame = pd.read_csv(tmp_path / "out" / "results.csv")
        assert list(frame["run_id"]) == list(range(6))
        assert frame["outcome"].isin(OUTCOMES).all() and frame["rms_m"].notna().sum() >= 4
        assert f"Dask scheduler {address}, 2 worker(s)" in run.stderr
        assert "1 of 2 Dask workers run the statistical profiler" in run.stderr
    finally:
        kill_groups(started)
    assert all(p.poll() is not None for p in started)


def test_a_run_past_its_wall_clock_limit_is_stopped_and_recorded(client, tmp_path):
    spec = parse_spec(SPEC + "\n[timeouts]\nwall_s = 0.05\n", "slow.toml").with_runs(2)
    frame = run_campaign(spec, client, out_dir=tmp_path)
    assert list(frame["outcome"]) == ["timeout", "timeout"]
    assert frame["reason"].str.startswith("timeout: wall clock 0.05 s passed").all()
    assert (frame["sim_s"] < 20.0).all() and (frame["wall_s"] < 30.0).all()


def test_the_default_campaign_table_schema(client, tmp_path):
    spec = default_spec().with_runs(2)
    frame = run_campaign(spec, client, out_dir=tmp_path)
    inputs = [d.name for d in spec.dispersions]
    assert list(frame.columns) == table_columns(inputs)
    numeric = [c for c in ROW_COLUMNS if c not in ("outcome", "reason", "criteria", "failsafes", "ended_by",
                                                   "success", "window_complete")]
    for c in ["seed", *inputs, *numeric, "wall_s"]:
        assert pd.api.types.is_numeric_dtype(frame[c]), c
    assert frame["success"].dtype == bool and set(frame["outcome"]) <= set(OUTCOMES)
    assert (frame["sim_s"] > 50.0).all()  # the paper mission: about 55 s of vehicle time
    written = pd.read_parquet(tmp_path / "results.parquet")
    assert list(written.columns) == list(frame.columns)


def test_the_python_api_flies_a_list_of_scenarios(client):
    base = sample_runs(parse_spec(SPEC, "t.toml"), [0])[0].scenario
    frame = fly_runs([base, Scenario.from_dict({**base.to_dict(), "controller": "paper"})], client)
    assert list(frame["run_id"]) == [0, 1] and frame["rms_m"].notna().all()
    assert math.isfinite(frame.attrs["execution"]["wall_s"])
