"""The height reference (issue 20): barometer, GNSS or vision, fallbacks, the ground, home at arming.

Open loop: the analytic figure-8 of :mod:`support.analytic` with a ground start (5 s at
rest on the landing gear, then a take-off into the figure-8), sensor frames from
:class:`sitl.sensors.SensorSuite`, the estimator told "on the ground" until the take-off as
the autopilot's land detector tells it. Closed loop: plant, sensors and autopilot
in-process (:mod:`support.flight`). The true height is the frame centre's height above
where it rested before the take-off; the barometer's drift is the simulator's own
(:attr:`SensorSuite.baro_error_pa`), converted to metres of pressure altitude.
"""

from __future__ import annotations

import dataclasses
import math
from functools import lru_cache

import numpy as np
import pytest

from firmware_py.commander import Mode
from firmware_py.estimation import Estimator
from firmware_py.estimation.params import PARAMS
from firmware_py.interface.geodesy import Home
from firmware_py.interface.messages import TruthState
from firmware_py.params import ParamError, ParamStore
from sitl import atmosphere
from sitl.sensors import SensorSuite, preset

from support.analytic import Figure8
from support.flight import make_flight, take_off_to_centre, fly_figure8, paper_case

HOME = Home()
RATE_HZ = 250.0
GROUND = Figure8(ground_s=5.0)  # at rest 5 s, then the figure-8 fades in over 4 s
SETTLE_S = 15.0
_NAN = math.nan


def drift_m(error_pa: float, reference_pa: float) -> float:
    """How much higher the barometer reads (m) with offset ``error_pa`` than with ``reference_pa``."""
    p = atmosphere.pressure_pa(HOME.alt_m)
    return atmosphere.altitude_from_pressure(p + error_pa) - atmosphere.altitude_from_pressure(p + reference_pa)


@lru_cache(maxsize=None)
def truths(traj: Figure8 = GROUND, duration_s: float = 60.0) -> tuple:
    return tuple(traj.truth(i / RATE_HZ) for i in range(int(duration_s * RATE_HZ)))


@lru_cache(maxsize=None)
def frames(name: str, seed: int, traj: Figure8 = GROUND, duration_s: float = 60.0) -> tuple:
    """The frames, and per frame the barometer's offset (Pa) and the GNSS vertical walk (m)."""
    suite = SensorSuite(preset(name), home=HOME, seed=seed)
    out, baro, walk = [], [], []
    for t in truths(traj, duration_s):
        out.append(suite.sample(t))
        baro.append(suite.baro_error_pa)
        walk.append(suite.gnss_walk_ned_m[2])
    return tuple(out), np.array(baro), np.array(walk)


def estimate(frame_list, truth_list, params=None, ground: bool = True, every=None) -> tuple:
    """Run an estimator (told "on the ground" until the take-off); ``every(est, i)`` after each frame."""
    est = Estimator(params, HOME)
    grounded = ground and truth_list[0].on_ground
    est.set_on_ground(grounded, rest_down_m=truth_list[0].position_ned_m[2])
    states = []
    for i, (f, t) in enumerate(zip(frame_list, truth_list)):
        if grounded and not t.on_ground:
            grounded = False
            est.set_on_ground(False)
        states.append(est.update(f))
        if every is not None:
            every(est, i)
    return est, states


def vertical_errors(truth_list, states) -> np.ndarray:
    """Estimate minus truth, NED down, per frame."""
    return np.array([s.position_ned_m[2] - t.position_ned_m[2] for t, s in zip(truth_list, states)])


def settled(truth_list, settle_s: float = SETTLE_S) -> np.ndarray:
    return np.array([t.time_s >= settle_s for t in truth_list])


def takeoff_index(truth_list) -> int:
    return next(i for i, t in enumerate(truth_list) if not t.on_ground)


