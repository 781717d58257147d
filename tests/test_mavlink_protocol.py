"""Ground-station protocol tests with a raw pymavlink client against the in-process vehicle.

The vehicle is stepped by the test (vehicle time), the client talks real UDP on loopback.
Covers identity, telemetry, commands and parameters; missions and offboard are in test_mavlink_missions.py.
"""

from __future__ import annotations

import json
import math
import struct
import time

import pytest

from firmware_py.commander import Mode
from firmware_py.interface.geodesy import ned_to_geodetic
from firmware_py.mavlink.dialect import mavlink as M
from firmware_py.mavlink.modes import MODES
from firmware_py.mavlink.telemetry import CAPABILITIES, DEFAULT_RATES_HZ
from firmware_py.mavlink.service import BUNDLE_PERIOD_US

from support.gcs_harness import Client, ack_of, make_vehicle, param_store, send_command

NAN = float("nan")


# ---------------------------------------------------------------------------------- identity
def test_heartbeat_identity_and_first_contact(vehicle):
    g, a = vehicle.clients["gcs"], vehicle.clients["api"]
    vehicle.run(1.2)
    for client in (g, a):  # both links sent first, before hearing anything
        hb = client.of_type("HEARTBEAT")[-1]
        assert (hb.get_srcSystem(), hb.get_srcComponent()) == (1, 1)
        assert hb.type == M.MAV_TYPE_COAXIAL and hb.autopilot == M.MAV_AUTOPILOT_GENERIC
        assert hb.base_mode & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        assert not hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED
        assert hb.custom_mode == (4 << 16) | (1 << 24)  # AUTO.READY
        assert hb.get_msgbuf()[0] == 0xFD  # MAVLink 2
    assert vehicle.clients["gcs"].of_type("HEARTBEAT")[-1].system_status == M.MAV_STATE_STANDBY


def test_instance_offsets_system_id_and_ports():
    from firmware_py.mavlink import default_links

    links = default_links(instance=3)
    assert links[0].local[1] == 18573 and links[0].remote[1] == 14550
    assert links[1].local[1] == 14583 and links[1].remote[1] == 14543
    v = make_vehicle(instance=2)
    try:
        v.run(0.3)
        assert v.clients["gcs"].of_type("HEARTBEAT")[-1].get_srcSystem() == 3
    finally:
        v.close()


