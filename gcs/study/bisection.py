"""Bracketing and bisection of a pass/fail threshold: the largest value that still passes.

A :class:`Bisection` is a small state machine, pure and deterministic: :meth:`Bisection.next`
names the next value to probe, :meth:`Bisection.record` takes its verdict. It first brackets
the threshold (from a value believed to pass, steps up geometrically until a probe fails,
or down until one passes), then halves the bracket until it is no wider than the tolerance.
The answer is the largest value that passed (``lo``) with the smallest that failed above it
(``hi``). Because the probe sequence depends only on the verdicts, a study killed midway is
resumed by asking the same probes again: the campaign engine's journal answers those already
flown (:meth:`Bisection.replay` does the same from a table of verdicts).

Probes are rounded to :data:`GRID_DECIMALS` decimals, so a resumed study asks for exactly
the values it asked for before.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable, Mapping

__all__ = ["Bisection", "BisectionError", "GRID_DECIMALS", "bisect_threshold"]

#: Probes are rounded to this many decimals (0.001 rad/s), so that a resumed study asks for the same values.
GRID_DECIMALS = 3


class BisectionError(ValueError):
    """Bad bracketing parameters."""


@dataclass
class Bisection:
    """Find the largest ``x`` in ``[low, high]`` for which a monotone pass/fail test passes.

    Parameters
    ----------
    start : float
        First probe (a value expected to pass).
    tolerance : float
        Final bracket width (> 0, at least 0.002).
    low, high : float
        Search limits: nothing below ``low`` or above ``high`` is probed. If ``high`` passes,
        the answer is ``high`` (``hi`` stays None: no failure was found); if ``low`` fails, the
        answer is None.
    growth : float
        Bracketing factor (> 1): each step up multiplies the probe by it (each step down
        divides).

    Attributes
    ----------
    lo : float or None
        Largest value that passed so far.
    hi : float or None
        Smallest value that failed above ``lo``.
    verdicts : dict
        Every probe and its verdict, in probe order.
    """

    start: float
    tolerance: float
    low: float
    high: float
    growth: float = 1.25
    lo: float | None = None
    hi: float | None = None
    verdicts: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        for name in ("start", "tolerance", "low", "high", "growth"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                raise BisectionError(f"{name} must be a finite number, got {value!r}")
        if self.tolerance < 2 * 10.0 ** -GRID_DECIMALS:
            raise BisectionError(f"tolerance must be >= {2 * 10.0 ** -GRID_DECIMALS:g}, got {self.tolerance!r}")
        if self.growth <= 1.0:
            raise BisectionError(f"growth must be > 1, got {self.growth!r}")
        if not self.low <= self.start <= self.high:
            raise BisectionError(f"start {self.start!r} is outside [low {self.low!r}, high {self.high!r}]")

    # ------------------------------------------------------------------ the grid
    def _snap(self, x: float) -> float:
        return round(x, GRID_DECIMALS)

    # ------------------------------------------------------------------ the machine
    @property
    def done(self) -> bool:
        """True when the bracket is as narrow as the tolerance, or a search limit settled it."""
        return self.next() is None

    @property
    def answer(self) -> float | None:
        """The largest value found to pass (None if none did)."""
        return self.lo

    def next(self) -> float | None:
        """The next value to probe, or None when finished."""
        low, high = self._snap(self.low), self._snap(self.high)
        if self.lo is None and self.hi is None:
            return self._snap(self.start)
        if self.hi is None:  # everything so far passed: step up
            if self.lo >= high:
                return None
            return min(high, max(self._snap(self.lo * self.growth), self._snap(self.lo + self.tolerance)))
        if self.lo is None:  # everything so far failed: step down
            if self.hi <= low:
                return None
            return max(low, min(self._snap(self.hi / self.growth), self._snap(self.hi - self.tolerance)))
        if self.hi - self.lo <= self.tolerance * (1.0 + 1e-9):
            return None
        mid = self._snap(0.5 * (self.lo + self.hi))
        if mid <= self.lo or mid >= self.hi:  # the grid cannot split it further
            return None
        return mid

    def record(self, x: float, passed: bool) -> None:
        """Take the verdict of probe ``x`` (a pass raises ``lo``, a failure lowers ``hi``)."""
        x = self._snap(x)
        self.verdicts[x] = bool(passed)
        if passed:
            self.lo = x if self.lo is None else max(self.lo, x)
        else:
            self.hi = x if self.hi is None else min(self.hi, x)

    def replay(self, known: Mapping[float, bool]) -> float | None:
        """Feed the recorded verdicts for as long as the sequence asks for known values.

        Returns
        -------
        float or None
            The first value asked for that is not in ``known`` (None: finished).
        """
        table = {self._snap(k): v for k, v in known.items()}
        while True:
            x = self.next()
            if x is None or x not in table:
                return x
            self.record(x, table[x])


def bisect_threshold(passes: Callable[[float], bool], start: float, tolerance: float, low: float, high: float,
                     growth: float = 1.25) -> Bisection:
    """Run a :class:`Bisection` to the end with a callable test (one probe at a time)."""
    b = Bisection(start, tolerance, low, high, growth)
    while (x := b.next()) is not None:
        b.record(x, passes(x))
    return b
