"""Signing, failsafes and bad input on every port, against the in-process vehicle.

Signing: unsigned, wrong key, replayed and stale frames are rejected and counted; a
forged high timestamp cannot lock the real sender out; SETUP_SIGNING provisions a key
(persisted); the GCS link can be signed while the API link stays unsigned on loopback.
Failsafes: ground-station heartbeat loss timed by the wall clock (30x speed-up), geofence,
low and critical battery. Bad input: garbage, truncated, oversized, misdirected frames and
a 10,000 messages/s flood are ignored or answered, counted, and the flight goes on.
"""

from __future__ import annotations

import os
import random
import struct
import subprocess
import sys
import time

import pytest

from firmware_py.commander import Mode
from firmware_py.mavlink import LinkConfig, Signing, GcsService, key_from_passphrase, load_key, save_key
from firmware_py.mavlink.dialect import mavlink as M
from firmware_py.mavlink.link import MAX_DATAGRAM
from firmware_py.mavlink.signing import SigningError, signing_timestamp

from support.gcs_harness import Client, Runner, make_vehicle, param_store

KEY = key_from_passphrase("moving mass")
OTHER_KEY = key_from_passphrase("not the key")
NAN = float("nan")


def acks(client, since=0, command=M.MAV_CMD_REQUEST_MESSAGE):
    return [m for m in client.of_type("COMMAND_ACK", since) if m.command == command]


def ping_command(client):
    """A harmless command that is always answered (AUTOPILOT_VERSION request)."""
    return client.command_long(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION)


def verify_frame(frame: bytes, key: bytes) -> bool:
    import hashlib

    return bool(frame[2] & 1) and hashlib.sha256(key + frame[:-6]).digest()[:6] == frame[-6:]


def test_wire_values_are_sent_as_pymavlink_would_on_plain_and_signed_links():
    import socket

    from firmware_py.mavlink.link import UdpLink
    from firmware_py.interface.ids import ID_HIL_STATE_QUATERNION
    from firmware_py.interface.framing import pymavlink_message

    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    rx.settimeout(2.0)
    # Wire order: time, quaternion, rates, lat, lon, alt, velocity, airspeeds, acceleration.
    values = (1_234_567, 1.0, 0.0, 0.0, 0.0, 0.1, -0.2, 0.3, 473_977_418, 85_455_939, 488_000, 10, -20, 30,
              100, 120, 5, -3, 981)
    try:
        plain = UdpLink(LinkConfig("plain", ("127.0.0.1", 0), rx.getsockname()), system_id=3)
        twin = UdpLink(LinkConfig("twin", ("127.0.0.1", 0), rx.getsockname()), system_id=3)
        signed = UdpLink(LinkConfig("signed", ("127.0.0.1", 0), rx.getsockname(), signing=Signing(key=KEY)),
                         system_id=3)
        for _ in range(300):  # across the sequence-number wrap
            plain.send_wire(ID_HIL_STATE_QUATERNION, values)
            twin.send(pymavlink_message(ID_HIL_STATE_QUATERNION, values))
            assert rx.recv(512) == rx.recv(512)
        signed.send_wire(ID_HIL_STATE_QUATERNION, values)
        frame = rx.recv(512)
        reader = M.MAVLink(None)
        reader.signing.secret_key = KEY
        msg = reader.parse_char(frame)
        assert msg.get_type() == "HIL_STATE_QUATERNION" and msg.get_signed() and msg.time_usec == 1_234_567
    finally:
        for link in (plain, twin, signed):
            link.close()
        rx.close()


# ---------------------------------------------------------------------------------- signing
@pytest.fixture
def signed():
    v = make_vehicle(signing=Signing(key=KEY, link_id=7))
    try:
        yield v
    finally:
        v.close()


