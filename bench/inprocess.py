"""In-process speed: ``python bench/inprocess.py`` (results in docs/performance.md).

Flies the paper's figure-8 on the path of ``mmc-sitl --inprocess --no-gcs``: the vehicle
(:class:`sitl.vehicle_main.VehicleSim`, gps sensors) against the flight software in this
process (:class:`sitl.vehicle_main.InProcessPeer`, :class:`firmware_py.hil_link.FlightSoftware`
built by :func:`firmware_py.autopilot_main.build_software` from the launcher's own options),
frames and commands quantised as on the wire. A link service of this benchmark arms, takes
off to 1.4 m, flies the figure-8 (centred 1.5 m up, two loops at 0.4 rad/s with one-period ramps: 63 s)
and ends the run; the real-time factor is taken over the figure-8 (its vehicle time over its
wall time) and over the whole run.

With ``--gcs`` the same flight runs with the ground-station links of ``mmc-sitl --inprocess``
(sending to loopback ports nobody reads, as with no ground station running), and the CPU
time of every ``GcsService.poll`` is summed: its mean per frame is the figure the issue sets
at 10 us. ``--repeat`` runs each and shows the median.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from host import describe_host  # noqa: E402 (bench/ is on the path of a benchmark script)


class Figure8Flight:
    """Link service: arm, take off, fly the paper's figure-8 as a mission leg, end the run.

    Notes the wall clock (``perf_counter``) and the vehicle time when the figure-8 starts
    and ends.
    """

    def __init__(self, altitude_m: float = 1.4) -> None:
        import math

        from firmware_py.commander import MissionLeg
        from firmware_py.navigation.trajectory import paper_figure8

        self.altitude_m = altitude_m
        self._leg = MissionLeg  # imported here: an import statement in the per-frame call cost 2 us a frame
        self.figure8 = paper_figure8(centre_altitude_m=1.5, ramp_s=2.0 * math.pi / 0.4)
        self.phase = "wait"
        self.marks: dict[str, tuple[float, float]] = {}

    def __call__(self, software, frame, command) -> None:
        t = frame.time_us * 1e-6
        commander = software.autopilot.commander
        if self.phase == "wait":
            if t >= 1.0 and commander.arm() and commander.takeoff(self.altitude_m):
                self.phase = "takeoff"
        elif self.phase == "takeoff":
            if commander.mode.value == "hold":
                figure8 = self.figure8
                commander.set_mission([self._leg(0, "figure-8", lambda start: figure8)])
                commander.start_mission()
                self.marks["start"] = (t, time.perf_counter())
                self.phase = "figure-8"
        elif self.phase == "figure-8" and commander.mode.value != "mission":
            self.marks["end"] = (t, time.perf_counter())
            self.phase = "done"
            software.request_finish("figure-8 flown")
        if t > 150.0 and self.phase != "done":
            software.request_finish(f"figure-8 flight not completed (phase {self.phase}, mode "
                                    f"{commander.mode.value})", ok=False)
            self.phase = "done"


class _PollTimer:
    """Wraps a GcsService: the CPU time of each poll is summed."""

    def __init__(self, service) -> None:
        self.service = service
        self.cpu_s = 0.0
        self.calls = 0

    def __call__(self, software, frame, command) -> None:
        t0 = time.thread_time()
        self.service(software, frame, command)
        self.cpu_s += time.thread_time() - t0
        self.calls += 1

    def close(self) -> None:
        self.service.close()


def fly(gcs: bool = False, sensors: str = "gps") -> dict:
    """One figure-8 flight in-process; its real-time factors (and the service's cost with ``gcs``)."""
    from firmware_py.autopilot_main import build_software
    from firmware_py.interface.airframe import reference_airframe
    from firmware_py.mavlink import GcsService
    from sitl.sitl_main import build_parser
    from sitl.vehicle_main import InProcessPeer, build_vehicle

    argv = ["--inprocess", "--speedup", "0", "--sensors", sensors]
    if gcs:
        # ports nobody reads: the links send as they do with no ground station running
        argv += ["-i", str(os.getpid() % 200 + 20), "--gcs-port", "9", "--api-port", "9"]
    else:
        argv += ["--no-gcs"]
    args = build_parser().parse_args(argv)
    args.gcs_port = 9 if gcs else None
    args.api_port = 9 if gcs else None
    sim, scale = build_vehicle(args)
    software = build_software(args, reference_airframe(), sim.home)
    timer = None
    for k, service in enumerate(software.services):
        if isinstance(service, GcsService):
            timer = software.services[k] = _PollTimer(service)
    flight = Figure8Flight()
    software.services.insert(0, flight)
    try:
        result = sim.run(InProcessPeer(software, scale, sim.home), 160.0, 0.0)
    finally:
        software.close()
    if "end" not in flight.marks:
        raise RuntimeError(f"the figure-8 was not flown: {software.finish_reason}")
    (t0, w0), (t1, w1) = flight.marks["start"], flight.marks["end"]
    out = {"figure8_rtf": (t1 - t0) / (w1 - w0), "run_rtf": result.real_time_factor,
           "us_per_frame": (w1 - w0) / ((t1 - t0) / 0.004) * 1e6, "frames": result.frames}
    if timer is not None:
        out["poll_us"] = timer.cpu_s / timer.calls * 1e6
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--repeat", type=int, default=5, help="flights of each kind (the median is shown)")
    parser.add_argument("--gcs", action="store_true", help="also fly with the ground-station links")
    parser.add_argument("--sensors", default="gps", help="sensor preset")
    args = parser.parse_args(argv)
    print(f"in-process figure-8 ({args.sensors}); {describe_host()}", flush=True)
    for gcs in ((False, True) if args.gcs else (False,)):
        runs = [fly(gcs, args.sensors) for _ in range(args.repeat)]
        fig = statistics.median(r["figure8_rtf"] for r in runs)
        line = (f"{'with the ground-station links' if gcs else 'no ground-station links (--no-gcs)'}: figure-8 "
                f"{fig:.1f}x real time ({', '.join(format(r['figure8_rtf'], '.1f') for r in runs)}; "
                f"{statistics.median(r['us_per_frame'] for r in runs):.1f} us/frame), whole run "
                f"{statistics.median(r['run_rtf'] for r in runs):.1f}x")
        if gcs:
            line += f"; GcsService.poll {statistics.median(r['poll_us'] for r in runs):.1f} us CPU per frame"
        print(line, flush=True)
    print(f"at the end: {describe_host()}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
