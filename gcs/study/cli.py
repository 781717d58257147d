"""``mmc-gcs envelope`` and ``mmc-gcs design``: their options and what they print."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

__all__ = ["add_parsers", "design_main", "envelope_main"]


def _count(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {value}")
    return value


def _positive(text: str) -> float:
    value = float(text)
    if not value > 0.0:
        raise argparse.ArgumentTypeError(f"must be > 0, got {text}")
    return value


def _cluster_options(p) -> None:
    p.add_argument("--workers", type=_count, help="local worker processes (default: one per core)")
    p.add_argument("--scheduler", metavar="tcp://HOST:PORT", help="run on this Dask scheduler's workers instead")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def add_parsers(sub) -> None:
    """Add ``envelope`` and ``design`` to ``mmc-gcs``'s subcommands."""
    e = sub.add_parser(
        "envelope", help="the fastest figure-8 of each shape this vehicle flies (bisection on the campaign engine)",
        description="For each figure-8 shape (vertical and horizontal, A = 0.5, 1, 2 m) find the largest omega "
                    "flown with RMS error <= 10 cm and no failure (no mass on its stop, no rotor saturated for more "
                    "than 5 %% of the window, no failsafe), by bracketing and bisection to 0.02 rad/s; each probe is "
                    "several seeded closed-loop flights in light turbulence on Dask. Beside it the feasibility "
                    "check's prediction and the physical ceilings. Writes envelope.json, probes.csv, runs.csv/"
                    ".parquet and plots/envelope.png into --out; rerunning on the same --out resumes "
                    "(docs/envelope.md).")
    e.add_argument("--out", default="results/envelope", help="study folder (default: ./results/envelope)")
    e.add_argument("--seeds", type=_count, default=3, help="seeded flights per probe (default 3)")
    e.add_argument("--tolerance", type=_positive, default=0.02, help="bisection tolerance, rad/s (default 0.02)")
    e.add_argument("--shapes", nargs="+", metavar="PLANE-A",
                   help="shapes such as vertical-1 horizontal-0.5 (default: both planes, A = 0.5, 1, 2 m)")
    e.add_argument("--controller", default="lqr", choices=("lqr", "paper"), help="position controller")
    _cluster_options(e)
    d = sub.add_parser(
        "design", help="how to size the moving masses: a sweep of mass fraction, travel and servo speed",
        description="Sweep the moving-mass fraction (at fixed total mass and at fixed body mass), the mass travel "
                    "and the servo speed; for each design the autopilot redesigns its gains, and the study measures "
                    "the envelope of the paper's figure-8, the RMS at the paper mission, the roll/pitch authority, "
                    "hover power, the energy of one figure-8 and the robustness of a small dispersion campaign. "
                    "Writes designs.parquet/.csv, contour and Pareto plots and report.md into --out (resumable). "
                    "Without SPEC the built-in sweep (mmc-gcs design --print-default).")
    d.add_argument("spec", nargs="?", help="design-study spec (TOML; default: the built-in sweep)")
    d.add_argument("--out", default="results/design", help="study folder (default: ./results/design)")
    d.add_argument("--print-default", action="store_true", help="print the built-in sweep's spec and exit")
    d.add_argument("--check", action="store_true", help="validate the spec and list the designs; fly nothing")
    _cluster_options(d)


def _say(text: str) -> None:
    print(f"mmc-gcs: {text}", file=sys.stderr, flush=True)


def _parse_shapes(names):
    from .flights import SHAPES, Shape

    if not names:
        return SHAPES
    out = []
    for name in names:
        plane, _, amp = name.partition("-")
        try:
            a = float(amp.lstrip("A"))
        except ValueError:
            raise ValueError(f"shape {name!r}: expected PLANE-A such as vertical-1 or horizontal-0.5") from None
        if plane not in ("vertical", "horizontal") or not 0.05 <= a <= 10.0:
            raise ValueError(f"shape {name!r}: the plane is vertical or horizontal, the amplitude in [0.05, 10] m")
        out.append(Shape(plane, a))
    return tuple(out)


