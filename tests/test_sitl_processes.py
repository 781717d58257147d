"""The programs: ``mmc-sitl`` starts and stops both children cleanly, instances, start-up errors.

Every process is started in its own session and killed by pid at teardown (the
launcher's children too, by the pids it prints); every wait has a wall-clock guard.
"""

from __future__ import annotations

import os
import re
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from support.processes import kill_groups

from firmware_py.interface.ids import EXIT_PEER_TIMEOUT, EXIT_USAGE
from firmware_py.interface.process import pair_cpu
from gcs.sitl_process import free_instance
from sitl.vehicle_main import read_trajectory

pytestmark = pytest.mark.process

ROOT = Path(__file__).resolve().parent.parent
PY = sys.executable
FLIGHT = ["--sensors", "mocap", "--seed", "3", "--autopilot", "standin", "--script", "takeoff-hover-land",
          "--script-hover", "0.5", "--script-give-up", "30", "--duration", "40"]


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (OSError, IndexError):
        return False
    return state != "Z"


def _ours(pid: int) -> bool:
    try:
        cmdline = Path(f"/proc/{pid}/cmdline").read_bytes()
    except OSError:
        return False
    return b"sitl.vehicle_main" in cmdline or b"firmware_py.autopilot_main" in cmdline


class Launcher:
    """Runs programs in their own sessions; kills them and the launcher's children at the end."""

    def __init__(self, tmp: Path) -> None:
        self.tmp = tmp
        self.procs: list[subprocess.Popen] = []
        self.child_pids: list[int] = []

    def start(self, name: str, argv: list[str]) -> subprocess.Popen:
        out = open(self.tmp / f"{name}.out", "wb")
        err = open(self.tmp / f"{name}.err", "wb")
        try:
            p = subprocess.Popen([PY, *argv], cwd=ROOT, stdout=out, stderr=err, start_new_session=True)
        finally:
            out.close()
            err.close()
        self.procs.append(p)
        return p

    def text(self, name: str, stream: str = "out") -> str:
        return (self.tmp / f"{name}.{stream}").read_text(errors="replace")

    def banner_pids(self, name: str, timeout_s: float = 10.0) -> tuple[int, int]:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            m = re.search(r"vehicle pid (\d+), autopilot pid (\d+)", self.text(name))
            if m:
                pids = int(m.group(1)), int(m.group(2))
                self.child_pids.extend(pids)
                return pids
            time.sleep(0.02)
        raise AssertionError(f"no banner from {name}: {self.text(name)} {self.text(name, 'err')}")

    def cleanup(self) -> None:
        kill_groups(self.procs)
        for pid in self.child_pids:
            if _alive(pid) and _ours(pid):
                os.kill(pid, signal.SIGKILL)


@pytest.fixture
def launcher(tmp_path):
    runner = Launcher(tmp_path)
    try:
        yield runner
    finally:
        runner.cleanup()


