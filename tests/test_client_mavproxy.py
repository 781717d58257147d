"""MAVProxy, headless, against the in-process SITL: connect, fetch all parameters, set two,
upload a mission from a waypoint file and read it back, arm, change mode. Against ``mmc-sitl``:
``signing setup``, then the same signed, unsigned / wrongly keyed / replayed / stale frames
refused, and the key kept across a restart.

MAVProxy runs as a subprocess reading commands on stdin; the vehicle flies in a
background thread. Every wait is bounded; the process and the thread are stopped in
``finally``.
"""

from __future__ import annotations

import os
import re
import shutil
import signal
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
from support.processes import kill_groups

# the script installed beside this interpreter first (a venv's, even when it is not on PATH: another
# Python's mavproxy.py, or a pyenv shim, would run outside the test environment)
_BESIDE = Path(sys.executable).with_name("mavproxy.py")
MAVPROXY = str(_BESIDE) if _BESIDE.exists() else (shutil.which("mavproxy.py") or str(_BESIDE))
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


# ---------------------------------------------------------------------------------- signing, against the programs
def _acks(client, command) -> int:
    client.drain()
    return sum(1 for m in client.of_type("COMMAND_ACK") if m.command == command)


def _quiet_for(client, command, wall_s: float) -> bool:
    """True if ``client`` gets no ACK of ``command`` for ``wall_s`` seconds beyond what it has."""
    before = _acks(client, command)
    end = time.monotonic() + wall_s
    while time.monotonic() < end:
        if _acks(client, command) > before:
            return False
        time.sleep(0.05)
    return True


class _Sitl:
    """``mmc-sitl`` in its own session, with its output in a file."""

    def __init__(self, argv: list[str], env: dict, out: Path) -> None:
        self.out = out
        with open(out, "ab") as f:
            self.proc = subprocess.Popen([sys.executable, "-m", "sitl.sitl_main", *argv], stdout=f,
                                         stderr=subprocess.STDOUT, env=env, start_new_session=True)

    def text(self) -> str:
        return self.out.read_text(errors="replace")

    def gcs_port(self, since: int, timeout_s: float = 30.0) -> int:
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            m = re.search(r"MAVLink link gcs on udp://127\.0\.0\.1:(\d+)", self.text()[since:])
            if m:
                return int(m.group(1))
            time.sleep(0.05)
        raise AssertionError("no GCS link in the output:\n" + self.text()[-2000:])

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=15.0)
            except subprocess.TimeoutExpired:
                pass
        kill_groups([self.proc])


