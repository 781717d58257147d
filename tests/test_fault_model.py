"""The fault contract (firmware_py.interface.faults) and the vehicle's fault physics (sitl.faults)."""

from __future__ import annotations

import math

import pytest

from firmware_py.interface.airframe import reference_airframe
from firmware_py.interface.faults import (
    Fault, FaultError, check, command_params, fault_from_command, format_fault, parse_fault, parse_faults,
)
from firmware_py.interface.messages import ActuatorCommand
from sitl.faults import FaultModel, FaultParams, install, parse_sim_params
from sitl.plant import Plant
from sitl.sensors import SensorSuite, preset


# ---------------------------------------------------------------------- the contract
def test_parse_and_format_round_trip():
    f = parse_fault("servo2:stuck@12.5")
    assert f == Fault("servo", "stuck", 2, 12.5)
    assert parse_fault(format_fault(f)) == f
    assert parse_fault("servo1:limp") == Fault("servo", "off", 1, None)
    assert parse_fault("motor1:degraded@3") == Fault("motor", "wrong", 1, 3.0)
    assert parse_fault("mocap:off@1").unit == "vio"
    assert parse_fault("GPS:OFF").unit == "gps"


@pytest.mark.parametrize("text, part", [
    ("servo3:stuck@1", "instance"), ("rotor1:off@1", "unknown failure unit"), ("gps:melted@1", "unknown failure type"),
    ("gps:slow@1", "does not support"), ("servo1:garbage", "does not support"), ("gps:off@-1", "time"),
    ("gps:off@soon", "not a number"), ("gps off", "not of the form"), ("motor0x:off", "not of the form"),
])
def test_bad_faults_are_explained(text, part):
    with pytest.raises(FaultError, match=part):
        parse_fault(text)


def test_command_numbers_follow_mavlink():
    f = fault_from_command(102, 2, 1)
    assert f == Fault("servo", "stuck", 1)
    assert command_params(f) == (102.0, 2.0, 1.0)
    assert fault_from_command(*command_params(Fault("gps", "off"))) == Fault("gps", "off")
    for params, part in (((7, 1, 0), "unsupported failure unit"), ((4, 9, 0), "unknown failure type"),
                         ((101, 1, 3), "instance"), ((4, 1.5, 0), "integers"), ((math.nan, 1, 0), "integers")):
        with pytest.raises(FaultError, match=part):
            fault_from_command(*params)
    assert check("servo", "ok", 0) == ""


def test_scheduled_faults_need_times_and_are_sorted():
    assert [f.time_s for f in parse_faults(["gps:off@5", "servo1:stuck@2"])] == [2.0, 5.0]
    with pytest.raises(FaultError, match="needs a time"):
        parse_faults(["gps:off"])


def test_sim_params():
    p = parse_sim_params(["SIM_SRV_FRIC=0.2", "sim_mot_deg=0.5"])
    assert p.SIM_SRV_FRIC == 0.2 and p.SIM_MOT_DEG == 0.5
    for bad, part in ((["SIM_NOPE=1"], "unknown"), (["SIM_SRV_FRIC"], "NAME=VALUE"), (["SIM_MOT_DEG=2"], "share"),
                      (["SIM_SRV_FRIC=x"], "number"), (["SIM_SRV_SLOW=0.5"], ">= 1")):
        with pytest.raises(FaultError, match=part):
            parse_sim_params(bad)


# ---------------------------------------------------------------------- actuator physics
def _hover_plant(fault: str, **params) -> tuple[Plant, FaultModel]:
    plant = Plant(on_ground=False, position_ned_m=(0.0, 0.0, -10.0))
    model = FaultModel(plant.airframe, [parse_fault(fault)], FaultParams(**params))
    model.bind(plant)
    model.update(0.0)
    return plant, model


def _hover_command(plant: Plant, chi=0.0, ups=0.0) -> ActuatorCommand:
    w = plant.airframe.hover_rotor_speed_rad_s
    return ActuatorCommand((w, w), (chi, ups))


