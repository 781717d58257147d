"""``mmc-vehicle``: the simulated vehicle (plant, sensors, environment) on the sim link.

Binds UDP 127.0.0.1:4560+N, waits for the autopilot's HEARTBEAT, then runs the lockstep
of docs/protocol.md (:mod:`sitl.vehicle_link`): one frame datagram per IMU period (250 Hz by default), one
HIL_ACTUATOR_CONTROLS back, then the physics advances one period (1 kHz RK4 steps). Time
is the plant's; ``--speedup`` only paces the loop to the wall clock.

:class:`VehicleSim` is the loop itself; it runs against a *peer*, the link to another
process (:class:`LinkPeer`) or the autopilot in this process (:class:`InProcessPeer`),
so both modes share every line of the vehicle code.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import struct
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from firmware_py.interface.airframe import AirframeError, load_airframe, reference_airframe
from firmware_py.interface.conditions import CONDITIONS, parse_conditions
from firmware_py.interface.geodesy import Home
from firmware_py.interface.hil_codec import (
    ActuatorScale, command_from_message, frame_messages, quantise_command, quantise_frame, truth_message,
)
from firmware_py.interface.ids import (
    EXIT_ERROR, EXIT_OK, EXIT_PEER_ABORTED, EXIT_PEER_TIMEOUT, EXIT_USAGE, sim_port, system_id,
)
from firmware_py.interface.messages import ActuatorCommand, SensorFrame, TruthState
from firmware_py.interface.process import (
    StopRequested, adaptive_placement, add_link_options, add_scenario_options, install_stop_handlers,
    nonnegative_float, parse_home, pin_cpus, positive_float, scenario_conflicts, write_stats,
)
from firmware_py.interface.transport import LinkError, LinkTimeout, PeerAborted
from .environment import WindConfig
from .plant import Plant, PlantError
from .sensors import PRESETS, SensorSuite, preset
from .vehicle_link import VehicleLink

__all__ = ["COLUMNS", "InProcessPeer", "LinkPeer", "RunResult", "TrajectoryLog", "VehicleSim", "add_vehicle_options",
           "build_vehicle", "main", "parse_wind", "read_trajectory"]

log = logging.getLogger("mmc-vehicle")

#: Columns of a trajectory log: the truth each frame was sampled from and the answer.
COLUMNS = (
    "time_s", "pos_n_m", "pos_e_m", "pos_d_m", "vel_n_m_s", "vel_e_m_s", "vel_d_m_s", "qw", "qx", "qy", "qz",
    "rate_x_rad_s", "rate_y_rad_s", "rate_z_rad_s", "chi_m", "upsilon_m", "rotor1_rad_s", "rotor2_rad_s",
    "cmd_rotor1_rad_s", "cmd_rotor2_rad_s", "cmd_chi_m", "cmd_upsilon_m", "cmd_armed",
)
_MAGIC = b"MMCTRAJ1\n"
_RECORD = struct.Struct(f"<{len(COLUMNS)}d")


class TrajectoryLog:
    """Streams one binary record per frame (``COLUMNS``, float64) to a file."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self._file = open(self.path, "wb")
        self._file.write(_MAGIC + json.dumps(list(COLUMNS)).encode() + b"\n")
        self.records = 0

    def write(self, truth: TruthState, command: ActuatorCommand) -> None:
        """Append the record of one frame."""
        self._file.write(_RECORD.pack(
            truth.time_s, *truth.position_ned_m, *truth.velocity_ned_m_s, *truth.quaternion_wxyz,
            *truth.angular_velocity_frd_rad_s, *truth.mass_position_m, *truth.rotor_speed_rad_s,
            *command.rotor_speed_rad_s, *command.mass_position_m, 1.0 if command.armed else 0.0))
        self.records += 1

    def close(self) -> None:
        """Flush and close."""
        self._file.close()


def read_trajectory(path: str | Path) -> np.ndarray:
    """A trajectory log as an ``(n, len(COLUMNS))`` float64 array."""
    data = Path(path).read_bytes()
    if not data.startswith(_MAGIC):
        raise ValueError(f"{path}: not a trajectory log")
    body = data[data.index(b"\n", len(_MAGIC)) + 1:]
    usable = len(body) - len(body) % _RECORD.size
    return np.frombuffer(body[:usable], dtype="<f8").reshape(-1, len(COLUMNS)).copy()


