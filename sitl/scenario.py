"""The vehicle's end of a scenario, and :func:`fly`: one scenario flown in this process.

:func:`build_vehicle` makes the plant (the scenario's plant airframe and Table 1
conditions, its wind, its initial position and heading), the sensors (preset and noise
scales) and the :class:`~sitl.vehicle_main.VehicleSim`, plus the vehicle's half of the
flight record (:class:`VehicleRecorder`) and the :class:`Watch` that ends a lost run: a
flip (tilt past 90 deg), a crash (ground contact faster than :data:`CRASH_SPEED_M_S`), the
wall-clock limit; it also applies the scenario's disturbance at its vehicle time. The scheduled
faults of the vehicle's units act through its :class:`sitl.faults.FaultModel`. ``mmc-vehicle --scenario FILE`` uses it as one program.

:func:`fly` runs the same vehicle against the autopilot's end
(:func:`firmware_py.scenario_flight.build_scenario_software`) exactly as ``mmc-sitl
--inprocess`` does (:class:`~sitl.vehicle_main.InProcessPeer`: quantised as on the wire, no
sockets, no ground-station links) and returns the :class:`FlightRecord`: the simulator
campaigns name (``"sitl.scenario"``: :func:`fly`, :func:`check` to validate with, :func:`prepare`
to import and build everything once in a new worker).
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
from dataclasses import dataclass
from typing import Any, Callable, Mapping

from firmware_py.interface.flight_record import VEHICLE_COLUMNS, ColumnLog, FlightRecord
from firmware_py.interface.geodesy import Home
from firmware_py.interface.hil_codec import ActuatorScale
from firmware_py.interface.messages import ActuatorCommand, TruthState
from firmware_py.interface.faults import VEHICLE_UNITS, FaultError, scenario_fault
from firmware_py.interface.scenario import Scenario, ScenarioError, SensorSpec, WindSpec
from firmware_py.interface.transport import PeerAborted
from .environment import Gust, WindConfig
from .faults import FaultModel, FaultParams, install, parse_sim_params
from .plant import Plant
from .sensors import PRESETS, SensorConfig, SensorSuite, preset
from .vehicle_main import InProcessPeer, VehicleSim

__all__ = ["CRASH_SPEED_M_S", "ScenarioVehicle", "VehicleRecorder", "Watch", "build_vehicle", "check",
           "fly", "prepare", "sensor_config", "vehicle_faults", "wind_config"]

log = logging.getLogger(__name__)

#: Ground contact faster than this (downwards, m/s) is a crash: the run ends.
CRASH_SPEED_M_S = 1.5
#: Frames between two looks at the wall clock.
WALL_CHECK_FRAMES = 256


#: The SensorConfig fields (and those of its ``gnss`` and ``pose``) each noise group scales.
_NOISE_FIELDS = {
    "gyro": ("gyro_noise_rad_s_rthz", "gyro_bias_std_rad_s", "gyro_bias_walk_rad_s2_rthz"),
    "accel": ("accel_noise_m_s2_rthz", "accel_bias_std_m_s2", "accel_bias_walk_m_s3_rthz"),
    "mag": ("mag_noise_gauss", "mag_bias_std_gauss"),
    "baro": ("baro_noise_pa", "baro_bias_std_pa", "baro_drift_pa_rts"),
    "servo": ("servo_noise_m",),
    "rotor": ("rotor_speed_noise_rad_s",),
}
_GNSS_NOISE = ("noise_h_m", "noise_v_m", "walk_h_m", "walk_v_m", "vel_noise_m_s")
_POSE_NOISE = ("position_noise_m", "attitude_noise_rad")


# ---------------------------------------------------------------------------------- configuration
def sensor_config(spec: SensorSpec, imu_rate_hz: float = 250.0) -> SensorConfig:
    """The preset with every noise figure of each group scaled by the spec's factor.

    Raises
    ------
    ScenarioError
        For an unknown preset.
    """
    if spec.preset not in PRESETS:
        raise ScenarioError(f"scenario.sensors.preset: {spec.preset!r} is not one of {', '.join(PRESETS)}")
    config = preset(spec.preset, imu_rate_hz=imu_rate_hz)
    changes: dict[str, Any] = {}
    for group, names in _NOISE_FIELDS.items():
        k = spec.scale_of(group)
        if k != 1.0:
            changes.update({n: getattr(config, n) * k for n in names})
    for group, attr, names in (("gnss", "gnss", _GNSS_NOISE), ("pose", "pose", _POSE_NOISE)):
        part, k = getattr(config, attr), spec.scale_of(group)
        if part is not None and k != 1.0:
            changes[attr] = dataclasses.replace(part, **{n: getattr(part, n) * k for n in names})
    return dataclasses.replace(config, **changes) if changes else config


def wind_config(spec: WindSpec) -> WindConfig:
    """The plant's wind for a scenario's."""
    try:
        return WindConfig(steady_ned_m_s=tuple(spec.mean_ned_m_s),
                          turbulence_sigma_m_s=tuple(spec.turbulence_sigma_ned_m_s),
                          turbulence_length_m=spec.turbulence_length_m, update_rate_hz=spec.update_rate_hz,
                          gusts=tuple(Gust(g.start_s, g.duration_s, tuple(g.peak_ned_m_s)) for g in spec.gusts))
    except ValueError as exc:
        raise ScenarioError(f"scenario.wind: {exc}") from None


def check(scenario: Scenario | Mapping | str) -> Scenario:
    """Validate what the vehicle reads of a scenario (preset, wind, faults, airframes) without flying it.

    Returns
    -------
    Scenario

    Raises
    ------
    ScenarioError
        Naming the field.
    """
    scenario = _as_scenario(scenario)
    sensor_config(scenario.sensors)
    wind_config(scenario.wind)
    scenario.plant_airframe()
    vehicle_faults(scenario)
    return scenario


def vehicle_faults(scenario: Scenario) -> tuple[list, FaultParams]:
    """The scenario's faults of the vehicle's units (:mod:`firmware_py.interface.faults`) and the SIM_* physics
    parameters their ``params`` set; the autopilot's battery monitor applies the battery faults
    (:mod:`firmware_py.scenario_flight`); a scenario flight has no ground-station links to lose.

    Raises
    ------
    ScenarioError
        Naming the fault, for an unknown or unsupported fault or parameter, or two faults setting one
        parameter to different values.
    """
    faults, values = [], {}
    for k, entry in enumerate(scenario.faults):
        where = f"scenario.faults[{k}]"
        try:
            fault = scenario_fault(entry)
            for name, value in entry.params.items():
                if values.setdefault(name.upper(), value) != value:
                    raise FaultError(f"params.{name}: {value!r} differs from another fault's {values[name.upper()]!r}")
            parse_sim_params(dict(values))
        except FaultError as exc:
            raise ScenarioError(f"{where}: {exc}") from None
        if fault.unit == "mavlink_signal":
            raise ScenarioError(f"{where}.unit: a scenario flight has no ground-station links to lose (inject "
                                "mavlink_signal faults with --fault or MAV_CMD_INJECT_FAILURE)")
        if fault.unit in VEHICLE_UNITS:
            faults.append(fault)
    return faults, parse_sim_params(values)


def _as_scenario(scenario: Scenario | Mapping | str) -> Scenario:
    if isinstance(scenario, Scenario):
        return scenario
    if isinstance(scenario, str):
        return Scenario.from_json(scenario)
    return Scenario.from_dict(scenario)


# ---------------------------------------------------------------------------------- the run
class VehicleRecorder:
    """The vehicle's half of the flight record (:data:`VEHICLE_COLUMNS`), one row per frame.

    Has the interface of :class:`~sitl.vehicle_main.TrajectoryLog` (``write``, ``close``).
    """

    def __init__(self) -> None:
        self.log = ColumnLog(VEHICLE_COLUMNS)
        self._extend = self.log.extend

    def write(self, truth: TruthState, command: ActuatorCommand) -> None:
        """Append the row of one frame."""
        self._extend((truth.time_s, *truth.position_ned_m, *truth.velocity_ned_m_s, *truth.euler_rad,
                      *truth.mass_position_m, *truth.rotor_speed_rad_s, *command.rotor_speed_rad_s,
                      *command.mass_position_m, 1.0 if command.armed else 0.0, 1.0 if truth.on_ground else 0.0))

    def close(self) -> None:
        """Nothing to release (the rows stay in :attr:`log`)."""


class Watch:
    """Called by :meth:`VehicleSim.run` after every frame: ends a lost run, applies timed events.

    Returns None to go on, or the reason to end the run: ``flip`` (tilt past 90 deg),
    ``crash`` (ground contact faster than :data:`CRASH_SPEED_M_S`), ``timeout`` (wall clock,
    looked at every :data:`WALL_CHECK_FRAMES` frames).
    """

    def __init__(self, scenario: Scenario, plant: Plant, sensors: SensorSuite) -> None:
        self.plant = plant
        self.sensors = sensors
        self.wall_s = scenario.timeouts.wall_s
        self.started = time.perf_counter()
        self._frames = 0
        events: list[tuple[float, Callable[[], None]]] = []
        d = scenario.disturbance
        if d is not None:
            events.append((d.time_s, lambda: plant.disturb(d.velocity_ned_m_s, math.radians(d.roll_deg),
                                                           math.radians(d.pitch_deg))))
        self._events = sorted(events, key=lambda e: e[0])
        self._next_event_s = self._events[0][0] if self._events else math.inf

    def __call__(self, truth: TruthState, command: ActuatorCommand) -> str | None:
        qx, qy = truth.quaternion_wxyz[1], truth.quaternion_wxyz[2]
        if qx * qx + qy * qy > 0.5:  # cos(tilt) = 1 - 2 (qx^2 + qy^2) < 0
            roll, pitch, _ = truth.euler_rad
            return (f"flip: tilted past 90 deg at t={truth.time_s:.3f}s (roll {math.degrees(roll):.0f}, "
                    f"pitch {math.degrees(pitch):.0f} deg)")
        if truth.on_ground and truth.velocity_ned_m_s[2] > CRASH_SPEED_M_S:
            return f"crash: hit the ground at {truth.velocity_ned_m_s[2]:.2f} m/s at t={truth.time_s:.3f}s"
        if truth.time_s >= self._next_event_s:
            while self._events and self._events[0][0] <= truth.time_s:
                self._events.pop(0)[1]()
            self._next_event_s = self._events[0][0] if self._events else math.inf
        self._frames += 1
        if self.wall_s is not None and self._frames % WALL_CHECK_FRAMES == 0:
            wall = time.perf_counter() - self.started
            if wall > self.wall_s:
                return f"timeout: wall clock {self.wall_s:g} s passed at t={truth.time_s:.3f}s"
        return None


@dataclass
class ScenarioVehicle:
    """The vehicle of a scenario: the loop, the actuator scale, the record's half, the watch."""

    scenario: Scenario
    sim: VehicleSim
    scale: ActuatorScale
    recorder: VehicleRecorder
    watch: Watch

    @property
    def duration_s(self) -> float:
        """The run's vehicle-time limit."""
        return self.scenario.timeouts.vehicle_s


