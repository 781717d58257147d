"""``mmc-sitl --count N``: N vehicle/autopilot pairs on PX4's port scheme, one launcher.

The options of each pair (unit); then programs: the ports and system ids each instance
answers on, one instance crashing while the others keep flying (the launcher says which),
one clean stop for all, the same flight on every instance bit for bit, and a MAVSDK client on
each of four instances flying a take-off and a landing, and ``mmc-gcs fly --instance`` flying a
figure-8 on the instance it is given. Every process is started in its own
session and killed by pid or process group at teardown; every wait has a wall-clock guard.
"""

from __future__ import annotations

import asyncio
import csv
import json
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
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink2
from support.processes import kill_groups

from firmware_py.interface.process import format_spin
from gcs.sitl_process import instance_free
from sitl import sitl_main
from sitl.instances import instance_args
from sitl.vehicle_main import read_trajectory

ROOT = Path(__file__).resolve().parent.parent
PY = sys.executable
_PIDS = re.compile(r"instance (\d+), system id (\d+); vehicle pid (\d+), autopilot pid (\d+)")


def _args(*argv: str):
    return sitl_main.build_parser().parse_args(list(argv))


def _option(argv: list[str], name: str) -> str:
    return argv[argv.index(name) + 1]


# ------------------------------------------------------------------------------------------ unit
def test_each_instance_gets_px4s_ports_and_its_own_files():
    args = _args("--count", "3", "-i", "2", "--log", "/tmp/run.traj", "--log-dir", "/tmp/logs")
    each = [instance_args(args, k) for k in range(3)]
    assert [one.instance for one in each] == [2, 3, 4]
    assert [one.api_port for one in each] == [14542, 14543, 14544]
    assert {one.gcs_port for one in each} == {14550}
    assert [one.log for one in each] == ["/tmp/run.i2.traj", "/tmp/run.i3.traj", "/tmp/run.i4.traj"]
    assert [one.log_dir for one in each] == ["/tmp/logs/i2", "/tmp/logs/i3", "/tmp/logs/i4"]
    for one in each:
        vehicle, autopilot = sitl_main.vehicle_argv(one), sitl_main.autopilot_argv(one)
        assert _option(vehicle, "-i") == _option(autopilot, "-i") == str(one.instance)
        assert _option(autopilot, "--api-port") == str(one.api_port)
        assert _option(autopilot, "--gcs-port") == "14550"
        assert _option(vehicle, "--log") == one.log
    given = _args("--count", "2", "--api-port", "20000")
    assert [instance_args(given, k).api_port for k in range(2)] == [20000, 20001]
    single = _args("-i", "5", "--log", "/tmp/run.traj")
    one = instance_args(single, 0)
    assert (one.instance, one.api_port, one.log) == (5, 14545, "/tmp/run.traj")  # one instance: names as given


def test_several_pairs_do_not_busy_poll_cores_they_share():
    cpus = len(os.sched_getaffinity(0))
    many = instance_args(_args("--count", str(cpus)), 0)
    assert _option(sitl_main.vehicle_argv(many), "--spin") == "0.0"
    asked = instance_args(_args("--count", str(cpus), "--spin", "0.001"), 0)
    assert _option(sitl_main.vehicle_argv(asked), "--spin") == "0.001"
    one = instance_args(_args(), 0)  # one pair on one CPU (the default): no busy-poll either
    assert _option(sitl_main.vehicle_argv(one), "--spin") == "0.0"
    floating = instance_args(_args("--cpu", "any"), 0)  # placed by the scheduler: the adaptive busy-poll
    assert _option(sitl_main.vehicle_argv(floating), "--spin") == format_spin(floating.spin) == "auto"


def test_each_pair_shares_one_cpu_of_its_own_by_default():
    cpus = sorted(os.sched_getaffinity(0))
    for k in range(2 * len(cpus)):
        one = instance_args(_args("--count", str(2 * len(cpus))), k)
        given = {_option(argv, "--cpu") for argv in (sitl_main.vehicle_argv(one), sitl_main.autopilot_argv(one))}
        assert given == {str(cpus[(len(cpus) - 1 - k) % len(cpus)])}  # the same CPU for both, in turn
    assert "--cpu" not in sitl_main.vehicle_argv(instance_args(_args("--cpu", "any"), 0))