@dataclass(frozen=True)
class RunResult:
    """How a run went: frames exchanged, vehicle and wall time, why it ended."""

    frames: int
    sim_time_s: float
    wall_s: float
    ended_by: str
    reason: str = ""

    @property
    def real_time_factor(self) -> float:
        """Vehicle seconds per wall-clock second."""
        return self.sim_time_s / self.wall_s if self.wall_s > 0 else math.inf


class LinkPeer:
    """The autopilot in another process, over a :class:`~sitl.vehicle_link.VehicleLink`.

    The ground truth of a frame travels in the next frame's datagram: its
    HIL_STATE_QUATERNION is encoded while the autopilot steps, off the lockstep's
    critical path (the message carries its own ``time_usec``).
    """

    def __init__(self, link: VehicleLink, scale: ActuatorScale, home: Home) -> None:
        self.link = link
        self.scale = scale
        self.home = home
        self._truth: TruthState | None = None  # to encode while waiting for the answer
        self._truth_msg: tuple | None = None  # encoded, for the next datagram
        #: The vehicle's :class:`sitl.faults.FaultModel`: injections forwarded with an answer act from its frame.
        self.faults = None

    @property
    def finish_reason(self) -> str:
        """What the autopilot said when it ended the run."""
        return self.link.peer_finished or ""

    def exchange(self, frame: SensorFrame, truth: TruthState | None) -> tuple[ActuatorCommand, bool]:
        """Send the frame (``truth``, if given, follows with the next), return (the answer, whether the autopilot ended the run)."""
        msgs = frame_messages(frame)
        if self._truth_msg is not None:
            msgs.insert(0, self._truth_msg)
            self._truth_msg = None
        self._truth = truth
        answer = self.link.exchange(msgs, frame.time_us, self._encode_truth if truth is not None else None)
        if self.link.fault_requests:
            _forwarded(self.faults, self.link.take_fault_requests())
        return command_from_message(answer, self.scale), self.link.peer_finished is not None

    def _encode_truth(self) -> None:
        self._truth_msg = truth_message(self._truth, self.home)


class InProcessPeer:
    """The flight software in this process: a function call per frame, no sockets.

    Frames and commands are quantised exactly as the link quantises them, so the
    trajectory is bit-identical to the two-process one; as behind the link, the ground
    truth of a frame reaches the flight software with the next frame.

    Parameters
    ----------
    software : firmware_py.hil_link.FlightSoftware
    scale : ActuatorScale
    home : Home
    """

    def __init__(self, software, scale: ActuatorScale, home: Home) -> None:
        self.software = software
        self.scale = scale
        self.home = home
        self._truth: TruthState | None = None  # for the next frame
        #: The vehicle's :class:`sitl.faults.FaultModel` (see :class:`LinkPeer`).
        self.faults = None

    @property
    def finish_reason(self) -> str:
        """What the flight software said when it ended the run."""
        return self.software.finish_reason or ""

    def exchange(self, frame: SensorFrame, truth: TruthState | None) -> tuple[ActuatorCommand, bool]:
        """Step the flight software on the frame (and the truth, if given), return (its command, whether it ended the run)."""
        software = self.software
        if self._truth is not None:  # forwarded to the ground station, as behind the link (encoded if read)
            software.receive_truth_state(self._truth, self.home)
        self._truth = truth
        finished = software.finished  # as behind the link: a request from frame k ends the run at k + 1
        command = quantise_command(software.step(quantise_frame(frame)), self.scale)
        if getattr(software, "fault_requests", None):  # as behind the link: with the answer they travel with
            _forwarded(self.faults, software.fault_requests)
        if finished and not software.finish_ok:
            raise PeerAborted(f"autopilot aborted the run: {software.finish_reason}")
        return command, finished


def _forwarded(model, faults) -> None:
    """Apply the injections the autopilot forwarded (logged and dropped without a fault model)."""
    for fault in faults:
        if model is None:
            log.warning("autopilot forwarded fault %s, but this vehicle has no fault model", fault)
        else:
            model.inject(fault)


