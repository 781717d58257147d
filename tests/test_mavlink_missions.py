"""The mission protocol and offboard control, with a raw pymavlink client against the in-process vehicle.

The vehicle is stepped by the test (vehicle time), the client talks real UDP on loopback.
Covers missions (every NACK path), mission flight progress, the figure-8 items and offboard set-points.
"""

from __future__ import annotations

import math
import time

import pytest

from firmware_py.commander import Mode
from firmware_py.interface.geodesy import ned_to_geodetic
from firmware_py.mavlink.dialect import mavlink as M
from firmware_py.mavlink.mission_items import MAV_CMD_MMC_FIGURE8, MissionItem

from support.gcs_harness import send_command

NAN = float("nan")


# ---------------------------------------------------------------------------------- missions
def item(seq, command, frame=M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, params=(0.0, 0.0, 0.0, NAN), x=0, y=0, z=0.0,
         mission_type=0, target=(1, 1)):
    return M.MAVLink_mission_item_int_message(target[0], target[1], seq, frame, command, int(seq == 0), 1, *params,
                                              x, y, z, mission_type)


def latlon(vehicle, north, east):
    lat, lon, _ = ned_to_geodetic(vehicle.autopilot.home, north, east, 0.0)
    return int(round(lat * 1e7)), int(round(lon * 1e7))


def upload(vehicle, client, items, mission_type=0, timeout_s=3.0, answer=None):
    """Answer the vehicle's MISSION_REQUEST_INTs with ``items``; return the final MISSION_ACK."""
    since = len(client.received)
    client.send(M.MAVLink_mission_count_message(1, 1, len(items), mission_type))
    served = set()
    end = vehicle.time_s + timeout_s
    while vehicle.time_s < end:
        vehicle.step()
        for m in client.drain():
            if m.get_type() == "MISSION_REQUEST_INT":
                assert m.mission_type == mission_type
                msg = items[m.seq] if answer is None else answer(m.seq)
                if msg is not None:
                    client.send(msg)
                served.add(m.seq)
            elif m.get_type() == "MISSION_ACK":
                assert (m.target_system, m.target_component) == (245, 190)
                return m
    raise AssertionError(f"no MISSION_ACK (served {sorted(served)}, got {[x.get_type() for x in client.received[since:]]})")


def download(vehicle, client, mission_type=0, legacy=False):
    since = len(client.received)
    client.send(M.MAVLink_mission_request_list_message(1, 1, mission_type))
    count = vehicle.wait_message(client, "MISSION_COUNT", since=since)
    assert count.mission_type == mission_type
    got = []
    for seq in range(count.count):
        since = len(client.received)
        req = M.MAVLink_mission_request_message if legacy else M.MAVLink_mission_request_int_message
        client.send(req(1, 1, seq, mission_type))
        got.append(vehicle.wait_message(client, "MISSION_ITEM_INT", lambda m: m.seq == seq, since=since))
    client.send(M.MAVLink_mission_ack_message(1, 1, 0, mission_type))
    return got


def basic_mission(vehicle):
    x, y = latlon(vehicle, 2.0, 0.0)
    return [
        item(0, M.MAV_CMD_NAV_TAKEOFF, z=1.5),
        item(1, M.MAV_CMD_DO_CHANGE_SPEED, M.MAV_FRAME_MISSION, (1, 0.7, -1, 0)),
        item(2, M.MAV_CMD_NAV_WAYPOINT, params=(1.0, 0.3, 0, NAN), x=x, y=y, z=1.5),
        item(3, M.MAV_CMD_NAV_LOITER_TIME, params=(1.0, 0, 0, NAN), z=0.0),
        item(4, M.MAV_CMD_NAV_RETURN_TO_LAUNCH, M.MAV_FRAME_MISSION),
    ]


