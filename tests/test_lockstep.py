"""The two-process lockstep over loopback: bit-identity across modes, speed-ups, loss, pauses, kills and bad input.

Flights use the test-only stand-in autopilot on motion-capture sensors (fast and
deterministic); the real firmware_py stack is flown too when it can be built. Every
process is started in its own session and killed by pid at teardown. Runs are bounded
in vehicle time (``--duration``, ``--script-give-up``); every wait also has a wall-clock
guard (at most 30 s for a whole flight, a few seconds otherwise).
"""

from __future__ import annotations

import argparse
import json
import os
import random
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from support.processes import kill_groups
from support.codec import frames as _frames, pymavlink_pack as _pymavlink_pack
from pymavlink.dialects.v20 import common as mavlink2

from firmware_py.autopilot_main import add_software_options, build_software
from firmware_py.hil_link import FlightSoftware
from firmware_py.interface.airframe import reference_airframe
from firmware_py.interface.hil_codec import (
    ActuatorScale, command_message, frame_messages,
)
from firmware_py.interface.ids import (
    AUTOPILOT_COMPONENT, EXIT_PEER_TIMEOUT, VEHICLE_COMPONENT,
)
from firmware_py.interface.messages import ActuatorCommand
from sitl.inprocess import InProcessSim, QuantisedAutopilot
from sitl.vehicle_main import InProcessPeer, TrajectoryLog, build_parser, build_vehicle, read_trajectory

pytestmark = pytest.mark.process

ROOT = Path(__file__).resolve().parent.parent
PY = sys.executable
SEED = 7
SCALE = ActuatorScale.from_airframe(reference_airframe())
VEHICLE_ARGS = ["--sensors", "mocap", "--seed", str(SEED), "--duration", "40"]
SCRIPT_ARGS = ["--script", "takeoff-hover-land", "--script-hover", "1", "--script-give-up", "30"]
WALL_GUARD_S = 30.0


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _same_bits(a: np.ndarray, b: np.ndarray) -> bool:
    return a.shape == b.shape and np.array_equal(a.view(np.uint64), b.view(np.uint64))


class Processes:
    """Starts programs in their own sessions and kills them all by pid at the end."""

    def __init__(self, tmp: Path) -> None:
        self.tmp = tmp
        self.started: list[subprocess.Popen] = []

    def start(self, name: str, argv: list[str]) -> subprocess.Popen:
        err = open(self.tmp / f"{name}.err", "wb")
        try:
            p = subprocess.Popen([PY, *argv], cwd=ROOT, stdout=subprocess.DEVNULL, stderr=err,
                                 start_new_session=True)
        finally:
            err.close()
        self.started.append(p)
        return p

    def stderr(self, name: str) -> str:
        return (self.tmp / f"{name}.err").read_text(errors="replace")

    def wait_for_text(self, name: str, text: str, timeout_s: float = 10.0) -> None:
        deadline = time.monotonic() + timeout_s
        while text not in self.stderr(name):
            if time.monotonic() > deadline:
                raise AssertionError(f"{name} never logged {text!r}:\n{self.stderr(name)}")
            time.sleep(0.02)

    def kill_all(self) -> None:
        kill_groups(self.started)


@pytest.fixture
def procs(tmp_path):
    processes = Processes(tmp_path)
    try:
        yield processes
    finally:
        processes.kill_all()


@dataclass
class Flight:
    vehicle_status: int
    autopilot_status: int
    trajectory: np.ndarray
    vehicle: dict
    autopilot: dict


