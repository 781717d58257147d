"""Attitude aiding of the estimator: alignment, heading, levelling, external-pose attitude.

The attitude (body to NED) is propagated with the gyro by the per-frame kernel; this part of
:class:`~firmware_py.estimation.estimator.Estimator` corrects it. The errors come, by
priority, from the external-pose quaternion; else from the magnetometer heading plus
*GNSS-aided levelling*; else from the gravity vector (a fallback, gated on ``| |f| - g |``
and the body rate). Each world-frame error ``e`` corrects the attitude by ``Exp(k e)`` on the
left and the gyro bias through an integral gain; the product of all corrections (``_corr``)
lets a delayed pose attitude be compared with the estimate of its own instant, taken from a
short history and carried forward by the corrections made since.

*Tilt without a pose source*: a thrust-along-body-z vehicle's accelerometer reads almost no
horizontal specific force whatever its tilt, so in flight it says nothing about tilt by
itself. A tilt error ``theta`` makes the rotated specific force wrong by ``f x theta``, which
the horizontal position filters estimate as the NED bias ``b``; :meth:`AttitudeAiding._tilt_from_bias`
moves it into the attitude with time constant ``EKF_TILT_TAU`` (and into the gyro bias by
``EKF_GB_KI_TILT``).

:class:`AttitudeAiding` is a mixin of the estimator: it keeps its own state (made by
:meth:`~AttitudeAiding._reset_attitude`) in the estimator's attributes and uses the shared
ones, the kernel state buffer ``_s``, ``counters``, ``params`` and ``_mode``.
"""

from __future__ import annotations

import logging
import math
from array import array
from collections import deque

from firmware_py.estimation import kernel
from firmware_py.estimation.kernel import B, BG, F_NED, Q, RATE
from firmware_py.estimation.limits import MAG_LIMIT, MAG_MIN, ok3
from firmware_py.estimation.quaternion import (
    quat_conjugate, quat_from_euler, quat_multiply, quat_rotate, quat_to_rotvec,
)

__all__ = ["AttitudeAiding"]

log = logging.getLogger(__name__)

_HISTORY = 512  # attitude history entries (2 s at 250 Hz)
MAG_MIN_INTERVAL_US = 19_000  #: the heading needs no more than ~50 Hz of magnetometer samples


class AttitudeAiding:
    """The attitude corrections of :class:`~firmware_py.estimation.estimator.Estimator` (a mixin)."""

    def _load_attitude_params(self, p: dict) -> None:
        self._decl = math.radians(p["EKF_MAG_DECL"])
        self._att_gate2 = math.radians(p["EKF_EV_ATT_GATE"]) ** 2
        self._mag_gate = math.radians(p["EKF_MAG_GATE"])
        self._conv_att2 = math.radians(p["EKF_CONV_ATT"]) ** 2

    def _reset_attitude(self, ini) -> None:
        """The attitude part of :meth:`reset`: from ``ini`` (an EstimatorState or None)."""
        s = self._s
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
        self._last_mag_try_us = -MAG_MIN_INTERVAL_US
        self._last_mag_ok_us = 0
        self._last_tilt_us: int | None = None
        self._att_err2 = -1.0  # low-passed squared attitude innovation (negative: none yet)

    def _align(self, acc: tuple, mag: object, t_us: int) -> None:
        ax, ay, az = acc
        if ax * ax + ay * ay + az * az < 1.0:
            return
        roll = math.atan2(-ay, -az)
        pitch = math.atan2(ax, math.hypot(ay, az))
        yaw = 0.0
        if ok3(mag, MAG_LIMIT):
            mn, me, _ = quat_rotate(quat_from_euler(roll, pitch, 0.0), mag)
            if mn * mn + me * me > 1e-6:
                yaw = self._decl - math.atan2(me, mn)
        self._q = quat_from_euler(roll, pitch, yaw)
        self._aligned = True
        self._align_us = t_us
        log.info("estimator: aligned from accelerometer and magnetometer (roll %.2f, pitch %.2f, yaw %.2f deg)",
                 math.degrees(roll), math.degrees(pitch), math.degrees(yaw))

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
            ok = MAG_MIN < mx < MAG_LIMIT and MAG_MIN < my < MAG_LIMIT and MAG_MIN < mz < MAG_LIMIT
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


def _normalized(q: tuple) -> tuple[float, float, float, float]:
    n = 1.0 / math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    return (q[0] * n, q[1] * n, q[2] * n, q[3] * n)
