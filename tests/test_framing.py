"""The sim link's codec and framing: byte-exact with pymavlink, bad input counted (transport: test_transport.py)."""

from __future__ import annotations

import dataclasses
import math
import os
import random
import struct
import shutil
import sys
import sysconfig
from pathlib import Path

import numpy as np
import pytest
from support.bits import bits as _bits
from support.codec import frames as _frames, pymavlink_pack as _pymavlink_pack

from pymavlink.dialects.v20 import common as mavlink2
from pymavlink.generator import mavcrc

from firmware_py.interface.airframe import reference_airframe
import firmware_py.interface.framing as framing
from firmware_py.interface.framing import DatagramParser, LinkStats, Packer, pymavlink_message
from firmware_py.interface.geodesy import Home
from firmware_py.interface.hil_codec import (
    ActuatorScale, command_from_message, command_message, frame_from_messages, frame_messages, heartbeat_message,
    notice_messages, quantise_command, quantise_frame, statustext_text, truth_message,
)
from firmware_py.interface.ids import (
    AUTOPILOT_COMPONENT, ID_ACTUATOR_OUTPUT_STATUS, ID_ATT_POS_MOCAP, ID_HEARTBEAT,
    ID_HIL_ACTUATOR_CONTROLS, ID_HIL_GPS, ID_HIL_SENSOR, ID_HIL_STATE_QUATERNION, ID_STATUSTEXT, VEHICLE_COMPONENT,
)
from firmware_py.interface.messages import ActuatorCommand
from sitl.plant import Plant
from sitl.sensors import SensorSuite

ROOT = Path(__file__).resolve().parent.parent
PY = sys.executable
SCALE = ActuatorScale.from_airframe(reference_airframe())
#: The framing implementations: Python alone (None), and the compiled one where it is built.
CODECS = [None] + ([framing.NATIVE_CODEC] if framing.NATIVE_CODEC is not None else [])


@pytest.fixture(params=CODECS, ids=lambda c: "python" if c is None else "compiled")
def codec(request, monkeypatch):
    """Packers and parsers made in the test use this framing."""
    monkeypatch.setattr(framing, "NATIVE_CODEC", request.param)
    return request.param


# ---------------------------------------------------------------------------------- codec
def _every_message_kind(n: int):
    """``n`` frames' worth of every message of the sim link, both directions, as datagrams."""
    plant = Plant(on_ground=False, position_ned_m=(1.0, -2.0, -3.0))
    sensors = SensorSuite("mocap_gps", seed=5)
    home = Home()
    hover = plant.airframe.hover_rotor_speed_rad_s
    for k in range(n):
        truth = plant.truth
        command = ActuatorCommand((hover + k, hover - k), (0.001 * (k % 9), -0.002), armed=k % 2 == 0)
        yield [truth_message(truth, home), *frame_messages(sensors.sample(truth))]
        yield [command_message(command, 4000 * k, SCALE), heartbeat_message(AUTOPILOT_COMPONENT, k % 8),
               *notice_messages(VEHICLE_COMPONENT, k % 3 == 0, f"note {k} " * (k % 9))]
        plant.step(command, 0.004)


def test_packer_frames_are_byte_identical_to_pymavlink(codec):
    packer = Packer(3, VEHICLE_COMPONENT)
    reference = mavlink2.MAVLink(None)
    kinds = set()
    count = 0
    for messages in _every_message_kind(60):  # > 256 messages: the sequence number wraps
        seq = packer.seq
        count += len(messages)
        ours = packer.pack(messages)
        assert ours == _pymavlink_pack(3, VEHICLE_COMPONENT, messages, seq)
        decoded = reference.parse_buffer(ours)  # valid MAVLink 2 frames for pymavlink too
        assert [m.get_msgId() for m in decoded] == [msg_id for msg_id, _ in messages]
        assert all(m.get_srcSystem() == 3 and m.get_msgbuf()[0] == 0xFD for m in decoded)
        kinds.update(msg_id for msg_id, _ in messages)
    assert count > 256 and packer.seq == count % 256 and reference.total_receive_errors == 0
    assert kinds == {ID_HIL_STATE_QUATERNION, ID_HIL_GPS, ID_ATT_POS_MOCAP, ID_ACTUATOR_OUTPUT_STATUS, ID_HIL_SENSOR,
                     ID_HIL_ACTUATOR_CONTROLS, ID_HEARTBEAT, ID_STATUSTEXT}


