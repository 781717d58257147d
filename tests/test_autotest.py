"""Mission scenarios against real SITL processes, in the style of ArduPilot's autotest.

Each scenario starts ``mmc-sitl`` (vehicle + autopilot processes, lockstep, ``--speedup 0``)
on a free instance, talks to it through :class:`gcs.connection.Connection` on its API link,
records the flight with :class:`gcs.recorder.Recorder`, and asserts from the recorded log
(ground truth from HIL_STATE_QUATERNION against the reference). Waits are bounded in
vehicle time; a dead or silent SITL fails a test within seconds (stall timeout), and every
SITL is stopped (by pid and process group) in the fixture's ``finally``, also on failure.

The figure-8 under the nominal plant and each Table 1 condition is flown with the paper
runner (two SITLs at a time) and checked against the autopilot-core bounds: RMS error
<= 2 cm nominal, <= 5 cm per condition, over the full-amplitude loop.
"""

from __future__ import annotations

import contextlib
import json
import math
import os

import numpy as np
import pytest
from pymavlink import mavutil

from gcs.metrics import compute_metrics
from gcs.missions import describe_items, figure8_spec, square_items
from gcs.paper import PAPER_PARAMS, PaperConfig, run_paper
from gcs.recorder import Recorder, load_table
from gcs.report import validate_summary
from gcs.sitl_process import SitlProcess, free_instance

pytestmark = pytest.mark.process

#: Bounds of the autopilot-core issue (metres, RMS over the full-amplitude loop).
NOMINAL_RMS_M = 0.02
CONDITION_RMS_M = 0.05
#: Telemetry at the ground-truth rate, so the table compares samples of one instant.
RATES = {"POSITION_TARGET_LOCAL_NED": 50.0, "LOCAL_POSITION_NED": 50.0, "SYS_STATUS": 10.0}


@contextlib.contextmanager
def sitl_session(tmp_path, name: str, *options: str, duration_s: float = 120.0):
    """A SITL with a connected, recording session; everything stopped on exit."""
    run_dir = tmp_path / name
    run_dir.mkdir()
    instance = free_instance()
    sitl = SitlProcess(instance, ["--sensors", "mocap", "--seed", "1", *options], log_path=run_dir / "sitl.log",
                       speedup=0.0, duration_s=duration_s)
    try:
        with Recorder(run_dir, rate_hz=50.0, system_id=sitl.system_id) as recorder:
            with sitl.connection(recorder, stall_timeout_s=5.0) as conn:
                conn.connect(timeout_s=60.0)
                for message, rate in RATES.items():
                    conn.set_message_rate(message, rate)
                conn.set_params({k: v for k, v in PAPER_PARAMS.items() if k != "MPC_ACC_MAX"})
                yield conn, recorder
    except BaseException:
        with contextlib.suppress(OSError):
            print(f"--- {name} sitl.log (tail) ---\n" + (run_dir / "sitl.log").read_text()[-3000:])
        raise
    finally:
        sitl.stop()


def truth_ned(table) -> np.ndarray:
    return np.column_stack([table["truth_x_m"], table["truth_y_m"], table["truth_z_m"]])


def start_and_end(table) -> tuple[np.ndarray, np.ndarray]:
    """First and last true position of the recording."""
    pos = truth_ned(table)
    good = np.all(np.isfinite(pos), axis=1)
    assert good.any(), "no ground truth in the recording"
    return pos[good][0], pos[good][-1]


def assert_back_at_start(table, limit_m: float = 2.0) -> None:
    start, end = start_and_end(table)
    distance = float(np.linalg.norm((end - start)[:2]))
    assert distance <= limit_m, f"vehicle ended {distance:.2f} m from its start"
    assert abs(end[2] - start[2]) < 0.1, f"vehicle did not end on the ground (down {end[2]:.2f} vs {start[2]:.2f})"


