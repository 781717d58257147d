"""The estimator's numerical steps, pure functions interpreted or compiled.

:func:`imu_step` is the whole numerical part of one IMU frame of
:meth:`firmware_py.estimation.estimator.Estimator.update`: the attitude propagation with
the trapezoidal body rate, the lever-arm compensation, the rotation of the specific force
into NED, the output prediction, and the output's finiteness check and Euler angles
(:func:`output`, also run alone when measurements changed the state after the
prediction). The measurements' common paths are kernels too: :func:`pose_attitude` and
:func:`mag_heading` (attitude aiding), :func:`rotate` (the GNSS-aided and gravity
levelling), :func:`history_blend` (the attitude at a delayed instant),
:func:`delayed_step` (the delayed filter's stepping) and :func:`fuse_h_pos`,
:func:`fuse_h_vel`, :func:`fuse_v_pos`, :func:`fuse_v_vel`, :func:`fuse_baro` (the position
filter's fusions with their covariance updates); the estimator keeps validation, gating
decisions, resets, counters and logging. All are scalar Python in the subset
:mod:`firmware_py.codegen` traces. ``python -m firmware_py.codegen`` writes
``firmware_py/estimation/_native.c``, which the package build compiles into the extension
``firmware_py.estimation._native``; without a C compiler, with a stale build, or with
``MMC_NATIVE=0``, the interpreted forms (``*_python``) run instead. Both give bit-identical
results, and the same results as the estimator's code before it was compiled (the same
operations in the same order).

The functions work on flat buffers of doubles:

* ``consts``: :data:`CONST_FIELDS` (:func:`pack_consts`);
* ``state``: :data:`STATE_FIELDS` (:func:`initial_state`), updated in place;
* then the numbers each function documents.

:func:`step` returns ``(an, ae, ad, output)``, the step's NED acceleration (for the delayed
filter) and the output ``(finite, position, velocity, quaternion, euler, rate, gyro_bias)``
(``finite`` a bool, the rest tuples), which :func:`output_step` also returns.
"""

from __future__ import annotations

import logging
import math
from array import array
from pathlib import Path

from firmware_py.codegen import FLOAT_OPS
from firmware_py.codegen import bindings as b
from firmware_py.codegen import rotation as rot
from firmware_py.estimation.kalman import _MIN_VAR

__all__ = [
    "ACC_LIMIT", "ACC_PREV", "B", "BG", "CONST_FIELDS", "EXTENSION", "F_NED", "GYRO_LIMIT", "GYRO_PREV", "NATIVE", "N_CONSTS",
    "N_STATE", "OFFSET", "Q", "RATE", "STATE_FIELDS", "XD", "XO", "accel_bias", "accel_bias_step", "advance",
    "baro_step", "delayed_step", "fuse_baro", "fuse_h_pos", "fuse_h_vel", "fuse_v_pos", "fuse_v_vel", "generate_c",
    "h_pos_step", "h_vel_step", "history_attitude", "history_blend", "imu_sample", "imu_step", "initial_state",
    "mag_heading", "mag_step", "output", "output_step", "pack_consts", "pose_attitude", "pose_attitude_step",
    "pose_step", "rotate", "rotate_step", "step", "v_pos_step", "v_vel_step",
]

log = logging.getLogger(__name__)

#: The constants: gravity, the IMU position (FRD) and whether it is not the frame centre (1.0 or 0.0).
CONST_FIELDS = ("gravity", "lever_x", "lever_y", "lever_z", "has_lever")

#: The state: attitude, gyro bias, previous gyro sample, previous NED acceleration (gravity
#: compensated), output position/velocity per axis, NED acceleration bias, NED specific force,
#: bias-corrected body rate, then the delayed filter's position/velocity per axis and the barometer offset.
STATE_FIELDS = (
    "qw", "qx", "qy", "qz", "bgx", "bgy", "bgz", "gyro_prev_x", "gyro_prev_y", "gyro_prev_z",
    "acc_prev_n", "acc_prev_e", "acc_prev_d", "pn", "vn", "pe", "ve", "pd", "vd", "bn", "be", "bd",
    "f_n", "f_e", "f_d", "rate_x", "rate_y", "rate_z", "dpn", "dvn", "dpe", "dve", "dpd", "dvd", "baro_offset",
)

N_CONSTS = len(CONST_FIELDS)
N_STATE = len(STATE_FIELDS)
#: Offsets of the state's groups.
Q, BG, GYRO_PREV, ACC_PREV, XO, B, F_NED, RATE, XD, OFFSET = (STATE_FIELDS.index(f) for f in (
    "qw", "bgx", "gyro_prev_x", "acc_prev_n", "pn", "bn", "f_n", "rate_x", "dpn", "baro_offset"))