# ---------------------------------------------------------------------------------- open loop, gps
@pytest.mark.slow
@pytest.mark.parametrize("seed", [1, 2, 3])
def test_gps_figure8_height_follows_the_barometer_not_the_gnss(seed):
    """The 60 s open-loop figure-8 from the ground: vertical RMS <= 0.35 m (GNSS reference: 0.6-1.7 m)."""
    tr = truths()
    fr, baro_pa, _ = frames("gps", seed)
    est, states = estimate(fr, tr)
    err = vertical_errors(tr, states)
    window = settled(tr)
    rms = float(np.sqrt(np.mean(err[window] ** 2)))
    assert rms <= 0.35, rms  # measured 0.11 / 0.11 / 0.07 m
    assert est.status()["height_reference"] == "baro" and est.status()["height_offset_source"] == "gnss"
    # what is left is the barometer's drift since the take-off (the estimate reads it as height)
    i0 = takeoff_index(tr)
    drift = np.array([drift_m(e, baro_pa[i0]) for e in baro_pa])
    assert float(np.sqrt(np.mean((err + drift)[window] ** 2))) < 0.1  # (and the ground hold's noise)
    # the same frames with GNSS as the reference: its wander is in the estimate
    _, gnss_states = estimate(fr, tr, {"EKF_HGT_REF": 1})
    gnss_rms = float(np.sqrt(np.mean(vertical_errors(tr, gnss_states)[window] ** 2)))
    assert gnss_rms > 2.0 * rms, (gnss_rms, rms)


@pytest.mark.slow
def test_in_the_air_the_first_gnss_height_is_the_datum_and_its_wander_stays_out():
    """Started in the air (no ground to start from): the first GNSS height initialises, then only the baro moves it."""
    tr = truths(Figure8())
    fr, baro_pa, walk = frames("gps", 2, Figure8())
    est, states = estimate(fr, tr, ground=False)
    err = vertical_errors(tr, states)
    window = settled(tr)
    drift = np.array([drift_m(e, baro_pa[0]) for e in baro_pa])
    # a constant datum error plus the barometer's drift; the GNSS walk (1.5 m SD) does not show
    residual = (err + drift)[window]
    assert float(np.std(residual)) < 0.05 < float(np.std(walk[window]))


# ---------------------------------------------------------------------------------- each reference value
@pytest.mark.slow
@pytest.mark.parametrize("name, value, active, aiding, bound_m", [
    ("gps", -1, "baro", "gnss", 0.35), ("gps", 0, "baro", "gnss", 0.35), ("gps", 1, "gnss", "baro", None),
    ("gps", 3, "baro", "gnss", 0.35),  # no pose: vision falls back to the barometer
    ("rtk", -1, "gnss", "baro", 0.04), ("rtk", 0, "baro", "gnss", 0.35), ("rtk", 1, "gnss", "baro", 0.04),
    ("mocap", -1, "vision", "baro", 0.01), ("mocap", 0, "baro", "vision", 0.35),
    ("mocap", 1, "baro", "vision", 0.35),  # no GNSS: the barometer is the fallback
    ("mocap", 3, "vision", "baro", 0.01), ("mocap_gps", -1, "vision", "baro", 0.01),
])
def test_each_height_reference_value(name, value, active, aiding, bound_m):
    tr = truths(duration_s=40.0)
    fr, baro_pa, walk = frames(name, 2, duration_s=40.0)
    est, states = estimate(fr, tr, {"EKF_HGT_REF": value})
    status = est.status()
    assert status["height_reference"] == active and status["height_offset_source"] == aiding
    assert status["height_reference_requested"] == {-1: "auto", 0: "baro", 1: "gnss", 3: "vision"}[value]
    assert states[-1].healthy and states[-1].converged and not est.baro_fault
    err = vertical_errors(tr, states)[settled(tr)]
    if bound_m is not None:
        assert float(np.sqrt(np.mean(err**2))) < bound_m
    i0 = takeoff_index(tr)
    drift = np.array([drift_m(e, baro_pa[i0]) for e in baro_pa])[settled(tr)]
    off_baro = float(np.sqrt(np.mean((err + drift) ** 2)))
    if active == "baro":  # the estimate reads the barometer's drift as height (and the ground hold's noise)
        assert off_baro < 0.1
    elif name == "gps":  # the GNSS's wander moved it off the barometer's
        assert off_baro > 0.2


