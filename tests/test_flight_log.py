"""The autopilot's ULog flight log: format, topics, rates, parameters, messages, SDLOG_* and crashes.

Every file is read back with pyulog (the reference reader) and with the ground station's
own reader (:mod:`gcs.ulog_reader`).
"""

from __future__ import annotations

import argparse
import io
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

pyulog = pytest.importorskip("pyulog")

from support.processes import kill_groups  # noqa: E402

from firmware_py.autopilot_main import add_software_options, build_software  # noqa: E402
from firmware_py.interface.airframe import reference_airframe  # noqa: E402
from firmware_py.interface.ulog import Batch, Topic, UlogError, UlogWriter  # noqa: E402
from firmware_py.interface.ulog_topics import PROFILE_DEFAULT, PROFILE_ESTIMATOR, PROFILE_GROUNDTRUTH, TOPICS, topics_for  # noqa: E402,E501
from firmware_py.logger import FlightLogger  # noqa: E402
from gcs.sitl_process import free_instance

ROOT = Path(__file__).resolve().parent.parent
PY = sys.executable


def _field_names(topic: Topic) -> list[str]:
    """pyulog's names of a topic's fields (arrays as name[i])."""
    names = []
    for type_name, field in topic.fields:
        count = int(type_name.split("[")[1][:-1]) if "[" in type_name and not type_name.startswith("char") else 1
        names += [field] if count == 1 and "[" not in type_name else [f"{field}[{i}]" for i in range(count)]
    return names


class _SetParam:
    """A link service that sets a parameter once, at a vehicle time."""

    def __init__(self, t_s: float, name: str, value: float) -> None:
        self.t_us, self.name, self.value, self.done = int(t_s * 1e6), name, value, False

    def __call__(self, software, frame, command) -> None:
        if not self.done and frame.time_us >= self.t_us:
            self.done = True
            software.autopilot.params.set(self.name, self.value)


def _fly(log_dir: Path, hover_s: float = 2.0, params: dict | None = None, services=()) -> tuple:
    from sitl.vehicle_main import InProcessPeer, build_parser, build_vehicle

    sim, scale = build_vehicle(build_parser().parse_args(["--sensors", "gps"]))
    p = argparse.ArgumentParser()
    add_software_options(p)
    args = p.parse_args(["--script", "takeoff-hover-land", "--script-hover", repr(hover_s), "--no-gcs",
                         "--log-dir", str(log_dir)])
    software = build_software(args, reference_airframe(), sim.home)
    for name, value in (params or {}).items():
        software.autopilot.params.set(name, value)
    software.services[:0] = list(services)
    logger = next(s for s in software.services if isinstance(s, FlightLogger))
    result = sim.run(InProcessPeer(software, scale, sim.home), hover_s + 40.0, 0.0)
    software.close()
    assert result.ended_by == "autopilot"
    return software, logger


@pytest.fixture(scope="module")
def flown(tmp_path_factory):
    log_dir = tmp_path_factory.mktemp("logs")
    software, logger = _fly(log_dir, params={"MPC_XY_CRUISE": 1.5},
                            services=[_SetParam(5.0, "MPC_LAND_SPEED", 0.4)])
    files = sorted(log_dir.glob("*.ulg"))
    return software, logger, files


# ---------------------------------------------------------------------------------- format
def test_topic_formats_follow_the_spec():
    t = Topic("demo", (("float[3]", "xyz"), ("uint8_t", "state"), ("char[4]", "tag")))
    assert t.format_text == "demo:uint64_t timestamp;float[3] xyz;uint8_t state;char[4] tag;"
    t.bind(7)
    msg = t.pack(123, 1.0, 2.0, 3.0, 9, b"ab")
    assert msg[:5] == bytes((len(msg) - 3) .to_bytes(2, "little")) + b"D" + (7).to_bytes(2, "little")
    assert len(msg) == 3 + 2 + 8 + 12 + 1 + 4
    u = Topic("u", (("float", "a"),))
    u.bind(8)
    assert Batch([t, u]).pack(*t.header, 123, 1.0, 2.0, 3.0, 9, b"ab", *u.header, 5, 0.5) == msg + u.pack(5, 0.5)
    for bad in ((("float", "x y"),), (("float32", "x"),), (("float", "x"), ("float", "x"))):
        with pytest.raises(UlogError):
            Topic("bad", bad)


