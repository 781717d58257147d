"""Campaign specs: the TOML file, validated; every error names its field and line.

A spec holds the mission (the paper figure-8, any figure-8, a waypoint list, a waypoint or
QGroundControl ``.plan`` file), the fixed vehicle and flight settings every run shares, the
dispersions (:mod:`gcs.campaign.sampling`), the run count, the campaign seed, the
controller, timeouts and optional success criteria. docs/campaigns.md describes the format;
:data:`DEFAULT_SPEC` is the built-in default campaign (and an example).

:meth:`CampaignSpec.canonical` is what must not change when a campaign resumes (the run
count and the batch size may); :func:`diff` says what did.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, NoReturn

from firmware_py.interface.airframe import AIRFRAME_SCHEMA, AirframeError, load_airframe
from firmware_py.interface.scenario import (
    CONTROLLERS, ITEM_FIELDS, Disturbance, InitialState, Scenario, ScenarioError, Schedule, SensorSpec, Timeouts,
    Window, WindSpec,
)

from ..missions import (
    Figure8Spec, MissionItem, MissionOptionError, check_mission, figure8_items, figure8_spec, figure8_timing,
    planned_duration_s,
)

__all__ = ["CampaignSpec", "Criteria", "DEFAULT_SPEC", "MissionSpec", "SpecError", "default_spec", "diff",
           "load_spec", "parse_spec"]

#: The built-in campaign (``mmc-gcs campaign`` without a spec): the paper mission with +-20 %
#: (uniform) on the masses, inertias, thrust coefficient and the servo and motor time
#: constants, light turbulence and the motion-capture position sensors; 200 runs.
DEFAULT_SPEC = """\
[campaign]
name = "default"
runs = 200
seed = 1
controller = "lqr"

[mission]
kind = "paper"          # the paper's vertical figure-8, one loop after a one-period ramp

[vehicle]
sensors = "mocap"       # the precise position source (motion capture)
wind = { turbulence_sigma_ned_m_s = [0.3, 0.3, 0.15], turbulence_length_m = 20.0 }   # light turbulence

[criteria]
max_error_m = 0.03      # does the figure-8 stay within 3 cm?