def test_the_reference_parameter_is_declared_once_and_validated():
    (ref,) = [d for d in PARAMS if d.name == "EKF_HGT_REF"]
    assert ref.default == -1 and ref.values == (-1, 0, 1, 3) and ref.kind == "int" and "baro" in ref.description
    store = ParamStore(PARAMS)
    est = Estimator(store, HOME)
    for value, name in ((0, "baro"), (1, "gnss"), (3, "vision"), (-1, "auto")):
        store.set("EKF_HGT_REF", value)
        assert est.status()["height_reference_requested"] == name
    for bad in (2, 4, -2, 0.5):
        with pytest.raises(ParamError):
            store.set("EKF_HGT_REF", bad)
    with pytest.raises(ParamError):
        Estimator({"EKF_HGT_REF": 2}, HOME)


# ---------------------------------------------------------------------------------- barometer faults
def _with_baro(frame_list, start_s: float, end_s: float, change) -> list:
    return [change(f) if f.baro_updated and start_s * 1e6 <= f.time_us < end_s * 1e6 else f for f in frame_list]


def _nan_baro(f):
    return dataclasses.replace(f, baro_altitude_m=_NAN)


def _tracer(log: list):
    """An ``every`` for :func:`estimate` that logs the fault flag and the reference per frame."""
    return lambda est, i: log.append((est.baro_fault, est.height_reference))


@pytest.mark.slow
@pytest.mark.parametrize("fault", ["nan", "stopped", "step"])
def test_a_baro_fault_falls_back_to_gnss_height_with_the_health_flag(fault):
    """NaN samples, no samples, or a 20 m step from 30 s to 40 s: GNSS height takes over without a jump."""
    tr = truths()
    fr, _, _ = frames("gps", 1)
    change = {"nan": _nan_baro, "stopped": lambda f: dataclasses.replace(f, baro_updated=False),
              "step": lambda f: dataclasses.replace(f, baro_altitude_m=f.baro_altitude_m + 20.0)}[fault]
    end_s = 40.0 if fault != "step" else 60.0  # a step stays: the barometer comes back with a new offset
    log: list = []
    est, states = estimate(_with_baro(fr, 30.0, end_s, change), tr, every=_tracer(log))
    times = np.array([t.time_s for t in tr])
    faulted = np.array([f for f, _ in log])
    refs = np.array([r for _, r in log])
    assert not faulted[(times > 6.0) & (times < 30.0)].any() and (refs[(times > 6.0) & (times < 30.0)] == "baro").all()
    first = times[faulted.argmax()]
    assert 30.4 <= first <= 30.8  # EKF_BARO_TOUT (0.5 s) after the last good sample
    if fault != "step":
        during = (times > 30.8) & (times < 40.0)
        assert faulted[during].all() and (refs[during] == "gnss").all()
        cleared = times[(times > 40.0) & ~faulted][0]
        assert 40.9 <= cleared <= 41.5  # after 1 s of accepted samples
    else:
        cleared = times[(times > first) & ~faulted][0]
        assert cleared <= first + 5.0  # the barometer's offset taken again after EKF_RST_TOUT
    assert (refs[times > cleared + 0.1] == "baro").all()
    assert all(s.healthy for s, t in zip(states, tr) if t.time_s > 3.0)
    err = vertical_errors(tr, states)
    switches = [i for i in range(1, len(refs)) if refs[i] != refs[i - 1] and times[i] > 6.0]
    assert len(switches) == 2
    for i in switches:  # no jump: the mean error 0.5 s before and after a switch
        assert abs(float(np.mean(err[i:i + 125]) - np.mean(err[i - 125:i]))) < 0.1
    assert float(np.abs(err[times > 6.0]).max()) < 1.0
    c = est.counters
    assert c["baro_faults"] == 1
    if fault == "nan":
        assert c["baro_invalid"] >= 400
    if fault == "step":
        assert c["baro_gated"] > 10