def test_a_written_file_reads_back_with_pyulog(tmp_path):
    topic = Topic("thing", (("float[2]", "v"), ("int32_t", "n")))
    buf = io.BytesIO()
    w = UlogWriter(buf)
    w.start(1_000_000, [("sys_name", "test", "char[]"), ("count", 3, "int32_t")], [topic],
            [("P_INT", 4, True, 2), ("P_FLT", 0.25, False, 0.5)])
    w.add_topic(topic)
    w.write(b"".join(topic.pack(1_000_000 + 10_000 * k, k, -k, k) for k in range(10)))
    w.log(4, 1_050_000, "a warning")
    w.parameter_changed("P_INT", 5, True)
    w.sync()
    path = tmp_path / "x.ulg"
    path.write_bytes(buf.getvalue())
    u = pyulog.ULog(str(path))
    assert u.start_timestamp == 1_000_000
    assert u.msg_info_dict["sys_name"] == "test" and u.msg_info_dict["count"] == 3
    assert u.initial_parameters == {"P_INT": 4, "P_FLT": 0.25}
    assert [(p[1], p[2]) for p in u.changed_parameters] == [("P_INT", 5)]
    d = u.get_dataset("thing").data
    assert list(d["v[1]"]) == [-k for k in range(10)] and list(d["n"]) == list(range(10))
    assert [(m.log_level_str(), m.timestamp, m.message) for m in u.logged_messages] == [("WARNING", 1_050_000, "a warning")]
    assert not u.file_corruption


# ---------------------------------------------------------------------------------- a flight
@pytest.mark.slow
def test_flight_log_round_trip(flown):
    software, logger, files = flown
    assert len(files) == 1 and logger.files == files
    u = pyulog.ULog(str(files[0]))
    assert not u.file_corruption
    names = {d.name for d in u.data_list}
    expected = {s.topic.name for s in topics_for(int(software.autopilot.params["SDLOG_PROFILE"]))}
    assert expected - names == {"battery_status"}  # the battery model is the ground-station service's
    for d in u.data_list:
        assert list(d.data) == _field_names(TOPICS[d.name].topic), d.name
        t = d.data["timestamp"]
        assert np.all(np.diff(t.astype(np.int64)) > 0), d.name
    # vehicle time: the log starts at arming (the script arms at ~2 s) and ends at disarming
    lpos = u.get_dataset("vehicle_local_position").data
    t = lpos["timestamp"].astype(np.int64)
    assert 1.5e6 < u.start_timestamp <= t[0] < 3e6
    msgs = [m.message for m in u.logged_messages]
    assert "armed" in msgs and any(m.startswith("disarmed") for m in msgs)
    # rates: fast at SDLOG_RATE, medium at a fifth, slow at a twenty-fifth (status also on change)
    rate = int(software.autopilot.params["SDLOG_RATE"])
    span = (t[-1] - t[0]) * 1e-6
    for name, expected_hz in (("vehicle_local_position", rate), ("sensor_combined", rate), ("moving_mass", rate),
                              ("vehicle_local_position_groundtruth", rate), ("lqr_error", rate / 5),
                              ("actuator_outputs", rate / 5), ("figure8_reference", rate / 5)):
        n = len(u.get_dataset(name).data["timestamp"])
        assert abs(n / span - expected_hz) < 0.05 * expected_hz + 0.5, (name, n / span)
    status = u.get_dataset("vehicle_status").data
    assert set(status["arming_state"]) == {1, 2} and 17 in set(status["nav_state"]) and 18 in set(status["nav_state"])
    # the values are the flight's: the script climbs 1 m from where it armed, truth close to the estimate
    assert 0.85 < lpos["z"][0] - lpos["z"].min() < 1.15
    truth = u.get_dataset("vehicle_local_position_groundtruth").data
    for axis in "xy":  # (the gps preset's altitude estimate carries the GNSS bias)
        assert abs(np.interp(t, truth["timestamp"].astype(np.int64), truth[axis]) - lpos[axis]).max() < 1.5  # GNSS-grade
    q = u.get_dataset("vehicle_attitude").data
    norm = sum(q[f"q[{i}]"].astype(float) ** 2 for i in range(4))
    assert np.allclose(norm, 1.0, atol=1e-5)
    innov = u.get_dataset("estimator_innovations").data
    assert np.isfinite(innov["gps_hpos[0]"]).any() and np.isfinite(innov["baro_vpos"]).any()
    assert np.all(np.isnan(innov["ev_hpos[0]"]))  # no motion capture in the gps preset