def envelope_main(args: argparse.Namespace) -> int:
    """Run ``mmc-gcs envelope``; returns the exit status."""
    from ..cli import EXIT_OK, EXIT_USAGE
    from .envelope import EnvelopeConfig, run_envelope
    from .flights import ProbeConfig

    if args.scheduler and args.workers:
        _say("error: --workers is for the local cluster; with --scheduler the cluster's workers run")
        return EXIT_USAGE
    try:
        shapes = _parse_shapes(args.shapes)
    except ValueError as exc:
        _say(f"error: {exc}")
        return EXIT_USAGE
    config = EnvelopeConfig(shapes=shapes, probe=ProbeConfig(seeds=args.seeds, controller=args.controller),
                            tolerance_rad_s=args.tolerance)
    out = Path(args.out).resolve()
    _say(f"envelope of {len(shapes)} shapes, {args.seeds} flights per probe, to {args.tolerance:g} rad/s, into {out}")
    doc, status = _run_study(out, lambda: run_envelope(config, out_dir=out, workers=args.workers,
                                                       scheduler=args.scheduler, progress=not args.no_progress,
                                                       say=_say))
    if doc is None:
        return status
    print(f"{'shape':<16} {'max omega':>10} {'fails at':>9} {'checker':>8} {'travel':>7} {'thrust':>7}  (rad/s)")
    for s in doc["shapes"]:
        def f(v):
            return f"{v:.2f}" if v is not None else "-"
        print(f"{s['shape']:<16} {f(s['max_omega_rad_s']):>10} {f(s['first_failure_rad_s']):>9} "
              f"{f(s['checker_max_omega_rad_s']):>8} {f(s['travel_ceiling_rad_s']):>7} {f(s['thrust_ceiling_rad_s']):>7}")
    ex = doc["execution"]
    print(f"{ex['flights']} flights in {ex['rounds']} rounds, {ex['flight_cpu_s']:.0f} s of processor time in the "
          f"workers, {ex['wall_s']:.0f} s wall\nresults: {out / 'envelope.json'}, {out / 'plots' / 'envelope.png'}")
    return EXIT_OK


def design_main(args: argparse.Namespace) -> int:
    """Run ``mmc-gcs design``; returns the exit status."""
    from ..cli import EXIT_OK, EXIT_USAGE
    from .design import DEFAULT_DESIGN_SPEC, DesignSpecError, default_design_spec, load_design_spec, run_design

    if args.print_default:
        print(DEFAULT_DESIGN_SPEC, end="")
        return EXIT_OK
    if args.scheduler and args.workers:
        _say("error: --workers is for the local cluster; with --scheduler the cluster's workers run")
        return EXIT_USAGE
    try:
        spec = load_design_spec(args.spec) if args.spec else default_design_spec()
    except DesignSpecError as exc:
        _say(f"error: {exc}")
        return EXIT_USAGE
    designs = spec.designs()
    if args.check:
        print(f"{spec.source}: valid; {len(designs)} designs")
        for d in designs:
            print(f"  {d.name}: {d.describe()}")
        return EXIT_OK
    out = Path(args.out).resolve()
    _say(f"design study {spec.name!r}: {len(designs)} designs into {out}")
    table, status = _run_study(out, lambda: run_design(spec, out_dir=out, workers=args.workers,
                                                     scheduler=args.scheduler, progress=not args.no_progress,
                                                     say=_say))
    if table is None:
        return status
    print(table.attrs.get("answer", ""))
    print(f"results: {out / 'designs.csv'}, {out / 'report.md'}")
    return EXIT_OK


def _run_study(out: Path, study):
    """``(result, None)`` of ``study()``, or ``(None, exit status)`` with the error said: a changed spec is
    a usage error, a failed flight batch a flight failure, an unwritable folder an output error; an
    interrupt keeps the finished flights for the next run of the same command."""
    from ..campaign.engine import CampaignError
    from ..campaign.store import SpecChanged, StoreError
    from ..cli import EXIT_FLIGHT, EXIT_OUTPUT, EXIT_USAGE

    started = time.monotonic()
    try:
        return study(), None
    except SpecChanged as exc:
        _say(f"error: {exc}")
        return None, EXIT_USAGE
    except CampaignError as exc:
        _say(f"error: {exc}")
        return None, EXIT_FLIGHT
    except StoreError as exc:
        _say(f"error: {exc}")
        return None, EXIT_OUTPUT
    except KeyboardInterrupt:
        _say(f"interrupted after {time.monotonic() - started:.0f} s; the finished flights are in "
             f"{out / 'runs' / 'runs.jsonl'}: rerun the same command to go on")
        return None, EXIT_FLIGHT
