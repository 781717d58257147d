"""Signed output and the signing options of the programs, in process.

Signed output: frames are signed as they leave, byte for byte as pymavlink signs them, with
timestamps strictly increasing in send order whatever a poll mixes (queued broadcasts,
direct replies, bundles), never behind the wall clock and never going back across a
restart. Options: ``--gcs-signing-key-file``, ``--gcs-signing-passphrase``,
``--no-gcs-signing``, the default key file per instance, and every bad key file.
"""

from __future__ import annotations

import argparse
import hashlib
import logging
import os
import socket
import time

import pytest

from firmware_py.interface.framing import Packer
from firmware_py.interface.ids import EXIT_USAGE, ID_HIL_STATE_QUATERNION
from firmware_py.mavlink import LinkConfig, Signing, UdpLink, key_from_passphrase, load_key, save_key
from firmware_py.mavlink.dialect import mavlink as M
from firmware_py.mavlink.link import BUNDLE_BYTES
from firmware_py.mavlink.signing import SigningError, sign_frame, signing_timestamp
from firmware_py.mavlink.signing_options import (
    add_gcs_signing_options, default_key_file, gcs_signing, gcs_signing_argv, prepare_gcs_signing,
)

from support.gcs_harness import make_vehicle
from support.signed_traffic import MixedTraffic, StrictReceiver

KEY = key_from_passphrase("moving mass")
OTHER_KEY = key_from_passphrase("not the key")


def _stamp(frame: bytes) -> int:
    return int.from_bytes(frame[-12:-6], "little")


# ---------------------------------------------------------------------------------- the frame
def test_sign_frame_is_what_pymavlink_signs():
    ours = M.MAVLink(None, srcSystem=3, srcComponent=1)
    theirs = M.MAVLink(None, srcSystem=3, srcComponent=1)
    theirs.signing.secret_key, theirs.signing.sign_outgoing, theirs.signing.link_id = KEY, True, 5
    messages = [
        M.MAVLink_heartbeat_message(M.MAV_TYPE_COAXIAL, M.MAV_AUTOPILOT_GENERIC, 0, 0, 3, 3),
        M.MAVLink_statustext_message(M.MAV_SEVERITY_INFO, b"signed at the moment of sending", 0, 0),
        M.MAVLink_param_value_message(b"MIS_TAKEOFF_ALT", 2.5, M.MAV_PARAM_TYPE_REAL32, 120, 7),
        M.MAVLink_available_modes_message(9, 1, 0, 65536, 0, b"Manual"),
        M.MAVLink_command_ack_message(M.MAV_CMD_REQUEST_MESSAGE, 0, 0, 0, 245, 190),
    ]
    stamp = signing_timestamp(time.time())
    for i in range(300):  # across the sequence-number wrap
        msg = messages[i % len(messages)]
        ours.seq = theirs.seq = i & 0xFF
        theirs.signing.timestamp = stamp + 7 * i
        assert sign_frame(msg.pack(ours), KEY, 5, stamp + 7 * i) == msg.pack(theirs)
    with pytest.raises(ValueError):
        sign_frame(messages[0].pack(theirs), KEY, 5, stamp)  # already signed


def test_wire_values_are_signed_as_they_leave_without_pymavlink_objects():
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    rx.settimeout(2.0)
    values = (1_234_567, 1.0, 0.0, 0.0, 0.0, 0.1, -0.2, 0.3, 473_977_418, 85_455_939, 488_000, 10, -20, 30,
              100, 120, 5, -3, 981)
    link = UdpLink(LinkConfig("signed", ("127.0.0.1", 0), rx.getsockname(), signing=Signing(key=KEY, link_id=4)), 3)
    try:
        link.send_wire(ID_HIL_STATE_QUATERNION, values)
        frame = rx.recv(512)
        plain = Packer(3, 1, cache_headers=False).pack(((ID_HIL_STATE_QUATERNION, values),))
        assert frame == sign_frame(plain, KEY, 4, _stamp(frame))
        reader = M.MAVLink(None)
        reader.signing.secret_key = KEY
        msg = reader.parse_char(frame)
        assert msg.get_signed() and (msg.time_usec, msg.lat, msg.zacc) == (1_234_567, 473_977_418, 981)
        assert link.signing.counters.signed == 1
    finally:
        link.close()
        rx.close()


# ---------------------------------------------------------------------------------- timestamps
class FakeClock:
    def __init__(self, t: float) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t