def test_takeoff_hover_land(tmp_path):
    with sitl_session(tmp_path, "takeoff-hover-land") as (conn, recorder):
        conn.wait_ready(30.0)
        conn.arm()
        conn.wait_armed(2.0)
        conn.takeoff(1.0)
        conn.wait_mode("takeoff", 2.0)
        conn.wait_altitude(1.0, tolerance_m=0.05, timeout_s=15.0, hold_s=1.0)
        conn.wait_mode("hold", 10.0)
        hover_start = conn.state.time_s
        conn.wait_for(3.0)
        hover_end = conn.state.time_s
        conn.land()
        conn.wait_mode("land", 2.0)
        conn.wait_landed(20.0)
        conn.wait_disarmed(10.0)
    table = load_table(recorder.csv_path)
    t = table["time_s"]
    hover = (t >= hover_start) & (t <= hover_end)
    home = start_and_end(table)[0]
    up = home[2] - table["truth_z_m"][hover]
    assert hover.sum() > 100
    assert np.all(np.abs(up - 1.0) < 0.05), f"hover altitude above home {up.min():.3f}..{up.max():.3f} m"
    drift = np.hypot(table["truth_x_m"][hover] - home[0], table["truth_y_m"][hover] - home[1])
    assert drift.max() < 0.05
    assert_back_at_start(table, 0.2)


def test_waypoint_square_and_mission_round_trip(tmp_path):
    items = square_items(side_m=1.0, altitude_m=1.2, speed_m_s=1.0)
    with sitl_session(tmp_path, "square") as (conn, recorder):
        conn.upload_mission(items)
        back = conn.download_mission()
        assert describe_items(back) == describe_items(items)
        assert [(i.frame, i.command, i.x, i.y) for i in back] == [(i.frame, i.command, i.x, i.y) for i in items]
        for a, b in zip(back, items):
            np.testing.assert_allclose([a.param1, a.param2, a.param3, a.param4, a.z],
                                       [b.param1, b.param2, b.param3, b.param4, b.z], rtol=1e-6, equal_nan=True)
        conn.wait_ready(30.0)
        conn.arm()
        conn.start_mission(0)
        conn.wait_mode("mission", 2.0)
        reached_at = []
        for item in items:
            if item.command == 178:  # DO_CHANGE_SPEED has no position to reach
                continue
            reached_at.append(conn.wait_mission_item(item.seq, 30.0))
        assert reached_at == sorted(reached_at)
        conn.wait_disarmed(10.0)
        conn.wait_landed(3.0)
    table = load_table(recorder.csv_path)
    home = start_and_end(table)[0]
    pos = truth_ned(table)
    for north, east in ((1.0, 0.0), (1.0, 1.0), (0.0, 1.0)):
        corner = home + np.array([north, east, 0.0])
        closest = np.nanmin(np.hypot(pos[:, 0] - corner[0], pos[:, 1] - corner[1]))
        assert closest < 0.05, f"corner ({north}, {east}) missed by {closest:.3f} m"
    assert_back_at_start(table, 0.2)


def test_return_to_launch(tmp_path):
    items = square_items(side_m=2.0, altitude_m=1.5, end="hold")[:2]
    with sitl_session(tmp_path, "rtl") as (conn, recorder):
        conn.set_param("RTL_RETURN_ALT", 2.0)
        conn.upload_mission(items)
        conn.wait_ready(30.0)
        conn.arm()
        conn.start_mission(0)
        conn.wait_mission_item(1, 30.0)
        away = conn.state.local_ned_m
        assert math.hypot(away[0] - 2.0, away[1]) < 0.2
        conn.return_to_launch()
        conn.wait_mode("return", 2.0)
        conn.wait_altitude(2.0, tolerance_m=0.1, timeout_s=20.0)
        conn.wait_mode("land", 30.0)
        conn.wait_landed(30.0)
        conn.wait_disarmed(10.0)
    table = load_table(recorder.csv_path)
    assert np.nanmax(-table["truth_z_m"]) > 1.9, "the return did not climb to RTL_RETURN_ALT"
    assert_back_at_start(table, 0.3)