_N_FRAME = 7  # dt, accelerometer, gyro
ACC_LIMIT = 400.0  #: m/s^2: an accelerometer sample beyond it (either sign), or not finite, is garbage
GYRO_LIMIT = 70.0  #: rad/s: the same for the gyro


def initial_state(g: float) -> array:
    """A ``state`` buffer: level attitude, everything else zero but the specific force ``(0, 0, -g)``."""
    s = array("d", bytes(8 * N_STATE))
    s[Q] = 1.0
    s[F_NED + 2] = -g
    return s


def pack_consts(g: float, lever: tuple[float, float, float]) -> array:
    """The ``consts`` buffer."""
    return array("d", (g, *lever, 1.0 if any(v != 0.0 for v in lever) else 0.0))


# ---------------------------------------------------------------------- the traced functions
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


def delayed_step(s, x, ops=FLOAT_OPS) -> tuple:
    """One buffered IMU step of the delayed filter's position and velocity.

    Parameters
    ----------
    s : sequence of float
        :data:`STATE_FIELDS`.
    x : sequence of float
        ``dt, an, ae, ad, adjust, mn, mn0, me, me0``: the step and its NED acceleration;
        with ``adjust`` 1.0, the north/east accelerations lose the bias moved into the
        tilt since the step was computed (``mn - mn0``, ``me - me0``).
    ops : namespace, optional

    Returns
    -------
    tuple
        The new delayed position and velocity (north, east, down).
    """
    dt, an, ae, ad, adjust, mn, mn0, me, me0 = x
    pn, vn, pe, ve, pd, vd = s[XD:XD + 6]
    bn, be, bd = s[B:B + 3]
    moved = adjust > 0.5
    an = ops.where(moved, an - (mn - mn0), an)
    ae = ops.where(moved, ae - (me - me0), ae)
    un = an - bn
    ue = ae - be
    ud = ad - bd
    h = 0.5 * dt
    return (pn + (vn + h * un) * dt, vn + un * dt, pe + (ve + h * ue) * dt, ve + ue * dt,
            pd + (vd + h * ud) * dt, vd + ud * dt)


# ---------------------------------------------------------------------- position measurements
# The fusions of the delayed filter (the covariance's propagation, gain and update, then the
# estimator's corrections, in that order; firmware_py.estimation.kalman holds the covariance). Each takes the axis covariance's upper
# triangle ``u`` and returns the state, the new ``u``, ``applied`` and the innovations: not
# applied (state unchanged but for the covariance's propagation) when the measurement is
# gated, the filter not initialised, or (barometer) the offset not set; the estimator then
# takes its rare path (resets) in Python.


def fuse_h_pos(s, c, ops=FLOAT_OPS) -> tuple:
    """A horizontal position ``(zn, ze)`` of standard deviation ``sd`` at ``tau`` after the delayed state.

    ``c`` is ``u (6), d, q_acc, q_bias, zn, ze, sd, tau, an, ae, gate2, initialised, big_t``: ``d``
    the covariance's propagation interval (none if not positive), ``big_t`` the output's lead
    over the delayed state (s). Returns the state, ``u``, ``applied``, ``yn`` and ``ye``.
    """
    u, (d, qa, qb, zn, ze, sd, tau, an, ae, gate2, initialised, big_t) = c[:6], c[6:]
    xd0, xd1, xd2, xd3 = s[XD:XD + 4]
    b0, b1 = s[B:B + 2]
    h2 = 0.5 * tau * tau
    yn = zn - (xd0 + xd1 * tau + h2 * (an - b0))
    ye = ze - (xd2 + xd3 * tau + h2 * (ae - b1))
    u = ops.cond(d > 0.0, _propagate3, _kept, (u, d, qa, qb))
    phv, sv = _gain3(u, 1.0, tau, -h2, sd * sd)
    y2 = yn * yn + ye * ye
    out = ops.cond((initialised < 0.5) | (y2 > gate2 * sv), _not_applied, _h_applied,
                   (s, u, phv, sv, yn, ye, big_t, ops))
    return (*out, yn, ye)


def fuse_h_vel(s, c, ops=FLOAT_OPS) -> tuple:
    """A horizontal velocity ``(zn, ze)`` of variance ``r`` (no propagation: the position's went first).

    ``c`` is ``u (6), zn, ze, r, tau, an, ae, gate2, big_t``; returns as :func:`fuse_h_pos`.
    """
    u, (zn, ze, r, tau, an, ae, gate2, big_t) = c[:6], c[6:]
    yn = zn - (s[XD + 1] + tau * (an - s[B]))
    ye = ze - (s[XD + 3] + tau * (ae - s[B + 1]))
    phv, sv = _gain3(u, 0.0, 1.0, -tau, r)
    out = ops.cond(yn * yn + ye * ye > gate2 * sv, _not_applied, _h_applied, (s, u, phv, sv, yn, ye, big_t, ops))
    return (*out, yn, ye)


