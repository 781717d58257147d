"""In-process lockstep: the vehicle and an autopilot exchange frames by function call.

The same frame sequence as the two-process SITL (one sensor frame, one actuator answer,
then the physics advances one IMU period), with no sockets: for batch work and tests.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

from firmware_py.interface.hil_codec import ActuatorScale, quantise_command, quantise_frame
from firmware_py.interface.messages import ActuatorCommand, AutopilotLike, SensorFrame, TruthState

from .plant import Plant
from .sensors import SensorSuite

__all__ = ["InProcessSim", "QuantisedAutopilot", "Sample"]


@dataclass(frozen=True, slots=True)
class Sample:
    """One lockstep exchange: the truth the frame was made from, the frame and the answer."""

    truth: TruthState
    frame: SensorFrame
    command: ActuatorCommand


class InProcessSim:
    """Plant + sensors + autopilot in one process.

    Parameters
    ----------
    plant : Plant
    sensors : SensorSuite
    autopilot : AutopilotLike
    imu_rate_hz : float
        Frame rate of the lockstep (the physics runs ``physics_rate / imu_rate`` RK4 steps
        per frame).
    """

    def __init__(self, plant: Plant, sensors: SensorSuite, autopilot: AutopilotLike, imu_rate_hz: float = 250.0):
        self.plant = plant
        self.sensors = sensors
        self.autopilot = autopilot
        self.frame_s = plant.frame_s(imu_rate_hz)

    def step(self) -> Sample:
        """One frame: sample the sensors, ask the autopilot, advance the plant."""
        truth = self.plant.truth
        frame = self.sensors.sample(truth)
        command = self.autopilot.step(frame)
        self.plant.step(command, self.frame_s)
        return Sample(truth, frame, command)

    def run(self, duration_s: float, on_sample: Callable[[Sample], bool | None] | None = None) -> float:
        """Run for ``duration_s`` of vehicle time, or until ``on_sample`` returns True.

        Returns
        -------
        float
            The vehicle time at the end.
        """
        end = self.plant.time_s + duration_s - 1e-9
        while self.plant.time_s < end:
            sample = self.step()
            if on_sample is not None and on_sample(sample):
                break
        return self.plant.time_s


class QuantisedAutopilot:
    """An in-process autopilot that sees and answers exactly what it would over the link.

    Wrap the autopilot (anything with ``step(frame) -> ActuatorCommand``) before handing
    it to :class:`InProcessSim`, so that the in-process and two-process
    modes give bit-identical trajectories.

    Parameters
    ----------
    autopilot : object
    scale : ActuatorScale
        Full scale of the normalised actuator channels (the nominal airframe's).
    """

    def __init__(self, autopilot, scale: ActuatorScale) -> None:
        self.autopilot = autopilot
        self.scale = scale

    def step(self, frame: SensorFrame) -> ActuatorCommand:
        """Quantise the frame, step the autopilot, quantise its command."""
        return quantise_command(self.autopilot.step(quantise_frame(frame)), self.scale)