def test_parser_reads_pymavlink_frames_as_the_packer_wrote_them(codec):
    stats = LinkStats()
    parser = DatagramParser(3, VEHICLE_COMPONENT, (
        ID_HIL_STATE_QUATERNION, ID_HIL_GPS, ID_ATT_POS_MOCAP, ID_ACTUATOR_OUTPUT_STATUS, ID_HIL_SENSOR,
        ID_HIL_ACTUATOR_CONTROLS, ID_HEARTBEAT, ID_STATUSTEXT), stats)
    for messages in _every_message_kind(30):
        expected = [(msg_id, mavlink2.mavlink_map[msg_id].unpacker.unpack(
            mavlink2.mavlink_map[msg_id].unpacker.pack(*values))) for msg_id, values in messages]
        assert parser.parse(_pymavlink_pack(3, VEHICLE_COMPONENT, messages)) == expected
    # Signed frames are taken as they are (the sim link does not sign or check signatures).
    signer = mavlink2.MAVLink(None, 3, VEHICLE_COMPONENT)
    signer.signing.secret_key = bytes(range(32))
    signer.signing.sign_outgoing = True
    heartbeat = heartbeat_message(VEHICLE_COMPONENT, mavlink2.MAV_STATE_STANDBY)
    assert parser.parse(pymavlink_message(*heartbeat).pack(signer)) == [heartbeat]
    assert stats.bad_input == 0
    assert statustext_text(parser.parse(Packer(3, VEHICLE_COMPONENT).pack(
        notice_messages(VEHICLE_COMPONENT, True, "done: ünïcode")))[0][1]) == "done: ünïcode"


def _reference_parse(system: int, component: int, accepted, data: bytes, stats: LinkStats) -> list:
    """The sim link's parser before its struct codec: pymavlink's robust parser, every bad input counted."""
    mav = mavlink2.MAVLink(None, system, component)
    mav.robust_parsing = True
    try:
        msgs = mav.parse_buffer(data) or []
        malformed = mav.buf_len() > 0
    except Exception:
        msgs, malformed = [], True
    out = []
    for m in msgs:
        mid = m.get_msgId()
        if mid == mavlink2.MAVLINK_MSG_ID_BAD_DATA:
            malformed = True
        elif m.get_msgbuf()[0] != mavlink2.PROTOCOL_MARKER_V2:
            stats.not_mavlink2 += 1
        elif mid == mavlink2.MAVLINK_MSG_ID_UNKNOWN:
            stats.unexpected_message += 1
        elif m.get_srcSystem() != system or m.get_srcComponent() != component:
            stats.wrong_system += 1
        elif mid not in accepted:
            stats.unexpected_message += 1
        else:
            layout = type(m).unpacker
            payload = bytes(m.get_msgbuf()[10:10 + m.get_msgbuf()[1]])
            out.append((mid, layout.unpack((payload + bytes(layout.size))[:layout.size])))
    stats.malformed += malformed
    return out


