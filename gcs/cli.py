"""``mmc-gcs``: the ground station of the moving-mass bi-rotor SITL.

Subcommands:

``mmc-gcs paper [--out DIR]``
    The paper's experiment in one command: starts its own SITL instances, flies the
    paper's vertical figure-8 under the nominal plant and Table 1's four conditions with
    this autopilot's controller (lqr) and the paper's (paper), in the authors' setting
    (airborne at rest at the origin, plain servo, abrupt start) and the realistic one
    (take-off from the ground, ramp, slew-limited servo, landing), and writes the
    comparison, the settings side by side, Figs. 5-9 and summary.json into DIR (default
    ./results/paper).

``mmc-gcs fly [--connect URL] [--out DIR] [figure-8 options]``
    Connects to a running SITL (start one with ``mmc-sitl``), uploads a figure-8 mission,
    arms, takes off, flies it, lands, disarms, and writes the recording (.tlog, CSV), the
    metrics, Figs. 5-7 and a report into DIR (default ./results/fly).

``mmc-gcs plot FLIGHT_FILE... [--out DIR]``
    Figs. 5-9 and the metrics of any recorded flight (.tlog, .ulg, CSV or a run folder).

``mmc-gcs animate RUN_DIR|FLIGHT_FILE [--out FILE.gif|.mp4]``
    An animation of the vehicle drawn to scale as it flew.

``mmc-gcs campaign [SPEC.toml] [--out DIR]`` and ``mmc-gcs replay DIR RUN_ID``
    A Monte Carlo campaign of seeded runs on dask.distributed, and one of its runs flown
    again as two programs (:mod:`gcs.campaign.cli`, docs/campaigns.md).
``mmc-gcs envelope [--out DIR]`` and ``mmc-gcs design [SPEC.toml] [--out DIR]``
    The maneuverability envelope and the moving-mass design study on the campaign engine
    (:mod:`gcs.study.cli`, docs/envelope.md).

Exit statuses: 0 success; 1 the flight or a run failed; 2 bad options (nothing was sent);
3 no vehicle, or the vehicle was lost; 4 the output folder cannot be written.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import sys
import time
from pathlib import Path

__all__ = ["EXIT_FLIGHT", "EXIT_OK", "EXIT_OUTPUT", "EXIT_USAGE", "EXIT_VEHICLE", "build_parser", "main"]

EXIT_OK, EXIT_FLIGHT, EXIT_USAGE, EXIT_VEHICLE, EXIT_OUTPUT = 0, 1, 2, 3, 4

log = logging.getLogger("mmc-gcs")

_EPILOG = """\
examples:
  mmc-gcs paper                          the paper's experiment into ./results/paper (under a minute)
  mmc-gcs paper --settings authors --conditions nominal,cond3 --controllers paper --out /tmp/quick
  mmc-sitl --speedup 0 &                 then, in the same shell:
  mmc-gcs fly --out results/fly          the paper's figure-8 on that SITL
  mmc-gcs fly --plane horizontal --item standard --a1 2 --a2 1 --omega 0.3
  mmc-gcs fly --dry-run --omega 3        check a mission without flying it (this one is refused)
  mmc-gcs plot results/fly/flight.ulg    Figs. 5-9 and metrics of any recorded flight
  mmc-gcs animate results/fly --speedup 2 --out fly.gif
  mmc-gcs campaign                       200 dispersed runs of the paper mission on a local Dask cluster
  mmc-gcs replay results/campaign 17     run 17 of it again, as two programs, with a .tlog
  mmc-gcs envelope                       the fastest figure-8 of each shape (bisection on Dask)
  mmc-gcs design                         the moving-mass sizing sweep

