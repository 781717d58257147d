"""Reference governor for the paper's figure-8: reshape a reference the actuators cannot fly exactly.

Tracking the vertical figure-8 ``h = A1 sin(w t)``, ``up = A2 sin(2 w t)`` exactly needs a
roll angle ``phi = atan2(a_h, g + a_up)`` whose second derivative, divided by the thrust,
sets the moving-mass displacement ``upsilon = J phi'' / (2 m n)`` (``n`` the specific thrust).
Near the top of the curve the thrust is lowest while ``phi`` turns fastest, and the harmonics
of ``phi`` are amplified by ``k^2`` in ``phi''``, so the displacement and its rate grow
steeply with ``w``: for the reference airframe, exact tracking of A = 1 m ends near
w = 1.08 rad/s (mass travel) and the servo slew binds earlier.

Most of that demand comes from a few millimetres of high harmonics of the path. The governor
(:func:`shape_figure8`) adds small odd harmonics (3 w, 5 w, ...) to the lateral axis and even
ones (4 w, 6 w, ...) to the vertical, and adjusts the fundamentals, choosing the corrections
that are closest to the nominal curve (least RMS path deviation, analytic over one period)
under the feasibility check's own limits (travel with servo-lag compensation, slew, thrust
range and tilt, with a small extra margin): a constrained least-squares problem in the
harmonics' amplitudes (SLSQP), on the planar flatness model of the vertical plane, which is
exact there (heading held, no pitch or yaw torque). The result is a
:class:`ShapedFigure8`, sampled like any reference; the pre-flight check then runs on it, so
what is accepted is what is flown. Its ``deviation_rms_m`` and ``deviation_max_m`` say how far
it leaves the nominal curve (a bound to add to the tracking error against the nominal path).

Only the vertical plane is shaped; a reference whose nominal demands are within the limits is
left as it is (the paper mission at w = 0.4 rad/s is unchanged, bit for bit).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

from .trajectory import Figure8, TrajectoryPoint

__all__ = ["SHAPE_MARGIN", "Shaping", "ShapedFigure8", "shape_figure8"]

#: Extra margin on every limit the optimiser uses (the ramps and the sampling of the check need it).
SHAPE_MARGIN = 0.15
#: Lateral (odd) and vertical (even) harmonics the governor may use, in multiples of w.
LATERAL_HARMONICS = (1, 3, 5, 7, 9)
VERTICAL_HARMONICS = (2, 4, 6, 8)
_SAMPLES = 256


@dataclass(frozen=True)
class Shaping:
    """The governor's corrections per axis: ``((k, (beta_1, ..., beta_J)), ...)``, the amplitude of the
    ``k w`` harmonic being ``sum_j beta_j e^j`` at envelope ``e``; the deviations are those at ``e = 1``."""

    lateral: tuple[tuple[int, tuple[float, ...]], ...]
    vertical: tuple[tuple[int, tuple[float, ...]], ...]
    deviation_rms_m: float
    deviation_max_m: float


class ShapedFigure8(Figure8):
    """A :class:`Figure8` with the governor's harmonic corrections, scheduled on its envelope.

    ``p(t) = nominal(t) + sum_k C_k(e(t)) sin(k w t) axis_k`` with ``C_k(e) = sum_j beta_kj e^j``
    the correction the governor found for the curve at amplitude ``e A`` (fitted over the
    ramp's levels), so the ramps are shaped as well as the full-amplitude loops.
    """

    def __init__(self, centre_ned_m, amplitude_lateral_m, amplitude_second_m, omega_rad_s, loops, plane,
                 heading_rad, ramp_s, shaping: Shaping) -> None:
        super().__init__(centre_ned_m, amplitude_lateral_m, amplitude_second_m, omega_rad_s, loops, plane,
                         heading_rad, ramp_s)
        self.shaping = shaping
        self.deviation_rms_m = shaping.deviation_rms_m
        self.deviation_max_m = shaping.deviation_max_m
        w = self.omega
        self._terms = tuple((axis, k * w, beta) for axis, part in ((self.h_axis, shaping.lateral),
                                                                   (self.v_axis, shaping.vertical))
                            for k, beta in part if any(beta))

    def sample(self, t_s: float) -> TrajectoryPoint:
        """The nominal sample plus the corrections (Faa di Bruno through the envelope, Leibniz with the carrier)."""
        base = super().sample(t_s)
        if t_s <= 0.0 or t_s >= self.duration_s:
            return base
        e0, e1, e2, e3, e4 = self.envelope(t_s)
        add = [[0.0, 0.0, 0.0] for _ in range(5)]
        for axis, kw, beta in self._terms:
            c0 = c1 = c2 = c3 = c4 = 0.0  # C and its first four derivatives in e, at e0
            for j, b in enumerate(beta, start=1):
                c0 += b * e0 ** j
                c1 += b * j * e0 ** (j - 1)
                if j >= 2:
                    c2 += b * j * (j - 1) * e0 ** (j - 2)
                if j >= 3:
                    c3 += b * j * (j - 1) * (j - 2) * e0 ** (j - 3)
                if j >= 4:
                    c4 += b * j * (j - 1) * (j - 2) * (j - 3) * e0 ** (j - 4)
            p0, p1 = c0, c1 * e1
            p2 = c2 * e1 * e1 + c1 * e2
            p3 = c3 * e1 ** 3 + 3.0 * c2 * e1 * e2 + c1 * e3
            p4 = c4 * e1 ** 4 + 6.0 * c3 * e1 * e1 * e2 + c2 * (3.0 * e2 * e2 + 4.0 * e1 * e3) + c1 * e4
            s, c = math.sin(kw * t_s), math.cos(kw * t_s)
            u0, u1, u2, u3, u4 = s, kw * c, -kw * kw * s, -kw ** 3 * c, kw ** 4 * s
            q = (p0 * u0, p0 * u1 + p1 * u0, p0 * u2 + 2.0 * p1 * u1 + p2 * u0,
                 p0 * u3 + 3.0 * (p1 * u2 + p2 * u1) + p3 * u0,
                 p0 * u4 + 4.0 * (p1 * u3 + p3 * u1) + 6.0 * p2 * u2 + p4 * u0)
            for n in range(5):
                for i in range(3):
                    add[n][i] += q[n] * axis[i]
        parts = (base.position, base.velocity, base.acceleration, base.jerk, base.snap)
        out = [tuple(a + b for a, b in zip(part, extra)) for part, extra in zip(parts, add)]
        return TrajectoryPoint(*out, yaw=base.yaw, yaw_rate=base.yaw_rate, yaw_accel=base.yaw_accel)


def _demands(np, lateral, vertical, w, g, jxx, m, tau_s, theta, freqs):
    """Planar flatness over one period: (upsilon with lag compensation, its rate, specific thrust, tilt)."""
    ky = np.asarray(LATERAL_HARMONICS, dtype=float)
    kz = np.asarray(VERTICAL_HARMONICS, dtype=float)
    a_h = -(lateral * (ky * w) ** 2) @ np.sin(np.outer(ky, theta))
    a_up = -(vertical * (kz * w) ** 2) @ np.sin(np.outer(kz, theta))
    up = g + a_up
    phi = np.arctan2(a_h, up)
    n = np.hypot(a_h, up)
    spectrum = np.fft.fft(phi)
    phi_dd = np.real(np.fft.ifft(spectrum * (1j * freqs) ** 2))
    ups = jxx * phi_dd / (2.0 * m * n)
    rate = np.real(np.fft.ifft(np.fft.fft(ups) * (1j * freqs)))
    return ups + tau_s * rate, rate, n, np.abs(np.arctan2(np.abs(a_h), up))


def shape_figure8(amplitude_lateral_m: float, amplitude_second_m: float, omega_rad_s: float, plane: str, airframe,
                  limits, max_deviation_m: float) -> Shaping | None:
    """The governor's corrections for a figure-8 the actuators cannot fly exactly (None: none needed or none found).

    Parameters
    ----------
    amplitude_lateral_m, amplitude_second_m, omega_rad_s : float
        The nominal curve.
    plane : str
        Only ``"vertical"`` is shaped.
    airframe : Airframe
        The nominal airframe.
    limits : FeasibilityLimits
        The check's margins (the governor keeps :data:`SHAPE_MARGIN` inside them).
    max_deviation_m : float
        Largest RMS path deviation accepted; None is returned beyond it.
    """
    if plane != "vertical" or max_deviation_m <= 0.0:
        return None
    jxx = airframe.hover_inertia_kg_m2()[0]
    key = (float(amplitude_lateral_m), float(amplitude_second_m), float(omega_rad_s), airframe.gravity_m_s2, jxx,
           airframe.moving_mass_kg, airframe.total_mass_kg, airframe.servo_time_constant_s, airframe.servo_slew_m_s,
           airframe.mass_travel_m, airframe.max_thrust_n, airframe.thrust_coeff_n_s2 * airframe.rotor_efficiency,
           airframe.rotor_speed_min_rad_s, limits.thrust_min_frac, limits.thrust_max_frac, limits.tilt_max_rad,
           limits.travel_frac, limits.slew_frac, float(max_deviation_m))
    return _shape(key)


#: Envelope levels the corrections are solved at (the ramps pass through them), and the fit's degree.
LEVELS = (0.2, 0.3, 0.4, 0.5, 0.55, 0.6, 0.65, 0.7, 0.75, 0.8, 0.85, 0.9, 0.95, 1.0)
DEGREE = 8


@functools.lru_cache(maxsize=256)
def _shape(key: tuple) -> Shaping | None:
    import numpy as np

    a1, a2, w = key[:3]
    max_dev = key[-1]
    solved = []
    for level in LEVELS:
        delta = _solve(key, level * a1, level * a2, w)
        if delta is False:
            return None
        solved.append(np.zeros(len(LATERAL_HARMONICS) + len(VERTICAL_HARMONICS)) if delta is None else delta)
    if not any(np.any(d) for d in solved):
        return None  # flyable as it is
    full = solved[-1]
    ny = len(LATERAL_HARMONICS)
    rms = math.sqrt(0.5 * float(np.sum(full ** 2)))
    if rms > max_dev:
        return None
    # C(e) = sum_j beta_j e^j through the solved levels (and 0 at e = 0), least squares.
    e = np.asarray(LEVELS)
    basis = np.column_stack([e ** j for j in range(1, DEGREE + 1)])
    beta = np.linalg.lstsq(basis, np.asarray(solved), rcond=None)[0]  # (DEGREE, harmonics)
    fitted = basis[-1] @ beta
    theta = np.linspace(0.0, 2.0 * math.pi, _SAMPLES, endpoint=False)
    k_y, k_z = np.asarray(LATERAL_HARMONICS), np.asarray(VERTICAL_HARMONICS)
    dev = np.hypot(fitted[:ny] @ np.sin(np.outer(k_y, theta)), fitted[ny:] @ np.sin(np.outer(k_z, theta)))
    rms = math.sqrt(0.5 * float(np.sum(fitted ** 2)))
    return Shaping(tuple((int(k), tuple(float(b) for b in beta[:, i])) for i, k in enumerate(LATERAL_HARMONICS)),
                   tuple((int(k), tuple(float(b) for b in beta[:, ny + i])) for i, k in enumerate(VERTICAL_HARMONICS)),
                   rms, float(dev.max()))


def _solve(key: tuple, a1: float, a2: float, w: float):
    """The least-deviation correction of the curve (a1, a2, w): None if none is needed, False if none is found."""
    import numpy as np
    from scipy.optimize import minimize

    (_, _, _, g, jxx, m, mass, tau_s, slew_m_s, travel_m, thrust_max_n, b, om_min, thr_min_frac, thr_max_frac,
     tilt_max, travel_frac, slew_frac, max_dev) = key
    keep = 1.0 - SHAPE_MARGIN
    travel = keep * travel_frac * travel_m
    slew = keep * slew_frac * slew_m_s if slew_m_s > 0.0 else math.inf
    n_lo = max(thr_min_frac * g, 2.0 * b * om_min * om_min / mass) / keep
    n_hi = keep * thr_max_frac * thrust_max_n / mass
    theta = np.linspace(0.0, 2.0 * math.pi, _SAMPLES, endpoint=False)
    freqs = np.fft.fftfreq(_SAMPLES, d=(2.0 * math.pi / w) / _SAMPLES) * 2.0 * math.pi
    ny = len(LATERAL_HARMONICS)
    nominal = np.zeros(ny + len(VERTICAL_HARMONICS))
    nominal[0], nominal[ny] = a1, a2

    def margins(x):
        ups, rate, n, tilt = _demands(np, x[:ny], x[ny:], w, g, jxx, m, tau_s, theta, freqs)
        parts = [travel - ups, travel + ups, n - n_lo, n_hi - n, tilt_max * keep - tilt]
        if math.isfinite(slew):
            parts += [slew - rate, slew + rate]
        return np.concatenate(parts)

    if margins(nominal).min() >= 0.0:
        return None
    result = minimize(lambda x: 0.5 * float(np.sum((x - nominal) ** 2)), nominal, method="SLSQP",
                      jac=lambda x: x - nominal, constraints=[{"type": "ineq", "fun": margins}],
                      options={"maxiter": 200, "ftol": 1e-12})
    x = result.x
    if not np.all(np.isfinite(x)) or margins(x).min() < -1e-6 or 0.5 * np.sum((x - nominal) ** 2) > 4 * max_dev ** 2:
        return False
    return x - nominal
