"""Ground-station analysis: recorder (.tlog, table), metrics, plots and reports (offline)."""

from __future__ import annotations

import json
import math
import os
import re
import struct
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink2

from firmware_py.interface.geodesy import Home, ned_to_geodetic
from gcs.events import flight_events
from gcs.metrics import MetricsError, compute_metrics
from gcs.plots import (
    detect_plane,
    mass_overlay_figure,
    plot_overlays,
    plot_run,
    states_figure,
    trajectories_overlay_figure,
    trajectory_figure,
)
from gcs.recorder import ACTUATOR_OUTPUT_MAP, COLUMNS, Recorder, RecorderError, load_table
from gcs.report import RunResult, comparison_rows, validate_summary, write_summary

HOME = Home()
W = 0.4  # the paper's figure-8: east = sin(W t), altitude = 1.5 + sin(2 W t)
REPO = Path(__file__).resolve().parents[1]


def _mav(system: int = 1) -> mavlink2.MAVLink:
    return mavlink2.MAVLink(None, srcSystem=system, srcComponent=1)


def _packed(mav: mavlink2.MAVLink, msg):
    msg.pack(mav)
    return msg


def _figure8(t: np.ndarray | float):
    return np.sin(W * t), -(1.5 + np.sin(2.0 * W * t))


