"""``mmc-gcs`` end to end, bad input and faults.

Bad options are refused before anything is sent; an unreachable SITL, a SITL killed in
flight, an unwritable output folder and a full disk (RLIMIT_FSIZE) end the command with a
clear message and a non-zero status, with everything recorded up to then flushed and
readable. The ground station runs as a subprocess (``python -m gcs.cli``, the code behind
the ``mmc-gcs`` script) against real ``mmc-sitl`` processes; every process is stopped in
``finally`` (by pid and process group), and every wait is bounded. On a pseudo-terminal it
draws its progress bar; into a file, or with ``--no-progress``, nothing of it.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import math
import os
import pty
import re
import resource
import signal
import socket
import struct
import subprocess
import sys
import termios
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from gcs import cli
from gcs.metrics import compute_metrics
from gcs.missions import MissionOptionError, check_mission, figure8_items, figure8_spec
from gcs.recorder import COLUMNS, load_table
from gcs.report import validate_summary
from gcs.sitl_process import SitlProcess, free_instance

pytestmark = pytest.mark.process

GCS = [sys.executable, "-m", "gcs.cli"]


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextlib.contextmanager
def gcs_process(args, log_path: Path, preexec_fn=None, cwd=None):
    """``mmc-gcs`` as a subprocess in its own process group; killed on exit if still running."""
    with open(log_path, "wb") as log:
        proc = subprocess.Popen(GCS + list(args), stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                process_group=0, preexec_fn=preexec_fn, cwd=cwd)
        try:
            yield proc
        finally:
            if proc.poll() is None:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(proc.pid, signal.SIGKILL)
                proc.wait(timeout=10)


@contextlib.contextmanager
def gcs_on_terminal(args, columns: int = 160):
    """``mmc-gcs`` with stdout and stderr on a pseudo-terminal, as a person runs it.

    Yields ``(proc, screen)``; ``screen()`` is everything it printed, complete once the
    block has ended (the process is killed on exit if still running).
    """
    master, slave = pty.openpty()
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 40, columns, 0, 0))
    try:
        proc = subprocess.Popen(GCS + list(args), stdin=subprocess.DEVNULL, stdout=slave, stderr=slave,
                                process_group=0)
    finally:
        os.close(slave)
    chunks: list[bytes] = []

    def read() -> None:
        while True:
            try:
                data = os.read(master, 65536)
            except OSError:  # EIO: every writer has closed the terminal
                return
            if not data:
                return
            chunks.append(data)

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    try:
        yield proc, lambda: b"".join(chunks).decode("utf-8", "replace")
    finally:
        if proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
        reader.join(timeout=10)
        os.close(master)


def screen_lines(text: str) -> list[str]:
    """A terminal's output as the lines and redraws it showed (carriage returns split, padding dropped)."""
    return [f.rstrip() for f in re.split(r"[\r\n]", text) if f.strip()]


@contextlib.contextmanager
def external_sitl(tmp_path, api_port: int, *options: str, duration_s: float = 120.0):
    """A SITL whose API link sends to ``api_port`` (bound by the ground station under test)."""
    sitl = SitlProcess(free_instance(), ["--sensors", "mocap", "--seed", "1", *options],
                       log_path=tmp_path / "sitl.log", speedup=0.0, duration_s=duration_s, api_port=api_port)
    try:
        yield sitl
    finally:
        sitl.stop()


def wait_for(predicate, timeout_s: float, what: str, proc=None):
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        value = predicate()
        if value:
            return value
        if proc is not None and proc.poll() is not None:
            raise AssertionError(f"{what}: the ground station exited early with status {proc.returncode}")
        time.sleep(0.1)
    raise AssertionError(f"{what}: not within {timeout_s} s")


def flying(csv_path: Path, altitude_m: float = 1.0):
    """True once the recording shows the vehicle armed above ``altitude_m``."""
    if not csv_path.exists():
        return False
    try:
        table = load_table(csv_path)
    except ValueError:  # created, header not flushed yet
        return False
    if table["time_s"].size == 0:
        return False
    return bool(np.any((table["armed"] == 1) & (-table["truth_z_m"] > altitude_m)))


