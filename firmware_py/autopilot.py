"""One autopilot step: a sensor frame in, actuator commands out.

:class:`Autopilot` is the whole flight software behind one function call. It runs the
estimator on every IMU frame, and the commander (mode logic, references) and the
controller (LQR or the paper's baseline) at ``SYS_CTRL_RATE``, all timed by the frames'
``time_us``; between control updates it repeats the last command. A mission leg may name
the controller that flies it (MIS_F8_CTRL for the paper's figure-8 item). The same object runs
in-process (:mod:`sitl.inprocess`) and behind the MAVLink links.
"""

from __future__ import annotations

import logging
import math
from typing import Callable

from firmware_py.interface.airframe import Airframe, reference_airframe
from firmware_py.interface.geodesy import Home
from firmware_py.interface.messages import ActuatorCommand, SensorFrame, TruthState

from firmware_py.commander import Commander
from firmware_py.estimation.state import EstimatorState
from firmware_py.failure_detection import FailureDetector, respond
from firmware_py.failure_injection import FailureInjection
from firmware_py.params import ParamStore

__all__ = ["Autopilot"]

log = logging.getLogger(__name__)

_STOP = ActuatorCommand((0.0, 0.0), (0.0, 0.0), armed=False)
_INF, _NINF = math.inf, -math.inf


class Autopilot:
    """The flight software of one vehicle.

    Parameters
    ----------
    airframe : Airframe, optional
        The *nominal* airframe the control design uses (default: the reference airframe).
    params : ParamStore, optional
        Parameters; a fresh store of all declared parameters by default.
    home : Home, optional
        Geodetic origin of the NED frame (for GPS).
    controller : {"lqr", "paper"}, optional
        Overrides SYS_CTRL_MODE: this autopilot's LQR tracking controller, or the paper's
        baseline.
    truth_source : callable, optional
        Debugging only: a function returning the plant's :class:`TruthState`; when given,
        the estimator is bypassed and control uses the truth.
    """

    def __init__(self, airframe: Airframe | None = None, params: ParamStore | None = None,
                 home: Home | None = None, controller: str | None = None,
                 truth_source: Callable[[], TruthState] | None = None) -> None:
        from firmware_py.control.controller import Controller, PaperBaselineController
        from firmware_py.estimation.estimator import Estimator, from_truth

        self.airframe = airframe or reference_airframe()
        self.params = params if params is not None else ParamStore()
        self.home = home or Home()
        if controller is not None:
            if controller not in ("lqr", "paper"):
                raise ValueError(f"controller must be 'lqr' or 'paper', got {controller!r}")
            self.params.set("SYS_CTRL_MODE", 0 if controller == "lqr" else 1)
        self.estimator = Estimator(self.params, self.home)
        self._from_truth = from_truth
        self.truth_source = truth_source
        self.commander = Commander(self.params)
        self._landed = self.commander.landed
        # the land detector's verdict, for the height estimate (at power-up: at rest on the landing gear)
        self.estimator.set_on_ground(self._landed, -self.airframe.gear_height_m)
        self._controllers = {0: Controller(self.airframe, self.params), 1: PaperBaselineController(self.airframe)}
        self.command = _STOP
        self.estimate: EstimatorState | None = None
        self.reference = None
        af = self.airframe
        self._thrust_per_omega2 = af.thrust_coeff_n_s2 * af.rotor_efficiency / (af.total_mass_kg * af.gravity_m_s2)
        self._next_control_us: int | None = None
        self._last_control_us: int | None = None
        self.frames = 0
        self.control_steps = 0
        #: MAV_CMD_INJECT_FAILURE requests (docs/faults.md) and the failure detector.
        self.failures = FailureInjection(self.params)
        self.detector = FailureDetector(self.airframe, self.params)
        self._was_armed = False
        self._on_param("SYS_CTRL_RATE", self.params["SYS_CTRL_RATE"])
        self._on_param("SYS_CTRL_MODE", self.params["SYS_CTRL_MODE"])
        self.params.subscribe(self._on_param)

    def _on_param(self, name: str, value: float) -> None:
        """Keep the control period and the active controller in step with their parameters."""
        if name == "SYS_CTRL_RATE":
            self._period_us = int(round(1e6 / int(value)))
        elif name == "SYS_CTRL_MODE":
            self._controller = self._controllers[int(value)]

    @property
    def controller(self):
        """The active position/attitude controller."""
        return self._controller

    def step(self, frame: SensorFrame) -> ActuatorCommand:
        """Consume one IMU frame; return the actuator command to hold until the next frame."""
        self.frames += 1
        detector = self.detector
        if self.failures.pending:
            self.failures.due(frame.time_us * 1e-6)
        frame = detector.check(frame, self.command, self.estimator.counters)
        est = self.estimator.update(frame)
        if detector.news:
            respond(detector, self.commander, self.params, self.airframe)
        if self.truth_source is not None:
            est = self._from_truth(self.truth_source())
        self.estimate = est
        t_us = frame.time_us
        period_us = self._period_us
        next_us = self._next_control_us
        if next_us is None:
            next_us = t_us
        elif t_us < next_us:
            return self.command
        next_us += period_us
        if next_us <= t_us:  # frames came late or the rate changed: re-phase
            next_us = t_us + period_us
        self._next_control_us = next_us
        last_us = self._last_control_us
        dt_s = period_us * 1e-6 if last_us is None else (t_us - last_us) * 1e-6
        self._last_control_us = t_us
        self.control_steps += 1
        previous = self.command
        om1, om2 = previous.rotor_speed_rad_s
        thrust_ratio = (om1 * om1 + om2 * om2) * self._thrust_per_omega2 if previous.armed else 0.0
        commander = self.commander
        armed = commander.armed
        if armed and not self._was_armed:
            detector.reset()
        self._was_armed = armed
        point, enabled = commander.update(t_us * 1e-6, est, thrust_ratio)
        self.reference = point
        if commander.landed is not self._landed:
            self._landed = commander.landed
            self.estimator.set_on_ground(self._landed)
        if not enabled:
            for c in self._controllers.values():
                c.reset()
            self.command = _STOP
            return _STOP
        leg_mode = commander.leg_controller
        controller = self._controller if leg_mode is None else self._controllers[leg_mode]
        command = controller.update(est, point, dt_s)
        o1, o2 = command.rotor_speed_rad_s
        chi, ups = command.mass_position_m
        if not (_NINF < o1 < _INF and _NINF < o2 < _INF and _NINF < chi < _INF and _NINF < ups < _INF):
            log.error("controller produced a non-finite command; holding the previous one")
            return previous
        self.command = command
        return command
