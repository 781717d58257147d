"""Commander: flight modes, arming checks, failsafes, and the reference each mode flies.

Pure and clocked by vehicle time: :meth:`Commander.update` takes the estimate and the
vehicle time and returns the reference to track and whether the rotors may spin. Requests
(arm, take-off, mode changes, missions, offboard set-points) are method calls that return
a :class:`Result`; the MAVLink layer turns those into COMMAND_ACKs and STATUSTEXTs.
Failsafe hooks (link loss, battery, estimator health, geofence) switch modes according to
their action parameters and are announced through :attr:`Commander.events`.
"""

from __future__ import annotations

import enum
import logging
import math
from dataclasses import dataclass, field
from typing import Callable, Sequence

from firmware_py.estimation.state import EstimatorState
from firmware_py.navigation.trajectory import Hover, Land, Reference, TakeOff, TrajectoryPoint, WaypointPath

__all__ = ["Commander", "Mode", "Result", "MissionLeg"]

log = logging.getLogger(__name__)


class Mode(enum.Enum):
    """Flight modes (PX4's navigation states, reduced to what this vehicle flies)."""

    DISARMED = "disarmed"
    IDLE = "armed-idle"
    TAKEOFF = "takeoff"
    HOLD = "hold"
    MISSION = "mission"
    OFFBOARD = "offboard"
    LAND = "land"
    RETURN = "return"


#: Aliases of the modes the clocked step tests: looking a member up on an Enum class costs
#: about 0.25 us on Python 3.11, a module global a few ns.
_DISARMED, _IDLE, _OFFBOARD, _MISSION, _LAND = Mode.DISARMED, Mode.IDLE, Mode.OFFBOARD, Mode.MISSION, Mode.LAND

_ZERO3 = (0.0, 0.0, 0.0)

#: A landing reference descends this far below the expected resting height before it stops:
#: the descent goes on until the land detector fires, whatever the altitude estimate says.
LAND_OVERRUN_M = 2.0

#: Land detector: commanded thrust below this fraction of the weight, with no vertical motion.
LAND_THRUST_RATIO = 0.6
LAND_SPEED_M_S = 0.15
LAND_CONFIRM_S = 0.5
#: ... or the descending reference has left the (motionless) vehicle this far behind.
LAND_STALL_M = 0.5

#: Failsafe action parameter values.
ACTION_NONE, ACTION_HOLD, ACTION_RETURN, ACTION_LAND = 0, 1, 2, 3
#: Failsafe action of a failure nothing can fly through (a lost motor or IMU): stop the rotors.
ACTION_TERMINATE = 4


@dataclass(frozen=True)
class Result:
    """Outcome of a request: accepted or not, and why."""

    ok: bool
    reason: str = ""

    def __bool__(self) -> bool:
        return self.ok


@dataclass
class MissionLeg:
    """One executable leg of a mission.

    ``build(start_point)`` returns the reference to fly, starting from the reference point
    the vehicle is at; ``name`` is reported as the current item; ``index`` is the mission
    item sequence number the leg belongs to; ``controller``, if not None, is the
    SYS_CTRL_MODE value of the controller that flies this leg (see :attr:`Commander.leg_controller`).
    """

    index: int
    name: str
    build: Callable[[TrajectoryPoint], Reference]
    controller: int | None = None


@dataclass
class _Event:
    time_s: float
    severity: str  # "info", "warning", "critical"
    text: str