def test_mission_upload_download_clear_and_types(vehicle):
    g = vehicle.clients["gcs"]
    vehicle.run_until(lambda: vehicle.autopilot.commander.home_ned_m is not None, 20.0)
    items = basic_mission(vehicle)
    assert upload(vehicle, g, items).type == M.MAV_MISSION_ACCEPTED
    assert len(vehicle.autopilot.commander.mission) == 5  # take-off, waypoint, loiter, return + land
    back = download(vehicle, g)
    assert [(m.command, m.frame, m.x, m.y, m.z) for m in back] == [(i.command, i.frame, i.x, i.y, i.z) for i in items]
    assert back[0].current == 1 and not any(m.current for m in back[1:])
    assert [m.command for m in download(vehicle, g, legacy=True)] == [i.command for i in items]
    # Fence and rally: empty lists, clearing accepted, items refused.
    assert download(vehicle, g, mission_type=M.MAV_MISSION_TYPE_FENCE) == []
    fence = [item(0, M.MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION, params=(50, 0, 0, 0), mission_type=1)]
    assert upload(vehicle, g, fence, mission_type=1).type == M.MAV_MISSION_UNSUPPORTED
    since = len(g.received)
    g.send(M.MAVLink_mission_clear_all_message(1, 1, M.MAV_MISSION_TYPE_RALLY))
    ack = vehicle.wait_message(g, "MISSION_ACK", since=since)
    assert ack.type == 0 and ack.mission_type == M.MAV_MISSION_TYPE_RALLY
    assert len(vehicle.service.missions.items) == 5
    since = len(g.received)
    g.send(M.MAVLink_mission_clear_all_message(1, 1, 0))
    assert vehicle.wait_message(g, "MISSION_ACK", since=since).type == 0
    assert vehicle.service.missions.items == [] and vehicle.autopilot.commander.mission == []
    assert download(vehicle, g) == []
    # An out-of-range download request.
    since = len(g.received)
    g.send(M.MAVLink_mission_request_int_message(1, 1, 9, 0))
    assert vehicle.wait_message(g, "MISSION_ACK", since=since).type == M.MAV_MISSION_INVALID_SEQUENCE


