"""The state estimator: attitude filter plus per-axis position filters, with delay handling.

Design (docs/sensors-estimation.md has the measurements):

* **Attitude** -- a multiplicative complementary (Mahony-type) filter at the current time.
  The bias-corrected gyro is integrated with the trapezoidal rate (second order); world-frame
  rotation errors correct the attitude through a proportional gain and the gyro bias through
  an integral gain. The errors come, by priority, from the external-pose quaternion; else from
  the magnetometer heading plus *GNSS-aided levelling* (below); else from the gravity vector
  (gated on ``| |f| - g |`` and the body rate: a fallback only). A delayed pose attitude is
  compared with the estimate of its own instant, taken from a short history and carried
  forward by the corrections made since (world-frame corrections compose on the left).
* **Position** -- per NED axis a linear Kalman filter on ``(p, v, b)``, ``b`` an acceleration
  bias in NED, with the barometer offset as a fourth vertical state. North and east share one
  covariance (same model, same measurement instants, jointly gated). The input is the
  rotated, lever-arm and gravity compensated specific force.
* **Tilt without a pose source** -- a thrust-along-body-z vehicle's accelerometer reads almost
  no horizontal specific force whatever its tilt, so in flight it says nothing about tilt by
  itself. A tilt error ``theta`` makes the rotated specific force wrong by ``f x theta``,
  which the horizontal filters estimate as the NED bias ``b``; that bias is moved into the
  attitude with time constant ``EKF_TILT_TAU`` (and into the gyro bias by ``EKF_GB_KI_TILT``).
  The tilt then converges to the accelerometer's own bias divided by g (unobservable
  without an attitude reference).
* **Latency** -- the position filter runs on a delayed horizon (the largest delay seen, at
  most ``EKF_DELAY_MAX``): IMU steps and measurements are buffered and fused in time order at
  their time of validity, an instant inside an IMU step exactly (the measurement row carries
  the sub-step time). The output at the current time is predicted with the IMU and each
  correction ``dx`` made at the horizon is carried forward exactly as ``F(T) dx`` (the error
  dynamics are linear and input independent). A fix's delay is ``frame.time_us -
  fix.time_us``; a fix stamped with its arrival time gets ``EKF_GPS_DELAY``/``EKF_EV_DELAY``.
* **Robustness** -- every input is range-checked: a non-finite or absurd value rejects that
  sample only (counted in :attr:`Estimator.counters`). Innovations are gated; a state whose
  measurements stay rejected for ``EKF_RST_TOUT`` is reset to them. ``healthy`` is false while
  the IMU, position or height measurements are missing (or all rejected) for longer than the
  timeouts, or pose attitudes keep being rejected.
"""

from __future__ import annotations

import heapq
import logging
import math
from collections import deque
from typing import Mapping

from firmware_py.estimation.kalman import Cov3, Cov4
from firmware_py.estimation.params import PARAMS
from firmware_py.estimation.quaternion import (
    quat_conjugate, quat_from_euler, quat_multiply, quat_rotate, quat_to_rotvec,
)
from firmware_py.estimation.state import EstimatorState
from sitl.geodesy import Home, geodetic_to_ned
from sitl.messages import GpsFix, PoseFix, SensorFrame, TruthState

__all__ = ["Estimator", "from_truth"]

log = logging.getLogger(__name__)

_ACC_LIMIT = 400.0  # m/s^2: beyond any IMU range, garbage
_GYRO_LIMIT = 70.0  # rad/s
_MAG_LIMIT = 10.0  # gauss
_POS_LIMIT = 1.0e6  # m
_VEL_LIMIT = 300.0  # m/s
_ALT_MIN_M, _ALT_MAX_M = -2000.0, 50000.0
# Negated limits as constants (a range check then costs no negation per sample).
_ACC_MIN, _GYRO_MIN, _MAG_MIN, _POS_MIN = -_ACC_LIMIT, -_GYRO_LIMIT, -_MAG_LIMIT, -_POS_LIMIT
_HISTORY = 512  # attitude history entries (2 s at 250 Hz)
_GAP_US = 50_000  # an IMU interval longer than this is counted as a gap
_POSE_MODE_US = 500_000  # attitude is pose-aided while a pose attitude was fused this recently
_MAG_MIN_INTERVAL_US = 19_000  # the heading needs no more than ~50 Hz of magnetometer samples
_AVG_SPAN_US = 50_000  # samples further apart than this are not averaged together
_SLOW_EVERY = 8  # frames between refreshes of the reported SD, accel bias and convergence
_MAX_PENDING = 256  # IMU steps buffered before the delayed filter is advanced without a measurement
_INIT_POS_VAR = 100.0
_INIT_VEL_SD = 2.0
_INIT_BIAS_SD = 0.3
_INIT_OFFSET_SD = 0.5
_TWO_PI = 2.0 * math.pi
_atan2, _asin = math.atan2, math.asin
_MODE_NAMES = ("gravity", "velocity", "pose")

_COUNTERS = (
    "frames", "imu_rejected", "time_gaps", "gps_invalid", "gps_gated", "gps_stale", "pose_invalid", "pose_gated",
    "pose_att_gated", "pose_stale", "baro_invalid", "baro_gated", "mag_invalid", "mag_gated", "late",
    "resets", "nan_recoveries",
)


def from_truth(truth: TruthState) -> EstimatorState:
    """The ground truth as an EstimatorState ("truth" mode, for debugging the controller)."""
    return EstimatorState(
        time_us=round(truth.time_s * 1e6),
        position_ned_m=tuple(truth.position_ned_m),
        velocity_ned_m_s=tuple(truth.velocity_ned_m_s),
        quaternion_wxyz=tuple(truth.quaternion_wxyz),
        euler_rad=tuple(truth.euler_rad),
        angular_velocity_frd_rad_s=tuple(truth.angular_velocity_frd_rad_s),
        mass_position_m=tuple(truth.mass_position_m),
        rotor_speed_rad_s=tuple(truth.rotor_speed_rad_s),
        position_std_m=0.0,
        converged=True,
        healthy=True,
    )


