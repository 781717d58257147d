"""An analytic 6-DOF figure-8 for the open-loop estimator tests (no tests here).

The truth is built here, not by the plant: a figure-8 in the east-down plane with a slow
north drift and a yaw swing; the attitude is the one a thrust-along-body-z vehicle needs
(body z along g - a), the body rate its exact derivative, and the specific force at the IMU
R^T (a - g) plus the lever-arm terms.
"""

from __future__ import annotations

import dataclasses
import math

from firmware_py.estimation.quaternion import quat_to_euler
from firmware_py.interface.messages import TruthState

__all__ = ["Figure8"]


def _cross(a, b):
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def _unit(v):
    n = math.sqrt(v[0] ** 2 + v[1] ** 2 + v[2] ** 2)
    return (v[0] / n, v[1] / n, v[2] / n)


def _quat_from_matrix(r):
    tr = r[0][0] + r[1][1] + r[2][2]
    if tr > 0.0:
        s = 2.0 * math.sqrt(tr + 1.0)
        q = (0.25 * s, (r[2][1] - r[1][2]) / s, (r[0][2] - r[2][0]) / s, (r[1][0] - r[0][1]) / s)
    elif r[0][0] > r[1][1] and r[0][0] > r[2][2]:
        s = 2.0 * math.sqrt(1.0 + r[0][0] - r[1][1] - r[2][2])
        q = ((r[2][1] - r[1][2]) / s, 0.25 * s, (r[0][1] + r[1][0]) / s, (r[0][2] + r[2][0]) / s)
    elif r[1][1] > r[2][2]:
        s = 2.0 * math.sqrt(1.0 + r[1][1] - r[0][0] - r[2][2])
        q = ((r[0][2] - r[2][0]) / s, (r[0][1] + r[1][0]) / s, 0.25 * s, (r[1][2] + r[2][1]) / s)
    else:
        s = 2.0 * math.sqrt(1.0 + r[2][2] - r[0][0] - r[1][1])
        q = ((r[1][0] - r[0][1]) / s, (r[0][2] + r[2][0]) / s, (r[1][2] + r[2][1]) / s, 0.25 * s)
    return q if q[0] >= 0.0 else tuple(-v for v in q)


@dataclasses.dataclass(frozen=True)
class Figure8:
    """Analytic smooth 6-DOF trajectory (NED), differentially flat for a thrust-along-z vehicle.

    With ``ground_s`` > 0 the vehicle first stands still on the ground at the NED origin
    (frame centre at ``rest_down_m``) for ``ground_s``, then the figure-8 (and the yaw swing)
    fades in over ``climb_s`` by a C3 step: a take-off into the same figure-8.
    """

    amp_m: float = 1.0
    omega_rad_s: float = 0.8  # twice the paper's 0.4
    height_m: float = 1.5
    north_amp_m: float = 0.3
    north_omega_rad_s: float = 0.2
    yaw_amp_rad: float = 0.5
    yaw_omega_rad_s: float = 0.15
    g_m_s2: float = 9.81
    imu_m: tuple = (0.0, 0.0, -0.03)  # the reference airframe's IMU position
    ground_s: float = 0.0
    climb_s: float = 4.0
    rest_down_m: float = -0.12

    def _step(self, t):
        """The take-off envelope e(t) and its first two derivatives."""
        x = (t - self.ground_s) / self.climb_s
        if x <= 0.0:
            return 0.0, 0.0, 0.0
        if x >= 1.0:
            return 1.0, 0.0, 0.0
        c = self.climb_s
        return (35 * x**4 - 84 * x**5 + 70 * x**6 - 20 * x**7, 140 * x**3 * (1 - x) ** 3 / c,
                420 * x**2 * (1 - x) ** 2 * (1 - 2 * x) / c**2)

    def pva(self, t):
        p, v, a = self._pva(t)
        if self.ground_s <= 0.0:
            return p, v, a
        e, e1, e2 = self._step(t)
        p = (p[0], p[1], p[2] - self.rest_down_m)  # about the resting point
        return (tuple(e * x + (self.rest_down_m if i == 2 else 0.0) for i, x in enumerate(p)),
                tuple(e1 * x + e * y for x, y in zip(p, v)),
                tuple(e2 * x + 2 * e1 * y + e * z for x, y, z in zip(p, v, a)))

    def _pva(self, t):
        a, w, an, wn = self.amp_m, self.omega_rad_s, self.north_amp_m, self.north_omega_rad_s
        p = (an * math.sin(wn * t), a * math.sin(w * t), -(self.height_m + a * math.sin(2 * w * t)))
        v = (an * wn * math.cos(wn * t), a * w * math.cos(w * t), -2 * w * a * math.cos(2 * w * t))
        acc = (-an * wn * wn * math.sin(wn * t), -a * w * w * math.sin(w * t), 4 * w * w * a * math.sin(2 * w * t))
        return p, v, acc

    def rotation(self, t):
        acc = self.pva(t)[2]
        zb = _unit((-acc[0], -acc[1], self.g_m_s2 - acc[2]))
        yaw = self.yaw_amp_rad * math.sin(self.yaw_omega_rad_s * t)
        if self.ground_s > 0.0:
            yaw *= self._step(t)[0]
        yb = _unit(_cross(zb, (math.cos(yaw), math.sin(yaw), 0.0)))
        xb = _cross(yb, zb)
        return [[xb[0], yb[0], zb[0]], [xb[1], yb[1], zb[1]], [xb[2], yb[2], zb[2]]]

    def body_rate(self, t, h=1e-4):
        r, rp, rm = self.rotation(t), self.rotation(t + h), self.rotation(t - h)
        rd = [[(rp[i][j] - rm[i][j]) / (2 * h) for j in range(3)] for i in range(3)]
        o = [[sum(r[k][i] * rd[k][j] for k in range(3)) for j in range(3)] for i in range(3)]
        return (0.5 * (o[2][1] - o[1][2]), 0.5 * (o[0][2] - o[2][0]), 0.5 * (o[1][0] - o[0][1]))

    def truth(self, t) -> TruthState:
        p, v, acc = self.pva(t)
        r = self.rotation(t)
        w = self.body_rate(t)
        wp, wm = self.body_rate(t + 1e-3), self.body_rate(t - 1e-3)
        wd = tuple((wp[i] - wm[i]) / 2e-3 for i in range(3))
        f_ned = (acc[0], acc[1], acc[2] - self.g_m_s2)
        f = tuple(sum(r[k][i] * f_ned[k] for k in range(3)) for i in range(3))
        lever = tuple(x + y for x, y in zip(_cross(wd, self.imu_m), _cross(w, _cross(w, self.imu_m))))
        f = tuple(x + y for x, y in zip(f, lever))
        q = _quat_from_matrix(r)
        thrust = 2.0 * math.sqrt(sum(x * x for x in f_ned))
        return TruthState(
            time_s=t, position_ned_m=p, velocity_ned_m_s=v, quaternion_wxyz=q, euler_rad=quat_to_euler(q),
            angular_velocity_frd_rad_s=w, angular_acceleration_frd_rad_s2=wd, specific_force_imu_frd_m_s2=f,
            cog_position_ned_m=p, cog_velocity_ned_m_s=v,
            mass_position_m=(0.002 * math.sin(t), -0.003 * math.cos(t)), mass_velocity_m_s=(0.0, 0.0),
            rotor_speed_rad_s=(math.sqrt(thrust / 5e-4),) * 2, thrust_n=thrust, wind_ned_m_s=(0.0, 0.0, 0.0),
            on_ground=t < self.ground_s,
        )