def assert_recording_readable(out: Path, rows_at_least: int = 1) -> dict:
    table = load_table(out / "flight.csv")
    assert list(table) == list(COLUMNS)
    assert table["time_s"].size >= rows_at_least
    tool = Path(sys.executable).parent / "mavlogdump.py"
    if tool.exists():
        dump = subprocess.run([sys.executable, str(tool), "--types", "HEARTBEAT", str(out / "flight.tlog")],
                              capture_output=True, text=True, env={**os.environ, "MAVLINK20": "1"}, timeout=60)
        assert dump.returncode == 0, dump.stderr
        if rows_at_least > 1:
            assert "HEARTBEAT" in dump.stdout
    return table


# ---------------------------------------------------------------------------------- bad input
@pytest.mark.parametrize("argv, expected", [
    (["fly", "--omega", "3"], "not flyable"),
    (["fly", "--omega", "0"], "omega"),
    (["fly", "--a2", "1.4"], "dips"),
    (["fly", "--item", "standard"], "horizontal"),
    (["fly", "--plane", "horizontal", "--item", "standard", "--a1", "1", "--a2", "2"], "A2 <= A1"),
    (["fly", "--loops", "0"], "loops"),
    (["fly", "--ramp", "-1"], "ramp"),
    (["fly", "--centre", "0,0,0.3"], "dips"),
    (["fly", "--centre", "500,0,1.5"], "geofence"),
    (["fly", "--connect", "udpin:127.0.0.1:notaport"], "bad endpoint"),
])
def test_infeasible_or_bad_mission_options_are_refused_before_sending(argv, expected, tmp_path, capsys):
    vehicle = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    vehicle.bind(("127.0.0.1", 0))
    vehicle.setblocking(False)
    try:
        if "--connect" not in argv:
            argv = argv + ["--connect", f"udpout:127.0.0.1:{vehicle.getsockname()[1]}"]
        status = cli.main(argv + ["--out", str(tmp_path / "out"), "--no-progress"])
        err = capsys.readouterr().err
        assert status == cli.EXIT_USAGE
        assert expected in err and "error" in err
        with pytest.raises(BlockingIOError):
            vehicle.recv(100)  # nothing was sent
        assert not (tmp_path / "out").exists()
    finally:
        vehicle.close()


@pytest.mark.parametrize("argv, expected", [
    (["fly", "--omegaa", "1"], "unrecognized arguments"),
    (["fly", "--plane", "diagonal"], "invalid choice"),
    (["fly", "--centre", "1,2"], "NORTH,EAST,ALTITUDE"),
    (["fly", "--param", "MPC_TKO_SPEED"], "NAME=VALUE"),
    (["fly", "--omega", "nan"], "finite"),
    (["paper", "--jobs", "-1"], "must be >= 0"),
])
def test_unknown_options_are_usage_errors(argv, expected, capsys):
    with pytest.raises(SystemExit) as info:
        cli.main(argv)
    assert info.value.code == cli.EXIT_USAGE
    assert expected in capsys.readouterr().err


@pytest.mark.parametrize("option, measured_only, two_programs", [
    ((), False, False), (("--measured-only",), True, False), (("--two-programs",), False, True)])
def test_paper_flies_whole_missions_in_one_process_unless_told(tmp_path, monkeypatch, option, measured_only,
                                                                two_programs):
    import gcs.paper

    seen = []

    def capture(out, config, **kw):
        seen.append(config)
        raise ValueError("captured")

    monkeypatch.setattr(gcs.paper, "run_paper", capture)
    assert cli.main(["paper", "--out", str(tmp_path), *option]) == cli.EXIT_USAGE
    assert seen[0].stop_after_window is measured_only
    assert seen[0].two_programs is two_programs


def test_paper_refuses_unknown_conditions_and_controllers(tmp_path, capsys):
    assert cli.main(["paper", "--conditions", "nominal,cond9", "--out", str(tmp_path)]) == cli.EXIT_USAGE
    assert "cond9" in capsys.readouterr().err
    assert cli.main(["paper", "--controllers", "pid", "--out", str(tmp_path)]) == cli.EXIT_USAGE
    assert "pid" in capsys.readouterr().err
    assert cli.main(["paper", "--omega", "3", "--out", str(tmp_path)]) == cli.EXIT_USAGE
    assert "not flyable" in capsys.readouterr().err
    assert cli.main(["paper", "--settings", "authors,lab", "--out", str(tmp_path)]) == cli.EXIT_USAGE
    assert "unknown setting(s) lab; known: authors, realistic" in capsys.readouterr().err
    assert not list(tmp_path.iterdir())