def test_parser_accepts_and_counts_exactly_as_pymavlink_on_mangled_input(codec):
    rng = random.Random(4)
    accepted = (ID_HIL_SENSOR, ID_ACTUATOR_OUTPUT_STATUS, ID_HIL_GPS, ID_HEARTBEAT)
    ours, theirs = LinkStats(), LinkStats()
    parser = DatagramParser(1, VEHICLE_COMPONENT, accepted, ours)
    frames = []
    for messages in _every_message_kind(20):
        frames += [_pymavlink_pack(1, VEHICLE_COMPONENT, [m], rng.randrange(256)) for m in messages]
    frames += [_pymavlink_pack(2, VEHICLE_COMPONENT, [heartbeat_message(0, 3)]),
               _pymavlink_pack(1, 1, [heartbeat_message(0, 3)]),
               mavlink2.MAVLink_heartbeat_message(2, 0, 0, 0, 0, 3).pack(mavlink2.MAVLink(None, 1, 1),
                                                                        force_mavlink1=True),
               _pymavlink_pack(1, VEHICLE_COMPONENT, [mavlink2.MAVLink_attitude_message(0, 0, 0, 0, 0, 0, 0)])]
    for _ in range(3000):
        data = bytearray(b"".join(rng.choice(frames) for _ in range(rng.randrange(1, 4))))
        mangle = rng.randrange(7)
        if mangle == 1:
            data = data[:rng.randrange(len(data))]
        elif mangle == 2:
            data[rng.randrange(len(data))] ^= 1 << rng.randrange(8)
        elif mangle == 3:
            data[rng.randrange(len(data))] = rng.choice((0xFD, 0xFE, 0x00, 0xFF, 0x01))
        elif mangle == 4:
            data = bytes(rng.randrange(256) for _ in range(rng.randrange(1, 30))) + data
        elif mangle == 5:
            data += bytes(rng.randrange(256) for _ in range(rng.randrange(1, 30)))
        elif mangle == 6:
            data[2] = rng.randrange(256)  # incompatibility flags of the first frame
        data = bytes(data)
        assert parser.parse(data) == _reference_parse(1, VEHICLE_COMPONENT, accepted, data, theirs), data.hex()
    assert ours == theirs
    assert min(ours.malformed, ours.not_mavlink2, ours.wrong_system, ours.unexpected_message) > 0


def test_frame_codec_rebuilds_exactly_what_quantise_frame_gives(codec):
    stats = LinkStats()
    parser = DatagramParser(1, VEHICLE_COMPONENT, (ID_HIL_SENSOR, ID_ACTUATOR_OUTPUT_STATUS, ID_HIL_GPS,
                                                   ID_ATT_POS_MOCAP), stats)
    packer = Packer(1, VEHICLE_COMPONENT)
    seen_gps = seen_pose = 0
    for frame in _frames("mocap_gps", 200):
        msgs = dict(parser.parse(packer.pack(frame_messages(frame))))
        rebuilt = frame_from_messages(msgs[ID_HIL_SENSOR], msgs[ID_ACTUATOR_OUTPUT_STATUS], msgs.get(ID_HIL_GPS),
                                      msgs.get(ID_ATT_POS_MOCAP))
        assert rebuilt == quantise_frame(frame)
        assert quantise_frame(rebuilt) == rebuilt  # quantising is idempotent
        seen_gps += frame.gps is not None
        seen_pose += frame.pose is not None
        q = quantise_frame(frame)
        assert q.accel_frd_m_s2 == pytest.approx(frame.accel_frd_m_s2, rel=1e-6)
        assert q.baro_pressure_pa == pytest.approx(frame.baro_pressure_pa, rel=1e-6)
        if frame.gps is not None:
            assert q.gps.lat_deg == pytest.approx(frame.gps.lat_deg, abs=1e-7)
            assert q.gps.vel_ned_m_s == pytest.approx(frame.gps.vel_ned_m_s, abs=0.006)
        if frame.pose is not None:
            assert q.pose.position_ned_m == pytest.approx(frame.pose.position_ned_m, abs=1e-6)
            assert q.pose.position_std_m == pytest.approx(frame.pose.position_std_m, rel=1e-6)
    assert seen_gps > 3 and seen_pose > 50 and stats.bad_input == 0


