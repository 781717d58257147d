"""Reference trajectories: hover, take-off, land, waypoint paths and the figure-8 family.

Every reference is a pure function of time: :meth:`Reference.sample` returns a
:class:`TrajectoryPoint` (NED position and its derivatives up to snap, yaw and its first
two derivatives) in plain Python floats, cheap enough to call every control step. Before
``t = 0`` a reference returns its start, after ``duration_s`` its end (at rest).

The smooth pieces use the degree-9 "smootherstep" ``s(tau)`` whose first four derivatives
vanish at both ends, so position is continuous up to snap wherever pieces join.
"""

from __future__ import annotations

import functools
import math
from array import array
from typing import NamedTuple, Sequence

from .kernel import figure8, figure8_envelope, smoothstep9

__all__ = [
    "TrajectoryError",
    "TrajectoryPoint",
    "Reference",
    "Hover",
    "TakeOff",
    "Land",
    "WaypointPath",
    "Figure8",
    "paper_figure8",
    "smoothstep9",
    "DEFAULT_RAMP_PERIODS",
]

_ZERO3 = (0.0, 0.0, 0.0)
_TWO_PI = 2.0 * math.pi


class TrajectoryError(ValueError):
    """A reference was given parameters it cannot be built from (NaN, negative, ...)."""


class TrajectoryPoint(NamedTuple):
    """One sample of a reference (NED world frame, SI units).

    Attributes
    ----------
    position, velocity, acceleration, jerk, snap : tuple of float
        Frame-centre position (m) and its first four time derivatives, NED.
    yaw, yaw_rate, yaw_accel : float
        ZYX yaw (rad) and its first two derivatives.
    """

    position: tuple[float, float, float]
    velocity: tuple[float, float, float] = _ZERO3
    acceleration: tuple[float, float, float] = _ZERO3
    jerk: tuple[float, float, float] = _ZERO3
    snap: tuple[float, float, float] = _ZERO3
    yaw: float = 0.0
    yaw_rate: float = 0.0
    yaw_accel: float = 0.0


#: ``_point((position, velocity, acceleration, jerk, snap, yaw, yaw_rate, yaw_accel))`` builds a
#: :class:`TrajectoryPoint` from all eight fields at C speed, without the Python-level
#: ``__new__`` of a NamedTuple (about 0.3 us less; a reference is sampled every control step).
_point = functools.partial(tuple.__new__, TrajectoryPoint)


def _smoothstep9_integral(tau: float) -> float:
    """Integral of :func:`smoothstep9` from 0 to ``tau`` (``tau`` in [0, 1])."""
    return tau ** 6 * (21.0 + tau * (-60.0 + tau * (67.5 + tau * (-35.0 + 7.0 * tau))))


#: Default envelope time of a figure-8, in periods of its fundamental.
DEFAULT_RAMP_PERIODS = 3.0

#: Peak of s'(tau) (at tau = 1/2): a rest-to-rest move of length L in time T peaks at 2.46 L / T.
SMOOTHSTEP9_PEAK_RATE = 630.0 / 256.0


def _finite(name: str, value: float) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise TrajectoryError(f"{name} must be a number, got {value!r}")
    if not math.isfinite(value):
        raise TrajectoryError(f"{name} must be finite, got {value!r}")
    return float(value)


def _positive(name: str, value: float) -> float:
    value = _finite(name, value)
    if value <= 0.0:
        raise TrajectoryError(f"{name} must be positive, got {value!r}")
    return value


def _vector(name: str, value: Sequence[float]) -> tuple[float, float, float]:
    try:
        n, e, d = value
    except (TypeError, ValueError):
        raise TrajectoryError(f"{name} must be a 3-vector (north, east, down), got {value!r}") from None
    return (_finite(f"{name}[0]", n), _finite(f"{name}[1]", e), _finite(f"{name}[2]", d))


class Reference:
    """Base of all references: ``sample(t_s)`` and ``duration_s``."""

    duration_s: float = 0.0

    def sample(self, t_s: float) -> TrajectoryPoint:  # pragma: no cover - interface
        """The reference at time ``t_s`` (s since the reference started)."""
        raise NotImplementedError

    @property
    def start(self) -> TrajectoryPoint:
        """The first sample (where the vehicle must be when the reference starts)."""
        return self.sample(0.0)

    @property
    def end(self) -> TrajectoryPoint:
        """The last sample."""
        return self.sample(self.duration_s)


