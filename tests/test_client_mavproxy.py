"""MAVProxy, headless, against the in-process SITL: connect, fetch all parameters, set two,
upload a mission from a waypoint file and read it back, arm, change mode.

MAVProxy runs as a subprocess reading commands on stdin; the vehicle flies in a
background thread. Every wait is bounded; the process and the thread are stopped in
``finally``.
"""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from firmware_py.commander import Mode
from firmware_py.interface.geodesy import ned_to_geodetic
from firmware_py.mavlink import GcsService, LinkConfig

from support.gcs_harness import LOOPBACK, Runner, Vehicle, free_udp_port, make_vehicle

MAVPROXY = shutil.which("mavproxy.py") or str(Path(sys.executable).with_name("mavproxy.py"))
pytestmark = [pytest.mark.process, pytest.mark.client,
              pytest.mark.skipif(not Path(MAVPROXY).exists(), reason="MAVProxy is not installed")]


class MavProxy:
    """A headless MAVProxy process whose output is collected line by line."""

    def __init__(self, port: int, workdir: Path) -> None:
        self.proc = subprocess.Popen(
            [sys.executable, MAVPROXY, f"--master=udpin:{LOOPBACK}:{port}", "--source-system=250", "--nowait",
             f"--state-basedir={workdir}"],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=workdir)
        self.lines: list[str] = []
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        for line in self.proc.stdout:
            self.lines.append(line.rstrip("\n"))

    def command(self, text: str) -> int:
        """Send one command line; return the output index to expect from."""
        start = len(self.lines)
        self.proc.stdin.write(text + "\n")
        self.proc.stdin.flush()
        return start

    def expect(self, pattern: str, timeout_s: float, since: int = 0) -> re.Match:
        regex = re.compile(pattern)
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            for line in self.lines[since:]:
                match = regex.search(line)
                if match:
                    return match
            if self.proc.poll() is not None:
                break
            time.sleep(0.05)
        raise AssertionError(f"MAVProxy never printed {pattern!r}; output:\n" + "\n".join(self.lines[-40:]))

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=10.0)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=5.0)
        self.proc.stdin.close()
        self._reader.join(timeout=5.0)


def wait_for(predicate, timeout_s: float, what: str) -> None:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if predicate():
            return
        time.sleep(0.02)
    raise AssertionError(f"{what} not within {timeout_s} s")


def test_mavproxy_params_mission_arm_and_mode(tmp_path):
    port = free_udp_port()
    base = make_vehicle(clients=())
    base.service.close()
    service = GcsService(base.autopilot, [LinkConfig("gcs", (LOOPBACK, 0), (LOOPBACK, port))])
    vehicle = Vehicle(base.sim, base.autopilot, service)
    ap = vehicle.autopilot
    store = ap.params
    lat, lon, _ = ned_to_geodetic(ap.home, 2.0, 0.0, 0.0)
    plan = tmp_path / "mission.txt"
    plan.write_text("QGC WPL 110\n"
                    "0\t1\t3\t22\t0\t0\t0\t0\t0\t0\t1.5\t1\n"
                    f"1\t0\t3\t16\t0\t0\t0\t0\t{lat:.7f}\t{lon:.7f}\t1.5\t1\n"
                    "2\t0\t3\t21\t0\t0\t0\t0\t0\t0\t0\t1\n")
    proxy = None
    try:
        with Runner(vehicle, speed=3.0, max_vehicle_s=300.0):
            proxy = MavProxy(port, tmp_path)
            proxy.expect(r"online system 1", 30.0)
            since = proxy.command("param fetch")
            count = int(proxy.expect(r"Received (\d+) parameters", 30.0, since).group(1))
            assert count == len(store.names())
            proxy.command("param set MIS_TAKEOFF_ALT 2.5")
            wait_for(lambda: store["MIS_TAKEOFF_ALT"] == 2.5, 10.0, "MIS_TAKEOFF_ALT set")
            # MAVProxy sends every parameter of a non-PX4 autopilot as REAL32: an INT32 one is refused
            # (wrong type), the value stays and the reason reaches the operator.
            since = proxy.command("param set NAV_DLL_ACT 1")
            proxy.expect(r"AP: NAV_DLL_ACT: type 9 sent, 6 expected", 10.0, since)
            assert store["NAV_DLL_ACT"] == 2

            since = proxy.command(f"wp load {plan}")
            proxy.expect(r"MISSION_ACK: TYPE_MISSION: ACCEPTED", 20.0, since)
            assert [i.command for i in service.missions.items] == [22, 16, 21]
            since = proxy.command("wp list")
            proxy.expect(r"Saved 3 waypoints", 20.0, since)
            listed = [line.split()[0] for line in proxy.lines[since:] if re.match(r"^(22|16|21) 3 ", line)]
            assert listed == ["22", "16", "21"]

            wait_for(lambda: ap.estimate is not None and ap.estimate.converged, 30.0, "estimator converged")
            since = proxy.command("arm throttle")
            proxy.expect(r"COMPONENT_ARM_DISARM: ACCEPTED", 10.0, since)
            wait_for(lambda: ap.commander.armed, 5.0, "armed")
            since = proxy.command("mode 4")  # PX4 main mode AUTO: the mission
            proxy.expect(r"DO_SET_MODE: ACCEPTED", 10.0, since)
            wait_for(lambda: ap.commander.mode is Mode.MISSION and not ap.commander.landed, 5.0, "mission flying")
            proxy.expect(r"Mode\(67371008\)", 10.0, since)  # the heartbeat's AUTO.MISSION, as MAVProxy shows it
    finally:
        if proxy is not None:
            proxy.close()
        service.close()
