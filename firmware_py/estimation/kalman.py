"""Covariance of one axis of the position filter, propagated lazily in closed form.

The axis state is ``(p, v, b)`` (position, velocity, acceleration bias), and vertically
also ``o`` (barometer offset), which the dynamics do not touch::

    p' = v,   v' = a - b + w_a,   b' = w_b,   o' = w_o

The transition over ``dt`` is ``F(dt) = [[1, dt, -dt^2/2], [0, 1, -dt], [0, 0, 1]]``: it
does not depend on the input and ``F(a) F(b) = F(a + b)``, so the covariance is propagated
only to the instant of a measurement, in one step however long the interval. The process
noise is the exact discretisation of the white noises above. The matrices are stored as
flat upper triangles and every operation is unrolled (plain floats: a few microseconds).
"""

from __future__ import annotations

__all__ = ["Cov3", "Cov4"]

_MIN_VAR = 1e-12


class Cov3:
    """Covariance of ``(p, v, b)``, upper triangle ``(p00, p01, p02, p11, p12, p22)``.

    Parameters
    ----------
    variances : tuple of float
        Initial diagonal.
    time_us : int
        Instant of the initial covariance.
    """

    __slots__ = ("u", "time_us", "q_acc", "q_bias")

    def __init__(self, variances: tuple[float, float, float], time_us: int = 0) -> None:
        a, b, c = variances
        self.u = (a, 0.0, 0.0, b, 0.0, c)
        self.time_us = time_us
        self.q_acc = 0.0
        self.q_bias = 0.0

    def set_noise(self, acc_psd: float, bias_psd: float, offset_psd: float = 0.0) -> None:
        """Process-noise power spectral densities (squares of the noise densities)."""
        self.q_acc = acc_psd
        self.q_bias = bias_psd

    def variance(self, index: int) -> float:
        """Variance of one state at :attr:`time_us`."""
        return self.u[(0, 3, 5)[index]]

    def propagate_to(self, time_us: int) -> None:
        """Propagate to ``time_us`` (no-op if not later)."""
        d = (time_us - self.time_us) * 1e-6
        if d <= 0.0:
            return
        self.time_us = time_us
        p00, p01, p02, p11, p12, p22 = self.u
        c = -0.5 * d * d
        r00 = p00 + d * p01 + c * p02
        r01 = p01 + d * p11 + c * p12
        r02 = p02 + d * p12 + c * p22
        r11 = p11 - d * p12
        r12 = p12 - d * p22
        d2 = d * d
        d3 = d2 * d
        qa = self.q_acc
        qb = self.q_bias
        self.u = (
            r00 + d * r01 + c * r02 + qa * d3 / 3.0 + qb * d3 * d2 / 20.0,
            r01 - d * r02 + qa * d2 / 2.0 + qb * d2 * d2 / 8.0,
            r02 - qb * d3 / 6.0,
            r11 - d * r12 + qa * d + qb * d3 / 3.0,
            r12 - qb * d2 / 2.0,
            p22 + qb * d,
        )

    def position_variance_at(self, time_us: int) -> float:
        """Position variance propagated to ``time_us``, without storing it."""
        d = (time_us - self.time_us) * 1e-6
        p00, p01, p02, p11, p12, p22 = self.u
        if d <= 0.0:
            return p00
        c = -0.5 * d * d
        d2 = d * d
        d3 = d2 * d
        return (
            p00 + 2.0 * d * p01 + 2.0 * c * p02 + d2 * p11 + 2.0 * d * c * p12 + c * c * p22
            + self.q_acc * d3 / 3.0 + self.q_bias * d3 * d2 / 20.0
        )

    def gain(self, h0: float, h1: float, h2: float, r: float) -> tuple[tuple[float, float, float], float]:
        """``P h^T`` and the innovation variance ``h P h^T + r`` of a scalar measurement."""
        p00, p01, p02, p11, p12, p22 = self.u
        a = p00 * h0 + p01 * h1 + p02 * h2
        b = p01 * h0 + p11 * h1 + p12 * h2
        c = p02 * h0 + p12 * h1 + p22 * h2
        return (a, b, c), h0 * a + h1 * b + h2 * c + r

    def apply(self, ph: tuple[float, float, float], s: float) -> tuple[float, float, float]:
        """Measurement update with the output of :meth:`gain`; returns the Kalman gain."""
        a, b, c = ph
        ka, kb, kc = a / s, b / s, c / s
        p00, p01, p02, p11, p12, p22 = self.u
        p00 -= ka * a
        p11 -= kb * b
        p22 -= kc * c
        if p00 < _MIN_VAR or p11 < _MIN_VAR or p22 < _MIN_VAR:
            p00, p11, p22 = max(p00, _MIN_VAR), max(p11, _MIN_VAR), max(p22, _MIN_VAR)
        self.u = (p00, p01 - ka * b, p02 - ka * c, p11, p12 - kb * c, p22)
        return ka, kb, kc

    def reset_state(self, index: int, variance: float) -> None:
        """Forget one state's correlations and set its variance (after a state reset)."""
        u = list(self.u)
        rows = ((0, 1, 2), (1, 3, 4), (2, 4, 5))[index]
        for k in rows:
            u[k] = 0.0
        u[rows[index]] = variance
        self.u = tuple(u)