@pytest.fixture(scope="module")
def figure8_runs(tmp_path_factory):
    """The paper's figure-8 with this autopilot under nominal and cond1..cond4 (two SITLs at a time)."""
    out = tmp_path_factory.mktemp("figure8")
    result = run_paper(out, PaperConfig(controllers=("lqr",), settings=("realistic",), jobs=min(2, os.cpu_count() or 1)),
                       progress=False)
    return out, result


def test_paper_runs_report_each_flight_speed_and_start_up(figure8_runs):
    _, result = figure8_runs
    speeds = {key: (startup_s, speedup) for key, startup_s, speedup in result["speeds"]}
    assert sorted(speeds) == sorted(f"realistic/{c}-lqr" for c in ("nominal", "cond1", "cond2", "cond3", "cond4"))
    for key, (startup_s, speedup) in speeds.items():
        assert 0.0 < startup_s < 60.0 and speedup > 1.0, (key, startup_s, speedup)  # lockstep at --speedup 0


@pytest.mark.parametrize("condition", ["nominal", "cond1", "cond2", "cond3", "cond4"])
def test_figure8_tracking_bounds(figure8_runs, condition, monkeypatch):
    out, result = figure8_runs
    assert not [f for f in result["failed"] if f[0].startswith(f"realistic/{condition}")], result["failed"]
    run_dir = out / "realistic" / f"{condition}-lqr"
    summary = json.loads((out / "summary.json").read_text())
    validate_summary(summary)
    run = next(r for r in summary["runs"] if r["condition"] == condition)
    window = run["metrics"]["t_start_s"], run["metrics"]["t_end_s"]
    assert window[1] - window[0] > 15.0
    # Recompute from the recorded log itself: ground truth against the reference over the loop.
    table = load_table(run_dir / "flight.csv")
    metrics = compute_metrics(table, t_start=window[0], t_end=window[1])
    bound = NOMINAL_RMS_M if condition == "nominal" else CONDITION_RMS_M
    print(f"\nfigure-8 {condition}/lqr: RMS {metrics.pos_rms_m:.4f} m, max {metrics.pos_max_m:.4f} m, "
          f"mass peak {metrics.mass_peak_m:.4f} m over {metrics.window_s:.1f} s")
    assert metrics.n_samples > 700
    assert metrics.pos_rms_m <= bound
    assert metrics.stop_share == 0.0
    assert metrics.pos_rms_m == pytest.approx(run["rmse_m"])
    # The reference really is the paper's figure-8: 1 m east, 1 m vertical, about 1.5 m.
    t = table["time_s"]
    inside = (t >= window[0]) & (t <= window[1])
    east, up = table["ref_y_m"][inside], -table["ref_z_m"][inside]
    assert np.nanmax(east) - np.nanmin(east) == pytest.approx(2.0, abs=0.02)
    assert np.nanmax(up) == pytest.approx(2.5, abs=0.02) and np.nanmin(up) == pytest.approx(0.5, abs=0.02)
    # The .tlog is a MAVLink 2 log pymavlink reads, truth included.
    before = mavutil.current_dialect
    monkeypatch.setenv("MAVLINK20", "1")
    try:
        log = mavutil.mavlink_connection(str(run_dir / "flight.tlog"), dialect="common")
        types = set()
        while (m := log.recv_match()) is not None:
            types.add(m.get_type())
    finally:
        monkeypatch.delenv("MAVLINK20")
        mavutil.set_dialect(before)
    assert {"HEARTBEAT", "HIL_STATE_QUATERNION", "POSITION_TARGET_LOCAL_NED", "ACTUATOR_OUTPUT_STATUS"} <= types
    # The whole mission is flown: ramp-out and landing back at the start.
    assert run["status"] == "ok"
    assert_back_at_start(table)


def test_figure8_options_are_the_paper_by_default():
    spec = figure8_spec()
    assert (spec.plane, spec.omega_rad_s, spec.amplitude_lateral_m, spec.amplitude_second_m) == ("vertical", 0.4,
                                                                                                  1.0, 1.0)
    assert (spec.centre_altitude_m, spec.heading_deg) == (1.5, 0.0)