def test_timestamps_increase_in_signing_order_and_follow_the_wall_clock():
    clock = FakeClock(time.time())
    sig = Signing(key=KEY, clock=clock)
    frame = M.MAVLink_heartbeat_message(6, 8, 0, 0, 3, 3).pack(M.MAVLink(None))
    first = _stamp(sig.sign(frame))
    assert first == signing_timestamp(clock.t)
    stamps = [_stamp(sig.sign(frame)) for _ in range(100)]  # faster than the clock's resolution
    assert stamps == list(range(first + 1, first + 101))
    clock.t -= 3600.0  # the clock steps back an hour: the timestamps do not
    assert _stamp(sig.sign(frame)) == first + 101
    clock.t += 7200.0
    assert _stamp(sig.sign(frame)) == signing_timestamp(clock.t)


def test_a_timestamp_ahead_of_the_wall_clock_is_reserved_across_a_restart(tmp_path):
    key_file = tmp_path / "gcs.key"
    save_key(key_file, KEY)
    stamp_file = tmp_path / "gcs.key.timestamp"
    frame = M.MAVLink_heartbeat_message(6, 8, 0, 0, 3, 3).pack(M.MAVLink(None))
    sig = Signing(key_file=key_file)
    for _ in range(1000):
        sig.sign(frame)
    assert not stamp_file.exists()  # following the wall clock: nothing to write
    # A ground station whose clock is an hour ahead: its verified frames raise the local timestamp.
    peer = M.MAVLink(None, srcSystem=245, srcComponent=190)
    peer.signing.secret_key, peer.signing.sign_outgoing, peer.signing.link_id = KEY, True, 1
    peer.signing.timestamp = signing_timestamp(time.time() + 3600.0)
    assert sig.check(M.MAVLink_heartbeat_message(6, 8, 0, 0, 3, 3).pack(peer), 0) is None
    last = _stamp(sig.sign(frame))
    assert last > signing_timestamp(time.time() + 3599.0)
    assert int(stamp_file.read_text()) >= last + 9 * 100_000 and (stamp_file.stat().st_mode & 0o777) == 0o600
    restarted = Signing(key_file=key_file)
    assert restarted.key == KEY and _stamp(restarted.sign(frame)) > last
    stamp_file.write_text("garbage\n")
    assert Signing(key_file=key_file).timestamp == 0  # unusable: a warning, the wall clock


def test_signed_frames_leave_in_timestamp_order_whatever_a_poll_mixes():
    """The issue's case: queued broadcasts, a PARAM_SET and a COMMAND_LONG in one datagram, one poll."""
    v = make_vehicle(signing=Signing(key=KEY, link_id=2))
    try:
        g = v.clients["gcs"]
        strict = StrictReceiver(KEY, 1)
        g.sign(KEY)
        v.run(0.5)
        g.drain()
        from firmware_py.interface.hil_codec import truth_message
        for i in range(5):
            value = 2.0 + 0.1 * i
            a = M.MAVLink_param_set_message(1, 1, b"MIS_TAKEOFF_ALT", value, M.MAV_PARAM_TYPE_REAL32).pack(g.mav)
            g.mav.seq += 1
            b = M.MAVLink_command_long_message(1, 1, M.MAV_CMD_REQUEST_MESSAGE, 0,
                                               M.MAVLINK_MSG_ID_AUTOPILOT_VERSION, 0, 0, 0, 0, 0, 0).pack(g.mav)
            g.mav.seq += 1
            v.service.queue_wire(ID_HIL_STATE_QUATERNION, truth_message(v.sim.plant.truth, v.autopilot.home)[1])
            g.send_raw(a + b)
            time.sleep(0.005)
            v.step()  # one poll: the queued truth, the echo, the ACK, the reply, the streams due
            got = []
            deadline = time.monotonic() + 2.0
            while time.monotonic() < deadline and not {"PARAM_VALUE", "COMMAND_ACK"} <= {m.get_type() for m in got}:
                try:
                    data, _ = g.sock.recvfrom(65536)
                except BlockingIOError:
                    time.sleep(0.001)
                    continue
                got += strict.feed(data)
            assert any(m.get_type() == "PARAM_VALUE" and abs(m.param_value - value) < 1e-6 for m in got)
        g.sock.settimeout(0.2)
        try:
            while True:
                strict.feed(g.sock.recv(65536))
        except TimeoutError:
            pass
        assert strict.dropped == 0 and strict.not_increasing == 0 and strict.seq_gaps == 0
        assert strict.types.get("HIL_STATE_QUATERNION") == 5 and strict.types.get("AUTOPILOT_VERSION") == 5
    finally:
        v.close()