def test_mavproxy_signing_setup_against_mmc_sitl(tmp_path):
    """`signing setup` provisions the key; params, missions and arming work signed; others are refused; restart."""
    from firmware_py.interface.process import parse_home
    from firmware_py.mavlink import key_from_passphrase, load_key
    from firmware_py.mavlink.dialect import mavlink as M
    from firmware_py.mavlink.signing import signing_timestamp
    from support.gcs_harness import Client

    key, other = key_from_passphrase("moving-mass"), key_from_passphrase("wrong")
    n = 59
    sysid = 1 + n
    port = free_udp_port()
    env = dict(os.environ, XDG_STATE_HOME=str(tmp_path / "state"))
    key_file = tmp_path / "state" / "mmc-birotor" / f"instance-{n}" / "gcs-signing.key"
    home = "47.397742,8.545594,488.0"
    lat, lon, _ = ned_to_geodetic(parse_home(home), 2.0, 0.0, 0.0)
    plan = tmp_path / "mission.txt"
    plan.write_text("QGC WPL 110\n"
                    "0\t1\t3\t22\t0\t0\t0\t0\t0\t0\t1.5\t1\n"
                    f"1\t0\t3\t16\t0\t0\t0\t0\t{lat:.7f}\t{lon:.7f}\t1.5\t1\n"
                    "2\t0\t3\t21\t0\t0\t0\t0\t0\t0\t0\t1\n")
    argv = ["-i", str(n), "--speedup", "1", "--home", home, "--gcs-port", str(port)]
    sitl = _Sitl(argv, env, tmp_path / "sitl.out")
    proxy = None
    clients: list[Client] = []

    def client(sign_key=None, link_id=1, timestamp=None) -> Client:
        c = Client()
        clients.append(c)
        c.target = ("127.0.0.1", gcs_port)
        if sign_key is not None:
            c.sign(sign_key, link_id=link_id, timestamp=timestamp)
        return c

    try:
        gcs_port = sitl.gcs_port(0)
        assert "GCS link unsigned until a SETUP_SIGNING sets a key" in sitl.text()
        proxy = MavProxy(port, tmp_path)
        proxy.expect(rf"online system {sysid}", 30.0)
        since = proxy.command("signing setup moving-mass")
        proxy.expect(r"Setup signing key", 10.0, since)
        wait_for(lambda: key_file.exists() and load_key(key_file) == key, 10.0, "key file written")
        assert (key_file.stat().st_mode & 0o777) == 0o600
        proxy.command("set allow_unsigned 0")  # MAVProxy as strict as QGroundControl: a bad timestamp is a drop
        since = proxy.command("param fetch")
        count = int(proxy.expect(r"Received (\d+) parameters", 60.0, since).group(1))
        assert count > 100
        since = proxy.command(f"wp load {plan}")
        proxy.expect(r"MISSION_ACK: TYPE_MISSION: ACCEPTED", 20.0, since)
        since = proxy.command("wp list")
        proxy.expect(r"Saved 3 waypoints", 20.0, since)
        end = time.monotonic() + 60.0
        while True:
            since = proxy.command("arm throttle")
            try:
                proxy.expect(r"COMPONENT_ARM_DISARM: ACCEPTED", 3.0, since)
                break
            except AssertionError:
                if time.monotonic() > end:
                    raise
        proxy.expect(r"^ARMED", 10.0, since)

        arm = M.MAV_CMD_COMPONENT_ARM_DISARM
        for c in (client(), client(other)):  # unsigned, wrongly keyed: a forced disarm does nothing
            c.command_long(arm, 0, 21196, target=(sysid, 1))
            assert _quiet_for(c, arm, 2.0) and not c.received
        assert not any(line.startswith("DISARMED") for line in proxy.lines)
        keyed = client(key, link_id=7)
        request = M.MAV_CMD_REQUEST_MESSAGE
        frame = keyed.command_long(request, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION, target=(sysid, 1))
        wait_for(lambda: _acks(keyed, request) == 1, 10.0, "ACK of a signed command")
        keyed.send_raw(frame)  # replayed
        assert _quiet_for(keyed, request, 2.0)
        stale = client(key, link_id=8, timestamp=signing_timestamp(time.time() - 120.0))
        stale.command_long(request, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION, target=(sysid, 1))
        assert _quiet_for(stale, request, 2.0) and not stale.received
        stale.sign(key, link_id=8, timestamp=signing_timestamp(time.time()))  # the same stream, now current
        stale.command_long(request, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION, target=(sysid, 1))
        wait_for(lambda: _acks(stale, request) == 1, 10.0, "ACK once the timestamp is current")
        since = proxy.command("disarm")
        proxy.expect(r"COMPONENT_ARM_DISARM: ACCEPTED", 10.0, since)

        # A restart: the key comes back from its file, MAVProxy (still strict) carries on signed.
        sitl.stop()
        start = len(sitl.text())
        sitl = _Sitl(argv, env, tmp_path / "sitl.out")
        gcs_port = sitl.gcs_port(start)
        assert "GCS link signed (key file" in sitl.text()[start:]
        since = proxy.command("param fetch")
        assert int(proxy.expect(r"Received (\d+) parameters", 60.0, since).group(1)) == count
        unsigned = client()
        unsigned.command_long(request, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION, target=(sysid, 1))
        assert _quiet_for(unsigned, request, 2.0) and not unsigned.received
    finally:
        for c in clients:
            c.close()
        if proxy is not None:
            proxy.close()
        sitl.stop()