[dispersions.plant]     # the true vehicle, unknown to the autopilot: factors of the nominal values
body_mass_kg = { dist = "uniform", low = 0.8, high = 1.2, apply = "factor" }
moving_mass_kg = { dist = "uniform", low = 0.8, high = 1.2, apply = "factor" }
body_inertia_xx_kg_m2 = { dist = "uniform", low = 0.8, high = 1.2, apply = "factor" }
body_inertia_yy_kg_m2 = { dist = "uniform", low = 0.8, high = 1.2, apply = "factor" }
body_inertia_zz_kg_m2 = { dist = "uniform", low = 0.8, high = 1.2, apply = "factor" }
thrust_coeff_n_s2 = { dist = "uniform", low = 0.8, high = 1.2, apply = "factor" }
servo_time_constant_s = { dist = "uniform", low = 0.8, high = 1.2, apply = "factor" }
rotor_time_constant_s = { dist = "uniform", low = 0.8, high = 1.2, apply = "factor" }
"""

#: The paper run's flight parameters (gcs.paper.PAPER_PARAMS), the base of ``kind = "paper"``.
_PAPER_PARAMS = {"MPC_TKO_SPEED": 1.5, "MPC_LAND_SPEED": 1.0, "MPC_ACC_MAX": 1.5, "COM_DISARM_LAND": 0.5}
_SECTIONS = ("campaign", "mission", "vehicle", "schedule", "params", "timeouts", "criteria", "dispersions")
_CAMPAIGN_KEYS = ("name", "runs", "seed", "controller", "batch_size", "simulator")
_VEHICLE_KEYS = ("airframe_file", "airframe", "plant", "conditions", "sensors", "noise_scale", "wind", "initial",
                 "disturbance")
_MAX_RUNS = 10_000_000
#: Extra vehicle time a run is given beyond its planned mission (arming, landing, disarming), s.
_VEHICLE_MARGIN_S = 60.0


class SpecError(ValueError):
    """A campaign spec is malformed; the message names the file, the line and the field."""


# ---------------------------------------------------------------------------------- where keys are
def _split_key(text: str) -> tuple[str, ...]:
    return tuple(p.strip().strip("\"'") for p in re.findall(r'"[^"]*"|\'[^\']*\'|[^.]+', text) if p.strip())


_HEADER = re.compile(r"^\s*\[\[?\s*([^\]]+?)\s*\]\]?\s*(?:#.*)?$")
_BARE_OR_QUOTED = r"(?:[A-Za-z0-9_\-]+|\"[^\"]*\"|'[^']*')"
_KEY = re.compile(rf"^\s*({_BARE_OR_QUOTED}(?:\s*\.\s*{_BARE_OR_QUOTED})*)\s*=")
_INLINE_KEY = re.compile(r"([A-Za-z0-9_\-]+)\s*=")


def key_lines(text: str) -> dict[tuple[str, ...], int]:
    """The line of every table header, key and inline-table key of a TOML text (first occurrence)."""
    lines: dict[tuple[str, ...], int] = {}
    table: tuple[str, ...] = ()
    for n, raw in enumerate(text.splitlines(), start=1):
        m = _HEADER.match(raw)
        if m:
            table = _split_key(m.group(1))
            lines.setdefault(table, n)
            continue
        m = _KEY.match(raw)
        if m:
            key = table + _split_key(m.group(1))
            lines.setdefault(key, n)
            for inner in _INLINE_KEY.finditer(raw[m.end():].split("#", 1)[0]):
                lines.setdefault(key + (inner.group(1),), n)
    return lines


class _Reader:
    """Typed access to the spec's tables, raising :class:`SpecError` with file, line and field."""

    def __init__(self, source: str, lines: dict[tuple[str, ...], int]) -> None:
        self.source = source
        self.lines = lines

    def fail(self, path: tuple[str, ...] | str, message: str) -> NoReturn:
        if isinstance(path, str):
            path = tuple(p for p in re.split(r"[.\[\]]", path) if p and not p.isdigit())
        line = None
        for k in range(len(path), 0, -1):
            line = self.lines.get(tuple(path[:k]))
            if line is not None:
                break
        where = f"{self.source}:{line}" if line is not None else self.source
        raise SpecError(f"{where}: {'.'.join(path)}: {message}")

    def table(self, d: Any, path: tuple[str, ...], keys: tuple[str, ...] | None) -> dict:
        if d is None:
            return {}
        if not isinstance(d, Mapping):
            self.fail(path, f"expected a table, got {d!r}")
        if keys is not None:
            for key in d:
                if key not in keys:
                    self.fail(path + (key,), f"unknown key; known: {', '.join(keys)}")
        return dict(d)

    def number(self, d: Mapping, path: tuple[str, ...], default: float | None, low: float = -math.inf,
               high: float = math.inf) -> float | None:
        value = d.get(path[-1], default)
        if value is None:
            return None
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            self.fail(path, f"expected a finite number, got {value!r}")
        if not low <= value <= high:
            self.fail(path, f"{value!r} is outside [{low:g}, {high:g}]")
        return float(value)

    def integer(self, d: Mapping, path: tuple[str, ...], default: int, low: int, high: int) -> int:
        value = d.get(path[-1], default)
        if isinstance(value, bool) or not isinstance(value, int):
            self.fail(path, f"expected a whole number, got {value!r}")
        if not low <= value <= high:
            self.fail(path, f"{value} is outside [{low}, {high}]")
        return value

    def text(self, d: Mapping, path: tuple[str, ...], default: str, choices: tuple[str, ...] | None = None) -> str:
        value = d.get(path[-1], default)
        if not isinstance(value, str):
            self.fail(path, f"expected a string, got {value!r}")
        if choices is not None and value not in choices:
            self.fail(path, f"{value!r} is not one of {', '.join(choices)}")
        return value

    def scenario_part(self, build, value: Any, path: tuple[str, ...]):
        """``build(value, where)`` of a scenario part, its errors located in the spec."""
        try:
            return build(value, ".".join(path))
        except ScenarioError as exc:
            self.fail_scenario(str(exc))

    def fail_scenario(self, text: str) -> NoReturn:
        """Re-raise a scenario part's message (``path: words`` or ``path is missing``) located in the spec."""
        where = re.match(r"[\w.\[\]]+", text)
        path = where.group(0) if where else ""
        self.fail(path, text[len(path):].lstrip(": ") or text)


# ---------------------------------------------------------------------------------- parts
@dataclass(frozen=True)
class Criteria:
    """What a successful run is beyond its outcome ``ok`` (None: no limit).

    ``max_rms_m`` and ``max_error_m`` bound the tracking error over the window,
    ``max_stop_share`` the share of it with a mass on its stop, ``max_saturation_share`` the
    share with a rotor at a speed limit.
    """

    max_rms_m: float | None = None
    max_error_m: float | None = None
    max_stop_share: float | None = None
    max_saturation_share: float | None = None


