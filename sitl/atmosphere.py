"""International Standard Atmosphere (ISO 2533 / ICAO), troposphere layer.

Pure functions of altitude above mean sea level. The troposphere has a constant
temperature lapse rate of 6.5 K per geopotential kilometre from 288.15 K and 101 325 Pa
at sea level, and reaches up to 11 km geopotential altitude (about 11.02 km geometric);
altitudes from -5 km up to that limit are accepted. Functions take *geometric* altitude
(what ``Home.alt_m - down_m`` is) unless ``geopotential=True``.

A barometer's "pressure altitude" is :func:`altitude_from_pressure` with the standard
sea-level pressure; in this simulated world the atmosphere is exactly ISA, so pressure
altitude equals true altitude AMSL.
"""

from __future__ import annotations

import math

__all__ = [
    "EARTH_RADIUS_M",
    "G0_M_S2",
    "LAPSE_RATE_K_M",
    "R_AIR_J_KG_K",
    "SEA_LEVEL_DENSITY_KG_M3",
    "SEA_LEVEL_PRESSURE_PA",
    "SEA_LEVEL_TEMPERATURE_K",
    "TROPOPAUSE_GEOPOTENTIAL_M",
    "altitude_from_pressure",
    "density_kg_m3",
    "geometric_altitude_m",
    "geopotential_altitude_m",
    "pressure_pa",
    "temperature_k",
]

SEA_LEVEL_PRESSURE_PA = 101325.0
SEA_LEVEL_TEMPERATURE_K = 288.15
LAPSE_RATE_K_M = 0.0065
G0_M_S2 = 9.80665
R_AIR_J_KG_K = 287.05287
EARTH_RADIUS_M = 6356766.0  # ISA nominal radius for geopotential altitude
TROPOPAUSE_GEOPOTENTIAL_M = 11000.0
SEA_LEVEL_DENSITY_KG_M3 = SEA_LEVEL_PRESSURE_PA / (R_AIR_J_KG_K * SEA_LEVEL_TEMPERATURE_K)

_MIN_GEOPOTENTIAL_M = -5000.0
_EXPONENT = G0_M_S2 / (LAPSE_RATE_K_M * R_AIR_J_KG_K)  # 5.25588
_INV_EXPONENT = 1.0 / _EXPONENT


def geopotential_altitude_m(geometric_m: float) -> float:
    """Geopotential altitude ``H = r z / (r + z)`` of a geometric altitude ``z`` (m)."""
    return EARTH_RADIUS_M * geometric_m / (EARTH_RADIUS_M + geometric_m)


def geometric_altitude_m(geopotential_m: float) -> float:
    """Geometric altitude ``z = r H / (r - H)`` of a geopotential altitude ``H`` (m)."""
    return EARTH_RADIUS_M * geopotential_m / (EARTH_RADIUS_M - geopotential_m)


def _h(altitude_m: float, geopotential: bool) -> float:
    if geopotential or not -1e5 < altitude_m < 1e5:
        h = altitude_m
    else:
        h = EARTH_RADIUS_M * altitude_m / (EARTH_RADIUS_M + altitude_m)
    if not _MIN_GEOPOTENTIAL_M <= h <= TROPOPAUSE_GEOPOTENTIAL_M:
        raise ValueError(
            f"altitude {altitude_m!r} m is outside the ISA troposphere "
            f"[{_MIN_GEOPOTENTIAL_M:g}, {TROPOPAUSE_GEOPOTENTIAL_M:g}] m geopotential"
        )
    return h


def temperature_k(altitude_m: float, *, geopotential: bool = False) -> float:
    """ISA air temperature (K) at an altitude AMSL (m).

    Raises
    ------
    ValueError
        If the altitude is not finite or outside the troposphere.
    """
    return SEA_LEVEL_TEMPERATURE_K - LAPSE_RATE_K_M * _h(altitude_m, geopotential)


def pressure_pa(altitude_m: float, *, geopotential: bool = False) -> float:
    """ISA static pressure (Pa) at an altitude AMSL (m).

    Raises
    ------
    ValueError
        If the altitude is not finite or outside the troposphere.
    """
    theta = 1.0 - LAPSE_RATE_K_M * _h(altitude_m, geopotential) / SEA_LEVEL_TEMPERATURE_K
    return SEA_LEVEL_PRESSURE_PA * theta**_EXPONENT


def density_kg_m3(altitude_m: float, *, geopotential: bool = False) -> float:
    """ISA air density (kg/m^3) at an altitude AMSL (m), from the ideal-gas law."""
    h = _h(altitude_m, geopotential)
    t = SEA_LEVEL_TEMPERATURE_K - LAPSE_RATE_K_M * h
    return SEA_LEVEL_PRESSURE_PA * (t / SEA_LEVEL_TEMPERATURE_K) ** _EXPONENT / (R_AIR_J_KG_K * t)


def altitude_from_pressure(
    pressure: float, *, sea_level_pa: float = SEA_LEVEL_PRESSURE_PA, geopotential: bool = False
) -> float:
    """Altitude AMSL (m) at which the ISA pressure equals ``pressure`` (Pa).

    Parameters
    ----------
    pressure : float
        Static pressure, Pa.
    sea_level_pa : float, optional
        Reference (QNH) pressure; the standard 101 325 Pa gives the pressure altitude.
    geopotential : bool, optional
        Return geopotential instead of geometric altitude.

    Raises
    ------
    ValueError
        If the pressure is not positive and finite or lies outside the troposphere.
    """
    if not (pressure > 0.0 and sea_level_pa > 0.0) or math.isinf(pressure) or math.isinf(sea_level_pa):
        raise ValueError(f"pressure must be positive and finite, got {pressure!r} (QNH {sea_level_pa!r})")
    h = SEA_LEVEL_TEMPERATURE_K / LAPSE_RATE_K_M * (1.0 - (pressure / sea_level_pa) ** _INV_EXPONENT)
    if not _MIN_GEOPOTENTIAL_M <= h <= TROPOPAUSE_GEOPOTENTIAL_M:
        raise ValueError(f"pressure {pressure!r} Pa is outside the ISA troposphere")
    return h if geopotential else EARTH_RADIUS_M * h / (EARTH_RADIUS_M - h)