def test_bundles_of_signed_frames_stay_within_the_datagram_size():
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    rx.settimeout(2.0)
    link = UdpLink(LinkConfig("signed", ("127.0.0.1", 0), rx.getsockname(), signing=Signing(key=KEY)), 1)
    strict = StrictReceiver(KEY, 1)
    try:
        link.begin_bundle()
        for i in range(60):
            link.send(M.MAVLink_statustext_message(M.MAV_SEVERITY_INFO, b"x" * 50, 0, 0))
            if i == 30:  # a reply in the middle: what was held goes first
                link.send(M.MAVLink_command_ack_message(1, 0, 0, 0, 245, 190), rx.getsockname())
        link.flush_bundle()
        sizes, msgs = [], []
        while len(msgs) < 61:
            data = rx.recv(65536)
            sizes.append(len(data))
            msgs += strict.feed(data)
        assert max(sizes) <= BUNDLE_BYTES and len(sizes) >= 3
        assert [m.get_type() for m in msgs] == ["STATUSTEXT"] * 31 + ["COMMAND_ACK"] + ["STATUSTEXT"] * 29
        assert strict.dropped == 0 and strict.not_increasing == 0 and strict.seq_gaps == 0
    finally:
        link.close()
        rx.close()


@pytest.mark.slow
def test_a_keyed_receiver_takes_every_frame_of_mixed_traffic_in_process():
    from firmware_py.interface.hil_codec import truth_message

    v = make_vehicle(clients=("gcs",), signing=Signing(key=KEY))
    try:
        g = v.clients["gcs"]
        strict = StrictReceiver(KEY, 1)
        traffic = MixedTraffic(KEY, 1, v.autopilot.home, fly=False)
        end = 25.0
        while v.time_s < end:
            sample = v.sim.step()
            v.service.queue_wire(ID_HIL_STATE_QUATERNION, truth_message(v.sim.plant.truth, v.autopilot.home)[1])
            v.service.poll(time.monotonic(), sample.frame)
            msgs = []
            while True:
                try:
                    data, _ = g.sock.recvfrom(65536)
                except BlockingIOError:
                    break
                msgs += strict.feed(data)
            for datagram in traffic.react(msgs):
                g.send_raw(datagram)
        assert strict.frames > 5000 and strict.types["HIL_STATE_QUATERNION"] > 6000
        assert strict.dropped == 0 and strict.not_increasing == 0 and strict.seq_gaps == 0
        assert traffic.missing() == []
    finally:
        v.close()


# ---------------------------------------------------------------------------------- options
def _options(*argv: str, instance: int = 0) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    add_gcs_signing_options(parser)
    args = parser.parse_args(argv)
    args.instance = instance
    return args


