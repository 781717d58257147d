"""Signing against the programs: ``mmc-sitl --gcs-signing-key-file`` with a strict keyed receiver on the GCS link.

For 60 s of vehicle time the test is a signed ground station with mixed traffic (streams,
the forwarded ground truth, parameter sets with a command in the same datagram, parameter
list bursts, pings, message-interval changes, a mission upload and download, arm, take-off
and land), at ``--speedup 4`` and ``--speedup 0``. pymavlink holding the key, with no
unsigned callback, must take every frame the vehicle sends: none dropped for its signature
or timestamp, no sequence number skipped, every request answered.

Every process is started in its own session and killed by its group at teardown; every
wait has a wall-clock guard.
"""

from __future__ import annotations

import select
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from firmware_py.interface.process import parse_home
from firmware_py.mavlink import key_from_passphrase, save_key
from gcs.sitl_process import free_instance

from support.processes import kill_groups
from support.signed_traffic import MixedTraffic, StrictReceiver

pytestmark = pytest.mark.process

ROOT = Path(__file__).resolve().parent.parent
KEY = key_from_passphrase("moving mass")
HOME = "47.397742,8.545594,488.0"


def _socket_drops(sock: socket.socket) -> int:
    """Datagrams the kernel dropped on ``sock`` for want of buffer space (/proc/net/udp)."""
    port = sock.getsockname()[1]
    for line in Path("/proc/net/udp").read_text().splitlines()[1:]:
        fields = line.split()
        if int(fields[1].split(":")[1], 16) == port:
            return int(fields[-1])
    return -1


@pytest.mark.parametrize("speedup", ["4", "0"])
def test_a_keyed_receiver_takes_every_frame_for_a_minute_of_mixed_traffic(tmp_path, speedup):
    key_file = tmp_path / "gcs.key"
    save_key(key_file, KEY)
    n = free_instance()
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
    sock.bind(("127.0.0.1", 0))
    out = open(tmp_path / "sitl.out", "wb")
    proc = subprocess.Popen([sys.executable, "-m", "sitl.sitl_main", "-i", str(n), "--speedup", speedup,
                             "--duration", "60", "--home", HOME, "--gcs-port", str(sock.getsockname()[1]),
                             "--gcs-signing-key-file", str(key_file)],
                            cwd=ROOT, stdout=out, stderr=subprocess.STDOUT, start_new_session=True)
    out.close()
    strict = StrictReceiver(KEY, 1 + n)
    traffic = MixedTraffic(KEY, 1 + n, parse_home(HOME))
    peer = None
    try:
        deadline = time.monotonic() + 150.0
        quiet_since = None
        while time.monotonic() < deadline:
            if select.select([sock], [], [], 0.05)[0]:
                data, peer = sock.recvfrom(65536)
                quiet_since = None
                for datagram in traffic.react(strict.feed(data)):
                    sock.sendto(datagram, peer)
            elif proc.poll() is not None:
                quiet_since = quiet_since or time.monotonic()
                if time.monotonic() - quiet_since > 0.5:
                    break
        status = proc.wait(timeout=10)
        drops = _socket_drops(sock)
    finally:
        kill_groups([proc])
        sock.close()
    log = (tmp_path / "sitl.out").read_text(errors="replace")
    assert status == 0, log[-3000:]
    assert "GCS link signed (key file" in log
    assert traffic.t_s >= 59.0, f"reached t = {traffic.t_s} s"
    # the truth from the first request on: 42 samples per vehicle second for about a minute
    assert strict.frames > 8000 and strict.types["HIL_STATE_QUATERNION"] > 2400, strict.types
    assert {"PARAM_VALUE", "COMMAND_ACK", "MISSION_REQUEST_INT", "MISSION_ITEM_INT", "PING", "STATUSTEXT",
            "AUTOPILOT_VERSION", "ATTITUDE"} <= set(strict.types)
    assert strict.dropped == 0 and strict.not_increasing == 0, (strict.dropped, strict.not_increasing)
    assert strict.seq_gaps == 0, f"{strict.seq_gaps} sequence gaps ({drops} dropped by this test's socket)"
    assert traffic.missing() == []