def test_autopilot_version_capabilities_and_answers_whoever_talks(vehicle):
    stranger = Client(sysid=250, compid=191)
    try:
        stranger.target = vehicle.service.link("gcs").local_address
        vehicle.clients["stranger"] = stranger
        since = len(stranger.received)
        stranger.command_long(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
        ack = ack_of(vehicle, stranger, M.MAV_CMD_REQUEST_MESSAGE, since)
        assert ack.result == M.MAV_RESULT_ACCEPTED and (ack.target_system, ack.target_component) == (250, 191)
        version = vehicle.wait_message(stranger, "AUTOPILOT_VERSION", since=since)
        for cap in ("MAVLINK2", "MISSION_INT", "COMMAND_INT", "PARAM_ENCODE_BYTEWISE", "SET_POSITION_TARGET_LOCAL_NED"):
            assert version.capabilities & getattr(M, "MAV_PROTOCOL_CAPABILITY_" + cap)
        assert version.capabilities == CAPABILITIES
        vehicle.run(1.1)  # the stranger now gets the telemetry too
        assert stranger.of_type("HEARTBEAT", since) and stranger.of_type("ATTITUDE", since)
    finally:
        del vehicle.clients["stranger"]
        stranger.close()


def test_available_modes_match_heartbeat_encoding(vehicle):
    g = vehicle.clients["gcs"]
    since = len(g.received)
    g.command_long(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_AVAILABLE_MODES, 0)
    vehicle.run(0.1)
    modes = g.of_type("AVAILABLE_MODES", since)
    assert [m.mode_index for m in modes] == list(range(1, len(MODES) + 1))
    names = {m.mode_name: m.custom_mode for m in modes}
    assert names["Hold"] == (4 << 16) | (3 << 24) and names["Offboard"] == 6 << 16
    assert names["Mission"] == (4 << 16) | (4 << 24)


# ---------------------------------------------------------------------------------- telemetry
def test_streams_rates_interval_and_request_message(vehicle):
    g, a = vehicle.clients["gcs"], vehicle.clients["api"]

    def flushed() -> None:  # what the service holds for its next bundle, received now (counts at window edges)
        vehicle.service.flush()
        g.drain()
        a.drain()

    vehicle.run(3.0)
    flushed()
    since = len(g.received)
    vehicle.run(2.0)
    flushed()
    counts = {name: len(g.of_type(name, since)) for name in
              ("ATTITUDE", "ATTITUDE_QUATERNION", "GLOBAL_POSITION_INT", "LOCAL_POSITION_NED", "SYS_STATUS",
               "EXTENDED_SYS_STATE", "BATTERY_STATUS", "VFR_HUD", "GPS_RAW_INT", "POSITION_TARGET_LOCAL_NED",
               "ACTUATOR_OUTPUT_STATUS", "SERVO_OUTPUT_RAW", "MISSION_CURRENT", "HEARTBEAT")}
    assert 39 <= counts["ATTITUDE"] <= 41 and 39 <= counts["ATTITUDE_QUATERNION"] <= 41
    assert 19 <= counts["GLOBAL_POSITION_INT"] <= 21 and 19 <= counts["LOCAL_POSITION_NED"] <= 21
    assert 2 <= counts["SYS_STATUS"] <= 3 and 2 <= counts["EXTENDED_SYS_STATE"] <= 3
    assert 2 <= counts["BATTERY_STATUS"] <= 3 and 7 <= counts["VFR_HUD"] <= 9 and counts["GPS_RAW_INT"] >= 8
    assert counts["POSITION_TARGET_LOCAL_NED"] >= 19 and counts["ACTUATOR_OUTPUT_STATUS"] >= 39
    assert counts["MISSION_CURRENT"] >= 2 and counts["HEARTBEAT"] >= 2
    # 50 Hz of ATTITUDE on the GCS link only (asked off its 20 ms grid); LOCAL_POSITION_NED off.
    while vehicle.service.vehicle_time_us % 20000 != 4000:
        vehicle.run(0.004)
    assert send_command(vehicle, g, M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_ATTITUDE, 20000).result == 0
    assert send_command(vehicle, g, M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_LOCAL_POSITION_NED, -1).result == 0
    flushed()
    since_g, since_a = len(g.received), len(a.received)
    vehicle.run(1.0)
    flushed()
    assert 49 <= len(g.of_type("ATTITUDE", since_g)) <= 51
    assert 19 <= len(a.of_type("ATTITUDE", since_a)) <= 21
    # Whenever they were requested, streams keep to the multiples of their interval (frames are 4 ms apart).
    assert all(m.time_boot_ms % 20 == 0 for m in g.of_type("ATTITUDE", since_g)[1:])
    assert all(m.time_boot_ms % 50 < 4 for m in a.of_type("ATTITUDE", since_a)[1:])  # the first 4 ms frame on or after
    assert not g.of_type("LOCAL_POSITION_NED", since_g)
    since = len(g.received)
    g.command_long(M.MAV_CMD_GET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_ATTITUDE)
    assert vehicle.wait_message(g, "MESSAGE_INTERVAL", since=since).interval_us == 20000
    # Back to the default rate, a one-shot request, and unknowns.
    assert send_command(vehicle, g, M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_ATTITUDE, 0).result == 0
    since = len(g.received)
    g.command_long(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_SYSTEM_TIME, 1e6)
    vehicle.run(1.5)
    assert g.of_type("SYSTEM_TIME", since)
    assert send_command(vehicle, g, M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE).result == 0
    assert send_command(vehicle, g, M.MAV_CMD_SET_MESSAGE_INTERVAL, 9999, 1000).result == M.MAV_RESULT_UNSUPPORTED
    for msg_id in (397, 395, 12345):  # COMPONENT_METADATA, COMPONENT_INFORMATION (QGC asks), unknown
        assert send_command(vehicle, g, M.MAV_CMD_REQUEST_MESSAGE, msg_id).result == M.MAV_RESULT_UNSUPPORTED


def test_streamed_messages_framed_from_wire_values_are_pymavlinks_bytes(flying):
    from firmware_py.mavlink.link import wire_values
    from firmware_py.mavlink.telemetry import DEFAULT_RATES_HZ
    from firmware_py.interface.framing import Packer

    telemetry = flying.service.telemetry
    mav = M.MAVLink(None, srcSystem=1, srcComponent=1)
    packer = Packer(1, 1)
    framed = []
    for msg_id in sorted(set(DEFAULT_RATES_HZ) | set(telemetry.builders)):
        msg = telemetry.build(msg_id)
        wire = wire_values(msg) if msg is not None else None
        if wire is None:
            continue
        for seq in (0, 77, 255):
            mav.seq = packer.seq = seq
            assert packer.pack([(msg_id, wire)]) == msg.pack(mav), msg.get_type()
        framed.append(msg_id)
    assert set(DEFAULT_RATES_HZ) <= set(framed)  # every default stream takes the fast path


def test_streams_built_as_wire_values_hold_the_named_fields(flying):
    from firmware_py.mavlink.link import wire_values
    from firmware_py.interface.framing import pymavlink_message

    v = flying
    v.run(0.5)
    t = v.service.telemetry
    est, ref, cmd = v.autopilot.estimate, v.autopilot.reference, v.autopilot.command
    boot = int(v.service.vehicle_time_us // 1000)
    n, e, d = est.position_ned_m
    lat, lon, alt = ned_to_geodetic(v.autopilot.home, n, e, d)
    home = v.autopilot.commander.home_ned_m
    expected = {
        M.MAVLINK_MSG_ID_ATTITUDE: M.MAVLink_attitude_message(
            time_boot_ms=boot, roll=est.euler_rad[0], pitch=est.euler_rad[1], yaw=est.euler_rad[2],
            rollspeed=est.angular_velocity_frd_rad_s[0], pitchspeed=est.angular_velocity_frd_rad_s[1],
            yawspeed=est.angular_velocity_frd_rad_s[2]),
        M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: M.MAVLink_attitude_quaternion_message(
            time_boot_ms=boot, q1=est.quaternion_wxyz[0], q2=est.quaternion_wxyz[1], q3=est.quaternion_wxyz[2],
            q4=est.quaternion_wxyz[3], rollspeed=est.angular_velocity_frd_rad_s[0],
            pitchspeed=est.angular_velocity_frd_rad_s[1], yawspeed=est.angular_velocity_frd_rad_s[2],
            repr_offset_q=[0.0] * 4),
        M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: M.MAVLink_global_position_int_message(
            time_boot_ms=boot, lat=round(lat * 1e7), lon=round(lon * 1e7), alt=round(alt * 1000.0),
            relative_alt=round((home[2] - d) * 1000.0), vx=round(est.velocity_ned_m_s[0] * 100.0),
            vy=round(est.velocity_ned_m_s[1] * 100.0), vz=round(est.velocity_ned_m_s[2] * 100.0),
            hdg=round(math.degrees(est.euler_rad[2]) % 360.0 * 100.0)),
        M.MAVLINK_MSG_ID_LOCAL_POSITION_NED: M.MAVLink_local_position_ned_message(
            time_boot_ms=boot, x=n, y=e, z=d, vx=est.velocity_ned_m_s[0], vy=est.velocity_ned_m_s[1],
            vz=est.velocity_ned_m_s[2]),
        M.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED: M.MAVLink_position_target_local_ned_message(
            time_boot_ms=boot, coordinate_frame=M.MAV_FRAME_LOCAL_NED, type_mask=0, x=ref.position[0],
            y=ref.position[1], z=ref.position[2], vx=ref.velocity[0], vy=ref.velocity[1], vz=ref.velocity[2],
            afx=ref.acceleration[0], afy=ref.acceleration[1], afz=ref.acceleration[2], yaw=ref.yaw,
            yaw_rate=ref.yaw_rate),
        M.MAVLINK_MSG_ID_ACTUATOR_OUTPUT_STATUS: M.MAVLink_actuator_output_status_message(
            time_usec=int(v.service.vehicle_time_us), active=0xFF,
            actuator=[*cmd.rotor_speed_rad_s, *cmd.mass_position_m, *est.rotor_speed_rad_s, *est.mass_position_m]
            + [0.0] * 24),
    }
    assert set(expected) <= set(t.wire_builders)
    for msg_id, msg in expected.items():
        wire = t.wire_builders[msg_id]()
        assert wire == tuple(wire_values(msg)), msg.get_type()
        assert pymavlink_message(msg_id, wire).to_dict() == msg.to_dict()
        assert t.build(msg_id).to_dict() == msg.to_dict()  # the pymavlink builder is the same message
    # the streams built as constructor arguments: their wire values are those of the pymavlink message
    others = set(t.wire_builders) - set(expected)
    assert {M.MAVLINK_MSG_ID_SYS_STATUS, M.MAVLINK_MSG_ID_BATTERY_STATUS, M.MAVLINK_MSG_ID_GPS_RAW_INT,
            M.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW} <= others
    for msg_id in others:
        msg, wire = t.build(msg_id), t.wire_builders[msg_id]()
        if msg is None:
            assert wire is None
            continue
        assert wire == tuple(wire_values(msg)), msg.get_type()
        assert pymavlink_message(msg_id, wire).to_dict() == msg.to_dict()


def test_the_queued_truth_leads_the_streams_of_its_poll(flying):
    """It is a frame older than the streams: a sample-and-hold recorder takes each value at the
    vehicle time it has reached, so the truth must come first."""
    v = flying
    g = v.clients["gcs"]
    v.service.flush()
    g.drain()
    t = v.service.telemetry
    for table in t.streams.values():
        for entry in table.values():
            entry[1] = None  # every stream due at the next poll
    t._next_due_us = -math.inf
    before = len(g.received)
    v.service.queue_wire(*_truth_wire(v))
    v.run(BUNDLE_PERIOD_US * 1e-6)  # to the bundle's flush
    new = [m.get_type() for m in g.received[before:]]
    assert new[0] == "HIL_STATE_QUATERNION" and len(new) > 5 and "ATTITUDE" in new


def test_a_polls_broadcasts_share_datagrams_and_replies_go_at_once(flying):
    from firmware_py.mavlink.link import BUNDLE_BYTES

    v = flying
    g = v.clients["gcs"]
    v.service.flush()
    g.drain()
    link = v.service.link("gcs")
    sizes = []
    sendto = link.sock.sendto
    link.sock = _Spy(link.sock, lambda data, dest: sizes.append(len(data)))
    try:
        before = (link.counters.tx_messages, link.counters.tx_datagrams, len(g.received))
        v.service.queue_wire(*_truth_wire(v))
        v.run(1.0)
        v.service.flush()
        g.drain()
        messages = link.counters.tx_messages - before[0]
        datagrams = link.counters.tx_datagrams - before[1]
        new = g.received[before[2]:]
        # Every frame of a poll (streams, the queued truth) left together: far fewer datagrams.
        assert len(new) == messages > 3 * datagrams and datagrams == len(sizes)
        assert max(sizes) <= BUNDLE_BYTES
        assert [m.get_type() for m in new].count("HIL_STATE_QUATERNION") == 1
        seqs = [m.get_seq() for m in new]
        assert all((b - a) % 256 == 1 for a, b in zip(seqs, seqs[1:]))  # in order, none lost
        # A burst larger than one datagram is cut at frame boundaries.
        link.begin_bundle()
        for _ in range(60):
            link.send(M.MAVLink_statustext_message(M.MAV_SEVERITY_INFO, b"x" * 50))
        sizes.clear()
        link.flush_bundle()
        assert len(sizes) > 1 and max(sizes) <= BUNDLE_BYTES
        assert [m.get_type() for m in g.drain()] == ["STATUSTEXT"] * 60
    finally:
        link.sock = link.sock.inner
    assert link.sock.sendto == sendto
    # A reply to one peer is not held for the poll's end.
    link.begin_bundle()
    since = len(g.received)
    g.command_long(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
    deadline = time.monotonic() + 2.0
    while not g.of_type("COMMAND_ACK", since) and time.monotonic() < deadline:
        for msg, addr, _ in link.receive(time.monotonic()):
            v.service._handle(link, addr, msg)
        g.drain()
    link.flush_bundle()
    assert g.of_type("COMMAND_ACK", since)


def test_broadcasts_leave_on_the_bundle_grid_at_the_default_rates():
    """Held frames leave on the 50 ms grid of vehicle time (the 20 Hz streams at once, nothing
    held longer than a period), at the documented rates; with the vehicle time stalled, by the
    wall clock."""
    wall = [100.0]
    v = make_vehicle(clients=("gcs",), wall=lambda: wall[0])
    g = v.clients["gcs"]
    link = v.service.link("gcs")
    sent = []  # (vehicle time us at the sendto, datagram)
    link.sock = _Spy(link.sock, lambda data, dest: sent.append((v.service.vehicle_time_us, data)))
    try:
        v.run(3.0)
        assert sent
        period = BUNDLE_PERIOD_US
        announced = {"HOME_POSITION", "MISSION_CURRENT"}  # streams also sent when they change
        streams = {M.mavlink_map[i].msgname for i in DEFAULT_RATES_HZ} - announced | {"HIL_STATE_QUATERNION"}
        parser = M.MAVLink(None)
        attitude, on_grid = [], 0
        for k, (t_us, data) in enumerate(sent):
            types = []
            for msg in parser.parse_buffer(data) or []:
                types.append(msg.get_type())
                if msg.get_type() == "ATTITUDE":
                    attitude.append(msg.time_boot_ms * 1000)
                    assert msg.time_boot_ms * 1000 == t_us  # the 20 Hz streams leave at once
                if hasattr(msg, "time_boot_ms"):
                    assert t_us - period < msg.time_boot_ms * 1000 <= t_us  # nothing held longer than a period
            if t_us % period < 4000:
                on_grid += 1
            else:  # off the grid only with an announcement (the first poll flushes too)
                assert k == 0 or set(types) - streams, (t_us, types)
        assert on_grid <= 3.0 * 1e6 / period + 1
        assert {b - a for a, b in zip(attitude, attitude[1:])} <= {48_000, 52_000}  # 50 ms on 4 ms frames
        assert len(attitude) in (60, 61)  # 20 Hz over the 3 s
        # An announcement leaves with its poll, with what was held.
        v.step(1)
        count = len(sent)
        v.service.statustext(M.MAV_SEVERITY_INFO, "at once")
        v.step(1)
        assert len(sent) == count + 1 and b"at once" in sent[-1][1]
        # The vehicle stops: what is held still leaves, by the wall clock.
        v.service.queue_wire(*_truth_wire(v))
        v.service.poll(wall[0])
        assert len(sent) == count + 1
        wall[0] += BUNDLE_PERIOD_US * 1e-6
        v.service.poll(wall[0])
        assert len(sent) == count + 2 and any(m.get_type() == "HIL_STATE_QUATERNION"
                                              for m in M.MAVLink(None).parse_buffer(sent[-1][1]))
    finally:
        link.sock = link.sock.inner
        v.close()



def test_the_ground_truth_goes_only_to_links_that_asked_at_their_interval(vehicle):
    """HIL_STATE_QUATERNION (the SITL's ground truth) is forwarded to a link only after it asked
    with SET_MESSAGE_INTERVAL, each sample at most once per its interval; unasked, the truth is
    not even encoded."""
    from firmware_py.autopilot_main import TruthForwarder

    v = vehicle
    g, a = v.clients["gcs"], v.clients["api"]
    reads = []
    current = {"values": None}

    class Software:  # what the forwarder reads of the flight software
        @property
        def truth_message(self):
            reads.append(1)
            return current["values"]

    forwarder = TruthForwarder(v.service, Software())
    _, values = _truth_wire(v)
    t0 = (v.service.vehicle_time_us // 100_000 + 1) * 100_000

    def samples(count: int, start_us: int) -> None:  # new truth samples 24 ms apart, each with a poll
        for k in range(count):
            current["values"] = (start_us + 24_000 * k, *values[1:])
            forwarder(Software(), None, None)
            v.step()
        v.service.flush()
        g.drain()
        a.drain()

    def truths(client, since):
        return [m.time_usec for m in client.of_type("HIL_STATE_QUATERNION", since)]

    v.run(0.5)
    since_g, since_a = len(g.received), len(a.received)
    samples(10, t0)
    assert truths(g, since_g) == truths(a, since_a) == [] and not reads  # nobody asked: not even encoded
    assert send_command(v, g, M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_HIL_STATE_QUATERNION, 20_000).result \
        == M.MAV_RESULT_ACCEPTED
    assert send_command(v, a, M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_HIL_STATE_QUATERNION, 100_000).result \
        == M.MAV_RESULT_ACCEPTED
    since_g, since_a = len(g.received), len(a.received)
    samples(10, t0 + 1_000_000)
    start = t0 + 1_000_000
    assert truths(g, since_g) == [start + 24_000 * k for k in range(10)]  # 20 ms: every sample (24 ms apart)
    assert truths(a, since_a) == [start, start + 120_000, start + 216_000]  # 100 ms: on its grid
    # GET_MESSAGE_INTERVAL reports each link's own interval; -1 and 0 (its default) turn it off.
    since = len(a.received)
    send_command(v, a, M.MAV_CMD_GET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_HIL_STATE_QUATERNION)
    assert v.wait_message(a, "MESSAGE_INTERVAL", since=since).interval_us == 100_000
    send_command(v, g, M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_HIL_STATE_QUATERNION, -1)
    send_command(v, a, M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_HIL_STATE_QUATERNION, 0)
    since = len(g.received)
    send_command(v, g, M.MAV_CMD_GET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_HIL_STATE_QUATERNION)
    assert v.wait_message(g, "MESSAGE_INTERVAL", since=since).interval_us == -1
    since_g, since_a, count = len(g.received), len(a.received), len(reads)
    samples(5, t0 + 2_000_000)
    assert truths(g, since_g) == truths(a, since_a) == [] and len(reads) == count

class _Spy:
    """A socket whose sendto reports each datagram first."""

    def __init__(self, inner, on_send):
        self.inner = inner
        self._on_send = on_send

    def sendto(self, data, dest):
        self._on_send(data, dest)
        return self.inner.sendto(data, dest)

    def __getattr__(self, name):
        return getattr(self.inner, name)


def _truth_wire(v):
    from firmware_py.interface.ids import ID_HIL_STATE_QUATERNION
    from firmware_py.interface.hil_codec import truth_message

    return ID_HIL_STATE_QUATERNION, truth_message(v.sim.plant.truth, v.autopilot.home)[1]


def test_telemetry_content_in_flight(flying):
    v = flying
    g = v.clients["gcs"]
    since = len(g.received)
    v.run(1.0)
    est = v.autopilot.estimate
    truth = v.sim.plant.truth
    home = v.autopilot.commander.home_ned_m
    pos = g.of_type("GLOBAL_POSITION_INT", since)[-1]
    lat, lon, alt = ned_to_geodetic(v.autopilot.home, *est.position_ned_m)
    assert pos.lat == pytest.approx(lat * 1e7, abs=20) and pos.lon == pytest.approx(lon * 1e7, abs=20)
    assert pos.relative_alt / 1000.0 == pytest.approx(home[2] - truth.position_ned_m[2], abs=0.1)
    assert pos.relative_alt / 1000.0 == pytest.approx(1.5, abs=0.15)
    local = g.of_type("LOCAL_POSITION_NED", since)[-1]
    assert local.z == pytest.approx(truth.position_ned_m[2], abs=0.1)
    att = g.of_type("ATTITUDE", since)[-1]
    q = g.of_type("ATTITUDE_QUATERNION", since)[-1]
    assert abs(att.roll) < 0.1 and abs(att.pitch) < 0.1
    assert math.hypot(q.q1, q.q2, q.q3, q.q4) == pytest.approx(1.0, abs=1e-5)
    assert g.of_type("EXTENDED_SYS_STATE", since)[-1].landed_state == M.MAV_LANDED_STATE_IN_AIR
    hb = g.of_type("HEARTBEAT", since)[-1]
    assert hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED and hb.system_status == M.MAV_STATE_ACTIVE
    assert hb.custom_mode == (4 << 16) | (3 << 24)  # AUTO.LOITER = hold
    sys = g.of_type("SYS_STATUS", since)[-1]
    for bit in ("SENSOR_3D_GYRO", "SENSOR_3D_ACCEL", "SENSOR_3D_MAG", "SENSOR_GPS", "AHRS", "PREARM_CHECK",
                "SENSOR_VISION_POSITION"):
        flag = getattr(M, "MAV_SYS_STATUS_" + bit)
        assert sys.onboard_control_sensors_present & flag and sys.onboard_control_sensors_health & flag, bit
    target = g.of_type("POSITION_TARGET_LOCAL_NED", since)[-1]
    assert target.z == pytest.approx(home[2] - 1.5, abs=1e-3)
    act = g.of_type("ACTUATOR_OUTPUT_STATUS", since)[-1]
    hover = v.autopilot.airframe.hover_rotor_speed_rad_s
    assert act.actuator[0] == pytest.approx(hover, rel=0.1) and act.actuator[4] == pytest.approx(hover, rel=0.1)
    assert abs(act.actuator[2]) < 0.05 and abs(act.actuator[6]) < 0.05
    servo = g.of_type("SERVO_OUTPUT_RAW", since)[-1]
    assert 1500 < servo.servo1_raw < 2000 and 1400 < servo.servo3_raw < 1600
    gps = g.of_type("GPS_RAW_INT", since)[-1]
    assert gps.fix_type >= 3 and gps.satellites_visible > 0
    home_msg = g.of_type("HOME_POSITION")[-1]
    assert home_msg.z == pytest.approx(home[2], abs=1e-4)
    vfr = g.of_type("VFR_HUD", since)[-1]
    assert 20 < vfr.throttle < 80 and vfr.alt == pytest.approx(alt, abs=0.2)


def test_battery_drains_with_rotor_power(vehicle):
    g = vehicle.clients["gcs"]
    vehicle.run(2.0)
    idle = g.of_type("BATTERY_STATUS")[-1]
    assert idle.voltages[0] == pytest.approx(16800, abs=50) and idle.voltages[1] == 65535
    assert idle.battery_remaining == 100
    vehicle.arm_and_take_off(1.5)
    state = vehicle.service.battery.state
    d = vehicle.autopilot.airframe.drag_torque_coeff_n_m_s2
    expect = 2 * d * vehicle.autopilot.airframe.hover_rotor_speed_rad_s ** 3 / 0.7 + 5.0
    assert state.power_w == pytest.approx(expect, rel=0.15)
    used = state.consumed_mah
    vehicle.run(5.0)
    drawn = vehicle.service.battery.state.consumed_mah - used
    assert drawn == pytest.approx(state.current_a * 5.0 / 3.6, rel=0.1)
    flying = g.of_type("BATTERY_STATUS")[-1]
    assert flying.current_battery > 3000 and flying.current_consumed > 0 and flying.voltages[0] < idle.voltages[0]


# ---------------------------------------------------------------------------------- commands
def test_unknown_and_misdirected_commands(vehicle):
    g = vehicle.clients["gcs"]
    vehicle.step()
    result = send_command(vehicle, g, M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_HOME_POSITION).result
    assert result == M.MAV_RESULT_TEMPORARILY_REJECTED  # no home before the estimate converges
    assert send_command(vehicle, g, 31999).result == M.MAV_RESULT_UNSUPPORTED
    since = len(g.received)
    g.command_int(31999)
    assert ack_of(vehicle, g, 31999, since).result == M.MAV_RESULT_UNSUPPORTED
    since = len(g.received)
    g.command_long(M.MAV_CMD_COMPONENT_ARM_DISARM, 1, target=(7, 1))
    g.command_long(M.MAV_CMD_COMPONENT_ARM_DISARM, 1, target=(1, 50))
    vehicle.run(0.3)
    assert not g.of_type("COMMAND_ACK", since) and not vehicle.autopilot.commander.armed
    assert vehicle.service.counters["wrong target system"] == 1
    assert vehicle.service.counters["wrong target component"] == 1


def test_arm_prearm_force_disarm_and_idempotence(vehicle):
    g = vehicle.clients["gcs"]
    vehicle.run(0.1)
    since = len(g.received)
    ack = send_command(vehicle, g, M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    assert ack.result == M.MAV_RESULT_DENIED  # estimator not converged yet
    assert any("arming denied" in t.text for t in g.of_type("STATUSTEXT", since))
    c = vehicle.autopilot.commander
    vehicle.run_until(lambda: vehicle.autopilot.estimate.converged, 20.0)
    assert send_command(vehicle, g, M.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == 0 and c.armed
    # A retry (confirmation 1) and a repeat are both ACCEPTED without side effects.
    assert send_command(vehicle, g, M.MAV_CMD_COMPONENT_ARM_DISARM, 1, confirmation=1).result == 0
    assert send_command(vehicle, g, M.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == 0 and c.mode is Mode.IDLE
    assert send_command(vehicle, g, M.MAV_CMD_COMPONENT_ARM_DISARM, 0).result == 0 and not c.armed
    assert send_command(vehicle, g, M.MAV_CMD_COMPONENT_ARM_DISARM, 7).result == M.MAV_RESULT_DENIED


def test_takeoff_modes_land_and_retries(vehicle):
    g = vehicle.clients["gcs"]
    c = vehicle.autopilot.commander
    vehicle.run_until(lambda: vehicle.autopilot.estimate.converged, 20.0)
    assert send_command(vehicle, g, M.MAV_CMD_NAV_TAKEOFF, *[NAN] * 7).result == M.MAV_RESULT_DENIED  # disarmed
    send_command(vehicle, g, M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    home_d = c.home_ned_m[2]
    assert send_command(vehicle, g, M.MAV_CMD_NAV_TAKEOFF, *[NAN] * 6, 2.0).result == 0
    assert send_command(vehicle, g, M.MAV_CMD_NAV_TAKEOFF, *[NAN] * 6, 2.0, confirmation=1).result == 0
    vehicle.run_until(lambda: c.mode is Mode.HOLD, 20.0, "take-off to 2 m")
    assert vehicle.sim.plant.truth.position_ned_m[2] == pytest.approx(home_d - 2.0, abs=0.15)
    # PX4-style DO_SET_MODE: unknown main mode, POSCTL (not here), hold again, land.
    assert send_command(vehicle, g, M.MAV_CMD_DO_SET_MODE, 129, 3, 0).result == M.MAV_RESULT_DENIED
    assert send_command(vehicle, g, M.MAV_CMD_DO_SET_MODE, 129, 4, 3).result == 0 and c.mode is Mode.HOLD
    assert send_command(vehicle, g, M.MAV_CMD_DO_SET_MODE, 0, 4, 3).result == M.MAV_RESULT_DENIED  # not custom
    # A whole custom_mode in param2 (QGC with AVAILABLE_MODES, MAVProxy "mode <n>") selects land.
    assert send_command(vehicle, g, M.MAV_CMD_DO_SET_MODE, 1, (4 << 16) | (6 << 24)).result == 0
    assert c.mode is Mode.LAND
    assert send_command(vehicle, g, M.MAV_CMD_NAV_LAND, *[NAN] * 7).result == 0  # already landing: accepted
    vehicle.run_until(lambda: not c.armed, 30.0, "landed and disarmed")
    assert send_command(vehicle, g, M.MAV_CMD_NAV_LAND, *[NAN] * 7).result == M.MAV_RESULT_DENIED


def test_takeoff_default_altitude_and_geofence_ceiling(vehicle):
    g = vehicle.clients["gcs"]
    c = vehicle.autopilot.commander
    vehicle.autopilot.params.set("MIS_TAKEOFF_ALT", 1.2)
    vehicle.run_until(lambda: vehicle.autopilot.estimate.converged, 20.0)
    send_command(vehicle, g, M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    assert send_command(vehicle, g, M.MAV_CMD_NAV_TAKEOFF, *[NAN] * 6, 45.0).result == M.MAV_RESULT_DENIED
    assert send_command(vehicle, g, M.MAV_CMD_NAV_TAKEOFF, *[NAN] * 7).result == 0
    vehicle.run_until(lambda: c.mode is Mode.HOLD, 20.0)
    assert c.point.position[2] == pytest.approx(c.home_ned_m[2] - 1.2, abs=1e-6)


@pytest.mark.slow
def test_rtl_reposition_speed_home_and_command_int(flying):
    v = flying
    g = v.clients["gcs"]
    c = v.autopilot.commander
    origin = v.autopilot.home
    lat, lon, _ = ned_to_geodetic(origin, 3.0, 1.0, 0.0)
    # DO_CHANGE_SPEED then DO_REPOSITION as COMMAND_INT (relative altitude 2 m).
    assert send_command(v, g, M.MAV_CMD_DO_CHANGE_SPEED, 1, 0.8, -1).result == 0
    assert send_command(v, g, M.MAV_CMD_DO_CHANGE_SPEED, 1, 50.0, -1).result == M.MAV_RESULT_DENIED
    since = len(g.received)
    g.command_int(M.MAV_CMD_DO_REPOSITION, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, (-1, 1, 0, NAN),
                  int(round(lat * 1e7)), int(round(lon * 1e7)), 2.0)
    assert ack_of(v, g, M.MAV_CMD_DO_REPOSITION, since).result == 0
    assert c.mode is Mode.HOLD and c.reference.end.position == pytest.approx((3.0, 1.0, c.home_ned_m[2] - 2.0),
                                                                            abs=0.01)
    v.run(8.0)
    assert v.sim.plant.truth.position_ned_m[0] == pytest.approx(3.0, abs=0.3)
    far_lat, far_lon, _ = ned_to_geodetic(origin, 500.0, 0.0, 0.0)
    since = len(g.received)
    g.command_int(M.MAV_CMD_DO_REPOSITION, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, (-1, 1, 0, NAN),
                  int(round(far_lat * 1e7)), int(round(far_lon * 1e7)), 2.0)
    assert ack_of(v, g, M.MAV_CMD_DO_REPOSITION, since).result == M.MAV_RESULT_DENIED  # outside the fence
    # DO_SET_HOME: a position, then "current position".
    hl, hn, ha = ned_to_geodetic(origin, 1.0, 0.0, c.home_ned_m[2])
    since = len(g.received)
    assert send_command(v, g, M.MAV_CMD_DO_SET_HOME, 0, 0, 0, 0, hl, hn, ha).result == 0
    # COMMAND_LONG carries degrees as float32 (~0.5 m here): COMMAND_INT is the precise form.
    assert c.home_ned_m == pytest.approx((1.0, 0.0, c.home_ned_m[2]), abs=0.6)
    since = len(g.received)
    g.command_int(M.MAV_CMD_DO_SET_HOME, M.MAV_FRAME_GLOBAL_INT, (0, 0, 0, 0), int(round(hl * 1e7)),
                  int(round(hn * 1e7)), ha)
    assert ack_of(v, g, M.MAV_CMD_DO_SET_HOME, since).result == 0
    assert c.home_ned_m == pytest.approx((1.0, 0.0, c.home_ned_m[2]), abs=0.02)
    assert v.wait_message(g, "HOME_POSITION", since=since).x == pytest.approx(1.0, abs=0.02)
    assert send_command(v, g, M.MAV_CMD_NAV_RETURN_TO_LAUNCH).result == 0 and c.mode is Mode.RETURN
    assert send_command(v, g, M.MAV_CMD_NAV_RETURN_TO_LAUNCH).result == 0 and c.mode is Mode.RETURN
    v.run_until(lambda: c.mode is Mode.LAND, 30.0, "return leg done")
    assert c.point.position[0] == pytest.approx(1.0, abs=0.05)
    assert c.point.position[1] == pytest.approx(0.0, abs=0.05)


def test_reboot_needs_a_handler_and_disarmed(vehicle):
    g = vehicle.clients["gcs"]
    assert send_command(vehicle, g, M.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, 1).result == M.MAV_RESULT_UNSUPPORTED
    calls = []
    vehicle.service.on_reboot = calls.append
    assert send_command(vehicle, g, M.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, 3).result == M.MAV_RESULT_UNSUPPORTED
    assert send_command(vehicle, g, M.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, 1).result == 0
    assert calls == ["reboot"]


# ---------------------------------------------------------------------------------- parameters
def param_set(vehicle, client, name, value, ptype):
    since = len(client.received)
    client.send(M.MAVLink_param_set_message(1, 1, name.encode(), value, ptype))
    return vehicle.wait_message(client, "PARAM_VALUE", lambda m: m.param_id == name, 1.0, since), since


def as_int_bytes(value: int) -> float:
    return struct.unpack("<f", struct.pack("<i", value))[0]


def test_param_list_read_and_bytewise_encoding(vehicle):
    g = vehicle.clients["gcs"]
    store = vehicle.autopilot.params
    since = len(g.received)
    g.send(M.MAVLink_param_request_list_message(1, 0))
    g.send(M.MAVLink_param_request_list_message(1, 0))  # a repeat does not double the list
    vehicle.run(0.2)
    values = g.of_type("PARAM_VALUE", since)
    names = store.names()
    assert [m.param_index for m in values] == list(range(len(names)))
    assert all(m.param_count == len(names) for m in values)
    by_name = {m.param_id: m for m in values}
    for name in names:
        m = by_name[name]
        if store.defs[name].kind == "int":
            assert m.param_type == M.MAV_PARAM_TYPE_INT32
            assert struct.unpack("<i", struct.pack("<f", m.param_value))[0] == store[name]
        else:
            assert m.param_type == M.MAV_PARAM_TYPE_REAL32 and m.param_value == pytest.approx(store[name], rel=1e-6)
    since = len(g.received)
    g.send(M.MAVLink_param_request_read_message(1, 1, b"", 3))
    g.send(M.MAVLink_param_request_read_message(1, 1, b"NAV_DLL_ACT", -1))
    g.send(M.MAVLink_param_request_read_message(1, 1, b"NO_SUCH_PARAM", -1))
    vehicle.run(0.1)
    got = g.of_type("PARAM_VALUE", since)
    assert [m.param_id for m in got] == [names[3], "NAV_DLL_ACT"]
    err = g.of_type("PARAM_ERROR", since)
    assert err and err[0].error == M.MAV_PARAM_ERROR_DOES_NOT_EXIST


def test_param_set_rejections_echo_unchanged_value(vehicle):
    g = vehicle.clients["gcs"]
    store = vehicle.autopilot.params
    old_alt = store["MIS_TAKEOFF_ALT"]
    echo, since = param_set(vehicle, g, "MIS_TAKEOFF_ALT", 500.0, M.MAV_PARAM_TYPE_REAL32)  # out of range
    assert echo.param_value == pytest.approx(old_alt) and store["MIS_TAKEOFF_ALT"] == old_alt
    assert g.of_type("PARAM_ERROR", since)[0].error == M.MAV_PARAM_ERROR_VALUE_OUT_OF_RANGE
    assert any("MIS_TAKEOFF_ALT" in t.text for t in g.of_type("STATUSTEXT", since))
    echo, _ = param_set(vehicle, g, "NAV_DLL_ACT", 3.0, M.MAV_PARAM_TYPE_REAL32)  # wrong type
    assert echo.param_type == M.MAV_PARAM_TYPE_INT32 and store["NAV_DLL_ACT"] == 2
    echo, _ = param_set(vehicle, g, "NAV_DLL_ACT", as_int_bytes(9), M.MAV_PARAM_TYPE_INT32)  # out of range
    assert struct.unpack("<i", struct.pack("<f", echo.param_value))[0] == 2
    echo, _ = param_set(vehicle, g, "NAV_DLL_ACT", as_int_bytes(3), M.MAV_PARAM_TYPE_INT32)  # accepted
    assert store["NAV_DLL_ACT"] == 3 and struct.unpack("<i", struct.pack("<f", echo.param_value))[0] == 3
    echo, _ = param_set(vehicle, g, "MIS_TAKEOFF_ALT", NAN, M.MAV_PARAM_TYPE_REAL32)  # not finite
    assert store["MIS_TAKEOFF_ALT"] == old_alt
    since = len(g.received)
    g.send(M.MAVLink_param_set_message(1, 1, b"NO_SUCH_PARAM", 1.0, M.MAV_PARAM_TYPE_REAL32))
    vehicle.run(0.1)
    assert not g.of_type("PARAM_VALUE", since) and g.of_type("PARAM_ERROR", since)
    assert vehicle.service.params.rejected == 5


@pytest.mark.slow
def test_lqr_weight_change_redesigns_gains_in_flight(flying):
    v = flying
    g = v.clients["gcs"]
    controller = v.autopilot.controller
    before = controller.design_report().gains
    old = v.autopilot.params["LQR_Q_POS_XY"]
    echo, _ = param_set(v, g, "LQR_Q_POS_XY", old * 4.0, M.MAV_PARAM_TYPE_REAL32)
    assert echo.param_value == pytest.approx(old * 4.0)
    after = controller.design_report().gains
    assert after != before
    v.run(3.0)
    truth = v.sim.plant.truth
    assert v.autopilot.commander.mode is Mode.HOLD
    assert truth.position_ned_m[2] == pytest.approx(v.autopilot.commander.point.position[2], abs=0.1)


def test_parameters_persist_across_restarts(tmp_path):
    path = tmp_path / "params.json"
    v = make_vehicle(params=param_store(path))
    try:
        param_set(v, v.clients["gcs"], "COM_DL_LOSS_T", 4.5, M.MAV_PARAM_TYPE_REAL32)
    finally:
        v.close()
    assert json.loads(path.read_text())["COM_DL_LOSS_T"] == 4.5
    v2 = make_vehicle(params=param_store(path))
    try:
        g = v2.clients["gcs"]
        g.send(M.MAVLink_param_request_read_message(1, 1, b"COM_DL_LOSS_T", -1))
        assert v2.wait_message(g, "PARAM_VALUE").param_value == pytest.approx(4.5)
    finally:
        v2.close()


def test_each_declared_failure_clears_its_units_health_bit(flying):
    telemetry, failed = flying.service.telemetry, flying.autopilot.detector.failed
    motor, servo = M.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS, M.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
    assert telemetry.sys_status().onboard_control_sensors_health & motor
    for name, bit in (("motor1-degraded", motor), ("motor2", motor), ("servo2", servo),
                      ("gps", M.MAV_SYS_STATUS_SENSOR_GPS)):
        failed[name] = "declared by the test"
        assert not telemetry.sys_status().onboard_control_sensors_health & bit, name
        failed.clear()
        assert telemetry.sys_status().onboard_control_sensors_health & bit, name


def _free_port() -> int:
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _heartbeat():
    return M.MAVLink_heartbeat_message(M.MAV_TYPE_GENERIC, M.MAV_AUTOPILOT_GENERIC, 0, 0, M.MAV_STATE_STANDBY, 3)


def test_a_destination_nobody_listens_at_is_held_off_and_heard_again_once_bound(monkeypatch):
    import socket

    from firmware_py.mavlink import link as link_module
    from firmware_py.mavlink.link import LinkConfig, UdpLink

    monkeypatch.setattr(link_module, "REFUSED_HOLD_S", 0.2)
    port = _free_port()
    link = UdpLink(LinkConfig("api", ("127.0.0.1", 0), ("127.0.0.1", port)), system_id=1)
    try:
        for _ in range(20):  # nobody bound the port: the kernel refuses, the link stops sending
            link.send(_heartbeat())
            link.receive(time.monotonic())
            time.sleep(0.001)
        c = link.counters
        assert ("127.0.0.1", port) in link.refused and c.tx_held >= 15 and c.tx_datagrams <= 3 and c.tx_errors == 0
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as listener:
            listener.bind(("127.0.0.1", port))
            listener.settimeout(0.02)
            heard, t0 = None, time.monotonic()
            while heard is None and time.monotonic() - t0 < 2.0:  # a guard only: the hold is 0.2 s
                link.send(_heartbeat())
                link.receive(time.monotonic())
                try:
                    heard = listener.recv(512)
                except socket.timeout:
                    pass
            assert heard is not None and time.monotonic() - t0 < 1.0
            sent = c.tx_datagrams
            for _ in range(5):
                link.send(_heartbeat())
            assert c.tx_datagrams == sent + 5 and ("127.0.0.1", port) not in link.refused
    finally:
        link.close()


def test_a_refused_destination_costs_the_listening_one_nothing(monkeypatch):
    import socket

    from firmware_py.mavlink import link as link_module
    from firmware_py.mavlink.link import LinkConfig, UdpLink

    monkeypatch.setattr(link_module, "REFUSED_HOLD_S", 5.0)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as client:
        client.bind(("127.0.0.1", 0))
        client.settimeout(1.0)
        nobody = ("127.0.0.1", _free_port())
        link = UdpLink(LinkConfig("gcs", ("127.0.0.1", 0), nobody), system_id=1)
        try:
            client.sendto(M.MAVLink(None, 255, 190).heartbeat_encode(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0,
                                                                       0).pack(M.MAVLink(None, 255, 190)),
                          link.local_address)
            deadline = time.monotonic() + 1.0
            while not link.peers and time.monotonic() < deadline:  # the client becomes a peer
                link.receive(time.monotonic())
            assert client.getsockname() in link.peers
            for _ in range(30):  # every datagram goes to both: the refused one's error must not cost the other's
                link.send(_heartbeat())
            got = 0
            while True:
                try:
                    client.recv(512)
                    got += 1
                except socket.timeout:
                    break
            assert got == 30
            assert nobody in link.refused and link.counters.tx_held >= 27
        finally:
            link.close()


def test_a_link_frames_every_message_as_pymavlink_does_in_sequence():
    """UdpLink.pack frames a message without character fields from its wire values: pymavlink's
    bytes, the sequence numbers continuing across both paths."""
    import random

    from firmware_py.mavlink.link import LinkConfig, UdpLink, wire_values
    from support.messages import packable_classes, random_message

    rng = random.Random(5)
    link = UdpLink(LinkConfig("t", ("127.0.0.1", 0), None), system_id=3, component_id=1)
    reference = M.MAVLink(None, srcSystem=3, srcComponent=1)
    try:
        wire = 0
        for cls in packable_classes() * 2:  # past 255: the sequence number wraps on both paths
            msg = random_message(cls, rng)
            wire += wire_values(msg) is not None
            ours = link.pack(msg)
            theirs = bytes(msg.pack(reference))
            reference.seq = (reference.seq + 1) & 0xFF
            assert ours == theirs, cls.msgname
        assert wire > 150  # most go the wire path
    finally:
        link.close()
