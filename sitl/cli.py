"""Command-line entry points of the simulated vehicle."""

from __future__ import annotations

import argparse
import logging
import math
import sys

from firmware_py.interface.airframe import AirframeError, load_airframe, reference_airframe
from firmware_py.interface.conditions import CONDITIONS, parse_conditions
from firmware_py.interface.messages import ActuatorCommand
from .plant import Plant

log = logging.getLogger(__name__)


def plant_demo_main(argv: list[str] | None = None) -> int:
    """``mmc-plant-demo``: exercise the open-loop plant and print what it does.

    Rests on the ground, lifts off, hovers, answers a lateral and a longitudinal mass
    step, then lands, and prints one line per phase (no autopilot involved).
    """
    parser = argparse.ArgumentParser(prog="mmc-plant-demo", description=plant_demo_main.__doc__)
    parser.add_argument("--airframe", help="airframe TOML file (default: the reference airframe)")
    parser.add_argument("--condition", default="nominal",
                        help=f"Table 1 condition(s): nominal, {', '.join(CONDITIONS)}; combine with '+'")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    try:
        airframe = load_airframe(args.airframe) if args.airframe else reference_airframe()
        conditions = parse_conditions(args.condition)
    except (AirframeError, ValueError) as exc:
        print(f"mmc-plant-demo: {exc}", file=sys.stderr)
        return 2
    plant = Plant(airframe, condition=conditions)
    hover = airframe.hover_rotor_speed_rad_s
    phases = [
        ("rest on the ground", ActuatorCommand((0.0, 0.0), (0.0, 0.0)), 1.0),
        ("lift off (+15 % thrust)", ActuatorCommand((hover * 1.072, hover * 1.072), (0.0, 0.0)), 1.5),
        ("hover", ActuatorCommand((hover, hover), (0.0, 0.0)), 1.0),
        ("lateral masses +1 cm", ActuatorCommand((hover, hover), (0.0, 0.01)), 0.5),
        ("longitudinal masses +1 cm", ActuatorCommand((hover, hover), (0.01, 0.0)), 0.5),
        ("descend (-10 % thrust)", ActuatorCommand((hover * 0.95, hover * 0.95), (0.0, 0.0)), 3.0),
    ]
    print(f"airframe {airframe.name}, conditions: {', '.join(conditions) or 'nominal'}; "
          f"hover rotor speed {hover:.1f} rad/s")
    print(f"{'phase':28s} {'t/s':>6s} {'alt/m':>7s} {'v_d/m/s':>8s} {'roll/deg':>9s} {'pitch/deg':>9s} ground")
    for name, command, duration in phases:
        truth = plant.step(command, duration)
        roll, pitch, _ = (math.degrees(a) for a in truth.euler_rad)
        print(f"{name:28s} {truth.time_s:6.2f} {-truth.position_ned_m[2]:7.3f} "
              f"{truth.velocity_ned_m_s[2]:8.3f} {roll:9.3f} {pitch:9.3f} {truth.on_ground}")
    return 0