@pytest.mark.slow
def test_parameters_match_the_store_and_changes_are_logged(flown):
    software, _, files = flown
    u = pyulog.ULog(str(files[0]))
    store = software.autopilot.params
    initial = u.initial_parameters
    assert set(initial) == set(store.names())
    for name, d in store.defs.items():
        value = d.default if name == "MPC_LAND_SPEED" else store[name]  # the one changed in flight: as at arming
        assert initial[name] == (int(value) if d.kind == "int" else pytest.approx(value, rel=1e-6)), name
    assert initial["MPC_XY_CRUISE"] == pytest.approx(1.5)
    changed = [(p[1], p[2]) for p in u.changed_parameters]
    assert changed == [("MPC_LAND_SPEED", pytest.approx(0.4))]
    t_change = u.changed_parameters[0][0]
    assert 5.0e6 <= t_change < 5.0e6 + 2 * 1e6 / int(store["SDLOG_RATE"])


@pytest.mark.slow
def test_logging_parameters(tmp_path):
    _fly(tmp_path / "off", hover_s=0.5, params={"SDLOG_MODE": -1})
    assert not list((tmp_path / "off").glob("*.ulg"))
    _, logger = _fly(tmp_path / "boot", hover_s=0.5, params={"SDLOG_MODE": 2, "SDLOG_RATE": 10,
                                                             "SDLOG_PROFILE": PROFILE_DEFAULT})
    assert len(logger.files) == 1
    u = pyulog.ULog(str(logger.files[0]))
    assert u.start_timestamp < 0.5e6  # from boot, before arming
    names = {d.name for d in u.data_list}
    assert not names & {"vehicle_local_position_groundtruth", "estimator_innovations"}
    t = u.get_dataset("vehicle_local_position").data["timestamp"].astype(np.int64)
    assert np.median(np.diff(t)) == pytest.approx(100_000, abs=4_000)  # 10 Hz
    # two arming cycles in one run (mode 0): two files
    from firmware_py.autopilot import Autopilot

    ap = Autopilot()
    ap.params.set("SDLOG_PROFILE", PROFILE_ESTIMATOR | PROFILE_GROUNDTRUTH | PROFILE_DEFAULT)
    logger = FlightLogger(tmp_path / "two", ap)
    _ground_loop(ap, logger, {100: "arm", 250: "disarm", 400: "arm", 550: "disarm"}, 700)
    assert len(logger.files) == 2
    spans = []
    for f in logger.files:
        t = pyulog.ULog(str(f)).get_dataset("vehicle_local_position").data["timestamp"].astype(np.int64)
        spans.append((t[0], t[-1]))
    assert 0.38e6 < spans[0][0] < 0.45e6 and 0.98e6 < spans[0][1] <= 1.0e6
    assert 1.58e6 < spans[1][0] < 1.65e6 and spans[1][1] <= 2.2e6


