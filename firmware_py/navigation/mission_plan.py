"""The mission planner: mission items to Commander mission legs, with validation.

Each navigation item (:class:`~firmware_py.mavlink.mission_items.MissionItem`) becomes one
or more :class:`~firmware_py.commander.MissionLeg` (sharing the item's sequence number); DO
items change the state later legs are built with, or are ignored. Legs build their reference
when they start, from the reference point the vehicle is at, so a mission flies from wherever
the previous leg ended. Before a mission is accepted, :func:`plan_mission` builds every leg
along the planned chain and runs the pre-flight feasibility check on it; any failure raises
:class:`~firmware_py.mavlink.mission_items.MissionError` with the MAV_MISSION_RESULT to NACK
with.

Supported items (see docs/gcs.md for the encoding):

* ``MAV_CMD_NAV_TAKEOFF`` (22): vertical climb to ``z`` (frames 3/6: above home; 0/5: AMSL).
* ``MAV_CMD_NAV_WAYPOINT`` (16): fly to x/y/z; param1 hold time (s), param4 yaw (deg,
  NaN keeps the yaw). From the ground the vehicle climbs vertically first.
* ``MAV_CMD_NAV_LOITER_TIME`` (19): fly to x/y/z (0/0 here), hold param1 seconds.
* ``MAV_CMD_NAV_LAND`` (21): fly to x/y (0/0 here) at the current altitude, land.
* ``MAV_CMD_NAV_RETURN_TO_LAUNCH`` (20): climb to RTL_RETURN_ALT, fly home, land.
* ``MAV_CMD_DO_CHANGE_SPEED`` (178): param2 horizontal speed (m/s) for the legs after it.
* ``MAV_CMD_DO_FIGURE_EIGHT`` (35): horizontal figure-8 about x/y/z; param1 major radius
  (negative: the other direction), param2 minor radius, param3 loops (0/NaN: until the
  next item is selected), param4 major-axis orientation from north (rad, NaN: north).
  The speed is the mission speed.
* :data:`MAV_CMD_MMC_FIGURE8` (31010, ``MAV_CMD_USER_1``): the paper's figure-8 with its
  timing, centred where the item starts: param1 omega (rad/s), param2 lateral amplitude,
  param3 second amplitude (m), param4 heading (deg, NaN: current yaw), x plane (0
  vertical, 1 horizontal), y loops, z ramp time (s, NaN: 3 periods, 0: abrupt start). With
  MIS_F8_RISE > 0 the curve is centred that far above where the item starts (the paper's
  origin at rest below it); MIS_F8_CTRL >= 0 names the controller that flies the item. A
  vertical one the actuators cannot fly exactly is reshaped by the reference governor
  (:mod:`.governor`: harmonic corrections of at most FEAS_SHAPE_DEV m RMS); a refused one
  names the largest omega that would pass.
* Any other ``MAV_CMD_DO_*``: accepted and ignored (QGroundControl and MAVSDK insert
  gimbal and camera items).

Positional frames: 0 and 5 (global, AMSL), 3 and 6 (global, relative to home), 1 (local
NED: x/y in 1e-4 m, z down in m). ``x = y = 0`` (or INT32_MAX) means "here" where a
position is optional (take-off, land, loiter); ``z`` NaN keeps the altitude.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Callable, Mapping, Sequence

from firmware_py.commander import LAND_OVERRUN_M, MissionLeg
from firmware_py.interface.geodesy import Home, geodetic_to_ned
from firmware_py.mavlink.dialect import mavlink
from firmware_py.mavlink.mission_items import (
    COMMAND_NAMES, GLOBAL_AMSL_FRAMES, GLOBAL_RELATIVE_FRAMES, INT32_MAX, LOCAL_FRAMES, MAV_CMD_MMC_FIGURE8, MAX_ITEMS,
    MIN_ALTITUDE_M, POSITIONAL_FRAMES, UNLIMITED_LOOPS, MissionError, MissionItem,
)

from .feasibility import FeasibilityLimits, InfeasibleTrajectoryError, check_feasibility
from .governor import ShapedFigure8, shape_figure8
from .trajectory import Figure8, Hover, Land, Reference, TakeOff, TrajectoryError, TrajectoryPoint, WaypointPath

__all__ = ["Chain", "FeasibilityLimits", "PlanContext", "plan_mission", "planned_duration_s", "preflight_check",
           "shape_figure8"]

_R = mavlink  # MAV_MISSION_RESULT values


@dataclass
class PlanContext:
    """What mission legs are planned and built with.

    Attributes
    ----------
    origin : Home
        Geodetic NED origin.
    params : mapping
        Parameter values.
    airframe : Airframe
        Nominal airframe for the feasibility check.
    home : callable
        Returns the home position (NED) at build time, or None.
    speed_override : callable
        Returns the speed of the last MAV_CMD_DO_CHANGE_SPEED command, or None.
    """

    origin: Home
    params: Mapping
    airframe: object
    home: Callable[[], tuple[float, float, float] | None]
    speed_override: Callable[[], float | None] = lambda: None


class Chain(Reference):
    """References flown one after the other (each must start where the last ended)."""

    def __init__(self, parts: Sequence[Reference]) -> None:
        self.parts = tuple(parts)
        self._starts = []
        t = 0.0
        for part in self.parts:
            self._starts.append(t)
            t += part.duration_s
        self.duration_s = t

    def sample(self, t_s: float) -> TrajectoryPoint:
        """The part running at ``t_s``."""
        for part, start in zip(reversed(self.parts), reversed(self._starts)):
            if t_s >= start:
                return part.sample(t_s - start)
        return self.parts[0].sample(0.0)


# ---------------------------------------------------------------------------------- planning
@dataclass
class _State:
    """What DO items set for the legs after them."""

    speed: float | None = None


def _finite_or_nan(value: float) -> bool:
    return math.isfinite(value) or math.isnan(value)


def _param(ctx: PlanContext, name: str, default: float) -> float:
    """A parameter the planner reads, with its default for a mapping that lacks it."""
    return ctx.params[name] if name in ctx.params else default


def _speed(ctx: PlanContext, state_speed: float | None) -> float:
    if state_speed is not None:
        return state_speed
    override = ctx.speed_override()
    return override if override is not None else float(ctx.params["MPC_XY_CRUISE"])


def _home_d(ctx: PlanContext, fallback: TrajectoryPoint) -> tuple[float, float, float]:
    home = ctx.home()
    return home if home is not None else fallback.position


def _position(item: MissionItem, ctx: PlanContext, home: tuple[float, float, float], optional: bool):
    """(north, east, down) of an item, with None for each part to take from "here"."""
    if item.frame not in POSITIONAL_FRAMES:
        raise MissionError(_R.MAV_MISSION_UNSUPPORTED_FRAME, item.seq, f"frame {item.frame} not supported")
    unset_xy = optional and ((item.x == 0 and item.y == 0) or item.x == INT32_MAX or item.y == INT32_MAX)
    if math.isinf(item.z):
        raise MissionError(_R.MAV_MISSION_INVALID_PARAM7, item.seq, "altitude must be finite or NaN")
    if item.frame in LOCAL_FRAMES:
        north, east = (None, None) if unset_xy else (item.x * 1e-4, item.y * 1e-4)
        down = None if math.isnan(item.z) else item.z
        return north, east, down
    if unset_xy:
        north = east = None
    else:
        lat, lon = item.x * 1e-7, item.y * 1e-7
        if abs(lat) > 90.0:
            raise MissionError(_R.MAV_MISSION_INVALID_PARAM5_X, item.seq, f"latitude {lat:g} out of range")
        if abs(lon) > 180.0:
            raise MissionError(_R.MAV_MISSION_INVALID_PARAM6_Y, item.seq, f"longitude {lon:g} out of range")
        north, east, _ = geodetic_to_ned(ctx.origin, lat, lon, ctx.origin.alt_m)
    if math.isnan(item.z):
        down = None
    elif item.frame in GLOBAL_RELATIVE_FRAMES:
        down = home[2] - item.z
    else:
        down = ctx.origin.alt_m - item.z
    return north, east, down


def _check_fence(item: MissionItem, ctx: PlanContext, home, point, param_h: int = 0, param_v: int = 0,
                 minimum_altitude: bool = True) -> None:
    """Refuse a point outside the geofence or below the lowest altitude."""
    p = ctx.params
    radius, ceiling = float(p["GF_MAX_HOR_DIST"]), float(p["GF_MAX_VER_DIST"])
    horizontal = math.hypot(point[0] - home[0], point[1] - home[1])
    up = home[2] - point[2]
    if radius > 0.0 and horizontal > radius:
        raise MissionError(param_h or _R.MAV_MISSION_INVALID_PARAM5_X, item.seq,
                           f"{horizontal:.1f} m from home, outside the geofence radius {radius:g} m")
    if ceiling > 0.0 and up > ceiling:
        raise MissionError(param_v or _R.MAV_MISSION_INVALID_PARAM7, item.seq,
                           f"{up:.1f} m above home, above the geofence ceiling {ceiling:g} m")
    if minimum_altitude and up < MIN_ALTITUDE_M:
        raise MissionError(param_v or _R.MAV_MISSION_INVALID_PARAM7, item.seq,
                           f"{up:.2f} m above home, below the lowest altitude {MIN_ALTITUDE_M:g} m")


def _fly_to(start: TrajectoryPoint, target, yaw: float | None, speed: float, ctx: PlanContext) -> WaypointPath:
    """A path from ``start`` to ``target``; from the ground it climbs vertically first."""
    home = _home_d(ctx, start)
    acc = float(ctx.params["MPC_ACC_MAX"])
    yaw_end = start.yaw if yaw is None else yaw
    points = [(*start.position, start.yaw)]
    on_ground = start.position[2] > home[2] - 0.5
    if on_ground and target[2] < start.position[2] and math.hypot(target[0] - start.position[0],
                                                                 target[1] - start.position[1]) > 0.01:
        points.append((start.position[0], start.position[1], target[2], start.yaw))
    points.append((*target, yaw_end))
    return WaypointPath(points, speed, acc, yaw_rad=start.yaw)


def _resolve(partial, start: TrajectoryPoint) -> tuple[float, float, float]:
    return tuple(start.position[i] if partial[i] is None else partial[i] for i in range(3))


def _deg(value: float) -> float | None:
    return None if math.isnan(value) else math.radians(value)


def _legs_for(item: MissionItem, ctx: PlanContext, state: _State, home, nominal_start) -> list[MissionLeg]:
    """The legs of one item; raises MissionError on a bad item."""
    cmd, seq = item.command, item.seq
    p = ctx.params
    for k, value in enumerate((item.param1, item.param2, item.param3, item.param4)):
        if math.isinf(value):
            raise MissionError(_R.MAV_MISSION_INVALID_PARAM1 + k, seq, f"param{k + 1} is infinite")

    if cmd == mavlink.MAV_CMD_NAV_TAKEOFF:
        if item.frame not in POSITIONAL_FRAMES:
            raise MissionError(_R.MAV_MISSION_UNSUPPORTED_FRAME, seq, f"frame {item.frame} not supported")
        if math.isnan(item.z):
            altitude = float(p["MIS_TAKEOFF_ALT"])
        elif item.frame in GLOBAL_AMSL_FRAMES:
            altitude = item.z - (ctx.origin.alt_m - home[2])
        elif item.frame in LOCAL_FRAMES:
            altitude = home[2] - item.z
        else:
            altitude = item.z
        if not MIN_ALTITUDE_M <= altitude <= 100.0:
            raise MissionError(_R.MAV_MISSION_INVALID_PARAM7, seq, f"take-off altitude {altitude:g} m outside "
                                                                   f"[{MIN_ALTITUDE_M:g}, 100] m above home")
        _check_fence(item, ctx, home, (home[0], home[1], home[2] - altitude))

        def build_takeoff(start: TrajectoryPoint, altitude=altitude) -> Reference:
            target_d = _home_d(ctx, start)[2] - altitude
            if target_d < start.position[2] - 1e-3:
                return TakeOff(start.position, -target_d, float(p["MPC_TKO_SPEED"]), float(p["MPC_ACC_MAX"]),
                               yaw_rad=start.yaw)
            return WaypointPath([start.position, (start.position[0], start.position[1], target_d)],
                                float(p["MPC_TKO_SPEED"]), float(p["MPC_ACC_MAX"]), yaw_rad=start.yaw)

        return [MissionLeg(seq, "takeoff", build_takeoff)]

    if cmd in (mavlink.MAV_CMD_NAV_WAYPOINT, mavlink.MAV_CMD_NAV_LOITER_TIME):
        loiter = cmd == mavlink.MAV_CMD_NAV_LOITER_TIME
        hold_s = 0.0 if math.isnan(item.param1) else item.param1
        if not 0.0 <= hold_s <= 3600.0:
            raise MissionError(_R.MAV_MISSION_INVALID_PARAM1, seq, f"hold time {hold_s!r} s outside [0, 3600] s")
        if not loiter and not (math.isnan(item.param2) or item.param2 >= 0.0):
            raise MissionError(_R.MAV_MISSION_INVALID_PARAM2, seq, "acceptance radius must be >= 0")
        yaw_param = item.param4 if not loiter else math.nan
        partial = _position(item, ctx, home, optional=loiter)
        if loiter and item.frame in GLOBAL_RELATIVE_FRAMES and partial[0] is None and item.z == 0.0:
            partial = (None, None, None)
        _check_fence(item, ctx, home, _resolve(partial, nominal_start))
        speed = state.speed
        yaw = _deg(yaw_param)

        def build_waypoint(start: TrajectoryPoint, partial=partial, hold_s=hold_s, yaw=yaw, speed=speed) -> Reference:
            target = _resolve(partial, start)
            path = _fly_to(start, target, yaw, _speed(ctx, speed), ctx)
            if hold_s > 0.0:
                end = path.end
                return Chain([path, Hover(end.position, end.yaw, hold_s)])
            return path

        return [MissionLeg(seq, "loiter" if loiter else "waypoint", build_waypoint)]

    if cmd == mavlink.MAV_CMD_NAV_LAND:
        partial = _position(item, ctx, home, optional=True)
        partial = (partial[0], partial[1], None)
        legs = []
        if partial[0] is not None:
            _check_fence(item, ctx, home, _resolve(partial, nominal_start), minimum_altitude=False)
            speed = state.speed

            def build_approach(start: TrajectoryPoint, partial=partial, speed=speed) -> Reference:
                return _fly_to(start, _resolve(partial, start), None, _speed(ctx, speed), ctx)

            legs.append(MissionLeg(seq, "land approach", build_approach))

        def build_land(start: TrajectoryPoint) -> Reference:
            rest_d = _home_d(ctx, start)[2]
            return Land(start.position, float(p["MPC_LAND_SPEED"]), float(p["MPC_ACC_MAX"]),
                        ground_down_m=max(rest_d, start.position[2]) + LAND_OVERRUN_M, yaw_rad=start.yaw)

        legs.append(MissionLeg(seq, "land", build_land))
        return legs

    if cmd == mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH:
        speed = state.speed

        def build_return(start: TrajectoryPoint, speed=speed) -> Reference:
            hn, he, hd = _home_d(ctx, start)
            alt_d = min(start.position[2], hd - float(p["RTL_RETURN_ALT"]))
            return WaypointPath([start.position, (start.position[0], start.position[1], alt_d), (hn, he, alt_d)],
                                _speed(ctx, speed), float(p["MPC_ACC_MAX"]), yaw_rad=start.yaw)

        def build_land(start: TrajectoryPoint) -> Reference:
            rest_d = _home_d(ctx, start)[2]
            return Land(start.position, float(p["MPC_LAND_SPEED"]), float(p["MPC_ACC_MAX"]),
                        ground_down_m=max(rest_d, start.position[2]) + LAND_OVERRUN_M, yaw_rad=start.yaw)

        return [MissionLeg(seq, "return", build_return), MissionLeg(seq, "land", build_land)]

    if cmd == mavlink.MAV_CMD_DO_CHANGE_SPEED:
        speed = item.param2
        if math.isnan(speed) or speed in (-1.0, 0.0):
            return []
        if speed == -2.0:
            state.speed = None
            return []
        if not 0.05 <= speed <= 10.0:
            raise MissionError(_R.MAV_MISSION_INVALID_PARAM2, seq, f"speed {speed:g} m/s outside [0.05, 10] m/s")
        state.speed = float(speed)
        return []

    if cmd == mavlink.MAV_CMD_DO_FIGURE_EIGHT:
        major, minor, loops, orientation = item.param1, item.param2, item.param3, item.param4
        if math.isnan(major) or major == 0.0 or abs(major) > 1000.0:
            raise MissionError(_R.MAV_MISSION_INVALID_PARAM1, seq, f"major radius {major!r} m must be non-zero, "
                                                                   "|r| <= 1000 m")
        if math.isnan(minor) or not 0.0 <= minor <= abs(major):
            raise MissionError(_R.MAV_MISSION_INVALID_PARAM2, seq, "minor radius must be within [0, |major radius|]")
        if math.isnan(loops) or loops == 0.0:
            loops = UNLIMITED_LOOPS
        elif not 0.0 < loops <= 10000.0:
            raise MissionError(_R.MAV_MISSION_INVALID_PARAM3, seq, "loops must be within (0, 10000]")
        orientation = 0.0 if math.isnan(orientation) else orientation
        heading = orientation - math.pi / 2.0 + (math.pi if major < 0.0 else 0.0)
        a1, a2 = abs(major), minor
        partial = _position(item, ctx, home, optional=True)
        centre_nominal = _resolve(partial, nominal_start)
        _check_fence(item, ctx, home, centre_nominal)
        _check_figure_extent(item, ctx, home, centre_nominal, a1, a2, "horizontal", heading)
        speed = state.speed

        def build_fig8(start: TrajectoryPoint, partial=partial, speed=speed, loops=loops) -> Reference:
            centre = _resolve(partial, start)
            v = _speed(ctx, speed)
            omega = v / math.sqrt(a1 * a1 + 4.0 * a2 * a2)
            approach = _fly_to(start, centre, heading, v, ctx)
            return Chain([approach, Figure8(centre, a1, a2, omega, loops, "horizontal", heading)])

        return [MissionLeg(seq, "figure-8", build_fig8)]

    if cmd == MAV_CMD_MMC_FIGURE8:
        omega, a1, a2, heading_deg = item.param1, item.param2, item.param3, item.param4
        if math.isnan(omega) or not 0.0 < omega <= 10.0:
            raise MissionError(_R.MAV_MISSION_INVALID_PARAM1, seq, f"omega {omega!r} rad/s outside (0, 10]")
        if math.isnan(a1) or not 0.0 <= a1 <= 100.0:
            raise MissionError(_R.MAV_MISSION_INVALID_PARAM2, seq, "lateral amplitude outside [0, 100] m")
        if math.isnan(a2) or not 0.0 <= a2 <= 100.0:
            raise MissionError(_R.MAV_MISSION_INVALID_PARAM3, seq, "second amplitude outside [0, 100] m")
        if item.x not in (0, 1):
            raise MissionError(_R.MAV_MISSION_INVALID_PARAM5_X, seq, "plane (x) must be 0 (vertical) or 1 (horizontal)")
        if not 0 <= item.y <= 10000:
            raise MissionError(_R.MAV_MISSION_INVALID_PARAM6_Y, seq, "loops (y) outside [0, 10000]")
        ramp = None if math.isnan(item.z) else float(item.z)
        if ramp is not None and not 0.0 <= ramp <= 600.0:
            raise MissionError(_R.MAV_MISSION_INVALID_PARAM7, seq, "ramp time (z) outside [0, 600] s, or NaN")
        plane = "vertical" if item.x == 0 else "horizontal"
        heading = _deg(heading_deg)
        h_nominal = nominal_start.yaw if heading is None else heading
        rise = float(_param(ctx, "MIS_F8_RISE", 0.0))
        n0, e0, d0 = nominal_start.position
        _check_figure_extent(item, ctx, home, (n0, e0, d0 - rise), a1, a2, plane, h_nominal)
        loops_n = float(item.y)
        ctrl = int(_param(ctx, "MIS_F8_CTRL", -1))
        shaping = shape_figure8(a1, a2, omega, plane, ctx.airframe, FeasibilityLimits.from_params(ctx.params),
                                float(_param(ctx, "FEAS_SHAPE_DEV", 0.0)))

        def build_mmc(start: TrajectoryPoint, heading=heading) -> Reference:
            psi = start.yaw if heading is None else heading
            parts = []
            if abs(math.remainder(psi - start.yaw, 2.0 * math.pi)) > 1e-6:
                parts.append(_fly_to(start, start.position, psi, 1.0, ctx))
            n, e, d = start.position
            centre = (n, e, d - rise)
            parts.append(Figure8(centre, a1, a2, omega, loops_n, plane, psi, ramp) if shaping is None else
                         ShapedFigure8(centre, a1, a2, omega, loops_n, plane, psi, ramp, shaping))
            return Chain(parts)

        return [MissionLeg(seq, "figure-8 (paper)", build_mmc, None if ctrl < 0 else ctrl)]

    name = COMMAND_NAMES.get(cmd, "")
    if name.startswith("MAV_CMD_DO_"):
        return []
    raise MissionError(_R.MAV_MISSION_UNSUPPORTED, seq, f"command {cmd} {name or '(unknown)'} not supported")


def _check_figure_extent(item, ctx, home, centre, a1, a2, plane, heading) -> None:
    """Refuse a figure-8 that leaves the geofence or dips below the lowest altitude."""
    c, s = math.cos(heading), math.sin(heading)
    h = (-s, c)
    corners = []
    for su in (-1.0, 1.0):
        for sv in (-1.0, 1.0):
            if plane == "vertical":
                corners.append((centre[0] + su * a1 * h[0], centre[1] + su * a1 * h[1], centre[2] - sv * a2))
            else:
                corners.append((centre[0] + su * a1 * h[0] + sv * a2 * c, centre[1] + su * a1 * h[1] + sv * a2 * s,
                                centre[2]))
    for corner in corners:
        _check_fence(item, ctx, home, corner, _R.MAV_MISSION_INVALID_PARAM2, _R.MAV_MISSION_INVALID_PARAM3)


def _for_check(reference: Reference) -> list[Reference]:
    """The parts worth checking; periodic figure-8s are cut to one loop (the same demands)."""
    if isinstance(reference, Chain):
        return [r for part in reference.parts for r in _for_check(part)]
    if isinstance(reference, Hover):
        return []
    if isinstance(reference, ShapedFigure8) and reference.loops > 1.0:
        return [ShapedFigure8(reference.centre, reference.a1, reference.a2, reference.omega, 1.0, reference.plane,
                              reference.heading, reference.ramp_s, reference.shaping)]
    if isinstance(reference, Figure8) and reference.loops > 1.0:
        return [Figure8(reference.centre, reference.a1, reference.a2, reference.omega, 1.0, reference.plane,
                        reference.heading, reference.ramp_s)]
    return [reference]


def _largest_flyable_omega(item: MissionItem, ctx: PlanContext, home, point: TrajectoryPoint, limits,
                           tolerance_rad_s: float = 0.01) -> float | None:
    """The largest omega (to the tolerance, below the item's) at which a figure-8 item passes the check."""

    def passes(omega: float) -> bool:
        trial = dataclasses.replace(item, param1=omega)
        try:
            for leg in _legs_for(trial, ctx, _State(), home, point):
                for part in _for_check(leg.build(point)):
                    check_feasibility(part, ctx.airframe, limits, dt_s=0.02)
        except (InfeasibleTrajectoryError, TrajectoryError, MissionError):
            return False
        return True

    lo, hi = 0.0, float(item.param1)
    while hi - lo > tolerance_rad_s:
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if passes(mid) else (lo, mid)
    return lo if lo > 0.0 else None


def plan_mission(items: Sequence[MissionItem], ctx: PlanContext, start: TrajectoryPoint,
                 check: bool = True, feasibility: bool = True, hint: bool = True) -> list[MissionLeg]:
    """Validate ``items`` and turn them into mission legs.

    Parameters
    ----------
    items : sequence of MissionItem
        In sequence order (``seq`` 0..n-1).
    ctx : PlanContext
    start : TrajectoryPoint
        Where the mission would start (the vehicle's reference point now).
    check : bool
        Build every leg along the planned chain and run the feasibility check.
    feasibility : bool
        With ``check``: False builds the chain (every item checked from where the one before
        ends) but skips the feasibility check, for a mission already checked on the ground
        (a scenario's ``mission_checked``); the legs are the same either way.
    hint : bool
        Name the largest omega that passes in a refused figure-8's error (a bisection of
        feasibility checks: False when only the verdict matters).

    Raises
    ------
    MissionError
        With the MAV_MISSION_RESULT of the first bad item.
    """
    if len(items) > MAX_ITEMS:
        raise MissionError(_R.MAV_MISSION_NO_SPACE, len(items) - 1, f"at most {MAX_ITEMS} items")
    home = _home_d(ctx, start)
    state = _State()
    legs: list[MissionLeg] = []
    point = start
    limits = FeasibilityLimits.from_params(ctx.params)
    for expected, item in enumerate(items):
        if item.seq != expected:
            raise MissionError(_R.MAV_MISSION_INVALID_SEQUENCE, item.seq, f"expected item {expected}")
        new = _legs_for(item, ctx, state, home, point)
        for leg in new:
            if not check:
                continue
            try:
                reference = leg.build(point)
                for part in _for_check(reference) if feasibility else ():
                    check_feasibility(part, ctx.airframe, limits, dt_s=0.02)
            except InfeasibleTrajectoryError as exc:
                result = (_R.MAV_MISSION_INVALID_PARAM1 if item.command in (MAV_CMD_MMC_FIGURE8,
                                                                            mavlink.MAV_CMD_DO_FIGURE_EIGHT)
                          else _R.MAV_MISSION_INVALID)
                best_text = ""
                if item.command == MAV_CMD_MMC_FIGURE8 and hint:
                    best = _largest_flyable_omega(item, ctx, home, point, limits)
                    best_text = (f"; the largest omega that passes is {best:.2f} rad/s" if best is not None
                                 else "; no omega passes")
                raise MissionError(result, item.seq, f"not flyable: {exc.violations[0]}{best_text}") from exc
            except TrajectoryError as exc:
                raise MissionError(_R.MAV_MISSION_INVALID, item.seq, str(exc)) from exc
            end = reference.end
            point = TrajectoryPoint(end.position, yaw=end.yaw)
        legs.extend(new)
    return legs


def preflight_check(items: Sequence[MissionItem], params: Mapping, airframe, home_ned_m: tuple[float, float, float],
                    origin: Home | None = None, hint: bool = True) -> None:
    """Plan ``items`` from home as the autopilot will, feasibility check included (for a ground station).

    Parameters
    ----------
    items : sequence of MissionItem
    params : mapping
        Every parameter the planner reads.
    airframe : Airframe
        Nominal airframe for the feasibility check.
    home_ned_m : tuple of float
        Home (NED); the mission starts there, at rest.
    origin : Home, optional
        Geodetic origin of NED (default: the SITL's).
    hint : bool
        As :func:`plan_mission`'s.

    Raises
    ------
    MissionError
        For the first item the autopilot would refuse.
    """
    home = tuple(float(v) for v in home_ned_m)
    ctx = PlanContext(origin=origin if origin is not None else Home(), params=params, airframe=airframe,
                      home=lambda: home)
    plan_mission(list(items), ctx, TrajectoryPoint(home), hint=hint)


def planned_duration_s(items: Sequence[MissionItem], params: Mapping, airframe,
                       home_ned_m: tuple[float, float, float], origin: Home | None = None) -> float:
    """Vehicle time the legs of ``items`` take when flown from home, at rest (for a ground station's timing).

    A landing counts until its reference reaches the resting height (the land detector ends
    it about then), not its overrun below the ground.

    Raises
    ------
    MissionError
        For the first item the autopilot would refuse (the feasibility check is not run).
    """
    home = tuple(float(v) for v in home_ned_m)
    ctx = PlanContext(origin=origin if origin is not None else Home(), params=params, airframe=airframe,
                      home=lambda: home)
    point, total = TrajectoryPoint(home), 0.0
    for leg in plan_mission(list(items), ctx, point, feasibility=False):
        reference = leg.build(point)
        if isinstance(reference, Land):
            total += max(0.0, home[2] - reference.start.position[2]) / float(params["MPC_LAND_SPEED"])
        else:
            total += reference.duration_s
        end = reference.end
        point = TrajectoryPoint(end.position, yaw=end.yaw)
    return total
