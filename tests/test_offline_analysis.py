"""``mmc-gcs plot`` and ``mmc-gcs animate`` on recorded flights (.tlog, .ulg, CSV), and the recorder's flight.ulg.

One in-process flight's autopilot log is replayed as MAVLink telemetry into the ground
station's recorder, which writes flight.tlog, flight.csv and flight.ulg from it.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

pyulog = pytest.importorskip("pyulog")

from pymavlink.dialects.v20 import common as mavlink2  # noqa: E402

from gcs.cli import main  # noqa: E402
from gcs.flight_data import FlightDataError, load_flight  # noqa: E402
from gcs.recorder import Recorder  # noqa: E402
from gcs.ulog_reader import read_ulog  # noqa: E402

from firmware_py.interface.geodesy import Home, ned_to_geodetic  # noqa: E402

pytestmark = pytest.mark.slow


def _telemetry(ulog_path):
    """The autopilot log's samples as the MAVLink messages a SITL streams, in time order."""
    u = read_ulog(ulog_path)
    home = Home()
    out = []
    lp, att = u.topic("vehicle_local_position"), u.topic("vehicle_attitude")
    sp, mm, rs = u.topic("trajectory_setpoint"), u.topic("moving_mass"), u.topic("rotor_speed")
    gt, gq = u.topic("vehicle_local_position_groundtruth"), u.topic("vehicle_attitude_groundtruth")
    st = u.topic("vehicle_status")
    for i, t in enumerate(lp["timestamp"]):
        ms = int(t // 1000)
        out.append((t, mavlink2.MAVLink_local_position_ned_message(ms, *(float(lp[k][i]) for k in
                                                                          ("x", "y", "z", "vx", "vy", "vz")))))
        q = [float(att[f"q[{j}]"][i]) for j in range(4)]
        roll = math.atan2(2 * (q[0] * q[1] + q[2] * q[3]), 1 - 2 * (q[1] ** 2 + q[2] ** 2))
        pitch = math.asin(max(-1, min(1, 2 * (q[0] * q[2] - q[3] * q[1]))))
        yaw = math.atan2(2 * (q[0] * q[3] + q[1] * q[2]), 1 - 2 * (q[2] ** 2 + q[3] ** 2))
        out.append((t, mavlink2.MAVLink_attitude_message(ms, roll, pitch, yaw, 0.0, 0.0, 0.0)))
        out.append((t, mavlink2.MAVLink_position_target_local_ned_message(
            ms, 1, 0, *(float(sp[f"position[{j}]"][i]) for j in range(3)), 0, 0, 0, 0, 0, 0, 0, 0)))
        act = [float(rs["omega1_cmd_rad_s"][i]), float(rs["omega2_cmd_rad_s"][i]), float(mm["chi_cmd_m"][i]),
               float(mm["upsilon_cmd_m"][i]), float(rs["omega1_rad_s"][i]), float(rs["omega2_rad_s"][i]),
               float(mm["chi_m"][i]), float(mm["upsilon_m"][i])] + [0.0] * 24
        out.append((t, mavlink2.MAVLink_actuator_output_status_message(int(t), 0, act)))
        lat, lon, alt = ned_to_geodetic(home, *(float(gt[k][i]) for k in "xyz"))
        out.append((t, mavlink2.MAVLink_hil_state_quaternion_message(
            int(t), [float(gq[f"q[{j}]"][i]) for j in range(4)], 0, 0, 0, int(lat * 1e7), int(lon * 1e7),
            int(alt * 1e3), *(int(float(gt[k][i]) * 100) for k in ("vx", "vy", "vz")), 0, 0, 0, 0, 0)))
    for i, t in enumerate(st["timestamp"]):
        armed = 128 if st["arming_state"][i] == 2 else 0
        out.append((t, mavlink2.MAVLink_heartbeat_message(21, 0, armed | 1, 4 << 16, 4, 3)))
    out.sort(key=lambda m: m[0])
    return [m for _, m in out]


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    from test_flight_log import _fly

    logs = tmp_path_factory.mktemp("logs")
    _, logger = _fly(logs, hover_s=3.0)
    run = tmp_path_factory.mktemp("run")
    mav = mavlink2.MAVLink(None, 1, 1)
    with Recorder(run, rate_hz=50.0) as rec:
        for msg in _telemetry(logger.files[0]):
            msg.pack(mav)
            rec.record(msg, timestamp_s=1.7e9)
    return logger.files[0], run


def test_the_recorder_writes_a_ulog_beside_the_tlog(recorded):
    autopilot_log, run = recorded
    u = pyulog.ULog(str(run / "flight.ulg"))
    assert not u.file_corruption
    names = {d.name for d in u.data_list}
    assert {"vehicle_local_position", "vehicle_attitude", "trajectory_setpoint", "moving_mass", "rotor_speed",
            "vehicle_local_position_groundtruth", "vehicle_status", "actuator_outputs"} <= names
    ours, theirs = u.get_dataset("moving_mass").data, pyulog.ULog(str(autopilot_log)).get_dataset("moving_mass").data
    assert np.allclose(ours["chi_m"], theirs["chi_m"], atol=1e-6)
    assert np.array_equal(ours["timestamp"], theirs["timestamp"])


@pytest.mark.parametrize("kind", ["tlog", "ulg", "csv", "autopilot"])
def test_plot_any_recorded_flight(recorded, kind, tmp_path):
    autopilot_log, run = recorded
    path = autopilot_log if kind == "autopilot" else run / f"flight.{kind}"
    data = load_flight(path)
    assert np.isfinite(data.table["truth_x_m"]).sum() > 100 and np.isfinite(data.table["ref_z_m"]).any()
    out = tmp_path / "plots"
    assert main(["plot", str(path), "--out", str(out)]) == 0
    for name in ("fig5_states.png", "fig6_trajectory.png", "fig7_mass.png", "fig8_trajectories.png",
                 "fig9_mass.png", "metrics.json"):
        assert (out / name).stat().st_size > 1000, name


def test_plot_and_animate_refuse_damaged_or_foreign_files(recorded, tmp_path, capsys):
    _, run = recorded
    foreign = tmp_path / "notes.txt"
    foreign.write_bytes(b"just some text, no flight\n" * 20)
    empty = tmp_path / "empty.ulg"
    empty.write_bytes(b"")
    header_only = tmp_path / "header.ulg"
    header_only.write_bytes(run.joinpath("flight.ulg").read_bytes()[:20])
    for bad in (foreign, empty, header_only, tmp_path / "missing.tlog"):
        with pytest.raises(FlightDataError):
            load_flight(bad)
        assert main(["plot", str(bad), "--out", str(tmp_path / "p")]) == 1
        assert main(["animate", str(bad), "--out", str(tmp_path / "a.gif")]) == 1
        assert "mmc-gcs: error:" in capsys.readouterr().err
    # a log cut mid-message still opens, and says so
    data = run.joinpath("flight.ulg").read_bytes()
    cut = tmp_path / "cut.ulg"
    cut.write_bytes(data[:len(data) // 2 + 3])
    assert load_flight(cut).notes


def test_animation_of_a_short_flight(recorded, tmp_path):
    from PIL import Image

    _, run = recorded
    data = load_flight(run)
    out = tmp_path / "flight.gif"
    assert main(["animate", str(run), "--out", str(out), "--fps", "5", "--speedup", "2"]) == 0
    t = data.table["time_s"]
    expected = int(math.floor((t[-1] - t[0]) / (2 / 5))) + 1
    with Image.open(out) as im:
        assert im.n_frames == expected and im.size == (512, 384)
        assert im.info["duration"] == 200
    out3 = tmp_path / "flight3d.gif"
    assert main(["animate", str(run / "flight.tlog"), "--out", str(out3), "--view", "3d", "--t-start", "5",
                 "--t-end", "7"]) == 0
    with Image.open(out3) as im:
        assert im.n_frames == 21
    assert main(["animate", str(run), "--out", str(tmp_path / "x.avi")]) == 2


def test_animation_as_mp4(recorded, tmp_path):
    """MP4 through imageio-ffmpeg's ffmpeg (the ``video`` extra): the stream has the frames and size asked for."""
    imageio_ffmpeg = pytest.importorskip("imageio_ffmpeg")
    _, run = recorded
    out = tmp_path / "flight.mp4"
    assert main(["animate", str(run), "--out", str(out), "--fps", "5", "--t-start", "5", "--t-end", "7"]) == 0
    reader = imageio_ffmpeg.read_frames(str(out))
    meta = next(reader)
    frames = sum(1 for _ in reader)
    assert tuple(meta["size"]) == (512, 384) and meta["fps"] == pytest.approx(5.0)
    assert frames == 11
