"""The estimator's position arithmetic, traced into the estimator kernel: the delayed filter and its fusions.

:func:`delayed_step` (one buffered IMU step of the delayed position and velocity) and
:func:`fuse_h_pos`, :func:`fuse_h_vel`, :func:`fuse_v_pos`, :func:`fuse_v_vel`,
:func:`fuse_baro` (a measurement's covariance propagation, gain and update, then the state
correction): scalar Python in the subset :mod:`firmware_py.codegen` traces, on the flat
buffers of :mod:`.kernel_layout` (:mod:`firmware_py.estimation.kernel` compiles and calls them).
"""

from __future__ import annotations

from firmware_py.codegen import FLOAT_OPS
from firmware_py.estimation.kalman import _MIN_VAR

from .kernel_layout import OFFSET, XD, XO, B

__all__ = ["delayed_step", "fuse_baro", "fuse_h_pos", "fuse_h_vel", "fuse_v_pos", "fuse_v_vel"]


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
# estimator's corrections, in that order; firmware_py.estimation.kalman holds the covariance).
# Each takes the axis covariance's upper triangle ``u`` and returns the state, the new ``u``,
# ``applied`` and the innovations: not applied (state unchanged but for the covariance's
# propagation) when the measurement is gated, the filter not initialised, or (barometer) the
# offset not set; the estimator then takes its rare path (resets) in Python.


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