def test_many_pairs_wait_longer_for_each_other_at_start():
    cpus = len(os.sched_getaffinity(0))
    eight = instance_args(_args("--count", "8"), 0)
    assert float(_option(sitl_main.autopilot_argv(eight), "--start-timeout")) == 30.0 * max(1.0, 16 / cpus)
    given = instance_args(_args("--count", "8", "--start-timeout", "5"), 0)
    assert _option(sitl_main.vehicle_argv(given), "--start-timeout") == "5.0"
    assert _option(sitl_main.vehicle_argv(instance_args(_args(), 0)), "--start-timeout") == "30.0"


@pytest.mark.parametrize("argv, message", [
    (["--count", "2", "--inprocess"], "goes with neither --inprocess nor --split-cpus"),
    (["--count", "2", "--split-cpus", "0,1"], "goes with neither --inprocess nor --split-cpus"),
    (["--count", "3", "-i", "252"], "instance must be within [0, 253], got 254"),
])
def test_bad_count_options_are_clear_errors(argv, message, caplog):
    assert sitl_main.main(argv) == sitl_main.EXIT_USAGE
    assert message in caplog.text


def test_count_must_be_a_whole_number(capsys):
    with pytest.raises(SystemExit):
        sitl_main.build_parser().parse_args(["--count", "0"])
    assert "must be a whole number >= 1" in capsys.readouterr().err