def test_frame_fields_as_pymavlink_reads_them():
    frame = next(f for f in _frames("mocap_gps", 300) if f.gps is not None and f.pose is not None)
    msgs = {msg_id: pymavlink_message(msg_id, values) for msg_id, values in frame_messages(frame)}
    sensor, feedback = msgs[ID_HIL_SENSOR], msgs[ID_ACTUATOR_OUTPUT_STATUS]
    gps, pose = msgs[ID_HIL_GPS], msgs[ID_ATT_POS_MOCAP]
    assert sensor.time_usec == feedback.time_usec == frame.time_us and sensor.id == 0
    assert (sensor.xacc, sensor.ygyro, sensor.zmag) == pytest.approx(
        (frame.accel_frd_m_s2[0], frame.gyro_frd_rad_s[1], frame.mag_frd_gauss[2]), rel=1e-6)
    assert sensor.abs_pressure == pytest.approx(frame.baro_pressure_pa / 100.0, rel=1e-6)
    assert feedback.active == 0b1111 and feedback.actuator[4:] == [0.0] * 28
    assert feedback.actuator[:4] == pytest.approx([*frame.rotor_speed_rad_s, *frame.servo_position_m], rel=1e-6)
    assert gps.lat == round(frame.gps.lat_deg * 1e7) and gps.fix_type == frame.gps.fix_type
    assert gps.vd == round(frame.gps.vel_ned_m_s[2] * 100.0)
    assert pose.q == pytest.approx(list(frame.pose.quaternion_wxyz), rel=1e-6)
    assert pose.covariance[0] == pose.covariance[6] == pose.covariance[11] == pytest.approx(
        frame.pose.position_std_m ** 2, rel=1e-6)


def test_actuator_channels_are_normalised_and_round_trip():
    cmd = ActuatorCommand((140.0, 280.0), (-0.1, 0.05), armed=True)
    msg_id, values = command_message(cmd, 123456, SCALE)
    msg = pymavlink_message(msg_id, values)
    assert msg_id == ID_HIL_ACTUATOR_CONTROLS and msg.time_usec == 123456
    assert msg.controls[:4] == [0.5, 1.0, -0.5, 0.25]
    assert msg.controls[4:] == [0.0] * 12
    assert msg.mode & mavlink2.MAV_MODE_FLAG_SAFETY_ARMED
    assert msg.flags == mavlink2.HIL_ACTUATOR_CONTROLS_FLAGS_LOCKSTEP
    assert command_from_message(values, SCALE) == cmd
    off = quantise_command(ActuatorCommand((200.1, 199.9), (0.0123, -0.0045), armed=False), SCALE)
    assert not off.armed and off.rotor_speed_rad_s == pytest.approx((200.1, 199.9), rel=1e-6)
    assert quantise_command(off, SCALE) == off


