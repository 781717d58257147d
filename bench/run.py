"""Performance table: ``python bench/run.py`` (results are kept in docs/performance.md).

Each row is the median of several repeats on this machine; the machines are shared and
noisy, so read the figures as ratios and orders of magnitude.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

from sitl.airframe import reference_airframe
from sitl.messages import ActuatorCommand
from sitl.plant import BatchPlant, Plant


def _median_time(fn, repeats: int) -> float:
    samples = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        samples.append(time.perf_counter() - t0)
    return statistics.median(samples)


def bench_plant_step(repeats: int) -> tuple[str, float, str]:
    plant = Plant(on_ground=False, position_ned_m=(0.0, 0.0, -10.0))
    om = plant.airframe.hover_rotor_speed_rad_s
    commands = [ActuatorCommand((om + 2.0 * np.sin(k / 7), om), (0.001 * np.cos(k / 5), 0.0)) for k in range(250)]
    commands = [ActuatorCommand(tuple(map(float, c.rotor_speed_rad_s)), tuple(map(float, c.mass_position_m)))
                for c in commands]

    def run():
        for c in commands:
            plant.step(c, 0.004)

    t = _median_time(run, repeats)
    return "plant RK4 step, one vehicle, 1 kHz (incl. truth output at 250 Hz)", t / 1000 * 1e6, "us/step"


def bench_batch(repeats: int, n: int = 1000) -> tuple[str, float, str]:
    af = reference_airframe()
    batch = BatchPlant([af] * n)
    om = np.full((n, 2), af.hover_rotor_speed_rad_s)
    ms = np.zeros((n, 2))
    t = _median_time(lambda: batch.step(om, ms, 0.01), repeats)
    return f"batch of {n} vehicles, RK4 at 1 kHz", n * 10 / t, "vehicle-steps/s"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args(argv)
    rows = [bench_plant_step(args.repeats), bench_batch(args.repeats)]
    print(f"| {'benchmark':70s} | {'value':>12s} | unit |")
    print(f"|{'-' * 72}|{'-' * 14}|------|")
    for name, value, unit in rows:
        print(f"| {name:70s} | {value:12.4g} | {unit} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
