"""The estimator's output: health, convergence and the EstimatorState of each frame.

The output state itself (attitude, position and velocity at the current time) is predicted
by the per-frame kernel and corrected by the fusions at the delayed horizon; this part of
:class:`~firmware_py.estimation.estimator.Estimator` judges it and hands it out:
``healthy`` is false while the IMU, position or height measurements are missing (or all
rejected) for longer than the timeouts, or pose attitudes keep being rejected; ``converged``
latches once aligned, initialised, settled and accurate; a frame that cannot be used returns
the previous estimate; a non-finite state (never seen) re-initialises the filter.

:class:`OutputPredictor` is a mixin of the estimator: it keeps its own state (made by
:meth:`~OutputPredictor._reset_output`) in the estimator's attributes and reads the others'.
"""

from __future__ import annotations

import logging
import math

from firmware_py.estimation import kernel
from firmware_py.estimation.state import EstimatorState

__all__ = ["OutputPredictor"]

log = logging.getLogger(__name__)

_SLOW_EVERY = 8  # frames between refreshes of the reported SD, accel bias and convergence


class OutputPredictor:
    """Health, convergence and output of :class:`~firmware_py.estimation.estimator.Estimator` (a mixin)."""

    def _reset_output(self, pos_var: float) -> None:
        """The output part of :meth:`reset`, ``pos_var`` the initial horizontal position variance."""
        self._slow = 0
        self._converged = False
        self._healthy = True
        self._std = math.sqrt(pos_var)
        self._abias = (0.0, 0.0, 0.0)
        self._mass = (0.0, 0.0)
        self._rotor = (0.0, 0.0)
        self._state: EstimatorState | None = None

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
