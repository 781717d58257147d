"""The failure-injection contract: which faults exist, how they are named, and who applies them.

A fault is a (unit, type, instance) triple with MAV_CMD_INJECT_FAILURE's numbering (PX4's
``failure`` command): param1 FAILURE_UNIT, param2 FAILURE_TYPE, param3 instance (0: every
instance of the unit). The vehicle (``sitl``) applies the faults of its hardware: sensors,
motors, servos; the autopilot applies the two it owns, the battery monitor and the
ground-station link. Both ends validate with :func:`check` against :data:`SUPPORTED`, so the
autopilot answers a MAV_CMD_INJECT_FAILURE without asking the vehicle (docs/faults.md).

Text form (``--fault``, campaign specs): ``unit[instance]:type[@time_s]``, e.g.
``servo2:stuck@12.5``, ``gps:off@20``, ``motor1:degraded@5`` (``limp`` is the servo's ``off``,
``degraded`` the motor's ``wrong``; ``mocap``/``vision`` name the VIO unit, ``link`` the
MAVLink signal).
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass

__all__ = [
    "AUTOPILOT_UNITS", "INSTANCES", "SUPPORTED", "TYPES", "UNITS", "VEHICLE_UNITS", "Fault", "FaultError", "check",
    "command_params", "fault_from_command", "format_fault", "parse_fault", "parse_faults", "scenario_fault",
]

#: FAILURE_UNIT numbers of the units this project injects, by PX4's ``failure`` name.
UNITS = {
    "gyro": 0, "accel": 1, "mag": 2, "baro": 3, "gps": 4, "vio": 6,
    "battery": 100, "motor": 101, "servo": 102, "mavlink_signal": 105,
}
#: FAILURE_TYPE numbers.
TYPES = {"ok": 0, "off": 1, "stuck": 2, "garbage": 3, "wrong": 4, "slow": 5, "delayed": 6, "intermittent": 7}
_UNIT_ALIASES = {"mocap": "vio", "vision": "vio", "link": "mavlink_signal", "gcs": "mavlink_signal"}
_TYPE_ALIASES = {("servo", "limp"): "off", ("motor", "degraded"): "wrong"}
_UNIT_NAMES = {v: k for k, v in UNITS.items()}
_TYPE_NAMES = {v: k for k, v in TYPES.items()}

_SENSOR_TYPES = frozenset(("off", "stuck", "garbage", "wrong", "delayed", "intermittent"))
#: The failure types each unit supports (``ok``, the clearing of a fault, always is).
SUPPORTED: dict[str, frozenset[str]] = {
    "gyro": _SENSOR_TYPES, "accel": _SENSOR_TYPES, "mag": _SENSOR_TYPES, "baro": _SENSOR_TYPES,
    "gps": _SENSOR_TYPES, "vio": _SENSOR_TYPES,
    "battery": frozenset(("off", "wrong")),
    "motor": frozenset(("off", "wrong")),
    "servo": frozenset(("off", "stuck", "slow")),
    "mavlink_signal": frozenset(("off",)),
}
#: Valid instances per unit (0, every instance, is valid for all): motor 1, 2; servo 1 = chi masses,
#: 2 = upsilon masses; one of every sensor.
INSTANCES = {unit: (1, 2) if unit in ("motor", "servo") else (1,) for unit in UNITS}
#: Units applied by the autopilot; the others by the vehicle.
AUTOPILOT_UNITS = frozenset(("battery", "mavlink_signal"))
VEHICLE_UNITS = frozenset(UNITS) - AUTOPILOT_UNITS


class FaultError(ValueError):
    """A fault that does not exist or is not supported (the message says which part)."""


@dataclass(frozen=True, slots=True)
class Fault:
    """One failure: ``unit`` and ``type`` by PX4 name, ``instance`` (0: all), ``time_s`` (vehicle time, or None: now)."""

    unit: str
    type: str
    instance: int = 0
    time_s: float | None = None

    @property
    def key(self) -> tuple[str, int]:
        """What a later fault of the same unit and instance replaces."""
        return self.unit, self.instance

    def instances(self) -> tuple[int, ...]:
        """The instances this fault acts on."""
        return INSTANCES[self.unit] if self.instance == 0 else (self.instance,)

    def at(self, time_s: float | None) -> Fault:
        """The same fault at another time."""
        return Fault(self.unit, self.type, self.instance, time_s)

    def __str__(self) -> str:
        return format_fault(self)


def check(unit: str, type_: str, instance: int) -> str:
    """Why (unit, type, instance) cannot be injected, or ``""`` if it can."""
    if unit not in UNITS:
        return f"unknown failure unit {unit!r} (known: {', '.join(UNITS)})"
    if type_ not in TYPES:
        return f"unknown failure type {type_!r} (known: {', '.join(TYPES)})"
    if type_ != "ok" and type_ not in SUPPORTED[unit]:
        return f"{unit} does not support failure type {type_!r} (supported: {', '.join(sorted(SUPPORTED[unit]))})"
    if not isinstance(instance, int) or (instance != 0 and instance not in INSTANCES[unit]):
        valid = ", ".join(str(i) for i in (0, *INSTANCES[unit]))
        return f"{unit} has no instance {instance!r} (valid: {valid}; 0 is every instance)"
    return ""


def _validated(unit: str, type_: str, instance: int, time_s: float | None) -> Fault:
    problem = check(unit, type_, instance)
    if problem:
        raise FaultError(problem)
    if time_s is not None and not (math.isfinite(time_s) and time_s >= 0.0):
        raise FaultError(f"fault time must be a finite number of seconds >= 0, got {time_s!r}")
    return Fault(unit, type_, instance, time_s)


_TEXT = re.compile(r"^\s*([a-z_]+?)(\d*)\s*:\s*([a-z]+)\s*(?:@\s*([^\s]+))?\s*$")


def parse_fault(text: str) -> Fault:
    """A fault from its text form ``unit[instance]:type[@time_s]``.

    Raises
    ------
    FaultError
        For a malformed text or an unknown or unsupported unit, type or instance.
    """
    if not isinstance(text, str):
        raise FaultError(f"a fault is a string 'unit[instance]:type[@time_s]', got {text!r}")
    match = _TEXT.match(text.lower())
    if match is None:
        raise FaultError(f"fault {text!r} is not of the form unit[instance]:type[@time_s], e.g. servo2:stuck@12.5")
    unit, digits, type_, when = match.groups()
    unit = _UNIT_ALIASES.get(unit, unit)
    type_ = _TYPE_ALIASES.get((unit, type_), type_)
    time_s = None
    if when is not None:
        try:
            time_s = float(when)
        except ValueError:
            raise FaultError(f"fault {text!r}: time {when!r} is not a number of seconds") from None
    return _validated(unit, type_, int(digits) if digits else 0, time_s)


def parse_faults(texts) -> tuple[Fault, ...]:
    """Several faults (each needs a time: ``@time_s``), sorted by time."""
    out = []
    for text in texts or ():
        fault = parse_fault(text) if isinstance(text, str) else text
        if not isinstance(fault, Fault):
            raise FaultError(f"not a fault: {text!r}")
        if fault.time_s is None:
            raise FaultError(f"scheduled fault {text!r} needs a time: {fault}@<seconds>")
        out.append(fault)
    return tuple(sorted(out, key=lambda f: f.time_s))


def fault_from_command(param1: float, param2: float, param3: float, time_s: float | None = None) -> Fault:
    """The fault of a MAV_CMD_INJECT_FAILURE (param1 unit, param2 type, param3 instance).

    Raises
    ------
    FaultError
        For a non-integer, unknown or unsupported combination.
    """
    values = (param1, param2, param3)
    if not all(isinstance(v, (int, float)) and math.isfinite(v) and float(v).is_integer() for v in values):
        raise FaultError(f"failure unit, type and instance must be integers, got {values!r}")
    unit_code, type_code, instance = (int(v) for v in values)
    unit = _UNIT_NAMES.get(unit_code)
    if unit is None:
        raise FaultError(f"unsupported failure unit {unit_code} (supported: "
                         + ", ".join(f"{v} {k}" for k, v in UNITS.items()) + ")")
    type_ = _TYPE_NAMES.get(type_code)
    if type_ is None:
        raise FaultError(f"unknown failure type {type_code}")
    return _validated(unit, type_, instance, time_s)


def scenario_fault(entry) -> Fault:
    """The fault of a scenario's ``faults`` entry (:class:`firmware_py.interface.scenario.Fault`: ``at_s``,
    ``unit``, ``type``, ``instance``; the aliases of the text form are accepted).

    Raises
    ------
    FaultError
    """
    unit = _UNIT_ALIASES.get(entry.unit.lower(), entry.unit.lower())
    type_ = _TYPE_ALIASES.get((unit, entry.type.lower()), entry.type.lower())
    return _validated(unit, type_, int(entry.instance), float(entry.at_s))


def command_params(fault: Fault) -> tuple[float, float, float]:
    """param1..param3 of the MAV_CMD_INJECT_FAILURE that injects ``fault``."""
    return float(UNITS[fault.unit]), float(TYPES[fault.type]), float(fault.instance)


def format_fault(fault: Fault) -> str:
    """The text form of a fault (``parse_fault`` reads it back)."""
    text = f"{fault.unit}{fault.instance or ''}:{fault.type}"
    return text if fault.time_s is None else f"{text}@{fault.time_s:g}"
