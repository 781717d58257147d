"""``mmc-sitl``: start the simulated vehicle and the autopilot, side by side, and stop both.

Starts ``mmc-vehicle`` and ``mmc-autopilot`` as child processes in one process group of
their own (so the terminal's Ctrl-C reaches only this launcher, which stops them in order),
prints where to connect QGroundControl and MAVSDK, and on Ctrl-C, SIGTERM or SIGHUP
stops both: SIGTERM to each child, SIGKILL after a grace period. The children
also get SIGTERM if the launcher itself dies (``PR_SET_PDEATHSIG``), so none is orphaned.
When one child ends (end of the run, or an error), the other is given the time to
notice and end too, then stopped.

``--count N`` starts N such pairs, instances ``-i`` .. ``-i`` + N - 1 on PX4's port scheme
(sim link 4560 + i, system id 1 + i, API link 14540 + i, QGroundControl 14550), each its
own lockstep; when one pair ends the others keep flying (:mod:`sitl.instances`).

``--inprocess`` runs the same vehicle and flight software in this one process instead,
with no sockets (batch work; same trajectory for the same seed).
"""

from __future__ import annotations

import argparse
import logging
import os
import signal
import subprocess
import sys

from firmware_py.interface.ids import EXIT_ERROR, EXIT_OK, EXIT_PEER_ABORTED, EXIT_USAGE, sim_port, system_id
from firmware_py.interface.process import (
    CPU_ANY, CPU_AUTO, CPU_PAIR, add_lockstep_options, add_scenario_options, child_env, die_with_parent, format_spin,
    nonnegative_float, pair_cpu, parse_home, pin_cpus, positive_float, python_module, scenario_conflicts,
)
from firmware_py.interface.transport import DEFAULT_SIM_LINK, SIM_LINKS, PeerAborted, describe_address, sim_address
from firmware_py.mavlink.signing_options import gcs_signing_argv, prepare_gcs_signing
from .instances import Pair, instance_args, stop_all, supervise
from .vehicle_main import add_vehicle_options

__all__ = ["autopilot_argv", "build_parser", "main", "vehicle_argv"]

log = logging.getLogger("mmc-sitl")

#: ``--start-timeout``'s default; with ``--count`` it grows with the programs per CPU.
_DEFAULT_START_TIMEOUT_S = 30.0


def build_parser() -> argparse.ArgumentParser:
    """Command line of ``mmc-sitl``."""
    from firmware_py.autopilot_main import add_software_options

    parser = argparse.ArgumentParser(prog="mmc-sitl", description=__doc__.split("\n\n")[0].replace("``", ""))
    add_vehicle_options(parser)
    add_software_options(parser)
    parser.add_argument("-i", "--instance", type=int, default=0,
                        help="instance N: sim port 4560+N, system id 1+N, MAVSDK port 14540+N")
    parser.add_argument("--count", type=_count, default=1, metavar="N",
                        help="start N vehicle/autopilot pairs, instances -i .. -i+N-1 (PX4's ports: sim 4560+i, "
                             "API 14540+i, QGroundControl 14550 shared; --log, --record and --log-dir per instance)")
    parser.add_argument("--speedup", type=nonnegative_float, default=1.0,
                        help="1: real time (default), N: N times faster, 0: as fast as possible")
    parser.add_argument("--duration", type=positive_float, help="stop after this many seconds of vehicle time")
    add_lockstep_options(parser, launcher=True)
    parser.add_argument("--sim-link", choices=SIM_LINKS, default=DEFAULT_SIM_LINK,
                        help="how the autopilot reaches the vehicle: unix (default on Linux: the socket named after "
                             "the sim port, no IP stack on the way) or udp (127.0.0.1:4560+i; the vehicle serves "
                             "both, its UDP port stays open for other simulators' autopilots)")
    parser.add_argument("--split-cpus", type=_cpu_pair, metavar="V,A",
                        help="pin the vehicle to CPU V and the autopilot to CPU A (with --spin 0.002 the fastest "
                             "lockstep at --speedup 0 on a machine with two free cores, which stay fully busy)")
    parser.add_argument("--log", help="trajectory log file of the vehicle")
    parser.add_argument("--inprocess", action="store_true", help="run vehicle and autopilot in this process")
    add_scenario_options(parser, launcher=True)
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging in both programs")
    return parser


def _count(text: str) -> int:
    """``--count``: a whole number of instances >= 1."""
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be a whole number >= 1, got {text!r}")
    return value


