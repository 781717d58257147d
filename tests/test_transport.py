"""The sim link's transport and the programs' link options: the endpoint's sockets, receive and spin, --spin, --cpu."""

from __future__ import annotations

import argparse
import os
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from firmware_py.interface.framing import LinkStats
from firmware_py.interface.process import SPIN_AUTO_S, format_spin, parse_cpus, parse_spin, pin_cpus
from firmware_py.interface.transport import (
    PROBE_EVERY, PROBE_SPINS, UNIX_AVAILABLE, CoreWatch, DatagramEndpoint, LinkError, describe_address, runnable_tasks,
    sim_address, unix_name,
)

ROOT = Path(__file__).resolve().parent.parent
PY = sys.executable


def test_sim_addresses_and_how_they_are_named():
    assert sim_address("udp", 4561) == ("127.0.0.1", 4561)
    assert sim_address("unix", 4561) == unix_name(4561) == b"\0mmc-sitl-4561"
    assert describe_address(("127.0.0.1", 4561)) == "udp 127.0.0.1:4561"
    assert describe_address(b"\0mmc-sitl-4561") == "unix @mmc-sitl-4561"
    with pytest.raises(ValueError, match="sim link must be one of udp, unix"):
        sim_address("tcp", 4561)


@pytest.mark.skipif(not UNIX_AVAILABLE, reason="abstract unix sockets are Linux only")
def test_unix_endpoints_carry_the_same_datagrams_and_refuse_a_taken_name():
    stats, peer_stats = LinkStats(), LinkStats()
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    named = DatagramEndpoint(port, stats, kind="unix")
    anonymous = DatagramEndpoint(0, peer_stats, kind="unix")
    try:
        assert named.address == unix_name(port) and anonymous.address != named.address
        anonymous.send(b"frame", sim_address("unix", port))
        data, source = named.receive(1.0)
        assert data == b"frame" and source == anonymous.address
        named.send(b"answer", source)
        assert anonymous.receive(1.0) == (b"answer", named.address)
        with pytest.raises(LinkError, match=f"cannot bind unix @mmc-sitl-{port}"):
            DatagramEndpoint(port, LinkStats(), kind="unix")
    finally:
        named.close()
    anonymous.send(b"late", unix_name(port))  # nobody bound: counted, not raised
    anonymous.close()
    assert peer_stats.send_errors == 1 and peer_stats.datagrams_out == 1 and stats.datagrams_in == 1


def test_endpoint_receive_waits_within_its_timeout_and_never_blocks_on_zero():
    stats = LinkStats()
    endpoint = DatagramEndpoint(0, stats)
    try:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as peer:
            peer.bind(("127.0.0.1", 0))
            t0 = time.perf_counter()
            assert endpoint.receive(0.0) is None
            assert endpoint.receive(0.03) is None
            waited = time.perf_counter() - t0
            assert 0.03 <= waited < 0.5
            peer.sendto(b"one", endpoint.address)
            peer.sendto(b"two", endpoint.address)
            deadline = time.monotonic() + 2.0
            got = endpoint.receive(1.0)
            assert got == (b"one", peer.getsockname())
            while (second := endpoint.receive(0.0)) is None and time.monotonic() < deadline:
                pass  # loopback delivery is immediate; this only guards a slow machine
            assert second == (b"two", peer.getsockname())
            t0 = time.perf_counter()
            assert endpoint.receive(0.002) is None and time.perf_counter() - t0 < 0.5  # shorter after a longer one
        endpoint.send(b"x" * 10, ("127.0.0.1", 9))  # nobody listens: the ICMP error is ignored
        assert endpoint.receive(0.01) is None
        assert stats.datagrams_in == 2 and stats.datagrams_out == 1 and stats.send_errors == 0
    finally:
        endpoint.close()


def test_adaptive_spin_stops_while_the_peer_is_slow_and_resumes_when_it_is_quick():
    endpoint = DatagramEndpoint(0, LinkStats(), SPIN_AUTO_S, spin_adaptive=True)
    fixed = DatagramEndpoint(0, LinkStats(), SPIN_AUTO_S)
    try:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as peer:
            peer.bind(("127.0.0.1", 0))
            assert endpoint.spinning and fixed.spinning
            assert endpoint.receive(0.02) is None and fixed.receive(0.02) is None  # a slow peer (or none)
            assert not endpoint.spinning and fixed.spinning
            assert endpoint.receive(0.0) is None and not endpoint.spinning  # a poll decides nothing
            for _ in range(20):  # a receive preempted for longer than the spin would not count: retry
                peer.sendto(b"quick", endpoint.address)
                time.sleep(0.01)  # queued before the receive starts: it completes at once
                assert endpoint.receive(1.0) == (b"quick", peer.getsockname())
                if endpoint.spinning:
                    break
            assert endpoint.spinning
            timer = threading.Timer(0.02, peer.sendto, (b"late", endpoint.address))
            timer.start()
            try:
                assert endpoint.receive(1.0) == (b"late", peer.getsockname())  # 20 ms: longer than the spin
            finally:
                timer.join()
            assert not endpoint.spinning
    finally:
        endpoint.close()
        fixed.close()
    off = DatagramEndpoint(0, LinkStats(), 0.0, spin_adaptive=True)
    try:
        assert not off.spinning
    finally:
        off.close()


