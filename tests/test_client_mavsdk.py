"""MAVSDK-Python 4.x (the ctypes binding, no mavsdk_server) against the in-process SITL.

The vehicle flies in a background thread at a bounded speed-up; MAVSDK connects on an
ephemeral port with ``udpin://`` exactly as it would on 14540, reads telemetry, changes
parameters, arms, takes off, uploads missions with both mission_raw and the mission
plugin, flies one, flies offboard and lands. Every wait is bounded; the SITL thread and
MAVSDK are stopped in ``finally``.
"""

from __future__ import annotations

import asyncio
import math

import pytest

mavsdk = pytest.importorskip("mavsdk")

from mavsdk.asyncio import ComponentType, Configuration, Mavsdk  # noqa: E402
from mavsdk.asyncio.plugins.action import ActionAsync  # noqa: E402
from mavsdk.asyncio.plugins.mission import MissionAsync, MissionItem, MissionPlan  # noqa: E402
from mavsdk.asyncio.plugins.mission_raw import MissionItem as RawItem  # noqa: E402
from mavsdk.asyncio.plugins.mission_raw import MissionRawAsync  # noqa: E402
from mavsdk.asyncio.plugins.offboard import OffboardAsync, PositionNedYaw  # noqa: E402
from mavsdk.asyncio.plugins.param import ParamAsync  # noqa: E402
from mavsdk.asyncio.plugins.telemetry import TelemetryAsync  # noqa: E402

from firmware_py.commander import Mode  # noqa: E402
from firmware_py.interface.geodesy import ned_to_geodetic
from firmware_py.mavlink import GcsService, LinkConfig  # noqa: E402

from support.gcs_harness import LOOPBACK, Runner, Vehicle, free_udp_port, make_vehicle  # noqa: E402

pytestmark = [pytest.mark.process, pytest.mark.client]

NAN = float("nan")


async def until(probe, timeout_s: float, what: str, period_s: float = 0.1):
    """Await ``probe()`` (a coroutine function) until truthy; bounded by wall clock."""
    loop = asyncio.get_running_loop()
    end = loop.time() + timeout_s
    last = None
    while loop.time() < end:
        last = await probe()
        if last:
            return last
        await asyncio.sleep(period_s)
    raise AssertionError(f"{what}: not within {timeout_s} s (last {last!r})")


@pytest.fixture
def api_vehicle():
    """A vehicle with only an API link, sending first to a free port MAVSDK will bind."""
    port = free_udp_port()
    base = make_vehicle(clients=())
    base.service.close()
    service = GcsService(base.autopilot, [LinkConfig("api", (LOOPBACK, 0), (LOOPBACK, port))])
    vehicle = Vehicle(base.sim, base.autopilot, service)
    try:
        yield vehicle, port
    finally:
        service.close()