def build_vehicle(scenario: Scenario | Mapping | str, home: Home | None = None, imu_rate_hz: float = 250.0,
                  physics_rate_hz: float = 1000.0, truth_rate_hz: float = 50.0) -> ScenarioVehicle:
    """Plant, sensors and loop of a scenario.

    Raises
    ------
    ScenarioError
        For a bad scenario (naming the field).
    PlantError, ValueError
        For bad rates.
    """
    scenario = check(scenario)
    home = home if home is not None else Home()
    design = scenario.design_airframe()
    i = scenario.initial
    plant = Plant(_replace_airframe(design, scenario.plant), condition=scenario.conditions,
                  wind=wind_config(scenario.wind), seed=scenario.seed, physics_rate_hz=physics_rate_hz,
                  position_ned_m=(i.north_m, i.east_m, 0.0), yaw_rad=math.radians(i.yaw_deg))
    sensors = SensorSuite(sensor_config(scenario.sensors, imu_rate_hz), design, home, seed=scenario.seed)
    watch = Watch(scenario, plant, sensors)
    sim = VehicleSim(plant, sensors, home, imu_rate_hz, truth_rate_hz, watch=watch)
    faults, params = vehicle_faults(scenario)
    install(sim, FaultModel(plant.airframe, faults, params, seed=scenario.seed))
    return ScenarioVehicle(scenario, sim, ActuatorScale.from_airframe(design), VehicleRecorder(), watch)