def test_stuck_servo_holds_its_position():
    plant, _ = _hover_plant("servo1:stuck@0")
    for _ in range(50):
        truth = plant.step(_hover_command(plant, chi=0.1, ups=0.05), 0.004)
    assert truth.mass_position_m[0] == 0.0
    assert truth.mass_position_m[1] == pytest.approx(0.05, abs=1e-3)  # the other servo still works


def test_slow_servo_lowers_the_slew():
    plant, _ = _hover_plant("servo2:slow@0", SIM_SRV_SLOW=5.0)
    healthy = Plant(on_ground=False, position_ned_m=(0.0, 0.0, -10.0))
    for _ in range(25):  # 0.1 s of a 0.1 m step
        slow = plant.step(_hover_command(plant, ups=0.1), 0.004)
        fast = healthy.step(_hover_command(healthy, ups=0.1), 0.004)
    slew = healthy.airframe.servo_slew_m_s
    assert fast.mass_position_m[1] > 0.03
    assert slow.mass_position_m[1] == pytest.approx(0.1 * slew / 5.0, rel=0.05)  # ramping at slew / 5


def test_limp_masses_slide_under_the_inertial_force():
    """In a side wind the drag accelerates the body downwind: the limp upsilon masses lag behind (slide
    upwind along their rail) at 2m x'' = -2m f_y - F_c, and a friction above 2m |f_y| holds them. In
    flight gravity does not act along a rail (the specific force has no gravity): a tilt alone moves nothing."""
    from sitl.environment import WindConfig

    m = 2.0 * reference_airframe().moving_mass_kg
    for friction in (0.0, 0.1, 0.5):
        plant = Plant(on_ground=False, position_ned_m=(0.0, 0.0, -10.0), wind=WindConfig(steady_ned_m_s=(0.0, 8.0, 0.0)))
        model = FaultModel(plant.airframe, [parse_fault("servo2:limp@0")], FaultParams(SIM_SRV_FRIC=friction,
                                                                                       SIM_SRV_DAMP=0.0))
        model.bind(plant)
        model.update(0.0)
        f_y = plant.truth.specific_force_imu_frd_m_s2[1]
        assert f_y > 1.0  # the drag of 8 m/s side wind
        truth = plant.step(_hover_command(plant, ups=0.1), 0.02)  # the command does nothing now
        expected = 0.5 * min(0.0, -(m * f_y - friction) / m) * 0.02 ** 2
        if m * f_y <= friction:
            assert truth.mass_position_m[1] == 0.0
        else:
            assert truth.mass_position_m[1] == pytest.approx(expected, rel=0.1)
    plant, _ = _hover_plant("servo2:limp@0")
    plant.disturb(roll_rad=math.radians(20.0))
    truth = plant.step(_hover_command(plant), 0.1)
    assert truth.mass_position_m[1] == 0.0


def test_motor_off_spins_down_on_its_inertia():
    plant, _ = _hover_plant("motor1:off@0")
    p = plant.params
    w0 = plant.truth.rotor_speed_rad_s[0]
    for _ in range(25):
        truth = plant.step(_hover_command(plant), 0.004)
    expected = w0 / (1.0 + p.drag_torque_coeff / p.rotor_inertia * w0 * 0.1)
    assert truth.rotor_speed_rad_s[0] == pytest.approx(expected, rel=0.01)
    assert truth.rotor_speed_rad_s[1] == pytest.approx(w0, rel=1e-6)


def test_degraded_motor_loses_its_share_of_thrust():
    plant, _ = _hover_plant("motor2:degraded@0", SIM_MOT_DEG=0.36)
    w = plant.airframe.hover_rotor_speed_rad_s
    for _ in range(100):
        truth = plant.step(_hover_command(plant), 0.004)
    assert truth.rotor_speed_rad_s[1] == pytest.approx(0.8 * w, rel=1e-3)  # sqrt(1 - 0.36)


