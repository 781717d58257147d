"""Plant behaviour: ground contact, actuators, wind, conditions, and bad input."""

import dataclasses
import math

import numpy as np
import pytest

from firmware_py.interface.airframe import AirframeError, load_airframe, reference_airframe
from firmware_py.interface.conditions import apply_conditions, parse_conditions
from firmware_py.interface.messages import ActuatorCommand
from sitl.actuators import first_order_response
from sitl.environment import Gust, Wind, WindConfig
from firmware_py.interface.geodesy import Home
from sitl.plant import Plant, PlantError
from sitl.sensors import SensorSuite, preset
from sitl.vehicle_main import VehicleSim

AF = reference_airframe()
STOP = ActuatorCommand((0.0, 0.0), (0.0, 0.0))


def test_rests_on_ground_lifts_off_and_lands_without_bounce():
    plant = Plant()
    rest = plant.truth.position_ned_m[2]
    for _ in range(500):
        truth = plant.step(STOP, 0.004)
    assert truth.on_ground
    assert truth.position_ned_m[2] == pytest.approx(rest, abs=1e-6)
    assert truth.position_ned_m[2] < 0.0  # the feet, not the frame centre, touch the ground
    # Lift off with 15 % extra thrust, climb, then cut the rotors and fall on the feet.
    om = AF.hover_rotor_speed_rad_s * 1.15
    for _ in range(300):
        truth = plant.step(ActuatorCommand((om, om), (0.0, 0.0)), 0.004)
    assert not truth.on_ground and truth.position_ned_m[2] < rest - 0.3
    depths, heights_after_contact = [], []
    touched = False
    for _ in range(1500):
        truth = plant.step(STOP, 0.002)
        feet = truth.position_ned_m[2] + AF.gear_height_m
        depths.append(feet)
        touched = touched or feet > 0.0
        if touched:
            heights_after_contact.append(truth.position_ned_m[2])
    assert touched
    assert max(depths) < 0.05  # compliant feet: a few cm at most at the touchdown speed
    # No bounce: once the feet have compressed, the vehicle never rises above its resting height.
    deepest = int(np.argmax(heights_after_contact))
    assert min(heights_after_contact[deepest:]) > rest - 1e-4
    assert truth.position_ned_m[2] == pytest.approx(rest, abs=1e-4)


def test_mass_and_rotor_limits_are_respected():
    plant = Plant(on_ground=False, position_ned_m=(0, 0, -50))
    truth = plant.step(ActuatorCommand((1e6, -5.0), (3.0, -3.0)), 1.0)
    assert truth.rotor_speed_rad_s[0] <= AF.rotor_speed_max_rad_s + 1e-9
    assert truth.rotor_speed_rad_s[1] >= AF.rotor_speed_min_rad_s - 1e-9
    assert abs(truth.mass_position_m[0]) <= AF.mass_travel_m + 1e-12
    assert truth.mass_position_m[0] == pytest.approx(AF.mass_travel_m, abs=1e-4)
    # Slew limit: a full-travel move cannot be faster than the slew rate.
    plant = Plant(on_ground=False, position_ned_m=(0, 0, -50))
    truth = plant.step(ActuatorCommand((198.0, 198.0), (0.2, 0.0)), 0.1)
    assert truth.mass_velocity_m_s[0] == pytest.approx(AF.servo_slew_m_s, rel=1e-9)
    assert truth.mass_position_m[0] == pytest.approx(0.1 * AF.servo_slew_m_s, rel=1e-6)


def test_first_order_response_is_continuous_and_matches_ode():
    x, tau, slew, u = 0.0, 0.04, 0.4, 0.1
    dt = 1e-5
    for t in np.arange(0.0, 0.3, dt):
        _, rate, _ = first_order_response(0.0, u, tau, slew, float(t))
        x += rate * dt
    assert x == pytest.approx(first_order_response(0.0, u, tau, slew, 0.3)[0], abs=1e-5)
    before = first_order_response(0.0, u, tau, slew, (u - slew * tau) / slew - 1e-9)[1]
    after = first_order_response(0.0, u, tau, slew, (u - slew * tau) / slew + 1e-9)[1]
    assert before == pytest.approx(after, rel=1e-6)


def test_nan_and_infinite_commands_are_rejected_and_counted():
    plant = Plant(on_ground=False, position_ned_m=(0, 0, -10))
    om = AF.hover_rotor_speed_rad_s
    plant.step(ActuatorCommand((om, om), (0.01, 0.0)), 0.4)
    for bad in [ActuatorCommand((math.nan, om), (0.0, 0.0)), ActuatorCommand((om, om), (math.inf, 0.0)),
                ActuatorCommand((om, om), ("x", 0.0))]:
        truth = plant.step(bad, 0.04)
        assert all(math.isfinite(v) for v in truth.position_ned_m + truth.quaternion_wxyz)
    assert plant.rejected_commands == 3
    assert truth.mass_position_m[0] == pytest.approx(0.01, abs=1e-4)  # the previous command is held


def test_bad_step_and_initial_state_raise():
    plant = Plant()
    for bad in (0.0, -0.004, 0.0015, math.nan):
        with pytest.raises(PlantError):
            plant.step(STOP, bad)
    with pytest.raises(PlantError):
        Plant(position_ned_m=(math.nan, 0.0, 0.0))
    with pytest.raises(PlantError):
        Plant(physics_rate_hz=0.0)