@pytest.mark.parametrize("bad, result", [
    (lambda v, items: items.__setitem__(2, item(2, M.MAV_CMD_NAV_WAYPOINT, frame=M.MAV_FRAME_LOCAL_ENU, z=1.5)),
     M.MAV_MISSION_UNSUPPORTED_FRAME),
    (lambda v, items: items.__setitem__(2, item(2, M.MAV_CMD_NAV_LOITER_TURNS, z=1.5)), M.MAV_MISSION_UNSUPPORTED),
    (lambda v, items: items.__setitem__(2, item(2, M.MAV_CMD_NAV_WAYPOINT, x=950000000, y=1, z=1.5)),
     M.MAV_MISSION_INVALID_PARAM5_X),
    (lambda v, items: items.__setitem__(2, item(2, M.MAV_CMD_NAV_WAYPOINT, x=1, y=1850000000, z=1.5)),
     M.MAV_MISSION_INVALID_PARAM6_Y),
    (lambda v, items: items.__setitem__(2, item(2, M.MAV_CMD_NAV_WAYPOINT, *([None] * 0),
                                               params=(-1.0, 0, 0, NAN), x=latlon(v, 1, 0)[0], y=latlon(v, 1, 0)[1],
                                               z=1.5)), M.MAV_MISSION_INVALID_PARAM1),
    (lambda v, items: items.__setitem__(2, item(2, M.MAV_CMD_NAV_WAYPOINT, params=(0, -2.0, 0, NAN),
                                               x=latlon(v, 1, 0)[0], y=latlon(v, 1, 0)[1], z=1.5)),
     M.MAV_MISSION_INVALID_PARAM2),
    (lambda v, items: items.__setitem__(2, item(2, M.MAV_CMD_NAV_WAYPOINT, x=latlon(v, 1, 0)[0],
                                               y=latlon(v, 1, 0)[1], z=80.0)), M.MAV_MISSION_INVALID_PARAM7),
    (lambda v, items: items.__setitem__(2, item(2, M.MAV_CMD_NAV_WAYPOINT, x=latlon(v, 400, 0)[0],
                                               y=latlon(v, 400, 0)[1], z=2.0)), M.MAV_MISSION_INVALID_PARAM5_X),
    (lambda v, items: items.__setitem__(0, item(0, M.MAV_CMD_NAV_TAKEOFF, z=-3.0)), M.MAV_MISSION_INVALID_PARAM7),
    (lambda v, items: items.__setitem__(1, item(1, M.MAV_CMD_DO_CHANGE_SPEED, M.MAV_FRAME_MISSION, (1, 99, -1, 0))),
     M.MAV_MISSION_INVALID_PARAM2),
    (lambda v, items: items.__setitem__(3, item(3, MAV_CMD_MMC_FIGURE8, M.MAV_FRAME_MISSION, (3.0, 1.0, 1.0, 0.0),
                                               x=0, y=1, z=NAN)), M.MAV_MISSION_INVALID_PARAM1),  # infeasible
    (lambda v, items: items.__setitem__(3, item(3, MAV_CMD_MMC_FIGURE8, M.MAV_FRAME_MISSION, (0.4, 1.0, 1.0, 0.0),
                                               x=2, y=1, z=NAN)), M.MAV_MISSION_INVALID_PARAM5_X),
    (lambda v, items: items.__setitem__(3, item(3, MAV_CMD_MMC_FIGURE8, M.MAV_FRAME_MISSION, (0.4, 1.0, 3.0, 0.0),
                                               x=0, y=1, z=NAN)), M.MAV_MISSION_INVALID_PARAM3),  # into the ground
    (lambda v, items: items.__setitem__(2, item(2, M.MAV_CMD_NAV_WAYPOINT, params=(0, 0, 0, float("inf")),
                                               x=latlon(v, 1, 0)[0], y=latlon(v, 1, 0)[1], z=1.5)),
     M.MAV_MISSION_INVALID_PARAM4),
    (lambda v, items: items.__setitem__(3, item(3, M.MAV_CMD_DO_FIGURE_EIGHT, params=(0.0, 1.0, 1, NAN), z=2.0)),
     M.MAV_MISSION_INVALID_PARAM1),
    (lambda v, items: items.__setitem__(3, item(3, M.MAV_CMD_DO_FIGURE_EIGHT, params=(2.0, 3.0, 1, NAN), z=2.0)),
     M.MAV_MISSION_INVALID_PARAM2),
])
@pytest.mark.slow  # over 1.5 s: out of the unit tier
def test_mission_nack_keeps_previous_mission(vehicle, bad, result):
    g = vehicle.clients["gcs"]
    vehicle.run_until(lambda: vehicle.autopilot.commander.home_ned_m is not None, 20.0)
    good = basic_mission(vehicle)
    assert upload(vehicle, g, good).type == 0
    legs = list(vehicle.autopilot.commander.mission)
    items = list(good)
    bad(vehicle, items)
    ack = upload(vehicle, g, items)
    assert ack.type == result
    assert vehicle.autopilot.commander.mission == legs
    assert [m.command for m in download(vehicle, g)] == [i.command for i in good]
    assert any("mission rejected" in t.text or "mission upload failed" in t.text for t in g.of_type("STATUSTEXT"))