class Hover(Reference):
    """Hold a position and yaw.

    Parameters
    ----------
    position_ned_m : sequence of float
    yaw_rad : float
    duration_s : float
        How long the hold lasts (``math.inf`` for ever).
    """

    def __init__(self, position_ned_m: Sequence[float], yaw_rad: float = 0.0, duration_s: float = math.inf) -> None:
        self.position = _vector("position_ned_m", position_ned_m)
        self.yaw = _finite("yaw_rad", yaw_rad)
        if isinstance(duration_s, (int, float)) and duration_s == math.inf:
            self.duration_s = math.inf
        else:
            self.duration_s = _positive("duration_s", duration_s)
        self._point = TrajectoryPoint(self.position, yaw=self.yaw)

    def sample(self, t_s: float) -> TrajectoryPoint:
        """The hold point (the same at every time)."""
        return self._point


class _Profile1D:
    """Rest-to-rest move over ``distance`` with a smooth velocity ramp, cruise and ramp down.

    The velocity rises as ``v s(t / t_ramp)``, so it is C3 (position C4); the ramp time is set by
    the acceleration limit, the cruise speed by the speed limit (lowered for short moves).
    """

    __slots__ = ("distance", "speed", "t_ramp", "t_cruise", "duration")

    def __init__(self, distance: float, speed_max: float, accel_max: float) -> None:
        self.distance = distance
        if distance <= 0.0:
            self.speed = self.t_ramp = self.t_cruise = self.duration = 0.0
            return
        speed = speed_max
        t_ramp = SMOOTHSTEP9_PEAK_RATE * speed / accel_max
        if speed * t_ramp > distance:  # no room to cruise: lower the speed
            speed = math.sqrt(distance * accel_max / SMOOTHSTEP9_PEAK_RATE)
            t_ramp = SMOOTHSTEP9_PEAK_RATE * speed / accel_max
        self.speed = speed
        self.t_ramp = t_ramp
        self.t_cruise = max(distance / speed - t_ramp, 0.0)
        self.duration = 2.0 * t_ramp + self.t_cruise

    def __call__(self, t: float) -> tuple[float, float, float, float, float]:
        """Distance travelled and its first four derivatives at ``t``."""
        if self.duration == 0.0 or t <= 0.0:
            return 0.0, 0.0, 0.0, 0.0, 0.0
        if t >= self.duration:
            return self.distance, 0.0, 0.0, 0.0, 0.0
        v, tr = self.speed, self.t_ramp
        if t < tr:
            tau = t / tr
            s0, s1, s2, s3, _ = smoothstep9(tau)
            return v * tr * _smoothstep9_integral(tau), v * s0, v * s1 / tr, v * s2 / (tr * tr), v * s3 / (tr * tr * tr)
        t_down = tr + self.t_cruise
        if t <= t_down:
            return v * tr * 0.5 + v * (t - tr), v, 0.0, 0.0, 0.0
        tau = (self.duration - t) / tr  # mirror image of the ramp up
        s0, s1, s2, s3, _ = smoothstep9(tau)
        return (self.distance - v * tr * _smoothstep9_integral(tau), v * s0, -v * s1 / tr,
                v * s2 / (tr * tr), -v * s3 / (tr * tr * tr))