def test_ok_clears_and_repeats_change_nothing():
    plant, model = _hover_plant("servo1:stuck@0")
    assert model.acts_on_plant
    assert not model.inject(Fault("servo", "stuck", 1))
    assert model.inject(Fault("servo", "slow", 1))  # replaces
    assert [f.type for f in model.active] == ["slow"]
    assert model.inject(Fault("servo", "ok", 0))
    assert not model.acts_on_plant
    assert not model.inject(Fault("battery", "off"))  # applied by the autopilot: ignored here
    truth = plant.step(_hover_command(plant, chi=0.05), 0.2)
    assert truth.mass_position_m[0] == pytest.approx(0.05, abs=1e-3)


# ---------------------------------------------------------------------- sensors
def _frames(fault: str, n: int = 300, sensors: str = "gps"):
    plant = Plant(on_ground=False, position_ned_m=(0.0, 0.0, -10.0))
    suite = SensorSuite(preset(sensors), plant.airframe, seed=3)
    model = FaultModel(plant.airframe, [parse_fault(fault)] if fault else [], seed=3)
    model.bind(plant)
    out = []
    for _ in range(n):
        truth = plant.truth
        model.update(truth.time_s)
        out.append(model.apply_frame(suite.sample(truth)))
        plant.step(_hover_command(plant), 0.004)
    return out


def test_sensor_faults_as_px4_defines_them():
    healthy = _frames(None)
    off = _frames("gyro:off@0.4")
    assert all(math.isnan(v) for v in off[-1].gyro_frd_rad_s) and off[10].gyro_frd_rad_s == healthy[10].gyro_frd_rad_s
    stuck = _frames("accel:stuck@0.4")
    assert stuck[-1].accel_frd_m_s2 == stuck[100].accel_frd_m_s2 != healthy[-1].accel_frd_m_s2
    garbage = _frames("gyro:garbage@0")
    assert max(abs(v) for f in garbage for v in f.gyro_frd_rad_s) > 5.0
    wrong = _frames("baro:wrong@0")
    assert wrong[-1].baro_altitude_m == pytest.approx(healthy[-1].baro_altitude_m + 50.0)
    assert not any(f.gps for f in _frames("gps:off@0"))
    assert not any(f.mag_updated for f in _frames("mag:off@0"))
    fixes = [f.gps for f in _frames("gps:stuck@0.4") if f.gps is not None]
    assert len({(g.lat_deg, g.lon_deg) for g in fixes[-3:]}) == 1 and fixes[-1].time_us > fixes[-3].time_us
    delayed = [f.gps for f in _frames("gps:delayed@0", 400) if f.gps is not None]
    frame_time = 1.2e6 - 4000
    assert all(g.time_us < frame_time for g in delayed)
    inter = _frames("baro:intermittent@0", 500)
    updated = [f.baro_updated for f in inter]
    assert any(updated[:125]) and not any(updated[130:250]) and any(updated[255:375])


def test_same_faults_same_frames():
    a, b = _frames("gyro:garbage@0.2"), _frames("gyro:garbage@0.2")
    assert [f.gyro_frd_rad_s for f in a] == [f.gyro_frd_rad_s for f in b]


def test_install_wraps_the_sensors():
    from sitl.inprocess import InProcessSim

    plant = Plant()
    suite = SensorSuite(preset("gps"), plant.airframe)

    class Still:
        def step(self, frame):
            return ActuatorCommand((0.0, 0.0), (0.0, 0.0), armed=False)

    sim = InProcessSim(plant, suite, Still())
    model = install(sim, FaultModel(plant.airframe, [parse_fault("gps:off@0")]))
    sim.run(1.5)
    assert plant.faults is model and sim.sensors.frames == suite.frames
    assert model.events and model.events[0][2] == "injected"
