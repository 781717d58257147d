"""Scripted test flights: link services that fly a fixed sequence through the commander, then end the run.

``mmc-autopilot --script NAME`` (and ``mmc-sitl --script NAME``) adds ``SCRIPTS[NAME]`` to
the link services (:func:`firmware_py.autopilot_main.build_services`), so a flight can be
tested and benchmarked without a ground station. A script is a
:data:`firmware_py.hil_link.LinkService`: called after every autopilot step with the
software, the frame and the command; timed by vehicle time only; it ends the run with
``software.request_finish`` (failed if the sequence did not complete in time). It works
with the real autopilot and with the stand-in (:mod:`firmware_py.standin`), whose
commander offers the same requests.
"""

from __future__ import annotations

import logging
from typing import TYPE_CHECKING

from firmware_py.interface.messages import ActuatorCommand, SensorFrame

if TYPE_CHECKING:
    from firmware_py.hil_link import FlightSoftware

__all__ = ["SCRIPTS", "TakeoffHoverLand"]

log = logging.getLogger(__name__)


class TakeoffHoverLand:
    """Link service flying arm, take-off, hover, land through the commander; then ends the run.

    Timed by vehicle time only. Arming is retried every frame from ``arm_after_s`` on
    (the pre-arm checks wait for the estimator); the run fails if the sequence has not
    completed by ``give_up_s``.

    Parameters
    ----------
    altitude_m : float
        Take-off altitude above home.
    hover_s : float
        Hover time after the take-off completes.
    arm_after_s : float
        First arming attempt.
    give_up_s : float
        Vehicle time by which the vehicle must have landed and disarmed.
    """

    name = "takeoff-hover-land"

    def __init__(self, altitude_m: float = 1.0, hover_s: float = 3.0, arm_after_s: float = 1.0,
                 give_up_s: float = 120.0) -> None:
        self.altitude_m = altitude_m
        self.hover_s = hover_s
        self.arm_after_s = arm_after_s
        self.give_up_s = give_up_s
        self.phase = "wait"
        self._hover_start_s = 0.0

    def __call__(self, software: FlightSoftware, frame: SensorFrame, command: ActuatorCommand) -> None:
        t = frame.time_us * 1e-6
        commander = software.autopilot.commander
        phase = self.phase
        if phase == "done":
            return
        if t > self.give_up_s:
            software.request_finish(f"{self.name}: not completed by t={self.give_up_s:g}s (phase {phase})", ok=False)
            self.phase = "done"
        elif phase == "wait":
            if t >= self.arm_after_s and commander.arm():
                result = commander.takeoff(self.altitude_m)
                if not result:
                    software.request_finish(f"{self.name}: take-off refused: {result.reason}", ok=False)
                    self.phase = "done"
                else:
                    log.info("%s: armed and taking off at t = %.3f s", self.name, t)
                    self.phase = "takeoff"
        elif phase == "takeoff":
            if commander.mode.value == "hold":
                self._hover_start_s = t
                log.info("%s: hovering at t = %.3f s", self.name, t)
                self.phase = "hover"
        elif phase == "hover":
            if t - self._hover_start_s >= self.hover_s:
                result = commander.land()
                if not result:
                    software.request_finish(f"{self.name}: landing refused: {result.reason}", ok=False)
                    self.phase = "done"
                else:
                    log.info("%s: landing at t = %.3f s", self.name, t)
                    self.phase = "land"
        elif phase == "land":
            if not commander.armed:
                software.request_finish(f"{self.name} complete at t={t:.3f}s")
                self.phase = "done"


#: Scripted flights selectable with ``--script``.
SCRIPTS = {TakeoffHoverLand.name: TakeoffHoverLand}
