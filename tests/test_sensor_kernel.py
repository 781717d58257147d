"""The compiled sensor kernel: generated from the Python arithmetic, bit-identical to it and to the
sensor suite before the kernel (its per-frame code is kept below as the reference)."""

from __future__ import annotations

import dataclasses
import math
import os
import shutil
import sysconfig
from array import array
from collections import deque

import numpy as np
import pytest

from firmware_py.codegen import plain_slotted
from firmware_py.codegen.bindings import record_fields
from firmware_py.interface.airframe import reference_airframe
from firmware_py.interface.geodesy import Home, ned_to_geodetic
from firmware_py.interface.messages import ActuatorCommand, GpsFix, PoseFix, SensorFrame, TruthState
from sitl import atmosphere, sensor_kernel
from sitl.plant import Plant
from sitl.sensors import PRESETS, SensorSuite, preset

native = pytest.mark.skipif(sensor_kernel.NATIVE is None, reason="sitl._sensors_native is not built here")

_FRAME_DRAWS = 21
_FRAME_BLOCK_ROWS = 1024
_EVENT_BLOCK = 4096
_BARO_ALT_MIN_M = -4900.0
_BARO_ALT_MAX_M = 10900.0
REFERENCE_IMU_M, REFERENCE_GRAVITY = reference_airframe().imu_position_m, reference_airframe().gravity_m_s2


def imu_motion(truth: TruthState, imu_frd_m) -> tuple:
    """The IMU point's velocity (NED) and the attitude, as sitl.sensors computed it before the kernel (verbatim)."""
    rx, ry, rz = imu_frd_m
    wx, wy, wz = truth.angular_velocity_frd_rad_s
    cx, cy, cz = wy * rz - wz * ry, wz * rx - wx * rz, wx * ry - wy * rx
    qw, qx, qy, qz = truth.quaternion_wxyz
    tx, ty, tz = 2.0 * (qy * cz - qz * cy), 2.0 * (qz * cx - qx * cz), 2.0 * (qx * cy - qy * cx)
    vn, ve, vd = truth.velocity_ned_m_s
    return (vn + cx + qw * tx + (qy * tz - qz * ty), ve + cy + qw * ty + (qz * tx - qx * tz),
            vd + cz + qw * tz + (qx * ty - qy * tx), qw, qx, qy, qz)


def interval_specific_force(before, after, dt_s: float, gravity_m_s2: float) -> tuple:
    """The interval-mean specific force at the IMU, as sitl.sensors computed it before the kernel (verbatim)."""
    vn0, ve0, vd0, aw, ax, ay, az = before
    vn1, ve1, vd1, bw, bx, by, bz = after
    k = 1.0 / dt_s
    fn, fe, fd = (vn1 - vn0) * k, (ve1 - ve0) * k, (vd1 - vd0) * k - gravity_m_s2
    if aw * bw + ax * bx + ay * by + az * bz < 0.0:
        aw, ax, ay, az = -aw, -ax, -ay, -az
    qw, qx, qy, qz = aw + bw, ax + bx, ay + by, az + bz
    n = 1.0 / math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
    qw, qx, qy, qz = qw * n, -qx * n, -qy * n, -qz * n
    tx, ty, tz = 2.0 * (qy * fd - qz * fe), 2.0 * (qz * fn - qx * fd), 2.0 * (qx * fe - qy * fn)
    return (fn + qw * tx + (qy * tz - qz * ty), fe + qw * ty + (qz * tx - qx * tz),
            fd + qw * tz + (qx * ty - qy * tx))