def fuse_v_pos(s, c, ops=FLOAT_OPS) -> tuple:
    """A vertical position ``zd`` of standard deviation ``sd``.

    ``c`` is ``u (10), d, q_acc, q_bias, q_offset, zd, sd, tau, ad, gate2, initialised, big_t``;
    returns the state, ``u``, ``applied`` and ``y``.
    """
    u, (d, qa, qb, qo, zd, sd, tau, ad, gate2, initialised, big_t) = c[:10], c[10:]
    h2 = 0.5 * tau * tau
    y = zd - (s[XD + 4] + s[XD + 5] * tau + h2 * (ad - s[B + 2]))
    u = ops.cond(d > 0.0, _propagate4, _kept, (u, d, qa, qb, qo))
    phv, sv = _gain4(u, 1.0, tau, -h2, 0.0, sd * sd)
    out = ops.cond((initialised < 0.5) | (y * y > gate2 * sv), _not_applied, _v_applied, (s, u, phv, sv, y, big_t, ops))
    return (*out, y)


def fuse_v_vel(s, c, ops=FLOAT_OPS) -> tuple:
    """A vertical velocity ``zd`` of variance ``r``: ``c`` is ``u (10), zd, r, tau, ad, gate2, big_t``."""
    u, (zd, r, tau, ad, gate2, big_t) = c[:10], c[10:]
    y = zd - (s[XD + 5] + tau * (ad - s[B + 2]))
    phv, sv = _gain4(u, 0.0, 1.0, -tau, 0.0, r)
    out = ops.cond(y * y > gate2 * sv, _not_applied, _v_applied, (s, u, phv, sv, y, big_t, ops))
    return (*out, y)


def fuse_baro(s, c, ops=FLOAT_OPS) -> tuple:
    """A barometer altitude ``alt`` (AMSL) of variance ``r``, ``home_alt`` the NED origin's altitude.

    ``c`` is ``u (10), d, q_acc, q_bias, q_offset, alt, home_alt, r, tau, ad, gate2, offset_set,
    big_t``; returns the state, ``u``, ``applied`` and ``y``.
    """
    u, (d, qa, qb, qo, alt, home_alt, r, tau, ad, gate2, offset_set, big_t) = c[:10], c[10:]
    h2 = 0.5 * tau * tau
    pd = s[XD + 4] + s[XD + 5] * tau + h2 * (ad - s[B + 2])
    y = alt - (home_alt - pd + s[OFFSET])
    u = ops.cond(d > 0.0, _propagate4, _kept, (u, d, qa, qb, qo))
    phv, sv = _gain4(u, -1.0, -tau, h2, 1.0, r)
    out = ops.cond((offset_set < 0.5) | (y * y > gate2 * sv), _not_applied, _v_applied, (s, u, phv, sv, y, big_t, ops))
    return (*out, y)


def _kept(u, *args):
    return u


def _not_applied(s, u, *args):
    return (*s, *u, 0.0)


def _propagate3(u, d, qa, qb):
    p00, p01, p02, p11, p12, p22 = u
    c = -0.5 * d * d
    r00 = p00 + d * p01 + c * p02
    r01 = p01 + d * p11 + c * p12
    r02 = p02 + d * p12 + c * p22
    r11 = p11 - d * p12
    r12 = p12 - d * p22
    d2 = d * d
    d3 = d2 * d
    return (
        r00 + d * r01 + c * r02 + qa * d3 / 3.0 + qb * d3 * d2 / 20.0,
        r01 - d * r02 + qa * d2 / 2.0 + qb * d2 * d2 / 8.0,
        r02 - qb * d3 / 6.0,
        r11 - d * r12 + qa * d + qb * d3 / 3.0,
        r12 - qb * d2 / 2.0,
        p22 + qb * d,
    )


def _propagate4(u, d, qa, qb, qo):
    p00, p01, p02, p03, p11, p12, p13, p22, p23, p33 = u
    c = -0.5 * d * d
    r00 = p00 + d * p01 + c * p02
    r01 = p01 + d * p11 + c * p12
    r02 = p02 + d * p12 + c * p22
    r03 = p03 + d * p13 + c * p23
    r11 = p11 - d * p12
    r12 = p12 - d * p22
    r13 = p13 - d * p23
    d2 = d * d
    d3 = d2 * d
    return (
        r00 + d * r01 + c * r02 + qa * d3 / 3.0 + qb * d3 * d2 / 20.0,
        r01 - d * r02 + qa * d2 / 2.0 + qb * d2 * d2 / 8.0,
        r02 - qb * d3 / 6.0,
        r03,
        r11 - d * r12 + qa * d + qb * d3 / 3.0,
        r12 - qb * d2 / 2.0,
        r13,
        p22 + qb * d,
        p23,
        p33 + qo * d,
    )