class Cov4:
    """Covariance of ``(p, v, b, o)``, upper triangle
    ``(p00, p01, p02, p03, p11, p12, p13, p22, p23, p33)``.

    Parameters
    ----------
    variances : tuple of float
        Initial diagonal.
    time_us : int
        Instant of the initial covariance.
    """

    __slots__ = ("u", "time_us", "q_acc", "q_bias", "q_offset")

    def __init__(self, variances: tuple[float, float, float, float], time_us: int = 0) -> None:
        a, b, c, d = variances
        self.u = (a, 0.0, 0.0, 0.0, b, 0.0, 0.0, c, 0.0, d)
        self.time_us = time_us
        self.q_acc = 0.0
        self.q_bias = 0.0
        self.q_offset = 0.0

    def set_noise(self, acc_psd: float, bias_psd: float, offset_psd: float = 0.0) -> None:
        """Process-noise power spectral densities (squares of the noise densities)."""
        self.q_acc = acc_psd
        self.q_bias = bias_psd
        self.q_offset = offset_psd

    def variance(self, index: int) -> float:
        """Variance of one state at :attr:`time_us`."""
        return self.u[(0, 4, 7, 9)[index]]

    def propagate_to(self, time_us: int) -> None:
        """Propagate to ``time_us`` (no-op if not later)."""
        d = (time_us - self.time_us) * 1e-6
        if d <= 0.0:
            return
        self.time_us = time_us
        p00, p01, p02, p03, p11, p12, p13, p22, p23, p33 = self.u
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
        qa = self.q_acc
        qb = self.q_bias
        self.u = (
            r00 + d * r01 + c * r02 + qa * d3 / 3.0 + qb * d3 * d2 / 20.0,
            r01 - d * r02 + qa * d2 / 2.0 + qb * d2 * d2 / 8.0,
            r02 - qb * d3 / 6.0,
            r03,
            r11 - d * r12 + qa * d + qb * d3 / 3.0,
            r12 - qb * d2 / 2.0,
            r13,
            p22 + qb * d,
            p23,
            p33 + self.q_offset * d,
        )

    def gain(
        self, h0: float, h1: float, h2: float, h3: float, r: float
    ) -> tuple[tuple[float, float, float, float], float]:
        """``P h^T`` and the innovation variance ``h P h^T + r`` of a scalar measurement."""
        p00, p01, p02, p03, p11, p12, p13, p22, p23, p33 = self.u
        a = p00 * h0 + p01 * h1 + p02 * h2 + p03 * h3
        b = p01 * h0 + p11 * h1 + p12 * h2 + p13 * h3
        c = p02 * h0 + p12 * h1 + p22 * h2 + p23 * h3
        e = p03 * h0 + p13 * h1 + p23 * h2 + p33 * h3
        return (a, b, c, e), h0 * a + h1 * b + h2 * c + h3 * e + r

    def apply(self, ph: tuple[float, float, float, float], s: float) -> tuple[float, float, float, float]:
        """Measurement update with the output of :meth:`gain`; returns the Kalman gain."""
        a, b, c, e = ph
        ka, kb, kc, ke = a / s, b / s, c / s, e / s
        p00, p01, p02, p03, p11, p12, p13, p22, p23, p33 = self.u
        p00 -= ka * a
        p11 -= kb * b
        p22 -= kc * c
        p33 -= ke * e
        if p00 < _MIN_VAR or p11 < _MIN_VAR or p22 < _MIN_VAR or p33 < _MIN_VAR:
            p00, p11, p22, p33 = (max(v, _MIN_VAR) for v in (p00, p11, p22, p33))
        self.u = (p00, p01 - ka * b, p02 - ka * c, p03 - ka * e, p11, p12 - kb * c, p13 - kb * e,
                  p22, p23 - kc * e, p33)
        return ka, kb, kc, ke

    def reset_state(self, index: int, variance: float) -> None:
        """Forget one state's correlations and set its variance (after a state reset)."""
        u = list(self.u)
        rows = ((0, 1, 2, 3), (1, 4, 5, 6), (2, 5, 7, 8), (3, 6, 8, 9))[index]
        for k in rows:
            u[k] = 0.0
        u[rows[index]] = variance
        self.u = tuple(u)
