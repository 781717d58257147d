"""Estimator, open loop: sensor frames of an analytic 6-DOF figure-8 with every position source.

The truth is :class:`support.analytic.Figure8` (built here, not by the plant); errors are
measured after a settling time.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from functools import lru_cache

import numpy as np
import pytest

from firmware_py.estimation import Estimator, EstimatorState, from_truth
from firmware_py.estimation.params import PARAMS
from firmware_py.estimation.quaternion import quat_to_euler, rotation_angle
from firmware_py.interface.geodesy import Home, ned_to_geodetic
from firmware_py.interface.messages import GpsFix, PoseFix
from firmware_py.params import ParamStore
from sitl.sensors import SensorSuite, preset

from support.analytic import Figure8

HOME = Home()
RATE_HZ = 250.0
DURATION_S = 60.0
SETTLE_S = 15.0


@lru_cache(maxsize=None)
def _truths(traj: Figure8 = Figure8(), duration_s: float = DURATION_S):
    return tuple(traj.truth(i / RATE_HZ) for i in range(int(duration_s * RATE_HZ)))


@lru_cache(maxsize=None)
def _frames(name: str, seed: int, traj: Figure8 = Figure8(), **changes):
    suite = SensorSuite(preset(name, **dict(changes)), home=HOME, seed=seed)
    return tuple(suite.sample(t) for t in _truths(traj)), suite.gyro_bias_rad_s


def _estimate(frames, params=None, initial=None):
    est = Estimator(params, HOME, initial)
    return est, [est.update(f) for f in frames]


def _errors(truths, states, settle_s=SETTLE_S):
    h, v, att, vel = [], [], [], []
    for tr, st in zip(truths, states):
        if tr.time_s < settle_s:
            continue
        d = np.subtract(st.position_ned_m, tr.position_ned_m)
        h.append(d[0] ** 2 + d[1] ** 2)
        v.append(d[2] ** 2)
        vel.append(float(np.sum(np.subtract(st.velocity_ned_m_s, tr.velocity_ned_m_s) ** 2)))
        att.append(rotation_angle(tr.quaternion_wxyz, st.quaternion_wxyz))
    rms = lambda x: math.sqrt(sum(x) / len(x))  # noqa: E731
    return {
        "h_rms": rms(h), "v_rms": rms(v), "vel_rms": rms(vel),
        "att_rms_deg": math.degrees(rms([a * a for a in att])), "att_max_deg": math.degrees(max(att)),
    }


def _raw_gnss_h_rms(frames, truths, settle_s=SETTLE_S):
    by_time = {round(t.time_s * 1e6): t for t in truths}
    err = []
    for f in frames:
        if f.gps is not None and f.gps.time_us / 1e6 >= settle_s:
            n, e, _ = _ned(f.gps)
            tr = by_time[f.gps.time_us]
            err.append((n - tr.position_ned_m[0]) ** 2 + (e - tr.position_ned_m[1]) ** 2)
    return math.sqrt(sum(err) / len(err))


def _ned(fix):
    from firmware_py.interface.geodesy import geodetic_to_ned

    return geodetic_to_ned(HOME, fix.lat_deg, fix.lon_deg, fix.alt_m)


# (preset, seed) -> bounds; the measured values (seeds 1-3) are in the comments
ACCURACY = {
    # measured h 2.0 mm, v 1.5 mm, attitude 0.09 deg RMS / 0.21 max
    "mocap": dict(h_rms=0.01, v_rms=0.01, att_rms_deg=0.3, att_max_deg=0.6),
    "mocap_gps": dict(h_rms=0.01, v_rms=0.01, att_rms_deg=0.3, att_max_deg=0.6),
    # measured h 1.4-2.4 cm, v 1.7-2.0 cm, attitude 0.32-0.76 deg RMS (the accelerometer bias / g, see docs)
    "rtk": dict(h_rms=0.035, v_rms=0.04, att_rms_deg=1.0, att_max_deg=1.5),
    # measured h 0.27-1.35 m (the receiver's own time-correlated error), v 0.6-1.7 m, attitude 0.4-0.8 deg
    "gps": dict(h_rms=2.5, v_rms=3.0, att_rms_deg=1.2, att_max_deg=2.5),
}


@pytest.mark.slow
@pytest.mark.parametrize("name", list(ACCURACY))
@pytest.mark.parametrize("seed", [1, 2])
def test_open_loop_accuracy(name, seed):
    truths = _truths()
    frames, _ = _frames(name, seed)
    est, states = _estimate(frames)
    err = _errors(truths, states)
    logging.getLogger(__name__).info("%s seed %d: %s", name, seed, err)
    for key, bound in ACCURACY[name].items():
        assert err[key] < bound, (key, err)
    assert states[-1].healthy and states[-1].converged
    assert all(c == 0 for k, c in est.counters.items() if k.endswith(("invalid", "stale")) or k == "resets")
    if name != "gps":
        first = next(i for i, s in enumerate(states) if s.converged)
        assert truths[first].time_s < 10.0
    if name in ("rtk", "gps"):
        # the filter beats the raw fixes it is given
        assert err["h_rms"] < _raw_gnss_h_rms(frames, truths)


@pytest.mark.slow
def test_gyro_bias_converges():
    truths = _truths()
    for name, tol in (("mocap", 0.0008), ("rtk", 0.0015)):
        frames, true_bias = _frames(name, 3, gyro_bias_std_rad_s=0.02)
        est, states = _estimate(frames)
        assert max(abs(b) for b in true_bias) > 0.01  # there is a bias to find (over 0.5 deg/s)
        final = np.subtract(states[-1].gyro_bias_rad_s, true_bias)
        assert np.all(np.abs(final) < tol), (name, final)
        start = np.subtract(states[0].gyro_bias_rad_s, true_bias)
        assert np.linalg.norm(final) < 0.2 * np.linalg.norm(start)
        # the bias-corrected rate is close to the true body rate
        rate_err = np.subtract(states[-1].angular_velocity_frd_rad_s, truths[-1].angular_velocity_frd_rad_s)
        assert np.all(np.abs(rate_err) < 0.01)


@pytest.mark.slow
def test_gnss_levelling_holds_in_accelerated_flight():
    """A calibrated IMU on a fast figure-8: the accelerometer alone would say 'level' throughout."""
    fast = Figure8(omega_rad_s=1.2)
    truths = _truths(fast)
    max_tilt = max(math.hypot(t.euler_rad[0], t.euler_rad[1]) for t in truths)
    assert max_tilt > math.radians(7.0)
    frames, _ = _frames("rtk", 2, fast, accel_bias_std_m_s2=0.0, accel_bias_walk_m_s3_rthz=0.0)
    est, states = _estimate(frames)
    err = _errors(truths, states)
    # measured 0.14-0.20 deg RMS
    assert err["att_rms_deg"] < 0.35 and err["h_rms"] < 0.035, err
    assert est.status()["attitude_aiding"] == "velocity"


@pytest.mark.slow
def test_latency_compensation():
    truths = _truths()
    frames, _ = _frames("rtk", 2)
    good = _errors(truths, _estimate(frames)[1])
    # the same fixes stamped on arrival: the estimator must then assume a delay
    arrival = tuple(
        dataclasses.replace(f, gps=dataclasses.replace(f.gps, time_us=f.time_us)) if f.gps is not None else f
        for f in frames
    )
    ignored = _errors(truths, _estimate(arrival, {"EKF_GPS_DELAY": 0.0})[1])
    assumed = _errors(truths, _estimate(arrival, {"EKF_GPS_DELAY": 0.1})[1])
    # measured: h 1.4 cm with stamps or the right assumed delay, about 7 cm when the 100 ms are ignored
    assert ignored["h_rms"] > 2.5 * good["h_rms"]
    assert assumed["h_rms"] == pytest.approx(good["h_rms"], rel=0.1)
    # a receiver slower than EKF_GPS_DELAY assumes: the validity stamps carry the difference
    slow_gnss = dataclasses.replace(preset("rtk").gnss, latency_s=0.2)
    slow, _ = _frames("rtk", 2, gnss=slow_gnss)
    est, states = _estimate(slow)
    assert est.status()["delay_horizon_s"] == pytest.approx(0.2)
    assert _errors(truths, states)["h_rms"] < 1.3 * good["h_rms"]


@pytest.mark.slow  # over 1.5 s: out of the unit tier
def test_healthy_flips_when_fixes_stop_and_recovers():
    truths = _truths()
    frames, _ = _frames("rtk", 1)
    cut = [dataclasses.replace(f, gps=None) if 30e6 <= f.time_us < 35e6 else f for f in frames]
    est, states = _estimate(cut)
    by_t = {round(t.time_s * 1e6): s for t, s in zip(truths, states)}
    assert all(by_t[t].healthy for t in range(0, 30_000_000, 4000) if t > 1_000_000)
    first_bad = min(t for t, s in by_t.items() if not s.healthy)
    # the last fix delivered (at 29.9 s) was valid at 29.8 s: unhealthy once EKF_POS_TOUT (1 s) has passed
    assert 30.79e6 <= first_bad <= 30.85e6
    assert not by_t[34_000_000].healthy and not by_t[34_000_000].converged
    assert all(s.healthy for t, s in by_t.items() if t > 35.5e6)
    assert all(np.isfinite(s.position_ned_m).all() for s in states)
    # dead reckoning through the gap stays within metres
    err = max(np.linalg.norm(np.subtract(s.position_ned_m, tr.position_ned_m)) for tr, s in zip(truths, states)
              if 30 <= tr.time_s < 35)
    assert err < 2.0


@pytest.mark.slow
def test_gnss_jump_is_gated_then_reset():
    truths = _truths()
    frames, _ = _frames("rtk", 1)

    def jumped(fix):
        lat, lon, alt = ned_to_geodetic(HOME, *np.add(_ned(fix), (30.0, 0.0, 0.0)))
        return dataclasses.replace(fix, lat_deg=lat, lon_deg=lon, alt_m=alt)

    moved = [dataclasses.replace(f, gps=jumped(f.gps)) if f.gps is not None and f.gps.time_us >= 30e6 else f
             for f in frames]
    est, states = _estimate(moved)
    by_t = {round(t.time_s * 1e6): s for t, s in zip(truths, states)}
    assert est.counters["gps_gated"] > 10 and est.counters["resets"] == 1
    assert not by_t[31_200_000].healthy  # all fixes rejected for longer than EKF_POS_TOUT
    assert abs(by_t[32_000_000].position_ned_m[0] - truths[8000].position_ned_m[0]) < 0.1  # not dragged along
    # after EKF_RST_TOUT of rejections the position is reset to the (now consistent) fixes
    end = _errors([dataclasses.replace(t, position_ned_m=tuple(np.add(t.position_ned_m, (30.0, 0.0, 0.0))))
                   for t in truths], states, settle_s=40.0)
    assert end["h_rms"] < 0.05 and states[-1].healthy


def test_pose_attitude_divergence_detected_and_reset():
    truths = _truths()
    frames, _ = _frames("mocap", 1)
    spun = [dataclasses.replace(f, gyro_frd_rad_s=(f.gyro_frd_rad_s[0] + 1.0,) + f.gyro_frd_rad_s[1:])
            if 30e6 <= f.time_us < 30.5e6 else f for f in frames]
    est, states = _estimate(spun)
    assert est.counters["pose_att_gated"] > 0 and est.counters["resets"] >= 1
    assert not all(s.healthy for s in states[int(30.5 * RATE_HZ):int(36 * RATE_HZ)])
    assert _errors(truths, states, settle_s=45.0)["att_rms_deg"] < 0.3
    assert states[-1].healthy


def _garbage(frames):
    """Corrupt a copy of ``frames``: NaN, inf, absurd values, wrong types, time going backwards."""
    nan, inf = float("nan"), float("inf")
    out = list(frames)
    rng = np.random.default_rng(7)
    idx = rng.choice(np.arange(2500, len(frames) - 2500), 400, replace=False)
    for n, i in enumerate(sorted(idx)):
        f = out[i]
        kind = n % 16
        if kind == 0:
            f = dataclasses.replace(f, accel_frd_m_s2=(nan, 0.0, -9.8))
        elif kind == 1:
            f = dataclasses.replace(f, gyro_frd_rad_s=(0.0, inf, 0.0))
        elif kind == 2:
            f = dataclasses.replace(f, accel_frd_m_s2=(None, 1.0))
        elif kind == 3:
            f = dataclasses.replace(f, time_us=f.time_us - 10_000)
        elif kind == 4:
            f = dataclasses.replace(f, baro_altitude_m=nan, baro_updated=True)
        elif kind == 5:
            f = dataclasses.replace(f, baro_altitude_m=1e30, baro_updated=True)
        elif kind == 6:
            f = dataclasses.replace(f, mag_frd_gauss=(nan, 0.2, 0.4), mag_updated=True)
        elif kind == 7:
            f = dataclasses.replace(f, mag_frd_gauss=(0.0, 0.0, 0.0), mag_updated=True)
        elif kind == 8 and f.gps is not None:
            f = dataclasses.replace(f, gps=dataclasses.replace(f.gps, lat_deg=nan))
        elif kind == 9 and f.gps is not None:
            f = dataclasses.replace(f, gps=dataclasses.replace(f.gps, vel_ned_m_s=(1e9, 0.0, 0.0)))
        elif kind == 10:
            f = dataclasses.replace(f, pose=PoseFix(f.time_us - 8000, (0.0, 0.0, -1.5), (nan, 0.0, 0.0, 1.0), 0.003,
                                                    0.01))
        elif kind == 11:
            f = dataclasses.replace(f, pose=PoseFix(f.time_us - 8000, (0.0, 0.0, -1.5), (0.0, 0.0, 0.0, 0.0), 0.003,
                                                    0.01))
        elif kind == 12:
            f = dataclasses.replace(f, pose=PoseFix(f.time_us - 8000, (inf, 0.0, -1.5), (1.0, 0.0, 0.0, 0.0), -1.0,
                                                    0.01))
        elif kind == 13:
            f = dataclasses.replace(f, gps=GpsFix(f.time_us - 100_000, 1e9, 8.5, 500.0, (0.0, 0.0, 0.0), 0.5, 0.5,
                                                  3, 10))
        elif kind == 14:
            f = dataclasses.replace(f, servo_position_m=(nan, 0.0), rotor_speed_rad_s=("x", 1.0))
        else:
            f = dataclasses.replace(f, time_us=float("nan"))
        out[i] = f
    return out


@pytest.mark.slow
@pytest.mark.parametrize("name", ["mocap_gps", "rtk"])
def test_garbage_never_produces_nan(name):
    truths = _truths()
    frames, _ = _frames(name, 2)
    est, states = _estimate(_garbage(frames))
    for s in states:
        values = (*s.position_ned_m, *s.velocity_ned_m_s, *s.quaternion_wxyz, *s.euler_rad,
                  *s.angular_velocity_frd_rad_s, *s.gyro_bias_rad_s, *s.accel_bias_m_s2, *s.mass_position_m,
                  *s.rotor_speed_rad_s, s.position_std_m)
        assert all(isinstance(v, float) and math.isfinite(v) for v in values)
    c = est.counters
    assert c["imu_rejected"] >= 100 and c["baro_invalid"] >= 40
    assert c["nan_recoveries"] == 0
    if name == "mocap_gps":
        assert c["pose_invalid"] >= 60  # (the magnetometer is not used while the pose gives the heading)
    else:
        assert c["gps_invalid"] >= 5 and c["mag_invalid"] >= 10
    good = [(t, s) for t, s, f in zip(truths, states, frames) if s.time_us == f.time_us]
    err = _errors(*zip(*good), settle_s=20.0)
    assert err["h_rms"] < ACCURACY[name]["h_rms"] and err["att_rms_deg"] < ACCURACY[name]["att_rms_deg"]
    assert states[-1].healthy


def test_reset_and_determinism():
    frames, _ = _frames("mocap_gps", 1)
    est, first = _estimate(frames[:3000])
    est.reset()
    again = [est.update(f) for f in frames[:3000]]
    assert again == first
    assert Estimator(None, HOME).update(frames[0]) == first[0]


def test_initial_state_and_pass_through():
    truths = _truths()
    frames, _ = _frames("rtk", 1)
    initial = from_truth(truths[0])
    est = Estimator({}, HOME, initial)
    s = est.update(frames[0])
    assert rotation_angle(s.quaternion_wxyz, truths[0].quaternion_wxyz) < 1e-9
    assert s.position_ned_m == pytest.approx(truths[0].position_ned_m, abs=1e-9)
    for f in frames[1:500]:
        s = est.update(f)
    assert s.mass_position_m == frames[499].servo_position_m
    assert s.rotor_speed_rad_s == frames[499].rotor_speed_rad_s
    assert s.euler_rad == pytest.approx(quat_to_euler(s.quaternion_wxyz), abs=1e-12)
    assert 0.0 < s.position_std_m < 0.05


def test_from_truth():
    truth = _truths()[1234]
    s = from_truth(truth)
    assert isinstance(s, EstimatorState)
    assert s.time_us == round(truth.time_s * 1e6)
    assert s.position_ned_m == truth.position_ned_m and s.quaternion_wxyz == truth.quaternion_wxyz
    assert s.angular_velocity_frd_rad_s == truth.angular_velocity_frd_rad_s
    assert s.converged and s.healthy and s.position_std_m == 0.0


def test_params_declared_once_and_observed():
    names = [d.name for d in PARAMS]
    assert len(names) == len(set(names))
    assert all(len(n) <= 16 and n.startswith(("EKF_", "EST_")) for n in names)
    for d in PARAMS:
        assert d.validate(d.default) == d.default and d.unit is not None and d.description
    store = ParamStore(PARAMS)
    est = Estimator(store, HOME)
    assert est.params["EKF_ATT_TAU_EV"] == store["EKF_ATT_TAU_EV"]
    store.set("EKF_ATT_TAU_EV", 2.5)
    assert est.params["EKF_ATT_TAU_EV"] == 2.5
    store.set("EKF_POS_TOUT", 0.5)
    assert est._tout_us == 500_000
    with pytest.raises(ValueError):
        Estimator({"EKF_POS_TOUT": -1.0}, HOME)


def test_with_the_plant_hovering_open_loop():
    """The real plant, no controller: hovering open loop with the masses moving, estimator tracking it."""
    from firmware_py.interface.messages import ActuatorCommand
    from sitl.plant import Plant

    plant = Plant(on_ground=False, position_ned_m=(0.0, 0.0, -5.0))
    airframe = plant.nominal_airframe
    suite = SensorSuite(preset("mocap_gps"), airframe, HOME, seed=4)
    est = Estimator(None, HOME)
    hover = airframe.hover_rotor_speed_rad_s
    errors = []
    truth = plant.truth
    for i in range(int(8.0 * RATE_HZ)):
        t = i / RATE_HZ
        s = est.update(suite.sample(truth))
        if t > 3.0:
            errors.append((np.linalg.norm(np.subtract(s.position_ned_m, truth.position_ned_m)),
                           rotation_angle(s.quaternion_wxyz, truth.quaternion_wxyz)))
        mass = (0.002 * math.sin(2.0 * t), 0.002 * math.cos(1.5 * t))
        truth = plant.step(ActuatorCommand((hover, hover), mass), 1.0 / RATE_HZ)
    errors = np.array(errors)
    assert errors[:, 0].max() < 0.02 and math.degrees(errors[:, 1].max()) < 0.5
    assert s.healthy and s.converged


