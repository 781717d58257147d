"""Flight-logger benchmark: ``python bench/logger.py`` (results are kept in docs/performance.md).

* *cost*: an in-process take-off, hover and landing (gps sensors, the ground-station links
  off) with the flight logger at the default SDLOG_* parameters; every call of the logger
  service is timed, and so is a no-op service in the same flight, whose time (the timer and
  the call) is subtracted: the logger's cost per frame on the autopilot step;
* *size*: bytes per second of armed vehicle time of that log, and the one-hour size
  extrapolated; ``--hour`` flies a whole simulated hour in-process and reports the file;
* *RSS*: ``--rss S`` runs the two-process SITL for S simulated seconds with the autopilot's
  ``--log-dir`` on (as ``bench/lockstep.py --long S --log-dir``) and samples both RSS.

The machines are shared and noisy: read ratios and orders of magnitude.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from host import describe_host  # noqa: E402 (bench/ is on the path of a benchmark script)


class _Timed:
    """A link service wrapper that adds up the time of its calls (ns), those that opened a file apart."""

    def __init__(self, inner) -> None:
        self.inner = inner
        self.ns = 0
        self.calls = 0
        self.open_ns: list[int] = []

    def __call__(self, software, frame, command) -> None:
        clock = time.perf_counter_ns
        files = getattr(self.inner, "files", ())
        before = len(files)
        t0 = clock()
        self.inner(software, frame, command)
        dt = clock() - t0
        self.calls += 1
        if len(files) != before:
            self.open_ns.append(dt)
        else:
            self.ns += dt

    def close(self) -> None:
        close = getattr(self.inner, "close", None)
        if close is not None:
            close()


def _noop(software, frame, command) -> None:
    return None


def fly_logged(hover_s: float, log_dir: str, extra: list[str] | None = None) -> dict:
    """An in-process take-off, ``hover_s`` hover and landing with the flight logger; its timings and file."""
    from firmware_py.autopilot_main import add_software_options, build_software
    from firmware_py.interface.airframe import reference_airframe
    from firmware_py.logger import FlightLogger
    from sitl.vehicle_main import InProcessPeer, build_parser, build_vehicle

    sim, scale = build_vehicle(build_parser().parse_args(["--sensors", "gps"]))
    p = argparse.ArgumentParser()
    add_software_options(p)
    args = p.parse_args(["--script", "takeoff-hover-land", "--script-hover", repr(hover_s), "--script-give-up",
                         repr(hover_s + 120), "--no-gcs", "--log-dir", log_dir, *(extra or [])])
    software = build_software(args, reference_airframe(), sim.home)
    index = next(i for i, s in enumerate(software.services) if isinstance(s, FlightLogger))
    logger = software.services[index]
    timed, noop = _Timed(logger), _Timed(_noop)
    software.services[index] = timed
    software.services.append(noop)
    t0 = time.perf_counter()
    result = sim.run(InProcessPeer(software, scale, sim.home), hover_s + 120.0, 0.0)
    wall = time.perf_counter() - t0
    software.close()
    files = [f for f in logger.files if f.exists()]
    size = sum(f.stat().st_size for f in files)
    return {"frames": timed.calls, "logger_ns": timed.ns, "noop_ns": noop.ns, "wall_s": wall, "open_ns": timed.open_ns,
            "sim_s": result.sim_time_s, "files": files, "bytes": size, "ended_by": result.ended_by}


def bench_steady(log_dir: str) -> dict:
    """Best-of timings of the logger on a live hover (robust to a loaded machine): its per-frame fast path and a
    whole logging tick with a new ground-truth sample; per frame at the default rates = fast path + tick x rate / 250."""
    import timeit

    from firmware_py.autopilot_main import add_software_options, build_software
    from firmware_py.interface.airframe import reference_airframe
    from firmware_py.logger import FlightLogger
    from sitl.vehicle_main import InProcessPeer, build_parser, build_vehicle

    sim, scale = build_vehicle(build_parser().parse_args(["--sensors", "gps"]))
    p = argparse.ArgumentParser()
    add_software_options(p)
    args = p.parse_args(["--script", "takeoff-hover-land", "--script-hover", "100", "--no-gcs", "--log-dir", log_dir])
    software = build_software(args, reference_airframe(), sim.home)
    logger = next(s for s in software.services if isinstance(s, FlightLogger))
    peer = InProcessPeer(software, scale, sim.home)
    sim.run(peer, 8.0, 0.0)
    frame, command, truth = software._frame, software._command, peer._truth

    def fast() -> None:
        logger(software, frame, command)

    def tick() -> None:
        logger._next_us = 0
        logger._last_truth_us = -1
        software.receive_truth_state(truth, sim.home)
        logger(software, frame, command)

    logger._next_us = 1 << 62
    fast_us = min(timeit.repeat(fast, number=5000, repeat=9)) / 5000 * 1e6
    tick_us = min(timeit.repeat(tick, number=1000, repeat=9)) / 1000 * 1e6
    software.close()
    rate = int(software.autopilot.params["SDLOG_RATE"])
    return {"fast_us": fast_us, "tick_us": tick_us, "rate_hz": rate, "per_frame_us": fast_us + tick_us * rate / 250}


def _armed_span_s(path: Path) -> float:
    from pyulog import ULog

    u = ULog(str(path), ["vehicle_local_position"])
    t = u.get_dataset("vehicle_local_position").data["timestamp"]
    return (int(t[-1]) - int(t[0])) * 1e-6


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--hover", type=float, default=60.0, help="hover seconds of the cost run (default 60)")
    parser.add_argument("--repeat", type=int, default=3, help="cost runs (the median is shown)")
    parser.add_argument("--hour", action="store_true", help="also fly one simulated hour and report the file size")
    parser.add_argument("--rss", type=float, default=0.0, help="simulated seconds of the two-process RSS run (0: skip)")
    args = parser.parse_args(argv)
    print(f"flight-logger benchmark: SDLOG_* defaults, in-process, gps sensors, 250 Hz frames; "
          f"{describe_host()}")
    costs = []
    with tempfile.TemporaryDirectory() as tmp:
        steady = bench_steady(str(Path(tmp) / "steady"))
        print(f"cost (best of 9, live hover): {steady['per_frame_us']:.2f} us per frame = fast path "
              f"{steady['fast_us']:.2f} us + tick {steady['tick_us']:.2f} us (all topics, new truth sample) x "
              f"{steady['rate_hz']} / 250 Hz")
        for k in range(args.repeat):
            run = fly_logged(args.hover, str(Path(tmp) / f"cost{k}"))
            per_frame_us = (run["logger_ns"] - run["noop_ns"]) / run["frames"] / 1e3
            costs.append((per_frame_us, run))
        costs.sort(key=lambda c: c[0])
        per_frame_us, run = costs[len(costs) // 2]
        span = _armed_span_s(run["files"][0])
        rate = run["bytes"] / span
        print(f"cost in flight (every call timed): {per_frame_us:.2f} us per frame (median of {len(costs)}: "
              f"{', '.join(f'{c[0]:.2f}' for c in costs)}; timer and call of a no-op service subtracted: "
              f"{run['noop_ns'] / run['frames'] / 1e3:.2f} us); opening a file (at arming): "
              f"{', '.join(f'{ns / 1e6:.1f}' for ns in run['open_ns'])} ms")
        print(f"size: {run['bytes'] / 1e6:.2f} MB for {span:.1f} s armed = {rate / 1e3:.1f} kB/s -> "
              f"{rate * 3600 / 1e6:.0f} MB per hour")
        if args.hour:
            hour = fly_logged(3600.0, str(Path(tmp) / "hour"))
            span = _armed_span_s(hour["files"][0])
            print(f"one-hour flight: {hour['bytes'] / 1e6:.1f} MB for {span:.0f} s armed "
                  f"({hour['wall_s']:.0f} s wall, {hour['sim_s'] / hour['wall_s']:.0f}x real time, "
                  f"{(hour['logger_ns'] - hour['noop_ns']) / hour['frames'] / 1e3:.2f} us per frame)")
        if args.rss > 0:
            from bench.lockstep import bench_two_process

            logs = Path(tmp) / "rss"
            # the pack never drains: the battery failsafe would land the hover after about 300 s
            run = bench_two_process(args.rss, "real", rss_every_s=2.0, log_dir=str(logs), params={"SIM_BAT_DRAIN": 0.0})
            rss = [(t, v, a) for t, v, a in run["rss"] if v and a]
            size = sum(f.stat().st_size for f in logs.glob("*.ulg"))
            if rss:
                skip = max(1, len(rss) // 10)
                first, last = rss[skip], rss[-1]
                amax = max(a for _, _, a in rss)
                print(f"RSS with logging over {args.rss:.0f} s simulated ({run['wall_s']:.0f} s wall, "
                      f"{run['rtf']:.1f}x): autopilot {first[2] / 1024:.1f} -> {last[2] / 1024:.1f} MB "
                      f"(max {amax / 1024:.1f}); log {size / 1e6:.1f} MB, "
                      f"{sum(_armed_span_s(f) for f in logs.glob('*.ulg')):.0f} s armed")
    return 0


if __name__ == "__main__":
    sys.exit(main())