def flight_messages(duration_s: float, *, east_offset_m: float = 0.0, mav=None):
    """Messages of a synthetic figure-8 flight at the vehicle's different rates, in time order."""
    mav = mav or _mav()
    out = []

    def add(t_ms: int, msg):
        out.append((t_ms, len(out), _packed(mav, msg)))

    for ms in range(0, int(duration_s * 1000) + 1, 20):  # 50 Hz reference and truth
        t = ms / 1000.0
        east, down = _figure8(t)
        add(ms, mav.position_target_local_ned_encode(ms, 1, 0, 0.0, east, down, 0, 0, 0, 0, 0, 0, 0, 0))
        lat, lon, alt = ned_to_geodetic(HOME, 0.0, east + east_offset_m, down)
        add(ms, mav.hil_state_quaternion_encode(
            ms * 1000, [1.0, 0.0, 0.0, 0.0], 0, 0, 0, round(lat * 1e7), round(lon * 1e7), round(alt * 1000),
            0, 0, 0, 0, 0, 0, 0, 0))
    for ms in range(0, int(duration_s * 1000) + 1, 33):  # ~30 Hz estimate
        east, down = _figure8(ms / 1000.0)
        add(ms, mav.local_position_ned_encode(ms, 0.0, east + east_offset_m, down, 0, 0, 0))
    for ms in range(0, int(duration_s * 1000) + 1, 10):  # 100 Hz attitude
        add(ms, mav.attitude_encode(ms, 0.01, 0.0, 0.0, 0, 0, 0))
    for ms in range(0, int(duration_s * 1000) + 1, 40):  # 25 Hz actuators
        act = [0.0] * 32
        act[ACTUATOR_OUTPUT_MAP["rotor1_rad_s"]] = act[ACTUATOR_OUTPUT_MAP["rotor2_rad_s"]] = 210.0
        act[ACTUATOR_OUTPUT_MAP["upsilon_m"]] = 0.1 * math.sin(W * ms / 1000.0)
        add(ms, mav.actuator_output_status_encode(ms * 1000, 0b1111, act))
    for ms in range(0, int(duration_s * 1000) + 1, 1000):
        add(ms, mav.heartbeat_encode(3, 0, 128 | 1, 4 << 16 | 4 << 24, 4))
        add(ms, mav.mission_current_encode(ms // 1000))
    out.sort(key=lambda item: (item[0], item[1]))
    return [msg for _, _, msg in out]


@pytest.fixture
def mavutil_v2(monkeypatch):
    """pymavlink's mavutil on the MAVLink 2 common dialect, restored afterwards."""
    from pymavlink import mavutil

    before, had_env = mavutil.current_dialect, "MAVLINK20" in os.environ
    monkeypatch.setenv("MAVLINK20", "1")
    yield mavutil
    if not had_env:
        monkeypatch.delenv("MAVLINK20")
    mavutil.set_dialect(before)


# --------------------------------------------------------------------------- recorder
def test_tlog_round_trip_through_mavutil(tmp_path, mavutil_v2):
    msgs = flight_messages(2.0)
    sent = _packed(_mav(255), _mav(255).heartbeat_encode(6, 8, 0, 0, 4))
    t0 = 1.7e9
    with Recorder(tmp_path) as rec:
        for i, msg in enumerate(msgs):
            rec.record(msg, timestamp_s=t0 + 0.001 * i)
        rec.record(sent, timestamp_s=t0 + 10.0, outgoing=True)
    raw = rec.tlog_path.read_bytes()
    first_frame = bytes(msgs[0].get_msgbuf())
    assert struct.unpack(">Q", raw[:8])[0] == int(t0 * 1e6) & ~3
    assert raw[8:8 + len(first_frame)] == first_frame

    parser = _mav()
    conn = mavutil_v2.mavlink_connection(str(rec.tlog_path), dialect="common")
    back = []
    while (m := conn.recv_msg()) is not None:
        back.append(m)
    assert [m.get_type() for m in back] == [m.get_type() for m in msgs] + ["HEARTBEAT"]
    for i, (a, b) in enumerate(zip(msgs, back)):
        assert bytes(b.get_msgbuf()) == bytes(a.get_msgbuf())
        assert b.to_dict() == parser.decode(bytearray(a.get_msgbuf())).to_dict()
        assert b._timestamp == pytest.approx(t0 + 0.001 * i, abs=5e-6)
    assert back[-1]._link == 3 and back[0]._link == 0


@pytest.mark.process
def test_tlog_readable_by_mavlogdump(tmp_path):
    tool = Path(sys.executable).parent / "mavlogdump.py"
    if not tool.exists():
        pytest.skip("mavlogdump.py not installed")
    msgs = flight_messages(1.0)
    with Recorder(tmp_path) as rec:
        rec.record_all(msgs)
    out = subprocess.run([sys.executable, str(tool), "--types", "ATTITUDE", str(rec.tlog_path)],
                         capture_output=True, text=True, env={**os.environ, "MAVLINK20": "1"}, timeout=60, check=True)
    lines = [ln for ln in out.stdout.splitlines() if "ATTITUDE" in ln]
    assert len(lines) == sum(m.get_type() == "ATTITUDE" for m in msgs)


def test_table_is_sample_and_hold_across_rates(tmp_path):
    mav = _mav()
    stamps = {"ATTITUDE": range(0, 2001, 7), "LOCAL_POSITION_NED": range(3, 2001, 33),
              "ACTUATOR_OUTPUT_STATUS": range(5, 2001, 45)}
    events = []
    for ms in stamps["ATTITUDE"]:
        events.append((ms, mav.attitude_encode(ms, float(ms), 0, 0, 0, 0, 0)))
    for ms in stamps["LOCAL_POSITION_NED"]:
        events.append((ms, mav.local_position_ned_encode(ms, float(ms), 0, 0, 0, 0, 0)))
    for ms in stamps["ACTUATOR_OUTPUT_STATUS"]:
        events.append((ms, mav.actuator_output_status_encode(ms * 1000, 15, [float(ms)] * 32)))
    events.append((1500, mav.heartbeat_encode(3, 0, 128, 7, 4)))
    events.sort(key=lambda e: e[0])
    with Recorder(tmp_path, rate_hz=50.0) as rec:
        for _, msg in events:
            rec.record(_packed(mav, msg))
    table = rec.table()
    assert list(table) == list(COLUMNS)
    t = table["time_s"]
    np.testing.assert_allclose(np.diff(t), 0.02, atol=1e-9)
    last_ms = max(max(v) for v in stamps.values())
    assert t[0] == 0.0 and t[-1] == pytest.approx(last_ms // 20 * 0.02)

    def held(times, t_row):
        past = [ms for ms in times if ms <= round(t_row * 1000)]
        return float(past[-1]) if past else math.nan

    for col, key in (("est_roll_rad", "ATTITUDE"), ("est_x_m", "LOCAL_POSITION_NED"), ("chi_m", "ACTUATOR_OUTPUT_STATUS")):
        expected = np.array([held(stamps[key], tr) for tr in t])
        np.testing.assert_array_equal(table[col], expected, err_msg=col)
    armed = table["armed"]
    assert np.all(np.isnan(armed[t < 1.5])) and np.all(armed[t >= 1.5] == 1.0)
    assert np.all(table["custom_mode"][t >= 1.5] == 7)
    np.testing.assert_array_equal(load_table(rec.csv_path)["est_x_m"], table["est_x_m"])


def test_truth_converted_to_ned_around_home(tmp_path):
    with Recorder(tmp_path, home=HOME) as rec:
        rec.record_all(flight_messages(3.0, east_offset_m=0.25))
    tab = rec.table()
    east, down = _figure8(tab["time_s"])
    np.testing.assert_allclose(tab["truth_y_m"], east + 0.25, atol=0.01)  # degE7 is ~1 cm
    np.testing.assert_allclose(tab["truth_z_m"], down, atol=0.001)
    np.testing.assert_allclose(tab["truth_x_m"], 0.0, atol=0.01)
    np.testing.assert_allclose(tab["truth_roll_rad"], 0.0, atol=1e-12)


def test_csv_flushed_while_open(tmp_path):
    rec = Recorder(tmp_path, flush_interval_s=1.0)
    rec.record_all(flight_messages(3.0))
    partial = load_table(rec.csv_path)  # another handle, before close
    assert partial["time_s"].size > 0 and partial["time_s"][-1] >= 2.0 - 1e-9
    assert rec.tlog_path.stat().st_size > 0
    rec.close()
    assert load_table(rec.csv_path)["time_s"][-1] == pytest.approx(3.0)


@pytest.mark.slow
@pytest.mark.process
def test_crash_loses_at_most_the_last_second(tmp_path):
    script = textwrap.dedent(f"""
        import os, sys
        sys.path.insert(0, {str(REPO)!r}); sys.path.insert(0, {str(Path(__file__).parent)!r})
        from test_gcs_analysis import flight_messages
        from gcs.recorder import Recorder
        rec = Recorder({str(tmp_path)!r})
        rec.record_all(flight_messages(4.0))
        os._exit(3)
    """)
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 3, proc.stderr
    rows = load_table(tmp_path / "flight.csv")
    assert rows["time_s"][-1] >= 3.0 - 1e-9


def test_telemetry_gap_is_not_filled(tmp_path):
    mav = _mav()
    with Recorder(tmp_path, rate_hz=10.0, max_gap_s=1.0) as rec:
        for ms in list(range(0, 1001, 100)) + list(range(5000, 6001, 100)):
            rec.record(_packed(mav, mav.attitude_encode(ms, 0.0, 0, 0, 0, 0, 0)))
    t = rec.table()["time_s"]
    assert not np.any((t > 1.0 + 1e-9) & (t < 5.0 - 1e-9))
    assert t[-1] == pytest.approx(6.0)


def test_output_folder_under_a_file_raises_recorder_error(tmp_path):
    blocker = tmp_path / "not_a_folder"
    blocker.write_text("x")
    with pytest.raises(RecorderError) as info:
        Recorder(blocker / "run")
    assert str(blocker / "run") in str(info.value)


def test_full_disk_raises_after_flushing_the_rest(tmp_path):
    if not os.path.exists("/dev/full"):
        pytest.skip("no /dev/full")
    (tmp_path / "flight.tlog").symlink_to("/dev/full")
    rec = Recorder(tmp_path)
    msgs = flight_messages(5.0)
    with pytest.raises(RecorderError) as info:
        rec.record_all(msgs)
    assert "flight.tlog" in str(info.value) and info.value.path == rec.tlog_path
    assert rec.closed
    with pytest.raises(RecorderError):
        rec.record(msgs[0])
    rows = load_table(tmp_path / "flight.csv")
    assert rows["time_s"].size == rec.rows_written > 0


def test_unpacked_message_is_refused(tmp_path):
    with Recorder(tmp_path) as rec, pytest.raises(ValueError, match="pack"):
        rec.record(_mav().attitude_encode(0, 0, 0, 0, 0, 0, 0))


# --------------------------------------------------------------------------- metrics
def synthetic_table(*, amp_east=0.03, amp_down=0.01, w_err=2 * math.pi / 4.0, duration=100.0, rate=50.0,
                    ramp=(10.0, 90.0), ramp_error=5.0, plane="east-up"):
    """A table whose tracking error inside ``ramp`` is (amp_east sin, amp_down cos)(w_err t)."""
    t = np.arange(0.0, duration + 1e-9, 1.0 / rate)
    n = t.size
    a, b = np.sin(W * t), np.sin(2 * W * t)
    zero = np.zeros(n)
    if plane == "east-up":
        ref = (zero, a, -(1.5 + b))
    elif plane == "north-up":
        ref = (a, zero, -(1.5 + b))
    else:
        ref = (b, a, np.full(n, -1.5))
    inside = (t >= ramp[0]) & (t <= ramp[1])
    err_e = np.where(inside, amp_east * np.sin(w_err * t), ramp_error)
    err_d = np.where(inside, amp_down * np.cos(w_err * t), ramp_error)
    tab = {c: np.full(n, np.nan) for c in COLUMNS}
    tab["time_s"] = t
    tab["ref_x_m"], tab["ref_y_m"], tab["ref_z_m"] = ref
    tab["truth_x_m"], tab["truth_y_m"], tab["truth_z_m"] = ref[0], ref[1] + err_e, ref[2] + err_d
    for c in ("vx", "vy", "vz"):
        tab[f"truth_{c}_m_s"] = zero
        tab[f"est_{c}_m_s"] = zero + 0.02
    tab["est_x_m"], tab["est_y_m"], tab["est_z_m"] = tab["truth_x_m"] + 0.01, tab["truth_y_m"], tab["truth_z_m"]
    for c in ("roll", "pitch"):
        tab[f"truth_{c}_rad"] = tab[f"est_{c}_rad"] = zero
    tab["truth_yaw_rad"], tab["est_yaw_rad"] = zero - math.pi + 0.01, zero + math.pi - 0.01
    tab["upsilon_m"] = np.clip(0.25 * np.sin(W * t), -0.2, 0.2)
    tab["chi_m"] = 0.05 * np.sin(W * t)
    tab["rotor1_rad_s"], tab["rotor2_rad_s"] = np.full(n, 200.0), np.full(n, 200.0)
    tab["rotor1_rad_s"][(t >= 20.0) & (t < 28.0)] = 280.0
    return tab


def test_metrics_known_sinusoidal_error_after_ramp_in():
    a, b = 0.03, 0.01
    tab = synthetic_table(amp_east=a, amp_down=b)
    m = compute_metrics(tab, t_start=10.0, t_end=90.0, rotor_min_rad_s=0.0, rotor_max_rad_s=280.0)
    assert m.pos_rms_east_m == pytest.approx(a / math.sqrt(2), rel=1e-3)
    assert m.pos_rms_down_m == pytest.approx(b / math.sqrt(2), rel=1e-3)
    assert m.pos_rms_north_m == pytest.approx(0.0, abs=1e-12)
    assert m.pos_rms_m == pytest.approx(math.sqrt((a * a + b * b) / 2), rel=1e-3)
    assert m.pos_max_m == pytest.approx(max(a, b), rel=1e-4)
    assert m.pos_max_east_m == pytest.approx(a, rel=1e-4) and m.pos_max_down_m == pytest.approx(b, rel=1e-4)
    assert m.t_start_s == pytest.approx(10.0) and m.t_end_s == pytest.approx(90.0)
    assert m.sim_s == pytest.approx(100.0) and m.n_samples == 4001
    whole = compute_metrics(tab)
    assert whole.pos_max_m == pytest.approx(5.0 * math.sqrt(2))


def test_metrics_stops_saturation_energy_and_estimator():
    tab = synthetic_table()
    t = tab["time_s"]
    lo, hi = 10.0, 90.0
    m = compute_metrics(tab, t_start=lo, t_end=hi, travel_limit_m=0.2, stop_tolerance_m=0.002,
                        rotor_min_rad_s=0.0, rotor_max_rad_s=280.0, energy_coeff=3.5e-5)
    inside = (t >= lo) & (t <= hi)
    raw = np.abs(0.25 * np.sin(W * t[inside]))
    assert m.upsilon_stop_share == pytest.approx(np.mean(raw >= 0.198))
    # the analytic share of a 0.25 m sine above 0.198 m
    assert m.upsilon_stop_share == pytest.approx(1 - 2 / math.pi * math.asin(0.198 / 0.25), abs=0.02)
    assert m.chi_stop_share == 0.0 and m.stop_share == m.upsilon_stop_share
    assert m.upsilon_peak_m == pytest.approx(0.2) and m.chi_peak_m == pytest.approx(0.05, rel=1e-3)
    assert m.mass_peak_m == pytest.approx(0.2)
    assert m.rotor_saturation_share == pytest.approx(8.0 / 80.0, abs=2.0 / inside.sum())
    expected_energy = 3.5e-5 * (2 * 200.0**3 * 80.0 + (280.0**3 - 200.0**3) * 8.0)
    assert m.energy_j == pytest.approx(expected_energy, rel=1e-3)
    assert m.mean_power_w == pytest.approx(expected_energy / 80.0, rel=1e-3)
    assert m.est_pos_rms_m == pytest.approx(0.01) and m.est_pos_max_m == pytest.approx(0.01)
    assert m.est_pos_rms_north_m == pytest.approx(0.01) and m.est_pos_rms_east_m == pytest.approx(0.0)
    assert m.est_vel_rms_m_s == pytest.approx(0.02 * math.sqrt(3))
    assert m.est_yaw_rms_rad == pytest.approx(0.02, abs=1e-9)  # wrapped, not 2 pi - 0.02
    d = m.to_dict()
    assert d["pos_rms_m"] == m.pos_rms_m and json.dumps(d)
    no_limits = compute_metrics(tab, t_start=lo, t_end=hi)
    assert math.isnan(no_limits.rotor_saturation_share) and no_limits.to_dict()["rotor_saturation_share"] is None


def test_metrics_from_recorded_csv(tmp_path):
    with Recorder(tmp_path) as rec:
        rec.record_all(flight_messages(12.0, east_offset_m=0.3))
    from_csv = compute_metrics(rec.csv_path, t_start=2.0, t_end=10.0)
    from_mem = compute_metrics(rec.table(), t_start=2.0, t_end=10.0)
    as_array = lambda m: np.array([np.nan if v is None else v for v in m.to_dict().values()], dtype=float)  # noqa: E731
    np.testing.assert_allclose(as_array(from_csv), as_array(from_mem), rtol=1e-6, atol=1e-9)
    assert from_csv.pos_rms_east_m == pytest.approx(0.3, abs=0.01)
    # the 30 Hz estimate is held up to 33 ms behind the 50 Hz truth at up to ~0.9 m/s
    assert from_csv.pos_rms_down_m < 0.002 and from_csv.est_pos_rms_m < 0.033 * math.hypot(W, 2 * W)
    assert from_csv.upsilon_peak_m == pytest.approx(0.1, rel=0.01)


def test_metrics_without_truth_is_an_error():
    tab = synthetic_table()
    tab["truth_x_m"] = np.full_like(tab["time_s"], np.nan)
    with pytest.raises(MetricsError, match="ground truth"):
        compute_metrics(tab, t_start=10.0)
    with pytest.raises(MetricsError):
        compute_metrics(synthetic_table(), t_start=50.0, t_end=40.0)


# --------------------------------------------------------------------------- plots
def _figure_texts(fig) -> set[str]:
    texts = set()
    for ax in fig.axes:
        texts |= {ax.get_xlabel(), ax.get_ylabel()}
        if ax.get_legend() is not None:
            texts |= {t.get_text() for t in ax.get_legend().get_texts()}
    return texts


@pytest.mark.parametrize("plane", ["east-up", "north-up", "north-east"])
def test_plane_detection(plane):
    assert detect_plane(synthetic_table(plane=plane)) == plane


@pytest.mark.slow
def test_run_plots_have_axes_units_and_are_written(tmp_path):
    tab = synthetic_table()
    texts = _figure_texts(states_figure(tab))
    assert {"east (m)", "altitude (m)", "attitude (deg)", "time (s)", "desired", "actual"} <= texts
    assert {"east (m)", "altitude (m)"} <= _figure_texts(trajectory_figure(tab))
    assert {"north (m)", "east (m)"} <= _figure_texts(trajectory_figure(synthetic_table(plane="north-east")))
    paths = plot_run(tab, tmp_path / "run", label="nominal / lqr")
    assert set(paths) == {"fig5_states", "fig6_trajectory", "fig7_mass"}
    for path in paths.values():
        assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert path.stat().st_size > 10_000


def test_overlay_plots_have_a_legend_per_run(tmp_path):
    runs = {f"cond{i}": synthetic_table(amp_east=0.05 * i) for i in range(1, 5)}
    fig8 = trajectories_overlay_figure(runs)
    assert set(runs) | {"desired"} <= _figure_texts(fig8)
    fig9 = mass_overlay_figure(runs)
    assert set(runs) <= _figure_texts(fig9) and "Υ (m)" in _figure_texts(fig9)
    assert len(mass_overlay_figure(runs, masses=("chi", "upsilon")).axes) == 2
    paths = plot_overlays(runs, tmp_path)
    for path in paths.values():
        assert path.exists() and path.stat().st_size > 10_000
    with pytest.raises(ValueError, match="plane"):
        trajectories_overlay_figure(runs, plane="sideways")


# --------------------------------------------------------------------------- report
def _runs(tmp_path):
    runs = []
    shared_plots = plot_run(synthetic_table(), tmp_path / "plots")  # one set for all: plotting is slow
    for i, condition in enumerate(("nominal", "cond1", "cond2", "cond3", "cond4")):
        for controller, scale in (("lqr", 1.0), ("paper", 10.0)):
            tab = synthetic_table(amp_east=0.01 * scale * (1 + i), amp_down=0.0)
            run_dir = tmp_path / "runs" / f"{condition}-{controller}"
            run_dir.mkdir(parents=True)
            files = {**shared_plots, "csv": run_dir / "flight.csv"}
            files["csv"].write_text(",".join(COLUMNS) + "\n")
            metrics = compute_metrics(tab, t_start=10.0, t_end=90.0)
            events = flight_events(tab, t_start=0.0, t_end=100.0)
            runs.append(RunResult(condition, controller, metrics, wall_s=1.5 + i, directory=run_dir, files=files,
                                  events=events))
    return runs


@pytest.mark.slow
def test_summary_and_reports(tmp_path):
    runs = _runs(tmp_path)
    overlays = plot_overlays({r.condition: synthetic_table() for r in runs if r.controller == "lqr"}, tmp_path)
    paths = write_summary(tmp_path, runs, overlays=overlays)
    doc = json.loads(paths["summary"].read_text())
    validate_summary(doc)
    assert len(doc["runs"]) == len(runs)
    by_key = {(r["condition"], r["controller"]): r for r in doc["runs"]}
    for run in runs:
        entry = by_key[(run.condition, run.controller)]
        assert entry["rmse_m"] == pytest.approx(run.metrics.pos_rms_m)
        assert entry["max_error_m"] == pytest.approx(run.metrics.pos_max_m)
        assert entry["mass_peak_m"] == pytest.approx(run.metrics.mass_peak_m)
        assert entry["sim_s"] == pytest.approx(run.metrics.sim_s) and entry["wall_s"] == run.wall_s
        assert (tmp_path / entry["report"]).exists()
        assert (tmp_path / entry["files"]["fig5_states"]).exists()

    with open(paths["comparison_csv"]) as f:
        header, *rows = [line.rstrip("\n").split(",") for line in f]
    assert header[:2] == ["setting", "condition"]
    assert [r[1] for r in rows] == ["nominal", "cond1", "cond2", "cond3", "cond4"]
    ratio_col = header.index("rmse_m_ratio_paper_lqr")
    for row, condition in zip(rows, ("nominal", "cond1", "cond2", "cond3", "cond4")):
        expected = by_key[(condition, "paper")]["rmse_m"] / by_key[(condition, "lqr")]["rmse_m"]
        assert float(row[ratio_col]) == pytest.approx(expected, rel=1e-5)
    assert comparison_rows(runs)[0]["rmse_m_ratio_paper_lqr"] == pytest.approx(10.0, rel=1e-3)

    for report in [paths["report"], *paths["run_reports"]]:
        text = report.read_text()
        links = re.findall(r"\]\(([^)]+)\)", text)
        assert links, report
        for link in links:
            assert (report.parent / link).exists(), (report, link)
    overall = paths["report"].read_text()
    assert "fig8_trajectories.png" in overall and "paper / lqr" in overall
    assert "| cond3 |" in paths["comparison_md"].read_text()


def test_summary_form_is_enforced(tmp_path):
    good = {"setting": "realistic", "condition": "nominal", "controller": "lqr", "rmse_m": 0.01, "max_error_m": 0.03,
            "mass_peak_m": 0.1, "sim_s": 40.0, "wall_s": 3.0, "sag_m": 0.001, "ground_contact_s": 0.0,
            "stop_share": 0.0, "gear_min_height_m": 0.3, "flipped": False, "failure": ""}
    validate_summary({"runs": [good]})
    for bad in ({**good, "condition": "windy"}, {k: v for k, v in good.items() if k != "sim_s"},
                {**good, "rmse_m": None}, {**good, "wall_s": "3"}, {**good, "setting": "lab"},
                {k: v for k, v in good.items() if k != "setting"}, {**good, "flipped": 0},
                {**good, "failure": None}, {**good, "sag_m": None}):
        with pytest.raises(ValueError):
            validate_summary({"runs": [bad]})
    with pytest.raises(ValueError, match="controller"):
        write_summary(tmp_path, [{**good, "controller": "pid"}])
    with pytest.raises(ValueError, match="two runs"):
        write_summary(tmp_path, [good, good])
    with pytest.raises(ValueError, match="setting"):
        write_summary(tmp_path, [{**good, "setting": "lab"}])
    both = write_summary(tmp_path / "both", [good, {**good, "setting": "authors", "rmse_m": 0.02}])
    doc = json.loads(both["summary"].read_text())
    validate_summary(doc)
    assert [r["setting"] for r in doc["runs"]] == ["authors", "realistic"]
    assert [(r["setting"], r["condition"]) for r in doc["comparison"]] == [("authors", "nominal"),
                                                                           ("realistic", "nominal")]
    assert "authors': RMS (m)" in both["report"].read_text()
    failed = write_summary(tmp_path / "failed", [{**good, "rmse_m": math.nan, "status": "SITL died"}])
    doc = json.loads(failed["summary"].read_text())
    assert doc["runs"][0]["rmse_m"] is None and doc["runs"][0]["status"] == "SITL died"
    with pytest.raises(ValueError, match="rmse_m"):
        validate_summary(doc)
