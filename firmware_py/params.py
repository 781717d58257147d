"""Autopilot parameters: each declared once, with type, units, range and description.

Modules declare their parameters as a module-level ``PARAMS`` tuple of :class:`ParamDef`
(as PX4 modules do in module.yaml); :func:`all_param_defs` collects them, and
:class:`ParamStore` holds the current values, validates every change and notifies
observers (e.g. the LQR design re-runs when a weight changes). The MAVLink parameter
service serves exactly these declarations.
"""

from __future__ import annotations

import importlib
import json
import logging
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterable

__all__ = ["ParamDef", "ParamError", "ParamStore", "all_param_defs", "param_defaults"]

log = logging.getLogger(__name__)

#: Modules that declare parameters (each has a module-level ``PARAMS`` tuple).
PARAM_MODULES = (
    "firmware_py.control.params",
    "firmware_py.estimation.params",
    "firmware_py.commander_params",
    "firmware_py.battery",
    "firmware_py.logger.params",
    "firmware_py.failure_injection",
    "firmware_py.failure_detection",
)


class ParamError(ValueError):
    """A parameter name, type or value is not acceptable."""


@dataclass(frozen=True)
class ParamDef:
    """Declaration of one parameter.

    Attributes
    ----------
    name : str
        At most 16 characters (the MAVLink param_id limit), upper case, e.g. ``LQR_Q_POS_XY``.
    default : float or int
    minimum, maximum : float
        Inclusive range.
    unit : str
        SI unit, or ``""`` for dimensionless, e.g. ``"m"``, ``"1/s^2"``.
    description : str
    kind : str
        ``"float"`` or ``"int"`` (int parameters are also used for enumerations and booleans).
    group : str
        Display group for ground stations.
    values : tuple of int
        For an enumeration with gaps: the values accepted within the range (empty: all).
    """

    name: str
    default: float
    minimum: float
    maximum: float
    unit: str
    description: str
    kind: str = "float"
    group: str = "General"
    values: tuple[int, ...] = ()

    def __post_init__(self) -> None:
        if not self.name or len(self.name) > 16 or not self.name.replace("_", "").isalnum():
            raise ParamError(f"parameter name {self.name!r} must be 1-16 characters of A-Z, 0-9, _")
        if self.kind not in ("float", "int"):
            raise ParamError(f"{self.name}: kind must be 'float' or 'int'")
        if not (self.minimum <= self.default <= self.maximum):
            raise ParamError(f"{self.name}: default {self.default} outside [{self.minimum}, {self.maximum}]")
        if self.values and (self.kind != "int" or self.default not in self.values):
            raise ParamError(f"{self.name}: values are for int parameters and must include the default")

    def validate(self, value: object) -> float | int:
        """Return ``value`` converted to this parameter's type, or raise :class:`ParamError`."""
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ParamError(f"{self.name}: expected a number, got {value!r}")
        if not math.isfinite(value):
            raise ParamError(f"{self.name}: value must be finite")
        if self.kind == "int":
            if float(value) != int(value):
                raise ParamError(f"{self.name}: expected an integer, got {value!r}")
            value = int(value)
        else:
            value = float(value)
        if not self.minimum <= value <= self.maximum:
            raise ParamError(f"{self.name}: {value} outside [{self.minimum:g}, {self.maximum:g}] {self.unit}".rstrip())
        if self.values and value not in self.values:
            raise ParamError(f"{self.name}: {value} is not one of {', '.join(str(v) for v in self.values)}")
        return value


def all_param_defs(modules: Iterable[str] = PARAM_MODULES) -> tuple[ParamDef, ...]:
    """Collect the ``PARAMS`` declarations of the given modules (names must be unique)."""
    defs: list[ParamDef] = []
    seen: set[str] = set()
    for module_name in dict.fromkeys(modules):  # a module listed twice is read once
        for definition in importlib.import_module(module_name).PARAMS:
            if definition.name in seen:
                raise ParamError(f"parameter {definition.name} declared twice")
            seen.add(definition.name)
            defs.append(definition)
    return tuple(defs)


def param_defaults(modules: Iterable[str] = PARAM_MODULES) -> dict[str, float | int]:
    """Every declared parameter's default value, by name (what a fresh autopilot holds)."""
    return {d.name: d.default for d in all_param_defs(modules)}


class ParamStore:
    """Current parameter values, validated, observable and optionally persisted.

    Parameters
    ----------
    defs : iterable of ParamDef, optional
        Declarations; by default all of :data:`PARAM_MODULES`.
    path : str or Path, optional
        JSON file the values persist to. Values there are loaded at start-up (invalid or
        unknown entries are logged and ignored) and every accepted change is written back.
    """

    def __init__(self, defs: Iterable[ParamDef] | None = None, path: str | Path | None = None) -> None:
        self.defs: dict[str, ParamDef] = {d.name: d for d in (all_param_defs() if defs is None else defs)}
        self._values: dict[str, float | int] = {name: d.default for name, d in self.defs.items()}
        self._observers: list[Callable[[str, float | int], None]] = []
        self.path = Path(path) if path is not None else None
        if self.path is not None and self.path.exists():
            self._load()

    def __getitem__(self, name: str) -> float | int:
        try:
            return self._values[name]
        except KeyError:
            raise ParamError(f"unknown parameter {name!r}") from None

    def __contains__(self, name: object) -> bool:
        return name in self._values

    def names(self) -> list[str]:
        """Parameter names in declaration order."""
        return list(self.defs)

    def values(self) -> dict[str, float | int]:
        """A copy of all current values."""
        return dict(self._values)

    def set(self, name: str, value: object) -> float | int:
        """Validate and set one parameter; return the stored value.

        Raises
        ------
        ParamError
            If the name is unknown or the value invalid; the stored value is then unchanged.
        """
        if name not in self.defs:
            raise ParamError(f"unknown parameter {name!r}")
        new = self.defs[name].validate(value)
        if new == self._values[name]:
            return new
        old = self._values[name]
        self._values[name] = new
        try:
            for observer in self._observers:
                observer(name, new)
        except Exception:
            self._values[name] = old
            for observer in self._observers:
                observer(name, old)
            raise
        self._save()
        return new

    def subscribe(self, observer: Callable[[str, float | int], None]) -> None:
        """Call ``observer(name, value)`` after every accepted change.

        An observer that raises (e.g. because the change makes a design infeasible) makes
        the change roll back, and the exception propagates to the caller of :meth:`set`.
        """
        self._observers.append(observer)

    def _load(self) -> None:
        try:
            stored = json.loads(self.path.read_text(encoding="utf-8"))
        except (OSError, ValueError) as exc:
            log.warning("ignoring unreadable parameter file %s: %s", self.path, exc)
            return
        if not isinstance(stored, dict):
            log.warning("ignoring parameter file %s: not a JSON object", self.path)
            return
        for name, value in stored.items():
            try:
                self._values[name] = self.defs[name].validate(value)
            except KeyError:
                log.warning("parameter file %s: unknown parameter %s ignored", self.path, name)
            except ParamError as exc:
                log.warning("parameter file %s: %s; default kept", self.path, exc)

    def _save(self) -> None:
        if self.path is None:
            return
        changed = {n: v for n, v in self._values.items() if v != self.defs[n].default}
        tmp = self.path.with_suffix(self.path.suffix + ".tmp")
        try:
            tmp.write_text(json.dumps(changed, indent=1, sort_keys=True), encoding="utf-8")
            tmp.replace(self.path)
        except OSError as exc:
            log.error("could not persist parameters to %s: %s", self.path, exc)
