"""In-process flight helpers for the autopilot acceptance tests (vehicle time throughout)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from firmware_py.autopilot import Autopilot
from firmware_py.commander import MissionLeg, Mode
from firmware_py.navigation.feasibility import check_feasibility
from firmware_py.navigation.trajectory import Figure8, WaypointPath, paper_figure8
from sitl.environment import WindConfig
from sitl.inprocess import InProcessSim
from sitl.plant import Plant
from sitl.sensors import SensorSuite, preset

CENTRE = (0.0, 0.0, -1.5)


class FlightTimeout(AssertionError):
    """A wait did not see its condition within its vehicle-time limit."""


@dataclass
class Flight:
    """A plant, sensors and autopilot wired in-process, with a log of what matters."""

    sim: InProcessSim
    autopilot: Autopilot
    log: list = field(default_factory=list)

    @property
    def time_s(self) -> float:
        return self.sim.plant.time_s

    def run_until(self, predicate, timeout_s: float, record: bool = False) -> None:
        """Step until ``predicate(sample)`` holds, failing after ``timeout_s`` of vehicle time."""
        hit = []

        def on_sample(sample):
            if record:
                self.log.append((sample.truth, self.autopilot.reference, self.autopilot.commander.mode,
                                 self.autopilot.estimate))
            if predicate(sample):
                hit.append(True)
                return True
            return False

        self.sim.run(timeout_s, on_sample)
        if not hit:
            raise FlightTimeout(f"condition not met within {timeout_s} s of vehicle time (t = {self.time_s:.2f} s)")


def make_flight(condition=None, controller="lqr", sensors="mocap", wind: WindConfig | None = None, seed: int = 1,
                perfect_sensors: bool = False) -> Flight:
    plant = Plant(condition=condition, wind=wind, seed=seed)
    suite = SensorSuite(preset(sensors, perfect=perfect_sensors), plant.nominal_airframe, seed=seed)
    autopilot = Autopilot(plant.nominal_airframe, controller=controller)
    return Flight(InProcessSim(plant, suite, autopilot), autopilot)


def take_off_to_centre(flight: Flight) -> None:
    """Wait for the estimator, arm, take off and settle at the figure-8 centre."""
    ap = flight.autopilot
    flight.run_until(lambda s: ap.estimate is not None and ap.estimate.converged, 30.0)
    assert ap.commander.arm(), "arming refused"
    home_d = ap.commander.home_ned_m[2]
    assert ap.commander.takeoff(home_d - CENTRE[2])  # altitude above home that puts the centre at CENTRE
    flight.run_until(lambda s: ap.commander.mode is Mode.HOLD, 30.0)
    settle_end = flight.time_s + 3.0
    flight.run_until(lambda s: flight.time_s >= settle_end, 4.0)


def fly_figure8(flight: Flight, reference: Figure8) -> dict:
    """Fly ``reference`` as a mission leg from the centre; return true-position errors after the ramp-in."""
    ap = flight.autopilot
    check_feasibility(reference, ap.airframe)
    legs = [
        MissionLeg(0, "to centre", lambda start: WaypointPath([start.position, reference.start.position],
                                                              0.5, 0.5, yaw_rad=start.yaw)),
        MissionLeg(1, "figure-8", lambda start: reference),
    ]
    assert ap.commander.set_mission(legs)
    assert ap.commander.start_mission()
    flight.log.clear()
    flight.run_until(lambda s: 1 in ap.commander.reached or ap.commander.mode is not Mode.MISSION,
                     reference.duration_s + 60.0, record=True)
    truths = np.array([t.position_ned_m for t, _, _, _ in flight.log])
    refs = np.array([r.position for _, r, _, _ in flight.log])
    times = np.array([t.time_s for t, _, _, _ in flight.log])
    masses = np.array([t.mass_position_m for t, _, _, _ in flight.log])
    estimates = np.array([e.position_ned_m for _, _, _, e in flight.log])
    # The figure-8 occupies the last reference.duration_s of the log.
    t0 = times[-1] - reference.duration_s + reference.ramp_s
    t1 = times[-1] - reference.ramp_s
    window = (times >= t0) & (times <= t1)
    err = np.linalg.norm(truths[window] - refs[window], axis=1)
    est_err = np.linalg.norm(estimates[window] - truths[window], axis=1)
    return {
        "rmse_m": float(np.sqrt(np.mean(err**2))),
        "max_error_m": float(err.max()),
        "mass_peak_m": float(np.abs(masses).max()),
        "on_stops_share": float(np.mean(np.abs(masses[window]) > 0.199)),
        "estimator_rmse_m": float(np.sqrt(np.mean(est_err**2))),
        "samples": int(window.sum()),
    }


def paper_case(omega_rad_s: float = 0.4, loops: float = 1.0) -> Figure8:
    """The paper's vertical figure-8 about the test centre."""
    # One period of ramp at the paper's speed; faster figures need the default, longer ramp
    # (a short envelope adds to the mass speed the servos must deliver).
    ramp_s = 2.0 * math.pi / omega_rad_s if omega_rad_s <= 0.5 else None
    return paper_figure8(omega_rad_s=omega_rad_s, loops=loops, centre_altitude_m=-CENTRE[2], ramp_s=ramp_s)


def horizontal_error_stats(flight: Flight, duration_s: float) -> dict:
    """Hold for ``duration_s`` and report the largest true deviation from the hold point."""
    ap = flight.autopilot
    flight.log.clear()
    end = flight.time_s + duration_s
    flight.run_until(lambda s: flight.time_s >= end, duration_s + 1.0, record=True)
    dev = np.array([np.subtract(t.position_ned_m, r.position) for t, r, _, _ in flight.log])
    return {"max_dev_m": float(np.abs(dev).max()), "final_dev_m": float(np.linalg.norm(dev[-1])),
            "mode": ap.commander.mode, "max_tilt_rad": float(max(math.hypot(*t.euler_rad[:2]) for t, *_ in flight.log))}
