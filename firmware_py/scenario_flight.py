"""The autopilot's end of a scenario: build the flight software and fly the mission as a script.

:func:`build_scenario_software` builds the autopilot a scenario describes (its design
airframe, parameters and controller) with a :class:`ScenarioScript` as its first link
service; ``mmc-autopilot --scenario FILE`` adds the ground-station links after it, a
campaign worker flies it alone (``sitl.scenario.fly``). Timed by vehicle time only, the
script waits for the estimator, arms (setting home there, as the commander does when no
ground station set it earlier: the same home with or without one), takes off if the
schedule asks, plans the mission with the autopilot's own planner, hands the legs to the
commander, starts it, lands when it ends in a hold, and ends the run once disarmed. Each
frame it records the autopilot's half of the flight record
(:data:`firmware_py.interface.flight_record.AUTOPILOT_COLUMNS`).

It also runs the battery monitor the ground-station service runs
(:class:`firmware_py.battery.BatteryMonitor`), so that a run's low-battery failsafes do not
depend on whether a ground station is attached.
"""

from __future__ import annotations

import logging
import math
from pathlib import Path
from typing import TYPE_CHECKING

from firmware_py.interface.flight_record import AUTOPILOT_COLUMNS, MODE_CODES, ColumnLog, failsafe_mask
from firmware_py.interface.geodesy import Home
from firmware_py.interface.messages import ActuatorCommand, SensorFrame
from firmware_py.interface.scenario import Scenario
from firmware_py.commander import Mode

if TYPE_CHECKING:
    from firmware_py.hil_link import FlightSoftware

__all__ = ["ScenarioScript", "build_scenario_software"]

log = logging.getLogger(__name__)

#: After a disarm in the air, the run goes on this long (vehicle s): long enough to fall to the ground.
FALL_S = 3.0

_NAN3 = (math.nan, math.nan, math.nan)
_UNKNOWN_MODE = 99
_MISSION_CODE = MODE_CODES["mission"]
_MISSION_MODE = Mode.MISSION