exit statuses: 0 ok, 1 flight failed, 2 bad options, 3 no vehicle / vehicle lost, 4 output not writable
"""


def _positive_int(text: str) -> int:
    value = int(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {value}")
    return value


def _instance(text: str) -> int:
    """``--instance``: a SITL instance number, 0 .. 253."""
    try:
        value = int(text)
    except ValueError:
        value = -1
    if not 0 <= value <= 253:
        raise argparse.ArgumentTypeError(f"must be an instance number within [0, 253], got {text!r}")
    return value


def _number(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"must be finite, got {text!r}")
    return value


def _centre(text: str) -> tuple[float, float, float]:
    parts = text.split(",")
    if len(parts) != 3:
        raise argparse.ArgumentTypeError(f"expected NORTH,EAST,ALTITUDE in metres, got {text!r}")
    return tuple(_number(p) for p in parts)


def _param(text: str) -> tuple[str, float]:
    name, sep, value = text.partition("=")
    if not sep or not name:
        raise argparse.ArgumentTypeError(f"expected NAME=VALUE, got {text!r}")
    return name.strip(), _number(value)


def _names(text: str) -> list[str]:
    return [t.strip() for t in text.split(",") if t.strip()]


def build_parser() -> argparse.ArgumentParser:
    """Command line of ``mmc-gcs``."""
    parser = argparse.ArgumentParser(
        prog="mmc-gcs", formatter_class=argparse.RawDescriptionHelpFormatter, epilog=_EPILOG,
        description="Ground station of the moving-mass-controlled bi-rotor SITL: fly figure-8 missions, record "
                    "them (.tlog, CSV), compute tracking metrics and plot them like the paper's figures.")
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more log messages (-vv: debug)")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")

    paper = sub.add_parser(
        "paper", formatter_class=argparse.RawDescriptionHelpFormatter,
        help="reproduce the paper's experiment (starts its own SITLs)",
        description="Reproduce the paper's experiment: start SITL instances (lockstep, as fast as possible), fly the "
                    "paper's vertical figure-8 under the nominal plant and Table 1's conditions with this autopilot's "
                    "controller (lqr) and the paper's (paper), in two settings: 'authors' (as the authors "
                    "simulated: airborne at rest at the origin 10 m up, a plain first-order servo, the reference "
                    "from t = 0 with no ramp; metrics over t = 20-35.7 s) and 'realistic' (take-off from the "
                    "ground, slew-limited servo, one full-amplitude loop after a one-period ramp, landing; metrics "
                    "over that loop), and write the comparison tables, Figs. 5-9, report.md and summary.json.")
    paper.add_argument("--out", default="results/paper", help="output folder (default: ./results/paper)")
    paper.add_argument("--conditions", type=_names, default=None,
                       help="comma-separated subset of nominal,cond1,cond2,cond3,cond4 (default: all)")
    paper.add_argument("--controllers", type=_names, default=None, help="comma-separated subset of lqr,paper "
                                                                        "(default: both)")
    paper.add_argument("--settings", type=_names, default=None,
                       help="comma-separated subset of authors,realistic (default: both)")
    paper.add_argument("--jobs", type=_positive_int, default=0, help="runs at a time (default: one per core)")
    paper.add_argument("--omega", type=_number, default=0.4, help="figure-8 omega in rad/s (default 0.4, the paper's)")
    paper.add_argument("--loops", type=_positive_int, default=1,
                       help="full-amplitude loops of the realistic setting (default 1)")
    paper.add_argument("--ramp-periods", type=_number, default=1.0,
                       help="amplitude ramp-in/out of the realistic setting in periods (default 1; 0: abrupt)")
    paper.add_argument("--sensors", default="mocap", choices=("gps", "rtk", "mocap", "mocap_gps"),
                       help="SITL sensor preset (default mocap: measured states, as in the paper)")
    paper.add_argument("--seed", type=int, default=1, help="turbulence and sensor-noise seed (default 1)")
    paper.add_argument("--measured-only", action="store_true",
                       help="end each run after the measured loop (no ramp-out or landing; about a fifth faster)")
    paper.add_argument("--no-progress", action="store_true", help="no progress bar")
    paper.add_argument("--no-animations", action="store_true",
                       help="no animation.gif of the nominal runs (the report shows them)")
    paper.add_argument("--two-programs", action="store_true",
                       help="fly each run on the vehicle and autopilot programs over the sim link (default: "
                            "mmc-sitl --inprocess, the same flight in one process, about twice as fast)")

    fly = sub.add_parser(
        "fly", formatter_class=argparse.RawDescriptionHelpFormatter,
        help="fly a figure-8 mission on a running SITL and record it",
        description="Connect to a running SITL, upload a figure-8 mission (the paper's vertical figure-8 by "
                    "default), arm, take off, fly it, land, disarm, and write flight.tlog, flight.csv, the metrics, "
                    "Figs. 5-7, report.md and summary.json into --out. Start the SITL first, e.g. "
                    "`mmc-sitl --speedup 0` (its API link sends to UDP 14540, where this command listens).",
        epilog="the figure-8: p(t) = centre + A1 sin(w t) h + A2 sin(2 w t) v, h to the right of the heading, v up "
               "(vertical) or forward (horizontal).\nThe mission is checked with the autopilot's own planner before "
               "anything is sent.")
    fly.add_argument("--connect", default=None,
                     help="udpin:HOST:PORT to listen on (default udpin:127.0.0.1:14540, the SITL's API link), or "
                          "udpout:HOST:PORT to send to")
    fly.add_argument("-i", "--instance", type=_instance, default=None, metavar="N",
                     help="fly SITL instance N (of `mmc-sitl -i N` or `--count`): listen on its API link, "
                          "udpin:127.0.0.1:14540+N unless --connect is given, and command system id 1+N only")
    fly.add_argument("--out", default=None,
                     help="output folder (default: ./results/fly, ./results/fly-iN with --instance)")
    fly.add_argument("--plane", default="vertical", choices=("vertical", "horizontal"),
                     help="plane of the figure-8 (default vertical, the paper's)")
    fly.add_argument("--item", default="mmc", choices=("mmc", "standard"),
                     help="mission item: mmc = MAV_CMD_MMC_FIGURE8 (31010) with the paper's timing (default); "
                          "standard = MAV_CMD_DO_FIGURE_EIGHT (horizontal only)")
    fly.add_argument("--a1", type=_number, default=1.0, help="lateral amplitude A1 in m (default 1)")
    fly.add_argument("--a2", type=_number, default=1.0, help="second amplitude A2 in m (default 1)")
    fly.add_argument("--omega", type=_number, default=0.4, help="omega in rad/s (default 0.4)")
    fly.add_argument("--loops", type=int, default=1, help="full-amplitude loops (default 1)")
    fly.add_argument("--heading", type=_number, default=0.0, help="heading in degrees (default 0, north)")
    fly.add_argument("--centre", type=_centre, default=(0.0, 0.0, 1.5), metavar="N,E,ALT",
                     help="centre north, east and altitude above the ground, m (default 0,0,1.5)")
    fly.add_argument("--ramp", type=_number, default=None,
                     help="amplitude ramp-in/out in s (default one period, or the fewest whole periods the pre-flight "
                          "check accepts; 0: abrupt; ignored by --item standard, "
                          "which ramps over 3 periods)")
    fly.add_argument("--end", default="land", choices=("land", "rtl"), help="after the figure-8 (default land)")
    fly.add_argument("--controller", choices=("lqr", "paper"),
                     help="set SYS_CTRL_MODE before the flight (default: leave the vehicle's setting)")
    fly.add_argument("--param", type=_param, action="append", default=[], metavar="NAME=VALUE",
                     help="set a parameter before the flight (repeatable), e.g. --param MPC_TKO_SPEED=1.0")
    fly.add_argument("--condition", default="nominal", choices=("nominal", "cond1", "cond2", "cond3", "cond4"),
                     help="the SITL's plant condition, for the report (default nominal)")
    fly.add_argument("--home", default=None, metavar="LAT,LON,ALT",
                     help="the SITL's --home (its NED origin), if not the default; for the ground truth")
    fly.add_argument("--connect-timeout", type=_number, default=10.0,
                     help="wall-clock seconds to wait for the vehicle's heartbeat (default 10)")
    fly.add_argument("--link-timeout", type=_number, default=5.0,
                     help="wall-clock seconds without telemetry before the vehicle counts as lost (default 5)")
    fly.add_argument("--dry-run", action="store_true", help="check and print the mission, do not connect")
    fly.add_argument("--no-progress", action="store_true", help="no progress bar")

    plot = sub.add_parser("plot", help="plots and metrics of any recorded flight (.tlog, .ulg, CSV)",
                          description="Figs. 5-7 (states, trajectory, masses) of each recorded flight, Figs. 8-9 "
                                      "overlaying them, and metrics.json, from .tlog, .ulg (the autopilot's or the "
                                      "ground station's), recorder CSV files or run folders.")
    plot.add_argument("files", nargs="+", metavar="FLIGHT_FILE", help="a .tlog, .ulg, CSV or run folder")
    plot.add_argument("--out", help="output folder (default: <first file's stem>_plots beside it)")
    plot.add_argument("--t-start", type=_number, help="start of the metrics window, vehicle time s "
                                                       "(default: the figure-8's full-amplitude part, else all)")
    plot.add_argument("--t-end", type=_number, help="end of the metrics window, vehicle time s")
    plot.add_argument("--plane", default="auto", help="plot plane: auto, east-up, north-up, north-east")

    anim = sub.add_parser("animate", help="animate a recorded flight (GIF or MP4)",
                          description="Draw the vehicle to scale as it flew (frame, attitude, the four masses, "
                                      "both rotors with thrust arrows, reference and flown path, a read-out) "
                                      "from a .tlog, .ulg, CSV or run folder, as a GIF (or MP4 with the optional "
                                      "imageio-ffmpeg package).")
    anim.add_argument("file", metavar="RUN_DIR|FLIGHT_FILE")
    anim.add_argument("--out", help="FILE.gif or FILE.mp4 (default: flight.gif beside the recording)")
    anim.add_argument("--speedup", type=_number, default=1.0, help="vehicle seconds per second (default 1: real time)")
    anim.add_argument("--fps", type=_number, default=10.0, help="frames per second (default 10)")
    anim.add_argument("--view", default="plane", choices=("plane", "3d"), help="the figure-8's plane (default) or 3-D")
    anim.add_argument("--plane", default="auto", help="plane of the plane view: auto, east-up, north-up, north-east")
    anim.add_argument("--t-start", type=_number, help="first vehicle time to show, s")
    anim.add_argument("--t-end", type=_number, help="last vehicle time to show, s")
    from .campaign.cli import add_parsers
    from .study.cli import add_parsers as add_study_parsers

    add_parsers(sub)
    add_study_parsers(sub)
    return parser


def _setup_logging(verbose: int) -> None:
    level = logging.WARNING if verbose == 0 else logging.INFO if verbose == 1 else logging.DEBUG
    logging.basicConfig(level=level, format="%(asctime)s %(name)s %(levelname)s: %(message)s", stream=sys.stderr)


def _error(message: str, status: int) -> int:
    print(f"mmc-gcs: error: {message}", file=sys.stderr)
    return status


# ---------------------------------------------------------------------------------- paper
def _paper(args: argparse.Namespace) -> int:
    from .missions import MissionOptionError
    from .paper import PaperConfig, run_paper
    from .report import CONDITION_NAMES, CONTROLLER_NAMES, SETTING_NAMES

    config = PaperConfig(conditions=tuple(args.conditions or CONDITION_NAMES),
                         controllers=tuple(args.controllers or CONTROLLER_NAMES),
                         settings=tuple(args.settings or SETTING_NAMES), omega_rad_s=args.omega,
                         loops=args.loops, ramp_periods=args.ramp_periods, sensors=args.sensors, seed=args.seed,
                         jobs=args.jobs, stop_after_window=args.measured_only,
                         animations=not args.no_animations, two_programs=args.two_programs)
    out = Path(args.out).resolve()
    try:
        config.validate()
    except ValueError as exc:
        return _error(str(exc), EXIT_USAGE)
    count = len(config.settings) * len(config.conditions) * len(config.controllers)
    print(f"mmc-gcs paper: {count} run{'s' if count != 1 else ''} ({', '.join(config.settings)} x "
          f"{', '.join(config.conditions)} x {', '.join(config.controllers)}) into {out}", file=sys.stderr)
    try:
        result = run_paper(out, config, progress=not args.no_progress,
                           log_level=logging.WARNING if args.verbose == 0 else logging.INFO)
    except MissionOptionError as exc:
        return _error(f"the figure-8 is not flyable: {exc}", EXIT_USAGE)
    except ValueError as exc:
        return _error(str(exc), EXIT_USAGE)
    except OSError as exc:
        return _error(f"cannot write the results into {out}: {exc.strerror or exc}", EXIT_OUTPUT)
    except KeyboardInterrupt:
        return _error("interrupted", EXIT_FLIGHT)
    runs = result["runs"]
    if runs:
        print(_summary_table(runs))
        speed_line = _speed_line(result.get("speeds", ()), result.get("jobs", 1))
        if speed_line:
            print(speed_line)
    for key, note in result.get("notes", ()):
        print(f"mmc-gcs: note: {key}: {note}", file=sys.stderr)
    for key, status in result["failed"]:
        print(f"mmc-gcs: run {key} failed: {status}", file=sys.stderr)
    if result.get("summary"):
        print(f"\nresults: {out}\n  summary:    {result['summary']}\n  report:     {result['report']}\n"
              f"  comparison: {result['comparison_md']}\n  wall time:  {result['wall_s']:.1f} s")
    else:
        print(f"mmc-gcs: no run produced results; logs are in {out}", file=sys.stderr)
    return EXIT_FLIGHT if result["failed"] or not runs else EXIT_OK


def _speed_line(speeds, jobs: int) -> str:
    """The paper runs' speed: each flight from the arm command on, and each SITL's start-up."""
    flights = sorted(x for _, _, x in speeds if math.isfinite(x))
    startups = sorted(s for _, s, _ in speeds if math.isfinite(s))
    if not flights:
        return ""
    line = (f"flights (arm command to the end): {flights[0]:.1f}-{flights[-1]:.1f}x real time, median "
            f"{flights[len(flights) // 2]:.1f}x, {jobs} at a time")
    if startups:
        line += f"; start-up (SITL launch to link up) {startups[0]:.2f}-{startups[-1]:.2f} s"
    return line


def _summary_table(runs) -> str:
    lines = [f"{'setting':<9} {'condition':<9} {'controller':<10} {'RMS [m]':>9} {'max [m]':>9} {'sag [m]':>8} "
             f"{'mass peak [m]':>14} {'sim [s]':>8} {'wall [s]':>8}  outcome"]
    for r in sorted(runs, key=lambda r: (r.setting, r.condition, r.controller)):
        m = r.metrics
        lines.append(f"{r.setting:<9} {r.condition:<9} {r.controller:<10} {m.pos_rms_m:9.4f} {m.pos_max_m:9.4f} "
                     f"{m.sag_m:8.3f} {m.mass_peak_m:14.4f} {m.sim_s:8.1f} {r.wall_s:8.1f}  "
                     f"{'failed: ' + r.failure if r.failure else r.status}")
    return "\n".join(lines)


# ---------------------------------------------------------------------------------- fly
def _fly(args: argparse.Namespace) -> int:
    from .connection import Connection, GcsError, VehicleLost, parse_endpoint
    from .console import Progress
    from .missions import (MissionOptionError, check_mission, describe_items, figure8_items, figure8_spec,
                           flyable_ramp)
    from .flight import analyse_run, controller_of, expected_flight_s, fly_mission
    from .recorder import Recorder, RecorderError
    from .report import write_summary

    from firmware_py.interface.ids import api_port, system_id
    from firmware_py.interface.process import parse_home

    params = dict(args.param)
    try:
        home = parse_home(args.home) if args.home else None
        if args.connect is None:
            args.connect = f"udpin:127.0.0.1:{api_port(args.instance or 0)}"
        endpoint = parse_endpoint(args.connect)
        specs = {}

        def build(ramp_s: float | None):
            specs[ramp_s] = figure8_spec(
                plane=args.plane, item=args.item, amplitude_lateral_m=args.a1, amplitude_second_m=args.a2,
                omega_rad_s=args.omega, loops=args.loops, heading_deg=args.heading, centre_north_m=args.centre[0],
                centre_east_m=args.centre[1], centre_altitude_m=args.centre[2], ramp_s=ramp_s, end=args.end)
            return figure8_items(specs[ramp_s])

        if args.ramp is None and args.item == "mmc" and args.omega > 0:  # one period, longer if the check needs it
            ramp, items = flyable_ramp(build, args.omega, params)
            periods = ramp * args.omega / (2.0 * math.pi)
            if periods > 1.5:
                print(f"mmc-gcs: amplitude ramp {ramp:.1f} s ({periods:.0f} periods): a shorter one needs more than "
                      "the masses can give")
        else:
            ramp = args.ramp
            items = build(ramp)
            check_mission(items, params=params)
        spec = specs[ramp]
    except (MissionOptionError, ValueError) as exc:
        return _error(f"{exc} (nothing was sent)", EXIT_USAGE)
    if args.dry_run:
        print(describe_items(items))
        return EXIT_OK
    if args.out is None:
        args.out = "results/fly" if args.instance is None else f"results/fly-i{args.instance}"
    out = Path(args.out).resolve()
    started = time.monotonic()
    try:
        recorder = Recorder(out, home=home, rate_hz=50.0)
    except RecorderError as exc:
        return _error(f"{exc} (nothing was sent)", EXIT_OUTPUT)
    status = EXIT_OK
    outcome = None
    controller = args.controller
    expected = expected_flight_s(spec, params)
    phase = {"name": "connecting"}
    try:
        try:
            conn = Connection(endpoint, recorder=recorder, stall_timeout_s=args.link_timeout,
                              target_system=None if args.instance is None else system_id(args.instance))
        except GcsError as exc:
            return _error(str(exc), EXIT_VEHICLE)
        with conn, Progress(expected, "fly", unit="s", precision=1, enabled=not args.no_progress) as bar:
            t0 = {"t": None}

            def tick(state) -> None:
                if state.time_s is None:
                    return
                if t0["t"] is None:
                    t0["t"] = state.time_s
                elapsed = state.time_s - t0["t"]
                bar.update(elapsed, f"t {state.time_s:6.1f} s  {phase['name']}")

            def on_phase(name: str) -> None:
                phase["name"] = name
                tick(conn.state)

            conn.on_tick = tick
            bar.update(0.0, phase["name"])
            try:
                conn.connect(args.connect_timeout)
                if controller is None:
                    controller = controller_of(conn.get_param("SYS_CTRL_MODE"))
            except GcsError as exc:
                bar.close()
                return _error(str(exc), EXIT_VEHICLE)
            except RecorderError as exc:
                bar.close()
                return _error(f"recording failed: {exc}; what was recorded is in {out}", EXIT_OUTPUT)
            outcome = fly_mission(conn, spec, params=params, controller=args.controller, on_phase=on_phase)
            flown_at = time.monotonic()
            bar.close(f"{outcome.status} at t = {outcome.sim_s:.1f} s")
            for note in outcome.notes:
                print(f"mmc-gcs: note: {note}", file=sys.stderr)
    finally:
        try:
            recorder.close()
        except RecorderError as exc:
            print(f"mmc-gcs: error: {exc}", file=sys.stderr)
            status = EXIT_OUTPUT
    wall = time.monotonic() - started
    if outcome is None:
        return status
    if outcome.error is not None:
        exc = outcome.error
        code = EXIT_OUTPUT if isinstance(exc, (RecorderError, OSError)) else (
            EXIT_VEHICLE if isinstance(exc, VehicleLost) else EXIT_FLIGHT)
        _error(f"flight failed ({outcome.status}); the recording up to then is in {recorder.tlog_path} and "
               f"{recorder.csv_path}", code)
        return code
    condition = args.condition
    label = f"{condition} / {controller}"
    try:
        result = analyse_run(out, recorder.csv_path, outcome, condition=condition,
                             controller=controller if controller in ("lqr", "paper") else "lqr",
                             wall_s=wall, label=label)
        if result is None:
            return _error(f"no metrics could be computed; the recording is in {out}", EXIT_FLIGHT)
        paths = write_summary(out, [result], title=f"Figure-8 flight ({label})")
        metrics_path = out / "metrics.json"
        metrics_path.write_text(json.dumps(result.metrics.to_dict(), indent=2) + "\n", encoding="utf-8")
    except OSError as exc:
        return _error(f"cannot write the results into {out}: {exc.strerror or exc}", EXIT_OUTPUT)
    m = result.metrics
    print(f"figure-8 flown ({label}): RMS error {m.pos_rms_m:.4f} m, max {m.pos_max_m:.4f} m, "
          f"mass peak {m.mass_peak_m:.4f} m, {m.sim_s:.1f} s of vehicle time in {wall:.1f} s")
    if math.isfinite(outcome.flight_speedup):
        print(f"the flight (arm to disarm): {outcome.flight_sim_s:.1f} s of vehicle time in "
              f"{outcome.flight_wall_s:.2f} s wall, {outcome.flight_speedup:.1f}x real time; before it (connect, "
              f"parameters, upload, estimator) "
              f"{flown_at - started - outcome.flight_wall_s:.2f} s")
    print(f"results: {out}\n  recording: {recorder.tlog_path}, {recorder.csv_path}\n  report:    {paths['report']}\n"
          f"  summary:   {paths['summary']}")
    return status


def main(argv: list[str] | None = None) -> int:
    """Run ``mmc-gcs``; returns the exit status."""
    parser = build_parser()
    args = parser.parse_args(argv)
    _setup_logging(args.verbose)
    if args.command is None:
        parser.print_help(sys.stderr)
        return EXIT_USAGE
    if args.command == "paper":
        return _paper(args)
    if args.command in ("plot", "animate"):
        from .offline import animate_command, plot_command

        return (plot_command if args.command == "plot" else animate_command)(args)
    if args.command in ("campaign", "replay"):
        from .campaign.cli import campaign_main, replay_main

        return campaign_main(args) if args.command == "campaign" else replay_main(args)
    if args.command in ("envelope", "design"):
        from .study.cli import design_main, envelope_main

        return envelope_main(args) if args.command == "envelope" else design_main(args)
    return _fly(args)


if __name__ == "__main__":
    sys.exit(main())
