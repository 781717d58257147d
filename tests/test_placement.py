"""The adaptive placement of the lockstep's two programs: its trials, its decisions, and how mmc-sitl asks for it."""

from __future__ import annotations

import os
import socket
import threading

import pytest

from firmware_py.interface import transport
from firmware_py.interface.framing import LinkStats
from firmware_py.interface.placement import PAIR, SPLIT, SPLIT_SPIN_S, AdaptivePlacement, parse_adapt
from firmware_py.interface.process import pair_cpu
from firmware_py.interface.transport import CoreWatch, DatagramEndpoint


class Program:
    """One end of a simulated lockstep: its placement, the moves and busy-polls it asked for."""

    def __init__(self, role: int, wall: list, **kwargs) -> None:
        self.pins, self.spins = [], []
        self.placement = AdaptivePlacement(role, 1, (1, 0), self.spins.append, pin=self.pins.append,
                                           clock=lambda: wall[0], **kwargs)


def fly(frames: int, cost_s, **kwargs) -> tuple[Program, Program]:
    """Both ends over ``frames`` frames of 4 ms; a frame takes ``cost_s(frame, placement)`` of wall clock."""
    wall = [0.0]
    vehicle, autopilot = Program(0, wall, **kwargs), Program(1, wall, **kwargs)
    for n in range(frames):
        t_us = n * 4000
        vehicle.placement.frame(t_us)
        autopilot.placement.frame(t_us)
        assert vehicle.placement._step == autopilot.placement._step  # the same trial, frame by frame
        where = SPLIT if vehicle.spins[-1] > 0.0 else PAIR
        wall[0] += cost_s(n, where)
    return vehicle, autopilot


def test_both_ends_move_to_a_faster_split_and_stay():
    vehicle, autopilot = fly(20000, lambda n, where: 100e-6 if where == PAIR else 60e-6)
    assert vehicle.placement.placement == autopilot.placement.placement == SPLIT
    assert vehicle.pins[0] == autopilot.pins[0] == {1}  # both start on the pair's CPU
    assert vehicle.pins[-1] == {1} and autopilot.pins[-1] == {0}  # then a CPU each
    assert vehicle.spins[0] == 0.0 and vehicle.spins[-1] == autopilot.spins[-1] == SPLIT_SPIN_S
    first = vehicle.placement.trials[0]
    assert first[1] == SPLIT and first[2] == pytest.approx(100e-6) and first[3] == pytest.approx(60e-6)
    assert all(kept == SPLIT for _, kept, _, _ in vehicle.placement.trials)  # the pair, tried again, stays slower
    assert vehicle.placement.trials == autopilot.placement.trials


def test_a_split_not_clearly_faster_is_left_and_tried_ever_more_rarely():
    vehicle, autopilot = fly(60000, lambda n, where: 100e-6 if where == PAIR else 95e-6)  # 5 %: within the margin
    assert vehicle.placement.placement == autopilot.placement.placement == PAIR
    assert vehicle.pins[-1] == {1} and autopilot.pins[-1] == {1} and vehicle.spins[-1] == 0.0
    ends = [n for n, *_ in vehicle.placement.trials]
    gaps = [b - a for a, b in zip(ends, ends[1:])]
    trial = 2 * (250 + 10)  # each placement: settling, then the timed window
    assert gaps[:4] == [g + trial for g in (2500, 5000, 10000, 20000)]  # doubled, up to 16 periods
    assert max(gaps) == 20000 + trial


def test_both_ends_go_back_to_the_pair_when_the_host_changes():
    def cost(n, where):
        if n < 10000:
            return 100e-6 if where == PAIR else 50e-6
        return 100e-6 if where == PAIR else 200e-6  # the host became slow to run a busy-polling CPU

    vehicle, autopilot = fly(30000, cost)
    assert [kept for _, kept, _, _ in vehicle.placement.trials][0] == SPLIT
    assert vehicle.placement.placement == autopilot.placement.placement == PAIR
    assert vehicle.pins[-1] == autopilot.pins[-1] == {1} and autopilot.spins[-1] == 0.0


def test_bad_adaptive_placements_are_refused():
    assert parse_adapt("1,1,0") == (1, 1, 0)
    for text in ("1,1", "1,1,1", "a,b,c", "-1,0,1", ""):
        with pytest.raises(ValueError, match="three CPU numbers"):
            parse_adapt(text)
    with pytest.raises(ValueError, match="role"):
        AdaptivePlacement(2, 0, (0, 1), lambda s: None, pin=lambda c: None)
    with pytest.raises(ValueError, match="margin"):
        AdaptivePlacement(0, 0, (0, 1), lambda s: None, margin=1.5, pin=lambda c: None)