def _cpu_pair(text: str) -> tuple[int, int]:
    """``V,A``: two different CPU numbers (``--split-cpus``)."""
    parts = text.split(",")
    try:
        pair = tuple(int(p) for p in parts)
    except ValueError:
        pair = ()
    if len(pair) != 2 or min(pair) < 0 or pair[0] == pair[1]:
        raise argparse.ArgumentTypeError(f"expected two different CPU numbers V,A, got {text!r}")
    return pair


def placement(args: argparse.Namespace) -> frozenset[int] | None:
    """The CPUs ``--cpu`` gives both programs of this instance (None: the scheduler places them)."""
    return frozenset({pair_cpu(args.instance)}) if args.cpu in (CPU_PAIR, CPU_AUTO) else _listed_cpus(args)


def adaptive_cpus(args: argparse.Namespace) -> tuple[int, int, int] | None:
    """The ``--cpu-adapt P,V,A`` of ``--cpu auto``: the pair's CPU, the vehicle's and the autopilot's when split.

    None (the pair's placement) unless one pair runs at ``--speedup 0`` with two CPUs or more
    allowed: paced, a busy-poll only burns a core; with several pairs the cores are taken.
    """
    if args.cpu != CPU_AUTO or args.speedup != 0.0 or getattr(args, "count", 1) > 1 or args.split_cpus is not None:
        return None
    if len(os.sched_getaffinity(0)) < 2:
        return None
    pair = pair_cpu(args.instance)
    return pair, pair, pair_cpu(args.instance + 1)


def _listed_cpus(args: argparse.Namespace) -> frozenset[int] | None:
    """The CPUs ``--cpu`` lists, None for ``auto``, ``pair`` and ``any`` (in-process: pinned only if asked)."""
    return None if args.cpu in (CPU_AUTO, CPU_PAIR, CPU_ANY) else args.cpu


def _common(args: argparse.Namespace, program: int) -> list[str]:
    """Options both children take; ``program`` 0 is the vehicle, 1 the autopilot (for ``--split-cpus``)."""
    spin = args.spin
    cpus = placement(args) if args.split_cpus is None else None
    if spin[1] and args.split_cpus is None and cpus is not None and len(cpus) == 1:
        spin = (0.0, False)  # both programs on one CPU: a busy-poll would only hold the other one up
    if spin[1] and getattr(args, "count", 1) > 1 and 2 * args.count > len(os.sched_getaffinity(0)):
        spin = (0.0, False)  # more programs than CPUs: a busy-poll takes a core another pair needs
    start_timeout = args.start_timeout
    if getattr(args, "count", 1) > 1 and start_timeout == _DEFAULT_START_TIMEOUT_S:
        # the pairs start at once and share the cores: the start-up (imports, LQR design) takes longer
        start_timeout *= max(1.0, 2 * args.count / len(os.sched_getaffinity(0)))
    out = ["-i", str(args.instance), "--peer-timeout", repr(args.peer_timeout),
           "--start-timeout", repr(start_timeout), "--spin", format_spin(spin)]
    adapt = adaptive_cpus(args)
    if args.split_cpus is not None:
        out += ["--cpu", str(args.split_cpus[program])]
    elif adapt is not None:
        out += ["--cpu-adapt", ",".join(map(str, adapt))]
    elif cpus is not None:
        out += ["--cpu", ",".join(map(str, sorted(cpus)))]
    return out + (["-v"] if args.verbose else [])


#: The options a scenario describes itself (with their defaults): refused next to ``--scenario``.
SCENARIO_DESCRIBES = {"--airframe": None, "--condition": "nominal", "--wind": "calm", "--seed": 0, "--sensors": "gps",
                      "--controller": None, "--script": None, "--autopilot": "real", "--log": None, "--fault": [],
                      "--sim-param": []}


def _scenario_argv(args: argparse.Namespace, program: int) -> list[str]:
    """``--scenario`` and the program's half of ``--record`` (``program`` 0: vehicle, 1: autopilot)."""
    from firmware_py.interface.flight_record import record_paths

    if not args.scenario:
        return []
    argv = ["--scenario", args.scenario]
    return argv + (["--record", str(record_paths(args.record)[program])] if args.record else [])