@dataclass
class Commander:
    """Mode logic of the autopilot.

    Parameters
    ----------
    params : mapping
        Parameter values (a :class:`~firmware_py.params.ParamStore`), read when used; the
        geofence limits, checked on every update, are cached and follow the store's changes
        through its ``subscribe``.
    """

    params: object
    mode: Mode = Mode.DISARMED
    events: list = field(default_factory=list)

    def __post_init__(self) -> None:
        self.home_ned_m: tuple[float, float, float] | None = None
        self.home_manual = False  # home was given by a position (DO_SET_HOME): arming keeps it
        self.landed = True
        self.reference: Reference = Hover((0.0, 0.0, 0.0))
        self.reference_start_s = 0.0
        self.point = TrajectoryPoint((0.0, 0.0, 0.0))
        self.mission: list[MissionLeg] = []
        self.mission_leg = 0
        self.reached: list[int] = []
        self._landed_since_s: float | None = None
        self._time_s = 0.0
        self._est: EstimatorState | None = None
        self._offboard_point: TrajectoryPoint | None = None
        self._offboard_time_s = -math.inf
        self._offboard_path: WaypointPath | None = None
        self._offboard_path_start_s = 0.0
        self._offboard_target: tuple | None = None
        self._failsafes: set[str] = set()
        #: Called with each announced event as it happens (the flight logger listens).
        self.event_listeners: list[Callable[[_Event], None]] = []
        self._on_param("GF_MAX_HOR_DIST", self.params["GF_MAX_HOR_DIST"])
        subscribe = getattr(self.params, "subscribe", None)
        if callable(subscribe):
            subscribe(self._on_param)

    def _on_param(self, name: str, value: float) -> None:
        """Refresh the cached geofence limits (radius, ceiling; m) when either changes."""
        if name in ("GF_MAX_HOR_DIST", "GF_MAX_VER_DIST"):
            self._geofence_m = (float(self.params["GF_MAX_HOR_DIST"]), float(self.params["GF_MAX_VER_DIST"]))

    # ------------------------------------------------------------------ helpers
    def _announce(self, severity: str, text: str) -> None:
        event = _Event(self._time_s, severity, text)
        self.events.append(event)
        for listener in self.event_listeners:
            listener(event)
        getattr(log, "warning" if severity != "info" else "info")("%s", text)

    def pop_events(self) -> list:
        """Events since the last call (for STATUSTEXT)."""
        out, self.events = self.events, []
        return out

    def _fly(self, reference: Reference, mode: Mode | None = None) -> None:
        self.reference = reference
        self.reference_start_s = self._time_s
        if mode is not None and mode != self.mode:
            self._announce("info", f"mode: {mode.value}")
            self.mode = mode

    def _here(self) -> TrajectoryPoint:
        """Where the vehicle should be now: the current reference point, at rest."""
        return TrajectoryPoint(self.point.position, yaw=self.point.yaw)

    @property
    def leg_controller(self) -> int | None:
        """The controller the current mission leg asks for (None: SYS_CTRL_MODE's)."""
        if self.mode is not _MISSION or not 0 <= self.mission_leg < len(self.mission):
            return None
        return self.mission[self.mission_leg].controller

    @property
    def armed(self) -> bool:
        """True unless disarmed."""
        return self.mode is not _DISARMED

    @property
    def flying(self) -> bool:
        """True when airborne or taking off."""
        return self.mode is not _DISARMED and not self.landed

    # ------------------------------------------------------------------ requests
    def arm(self, force: bool = False) -> Result:
        """Arm, after the pre-arm checks (estimator converged and healthy, on the ground).

        As PX4, arming sets home to the current position (unless home was set to a given
        position): the take-off starts at home's height, however long the vehicle waited.
        """
        if self.armed:
            return Result(True, "already armed")
        est = self._est
        if not force:
            if est is None:
                return Result(False, "arming denied: no sensor data yet")
            if not est.healthy:
                return Result(False, "arming denied: estimator unhealthy")
            if not est.converged:
                return Result(False, "arming denied: estimator not converged")
            if not self.landed:
                return Result(False, "arming denied: not landed")
        pos = est.position_ned_m if est is not None else (0.0, 0.0, 0.0)
        yaw = est.euler_rad[2] if est is not None else 0.0
        if (est is not None and not self.home_manual) or self.home_ned_m is None:
            self.home_ned_m = tuple(pos)
        self.point = TrajectoryPoint(pos, yaw=yaw)
        self._fly(Hover(pos, yaw), Mode.IDLE)
        self._failsafes.clear()
        self._announce("info", "armed" + (" (forced)" if force else ""))
        return Result(True)

    def disarm(self, force: bool = False) -> Result:
        """Disarm; refused in flight unless forced (which stops the rotors at once)."""
        if not self.armed:
            return Result(True, "already disarmed")
        if self.flying and not force:
            return Result(False, "disarming denied: in flight (use force)")
        self.mode = Mode.DISARMED
        self._announce("info", "disarmed" + (" (forced)" if force else ""))
        return Result(True)

    def set_home(self, position_ned_m: Sequence[float], manual: bool = True) -> Result:
        """Set the home position (NED); ``manual`` (a given position, not the vehicle's): arming keeps it."""
        if len(position_ned_m) != 3 or not all(math.isfinite(v) for v in position_ned_m):
            return Result(False, "home must be three finite numbers")
        self.home_ned_m = tuple(float(v) for v in position_ned_m)
        self.home_manual = bool(manual)
        return Result(True)

    def takeoff(self, altitude_m: float | None = None) -> Result:
        """Climb to ``altitude_m`` above home (default MIS_TAKEOFF_ALT), then hold."""
        if not self.armed:
            return Result(False, "take-off denied: disarmed")
        if altitude_m is None or (isinstance(altitude_m, float) and math.isnan(altitude_m)):
            altitude_m = float(self.params["MIS_TAKEOFF_ALT"])
        if not math.isfinite(altitude_m) or not 0.2 <= altitude_m <= 100.0:
            return Result(False, f"take-off altitude {altitude_m!r} m outside [0.2, 100] m")
        if self.mode is Mode.TAKEOFF:
            return Result(True, "already taking off")
        start = self._here()
        home_d = self.home_ned_m[2] if self.home_ned_m else start.position[2]
        target_climb = start.position[2] - (home_d - altitude_m)
        if target_climb <= 0.0:
            self._fly(Hover(start.position, start.yaw), Mode.HOLD)
            return Result(True, "already above take-off altitude")
        self._fly(TakeOff(start.position, altitude_m - home_d, float(self.params["MPC_TKO_SPEED"]),
                          float(self.params["MPC_ACC_MAX"]), yaw_rad=start.yaw), Mode.TAKEOFF)
        self.landed = False
        return Result(True)

    def hold(self) -> Result:
        """Hold the current position."""
        if not self.flying:
            return Result(False, "hold denied: not flying")
        here = self._here()
        self._fly(Hover(here.position, here.yaw), Mode.HOLD)
        return Result(True)

    def land(self, speed_m_s: float | None = None) -> Result:
        """Descend at MPC_LAND_SPEED (or ``speed_m_s``) until landed, then disarm after COM_DISARM_LAND."""
        if not self.flying:
            return Result(False, "land denied: not flying")
        if self.mode is Mode.LAND and speed_m_s is None:
            return Result(True, "already landing")
        here = self._here()
        speed = float(self.params["MPC_LAND_SPEED"]) if speed_m_s is None else float(speed_m_s)
        self._fly(Land(here.position, speed, max(float(self.params["MPC_ACC_MAX"]), speed),
                       ground_down_m=self._ground_down_m(here), yaw_rad=here.yaw), Mode.LAND)
        return Result(True)

    def _ground_down_m(self, here: TrajectoryPoint) -> float:
        """Where a landing reference ends: well below the expected resting height."""
        rest_d = self.home_ned_m[2] if self.home_ned_m else here.position[2]
        return max(rest_d, here.position[2]) + LAND_OVERRUN_M

    def return_to_launch(self) -> Result:
        """Climb to RTL_RETURN_ALT, fly above home, land."""
        if not self.flying:
            return Result(False, "return denied: not flying")
        if self.home_ned_m is None:
            return Result(False, "return denied: no home position")
        here = self._here()
        hn, he, hd = self.home_ned_m
        alt_d = min(here.position[2], hd - float(self.params["RTL_RETURN_ALT"]))
        waypoints = [here.position, (here.position[0], here.position[1], alt_d), (hn, he, alt_d)]
        self._fly(WaypointPath(waypoints, float(self.params["MPC_XY_CRUISE"]), float(self.params["MPC_ACC_MAX"]),
                               yaw_rad=here.yaw), Mode.RETURN)
        return Result(True)

    def set_mission(self, legs: Sequence[MissionLeg]) -> Result:
        """Replace the mission (not allowed while it is being flown)."""
        if self.mode is Mode.MISSION:
            return Result(False, "mission change denied: mission running (hold first)")
        self.mission = list(legs)
        self.mission_leg = 0
        self.reached = []
        return Result(True)

    def start_mission(self, first_leg: int = 0) -> Result:
        """Fly the mission from leg ``first_leg`` (take-off legs lift the vehicle off)."""
        if not self.armed:
            return Result(False, "mission denied: disarmed")
        if not self.mission:
            return Result(False, "mission denied: no mission")
        if not 0 <= first_leg < len(self.mission):
            return Result(False, f"mission denied: no item {first_leg}")
        self.mission_leg = first_leg
        self.landed = False
        self.mode = Mode.MISSION
        self._announce("info", "mode: mission")
        self._start_leg()
        return Result(True)

    def _start_leg(self) -> None:
        leg = self.mission[self.mission_leg]
        try:
            reference = leg.build(self._here())
        except ValueError as exc:
            self._announce("critical", f"mission item {leg.index} refused: {exc}")
            self.hold()
            return
        self._fly(reference)

    def set_offboard_point(self, point: TrajectoryPoint) -> Result:
        """Accept an offboard set-point (stamped with the current vehicle time)."""
        values = (*point.position, *point.velocity, *point.acceleration, point.yaw, point.yaw_rate)
        if not all(math.isfinite(v) for v in values):
            return Result(False, "offboard set-point must be finite")
        if point.velocity == _ZERO3 and point.acceleration == _ZERO3:
            # A position-only set-point: steps are flown along a smooth path, as a position
            # controller with velocity and acceleration limits would (no overshoot).
            target = (*point.position, point.yaw)
            if self._offboard_target is None or max(abs(a - b) for a, b in zip(target, self._offboard_target)) > 1e-6:
                start = self._offboard_point if self.mode is Mode.OFFBOARD and self._offboard_point else self._here()
                self._offboard_path = WaypointPath([start.position, target], float(self.params["MPC_XY_CRUISE"]),
                                                   float(self.params["MPC_ACC_MAX"]), yaw_rad=start.yaw)
                self._offboard_path_start_s = self._time_s
                self._offboard_target = target
        else:
            self._offboard_path = None
            self._offboard_target = None
            self._offboard_point = point
        self._offboard_time_s = self._time_s
        return Result(True)

    def start_offboard(self) -> Result:
        """Enter offboard mode (needs a recent set-point, as PX4 does)."""
        if not self.flying:
            return Result(False, "offboard denied: not flying")
        if self._time_s - self._offboard_time_s > float(self.params["COM_OF_LOSS_T"]):
            return Result(False, "offboard denied: no recent set-point")
        if self._offboard_path is not None:
            self._offboard_point = self._offboard_path.sample(0.0)
        self.mode = Mode.OFFBOARD
        self._announce("info", "mode: offboard")
        return Result(True)

    # ------------------------------------------------------------------ failsafes
    def _failsafe(self, name: str, action: int, text: str) -> None:
        if name in self._failsafes:
            return
        self._failsafes.add(name)
        self._announce("critical", f"failsafe: {text}")
        if not self.flying or action == ACTION_NONE:
            return
        if action == ACTION_HOLD:
            self.hold()
        elif action == ACTION_RETURN and self.mode not in (Mode.RETURN, Mode.LAND):
            if not self.return_to_launch():
                self.land()
        elif action == ACTION_LAND:
            self.land()
        elif action == ACTION_TERMINATE:
            self.disarm(force=True)

    @property
    def active_failsafes(self) -> frozenset[str]:
        """Names of the failsafes that have fired and not been cleared."""
        return frozenset(self._failsafes)

    @property
    def in_failsafe(self) -> bool:
        """Whether any failsafe has fired and not been cleared (cheaper than :attr:`active_failsafes`)."""
        return bool(self._failsafes)

    def reposition(self, position_ned_m: Sequence[float], yaw_rad: float | None = None,
                   speed_m_s: float | None = None) -> Result:
        """Fly a smooth path to a point and hold there (DO_REPOSITION)."""
        if not self.flying:
            return Result(False, "reposition denied: not flying")
        if len(position_ned_m) != 3 or not all(math.isfinite(v) for v in position_ned_m):
            return Result(False, "reposition target must be three finite numbers")
        here = self._here()
        yaw = here.yaw if yaw_rad is None or not math.isfinite(yaw_rad) else float(yaw_rad)
        speed = float(self.params["MPC_XY_CRUISE"]) if speed_m_s is None else float(speed_m_s)
        try:
            path = WaypointPath([here.position, (*position_ned_m, yaw)], speed, float(self.params["MPC_ACC_MAX"]),
                                yaw_rad=here.yaw)
        except ValueError as exc:
            return Result(False, f"reposition refused: {exc}")
        self._fly(path, Mode.HOLD)
        return Result(True)

    def clear_failsafe(self, name: str) -> None:
        """Re-arm a failsafe once its cause is gone (e.g. the link is back)."""
        if name in self._failsafes:
            self._failsafes.discard(name)
            self._announce("info", f"{name} recovered")

    def report_link_lost(self) -> None:
        """The ground-station link timed out (COM_DL_LOSS_T)."""
        self._failsafe("link", int(self.params["NAV_DLL_ACT"]), "ground-station link lost")

    def report_failure(self, name: str, action: int, text: str, land_speed_m_s: float | None = None) -> None:
        """A failure the detector declared (docs/faults.md): announce it and act (once per failure and arming);
        a landing it starts descends at ``land_speed_m_s`` (default MPC_LAND_SPEED)."""
        if name in self._failsafes:
            return
        if action == ACTION_LAND and land_speed_m_s is not None and self.flying:
            self._failsafes.add(name)
            self._announce("critical", f"failsafe: {text}")
            self.land(land_speed_m_s)
            return
        self._failsafe(name, action, text)

    def report_battery(self, remaining: float) -> None:
        """Remaining battery fraction, for the low- and critical-battery failsafes."""
        if remaining <= float(self.params["BAT_CRIT_THR"]):
            self._failsafes.discard("battery-low")
            self._failsafe("battery-critical", ACTION_LAND, f"battery critical ({remaining:.0%})")
        elif remaining <= float(self.params["BAT_LOW_THR"]):
            self._failsafe("battery-low", int(self.params["COM_LOW_BAT_ACT"]), f"battery low ({remaining:.0%})")

    def _check_geofence(self, est: EstimatorState) -> None:
        home = self.home_ned_m
        if home is None or self.landed or self.mode is _DISARMED:
            return
        pn, pe, pd = est.position_ned_m
        dn = pn - home[0]
        de = pe - home[1]
        up = home[2] - pd
        radius, ceiling = self._geofence_m
        if radius > 0.0 and math.hypot(dn, de) > radius:
            self._failsafe("geofence", int(self.params["GF_ACTION"]), f"geofence radius {radius:g} m breached")
        elif ceiling > 0.0 and up > ceiling:
            self._failsafe("geofence", int(self.params["GF_ACTION"]), f"geofence ceiling {ceiling:g} m breached")

    # ------------------------------------------------------------------ the clocked step
    def update(self, time_s: float, est: EstimatorState,
               thrust_ratio: float | None = None) -> tuple[TrajectoryPoint, bool]:
        """Advance the mode logic to ``time_s`` and return (reference point, rotors enabled).

        ``thrust_ratio`` is the last commanded collective thrust over the weight; the land
        detector needs it (without it, it falls back to the altitude estimate).
        """
        self._time_s = time_s
        self._est = est
        if self.mode is _DISARMED:
            self.landed = True
            self.point = TrajectoryPoint(est.position_ned_m, yaw=est.euler_rad[2])
            return self.point, False
        if not est.healthy:
            self._failsafe("estimator", int(self.params["COM_EST_ACT"]), "estimator unhealthy")
        self._check_geofence(est)
        if self.mode is _OFFBOARD:
            if time_s - self._offboard_time_s > float(self.params["COM_OF_LOSS_T"]):
                self._announce("warning", "offboard set-points stopped: holding")
                self.hold()
            else:
                if self._offboard_path is not None:
                    self._offboard_point = self._offboard_path.sample(time_s - self._offboard_path_start_s)
                self.point = self._offboard_point
                return self.point, True
        reference = self.reference
        t_ref = time_s - self.reference_start_s
        self.point = point = reference.sample(t_ref)
        if t_ref >= reference.duration_s:
            self._reference_done()
        mode = self.mode
        if mode is _IDLE:
            return point, True
        if mode is _LAND or (mode is _MISSION and isinstance(self.reference, Land)):
            self._detect_landing(time_s, est, thrust_ratio)
            return self.point, self.mode is not _DISARMED
        self._landed_since_s = None
        return point, True

    def _reference_done(self) -> None:
        mode = self.mode
        if mode is Mode.TAKEOFF:
            self._announce("info", "take-off complete")
            self.hold()
        elif mode is Mode.MISSION:
            index = self.mission[self.mission_leg].index
            last_of_item = (self.mission_leg + 1 == len(self.mission)
                            or self.mission[self.mission_leg + 1].index != index)
            if last_of_item and index not in self.reached:
                self.reached.append(index)
            if self.mission_leg + 1 < len(self.mission):
                self.mission_leg += 1
                self._start_leg()
            else:
                self._announce("info", "mission complete")
                if not self.landed:
                    self.hold()
        elif mode is Mode.RETURN:
            self.land()

    def _detect_landing(self, time_s: float, est: EstimatorState, thrust_ratio: float | None) -> None:
        """Landed: no vertical motion, and the thrust no longer carries the weight.

        Called while descending (landing, or a mission's landing leg). As PX4's land
        detector, it relies on the thrust: on the ground the descending reference makes the
        controller cut thrust, which it cannot do in the air without falling. Only without a
        thrust figure does it trust the altitude estimate.
        """
        still = abs(est.velocity_ned_m_s[2]) < LAND_SPEED_M_S
        if thrust_ratio is not None:
            # A controller without integral action (the paper's baseline) keeps some thrust on
            # the ground; it is grounded once it cannot follow the reference down any more.
            stalled = self.point.position[2] - est.position_ned_m[2] > LAND_STALL_M
            grounded = thrust_ratio < LAND_THRUST_RATIO or stalled
        else:
            home_d = self.home_ned_m[2] if self.home_ned_m else 0.0
            grounded = est.position_ned_m[2] > home_d - 0.05
        if grounded and still:
            if self._landed_since_s is None:
                self._landed_since_s = time_s
            if time_s - self._landed_since_s < LAND_CONFIRM_S:
                return
            if not self.landed:
                self._announce("info", "landing detected")
                self.landed = True
            delay = float(self.params["COM_DISARM_LAND"])
            if delay > 0.0 and time_s - self._landed_since_s >= LAND_CONFIRM_S + delay:
                self.mode = _DISARMED
                self._announce("info", "disarmed (landed)")
        else:
            self._landed_since_s = None