def test_adaptive_spin_probes_again_for_a_peer_whose_answers_wait_on_its_own_wake_up():
    """Stopped spinning, it spins longer on every PROBE_EVERY-th receive: a peer answering later than
    the spin (it blocks too) but within the probe turns spinning back on, and it stays on for a
    while whatever the timing, so that the peer's own probe finds this end spinning."""
    spin = 0.001
    endpoint = DatagramEndpoint(0, LinkStats(), spin, spin_adaptive=True, core_watch=CoreWatch(2, read=lambda: 1))
    late = 3 * spin  # every answer comes this long after the receive starts: after a spin, within a probe
    started = [0.0]
    endpoint._try_recv = lambda flags=0: (b"late", ("127.0.0.1", 9)) if time.perf_counter() - started[0] >= late \
        else None

    def blocking(deadline):
        while time.perf_counter() - started[0] < late:
            time.sleep(spin / 4)
        return b"late", ("127.0.0.1", 9)

    endpoint._blocking_receive = blocking
    try:
        endpoint.spinning = False
        receives = 0
        while not endpoint.spinning and receives < 4 * PROBE_EVERY:
            started[0] = time.perf_counter()
            assert endpoint.receive(1.0) == (b"late", ("127.0.0.1", 9))
            receives += 1
        assert endpoint.spinning and receives % PROBE_EVERY == 0  # found by a probe, not before
        assert late < PROBE_SPINS * spin
        for _ in range(PROBE_EVERY):  # then it keeps spinning for a while though every answer is late
            assert endpoint.spinning
            started[0] = time.perf_counter()
            endpoint.receive(1.0)
        started[0] = time.perf_counter()
        endpoint.receive(1.0)
        assert not endpoint.spinning  # and stops again
    finally:
        endpoint.close()


def test_core_watch_says_free_only_while_no_reading_found_more_tasks_than_cpus():
    readings = iter([1, 2, 3, 2, 2, 2, None, 2, 5, 1, 1, 1, 1])
    watch = CoreWatch(2, read=lambda: next(readings), every=1, window=2)
    seen = [watch.free() for _ in range(13)]
    assert seen == [True, True, False, False, True, True, True, True, False, False, True, True, True]
    slow = CoreWatch(2, read=lambda: 9, every=3, window=1)
    assert [slow.free() for _ in range(4)] == [True, True, False, False]  # read on every third call
    with open("/proc/loadavg", "rb") as f:
        assert runnable_tasks(f.fileno()) >= 1  # the reader itself runs
    assert runnable_tasks(-1) is None


def test_adaptive_spin_does_not_busy_poll_while_the_cores_are_taken():
    for free, spins in ((True, True), (False, False)):
        endpoint = DatagramEndpoint(0, LinkStats(), 0.02, spin_adaptive=True,
                               core_watch=CoreWatch(2, read=lambda free=free: 1 if free else 3, every=1))
        tries = []
        plain = endpoint._try_recv
        endpoint._try_recv = lambda flags=socket.MSG_DONTWAIT, tries=tries, plain=plain: tries.append(flags) or plain(flags)
        try:
            assert endpoint.receive(0.05) is None
            polled = sum(1 for flags in tries if flags == socket.MSG_DONTWAIT)
            # spinning: many tries (at least a few on a loaded machine, where each yield gives the CPU away);
            # not: at most the one after the blocking receive
            assert (polled >= 3 if spins else polled <= 1), f"free {free}: {polled} non-blocking polls"
        finally:
            endpoint.close()


@pytest.mark.process
def test_spin_option_takes_auto_or_seconds():
    assert parse_spin("auto") == (SPIN_AUTO_S, True) == parse_spin(" AUTO ")
    assert parse_spin("0") == (0.0, False) and parse_spin("0.002") == (0.002, False)
    for spin in (parse_spin("auto"), parse_spin("0.002"), parse_spin("0")):
        assert parse_spin(format_spin(spin)) == spin
    for bad in ("", "fast", "-0.1", "nan", "inf", "2"):
        with pytest.raises(argparse.ArgumentTypeError):
            parse_spin(bad)
    result = subprocess.run([PY, "-m", "sitl.vehicle_main", "--spin", "fast"], cwd=ROOT, capture_output=True,
                            text=True, timeout=60)
    assert result.returncode == 2 and "--spin: must be 'auto' or seconds" in result.stderr


def test_cpu_lists_parse_like_taskset():
    assert parse_cpus("0") == {0}
    assert parse_cpus("0,2-4") == {0, 2, 3, 4}
    for bad in ("", "a", "-1", "3-1", "0,,1"):
        with pytest.raises(argparse.ArgumentTypeError):
            parse_cpus(bad)
    allowed = os.sched_getaffinity(0)
    try:
        pin_cpus(None)
        assert os.sched_getaffinity(0) == allowed
        pin_cpus({min(allowed)})
        assert os.sched_getaffinity(0) == {min(allowed)}
        with pytest.raises(LinkError, match="cannot pin to CPU 4096"):
            pin_cpus({4096})
    finally:
        os.sched_setaffinity(0, allowed)