def test_signing_rejects_unsigned_wrong_key_and_replay(signed):
    v = signed
    g, a = v.clients["gcs"], v.clients["api"]
    counters = v.service.link("gcs").signing.counters
    ping_command(g)  # unsigned
    v.run(0.1)
    assert not acks(g) and counters.unsigned_rejected == 1
    g.sign(OTHER_KEY)
    ping_command(g)
    v.run(0.1)
    assert not acks(g) and counters.bad_signature == 1
    g.sign(KEY)
    frame = ping_command(g)
    v.run(0.1)
    assert len(acks(g)) == 1 and counters.accepted >= 1
    g.send_raw(frame)  # the same frame again: a replay
    v.run(0.1)
    assert len(acks(g)) == 1 and counters.replayed == 1
    stats = v.service.stats()["gcs"]
    assert stats["by_reason"] == {"unsigned": 1, "bad signature": 1, "replay": 1}
    # The vehicle signs what it sends on the GCS link; the API link stays unsigned and answers MAVSDK-style.
    hb = g.of_type("HEARTBEAT")[-1]
    assert verify_frame(bytes(hb.get_msgbuf()), KEY) and hb.get_msgbuf()[-13] == 7
    since = len(a.received)
    ping_command(a)
    v.run(0.1)
    assert acks(a, since) and not a.of_type("HEARTBEAT")[-1].get_msgbuf()[2] & 1


def test_forged_high_timestamp_does_not_lock_out_the_sender(signed):
    v = signed
    g = v.clients["gcs"]
    g.sign(KEY, link_id=3)
    ping_command(g)
    v.run(0.05)
    assert len(acks(g)) == 1
    # An attacker without the key sends a frame on the same stream with a timestamp an hour ahead.
    forger = Client()
    try:
        forger.target = g.target
        forger.mav.srcSystem, forger.mav.srcComponent = g.mav.srcSystem, g.mav.srcComponent
        forger.sign(OTHER_KEY, link_id=3, timestamp=g.mav.signing.timestamp + 3600 * 100_000)
        ping_command(forger)
        v.run(0.05)
    finally:
        forger.close()
    assert v.service.link("gcs").signing.counters.bad_signature == 1
    ping_command(g)  # the genuine sender, with its ordinary next timestamp
    v.run(0.05)
    assert len(acks(g)) == 2


def test_new_stream_more_than_a_minute_old_is_a_replay(signed):
    v = signed
    g = v.clients["gcs"]
    g.sign(KEY, link_id=9, timestamp=signing_timestamp(time.time() - 120.0))
    ping_command(g)
    v.run(0.05)
    assert not acks(g) and v.service.link("gcs").signing.counters.replayed == 1
    g.sign(KEY, link_id=9, timestamp=signing_timestamp(time.time() - 30.0))
    ping_command(g)
    v.run(0.05)
    assert acks(g)


def test_setup_signing_provisions_persists_and_rotates(tmp_path):
    key_file = tmp_path / "signing.key"
    v = make_vehicle(signing=Signing(key_file=key_file))
    try:
        g = v.clients["gcs"]
        ping_command(g)
        v.run(0.05)
        assert len(acks(g)) == 1  # no key yet: unsigned accepted
        g.send(M.MAVLink_setup_signing_message(1, 1, list(KEY), signing_timestamp(time.time())))
        v.run(0.05)
        assert load_key(key_file) == KEY and (key_file.stat().st_mode & 0o777) == 0o600
        ping_command(g)
        v.run(0.05)
        assert len(acks(g)) == 1  # unsigned now refused
        # An unsigned SETUP_SIGNING cannot replace the key either.
        g.send(M.MAVLink_setup_signing_message(1, 1, list(OTHER_KEY), 0))
        v.run(0.05)
        assert load_key(key_file) == KEY
        g.sign(KEY)
        ping_command(g)
        v.run(0.05)
        assert len(acks(g)) == 2
    finally:
        v.close()
    # After a restart the key comes from the file; a signed all-zero key switches signing off.
    v = make_vehicle(signing=Signing(key_file=key_file))
    try:
        g = v.clients["gcs"]
        ping_command(g)
        v.run(0.05)
        assert not acks(g)
        g.sign(KEY)
        g.send(M.MAVLink_setup_signing_message(1, 1, [0] * 32, 0))
        v.run(0.05)
        assert not key_file.exists() and not v.service.link("gcs").signing.required
        g.sign(None)
        ping_command(g)
        v.run(0.05)
        assert acks(g)
    finally:
        v.close()