def _gain3(u, h0, h1, h2, r):
    p00, p01, p02, p11, p12, p22 = u
    a = p00 * h0 + p01 * h1 + p02 * h2
    b = p01 * h0 + p11 * h1 + p12 * h2
    c = p02 * h0 + p12 * h1 + p22 * h2
    return (a, b, c), h0 * a + h1 * b + h2 * c + r


def _gain4(u, h0, h1, h2, h3, r):
    p00, p01, p02, p03, p11, p12, p13, p22, p23, p33 = u
    a = p00 * h0 + p01 * h1 + p02 * h2 + p03 * h3
    b = p01 * h0 + p11 * h1 + p12 * h2 + p13 * h3
    c = p02 * h0 + p12 * h1 + p22 * h2 + p23 * h3
    e = p03 * h0 + p13 * h1 + p23 * h2 + p33 * h3
    return (a, b, c, e), h0 * a + h1 * b + h2 * c + h3 * e + r


def _h_applied(s, u, phv, sv, yn, ye, big_t, ops):
    """Horizontal measurement update of the covariance (variances kept >= _MIN_VAR), then the state correction."""
    a, b, c = phv
    ka, kb, kc = a / sv, b / sv, c / sv
    p00, p01, p02, p11, p12, p22 = u
    p00 = p00 - ka * a
    p11 = p11 - kb * b
    p22 = p22 - kc * c
    u = (ops.maximum(p00, _MIN_VAR), p01 - ka * b, p02 - ka * c, ops.maximum(p11, _MIN_VAR), p12 - kb * c,
         ops.maximum(p22, _MIN_VAR))
    c1 = kb + kc * -big_t
    c0 = ka + kb * big_t - 0.5 * kc * big_t * big_t
    x = list(s)
    x[XD] = x[XD] + ka * yn
    x[XD + 1] = x[XD + 1] + kb * yn
    x[XD + 2] = x[XD + 2] + ka * ye
    x[XD + 3] = x[XD + 3] + kb * ye
    x[B] = x[B] + kc * yn
    x[B + 1] = x[B + 1] + kc * ye
    x[XO] = x[XO] + c0 * yn
    x[XO + 1] = x[XO + 1] + c1 * yn
    x[XO + 2] = x[XO + 2] + c0 * ye
    x[XO + 3] = x[XO + 3] + c1 * ye
    return (*x, *u, 1.0)


def _v_applied(s, u, phv, sv, y, big_t, ops):
    """Vertical measurement update of the covariance (variances kept >= _MIN_VAR), then the state correction."""
    a, b, c, e = phv
    ka, kb, kc, ke = a / sv, b / sv, c / sv, e / sv
    p00, p01, p02, p03, p11, p12, p13, p22, p23, p33 = u
    p00 = p00 - ka * a
    p11 = p11 - kb * b
    p22 = p22 - kc * c
    p33 = p33 - ke * e
    u = (ops.maximum(p00, _MIN_VAR), p01 - ka * b, p02 - ka * c, p03 - ka * e, ops.maximum(p11, _MIN_VAR),
         p12 - kb * c, p13 - kb * e, ops.maximum(p22, _MIN_VAR), p23 - kc * e, ops.maximum(p33, _MIN_VAR))
    x = list(s)
    x[XD + 4] = x[XD + 4] + ka * y
    x[XD + 5] = x[XD + 5] + kb * y
    x[B + 2] = x[B + 2] + kc * y
    x[OFFSET] = x[OFFSET] + ke * y
    x[XO + 4] = x[XO + 4] + (ka + kb * big_t - 0.5 * kc * big_t * big_t) * y
    x[XO + 5] = x[XO + 5] + (kb - kc * big_t) * y
    return (*x, *u, 1.0)


# ---------------------------------------------------------------------- interpreted forms
def _on_state(function, name: str):
    def interpreted(state, *c) -> tuple:
        _check(state)
        r = function(state, c)
        state[:] = array("d", r[:N_STATE])
        return r[N_STATE:]

    interpreted.__name__ = interpreted.__qualname__ = name
    interpreted.__doc__ = f"Interpreted kernel step: :func:`{function.__name__}` on a state buffer."
    return interpreted


h_pos_python = _on_state(fuse_h_pos, "h_pos_python")
h_vel_python = _on_state(fuse_h_vel, "h_vel_python")
v_pos_python = _on_state(fuse_v_pos, "v_pos_python")
v_vel_python = _on_state(fuse_v_vel, "v_vel_python")
baro_python = _on_state(fuse_baro, "baro_python")
mag_python = _on_state(mag_heading, "mag_python")


