"""The ground station's datagram decoder gives exactly what pymavlink's parser gives."""

from __future__ import annotations

import random

import pytest

from firmware_py.mavlink.dialect import mavlink, reset_parser
from gcs.connection.decode import decode_datagram
from support.messages import packable_classes, random_message

def _frames(msgs, seed: int = 0) -> bytes:
    mav = mavlink.MAVLink(None, srcSystem=7, srcComponent=1)
    mav.seq = seed % 256
    return b"".join(bytes(m.pack(mav)) for m in msgs)


def _parser():
    parser = mavlink.MAVLink(None)
    parser.robust_parsing = True  # as the ground station's reader parses
    return parser


def _reference(data: bytes) -> list:
    parser = _parser()
    reset_parser(parser)
    return parser.parse_buffer(data) or []


def _same(ours: list, theirs: list) -> None:
    assert [m.get_type() for m in ours] == [m.get_type() for m in theirs]
    for a, b in zip(ours, theirs):
        assert type(a) is type(b)
        if a.get_type() == "BAD_DATA":
            continue
        assert repr(a.to_dict()) == repr(b.to_dict())  # repr: NaN and -0.0 compared exactly
        assert bytes(a.get_msgbuf()) == bytes(b.get_msgbuf())
        assert vars(a._header) == vars(b._header)
        assert (a._crc, a._signed, a._payload) == (b._crc, b._signed, b._payload)
        assert (a.get_srcSystem(), a.get_srcComponent(), a.get_seq()) == (b.get_srcSystem(), b.get_srcComponent(),
                                                                          b.get_seq())


_CLASSES = packable_classes()


def test_every_message_type_decodes_as_pymavlink_decodes_it():
    rng = random.Random(1)
    assert len(_CLASSES) > 200
    for cls in _CLASSES:
        for zero_tail in (False, True):
            data = _frames([random_message(cls, rng, zero_tail)])
            ours = decode_datagram(data, _parser())
            _same(ours, _reference(data))
            assert len(ours) == 1 and ours[0].get_type() != "BAD_DATA", cls.msgname


def test_a_bundle_of_many_frames_decodes_in_order():
    rng = random.Random(2)
    msgs = [random_message(rng.choice(_CLASSES), rng) for _ in range(40)]
    data = _frames(msgs)
    ours = decode_datagram(data, _parser())
    _same(ours, _reference(data))
    assert len(ours) == 40


@pytest.mark.parametrize("damage", ["crc", "truncated", "garbage_tail", "garbage_head", "unknown_id", "v1",
                                    "signed", "length"])
def test_what_it_does_not_take_goes_to_pymavlink_with_the_same_result(damage):
    rng = random.Random(3)
    msgs = [random_message(rng.choice(_CLASSES), rng) for _ in range(6)]
    good = [_frames([m], seed=k) for k, m in enumerate(msgs)]
    if damage == "crc":
        bad = bytearray(good[2])
        bad[-1] ^= 0x5A
        good[2] = bytes(bad)
    elif damage == "truncated":
        good[-1] = good[-1][:-3]
    elif damage == "garbage_tail":
        good.append(b"\x01\x02\xfd\x05")
    elif damage == "garbage_head":
        good.insert(0, b"\x00\x11")
    elif damage == "unknown_id":
        bad = bytearray(good[1])
        bad[7:10] = (0xF0, 0xFF, 0x00)
        good[1] = bytes(bad)
    elif damage == "v1":
        mav1 = mavlink.MAVLink(None, srcSystem=7, srcComponent=1)
        mav1.WIRE_PROTOCOL_VERSION = "1.0"
        good[3] = bytes(mavlink.MAVLink_heartbeat_message(2, 12, 0, 0, 3, 3).pack(mav1, force_mavlink1=True))
    elif damage == "signed":
        signer = mavlink.MAVLink(None, srcSystem=7, srcComponent=1)
        signer.signing.secret_key = bytes(range(32))
        signer.signing.link_id = 1
        signer.signing.sign_outgoing = True
        signer.signing.timestamp = 1
        good[2] = bytes(mavlink.MAVLink_heartbeat_message(2, 12, 0, 0, 3, 3).pack(signer))
    elif damage == "length":
        bad = bytearray(good[1])
        bad[1] = (bad[1] + 3) % 256
        good[1] = bytes(bad)
    data = b"".join(good)
    _same(decode_datagram(data, _parser()), _reference(data))


def test_the_parser_it_hands_over_to_starts_from_the_frame_it_did_not_take():
    parser = _parser()
    parser.parse_buffer(b"\xfd\x09\x00")  # a partial frame left from an earlier datagram
    heartbeat = mavlink.MAVLink_heartbeat_message(2, 12, 0, 0, 3, 3)
    mav1 = mavlink.MAVLink(None, srcSystem=7, srcComponent=1)
    data = bytes(heartbeat.pack(mav1, force_mavlink1=True))
    ours = decode_datagram(data, parser)
    assert [m.get_type() for m in ours] == ["HEARTBEAT"]


def test_a_parser_that_checks_signatures_parses_the_whole_datagram():
    key = bytes(range(32))
    frames = _frames([mavlink.MAVLink_heartbeat_message(2, 12, 0, 0, 3, 3)] * 2)  # unsigned

    def checking(allow: bool):
        parser = _parser()
        parser.signing.secret_key = key
        parser.signing.allow_unsigned_callback = (lambda mav, msg_id: allow)
        return parser

    for allow in (False, True):
        ours = decode_datagram(frames, checking(allow))
        reference = checking(allow)
        _same(ours, reference.parse_buffer(frames) or [])
        assert [m.get_type() for m in ours] == (["HEARTBEAT"] * 2 if allow else ["BAD_DATA"] * 2)