def test_mission_protocol_errors(vehicle):
    g, a = vehicle.clients["gcs"], vehicle.clients["api"]
    vehicle.run_until(lambda: vehicle.autopilot.commander.home_ned_m is not None, 20.0)
    items = basic_mission(vehicle)
    # Too many items.
    since = len(g.received)
    g.send(M.MAVLink_mission_count_message(1, 1, 10000, 0))
    assert vehicle.wait_message(g, "MISSION_ACK", since=since).type == M.MAV_MISSION_NO_SPACE
    # An unknown mission type.
    since = len(g.received)
    g.send(M.MAVLink_mission_count_message(1, 1, 1, 7))
    assert vehicle.wait_message(g, "MISSION_ACK", since=since).type == M.MAV_MISSION_UNSUPPORTED
    # An item out of sequence.
    ack = upload(vehicle, g, items, answer=lambda seq: items[seq] if seq < 2 else item(4, M.MAV_CMD_NAV_LAND))
    assert ack.type == M.MAV_MISSION_INVALID_SEQUENCE
    # A second client while an upload is in progress is denied; the first one finishes.
    g.send(M.MAVLink_mission_count_message(1, 1, len(items), 0))
    vehicle.run(0.05)
    since = len(a.received)
    a.send(M.MAVLink_mission_count_message(1, 1, 1, 0))
    assert vehicle.wait_message(a, "MISSION_ACK", since=since).type == M.MAV_MISSION_DENIED
    assert upload(vehicle, g, items).type == 0
    # The client stops answering: re-requested every second (of wall clock, here one that runs at
    # vehicle speed, whatever the simulation's real-time factor), then cancelled.
    offset = time.monotonic() - vehicle.time_s
    vehicle.wall = lambda: vehicle.time_s + offset
    since = len(g.received)
    g.send(M.MAVLink_mission_count_message(1, 1, len(items), 0))
    vehicle.wait_message(g, "MISSION_ACK", timeout_s=30.0, since=since)
    assert len(g.of_type("MISSION_REQUEST_INT", since)) == 5
    assert g.of_type("MISSION_ACK", since)[-1].type == M.MAV_MISSION_OPERATION_CANCELLED
    # Duplicates are ignored, the last item repeated after the ACK gets the ACK again.
    def twice(seq):
        g.send(items[seq])
        return items[seq]
    assert upload(vehicle, g, items, answer=twice).type == 0
    since = len(g.received)
    g.send(items[-1])
    assert vehicle.wait_message(g, "MISSION_ACK", since=since).type == 0
    # A client cancelling its upload.
    g.send(M.MAVLink_mission_count_message(1, 1, len(items), 0))
    vehicle.run(0.05)
    g.send(M.MAVLink_mission_ack_message(1, 1, M.MAV_MISSION_OPERATION_CANCELLED, 0))
    vehicle.run(0.05)
    assert vehicle.service.missions.upload is None


@pytest.mark.slow
def test_mission_flight_progress_set_current_and_denied_while_running(flying):
    v = flying
    g = v.clients["gcs"]
    c = v.autopilot.commander
    items = basic_mission(v)
    assert upload(v, g, items).type == 0
    since = len(g.received)
    assert send_command(v, g, M.MAV_CMD_MISSION_START, 0, 0).result == 0 and c.mode is Mode.MISSION
    assert send_command(v, g, M.MAV_CMD_MISSION_START, 0, 0, confirmation=1).result == 0  # retry: no restart
    assert upload(v, g, items).type == M.MAV_MISSION_DENIED  # the mission runs
    v.run_until(lambda: 2 in {m.seq for m in g.of_type("MISSION_ITEM_REACHED", since)}, 40.0, "waypoint reached")
    assert v.sim.plant.truth.position_ned_m[0] == pytest.approx(2.0, abs=0.3)
    v.run_until(lambda: c.mode is Mode.RETURN or (c.mode is Mode.MISSION and c.mission[c.mission_leg].index == 4),
                30.0, "return item")
    current = g.of_type("MISSION_CURRENT", since)
    assert [m.seq for m in current if m.mission_state == M.MISSION_STATE_ACTIVE][:1] == [0]
    assert {0, 2, 3} <= {m.seq for m in g.of_type("MISSION_ITEM_REACHED", since)}
    # MISSION_SET_CURRENT back to the waypoint: the running mission flies it again.
    g.send(M.MAVLink_mission_set_current_message(1, 1, 2))
    v.run(0.1)
    assert c.mode is Mode.MISSION and c.mission[c.mission_leg].index == 2
    assert g.of_type("MISSION_CURRENT")[-1].seq == 2
    since = len(g.received)
    g.send(M.MAVLink_mission_set_current_message(1, 1, 42))
    v.run(0.1)
    assert any("no mission item 42" in t.text for t in g.of_type("STATUSTEXT", since))
    # Pause (hold) and resume from the current item.
    assert send_command(v, g, M.MAV_CMD_DO_SET_MODE, 129, 4, 3).result == 0 and c.mode is Mode.HOLD
    assert g.of_type("MISSION_CURRENT")[-1].mission_state in (M.MISSION_STATE_PAUSED, M.MISSION_STATE_ACTIVE)
    assert send_command(v, g, M.MAV_CMD_DO_SET_MODE, 129, 4, 4).result == 0 and c.mode is Mode.MISSION
    v.run_until(lambda: not c.armed, 80.0, "mission flown to the end (return and land)")
    assert 4 in {m.seq for m in g.of_type("MISSION_ITEM_REACHED", since)}