def advance_python(state, inputs, horizon: int, t_next: int | None, moved) -> int | None:
    """Interpreted :func:`advance`."""
    _check(state)
    last = None
    while inputs:
        t0, t1, dt, an, ae, ad, m = inputs[0]
        if t1 > horizon or (t_next is not None and t_next < t1):
            break
        adjust = m is not moved
        state[XD:XD + 6] = array("d", delayed_step(state, (dt, an, ae, ad, 1.0 if adjust else 0.0,
                                                           moved[0], m[0], moved[1], m[1])))
        inputs.popleft()
        last = t1
    return last


def imu_sample(accel, gyro) -> tuple | None:
    """``(ax, ay, az, gx, gy, gz)`` if both are three numbers inside the limits, else None."""
    try:
        ax, ay, az = accel
        gx, gy, gz = gyro
        ok = (-ACC_LIMIT < ax < ACC_LIMIT and -ACC_LIMIT < ay < ACC_LIMIT and -ACC_LIMIT < az < ACC_LIMIT
              and -GYRO_LIMIT < gx < GYRO_LIMIT and -GYRO_LIMIT < gy < GYRO_LIMIT and -GYRO_LIMIT < gz < GYRO_LIMIT)
    except (TypeError, ValueError):
        return None
    return (ax, ay, az, gx, gy, gz) if ok else None


def _check(state, consts=None) -> None:
    if len(state) != N_STATE or (consts is not None and len(consts) != N_CONSTS):
        raise ValueError(f"the kernel needs {N_STATE} state values and {N_CONSTS} consts")


def step_python(consts, state, dt, accel, gyro) -> tuple | None:
    """Interpreted :func:`step`."""
    _check(state, consts)
    sample = imu_sample(accel, gyro)
    if sample is None:
        return None
    r = imu_step(consts, state, (dt, *sample))
    state[:] = array("d", r[:N_STATE])
    an, ae, ad, finite, e0, e1, e2 = r[N_STATE:]
    return an, ae, ad, _packed(r, finite, e0, e1, e2)


def output_step_python(state) -> tuple:
    """Interpreted :func:`output_step`."""
    _check(state)
    finite, e0, e1, e2 = output(state)
    return _packed(state, finite, e0, e1, e2)


def _packed(s, finite, e0, e1, e2) -> tuple:
    return (finite != 0.0, (s[XO], s[XO + 2], s[XO + 4]), (s[XO + 1], s[XO + 3], s[XO + 5]),
            (s[Q], s[Q + 1], s[Q + 2], s[Q + 3]), (e0, e1, e2), (s[RATE], s[RATE + 1], s[RATE + 2]),
            (s[BG], s[BG + 1], s[BG + 2]))


def accel_bias_python(state) -> tuple:
    """Interpreted :func:`accel_bias_step`."""
    _check(state)
    return accel_bias(state)


def history_attitude_python(hist, t_us: int, corr: tuple) -> tuple | None:
    """Interpreted :func:`history_attitude`."""
    if not hist or t_us < hist[0][0]:
        return None
    i = len(hist) - 1
    while i > 0 and hist[i][0] > t_us:
        i -= 1
    t0, q0, c0 = hist[i]
    if t0 < t_us and i + 1 < len(hist):
        t1, q1, c1 = hist[i + 1]
        return history_blend((*q0, *c0, *q1, *c1, *corr, (t_us - t0) / (t1 - t0), 1.0, float(c1 is not c0),
                              float(c0 is not corr)))
    if c0 is corr:
        return q0
    return history_blend((*q0, *c0, *q0, *c0, *corr, 0.0, 0.0, 0.0, 1.0))


def pose_python(state, hist, t_m: int, aw, ax, ay, az, gate2, k, ki, corr: tuple, err2, dt) -> tuple | None:
    """Interpreted :func:`pose_step`."""
    q_then = history_attitude_python(hist, t_m, corr)
    if q_then is None:
        return None
    return pose_attitude_python(state, aw, ax, ay, az, *q_then, gate2, k, ki, *corr, err2, dt)


def rotate_python(state, *c) -> tuple:
    """Interpreted :func:`rotate_step`."""
    _check(state)
    r = rotate(state, c)
    state[:] = array("d", r[:N_STATE])
    return r[N_STATE:]


def pose_attitude_python(state, *c) -> tuple:
    """Interpreted :func:`pose_attitude_step`."""
    _check(state)
    r = pose_attitude(state, c)
    state[:] = array("d", r[:N_STATE])
    return r[N_STATE:]


# ---------------------------------------------------------------------- code generation
def _imu_flat(v, ops):
    return imu_step(v[:N_CONSTS], v[N_CONSTS:N_CONSTS + N_STATE], v[N_CONSTS + N_STATE:], ops)