@dataclass(frozen=True)
class MissionSpec:
    """The mission every run flies: its spec options, its items, the measured window, the planned time."""

    kind: str
    options: dict
    items: tuple[MissionItem, ...]
    window: Window
    planned_s: float

    def scenario_items(self) -> list[dict]:
        """The items in a scenario's form (NaN as null)."""
        return scenario_items(self.items)


def scenario_items(items) -> list[dict]:
    """Mission items in a scenario's form (:data:`~firmware_py.interface.scenario.ITEM_FIELDS`, NaN as null)."""
    return [{k: (None if isinstance(v, float) and math.isnan(v) else v)
             for k, v in zip(ITEM_FIELDS, dataclasses.astuple(item)[:len(ITEM_FIELDS)])} for item in items]


@dataclass(frozen=True)
class CampaignSpec:
    """A validated campaign (see the module docstring and docs/campaigns.md).

    Attributes
    ----------
    base : dict
        The scenario (JSON form) every run starts from, mission included; the dispersions
        change it per run.
    dispersions : tuple of Dispersion
    """

    name: str
    runs: int
    seed: int
    simulator: str
    batch_size: int
    mission: MissionSpec
    base: dict
    dispersions: tuple
    criteria: Criteria = Criteria()
    source: str = "<spec>"
    text: str = field(default="", compare=False)

    def canonical(self) -> dict:
        """Everything the runs' results depend on, as plain JSON values (not the run count or batch size)."""
        return json.loads(json.dumps({
            "name": self.name, "seed": self.seed, "simulator": self.simulator,
            "mission": {"kind": self.mission.kind, "options": self.mission.options},
            "base": self.base,
            "dispersions": [d.canonical() for d in self.dispersions],
            "criteria": dataclasses.asdict(self.criteria),
        }, sort_keys=True, allow_nan=False))

    def digest(self) -> str:
        """SHA-256 of :meth:`canonical` (hex)."""
        return hashlib.sha256(json.dumps(self.canonical(), sort_keys=True).encode()).hexdigest()

    def with_runs(self, runs: int) -> "CampaignSpec":
        """The same campaign with another run count (runs keep their seeds and inputs)."""
        if not 1 <= runs <= _MAX_RUNS:
            raise SpecError(f"runs must be within [1, {_MAX_RUNS}], got {runs}")
        return dataclasses.replace(self, runs=runs)


def diff(old: Any, new: Any, path: str = "") -> list[str]:
    """What changed between two canonical specs, one ``path: old -> new`` line each."""
    if isinstance(old, dict) and isinstance(new, dict):
        out = []
        for key in sorted(set(old) | set(new)):
            sub = f"{path}.{key}" if path else key
            if key not in old:
                out.append(f"{sub}: (absent) -> {json.dumps(new[key])}")
            elif key not in new:
                out.append(f"{sub}: {json.dumps(old[key])} -> (absent)")
            else:
                out += diff(old[key], new[key], sub)
        return out
    if isinstance(old, list) and isinstance(new, list) and len(old) == len(new):
        return [line for k, (a, b) in enumerate(zip(old, new)) for line in diff(a, b, f"{path}[{k}]")]
    return [] if old == new else [f"{path}: {json.dumps(old)} -> {json.dumps(new)}"]