def test_mission_option_errors_name_the_option():
    with pytest.raises(MissionOptionError, match="unknown figure-8 option.*omegaa"):
        figure8_spec(omegaa=1.0)
    with pytest.raises(MissionOptionError, match="plane"):
        figure8_spec(plane="diagonal")
    with pytest.raises(MissionOptionError, match="thrust"):
        check_mission(figure8_items(omega_rad_s=3.0))
    check_mission(figure8_items())


def test_dry_run_prints_the_mission(capsys):
    assert cli.main(["fly", "--dry-run"]) == cli.EXIT_OK
    out = capsys.readouterr().out
    assert "MAV_CMD_NAV_TAKEOFF" in out and "MMC_FIGURE8" in out and "MAV_CMD_NAV_LAND" in out


def test_fly_lengthens_the_default_ramp_to_what_the_check_accepts(capsys):
    # At 1 rad/s a one-period ramp needs twice the servo slew of the loop (issue 15's example):
    # without --ramp the command takes the fewest whole periods that pass (three here), and says so.
    assert cli.main(["fly", "--omega", "1.0", "--dry-run"]) == cli.EXIT_OK
    out = capsys.readouterr().out
    assert "3 periods" in out
    ramp = float(re.search(r"MMC_FIGURE8 .* z (\S+)", out).group(1))
    assert ramp == pytest.approx(3 * 2 * math.pi, abs=1e-3)
    assert cli.main(["fly", "--dry-run"]) == cli.EXIT_OK  # the paper's omega keeps its one-period ramp
    assert "periods" not in capsys.readouterr().out
    # an explicit ramp is the user's: refused as it is, with the limit and the largest omega
    assert cli.main(["fly", "--omega", "1.0", "--ramp", str(2 * math.pi), "--dry-run"]) == cli.EXIT_USAGE
    assert re.search(r"mass slew.*largest omega that passes is 0\.\d+ rad/s", capsys.readouterr().err)
    assert cli.main(["fly", "--omega", "1.3", "--dry-run"]) == cli.EXIT_USAGE
    assert "no ramp of 1 to 6 periods passes" in capsys.readouterr().err


def test_help_explains_both_commands(capsys):
    with pytest.raises(SystemExit):
        cli.main(["--help"])
    text = capsys.readouterr().out
    assert "paper" in text and "fly" in text and "exit statuses" in text
    with pytest.raises(SystemExit):
        cli.main(["fly", "--help"])
    assert "mmc-sitl" in capsys.readouterr().out


# ---------------------------------------------------------------------------------- faults
def test_unreachable_sitl(tmp_path, capsys):
    out = tmp_path / "out"
    started = time.monotonic()
    status = cli.main(["fly", "--connect", f"udpin:127.0.0.1:{free_udp_port()}", "--connect-timeout", "1",
                       "--out", str(out), "--no-progress"])
    err = capsys.readouterr().err
    assert status == cli.EXIT_VEHICLE
    assert "no autopilot HEARTBEAT" in err and "mmc-sitl" in err
    assert time.monotonic() - started < 10.0
    assert_recording_readable(out, rows_at_least=0)


@pytest.mark.parametrize("no_progress", [False, True], ids=["bar", "--no-progress"])
def test_on_a_terminal_the_bar_shows_while_connecting_and_gives_way_to_the_error(tmp_path, no_progress):
    args = ["fly", "--connect", f"udpin:127.0.0.1:{free_udp_port()}", "--connect-timeout", "1",
            "--out", str(tmp_path / "out")] + (["--no-progress"] if no_progress else [])
    with gcs_on_terminal(args) as (proc, screen):
        status = proc.wait(timeout=30)
    lines = screen_lines(screen())
    assert status == cli.EXIT_VEHICLE, lines
    assert [line for line in lines if line.startswith("mmc-gcs: error: no autopilot HEARTBEAT")], lines
    bars = [line for line in lines if "%|" in line]
    if no_progress:
        assert bars == []
    else:
        assert bars and all(line.startswith("fly:   0%|") for line in bars) and bars[-1].endswith("connecting")