# ------------------------------------------------------------------------------------------ programs
def _alive(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except (OSError, IndexError):
        return False


def _free_run(count: int) -> int:
    """A base instance whose ``count`` consecutive instances have their ports free."""
    for base in range(60, 250 - count, 11):
        if all(instance_free(base + k) for k in range(count)):
            return base
    pytest.skip(f"no {count} consecutive free SITL instances")


def _bound_run(count: int) -> list[socket.socket]:
    """``count`` UDP sockets bound on consecutive loopback ports (the API links' destinations)."""
    for base in range(21000, 29000, 17):
        socks = []
        try:
            for k in range(count):
                s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                socks.append(s)
                s.bind(("127.0.0.1", base + k))
            return socks
        except OSError:
            for s in socks:
                s.close()
    pytest.skip("no consecutive free UDP ports")


class Sitl:
    """One ``mmc-sitl`` launcher in its own session; its children are killed at teardown."""

    def __init__(self, tmp: Path, argv: list[str]) -> None:
        self.out, self.err = tmp / "sitl.out", tmp / "sitl.err"
        with open(self.out, "wb") as out, open(self.err, "wb") as err:
            self.proc = subprocess.Popen([PY, "-m", "sitl.sitl_main", *argv], cwd=ROOT, stdout=out, stderr=err,
                                         start_new_session=True)
        self.pairs: dict[int, tuple[int, int, int]] = {}

    def text(self, which: str = "err") -> str:
        return (self.out if which == "out" else self.err).read_text(errors="replace")

    def wait_pairs(self, count: int, timeout_s: float = 20.0) -> dict[int, tuple[int, int, int]]:
        """``{instance: (system id, vehicle pid, autopilot pid)}`` from the banner."""
        deadline = time.monotonic() + timeout_s
        while len(self.pairs) < count:
            assert time.monotonic() < deadline and self.proc.poll() is None, self.text("out") + self.text()
            self.pairs = {int(i): (int(s), int(v), int(a)) for i, s, v, a in _PIDS.findall(self.text("out"))}
            time.sleep(0.02)
        return self.pairs

    def wait_log(self, needle: str, times: int = 1, timeout_s: float = 60.0) -> None:
        deadline = time.monotonic() + timeout_s
        while self.text().count(needle) < times:
            assert time.monotonic() < deadline, f"{needle!r} x{times} not logged:\n{self.text()}"
            time.sleep(0.05)

    def cleanup(self) -> None:
        kill_groups([self.proc])
        for _sysid, vehicle, autopilot in self.pairs.values():
            for pid in (vehicle, autopilot):
                if _alive(pid):
                    os.kill(pid, signal.SIGKILL)


@pytest.fixture
def sitl_runs(tmp_path):
    runs = []

    def start(argv: list[str]) -> Sitl:
        runs.append(Sitl(tmp_path, argv))
        return runs[-1]

    try:
        yield start
    finally:
        for run in runs:
            run.cleanup()


def _heartbeat_times(sock: socket.socket, wall_s: float) -> tuple[set[int], list[int]]:
    """System ids of the autopilot heartbeats on ``sock`` and the messages' boot times, for ``wall_s``."""
    parser = mavlink2.MAVLink(None)
    parser.robust_parsing = True
    systems, times = set(), []
    sock.settimeout(0.05)
    end = time.monotonic() + wall_s
    while time.monotonic() < end:
        try:
            data = sock.recv(65536)
        except TimeoutError:
            continue
        for msg in parser.parse_buffer(data) or []:
            if msg.get_type() == "HEARTBEAT" and msg.get_srcComponent() == 1:
                systems.add(msg.get_srcSystem())
            elif getattr(msg, "time_boot_ms", None) is not None:
                times.append(msg.time_boot_ms)
    return systems, times


@pytest.mark.process
def test_instances_answer_on_their_ports_and_one_crash_leaves_the_others_flying(sitl_runs):
    base = _free_run(3)
    socks = _bound_run(3)
    try:
        api = socks[0].getsockname()[1]
        run = sitl_runs(["--count", "3", "-i", str(base), "--speedup", "1", "--sensors", "mocap",
                         "--api-port", str(api), "--gcs-port", "9"])
        pairs = run.wait_pairs(3)
        assert sorted(pairs) == [base, base + 1, base + 2]
        assert all(sysid == 1 + i for i, (sysid, _v, _a) in pairs.items())
        for i in pairs:
            assert (f"sim link unix @mmc-sitl-{4560 + i} (udp 127.0.0.1:{4560 + i} open too); MAVSDK "
                    f"udpin://0.0.0.0:{api + i - base}") in run.text("out")
        run.wait_log("lockstep started", 3)
        for k, sock in enumerate(socks):
            systems, times = _heartbeat_times(sock, 3.0)  # HEARTBEAT at 1 Hz: a margin for a loaded machine
            assert systems == {1 + base + k}, f"instance {base + k} heard as {systems}"
            assert times, "no message with a boot time"
        for i in pairs:  # the vehicles hold their sim ports
            with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe, pytest.raises(OSError):
                probe.bind(("127.0.0.1", 4560 + i))

        os.kill(pairs[base + 1][2], signal.SIGKILL)  # the middle instance's autopilot crashes
        run.wait_log(f"instance {base + 1}: autopilot was killed by SIGKILL", timeout_s=20)
        run.wait_log(f"instance {base + 1} stopped; still running: {base}, {base + 2}", timeout_s=20)
        assert not _alive(pairs[base + 1][1])
        for k in (0, 2):
            before = _heartbeat_times(socks[k], 0.3)[1]
            systems, after = _heartbeat_times(socks[k], 3.0)
            assert systems == {1 + base + k} and after and max(after) > max(before or [0]), \
                f"instance {base + k} stopped flying"
            assert _alive(pairs[base + k][1]) and _alive(pairs[base + k][2])
        assert run.proc.poll() is None

        os.kill(run.proc.pid, signal.SIGTERM)  # one clean stop for all
        assert run.proc.wait(15) == 0
        assert not any(_alive(pid) for _s, v, a in pairs.values() for pid in (v, a))
        assert "stopping (SIGTERM)" in run.text()
    finally:
        for s in socks:
            s.close()


@pytest.mark.process
def test_every_instance_flies_the_same_flight_and_the_launcher_ends_with_them(sitl_runs, tmp_path):
    base = _free_run(2)
    log = tmp_path / "flight.traj"
    run = sitl_runs(["--count", "2", "-i", str(base), "--speedup", "0", "--sensors", "mocap", "--seed", "3",
                     "--autopilot", "standin", "--script", "takeoff-hover-land", "--script-hover", "0.5",
                     "--script-give-up", "30", "--duration", "40", "--log", str(log)])
    pairs = run.wait_pairs(2)
    assert run.proc.wait(90) == 0, run.text()
    for i in pairs:
        run.wait_log(f"instance {i} stopped", timeout_s=5)
    a, b = (read_trajectory(tmp_path / f"flight.i{i}.traj") for i in sorted(pairs))
    assert a.shape == b.shape and len(a) > 100 and np.array_equal(a.view(np.uint64), b.view(np.uint64))


# ------------------------------------------------------------------------------------------ MAVSDK
@pytest.mark.process
@pytest.mark.client
def test_a_mavsdk_client_on_each_of_four_instances_takes_off_and_lands(sitl_runs):
    pytest.importorskip("mavsdk")
    from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
    from mavsdk.asyncio.plugins.action import ActionAsync
    from mavsdk.asyncio.plugins.telemetry import TelemetryAsync

    count = 4
    base = _free_run(count)
    socks = _bound_run(count)  # find free ports for MAVSDK, which binds them itself
    api = socks[0].getsockname()[1]
    for s in socks:
        s.close()
    run = sitl_runs(["--count", str(count), "-i", str(base), "--speedup", "0", "--api-port", str(api),
                     "--gcs-port", "9", "--sensors", "mocap", "--duration", "600"])
    run.wait_pairs(count)

    async def until(probe, timeout_s: float, what: str):
        end = asyncio.get_running_loop().time() + timeout_s
        while asyncio.get_running_loop().time() < end:
            assert run.proc.poll() is None, run.text()
            if await probe():
                return
            await asyncio.sleep(0.05)
        raise AssertionError(f"{what}: not within {timeout_s} s wall")

    async def fly(k: int) -> float:
        system = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
        try:
            await system.add_any_connection(f"udpin://127.0.0.1:{api + k}")
            drone = await system.first_autopilot(timeout_s=60.0)
            assert drone is not None, f"instance {base + k}: MAVSDK found no autopilot"
            tel, act = TelemetryAsync(drone), ActionAsync(drone)

            async def armable():
                health = await tel.health()
                return health.is_armable and health.is_home_position_ok

            await until(armable, 120.0, f"instance {base + k} armable")
            await act.set_takeoff_altitude(1.5)
            await act.arm()
            await act.takeoff()

            async def holding():
                return int(await tel.flight_mode()) == 3 and \
                    abs((await tel.position()).relative_altitude_m - 1.5) < 0.2

            await until(holding, 120.0, f"instance {base + k} holding at 1.5 m")
            top = (await tel.position()).relative_altitude_m
            await act.land()

            async def disarmed():
                return not await tel.armed()

            await until(disarmed, 120.0, f"instance {base + k} landed and disarmed")
            assert (await tel.position()).relative_altitude_m < 0.3
            return top
        finally:
            system.destroy()

    async def everyone():
        return await asyncio.gather(*(fly(k) for k in range(count)))

    tops = asyncio.run(everyone())
    assert all(abs(top - 1.5) < 0.2 for top in tops)
    os.kill(run.proc.pid, signal.SIGINT)
    assert run.proc.wait(15) == 0


@pytest.mark.process
def test_mmc_gcs_flies_a_figure8_on_the_instance_it_is_given(sitl_runs, tmp_path):
    base = _free_run(2)
    socks = _bound_run(2)  # mmc-gcs fly binds the API port itself
    api = socks[0].getsockname()[1]
    for s in socks:
        s.close()
    run = sitl_runs(["--count", "2", "-i", str(base), "--speedup", "0", "--api-port", str(api), "--gcs-port", "9",
                     "--sensors", "mocap", "--duration", "300"])
    run.wait_pairs(2)
    out = tmp_path / "fly"
    fly = subprocess.run([PY, "-m", "gcs.cli", "fly", "--instance", str(base + 1), "--connect",
                          f"udpin:127.0.0.1:{api + 1}", "--omega", "1.0", "--a1", "0.4", "--a2", "0.3", "--ramp", "0",
                          "--centre", "0,2,1.5", "--out", str(out), "--no-progress", "--connect-timeout", "60"],
                         cwd=ROOT, capture_output=True, text=True, timeout=240, check=False)
    assert fly.returncode == 0, fly.stderr[-3000:]
    summary = json.loads((out / "summary.json").read_text())["runs"][0]
    assert summary["status"] == "ok"
    log = mavutil.mavlink_connection(str(out / "flight.tlog"))
    systems = set()
    while (msg := log.recv_match(type="HEARTBEAT")) is not None:
        if msg.get_srcComponent() == 1:
            systems.add(msg.get_srcSystem())
    assert systems == {base + 2}  # the instance asked for, not its neighbour
    with open(out / "flight.csv", newline="") as f:
        rows = [r for r in csv.DictReader(f) if r["ref_y_m"]]
    east = [float(r["truth_y_m"]) for r in rows if r["truth_y_m"]]
    assert max(east) > 2.2 and min(e for e in east[len(east) // 3:]) > -0.3  # the figure-8 2 m east of home
    os.kill(run.proc.pid, signal.SIGTERM)
    assert run.proc.wait(15) == 0
