"""Covariance of one axis of the position filter, propagated lazily in closed form.

The axis state is ``(p, v, b)`` (position, velocity, acceleration bias), and vertically
also ``o`` (barometer offset), which the dynamics do not touch::

    p' = v,   v' = a - b + w_a,   b' = w_b,   o' = w_o

The transition over ``dt`` is ``F(dt) = [[1, dt, -dt^2/2], [0, 1, -dt], [0, 0, 1]]``: it
does not depend on the input and ``F(a) F(b) = F(a + b)``, so the covariance is propagated
only to the instant of a measurement, in one step however long the interval. The process
noise is the exact discretisation of the white noises above. The matrices are stored as
flat upper triangles. The propagation and the measurement updates themselves are traced
functions of :mod:`firmware_py.estimation.kernel` (compiled with the estimator's other
arithmetic); these classes hold the covariance between them and make the rare resets.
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

    def reset_state(self, index: int, variance: float) -> None:
        """Forget one state's correlations and set its variance (after a state reset)."""
        u = list(self.u)
        rows = ((0, 1, 2, 3), (1, 4, 5, 6), (2, 5, 7, 8), (3, 6, 8, 9))[index]
        for k in rows:
            u[k] = 0.0
        u[rows[index]] = variance
        self.u = tuple(u)