def test_a_forced_busy_poll_spins_although_the_cores_look_taken(monkeypatch):
    yields = []
    monkeypatch.setattr(transport.os, "sched_yield", lambda: yields.append(1))
    endpoint = DatagramEndpoint(0, LinkStats(), 0.01, spin_adaptive=True,
                                core_watch=CoreWatch(2, read=lambda: 5, every=1, window=1))
    try:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as peer:
            endpoint.receive(0.002)  # the adaptive spin sees more tasks than CPUs: no busy-poll
            assert not yields
            endpoint.set_spin(0.01)
            timer = threading.Timer(0.003, peer.sendto, (b"late", endpoint.address))
            timer.start()
            got = endpoint.receive(1.0)
            timer.join()
            assert got is not None and got[0] == b"late" and yields  # it spun meanwhile
            yields.clear()
            endpoint.set_spin(0.0)
            endpoint.receive(0.002)
            assert not yields
        with pytest.raises(ValueError, match="spin time"):
            endpoint.set_spin(-1.0)
    finally:
        endpoint.close()


def _children_options(argv: list[str]) -> tuple[list[str], list[str]]:
    from sitl.instances import instance_args
    from sitl.sitl_main import autopilot_argv, build_parser, vehicle_argv

    args = build_parser().parse_args(argv)
    one = instance_args(args, 0)
    return vehicle_argv(one), autopilot_argv(one)


def _option(argv: list[str], name: str) -> str | None:
    return argv[argv.index(name) + 1] if name in argv else None


@pytest.mark.skipif(len(os.sched_getaffinity(0)) < 2, reason="needs two CPUs")
def test_mmc_sitl_asks_both_programs_for_the_adaptive_placement_only_where_it_can_pay():
    for argv in (["--speedup", "0", "-i", "3"], ["--speedup", "0", "-i", "3", "--cpu", "auto"]):
        vehicle, autopilot = _children_options(argv)
        expected = f"{pair_cpu(3)},{pair_cpu(3)},{pair_cpu(4)}"
        assert _option(vehicle, "--cpu-adapt") == _option(autopilot, "--cpu-adapt") == expected
        assert _option(vehicle, "--cpu") is None and _option(vehicle, "--spin") == "0.0"
    for argv in (["--speedup", "1", "-i", "3"], ["--speedup", "0", "-i", "3", "--cpu", "pair"],
                 ["--speedup", "0", "-i", "3", "--count", "2"]):  # paced, asked for, or the cores taken
        vehicle, autopilot = _children_options(argv)
        assert "--cpu-adapt" not in vehicle + autopilot
        assert _option(vehicle, "--cpu") == _option(autopilot, "--cpu") == str(pair_cpu(3))


def test_the_programs_refuse_a_cpu_adapt_they_cannot_follow():
    import argparse

    from firmware_py.interface.process import adaptive_placement
    from firmware_py.interface.transport import LinkError

    class Endpoint:
        def __init__(self):
            self.spins = []

        def set_spin(self, spin_s):
            self.spins.append(spin_s)

    allowed = sorted(os.sched_getaffinity(0))
    assert adaptive_placement(argparse.Namespace(cpu_adapt=None, cpu=None), 0, Endpoint()) is None
    with pytest.raises(LinkError, match="does not go with --cpu"):
        adaptive_placement(argparse.Namespace(cpu_adapt=(0, 0, 1), cpu=frozenset({0})), 0, Endpoint())
    with pytest.raises(LinkError, match="CPUs allowed here are"):
        adaptive_placement(argparse.Namespace(cpu_adapt=(4096, 4096, 4095), cpu=None), 1, Endpoint())
    if len(allowed) >= 2:
        before = os.sched_getaffinity(0)
        try:
            endpoint = Endpoint()
            placement = adaptive_placement(argparse.Namespace(cpu_adapt=(allowed[-1], allowed[-1], allowed[0]),
                                                              cpu=None), 1, endpoint)
            assert placement.placement == PAIR and os.sched_getaffinity(0) == {allowed[-1]}  # moved at once
            assert endpoint.spins == [0.0]
        finally:
            os.sched_setaffinity(0, before)
