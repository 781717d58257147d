"""Fault campaign: ``python bench/fault_campaign.py --runs 200`` (figures in docs/faults.md).

The default campaign's runs (the paper mission with its dispersions, :func:`gcs.campaign.default_spec`),
each with one fault of :data:`gcs.campaign.faults.DEFAULT_FAULTS` at a random time of the mission, flown on
a local Dask cluster; prints the share of safe outcomes (no flip, no ground strike) overall and per fault,
and writes the rows to ``--out`` (CSV).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from gcs.campaign import default_spec, fly_runs
from gcs.campaign.faults import fault_runs, safe_outcomes


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--runs", type=int, default=200)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--seed", type=int, default=1, help="campaign seed")
    parser.add_argument("--out", default="fault_campaign.csv")
    args = parser.parse_args()
    logging.basicConfig(level=logging.WARNING)
    from gcs.campaign.engine import cluster

    spec = default_spec().with_runs(args.runs)
    spec = dataclasses.replace(spec, seed=args.seed)
    runs = fault_runs(spec)
    start = time.perf_counter()
    with cluster(args.workers) as client:
        frame = fly_runs(runs, client, label="fault runs")
    wall = time.perf_counter() - start
    frame.to_csv(args.out, index=False)
    summary = safe_outcomes(frame)
    print(f"{len(frame)} runs in {wall:.0f} s wall on {args.workers} workers (load {os.getloadavg()[0]:.1f}); "
          f"safe {summary['safe']}/{summary['runs']} = {summary['share']:.1%} "
          f"(95 % CI {summary['ci95'][0]:.1%}-{summary['ci95'][1]:.1%})")
    for name, s in summary["by_fault"].items():
        print(f"  {name:18s} {s['safe']:3d}/{s['runs']:3d} safe  {json.dumps(s['outcomes'])}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