def _replace_airframe(design, overrides: Mapping[str, float]):
    return dataclasses.replace(design, **overrides) if overrides else design


def prepare() -> None:
    """Import and build everything a flight needs once (a campaign worker calls it before its first run)."""
    from firmware_py.scenario_flight import build_scenario_software

    vehicle = build_vehicle(Scenario())
    build_scenario_software(vehicle.scenario, vehicle.sim.home)


def fly(scenario: Scenario | Mapping | str, home: Home | None = None) -> FlightRecord:
    """Fly one scenario in this process; returns its record (whatever happened in the flight).

    An error in either end ends the run as ``exception`` with its text; only a scenario that
    cannot be built raises.

    Raises
    ------
    ScenarioError, ValueError
        If the scenario cannot be built.
    """
    from firmware_py.scenario_flight import build_scenario_software

    vehicle = build_vehicle(scenario, home)
    sim = vehicle.sim
    software = build_scenario_software(vehicle.scenario, sim.home)
    script = software.services[0]
    started = time.perf_counter()
    ended_by, reason = "exception", ""
    try:
        result = sim.run(InProcessPeer(software, vehicle.scale, sim.home), vehicle.duration_s, 0.0, vehicle.recorder)
        ended_by, reason = result.ended_by, result.reason
    except PeerAborted:
        ended_by, reason = "aborted", software.finish_reason or ""
    except Exception as exc:  # a fault in either end is a result of the run, not of the campaign
        reason = f"{type(exc).__name__}: {exc}"
        log.warning("scenario run failed at t = %.3f s: %s", sim.plant.time_s, reason)
    ok = ended_by in ("autopilot", "aborted") and bool(software.finish_ok)
    return FlightRecord.join(vehicle.recorder.log.arrays(), script.log.arrays(), ended_by=ended_by, reason=reason,
                             ok=ok, wall_s=time.perf_counter() - started)
