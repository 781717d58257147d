"""Many vehicles at once: ``python bench/instances.py`` (results in docs/performance.md).

Runs ``mmc-sitl --count N --duration D`` (the default programs: gps sensors, both
ground-station links streaming, nobody flying them) for each N of ``--counts`` and reports
the aggregate vehicle seconds per wall second (N x D over the wall time from the first
lockstep's start to the last one's end, start-up excluded: each vehicle logs when its
lockstep ended and how long it ran), the slowest and
fastest vehicle's real-time factor, and the CPU seconds all programs used per vehicle second
(the figure that stays comparable on a shared machine). ``--speedup 1`` checks real time
instead: an N keeps real time when every vehicle's lockstep took at most ``--late`` longer
than its vehicle time.
"""

from __future__ import annotations

import argparse
import os
import re
import resource
import subprocess
import sys
import tempfile
import time
from datetime import datetime
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from host import describe_host  # noqa: E402 (bench/ is on the path of a benchmark script)

from firmware_py.interface.process import child_env, python_module
from gcs.sitl_process import instance_free

_RUN = re.compile(r"^(\S+ \S+) mmc-vehicle INFO: (\d+) frames, ([\d.]+) s vehicle time, ([\d.]+) s wall", re.MULTILINE)


def _base(count: int) -> int:
    for base in range(100, 250 - count):
        if all(instance_free(base + k) for k in range(count)):
            return base
    raise RuntimeError(f"no {count} consecutive free instances")


def _children_cpu_s() -> float:
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def run(count: int, duration_s: float, speedup: float, options: list[str]) -> dict:
    """One ``mmc-sitl --count`` run; the vehicles' lockstep times and the CPU of all programs."""
    base = _base(count)
    cpu0, wall0 = _children_cpu_s(), time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        err = Path(tmp) / "sitl.err"
        with open(err, "wb") as out:
            code = subprocess.call([*python_module("sitl.sitl_main"), "--count", str(count), "-i", str(base),
                                    "--speedup", repr(speedup), "--duration", repr(duration_s),
                                    "--gcs-port", "9", "--api-port", "9", *options],
                                   stdout=subprocess.DEVNULL, stderr=out, env=child_env(), timeout=600)
        text = err.read_text(errors="replace")
    found = list(_RUN.finditer(text))
    walls = [float(m.group(4)) for m in found]
    sims = [float(m.group(3)) for m in found]
    ends = [datetime.strptime(m.group(1), "%Y-%m-%d %H:%M:%S,%f").timestamp() for m in found]
    if code != 0 or len(walls) != count:
        raise RuntimeError(f"--count {count} failed (status {code}):\n{text[-3000:]}")
    span = max(ends) - min(e - w for e, w in zip(ends, walls))  # first lockstep's start to the last one's end
    return {"count": count, "aggregate": sum(sims) / span, "slowest": min(s / w for s, w in zip(sims, walls)),
            "fastest": max(s / w for s, w in zip(sims, walls)), "cpu_per_vehicle_s": (_children_cpu_s() - cpu0)
            / sum(sims), "total_wall_s": time.perf_counter() - wall0, "late": max(w / s for s, w in zip(sims, walls))}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--counts", default="1,2,4,8", help="comma-separated numbers of instances")
    parser.add_argument("--duration", type=float, default=30.0, help="vehicle seconds per instance")
    parser.add_argument("--speedup", type=float, default=0.0, help="0: as fast as possible; 1: real time")
    parser.add_argument("--late", type=float, default=1.02, help="at --speedup 1: most wall per vehicle second")
    parser.add_argument("--repeat", type=int, default=1)
    parser.add_argument("--sitl", default="", help="more mmc-sitl options, one string")
    args = parser.parse_args(argv)
    print(f"mmc-sitl --count N --speedup {args.speedup:g} --duration {args.duration:g} {args.sitl}; "
          f"{describe_host()}", flush=True)
    for count in (int(c) for c in args.counts.split(",")):
        for _ in range(args.repeat):
            r = run(count, args.duration, args.speedup, args.sitl.split())
            line = (f"N = {count}: aggregate {r['aggregate']:.1f} vehicle s per wall s (each {r['slowest']:.1f}x to "
                    f"{r['fastest']:.1f}x); {r['cpu_per_vehicle_s'] * 1e3:.0f} ms CPU per vehicle s (launch and "
                    f"start-up included); run {r['total_wall_s']:.1f} s wall")
            if args.speedup > 0:
                line += f"; slowest lockstep {r['late']:.3f} wall s per vehicle s: " + (
                    "keeps real time" if r["late"] <= args.late else "late")
            print(line + f"; load {os.getloadavg()[0]:.2f}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