class _Segment:
    """A straight rest-to-rest segment from ``a`` to ``b`` with a smooth yaw change."""

    __slots__ = ("a", "unit", "profile", "yaw0", "dyaw", "duration")

    def __init__(self, a, b, yaw0, yaw1, speed_max, accel_max, yaw_rate_max):
        dn, de, dd = b[0] - a[0], b[1] - a[1], b[2] - a[2]
        length = math.sqrt(dn * dn + de * de + dd * dd)
        self.a = a
        self.unit = (dn / length, de / length, dd / length) if length > 0.0 else _ZERO3
        self.profile = _Profile1D(length, speed_max, accel_max)
        self.yaw0 = yaw0
        self.dyaw = math.remainder(yaw1 - yaw0, _TWO_PI)
        t_yaw = SMOOTHSTEP9_PEAK_RATE * abs(self.dyaw) / yaw_rate_max
        self.duration = max(self.profile.duration, t_yaw)

    def point(self, t: float) -> TrajectoryPoint:
        if self.profile.duration > 0.0 and self.duration > self.profile.duration:
            # Stretch the move in time so that it finishes with the yaw change.
            k = self.profile.duration / self.duration
            s0, s1, s2, s3, s4 = self.profile(t * k)
            s1, s2, s3, s4 = s1 * k, s2 * k * k, s3 * k * k * k, s4 * k * k * k * k
        else:
            s0, s1, s2, s3, s4 = self.profile(t)
        un, ue, ud = self.unit
        a = self.a
        if self.duration > 0.0 and self.dyaw != 0.0:
            y0, y1, y2, _, _ = smoothstep9(t / self.duration)
            dur = self.duration
            yaw = math.remainder(self.yaw0 + self.dyaw * y0, _TWO_PI)
            yaw_rate = self.dyaw * y1 / dur
            yaw_accel = self.dyaw * y2 / (dur * dur)
        else:
            yaw, yaw_rate, yaw_accel = self.yaw0, 0.0, 0.0
        return TrajectoryPoint(
            (a[0] + un * s0, a[1] + ue * s0, a[2] + ud * s0),
            (un * s1, ue * s1, ud * s1),
            (un * s2, ue * s2, ud * s2),
            (un * s3, ue * s3, ud * s3),
            (un * s4, ue * s4, ud * s4),
            yaw, yaw_rate, yaw_accel,
        )


class WaypointPath(Reference):
    """Straight rest-to-rest segments through waypoints, smooth up to snap.

    Each segment starts and ends at rest (so every joint is C4); along a segment the speed
    follows a smooth ramp, cruise and ramp down within the speed and acceleration limits,
    and the yaw turns smoothly (the shorter way) to the next waypoint's yaw.

    Parameters
    ----------
    waypoints : sequence of sequence of float
        At least one point ``(north, east, down)`` or ``(north, east, down, yaw)``; the first
        is the start. A waypoint without yaw keeps the previous yaw.
    speed_max_m_s, accel_max_m_s2, yaw_rate_max_rad_s : float
        Limits of the profile.
    yaw_rad : float
        Yaw at the start when the first waypoint has none.
    """

    def __init__(self, waypoints: Sequence[Sequence[float]], speed_max_m_s: float = 1.0,
                 accel_max_m_s2: float = 1.0, yaw_rate_max_rad_s: float = 0.5, yaw_rad: float = 0.0) -> None:
        speed = _positive("speed_max_m_s", speed_max_m_s)
        accel = _positive("accel_max_m_s2", accel_max_m_s2)
        yaw_rate = _positive("yaw_rate_max_rad_s", yaw_rate_max_rad_s)
        yaw = _finite("yaw_rad", yaw_rad)
        points: list[tuple[tuple[float, float, float], float]] = []
        try:
            rows = list(waypoints)
        except TypeError:
            raise TrajectoryError(f"waypoints must be a sequence of points, got {waypoints!r}") from None
        if not rows:
            raise TrajectoryError("a waypoint path needs at least one waypoint")
        for i, row in enumerate(rows):
            row = tuple(row)
            if len(row) == 4:
                yaw = _finite(f"waypoints[{i}] yaw", row[3])
                row = row[:3]
            points.append((_vector(f"waypoints[{i}]", row), yaw))
        self.waypoints = tuple(points)
        self._segments = [
            _Segment(a, b, ya, yb, speed, accel, yaw_rate)
            for (a, ya), (b, yb) in zip(points[:-1], points[1:])
        ]
        self._starts = []
        t = 0.0
        for seg in self._segments:
            self._starts.append(t)
            t += seg.duration
        self.duration_s = t
        self._first = TrajectoryPoint(points[0][0], yaw=points[0][1])
        self._last = TrajectoryPoint(points[-1][0], yaw=math.remainder(points[-1][1], _TWO_PI))

    def sample(self, t_s: float) -> TrajectoryPoint:
        """The path at ``t_s``."""
        if not self._segments or t_s <= 0.0:
            return self._first
        if t_s >= self.duration_s:
            return self._last
        starts = self._starts
        i = len(starts) - 1
        while starts[i] > t_s:
            i -= 1
        return self._segments[i].point(t_s - starts[i])