class VehicleSim:
    """The vehicle's lockstep loop: sample, exchange with the autopilot, advance.

    Parameters
    ----------
    plant : Plant
    sensors : SensorSuite
    home : Home
    imu_rate_hz : float
        Frame rate; must divide the physics rate.
    truth_rate_hz : float
        Rate of HIL_STATE_QUATERNION (0: never); rounded to a divisor of the frame rate.
    watch : callable, optional
        ``watch(truth, command)`` after every exchange; a reason it returns ends the run
        (``ended_by`` ``"vehicle"``): a scenario's end of a lost flight (:class:`sitl.scenario.Watch`).
    """

    def __init__(self, plant: Plant, sensors: SensorSuite, home: Home, imu_rate_hz: float = 250.0,
                 truth_rate_hz: float = 50.0, watch=None) -> None:
        self.plant = plant
        self.sensors = sensors
        self.home = home
        self.watch = watch
        self.frame_s = plant.frame_s(imu_rate_hz)
        if truth_rate_hz < 0:
            raise ValueError("truth rate must be >= 0")
        self.truth_every = max(1, round(imu_rate_hz / truth_rate_hz)) if truth_rate_hz > 0 else 0
        self.frames = 0
        #: The :class:`sitl.faults.FaultModel` (:func:`sitl.faults.install`), or None.
        self.faults = None

    def run(self, peer, duration_s: float | None = None, speedup: float = 1.0,
            trajectory: TrajectoryLog | None = None) -> RunResult:
        """Run until ``duration_s`` of vehicle time has passed or the peer ends the run.

        Parameters
        ----------
        peer : LinkPeer or InProcessPeer
        duration_s : float, optional
            Vehicle-time limit (None: until the peer ends the run).
        speedup : float
            1 paces to the wall clock, N runs N times faster, 0 as fast as possible.
        trajectory : TrajectoryLog, optional
        """
        if not (math.isfinite(speedup) and speedup >= 0.0):
            raise ValueError(f"speedup must be >= 0, got {speedup!r}")
        plant, sensors, watch = self.plant, self.sensors, self.watch
        frame_s, truth_every = self.frame_s, self.truth_every
        peer.faults = self.faults
        clock = time.perf_counter
        wall0 = clock()
        anchor_wall, anchor_sim = wall0, plant.time_s
        end = None if duration_s is None else plant.time_s + duration_s - 1e-9
        ended_by, reason = "duration", ""
        behind_logged = -math.inf
        while True:
            truth = plant.truth
            if end is not None and truth.time_s >= end:
                break
            frame = sensors.sample(truth)
            truth_due = truth if truth_every and self.frames % truth_every == 0 else None
            if speedup > 0.0:
                delay = anchor_wall + (truth.time_s - anchor_sim) / speedup - clock()
                if delay > 0.0:
                    time.sleep(delay)
                elif delay < -0.25:
                    now = clock()
                    if now - behind_logged > 10.0:
                        log.info("running %.2f s behind the wall clock at speedup %g; pacing re-anchored",
                                 -delay, speedup)
                        behind_logged = now
                    anchor_wall, anchor_sim = now, truth.time_s
            command, finished = peer.exchange(frame, truth_due)
            if trajectory is not None:
                trajectory.write(truth, command)
            if watch is not None:
                stop = watch(truth, command)
                if stop:
                    self.frames += 1
                    ended_by, reason = "vehicle", stop
                    break
            plant.step(command, frame_s)
            self.frames += 1
            if finished:
                ended_by, reason = "autopilot", peer.finish_reason
                break
        return RunResult(self.frames, plant.time_s, clock() - wall0, ended_by, reason)


# ---------------------------------------------------------------------------------- options
def parse_wind(spec: str) -> WindConfig:
    """``calm``, ``authors`` (the paper's turbulence) or ``N,E,D[,sigma_n,sigma_e,sigma_d]`` in m/s."""
    name = spec.strip().lower()
    if name in ("calm", "none", ""):
        return WindConfig()
    if name == "authors":
        return WindConfig.authors()
    try:
        values = [float(v) for v in name.split(",")]
    except ValueError:
        values = []
    if len(values) not in (3, 6):
        raise ValueError(f"wind must be 'calm', 'authors' or 'N,E,D[,sigma_n,sigma_e,sigma_d]', got {spec!r}")
    sigma = tuple(values[3:6]) if len(values) == 6 else (0.0, 0.0, 0.0)
    return WindConfig(steady_ned_m_s=tuple(values[:3]), turbulence_sigma_m_s=sigma)