class Estimator:
    """Attitude, position and velocity estimator, updated once per IMU frame.

    Parameters
    ----------
    params : mapping, optional
        Parameter values by name (a :class:`~firmware_py.params.ParamStore` or a dict); names
        it lacks take their declared defaults. A ParamStore is subscribed to, so changes
        apply at once.
    home : Home, optional
        NED origin for the GNSS conversion; its altitude is the barometer's reference.
    initial : EstimatorState, optional
        Known initial state (attitude, position, velocity, gyro bias). Without it the
        attitude is aligned from the first accelerometer and magnetometer samples (assumed
        static) or from the first pose, and the position from the first fix.

    Attributes
    ----------
    counters : dict
        Frames, rejected/gated/stale samples per source, late fusions, resets.
    """

    def __init__(
        self,
        params: Mapping[str, float] | None = None,
        home: Home | None = None,
        initial: EstimatorState | None = None,
    ) -> None:
        self.home = home if home is not None else Home()
        self._initial = initial
        self._params_source = params
        self._ph: Cov3 | None = None
        self._pv: Cov4 | None = None
        self._load_params()
        subscribe = getattr(params, "subscribe", None)
        if callable(subscribe):
            subscribe(self._on_param)
        self.reset()

    # ------------------------------------------------------------------ parameters
    def _load_params(self) -> None:
        src = self._params_source
        p = {}
        for d in PARAMS:
            p[d.name] = d.validate(src[d.name]) if src is not None and d.name in src else d.default
        self.params = p
        us = 1e6
        self._g = p["EKF_GRAVITY"]
        self._lever = (p["EKF_IMU_POS_X"], p["EKF_IMU_POS_Y"], p["EKF_IMU_POS_Z"])
        self._has_lever = any(v != 0.0 for v in self._lever)
        self._q_acc = p["EKF_ACC_NOISE"] ** 2
        self._q_bias = p["EKF_ABIAS_NOISE"] ** 2
        self._q_offset = p["EKF_BARO_DRIFT"] ** 2
        self._decl = math.radians(p["EKF_MAG_DECL"])
        self._delay_max_us = round(p["EKF_DELAY_MAX"] * us)
        self._gps_delay_us = round(p["EKF_GPS_DELAY"] * us)
        self._ev_delay_us = round(p["EKF_EV_DELAY"] * us)
        self._tout_us = p["EKF_POS_TOUT"] * us
        self._imu_tout_us = p["EKF_IMU_TOUT"] * us
        self._rst_us = p["EKF_RST_TOUT"] * us
        self._gate2 = {"gps": p["EKF_GPS_GATE"] ** 2, "pose": p["EKF_EV_GATE"] ** 2}
        self._baro_gate2 = p["EKF_BARO_GATE"] ** 2
        self._att_gate2 = math.radians(p["EKF_EV_ATT_GATE"]) ** 2
        self._mag_gate = math.radians(p["EKF_MAG_GATE"])
        self._gps_v_var = p["EKF_GPS_V_NOISE"] ** 2
        self._baro_var = p["EKF_BARO_NOISE"] ** 2
        self._ev_avg = p["EKF_EV_AVG"]
        self._ev_p_min = p["EKF_EV_P_MIN"]
        self._baro_avg = p["EKF_BARO_AVG"]
        self._conv_att2 = math.radians(p["EKF_CONV_ATT"]) ** 2
        for cov in (self._ph, self._pv):
            if cov is not None:
                cov.set_noise(self._q_acc, self._q_bias, self._q_offset)

    def _on_param(self, name: str, value: float) -> None:
        if any(d.name == name for d in PARAMS):
            self._load_params()

    # ------------------------------------------------------------------ state
    def reset(self) -> None:
        """Forget everything: back to the state just after construction."""
        ini = self._initial
        self.counters = {name: 0 for name in _COUNTERS}
        self._last_us: int | None = None
        self._start_us = 0
        self._last_imu_ok_us = 0
        self._gyro_prev = (0.0, 0.0, 0.0)
        self._acc_prev = (0.0, 0.0, 0.0)
        self._f_ned = (0.0, 0.0, -self._g)
        self._rate = (0.0, 0.0, 0.0)
        self._mode = 0
        self._slow = 0
        # attitude
        if ini is not None:
            w, x, y, z = ini.quaternion_wxyz
            n = 1.0 / math.sqrt(w * w + x * x + y * y + z * z)
            self._q = (w * n, x * n, y * n, z * n)
            self._bg = tuple(ini.gyro_bias_rad_s)
        else:
            self._q = (1.0, 0.0, 0.0, 0.0)
            self._bg = (0.0, 0.0, 0.0)
        self._aligned = ini is not None
        self._align_us: int | None = None
        self._att_by_pose = False
        self._pose_seen = False
        self._corr = (1.0, 0.0, 0.0, 0.0)  # product of all world-frame corrections so far
        self._hist: deque[tuple[int, tuple, tuple]] = deque(maxlen=_HISTORY)
        self._last_pose_att_us: int | None = None  # validity time of the last fused pose attitude
        self._last_pose_try_us: int | None = None
        self._last_mag_us: int | None = None
        self._last_mag_try_us = -_MAG_MIN_INTERVAL_US
        self._last_mag_ok_us = 0
        self._last_tilt_us: int | None = None
        self._att_err2 = -1.0  # low-passed squared attitude innovation (negative: none yet)
        # position: delayed state, output state, shared biases and offset
        if ini is not None:
            pn, pe, pd = ini.position_ned_m
            vn, ve, vd = ini.velocity_ned_m_s
        else:
            pn = pe = pd = vn = ve = vd = 0.0
        self._xd = [pn, vn, pe, ve, pd, vd]
        self._xo = [pn, vn, pe, ve, pd, vd]
        self._b = [0.0, 0.0, 0.0]
        self._offset = 0.0
        self._offset_set = False
        self._td_us = 0
        pos_var = 0.25 if ini is not None else _INIT_POS_VAR
        vel_var = 0.25 if ini is not None else _INIT_VEL_SD**2
        self._ph = Cov3((pos_var, vel_var, _INIT_BIAS_SD**2))
        self._pv = Cov4((pos_var, vel_var, _INIT_BIAS_SD**2, _INIT_OFFSET_SD**2))
        self._ph.set_noise(self._q_acc, self._q_bias)
        self._pv.set_noise(self._q_acc, self._q_bias, self._q_offset)
        self._h_init = ini is not None
        self._v_init = ini is not None
        self._inputs: deque[tuple] = deque()
        self._moved = (0.0, 0.0)  # cumulative horizontal NED bias moved into the tilt
        self._meas: list[tuple] = []
        self._pose_acc: list | None = None
        self._baro_acc: list | None = None
        self._seq = 0
        self._delay_us = 0
        self._last_h_ok_us = 0  # validity time of the last accepted horizontal position
        self._last_v_ok_us = 0  # ... vertical position or barometer
        self._last_aid_us: int | None = None  # ... horizontal position or velocity (tilt aiding)
        self._last_baro_alt: float | None = None
        self._converged = False
        self._healthy = True
        self._std = math.sqrt(pos_var)
        self._gnss_floor = 0.0
        self._abias = (0.0, 0.0, 0.0)
        self._mass = (0.0, 0.0)
        self._rotor = (0.0, 0.0)
        self._state: EstimatorState | None = None

    # ------------------------------------------------------------------ public
    @property
    def state(self) -> EstimatorState | None:
        """The latest output (None before the first frame)."""
        return self._state

    def status(self) -> dict:
        """Diagnostics: counters, delay horizon, aiding mode, filter variances and biases."""
        return {
            "counters": dict(self.counters),
            "delay_horizon_s": self._delay_us * 1e-6,
            "attitude_aiding": _MODE_NAMES[self._mode],
            "aligned": self._aligned,
            "horizontal_initialised": self._h_init,
            "vertical_initialised": self._v_init,
            "position_var_ned_m2": (self._ph.variance(0), self._ph.variance(0), self._pv.variance(0)),
            "accel_bias_ned_m_s2": tuple(self._b),
            "baro_offset_m": self._offset,
            "attitude_innovation_rad": math.sqrt(self._att_err2) if self._att_err2 >= 0.0 else None,
            "converged": self._converged,
            "healthy": self._healthy,
        }

    def update(self, frame: SensorFrame) -> EstimatorState:
        """Fuse one IMU frame and whatever measurements it carries.

        Parameters
        ----------
        frame : SensorFrame

        Returns
        -------
        EstimatorState
            The estimate at ``frame.time_us``. A frame whose IMU sample is invalid or whose
            time is not after the previous one is counted and skipped: the previous
            estimate is returned (with ``healthy`` updated).
        """
        c = self.counters
        c["frames"] += 1
        last = self._last_us
        try:
            t_us = frame.time_us
            ax, ay, az = frame.accel_frd_m_s2
            gx, gy, gz = frame.gyro_frd_rad_s
            ok = (
                _ACC_MIN < ax < _ACC_LIMIT and _ACC_MIN < ay < _ACC_LIMIT and _ACC_MIN < az < _ACC_LIMIT
                and _GYRO_MIN < gx < _GYRO_LIMIT and _GYRO_MIN < gy < _GYRO_LIMIT and _GYRO_MIN < gz < _GYRO_LIMIT
                and isinstance(t_us, int) and (last is None or t_us > last)
            )
        except (TypeError, ValueError, AttributeError):
            ok = False
        if not ok:
            return self._reject_frame(frame)
        if last is None:
            return self._first_frame(frame, t_us, (ax, ay, az), (gx, gy, gz))
        self._last_us = t_us
        self._last_imu_ok_us = t_us
        if not self._aligned:
            self._align((ax, ay, az), frame.mag_frd_gauss if frame.mag_updated else None, t_us)
        dt_us = t_us - last
        if dt_us > _GAP_US:
            c["time_gaps"] += 1
        dt = dt_us * 1e-6

        # ---- attitude propagation with the trapezoidal body rate
        bgx, bgy, bgz = self._bg
        wx = gx - bgx
        wy = gy - bgy
        wz = gz - bgz
        px, py, pz = self._gyro_prev
        self._gyro_prev = (gx, gy, gz)
        k = 0.25 * dt
        hx = (wx + px - bgx) * k  # half the rotation vector of the step
        hy = (wy + py - bgy) * k
        hz = (wz + pz - bgz) * k
        h2 = hx * hx + hy * hy + hz * hz
        dw = 1.0 - 0.5 * h2
        ds = 1.0 - h2 / 6.0
        hx *= ds
        hy *= ds
        hz *= ds
        qw, qx, qy, qz = self._q
        qw, qx, qy, qz = (
            qw * dw - qx * hx - qy * hy - qz * hz,
            qw * hx + qx * dw + qy * hz - qz * hy,
            qw * hy - qx * hz + qy * dw + qz * hx,
            qw * hz + qx * hy - qy * hx + qz * dw,
        )
        n = 1.5 - 0.5 * (qw * qw + qx * qx + qy * qy + qz * qz)
        qw *= n
        qx *= n
        qy *= n
        qz *= n
        self._q = q = (qw, qx, qy, qz)
        self._rate = (wx, wy, wz)
        if self._pose_seen:
            self._hist.append((t_us, q, self._corr))

        # ---- specific force of the frame centre, in NED
        if self._has_lever:
            rx, ry, rz = self._lever
            wr = wx * rx + wy * ry + wz * rz
            w2 = wx * wx + wy * wy + wz * wz
            ax -= wx * wr - rx * w2
            ay -= wy * wr - ry * w2
            az -= wz * wr - rz * w2
        xx = qx * qx
        yy = qy * qy
        zz = qz * qz
        xy = qx * qy
        xz = qx * qz
        yz = qy * qz
        wxq = qw * qx
        wyq = qw * qy
        wzq = qw * qz
        fn = (1.0 - 2.0 * (yy + zz)) * ax + 2.0 * (xy - wzq) * ay + 2.0 * (xz + wyq) * az
        fe = 2.0 * (xy + wzq) * ax + (1.0 - 2.0 * (xx + zz)) * ay + 2.0 * (yz - wxq) * az
        fd = 2.0 * (xz - wyq) * ax + 2.0 * (yz + wxq) * ay + (1.0 - 2.0 * (xx + yy)) * az
        self._f_ned = (fn, fe, fd)
        an0, ae0, ad0 = self._acc_prev
        ad = fd + self._g
        self._acc_prev = (fn, fe, ad)
        an = 0.5 * (fn + an0)
        ae = 0.5 * (fe + ae0)
        ad = 0.5 * (ad + ad0)

        # ---- output prediction; the step is buffered for the delayed filter
        pn, vn, pe, ve, pd, vd = self._xo
        bn, be, bd = self._b
        un = an - bn
        ue = ae - be
        ud = ad - bd
        h = 0.5 * dt
        self._xo = [
            pn + (vn + h * un) * dt, vn + un * dt,
            pe + (ve + h * ue) * dt, ve + ue * dt,
            pd + (vd + h * ud) * dt, vd + ud * dt,
        ]
        inputs = self._inputs
        inputs.append((last, t_us, dt, an, ae, ad, self._moved))

        # ---- aiding mode, then the measurements this frame carries
        lp = self._last_pose_att_us
        la = self._last_aid_us
        if lp is not None and t_us - lp <= _POSE_MODE_US:
            mode = 2
        elif la is not None and t_us - la <= self._tout_us:
            mode = 1
        else:
            mode = 0
        self._mode = mode
        if frame.mag_updated and mode != 2 and t_us - self._last_mag_try_us >= _MAG_MIN_INTERVAL_US:
            self._last_mag_try_us = t_us
            self._mag(frame.mag_frd_gauss, t_us)
        if frame.baro_updated:
            self._queue_baro(frame.baro_altitude_m, t_us)
        if frame.pose is not None:
            self._pose(frame.pose, t_us)
        if frame.gps is not None:
            self._queue_gps(frame.gps, t_us)
        # the delayed filter advances (in one go) when a measurement is due at the horizon
        meas = self._meas
        if (meas and meas[0][0] <= t_us - self._delay_us) or len(inputs) > _MAX_PENDING:
            self._run_delayed(t_us)
        if mode == 0:
            self._gravity_tilt(dt)

        try:
            m0, m1 = frame.servo_position_m
            if -1e3 < m0 < 1e3 and -1e3 < m1 < 1e3:
                self._mass = (m0, m1)
            r0, r1 = frame.rotor_speed_rad_s
            if -1e6 < r0 < 1e6 and -1e6 < r1 < 1e6:
                self._rotor = (r0, r1)
        except (TypeError, ValueError):
            pass
        return self._output(t_us)

    # ------------------------------------------------------------------ frame helpers
    def _reject_frame(self, frame: object) -> EstimatorState:
        self.counters["imu_rejected"] += 1
        t_us = getattr(frame, "time_us", None)
        if not isinstance(t_us, int):
            t_us = None
        if t_us is not None and self._last_us is not None and t_us - self._last_imu_ok_us > self._imu_tout_us:
            if self._healthy:
                log.warning("estimator: no valid IMU sample for %.3f s", (t_us - self._last_imu_ok_us) * 1e-6)
            self._healthy = False
        s = self._state
        if s is None:
            self._state = s = self._empty_state(t_us if t_us is not None else 0)
        if s.healthy != self._healthy or (s.converged and not self._healthy):
            self._state = s = EstimatorState(
                s.time_us, s.position_ned_m, s.velocity_ned_m_s, s.quaternion_wxyz, s.euler_rad,
                s.angular_velocity_frd_rad_s, s.mass_position_m, s.rotor_speed_rad_s, s.gyro_bias_rad_s,
                s.accel_bias_m_s2, s.position_std_m, self._converged and self._healthy, self._healthy,
            )
        return s

    @staticmethod
    def _empty_state(t_us: int) -> EstimatorState:
        z = (0.0, 0.0, 0.0)
        return EstimatorState(t_us, z, z, (1.0, 0.0, 0.0, 0.0), z, z, (0.0, 0.0), (0.0, 0.0),
                              position_std_m=math.inf, converged=False, healthy=False)

    def _first_frame(self, frame: SensorFrame, t_us: int, acc: tuple, gyro: tuple) -> EstimatorState:
        self._last_us = self._start_us = self._last_imu_ok_us = self._td_us = t_us
        self._last_h_ok_us = self._last_v_ok_us = self._last_mag_ok_us = t_us
        self._ph.time_us = self._pv.time_us = t_us
        self._gyro_prev = gyro
        if not self._aligned:
            self._align(acc, frame.mag_frd_gauss if frame.mag_updated else None, t_us)
        q = self._q
        fn, fe, fd = quat_rotate(q, acc)
        self._f_ned = (fn, fe, fd)
        self._acc_prev = (fn, fe, fd + self._g)
        if frame.baro_updated:
            self._queue_baro(frame.baro_altitude_m, t_us)
        if frame.pose is not None:
            self._pose(frame.pose, t_us)
        if frame.gps is not None:
            self._queue_gps(frame.gps, t_us)
        self._run_delayed(t_us)
        return self._output(t_us)

    def _align(self, acc: tuple, mag: object, t_us: int) -> None:
        ax, ay, az = acc
        if ax * ax + ay * ay + az * az < 1.0:
            return
        roll = math.atan2(-ay, -az)
        pitch = math.atan2(ax, math.hypot(ay, az))
        yaw = 0.0
        if _ok3(mag, _MAG_LIMIT):
            mn, me, _ = quat_rotate(quat_from_euler(roll, pitch, 0.0), mag)
            if mn * mn + me * me > 1e-6:
                yaw = self._decl - math.atan2(me, mn)
        self._q = quat_from_euler(roll, pitch, yaw)
        self._aligned = True
        self._align_us = t_us
        log.info("estimator: aligned from accelerometer and magnetometer (roll %.2f, pitch %.2f, yaw %.2f deg)",
                 math.degrees(roll), math.degrees(pitch), math.degrees(yaw))

    # ------------------------------------------------------------------ attitude aiding
    def _rotate_world(self, ex: float, ey: float, ez: float) -> None:
        """Apply a small world-frame rotation (rad) to the attitude and record it."""
        hx = 0.5 * ex
        hy = 0.5 * ey
        hz = 0.5 * ez
        qw, qx, qy, qz = self._q
        w = qw - hx * qx - hy * qy - hz * qz
        x = qx + hx * qw + hy * qz - hz * qy
        y = qy - hx * qz + hy * qw + hz * qx
        z = qz + hx * qy - hy * qx + hz * qw
        n = 1.0 / math.sqrt(w * w + x * x + y * y + z * z)
        self._q = (w * n, x * n, y * n, z * n)
        qw, qx, qy, qz = self._corr
        w = qw - hx * qx - hy * qy - hz * qz
        x = qx + hx * qw + hy * qz - hz * qy
        y = qy - hx * qz + hy * qw + hz * qx
        z = qz + hx * qy - hy * qx + hz * qw
        n = 1.5 - 0.5 * (w * w + x * x + y * y + z * z)  # first-order renormalisation (the step is small)
        self._corr = (w * n, x * n, y * n, z * n)

    def _rotate_world_exact(self, err: tuple) -> None:
        angle = math.sqrt(err[0] ** 2 + err[1] ** 2 + err[2] ** 2)
        if angle < 1e-12:
            return
        s = math.sin(0.5 * angle) / angle
        dq = (math.cos(0.5 * angle), err[0] * s, err[1] * s, err[2] * s)
        self._q = _normalized(quat_multiply(dq, self._q))
        self._corr = _normalized(quat_multiply(dq, self._corr))

    def _bias_from_world(self, k: float, ex: float, ey: float, ez: float) -> None:
        """Integral action: gyro bias -= k R^T e."""
        w, x, y, z = self._q
        gx, gy, gz = self._bg
        self._bg = (
            gx - k * ((1.0 - 2.0 * (y * y + z * z)) * ex + 2.0 * (x * y + w * z) * ey + 2.0 * (x * z - w * y) * ez),
            gy - k * (2.0 * (x * y - w * z) * ex + (1.0 - 2.0 * (x * x + z * z)) * ey + 2.0 * (y * z + w * x) * ez),
            gz - k * (2.0 * (x * z + w * y) * ex + 2.0 * (y * z - w * x) * ey + (1.0 - 2.0 * (x * x + y * y)) * ez),
        )

    def _note_att_error(self, e2: float, dt: float) -> None:
        """Low-pass (1 s) the squared attitude innovation, for the convergence check."""
        if self._att_err2 < 0.0:
            self._att_err2 = e2
        else:
            self._att_err2 += dt / (1.0 + dt) * (e2 - self._att_err2)

    def _mag(self, mag: object, t_us: int) -> None:
        """Magnetometer heading correction (the horizontal field only, so the tilt is untouched)."""
        try:
            mx, my, mz = mag
            ok = _MAG_MIN < mx < _MAG_LIMIT and _MAG_MIN < my < _MAG_LIMIT and _MAG_MIN < mz < _MAG_LIMIT
        except (TypeError, ValueError):
            ok = False
        if not ok:
            self.counters["mag_invalid"] += 1
            return
        if not self._aligned:
            return
        qw, qx, qy, qz = self._q
        mn = (1.0 - 2.0 * (qy * qy + qz * qz)) * mx + 2.0 * (qx * qy - qw * qz) * my + 2.0 * (qx * qz + qw * qy) * mz
        me = 2.0 * (qx * qy + qw * qz) * mx + (1.0 - 2.0 * (qx * qx + qz * qz)) * my + 2.0 * (qy * qz - qw * qx) * mz
        if mn * mn + me * me < 1e-6:
            self.counters["mag_invalid"] += 1
            return
        err = self._decl - math.atan2(me, mn)
        if err > math.pi:
            err -= _TWO_PI
        elif err < -math.pi:
            err += _TWO_PI
        if err > self._mag_gate or err < -self._mag_gate:
            self.counters["mag_gated"] += 1
            if t_us - self._last_mag_ok_us < self._rst_us:
                return
            log.warning("estimator: heading reset by %.1f deg to the magnetometer", math.degrees(err))
            self.counters["resets"] += 1
            self._rotate_world(0.0, 0.0, err)
            self._last_mag_ok_us = self._last_mag_us = t_us
            return
        last = self._last_mag_us
        self._last_mag_us = self._last_mag_ok_us = t_us
        if last is None:
            return
        dt = (t_us - last) * 1e-6
        if dt > 0.5:
            dt = 0.5
        p = self.params
        self._rotate_world(0.0, 0.0, err * dt / (p["EKF_ATT_TAU_MAG"] + dt))
        # gyro bias -= ki dt R^T (0, 0, err): the third row of R
        k = p["EKF_GB_KI_MAG"] * dt * err
        gx, gy, gz = self._bg
        self._bg = (gx - k * 2.0 * (qx * qz - qw * qy), gy - k * 2.0 * (qy * qz + qw * qx),
                    gz - k * (1.0 - 2.0 * (qx * qx + qy * qy)))

    def _tilt_from_bias(self, t_us: int) -> None:
        """Move the horizontal NED acceleration bias into the tilt (GNSS-aided levelling)."""
        last = self._last_tilt_us
        self._last_tilt_us = t_us
        fd = self._f_ned[2]
        if self._mode == 2 or last is None or fd > -2.0:
            return
        dt = (t_us - last) * 1e-6
        if dt > 0.5:
            dt = 0.5
        p = self.params
        k = dt / (p["EKF_TILT_TAU"] + dt)
        bn, be, bd = self._b
        ex = be / fd  # b = f x theta with f = (0, 0, fd)
        ey = -bn / fd
        self._rotate_world(k * ex, k * ey, 0.0)
        self._bias_from_world(p["EKF_GB_KI_TILT"] * dt, ex, ey, 0.0)
        self._b = [bn - k * bn, be - k * be, bd]
        mn, me = self._moved
        self._moved = (mn + k * bn, me + k * be)
        self._note_att_error(ex * ex + ey * ey, dt)

    def _gravity_tilt(self, dt: float) -> None:
        """Fallback levelling to the gravity vector, only while no position aiding exists."""
        fn, fe, fd = self._f_ned
        p = self.params
        wx, wy, wz = self._rate
        if fd > -1.0 or wx * wx + wy * wy + wz * wz > 0.25:
            return
        if abs(math.sqrt(fn * fn + fe * fe + fd * fd) - self._g) > p["EKF_GRAV_GATE"]:
            return
        k = dt / p["EKF_GRAV_TAU"]
        ex = fe / fd
        ey = -fn / fd
        self._rotate_world(k * ex, k * ey, 0.0)
        self._bias_from_world(p["EKF_GB_KI_TILT"] * dt, ex, ey, 0.0)

    def _history_attitude(self, t_us: int) -> tuple | None:
        """The current best estimate of the attitude at an earlier instant.

        The history holds each frame's attitude with the product ``C`` of the world-frame
        corrections made up to then; corrections made since apply as ``C_now C_then^-1``.
        """
        hist = self._hist
        if not hist or t_us < hist[0][0]:
            return None
        i = len(hist) - 1
        while i > 0 and hist[i][0] > t_us:
            i -= 1
        t0, q0, c0 = hist[i]
        if t0 < t_us and i + 1 < len(hist):
            t1, q1, c1 = hist[i + 1]
            if c1 is not c0:
                q1 = _left_correct(c0, c1, q1)
            s = (t_us - t0) / (t1 - t0)
            aw, ax, ay, az = q0
            bw, bx, by, bz = q1
            if aw * bw + ax * bx + ay * by + az * bz < 0.0:
                bw, bx, by, bz = -bw, -bx, -by, -bz
            q0 = _normalized((aw + s * (bw - aw), ax + s * (bx - ax), ay + s * (by - ay), az + s * (bz - az)))
        corr = self._corr
        return q0 if c0 is corr else _left_correct(corr, c0, q0)

    def _pose(self, pose: PoseFix, t_us: int) -> None:
        c = self.counters
        self._pose_seen = True
        try:
            pn, pe, pd = pose.position_ned_m
            w, x, y, z = pose.quaternion_wxyz
            n2 = w * w + x * x + y * y + z * z
            sd = pose.position_std_m
            ok = (
                _POS_MIN < pn < _POS_LIMIT and _POS_MIN < pe < _POS_LIMIT and _POS_MIN < pd < _POS_LIMIT
                and 0.25 < n2 < 4.0 and -2.0 < w < 2.0 and -2.0 < x < 2.0 and -2.0 < y < 2.0 and -2.0 < z < 2.0
            )
            stamp = pose.time_us
        except (TypeError, ValueError, AttributeError):
            ok = False
        if not ok:
            c["pose_invalid"] += 1
            return
        t_m = self._validity(stamp, t_us, self._ev_delay_us)
        if t_m is None:
            c["pose_stale"] += 1
            return
        n = 1.0 / math.sqrt(n2)
        self._pose_attitude((w * n, x * n, y * n, z * n), t_m, t_us)
        if not (isinstance(sd, (int, float)) and 0.0 <= sd < 1e3):
            sd = 0.0
        floor = self._ev_p_min
        if floor > sd:
            sd = floor
        acc = self._pose_acc
        if acc is not None and t_m - acc[0] > _AVG_SPAN_US:
            self._flush_pose()
            acc = None
        if acc is None:
            self._pose_acc = acc = [t_m, t_m, 1, pn, pe, pd, sd]
        else:
            acc[1] += t_m
            acc[2] += 1
            acc[3] += pn
            acc[4] += pe
            acc[5] += pd
            if sd > acc[6]:
                acc[6] = sd
        if acc[2] >= self._ev_avg:
            self._flush_pose()

    def _flush_pose(self) -> None:
        """Queue the average of the accumulated pose positions (one fusion per EKF_EV_AVG fixes)."""
        _, t_sum, n, sn, se, sd_sum, sd = self._pose_acc
        self._pose_acc = None
        self._push(round(t_sum / n), "pose", (sn / n, se / n, sd_sum / n, sd / math.sqrt(n)))

    def _pose_attitude(self, qm: tuple, t_m: int, t_us: int) -> None:
        q_then = self._history_attitude(t_m)
        if q_then is None and self._att_by_pose:
            self.counters["pose_stale"] += 1
            return
        self._last_pose_try_us = t_m
        if not self._att_by_pose:
            # the first pose: take its attitude outright
            err = quat_to_rotvec(quat_multiply(qm, quat_conjugate(q_then if q_then is not None else self._q)))
            self._rotate_world_exact(err)
            self._att_by_pose = self._aligned = True
            if self._align_us is None:
                self._align_us = t_us
            self._last_pose_att_us = t_m
            log.info("estimator: attitude aligned to the external pose")
            return
        # world-frame error qm * q_then^-1; twice its vector part is the rotation vector to O(angle^3)
        aw, ax, ay, az = qm
        bw, bx, by, bz = q_then
        dw = aw * bw + ax * bx + ay * by + az * bz
        sign = 2.0 if dw >= 0.0 else -2.0
        ex = sign * (-aw * bx + ax * bw - ay * bz + az * by)
        ey = sign * (-aw * by + ax * bz + ay * bw - az * bx)
        ez = sign * (-aw * bz - ax * by + ay * bx + az * bw)
        e2 = ex * ex + ey * ey + ez * ez
        last_ok = self._last_pose_att_us
        if e2 > self._att_gate2:
            self.counters["pose_att_gated"] += 1
            if last_ok is not None and t_m - last_ok < self._rst_us:
                return
            log.warning("estimator: attitude reset to the external pose (error %.1f deg)", math.degrees(math.sqrt(e2)))
            self.counters["resets"] += 1
            self._rotate_world_exact(quat_to_rotvec(quat_multiply(qm, quat_conjugate(q_then))))
            self._last_pose_att_us = t_m
            return
        dt = 0.0 if last_ok is None else min(max((t_m - last_ok) * 1e-6, 0.0), 0.5)
        self._last_pose_att_us = t_m
        p = self.params
        k = dt / (p["EKF_ATT_TAU_EV"] + dt)
        self._rotate_world(k * ex, k * ey, k * ez)
        self._bias_from_world(p["EKF_GB_KI_EV"] * dt, ex, ey, ez)
        self._note_att_error(e2, dt)

    # ------------------------------------------------------------------ position measurements
    def _validity(self, stamp: object, t_us: int, default_delay_us: int) -> int | None:
        """Time of validity of a fix: its stamp if earlier than the frame, else the default delay."""
        if not isinstance(stamp, int) or stamp >= t_us:
            stamp = t_us - default_delay_us
        delay = t_us - stamp
        if delay > self._delay_max_us:
            return None
        if delay > self._delay_us:
            self._delay_us = delay
        return stamp

    def _push(self, t_m: int, kind: str, payload: tuple) -> None:
        self._seq += 1
        heapq.heappush(self._meas, (t_m, self._seq, kind, payload))

    def _queue_gps(self, fix: GpsFix, t_us: int) -> None:
        c = self.counters
        try:
            ok = (
                -90.0 <= fix.lat_deg <= 90.0 and -180.0 <= fix.lon_deg <= 180.0
                and _ALT_MIN_M < fix.alt_m < _ALT_MAX_M and _ok3(fix.vel_ned_m_s, _VEL_LIMIT) and fix.fix_type >= 3
            )
            if ok:
                n, e, d = geodetic_to_ned(self.home, fix.lat_deg, fix.lon_deg, fix.alt_m)
                ok = _POS_MIN < n < _POS_LIMIT and _POS_MIN < e < _POS_LIMIT
                eph = fix.eph_m if 0.0 <= fix.eph_m < 1e4 else 1e4
                epv = fix.epv_m if 0.0 <= fix.epv_m < 1e4 else 1e4
                stamp = fix.time_us
        except (TypeError, ValueError, AttributeError):
            ok = False
        if not ok:
            c["gps_invalid"] += 1
            return
        if self._mode == 2 and not self.params["EKF_GPS_WITH_EV"]:
            return
        t_m = self._validity(stamp, t_us, self._gps_delay_us)
        if t_m is None:
            c["gps_stale"] += 1
            return
        floor = self.params["EKF_GPS_P_MIN"]
        vn, ve, vd = fix.vel_ned_m_s
        self._push(t_m, "gps", (n, e, d, vn, ve, vd, max(eph, floor), max(epv, floor)))

    def _queue_baro(self, alt: object, t_us: int) -> None:
        """Queue barometer samples, EKF_BARO_AVG at a time averaged into one fusion."""
        if not (isinstance(alt, float) and _ALT_MIN_M < alt < _ALT_MAX_M):
            self.counters["baro_invalid"] += 1
            return
        acc = self._baro_acc
        if acc is not None and t_us - acc[0] > _AVG_SPAN_US:
            self._flush_baro()
            acc = None
        if acc is None:
            self._baro_acc = acc = [t_us, t_us, 1, alt]
        else:
            acc[1] += t_us
            acc[2] += 1
            acc[3] += alt
        if acc[2] >= self._baro_avg:
            self._flush_baro()

    def _flush_baro(self) -> None:
        _, t_sum, n, alt_sum = self._baro_acc
        self._baro_acc = None
        self._seq += 1
        heapq.heappush(self._meas, (round(t_sum / n), self._seq, "baro", (alt_sum / n, n)))

    def _run_delayed(self, t_us: int) -> None:
        """Advance the delayed filter to the fusion horizon, fusing measurements in time order."""
        horizon = t_us - self._delay_us
        inputs = self._inputs
        meas = self._meas
        popleft = inputs.popleft
        xd = self._xd
        pn, vn, pe, ve, pd, vd = xd
        bn, be, bd = self._b
        moved_now = self._moved
        t1 = self._td_us
        while inputs and inputs[0][1] <= horizon:
            t0, t1, dt, an, ae, ad, moved = popleft()
            if meas and meas[0][0] < t1:
                xd[:] = (pn, vn, pe, ve, pd, vd)
                self._td_us = t0
                while meas and meas[0][0] < t1:
                    t_m, _, kind, payload = heapq.heappop(meas)
                    mn, me = self._moved
                    self._fuse(kind, payload, t_m, t0, an - (mn - moved[0]), ae - (me - moved[1]), ad, t_us)
                pn, vn, pe, ve, pd, vd = xd
                bn, be, bd = self._b
                moved_now = self._moved
            if moved is not moved_now:
                # a step computed before a tilt correction carries the error that correction's bias change removed
                an -= moved_now[0] - moved[0]
                ae -= moved_now[1] - moved[1]
            un = an - bn
            ue = ae - be
            ud = ad - bd
            h = 0.5 * dt
            pn += (vn + h * un) * dt
            vn += un * dt
            pe += (ve + h * ue) * dt
            ve += ue * dt
            pd += (vd + h * ud) * dt
            vd += ud * dt
        xd[:] = (pn, vn, pe, ve, pd, vd)
        self._td_us = t1
        while meas and meas[0][0] <= t1:
            t_m, _, kind, payload = heapq.heappop(meas)
            self._fuse(kind, payload, t_m, t1, 0.0, 0.0, 0.0, t_us)

    def _fuse(self, kind: str, payload: object, t_m: int, t0: int, an: float, ae: float, ad: float,
              t_us: int) -> None:
        tau = (t_m - t0) * 1e-6
        if tau < 0.0:
            if tau < -0.002:
                self.counters["late"] += 1
            an = ae = ad = 0.0
        if kind == "baro":
            self._fuse_baro(payload, t_m, tau, ad)
            return
        if kind == "gps":
            n, e, d, vn, ve, vd, sd_h, sd_v = payload
            self._fuse_h_pos(n, e, sd_h, t_m, tau, an, ae, "gps", (vn, ve))
            self._fuse_v_pos(d, sd_v, t_m, tau, ad, "gps", vd)
            self._fuse_h_vel(vn, ve, t_m, tau, an, ae)
            self._fuse_v_vel(vd, tau, ad)
        else:
            n, e, d, sd = payload
            self._fuse_h_pos(n, e, sd, t_m, tau, an, ae, "pose", None)
            self._fuse_v_pos(d, sd, t_m, tau, ad, "pose", None)
        self._tilt_from_bias(t_us)

    def _correct_h(self, k: tuple, yn: float, ye: float) -> None:
        """Add ``k y`` to the north/east delayed states and ``F(T) k y`` to the outputs."""
        k0, k1, k2 = k
        big_t = (self._last_us - self._td_us) * 1e-6
        c1 = k1 + k2 * -big_t
        c0 = k0 + k1 * big_t - 0.5 * k2 * big_t * big_t
        xd = self._xd
        xo = self._xo
        b = self._b
        xd[0] += k0 * yn
        xd[1] += k1 * yn
        xd[2] += k0 * ye
        xd[3] += k1 * ye
        b[0] += k2 * yn
        b[1] += k2 * ye
        xo[0] += c0 * yn
        xo[1] += c1 * yn
        xo[2] += c0 * ye
        xo[3] += c1 * ye

    def _correct_v(self, k: tuple, y: float) -> None:
        """Vertical counterpart of :meth:`_correct_h` (with the barometer offset)."""
        k0, k1, k2, k3 = k
        big_t = (self._last_us - self._td_us) * 1e-6
        self._xd[4] += k0 * y
        self._xd[5] += k1 * y
        self._b[2] += k2 * y
        self._offset += k3 * y
        self._xo[4] += (k0 + k1 * big_t - 0.5 * k2 * big_t * big_t) * y
        self._xo[5] += (k1 - k2 * big_t) * y

    def _shift(self, i: int, dp: float, dv: float) -> None:
        """Reset-type change of position/velocity (state index ``i``), delayed and output alike."""
        big_t = (self._last_us - self._td_us) * 1e-6
        self._xd[i] += dp
        self._xd[i + 1] += dv
        self._xo[i] += dp + dv * big_t
        self._xo[i + 1] += dv

    def _fuse_h_pos(self, zn: float, ze: float, sd: float, t_m: int, tau: float, an: float, ae: float,
                    source: str, vel: tuple | None) -> None:
        xd = self._xd
        b = self._b
        h2 = 0.5 * tau * tau
        yn = zn - (xd[0] + xd[1] * tau + h2 * (an - b[0]))
        ye = ze - (xd[2] + xd[3] * tau + h2 * (ae - b[1]))
        ph = self._ph
        ph.propagate_to(self._td_us)
        phv, s = ph.gain(1.0, tau, -h2, sd * sd)
        y2 = yn * yn + ye * ye
        if not self._h_init:
            self._reset_h(yn, ye, sd, vel, tau)
            self._last_h_ok_us = t_m
            return
        if y2 > self._gate2[source] * s:
            self.counters[source + "_gated"] += 1
            if t_m - self._last_h_ok_us > self._rst_us:
                self._reset_h(yn, ye, sd, vel, tau)
                self._last_h_ok_us = t_m
            return
        self._correct_h(ph.apply(phv, s), yn, ye)
        self._last_h_ok_us = t_m
        self._gnss_floor = sd if source == "gps" else 0.0
        if self._last_aid_us is None or t_m > self._last_aid_us:
            self._last_aid_us = t_m

    def _reset_h(self, yn: float, ye: float, sd: float, vel: tuple | None, tau: float) -> None:
        if self._h_init:
            self.counters["resets"] += 1
            log.warning("estimator: horizontal position reset by (%.2f, %.2f) m", yn, ye)
        ph = self._ph
        dvn = dve = 0.0
        if vel is not None:
            dvn = vel[0] - self._xd[1]
            dve = vel[1] - self._xd[3]
            ph.reset_state(1, self._gps_v_var)
        elif not self._h_init:
            ph.reset_state(1, _INIT_VEL_SD**2)
        ph.reset_state(0, sd * sd)
        self._shift(0, yn - dvn * tau, dvn)
        self._shift(2, ye - dve * tau, dve)
        self._h_init = True

    def _fuse_h_vel(self, zn: float, ze: float, t_m: int, tau: float, an: float, ae: float) -> None:
        xd = self._xd
        b = self._b
        yn = zn - (xd[1] + tau * (an - b[0]))
        ye = ze - (xd[3] + tau * (ae - b[1]))
        ph = self._ph
        phv, s = ph.gain(0.0, 1.0, -tau, self._gps_v_var)
        if yn * yn + ye * ye > self._gate2["gps"] * s:
            self.counters["gps_gated"] += 1
            return
        self._correct_h(ph.apply(phv, s), yn, ye)
        if self._last_aid_us is None or t_m > self._last_aid_us:
            self._last_aid_us = t_m

    def _fuse_v_pos(self, zd: float, sd: float, t_m: int, tau: float, ad: float, source: str,
                    vel: float | None) -> None:
        xd = self._xd
        h2 = 0.5 * tau * tau
        y = zd - (xd[4] + xd[5] * tau + h2 * (ad - self._b[2]))
        pv = self._pv
        pv.propagate_to(self._td_us)
        phv, s = pv.gain(1.0, tau, -h2, 0.0, sd * sd)
        if self._v_init and y * y > self._gate2[source] * s:
            self.counters[source + "_gated"] += 1
            if t_m - self._last_v_ok_us <= self._rst_us:
                return
        elif self._v_init:
            self._correct_v(pv.apply(phv, s), y)
            self._last_v_ok_us = t_m
            return
        # first fix, or rejected for EKF_RST_TOUT: reset to the measurement
        if self._v_init:
            self.counters["resets"] += 1
            log.warning("estimator: vertical position reset by %.2f m", y)
        dv = 0.0
        if vel is not None:
            dv = vel - xd[5]
            pv.reset_state(1, self._gps_v_var)
        elif not self._v_init:
            pv.reset_state(1, _INIT_VEL_SD**2)
        pv.reset_state(0, sd * sd)
        self._shift(4, y - dv * tau, dv)
        self._v_init = True
        self._last_v_ok_us = t_m
        if self._last_baro_alt is not None:
            self._offset = self._last_baro_alt - (self.home.alt_m - xd[4])
            pv.reset_state(3, self._baro_var + sd * sd)
            self._offset_set = True

    def _fuse_v_vel(self, zd: float, tau: float, ad: float) -> None:
        y = zd - (self._xd[5] + tau * (ad - self._b[2]))
        pv = self._pv
        phv, s = pv.gain(0.0, 1.0, -tau, 0.0, self._gps_v_var)
        if y * y > self._gate2["gps"] * s:
            self.counters["gps_gated"] += 1
            return
        self._correct_v(pv.apply(phv, s), y)

    def _fuse_baro(self, sample: tuple, t_m: int, tau: float, ad: float) -> None:
        alt, n = sample
        self._last_baro_alt = alt
        if not self._v_init:
            return
        xd = self._xd
        h2 = 0.5 * tau * tau
        pd = xd[4] + xd[5] * tau + h2 * (ad - self._b[2])
        y = alt - (self.home.alt_m - pd + self._offset)
        pv = self._pv
        pv.propagate_to(self._td_us)
        if not self._offset_set:
            self._offset += y
            pv.reset_state(3, self._baro_var + pv.variance(0))
            self._offset_set = True
            self._last_v_ok_us = max(self._last_v_ok_us, t_m)
            return
        phv, s = pv.gain(-1.0, -tau, h2, 1.0, self._baro_var / n)
        if y * y > self._baro_gate2 * s:
            self.counters["baro_gated"] += 1
            return
        self._correct_v(pv.apply(phv, s), y)
        if t_m > self._last_v_ok_us:
            self._last_v_ok_us = t_m

    # ------------------------------------------------------------------ output
    def _output(self, t_us: int) -> EstimatorState:
        pn, vn, pe, ve, pd, vd = self._xo
        q = self._q
        qw, qx, qy, qz = q
        bx, by, bz = self._bg
        if (pn + vn + pe + ve + pd + vd + qw + qx + qy + qz + bx + by + bz) * 0.0 != 0.0:
            return self._recover_nan(t_us)
        tout = self._tout_us
        healthy = t_us - self._last_h_ok_us <= tout and t_us - self._last_v_ok_us <= tout
        if healthy and self._att_by_pose:
            try_us = self._last_pose_try_us
            if t_us - try_us <= tout and t_us - self._last_pose_att_us > tout:
                healthy = False  # poses arrive but their attitudes are rejected
        if healthy != self._healthy:
            if healthy:
                log.info("estimator: healthy again")
            else:
                log.warning("estimator: unhealthy: position, height or attitude measurements missing or rejected")
            self._healthy = healthy
        self._slow += 1
        if self._slow >= _SLOW_EVERY:
            self._slow = 0
            self._refresh(t_us)
        s = 2.0 * (qw * qy - qz * qx)
        euler = (
            _atan2(2.0 * (qw * qx + qy * qz), 1.0 - 2.0 * (qx * qx + qy * qy)),
            _asin(1.0 if s > 1.0 else (-1.0 if s < -1.0 else s)),
            _atan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz)),
        )
        self._state = state = EstimatorState(
            t_us, (pn, pe, pd), (vn, ve, vd), q, euler, self._rate, self._mass, self._rotor,
            self._bg, self._abias, self._std, self._converged and healthy, healthy,
        )
        return state

    def _refresh(self, t_us: int) -> None:
        """Slowly varying outputs: position SD, accel bias in FRD, convergence."""
        std = math.sqrt(max(self._ph.position_variance_at(t_us), 0.0))
        # a GNSS error is time-correlated: averaging fixes cannot take the error below their own accuracy
        self._std = std if std > self._gnss_floor else self._gnss_floor
        w, x, y, z = self._q
        self._abias = quat_rotate((w, -x, -y, -z), self._b)
        if self._converged or not (self._healthy and self._aligned and self._h_init and self._v_init):
            return
        p = self.params
        align = self._align_us if self._align_us is not None else self._start_us
        if (
            t_us - align >= p["EKF_CONV_TIME"] * 1e6
            and self._std < p["EKF_CONV_POS"]
            and 0.0 <= self._att_err2 < self._conv_att2
        ):
            self._converged = True
            log.info("estimator: converged (position SD %.3f m)", self._std)

    def _recover_nan(self, t_us: int) -> EstimatorState:
        log.error("estimator: non-finite state, re-initialising")
        counters = self.counters
        counters["nan_recoveries"] += 1
        self.reset()
        self.counters = counters
        self._healthy = False
        self._state = self._empty_state(t_us)
        return self._state


def _ok3(v: object, limit: float) -> bool:
    try:
        x, y, z = v
        return -limit < x < limit and -limit < y < limit and -limit < z < limit
    except (TypeError, ValueError):
        return False



def _left_correct(c_new: tuple, c_old: tuple, q: tuple) -> tuple[float, float, float, float]:
    """``c_new * c_old^-1 * q``: an attitude carried forward by the corrections made since ``c_old``."""
    aw, ax, ay, az = c_new
    bw, bx, by, bz = c_old  # conjugated below
    dw = aw * bw + ax * bx + ay * by + az * bz
    dx = -aw * bx + ax * bw - ay * bz + az * by
    dy = -aw * by + ax * bz + ay * bw - az * bx
    dz = -aw * bz - ax * by + ay * bx + az * bw
    qw, qx, qy, qz = q
    return (
        dw * qw - dx * qx - dy * qy - dz * qz,
        dw * qx + dx * qw + dy * qz - dz * qy,
        dw * qy - dx * qz + dy * qw + dz * qx,
        dw * qz + dx * qy - dy * qx + dz * qw,
    )


def _normalized(q: tuple) -> tuple[float, float, float, float]:
    n = 1.0 / math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    return (q[0] * n, q[1] * n, q[2] * n, q[3] * n)