# ---------------------------------------------------------------------------------- parsing
def load_spec(path: str | Path) -> CampaignSpec:
    """Read and validate a spec file (relative mission and airframe files are found beside it).

    Raises
    ------
    SpecError
        Naming the file, the line and the field.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise SpecError(f"cannot read campaign spec {path}: {exc}") from None
    return parse_spec(text, str(path), path.resolve().parent)


def default_spec() -> CampaignSpec:
    """The built-in campaign (:data:`DEFAULT_SPEC`)."""
    return parse_spec(DEFAULT_SPEC, "<default campaign>")


def parse_spec(text: str, source: str = "<spec>", base_dir: str | Path | None = None) -> CampaignSpec:
    """Validate a spec's TOML text.

    Raises
    ------
    SpecError
        Naming the source, the line and the field.
    """
    from .sampling import parse_dispersions

    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise SpecError(f"{source}: not valid TOML: {exc}") from None
    r = _Reader(source, key_lines(text))
    base_dir = Path(base_dir) if base_dir is not None else Path.cwd()
    r.table(doc, (), _SECTIONS)
    camp = r.table(doc.get("campaign"), ("campaign",), _CAMPAIGN_KEYS)
    name = r.text(camp, ("campaign", "name"), "campaign")
    runs = r.integer(camp, ("campaign", "runs"), 200, 1, _MAX_RUNS)
    seed = r.integer(camp, ("campaign", "seed"), 1, 0, 2**63 - 1)
    controller = r.text(camp, ("campaign", "controller"), "lqr", CONTROLLERS)
    batch_size = r.integer(camp, ("campaign", "batch_size"), 0, 0, 100_000)
    simulator = r.text(camp, ("campaign", "simulator"), "sitl.scenario")
    if not re.fullmatch(r"[A-Za-z_][\w.]*", simulator):
        r.fail(("campaign", "simulator"), f"expected a module name such as sitl.scenario, got {simulator!r}")

    params = dict(_PAPER_PARAMS) if (doc.get("mission") or {}).get("kind", "paper") == "paper" else {}
    params.update(_params(r, doc.get("params")))
    vehicle = r.table(doc.get("vehicle"), ("vehicle",), _VEHICLE_KEYS)
    design = _design_overrides(r, vehicle, base_dir)
    mission = _mission(r, doc.get("mission"), base_dir, params, design)
    base = {
        "airframe": design,
        "plant": _overrides(r, vehicle.get("plant"), ("vehicle", "plant")),
        "conditions": _conditions(r, vehicle),
        "sensors": r.scenario_part(SensorSpec.from_dict, {"preset": r.text(vehicle, ("vehicle", "sensors"), "mocap"),
                                                          "noise_scale": vehicle.get("noise_scale") or {}},
                                   ("vehicle",)),
        "wind": r.scenario_part(WindSpec.from_dict, vehicle.get("wind"), ("vehicle", "wind")),
        "initial": r.scenario_part(InitialState.from_dict, vehicle.get("initial"), ("vehicle", "initial")),
        "disturbance": vehicle.get("disturbance"),
        "controller": controller,
        "params": params,
        "mission": mission.scenario_items(),
        "mission_checked": True,
        "window": dataclasses.asdict(mission.window),
        "schedule": r.scenario_part(Schedule.from_dict, doc.get("schedule"), ("schedule",)),
        "timeouts": _timeouts(r, doc.get("timeouts"), mission.planned_s),
    }
    base["sensors"] = dataclasses.asdict(base["sensors"])
    base["wind"] = dataclasses.asdict(base["wind"])
    base["initial"] = dataclasses.asdict(base["initial"])
    base["schedule"] = dataclasses.asdict(base["schedule"])
    check = dict(base)
    if base["disturbance"] is not None:  # its time may come from a dispersion
        check["disturbance"] = {"time_s": 0.0, **r.table(base["disturbance"], ("vehicle", "disturbance"), None)}
        r.scenario_part(Disturbance.from_dict, check["disturbance"], ("vehicle", "disturbance"))
    try:
        Scenario.from_dict(check)
    except ScenarioError as exc:
        r.fail(("vehicle",), str(exc))
    criteria = _criteria(r, doc.get("criteria"))
    dispersions = parse_dispersions(r, doc.get("dispersions"), base)
    return CampaignSpec(name, runs, seed, simulator, batch_size, mission, json.loads(json.dumps(base)),
                        dispersions, criteria, source, text)


def _params(r: _Reader, d: Any) -> dict[str, float]:
    from firmware_py.params import ParamError, all_param_defs

    defs = {p.name: p for p in all_param_defs()}
    out = {}
    for name, value in r.table(d, ("params",), None).items():
        if name not in defs:
            r.fail(("params", name), "no such autopilot parameter")
        try:
            out[name] = float(defs[name].validate(value))
        except ParamError as exc:
            r.fail(("params", name), str(exc))
    return out


def _overrides(r: _Reader, d: Any, path: tuple[str, ...]) -> dict[str, float]:
    fields = {f.attr: f for f in AIRFRAME_SCHEMA}
    out = {}
    for name, value in r.table(d, path, tuple(fields)).items():
        f = fields[name]
        out[name] = r.number({name: value}, path + (name,), None, f.low, f.high)
    return dict(sorted(out.items()))


def _design_overrides(r: _Reader, vehicle: Mapping, base_dir: Path) -> dict[str, float]:
    design: dict[str, float] = {}
    file = vehicle.get("airframe_file")
    if file is not None:
        path = base_dir / r.text(vehicle, ("vehicle", "airframe_file"), "")
        try:
            airframe = load_airframe(path)
        except AirframeError as exc:
            r.fail(("vehicle", "airframe_file"), str(exc))
        design = {f.attr: getattr(airframe, f.attr) for f in AIRFRAME_SCHEMA}
    design.update(_overrides(r, vehicle.get("airframe"), ("vehicle", "airframe")))
    return dict(sorted(design.items()))


def _conditions(r: _Reader, vehicle: Mapping) -> list[str]:
    from firmware_py.interface.conditions import parse_conditions

    value = vehicle.get("conditions", [])
    if not isinstance(value, (str, list)) or not all(isinstance(v, str) for v in (value if isinstance(value, list)
                                                                                   else [value])):
        r.fail(("vehicle", "conditions"), f"expected a list of Table 1 conditions such as [\"cond1\"], got {value!r}")
    try:
        return list(parse_conditions(value))
    except ValueError as exc:
        r.fail(("vehicle", "conditions"), str(exc))


def _timeouts(r: _Reader, d: Any, planned_s: float) -> dict:
    d = r.table(d, ("timeouts",), ("vehicle_s", "wall_s"))
    vehicle_s = r.number(d, ("timeouts", "vehicle_s"), None, 1.0, 1e6)
    vehicle_s = vehicle_s if vehicle_s is not None else math.ceil(planned_s + _VEHICLE_MARGIN_S)
    wall_s = r.number(d, ("timeouts", "wall_s"), None, 0.01, 1e6)
    wall_s = wall_s if wall_s is not None else max(60.0, 2.0 * vehicle_s)
    return dataclasses.asdict(Timeouts(vehicle_s, wall_s))


def _criteria(r: _Reader, d: Any) -> Criteria:
    keys = tuple(f.name for f in dataclasses.fields(Criteria))
    d = r.table(d, ("criteria",), keys)
    return Criteria(**{k: r.number(d, ("criteria", k), None, 0.0, 1e6) for k in keys})


# ---------------------------------------------------------------------------------- the mission
_FIGURE8_KEYS = tuple(f.name for f in dataclasses.fields(Figure8Spec))


def _mission(r: _Reader, d: Any, base_dir: Path, params: Mapping[str, float],
             design: Mapping[str, float]) -> MissionSpec:
    from firmware_py.interface.airframe import reference_airframe

    from ..mission_files import WAYPOINT_KEYS, load_mission_file, waypoint_file_items

    d = r.table(d, ("mission",), None)
    kind = r.text(d, ("mission", "kind"), "paper", ("paper", "figure8", "waypoints", "plan"))
    options = {k: v for k, v in d.items() if k != "kind"}
    airframe = dataclasses.replace(reference_airframe(), **design) if design else reference_airframe()
    try:
        if kind in ("paper", "figure8"):
            if kind == "paper":
                r.table(options, ("mission",), ("omega_rad_s", "loops", "ramp_periods"))
                omega = r.number(options, ("mission", "omega_rad_s"), 0.4, 1e-3, 10.0)
                loops = r.integer(options, ("mission", "loops"), 1, 1, 10000)
                ramp = r.number(options, ("mission", "ramp_periods"), 1.0, 0.0, 100.0)
                fig = figure8_spec(omega_rad_s=omega, loops=loops, ramp_s=ramp * 2.0 * math.pi / omega,
                                   heading_deg=None)
            else:
                r.table(options, ("mission",), _FIGURE8_KEYS)
                fig = figure8_spec({"heading_deg": None, **options})
            items = figure8_items(fig)
            seq = next(i.seq for i in items if i.command in (31010, 35))
            ramp_s, steady_s, _ = figure8_timing(fig)
            window = Window(seq, None, ramp_s, steady_s) if fig.item == "mmc" else Window(seq, None, 0.0, None)
        else:
            if kind == "plan" or "file" in options:
                r.table(options, ("mission",), ("file",))
                items = load_mission_file(base_dir / r.text(options, ("mission", "file"), ""))
            else:
                r.table(options, ("mission",), WAYPOINT_KEYS)
                items = waypoint_file_items(options)
            window = _waypoint_window(items)
        check_mission(items, params=params, airframe=airframe)
        planned = planned_duration_s(items, params, airframe)
    except MissionOptionError as exc:
        r.fail(("mission",), str(exc))
    return MissionSpec(kind, json.loads(json.dumps(_mission_options(kind, options, items))), tuple(items), window,
                       planned)


def _mission_options(kind: str, options: Mapping, items) -> dict:
    """What the canonical spec holds of a mission: its options, and for a file its items (the content)."""
    out = dict(options)
    if "file" in out:
        out["items"] = [[None if isinstance(v, float) and math.isnan(v) else v for v in dataclasses.astuple(i)]
                        for i in items]
    return out


def _waypoint_window(items) -> Window:
    """From the first item after the take-off to the last one (landing or return excluded)."""
    first = 1 if items and items[0].command == 22 else 0
    last = len(items) - 1 if items[-1].command in (20, 21) else len(items)
    return Window(first, max(last, first + 1), 0.0, None)
