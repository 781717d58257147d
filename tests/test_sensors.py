"""Sensor models: statistics against the configuration, rates, latency, determinism, ISA."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest

from firmware_py.interface.airframe import reference_airframe
from firmware_py.interface.geodesy import Home, geodetic_to_ned
from firmware_py.interface.messages import ActuatorCommand, TruthState
from sitl import atmosphere
from sitl.plant import Plant
from sitl.sensors import PRESETS, GnssConfig, PoseConfig, SensorConfig, SensorSuite, preset

HOME = Home()


def _truth(t: float, moving: bool = True) -> TruthState:
    """A smooth, arbitrary (not dynamically consistent) truth: enough to check the sensors."""
    s = 1.0 if moving else 0.0
    roll, pitch, yaw = 0.2 * math.sin(0.7 * t) * s, 0.1 * math.cos(0.5 * t) * s, 0.3 + 0.4 * math.sin(0.2 * t) * s
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    q = (cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy, cr * sp * cy + sr * cp * sy,
         cr * cp * sy - sr * sp * cy)
    pos = (3.0 * math.sin(0.3 * t) * s, 2.0 * math.cos(0.4 * t) * s - 1.0, -1.5 - 0.5 * math.sin(0.6 * t) * s)
    vel = (0.9 * math.cos(0.3 * t) * s, -0.8 * math.sin(0.4 * t) * s, -0.3 * math.cos(0.6 * t) * s)
    return TruthState(
        time_s=t, position_ned_m=pos, velocity_ned_m_s=vel, quaternion_wxyz=q, euler_rad=(roll, pitch, yaw),
        angular_velocity_frd_rad_s=(0.1 * s, -0.2 * s, 0.05), angular_acceleration_frd_rad_s2=(0.0, 0.0, 0.0),
        specific_force_imu_frd_m_s2=(0.3 * s, -0.2 * s, -9.81), cog_position_ned_m=pos, cog_velocity_ned_m_s=vel,
        mass_position_m=(0.01 * s, -0.02 * s), mass_velocity_m_s=(0.0, 0.0), rotor_speed_rad_s=(198.0, 199.0),
        thrust_n=19.62, wind_ned_m_s=(0.0, 0.0, 0.0), on_ground=False,
    )


def _run(config: SensorConfig, seconds: float, rate_hz: float = 250.0, seed: int = 0, moving: bool = True):
    suite = SensorSuite(config, home=HOME, seed=seed)
    n = int(round(seconds * rate_hz))
    truths = [_truth(i / rate_hz, moving) for i in range(n)]
    return suite, truths, [suite.sample(t) for t in truths]


def _rotate_inverse(q, v):
    w, x, y, z = q
    r = np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])
    return r.T @ np.asarray(v)


def _interval_mean_accel(before: TruthState, after: TruthState, airframe=None) -> np.ndarray:
    """The mean specific force at the IMU between two truths, by matrices: R_mid^T (delta v_imu / dt - g)."""
    airframe = airframe or reference_airframe()
    r_imu = np.array(airframe.imu_position_m)

    def v_imu(t):  # frame-centre velocity + R (omega x r_imu); R = (R^T)^T of the conjugate
        return np.array(t.velocity_ned_m_s) + _rotate_inverse(_conjugate(t.quaternion_wxyz),
                                                              np.cross(t.angular_velocity_frd_rad_s, r_imu))

    q = np.array(before.quaternion_wxyz) + np.array(after.quaternion_wxyz)
    q /= np.linalg.norm(q)
    a = (v_imu(after) - v_imu(before)) / (after.time_s - before.time_s) - [0.0, 0.0, airframe.gravity_m_s2]
    return _rotate_inverse(q, a)


def _conjugate(q):
    w, x, y, z = q
    return (w, -x, -y, -z)


# ----------------------------------------------------------------------------- atmosphere
def test_isa_reference_values():
    assert atmosphere.pressure_pa(0.0) == pytest.approx(101325.0, abs=1e-9)
    assert atmosphere.temperature_k(0.0) == pytest.approx(288.15, abs=1e-12)
    assert atmosphere.density_kg_m3(0.0) == pytest.approx(1.2250, abs=1e-4)
    # ISA tables: 11 km geopotential 22632.1 Pa / 216.65 K; 1000 m geometric 89876 Pa
    assert atmosphere.pressure_pa(11000.0, geopotential=True) == pytest.approx(22632.1, abs=0.5)
    assert atmosphere.temperature_k(11000.0, geopotential=True) == pytest.approx(216.65, abs=1e-9)
    assert atmosphere.pressure_pa(1000.0) == pytest.approx(89876.3, abs=1.0)
    assert atmosphere.density_kg_m3(1000.0) == pytest.approx(1.1117, abs=2e-4)


def test_isa_inverse_and_range():
    for h in (-400.0, 0.0, 488.0, 1234.5, 9000.0):
        assert atmosphere.altitude_from_pressure(atmosphere.pressure_pa(h)) == pytest.approx(h, abs=1e-6)
        assert atmosphere.geometric_altitude_m(atmosphere.geopotential_altitude_m(h)) == pytest.approx(h, abs=1e-9)
    # QNH shifts the pressure altitude by about 8.3 m per hPa near sea level
    shift = atmosphere.altitude_from_pressure(101325.0, sea_level_pa=101425.0)
    assert 8.0 < shift < 8.7
    for bad in (float("nan"), 1e9, -1e7, 20000.0):
        with pytest.raises(ValueError):
            atmosphere.pressure_pa(bad)
    for bad in (0.0, -5.0, float("nan"), float("inf"), 1000.0):
        with pytest.raises(ValueError):
            atmosphere.altitude_from_pressure(bad)


# ----------------------------------------------------------------------------- configuration
def test_presets_sources_and_fix_types():
    assert set(PRESETS) == {"gps", "rtk", "mocap", "mocap_gps"}
    assert preset("gps").gnss.fix_type == 3 and preset("gps").pose is None
    assert preset("gps").gnss.rate_hz == 5.0 and preset("gps").gnss.latency_s == pytest.approx(0.1)
    assert preset("rtk").gnss.fix_type == 6 and preset("rtk").gnss.rate_hz == 10.0
    assert preset("rtk").gnss.position_std_h_m < 0.03
    assert preset("mocap").gnss is None and preset("mocap").pose.rate_hz == 100.0
    assert 0.005 <= preset("mocap").pose.latency_s <= 0.010
    assert preset("mocap_gps").gnss is not None and preset("mocap_gps").pose is not None
    assert preset("gps", perfect=True).perfect
    with pytest.raises(ValueError):
        preset("lidar")


@pytest.mark.parametrize("change", [
    {"gyro_noise_rad_s_rthz": -1.0}, {"baro_rate_hz": 0.0}, {"mag_field_ned_gauss": (0.0, 0.0, 0.0)},
    {"accel_bias_std_m_s2": float("nan")}, {"gnss": "gps"},
])
def test_invalid_config_rejected(change):
    with pytest.raises(ValueError):
        dataclasses.replace(SensorConfig(), **change)


def test_invalid_subconfigs_rejected():
    with pytest.raises(ValueError):
        GnssConfig(rate_hz=0.0)
    with pytest.raises(ValueError):
        GnssConfig(fix_type=1)
    with pytest.raises(ValueError):
        PoseConfig(latency_s=-0.01)


# ----------------------------------------------------------------------------- perfect mode
@pytest.mark.parametrize("name", ["mocap_gps", "rtk"])
def test_perfect_mode_reproduces_truth(name):
    config = preset(name, perfect=True)
    suite, truths, frames = _run(config, 2.0)
    n_gps = n_pose = 0
    for k, (truth, f) in enumerate(zip(truths, frames)):
        assert f.time_us == round(truth.time_s * 1e6)
        # the accelerometer: the mean specific force since the previous frame (the first: the truth's own)
        if k == 0:
            assert f.accel_frd_m_s2 == truth.specific_force_imu_frd_m_s2
        else:
            assert np.allclose(f.accel_frd_m_s2, _interval_mean_accel(truths[k - 1], truth), rtol=0.0, atol=1e-9)
        assert f.gyro_frd_rad_s == truth.angular_velocity_frd_rad_s
        assert f.servo_position_m == truth.mass_position_m
        assert f.rotor_speed_rad_s == truth.rotor_speed_rad_s
        if f.mag_updated:
            expected = _rotate_inverse(truth.quaternion_wxyz, config.mag_field_ned_gauss)
            assert np.allclose(f.mag_frd_gauss, expected, atol=1e-12)
        if f.baro_updated:
            alt = HOME.alt_m - truth.position_ned_m[2]
            assert f.baro_altitude_m == pytest.approx(alt, abs=1e-6)
            assert f.baro_pressure_pa == pytest.approx(atmosphere.pressure_pa(alt), abs=1e-9)
        if f.gps is not None:
            n_gps += 1
            assert f.gps.time_us == f.time_us  # no latency
            ned = geodetic_to_ned(HOME, f.gps.lat_deg, f.gps.lon_deg, f.gps.alt_m)
            assert np.allclose(ned, truth.position_ned_m, atol=1e-6)
            assert f.gps.vel_ned_m_s == truth.velocity_ned_m_s
            assert f.gps.eph_m == 0.0 and f.gps.epv_m == 0.0
        if f.pose is not None:
            n_pose += 1
            assert f.pose.time_us == f.time_us
            assert f.pose.position_ned_m == truth.position_ned_m
            assert np.allclose(f.pose.quaternion_wxyz, truth.quaternion_wxyz, atol=1e-15)
    assert n_gps == (10 if name == "mocap_gps" else 20)
    assert n_pose == (200 if name == "mocap_gps" else 0)
    assert suite.gyro_bias_rad_s == (0.0, 0.0, 0.0) and suite.baro_error_pa == 0.0


# ----------------------------------------------------------------------------- statistics
@pytest.mark.slow
def test_imu_servo_esc_noise_statistics():
    config = preset("gps", gyro_bias_walk_rad_s2_rthz=0.0, accel_bias_walk_m_s3_rthz=0.0)
    rate = 250.0
    suite, truths, frames = _run(config, 80.0, rate, seed=3, moving=False)
    n = len(frames)
    truth = truths[0]
    gyro = np.array([f.gyro_frd_rad_s for f in frames]) - truth.angular_velocity_frd_rad_s
    accel = np.array([f.accel_frd_m_s2 for f in frames]) - truth.specific_force_imu_frd_m_s2
    servo = np.array([f.servo_position_m for f in frames]) - truth.mass_position_m
    esc = np.array([f.rotor_speed_rad_s for f in frames]) - truth.rotor_speed_rad_s
    for err, density, bias in (
        (gyro, config.gyro_noise_rad_s_rthz, suite.gyro_bias_rad_s),
        (accel, config.accel_noise_m_s2_rthz, suite.accel_bias_m_s2),
    ):
        sigma = density * math.sqrt(rate)
        # mean = the turn-on bias (within 5 standard errors), SD = density * sqrt(rate) (within 3 %)
        assert np.all(np.abs(err.mean(axis=0) - bias) < 5 * sigma / math.sqrt(n))
        assert np.allclose(err.std(axis=0), sigma, rtol=0.03)
    assert np.allclose(servo.std(axis=0), config.servo_noise_m, rtol=0.03)
    assert np.allclose(esc.std(axis=0), config.rotor_speed_noise_rad_s, rtol=0.03)
    assert np.all(np.abs(servo.mean(axis=0)) < 5 * config.servo_noise_m / math.sqrt(n))


@pytest.mark.slow
def test_turn_on_biases_follow_configured_spread():
    config = preset("gps")
    suites = [SensorSuite(config, home=HOME, seed=s) for s in range(600)]
    gyro = np.array([s.gyro_bias_rad_s for s in suites])
    accel = np.array([s.accel_bias_m_s2 for s in suites])
    baro = np.array([s.baro_error_pa for s in suites])
    # 1800 draws per sensor: the SD is within 7 % at about 4 sigma
    assert gyro.std() == pytest.approx(config.gyro_bias_std_rad_s, rel=0.07)
    assert accel.std() == pytest.approx(config.accel_bias_std_m_s2, rel=0.07)
    assert baro.std() == pytest.approx(config.baro_bias_std_pa, rel=0.12)
    assert abs(gyro.mean()) < 4 * config.gyro_bias_std_rad_s / math.sqrt(gyro.size)


@pytest.mark.slow
def test_bias_random_walk_grows_with_sqrt_time():
    config = preset("gps", accel_bias_walk_m_s3_rthz=0.01, gyro_bias_walk_rad_s2_rthz=0.001)
    duration, rate = 100.0, 2.0  # the sample period is the caller's: 2 Hz frames here
    drift_g, drift_a = [], []
    for seed in range(300):
        suite = SensorSuite(config, home=HOME, seed=seed)
        start_g, start_a = np.array(suite.gyro_bias_rad_s), np.array(suite.accel_bias_m_s2)
        for i in range(int(duration * rate) + 1):
            suite.sample(_truth(i / rate, moving=False))
        drift_g.append(np.array(suite.gyro_bias_rad_s) - start_g)
        drift_a.append(np.array(suite.accel_bias_m_s2) - start_a)
    # the first frame uses the nominal IMU period, the rest 0.5 s: variance walk^2 * t
    t = duration + 1.0 / config.imu_rate_hz
    assert np.std(drift_g) == pytest.approx(0.001 * math.sqrt(t), rel=0.06)
    assert np.std(drift_a) == pytest.approx(0.01 * math.sqrt(t), rel=0.06)


@pytest.mark.slow
def test_gnss_error_is_time_correlated_with_configured_spread():
    for name in ("gps", "rtk"):
        g = preset(name).gnss
        first, second = [], []
        for seed in range(400):
            suite = SensorSuite(preset(name), home=HOME, seed=seed)
            fixes = []
            for i in range(125):  # 0.5 s at 250 Hz, stationary
                f = suite.sample(_truth(i / 250.0, moving=False))
                if f.gps is not None:
                    fixes.append(np.array(geodetic_to_ned(HOME, f.gps.lat_deg, f.gps.lon_deg, f.gps.alt_m)))
            first.append(fixes[0] - _truth(0.0, False).position_ned_m)
            second.append(fixes[1] - _truth(0.0, False).position_ned_m)
        first, second = np.array(first), np.array(second)
        assert first[:, :2].std() == pytest.approx(g.position_std_h_m, rel=0.07)
        assert first[:, 2].std() == pytest.approx(g.position_std_v_m, rel=0.1)
        # consecutive fixes: correlation walk^2 exp(-dt/tau) / (walk^2 + white^2)
        phi = math.exp(-1.0 / g.rate_hz / g.walk_tau_s)
        expected = g.walk_h_m**2 * phi / g.position_std_h_m**2
        corr = np.corrcoef(first[:, 0], second[:, 0])[0, 1]
        assert corr == pytest.approx(expected, abs=0.06)
        assert corr > 0.25


def test_gnss_rate_latency_and_validity_time():
    quiet = GnssConfig(noise_h_m=0.0, noise_v_m=0.0, walk_h_m=0.0, walk_v_m=0.0, vel_noise_m_s=0.0)
    suite, truths, frames = _run(preset("gps", gnss=quiet), 10.0)
    by_time = {round(t.time_s * 1e6): t for t in truths}
    fixes = [(f.time_us, f.gps) for f in frames if f.gps is not None]
    assert len(fixes) == 50  # 5 Hz over 10 s; the ones sampled in the last 0.1 s are still in flight
    for delivered_us, fix in fixes:
        assert delivered_us - fix.time_us == 100_000
        assert fix.fix_type == 3 and fix.satellites_visible > 5
        truth = by_time[fix.time_us]  # the fix describes the truth at its time of validity
        ned = geodetic_to_ned(HOME, fix.lat_deg, fix.lon_deg, fix.alt_m)
        assert np.allclose(ned, truth.position_ned_m, atol=1e-6)
        assert fix.vel_ned_m_s == truth.velocity_ned_m_s
    periods = np.diff([fix.time_us for _, fix in fixes])
    assert np.all(periods == 200_000)
    rtk = [f.gps for f in _run(preset("rtk"), 5.0)[2] if f.gps is not None]
    assert len(rtk) == 49 and all(fix.fix_type == 6 for fix in rtk)


def test_pose_rate_latency_and_noise():
    config = preset("mocap")
    suite, truths, frames = _run(config, 20.0, seed=5)
    by_time = {round(t.time_s * 1e6): t for t in truths}
    poses = [(f.time_us, f.pose) for f in frames if f.pose is not None]
    assert all(f.gps is None for f in frames)
    assert len(poses) == 1999  # 100 Hz; the one sampled in the last frame is still in flight
    pos_err, att_err = [], []
    for delivered_us, pose in poses:
        latency = delivered_us - pose.time_us
        assert 7000 <= latency < 7000 + 4000  # 7 ms, quantised to the 4 ms frames
        truth = by_time[pose.time_us]
        pos_err.append(np.subtract(pose.position_ned_m, truth.position_ned_m))
        w, x, y, z = truth.quaternion_wxyz  # body-frame error: q_true^-1 * q_meas
        a, b, c, d = pose.quaternion_wxyz
        err = (w * b - x * a - y * d + z * c, w * c + x * d - y * a - z * b, w * d - x * c + y * b - z * a)
        att_err.append(2.0 * np.array(err))
        assert pose.position_std_m == config.pose.position_noise_m
    assert np.allclose(np.std(pos_err, axis=0), config.pose.position_noise_m, rtol=0.07)
    assert np.allclose(np.std(att_err, axis=0), config.pose.attitude_noise_rad, rtol=0.07)


def test_mag_and_baro_rates_and_noise():
    config = preset("gps", baro_drift_pa_rts=0.0)
    suite, truths, frames = _run(config, 40.0, seed=2)
    mag = [(t, f) for t, f in zip(truths, frames) if f.mag_updated]
    baro = [(t, f) for t, f in zip(truths, frames) if f.baro_updated]
    assert len(mag) == 4000 and len(baro) == 2000  # 100 Hz and 50 Hz
    mag_err = np.array([np.subtract(f.mag_frd_gauss, _rotate_inverse(t.quaternion_wxyz, config.mag_field_ned_gauss))
                        for t, f in mag])
    assert np.allclose(mag_err.std(axis=0), config.mag_noise_gauss, rtol=0.07)
    p_err = np.array([f.baro_pressure_pa - atmosphere.pressure_pa(HOME.alt_m - t.position_ned_m[2])
                      for t, f in baro])
    assert p_err.mean() == pytest.approx(suite.baro_error_pa, abs=5 * config.baro_noise_pa / math.sqrt(len(p_err)))
    assert p_err.std() == pytest.approx(config.baro_noise_pa, rel=0.07)
    for t, f in baro:
        assert f.baro_altitude_m == pytest.approx(atmosphere.altitude_from_pressure(f.baro_pressure_pa), abs=1e-9)
        assert f.temperature_c == pytest.approx(atmosphere.temperature_k(HOME.alt_m - t.position_ned_m[2]) - 273.15)
    # between samples the last values are held
    for prev, f in zip(frames, frames[1:]):
        if not f.baro_updated:
            assert f.baro_pressure_pa == prev.baro_pressure_pa
        if not f.mag_updated:
            assert f.mag_frd_gauss == prev.mag_frd_gauss


@pytest.mark.slow
def test_baro_drift_is_a_random_walk():
    config = preset("gps", baro_drift_pa_rts=2.0, baro_bias_std_pa=0.0)
    ends = []
    for seed in range(200):
        suite = SensorSuite(config, home=HOME, seed=seed)
        for i in range(401):  # 50 Hz frames for 8 s: every frame samples the barometer
            suite.sample(_truth(i / 50.0, moving=False))
        ends.append(suite.baro_error_pa)
    assert np.std(ends) == pytest.approx(2.0 * math.sqrt(8.0), rel=0.12)


# ----------------------------------------------------------------------------- determinism, bookkeeping
def test_same_seed_identical_different_seed_different():
    config = preset("mocap_gps")
    a = _run(config, 3.0, seed=11)[2]
    b = _run(config, 3.0, seed=11)[2]
    c = _run(config, 3.0, seed=12)[2]
    assert a == b
    assert all(x.accel_frd_m_s2 != y.accel_frd_m_s2 for x, y in zip(a, c))
    suite = SensorSuite(config, home=HOME, seed=11)
    first = [suite.sample(_truth(i / 250.0)) for i in range(100)]
    suite.reset()
    assert [suite.sample(_truth(i / 250.0)) for i in range(100)] == first == a[:100]


def test_describe_records_the_run():
    config = preset("rtk", mag_noise_gauss=0.004)
    suite = SensorSuite(config, home=HOME, seed=42)
    d = suite.describe()
    assert json.loads(json.dumps(d)) == d
    assert d["preset"] == "rtk" and d["seed"] == 42 and not d["perfect"]
    assert d["position_sources"] == ["rtk"]
    assert d["config"]["mag_noise_gauss"] == 0.004
    assert d["config"]["gnss"]["fix_type"] == 6 and d["config"]["pose"] is None
    assert d["config"]["gyro_noise_rad_s_rthz"] == config.gyro_noise_rad_s_rthz
    assert d["turn_on"]["gyro_bias_rad_s"] == list(suite.gyro_bias_rad_s)
    assert d["airframe"] == "reference" and d["home"]["alt_m"] == HOME.alt_m
    assert SensorSuite("mocap_gps").describe()["position_sources"] == ["gnss", "mocap"]


def test_rotor_speed_telemetry_never_negative():
    suite = SensorSuite(preset("gps", rotor_speed_noise_rad_s=5.0), home=HOME, seed=1)
    stopped = dataclasses.replace(_truth(0.0), rotor_speed_rad_s=(0.0, 0.0))
    speeds = [suite.sample(dataclasses.replace(stopped, time_s=i * 0.004)).rotor_speed_rad_s for i in range(500)]
    assert min(min(s) for s in speeds) == 0.0 and max(max(s) for s in speeds) > 0.0




# ----------------------------------------------------------------------------- accelerometer
def test_accelerometer_integrates_the_recoil_of_a_mass_step():
    """A first-order servo changes speed abruptly when its command steps: the frame recoils with a
    velocity step (the CoG does not move). The accelerometer's samples, integrated, give the IMU
    point's velocity change including that step; a point sample of the acceleration would miss it."""
    airframe = reference_airframe()
    plant = Plant(airframe, on_ground=False, position_ned_m=(0.0, 0.0, -10.0))
    suite = SensorSuite(preset("mocap", perfect=True), airframe, HOME)
    om = airframe.hover_rotor_speed_rad_s
    dt = 0.004
    truths, frames = [plant.truth], [suite.sample(plant.truth)]
    for k in range(30):  # a 5 cm step of the roll masses at the first frame, held
        truths.append(plant.step(ActuatorCommand((om, om), (0.0, 0.05)), dt))
        frames.append(suite.sample(truths[-1]))
    ups_rate = truths[1].mass_velocity_m_s[1]
    recoil = 2.0 * airframe.mass_ratio * ups_rate  # the frame's velocity step, m/s
    assert recoil > 0.01  # 2 mu x (slew-limited) mass speed: far above the accelerometer's resolution here
    # Over the first frame: the mean specific force is the frame's velocity change over dt.
    r = _rotate_inverse(truths[1].quaternion_wxyz, [0.0, 0.0, airframe.gravity_m_s2])
    dv_body = (np.array(frames[1].accel_frd_m_s2) + r) * dt
    dv_true = _rotate_inverse(truths[1].quaternion_wxyz,
                              np.subtract(truths[1].velocity_ned_m_s, truths[0].velocity_ned_m_s))
    assert np.allclose(dv_body, dv_true, atol=1e-6)
    assert dv_body[1] == pytest.approx(-recoil, rel=0.2)  # mostly the recoil (the rest: the mass decelerating)
    # The point sample at the end of the frame sees only the smooth part.
    point = (np.array(truths[1].specific_force_imu_frd_m_s2) + r) * dt
    assert abs(point[1] - dv_true[1]) > 0.5 * recoil
    # Integrated over the whole manoeuvre, the samples give the velocity change of the IMU point.
    g = np.array([0.0, 0.0, airframe.gravity_m_s2])
    integral = sum(_rotate_inverse(_conjugate(t.quaternion_wxyz), f.accel_frd_m_s2) + g
                   for t, f in zip(truths[1:], frames[1:])) * dt
    r_imu = np.array(airframe.imu_position_m)
    v_imu = [np.array(t.velocity_ned_m_s) + _rotate_inverse(_conjugate(t.quaternion_wxyz),
                                                            np.cross(t.angular_velocity_frd_rad_s, r_imu))
             for t in (truths[0], truths[-1])]
    assert np.allclose(integral, v_imu[1] - v_imu[0], atol=2e-4)
