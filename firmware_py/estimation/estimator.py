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

The arithmetic runs in :mod:`firmware_py.estimation.kernel` on one flat state buffer
(attitude, gyro bias, output and delayed states, biases): a frame without measurements is one
call; the measurements' common paths (attitude corrections, the history, the delayed
stepping, the fusions) are one call each. The kernel is compiled where the build had a C
compiler and is bit-identical to its interpreted form; this class keeps the validation,
scheduling, gating decisions, resets, counters and logging.
"""

from __future__ import annotations

import heapq
import logging
import math
from array import array
from collections import deque
from typing import Mapping

from firmware_py.estimation import kernel
from firmware_py.estimation.kalman import Cov3, Cov4
from firmware_py.estimation.kernel import ACC_PREV, B, BG, F_NED, GYRO_PREV, OFFSET, Q, RATE, XD, XO
from firmware_py.estimation.params import PARAMS
from firmware_py.estimation.quaternion import (
    quat_conjugate, quat_from_euler, quat_multiply, quat_rotate, quat_to_rotvec,
)
from firmware_py.estimation.state import EstimatorState
from firmware_py.interface.geodesy import Home, geodetic_to_ned
from firmware_py.interface.messages import GpsFix, PoseFix, SensorFrame, TruthState

__all__ = ["Estimator", "from_truth"]

log = logging.getLogger(__name__)

_MAG_LIMIT = 10.0  # gauss
_POS_LIMIT = 1.0e6  # m
_VEL_LIMIT = 300.0  # m/s
_ALT_MIN_M, _ALT_MAX_M = -2000.0, 50000.0
# Negated limits as constants (a range check then costs no negation per sample).
_MAG_MIN, _POS_MIN = -_MAG_LIMIT, -_POS_LIMIT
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
        self._k = kernel.pack_consts(self._g, self._lever)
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
        #: Latest innovation (m) of each position source, NaN until fused: GNSS north, east, down, external
        #: vision north, east, down, barometer down (the flight logger's estimator_innovations).
        self.innovations = array("d", (math.nan,) * 7)
        self._last_us: int | None = None
        self._start_us = 0
        self._last_imu_ok_us = 0
        # attitude, gyro bias, output position and velocity, NED acceleration bias, ... (kernel.STATE_FIELDS)
        self._s = s = kernel.initial_state(self._g)
        self._mode = 0
        self._slow = 0
        # attitude
        if ini is not None:
            w, x, y, z = ini.quaternion_wxyz
            n = 1.0 / math.sqrt(w * w + x * x + y * y + z * z)
            s[Q:Q + 4] = array("d", (w * n, x * n, y * n, z * n))
            s[BG:BG + 3] = array("d", ini.gyro_bias_rad_s)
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
        s[XD:XD + 6] = s[XO:XO + 6] = array("d", (pn, vn, pe, ve, pd, vd))
        view = memoryview(s)
        self._xd = view[XD:XD + 6]  # the delayed and output states and the NED acceleration bias, in the buffer
        self._xo = view[XO:XO + 6]
        self._b = view[B:B + 3]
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
            accel = frame.accel_frd_m_s2
            gyro = frame.gyro_frd_rad_s
        except AttributeError:
            return self._reject_frame(frame)
        if not (isinstance(t_us, int) and (last is None or t_us > last)):
            return self._reject_frame(frame)
        if last is None or not self._aligned:
            sample = kernel.imu_sample(accel, gyro)
            if sample is None:
                return self._reject_frame(frame)
            if last is None:
                return self._first_frame(frame, t_us, sample[:3], sample[3:])
            self._align(sample[:3], frame.mag_frd_gauss if frame.mag_updated else None, t_us)
        dt_us = t_us - last
        dt = dt_us * 1e-6
        # ---- attitude propagation, NED specific force, output prediction (one kernel call, which also
        # range-checks the samples); the step is buffered for the delayed filter
        step = kernel.step(self._k, self._s, dt, accel, gyro)
        if step is None:
            return self._reject_frame(frame)
        an, ae, ad, out = step
        self._last_us = t_us
        self._last_imu_ok_us = t_us
        if dt_us > _GAP_US:
            c["time_gaps"] += 1
        if self._pose_seen:
            self._hist.append((t_us, out[3], self._corr))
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
        changed = False  # whether the state changed after the prediction (then the output is computed again)
        if frame.mag_updated and mode != 2 and t_us - self._last_mag_try_us >= _MAG_MIN_INTERVAL_US:
            self._last_mag_try_us = t_us
            self._mag(frame.mag_frd_gauss, t_us)
            changed = True
        if frame.baro_updated:
            self._queue_baro(frame.baro_altitude_m, t_us)
        if frame.pose is not None:
            self._pose(frame.pose, t_us)
            changed = True
        if frame.gps is not None:
            self._queue_gps(frame.gps, t_us)
        # the delayed filter advances (in one go) when a measurement is due at the horizon
        meas = self._meas
        if (meas and meas[0][0] <= t_us - self._delay_us) or len(inputs) > _MAX_PENDING:
            self._run_delayed(t_us)
            changed = True
        if mode == 0:
            self._gravity_tilt(dt)
            changed = True

        try:
            m0, m1 = frame.servo_position_m
            if -1e3 < m0 < 1e3 and -1e3 < m1 < 1e3:
                self._mass = (m0, m1)
            r0, r1 = frame.rotor_speed_rad_s
            if -1e6 < r0 < 1e6 and -1e6 < r1 < 1e6:
                self._rotor = (r0, r1)
        except (TypeError, ValueError):
            pass
        return self._output(t_us, kernel.output_step(self._s) if changed else out)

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
        s = self._s
        s[GYRO_PREV:GYRO_PREV + 3] = array("d", gyro)
        if not self._aligned:
            self._align(acc, frame.mag_frd_gauss if frame.mag_updated else None, t_us)
        fn, fe, fd = quat_rotate(self._q, acc)
        s[F_NED:F_NED + 3] = array("d", (fn, fe, fd))
        s[ACC_PREV:ACC_PREV + 3] = array("d", (fn, fe, fd + self._g))
        if frame.baro_updated:
            self._queue_baro(frame.baro_altitude_m, t_us)
        if frame.pose is not None:
            self._pose(frame.pose, t_us)
        if frame.gps is not None:
            self._queue_gps(frame.gps, t_us)
        self._run_delayed(t_us)
        return self._output(t_us, kernel.output_step(s))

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
    @property
    def _q(self) -> tuple[float, float, float, float]:
        """The attitude (body to NED), from the state buffer."""
        s = self._s
        return s[Q], s[Q + 1], s[Q + 2], s[Q + 3]

    @_q.setter
    def _q(self, q: tuple) -> None:
        self._s[Q:Q + 4] = array("d", q)

    def _rotate_world(self, ex: float, ey: float, ez: float) -> None:
        """Apply a small world-frame rotation (rad) to the attitude and record it."""
        self._corr = kernel.rotate_step(self._s, ex, ey, ez, 0.0, 0.0, 0.0, 0.0, 0.0, *self._corr)

    def _rotate_world_with_bias(self, rx: float, ry: float, rz: float, k: float, ex: float, ey: float,
                                ez: float) -> None:
        """:meth:`_rotate_world` by ``r``, then the integral action: gyro bias -= k R^T e."""
        self._corr = kernel.rotate_step(self._s, rx, ry, rz, k, ex, ey, ez, 1.0, *self._corr)

    def _rotate_world_exact(self, err: tuple) -> None:
        angle = math.sqrt(err[0] ** 2 + err[1] ** 2 + err[2] ** 2)
        if angle < 1e-12:
            return
        s = math.sin(0.5 * angle) / angle
        dq = (math.cos(0.5 * angle), err[0] * s, err[1] * s, err[2] * s)
        self._q = _normalized(quat_multiply(dq, self._q))
        self._corr = _normalized(quat_multiply(dq, self._corr))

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
        last = self._last_mag_us
        dt = 0.0
        if last is not None:
            dt = (t_us - last) * 1e-6
            if dt > 0.5:
                dt = 0.5
        p = self.params
        r = kernel.mag_step(self._s, mx, my, mz, self._decl, self._mag_gate, 0.0 if last is None else 1.0, dt,
                            p["EKF_ATT_TAU_MAG"], p["EKF_GB_KI_MAG"], *self._corr)
        status = r[4]
        if status == 0.0:
            self.counters["mag_invalid"] += 1
            return
        if status == 1.0:
            err = r[5]
            self.counters["mag_gated"] += 1
            if t_us - self._last_mag_ok_us < self._rst_us:
                return
            log.warning("estimator: heading reset by %.1f deg to the magnetometer", math.degrees(err))
            self.counters["resets"] += 1
            self._rotate_world(0.0, 0.0, err)
            self._last_mag_ok_us = self._last_mag_us = t_us
            return
        self._last_mag_us = self._last_mag_ok_us = t_us
        if last is not None:
            self._corr = r[:4]

    def _tilt_from_bias(self, t_us: int) -> None:
        """Move the horizontal NED acceleration bias into the tilt (GNSS-aided levelling)."""
        last = self._last_tilt_us
        self._last_tilt_us = t_us
        s = self._s
        fd = s[F_NED + 2]
        if self._mode == 2 or last is None or fd > -2.0:
            return
        dt = (t_us - last) * 1e-6
        if dt > 0.5:
            dt = 0.5
        p = self.params
        k = dt / (p["EKF_TILT_TAU"] + dt)
        bn = s[B]
        be = s[B + 1]
        ex = be / fd  # b = f x theta with f = (0, 0, fd)
        ey = -bn / fd
        self._rotate_world_with_bias(k * ex, k * ey, 0.0, p["EKF_GB_KI_TILT"] * dt, ex, ey, 0.0)
        s[B] = bn - k * bn
        s[B + 1] = be - k * be
        mn, me = self._moved
        self._moved = (mn + k * bn, me + k * be)
        self._note_att_error(ex * ex + ey * ey, dt)

    def _gravity_tilt(self, dt: float) -> None:
        """Fallback levelling to the gravity vector, only while no position aiding exists."""
        s = self._s
        fn, fe, fd = s[F_NED:F_NED + 3]
        p = self.params
        wx, wy, wz = s[RATE:RATE + 3]
        if fd > -1.0 or wx * wx + wy * wy + wz * wz > 0.25:
            return
        if abs(math.sqrt(fn * fn + fe * fe + fd * fd) - self._g) > p["EKF_GRAV_GATE"]:
            return
        k = dt / p["EKF_GRAV_TAU"]
        ex = fe / fd
        ey = -fn / fd
        self._rotate_world_with_bias(k * ex, k * ey, 0.0, p["EKF_GB_KI_TILT"] * dt, ex, ey, 0.0)

    def _history_attitude(self, t_us: int) -> tuple | None:
        """The current best estimate of the attitude at an earlier instant (:func:`kernel.history_attitude`)."""
        return kernel.history_attitude(self._hist, t_us, self._corr)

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
        self._pose_attitude(w, x, y, z, t_m, t_us)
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

    def _pose_attitude(self, w: float, x: float, y: float, z: float, t_m: int, t_us: int) -> None:
        """Correct the attitude with a pose's (valid, not normalised) attitude of validity time ``t_m``."""
        if not self._att_by_pose:
            # the first pose: take its attitude outright
            n = 1.0 / math.sqrt(w * w + x * x + y * y + z * z)
            q_then = self._history_attitude(t_m)
            self._last_pose_try_us = t_m
            err = quat_to_rotvec(quat_multiply((w * n, x * n, y * n, z * n),
                                               quat_conjugate(q_then if q_then is not None else self._q)))
            self._rotate_world_exact(err)
            self._att_by_pose = self._aligned = True
            if self._align_us is None:
                self._align_us = t_us
            self._last_pose_att_us = t_m
            log.info("estimator: attitude aligned to the external pose")
            return
        last_ok = self._last_pose_att_us
        dt = 0.0 if last_ok is None else (t_m - last_ok) * 1e-6
        if dt < 0.0:
            dt = 0.0
        elif dt > 0.5:
            dt = 0.5
        p = self.params
        # the world-frame error q_pose * q_then^-1 (twice its vector part, q_then the estimate of t_m from
        # the history), gated, corrects attitude and gyro bias
        r = kernel.pose_step(self._s, self._hist, t_m, w, x, y, z, self._att_gate2, dt / (p["EKF_ATT_TAU_EV"] + dt),
                             p["EKF_GB_KI_EV"] * dt, self._corr, self._att_err2, dt)
        if r is None:
            self.counters["pose_stale"] += 1
            return
        self._last_pose_try_us = t_m
        if not r[4]:
            self.counters["pose_att_gated"] += 1
            if last_ok is not None and t_m - last_ok < self._rst_us:
                return
            e2 = r[5]
            log.warning("estimator: attitude reset to the external pose (error %.1f deg)", math.degrees(math.sqrt(e2)))
            self.counters["resets"] += 1
            n = 1.0 / math.sqrt(w * w + x * x + y * y + z * z)
            q_then = self._history_attitude(t_m)
            self._rotate_world_exact(quat_to_rotvec(quat_multiply((w * n, x * n, y * n, z * n),
                                                                  quat_conjugate(q_then))))
            self._last_pose_att_us = t_m
            return
        self._corr = r[:4]
        self._last_pose_att_us = t_m
        self._att_err2 = r[6]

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
        s = self._s
        while True:
            # the buffered steps up to the horizon or to the next measurement's step, in one call
            t1 = kernel.advance(s, inputs, horizon, meas[0][0] if meas else None, self._moved)
            if t1 is not None:
                self._td_us = t1
            if not (inputs and inputs[0][1] <= horizon and meas and meas[0][0] < inputs[0][1]):
                break
            # measurements inside the next step: fused at its start, with its input
            t0, t1, dt, an, ae, ad, moved = inputs[0]
            self._td_us = t0
            while meas and meas[0][0] < t1:
                t_m, _, kind, payload = heapq.heappop(meas)
                mn, me = self._moved
                self._fuse(kind, payload, t_m, t0, an - (mn - moved[0]), ae - (me - moved[1]), ad, t_us)
        t1 = self._td_us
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

    @property
    def _offset(self) -> float:
        """The barometer offset (m), from the state buffer."""
        return self._s[OFFSET]

    @_offset.setter
    def _offset(self, value: float) -> None:
        self._s[OFFSET] = value

    def _interval(self, cov: Cov3 | Cov4) -> float:
        """The covariance's propagation interval to the delayed state (s); its time moves there if later."""
        td = self._td_us
        d = (td - cov.time_us) * 1e-6
        if d > 0.0:
            cov.time_us = td
        return d

    def _shift(self, i: int, dp: float, dv: float) -> None:
        """Reset-type change of position/velocity (state index ``i``), delayed and output alike."""
        big_t = (self._last_us - self._td_us) * 1e-6
        self._xd[i] += dp
        self._xd[i + 1] += dv
        self._xo[i] += dp + dv * big_t
        self._xo[i + 1] += dv

    def _fuse_h_pos(self, zn: float, ze: float, sd: float, t_m: int, tau: float, an: float, ae: float,
                    source: str, vel: tuple | None) -> None:
        ph = self._ph
        r = kernel.h_pos_step(self._s, *ph.u, self._interval(ph), ph.q_acc, ph.q_bias, zn, ze, sd, tau, an, ae,
                              self._gate2[source], 1.0 if self._h_init else 0.0, (self._last_us - self._td_us) * 1e-6)
        ph.u = r[:6]
        k = 0 if source == "gps" else 3
        self.innovations[k] = r[7]
        self.innovations[k + 1] = r[8]
        if not r[6]:
            yn = r[7]
            ye = r[8]
            if not self._h_init:
                self._reset_h(yn, ye, sd, vel, tau)
                self._last_h_ok_us = t_m
                return
            self.counters[source + "_gated"] += 1
            if t_m - self._last_h_ok_us > self._rst_us:
                self._reset_h(yn, ye, sd, vel, tau)
                self._last_h_ok_us = t_m
            return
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
        ph = self._ph
        r = kernel.h_vel_step(self._s, *ph.u, zn, ze, self._gps_v_var, tau, an, ae, self._gate2["gps"],
                              (self._last_us - self._td_us) * 1e-6)
        ph.u = r[:6]
        if not r[6]:
            self.counters["gps_gated"] += 1
            return
        if self._last_aid_us is None or t_m > self._last_aid_us:
            self._last_aid_us = t_m

    def _fuse_v_pos(self, zd: float, sd: float, t_m: int, tau: float, ad: float, source: str,
                    vel: float | None) -> None:
        pv = self._pv
        r = kernel.v_pos_step(self._s, *pv.u, self._interval(pv), pv.q_acc, pv.q_bias, pv.q_offset, zd, sd, tau, ad,
                              self._gate2[source], 1.0 if self._v_init else 0.0, (self._last_us - self._td_us) * 1e-6)
        pv.u = r[:10]
        self.innovations[2 if source == "gps" else 5] = r[11]
        if r[10]:
            self._last_v_ok_us = t_m
            return
        y = r[11]
        if self._v_init:
            self.counters[source + "_gated"] += 1
            if t_m - self._last_v_ok_us <= self._rst_us:
                return
        # first fix, or rejected for EKF_RST_TOUT: reset to the measurement
        if self._v_init:
            self.counters["resets"] += 1
            log.warning("estimator: vertical position reset by %.2f m", y)
        xd = self._xd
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
        pv = self._pv
        r = kernel.v_vel_step(self._s, *pv.u, zd, self._gps_v_var, tau, ad, self._gate2["gps"],
                              (self._last_us - self._td_us) * 1e-6)
        pv.u = r[:10]
        if not r[10]:
            self.counters["gps_gated"] += 1

    def _fuse_baro(self, sample: tuple, t_m: int, tau: float, ad: float) -> None:
        alt, n = sample
        self._last_baro_alt = alt
        if not self._v_init:
            return
        pv = self._pv
        r = kernel.baro_step(self._s, *pv.u, self._interval(pv), pv.q_acc, pv.q_bias, pv.q_offset, alt,
                             self.home.alt_m, self._baro_var / n, tau, ad, self._baro_gate2,
                             1.0 if self._offset_set else 0.0, (self._last_us - self._td_us) * 1e-6)
        pv.u = r[:10]
        self.innovations[6] = r[11]
        if not self._offset_set:
            self._offset += r[11]
            pv.reset_state(3, self._baro_var + pv.variance(0))
            self._offset_set = True
            self._last_v_ok_us = max(self._last_v_ok_us, t_m)
            return
        if not r[10]:
            self.counters["baro_gated"] += 1
            return
        if t_m > self._last_v_ok_us:
            self._last_v_ok_us = t_m

    # ------------------------------------------------------------------ output
    def _output(self, t_us: int, out: tuple) -> EstimatorState:
        """The estimate, from ``out`` (:func:`kernel.output_step`'s result for the current state)."""
        finite, pos, vel, q, euler, rate, bg = out
        if not finite:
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
        self._state = state = EstimatorState(
            t_us, pos, vel, q, euler, rate, self._mass, self._rotor, bg, self._abias, self._std,
            self._converged and healthy, healthy,
        )
        return state

    def _refresh(self, t_us: int) -> None:
        """Slowly varying outputs: position SD, accel bias in FRD, convergence."""
        std = math.sqrt(max(self._ph.position_variance_at(t_us), 0.0))
        # a GNSS error is time-correlated: averaging fixes cannot take the error below their own accuracy
        self._std = std if std > self._gnss_floor else self._gnss_floor
        self._abias = kernel.accel_bias_step(self._s)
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



def _normalized(q: tuple) -> tuple[float, float, float, float]:
    n = 1.0 / math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    return (q[0] * n, q[1] * n, q[2] * n, q[3] * n)