def fly(procs: Processes, name: str, vehicle_extra=(), autopilot_extra=(), during=None, speedup: float = 0.0,
        autopilot: str = "standin", vehicle_args=VEHICLE_ARGS, script=SCRIPT_ARGS, port: int | None = None) -> Flight:
    """A two-process flight; ``during(procs, vehicle, autopilot)`` runs once the lockstep has started."""
    port = port or _free_port()
    tmp = procs.tmp
    vehicle = procs.start(f"{name}-vehicle", [
        "-m", "sitl.vehicle_main", *vehicle_args, "--speedup", repr(speedup), "--port", str(port),
        "--log", str(tmp / f"{name}.traj"), "--stats-json", str(tmp / f"{name}-vehicle.json"), *vehicle_extra])
    pilot = procs.start(f"{name}-autopilot", [
        "-m", "firmware_py.autopilot_main", "--autopilot", autopilot, *script, "--vehicle-port", str(port),
        "--stats-json", str(tmp / f"{name}-autopilot.json"), *autopilot_extra])
    if during is not None:
        procs.wait_for_text(f"{name}-vehicle", "lockstep started", 20.0)
        during(procs, vehicle, pilot)
    vehicle.wait(WALL_GUARD_S)
    pilot.wait(5.0)
    return Flight(vehicle.returncode, pilot.returncode, read_trajectory(tmp / f"{name}.traj"),
                  json.loads((tmp / f"{name}-vehicle.json").read_text()),
                  json.loads((tmp / f"{name}-autopilot.json").read_text()))


@pytest.fixture(scope="module")
def baseline(tmp_path_factory):
    """The reference two-process take-off, hover and landing (speedup 0, no loss)."""
    processes = Processes(tmp_path_factory.mktemp("baseline"))
    try:
        yield fly(processes, "baseline")
    finally:
        processes.kill_all()


def _software(extra=()) -> FlightSoftware:
    parser = argparse.ArgumentParser()
    add_software_options(parser)
    args = parser.parse_args(["--autopilot", "standin", *SCRIPT_ARGS, *extra])
    return build_software(args, reference_airframe(), None)


# ---------------------------------------------------------------------------------- codec
# ---------------------------------------------------------------------------------- flights
def test_two_process_takeoff_hover_land(baseline):
    f = baseline
    assert (f.vehicle_status, f.autopilot_status) == (0, 0), (f.vehicle, f.autopilot)
    assert f.vehicle["ended_by"] == "autopilot" and "takeoff-hover-land complete" in f.vehicle["message"]
    traj = f.trajectory
    altitude = -traj[:, 3]
    assert len(traj) == f.vehicle["frames"] == f.autopilot["frames"]
    assert np.all(np.diff(traj[:, 0]) > 0.0039)  # one frame per 4 ms, none skipped or repeated
    assert altitude.max() > 0.9
    assert altitude[-1] < 0.2 and traj[-1, 22] == 0.0  # landed and disarmed
    assert f.vehicle["link"]["bad_input"] == 0 and f.autopilot["link"]["bad_input"] == 0


def test_inprocess_modes_match_two_process_bit_for_bit(baseline, tmp_path):
    sim, scale = build_vehicle(build_parser().parse_args(VEHICLE_ARGS))
    log = TrajectoryLog(tmp_path / "inproc.traj")
    result = sim.run(InProcessPeer(_software(), scale, sim.home), 40.0, 0.0, log)
    log.close()
    assert result.ended_by == "autopilot"
    assert _same_bits(read_trajectory(tmp_path / "inproc.traj"), baseline.trajectory)
    # sitl.inprocess.InProcessSim with the quantising wrapper gives the same frames (first 2 s).
    vehicle, _ = build_vehicle(build_parser().parse_args(VEHICLE_ARGS))
    sim2 = InProcessSim(vehicle.plant, vehicle.sensors, QuantisedAutopilot(_software(), scale))
    rows = []
    for _ in range(500):
        s = sim2.step()
        rows.append((s.truth.time_s, *s.truth.position_ned_m, *s.command.rotor_speed_rad_s))
    expected = baseline.trajectory[:500][:, [0, 1, 2, 3, 18, 19]]
    assert _same_bits(np.array(rows), expected)


def test_speedup_paces_and_keeps_the_trajectory(procs, baseline):
    fast = fly(procs, "speedup8", speedup=8.0)
    assert fast.vehicle_status == 0
    assert _same_bits(fast.trajectory, baseline.trajectory)
    assert fast.vehicle["wall_s"] >= fast.vehicle["sim_time_s"] / 8.0 - 0.05
    real = fly(procs, "speedup1", vehicle_extra=["--duration", "1.0"], speedup=1.0)
    assert real.vehicle_status == 0 and real.vehicle["ended_by"] == "duration"
    assert real.vehicle["wall_s"] >= 0.97
    assert _same_bits(real.trajectory, baseline.trajectory[:len(real.trajectory)])