def test_mavsdk_telemetry_params_missions_offboard_flight(api_vehicle):
    vehicle, port = api_vehicle
    ap = vehicle.autopilot
    origin = ap.home

    async def scenario():
        system = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
        try:
            await system.add_any_connection(f"udpin://{LOOPBACK}:{port}")
            drone = await system.first_autopilot(timeout_s=10.0)
            assert drone is not None, "MAVSDK did not find the autopilot"
            tel, act, par = TelemetryAsync(drone), ActionAsync(drone), ParamAsync(drone)

            async def healthy():
                h = await tel.health()
                return h.is_armable and h.is_home_position_ok and h.is_global_position_ok and h
            health = await until(healthy, 30.0, "health all good")
            assert health.is_gyrometer_calibration_ok and health.is_local_position_ok
            pos = await tel.position()
            assert pos.latitude_deg == pytest.approx(origin.lat_deg, abs=1e-5)
            assert pos.relative_altitude_m == pytest.approx(0.0, abs=0.1)
            att = await tel.attitude_euler()
            assert abs(att.roll_deg) < 2.0 and abs(att.pitch_deg) < 2.0
            q = await tel.attitude_quaternion()
            assert math.hypot(q.w, q.x, q.y, q.z) == pytest.approx(1.0, abs=1e-4)
            assert not await tel.armed() and not await tel.in_air()
            battery = await tel.battery()
            assert battery.voltage_v == pytest.approx(16.8, abs=0.1) and battery.remaining_percent > 99.0
            home = await tel.home()
            assert home.latitude_deg == pytest.approx(origin.lat_deg, abs=1e-5)
            assert int(await tel.flight_mode()) == 1  # READY

            # Parameters: all of them, a float (LQR weight: the gains are re-designed) and an int.
            params = await par.get_all_params()
            assert len(params.float_params) + len(params.int_params) == len(ap.params.names())
            gains = ap.controller.design_report().gains
            await par.set_param_float("LQR_Q_POS_XY", float(ap.params["LQR_Q_POS_XY"]) * 2.0)
            await par.set_param_int("NAV_DLL_ACT", 3)
            assert ap.params["NAV_DLL_ACT"] == 3 and ap.controller.design_report().gains != gains
            assert await par.get_param_int("NAV_DLL_ACT") == 3

            # Arm and take off (param7 relative to home, as MAVSDK sends it to a generic autopilot).
            await act.arm()
            await act.set_takeoff_altitude(2.0)
            await act.takeoff()
            await until(tel.in_air, 20.0, "in air")
            await until(lambda: _mode(tel, 3), 30.0, "hold after take-off")
            alt = (await tel.position()).relative_altitude_m
            assert alt == pytest.approx(2.0, abs=0.2)

            # mission_raw: uploaded verbatim and read back.
            lat, lon, _ = ned_to_geodetic(origin, 2.0, 0.0, 0.0)
            lat_e7, lon_e7 = int(round(lat * 1e7)), int(round(lon * 1e7))
            raw = [RawItem(0, 6, 16, 1, 1, 0.0, 0.5, 0.0, NAN, lat_e7, lon_e7, 2.0, 0),
                   RawItem(1, 6, 19, 0, 1, 1.0, 0.0, 0.0, NAN, lat_e7, lon_e7, 2.5, 0),
                   RawItem(2, 2, 31010, 0, 1, 0.8, 0.5, 0.5, 0.0, 0, 1, NAN, 0)]
            mraw = MissionRawAsync(drone)
            await mraw.upload_mission(raw)
            back = await mraw.download_mission()
            assert [(i.command, i.x, i.y, repr(i.z)) for i in back] == [(i.command, i.x, i.y, repr(i.z)) for i in raw]
            assert len(ap.commander.mission) == 3

            # The mission plugin (frame 3 waypoints, DO_CHANGE_SPEED items) replaces it and flies.
            lat2, lon2, _ = ned_to_geodetic(origin, 2.0, 1.5, 0.0)
            plan = MissionPlan([
                MissionItem(latitude_deg=lat, longitude_deg=lon, relative_altitude_m=2.0, speed_m_s=1.0,
                            is_fly_through=False, acceptance_radius_m=0.3),
                MissionItem(latitude_deg=lat2, longitude_deg=lon2, relative_altitude_m=1.5, speed_m_s=0.8,
                            is_fly_through=True, acceptance_radius_m=0.3),
            ])
            mission = MissionAsync(drone)
            await mission.upload_mission(plan)
            assert len(vehicle.service.missions.items) >= 2
            await mission.start_mission()
            await until(lambda: _mode(tel, 4), 5.0, "mission mode")
            await until(mission.is_mission_finished, 60.0, "mission finished")
            ned = (await tel.position_velocity_ned()).position
            assert ned.north_m == pytest.approx(2.0, abs=0.3) and ned.east_m == pytest.approx(1.5, abs=0.3)

            # Offboard: a set-point first, then the mode; stop falls back to hold.
            target = (ned.north_m - 1.0, ned.east_m, ap.commander.home_ned_m[2] - 2.0)
            offboard = OffboardAsync(drone)
            await offboard.set_position_ned(PositionNedYaw(*target, 0.0))
            await offboard.start()
            await until(lambda: _mode(tel, 7), 5.0, "offboard mode")

            async def arrived():
                p = (await tel.position_velocity_ned()).position
                return abs(p.north_m - target[0]) < 0.3 and abs(p.down_m - target[2]) < 0.3
            await until(arrived, 40.0, "offboard set-point reached")
            await offboard.stop()
            await until(lambda: _mode(tel, 3), 5.0, "hold after offboard")

            await act.land()

            async def landed():
                return not await tel.in_air() and not await tel.armed()
            await until(landed, 60.0, "landed and disarmed")
        finally:
            system.destroy()

    with Runner(vehicle, speed=4.0, max_vehicle_s=400.0):
        asyncio.run(asyncio.wait_for(scenario(), timeout=180.0))
    assert ap.commander.mode is Mode.DISARMED
    assert vehicle.service.stats()["api"]["rx_bad"] == 0


async def _mode(tel, expected: int) -> bool:
    return int(await tel.flight_mode()) == expected