def vehicle_argv(args: argparse.Namespace) -> list[str]:
    """Command line of the vehicle child for the launcher's options."""
    described = [] if args.scenario else ["--condition", args.condition, "--wind", args.wind, "--seed", str(args.seed),
                                          "--sensors", args.sensors]
    argv = [*python_module("sitl.vehicle_main"), *described, *_scenario_argv(args, 0), "--home", args.home,
            "--imu-rate", repr(args.imu_rate), "--physics-rate", repr(args.physics_rate),
            "--truth-rate", repr(args.truth_rate), "--speedup", repr(args.speedup)]
    if args.airframe:
        argv += ["--airframe", args.airframe]
    if args.duration is not None:
        argv += ["--duration", repr(args.duration)]
    if args.log:
        argv += ["--log", args.log]
    for fault in args.fault:  # each program applies the faults of its own units
        argv += ["--fault", fault]
    for assignment in args.sim_param:
        argv += ["--sim-param", assignment]
    return argv + _common(args, 0)


def autopilot_argv(args: argparse.Namespace) -> list[str]:
    """Command line of the autopilot child for the launcher's options."""
    argv = [*python_module("firmware_py.autopilot_main"), "--home", args.home, *_scenario_argv(args, 1),
            "--gcs-port", str(args.gcs_port), "--api-port", str(args.api_port)]
    if not args.scenario:
        argv += ["--autopilot", args.autopilot]
    if args.airframe:
        argv += ["--airframe", args.airframe]
    if args.controller:
        argv += ["--controller", args.controller]
    if args.no_gcs:
        argv += ["--no-gcs"]
    if args.param_file:
        argv += ["--param-file", args.param_file]
    if args.log_dir:
        argv += ["--log-dir", args.log_dir]
    if args.script:
        argv += ["--script", args.script, "--script-alt", repr(args.script_alt),
                 "--script-hover", repr(args.script_hover), "--script-give-up", repr(args.script_give_up)]
    for fault in args.fault:
        argv += ["--fault", fault]
    return argv + ["--sim-link", args.sim_link] + gcs_signing_argv(args) + _common(args, 1)


def _fly_scenario_inprocess(args: argparse.Namespace) -> int:
    """``--inprocess --scenario``: the campaign workers' flight (no ground-station links), its record written."""
    from firmware_py.interface.flight_record import save_record
    from firmware_py.interface.scenario import Scenario, ScenarioError

    from .scenario import fly

    try:
        pin_cpus(_listed_cpus(args))
        record = fly(Scenario.load(args.scenario), parse_home(args.home))
    except (ScenarioError, ValueError) as exc:
        log.error("%s", exc)
        return EXIT_USAGE
    if args.record:
        try:
            paths = save_record(record, args.record)
        except OSError as exc:
            log.error("cannot write the record %s: %s", args.record, exc.strerror or exc)
            return EXIT_ERROR
        log.info("record: %s, %s", *paths)
    log.info("scenario run ended (%s%s): %d frames, %.3f s vehicle time, %.2f s wall", record.ended_by,
             f": {record.reason}" if record.reason else "", record.frames, record.sim_time_s, record.wall_s)
    return EXIT_OK if record.ended_by in ("autopilot", "duration", "vehicle") else EXIT_ERROR


def _run_inprocess(args: argparse.Namespace) -> int:
    from firmware_py.autopilot_main import build_software
    from firmware_py.interface.airframe import load_airframe, reference_airframe

    from .vehicle_main import InProcessPeer, TrajectoryLog, build_vehicle

    try:
        pin_cpus(_listed_cpus(args))
        sim, scale = build_vehicle(args)
        airframe = load_airframe(args.airframe) if args.airframe else reference_airframe()
        software = build_software(args, airframe, sim.home)
    except Exception as exc:  # report any build failure of either side readably
        log.error("cannot build the simulation (%s: %s)", type(exc).__name__, exc)
        return EXIT_USAGE
    trajectory = TrajectoryLog(args.log) if args.log else None
    try:
        result = sim.run(InProcessPeer(software, scale, sim.home), args.duration, args.speedup, trajectory)
    except PeerAborted as exc:
        log.error("%s", exc)
        return EXIT_PEER_ABORTED
    except KeyboardInterrupt:
        log.info("stopped at t = %.3f s", sim.plant.time_s)
        return EXIT_OK
    finally:
        if trajectory is not None:
            trajectory.close()
    log.info("in-process run ended (%s%s): %d frames, %.3f s vehicle time, %.2f s wall, %.1fx real time",
             result.ended_by, f": {result.reason}" if result.reason else "", result.frames, result.sim_time_s,
             result.wall_s, result.real_time_factor)
    return EXIT_OK


def _check_faults(args: argparse.Namespace) -> None:
    """Refuse bad ``--fault``/``--sim-param`` options before starting anything (FaultError is a ValueError)."""
    from firmware_py.interface.faults import parse_faults

    from .faults import parse_sim_params

    parse_faults(args.fault)
    parse_sim_params(args.sim_param)


