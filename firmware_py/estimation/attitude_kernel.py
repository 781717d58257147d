"""The estimator's attitude arithmetic, traced into the estimator kernel: one IMU frame and the attitude aiding.

:func:`imu_step` (attitude propagation, lever arm, NED specific force, output prediction),
:func:`output` (finiteness check, Euler angles), :func:`accel_bias`, :func:`mag_heading`,
:func:`history_blend`, :func:`rotate` and :func:`pose_attitude`: scalar Python in the
subset :mod:`firmware_py.codegen` traces, on the flat buffers of :mod:`.kernel_layout`
(:mod:`firmware_py.estimation.kernel` compiles and calls them).
"""

from __future__ import annotations

import math

from firmware_py.codegen import FLOAT_OPS
from firmware_py.codegen import rotation as rot

from .kernel_layout import BG, XD, XO, B, Q

__all__ = ["accel_bias", "history_blend", "imu_step", "mag_heading", "output", "pose_attitude", "rotate"]


def imu_step(k, s, x, ops=FLOAT_OPS) -> tuple:
    """One IMU frame: attitude propagation, NED specific force, output prediction.

    Parameters
    ----------
    k : sequence of float
        :data:`CONST_FIELDS`.
    s : sequence of float
        :data:`STATE_FIELDS`.
    x : sequence of float
        ``dt`` (s), the accelerometer (m/s^2, FRD) and the gyro (rad/s, FRD).
    ops : namespace, optional
        :data:`firmware_py.codegen.FLOAT_OPS` or :data:`firmware_py.codegen.TRACE_OPS`.

    Returns
    -------
    tuple
        The new state, then ``an, ae, ad`` (the step's mean NED acceleration), then
        :func:`output`'s results.
    """
    g, rx, ry, rz, has_lever = k
    (qw, qx, qy, qz, bgx, bgy, bgz, px, py, pz, an0, ae0, ad0, pn, vn, pe, ve, pd, vd, bn, be, bd) = s[:XO + 9]
    dt, ax, ay, az, gx, gy, gz = x

    # attitude propagation with the trapezoidal body rate
    wx = gx - bgx
    wy = gy - bgy
    wz = gz - bgz
    kh = 0.25 * dt
    hx = (wx + px - bgx) * kh  # half the rotation vector of the step
    hy = (wy + py - bgy) * kh
    hz = (wz + pz - bgz) * kh
    h2 = hx * hx + hy * hy + hz * hz
    dw = 1.0 - 0.5 * h2
    ds = 1.0 - h2 / 6.0
    hx = hx * ds
    hy = hy * ds
    hz = hz * ds
    qw, qx, qy, qz = rot.renormalised_first_order(rot.quat_multiply((qw, qx, qy, qz), (dw, hx, hy, hz)))

    # specific force of the frame centre, in NED
    ax, ay, az = ops.cond(has_lever > 0.5, _lever_arm, _no_lever_arm, (ax, ay, az, wx, wy, wz, rx, ry, rz))
    fn, fe, fd = rot.rotate((qw, qx, qy, qz), (ax, ay, az))
    ad1 = fd + g
    an = 0.5 * (fn + an0)
    ae = 0.5 * (fe + ae0)
    ad = 0.5 * (ad1 + ad0)

    # output prediction
    un = an - bn
    ue = ae - be
    ud = ad - bd
    h = 0.5 * dt
    pn, vn = pn + (vn + h * un) * dt, vn + un * dt
    pe, ve = pe + (ve + h * ue) * dt, ve + ue * dt
    pd, vd = pd + (vd + h * ud) * dt, vd + ud * dt
    new = (qw, qx, qy, qz, bgx, bgy, bgz, gx, gy, gz, fn, fe, ad1, pn, vn, pe, ve, pd, vd, bn, be, bd,
           fn, fe, fd, wx, wy, wz, *s[XD:])
    return (*new, an, ae, ad, *output(new, ops))


def _lever_arm(ax, ay, az, wx, wy, wz, rx, ry, rz):
    """The accelerometer sample minus the centripetal acceleration of the IMU position."""
    wr = wx * rx + wy * ry + wz * rz
    w2 = wx * wx + wy * wy + wz * wz
    return ax - (wx * wr - rx * w2), ay - (wy * wr - ry * w2), az - (wz * wr - rz * w2)


def _no_lever_arm(ax, ay, az, wx, wy, wz, rx, ry, rz):
    return ax, ay, az


def output(s, ops=FLOAT_OPS) -> tuple:
    """The output's checks: ``finite`` (1.0 if position, velocity, attitude and gyro bias are finite) and
    the roll, pitch and yaw (zero unless finite)."""
    qw, qx, qy, qz, bx, by, bz = s[Q:Q + 7]
    pn, vn, pe, ve, pd, vd = s[XO:XO + 6]
    z = (pn + vn + pe + ve + pd + vd + qw + qx + qy + qz + bx + by + bz) * 0.0  # 0 unless NaN or inf somewhere
    finite = (z >= 0.0) & (z <= 0.0)
    return (ops.where(finite, 1.0, 0.0), *ops.cond(finite, rot.euler_zyx, _no_euler, (qw, qx, qy, qz, ops)))


