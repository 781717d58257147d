"""Table 1's cond3 in the ``authors`` setting, flown in-process: the paper's controller takes over from the
rolled hover and stays bounded because the estimator's velocity sees the frame's recoil from the masses.

The mechanism (docs/control.md sec. 9): the first-order mass servos change speed abruptly whenever the
commanded displacement steps (every control update), so the frame recoils with a velocity step of
-2 mu (the step of the mass speed). An accelerometer that reports a point sample of the acceleration
never sees those steps; the estimated velocity then missed up to 0.3-0.4 m/s during the paper
controller's saturated start transient, and the transient grew into a flip. The accelerometer reports
the mean specific force over its interval (sitl.sensor_kernel.interval_specific_force), as a delta-velocity
IMU does.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from firmware_py.autopilot import Autopilot
from firmware_py.commander import MissionLeg, Mode
from firmware_py.interface.airframe import load_airframe
from firmware_py.navigation.trajectory import Figure8
from gcs.settings import AUTHORS_ORIGIN_ALTITUDE_M, PAPER_RISE_M, airframe_file
from sitl.inprocess import InProcessSim
from sitl.plant import Plant
from sitl.sensors import SensorSuite, preset

pytestmark = pytest.mark.slow


def _run_until(sim: InProcessSim, predicate, timeout_s: float) -> None:
    hit = []

    def on_sample(sample):
        if predicate(sample):
            hit.append(True)
            return True
        return False

    sim.run(timeout_s, on_sample)
    assert hit, f"condition not met within {timeout_s} s of vehicle time"


def _paper_takes_over(condition: str, seconds: float, seed: int = 1) -> dict[str, np.ndarray]:
    """The authors' setting in-process: the LQR holds the origin, then the paper's controller flies the abrupt curve."""
    airframe = load_airframe(airframe_file("authors"))
    plant = Plant(airframe, condition=condition, seed=seed)
    autopilot = Autopilot(airframe, controller="lqr")
    sim = InProcessSim(plant, SensorSuite(preset("mocap"), airframe, seed=seed), autopilot)
    commander = autopilot.commander
    _run_until(sim, lambda s: autopilot.estimate is not None and autopilot.estimate.converged, 30.0)
    assert commander.arm() and commander.takeoff(AUTHORS_ORIGIN_ALTITUDE_M)
    _run_until(sim, lambda s: commander.mode is Mode.HOLD, 60.0)
    settled = plant.time_s + 4.0
    _run_until(sim, lambda s: plant.time_s >= settled, 5.0)
    n, e, d = autopilot.reference.position
    curve = Figure8((n, e, d - PAPER_RISE_M), 1.0, 1.0, 0.4, 1.0, "vertical", 0.0, 0.0)
    assert commander.set_mission([MissionLeg(0, "figure-8 (paper)", lambda start: curve, 1)])
    assert commander.start_mission()
    rows = []

    def record(sample):
        truth, est = sample.truth, autopilot.estimate
        rows.append((truth.time_s, truth.euler_rad[0], truth.velocity_ned_m_s[1], est.velocity_ned_m_s[1],
                     truth.mass_position_m[1]))
        return abs(truth.euler_rad[0]) > math.pi / 2

    sim.run(seconds, record)
    t, roll, ve, ve_est, ups = np.array(rows).T
    return {"time_s": t - t[0], "roll_rad": roll, "ve_m_s": ve, "ve_est_m_s": ve_est, "upsilon_m": ups}


def test_cond3_paper_controller_takes_over_from_the_rolled_hover_and_stays_bounded():
    run = _paper_takes_over("cond3", 8.0)
    assert run["time_s"][-1] > 7.9, "flipped"
    # The start: rolled ~5 deg (cond3's hover), the paper's controller levels it with its masses on the stop.
    assert run["roll_rad"][0] == pytest.approx(-math.radians(5.0), abs=0.01)
    assert np.max(np.abs(run["roll_rad"])) < math.radians(15.0)
    first = run["time_s"] < 5.0
    est_error = run["ve_est_m_s"][first] - run["ve_m_s"][first]
    # The point-sampled accelerometer gave 0.09-0.21 m/s RMS (0.3-0.43 m/s peaks) here, and a flip by t = 7.2 s.
    assert np.sqrt(np.mean(est_error**2)) < 0.04
    assert np.mean(np.abs(run["upsilon_m"][run["time_s"] > 3.0]) > 0.199) == 0.0  # off the stops after the start