def test_parser_counts_every_kind_of_bad_input(codec):
    stats = LinkStats()
    parser = DatagramParser(1, AUTOPILOT_COMPONENT, (ID_HIL_ACTUATOR_CONTROLS,), stats)
    good = _pymavlink_pack(1, AUTOPILOT_COMPONENT, [command_message(ActuatorCommand(), 4000, SCALE)])
    rng = random.Random(1)
    assert parser.parse(bytes(rng.randrange(256) for _ in range(60))) == []
    assert parser.parse(good[:-7]) == []  # truncated
    corrupt = bytearray(good)
    corrupt[12] ^= 0xFF
    assert parser.parse(bytes(corrupt)) == []  # bad CRC
    wrong_sys = _pymavlink_pack(9, AUTOPILOT_COMPONENT, [command_message(ActuatorCommand(), 1, SCALE)])
    assert parser.parse(wrong_sys) == []
    attitude = mavlink2.MAVLink_attitude_message(0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    assert parser.parse(_pymavlink_pack(1, AUTOPILOT_COMPONENT, [attitude])) == []
    v1 = mavlink2.MAVLink_heartbeat_message(2, 0, 0, 0, 0, 3).pack(mavlink2.MAVLink(None, 1, 1), force_mavlink1=True)
    assert parser.parse(v1) == []
    assert (stats.malformed, stats.wrong_system, stats.unexpected_message, stats.not_mavlink2) == (3, 1, 1, 1)
    unknown_id = bytearray(good)
    unknown_id[7:10] = (0xFF, 0xFF, 0xFF)  # no such message: taken as valid, but not for this end
    assert parser.parse(bytes(unknown_id)) == [] and stats.unexpected_message == 2
    flags = bytearray(good)
    flags[2] = 0x02  # an incompatibility flag nobody knows
    assert parser.parse(bytes(flags)) == [] and stats.malformed == 4
    # The parser state is per datagram: a good frame after all of that still parses, also after garbage.
    assert [values[0] for _, values in parser.parse(good)] == [4000]
    assert [values[0] for _, values in parser.parse(b"\x00\x13" + good)] == [4000] and stats.malformed == 5
    with pytest.raises(ValueError, match="not in the MAVLink dialect"):
        DatagramParser(1, AUTOPILOT_COMPONENT, (999999,), stats)


def _sim_link_datagrams(n: int, seed: int = 9):
    """``n`` frames of what the two ends of the sim link send, from both presets with GNSS, as datagrams."""
    rng = random.Random(seed)
    home = Home()
    vehicle, autopilot = Packer(1, VEHICLE_COMPONENT), Packer(1, AUTOPILOT_COMPONENT)
    for preset_name in ("gps", "mocap_gps"):
        plant = Plant(on_ground=False, position_ned_m=(1.0, -2.0, -3.0))
        sensors = SensorSuite(preset_name, seed=seed)
        hover = plant.airframe.hover_rotor_speed_rad_s
        for k in range(n):
            truth = plant.truth
            frame = sensors.sample(truth)
            msgs = frame_messages(frame)
            if k % 5 == 0:
                msgs.insert(0, truth_message(truth, home))
            command = ActuatorCommand((hover + rng.uniform(-9, 9), hover), (rng.uniform(-0.1, 0.1), 0.0),
                                      armed=k % 7 != 3)
            answer = [command_message(command, frame.time_us, SCALE)]
            if k % 11 == 0:
                answer += notice_messages(AUTOPILOT_COMPONENT, k % 2 == 0, f"end {k}")
            yield vehicle.pack(msgs), autopilot.pack(answer)
            plant.step(command, 0.004)


class _CountingParser(DatagramParser):
    """A parser that counts the datagrams its fast path handed to the general checks."""

    general = 0

    def _parse(self, data):
        self.general += 1
        return super()._parse(data)


def test_parser_fast_path_gives_what_the_general_checks_give(codec):
    rng = random.Random(12)
    frames_in = (ID_HIL_SENSOR, ID_HIL_GPS, ID_ATT_POS_MOCAP, ID_ACTUATOR_OUTPUT_STATUS, ID_HIL_STATE_QUATERNION,
                 ID_HEARTBEAT, ID_STATUSTEXT)
    answers_in = (ID_HIL_ACTUATOR_CONTROLS, ID_HEARTBEAT, ID_STATUSTEXT)
    fast_stats, general_stats = LinkStats(), LinkStats()
    ends = [(_CountingParser(1, VEHICLE_COMPONENT, frames_in, fast_stats),
             DatagramParser(1, VEHICLE_COMPONENT, frames_in, general_stats)),
            (_CountingParser(1, AUTOPILOT_COMPONENT, answers_in, fast_stats),
             DatagramParser(1, AUTOPILOT_COMPONENT, answers_in, general_stats))]
    signer = mavlink2.MAVLink(None, 1, VEHICLE_COMPONENT)
    signer.signing.secret_key = bytes(range(32))
    signer.signing.sign_outgoing = True
    signed = pymavlink_message(*heartbeat_message(VEHICLE_COMPONENT, mavlink2.MAV_STATE_STANDBY)).pack(signer)
    others = [signed, _pymavlink_pack(2, VEHICLE_COMPONENT, [heartbeat_message(0, 3)]),
              _pymavlink_pack(1, AUTOPILOT_COMPONENT + 1, [heartbeat_message(0, 3)]),
              _pymavlink_pack(1, VEHICLE_COMPONENT, [mavlink2.MAVLink_attitude_message(0, 0, 0, 0, 0, 0, 0)]),
              mavlink2.MAVLink_heartbeat_message(2, 0, 0, 0, 0, 3).pack(mavlink2.MAVLink(None, 1, 1),
                                                                       force_mavlink1=True)]
    valid = mangled = 0
    for datagrams in _sim_link_datagrams(150):
        for (fast, general), data in zip(ends, datagrams):
            before = fast.general
            assert fast.parse(data) == general._parse(data) != []
            assert fast.general == before  # the datagrams of the sim link all take the fast path
            valid += 1
            for _ in range(3):
                bad = bytearray(data)
                mangle = rng.randrange(8)
                if mangle == 0:
                    bad = bad[:rng.randrange(len(bad))]
                elif mangle == 1:
                    bad[rng.randrange(len(bad))] ^= 1 << rng.randrange(8)
                elif mangle == 2:
                    bad[rng.randrange(len(bad))] = rng.choice((0xFD, 0xFE, 0x00, 0x01, 0x02, 0xFF))
                elif mangle == 3:
                    bad = bytes(rng.randrange(256) for _ in range(rng.randrange(1, 12))) + bad
                elif mangle == 4:
                    bad += bytes(rng.randrange(256) for _ in range(rng.randrange(1, 12)))
                elif mangle == 5:
                    at = rng.choice([i for i, b in enumerate(bad) if b == 0xFD]) + rng.choice((1, 2, 5, 6, 7, 8, 9))
                    if at < len(bad):
                        bad[at] = rng.randrange(256)  # a length, flags or id byte of some frame
                else:
                    cut = rng.randrange(len(bad))
                    bad = bad[:cut] + rng.choice(others) + bad[cut:]
                bad = bytes(bad)
                assert fast.parse(bad) == general._parse(bad), bad.hex()
                mangled += 1
    assert fast_stats == general_stats
    assert min(fast_stats.malformed, fast_stats.not_mavlink2, fast_stats.wrong_system,
               fast_stats.unexpected_message) > 0
    assert valid == 600 and mangled == 1800
    # Any bytes-like datagram parses as its bytes.
    data = next(_sim_link_datagrams(1))[0]
    fast = ends[0][0]
    assert fast.parse(bytearray(data)) == fast.parse(memoryview(data)) == fast.parse(data) != []


def _raw_frame(system: int, component: int, msg_id: int, payload: bytes, seq: int = 0) -> bytes:
    """A MAVLink 2 frame of any payload bytes, its CRC by pymavlink."""
    head = bytes((len(payload), 0, 0, seq, system, component, msg_id & 0xFF, msg_id >> 8 & 0xFF, msg_id >> 16))
    crc = mavcrc.x25crc(head + payload)
    crc.accumulate(bytes((mavlink2.mavlink_map[msg_id].crc_extra,)))
    return b"\xfd" + head + payload + struct.pack("<H", crc.crc)


def test_parser_fast_path_takes_payloads_of_every_length(codec):
    rng = random.Random(3)
    accepted = (ID_HIL_SENSOR, ID_ACTUATOR_OUTPUT_STATUS, ID_HIL_ACTUATOR_CONTROLS, ID_STATUSTEXT)
    fast, general = _CountingParser(1, 1, accepted, LinkStats()), DatagramParser(1, 1, accepted, LinkStats())
    for msg_id in accepted:
        size = mavlink2.mavlink_map[msg_id].unpacker.size
        for n in range(size + 6):  # cut anywhere, full, and longer (fields of a newer dialect)
            payload = bytes(rng.randrange(256) for _ in range(n))
            data = _raw_frame(1, 1, msg_id, payload, n) + _raw_frame(1, 1, ID_HIL_SENSOR, payload[:20])
            assert _bits(fast.parse(data)) == _bits(general._parse(data)) and len(general._parse(data)) == 2
    assert fast.general == 0 and fast.stats == general.stats == LinkStats()


@pytest.mark.slow  # over 1.5 s: out of the unit tier
def test_truncated_payloads_unpack_as_zero_padded_ones():
    rng = random.Random(2)
    for msg_id, cls in mavlink2.mavlink_map.items():
        layout = cls.unpacker
        payload = bytes(rng.randrange(256) for _ in range(layout.size))
        for n, (prefix, rest) in enumerate(framing._truncated(msg_id)):
            expected = _bits(layout.unpack(payload[:n] + bytes(layout.size - n)))
            if prefix is None:
                assert _bits(layout.unpack(payload[:n] + rest)) == expected
            else:
                assert prefix.size == n and _bits(prefix.unpack(payload[:n]) + rest) == expected
        unpacked = sum(prefix is not None for prefix, _ in framing._truncated(msg_id))
        assert unpacked >= len(layout.unpack(bytes(layout.size))) + 1  # at least every end of a field
    # HIL_SENSOR.fields_updated cut to 1 or 2 bytes (the usual lengths on the link) unpacks directly.
    assert all(framing._truncated(ID_HIL_SENSOR)[n][0] is not None for n in (61, 62))


def test_packer_cuts_trailing_zeros_as_pymavlink_when_they_change(codec):
    rng = random.Random(6)
    packer = Packer(7, AUTOPILOT_COMPONENT)
    choices = (0.0, -0.0, 1.5, 1e-45, math.inf, math.nan)
    for k in range(400):
        active = rng.choice((0, 1, 0b1111))
        actuators = [rng.choice(choices) for _ in range(rng.choice((0, 1, 4, 32)))]
        feedback = (ID_ACTUATOR_OUTPUT_STATUS, (rng.choice((0, 1, 4000 * k)), active,
                                                *actuators, *[0.0] * (32 - len(actuators))))
        heartbeat = (ID_HEARTBEAT, tuple(rng.choice((0, 0, 1, 255)) for _ in range(6)))
        text = (ID_STATUSTEXT, (rng.choice((0, 6)), rng.choice((b"", b"a", b"x" * 50, b"a\0b")), 0,
                                rng.choice((0, 3))))
        messages = rng.sample([feedback, heartbeat, text], rng.randrange(1, 4))
        seq = packer.seq
        assert packer.pack(messages) == _pymavlink_pack(7, AUTOPILOT_COMPONENT, messages, seq)
    for k in range(1500):  # texts of every length: the kept headers stay bounded
        messages = [(ID_STATUSTEXT, (6, b"t" * (k % 51), 0, 0))]
        seq = packer.seq
        assert packer.pack(messages) == _pymavlink_pack(7, AUTOPILOT_COMPONENT, messages, seq)
    if codec is None:  # the compiled framing keeps no headers
        assert len(packer._encodings[ID_STATUSTEXT][2]) <= framing._HEADERS_KEPT
    uncached = Packer(7, AUTOPILOT_COMPONENT, cache_headers=False)  # as a ground-station link packs
    for k in range(300):
        messages = [(ID_STATUSTEXT, (6, b"t" * (k % 51), 0, 0)), heartbeat]
        seq = uncached.seq
        assert uncached.pack(messages) == _pymavlink_pack(7, AUTOPILOT_COMPONENT, messages, seq)
    assert not any(headers for _, _, headers in uncached._encodings.values())
    with pytest.raises(ValueError, match="system id"):
        Packer(256, 1)
    with pytest.raises(AttributeError):
        packer.system = 3  # the header bytes are built per sender


def _edge_frames():
    """Frames with values at the edges of float32: overflow, NaN, -0.0, subnormal, zero feedback."""
    base = next(f for f in _frames("mocap_gps", 300) if f.gps is not None and f.pose is not None)
    yield base
    yield dataclasses.replace(base, accel_frd_m_s2=(1e39, -1e39, math.nan), gyro_frd_rad_s=(-0.0, 1e-46, 3.4e38),
                              servo_position_m=(0.0, 0.0), rotor_speed_rad_s=(0.0, -0.0), baro_pressure_pa=1e45,
                              mag_updated=False, baro_updated=False, gps=None)
    yield dataclasses.replace(base, pose=dataclasses.replace(base.pose, position_std_m=1e30, attitude_std_rad=math.nan,
                                                             position_ned_m=(1e39, -0.0, math.inf)),
                              temperature_c=math.inf)
    yield dataclasses.replace(base, gps=None, pose=None, mag_updated=0, baro_updated=1)


def test_native_codec_is_built_where_a_compiler_exists():
    compiler = (sysconfig.get_config_var("CC") or "cc").split()[0]
    if os.environ.get("MMC_NATIVE") == "0" or shutil.which(compiler) is None:
        pytest.skip("no C compiler, or MMC_NATIVE=0: the Python framing is the one in use")
    assert framing.NATIVE_CODEC is not None, "a C compiler exists but firmware_py.interface._framing_native was not built or is stale"


def _pack_outcome(packer: Packer, messages):
    """The datagram, or the type of the error, and the sequence number after it."""
    try:
        return packer.pack(messages), packer.seq
    except Exception as exc:  # noqa: BLE001 - the outcome is compared
        return type(exc), packer.seq


@pytest.mark.skipif(framing.NATIVE_CODEC is None, reason="firmware_py.interface._framing_native is not built here")
def test_compiled_packer_gives_the_python_packers_result_or_error_on_odd_values():
    """Values the compiled framing does not take go through struct: the same bytes or the same error."""
    fine = (ID_HEARTBEAT, (0, 2, 3, 4, 5, 3))
    odd_values = [
        (ID_HEARTBEAT, (np.uint32(7), np.int64(2), True, 4, 5, 3)),  # numpy integers, a bool
        (ID_STATUSTEXT, (6, bytearray(b"text"), 0, 0)),  # a bytearray text
        (ID_STATUSTEXT, (6, b"t" * 60, 0, 0)),  # a text longer than the field: cut
        (ID_HIL_ACTUATOR_CONTROLS, (1, 0) + (np.float32(0.25),) * 16 + (1,)),  # numpy floats
        (ID_HIL_ACTUATOR_CONTROLS, (1, 0) + (1e39,) + (0.0,) * 15 + (1,)),  # float overflow
        (ID_HEARTBEAT, (2**32, 2, 3, 4, 5, 3)),  # out of range
        (ID_HEARTBEAT, (-1, 2, 3, 4, 5, 3)),
        (ID_HEARTBEAT, (0, 256, 3, 4, 5, 3)),
        (ID_HEARTBEAT, (0, 2, 3, 4, 5)),  # a value missing
        (ID_HEARTBEAT, [0, 2, 3, 4, 5, 3]),  # values in a list
        (ID_HEARTBEAT, (0.5, 2, 3, 4, 5, 3)),  # a float where an integer goes
        (ID_HIL_SENSOR, (1,) + ("x",) * 13 + (0, 0)),  # not a number
        (999999, ()),  # not in the dialect
        ("0", (0, 2, 3, 4, 5, 3)),
    ]
    for odd in odd_values:
        for messages in ([odd], [fine, odd], (fine, odd), iter([fine, odd])):
            compiled, python = Packer(4, 1), Packer(4, 1, native=False)
            compiled.seq = python.seq = 250
            assert _pack_outcome(compiled, messages if not hasattr(messages, "__next__") else iter([fine, odd])) \
                == _pack_outcome(python, messages), odd


def test_quantise_functions_equal_encode_then_decode(codec):
    parser = DatagramParser(1, VEHICLE_COMPONENT, (ID_HIL_SENSOR, ID_ACTUATOR_OUTPUT_STATUS, ID_HIL_GPS,
                                                   ID_ATT_POS_MOCAP), LinkStats())
    packer = Packer(1, VEHICLE_COMPONENT)
    frames = [*_frames("gps", 100), *_frames("mocap_gps", 100), *_edge_frames()]
    for frame in frames:
        msgs = dict(parser.parse(packer.pack(frame_messages(frame))))
        wire = frame_from_messages(msgs[ID_HIL_SENSOR], msgs[ID_ACTUATOR_OUTPUT_STATUS], msgs.get(ID_HIL_GPS),
                                   msgs.get(ID_ATT_POS_MOCAP))
        assert _bits(quantise_frame(frame)) == _bits(wire)
    answers = DatagramParser(1, AUTOPILOT_COMPONENT, (ID_HIL_ACTUATOR_CONTROLS,), LinkStats())
    rng = random.Random(8)
    values = (0.0, -0.0, 1e-300, 1e300, -1e300, math.inf, math.nan, 140.0, 0.05)
    for k in range(300):
        command = ActuatorCommand((rng.choice(values), rng.uniform(-300, 300)),
                                  (rng.uniform(-0.2, 0.2), rng.choice(values)), armed=rng.choice((True, False, 0, 1)))
        (_, wire), = answers.parse(Packer(1, AUTOPILOT_COMPONENT).pack([command_message(command, k, SCALE)]))
        assert _bits(quantise_command(command, SCALE)) == _bits(command_from_message(wire, SCALE))
        assert wire[0] == k and len(wire) == 19
