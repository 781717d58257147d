"""Instructions per frame of the hot paths, counted by valgrind: ``python bench/instructions.py``.

Wall-clock benchmarks (bench/run.py) move by up to 3x on a shared 2-core machine; an instruction
count does not move at all. Each workload runs twice under ``valgrind --tool=callgrind`` (with
``PYTHONHASHSEED=0``, so the same flight bit for bit), for ``--frames`` and for three times as
many frames after the same set-up, and the difference of the two totals divided by the extra
frames is the cost of one frame, start-up and imports cancelled:

* ``loop``: the in-process closed loop of bench/run.py (mocap sensors, autopilot step, plant),
  flying the paper's figure-8 after take-off;
* ``plant``: ``Plant.step`` of one 250 Hz frame at a hover command;
* ``sensors``: ``SensorSuite.sample`` of the mocap preset at rest;
* ``hover`` and ``hover-logged``: the in-process vehicle and flight software of ``mmc-sitl
  --inprocess --no-gcs`` (gps sensors) hovering after a scripted take-off, without and with the
  flight logger (``--log-dir``, default SDLOG_* rates): their difference is the logger's cost.

The autopilot's share is the loop's less the other two (the three flights differ, so it is an
estimate). Results in docs/performance.md; a tree's figures are comparable with another tree's
run the same way (``--tree DIR`` measures another checkout of the project).
"""

from __future__ import annotations

import argparse
import os
import re
import subprocess
import sys
import tempfile
from pathlib import Path

_WORKLOAD = r'''
import os
import sys
try:
    from firmware_py.interface.messages import ActuatorCommand
except ImportError:  # a checkout from before the contract moved into firmware_py (issue 12)
    from sitl.messages import ActuatorCommand
from sitl.plant import Plant
from sitl.sensors import SensorSuite, preset

kind, frames = sys.argv[1], int(sys.argv[2])
plant = Plant()
sensors = SensorSuite(preset("mocap"), plant.nominal_airframe, seed=1)
if kind == "loop":
    from firmware_py.autopilot import Autopilot
    from firmware_py.commander import MissionLeg
    from firmware_py.navigation.trajectory import paper_figure8
    from sitl.inprocess import InProcessSim

    autopilot = Autopilot(plant.nominal_airframe)
    sim = InProcessSim(plant, sensors, autopilot)
    while not (autopilot.estimate is not None and autopilot.estimate.converged):
        sim.step()
    autopilot.commander.arm()
    autopilot.commander.takeoff(1.4)
    sim.run(10.0)
    figure8 = paper_figure8(centre_altitude_m=1.5)
    autopilot.commander.set_mission([MissionLeg(0, "figure-8", lambda start: figure8)])
    autopilot.commander.start_mission()
    for _ in range(frames):
        plant.step(autopilot.step(sensors.sample(plant.truth)), 0.004)
elif kind in ("hover", "hover-logged"):
    import argparse, tempfile
    from firmware_py.autopilot_main import add_software_options, build_software
    from firmware_py.interface.airframe import reference_airframe
    from sitl.vehicle_main import InProcessPeer, build_parser, build_vehicle

    sim, scale = build_vehicle(build_parser().parse_args(["--sensors", "gps"]))
    options = argparse.ArgumentParser()
    add_software_options(options)
    logged = ["--log-dir", tempfile.mkdtemp(prefix="mmc-callgrind-log-")] if kind == "hover-logged" else []
    software = build_software(options.parse_args(["--script", "takeoff-hover-land", "--script-hover", "1000",
                                                  "--no-gcs", *logged]), reference_airframe(), sim.home)
    sim.run(InProcessPeer(software, scale, sim.home), 20.0 + frames * 0.004, 0.0)
    software.close()
elif kind == "plant":
    omega = plant.nominal_airframe.hover_rotor_speed_rad_s
    command = ActuatorCommand(rotor_speed_rad_s=(omega, omega), mass_position_m=(0.0, 0.0), armed=True)
    for _ in range(frames):
        plant.step(command, 0.004)
elif kind == "sensors":
    truth = plant.truth
    for _ in range(frames):
        sensors.sample(truth)
else:
    raise SystemExit(f"unknown workload {kind!r}")
os._exit(0)  # no interpreter teardown: its cost grows with what the run allocated, not with the frames
'''

WORKLOADS = ("loop", "plant", "sensors", "hover", "hover-logged")


def count_instructions(tree: Path, kind: str, frames: int, python: str) -> int:
    """Total instructions (callgrind's ``summary``) of one workload run in ``tree``."""
    with tempfile.TemporaryDirectory(prefix="mmc-callgrind-") as tmp:
        script = Path(tmp) / "workload.py"
        script.write_text(_WORKLOAD)
        out = Path(tmp) / "callgrind.out"
        env = dict(os.environ, PYTHONHASHSEED="0", PYTHONPATH=str(tree), MPLBACKEND="Agg")
        subprocess.run(["valgrind", "--tool=callgrind", f"--callgrind-out-file={out}", python, str(script), kind,
                        str(frames)], cwd=tree, env=env, check=True, stdout=subprocess.DEVNULL,
                       stderr=subprocess.DEVNULL)
        match = re.search(r"^summary:\s+(\d+)", out.read_text(), re.M)
        if not match:
            raise RuntimeError(f"callgrind wrote no summary for {kind} in {tree}")
        return int(match.group(1))


def per_frame(tree: Path, kind: str, frames: int, python: str) -> float:
    """Instructions of one frame of ``kind``: the difference of a ``3 frames`` and a ``frames`` run."""
    return (count_instructions(tree, kind, 3 * frames, python) - count_instructions(tree, kind, frames, python)) / (
        2 * frames)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--tree", type=Path, default=Path(__file__).resolve().parents[1],
                        help="the checkout to measure (its extensions built in place or installed)")
    parser.add_argument("--frames", type=int, default=500, help="frames of the shorter run (default 500)")
    parser.add_argument("--workload", choices=WORKLOADS, action="append", help="only these (default: all)")
    parser.add_argument("--python", default=sys.executable, help="the interpreter (default: this one)")
    args = parser.parse_args(argv)
    print(f"instructions per 250 Hz frame, {args.tree.resolve()}", flush=True)
    results = {}
    for kind in args.workload or WORKLOADS:
        results[kind] = per_frame(args.tree.resolve(), kind, args.frames, args.python)
        print(f"| {kind} | {results[kind]:,.0f} |", flush=True)
    if set(WORKLOADS) <= results.keys():
        print(f"| autopilot (loop - plant - sensors) | {results['loop'] - results['plant'] - results['sensors']:,.0f} |")
    if {"hover", "hover-logged"} <= results.keys():
        print(f"| flight logger (hover-logged - hover) | {results['hover-logged'] - results['hover']:,.0f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