def _on_flat(function):
    def flat(v, ops):
        return function(v[:N_STATE], v[N_STATE:], ops)

    return flat


# The numbers after the state of each state-updating function, by name (as its docstring lists them).
_U3 = tuple(f"u{i}" for i in range(6))
_U4 = tuple(f"u{i}" for i in range(10))
_CORR = ("cw", "cx", "cy", "cz")
_ON_STATE = {
    "rotate": ("rotate_step", ("rx", "ry", "rz", "ki", "ex", "ey", "ez", "with_bias", *_CORR),
               "the new correction product"),
    "pose_attitude": ("pose_attitude_step", ("aw", "ax", "ay", "az", "bw", "bx", "by", "bz", "gate2", "k", "ki", *_CORR,
                                             "err2", "dt"), "(cw, cx, cy, cz, applied, e2, err2)"),
    "fuse_h_pos": ("h_pos_step", (*_U3, "d", "q_acc", "q_bias", "zn", "ze", "sd", "tau", "an", "ae", "gate2",
                                  "initialised", "big_t"), "(u..., applied, yn, ye)"),
    "fuse_h_vel": ("h_vel_step", (*_U3, "zn", "ze", "r", "tau", "an", "ae", "gate2", "big_t"), "(u..., applied, yn, ye)"),
    "fuse_v_pos": ("v_pos_step", (*_U4, "d", "q_acc", "q_bias", "q_offset", "zd", "sd", "tau", "ad", "gate2",
                                  "initialised", "big_t"), "(u..., applied, y)"),
    "fuse_v_vel": ("v_vel_step", (*_U4, "zd", "r", "tau", "ad", "gate2", "big_t"), "(u..., applied, y)"),
    "fuse_baro": ("baro_step", (*_U4, "d", "q_acc", "q_bias", "q_offset", "alt", "home_alt", "r", "tau", "ad", "gate2",
                                "offset_set", "big_t"), "(u..., applied, y)"),
    "mag_heading": ("mag_step", ("mx", "my", "mz", "decl", "gate", "has_last", "dt", "tau", "ki", *_CORR),
                    "(cw, cx, cy, cz, status, err)"),
}
_TRACED = {"rotate": rotate, "pose_attitude": pose_attitude, "fuse_h_pos": fuse_h_pos, "fuse_h_vel": fuse_h_vel,
           "fuse_v_pos": fuse_v_pos, "fuse_v_vel": fuse_v_vel, "fuse_baro": fuse_baro, "mag_heading": mag_heading}


def _on_state_function(kernel: str) -> b.Function:
    """``NAME(state, *numbers) -> results``: the kernel on the state (updated in place) and the numbers."""
    name, numbers, returns = _ON_STATE[kernel]
    return b.Function(
        name, f"{name}(state, {', '.join(numbers)})\n-> {returns}\n\n"
        f"firmware_py.estimation.kernel.{kernel}: state updated in place.",
        params=(b.Buffer("state", N_STATE, writable=True), *(b.Number(n) for n in numbers)),
        calls=(b.Call(kernel, (b.Part("state"), *(b.Part(n) for n in numbers)),
                      stores=(("state", 0, b.Out(kernel, 0, N_STATE)),)),),
        result=b.Floats(b.Out(kernel, N_STATE, None)))


def _packed_output(state, out, at: int) -> b.Pack:
    """``(finite, position, velocity, quaternion, euler, rate, gyro_bias)`` of a state and :func:`output`'s results."""
    return b.Pack((b.Bool(out(at)), b.Floats(state(0, indices=(XO, XO + 2, XO + 4))),
                   b.Floats(state(0, indices=(XO + 1, XO + 3, XO + 5))), b.Floats(state(Q, 4)), b.Floats(out(at + 1, 3)),
                   b.Floats(state(RATE, 3)), b.Floats(state(BG, 3))))