def _wait_gone(pids, timeout_s: float = 3.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if not any(_alive(p) for p in pids):
            return True
        time.sleep(0.02)
    return False


@pytest.mark.parametrize("sim_link", ["unix", "udp"])
def test_launcher_runs_an_instance_and_matches_the_inprocess_mode(launcher, tmp_path, sim_link):
    n = free_instance()
    two = launcher.start("sitl", ["-m", "sitl.sitl_main", *FLIGHT, "--speedup", "0", "-i", str(n),
                                  "--log", str(tmp_path / "two.traj"), *(["--sim-link", "udp"] if sim_link == "udp" else [])])
    pids = launcher.banner_pids("sitl")
    assert two.wait(40) == 0, launcher.text("sitl", "err")
    banner = launcher.text("sitl")
    assert f"system id {1 + n}" in banner and f"udp 127.0.0.1:{4560 + n}" in banner
    assert ("sim link:       unix @mmc-sitl-" in banner) == (sim_link == "unix")
    assert "UDP 14550" in banner and f"udpin://0.0.0.0:{14540 + n}" in banner
    assert _wait_gone(pids)
    err = launcher.text("sitl", "err")
    assert "takeoff-hover-land complete" in err
    assert f"udp 127.0.0.1:{4560 + n} or unix @mmc-sitl-{4560 + n} (system id {1 + n})" in err  # the vehicle serves both
    assert re.search(rf"mmc-vehicle INFO: autopilot connected from {sim_link} ", err), err
    one = launcher.start("inproc", ["-m", "sitl.sitl_main", *FLIGHT, "--speedup", "0", "--inprocess",
                                    "--log", str(tmp_path / "one.traj")])
    assert one.wait(40) == 0, launcher.text("inproc", "err")
    a, b = read_trajectory(tmp_path / "two.traj"), read_trajectory(tmp_path / "one.traj")
    assert a.shape == b.shape and np.array_equal(a.view(np.uint64), b.view(np.uint64))


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_launcher_stops_both_children_on_a_signal(launcher, sig):
    n = free_instance()
    p = launcher.start("sitl", ["-m", "sitl.sitl_main", "--sensors", "mocap", "--autopilot", "standin",
                                "--speedup", "1", "-i", str(n)])
    pids = launcher.banner_pids("sitl")
    deadline = time.monotonic() + 20
    while "lockstep started" not in launcher.text("sitl", "err"):
        assert time.monotonic() < deadline and p.poll() is None, launcher.text("sitl", "err")
        time.sleep(0.02)
    os.kill(p.pid, sig)
    assert p.wait(5) == 0
    assert _wait_gone(pids, 1.0)
    assert "stopping" in launcher.text("sitl", "err")


def test_children_die_with_a_killed_launcher(launcher):
    n = free_instance()
    p = launcher.start("sitl", ["-m", "sitl.sitl_main", "--sensors", "mocap", "--autopilot", "standin",
                                "--speedup", "1", "-i", str(n)])
    pids = launcher.banner_pids("sitl")
    time.sleep(0.5)
    os.kill(p.pid, signal.SIGKILL)
    p.wait(5)
    assert _wait_gone(pids, 3.0)


def test_a_missing_peer_is_a_clear_error(launcher):
    n = free_instance()
    vehicle = launcher.start("vehicle", ["-m", "sitl.vehicle_main", "-i", str(n), "--start-timeout", "0.5"])
    pilot = launcher.start("autopilot", ["-m", "firmware_py.autopilot_main", "--autopilot", "standin",
                                         "--vehicle-port", "9", "--start-timeout", "0.5"])
    assert vehicle.wait(10) == EXIT_PEER_TIMEOUT
    assert pilot.wait(10) == EXIT_PEER_TIMEOUT
    assert f"no autopilot heartbeat on udp 127.0.0.1:{4560 + n}" in launcher.text("vehicle", "err")
    assert "no frame from the vehicle at udp 127.0.0.1:9" in launcher.text("autopilot", "err")


def test_a_busy_sim_port_is_a_clear_error(launcher):
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        vehicle = launcher.start("vehicle", ["-m", "sitl.vehicle_main", "--port", str(s.getsockname()[1])])
        assert vehicle.wait(10) == EXIT_USAGE
    assert "cannot bind udp 127.0.0.1" in launcher.text("vehicle", "err")


def test_a_busy_unix_sim_socket_is_a_clear_error(launcher):
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s, socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as u:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
        u.bind(b"\0mmc-sitl-%d" % port)
        s.close()  # the UDP port is free, its unix socket is not
        vehicle = launcher.start("vehicle", ["-m", "sitl.vehicle_main", "--port", str(port)])
        assert vehicle.wait(10) == EXIT_USAGE
    assert f"cannot bind unix @mmc-sitl-{port}" in launcher.text("vehicle", "err")


def _spin_of(pid: int) -> str:
    """The ``--spin`` a child was started with."""
    args = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
    return args[args.index(b"--spin") + 1].decode()


def _placement_of_children(launcher, *placement: str, spins: list | None = None) -> list:
    """Start a stand-in SITL with ``placement`` options; the CPUs of (vehicle, autopilot) once in lockstep.

    ``spins``, if given, receives the children's ``--spin``."""
    p = launcher.start("sitl", ["-m", "sitl.sitl_main", "--sensors", "mocap", "--autopilot", "standin",
                                "--speedup", "1", "-i", str(free_instance()), *placement])
    pids = launcher.banner_pids("sitl")
    deadline = time.monotonic() + 20
    while "lockstep started" not in launcher.text("sitl", "err"):
        assert time.monotonic() < deadline and p.poll() is None, launcher.text("sitl", "err")
        time.sleep(0.02)
    cpus = [os.sched_getaffinity(pid) for pid in pids]
    if spins is not None:
        spins += [_spin_of(pid) for pid in pids]
    os.kill(p.pid, signal.SIGTERM)
    assert p.wait(5) == 0
    return cpus


def test_cpu_option_pins_both_children(launcher):
    cpu = min(os.sched_getaffinity(0))
    spins = []
    assert _placement_of_children(launcher, "--cpu", str(cpu), spins=spins) == [{cpu}, {cpu}]
    assert spins == ["0.0", "0.0"]  # on one CPU, --spin auto would only hold the other program up
    spins = []
    _placement_of_children(launcher, "--cpu", str(cpu), "--spin", "0.001", spins=spins)
    assert spins == ["0.001", "0.001"]  # asked for: given


@pytest.mark.skipif(len(os.sched_getaffinity(0)) < 2, reason="needs two CPUs")
def test_split_cpus_gives_each_program_its_own_cpu(launcher):
    v, a = sorted(os.sched_getaffinity(0))[:2]
    assert _placement_of_children(launcher, "--split-cpus", f"{v},{a}", "--spin", "0.001") == [{v}, {a}]
    spins = []
    assert _placement_of_children(launcher, "--split-cpus", f"{v},{a}", spins=spins) == [{v}, {a}]
    assert spins == ["auto", "auto"]
    spins = []
    _placement_of_children(launcher, "--cpu", "any", spins=spins)  # the scheduler places them
    assert spins == ["auto", "auto"]


def test_by_default_the_two_programs_share_one_cpu_chosen_by_the_instance(launcher):
    allowed = sorted(os.sched_getaffinity(0))
    for instance in (0, 1):
        assert pair_cpu(instance) == allowed[(len(allowed) - 1 - instance) % len(allowed)]
    spins = []
    cpus = _placement_of_children(launcher, spins=spins)
    assert len(cpus[0]) == 1 and cpus[0] == cpus[1]  # one CPU, the same for both
    assert spins == ["0.0", "0.0"]  # on one CPU a busy-poll would only hold the other program up


@pytest.mark.parametrize("args, message", [
    (["--split-cpus", "0,0"], "two different CPU numbers"),
    (["--split-cpus", "0"], "two different CPU numbers"),
    (["--split-cpus", "0,4096"], "CPUs allowed here are"),
    (["--split-cpus", "0,1", "--cpu", "0"], "goes with neither --cpu nor --inprocess"),
    (["--cpu", "bogus"], "must be auto, pair, any or a CPU list"),
])
def test_bad_split_cpus_is_a_clear_error(launcher, args, message):
    p = launcher.start("sitl", ["-m", "sitl.sitl_main", *args])
    assert p.wait(20) == EXIT_USAGE
    assert message in launcher.text("sitl", "err")


@pytest.mark.parametrize("program", ["sitl.vehicle_main", "firmware_py.autopilot_main"])
def test_a_cpu_that_does_not_exist_is_a_clear_error(launcher, program):
    p = launcher.start("program", ["-m", program, "--cpu", "4096", "--start-timeout", "0.5"])
    assert p.wait(20) == EXIT_USAGE
    assert "cannot pin to CPU 4096" in launcher.text("program", "err")


def test_children_run_the_launchers_code_whatever_the_working_directory(tmp_path):
    """A child started with python_module/child_env imports the same sitl package as its launcher."""
    import sitl
    from firmware_py.interface.process import child_env, python_module

    (tmp_path / "sitl").mkdir()
    (tmp_path / "sitl" / "__init__.py").write_text("raise ImportError('the working directory was imported')\n")
    assert python_module("sitl.vehicle_main") == [sys.executable, "-P", "-m", "sitl.vehicle_main"]
    env = child_env()
    assert env["PYTHONPATH"].split(os.pathsep)[0] == str(Path(sitl.__file__).resolve().parent.parent)
    out = subprocess.run([sys.executable, "-P", "-c", "import sitl; print(sitl.__file__)"], cwd=tmp_path, env=env,
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert Path(out.stdout.strip()).resolve() == Path(sitl.__file__).resolve()


@pytest.mark.skipif(len(os.sched_getaffinity(0)) < 2, reason="needs two CPUs")
def test_at_full_speed_both_programs_run_the_same_placement_trials(launcher):
    p = launcher.start("sitl", ["-m", "sitl.sitl_main", "--sensors", "mocap", "--autopilot", "standin",
                                "--speedup", "0", "--duration", "30", "-i", str(free_instance()), "-v"])
    assert p.wait(60) == 0, launcher.text("sitl", "err")
    err = launcher.text("sitl", "err")

    def trials(program: str) -> list[tuple[float, float]]:  # the split's and the pair's time per frame
        found = re.findall(rf"{program} \w+: placement: \w+.*?: (\d+) us per frame in the split, (\d+) in the pair",
                           err)
        return [(float(split), float(pair)) for split, pair in found]

    vehicle, autopilot = trials("mmc-vehicle"), trials("mmc-autopilot")
    assert len(vehicle) >= 2, err  # 30 s of vehicle time: a trial after 1 s, the next 5 s later at the latest
    assert len(autopilot) == len(vehicle)
    for (vs, vp), (as_, ap) in zip(vehicle, autopilot):  # the same windows, timed at each end
        assert as_ == pytest.approx(vs, rel=0.2) and ap == pytest.approx(vp, rel=0.2)
