"""Environment: steady wind, Dryden-type turbulence and discrete gusts, seeded.

Turbulence follows the first-order (Gauss-Markov) form of the Dryden low-altitude model
(MIL-F-8785C): each NED component is an exactly discretised AR(1) process with standard
deviation ``sigma`` and correlation time ``L / V``. The second-order lateral and vertical
Dryden filters are approximated by first-order ones (documented in docs/model.md).
Discrete gusts use the standard 1 - cos shape.
"""

from __future__ import annotations

import math
import random
from array import array
from dataclasses import dataclass, field

__all__ = ["Gust", "Wind", "WindConfig"]


@dataclass(frozen=True)
class Gust:
    """A 1 - cos gust: the wind adds ``peak_ned_m_s`` at mid-gust, zero at its ends."""

    start_s: float
    duration_s: float
    peak_ned_m_s: tuple[float, float, float]

    def __post_init__(self) -> None:
        values = (self.start_s, self.duration_s, *self.peak_ned_m_s)
        if len(self.peak_ned_m_s) != 3 or not all(math.isfinite(v) for v in values) or self.duration_s <= 0:
            raise ValueError(f"gust needs finite start, positive duration and a 3-vector, got {self!r}")


MAX_WIND_M_S = 100.0
"""Largest steady wind component or turbulence sigma accepted (m/s)."""


@dataclass(frozen=True)
class WindConfig:
    """Wind: steady NED vector, turbulence intensities and length scale, and gusts.

    Attributes
    ----------
    steady_ned_m_s : tuple of float
        Mean wind (the velocity of the air, NED).
    turbulence_sigma_m_s : tuple of float
        Standard deviation of the turbulence per NED axis (0 disables it).
    turbulence_length_m : float
        Dryden length scale; the correlation time is length / max(mean wind speed, 1 m/s).
    update_rate_hz : float
        Rate at which the turbulence process is sampled (held in between).
    gusts : tuple of Gust
    """

    steady_ned_m_s: tuple[float, float, float] = (0.0, 0.0, 0.0)
    turbulence_sigma_m_s: tuple[float, float, float] = (0.0, 0.0, 0.0)
    turbulence_length_m: float = 50.0
    update_rate_hz: float = 100.0
    gusts: tuple[Gust, ...] = field(default_factory=tuple)

    def __post_init__(self) -> None:
        for name in ("steady_ned_m_s", "turbulence_sigma_m_s"):
            vec = getattr(self, name)
            if len(vec) != 3 or not all(isinstance(v, (int, float)) and math.isfinite(v) for v in vec):
                raise ValueError(f"wind {name} must be three finite numbers, got {vec!r}")
        if any(s < 0 for s in self.turbulence_sigma_m_s):
            raise ValueError("wind turbulence sigma must be >= 0")
        if max(map(abs, (*self.steady_ned_m_s, *self.turbulence_sigma_m_s))) > MAX_WIND_M_S:
            raise ValueError(f"wind components and turbulence sigmas are limited to {MAX_WIND_M_S:g} m/s "
                             "(a hurricane is 33 m/s)")
        if not (self.turbulence_length_m > 0 and self.update_rate_hz > 0):
            raise ValueError("wind turbulence length and update rate must be positive")

    @classmethod
    def authors(cls) -> "WindConfig":
        """The authors' model: band-limited white noise of covariance (0.1, 0.01, 0.01) at 0.1 s."""
        return cls(turbulence_sigma_m_s=(math.sqrt(0.1), math.sqrt(0.01), math.sqrt(0.01)),
                   turbulence_length_m=1.0, update_rate_hz=10.0)


class Wind:
    """Seeded wind generator; :meth:`at` is called with non-decreasing times."""

    def __init__(self, config: WindConfig | None = None, seed: int = 0) -> None:
        self.config = config or WindConfig()
        self._rng = random.Random(seed)
        self._turb = [0.0, 0.0, 0.0]
        self._next_update_s = 0.0
        steady = math.sqrt(sum(v * v for v in self.config.steady_ned_m_s))
        dt = 1.0 / self.config.update_rate_hz
        tau = self.config.turbulence_length_m / max(steady, 1.0)
        self._phi = math.exp(-dt / tau)
        self._drive = math.sqrt(1.0 - self._phi * self._phi)
        self._active = any(s > 0 for s in self.config.turbulence_sigma_m_s)
        self.constant_ned_m_s: tuple[float, float, float] | None = (
            None if self._active or self.config.gusts else tuple(float(v) for v in self.config.steady_ned_m_s))
        """The air velocity when it never changes (no turbulence, no gusts), else None."""
        sig = self.config.turbulence_sigma_m_s
        if self._active:
            self._turb = [s * self._rng.gauss(0.0, 1.0) for s in sig]
        self._held: tuple[float, float, float] | None = None  # turbulence without gusts: the value until the update
        self._series: tuple | None = None  # (held value, steps, its samples) of the last series()

    def series(self, t_s: float, h_s: float, steps: int) -> tuple[array, float]:
        """:meth:`at` at ``t_s``, ``t_s + h_s``, ... (``steps`` times, the times summed as written).

        Returns the samples as one flat array of doubles (NED triples) and the time after the
        last; while the turbulence holds its value the same array is returned again.
        """
        held = self._held
        if held is not None:
            t = t_s
            for _ in range(steps - 1):
                t += h_s
            if t < self._next_update_s:  # every sample is the held one
                cached = self._series
                if cached is None or cached[0] is not held or cached[1] != steps:
                    cached = self._series = (held, steps, array("d", held * steps))
                return cached[2], t + h_s
        out, at, t = [], self.at, t_s
        for _ in range(steps):
            held = self._held  # while it holds (turbulence without gusts), at() would return it
            out += held if held is not None and t < self._next_update_s else at(t)
            t += h_s
        return array("d", out), t

    def at(self, t_s: float) -> tuple[float, float, float]:
        """Air velocity (NED, m/s) at time ``t_s``."""
        held = self._held
        if held is not None and t_s < self._next_update_s:
            return held
        cfg = self.config
        if self._active:
            sig = cfg.turbulence_sigma_m_s
            while t_s >= self._next_update_s:
                self._next_update_s += 1.0 / cfg.update_rate_hz
                g = self._rng.gauss
                phi, drive = self._phi, self._drive
                v0, v1, v2 = self._turb
                self._turb = [phi * v0 + drive * sig[0] * g(0.0, 1.0), phi * v1 + drive * sig[1] * g(0.0, 1.0),
                              phi * v2 + drive * sig[2] * g(0.0, 1.0)]
        wn = cfg.steady_ned_m_s[0] + self._turb[0]
        we = cfg.steady_ned_m_s[1] + self._turb[1]
        wd = cfg.steady_ned_m_s[2] + self._turb[2]
        for gust in cfg.gusts:
            phase = (t_s - gust.start_s) / gust.duration_s
            if 0.0 < phase < 1.0:
                k = 0.5 * (1.0 - math.cos(2.0 * math.pi * phase))
                wn += k * gust.peak_ned_m_s[0]
                we += k * gust.peak_ned_m_s[1]
                wd += k * gust.peak_ned_m_s[2]
        if self._active and not cfg.gusts:
            self._held = (wn, we, wd)
        return (wn, we, wd)