class ScenarioScript:
    """Link service flying a scenario's schedule and mission; records the autopilot's half.

    Parameters
    ----------
    scenario : Scenario
    record_path : path-like, optional
        Where :meth:`close` writes the recorded half (two-program runs); None keeps it in
        :attr:`log` only.
    """

    name = "scenario"

    def __init__(self, scenario: Scenario, record_path: str | Path | None = None) -> None:
        from firmware_py.mavlink.mission_items import MissionItem

        self.scenario = scenario
        self.items = [MissionItem(*item) for item in scenario.mission]
        self.record_path = None if record_path is None else Path(record_path)
        self.log = ColumnLog(AUTOPILOT_COLUMNS)
        self._extend = self.log.extend
        self.phase = "wait"
        self.error: str | None = None
        self._settle_end_s = 0.0
        self._landed_before = True  # the commander's landed flag in the previous frame
        self._fall_end_s = 0.0
        self._last_mode = None  # the commander's mode in the previous frame, and its code
        self._last_code = _UNKNOWN_MODE
        self._software: FlightSoftware | None = None
        self._battery = None  # the BatteryMonitor, made with the first estimate

    # ------------------------------------------------------------------ the sequence
    def __call__(self, software: FlightSoftware, frame: SensorFrame, command: ActuatorCommand) -> None:
        self._software = software
        ap = software.autopilot
        commander = ap.commander
        t_us = frame.time_us
        phase = self.phase
        if phase == "mission" and commander.mode is _MISSION_MODE:  # flying the mission: nothing to decide
            self._landed_before = commander.landed
        elif phase != "done":
            self._advance(software, ap, commander, t_us * 1e-6)
        est = ap.estimate
        if est is not None and (self._battery is None or est.time_us >= self._battery.next_us):
            self._battery_step(ap, commander, est)
        ref = ap.reference
        if commander.mode is self._last_mode:
            mode = self._last_code
        else:
            self._last_mode = commander.mode
            mode = self._last_code = MODE_CODES.get(commander.mode.value, _UNKNOWN_MODE)
        seq = commander.mission[commander.mission_leg].index if mode == _MISSION_CODE and commander.mission else -1
        mask = failsafe_mask(commander.active_failsafes) if commander.in_failsafe else 0
        if est is not None and ref is not None:
            self._extend((t_us * 1e-6, *ref.position, *est.position_ned_m, *est.velocity_ned_m_s, *est.euler_rad, mode,
                          seq, mask))
        else:
            self._extend((t_us * 1e-6, *(ref.position if ref is not None else _NAN3),
                          *(est.position_ned_m if est is not None else _NAN3),
                          *(est.velocity_ned_m_s if est is not None else _NAN3),
                          *(est.euler_rad if est is not None else _NAN3), mode, seq, mask))

    def _advance(self, software, ap, commander, t: float) -> None:
        phase = self.phase
        landed_before, self._landed_before = self._landed_before, commander.landed
        if phase not in ("wait", "falling") and not landed_before and not commander.armed:
            # disarmed in the air (a failure terminated the flight): the vehicle falls; the run goes on until
            # it is down (the vehicle ends it on the ground strike) or FALL_S has passed
            log.warning("scenario: disarmed in flight at t = %.3f s; the vehicle falls", t)
            self.phase, self._fall_end_s = "falling", t + FALL_S
            return
        schedule = self.scenario.schedule
        if phase == "falling":
            if t >= self._fall_end_s:
                self._finish(software, f"disarmed in flight, down by t={t:.3f}s", ok=True)
        elif phase == "wait":
            est = ap.estimate
            if t < schedule.arm_after_s or est is None or not (est.converged and est.healthy):
                return
            commander.set_home(est.position_ned_m)
            if not commander.arm():
                return
            log.info("scenario: armed at t = %.3f s", t)
            if schedule.takeoff_altitude_m is not None:
                result = commander.takeoff(schedule.takeoff_altitude_m)
                if not result:
                    self._finish(software, f"take-off refused: {result.reason}", ok=False)
                    return
                self.phase = "takeoff"
            else:
                self._start_mission(software, ap, commander)
        elif phase == "takeoff":
            if commander.mode.value == "hold":
                self._settle_end_s = t + schedule.settle_s
                self.phase = "settle"
            elif not commander.armed:
                self._finish(software, f"disarmed during the take-off at t={t:.3f}s", ok=True)
        elif phase == "settle":
            if t >= self._settle_end_s:
                self._start_mission(software, ap, commander)
        elif phase == "mission":
            mode = commander.mode.value
            if mode == "disarmed":
                self._finish(software, f"scenario complete at t={t:.3f}s (disarmed)", ok=True)
            elif mode == "hold":  # the mission ended in the air, or a failsafe or a refused item holds it
                result = commander.land()
                log.info("scenario: mission over in a hold at t = %.3f s; landing (%s)", t, result.reason or "ok")
                self.phase = "landing"
            elif mode in ("land", "return"):
                self.phase = "landing"
        elif phase == "landing":
            if not commander.armed:
                self._finish(software, f"scenario complete at t={t:.3f}s (disarmed)", ok=True)
            elif commander.mode.value == "hold":
                commander.land()

    def _start_mission(self, software, ap, commander) -> None:
        from firmware_py.mavlink.mission_items import MissionError
        from firmware_py.navigation.mission_plan import PlanContext, plan_mission
        from firmware_py.navigation.trajectory import TrajectoryPoint

        if not self.items:  # nothing to fly: land after the take-off, if any
            self.phase = "mission"
            if commander.flying:
                commander.land()
            return
        ctx = PlanContext(ap.home, ap.params, ap.airframe, lambda: commander.home_ned_m)
        start = TrajectoryPoint(commander.point.position, yaw=commander.point.yaw)
        try:
            legs = plan_mission(self.items, ctx, start, feasibility=not self.scenario.mission_checked)
        except MissionError as exc:
            self._finish(software, f"mission refused: {exc}", ok=False)
            return
        for request in (commander.set_mission(legs), commander.start_mission(0)):
            if not request:
                self._finish(software, f"mission refused: {request.reason}", ok=False)
                return
        self.phase = "mission"

    def _finish(self, software, reason: str, ok: bool) -> None:
        self.phase = "done"
        software.request_finish(reason, ok=ok)

    def _battery_step(self, ap, commander, est) -> None:
        """The ground-station service's battery monitor (:class:`firmware_py.battery.BatteryMonitor`)."""
        if self._battery is None:
            from firmware_py.battery import BatteryMonitor

            self._battery = BatteryMonitor(ap)
        self._battery.step(est.time_us, est.rotor_speed_rad_s, commander.armed)

    # ------------------------------------------------------------------ the record
    def close(self) -> None:
        """Write the recorded half if a path was given, with how the run ended.

        ``error`` (set by the program when the flight software failed) goes with it.
        """
        if self.record_path is None:
            return
        software = self._software
        reason = software.finish_reason if software is not None else None
        self.log.save(self.record_path, {"finish_reason": reason,
                                         "finish_ok": bool(reason is not None and software.finish_ok),
                                         "error": self.error, "phase": self.phase})


def build_scenario_software(scenario: Scenario, home: Home | None = None, record_path: str | Path | None = None,
                            autopilot=None) -> FlightSoftware:
    """The flight software of a scenario, with its :class:`ScenarioScript` as the first link service.

    Parameters
    ----------
    scenario : Scenario
    home : Home, optional
        Geodetic NED origin (default: the SITL's).
    record_path : path-like, optional
        Where the script writes its half of the record at close.
    autopilot : optional
        A ready autopilot (tests); default: :class:`firmware_py.autopilot.Autopilot` from
        the scenario's design airframe, parameters and controller.

    Raises
    ------
    ScenarioError
        For a design airframe out of range.
    ValueError
        For an unknown parameter or a value out of its range.
    """
    from firmware_py.hil_link import FlightSoftware

    if autopilot is None:
        from firmware_py.autopilot import Autopilot
        from firmware_py.params import ParamError, ParamStore

        params = ParamStore()
        for name, value in scenario.params.items():
            try:
                params.set(name, value)
            except ParamError as exc:
                raise ValueError(f"scenario.params.{name}: {exc}") from None
        autopilot = Autopilot(airframe=scenario.design_airframe(), params=params, home=home or Home(),
                              controller=scenario.controller)
        autopilot.failures.schedule(_battery_faults(scenario))
    return FlightSoftware(autopilot, [ScenarioScript(scenario, record_path)])


def _battery_faults(scenario: Scenario) -> list:
    """The scenario's battery faults (this script's battery monitor applies them; the vehicle the others)."""
    from firmware_py.interface.faults import FaultError, scenario_fault

    out = []
    for k, entry in enumerate(scenario.faults):
        try:
            fault = scenario_fault(entry)
        except FaultError as exc:
            raise ValueError(f"scenario.faults[{k}]: {exc}") from None
        if fault.unit == "battery":
            out.append(fault)
    return out