class TakeOff(WaypointPath):
    """Smooth vertical climb from the start position to an altitude, ending at rest.

    Parameters
    ----------
    start_ned_m : sequence of float
        Where the vehicle is (on the ground).
    altitude_m : float
        Target height above the NED origin (target down = ``-altitude_m``).
    climb_speed_m_s, accel_max_m_s2 : float
        Peak climb rate and acceleration.
    yaw_rad : float
    """

    def __init__(self, start_ned_m: Sequence[float], altitude_m: float, climb_speed_m_s: float = 0.5,
                 accel_max_m_s2: float = 1.0, yaw_rad: float = 0.0) -> None:
        start = _vector("start_ned_m", start_ned_m)
        target = (start[0], start[1], -_finite("altitude_m", altitude_m))
        if target[2] > start[2]:
            raise TrajectoryError(f"take-off altitude {altitude_m} m is below the start ({-start[2]:.3f} m)")
        super().__init__([start, target], climb_speed_m_s, accel_max_m_s2, 1.0, yaw_rad)


class Land(WaypointPath):
    """Smooth descent at a given rate down to the ground, ending at rest.

    The reference ends at ``ground_down_m`` (default 0: the ground at the NED origin). The
    frame centre rests ``gear_height`` above the ground, so the vehicle touches down while
    the reference still descends at close to the rate, and the reference then ends slightly
    below the resting height, which keeps the vehicle pressed on the ground.

    Parameters
    ----------
    start_ned_m : sequence of float
    descent_rate_m_s, accel_max_m_s2 : float
    ground_down_m : float
    yaw_rad : float
    """

    def __init__(self, start_ned_m: Sequence[float], descent_rate_m_s: float = 0.3, accel_max_m_s2: float = 0.5,
                 ground_down_m: float = 0.0, yaw_rad: float = 0.0) -> None:
        start = _vector("start_ned_m", start_ned_m)
        target = (start[0], start[1], _finite("ground_down_m", ground_down_m))
        if target[2] < start[2]:
            raise TrajectoryError("land: the ground is above the start position")
        super().__init__([start, target], descent_rate_m_s, accel_max_m_s2, 1.0, yaw_rad)