def test_key_files_and_unsigned_remote_link_refused(tmp_path):
    hex_file, raw_file, bad_file = tmp_path / "k.hex", tmp_path / "k.raw", tmp_path / "k.bad"
    save_key(hex_file, KEY)
    raw_file.write_bytes(KEY)
    bad_file.write_text("0123")
    with pytest.raises(SigningError, match="chmod 600"):  # written with the umask: readable by others
        load_key(raw_file)
    raw_file.chmod(0o600)
    bad_file.chmod(0o600)
    assert load_key(hex_file) == KEY and load_key(raw_file) == KEY
    with pytest.raises(SigningError):
        load_key(bad_file)
    from support.gcs_harness import Autopilot

    autopilot = Autopilot(params=param_store())
    links = [LinkConfig("gcs", ("127.0.0.1", 0), signing=Signing(key=KEY)), LinkConfig("api", ("0.0.0.0", 0))]
    with pytest.raises(ValueError, match="loopback"):
        GcsService(autopilot, links)
    links[1] = LinkConfig("api", ("127.0.0.1", 0))
    with GcsService(autopilot, links) as service:
        assert service.link("api").config.loopback


# ---------------------------------------------------------------------------------- failsafes
class FakeWall:
    """A wall clock the test moves: here 30 times slower than vehicle time."""

    def __init__(self, vehicle, speedup: float) -> None:
        self.vehicle, self.speedup = vehicle, speedup
        self.offset = 0.0

    def __call__(self) -> float:
        return self.vehicle.time_s / self.speedup + self.offset


@pytest.mark.slow
def test_gcs_heartbeat_loss_is_timed_by_the_wall_clock_at_30x():
    v = make_vehicle(clients=("gcs",))
    wall = FakeWall(v, 30.0)
    v.wall = wall
    try:
        g = v.clients["gcs"]
        c = v.autopilot.commander
        params = v.autopilot.params
        params.set("COM_DL_LOSS_T", 1.0)
        g.heartbeat()
        v.arm_and_take_off(1.5)
        # A 1 Hz (wall) ground station while the vehicle runs 30x: 30 s of vehicle time between
        # heartbeats, 30 times the loss timeout in vehicle time, and no failsafe.
        last = wall()
        g.heartbeat()
        v.run_until(lambda: wall() - last >= 0.9, 40.0)  # 27 s of vehicle time
        assert c.mode is Mode.HOLD and not v.service.link_lost
        # Silence for more than COM_DL_LOSS_T of wall clock: return (NAV_DLL_ACT 2).
        wall.offset += 1.2
        v.run(0.1)
        assert v.service.link_lost and c.mode is Mode.RETURN
        assert any("ground-station link lost" in t.text for t in g.of_type("STATUSTEXT"))
        assert g.of_type("HEARTBEAT")[-1].custom_mode == (4 << 16) | (5 << 24)  # AUTO.RTL
        assert g.of_type("HEARTBEAT")[-1].system_status == M.MAV_STATE_CRITICAL
        g.heartbeat()
        v.run(0.1)
        assert not v.service.link_lost and any("link recovered" in t.text for t in g.of_type("STATUSTEXT"))
        # Action land, this time.
        params.set("NAV_DLL_ACT", 3)
        wall.offset += 1.2
        v.run(0.1)
        assert c.mode is Mode.LAND
    finally:
        v.close()


def test_no_link_loss_before_a_ground_station_was_heard():
    v = make_vehicle(clients=("gcs",))
    wall = FakeWall(v, 1.0)
    v.wall = wall
    try:
        v.autopilot.params.set("COM_DL_LOSS_T", 1.0)
        v.arm_and_take_off(1.5)
        wall.offset += 100.0
        v.run(0.2)
        assert not v.service.link_lost and v.autopilot.commander.mode is Mode.HOLD
    finally:
        v.close()


def test_geofence_breach_returns_and_is_announced():
    v = make_vehicle(clients=("gcs",))
    try:
        g = v.clients["gcs"]
        c = v.autopilot.commander
        v.arm_and_take_off(1.5)
        g.command_int(M.MAV_CMD_DO_REPOSITION, M.MAV_FRAME_LOCAL_NED, (1.0, 1, 0, NAN), 40000, 0,
                      c.point.position[2])
        v.run_until(lambda: abs(v.sim.plant.truth.position_ned_m[0] - 4.0) < 0.2, 20.0, "at 4 m north")
        g.send(M.MAVLink_param_set_message(1, 1, b"GF_MAX_HOR_DIST", 3.0, M.MAV_PARAM_TYPE_REAL32))
        v.run(0.1)
        assert c.mode is Mode.RETURN
        assert any("geofence radius 3 m breached" in t.text for t in g.of_type("STATUSTEXT"))
        sys_status = v.wait_message(g, "SYS_STATUS")
        assert not sys_status.onboard_control_sensors_health & M.MAV_SYS_STATUS_GEOFENCE
    finally:
        v.close()


