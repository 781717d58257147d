"""Missions as MAVLink mission items: the paper's figure-8, the standard figure-8, a square.

Every builder checks its options first and raises :class:`MissionOptionError` with a
message naming the option, its value and the allowed range; :func:`check_mission` then
plans the whole mission with the autopilot's own planner and pre-flight feasibility check
(:func:`firmware_py.navigation.mission_plan.plan_mission`), so an infeasible figure-8 is
refused on the ground station, with the autopilot's reason, before anything is sent.

Positions are local NED metres about the vehicle's origin (the ground under home);
altitudes are metres above that origin, as in the paper (its figure-8 is centred 1.5 m up).
Items use frame 1 (MAV_FRAME_LOCAL_NED: x, y in 1e-4 m, z down in m) for positions and
frame 2 (MAV_FRAME_MISSION) for the figure-8 command; see docs/gcs.md for the encoding.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, Callable, Mapping, Sequence

from firmware_py.mavlink.dialect import mavlink
from firmware_py.mavlink.mission_items import MAV_CMD_MMC_FIGURE8, MissionItem

__all__ = [
    "Figure8Spec",
    "MissionOptionError",
    "MAV_CMD_MMC_FIGURE8",
    "MissionItem",
    "check_mission",
    "flyable_ramp",
    "describe_items",
    "figure8_items",
    "figure8_spec",
    "figure8_timing",
    "planned_duration_s",
    "square_items",
    "takeoff_land_items",
    "waypoint_items",
]

#: Height of the frame centre above the ground at rest, reference airframe (m).
DEFAULT_HOME_HEIGHT_M = 0.12
#: Lowest altitude the autopilot accepts, above home (m).
MIN_ALTITUDE_ABOVE_HOME_M = 0.2

_LOCAL = mavlink.MAV_FRAME_LOCAL_NED
_MISSION = mavlink.MAV_FRAME_MISSION
_NAN = math.nan
_COMMAND_NAMES = {value: entry.name for value, entry in mavlink.enums["MAV_CMD"].items()}
_COMMAND_NAMES[MAV_CMD_MMC_FIGURE8] = "MMC_FIGURE8"


class MissionOptionError(ValueError):
    """A mission option is unknown, out of range, or makes the mission infeasible."""


@dataclass(frozen=True)
class Figure8Spec:
    """A figure-8 flight: take off to the centre, fly the figure-8, land.

    ``p(t) = centre + A1 sin(w t) h + A2 sin(2 w t) v`` (with a smooth amplitude ramp),
    ``h`` the horizontal axis to the right of a vehicle facing ``heading_deg``, ``v`` the
    vertical (``plane="vertical"``) or the forward axis (``"horizontal"``). The defaults are
    the paper's: east = sin 0.4 t, altitude = 1.5 + sin 0.8 t, heading north.

    Attributes
    ----------
    plane : {"vertical", "horizontal"}
    item : {"mmc", "standard"}
        ``mmc``: the user-range MAV_CMD_MMC_FIGURE8 with the paper's timing; ``standard``:
        MAV_CMD_DO_FIGURE_EIGHT (horizontal only; its speed, hence ``omega``, is set with
        a DO_CHANGE_SPEED item, and its ramp is the autopilot's default of 3 periods).
    amplitude_lateral_m, amplitude_second_m : float
        ``A1`` and ``A2``.
    omega_rad_s : float
        ``w``; one loop takes ``2 pi / w``.
    loops : int
        Full-amplitude loops.
    heading_deg : float or None
        Heading held during the figure-8 (0: north, the paper's; None: the heading the
        vehicle has when the item starts, which spares the turn before it).
    centre_north_m, centre_east_m, centre_altitude_m : float
        Centre, local NED about the origin; altitude above the origin (ground).
    ramp_s : float or None
        Amplitude ramp-in and ramp-out time (None: 3 periods; 0: the paper's abrupt start).
    end : {"land", "rtl", "hold"}
        After the figure-8: land at the centre, return to launch, or stay in hold.
    rise_m : float
        The paper's start (MMC item only): the vehicle takes off to ``rise_m`` below the
        centre (the paper's origin: y = sin w t, z = 1.5 + sin 2w t starts 1.5 m above it)
        and the item, with the autopilot's MIS_F8_RISE set to the same value, is centred
        that far above where it starts. 0: take off to the centre and start there.
    settle_s : float
        Hold where the take-off ends this long before the figure-8 (a LOITER_TIME item),
        so that the vehicle is at rest when it starts.
    """

    plane: str = "vertical"
    item: str = "mmc"
    amplitude_lateral_m: float = 1.0
    amplitude_second_m: float = 1.0
    omega_rad_s: float = 0.4
    loops: int = 1
    heading_deg: float | None = 0.0
    centre_north_m: float = 0.0
    centre_east_m: float = 0.0
    centre_altitude_m: float = 1.5
    ramp_s: float | None = None
    end: str = "land"
    rise_m: float = 0.0
    settle_s: float = 0.0

    @property
    def takeoff_altitude_m(self) -> float:
        """Where the take-off ends: the centre, or ``rise_m`` below it (the paper's origin)."""
        return self.centre_altitude_m - self.rise_m

    @property
    def period_s(self) -> float:
        """One loop, ``2 pi / omega``."""
        return 2.0 * math.pi / self.omega_rad_s

    @property
    def effective_ramp_s(self) -> float:
        """The ramp the autopilot flies (3 periods when unset or with the standard item)."""
        if self.ramp_s is None or self.item == "standard":
            return 3.0 * self.period_s
        return float(self.ramp_s)


_SPEC_FIELDS = {f.name for f in dataclasses.fields(Figure8Spec)}


def _finite(name: str, value: Any) -> float:
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise MissionOptionError(f"{name} must be a number, got {value!r}") from None
    if not math.isfinite(number):
        raise MissionOptionError(f"{name} must be finite, got {value!r}")
    return number


def _within(name: str, value: Any, low: float, high: float, unit: str = "", low_open: bool = False) -> float:
    number = _finite(name, value)
    if number > high or number < low or (low_open and number == low):
        bracket = "(" if low_open else "["
        raise MissionOptionError(f"{name} = {number:g}{unit} is outside {bracket}{low:g}, {high:g}]{unit}")
    return number


def figure8_spec(options: Mapping[str, Any] | None = None, **overrides: Any) -> Figure8Spec:
    """A validated :class:`Figure8Spec` from option names and values.

    Parameters
    ----------
    options : mapping, optional
        Option name to value (names of :class:`Figure8Spec`'s attributes).
    **overrides
        More options (win over ``options``).

    Raises
    ------
    MissionOptionError
        For an unknown option name or a value out of range.
    """
    merged = {**(options or {}), **overrides}
    unknown = sorted(set(merged) - _SPEC_FIELDS)
    if unknown:
        raise MissionOptionError(f"unknown figure-8 option(s) {', '.join(unknown)}; known: {', '.join(sorted(_SPEC_FIELDS))}")
    spec = Figure8Spec(**merged)
    if spec.plane not in ("vertical", "horizontal"):
        raise MissionOptionError(f"plane must be 'vertical' or 'horizontal', got {spec.plane!r}")
    if spec.item not in ("mmc", "standard"):
        raise MissionOptionError(f"item must be 'mmc' (MAV_CMD_MMC_FIGURE8) or 'standard' (MAV_CMD_DO_FIGURE_EIGHT), "
                                 f"got {spec.item!r}")
    if spec.end not in ("land", "rtl", "hold"):
        raise MissionOptionError(f"end must be 'land', 'rtl' or 'hold', got {spec.end!r}")
    omega = _within("omega", spec.omega_rad_s, 0.0, 10.0, " rad/s", low_open=True)
    a1 = _within("lateral amplitude A1", spec.amplitude_lateral_m, 0.0, 100.0, " m")
    a2 = _within("second amplitude A2", spec.amplitude_second_m, 0.0, 100.0, " m")
    loops = _finite("loops", spec.loops)
    if loops != int(loops) or not 1 <= loops <= 10000:
        raise MissionOptionError(f"loops must be a whole number in [1, 10000], got {spec.loops!r}")
    heading = None if spec.heading_deg is None else _within("heading", spec.heading_deg, -360.0, 360.0, " deg")
    north = _within("centre north", spec.centre_north_m, -1000.0, 1000.0, " m")
    east = _within("centre east", spec.centre_east_m, -1000.0, 1000.0, " m")
    altitude = _within("centre altitude", spec.centre_altitude_m, 0.0, 1000.0, " m", low_open=True)
    ramp = spec.ramp_s
    if ramp is not None:
        ramp = _within("ramp", ramp, 0.0, 600.0, " s")
    rise = _within("rise", spec.rise_m, 0.0, 50.0, " m")
    settle = _within("settle", spec.settle_s, 0.0, 600.0, " s")
    if rise > 0.0 and spec.item != "mmc":
        raise MissionOptionError("rise (the paper's start below the centre) needs item 'mmc'")
    if rise > 0.0 and altitude - rise < MIN_ALTITUDE_ABOVE_HOME_M:
        raise MissionOptionError(f"the start {altitude - rise:g} m (centre altitude {altitude:g} m - rise {rise:g} m) "
                                 f"must be above {MIN_ALTITUDE_ABOVE_HOME_M:g} m over home")
    if spec.item == "standard":
        if spec.plane != "horizontal":
            raise MissionOptionError("the standard MAV_CMD_DO_FIGURE_EIGHT is horizontal: use plane 'horizontal' "
                                     "(or item 'mmc' for a vertical figure-8)")
        if ramp is not None:
            raise MissionOptionError("MAV_CMD_DO_FIGURE_EIGHT has no ramp parameter (the autopilot ramps over "
                                     "3 periods): leave the ramp unset, or use item 'mmc'")
        if a1 <= 0.0:
            raise MissionOptionError("MAV_CMD_DO_FIGURE_EIGHT needs a lateral amplitude A1 > 0 (its major radius)")
        if heading is None:
            raise MissionOptionError("MAV_CMD_DO_FIGURE_EIGHT needs a heading (its major-axis orientation)")
        if a2 > a1:
            raise MissionOptionError(f"MAV_CMD_DO_FIGURE_EIGHT needs A2 <= A1 (minor <= major radius), got "
                                     f"A1 = {a1:g} m, A2 = {a2:g} m")
        speed = omega * math.sqrt(a1 * a1 + 4.0 * a2 * a2)
        if not 0.05 <= speed <= 10.0:
            raise MissionOptionError(f"omega = {omega:g} rad/s needs a mission speed of {speed:.3g} m/s for "
                                     "MAV_CMD_DO_FIGURE_EIGHT, outside [0.05, 10] m/s")
    if spec.plane == "vertical":
        lowest = altitude - a2
        if lowest < MIN_ALTITUDE_ABOVE_HOME_M:
            raise MissionOptionError(f"the vertical figure-8 dips to {lowest:g} m (centre altitude {altitude:g} m - "
                                     f"A2 {a2:g} m); it must stay above {MIN_ALTITUDE_ABOVE_HOME_M:g} m over home")
    return dataclasses.replace(spec, amplitude_lateral_m=a1, amplitude_second_m=a2, omega_rad_s=omega,
                               loops=int(loops), heading_deg=heading, centre_north_m=north, centre_east_m=east,
                               centre_altitude_m=altitude, ramp_s=ramp, rise_m=rise, settle_s=settle)


def _item(seq: int, command: int, frame: int = _LOCAL, params: Sequence[float] = (0.0, 0.0, 0.0, _NAN),
          x: int = 0, y: int = 0, z: float = 0.0) -> MissionItem:
    p1, p2, p3, p4 = params
    return MissionItem(seq, frame, command, 1 if seq == 0 else 0, 1, float(p1), float(p2), float(p3), float(p4),
                       int(x), int(y), float(z))


def _or_nan(value: float | None) -> float:
    return _NAN if value is None else float(value)


def _local_xy(north_m: float, east_m: float) -> tuple[int, int]:
    return int(round(north_m * 1e4)), int(round(east_m * 1e4))


def _renumber(items: list[MissionItem]) -> list[MissionItem]:
    return [dataclasses.replace(item, seq=k, current=1 if k == 0 else 0) for k, item in enumerate(items)]


def figure8_items(spec: Figure8Spec | None = None, **options: Any) -> list[MissionItem]:
    """The mission of a figure-8 flight.

    Take-off straight up to the centre altitude (``rise_m`` below it for the paper's start),
    a waypoint to the centre if it is not above home, a LOITER_TIME hold of ``settle_s`` if
    set, the figure-8 item, then the ``end`` item. With the standard item a
    DO_CHANGE_SPEED sets the speed that gives ``omega``.

    Parameters
    ----------
    spec : Figure8Spec, optional
        Validated with :func:`figure8_spec` (default: the paper's figure-8).
    **options
        Options for :func:`figure8_spec` (only without ``spec``).

    Raises
    ------
    MissionOptionError
        For bad options.
    """
    spec = figure8_spec(dataclasses.asdict(spec) if spec is not None else None, **options)
    down = -spec.takeoff_altitude_m
    items = [_item(0, mavlink.MAV_CMD_NAV_TAKEOFF, z=down)]
    if math.hypot(spec.centre_north_m, spec.centre_east_m) > 0.01:
        items.append(_item(0, mavlink.MAV_CMD_NAV_WAYPOINT, params=(0.0, 0.1, 0.0, _or_nan(spec.heading_deg)),
                           x=_local_xy(spec.centre_north_m, spec.centre_east_m)[0],
                           y=_local_xy(spec.centre_north_m, spec.centre_east_m)[1], z=down))
    if spec.settle_s > 0.0:
        items.append(_item(0, mavlink.MAV_CMD_NAV_LOITER_TIME, params=(spec.settle_s, 0.0, 0.0, _NAN), z=down))
    a1, a2 = spec.amplitude_lateral_m, spec.amplitude_second_m
    if spec.item == "mmc":
        ramp = _NAN if spec.ramp_s is None else spec.ramp_s
        items.append(_item(0, MAV_CMD_MMC_FIGURE8, _MISSION, (spec.omega_rad_s, a1, a2, _or_nan(spec.heading_deg)),
                           x=0 if spec.plane == "vertical" else 1, y=spec.loops, z=ramp))
    else:
        speed = spec.omega_rad_s * math.sqrt(a1 * a1 + 4.0 * a2 * a2)
        orientation = math.remainder(math.radians(spec.heading_deg) + math.pi / 2.0, 2.0 * math.pi)
        items.append(_item(0, mavlink.MAV_CMD_DO_CHANGE_SPEED, _MISSION, (1.0, speed, -1.0, 0.0)))
        x, y = _local_xy(spec.centre_north_m, spec.centre_east_m)
        items.append(_item(0, mavlink.MAV_CMD_DO_FIGURE_EIGHT, _LOCAL, (a1, a2, float(spec.loops), orientation),
                           x=x, y=y, z=down))
    if spec.end == "land":
        items.append(_item(0, mavlink.MAV_CMD_NAV_LAND, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT))
    elif spec.end == "rtl":
        items.append(_item(0, mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH, _MISSION))
    return _renumber(items)


def figure8_timing(spec: Figure8Spec) -> tuple[float, float, float]:
    """(ramp, full-amplitude time, total) of the figure-8 item's manoeuvre, in seconds.

    The tracking window of the metrics is the full-amplitude part: it starts ``ramp``
    after the manoeuvre starts and ends ``ramp`` before the item is reached.
    """
    ramp = spec.effective_ramp_s
    steady = spec.loops * spec.period_s
    return ramp, steady, 2.0 * ramp + steady


def square_items(side_m: float = 2.0, altitude_m: float = 1.5, hold_s: float = 0.0,
                 speed_m_s: float | None = None, end: str = "land") -> list[MissionItem]:
    """A waypoint square from home: north ``side_m``, then east, south and back over home.

    Parameters
    ----------
    side_m : float
        Side length (m), in (0, 100].
    altitude_m : float
        Altitude above the origin (m).
    hold_s : float
        Hold at each corner (s).
    speed_m_s : float, optional
        Speed of the legs (DO_CHANGE_SPEED); default the autopilot's MPC_XY_CRUISE.
    end : {"land", "rtl", "hold"}

    Raises
    ------
    MissionOptionError
        For bad options.
    """
    side = _within("side", side_m, 0.0, 100.0, " m", low_open=True)
    altitude = _within("altitude", altitude_m, 0.0, 1000.0, " m", low_open=True)
    hold = _within("hold", hold_s, 0.0, 3600.0, " s")
    if end not in ("land", "rtl", "hold"):
        raise MissionOptionError(f"end must be 'land', 'rtl' or 'hold', got {end!r}")
    items = [_item(0, mavlink.MAV_CMD_NAV_TAKEOFF, z=-altitude)]
    if speed_m_s is not None:
        speed = _within("speed", speed_m_s, 0.05, 10.0, " m/s")
        items.append(_item(0, mavlink.MAV_CMD_DO_CHANGE_SPEED, _MISSION, (1.0, speed, -1.0, 0.0)))
    for north, east in ((side, 0.0), (side, side), (0.0, side), (0.0, 0.0)):
        x, y = _local_xy(north, east)
        items.append(_item(0, mavlink.MAV_CMD_NAV_WAYPOINT, params=(hold, 0.1, 0.0, _NAN), x=x, y=y, z=-altitude))
    if end == "land":
        items.append(_item(0, mavlink.MAV_CMD_NAV_LAND, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT))
    elif end == "rtl":
        items.append(_item(0, mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH, _MISSION))
    return _renumber(items)


def waypoint_items(waypoints: Sequence[Sequence[float]], speed_m_s: float | None = None, hold_s: float = 0.0,
                   end: str = "land") -> list[MissionItem]:
    """Take off to the first waypoint's altitude, fly the waypoints (local NED), then ``end``.

    Parameters
    ----------
    waypoints : sequence of (north_m, east_m, altitude_m)
        Positions about the origin; altitudes above it.
    speed_m_s : float, optional
        Speed of the legs (DO_CHANGE_SPEED); default the autopilot's MPC_XY_CRUISE.
    hold_s : float
        Hold at each waypoint (s).
    end : {"land", "rtl", "hold"}

    Raises
    ------
    MissionOptionError
        For bad options, naming the waypoint.
    """
    if not waypoints:
        raise MissionOptionError("a waypoint mission needs at least one waypoint")
    points = []
    for k, wp in enumerate(waypoints):
        if not isinstance(wp, (list, tuple)) or len(wp) != 3:
            raise MissionOptionError(f"waypoint {k + 1} must be [north_m, east_m, altitude_m], got {wp!r}")
        points.append((_within(f"waypoint {k + 1} north", wp[0], -1000.0, 1000.0, " m"),
                       _within(f"waypoint {k + 1} east", wp[1], -1000.0, 1000.0, " m"),
                       _within(f"waypoint {k + 1} altitude", wp[2], 0.0, 1000.0, " m", low_open=True)))
    hold = _within("hold", hold_s, 0.0, 3600.0, " s")
    if end not in ("land", "rtl", "hold"):
        raise MissionOptionError(f"end must be 'land', 'rtl' or 'hold', got {end!r}")
    items = [_item(0, mavlink.MAV_CMD_NAV_TAKEOFF, z=-points[0][2])]
    if speed_m_s is not None:
        speed = _within("speed", speed_m_s, 0.05, 10.0, " m/s")
        items.append(_item(0, mavlink.MAV_CMD_DO_CHANGE_SPEED, _MISSION, (1.0, speed, -1.0, 0.0)))
    for north, east, altitude in points:
        x, y = _local_xy(north, east)
        items.append(_item(0, mavlink.MAV_CMD_NAV_WAYPOINT, params=(hold, 0.1, 0.0, _NAN), x=x, y=y, z=-altitude))
    if end == "land":
        items.append(_item(0, mavlink.MAV_CMD_NAV_LAND, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT))
    elif end == "rtl":
        items.append(_item(0, mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH, _MISSION))
    return _renumber(items)


def takeoff_land_items(altitude_m: float = 1.5, hold_s: float = 3.0) -> list[MissionItem]:
    """Take off to ``altitude_m`` above the origin, hold ``hold_s`` seconds, land.

    Raises
    ------
    MissionOptionError
        For bad options.
    """
    altitude = _within("altitude", altitude_m, 0.0, 1000.0, " m", low_open=True)
    hold = _within("hold", hold_s, 0.0, 3600.0, " s")
    return _renumber([
        _item(0, mavlink.MAV_CMD_NAV_TAKEOFF, z=-altitude),
        _item(0, mavlink.MAV_CMD_NAV_LOITER_TIME, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, (hold, 0.0, 0.0, _NAN)),
        _item(0, mavlink.MAV_CMD_NAV_LAND, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT),
    ])


def command_name(command: int) -> str:
    """``MAV_CMD_…`` name of a command id (``MMC_FIGURE8`` for the user-range one)."""
    return _COMMAND_NAMES.get(command, str(command))


def describe_items(items: Sequence[MissionItem]) -> str:
    """One line per item: sequence, command, frame and parameters."""
    lines = []
    for item in items:
        lines.append(f"{item.seq:3d} {command_name(item.command):<28} frame {item.frame} "
                     f"p1 {item.param1:g} p2 {item.param2:g} p3 {item.param3:g} p4 {item.param4:g} "
                     f"x {item.x} y {item.y} z {item.z:g}")
    return "\n".join(lines)


def check_mission(items: Sequence[MissionItem], params: Mapping[str, float] | None = None, airframe=None,
                  home_height_m: float | None = None, hint: bool = True) -> None:
    """Plan ``items`` as the autopilot will and run its pre-flight feasibility check.

    Parameters
    ----------
    items : sequence of MissionItem
    params : mapping, optional
        Parameter values that differ from the autopilot's defaults (e.g. read from the vehicle).
    airframe : firmware_py.interface.airframe.Airframe, optional
        Nominal airframe (default: the reference airframe).
    home_height_m : float, optional
        Height of home above the origin (default: the airframe's gear height).
    hint : bool
        Name the largest omega that passes in a refused figure-8's reason (costs a bisection).

    Raises
    ------
    MissionOptionError
        With the autopilot's reason for the first item it would refuse.
    """
    from firmware_py.interface.airframe import reference_airframe
    from firmware_py.mavlink.mission_items import MissionError
    from firmware_py.navigation.mission_plan import preflight_check
    from firmware_py.params import param_defaults

    airframe = airframe if airframe is not None else reference_airframe()
    values = {**param_defaults(), **(params or {})}
    height = getattr(airframe, "gear_height_m", DEFAULT_HOME_HEIGHT_M) if home_height_m is None else home_height_m
    try:
        preflight_check(items, values, airframe, (0.0, 0.0, -float(height)), hint=hint)
    except MissionError as exc:
        item = items[exc.seq] if 0 <= exc.seq < len(items) else None
        what = command_name(item.command) if item is not None else "mission"
        result = mavlink.enums["MAV_MISSION_RESULT"].get(exc.result)
        raise MissionOptionError(f"the autopilot would refuse {what} (item {exc.seq}, "
                                 f"{result.name if result else exc.result}): {str(exc).split(': ', 1)[-1]}") from exc


#: Ramps tried by :func:`flyable_ramp`, in periods of the figure-8.
RAMP_PERIODS = (1, 2, 3, 4, 5, 6)


def flyable_ramp(build: Callable[[float], Sequence[MissionItem]], omega_rad_s: float,
                 params: Mapping[str, float] | None = None,
                 periods: Sequence[int] = RAMP_PERIODS) -> tuple[float, Sequence[MissionItem]]:
    """The shortest ramp, in whole periods, with which the autopilot accepts a paper figure-8.

    A short amplitude ramp adds envelope-derivative terms to the reference's snap, so at high
    omega the ramp, not the loop, is what the masses cannot follow (a one-period ramp at
    1 rad/s needs twice the servo slew of the loop). ``build(ramp_s)`` returns the mission
    items with that ramp; each is checked as :func:`check_mission` checks it.

    Returns
    -------
    ramp_s, items
        The first ramp of ``periods`` that passes, and its items.

    Raises
    ------
    MissionOptionError
        The refusal of the shortest ramp (with the largest omega that passes) if none does.
    """
    period_s = 2.0 * math.pi / omega_rad_s
    for k in periods:
        items = build(k * period_s)
        try:
            check_mission(items, params=params, hint=False)
        except MissionOptionError:
            continue
        return k * period_s, items
    items = build(periods[0] * period_s)
    try:
        check_mission(items, params=params)  # refused again, now naming the largest omega that passes
    except MissionOptionError as exc:
        raise MissionOptionError(f"{exc} with a {periods[0]}-period ramp; no ramp of {periods[0]} to {periods[-1]} "
                                 "periods passes") from exc
    return periods[0] * period_s, items


def planned_duration_s(items: Sequence[MissionItem], params: Mapping[str, float] | None = None, airframe=None,
                       home_height_m: float | None = None) -> float:
    """Vehicle time the references of ``items`` take, planned from home as the autopilot plans them (s).

    Arming, the estimator's convergence and the disarm delay are not included
    (:func:`firmware_py.navigation.mission_plan.planned_duration_s`).

    Raises
    ------
    MissionOptionError
        If the autopilot would refuse the mission.
    """
    from firmware_py.interface.airframe import reference_airframe
    from firmware_py.mavlink.mission_items import MissionError
    from firmware_py.navigation.mission_plan import planned_duration_s as plan_duration
    from firmware_py.params import param_defaults

    airframe = airframe if airframe is not None else reference_airframe()
    values = {**param_defaults(), **(params or {})}
    height = getattr(airframe, "gear_height_m", DEFAULT_HOME_HEIGHT_M) if home_height_m is None else home_height_m
    try:
        return plan_duration(items, values, airframe, (0.0, 0.0, -float(height)))
    except MissionError as exc:
        raise MissionOptionError(f"the autopilot would refuse the mission: {exc}") from exc
