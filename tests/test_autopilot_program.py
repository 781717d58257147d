"""mmc-sitl end to end: ground-station links, ground truth forwarding, parameter persistence."""

import os
import signal
import socket
import subprocess
import sys
import time

import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

pytestmark = pytest.mark.process

INSTANCE = 9


def _session(param_file, action, wall_limit_s=20.0, extra=()):
    """Run mmc-sitl (with ``extra`` options), talk to its API link, return what ``action(send, msgs)`` returns."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 14540 + INSTANCE))
    sock.settimeout(0.2)
    proc = subprocess.Popen([sys.executable, "-m", "sitl.sitl_main", "-i", str(INSTANCE), "--speedup", "1",
                             "--sensors", "mocap", *(("--param-file", str(param_file)) if param_file else ()),
                             *extra],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, start_new_session=True)
    tx = mavlink.MAVLink(None, srcSystem=245, srcComponent=190)
    rx = mavlink.MAVLink(None)
    rx.robust_parsing = True
    seen, peer, result = [], None, None
    try:
        start = time.monotonic()
        while time.monotonic() - start < wall_limit_s:
            try:
                data, peer = sock.recvfrom(65536)
                seen.extend(rx.parse_buffer(data) or [])
            except socket.timeout:
                pass
            if peer is not None:
                result = action(lambda msg: sock.sendto(msg.pack(tx), peer), seen)
                if result is not None:
                    break
    finally:
        os.killpg(proc.pid, signal.SIGTERM)
        try:
            proc.communicate(timeout=10)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.communicate()
        sock.close()
    return result, seen


def _param(name):
    def action(send, msgs):
        for m in msgs:
            if m.get_type() == "PARAM_VALUE" and m.param_id == name:
                return m.param_value
        send(mavlink.MAVLink_param_request_read_message(1 + INSTANCE, 1, name.encode(), -1))
        return None
    return action


def _asking_for_truth(action):
    """``action``, after asking the API link for the ground truth (which no link sends unasked)."""
    def asking(send, msgs):
        acked = any(m.get_type() == "COMMAND_ACK" and m.command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL
                    and m.result == mavlink.MAV_RESULT_ACCEPTED for m in msgs)
        if not acked:
            if not any(m.get_type() == "HIL_STATE_QUATERNION" for m in msgs):
                send(mavlink.MAVLink_command_long_message(1 + INSTANCE, 1, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                                          mavlink.MAVLINK_MSG_ID_HIL_STATE_QUATERNION, 20_000,
                                                          0, 0, 0, 0, 0))
            return None
        return action(send, msgs)
    return asking


def test_parameters_persist_across_restarts_and_truth_reaches_the_gcs(tmp_path):
    path = tmp_path / "params.json"

    def set_alt(send, msgs):
        for m in msgs:
            if m.get_type() == "PARAM_VALUE" and m.param_id == "MIS_TAKEOFF_ALT" and abs(m.param_value - 2.5) < 1e-6:
                return m.param_value
        send(mavlink.MAVLink_param_set_message(1 + INSTANCE, 1, b"MIS_TAKEOFF_ALT", 2.5,
                                               mavlink.MAV_PARAM_TYPE_REAL32))
        return None

    def truth_then_alt(send, msgs):
        if not any(m.get_type() == "HIL_STATE_QUATERNION" for m in msgs):
            return None
        return set_alt(send, msgs)

    value, seen = _session(path, _asking_for_truth(truth_then_alt))
    assert value == 2.5
    types = {m.get_type() for m in seen}
    assert {"HEARTBEAT", "ATTITUDE", "LOCAL_POSITION_NED", "HIL_STATE_QUATERNION"} <= types
    first_truth = next(k for k, m in enumerate(seen) if m.get_type() == "HIL_STATE_QUATERNION")
    first_ack = next(k for k, m in enumerate(seen) if m.get_type() == "COMMAND_ACK")
    assert first_ack < first_truth  # none before it was asked for
    heartbeat = next(m for m in seen if m.get_type() == "HEARTBEAT")
    assert heartbeat.get_srcSystem() == 1 + INSTANCE and heartbeat.type == mavlink.MAV_TYPE_COAXIAL
    value, _ = _session(path, _param("MIS_TAKEOFF_ALT"))
    assert value == 2.5  # read back after a restart


def test_inprocess_mode_also_forwards_the_ground_truth():
    def truth(send, msgs):
        return next((m for m in msgs if m.get_type() == "HIL_STATE_QUATERNION"), None)

    msg, seen = _session(None, _asking_for_truth(truth), extra=("--inprocess",))
    assert msg is not None, sorted({m.get_type() for m in seen})
    assert msg.get_srcSystem() == 1 + INSTANCE and abs(msg.attitude_quaternion[0]) > 0.9