def test_low_then_critical_battery():
    v = make_vehicle(clients=("gcs",))
    try:
        g = v.clients["gcs"]
        c = v.autopilot.commander
        v.arm_and_take_off(1.5)
        v.autopilot.params.set("SIM_BAT_DRAIN", 30.0)
        v.run_until(lambda: c.mode is Mode.RETURN, 20.0, "low-battery return")
        assert v.service.battery.state.remaining <= v.autopilot.params["BAT_LOW_THR"] + 0.01
        v.run_until(lambda: c.mode is Mode.LAND, 10.0, "critical-battery landing")
        texts = [t.text for t in g.of_type("STATUSTEXT")]
        assert any("battery low" in t for t in texts) and any("battery critical" in t for t in texts)
        status = v.wait_message(g, "BATTERY_STATUS")
        assert status.charge_state == M.MAV_BATTERY_CHARGE_STATE_CRITICAL
        assert not v.wait_message(g, "SYS_STATUS").onboard_control_sensors_health & M.MAV_SYS_STATUS_SENSOR_BATTERY
    finally:
        v.close()


# ---------------------------------------------------------------------------------- bad input
def frames_of_junk(rng: random.Random, client: Client) -> list[bytes]:
    """Every kind of bad datagram, one or more of each."""
    good = M.MAVLink_param_request_read_message(1, 1, b"NAV_DLL_ACT", -1).pack(client.mav)
    bad_crc = bytearray(good)
    bad_crc[-1] ^= 0xFF
    v1 = M.MAVLink_param_request_read_message(1, 1, b"NAV_DLL_ACT", -1).pack(client.mav, force_mavlink1=True)
    # A HEARTBEAT whose payload is longer than the message: valid CRC, oversized frame.
    payload = struct.pack("<IBBBBB", 0, 6, 8, 0, 0, 3) + bytes(30)
    header = struct.pack("<BBBBBBBHB", 0xFD, len(payload), 0, 0, 0, 245, 190, 0, 0)
    crc = M.x25crc(header[1:] + payload)
    crc.accumulate(struct.pack("B", M.MAVLink_heartbeat_message.crc_extra))
    oversized_frame = header + payload + struct.pack("<H", crc.crc)
    unknown = bytearray(header[:7] + struct.pack("<HB", 0xBEEF, 0x01) + payload)
    unknown += b"\x00\x00"
    return [
        bytes(rng.getrandbits(8) for _ in range(rng.randint(1, 300))),  # random bytes
        bytes(rng.getrandbits(8) for _ in range(rng.randint(1, 300))),
        bytes([0xFD]) * 50,  # magic bytes only
        good[: len(good) // 2],  # truncated frame
        good + good[:5],  # a frame and a cut one
        bytes(bad_crc),
        bytes(MAX_DATAGRAM + 100),  # oversized datagram
        oversized_frame,
        bytes(unknown),  # unknown message id
        v1,  # MAVLink 1: answered (the vehicle answers in MAVLink 2)
    ]


def test_bad_input_on_every_port_is_counted_and_flight_goes_on():
    v = make_vehicle()
    try:
        c = v.autopilot.commander
        v.arm_and_take_off(1.5)
        hold = c.point.position
        rng = random.Random(5)
        for name in ("gcs", "api"):
            client = v.clients[name]
            for junk in frames_of_junk(rng, client):
                client.send_raw(junk)
            client.command_long(M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 21196, target=(99, 1))  # another vehicle
            client.command_long(M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 21196, target=(1, 77))  # another component
            own = Client(sysid=1, compid=1)  # frames claiming to come from the vehicle itself
            try:
                own.target = client.target
                own.command_long(M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 21196)
            finally:
                own.close()
        v.run(1.0)
        stats = v.service.stats()
        for name in ("gcs", "api"):
            s = stats[name]
            assert s["rx_bad"] >= 3 and s["rx_truncated"] >= 2 and s["rx_oversized"] == 2 and s["rx_mavlink1"] == 1
            assert s["by_reason"]["datagram too large"] == 1 and s["by_reason"]["unknown message"] == 1
            assert s["by_reason"]["wrong target"] == 2 and s["by_reason"]["own system id"] == 1
            answers = [m for m in v.clients[name].of_type("PARAM_VALUE") if m.param_id == "NAV_DLL_ACT"]
            assert len(answers) == 2  # the frame before the cut one, and the MAVLink 1 one
        assert c.armed and c.mode is Mode.HOLD
        truth = v.sim.plant.truth.position_ned_m
        assert max(abs(truth[i] - hold[i]) for i in range(3)) < 0.2
        for name in ("gcs", "api"):  # still answering
            client = v.clients[name]
            since = len(client.received)
            ping_command(client)
            v.run(0.1)
            assert acks(client, since)
    finally:
        v.close()


FLOODER = r"""
import os, random, socket, sys, time
sys.path.insert(0, {tests!r})
from firmware_py.mavlink.dialect import mavlink as M
targets = [("127.0.0.1", p) for p in {ports!r}]
s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
s.bind(("127.0.0.1", 0))
mav = M.MAVLink(None, srcSystem=200, srcComponent=190)
rng = random.Random(1)
kinds = [
    lambda: bytes(rng.getrandbits(8) for _ in range(40)),
    lambda: M.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3).pack(mav),
    lambda: M.MAVLink_command_long_message(42, 1, 400, 0, 0, 21196, 0, 0, 0, 0, 0).pack(mav),
    lambda: M.MAVLink_param_request_read_message(1, 1, b"NAV_DLL_ACT", -1).pack(mav),
]
datagrams = []
for i in range(1024):
    datagrams.append(kinds[i % len(kinds)]())
    mav.seq = (mav.seq + 1) & 0xFF
rate, duration = 10000.0, {duration!r}
t0 = time.monotonic()
n = 0
while time.monotonic() - t0 < duration:
    due = int((time.monotonic() - t0) * rate)
    while n < due:
        try:
            s.sendto(datagrams[n % len(datagrams)], targets[(n // len(datagrams)) % len(targets)])
        except OSError:
            pass
        n += 1
    time.sleep(0.0005)
print(n)
"""


@pytest.mark.slow
@pytest.mark.process
def test_flood_of_10000_messages_per_second_on_both_ports():
    v = make_vehicle()
    try:
        c = v.autopilot.commander
        v.arm_and_take_off(1.5)
        hold = c.point.position
        ports = [v.service.link(n).local_address[1] for n in ("gcs", "api")]
        g = v.clients["gcs"]
        g.received.clear()
        worst = 0.0
        with Runner(v, speed=1.0) as runner:
            flood = subprocess.Popen(
                [sys.executable, "-c", FLOODER.format(tests=os.path.dirname(__file__), ports=ports, duration=1.5)],
                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
            try:
                heard = time.monotonic()
                start = time.monotonic()
                while time.monotonic() - start < 3.0:
                    if any(m.get_type() == "HEARTBEAT" for m in g.drain()):
                        now = time.monotonic()
                        worst = max(worst, now - heard)
                        heard = now
                    time.sleep(0.01)
                out, err = flood.communicate(timeout=10.0)
            finally:
                if flood.poll() is None:
                    flood.kill()
                    flood.wait(timeout=5.0)
        sent = int(out.strip())
        # Paced at 10,000 per second for 1.5 s; a loaded 2-core machine may fall a little behind.
        assert sent >= 10000, err
        stats = v.service.stats()
        received = stats["gcs"]["rx_datagrams"] + stats["api"]["rx_datagrams"]
        assert received > 1000
        assert stats["service"]["wrong target system"] > 100
        assert worst < 2.5  # 1 Hz heartbeats kept coming during the flood
        assert c.armed and c.mode is Mode.HOLD
        truth = v.sim.plant.truth.position_ned_m
        assert max(abs(truth[i] - hold[i]) for i in range(3)) < 0.25
        since = len(g.received)
        ping_command(g)
        v.run(0.1)
        assert acks(g, since)
    finally:
        v.close()
