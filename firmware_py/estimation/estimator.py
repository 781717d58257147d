"""The state estimator: attitude filter plus per-axis position filters, with delay handling.

Design (docs/sensors-estimation.md has the measurements). :class:`Estimator` is assembled
from one module per job; this one holds the frame loop, the parameters and the state's
reset:

* :mod:`~firmware_py.estimation.attitude` -- **attitude aiding**: a multiplicative
  complementary (Mahony-type) filter at the current time, corrected by the external-pose
  quaternion, else the magnetometer heading plus GNSS-aided levelling, else the gravity
  vector.
* :mod:`~firmware_py.estimation.horizon` -- **the delayed position horizon**: per NED axis a
  linear Kalman filter on ``(p, v, b)`` (and the barometer offset vertically), run at now
  minus the largest measurement delay, measurements fused in time order at their time of
  validity and each correction carried forward exactly to the current time.
* :mod:`~firmware_py.estimation.output` -- **the output**: health, convergence and the
  :class:`~firmware_py.estimation.state.EstimatorState` of each frame.

Every input is range-checked (:mod:`~firmware_py.estimation.limits`): a non-finite or absurd
value rejects that sample only (counted in :attr:`Estimator.counters`).

The arithmetic runs in :mod:`firmware_py.estimation.kernel` on one flat state buffer
(attitude, gyro bias, output and delayed states, biases): a frame without measurements is one
call; the measurements' common paths (attitude corrections, the history, the delayed
stepping, the fusions) are one call each. The kernel is compiled where the build had a C
compiler and is bit-identical to its interpreted form; the estimator's modules keep the
validation, scheduling, gating decisions, resets, counters and logging.
"""

from __future__ import annotations

import logging
import math
from array import array
from typing import Mapping

from firmware_py.estimation import kernel
from firmware_py.estimation.attitude import MAG_MIN_INTERVAL_US, AttitudeAiding
from firmware_py.estimation.height import BARO, REFERENCE_NAMES, HeightChannel
from firmware_py.estimation.horizon import DelayedHorizon
from firmware_py.estimation.kalman import Cov3, Cov4
from firmware_py.estimation.kernel import ACC_PREV, F_NED, GYRO_PREV
from firmware_py.estimation.output import OutputPredictor
from firmware_py.estimation.params import PARAMS
from firmware_py.estimation.quaternion import quat_rotate
from firmware_py.estimation.state import EstimatorState
from firmware_py.interface.geodesy import Home
from firmware_py.interface.messages import SensorFrame, TruthState

__all__ = ["Estimator", "from_truth"]

log = logging.getLogger(__name__)

_GAP_US = 50_000  # an IMU interval longer than this is counted as a gap
_POSE_MODE_US = 500_000  # attitude is pose-aided while a pose attitude was fused this recently
_MAX_PENDING = 256  # IMU steps buffered before the delayed filter is advanced without a measurement
_MODE_NAMES = ("gravity", "velocity", "pose")

_COUNTERS = (
    "frames", "imu_rejected", "time_gaps", "gps_invalid", "gps_gated", "gps_stale", "pose_invalid", "pose_gated",
    "pose_att_gated", "pose_stale", "baro_invalid", "baro_gated", "mag_invalid", "mag_gated", "late",
    "resets", "nan_recoveries", "baro_faults",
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


class Estimator(AttitudeAiding, DelayedHorizon, HeightChannel, OutputPredictor):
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
        self._on_ground = False  # the land detector's verdict (set_on_ground), kept across resets
        self._ground_d: float | None = 0.0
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
        self._tout_us = p["EKF_POS_TOUT"] * us
        self._imu_tout_us = p["EKF_IMU_TOUT"] * us
        self._rst_us = p["EKF_RST_TOUT"] * us
        self._load_attitude_params(p)
        self._load_horizon_params(p)
        self._load_height_params(p)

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
        self._s = kernel.initial_state(self._g)
        self._mode = 0
        self._reset_attitude(ini)
        pos_var = self._reset_horizon(ini)
        self._reset_height()
        self._reset_output(pos_var)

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
            "height_reference": self.height_reference,
            "height_reference_requested": REFERENCE_NAMES[self._hgt_request],
            "height_offset_source": REFERENCE_NAMES[self._slot],
            "height_offset_m": self._offset,
            "baro_offset_m": self._pin[BARO] if self._ref == BARO else self._offset if self._slot == BARO else None,
            "baro_fault": self._baro_fault,
            "on_ground": self._on_ground,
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
        if frame.mag_updated and mode != 2 and t_us - self._last_mag_try_us >= MAG_MIN_INTERVAL_US:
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
    def _first_frame(self, frame: SensorFrame, t_us: int, acc: tuple, gyro: tuple) -> EstimatorState:
        self._last_us = self._start_us = self._last_imu_ok_us = self._td_us = t_us
        self._last_h_ok_us = self._last_v_ok_us = self._last_mag_ok_us = self._baro_ok_us = self._aid_ok_us = t_us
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

