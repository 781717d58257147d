"""Campaign throughput and memory: ``python bench/campaign.py`` (results in docs/performance.md, "Campaigns").

Runs the paper mission (the default campaign's runs: about 55 s of vehicle time each) on
local Dask clusters of single-threaded worker processes, through the whole engine
(:func:`gcs.campaign.run_campaign`: sampling, batches, journal, tables, summary, report):

1. ``--scaling-runs`` runs on one worker, then on two: runs per second, speed-up per added
   worker, and the share of the workers' time spent outside the runs (scheduling, imports);
2. the default 200-run campaign, wall time from the call to the written report;
3. ``--runs`` (1000) runs on two workers: wall time against the 5-minute target, and each
   worker's resident set sampled as the journal grows (flat means no growth per run).

Wall times include starting the cluster and importing the stack in each worker. The
machine is shared: the load average is printed with the figures.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from gcs.campaign import default_spec, run_campaign
from gcs.campaign.engine import cluster
from gcs.campaign.worker import resident_mb


def _load() -> str:
    return " ".join(f"{v:.1f}" for v in os.getloadavg())


def campaign(runs: int, workers: int, folder: Path, sample_rss_s: float = 0.0) -> dict:
    """One campaign of the default spec's first ``runs`` runs, timed from the cluster's start."""
    started = time.perf_counter()
    samples: list[tuple[int, list[float]]] = []
    stop = threading.Event()
    with cluster(workers) as client:
        def sample() -> None:
            journal = folder / "runs.jsonl"
            while not stop.wait(sample_rss_s):
                try:
                    done = journal.read_text().count("\n") if journal.exists() else 0
                    samples.append((done, sorted(client.run(resident_mb).values())))
                except Exception:  # a sample lost to a busy worker is no result
                    continue

        sampler = threading.Thread(target=sample, daemon=True) if sample_rss_s else None
        try:
            if sampler:
                sampler.start()
            frame = run_campaign(default_spec().with_runs(runs), client, out_dir=folder)
        finally:
            stop.set()
            if sampler:
                sampler.join(5.0)
    wall = time.perf_counter() - started
    ex = frame.attrs["summary"]["execution"]
    vehicle = float(frame["sim_s"].sum())
    return {"runs": runs, "workers": workers, "wall_s": wall, "engine_wall_s": ex["wall_s"],
            "runs_per_s": runs / wall, "engine_runs_per_s": ex["runs_per_s"], "overhead": ex["overhead_share"],
            "batch": ex["batch_size"], "mean_run_s": float(frame["wall_s"].mean()),
            "mean_cpu_s": float(frame["cpu_s"].mean()), "speed_x": vehicle / float(frame["wall_s"].sum()),
            "cpu_speed_x": vehicle / float(frame["cpu_s"].sum()), "ok": int((frame["outcome"] == "ok").sum()),
            "rss": samples, "load": _load()}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--runs", type=int, default=1000, help="runs of the long campaign (0: skip it)")
    parser.add_argument("--scaling-runs", type=int, default=100, help="runs of the 1- and 2-worker campaigns")
    parser.add_argument("--no-default", action="store_true", help="skip the default 200-run campaign")
    args = parser.parse_args(argv)
    rows = []
    with tempfile.TemporaryDirectory(prefix="mmc-bench-campaign-") as tmp:
        tmp = Path(tmp)
        if args.scaling_runs:
            one = campaign(args.scaling_runs, 1, tmp / "one")
            two = campaign(args.scaling_runs, 2, tmp / "two")
            rows += [one, two]
            scaling = two["engine_runs_per_s"] / one["engine_runs_per_s"] / 2.0
            print(f"scaling per added worker: {scaling:.2f} (engine time), "
                  f"{two['runs_per_s'] / one['runs_per_s'] / 2.0:.2f} (with cluster start-up)")
        if not args.no_default:
            t0 = time.perf_counter()
            with cluster(None) as client:
                frame = run_campaign(default_spec(), client, out_dir=tmp / "default")
            ex = frame.attrs["summary"]["execution"]
            print(f"default campaign (200 runs, {ex['workers']} workers): {time.perf_counter() - t0:.1f} s wall from "
                  f"the call, {ex['wall_s']:.1f} s in the engine, overhead {ex['overhead_share']:.1%}, load {_load()}")
        if args.runs:
            rows.append(campaign(args.runs, 2, tmp / "long", sample_rss_s=15.0))
    print("\n| runs | workers | wall (s) | runs/s | in the engine: runs/s | outside the runs | runs per task "
          "| mean run wall / cpu (s) | x real time in a worker, wall / cpu | ok | load |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['runs']} | {r['workers']} | {r['wall_s']:.1f} | {r['runs_per_s']:.2f} | "
              f"{r['engine_runs_per_s']:.2f} | {r['overhead']:.1%} | {r['batch']} | {r['mean_run_s']:.3f} / "
              f"{r['mean_cpu_s']:.3f} | {r['speed_x']:.0f} / {r['cpu_speed_x']:.0f} | {r['ok']} | {r['load']} |")
    for r in rows:
        if r["rss"]:
            first, last = r["rss"][0], r["rss"][-1]
            print(f"\nworker RSS over {r['runs']} runs (MB, each worker): after {first[0]} runs "
                  f"{', '.join(f'{v:.1f}' for v in first[1])}; after {last[0]} runs "
                  f"{', '.join(f'{v:.1f}' for v in last[1])}; median of the samples "
                  f"{statistics.median(v for _, vs in r['rss'] for v in vs):.1f}")
            for done, values in r["rss"]:
                print(f"  {done:5d} runs: {', '.join(f'{v:.1f}' for v in values)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
