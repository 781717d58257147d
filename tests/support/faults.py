"""In-process fault flights: take off, inject a fault at hover or mid figure-8, fly on, report (vehicle time)."""

from __future__ import annotations

import math

from firmware_py.commander import Mode
from firmware_py.interface.faults import parse_fault
from sitl.faults import FaultModel, install

from .flight import CENTRE, fly_figure8, make_flight, paper_case, take_off_to_centre  # noqa: F401


def fault_flight(fault: str, phase: str = "hover", sensors: str = "mocap", after_s: float = 12.0, seed: int = 1):
    """Fly ``fault`` (text form, no time) injected at hover or half-way through the paper's figure-8.

    Returns
    -------
    dict
        ``detected_s`` (delay from the injection to the first declared failure, None if none), ``declared``
        (names), ``mode`` at the end, ``armed``, ``upright`` (tilt < 30 deg at the end), ``on_ground``,
        ``distance_m`` (horizontal, from where the fault struck to where the vehicle ended), ``max_tilt_deg``
        after the injection, ``texts`` (the commander's announcements).
    """
    flight = make_flight(sensors=sensors, seed=seed)
    ap = flight.autopilot
    model = install(flight.sim, FaultModel(flight.sim.plant.airframe, seed=seed))
    take_off_to_centre(flight)
    if phase == "figure8":
        from firmware_py.commander import MissionLeg
        from firmware_py.navigation.trajectory import WaypointPath

        reference = paper_case()
        legs = [MissionLeg(0, "to centre", lambda start: WaypointPath([start.position, reference.start.position],
                                                                      0.5, 0.5, yaw_rad=start.yaw)),
                MissionLeg(1, "figure-8", lambda start: reference)]
        assert ap.commander.set_mission(legs) and ap.commander.start_mission()
        flight.run_until(lambda s: 0 in ap.commander.reached or ap.commander.mode is not Mode.MISSION, 60.0)
        middle = flight.time_s + reference.duration_s / 2.0
        flight.run_until(lambda s: flight.time_s >= middle, reference.duration_s)
        assert ap.commander.mode is Mode.MISSION
    events = []
    ap.commander.event_listeners.append(events.append)
    t0 = flight.time_s
    struck = flight.sim.plant.truth.position_ned_m
    model.inject(parse_fault(fault))
    tilt = [0.0]

    def watch(sample):
        roll, pitch, _ = sample.truth.euler_rad
        tilt[0] = max(tilt[0], math.degrees(math.acos(max(-1.0, min(1.0, math.cos(roll) * math.cos(pitch))))))
        return False

    flight.sim.run(after_s, watch)
    truth = flight.sim.plant.truth
    roll, pitch, _ = truth.euler_rad
    declared = ap.detector.declared
    return {
        "detected_s": declared[0][0] - t0 if declared else None,
        "declared": [name for _, name, _ in declared],
        "mode": ap.commander.mode,
        "armed": ap.commander.armed,
        "upright": math.cos(roll) * math.cos(pitch) > math.cos(math.radians(30.0)),
        "on_ground": truth.on_ground,
        "distance_m": math.hypot(truth.position_ned_m[0] - struck[0], truth.position_ned_m[1] - struck[1]),
        "max_tilt_deg": tilt[0],
        "texts": [e.text for e in events],
        "model": model,
        "flight": flight,
    }