def test_figure8_items_build_the_paper_reference(flying):
    from firmware_py.navigation.trajectory import Figure8

    v = flying
    g = v.clients["gcs"]
    c = v.autopilot.commander
    x, y = latlon(v, 0.0, 0.0)
    items = [
        item(0, MAV_CMD_MMC_FIGURE8, M.MAV_FRAME_MISSION, (0.4, 1.0, 1.0, 0.0), x=0, y=2, z=NAN),
        item(1, M.MAV_CMD_DO_FIGURE_EIGHT, params=(3.0, 1.0, 1.0, NAN), x=x, y=y, z=2.0),
    ]
    assert upload(v, g, items).type == 0
    back = download(v, g)
    assert (back[0].command, back[0].x, back[0].y, math.isnan(back[0].z)) == (31010, 0, 2, True)
    assert send_command(v, g, M.MAV_CMD_MISSION_START, 0, 0).result == 0
    v.run(0.05)
    ref = c.reference.parts[-1]
    assert isinstance(ref, Figure8) and ref.plane == "vertical" and ref.loops == 2.0
    assert ref.omega == pytest.approx(0.4)
    assert ref.a1 == 1.0 and ref.a2 == 1.0 and ref.heading == 0.0 and ref.h_axis == pytest.approx((0.0, 1.0, 0.0))
    assert ref.centre == pytest.approx(c.point.position, abs=0.01)
    # Skip to the standard item: a horizontal figure-8 about the given centre, at the mission speed.
    g.send(M.MAVLink_mission_set_current_message(1, 1, 1))
    v.run(0.05)
    ref = c.reference.parts[-1]
    speed = v.autopilot.params["MPC_XY_CRUISE"]
    assert ref.plane == "horizontal" and ref.a1 == 3.0 and ref.a2 == 1.0
    assert ref.omega == pytest.approx(speed / math.sqrt(9.0 + 4.0))
    assert ref.h_axis == pytest.approx((1.0, 0.0, 0.0), abs=1e-9)  # major axis north (orientation NaN)
    assert ref.centre[2] == pytest.approx(c.home_ned_m[2] - 2.0, abs=1e-6)


def test_mavsdk_style_items_and_unknown_do_items_are_accepted(vehicle):
    g = vehicle.clients["gcs"]
    vehicle.run_until(lambda: vehicle.autopilot.commander.home_ned_m is not None, 20.0)
    x, y = latlon(vehicle, 1.0, 1.0)
    items = [
        item(0, M.MAV_CMD_NAV_WAYPOINT, M.MAV_FRAME_GLOBAL_RELATIVE_ALT, (NAN, 1.0, 0, NAN), x=x, y=y, z=2.0),
        item(1, M.MAV_CMD_DO_MOUNT_CONTROL, M.MAV_FRAME_MISSION, (0, 0, 0, 0)),
        item(2, M.MAV_CMD_NAV_WAYPOINT, M.MAV_FRAME_GLOBAL, (0, 1.0, 0, 90.0), x=x, y=y,
             z=vehicle.autopilot.home.alt_m + 2.5),
        item(3, M.MAV_CMD_NAV_LAND, M.MAV_FRAME_GLOBAL_RELATIVE_ALT, (0, 0, 0, NAN), x=x, y=y),
    ]
    assert upload(vehicle, g, items).type == 0
    legs = vehicle.autopilot.commander.mission
    assert [leg.index for leg in legs] == [0, 2, 3, 3]
    stored = [MissionItem.from_message(i) for i in items]
    assert [repr(i) for i in vehicle.service.missions.items] == [repr(i) for i in stored]