def add_vehicle_options(parser: argparse.ArgumentParser) -> None:
    """The options that describe the simulated vehicle (shared with ``mmc-sitl``)."""
    parser.add_argument("--airframe", help="airframe TOML file (default: the reference airframe)")
    parser.add_argument("--condition", default="nominal",
                        help=f"Table 1 condition(s) of the plant: nominal, {', '.join(CONDITIONS)}; combine with '+'")
    parser.add_argument("--wind", default="calm", help="calm, authors, or N,E,D[,sigma_n,sigma_e,sigma_d] in m/s")
    parser.add_argument("--seed", type=int, default=0, help="seed of the turbulence and the sensor noise")
    parser.add_argument("--sensors", default="gps", choices=PRESETS, help="position-source preset of the sensors")
    parser.add_argument("--home", default="47.397742,8.545594,488.0", help="home lat,lon,alt (deg, deg, m AMSL)")
    parser.add_argument("--imu-rate", type=float, default=250.0, help="frame (IMU) rate in Hz")
    parser.add_argument("--physics-rate", type=float, default=1000.0, help="RK4 rate in Hz")
    parser.add_argument("--truth-rate", type=float, default=50.0, help="HIL_STATE_QUATERNION rate in Hz (0: off)")
    parser.add_argument("--fault", action="append", default=[], metavar="UNIT[N]:TYPE@T",
                        help="a fault of the vehicle at vehicle time T s, e.g. servo2:stuck@12.5, gps:off@20 "
                             "(repeatable; docs/faults.md)")
    parser.add_argument("--sim-param", action="append", default=[], metavar="NAME=VALUE",
                        help="a SIM_* parameter of the fault physics, e.g. SIM_SRV_FRIC=0.2 (repeatable)")


def build_vehicle(args: argparse.Namespace) -> tuple[VehicleSim, ActuatorScale]:
    """The vehicle described by the options, and the actuator scale of its nominal airframe.

    Raises
    ------
    ValueError, AirframeError, PlantError
        For invalid options.
    """
    airframe = load_airframe(args.airframe) if args.airframe else reference_airframe()
    home = parse_home(args.home)
    plant = Plant(airframe, condition=parse_conditions(args.condition), wind=parse_wind(args.wind), seed=args.seed,
                  physics_rate_hz=args.physics_rate)
    sensors = SensorSuite(preset(args.sensors, imu_rate_hz=args.imu_rate), airframe, home, seed=args.seed)
    sim = VehicleSim(plant, sensors, home, args.imu_rate, args.truth_rate)
    add_faults(sim, args)
    return sim, ActuatorScale.from_airframe(airframe)


def add_faults(sim: VehicleSim, args: argparse.Namespace) -> None:
    """Give ``sim`` its fault model: the ``--fault`` options (vehicle units only) and the ``--sim-param``
    physics. Every vehicle has one (injections may be forwarded by the autopilot).

    Raises
    ------
    ValueError
        For a malformed or unsupported fault or parameter.
    """
    from firmware_py.interface.faults import VEHICLE_UNITS, parse_faults

    from .faults import FaultModel, install, parse_sim_params

    faults = [f for f in parse_faults(getattr(args, "fault", ())) if f.unit in VEHICLE_UNITS]
    install(sim, FaultModel(sim.plant.airframe, faults, parse_sim_params(getattr(args, "sim_param", ())),
                            seed=getattr(args, "seed", 0)))


def build_parser() -> argparse.ArgumentParser:
    """Command line of ``mmc-vehicle``."""
    parser = argparse.ArgumentParser(prog="mmc-vehicle", description=__doc__.split("\n\n")[0].replace("``", ""))
    add_vehicle_options(parser)
    add_link_options(parser)
    parser.add_argument("--speedup", type=nonnegative_float, default=1.0,
                        help="1: real time (default), N: N times faster, 0: as fast as possible")
    parser.add_argument("--duration", type=positive_float, help="stop after this many seconds of vehicle time")
    parser.add_argument("--resend-timeout", type=positive_float, default=0.005,
                        help="wall-clock seconds before an unanswered frame is sent again")
    parser.add_argument("--port", type=int, help="override the sim port (default 4560 + instance)")
    parser.add_argument("--log", help="write the trajectory (truth and commands per frame) to this file")
    add_scenario_options(parser)
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    return parser


def _scenario_vehicle(args: argparse.Namespace):
    """The :class:`sitl.scenario.ScenarioVehicle` of ``--scenario`` (None without it).

    Raises
    ------
    ValueError
        For options the scenario describes itself, or a bad scenario.
    """
    problem = scenario_conflicts(args, {"--airframe": None, "--log": None, "--fault": [], "--sim-param": []})
    if problem:
        raise ValueError(problem)
    if not args.scenario:
        return None
    from firmware_py.interface.scenario import Scenario

    from .scenario import build_vehicle as build_scenario_vehicle

    return build_scenario_vehicle(Scenario.load(args.scenario), parse_home(args.home), args.imu_rate,
                                  args.physics_rate, args.truth_rate)


def _configure_logging(prog: str, verbose: bool) -> None:
    logging.basicConfig(level=logging.DEBUG if verbose else logging.INFO,
                        format=f"%(asctime)s {prog} %(levelname)s: %(message)s", stream=sys.stderr)