def _no_euler(qw, qx, qy, qz, ops):
    return 0.0, 0.0, 0.0


def accel_bias(s, ops=FLOAT_OPS) -> tuple:
    """The NED acceleration bias in the body frame (FRD): ``R^T b``."""
    return rot.rotate_inverse(s[Q:Q + 4], s[B:B + 3])


def mag_heading(s, c, ops=FLOAT_OPS) -> tuple:
    """The magnetometer's heading correction (the horizontal field only, so the tilt is untouched).

    Parameters
    ----------
    s : sequence of float
        :data:`STATE_FIELDS`.
    c : sequence of float
        ``mx, my, mz, decl, gate, has_last, dt, tau, ki, cw, cx, cy, cz``: the field (FRD),
        the declination, the gate on the heading error (rad), whether a previous sample was
        fused and the interval since, the time constant and integral gain, and the product of
        the corrections so far.
    ops : namespace, optional

    Returns
    -------
    tuple
        The new state, the new product of the corrections, ``status`` (0.0: horizontal field
        too weak; 1.0: error outside the gate; 2.0: inside, corrected if ``has_last``; state
        and product unchanged unless corrected) and the heading error.
    """
    mx, my, mz, decl, gate, has_last, dt, tau, ki, cw, cx, cy, cz = c
    mn, me, _ = rot.rotate(s[Q:Q + 4], (mx, my, mz))
    weak = mn * mn + me * me < 1e-6
    err = decl - ops.atan2(me, mn)
    err = ops.where(err > math.pi, err - 2.0 * math.pi, ops.where(err < -math.pi, err + 2.0 * math.pi, err))
    gated = (err > gate) | (err < -gate)
    status = ops.where(weak, 0.0, ops.where(gated, 1.0, 2.0))
    out = ops.cond(weak | gated | (has_last < 0.5), _mag_kept, _mag_applied,
                   (s, err, dt, tau, ki, cw, cx, cy, cz, ops))
    return (*out, status, err)


def _mag_kept(s, err, dt, tau, ki, cw, cx, cy, cz, ops):
    return (*s, cw, cx, cy, cz)


def _mag_applied(s, err, dt, tau, ki, cw, cx, cy, cz, ops):
    q, corr = _rotated(s, 0.0, 0.0, err * dt / (tau + dt), cw, cx, cy, cz, ops)
    # gyro bias -= ki dt R^T (0, 0, err): the third row of R (before the rotation); k r20 is exactly
    # (k 2) (xz - wy), the doubling being exact
    r20, r21, r22 = rot.rotation_matrix(*s[Q:Q + 4])[6:9]
    gx, gy, gz = s[BG:BG + 3]
    k = ki * dt * err
    bg = (gx - k * r20, gy - k * r21, gz - k * r22)
    return (*q, *bg, *s[BG + 3:], *corr)


def history_blend(x, ops=FLOAT_OPS) -> tuple:
    """An attitude of the history at an instant, carried forward by the corrections made since.

    Parameters
    ----------
    x : sequence of float
        ``q0 (4), c0 (4), q1 (4), c1 (4), corr (4), s, between, c1_differs, corr_differs``: the
        entries before and after the instant (attitude and product of the corrections then),
        the current product, the instant's fraction of the interval; ``between`` 1.0 to
        interpolate (else ``q0``), ``c1_differs`` 1.0 if ``c1`` is not ``c0``, ``corr_differs``
        1.0 if ``corr`` is not ``c0``.
    ops : namespace, optional

    Returns
    -------
    tuple
        The attitude (normalised where interpolated).
    """
    q0, c0, q1, c1, corr = x[0:4], x[4:8], x[8:12], x[12:16], x[16:20]
    s, between, c1_differs, corr_differs = x[20:24]
    q0 = ops.cond(between > 0.5, _blended, _first, (q0, c0, q1, c1, s, c1_differs, ops))
    return ops.cond(corr_differs > 0.5, _left_correct, _third, (corr, c0, q0))


def _blended(q0, c0, q1, c1, s, c1_differs, ops):
    q1 = ops.cond(c1_differs > 0.5, _left_correct, _third, (c0, c1, q1))
    aw, ax, ay, az = q0
    bw, bx, by, bz = q1
    flip = aw * bw + ax * bx + ay * by + az * bz < 0.0
    bw, bx, by, bz = ops.cond(flip, _negated, _first, ((bw, bx, by, bz),))
    return rot.normalised((aw + s * (bw - aw), ax + s * (bx - ax), ay + s * (by - ay), az + s * (bz - az)), ops)


def _first(q, *args):
    return q


def _third(a, b, q):
    return q


def _negated(q):
    return -q[0], -q[1], -q[2], -q[3]