def test_pausing_the_autopilot_within_the_timeout_changes_nothing(procs, baseline):
    def pause(_procs, _vehicle, pilot):
        time.sleep(0.4)
        os.kill(pilot.pid, signal.SIGSTOP)
        time.sleep(0.8)
        os.kill(pilot.pid, signal.SIGCONT)

    f = fly(procs, "pause", during=pause, speedup=4.0)
    assert (f.vehicle_status, f.autopilot_status) == (0, 0)
    assert f.vehicle["link"]["resent"] >= 20  # it kept re-sending while the autopilot was stopped
    assert _same_bits(f.trajectory, baseline.trajectory)


def test_ten_percent_loss_flies_identically(procs, baseline):
    loss = ["--test-drop-rate", "0.1", "--test-drop-seed", "5"]
    f = fly(procs, "loss", vehicle_extra=[*loss, "--resend-timeout", "0.002"], autopilot_extra=loss)
    assert (f.vehicle_status, f.autopilot_status) == (0, 0)
    drops_v, drops_a = f.vehicle["link"]["injected_drops"], f.autopilot["link"]["injected_drops"]
    frames = f.vehicle["frames"]
    assert 0.05 * frames < drops_v < 0.2 * frames and 0.05 * frames < drops_a < 0.2 * frames
    # Every lost frame was sent again (bar the three end-of-run notices, which are not).
    assert f.vehicle["link"]["resent"] + 3 >= drops_v
    assert f.autopilot["link"]["duplicates"] > 0  # lost answers: the frame came again, answered from the cache
    assert _same_bits(f.trajectory, baseline.trajectory)