def _imu_functions() -> tuple:
    def new_state(start, size=1, indices=None):
        return b.Out("imu_step", start, size, indices)

    def bias_state(start, size=1, indices=None):
        return b.In("output", start, size, indices)

    step_doc = ("step(consts, state, dt, accel, gyro) -> (an, ae, ad, output) or None\n\n"
                "One firmware_py.estimation.kernel.imu_step: state is updated in place; output is\n"
                "(finite, position, velocity, quaternion, euler, rate, gyro_bias). None (state untouched)\n"
                "unless accel and gyro are three numbers each inside ACC_LIMIT and GYRO_LIMIT.")
    return (
        b.Function(
            "step", step_doc,
            params=(b.Buffer("consts", N_CONSTS), b.Buffer("state", N_STATE, writable=True), b.Number("dt"),
                    b.Numbers("accel", 3, bound=ACC_LIMIT), b.Numbers("gyro", 3, bound=GYRO_LIMIT)),
            calls=(b.Call("imu_step", (b.Part("consts"), b.Part("state"), b.Part("dt"), b.Part("accel"),
                                       b.Part("gyro")), stores=(("state", 0, new_state(0, N_STATE)),)),),
            result=b.Pack((b.Float(new_state(N_STATE)), b.Float(new_state(N_STATE + 1)), b.Float(new_state(N_STATE + 2)),
                           _packed_output(new_state, new_state, N_STATE + 3)))),
        b.Function(
            "output_step", "output_step(state) -> (finite, position, velocity, quaternion, euler, rate, gyro_bias)"
            "\n\nfirmware_py.estimation.kernel.output on a state buffer.",
            params=(b.Buffer("state", N_STATE),), calls=(b.Call("output", (b.Part("state"),)),),
            result=_packed_output(bias_state, lambda start, size=1: b.Out("output", start, size), 0)),
        b.Function(
            "accel_bias_step", "accel_bias_step(state) -> (x, y, z)\n\n"
            "firmware_py.estimation.kernel.accel_bias on a state buffer.",
            params=(b.Buffer("state", N_STATE),), calls=(b.Call("accel_bias", (b.Part("state"),)),),
            result=b.Floats(b.Out("accel_bias", 0, 3))),
    )


def _history_functions() -> tuple:
    pose_numbers = ("aw", "ax", "ay", "az", "gate2", "k", "ki")
    return (
        b.Function(
            "history_attitude", "history_attitude(hist, t_us, corr) -> q or None\n\n"
            "The attitude at t_us from hist, entries (t, q, c) in time order, carried forward by the\n"
            "corrections since (firmware_py.estimation.kernel.history_blend); None before the history.",
            params=(b.Object("hist"), b.Integer("t_us"), b.Numbers("corr", 4)),
            lookups=(b.HistoryLookup("q", "hist", "t_us", "corr", "history_blend"),),
            result=b.Floats(b.Part("q"))),
        b.Function(
            "pose_step", "pose_step(state, hist, t_m, aw, ax, ay, az, gate2, k, ki, corr, err2, dt)\n"
            "-> (cw, cx, cy, cz, applied, e2, err2) or None\n\n"
            "history_attitude(hist, t_m, corr) then pose_attitude_step with it; None (state untouched)\n"
            "if t_m is before the history.",
            params=(b.Buffer("state", N_STATE, writable=True), b.Object("hist"), b.Integer("t_m"),
                    *(b.Number(n) for n in pose_numbers), b.Numbers("corr", 4), b.Number("err2"), b.Number("dt")),
            lookups=(b.HistoryLookup("q", "hist", "t_m", "corr", "history_blend"),),
            calls=(b.Call("pose_attitude", (b.Part("state"), *(b.Part(n) for n in pose_numbers[:4]), b.Part("q"),
                                            *(b.Part(n) for n in pose_numbers[4:]), b.Part("corr"), b.Part("err2"),
                                            b.Part("dt")),
                          stores=(("state", 0, b.Out("pose_attitude", 0, N_STATE)),)),),
            result=b.Floats(b.Out("pose_attitude", N_STATE, None))),
        b.Function(
            "advance", "advance(state, inputs, horizon, t_next, moved) -> t1 or None\n\n"
            "Run firmware_py.estimation.kernel.delayed_step over the leading steps (t0, t1, dt, an, ae, ad,\n"
            "moved) of inputs while t1 <= horizon and (t_next is None or t1 <= t_next), removing them:\n"
            "state updated in place; returns the t1 of the last one run (None if none).",
            params=(b.Buffer("state", N_STATE, writable=True), b.Object("inputs"), b.Integer("horizon"),
                    b.Integer("t_next", optional=True), b.Numbers("moved", 2)),
            loop=b.Drain("delayed_step", "state", N_STATE, "inputs", item_size=7, time_index=1, limit="horizon",
                         next_limit="t_next", numbers=(2, 6), marker="moved", marker_index=6, marker_size=2,
                         store_at=XD)),
    )


EXTENSION = b.Extension(
    module="firmware_py.estimation._native", source=Path(__file__).with_name("_native.c"), what="the estimator kernel",
    header="""Generated by `python -m firmware_py.codegen` from firmware_py/estimation/kernel.py:
do not edit. Compile without floating-point contraction (-ffp-contract=off) so that the
results are bit-identical to the interpreted estimator.""",
    kernels=(b.Kernel("imu_step", _imu_flat, N_CONSTS + N_STATE + _N_FRAME), b.Kernel("output", output, N_STATE),
             b.Kernel("accel_bias", accel_bias, N_STATE), b.Kernel("history_blend", history_blend, 24),
             b.Kernel("delayed_step", _on_flat(delayed_step), N_STATE + 9),
             *(b.Kernel(k, _on_flat(_TRACED[k]), N_STATE + len(_ON_STATE[k][1])) for k in _ON_STATE)),
    functions=(*_imu_functions(), *_history_functions(), *(_on_state_function(k) for k in _ON_STATE)),
)
"""The compiled extension: its traced functions and its Python functions (see :mod:`firmware_py.codegen.bindings`)."""