def test_off_a_terminal_no_bar_is_written(tmp_path):
    with gcs_process(["fly", "--connect", f"udpin:127.0.0.1:{free_udp_port()}", "--connect-timeout", "1",
                      "--out", str(tmp_path / "out")], tmp_path / "gcs.log") as proc:
        status = proc.wait(timeout=30)
    log = (tmp_path / "gcs.log").read_text()
    assert status == cli.EXIT_VEHICLE and "no autopilot HEARTBEAT" in log
    assert "%|" not in log and "\r" not in log


def test_unwritable_output_folder(tmp_path, capsys):
    blocker = tmp_path / "a-file"
    blocker.write_text("not a folder")
    status = cli.main(["fly", "--out", str(blocker / "out"), "--connect", f"udpin:127.0.0.1:{free_udp_port()}",
                       "--connect-timeout", "1", "--no-progress"])
    err = capsys.readouterr().err
    assert status == cli.EXIT_OUTPUT
    assert "cannot create output folder" in err and "nothing was sent" in err
    status = cli.main(["paper", "--out", str(blocker / "paper"), "--no-progress"])
    assert status == cli.EXIT_OUTPUT
    assert "cannot write the results" in capsys.readouterr().err


def test_sitl_killed_mid_flight(tmp_path):
    out = tmp_path / "out"
    port = free_udp_port()
    with gcs_process(["fly", "--connect", f"udpin:127.0.0.1:{port}", "--out", str(out), "--link-timeout", "2",
                      "--no-progress"], tmp_path / "gcs.log") as proc:
        with external_sitl(tmp_path, port) as sitl:
            wait_for(lambda: flying(out / "flight.csv"), 60.0, "take-off", proc)
            sitl.kill()
            killed_at = time.monotonic()
            status = proc.wait(timeout=30)
        log = (tmp_path / "gcs.log").read_text()
    assert status == cli.EXIT_VEHICLE, log
    assert time.monotonic() - killed_at < 15.0
    assert "flight failed" in log and "no message from the vehicle" in log and str(out / "flight.csv") in log
    table = assert_recording_readable(out, rows_at_least=100)
    assert np.nanmax(-table["truth_z_m"]) > 1.0


def _limit_file_size() -> None:
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    resource.setrlimit(resource.RLIMIT_FSIZE, (300_000, 300_000))


def test_disk_full_mid_flight(tmp_path):
    out = tmp_path / "out"
    port = free_udp_port()
    with gcs_process(["fly", "--connect", f"udpin:127.0.0.1:{port}", "--out", str(out), "--no-progress"],
                     tmp_path / "gcs.log", preexec_fn=_limit_file_size) as proc:
        with external_sitl(tmp_path, port):
            status = wait_for(lambda: proc.poll(), 90.0, "the ground station to stop")
        log = (tmp_path / "gcs.log").read_text()
    assert status == cli.EXIT_OUTPUT, log
    assert "File too large" in log and "cannot write" in log
    table = assert_recording_readable(out, rows_at_least=100)
    assert np.any(table["armed"] == 1), "the recording stopped before the flight"


def test_the_paper_speed_line_gives_the_flights_and_the_start_ups():
    speeds = [("a", 1.2, 24.0), ("b", 1.4, 30.0), ("c", math.nan, math.nan), ("d", 1.3, 27.0)]
    assert cli._speed_line(speeds, 2) == ("flights (arm command to the end): 24.0-30.0x real time, median 27.0x, "
                                          "2 at a time; start-up (SITL launch to link up) 1.20-1.40 s")
    assert cli._speed_line([("c", math.nan, math.nan)], 2) == ""


