"""MAV_CMD_INJECT_FAILURE in the autopilot: PX4's semantics, gated by SYS_FAILURE_EN.

:class:`FailureInjection` decides on a request (denied while ``SYS_FAILURE_EN`` is 0, as in
PX4; unsupported combinations refused by :func:`firmware_py.interface.faults.check`), applies
the faults the autopilot owns (the battery monitor, the ground-station link) and queues the
vehicle's for the sim link: :class:`firmware_py.hil_link.FlightSoftware` sends them with the
next answer, so they act from the same frame in-process and behind the link (docs/faults.md).
"""

from __future__ import annotations

import logging

from pymavlink.dialects.v20 import common as mavlink

from firmware_py.interface.faults import AUTOPILOT_UNITS, Fault, FaultError, check
from firmware_py.params import ParamDef

__all__ = ["PARAMS", "FailureInjection"]

log = logging.getLogger(__name__)

PARAMS = (
    ParamDef("SYS_FAILURE_EN", 0, 0, 1, "", "Failure injection (MAV_CMD_INJECT_FAILURE): 0 disabled, 1 enabled",
             kind="int", group="System"),
)


class FailureInjection:
    """Failure-injection requests of one autopilot.

    Parameters
    ----------
    params : ParamStore
    """

    def __init__(self, params) -> None:
        self.params = params
        #: Vehicle faults accepted and not yet sent to the vehicle.
        self.outbox: list[Fault] = []
        #: The autopilot's own faults now acting, by (unit, instance).
        self.active: dict[tuple[str, int], Fault] = {}
        #: Scheduled faults of the autopilot's own units (``--fault``, scenarios), earliest first.
        self.pending: list[Fault] = []

    def schedule(self, faults) -> None:
        """Apply each of ``faults`` (autopilot units, with a time) at its vehicle time; not gated by
        SYS_FAILURE_EN (the simulator's own faults, as ArduPilot's SIM_ parameters).

        Raises
        ------
        FaultError
            For a vehicle unit or a fault without a time.
        """
        for fault in faults:
            if fault.unit not in AUTOPILOT_UNITS or fault.time_s is None:
                raise FaultError(f"{fault}: the autopilot schedules only timed {', '.join(sorted(AUTOPILOT_UNITS))} "
                                 "faults")
        self.pending = sorted([*self.pending, *faults], key=lambda f: f.time_s)

    def due(self, time_s: float) -> None:
        """Apply the scheduled faults due at ``time_s`` (once per frame)."""
        while self.pending and self.pending[0].time_s <= time_s + 1e-9:
            fault = self.pending.pop(0).at(None)
            self._apply(fault)
            log.warning("t = %.3f s: scheduled failure %s", time_s, fault)

    def request(self, fault: Fault, time_s: float = 0.0) -> tuple[int, str]:
        """Decide on one injection; returns (MAV_RESULT, text for STATUSTEXT)."""
        if int(self.params["SYS_FAILURE_EN"]) != 1:
            log.warning("%s denied: failure injection disabled (SYS_FAILURE_EN = 0)", fault.at(None))
            return mavlink.MAV_RESULT_DENIED, "failure injection disabled (SYS_FAILURE_EN = 0)"
        problem = check(fault.unit, fault.type, fault.instance)
        if problem:
            log.warning("failure injection refused: %s", problem)
            return mavlink.MAV_RESULT_UNSUPPORTED, f"injection refused: {problem}"
        fault = fault.at(None)
        if fault.unit in AUTOPILOT_UNITS:
            self._apply(fault)
        else:
            self.outbox.append(fault)
        verb = "cleared" if fault.type == "ok" else "injected"
        log.warning("t = %.3f s: failure %s: %s", time_s, verb, fault)
        return mavlink.MAV_RESULT_ACCEPTED, f"failure {verb}: {fault}"

    def _apply(self, fault: Fault) -> None:
        """An autopilot fault acts from now (``ok`` clears its unit and instance)."""
        key = (fault.unit, fault.instance)
        if fault.type == "ok":
            self.active.pop(key, None)
        else:
            self.active[key] = fault

    def take_outbox(self) -> list[Fault]:
        """The vehicle faults to forward now."""
        out, self.outbox = self.outbox, []
        return out

    def battery_report(self, commander, remaining: float) -> None:
        """Report the battery monitor's ``remaining`` to ``commander`` as the battery faults change it: off, no
        reading (a warning once); wrong, a reading near empty (the critical-battery failsafe)."""
        if self.active and self.is_active("battery", "off"):
            commander.report_failure("battery-monitor", 0, "battery monitor lost: no battery state (failsafes blind)")
        elif self.active and self.is_active("battery", "wrong"):
            commander.report_battery(min(remaining, 0.05))
        else:
            commander.report_battery(remaining)

    def is_active(self, unit: str, type_: str | None = None) -> bool:
        """Whether an autopilot fault of ``unit`` (of ``type_``, if given) acts."""
        return any(f.unit == unit and (type_ is None or f.type == type_) for f in self.active.values())