NATIVE = EXTENSION.load()
"""The compiled kernel, or None (then the interpreted forms run)."""

step = NATIVE.step if NATIVE is not None else step_python
"""``step(consts, state, dt, accel, gyro) -> (an, ae, ad, output) or None``: one :func:`imu_step`.

``state`` is updated in place; ``output`` is ``(finite, position, velocity, quaternion,
euler, rate, gyro_bias)``. None, the state untouched, unless :func:`imu_sample` accepts the
samples."""

output_step = NATIVE.output_step if NATIVE is not None else output_step_python
"""``output_step(state) -> output``: :func:`output` on the state, packed as by :func:`step`."""

accel_bias_step = NATIVE.accel_bias_step if NATIVE is not None else accel_bias_python
"""``accel_bias_step(state) -> (x, y, z)``: :func:`accel_bias` (m/s^2, FRD)."""

history_attitude = NATIVE.history_attitude if NATIVE is not None else history_attitude_python
"""``history_attitude(hist, t_us, corr) -> q or None``: the best estimate of the attitude at an earlier instant.

``hist`` holds each frame's ``(t_us, q, c)``, ``c`` the product of the world-frame
corrections made up to then; the corrections since (``corr c^-1``) apply on the left, and an
instant between two entries is interpolated (:func:`history_blend`)."""

pose_step = NATIVE.pose_step if NATIVE is not None else pose_python
"""``pose_step(state, hist, t_m, aw, ax, ay, az, gate2, k, ki, corr, err2, dt) -> results or None``:
:func:`history_attitude` at ``t_m`` (``corr`` the correction product, a tuple), then
:func:`pose_attitude_step` with it; None, the state untouched, before the history."""

rotate_step = NATIVE.rotate_step if NATIVE is not None else rotate_python
"""``rotate_step(state, rx, ry, rz, ki, ex, ey, ez, with_bias, cw, cx, cy, cz) -> (cw, cx, cy, cz)``:
one :func:`rotate`, ``state`` updated in place."""

pose_attitude_step = NATIVE.pose_attitude_step if NATIVE is not None else pose_attitude_python
"""``pose_attitude_step(state, aw, ..., dt) -> (cw, cx, cy, cz, applied, e2, err2)``: one :func:`pose_attitude`."""

advance = NATIVE.advance if NATIVE is not None else advance_python
"""``advance(state, inputs, horizon, t_next, moved) -> t1 or None``: :func:`delayed_step` over buffered steps.

``inputs`` (a deque) holds ``(t0, t1, dt, an, ae, ad, moved_then)``; the leading ones run and
are removed while ``t1 <= horizon`` and (unless ``t_next`` is None) ``t1 <= t_next``. A step
whose ``moved_then`` is not the object ``moved`` is adjusted by the difference. ``state`` is
updated in place; returns the ``t1`` of the last step run (None if none ran)."""

h_pos_step = NATIVE.h_pos_step if NATIVE is not None else h_pos_python
"""``h_pos_step(state, *c) -> (u..., applied, yn, ye)``: one :func:`fuse_h_pos`, ``state`` updated in place."""
h_vel_step = NATIVE.h_vel_step if NATIVE is not None else h_vel_python
"""``h_vel_step(state, *c) -> (u..., applied, yn, ye)``: one :func:`fuse_h_vel`."""
v_pos_step = NATIVE.v_pos_step if NATIVE is not None else v_pos_python
"""``v_pos_step(state, *c) -> (u..., applied, y)``: one :func:`fuse_v_pos`."""
v_vel_step = NATIVE.v_vel_step if NATIVE is not None else v_vel_python
"""``v_vel_step(state, *c) -> (u..., applied, y)``: one :func:`fuse_v_vel`."""
baro_step = NATIVE.baro_step if NATIVE is not None else baro_python
"""``baro_step(state, *c) -> (u..., applied, y)``: one :func:`fuse_baro`."""
mag_step = NATIVE.mag_step if NATIVE is not None else mag_python
"""``mag_step(state, *c) -> (cw, cx, cy, cz, status, err)``: one :func:`mag_heading`."""


def generate_c() -> str:
    """The C source of ``firmware_py.estimation._native`` for the current kernel."""
    return EXTENSION.generate_c()