# ---------------------------------------------------------------------------------- end to end
def test_fly_records_the_paper_figure8_and_lands_at_its_start(tmp_path):
    out = tmp_path / "fly"
    port = free_udp_port()
    with gcs_process(["fly", "--connect", f"udpin:127.0.0.1:{port}", "--out", str(out), "--param",
                      "MPC_TKO_SPEED=1.5", "--param", "MPC_LAND_SPEED=1.0"], tmp_path / "gcs.log") as proc:
        with external_sitl(tmp_path, port):
            status = wait_for(lambda: proc.poll() is not None, 120.0, "the flight") and proc.returncode
        log = (tmp_path / "gcs.log").read_text()
    assert status == cli.EXIT_OK, log
    assert "RMS error" in log and f"results: {out}" in log
    speed = re.search(r"the flight \(arm to disarm\): ([\d.]+) s of vehicle time in ([\d.]+) s wall, ([\d.]+)x real "
                      r"time; before it \(connect, parameters, upload, estimator\) ([\d.]+) s", log)
    assert speed, log
    flight_s, wall_s, speedup = float(speed[1]), float(speed[2]), float(speed[3])
    assert 40.0 < flight_s < 120.0 and wall_s > 0.0 and speedup == pytest.approx(flight_s / wall_s, rel=0.02)
    for name in ("flight.tlog", "flight.csv", "fig5_states.png", "fig6_trajectory.png", "fig7_mass.png",
                 "report.md", "summary.json", "metrics.json", "comparison.md"):
        assert (out / name).stat().st_size > 0, name
    summary = json.loads((out / "summary.json").read_text())
    validate_summary(summary)
    metrics = json.loads((out / "metrics.json").read_text())
    table = assert_recording_readable(out, rows_at_least=2000)
    again = compute_metrics(table, t_start=metrics["t_start_s"], t_end=metrics["t_end_s"])
    assert again.pos_rms_m == pytest.approx(metrics["pos_rms_m"])
    assert again.pos_rms_m <= 0.02 and again.window_s > 15.0
    pos = np.column_stack([table["truth_x_m"], table["truth_y_m"], table["truth_z_m"]])
    pos = pos[np.all(np.isfinite(pos), axis=1)]
    assert np.linalg.norm(pos[-1, :2] - pos[0, :2]) < 2.0
    assert abs(pos[-1, 2] - pos[0, 2]) < 0.1
    assert table["armed"][-1] == 0


def test_fly_on_a_terminal_draws_the_bar_to_the_end(tmp_path):
    out = tmp_path / "fly"
    port = free_udp_port()
    with gcs_on_terminal(["fly", "--connect", f"udpin:127.0.0.1:{port}", "--out", str(out)]) as (proc, screen):
        with external_sitl(tmp_path, port):
            status = wait_for(lambda: proc.poll() is not None, 120.0, "the flight") and proc.returncode
    lines = screen_lines(screen())
    assert status == cli.EXIT_OK, lines
    bars = [line for line in lines if line.startswith("fly: ") and "%|" in line]
    assert any(line.endswith("flying the figure-8") for line in bars), bars
    assert re.fullmatch(r"fly: 100%\|.*\| ([\d.]+)/\1 s \[\d\d:\d\d<00:00, +[\d.]+s/s\], ok at t = [\d.]+ s",
                        bars[-1]), bars[-1]
    assert [line for line in lines if line.startswith("figure-8 flown")], lines  # on a line of its own
    assert f"results: {out}" in lines


def idle_on_the_ground(port: int, vehicle_s: float, timeout_s: float) -> float:
    """Listen to a SITL's API link (bound on ``port``) until its vehicle time reaches ``vehicle_s``; return it.

    Nothing is sent: the vehicle waits on the ground, disarmed, as after ``mmc-sitl &``.
    """
    from pymavlink import mavutil

    link = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=250)
    try:
        end = time.monotonic() + timeout_s  # a guard against a stalled SITL only
        while time.monotonic() < end:
            msg = link.recv_match(type="ATTITUDE", blocking=True, timeout=1.0)
            if msg is not None and msg.time_boot_ms * 1e-3 >= vehicle_s:
                return msg.time_boot_ms * 1e-3
        raise AssertionError(f"the SITL did not reach {vehicle_s} s of vehicle time within {timeout_s} s")
    finally:
        link.close()