@pytest.mark.parametrize("edit, message", [
    (lambda t: t.replace("body_kg = { value = 1.8", "body_kg = { value = nan"), "finite"),
    (lambda t: t.replace("body_kg = { value = 1.8", "body_kg = { value = -1.8"), "outside"),
    (lambda t: t.replace("body_kg = { value = 1.8", 'body_kg = { value = "heavy"'), "expected a number"),
    (lambda t: t.replace("frame_side_m = { value = 0.4", "frame_side_mm = { value = 0.4"), "unknown key"),
    (lambda t: t.replace("[aero]", "[aerodynamics]"), "unknown section"),
    (lambda t: t.replace("gravity_m_s2 = { value = 9.81", "# gravity"), "missing"),
    (lambda t: t + "\n[[[", "not valid TOML"),
    (lambda t: t.replace("mass_travel_m = { value = 0.2", "mass_travel_m = { value = 0.3"), "half the frame"),
])
def test_malformed_airframe_files_are_rejected(tmp_path, edit, message):
    from importlib import resources
    text = resources.files("firmware_py.interface").joinpath("airframes/reference.toml").read_text()
    path = tmp_path / "bad.toml"
    path.write_text(edit(text))
    with pytest.raises(AirframeError, match=message):
        load_airframe(path)


def test_airframe_file_round_trip_and_sources(tmp_path):
    assert AF.total_mass_kg == pytest.approx(2.0)
    assert AF.mass_ratio == pytest.approx(0.025)
    assert AF.max_thrust_n / (AF.total_mass_kg * AF.gravity_m_s2) == pytest.approx(2.0, rel=0.01)
    assert "assumption" in AF.source_of("servo_time_constant_s")
    assert "paper-model" in AF.source_of("thrust_coeff_n_s2")
    with pytest.raises(AirframeError):
        load_airframe(tmp_path / "missing.toml")
    with pytest.raises(AirframeError):
        dataclasses.replace(AF, body_mass_kg=math.inf)


def test_conditions_perturb_the_plant_only():
    assert parse_conditions("nominal") == ()
    assert parse_conditions("cond1+cond3") == ("cond1", "cond3")
    with pytest.raises(ValueError, match="unknown condition"):
        parse_conditions("cond9")
    af = apply_conditions(AF, ["cond1", "cond2", "cond3", "cond4"])
    assert af.body_mass_kg == pytest.approx(1.98)
    assert af.moving_mass_kg == pytest.approx(0.06)
    assert af.rotor_tilt_deg == pytest.approx(5.0)
    assert af.rotor_efficiency == pytest.approx(0.9)
    plant = Plant(condition="cond3", on_ground=False, position_ned_m=(0, 0, -20))
    assert plant.nominal_airframe == AF
    om = AF.hover_rotor_speed_rad_s
    truth = plant.step(ActuatorCommand((om, om), (0.0, 0.0)), 0.2)
    # The tilted thrust axis pushes sideways (+y body) at about T sin 5 deg / M.
    assert truth.velocity_ned_m_s[1] == pytest.approx(0.2 * 9.81 * math.sin(math.radians(5.0)), rel=0.05)
    sink = Plant(condition="cond4", on_ground=False, position_ned_m=(0, 0, -20)).step(
        ActuatorCommand((om, om), (0.0, 0.0)), 0.5)
    assert sink.velocity_ned_m_s[2] == pytest.approx(0.5 * 0.1 * 9.81, rel=0.1)


@pytest.mark.slow
def test_wind_is_seeded_and_has_the_configured_statistics():
    cfg = WindConfig(steady_ned_m_s=(2.0, 0.0, 0.0), turbulence_sigma_m_s=(1.0, 0.5, 0.2), turbulence_length_m=4.0)
    a = [Wind(cfg, seed=7).at(t) for t in np.arange(0.0, 1.0, 0.01)]
    w1, w2, w3 = Wind(cfg, seed=7), Wind(cfg, seed=7), Wind(cfg, seed=8)
    s1 = np.array([w1.at(t) for t in np.arange(0.0, 2000.0, 0.01)])
    s2 = np.array([w2.at(t) for t in np.arange(0.0, 2000.0, 0.01)])
    s3 = np.array([w3.at(t) for t in np.arange(0.0, 10.0, 0.01)])
    assert np.array_equal(s1, s2)
    assert not np.array_equal(s1[:1000], s3)
    assert np.allclose(s1.mean(axis=0), (2.0, 0.0, 0.0), atol=0.15)
    assert np.allclose(s1.std(axis=0), (1.0, 0.5, 0.2), rtol=0.1)
    assert len(a) == 100
    gusty = Wind(WindConfig(gusts=(Gust(1.0, 2.0, (0.0, 5.0, 0.0)),)))
    assert gusty.at(2.0)[1] == pytest.approx(5.0)
    assert gusty.at(0.5)[1] == 0.0 and gusty.at(3.5)[1] == 0.0
    with pytest.raises(ValueError):
        WindConfig(steady_ned_m_s=(math.nan, 0.0, 0.0))


def test_wind_pushes_the_vehicle_downwind():
    plant = Plant(wind=WindConfig(steady_ned_m_s=(0.0, 5.0, 0.0)), on_ground=False, position_ned_m=(0, 0, -20))
    om = AF.hover_rotor_speed_rad_s
    truth = plant.step(ActuatorCommand((om, om), (0.0, 0.0)), 1.0)
    assert truth.velocity_ned_m_s[1] > 0.3
    assert truth.wind_ned_m_s == (0.0, 5.0, 0.0)


def test_a_frame_is_a_whole_number_of_physics_steps():
    plant = Plant(physics_rate_hz=1000.0)
    assert plant.frame_s(250.0) == 0.004
    for bad in (300.0, 2000.0):
        with pytest.raises(ValueError, match="must divide the physics rate 1000 Hz"):
            plant.frame_s(bad)
    with pytest.raises(ValueError, match="must divide the physics rate"):
        VehicleSim(plant, SensorSuite(preset("gps"), plant.nominal_airframe), Home(), imu_rate_hz=300.0)