def _left_correct(c_new, c_old, q):
    """``c_new * c_old^-1 * q``: an attitude carried forward by the corrections made since ``c_old``."""
    return rot.quat_multiply(rot.quat_multiply(c_new, rot.quat_conjugate(c_old)), q)


def rotate(s, c, ops=FLOAT_OPS) -> tuple:
    """A small world-frame rotation of the attitude, recorded, optionally with integral action.

    Parameters
    ----------
    s : sequence of float
        :data:`STATE_FIELDS`.
    c : sequence of float
        ``rx, ry, rz, ki, ex, ey, ez, with_bias, cw, cx, cy, cz``: the rotation vector
        (rad, NED), the gyro bias change ``-ki R^T e`` (``R`` the rotated attitude's; only
        if ``with_bias`` is 1.0) and the product of the corrections made so far.
    ops : namespace, optional

    Returns
    -------
    tuple
        The new state, then the new product of the corrections.
    """
    rx, ry, rz, ki, ex, ey, ez, with_bias, cw, cx, cy, cz = c
    q, corr = _rotated(s, rx, ry, rz, cw, cx, cy, cz, ops)
    bg = ops.cond(with_bias > 0.5, _bias_moved, _bias_kept, (q, *s[BG:BG + 3], ki, ex, ey, ez))
    return (*q, *bg, *s[BG + 3:], *corr)


def pose_attitude(s, c, ops=FLOAT_OPS) -> tuple:
    """The external pose's attitude correction, unless its error exceeds the gate.

    Parameters
    ----------
    s : sequence of float
        :data:`STATE_FIELDS`.
    c : sequence of float
        ``aw, ax, ay, az, bw, bx, by, bz, gate2, k, ki, cw, cx, cy, cz, err2, dt``: the
        measured attitude ``a`` (normalised here), the estimate ``b`` of its instant, the gate on the squared
        error, the attitude and bias gains, the product of the corrections so far, the
        low-passed squared error (negative: none yet) and the interval since the last
        correction. The world-frame error ``e`` is twice the vector part of ``a b^-1``
        taken the short way (the rotation vector to third order); the attitude turns by
        ``k e``, the gyro bias moves by ``-ki R^T e`` and ``err2`` follows ``|e|^2`` (1 s).
    ops : namespace, optional

    Returns
    -------
    tuple
        The new state, the new product of the corrections, ``applied`` (1.0, or 0.0 with
        state, product and ``err2`` unchanged when ``|e|^2 > gate2``), ``|e|^2`` and the new
        ``err2``.
    """
    aw, ax, ay, az, bw, bx, by, bz, gate2, k, ki, cw, cx, cy, cz, err2, dt = c
    dw, dx, dy, dz = rot.quat_multiply(rot.normalised((aw, ax, ay, az), ops), rot.quat_conjugate((bw, bx, by, bz)))
    sign = ops.where(dw >= 0.0, 2.0, -2.0)
    ex = sign * dx
    ey = sign * dy
    ez = sign * dz
    e2 = ex * ex + ey * ey + ez * ez
    *out, err2 = ops.cond(e2 > gate2, _pose_gated, _pose_applied,
                          (s, ex, ey, ez, e2, k, ki, cw, cx, cy, cz, err2, dt, ops))
    return (*out, e2, err2)


def _pose_gated(s, ex, ey, ez, e2, k, ki, cw, cx, cy, cz, err2, dt, ops):
    return (*s, cw, cx, cy, cz, 0.0, err2)


def _pose_applied(s, ex, ey, ez, e2, k, ki, cw, cx, cy, cz, err2, dt, ops):
    q, corr = _rotated(s, k * ex, k * ey, k * ez, cw, cx, cy, cz, ops)
    err2 = ops.where(err2 < 0.0, e2, err2 + dt / (1.0 + dt) * (e2 - err2))
    return (*q, *_bias_moved(q, *s[BG:BG + 3], ki, ex, ey, ez), *s[BG + 3:], *corr, 1.0, err2)


def _rotated(s, rx, ry, rz, cw, cx, cy, cz, ops):
    """The attitude and the correction product turned by the world-frame rotation vector ``r``."""
    dq = (1.0, 0.5 * rx, 0.5 * ry, 0.5 * rz)  # to first order; 1 * q is q exactly
    # the correction product renormalised to first order (the step is small)
    return (rot.normalised(rot.quat_multiply(dq, s[Q:Q + 4]), ops),
            rot.renormalised_first_order(rot.quat_multiply(dq, (cw, cx, cy, cz))))


def _bias_moved(q, gx, gy, gz, k, ex, ey, ez):
    """Integral action: gyro bias -= k R^T e."""
    bx, by, bz = rot.rotate_inverse(q, (ex, ey, ez))
    return gx - k * bx, gy - k * by, gz - k * bz


def _bias_kept(q, gx, gy, gz, k, ex, ey, ez):
    return gx, gy, gz
