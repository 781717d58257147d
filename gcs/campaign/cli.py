"""``mmc-gcs campaign`` and ``mmc-gcs replay``: their options and what they print."""

from __future__ import annotations

import argparse
import logging
import sys
import time
from pathlib import Path

__all__ = ["add_parsers", "campaign_main", "replay_main"]

log = logging.getLogger("mmc-gcs")

_CAMPAIGN_EPILOG = """\
examples:
  mmc-gcs campaign                                 the built-in campaign (200 runs) into ./results/campaign
  mmc-gcs campaign my.toml --out results/mine      a spec of your own (docs/campaigns.md)
  mmc-gcs campaign --print-default > my.toml       start one from the built-in campaign
  mmc-gcs campaign my.toml --check                 validate it and show the first runs; fly nothing
  mmc-gcs campaign my.toml --scheduler tcp://10.0.0.5:8786   on a cluster (`dask scheduler`, `dask worker`)
  mmc-gcs replay results/campaign 17               fly run 17 again as two programs, with a .tlog

Rerunning the same command on the same --out resumes: finished runs are kept, the others
flown (the spec must be the same but for the run count; a changed one is refused with what
changed).
"""


def _count(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {value}")
    return value


def add_parsers(sub) -> None:
    """Add ``campaign`` and ``replay`` to ``mmc-gcs``'s subcommands."""
    p = sub.add_parser(
        "campaign", formatter_class=argparse.RawDescriptionHelpFormatter, epilog=_CAMPAIGN_EPILOG,
        help="Monte Carlo campaign of seeded SITL flights on Dask (results table, summary, report)",
        description="Fly many seeded, independent SITL runs of one mission with dispersed airframe, conditions, "
                    "sensors, wind and initial state, on dask.distributed (a local cluster of one process per core "
                    "by default), and write results.parquet/.csv (one row per run), summary.json and report.md "
                    "with plots into --out. Without SPEC, the built-in campaign: the paper mission with +-20 % on "
                    "masses, inertias, thrust coefficient and servo and motor time constants, light turbulence, "
                    "motion-capture sensors, 200 runs.")
    p.add_argument("spec", nargs="?", help="campaign spec (TOML; default: the built-in campaign)")
    p.add_argument("--out", default="results/campaign", help="campaign folder (default: ./results/campaign)")
    p.add_argument("--workers", type=_count, help="local worker processes (default: one per core)")
    p.add_argument("--scheduler", metavar="tcp://HOST:PORT", help="run on this Dask scheduler's workers instead")
    p.add_argument("--runs", type=_count, help="override the spec's run count (runs keep their draws)")
    p.add_argument("--batch-size", type=_count, help="runs per Dask task (default: a few seconds of work)")
    p.add_argument("--check", action="store_true", help="validate the spec, print the first runs' draws, fly nothing")
    p.add_argument("--print-default", action="store_true", help="print the built-in campaign's spec and exit")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    r = sub.add_parser(
        "replay", help="fly one run of a campaign again as two programs, with a .tlog and plots",
        description="Fly run RUN_ID of the campaign in DIR again in the two-process SITL (mmc-sitl --scenario), "
                    "record the ground-station link (.tlog, CSV), draw Figs. 5-7, and check that every metric of "
                    "the campaign's row is reproduced exactly.")
    r.add_argument("dir", help="the campaign folder")
    r.add_argument("run_id", type=int, help="the run's number (results.csv's run_id)")
    r.add_argument("--out", help="replay folder (default: DIR/replay/run-RUN_ID)")


def _say(text: str) -> None:
    print(f"mmc-gcs: {text}", file=sys.stderr, flush=True)


def campaign_main(args: argparse.Namespace) -> int:
    """Run ``mmc-gcs campaign``; returns the exit status."""
    from ..cli import EXIT_FLIGHT, EXIT_OK, EXIT_OUTPUT, EXIT_USAGE
    from .engine import CampaignError, run_campaign
    from .sampling import sample_runs
    from .spec import DEFAULT_SPEC, SpecError, default_spec, load_spec
    from .store import SpecChanged, StoreError

    if args.print_default:
        print(DEFAULT_SPEC, end="")
        return EXIT_OK
    if args.scheduler and args.workers:
        _say("error: --workers is for the local cluster; with --scheduler the cluster's workers run")
        return EXIT_USAGE
    try:
        spec = load_spec(args.spec) if args.spec else default_spec()
        if args.runs:
            spec = spec.with_runs(args.runs)
        first = sample_runs(spec, range(min(spec.runs, 5 if args.check else 1)))
    except SpecError as exc:
        _say(f"error: {exc}")
        return EXIT_USAGE
    if args.check:
        print(f"{spec.source}: valid; {spec.runs} runs of a {spec.mission.kind} mission (about "
              f"{spec.mission.planned_s:.0f} s of vehicle time each), {len(spec.dispersions)} dispersions")
        for run in first:
            print(f"  run {run.run_id}: seed {run.seed}, " + ", ".join(
                f"{k} = {v:.4g}" if isinstance(v, float) else f"{k} = {v}" for k, v in run.inputs.items()))
        return EXIT_OK
    out = Path(args.out).resolve()
    _say(f"campaign {spec.name!r}: {spec.runs} runs into {out}")
    started = time.monotonic()
    try:
        frame = run_campaign(spec, out_dir=out, progress=not args.no_progress, workers=args.workers,
                             scheduler=args.scheduler, batch=args.batch_size, say=_say)
    except SpecChanged as exc:
        _say(f"error: {exc}")
        return EXIT_USAGE
    except (SpecError, CampaignError) as exc:
        _say(f"error: {exc}")
        return EXIT_USAGE if isinstance(exc, SpecError) else EXIT_FLIGHT
    except StoreError as exc:
        _say(f"error: {exc}")
        return EXIT_OUTPUT
    except KeyboardInterrupt:
        _say(f"interrupted after {time.monotonic() - started:.0f} s; the finished runs are in {out / 'runs.jsonl'}: "
             "rerun the same command to go on")
        return EXIT_FLIGHT
    s = frame.attrs["summary"]
    ex, rate, (low, high) = s["execution"], s["success"]["rate"], s["success"]["ci95"]
    rms = s["rms_m"]
    print(f"{s['finished']} runs: {s['success']['count']} successes ({rate:.1%}, 95 % CI {low:.1%}-{high:.1%}); "
          + ", ".join(f"{k} {v}" for k, v in s["outcomes"].items() if v))
    if rms["p50"] is not None:
        print(f"RMS error p50 {rms['p50'] * 100:.2f} cm, p95 {rms['p95'] * 100:.2f} cm, p99 {rms['p99'] * 100:.2f} cm, "
              f"max {rms['max'] * 100:.2f} cm")
    if ex["runs_flown"]:
        print(f"{ex['runs_flown']} runs flown in {ex['wall_s']:.1f} s on {ex['workers']} workers "
              f"({ex['runs_per_s']:.2f} runs/s)" + (f"; {ex['runs_resumed']} resumed" if ex["runs_resumed"] else ""))
    files = frame.attrs.get("files", {})
    print(f"results: {out}\n  table:   {out / 'results.parquet'}, {out / 'results.csv'}\n"
          f"  summary: {files.get('summary')}\n  report:  {files.get('report')}")
    return EXIT_OK


def replay_main(args: argparse.Namespace) -> int:
    """Run ``mmc-gcs replay``; returns the exit status (1 when a metric differs)."""
    from ..cli import EXIT_FLIGHT, EXIT_OK, EXIT_USAGE
    from .replay import ReplayError, replay

    try:
        result = replay(args.dir, args.run_id, args.out)
    except ReplayError as exc:
        _say(f"error: {exc}")
        return EXIT_USAGE
    rec = result.replayed
    print(f"run {result.run_id} replayed in two processes ({result.wall_s:.1f} s): outcome {rec['outcome']}, "
          f"RMS {rec['rms_m'] * 100:.3f} cm, max {rec['max_m'] * 100:.3f} cm" if rec.get("rms_m") == rec.get("rms_m")
          and rec.get("rms_m") is not None else f"run {result.run_id} replayed: outcome {rec['outcome']}")
    if result.equal:
        print("every metric equals the campaign's, bit for bit")
    else:
        print("differs from the campaign's row:\n  " + "\n  ".join(result.differences))
    print(f"files: {result.folder}\n  recording: {result.files.get('tlog')}, {result.files.get('csv')}")
    return EXIT_OK if result.equal else EXIT_FLIGHT