@pytest.mark.slow  # over 1.5 s: out of the unit tier
def test_intermittent_nan_baro_samples_do_not_fault():
    tr = truths(duration_s=20.0)
    fr, _, _ = frames("gps", 1, duration_s=20.0)
    holed = [_nan_baro(f) if f.baro_updated and (f.time_us // 20_000) % 4 == 0 else f for f in fr]
    est, states = estimate(holed, tr)
    assert est.counters["baro_invalid"] >= 200 and est.counters["baro_faults"] == 0 and not est.baro_fault
    clean = np.abs(vertical_errors(tr, estimate(fr, tr)[1])).max()
    assert np.abs(vertical_errors(tr, states)).max() < clean + 0.05


@pytest.mark.slow  # over 1.5 s: out of the unit tier
def test_without_gnss_height_a_baro_fault_leaves_no_height_and_is_unhealthy():
    tr = truths(duration_s=36.0)
    fr, _, _ = frames("gps", 1, duration_s=36.0)
    est, states = estimate(_with_baro(fr, 30.0, 33.0, _nan_baro), tr, {"EKF_GPS_HGT": 0})
    by_t = {t.time_s: s for t, s in zip(tr, states)}
    assert by_t[29.0].healthy and not by_t[31.2].healthy and by_t[35.0].healthy
    assert est.counters["baro_faults"] == 1 and est.height_reference == "baro"


# ---------------------------------------------------------------------------------- on the ground
def _rest_truth(t_s: float) -> TruthState:
    z = (0.0, 0.0, 0.0)
    return TruthState(time_s=t_s, position_ned_m=(0.0, 0.0, -0.12), velocity_ned_m_s=z,
                      quaternion_wxyz=(1.0, 0.0, 0.0, 0.0), euler_rad=z, angular_velocity_frd_rad_s=z,
                      angular_acceleration_frd_rad_s2=z, specific_force_imu_frd_m_s2=(0.0, 0.0, -9.81),
                      cog_position_ned_m=(0.0, 0.0, -0.12), cog_velocity_ned_m_s=z, mass_position_m=(0.0, 0.0),
                      mass_velocity_m_s=(0.0, 0.0), rotor_speed_rad_s=(0.0, 0.0), thrust_n=0.0,
                      wind_ned_m_s=z, on_ground=True)


@pytest.mark.slow
def test_on_the_ground_the_height_is_held_while_the_barometer_drifts():
    """600 s at rest: on the ground the estimate stays at the rest height; told "in the air" it drifts."""
    rate = 100.0
    tr = [_rest_truth(i / rate) for i in range(int(600.0 * rate))]
    suite = SensorSuite(preset("gps", imu_rate_hz=rate), home=HOME, seed=5)
    fr, baro_pa = [], []
    for t in tr:
        fr.append(suite.sample(t))
        baro_pa.append(suite.baro_error_pa)
    i5 = int(5.0 * rate)
    drift = drift_m(baro_pa[-1], baro_pa[i5])
    assert abs(drift) > 0.3  # there is a drift to hold against (seed 5)
    est, held = estimate(fr, tr)
    z = np.array([s.position_ned_m[2] for s in held])
    assert float(np.abs(z[i5:] + 0.12).max()) < 0.05
    assert held[-1].healthy and held[-1].converged and est.status()["on_ground"]
    # the same frames without the ground: the barometer's drift is in the estimate
    _, floating = estimate(fr, tr, ground=False)
    moved = floating[-1].position_ned_m[2] - floating[i5].position_ned_m[2]
    assert moved == pytest.approx(-drift, abs=0.1)


# ---------------------------------------------------------------------------------- closed loop, gps
def _flight_to(seed: int, altitude_m: float, wait_s: float = 0.0):
    """A gps flight: converge, wait on the ground, arm (home), take off to ``altitude_m`` above home."""
    flight = make_flight(sensors="gps", seed=seed)
    ap = flight.autopilot
    flight.run_until(lambda s: ap.estimate is not None and ap.estimate.converged, 30.0)
    if wait_s:
        end = flight.time_s + wait_s
        flight.run_until(lambda s: flight.time_s >= end, wait_s + 1.0)
    assert ap.commander.arm()
    assert ap.commander.home_ned_m == pytest.approx(ap.estimate.position_ned_m, abs=1e-3)  # home set at arming
    rest = flight.sim.plant.truth.position_ned_m[2]
    baro0 = flight.sim.sensors.baro_error_pa
    assert ap.commander.takeoff(altitude_m)
    flight.run_until(lambda s: ap.commander.mode is Mode.HOLD, 30.0)
    return flight, rest, baro0


def _hold(flight, seconds: float, rest: float, baro0: float) -> tuple[np.ndarray, np.ndarray]:
    """Hold ``seconds``; the true height above the rest point and the barometer's drift, per frame."""
    heights, drifts = [], []

    def record(sample):
        heights.append(rest - sample.truth.position_ned_m[2])
        drifts.append(drift_m(flight.sim.sensors.baro_error_pa, baro0))
        return False

    flight.sim.run(seconds, record)
    return np.array(heights), np.array(drifts)


@pytest.mark.slow
@pytest.mark.parametrize("seed", [1, 2, 3])
def test_gps_hover_60s_at_2m_holds_the_true_height(seed):
    """Closed loop, gps: the true height over a 60 s hover at 2 m within 0.3 m of 2 m (GNSS reference: 2.8 m)."""
    flight, rest, baro0 = _flight_to(seed, 2.0)
    heights, drifts = _hold(flight, 60.0, rest, baro0)
    assert float(np.abs(heights - 2.0).max()) <= 0.3  # measured 0.29 / 0.28 / 0.16 m
    # the error is the barometer's drift since arming (plus tracking and the estimate's noise): nothing of the
    # GNSS's (1.5 m SD)
    residual = heights - 2.0 + drifts
    assert float(np.sqrt(np.mean(residual**2))) < 0.06 and float(np.abs(residual).max()) < 0.2
    assert flight.autopilot.estimator.height_reference == "baro"


@pytest.mark.slow
def test_gps_ten_minute_hover_drifts_only_as_the_barometer():
    """600 s hover: the true-height error grows as the barometer's drift (0.3 Pa/sqrt(s): 0.6 m SD at 600 s)."""
    flight, rest, baro0 = _flight_to(1, 2.0)
    heights, drifts = _hold(flight, 600.0, rest, baro0)
    err = heights - 2.0
    assert float(np.sqrt(np.mean((err + drifts) ** 2))) < 0.06 and float(np.abs(err + drifts).max()) < 0.2
    assert float(np.abs(err[-1])) < 3.0 * 0.025 * math.sqrt(610.0)
    assert flight.autopilot.estimate.healthy


@pytest.mark.slow
@pytest.mark.parametrize("seed", [1, 2, 3])
def test_gps_closed_loop_figure8_true_height(seed):
    flight = make_flight(sensors="gps", seed=seed)
    take_off_to_centre(flight)
    fly_figure8(flight, paper_case())
    truth = np.array([t.position_ned_m[2] for t, *_ in flight.log])
    ref = np.array([r.position[2] for _, r, *_ in flight.log])
    rms = float(np.sqrt(np.mean((truth - ref) ** 2)))
    assert rms <= 0.35, rms  # measured 0.10 / 0.17 / 0.06 m (GNSS reference: 1.34 / 0.37 / 0.31 m)


@pytest.mark.slow
def test_after_a_long_wait_the_landing_ends_at_home_height():
    """600 s on the ground, arm, 1.5 m for 10 s, land: touchdown and the landed estimate at home's height."""
    flight, rest, _ = _flight_to(2, 1.5, wait_s=600.0)
    ap = flight.autopilot
    home_d = ap.commander.home_ned_m[2]
    assert home_d == pytest.approx(rest, abs=0.05)  # the ground held during the wait
    end = flight.time_s + 10.0
    flight.run_until(lambda s: flight.time_s >= end, 11.0)
    assert ap.commander.land()
    touchdown = []

    def disarmed(sample) -> bool:
        if ap.commander.landed and not touchdown:
            touchdown.append(ap.estimate.position_ned_m[2])  # when the landing detector fired
        return ap.commander.mode is Mode.DISARMED

    flight.run_until(disarmed, 60.0)
    assert abs(touchdown[0] - home_d) <= 0.3  # the landing detector fired at the ground's height
    assert abs(flight.sim.plant.truth.position_ned_m[2] - rest) < 0.02  # back on the ground it took off from
    grounded = []
    flight.sim.run(30.0, lambda sample: grounded.append(ap.estimate.position_ned_m[2]))
    assert float(np.ptp(grounded)) < 0.05 and abs(grounded[-1] - touchdown[0]) < 0.05  # held there


@pytest.mark.slow
def test_a_baro_fault_in_flight_falls_back_without_a_jump():
    flight, rest, baro0 = _flight_to(3, 2.0)
    ap = flight.autopilot
    step = ap.step
    broken = {"on": True}

    def faulty(frame):
        if broken["on"] and frame.baro_updated:
            frame = dataclasses.replace(frame, baro_altitude_m=_NAN)
        return step(frame)

    before = flight.sim.plant.truth.position_ned_m[2]
    ap.step = faulty
    heights, _ = _hold(flight, 2.0, rest, baro0)
    assert ap.estimator.baro_fault and ap.estimator.height_reference == "gnss" and ap.estimate.healthy
    assert float(np.abs(heights - (rest - before)).max()) < 0.1  # the switch moved nothing
    broken["on"] = False
    _hold(flight, 2.0, rest, baro0)
    assert not ap.estimator.baro_fault and ap.estimator.height_reference == "baro"
    assert ap.commander.mode is Mode.HOLD


# ---------------------------------------------------------------------------------- MAVLink
def test_baro_fault_and_home_at_arming_over_mavlink():
    """SYS_STATUS clears the barometer's health bit and STATUSTEXT says so; arming re-sends HOME_POSITION."""
    from firmware_py.mavlink.dialect import mavlink as M
    from support.gcs_harness import make_vehicle

    v = make_vehicle(clients=("gcs",), sensors="gps", seed=2)
    try:
        g = v.clients["gcs"]
        ap = v.autopilot
        v.run_until(lambda: ap.commander.home_ned_m is not None, 20.0, "home set")
        baro = M.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
        assert v.wait_message(g, "SYS_STATUS").onboard_control_sensors_health & baro
        sample = v.sim.sensors.sample
        v.sim.sensors.sample = lambda truth: dataclasses.replace(sample(truth), baro_altitude_m=_NAN)
        mark = len(g.received)
        status = v.wait_message(g, "SYS_STATUS", lambda m: not m.onboard_control_sensors_health & baro, 3.0,
                                since=mark)
        assert status.onboard_control_sensors_present & baro
        assert status.onboard_control_sensors_health & M.MAV_SYS_STATUS_AHRS  # the estimate is still healthy
        text = v.wait_message(g, "STATUSTEXT", lambda m: "barometer fault" in m.text, 1.0, since=mark)
        assert "height from gnss" in text.text and text.severity == M.MAV_SEVERITY_CRITICAL
        v.sim.sensors.sample = sample
        mark = len(g.received)
        v.wait_message(g, "STATUSTEXT", lambda m: "barometer recovered" in m.text, 3.0, since=mark)
        v.wait_message(g, "SYS_STATUS", lambda m: m.onboard_control_sensors_health & baro, 3.0, since=mark)
        # arming sets home to the current position, and HOME_POSITION says so at once
        ap.commander.set_home((0.0, 0.0, -1.0), manual=False)
        v.run(0.1)
        since = len(g.received)
        assert ap.commander.arm()
        home = v.wait_message(g, "HOME_POSITION", since=since, timeout_s=0.5)
        assert home.z == pytest.approx(ap.estimate.position_ned_m[2], abs=0.01) and abs(home.z + 0.12) < 0.05
    finally:
        v.close()