# ---------------------------------------------------------------------------------- offboard
def setpoint(mask, frame=M.MAV_FRAME_LOCAL_NED, pos=(0.0, 0.0, 0.0), vel=(0.0, 0.0, 0.0), acc=(0.0, 0.0, 0.0),
             yaw=0.0, yaw_rate=0.0):
    return M.MAVLink_set_position_target_local_ned_message(0, 1, 1, frame, mask, *pos, *vel, *acc, yaw, yaw_rate)


POSITION_ONLY = 0b100111111000  # 0x9F8: position and yaw (MAVSDK set_position_ned)
VELOCITY_ONLY = 0b100111000111  # velocity and yaw


def stream(vehicle, client, msg_fn, seconds, rate_hz=20.0):
    for _ in range(int(seconds * rate_hz)):
        client.send(msg_fn())
        vehicle.run(1.0 / rate_hz)


def test_offboard_type_mask_and_fallback_to_hold(flying):
    v = flying
    a = v.clients["api"]
    c = v.autopilot.commander
    assert send_command(v, a, M.MAV_CMD_DO_SET_MODE, 129, 6, 0).result == M.MAV_RESULT_DENIED  # no set-point yet
    here = c.point.position
    target = (here[0] + 1.0, here[1], here[2])
    a.send(setpoint(POSITION_ONLY, pos=target, yaw=0.3))
    v.run(0.05)
    assert send_command(v, a, M.MAV_CMD_DO_SET_MODE, 129, 6, 0).result == 0 and c.mode is Mode.OFFBOARD
    # A position step is flown along a smooth path (no overshoot), then held.
    peak = []
    for _ in range(50):
        stream(v, a, lambda: setpoint(POSITION_ONLY, pos=target, yaw=0.3), 0.1)
        peak.append(c.point.position[0])
    p = c.point
    assert max(peak) <= target[0] + 1e-9
    assert p.position == pytest.approx(target, abs=1e-5) and p.velocity == pytest.approx((0.0, 0.0, 0.0), abs=1e-9)
    assert p.yaw == pytest.approx(0.3)
    # Velocity only: the reference position integrates the velocity, z held.
    start = c.point.position
    stream(v, a, lambda: setpoint(VELOCITY_ONLY, vel=(0.0, 0.5, 0.0), yaw=0.3), 2.0)
    p = c.point
    assert p.velocity == (0.0, 0.5, 0.0)
    assert p.position[1] - start[1] == pytest.approx(1.0, abs=0.06) and p.position[2] == pytest.approx(start[2])
    # Body-frame velocity at yaw 0.3: forward is rotated into NED; yaw rate integrates the yaw.
    mask = 0b010111000111  # velocity and yaw rate
    stream(v, a, lambda: setpoint(mask, frame=M.MAV_FRAME_BODY_NED, vel=(0.4, 0.0, 0.0), yaw_rate=0.1), 1.0)
    p = c.point
    yaw = v.autopilot.estimate.euler_rad[2]
    assert p.velocity[0] == pytest.approx(0.4 * math.cos(yaw), abs=0.02)
    assert p.velocity[1] == pytest.approx(0.4 * math.sin(yaw), abs=0.02)
    assert p.yaw_rate == pytest.approx(0.1) and p.yaw == pytest.approx(0.3 + 0.1 * 0.95, abs=0.02)
    refused = v.service.counters.get("set-point refused", 0)
    a.send(setpoint(POSITION_ONLY | 512, pos=target))  # force: unsupported
    a.send(setpoint(POSITION_ONLY, frame=M.MAV_FRAME_GLOBAL_INT, pos=target))  # wrong frame
    a.send(setpoint(POSITION_ONLY, pos=(NAN, 0.0, -1.0)))  # NaN not masked out
    v.run(0.05)
    assert v.service.counters["set-point refused"] == refused + 3
    # Set-points stop: hold after COM_OF_LOSS_T (0.5 s of vehicle time).
    v.run(0.4)
    assert c.mode is Mode.OFFBOARD
    v.run(0.2)
    assert c.mode is Mode.HOLD
    assert any("offboard set-points stopped" in t.text for t in a.of_type("STATUSTEXT"))
