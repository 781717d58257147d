"""Differential flatness of a thrust-vectoring-by-attitude vehicle (NED world, FRD body).

The frame centre obeys ``a = g e3 - n z_b`` with ``n = T / M`` the specific thrust and
``z_b`` the body z axis (thrust acts along body -z). Given the acceleration, jerk and snap
of a reference and its ZYX yaw with two derivatives, this module returns the thrust, the
attitude, the body rates and the body angular acceleration the reference demands:

* ``n z_b = g e3 - a``; ``x_b`` is perpendicular to the yaw's lateral axis
  ``y_c = (-sin yaw, cos yaw, 0)`` (so ``yaw`` is the ZYX yaw of the result).
* jerk, in the body frame: ``j_b = -n' e3 - n (w_y, -w_x, 0)``, so
  ``w_x = j_by / n``, ``w_y = -j_bx / n``, ``n' = -j_bz``; ``w_z`` from the yaw rate.
* snap, in the body frame: ``s_b = -n'' e3 - 2 n' (w_y, -w_x, 0)
  - n (w x (w x e3) + w' x e3)``, so ``w'_x = (s_by - 2 n' w_x) / n + w_y w_z`` and
  ``w'_y = -(s_bx + 2 n' w_y) / n - w_x w_z``; ``w'_z`` from the yaw acceleration.

Scalar arithmetic on plain floats, in the subset :mod:`firmware_py.codegen` traces (branches through
``ops.cond``, no ``hypot``), so that the controller's compiled step includes it.
"""

from __future__ import annotations

from firmware_py.codegen import FLOAT_OPS

__all__ = ["flat_state", "FLAT_FIELDS"]

#: Names of the values :func:`flat_state` returns, in order.
FLAT_FIELDS = (
    "n", "n_dot",
    "r00", "r01", "r02", "r10", "r11", "r12", "r20", "r21", "r22",
    "wx", "wy", "wz", "wx_dot", "wy_dot", "wz_dot",
)

_N_MIN = 1e-6


def flat_state(ax: float, ay: float, az: float, jx: float, jy: float, jz: float,
               sx: float, sy: float, sz: float, yaw: float, yaw_rate: float, yaw_accel: float,
               gravity: float, ops=FLOAT_OPS) -> tuple:
    """Thrust, attitude, body rates and angular acceleration from a flat output.

    Parameters
    ----------
    ax, ay, az, jx, jy, jz, sx, sy, sz : float
        Acceleration, jerk and snap of the frame centre (NED).
    yaw, yaw_rate, yaw_accel : float
        ZYX yaw and its derivatives.
    gravity : float
    ops : namespace, optional
        :data:`firmware_py.codegen.FLOAT_OPS` (plain floats, the default) or
        :data:`firmware_py.codegen.TRACE_OPS` (to generate C).

    Returns
    -------
    tuple of float
        See :data:`FLAT_FIELDS`: specific thrust ``n = T/M`` (m/s^2, >= 0) and its rate,
        the body-to-NED rotation (row-major), body rates (FRD, rad/s) and angular
        acceleration (rad/s^2). Where the thrust would vanish (free fall) or the body x axis
        is undefined (tilt of 90 deg toward the lateral axis), the attitude is held level or
        upright and the rates are zero.
    """
    tx, ty, tz = -ax, -ay, gravity - az
    n = ops.sqrt(tx * tx + ty * ty + tz * tz)
    cy, sy_ = ops.cos(yaw), ops.sin(yaw)
    return ops.cond(n < _N_MIN * (gravity + 1.0), _free_fall, _thrusting,
                    (n, tx, ty, tz, cy, sy_, jx, jy, jz, sx, sy, sz, yaw_rate, yaw_accel, ops))


def _free_fall(n, tx, ty, tz, cy, sy_, jx, jy, jz, sx, sy, sz, yaw_rate, yaw_accel, ops):
    """No thrust direction: level attitude at the reference yaw, no roll or pitch rates."""
    return n, 0.0, cy, -sy_, 0.0, sy_, cy, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, yaw_rate, 0.0, 0.0, yaw_accel


def _thrusting(n, tx, ty, tz, cy, sy_, jx, jy, jz, sx, sy, sz, yaw_rate, yaw_accel, ops):
    inv = 1.0 / n
    zx, zy, zz = tx * inv, ty * inv, tz * inv
    # x_b = y_c x z_b / |.|, y_c = (-sin yaw, cos yaw, 0).
    xx, xy, xz = cy * zz, sy_ * zz, -sy_ * zy - cy * zx
    xn = ops.sqrt(xx * xx + xy * xy + xz * xz)
    xx, xy, xz = ops.cond(xn < 1e-9, _heading_axis, _normalised, (xx, xy, xz, xn, cy, sy_))
    # y_b = z_b x x_b.
    yx = zy * xz - zz * xy
    yy = zz * xx - zx * xz
    yz = zx * xy - zy * xx
    # Jerk and snap in the body frame (R^T v: dot with the columns x_b, y_b, z_b).
    wx = (yx * jx + yy * jy + yz * jz) * inv
    wy = -(xx * jx + xy * jy + xz * jz) * inv
    n_dot = -(zx * jx + zy * jy + zz * jz)
    # ZYX: sin(theta) = -r20 = -xz, cos(theta) = |(r00, r10)|, cos(theta) sin(phi) = r21 = yz,
    # cos(theta) cos(phi) = r22 = zz.
    ctheta = ops.sqrt(xx * xx + xy * xy)
    attitude = (n, n_dot, xx, yx, zx, xy, yy, zy, xz, yz, zz, wx, wy)
    return ops.cond((zz <= 1e-9) | (ctheta <= 1e-9), _upright, _rates,
                    (attitude, ctheta, inv, sx, sy, sz, yaw_rate, yaw_accel))


def _heading_axis(xx, xy, xz, xn, cy, sy_):
    return cy, sy_, 0.0


def _normalised(xx, xy, xz, xn, cy, sy_):
    xi = 1.0 / xn
    return xx * xi, xy * xi, xz * xi


def _upright(attitude, ctheta, inv, sx, sy, sz, yaw_rate, yaw_accel):
    """Tilted by 90 deg or more: the attitude, no yaw rate and no angular acceleration."""
    return (*attitude, 0.0, 0.0, 0.0, 0.0)


def _rates(attitude, ctheta, inv, sx, sy, sz, yaw_rate, yaw_accel):
    _, n_dot, xx, yx, _, xy, yy, _, xz, yz, zz, wx, wy = attitude
    sbx = xx * sx + xy * sy + xz * sz
    sby = yx * sx + yy * sy + yz * sz
    stheta = -xz
    ic = 1.0 / ctheta
    sphi, cphi = yz * ic, zz * ic
    icphi = 1.0 / cphi
    wz = (yaw_rate * ctheta - sphi * wy) * icphi
    wx_dot = (sby - 2.0 * n_dot * wx) * inv + wy * wz
    wy_dot = -(sbx + 2.0 * n_dot * wy) * inv - wx * wz
    phi_dot = wx + (sphi * wy + cphi * wz) * stheta * ic
    theta_dot = cphi * wy - sphi * wz
    wz_dot = (yaw_accel * ctheta - yaw_rate * stheta * theta_dot - cphi * phi_dot * wy - sphi * wy_dot
              + sphi * phi_dot * wz) * icphi
    return (*attitude, wz, wx_dot, wy_dot, wz_dot)