class Figure8(Reference):
    """A 1:2 Lissajous figure-8 in a vertical or horizontal plane with smooth entry and exit.

    ``p(t) = centre + e(t) (A1 sin(w t) h + A2 sin(2 w t) v)``, with ``h`` the horizontal
    axis to the right of a vehicle facing ``heading_rad`` and ``v`` the vertical (up) for
    ``plane="vertical"`` or the forward axis for ``plane="horizontal"``. The envelope ``e``
    rises from 0 to 1 over ``ramp_s`` with :func:`smoothstep9`, stays at 1 for ``loops``
    full periods ``2 pi / w`` and falls back to 0 over ``ramp_s``, so the vehicle starts and
    ends hovering at the centre and every derivative up to snap is continuous. With
    ``ramp_s = 0`` the curve starts and stops abruptly (the paper's reference).

    Parameters
    ----------
    centre_ned_m : sequence of float
    amplitude_lateral_m, amplitude_second_m : float
        ``A1`` (along ``h``) and ``A2`` (along ``v``), >= 0.
    omega_rad_s : float
        ``w`` > 0.
    loops : float
        Full periods at full amplitude, >= 0.
    plane : {"vertical", "horizontal"}
    heading_rad : float
        Yaw held during the manoeuvre; also orients the plane.
    ramp_s : float, optional
        Envelope rise and fall time; :data:`DEFAULT_RAMP_PERIODS` periods by default. A short
        ramp adds envelope-derivative terms of relative size ~ 1 / (ramp_s w) to the snap: at
        w = 1 rad/s a one-period ramp doubles the peak moving-mass speed of the vertical
        figure-8, three periods add 2 %.
    """

    def __init__(self, centre_ned_m: Sequence[float], amplitude_lateral_m: float = 1.0,
                 amplitude_second_m: float = 1.0, omega_rad_s: float = 0.4, loops: float = 1.0,
                 plane: str = "vertical", heading_rad: float = 0.0, ramp_s: float | None = None) -> None:
        self.centre = _vector("centre_ned_m", centre_ned_m)
        self.a1 = _finite("amplitude_lateral_m", amplitude_lateral_m)
        self.a2 = _finite("amplitude_second_m", amplitude_second_m)
        if self.a1 < 0.0 or self.a2 < 0.0:
            raise TrajectoryError("figure-8 amplitudes must be >= 0")
        self.omega = _positive("omega_rad_s", omega_rad_s)
        self.loops = _finite("loops", loops)
        if self.loops < 0.0:
            raise TrajectoryError(f"loops must be >= 0, got {loops!r}")
        if plane not in ("vertical", "horizontal"):
            raise TrajectoryError(f"plane must be 'vertical' or 'horizontal', got {plane!r}")
        self.plane = plane
        self.heading = _finite("heading_rad", heading_rad)
        period = _TWO_PI / self.omega
        self.ramp_s = DEFAULT_RAMP_PERIODS * period if ramp_s is None else _finite("ramp_s", ramp_s)
        if self.ramp_s < 0.0:
            raise TrajectoryError(f"ramp_s must be >= 0, got {ramp_s!r}")
        self.period_s = period
        self.duration_s = 2.0 * self.ramp_s + self.loops * period
        c, s = math.cos(self.heading), math.sin(self.heading)
        self.h_axis = (-s, c, 0.0)
        self.v_axis = (0.0, 0.0, -1.0) if plane == "vertical" else (c, s, 0.0)
        self._rest = TrajectoryPoint(self.centre, yaw=self.heading)
        # Per-sample constants: the carrier amplitudes of derivatives 1-4 (signs included; each
        # product grouped as sample() would evaluate it, so the samples are unchanged), the
        # envelope's ramp powers and the end of the full-amplitude part.
        w = self.omega
        w2 = 2.0 * w
        ww, ww2 = w * w, w2 * w2
        a1, a2 = self.a1, self.a2
        self._u_amp = (a1 * w, -a1 * ww, -a1 * ww * w, a1 * ww * ww)
        self._v_amp = (a2 * w2, -a2 * ww2, -a2 * ww2 * w2, a2 * ww2 * ww2)
        r = self.ramp_s
        self._ramp_pow = (r, r * r, r * r * r, r * r * r * r)
        self._full_end_s = self.duration_s - r
        # The same, laid out for the per-sample kernel (firmware_py.navigation.kernel.FIGURE8_CONSTS).
        self._consts = array("d", (w, a1, a2, *self._u_amp, *self._v_amp, *self._ramp_pow, self._full_end_s,
                                   self.duration_s, *self.h_axis[:2], *self.v_axis, *self.centre))

    def envelope(self, t_s: float) -> tuple[float, float, float, float, float]:
        """The amplitude envelope and its first four derivatives at ``t_s``."""
        return figure8_envelope(self._consts, t_s)

    def sample(self, t_s: float) -> TrajectoryPoint:
        """The figure-8 at ``t_s``; the centre (at rest) outside [0, duration].

        The arithmetic is :func:`firmware_py.navigation.kernel.figure8_point` (compiled where
        built).
        """
        if t_s <= 0.0 or t_s >= self.duration_s:
            return self._rest
        return _point((*figure8(self._consts, t_s), self.heading, 0.0, 0.0))


def paper_figure8(omega_rad_s: float = 0.4, loops: float = 2.0, ramp_s: float | None = None,
                  centre_altitude_m: float = 1.5, heading_rad: float = 0.0) -> Figure8:
    """The paper's vertical figure-8: east = sin(w t), altitude = 1.5 + sin(2 w t) (m).

    Parameters
    ----------
    omega_rad_s : float
        0.4 rad/s in the paper.
    loops : float
        Full-amplitude periods.
    ramp_s : float, optional
        Envelope time (:data:`DEFAULT_RAMP_PERIODS` periods by default; 0 reproduces the
        paper's abrupt start).
    centre_altitude_m : float
        Height of the centre above the NED origin.
    heading_rad : float
        0: the lateral axis is east, as in the paper.
    """
    return Figure8((0.0, 0.0, -centre_altitude_m), 1.0, 1.0, omega_rad_s, loops, "vertical", heading_rad, ramp_s)