@pytest.fixture
def state(tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_STATE_HOME", str(tmp_path / "state"))
    return tmp_path / "state" / "mmc-birotor"


def test_default_is_signing_capable_with_a_key_file_per_instance(state):
    for instance in (0, 3):
        args = _options(instance=instance)
        path = state / f"instance-{instance}" / "gcs-signing.key"
        assert default_key_file(instance) == path
        assert "unsigned until a SETUP_SIGNING" in prepare_gcs_signing(args, instance)
        sig = gcs_signing(args, instance)
        assert sig.key is None and sig.key_file == path and gcs_signing_argv(args) == []
    save_key(default_key_file(3), KEY)  # what a SETUP_SIGNING leaves: the next start signs
    assert "GCS link signed" in prepare_gcs_signing(_options(instance=3), 3)
    assert gcs_signing(_options(instance=3), 3).key == KEY and gcs_signing(_options(), 0).key is None


def test_setup_signing_provisions_the_programs_default_key_file(state):
    from support.gcs_harness import Client

    from firmware_py.autopilot_main import build_parser, build_software
    from firmware_py.interface.airframe import reference_airframe
    from firmware_py.interface.process import parse_home

    client = Client()
    args = build_parser().parse_args(["-i", "97", "--gcs-port", str(client.address[1])])
    software = build_software(args, reference_airframe(), parse_home(args.home))
    try:
        service = next(s for s in software.services if hasattr(s, "link"))
        link = service.link("gcs")
        client.target = link.local_address
        assert link.signing is not None and not link.signing.required
        client.send(M.MAVLink_setup_signing_message(98, 1, list(KEY), signing_timestamp(time.time())))
        time.sleep(0.05)
        service.poll(time.monotonic())
        key_file = state / "instance-97" / "gcs-signing.key"
        assert load_key(key_file) == KEY and (key_file.stat().st_mode & 0o777) == 0o600
        assert link.signing.required and (key_file.parent.stat().st_mode & 0o777) == 0o700
    finally:
        software.close()
        client.close()


def test_passphrase_writes_an_owner_only_key_file(state, tmp_path, caplog):
    args = _options("--gcs-signing-passphrase", "moving mass", instance=2)
    note = prepare_gcs_signing(args, 2)
    path = state / "instance-2" / "gcs-signing.key"
    assert "signed" in note and load_key(path) == hashlib.sha256(b"moving mass").digest()
    assert (path.stat().st_mode & 0o777) == 0o600
    assert args.gcs_signing_passphrase is None and gcs_signing_argv(args) == ["--gcs-signing-key-file", str(path)]
    assert gcs_signing(args, 2).key == KEY
    # A given file, with the instance in its name; another passphrase replaces the key (with a warning).
    template = str(tmp_path / "keys" / "vehicle-{instance}.key")
    save_key(tmp_path / "keys" / "vehicle-5.key", OTHER_KEY)
    with caplog.at_level(logging.WARNING):
        prepare_gcs_signing(_options("--gcs-signing-key-file", template, "--gcs-signing-passphrase", "moving mass",
                                     instance=5), 5)
    assert load_key(tmp_path / "keys" / "vehicle-5.key") == KEY and "replacing" in caplog.text
    assert gcs_signing(_options("--gcs-signing-key-file", template, instance=5), 5).key == KEY


def test_no_gcs_signing_and_runs_without_a_gcs_link(state):
    args = _options("--no-gcs-signing")
    assert "--no-gcs-signing" in prepare_gcs_signing(args, 0) and gcs_signing(args, 0) is None
    assert gcs_signing_argv(args) == ["--no-gcs-signing"]
    with pytest.raises(SigningError, match="goes with neither"):
        prepare_gcs_signing(_options("--no-gcs-signing", "--gcs-signing-passphrase", "x"), 0)
    args = _options("--gcs-signing-key-file", "/nonexistent/key")
    args.no_gcs = True
    assert prepare_gcs_signing(args, 0) is None  # no GCS link: nothing to sign


def _unreadable(path, monkeypatch):
    """Make ``path`` unreadable: by its mode, or, for root (who reads anything), by the read failing."""
    path.chmod(0o000)
    if os.geteuid() == 0:
        from pathlib import Path

        real = Path.read_bytes

        def refuse(self):
            if self == path:
                raise PermissionError(13, "Permission denied")
            return real(self)

        monkeypatch.setattr(Path, "read_bytes", refuse)


@pytest.mark.parametrize("case, message", [
    ("missing", "no such file .*--gcs-signing-passphrase creates it"),
    ("short", "must be 32 bytes"),
    ("garbage", "neither 32 raw bytes nor 64 hex digits"),
    ("world-readable", r"accessible to other users \(mode 0644\).*chmod 600"),
    ("group-readable", r"accessible to other users \(mode 0640\)"),
    ("unreadable", "cannot read it"),
    ("directory", "not a regular file"),
    ("zeros", "all-zero key"),
])
def test_bad_key_files_are_refused_with_the_reason(state, tmp_path, monkeypatch, case, message):
    path = tmp_path / "gcs.key"
    if case == "directory":
        path.mkdir()
    elif case != "missing":
        content = {"short": "0123\n", "garbage": "z" * 64, "zeros": "00" * 32}.get(case, KEY.hex())
        path.write_text(content)
        path.chmod({"world-readable": 0o644, "group-readable": 0o640}.get(case, 0o600))
    if case == "unreadable":
        _unreadable(path, monkeypatch)
    args = _options("--gcs-signing-key-file", str(path))
    with pytest.raises(SigningError, match=message):
        prepare_gcs_signing(args, 0)
    with pytest.raises(SigningError):
        gcs_signing(args, 0)


def test_the_programs_refuse_a_bad_key_file_before_starting(state, tmp_path, caplog):
    from firmware_py import autopilot_main
    from sitl import sitl_main

    bad = tmp_path / "gcs.key"
    bad.write_text(KEY.hex())
    bad.chmod(0o644)
    with caplog.at_level(logging.ERROR):
        assert autopilot_main.main(["--gcs-signing-key-file", str(bad), "-i", "96"]) == EXIT_USAGE
        assert sitl_main.main(["--gcs-signing-key-file", str(tmp_path / "none.key"), "-i", "96"]) == EXIT_USAGE
    assert "chmod 600" in caplog.text and "none.key: no such file" in caplog.text


def test_a_key_that_cannot_be_saved_is_used_and_reported(tmp_path, caplog):
    blocker = tmp_path / "not-a-folder"
    blocker.write_text("")
    sig = Signing(key_file=blocker / "gcs.key")
    with caplog.at_level(logging.ERROR):
        sig.set_key(KEY)
    assert sig.required and "could not be written" in caplog.text and "restart will not know it" in caplog.text
