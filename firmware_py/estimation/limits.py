"""Range checks of the estimator's inputs: a sample outside them (or not finite) is garbage."""

from __future__ import annotations

__all__ = ["ALT_MAX_M", "ALT_MIN_M", "MAG_LIMIT", "MAG_MIN", "POS_LIMIT", "POS_MIN", "VEL_LIMIT", "ok3"]

MAG_LIMIT = 10.0  #: gauss
POS_LIMIT = 1.0e6  #: m
VEL_LIMIT = 300.0  #: m/s
ALT_MIN_M, ALT_MAX_M = -2000.0, 50000.0  #: m AMSL
# Negated limits as constants (a range check then costs no negation per sample).
MAG_MIN, POS_MIN = -MAG_LIMIT, -POS_LIMIT


def ok3(v: object, limit: float) -> bool:
    """Whether ``v`` is three numbers each strictly within ``(-limit, limit)`` (NaN fails)."""
    try:
        x, y, z = v
        return -limit < x < limit and -limit < y < limit and -limit < z < limit
    except (TypeError, ValueError):
        return False
