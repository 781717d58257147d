"""Local tangent-plane conversions between NED metres and WGS-84 latitude/longitude.

An equirectangular projection about a home point with the WGS-84 meridian and
prime-vertical radii of curvature at home latitude: accurate to millimetres within a few
kilometres of home, which is the whole flight envelope of this vehicle.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

__all__ = ["Home", "ned_to_geodetic", "geodetic_to_ned"]

_WGS84_A_M = 6378137.0
_WGS84_E2 = 6.69437999014e-3


@dataclass(frozen=True, slots=True)
class Home:
    """The NED origin: WGS-84 latitude and longitude in degrees, altitude AMSL in metres."""

    lat_deg: float = 47.397742
    lon_deg: float = 8.545594
    alt_m: float = 488.0

    def __post_init__(self) -> None:
        for name, value, limit in (("lat_deg", self.lat_deg, 89.0), ("lon_deg", self.lon_deg, 180.0)):
            if not math.isfinite(value) or abs(value) > limit:
                raise ValueError(f"home {name} must be finite and within +-{limit}, got {value!r}")
        if not math.isfinite(self.alt_m) or not -500.0 <= self.alt_m <= 9000.0:
            raise ValueError(f"home alt_m must be within [-500, 9000] m, got {self.alt_m!r}")

    def radii_m(self) -> tuple[float, float]:
        """(north metres per radian of latitude, east metres per radian of longitude)."""
        s = math.sin(math.radians(self.lat_deg))
        w = math.sqrt(1.0 - _WGS84_E2 * s * s)
        meridian = _WGS84_A_M * (1.0 - _WGS84_E2) / (w * w * w)
        normal = _WGS84_A_M / w
        return meridian, normal * math.cos(math.radians(self.lat_deg))


def ned_to_geodetic(home: Home, north_m: float, east_m: float, down_m: float) -> tuple[float, float, float]:
    """Latitude (deg), longitude (deg) and altitude AMSL (m) of a NED point."""
    rn, re = home.radii_m()
    return (
        home.lat_deg + math.degrees(north_m / rn),
        home.lon_deg + math.degrees(east_m / re),
        home.alt_m - down_m,
    )


def geodetic_to_ned(home: Home, lat_deg: float, lon_deg: float, alt_m: float) -> tuple[float, float, float]:
    """NED metres of a WGS-84 point (inverse of :func:`ned_to_geodetic`)."""
    rn, re = home.radii_m()
    return (
        math.radians(lat_deg - home.lat_deg) * rn,
        math.radians(lon_deg - home.lon_deg) * re,
        home.alt_m - alt_m,
    )