def _ground_loop(ap, logger, actions: dict, frames: int) -> None:
    """Frames of a vehicle resting on the ground through ``ap`` and ``logger``; ``actions`` by frame number."""
    from firmware_py.interface.messages import ActuatorCommand
    from sitl.plant import Plant
    from sitl.sensors import SensorSuite

    plant, sensors = Plant(), SensorSuite("gps")
    software = type("Software", (), {"truth": None, "services": []})()
    for k in range(frames):
        action = actions.get(k)
        if action == "arm":
            assert ap.commander.arm(force=True)
        elif action == "disarm":
            ap.commander.disarm(force=True)
        frame = sensors.sample(plant.truth)
        command = ap.step(frame)
        logger(software, frame, command)
        plant.step(command if command.armed else ActuatorCommand(), 0.004)
    logger.close()


def test_an_unwritable_log_dir_is_reported_and_the_flight_goes_on(tmp_path, caplog):
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    from firmware_py.autopilot import Autopilot

    ap = Autopilot()
    logger = FlightLogger(blocker / "logs", ap)
    _ground_loop(ap, logger, {0: "arm"}, 30)
    assert not logger.files and "logging is off" in caplog.text
    assert ap.commander.armed and ap.frames == 30


# ---------------------------------------------------------------------------------- a killed autopilot
@pytest.mark.process
def test_a_killed_autopilot_leaves_a_readable_log(tmp_path):
    from gcs.ulog_reader import read_ulog

    n = free_instance()
    logs = tmp_path / "logs"
    common = ["-i", str(n), "--peer-timeout", "5"]
    procs = []
    try:
        procs.append(subprocess.Popen([PY, "-m", "sitl.vehicle_main", "--sensors", "gps", "--speedup", "2", *common],
                                      cwd=ROOT, start_new_session=True, stderr=subprocess.DEVNULL))
        pilot = subprocess.Popen([PY, "-m", "firmware_py.autopilot_main", "--script", "takeoff-hover-land",
                                  "--script-hover", "60", "--log-dir", str(logs), *common],
                                 cwd=ROOT, start_new_session=True, stderr=subprocess.DEVNULL)
        procs.append(pilot)
        deadline = time.monotonic() + 60
        while True:  # until the log holds about 3 s of flight (wall-clock guard)
            files = list(logs.glob("*.ulg"))
            if files and files[0].stat().st_size > 60_000:
                break
            assert time.monotonic() < deadline and pilot.poll() is None, "no flight log grew"
            time.sleep(0.05)
        os.kill(pilot.pid, signal.SIGKILL)
        pilot.wait(5)
    finally:
        kill_groups(procs)
    path = files[0]
    u = pyulog.ULog(str(path))
    t = u.get_dataset("vehicle_local_position").data["timestamp"]
    assert (int(t[-1]) - int(t[0])) > 1.5e6
    assert "battery_status" in {d.name for d in u.data_list}  # with the ground-station service
    log = read_ulog(path)
    assert len(log.topic("vehicle_local_position")["timestamp"]) == len(t)
    # cut it mid-message, as a power cut would: both readers still open it
    data = path.read_bytes()
    cut = tmp_path / "cut.ulg"
    cut.write_bytes(data[:len(data) - 7])
    assert pyulog.ULog(str(cut)).get_dataset("vehicle_local_position")
    assert read_ulog(cut).topic("vehicle_local_position")["timestamp"].size >= len(t) - 2


def test_docs_describe_every_topic_and_field():
    text = (ROOT / "docs" / "logs.md").read_text(encoding="utf-8")
    for name, spec in TOPICS.items():
        assert f"`{name}`" in text, name
        for type_name, field in spec.topic.fields:
            assert f"{type_name} {field}" in text, (name, field)
    for name in ("SDLOG_MODE", "SDLOG_PROFILE", "SDLOG_RATE"):
        assert name in text
