"""A scenario: the complete, JSON-serialisable description of one simulated flight.

Both ends read the same scenario: the vehicle (:mod:`sitl.scenario`) builds the plant, the
sensors and the wind from it; the autopilot (:mod:`firmware_py.scenario_flight`) builds the
flight software and flies its mission as a script, timed by vehicle time only. The same
scenario therefore gives the same flight in-process (a campaign worker) and as two programs
(``mmc-sitl --scenario FILE``), bit for bit. Campaigns (:mod:`gcs.campaign`) make one per run.

Contents (every field has a default; :meth:`Scenario.from_dict` rejects unknown keys and bad
values naming the field):

* ``seed``: the turbulence and sensor-noise seed;
* ``airframe``: overrides of the reference airframe's fields (attribute names of
  :class:`~firmware_py.interface.airframe.Airframe`): the *design*, known to the autopilot
  (its gains are designed from it) and built by the vehicle;
* ``plant``: further overrides that only the vehicle gets (the true vehicle differs from
  the model); ``conditions``: Table 1 perturbations of the plant (:mod:`.conditions`);
* ``sensors``: the sensor preset (``sitl.sensors.PRESETS``) and noise scales per group
  (:data:`NOISE_GROUPS`);
* ``wind``: mean wind, turbulence intensities, length scale, discrete gusts;
* ``initial``: where and with which heading the vehicle rests on the ground at the start;
  ``disturbance``: an upset (velocity and attitude change) applied to the plant at a
  vehicle time, for dispersed attitude and velocity;
* ``controller`` (``lqr``, ``paper``), ``params`` (autopilot parameter values);
* ``mission``: the mission items (MISSION_ITEM_INT fields, NaN as null), planned by the
  autopilot's own planner; ``mission_checked``: the pre-flight feasibility check was run on
  the ground (the planner then skips it, as it would not change the legs);
* ``window``: the part of the mission the metrics measure (:class:`Window`);
* ``schedule``: first arming attempt, optional take-off before the mission, settle time;
* ``timeouts``: vehicle-time and wall-clock limits of the run;
* ``faults``: scheduled faults (:class:`Fault`), for fault-injection campaigns.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

from .airframe import AIRFRAME_SCHEMA, Airframe, AirframeError, reference_airframe
from .conditions import apply_conditions, parse_conditions

__all__ = [
    "CONTROLLERS", "Disturbance", "Fault", "Gust", "InitialState", "ITEM_FIELDS", "NOISE_GROUPS", "SCENARIO_VERSION",
    "Scenario", "ScenarioError", "Schedule", "SensorSpec", "Timeouts", "Window", "WindSpec",
]

SCENARIO_VERSION = 1
#: Position controllers (SYS_CTRL_MODE 0 and 1).
CONTROLLERS = ("lqr", "paper")
#: Sensor groups whose noise (white noise, bias and walk) a scenario can scale; ``all`` scales every one.
NOISE_GROUPS = ("all", "gyro", "accel", "mag", "baro", "gnss", "pose", "servo", "rotor")
#: Fields of one mission item, in MISSION_ITEM_INT order (mission_type 0).
ITEM_FIELDS = ("seq", "frame", "command", "current", "autocontinue", "param1", "param2", "param3", "param4",
               "x", "y", "z")
_INT_ITEM_FIELDS = frozenset(("seq", "frame", "command", "current", "autocontinue", "x", "y"))
_AIRFRAME_ATTRS = frozenset(f.attr for f in AIRFRAME_SCHEMA)
#: The reference airframe, read once (it is immutable; every scenario starts from it).
_reference = functools.cache(reference_airframe)


class ScenarioError(ValueError):
    """A scenario is malformed or out of range; the message names the field."""


# ---------------------------------------------------------------------------------- value checks
def _number(where: str, value: Any, low: float = -math.inf, high: float = math.inf) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ScenarioError(f"{where}: expected a number, got {value!r}")
    if not math.isfinite(value):
        raise ScenarioError(f"{where}: must be finite, got {value!r}")
    if not low <= value <= high:
        raise ScenarioError(f"{where}: {value!r} is outside [{low:g}, {high:g}]")
    return float(value)


def _optional(where: str, value: Any, low: float = -math.inf, high: float = math.inf) -> float | None:
    return None if value is None else _number(where, value, low, high)


def _integer(where: str, value: Any, low: int, high: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        if isinstance(value, float) and value.is_integer():
            value = int(value)
        else:
            raise ScenarioError(f"{where}: expected a whole number, got {value!r}")
    if not low <= value <= high:
        raise ScenarioError(f"{where}: {value} is outside [{low}, {high}]")
    return value


def _vector(where: str, value: Any, n: int = 3, low: float = -math.inf, high: float = math.inf) -> tuple[float, ...]:
    if not isinstance(value, (list, tuple)) or len(value) != n:
        raise ScenarioError(f"{where}: expected {n} numbers, got {value!r}")
    return tuple(_number(f"{where}[{k}]", v, low, high) for k, v in enumerate(value))


def _text(where: str, value: Any, choices: tuple[str, ...] | None = None) -> str:
    if not isinstance(value, str):
        raise ScenarioError(f"{where}: expected a string, got {value!r}")
    if choices is not None and value not in choices:
        raise ScenarioError(f"{where}: {value!r} is not one of {', '.join(choices)}")
    return value


def _table(where: str, value: Any, cls) -> dict:
    """``value`` as a dict with only the fields of dataclass ``cls``."""
    if value is None:
        return {}
    if not isinstance(value, Mapping):
        raise ScenarioError(f"{where}: expected a table, got {value!r}")
    known = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(value) - known)
    if unknown:
        raise ScenarioError(f"{where}: unknown key(s) {', '.join(unknown)}; known: {', '.join(sorted(known))}")
    return dict(value)


def _overrides(where: str, value: Any) -> dict[str, float]:
    if value is None:
        return {}
    if not isinstance(value, Mapping):
        raise ScenarioError(f"{where}: expected a table of airframe fields, got {value!r}")
    out = {}
    for name, v in value.items():
        if name not in _AIRFRAME_ATTRS:
            raise ScenarioError(f"{where}.{name}: not an airframe field; known: {', '.join(sorted(_AIRFRAME_ATTRS))}")
        out[name] = _number(f"{where}.{name}", v)
    return dict(sorted(out.items()))


# ---------------------------------------------------------------------------------- parts
@dataclass(frozen=True)
class Gust:
    """A 1 - cos gust: the wind adds ``peak_ned_m_s`` at mid-gust (vehicle time ``start_s`` on)."""

    start_s: float
    duration_s: float
    peak_ned_m_s: tuple[float, float, float]

    @classmethod
    def from_dict(cls, d: Any, where: str) -> "Gust":
        d = _table(where, d, cls)
        for key in ("start_s", "duration_s", "peak_ned_m_s"):
            if key not in d:
                raise ScenarioError(f"{where}.{key} is missing")
        return cls(_number(f"{where}.start_s", d["start_s"], 0.0), _number(f"{where}.duration_s", d["duration_s"],
                                                                            1e-3, 1e4),
                   _vector(f"{where}.peak_ned_m_s", d["peak_ned_m_s"], 3, -100.0, 100.0))


@dataclass(frozen=True)
class WindSpec:
    """Mean wind (NED, the air's velocity), Dryden-type turbulence and gusts (see ``sitl.environment``)."""

    mean_ned_m_s: tuple[float, float, float] = (0.0, 0.0, 0.0)
    turbulence_sigma_ned_m_s: tuple[float, float, float] = (0.0, 0.0, 0.0)
    turbulence_length_m: float = 50.0
    update_rate_hz: float = 100.0
    gusts: tuple[Gust, ...] = ()

    @classmethod
    def from_dict(cls, d: Any, where: str = "wind") -> "WindSpec":
        d = _table(where, d, cls)
        out = cls()
        return cls(
            _vector(f"{where}.mean_ned_m_s", d.get("mean_ned_m_s", out.mean_ned_m_s), 3, -100.0, 100.0),
            _vector(f"{where}.turbulence_sigma_ned_m_s", d.get("turbulence_sigma_ned_m_s",
                                                                out.turbulence_sigma_ned_m_s), 3, 0.0, 100.0),
            _number(f"{where}.turbulence_length_m", d.get("turbulence_length_m", out.turbulence_length_m), 1e-3, 1e5),
            _number(f"{where}.update_rate_hz", d.get("update_rate_hz", out.update_rate_hz), 0.1, 1e4),
            tuple(Gust.from_dict(g, f"{where}.gusts[{k}]") for k, g in enumerate(_list(f"{where}.gusts",
                                                                                          d.get("gusts", ())))),
        )


@dataclass(frozen=True)
class SensorSpec:
    """Sensor preset (``gps``, ``rtk``, ``mocap``, ``mocap_gps``) and noise scale per group (1: as the preset)."""

    preset: str = "mocap"
    noise_scale: dict = field(default_factory=dict)

    @classmethod
    def from_dict(cls, d: Any, where: str = "sensors") -> "SensorSpec":
        d = _table(where, d, cls)
        scales = d.get("noise_scale") or {}
        if not isinstance(scales, Mapping):
            raise ScenarioError(f"{where}.noise_scale: expected a table of group = scale, got {scales!r}")
        out = {}
        for group, value in scales.items():
            _text(f"{where}.noise_scale.{group}", group, NOISE_GROUPS)
            out[group] = _number(f"{where}.noise_scale.{group}", value, 0.0, 1000.0)
        return cls(_text(f"{where}.preset", d.get("preset", "mocap")), dict(sorted(out.items())))

    def scale_of(self, group: str) -> float:
        """The factor applied to ``group``'s noise: its own scale times ``all``."""
        return self.noise_scale.get(group, 1.0) * self.noise_scale.get("all", 1.0)


@dataclass(frozen=True)
class InitialState:
    """Where the vehicle rests on the ground at the start (NED north/east, m) and its heading (deg)."""

    north_m: float = 0.0
    east_m: float = 0.0
    yaw_deg: float = 0.0

    @classmethod
    def from_dict(cls, d: Any, where: str = "initial") -> "InitialState":
        d = _table(where, d, cls)
        return cls(_number(f"{where}.north_m", d.get("north_m", 0.0), -1e4, 1e4),
                   _number(f"{where}.east_m", d.get("east_m", 0.0), -1e4, 1e4),
                   _number(f"{where}.yaw_deg", d.get("yaw_deg", 0.0), -360.0, 360.0))


@dataclass(frozen=True)
class Disturbance:
    """An upset at vehicle time ``time_s``: the velocity changes by ``velocity_ned_m_s``, the attitude
    by ``roll_deg`` and ``pitch_deg`` (about the body axes); the vehicle must recover."""

    time_s: float
    velocity_ned_m_s: tuple[float, float, float] = (0.0, 0.0, 0.0)
    roll_deg: float = 0.0
    pitch_deg: float = 0.0

    @classmethod
    def from_dict(cls, d: Any, where: str = "disturbance") -> "Disturbance | None":
        if d is None:
            return None
        d = _table(where, d, cls)
        if "time_s" not in d:
            raise ScenarioError(f"{where}.time_s is missing")
        return cls(_number(f"{where}.time_s", d["time_s"], 0.0, 1e6),
                   _vector(f"{where}.velocity_ned_m_s", d.get("velocity_ned_m_s", (0.0, 0.0, 0.0)), 3, -50.0, 50.0),
                   _number(f"{where}.roll_deg", d.get("roll_deg", 0.0), -180.0, 180.0),
                   _number(f"{where}.pitch_deg", d.get("pitch_deg", 0.0), -180.0, 180.0))


@dataclass(frozen=True)
class Schedule:
    """How the flight is run around its mission (vehicle time).

    Attributes
    ----------
    arm_after_s : float
        First arming attempt (retried every frame until the pre-arm checks pass).
    takeoff_altitude_m : float or None
        Take off to this altitude above home and hold before the mission (None: the
        mission's own take-off item lifts the vehicle off).
    settle_s : float
        Hold this long after that take-off before the mission starts.
    """

    arm_after_s: float = 1.0
    takeoff_altitude_m: float | None = None
    settle_s: float = 0.0

    @classmethod
    def from_dict(cls, d: Any, where: str = "schedule") -> "Schedule":
        d = _table(where, d, cls)
        return cls(_number(f"{where}.arm_after_s", d.get("arm_after_s", 1.0), 0.0, 3600.0),
                   _optional(f"{where}.takeoff_altitude_m", d.get("takeoff_altitude_m"), 0.2, 100.0),
                   _number(f"{where}.settle_s", d.get("settle_s", 0.0), 0.0, 3600.0))


@dataclass(frozen=True)
class Window:
    """The part of the flight the metrics measure.

    The frames whose mission item is within ``[from_item, to_item)`` (``to_item`` None:
    ``from_item`` only), from ``skip_s`` after the first of them, for ``length_s`` (None: to
    the last of them). A figure-8 is measured over its full-amplitude loops: its item,
    skipping the ramp-in, for the loops' duration.
    """

    from_item: int = 0
    to_item: int | None = None
    skip_s: float = 0.0
    length_s: float | None = None

    @classmethod
    def from_dict(cls, d: Any, where: str = "window") -> "Window":
        d = _table(where, d, cls)
        first = _integer(f"{where}.from_item", d.get("from_item", 0), 0, 10000)
        last = d.get("to_item")
        last = None if last is None else _integer(f"{where}.to_item", last, first + 1, 10001)
        return cls(first, last, _number(f"{where}.skip_s", d.get("skip_s", 0.0), 0.0, 1e6),
                   _optional(f"{where}.length_s", d.get("length_s"), 0.0, 1e6))


@dataclass(frozen=True)
class Timeouts:
    """Limits of one run: vehicle time (the run ends there, a timeout) and wall clock (None: none)."""

    vehicle_s: float = 300.0
    wall_s: float | None = None

    @classmethod
    def from_dict(cls, d: Any, where: str = "timeouts") -> "Timeouts":
        d = _table(where, d, cls)
        return cls(_number(f"{where}.vehicle_s", d.get("vehicle_s", 300.0), 1.0, 1e6),
                   _optional(f"{where}.wall_s", d.get("wall_s"), 0.01, 1e6))


@dataclass(frozen=True)
class Fault:
    """A scheduled fault: ``unit`` (e.g. ``servo``, ``gps``) of ``instance`` fails as ``type`` at ``at_s``.

    Units, types and instances as :mod:`firmware_py.interface.faults` names them (``params``: the
    SIM_* parameters of the fault physics, :class:`sitl.faults.FaultParams`); the vehicle applies
    them (:func:`sitl.scenario.check` refuses a fault it cannot, naming it, before the run flies).
    """

    at_s: float
    unit: str
    type: str
    instance: int = 0
    params: dict = field(default_factory=dict)

    @classmethod
    def from_dict(cls, d: Any, where: str) -> "Fault":
        d = _table(where, d, cls)
        for key in ("at_s", "unit", "type"):
            if key not in d:
                raise ScenarioError(f"{where}.{key} is missing")
        params = d.get("params") or {}
        if not isinstance(params, Mapping) or not all(
                isinstance(v, (str, int, float)) and not isinstance(v, bool) for v in params.values()):
            raise ScenarioError(f"{where}.params: expected a table of numbers and strings, got {params!r}")
        return cls(_number(f"{where}.at_s", d["at_s"], 0.0, 1e6), _text(f"{where}.unit", d["unit"]),
                   _text(f"{where}.type", d["type"]), _integer(f"{where}.instance", d.get("instance", 0), 0, 255),
                   dict(sorted(params.items())))


def _list(where: str, value: Any) -> list:
    if value is None:
        return []
    if not isinstance(value, (list, tuple)):
        raise ScenarioError(f"{where}: expected a list, got {value!r}")
    return list(value)


def _item(where: str, value: Any) -> tuple:
    if not isinstance(value, Mapping):
        raise ScenarioError(f"{where}: expected a table of {', '.join(ITEM_FIELDS)}, got {value!r}")
    unknown = sorted(set(value) - set(ITEM_FIELDS))
    missing = [k for k in ITEM_FIELDS if k not in value]
    if unknown or missing:
        raise ScenarioError(f"{where}: " + "; ".join(
            p for p in (f"unknown key(s) {', '.join(unknown)}" if unknown else "",
                        f"missing {', '.join(missing)}" if missing else "") if p))
    out = []
    for key in ITEM_FIELDS:
        v = value[key]
        if key in _INT_ITEM_FIELDS:
            out.append(_integer(f"{where}.{key}", v, -2**31, 2**31 - 1))
        elif v is None:
            out.append(math.nan)
        else:
            if isinstance(v, bool) or not isinstance(v, (int, float)) or math.isinf(v):
                raise ScenarioError(f"{where}.{key}: expected a number or null, got {v!r}")
            out.append(float(v))
    return tuple(out)


# ---------------------------------------------------------------------------------- the scenario
@dataclass(frozen=True)
class Scenario:
    """One flight, as both ends fly it (see the module docstring)."""

    seed: int = 0
    airframe: dict = field(default_factory=dict)
    plant: dict = field(default_factory=dict)
    conditions: tuple[str, ...] = ()
    sensors: SensorSpec = SensorSpec()
    wind: WindSpec = WindSpec()
    initial: InitialState = InitialState()
    disturbance: Disturbance | None = None
    controller: str = "lqr"
    params: dict = field(default_factory=dict)
    mission: tuple[tuple, ...] = ()
    mission_checked: bool = False
    window: Window = Window()
    schedule: Schedule = Schedule()
    timeouts: Timeouts = Timeouts()
    faults: tuple[Fault, ...] = ()

    # ------------------------------------------------------------------ airframes
    def design_airframe(self) -> Airframe:
        """The nominal airframe the autopilot designs from: the reference with ``airframe`` applied.

        Raises
        ------
        ScenarioError
            If an override is out of the airframe's range.
        """
        return _replace(_reference(), self.airframe, "airframe")

    def plant_airframe(self) -> Airframe:
        """The vehicle as simulated: the design with ``plant`` and the conditions applied."""
        return apply_conditions(_replace(self.design_airframe(), self.plant, "plant"), self.conditions)

    # ------------------------------------------------------------------ (de)serialisation
    @classmethod
    def from_dict(cls, d: Any) -> "Scenario":
        """Build and validate a scenario from its JSON form.

        Raises
        ------
        ScenarioError
            Naming the first bad field.
        """
        d = _table("scenario", d, _ScenarioKeys)
        version = d.pop("version", SCENARIO_VERSION)
        if version != SCENARIO_VERSION:
            raise ScenarioError(f"scenario.version: {version!r} is not supported (this program reads "
                                f"{SCENARIO_VERSION})")
        seed = _integer("scenario.seed", d.get("seed", 0), 0, 2**63 - 1)
        try:
            conditions = parse_conditions(_list("scenario.conditions", d.get("conditions")))
        except (ValueError, AttributeError) as exc:
            raise ScenarioError(f"scenario.conditions: {exc}") from None
        params = d.get("params") or {}
        if not isinstance(params, Mapping):
            raise ScenarioError(f"scenario.params: expected a table of parameter values, got {params!r}")
        params = {_text("scenario.params", k): _number(f"scenario.params.{k}", v) for k, v in params.items()}
        checked = d.get("mission_checked", False)
        if not isinstance(checked, bool):
            raise ScenarioError(f"scenario.mission_checked: expected true or false, got {checked!r}")
        scenario = cls(
            seed=seed,
            airframe=_overrides("scenario.airframe", d.get("airframe")),
            plant=_overrides("scenario.plant", d.get("plant")),
            conditions=conditions,
            sensors=SensorSpec.from_dict(d.get("sensors"), "scenario.sensors"),
            wind=WindSpec.from_dict(d.get("wind"), "scenario.wind"),
            initial=InitialState.from_dict(d.get("initial"), "scenario.initial"),
            disturbance=Disturbance.from_dict(d.get("disturbance"), "scenario.disturbance"),
            controller=_text("scenario.controller", d.get("controller", "lqr"), CONTROLLERS),
            params=dict(sorted(params.items())),
            mission=tuple(_item(f"scenario.mission[{k}]", v) for k, v in enumerate(_list("scenario.mission",
                                                                                          d.get("mission")))),
            mission_checked=checked,
            window=Window.from_dict(d.get("window"), "scenario.window"),
            schedule=Schedule.from_dict(d.get("schedule"), "scenario.schedule"),
            timeouts=Timeouts.from_dict(d.get("timeouts"), "scenario.timeouts"),
            faults=tuple(Fault.from_dict(f, f"scenario.faults[{k}]") for k, f in enumerate(_list("scenario.faults",
                                                                                                  d.get("faults")))),
        )
        for k, item in enumerate(scenario.mission):
            if item[0] != k:
                raise ScenarioError(f"scenario.mission[{k}].seq: expected {k}, got {item[0]}")
        scenario.plant_airframe()  # the overrides must give a valid airframe
        return scenario

    def to_dict(self) -> dict:
        """The JSON form (NaN as null); :meth:`from_dict` reads it back to an equal scenario."""
        d = dataclasses.asdict(self)
        d["conditions"] = list(self.conditions)
        d["mission"] = [{k: (None if isinstance(v, float) and math.isnan(v) else v) for k, v in zip(ITEM_FIELDS, item)}
                        for item in self.mission]
        return {"version": SCENARIO_VERSION, **_plain(d)}

    def to_json(self, indent: int | None = None) -> str:
        """:meth:`to_dict` as JSON text (keys in a fixed order: equal scenarios give equal text)."""
        return json.dumps(self.to_dict(), indent=indent, allow_nan=False)

    @classmethod
    def from_json(cls, text: str) -> "Scenario":
        """Parse JSON text (see :meth:`from_dict`)."""
        try:
            data = json.loads(text)
        except json.JSONDecodeError as exc:
            raise ScenarioError(f"scenario: not valid JSON: {exc}") from None
        return cls.from_dict(data)

    @classmethod
    def load(cls, path: str | Path) -> "Scenario":
        """Read a scenario file (JSON).

        Raises
        ------
        ScenarioError
            If it cannot be read or is invalid (the message names the file).
        """
        path = Path(path)
        try:
            text = path.read_text(encoding="utf-8")
        except (OSError, UnicodeDecodeError) as exc:
            raise ScenarioError(f"cannot read scenario file {path}: {exc}") from None
        try:
            return cls.from_json(text)
        except ScenarioError as exc:
            raise ScenarioError(f"{path}: {exc}") from None

    def save(self, path: str | Path) -> Path:
        """Write the scenario as JSON; returns the path."""
        path = Path(path)
        path.write_text(self.to_json(indent=1) + "\n", encoding="utf-8")
        return path


@dataclass(frozen=True)
class _ScenarioKeys(Scenario):
    """The keys a scenario's JSON form may hold (the fields and ``version``)."""

    version: int = SCENARIO_VERSION


def _replace(airframe: Airframe, overrides: Mapping[str, float], where: str) -> Airframe:
    if not overrides:
        return airframe
    try:
        return dataclasses.replace(airframe, **overrides)
    except AirframeError as exc:
        raise ScenarioError(f"scenario.{where}: {exc}") from None


def _plain(value: Any) -> Any:
    """Tuples to lists, recursively (the JSON form)."""
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    return value