class _ReferenceSuite:
    """SensorSuite's sampling as it was before sitl.sensor_kernel (pure Python, verbatim), with the
    accelerometer's input since made the interval mean (interval_specific_force above)."""

    def __init__(self, config, home: Home, seed: int) -> None:
        self.config, self.home, self.seed = config, home, seed
        self.reset()

    def reset(self) -> None:
        c = self.config
        k = 0.0 if c.perfect else 1.0
        children = np.random.SeedSequence(self.seed).spawn(3)
        init_rng, frame_rng, event_rng = (np.random.Generator(np.random.PCG64(s)) for s in children)
        self._frame_rng = frame_rng
        self._event_rng = event_rng
        self._rows: list[list[float]] = []
        self._row_i = _FRAME_BLOCK_ROWS
        self._events: list[float] = []
        self._event_i = 0

        turn_on = init_rng.standard_normal(16).tolist()
        self._gyro_bias = tuple(k * c.gyro_bias_std_rad_s * v for v in turn_on[0:3])
        self._accel_bias = tuple(k * c.accel_bias_std_m_s2 * v for v in turn_on[3:6])
        self._mag_bias = tuple(k * c.mag_bias_std_gauss * v for v in turn_on[6:9])
        self._baro_bias_pa = k * c.baro_bias_std_pa * turn_on[9]
        self._baro_drift_pa = 0.0
        self._turn_on = {
            "gyro_bias_rad_s": self._gyro_bias,
            "accel_bias_m_s2": self._accel_bias,
            "mag_bias_gauss": self._mag_bias,
            "baro_bias_pa": self._baro_bias_pa,
        }

        self._gyro_sigma_density = k * c.gyro_noise_rad_s_rthz
        self._accel_sigma_density = k * c.accel_noise_m_s2_rthz
        self._gyro_walk = k * c.gyro_bias_walk_rad_s2_rthz
        self._accel_walk = k * c.accel_bias_walk_m_s3_rthz
        self._servo_sigma = k * c.servo_noise_m
        self._rotor_sigma = k * c.rotor_speed_noise_rad_s
        self._mag_sigma = k * c.mag_noise_gauss
        self._baro_sigma = k * c.baro_noise_pa
        self._baro_walk = k * c.baro_drift_pa_rts
        self._dt_cached = -1.0
        self._scales = (0.0, 0.0, 0.0, 0.0)
        self._last_us: int | None = None
        self._nominal_dt = 1.0 / c.imu_rate_hz
        self._imu_before = None
        self._imu_before_s = 0.0

        self._mag_period_us = max(1, round(1e6 / c.mag_rate_hz))
        self._baro_period_us = max(1, round(1e6 / c.baro_rate_hz))
        self._mag_due_us = -1  # negative: due in the first frame
        self._baro_due_us = -1
        self._last_baro_us: int | None = None
        self._mag = (0.0, 0.0, 0.0)
        self._baro = (atmosphere.SEA_LEVEL_PRESSURE_PA, 0.0, 15.0)

        g = c.gnss
        if g is not None:
            self._gps_period_us = max(1, round(1e6 / g.rate_hz))
            self._gps_latency_us = 0 if c.perfect else round(g.latency_s * 1e6)
            walk = (g.walk_h_m, g.walk_h_m, g.walk_v_m)
            self._gps_walk_sigma = tuple(k * w for w in walk)
            self._gps_white_sigma = (k * g.noise_h_m, k * g.noise_h_m, k * g.noise_v_m)
            self._gps_vel_sigma = k * g.vel_noise_m_s
            self._gps_walk = [s * v for s, v in zip(self._gps_walk_sigma, turn_on[10:13])]
            self._gps_eph = k * g.position_std_h_m
            self._gps_epv = k * g.position_std_v_m
        self._gps_due_us = -1
        self._has_gnss = g is not None
        self._last_gps_us: int | None = None
        p = c.pose
        if p is not None:
            self._pose_period_us = max(1, round(1e6 / p.rate_hz))
            self._pose_latency_us = 0 if c.perfect else round(p.latency_s * 1e6)
            self._pose_pos_sigma = k * p.position_noise_m
            self._pose_att_sigma = k * p.attitude_noise_rad
        self._pose_due_us = -1
        self._has_pose = p is not None
        self._gps_queue: deque[tuple[int, GpsFix]] = deque()
        self._pose_queue: deque[tuple[int, PoseFix]] = deque()
        self.frames = 0

    # ------------------------------------------------------------------ random streams
    def _refill_rows(self) -> None:
        self._rows = self._frame_rng.standard_normal((_FRAME_BLOCK_ROWS, _FRAME_DRAWS)).tolist()
        self._row_i = 0

    def _normals(self, n: int) -> list[float]:
        i = self._event_i
        if i + n > len(self._events):
            self._events = self._event_rng.standard_normal(_EVENT_BLOCK).tolist()
            i = 0
        self._event_i = i + n
        return self._events[i : i + n]

    # ------------------------------------------------------------------ sampling
    def sample(self, truth: TruthState) -> SensorFrame:
        t_us = round(truth.time_s * 1e6)
        last = self._last_us
        dt = (t_us - last) * 1e-6 if last is not None else self._nominal_dt
        if dt <= 0.0:
            dt = self._nominal_dt
        if dt != self._dt_cached:
            rdt = math.sqrt(dt)
            self._scales = (
                self._gyro_sigma_density / rdt,
                self._gyro_walk * rdt,
                self._accel_sigma_density / rdt,
                self._accel_walk * rdt,
            )
            self._dt_cached = dt
        gs, gw, acs, aw = self._scales
        self._last_us = t_us

        i = self._row_i
        if i >= _FRAME_BLOCK_ROWS:
            self._refill_rows()
            i = 0
        row = self._rows[i]
        self._row_i = i + 1
        n0, n1, n2, n3, n4, n5, n6, n7, n8, n9, n10, n11, n12, n13, n14, n15, _, _, _, _, _ = row

        bgx, bgy, bgz = self._gyro_bias
        bgx += gw * n3
        bgy += gw * n4
        bgz += gw * n5
        self._gyro_bias = (bgx, bgy, bgz)
        bax, bay, baz = self._accel_bias
        bax += aw * n9
        bay += aw * n10
        baz += aw * n11
        self._accel_bias = (bax, bay, baz)
        wx, wy, wz = truth.angular_velocity_frd_rad_s
        fx, fy, fz = truth.specific_force_imu_frd_m_s2
        motion = imu_motion(truth, REFERENCE_IMU_M)
        if self._imu_before is not None and truth.time_s > self._imu_before_s:
            fx, fy, fz = interval_specific_force(self._imu_before, motion, truth.time_s - self._imu_before_s,
                                                 REFERENCE_GRAVITY)
        self._imu_before, self._imu_before_s = motion, truth.time_s
        gyro = (wx + bgx + gs * n0, wy + bgy + gs * n1, wz + bgz + gs * n2)
        accel = (fx + bax + acs * n6, fy + bay + acs * n7, fz + baz + acs * n8)
        chi, ups = truth.mass_position_m
        ss = self._servo_sigma
        servo = (chi + ss * n12, ups + ss * n13)
        o1, o2 = truth.rotor_speed_rad_s
        rs = self._rotor_sigma
        o1 += rs * n14
        o2 += rs * n15
        rotor = (o1 if o1 > 0.0 else 0.0, o2 if o2 > 0.0 else 0.0)

        mag_updated = t_us >= self._mag_due_us
        if mag_updated:
            self._sample_mag(truth, t_us, row)
        baro_updated = t_us >= self._baro_due_us
        if baro_updated:
            self._sample_baro(truth, t_us, row)

        gps = None
        if self._has_gnss:
            if t_us >= self._gps_due_us:
                self._sample_gps(truth, t_us)
            q = self._gps_queue
            while q and q[0][0] <= t_us:
                gps = q.popleft()[1]
        pose = None
        if self._has_pose:
            if t_us >= self._pose_due_us:
                self._sample_pose(truth, t_us)
            q = self._pose_queue
            while q and q[0][0] <= t_us:
                pose = q.popleft()[1]

        self.frames += 1
        pressure, altitude, temperature = self._baro
        return SensorFrame(
            t_us, accel, gyro, self._mag, pressure, altitude, temperature, servo, rotor,
            mag_updated, baro_updated, gps, pose,
        )

    @staticmethod
    def _next_due(due: int, now: int, period: int) -> int:
        if due < 0:
            return now + period
        due += period
        if due <= now:
            due += ((now - due) // period + 1) * period
        return due

    def _sample_mag(self, truth: TruthState, t_us: int, n: list[float]) -> None:
        self._mag_due_us = _ReferenceSuite._next_due(self._mag_due_us, t_us, self._mag_period_us)
        w, x, y, z = truth.quaternion_wxyz
        mn, me, md = self.config.mag_field_ned_gauss
        # R^T m: NED to body with the body->NED quaternion
        bx = (1 - 2 * (y * y + z * z)) * mn + 2 * (x * y + w * z) * me + 2 * (x * z - w * y) * md
        by = 2 * (x * y - w * z) * mn + (1 - 2 * (x * x + z * z)) * me + 2 * (y * z + w * x) * md
        bz = 2 * (x * z + w * y) * mn + 2 * (y * z - w * x) * me + (1 - 2 * (x * x + y * y)) * md
        s = self._mag_sigma
        b = self._mag_bias
        self._mag = (bx + b[0] + s * n[16], by + b[1] + s * n[17], bz + b[2] + s * n[18])

    def _sample_baro(self, truth: TruthState, t_us: int, n: list[float]) -> None:
        self._baro_due_us = _ReferenceSuite._next_due(self._baro_due_us, t_us, self._baro_period_us)
        if self._last_baro_us is not None:
            self._baro_drift_pa += self._baro_walk * math.sqrt((t_us - self._last_baro_us) * 1e-6) * n[20]
        self._last_baro_us = t_us
        alt = self.home.alt_m - truth.position_ned_m[2]
        if alt != alt:
            nan = float("nan")
            self._baro = (nan, nan, nan)
            return
        alt = min(max(alt, _BARO_ALT_MIN_M), _BARO_ALT_MAX_M)
        pressure = atmosphere.pressure_pa(alt) + self._baro_bias_pa + self._baro_drift_pa + self._baro_sigma * n[19]
        try:
            altitude = atmosphere.altitude_from_pressure(pressure)
        except ValueError:
            altitude = _BARO_ALT_MAX_M if pressure < atmosphere.pressure_pa(_BARO_ALT_MAX_M) else _BARO_ALT_MIN_M
        temperature = atmosphere.temperature_k(alt) - 273.15 + self.config.temperature_offset_c
        self._baro = (pressure, altitude, temperature)

    def _sample_gps(self, truth: TruthState, t_us: int) -> None:
        g = self.config.gnss
        self._gps_due_us = _ReferenceSuite._next_due(self._gps_due_us, t_us, self._gps_period_us)
        n = self._normals(9)
        if self._last_gps_us is not None:
            phi = math.exp(-(t_us - self._last_gps_us) * 1e-6 / g.walk_tau_s)
            drive = math.sqrt(max(0.0, 1.0 - phi * phi))
            walk = self._gps_walk
            for axis in range(3):
                walk[axis] = phi * walk[axis] + self._gps_walk_sigma[axis] * drive * n[axis]
        self._last_gps_us = t_us
        walk = self._gps_walk
        white = self._gps_white_sigma
        pn, pe, pd = truth.position_ned_m
        lat, lon, alt = ned_to_geodetic(
            self.home,
            pn + walk[0] + white[0] * n[3],
            pe + walk[1] + white[1] * n[4],
            pd + walk[2] + white[2] * n[5],
        )
        vn, ve, vd = truth.velocity_ned_m_s
        sv = self._gps_vel_sigma
        fix = GpsFix(
            t_us, lat, lon, alt, (vn + sv * n[6], ve + sv * n[7], vd + sv * n[8]),
            self._gps_eph, self._gps_epv, g.fix_type, g.satellites,
        )
        self._gps_queue.append((t_us + self._gps_latency_us, fix))

    def _sample_pose(self, truth: TruthState, t_us: int) -> None:
        self._pose_due_us = _ReferenceSuite._next_due(self._pose_due_us, t_us, self._pose_period_us)
        n = self._normals(6)
        sp = self._pose_pos_sigma
        sa = 0.5 * self._pose_att_sigma
        pn, pe, pd = truth.position_ned_m
        w, x, y, z = truth.quaternion_wxyz
        # q_meas = q * dq, dq the small body-frame rotation with components sa*2*n
        a, b, c = sa * n[3], sa * n[4], sa * n[5]
        d = 1.0 / math.sqrt(1.0 + a * a + b * b + c * c)
        a *= d
        b *= d
        c *= d
        qw = w * d - x * a - y * b - z * c
        qx = w * a + x * d + y * c - z * b
        qy = w * b - x * c + y * d + z * a
        qz = w * c + x * b - y * a + z * d
        fix = PoseFix(
            t_us, (pn + sp * n[0], pe + sp * n[1], pd + sp * n[2]), (qw, qx, qy, qz),
            sp, self._pose_att_sigma,
        )
        self._pose_queue.append((t_us + self._pose_latency_us, fix))


# ----------------------------------------------------------------------------- inputs
HOME = Home()


def _frame_intervals(n: int) -> list[float]:
    """Frame durations: 250 Hz, then 500 Hz, irregular 2-6 ms, and 100 Hz (changes of dt)."""
    out = []
    for k in range(n):
        phase = (k * 4) // n
        out.append((0.004, 0.002, (0.002, 0.004, 0.006, 0.003)[k % 4], 0.01)[phase])
    return out


@pytest.fixture(scope="module")
def truths() -> list[TruthState]:
    """A recorded flight of the plant: hovering with varied commands, at changing frame intervals."""
    plant = Plant(on_ground=False, position_ned_m=(1.0, -2.0, -10.0))
    om = plant.airframe.hover_rotor_speed_rad_s
    out = []
    for k, dt in enumerate(_frame_intervals(3000)):
        command = ActuatorCommand((om + 3.0 * math.sin(k / 7), om - 2.0 * math.cos(k / 11)),
                                  (0.004 * math.cos(k / 5), 0.003 * math.sin(k / 13)))
        out.append(plant.step(command, dt))
    # a repeated instant (dt = 0: the nominal period is used) and a truth with integer and list fields
    out.append(out[-1])
    out.append(dataclasses.replace(out[-1], time_s=out[-1].time_s + 0.004, rotor_speed_rad_s=[0, 0],
                                   mass_position_m=(0, 1e-3)))
    return out


def _run(make, truths) -> list[str]:
    suite = make()
    # repr distinguishes every double (and -0.0 from 0.0): equal reprs are bit-identical frames
    return [repr(suite.sample(t)) for t in truths]


def _kinds(frames: list[str]) -> tuple[int, int]:
    return sum("GpsFix(" in f for f in frames), sum("PoseFix(" in f for f in frames)


CONFIGS = [(name, perfect) for name in PRESETS for perfect in (False, True)] + [
    ("gps", {"mag_bias_std_gauss": 0.01, "temperature_offset_c": 3.0}),
]


def _config(name, extra):
    return preset(name, perfect=extra is True, **(extra if isinstance(extra, dict) else {}))


@pytest.fixture(params=["compiled", "interpreted"])
def path(request, monkeypatch):
    if request.param == "compiled":
        if sensor_kernel.NATIVE is None:
            pytest.skip("sitl._sensors_native is not built here")
        monkeypatch.setattr(sensor_kernel, "frame", sensor_kernel.NATIVE.frame)
        monkeypatch.setattr(sensor_kernel, "pose_sample", sensor_kernel.NATIVE.pose_sample)
    else:
        monkeypatch.setattr(sensor_kernel, "frame", sensor_kernel.frame_python)
        monkeypatch.setattr(sensor_kernel, "pose_sample", sensor_kernel.pose_python)
    return request.param


# ----------------------------------------------------------------------------- tests
@pytest.mark.parametrize("name, extra", CONFIGS)
def test_frames_are_bit_identical_to_the_suite_before_the_kernel(name, extra, truths, path):
    config = _config(name, extra)
    expected = _run(lambda: _ReferenceSuite(config, HOME, 9), truths)
    got = _run(lambda: SensorSuite(config, home=HOME, seed=9), truths)
    assert got == expected
    gps, pose = _kinds(got)
    assert (gps > 0) == (config.gnss is not None) and (pose > 0) == (config.pose is not None)


def test_biases_and_counters_follow_the_reference(truths, path):
    config = preset("mocap_gps", gyro_bias_walk_rad_s2_rthz=1e-3, accel_bias_walk_m_s3_rthz=1e-2)
    ref, suite = _ReferenceSuite(config, HOME, 4), SensorSuite(config, home=HOME, seed=4)
    for t in truths[:1500]:
        ref.sample(t)
        suite.sample(t)
    assert suite.gyro_bias_rad_s == ref._gyro_bias and suite.accel_bias_m_s2 == ref._accel_bias
    assert suite.baro_error_pa == ref._baro_bias_pa + ref._baro_drift_pa
    assert suite.gnss_walk_ned_m == tuple(ref._gps_walk)
    assert suite.frames == ref.frames == 1500
    suite.reset()
    assert suite.frames == 0


def _run_frames(make, truths) -> list[str]:
    """The frames of :func:`_run` (with their pose fixes) as text."""
    suite = make()
    return [repr(suite.sample(t)) for t in truths]


@native
def test_compiled_frames_equal_the_class_built_ones(truths):
    """frame() fills SensorFrame/PoseFix slots itself; calling the classes instead gives the same."""
    direct = _run_frames(lambda: SensorSuite(preset("mocap_gps"), home=HOME, seed=3), truths)
    try:
        assert sensor_kernel.NATIVE.bind(SensorFrame, False, PoseFix, False) == (False,) * 2
        called = _run_frames(lambda: SensorSuite(preset("mocap_gps"), home=HOME, seed=3), truths)
    finally:
        assert sensor_kernel.NATIVE.bind(SensorFrame, True, PoseFix, True) == (True,) * 2
    assert called == direct
    frame = SensorSuite(preset("mocap"), home=HOME, seed=3).sample(truths[0])
    assert type(frame) is SensorFrame and frame == SensorFrame(**{f.name: getattr(frame, f.name)
                                                                   for f in dataclasses.fields(SensorFrame)})


def test_sensor_frame_and_pose_fix_qualify_for_direct_construction():
    assert plain_slotted(SensorFrame, record_fields(SensorFrame))
    assert plain_slotted(PoseFix, record_fields(PoseFix))

    @dataclasses.dataclass(slots=True)
    class Checked:
        time_us: int

        def __post_init__(self):
            raise AssertionError

    assert not plain_slotted(Checked, ("time_us",))


def test_native_kernel_is_built_where_a_compiler_exists():
    compiler = (sysconfig.get_config_var("CC") or "cc").split()[0]
    if os.environ.get("MMC_NATIVE") == "0" or shutil.which(compiler) is None:
        pytest.skip("no C compiler, or MMC_NATIVE=0: the interpreted path is the one in use")
    assert sensor_kernel.NATIVE is not None, "a C compiler exists but sitl._sensors_native was not built or is stale"
    assert sensor_kernel.frame is sensor_kernel.NATIVE.frame


@pytest.mark.parametrize("frame, pose_sample", [(sensor_kernel.frame_python, sensor_kernel.pose_python)] + (
    [(sensor_kernel.NATIVE.frame, sensor_kernel.NATIVE.pose_sample)] if sensor_kernel.NATIVE is not None else []))
def test_bad_buffers_are_rejected(frame, pose_sample, truths):

    state = array("d", [0.0] * sensor_kernel.N_STATE)
    block = array("d", [0.0] * (4 * sensor_kernel.FRAME_DRAWS))
    baro = (101325.0, 0.0, 15.0)
    assert isinstance(frame(state, block, 3, truths[0], 0.004, 0, True, True, baro, None, None), SensorFrame)
    for bad_state, bad_block, row in ((array("d", [0.0] * 5), block, 0), (state, block, 4), (state, block, -1)):
        with pytest.raises(ValueError):
            frame(bad_state, bad_block, row, truths[0], 0.004, 0, False, False, baro, None, None)
    events = array("d", [0.0] * 8)
    assert isinstance(pose_sample(state, truths[0], events, 2, 0), PoseFix)
    with pytest.raises(ValueError):
        pose_sample(state, truths[0], events, 3, 0)