def _bad_datagrams(system: int, component: int, msg) -> dict[str, list[bytes]]:
    """Bad input of every kind, built around ``msg`` (a message the receiver does take)."""
    rng = random.Random(11)
    good = _pymavlink_pack(system, component, [msg])
    attitude = mavlink2.MAVLink_attitude_message(0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    return {
        "malformed": [bytes(rng.randrange(256) for _ in range(rng.randrange(1, 200))) for _ in range(5)]
        + [good[: len(good) - k] for k in (1, 5, 20)],
        "unexpected_message": [_pymavlink_pack(system, component, [attitude])] * 4,
        "wrong_system": [_pymavlink_pack(system + 40, component, [msg]),
                         _pymavlink_pack(system, component + 1, [msg])],
        "not_mavlink2": [_pymavlink_pack(system, component, [msg], force_mavlink1=True)] * 2,
        "foreign_source": [good] * 3,
    }


def test_bad_input_is_ignored_and_counted(procs, baseline):
    vehicle_port, autopilot_port = _free_port(), _free_port()
    answer = command_message(ActuatorCommand((250.0, 250.0), (0.2, 0.2)), 8000, SCALE)
    sensor = frame_messages(_frames("mocap", 1)[0])[-1]
    to_vehicle = _bad_datagrams(1, AUTOPILOT_COMPONENT, answer)
    to_autopilot = _bad_datagrams(1, VEHICLE_COMPONENT, sensor)

    def inject(_procs, _vehicle, _pilot):
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            for kind in to_vehicle:
                for data in to_vehicle[kind]:
                    s.sendto(data, ("127.0.0.1", vehicle_port))
                for data in to_autopilot[kind]:
                    s.sendto(data, ("127.0.0.1", autopilot_port))

    f = fly(procs, "bad", autopilot_extra=["--bind-port", str(autopilot_port)], during=inject, port=vehicle_port)
    assert (f.vehicle_status, f.autopilot_status) == (0, 0)
    for kind, sent in to_vehicle.items():
        assert f.vehicle["link"][kind] == len(sent), kind
    for kind, sent in to_autopilot.items():
        assert f.autopilot["link"][kind] == len(sent), kind
    assert _same_bits(f.trajectory, baseline.trajectory)


@pytest.mark.parametrize("victim", ["autopilot", "vehicle"])
def test_killing_a_peer_is_reported_within_two_seconds(procs, victim):
    port = _free_port()
    vehicle = procs.start("kill-vehicle", ["-m", "sitl.vehicle_main", *VEHICLE_ARGS, "--speedup", "1",
                                           "--port", str(port)])
    pilot = procs.start("kill-autopilot", ["-m", "firmware_py.autopilot_main", "--autopilot", "standin",
                                           "--vehicle-port", str(port)])
    procs.wait_for_text("kill-vehicle", "lockstep started", 20.0)
    time.sleep(0.3)
    target, survivor = (pilot, vehicle) if victim == "autopilot" else (vehicle, pilot)
    os.killpg(target.pid, signal.SIGKILL)
    t_kill = time.monotonic()
    survivor.wait(5.0)
    assert survivor.returncode == EXIT_PEER_TIMEOUT
    assert time.monotonic() - t_kill <= 2.0
    if victim == "autopilot":
        err = procs.stderr("kill-vehicle")
        assert "ERROR" in err and "stopped answering" in err and "time_usec" in err
    else:
        err = procs.stderr("kill-autopilot")
        assert "ERROR" in err and "stopped sending" in err


# ---------------------------------------------------------------------------------- the real autopilot
def _real_autopilot_error() -> str | None:
    try:
        from firmware_py.autopilot import Autopilot

        Autopilot()
    except Exception as exc:  # built by other modules; report why it cannot be flown
        return f"{type(exc).__name__}: {exc}"
    return None


REAL_ERROR = _real_autopilot_error()
real_only = pytest.mark.skipif(REAL_ERROR is not None, reason=f"firmware_py.autopilot cannot be built: {REAL_ERROR}")
REAL_VEHICLE_ARGS = ["--sensors", "gps", "--seed", str(SEED)]


@real_only
def test_real_autopilot_same_trajectory_in_both_modes(procs, tmp_path):
    two = fly(procs, "real", autopilot="real", vehicle_args=[*REAL_VEHICLE_ARGS, "--duration", "6"])
    assert (two.vehicle_status, two.autopilot_status) == (0, 0), (two.vehicle, two.autopilot)
    sim, scale = build_vehicle(build_parser().parse_args([*REAL_VEHICLE_ARGS]))
    parser = argparse.ArgumentParser()
    add_software_options(parser)
    software = build_software(parser.parse_args(["--autopilot", "real", *SCRIPT_ARGS]), reference_airframe(), sim.home)
    log = TrajectoryLog(tmp_path / "real-inproc.traj")
    sim.run(InProcessPeer(software, scale, sim.home), 6.0, 0.0, log)
    log.close()
    truth = software.truth  # decoded from the last HIL_STATE_QUATERNION on first use
    assert truth is not None and software.truth is truth
    assert abs(truth.time_us * 1e-6 - sim.plant.time_s) < 0.03
    assert truth.position_ned_m[2] == pytest.approx(sim.plant.truth.position_ned_m[2], abs=0.05)
    assert two.trajectory[:, 22].max() == 1.0  # it armed within the 6 s
    assert _same_bits(read_trajectory(tmp_path / "real-inproc.traj"), two.trajectory)


@real_only
def test_real_autopilot_takeoff_hover_land(procs):
    """Arm, take off, hover and land through the commander, over the link.

    Flight quality is for the autopilot's own acceptance tests; this checks that the
    sequence completes and both programs end cleanly.
    """
    f = fly(procs, "real-flight", autopilot="real", vehicle_args=[*REAL_VEHICLE_ARGS, "--duration", "40"])
    assert (f.vehicle_status, f.autopilot_status) == (0, 0), (f.vehicle["message"], f.autopilot["message"])
    assert f.vehicle["ended_by"] == "autopilot" and "takeoff-hover-land complete" in f.vehicle["message"]
    assert (-f.trajectory[:, 3]).max() > 0.5
    assert f.trajectory[:, 22].max() == 1.0 and f.trajectory[-1, 22] == 0.0
