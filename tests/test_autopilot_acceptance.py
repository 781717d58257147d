"""Autopilot acceptance: plant and autopilot in-process, noisy sensors, estimator in the loop.

Errors are the true frame-centre position against the reference, measured over the
full-amplitude part of the paper's figure-8 (after the ramp-in, before the ramp-out).
"""

import logging
import math

import pytest

from firmware_py.commander import MissionLeg, Mode
from firmware_py.navigation.feasibility import InfeasibleTrajectoryError, check_feasibility
from firmware_py.navigation.trajectory import Hover, TrajectoryError, paper_figure8
from sitl.environment import Gust, WindConfig

from support.flight import CENTRE, fly_figure8, horizontal_error_stats, make_flight, paper_case, take_off_to_centre

log = logging.getLogger(__name__)
RESULTS = {}


def _fly(condition=None, controller="lqr", sensors="mocap", omega=0.4):
    flight = make_flight(condition=condition, controller=controller, sensors=sensors)
    take_off_to_centre(flight)
    stats = fly_figure8(flight, paper_case(omega))
    RESULTS[(condition or "nominal", controller, sensors, omega)] = stats
    log.info("figure-8 %s/%s/%s/w=%.1f: %s", condition or "nominal", controller, sensors, omega, stats)
    print(f"\nfigure-8 {condition or 'nominal'} {controller} {sensors} w={omega}: {stats}")
    return stats


@pytest.fixture(scope="module")
def nominal():
    return _fly()


@pytest.mark.slow
def test_nominal_figure8_tracks_within_2cm_rms(nominal):
    assert nominal["samples"] > 1000
    assert nominal["rmse_m"] <= 0.02
    assert nominal["max_error_m"] <= 0.05
    assert nominal["mass_peak_m"] < 0.2
    assert nominal["on_stops_share"] == 0.0


@pytest.mark.slow
@pytest.mark.parametrize("condition", ["cond1", "cond2", "cond3", "cond4"])
def test_table1_conditions_track_within_5cm_rms(condition):
    stats = _fly(condition=condition)
    assert stats["rmse_m"] <= 0.05


@pytest.mark.slow
def test_paper_baseline_is_an_order_of_magnitude_worse(nominal):
    baseline = _fly(controller="paper")
    ratio = baseline["rmse_m"] / nominal["rmse_m"]
    print(f"\nbaseline RMS {baseline['rmse_m']:.3f} m, ours {nominal['rmse_m']:.4f} m, ratio {ratio:.1f}")
    assert baseline["rmse_m"] > 0.05
    assert ratio >= 5.0


@pytest.mark.slow
def test_faster_figure8_within_10cm_without_stops():
    stats = _fly(omega=1.0)
    assert stats["rmse_m"] <= 0.10
    assert stats["on_stops_share"] == 0.0


@pytest.mark.slow
def test_ordinary_gps_figure8_error_is_reported():
    stats = _fly(sensors="gps")
    # Metre-level GPS: the estimate, and so the flight, wanders by about its noise.
    assert math.isfinite(stats["rmse_m"]) and stats["rmse_m"] < 5.0
    assert stats["estimator_rmse_m"] > 0.05


def test_hover_in_steady_wind_and_gust_recovery():
    wind = WindConfig(steady_ned_m_s=(0.0, 2.0, 0.0), gusts=(Gust(40.0, 2.0, (5.0, 0.0, 0.0)),))
    flight = make_flight(wind=wind)
    take_off_to_centre(flight)
    wait = 30.0 - flight.time_s
    if wait > 0:
        end = flight.time_s + wait
        flight.run_until(lambda s: flight.time_s >= end, wait + 1.0)
    steady = horizontal_error_stats(flight, 8.0)
    print(f"\nhover in 2 m/s wind: {steady}")
    assert steady["max_dev_m"] <= 0.02
    # A 5 m/s 1-cos gust at t = 40 s; the vehicle must come back within 2 cm.
    end = 40.0
    flight.run_until(lambda s: flight.time_s >= end, 20.0)
    gust = horizontal_error_stats(flight, 10.0)
    print(f"gust 5 m/s: {gust}")
    assert gust["mode"] is Mode.HOLD
    assert gust["final_dev_m"] <= 0.02
    assert gust["max_tilt_rad"] < 0.5


def test_bad_references_are_refused_before_flight():
    with pytest.raises(TrajectoryError):
        Hover((math.nan, 0.0, -1.5))
    with pytest.raises(InfeasibleTrajectoryError) as info:
        check_feasibility(paper_figure8(omega_rad_s=1.7, centre_altitude_m=-CENTRE[2]), make_flight().autopilot.airframe)
    assert "thrust" in str(info.value).lower()
    flight = make_flight()
    take_off_to_centre(flight)
    ap = flight.autopilot

    def infeasible(start):
        reference = paper_figure8(omega_rad_s=1.7, centre_altitude_m=-start.position[2])
        check_feasibility(reference, ap.airframe)
        return reference

    assert ap.commander.set_mission([MissionLeg(0, "too fast", infeasible)])
    assert ap.commander.start_mission()
    events = [e.text for e in ap.commander.pop_events()]
    assert any("refused" in e for e in events)
    assert ap.commander.mode is Mode.HOLD
    stats = horizontal_error_stats(flight, 2.0)
    assert stats["max_dev_m"] < 0.02


@pytest.mark.parametrize("sensors, controller", [("mocap", "lqr"), ("gps", "lqr"), ("mocap", "paper")])
def test_land_detection_disarms_only_on_the_ground(sensors, controller):
    flight = make_flight(sensors=sensors, controller=controller)
    take_off_to_centre(flight)
    ap = flight.autopilot
    assert ap.commander.land()
    heights = []

    def disarmed(sample):
        heights.append(sample.truth.position_ned_m[2])
        return ap.commander.mode is Mode.DISARMED

    flight.run_until(disarmed, 40.0)
    truth = flight.sim.plant.truth
    assert truth.on_ground  # never disarmed in the air, whatever the altitude estimate says
    flight.run_until(lambda s: False if flight.time_s < truth.time_s + 2.0 else True, 3.0)
    assert flight.sim.plant.truth.on_ground
    assert abs(flight.sim.plant.truth.velocity_ned_m_s[2]) < 0.01
