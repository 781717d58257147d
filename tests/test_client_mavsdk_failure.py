"""MAVSDK-Python's failure plugin against the two-process SITL (mmc-sitl: vehicle and autopilot programs).

SYS_FAILURE_EN = 0 (the default) makes the injection DENIED with the STATUSTEXT "failure injection
disabled (SYS_FAILURE_EN = 0)" (MAVSDK's own DISABLED answer is PX4-only: it reads the parameter only
from an autopilot whose heartbeat says PX4); enabled, a GPS
failure switches the position to motion capture and a servo failure lands the vehicle, as
docs/faults.md says. Wall-clock waits are bounded; the programs are stopped in ``finally``.
"""

from __future__ import annotations

import asyncio
import signal
import socket
import subprocess
import sys
from pathlib import Path

import pytest

mavsdk = pytest.importorskip("mavsdk")

from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
from mavsdk.asyncio.plugins.action import ActionAsync
from mavsdk.asyncio.plugins.failure import (
    FailureAsync, FailureError, FailureResult, FailureType, FailureUnit,
)
from mavsdk.asyncio.plugins.param import ParamAsync
from mavsdk.asyncio.plugins.telemetry import TelemetryAsync
from support.processes import kill_groups

pytestmark = [pytest.mark.process, pytest.mark.client]

ROOT = Path(__file__).resolve().parent.parent


def _free_instance() -> int:
    for n in range(41, 250, 7):
        ports = (4560 + n, 18570 + n, 14580 + n, 14540 + n)
        try:
            for port in ports:
                with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
                    s.bind(("127.0.0.1", port))
        except OSError:
            continue
        return n
    pytest.skip("no free instance")


async def until(probe, timeout_s: float, what: str, period_s: float = 0.1):
    loop = asyncio.get_running_loop()
    end = loop.time() + timeout_s
    last = None
    while loop.time() < end:
        last = await probe()
        if last:
            return last
        await asyncio.sleep(period_s)
    raise AssertionError(f"{what}: not within {timeout_s} s (last {last!r})")


def test_mavsdk_failure_plugin_gps_and_servo(tmp_path):
    n = _free_instance()
    out = tmp_path / "sitl.txt"
    with open(out, "wb") as f:
        proc = subprocess.Popen([sys.executable, "-m", "sitl.sitl_main", "--sensors", "mocap_gps", "--seed", "2",
                                 "--speedup", "2", "-i", str(n), "--gcs-port", str(14540 + n + 3000)],
                                cwd=ROOT, stdout=f, stderr=subprocess.STDOUT, start_new_session=True)

    async def scenario():
        system = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
        try:
            await system.add_any_connection(f"udpin://127.0.0.1:{14540 + n}")
            drone = await system.first_autopilot(timeout_s=20.0)
            assert drone is not None, "MAVSDK did not find the autopilot"
            tel, act, par = TelemetryAsync(drone), ActionAsync(drone), ParamAsync(drone)
            assert await par.get_param_int("SYS_FAILURE_EN") == 0
            # MAVSDK reads SYS_FAILURE_EN (and answers DISABLED itself) only for a PX4 autopilot; for this generic
            # one it sends the command, and the autopilot's DENIED (with its STATUSTEXT) is what it reports.
            with pytest.raises(FailureError) as info:
                await FailureAsync(drone).inject(FailureUnit.SENSOR_GPS, FailureType.OFF, 0)
            assert info.value.result == FailureResult.DENIED

            await par.set_param_int("SYS_FAILURE_EN", 1)

            async def armable():
                h = await tel.health()
                return h.is_armable and h.is_global_position_ok
            await until(armable, 60.0, "armable")
            await act.set_takeoff_altitude(1.5)
            await act.arm()
            await act.takeoff()
            await until(lambda: _mode_is(tel, "HOLD"), 60.0, "hold after take-off")

            failure = FailureAsync(drone)
            await failure.inject(FailureUnit.SENSOR_GPS, FailureType.OFF, 0)

            async def gps_unhealthy():
                return not (await tel.health()).is_global_position_ok
            await until(gps_unhealthy, 20.0, "GPS reported failed")
            await asyncio.sleep(2.0)
            assert await tel.in_air() and await _mode_is(tel, "HOLD")  # flies on motion capture

            await failure.inject(FailureUnit.SYSTEM_SERVO, FailureType.STUCK, 2)

            async def down():
                return not await tel.armed()
            await until(down, 60.0, "landed and disarmed after the servo failure")
        finally:
            system.destroy()

    try:
        asyncio.run(asyncio.wait_for(scenario(), 240.0))
        text = out.read_text(errors="replace")
        assert "failure injection disabled (SYS_FAILURE_EN = 0)" in text
        assert "gps off: no data" in text and "position from motion capture" in text
        assert "servo 2 (upsilon masses) not following its command" in text and "landing" in text
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(15.0)
            except subprocess.TimeoutExpired:
                pass
        kill_groups([proc])


async def _mode_is(tel, name: str) -> bool:
    return (await tel.flight_mode()).name == name