def test_quick_start_after_a_long_wait_on_the_ground(tmp_path):
    """Issue 20: ``mmc-sitl`` with the default gps sensors, 600 s on the ground, then ``mmc-gcs fly``.

    The paper figure-8 (planned in the local frame, 1.5 m above the ground) is accepted and
    flown at its height: home is set at arming, and the height held at the ground's while
    the vehicle waited (the barometer is the height reference, not the wandering GNSS).
    With GNSS as the height reference this seed's upload was refused ("item 1: -0.06 m above
    home, below the lowest altitude 0.2 m").
    """
    out = tmp_path / "fly"
    port = free_udp_port()
    with external_sitl(tmp_path, port, "--sensors", "gps", "--seed", "3", duration_s=1000.0):
        waited_s = idle_on_the_ground(port, 600.0, timeout_s=600.0)
        with gcs_process(["fly", "--connect", f"udpin:127.0.0.1:{port}", "--out", str(out), "--param",
                          "MPC_TKO_SPEED=1.5", "--param", "MPC_LAND_SPEED=1.0", "--no-progress"],
                         tmp_path / "gcs.log") as proc:
            status = wait_for(lambda: proc.poll() is not None, 300.0, "the flight") and proc.returncode
        log = (tmp_path / "gcs.log").read_text()
    assert status == cli.EXIT_OK, log
    assert "RMS error" in log and "below the lowest altitude" not in log
    table = assert_recording_readable(out, rows_at_least=2000)
    assert table["time_s"][0] >= waited_s - 1.0
    metrics = json.loads((out / "metrics.json").read_text())
    t = table["time_s"]
    window = ((t >= metrics["t_start_s"]) & (t <= metrics["t_end_s"]) & np.isfinite(table["truth_z_m"])
              & np.isfinite(table["ref_z_m"]))
    armed = (table["armed"] == 1) & np.isfinite(table["truth_z_m"]) & np.isfinite(table["est_z_m"])
    ground, home = table["truth_z_m"][armed][0], table["est_z_m"][armed][0]  # at arming: the true ground, home
    # the true height above the take-off point against the reference's height above home
    vertical = (ground - table["truth_z_m"][window]) - (home - table["ref_z_m"][window])
    assert window.sum() > 500
    rms = float(np.sqrt(np.mean(vertical**2)))
    heights = ground - table["truth_z_m"][window]
    assert rms < 0.35, f"true height off the figure-8's by {rms:.2f} m RMS"
    # the low point is 0.5 m above the take-off height: the barometer's drift since arming (about 0.2 m, 1 SD,
    # over the flight) may take some of that, never all of it (0 is the frame centre at rest on its gear)
    assert 0.05 < float(heights.min()) and float(heights.max()) < 2.8, (heights.min(), heights.max())
    assert table["armed"][-1] == 0


def test_paper_command_from_another_folder(tmp_path):
    """``mmc-gcs paper`` without --out writes ./results/paper of the working directory."""
    with gcs_process(["paper", "--settings", "realistic", "--conditions", "nominal", "--no-progress"], tmp_path / "gcs.log",
                     cwd=tmp_path) as proc:
        status = wait_for(lambda: proc.poll() is not None, 120.0, "the paper run") and proc.returncode
    log = (tmp_path / "gcs.log").read_text()
    out = tmp_path / "results" / "paper"
    assert status == cli.EXIT_OK, log
    assert f"results: {out}" in log
    summary = json.loads((out / "summary.json").read_text())
    validate_summary(summary)
    runs = {(r["condition"], r["controller"]): r for r in summary["runs"]}
    assert set(runs) == {("nominal", "lqr"), ("nominal", "paper")}
    assert runs[("nominal", "lqr")]["rmse_m"] <= 0.02
    assert runs[("nominal", "paper")]["rmse_m"] > runs[("nominal", "lqr")]["rmse_m"]
    assert {r["setting"] for r in summary["runs"]} == {"realistic"}
    for name in ("comparison.md", "comparison.csv", "report.md", "realistic-lqr-fig8_trajectories.png",
                 "realistic-nominal-fig9_mass.png", "realistic/nominal-lqr/fig5_states.png",
                 "realistic/nominal-paper/flight.tlog"):
        assert (out / name).stat().st_size > 0, name
    # the nominal runs' animations (issue 17), in the report
    from PIL import Image

    report = (out / "report.md").read_text()
    for controller in ("lqr", "paper"):
        gif = out / "realistic" / f"nominal-{controller}" / "animation.gif"
        with Image.open(gif) as image:
            assert image.format == "GIF" and image.n_frames >= 50 and image.size == (384, 288)
        assert f"(realistic/nominal-{controller}/animation.gif)" in report
        assert "animation.gif" in (out / "realistic" / f"nominal-{controller}" / "report.md").read_text()