def main(argv: list[str] | None = None) -> int:
    """Run ``mmc-sitl``; returns the exit status (the first failing child's, else 0)."""
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="%(asctime)s mmc-sitl %(levelname)s: %(message)s", stream=sys.stderr)
    try:
        system_id(args.instance)
        system_id(args.instance + args.count - 1)
        parse_home(args.home)
        if args.split_cpus is not None and (args.cpu != CPU_AUTO or args.inprocess):
            raise ValueError("--split-cpus places the two programs: it goes with neither --cpu nor --inprocess")
        if args.count > 1 and (args.inprocess or args.split_cpus is not None):
            raise ValueError("--count starts pairs of programs: it goes with neither --inprocess nor --split-cpus")
        if args.split_cpus is not None and not set(args.split_cpus) <= os.sched_getaffinity(0):
            raise ValueError(f"--split-cpus {args.split_cpus[0]},{args.split_cpus[1]}: CPUs allowed here are "
                             f"{sorted(os.sched_getaffinity(0))}")
        problem = scenario_conflicts(args, SCENARIO_DESCRIBES)
        if problem:
            raise ValueError(problem)
        _check_faults(args)
        each = [instance_args(args, k) for k in range(args.count)]
        notes = [prepare_gcs_signing(one, one.instance) for one in each]
    except ValueError as exc:
        log.error("%s", exc)
        return EXIT_USAGE
    if args.inprocess:
        args = each[0]
        if notes[0]:
            log.info("%s", notes[0])
        return _fly_scenario_inprocess(args) if args.scenario else _run_inprocess(args)

    stop = {"signal": None}

    def on_signal(signum, _frame):
        stop["signal"] = signum

    for signum in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
        signal.signal(signum, on_signal)
    pairs: list[Pair] = []
    try:
        env = child_env()
        for one in each:
            children = {}
            pairs.append(Pair(one.instance, children, args.peer_timeout + 1.0 + 0.5 * (args.count - 1)))
            children["vehicle"] = subprocess.Popen(vehicle_argv(one), process_group=0, preexec_fn=die_with_parent,
                                                   env=env)
            children["autopilot"] = subprocess.Popen(autopilot_argv(one), process_group=children["vehicle"].pid,
                                                     preexec_fn=die_with_parent, env=env)
    except OSError as exc:
        log.error("cannot start the simulation: %s", exc)
        stop_all(pairs)
        return EXIT_ERROR
    print(_banner(args, each, pairs, notes), flush=True)
    return supervise(pairs, lambda: stop["signal"])


def _sim_link(args: argparse.Namespace, one: argparse.Namespace) -> str:
    """The sim link of an instance, as the banner gives it."""
    used = describe_address(sim_address(args.sim_link, sim_port(one.instance)))
    return used if args.sim_link == "udp" else f"{used} (udp 127.0.0.1:{sim_port(one.instance)} open too)"


def _banner(args: argparse.Namespace, each: list[argparse.Namespace], pairs: list[Pair], notes: list) -> str:
    """Where to connect: one block for one instance, a line per instance for several."""
    def ids(one, pair) -> str:
        return (f"instance {one.instance}, system id {system_id(one.instance)}; vehicle pid "
                f"{pair.children['vehicle'].pid}, autopilot pid {pair.children['autopilot'].pid}, process group "
                f"{pair.children['vehicle'].pid}")

    if len(pairs) == 1:
        one = each[0]
        return (f"mmc-sitl: {ids(one, pairs[0])}\n"
                f"  sim link:       {_sim_link(args, one)} (vehicle) <-> autopilot\n"
                f"  QGroundControl: UDP {one.gcs_port} (QGroundControl's default; it connects by itself)\n"
                f"  MAVSDK:         udpin://0.0.0.0:{one.api_port}\n"
                f"  signing:        {notes[0] or 'no GCS link'}\n"
                f"  speedup {args.speedup:g}; Ctrl-C stops both")
    lines = [f"mmc-sitl: {len(pairs)} instances, {each[0].instance} to {each[-1].instance}; QGroundControl: UDP "
             f"{each[0].gcs_port} (all of them)"]
    for one, pair, note in zip(each, pairs, notes):
        lines.append(f"  {ids(one, pair)}; sim link {_sim_link(args, one)}; MAVSDK "
                     f"udpin://0.0.0.0:{one.api_port}; signing: {note or 'no GCS link'}")
    lines.append(f"  speedup {args.speedup:g}; when one instance ends the others keep flying; Ctrl-C stops all")
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