def main(argv: list[str] | None = None) -> int:
    """Run ``mmc-vehicle``; returns the exit status (see :mod:`firmware_py.interface.ids`)."""
    args = build_parser().parse_args(argv)
    _configure_logging("mmc-vehicle", args.verbose)
    try:
        system_id(args.instance)
        pin_cpus(args.cpu)
        scenario = _scenario_vehicle(args)
        sim, scale = (scenario.sim, scenario.scale) if scenario is not None else build_vehicle(args)
        duration = args.duration if scenario is None else min(args.duration or math.inf, scenario.duration_s)
        link = VehicleLink(args.instance, args.port, args.resend_timeout, args.peer_timeout, args.start_timeout,
                           args.spin[0], args.test_drop_rate, args.test_drop_seed, spin_adaptive=args.spin[1])
        link.placement = adaptive_placement(args, 0, link)  # on the socket the autopilot connects on
    except (AirframeError, PlantError, LinkError, ValueError) as exc:
        log.error("%s", exc)
        return EXIT_USAGE
    install_stop_handlers()
    trajectory = TrajectoryLog(args.log) if args.log else scenario.recorder if scenario is not None else None
    status, message, result = EXIT_ERROR, "", None
    ended = {"ended_by": "exception", "reason": ""}  # the scenario record's end of the run
    try:
        link.wait_for_autopilot()
        described = scenario.scenario if scenario is not None else None
        log.info("lockstep started: %g Hz frames, speedup %g, sensors %s, seed %d%s", 1.0 / sim.frame_s,
                 args.speedup, described.sensors.preset if described else args.sensors,
                 described.seed if described else args.seed, f", scenario {args.scenario}" if described else "")
        result = sim.run(LinkPeer(link, scale, sim.home), duration, args.speedup, trajectory)
        ended = {"ended_by": result.ended_by, "reason": result.reason}
        if result.ended_by == "autopilot":
            message = f"autopilot ended the run: {result.reason or 'no reason given'}"
            link.notify(True, "vehicle: end confirmed")
        else:
            message = f"run complete after {result.sim_time_s:.3f} s of vehicle time"
            link.notify(True, f"vehicle: run complete at t={result.sim_time_s:.3f}s")
        log.info("%s", message)
        status = EXIT_OK
    except LinkTimeout as exc:
        status, message = EXIT_PEER_TIMEOUT, str(exc)
        log.error("%s", message)
    except PeerAborted as exc:
        status, message = EXIT_PEER_ABORTED, str(exc)
        ended = {"ended_by": "aborted", "reason": str(exc)}
        log.error("%s", message)
    except StopRequested as exc:
        status, message = EXIT_OK, f"stopped by {exc}"
        log.info("%s", message)
        link.notify(False, f"vehicle stopped by {exc}")
    except PlantError as exc:
        status, message = EXIT_ERROR, f"plant error: {exc}"
        ended["reason"] = f"{type(exc).__name__}: {exc}"
        log.error("%s", message)
        link.notify(False, "vehicle: plant error")
    except Exception as exc:  # any other fault: tell the autopilot at once, then fail
        status, message = EXIT_ERROR, f"vehicle failed: {type(exc).__name__}: {exc}"
        ended["reason"] = f"{type(exc).__name__}: {exc}"
        log.exception("%s", message)
        link.notify(False, f"vehicle error: {type(exc).__name__}")
    finally:
        if trajectory is not None:
            trajectory.close()
        link.close()
        if scenario is not None and args.record:
            try:
                scenario.recorder.log.save(args.record, {**ended, "wall_s": result.wall_s if result else None})
            except OSError as exc:
                log.error("cannot write the record %s: %s", args.record, exc.strerror or exc)
                status = EXIT_ERROR
    frames = sim.frames
    sim_time = sim.plant.time_s
    stats = link.stats.as_dict()
    log.info("%d frames, %.3f s vehicle time%s; link: %s", frames, sim_time,
             f", {result.wall_s:.2f} s wall ({result.real_time_factor:.1f}x real time)" if result else "",
             ", ".join(f"{k} {v}" for k, v in stats.items() if v))
    write_stats(args.stats_json, {
        "program": "mmc-vehicle", "exit": status, "message": message, "frames": frames, "sim_time_s": sim_time,
        "wall_s": result.wall_s if result else None, "ended_by": result.ended_by if result else None,
        "plant_rejected_commands": sim.plant.rejected_commands, "link": stats,
        "port": sim_port(args.instance) if args.port is None else args.port,
    })
    return status


if __name__ == "__main__":
    sys.exit(main())
