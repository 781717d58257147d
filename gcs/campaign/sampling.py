"""Dispersions and runs: what each run of a campaign samples, from the campaign seed and its number only.

A dispersion draws one value per run from a distribution (``normal``, ``uniform``,
``loguniform``, ``choice``, ``fixed``; ``low``/``high`` bound every one, a bounded normal is
truncated) and applies it to one or more targets (:data:`TARGETS`) as the value itself, a
factor of the base value or an offset from it. Run ``i`` draws each dispersion from its own
stream, seeded by (campaign seed, ``i``, the dispersion's name): adding runs never changes
existing ones, and adding a dispersion does not change the others' draws. The run's own
seed (turbulence, sensor noise) comes from (campaign seed, ``i``) alone.

:func:`sample_runs` turns a :class:`~gcs.campaign.spec.CampaignSpec` into :class:`Run` s,
each with its validated :class:`~firmware_py.interface.scenario.Scenario`.
"""

from __future__ import annotations

import copy
import math
import re
import zlib
from dataclasses import dataclass
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from firmware_py.interface.airframe import AIRFRAME_SCHEMA, reference_airframe
from firmware_py.interface.conditions import parse_conditions
from firmware_py.interface.scenario import CONTROLLERS, NOISE_GROUPS, Scenario, ScenarioError

__all__ = ["APPLY", "DISTRIBUTIONS", "Dispersion", "Run", "TARGETS", "parse_dispersions", "run_seed", "sample_run",
           "sample_runs"]

DISTRIBUTIONS = ("normal", "uniform", "loguniform", "choice", "fixed")
APPLY = ("value", "factor", "offset")
_INF = math.inf


@dataclass(frozen=True)
class _Target:
    """A dispersible quantity: its value range and how a run's scenario gets and takes it."""

    low: float
    high: float
    get: Callable[[dict], Any]
    set: Callable[[dict, Any], None]
    kind: str = "number"  # or "text"
    choices: tuple[str, ...] = ()


def _airframe_target(section: str, attr: str, low: float, high: float) -> _Target:
    def get(s: dict) -> float:
        if attr in s[section]:
            return s[section][attr]
        if section == "plant" and attr in s["airframe"]:
            return s["airframe"][attr]
        return getattr(reference_airframe(), attr)

    def put(s: dict, v: float) -> None:
        s[section][attr] = v

    return _Target(low, high, get, put)


def _path_target(path: Sequence[Any], low: float, high: float, default: float = 0.0) -> _Target:
    *head, last = path

    def container(s: dict) -> Any:
        for key in head:
            s = s[key]
        return s

    def get(s: dict) -> float:
        c = container(s)
        return c[last] if (isinstance(c, dict) and last in c) or isinstance(c, list) else default

    def put(s: dict, v: float) -> None:
        container(s)[last] = v

    return _Target(low, high, get, put)


def _wind_polar(key: str, s: dict, v: float) -> None:
    """The mean wind from speed and direction (``from``: where it blows from, deg from north)."""
    polar = s.setdefault("_wind_polar", {"speed": 0.0, "from": 0.0})
    polar[key] = v
    rad = math.radians(polar["from"])
    s["wind"]["mean_ned_m_s"][0] = -polar["speed"] * math.cos(rad)
    s["wind"]["mean_ned_m_s"][1] = -polar["speed"] * math.sin(rad)


def _gust(key: str, s: dict, v: float) -> None:
    """One 1 - cos gust from its dispersed peak, direction (from), start and duration."""
    g = s.setdefault("_gust", {"peak": 0.0, "from": 0.0, "start": None, "duration": None})
    g[key] = v


def _disturbance(key: str, index: int | None = None) -> _Target:
    def get(s: dict) -> float:
        d = s.get("disturbance") or {}
        if index is not None:
            return (d.get("velocity_ned_m_s") or [0.0, 0.0, 0.0])[index]
        return d.get(key, 0.0)

    def put(s: dict, v: float) -> None:
        d = s["disturbance"] = dict(s.get("disturbance") or {})
        if index is None:
            d[key] = v
        else:
            vel = list(d.get("velocity_ned_m_s") or [0.0, 0.0, 0.0])
            vel[index] = v
            d["velocity_ned_m_s"] = vel

    low, high = (-50.0, 50.0) if index is not None else (0.0, 1e6) if key == "time_s" else (-180.0, 180.0)
    return _Target(low, high, get, put)


def _targets() -> dict[str, _Target]:
    out: dict[str, _Target] = {}
    for f in AIRFRAME_SCHEMA:
        out[f"airframe.{f.attr}"] = _airframe_target("airframe", f.attr, f.low, f.high)
        out[f"plant.{f.attr}"] = _airframe_target("plant", f.attr, f.low, f.high)
    for group in NOISE_GROUPS:
        out[f"sensors.noise_scale.{group}"] = _path_target(("sensors", "noise_scale", group), 0.0, 1000.0, 1.0)
    for k, axis in enumerate(("north", "east", "down")):
        out[f"wind.mean_{axis}_m_s"] = _path_target(("wind", "mean_ned_m_s", k), -100.0, 100.0)
        out[f"disturbance.velocity_{axis}_m_s"] = _disturbance("velocity", k)
    for axis in ("north", "east"):
        out[f"initial.{axis}_m"] = _path_target(("initial", f"{axis}_m"), -1e4, 1e4)

    def sigma_ne(s: dict, v: float) -> None:
        s["wind"]["turbulence_sigma_ned_m_s"][0] = s["wind"]["turbulence_sigma_ned_m_s"][1] = v

    out.update({
        "wind.mean_speed_m_s": _Target(0.0, 100.0, lambda s: s.get("_wind_polar", {}).get("speed", 0.0),
                                       lambda s, v: _wind_polar("speed", s, v)),
        "wind.mean_from_deg": _Target(-360.0, 360.0, lambda s: s.get("_wind_polar", {}).get("from", 0.0),
                                      lambda s, v: _wind_polar("from", s, v)),
        "wind.turbulence_sigma_m_s": _Target(0.0, 100.0, lambda s: s["wind"]["turbulence_sigma_ned_m_s"][0], sigma_ne),
        "wind.turbulence_sigma_down_m_s": _path_target(("wind", "turbulence_sigma_ned_m_s", 2), 0.0, 100.0),
        "wind.turbulence_length_m": _path_target(("wind", "turbulence_length_m"), 1e-3, 1e5),
        "wind.gust_peak_m_s": _Target(0.0, 100.0, lambda s: 0.0, lambda s, v: _gust("peak", s, v)),
        "wind.gust_from_deg": _Target(-360.0, 360.0, lambda s: 0.0, lambda s, v: _gust("from", s, v)),
        "wind.gust_start_s": _Target(0.0, 1e6, lambda s: 0.0, lambda s, v: _gust("start", s, v)),
        "wind.gust_duration_s": _Target(1e-3, 1e4, lambda s: 0.0, lambda s, v: _gust("duration", s, v)),
        "initial.yaw_deg": _path_target(("initial", "yaw_deg"), -360.0, 360.0),
        "disturbance.time_s": _disturbance("time_s"),
        "disturbance.roll_deg": _disturbance("roll_deg"),
        "disturbance.pitch_deg": _disturbance("pitch_deg"),
        "schedule.arm_after_s": _path_target(("schedule", "arm_after_s"), 0.0, 3600.0),
        "schedule.settle_s": _path_target(("schedule", "settle_s"), 0.0, 3600.0),
        "conditions": _Target(0, 0, lambda s: "+".join(s["conditions"]) or "nominal",
                              lambda s, v: s.__setitem__("conditions", list(parse_conditions(v))), "text"),
        "controller": _Target(0, 0, lambda s: s["controller"], lambda s, v: s.__setitem__("controller", v), "text",
                              CONTROLLERS),
        "sensors.preset": _Target(0, 0, lambda s: s["sensors"]["preset"],
                                  lambda s, v: s["sensors"].__setitem__("preset", v), "text"),
    })
    return out


#: Every dispersible target by name (``params.<NAME>`` too: any autopilot parameter).
TARGETS: dict[str, _Target] = _targets()


def _param_target(name: str) -> _Target | None:
    from firmware_py.params import all_param_defs

    for d in all_param_defs():
        if d.name == name:
            return _Target(d.minimum, d.maximum, lambda s, n=name, v=d.default: s["params"].get(n, v),
                           lambda s, v, n=name: s["params"].__setitem__(n, v))
    return None


def _target(name: str) -> _Target | None:
    return _param_target(name[len("params."):]) if name.startswith("params.") else TARGETS.get(name)


# ---------------------------------------------------------------------------------- dispersions
@dataclass(frozen=True)
class Dispersion:
    """One sampled input: a distribution, the targets it sets and how.

    Attributes
    ----------
    name : str
        Its key in the spec (``plant.body_mass_kg``) and its column in the results.
    targets : tuple of str
        What it sets (default: its name).
    dist : str
        One of :data:`DISTRIBUTIONS`.
    params : dict
        ``low``/``high`` (bounds), ``mean``/``std`` (normal), ``values``/``weights`` (choice),
        ``value`` (fixed).
    apply : str
        ``value`` (the draw is the value), ``factor`` (times the base value), ``offset``
        (added to the base value).
    """

    name: str
    targets: tuple[str, ...]
    dist: str
    params: dict
    apply: str = "value"

    def canonical(self) -> dict:
        """Plain JSON values."""
        return {"name": self.name, "targets": list(self.targets), "dist": self.dist, "params": self.params,
                "apply": self.apply}

    def support(self) -> tuple[float, float]:
        """The smallest and largest draw (numbers only)."""
        p = self.params
        if self.dist == "fixed":
            return p["value"], p["value"]
        if self.dist == "choice":
            return min(p["values"]), max(p["values"])
        return p.get("low", -_INF), p.get("high", _INF)

    def sample(self, rng: np.random.Generator) -> Any:
        """One draw."""
        p = self.params
        if self.dist == "fixed":
            return p["value"]
        if self.dist == "choice":
            weights = p.get("weights")
            k = int(rng.choice(len(p["values"]), p=None if weights is None else np.asarray(weights) / sum(weights)))
            return p["values"][k]
        if self.dist == "uniform":
            return float(rng.uniform(p["low"], p["high"]))
        if self.dist == "loguniform":
            return float(math.exp(rng.uniform(math.log(p["low"]), math.log(p["high"]))))
        mean, std = p["mean"], p["std"]
        if "low" not in p and "high" not in p:
            return float(rng.normal(mean, std))
        from scipy.special import ndtr, ndtri

        a = ndtr((p.get("low", -_INF) - mean) / std)
        b = ndtr((p.get("high", _INF) - mean) / std)
        value = mean + std * float(ndtri(rng.uniform(a, b)))
        return min(max(value, p.get("low", -_INF)), p.get("high", _INF))


_DIST_KEYS = {"normal": ("mean", "std", "low", "high"), "uniform": ("low", "high"), "loguniform": ("low", "high"),
              "choice": ("values", "weights"), "fixed": ("value",)}
_PLAIN_NAME = re.compile(r"^[a-z_0-9]+$")  # a dotless name could be a result column's


def parse_dispersions(r, d: Any, base: Mapping) -> tuple[Dispersion, ...]:
    """The ``[dispersions]`` table: leaves are tables with ``dist``; their dotted path is the name."""
    from .analysis import ROW_COLUMNS

    leaves: list[tuple[tuple[str, ...], dict]] = []

    def walk(node: Any, path: tuple[str, ...]) -> None:
        if not isinstance(node, Mapping):
            r.fail(path, "expected a table with dist = ... (or tables of them)")
        if "dist" in node:
            leaves.append((path, dict(node)))
            return
        if not node:
            r.fail(path, "empty table: give dist = ... and its parameters")
        for key, value in node.items():
            walk(value, path + (key,))

    for key, value in r.table(d, ("dispersions",), None).items():
        walk(value, ("dispersions", key))
    out, used = [], {}
    for path, leaf in leaves:
        name = ".".join(path[1:])
        if _PLAIN_NAME.match(name) and name in ROW_COLUMNS:
            r.fail(path, f"{name!r} is a result column: name the dispersion otherwise")
        disp = _dispersion(r, path, name, leaf, base)
        for target in disp.targets:
            if target in used:
                r.fail(path, f"{target} is already dispersed by {used[target]}")
            used[target] = name
        out.append(disp)
    _check_groups(r, out, base)
    return tuple(out)


def _dispersion(r, path: tuple[str, ...], name: str, leaf: dict, base: Mapping) -> Dispersion:
    dist = r.text(leaf, path + ("dist",), "", DISTRIBUTIONS)
    apply = r.text(leaf, path + ("apply",), "value", APPLY)
    targets = leaf.get("targets", [name])
    if not isinstance(targets, list) or not targets or not all(isinstance(t, str) for t in targets):
        r.fail(path + ("targets",), f"expected a list of target names, got {targets!r}")
    allowed = (*_DIST_KEYS[dist], "dist", "apply", "targets")
    r.table(leaf, path, allowed)
    specs = []
    for t in targets:
        spec = _target(t)
        if spec is None:
            r.fail(path + ("targets",) if "targets" in leaf else path,
                   f"{t!r} cannot be dispersed; see docs/campaigns.md for the targets (airframe.*, plant.*, "
                   "conditions, sensors.*, wind.*, initial.*, disturbance.*, controller, params.*, schedule.*)")
        specs.append(spec)
    params: dict[str, Any] = {}
    text = any(s.kind == "text" for s in specs)
    if text and not all(s.kind == "text" for s in specs):
        r.fail(path, "one dispersion cannot set both text and number targets")
    if text and dist not in ("choice", "fixed"):
        r.fail(path + ("dist",), f"{targets[0]} takes names: use dist = \"choice\" or \"fixed\"")
    if text and apply != "value":
        r.fail(path + ("apply",), "names are applied as they are (apply = \"value\")")
    if dist == "choice":
        values = leaf.get("values")
        if not isinstance(values, list) or not values:
            r.fail(path + ("values",), "expected a non-empty list")
        for v in values:
            bad = not isinstance(v, str) if text else (isinstance(v, bool) or not isinstance(v, (int, float))
                                                       or not math.isfinite(v))
            if bad:
                r.fail(path + ("values",), f"{'a name' if text else 'a finite number'} expected, got {v!r}")
        params["values"] = [v if text else float(v) for v in values]
        if "weights" in leaf:
            w = leaf["weights"]
            if (not isinstance(w, list) or len(w) != len(values) or any(isinstance(x, bool) or not isinstance(
                    x, (int, float)) or not math.isfinite(x) or x < 0 for x in w) or sum(w) <= 0):
                r.fail(path + ("weights",), "expected one non-negative weight per value, not all zero")
            params["weights"] = [float(x) for x in w]
    elif dist == "fixed":
        if "value" not in leaf:
            r.fail(path, "a fixed dispersion needs value = ...")
        params["value"] = r.text(leaf, path + ("value",), "") if text else r.number(leaf, path + ("value",), None)
    else:
        for key in _DIST_KEYS[dist]:
            if key in leaf:
                params[key] = r.number(leaf, path + (key,), None)
        need = ("mean", "std") if dist == "normal" else ("low", "high")
        for key in need:
            if key not in params:
                r.fail(path, f"a {dist} dispersion needs {key} = ...")
        if dist == "normal" and params["std"] <= 0.0:
            r.fail(path + ("std",), "must be > 0")
        if "low" in params and "high" in params and params["low"] >= params["high"]:
            r.fail(path + ("high",), f"must be above low ({params['low']:g})")
        if dist == "loguniform" and params["low"] <= 0.0:
            r.fail(path + ("low",), "a log-uniform distribution needs low > 0")
    if text:
        for spec, t in zip(specs, targets):
            for v in params.get("values", [params.get("value")]):
                _check_name(r, path, t, spec, v)
        return Dispersion(name, tuple(targets), dist, params, apply)
    lo, hi = Dispersion(name, tuple(targets), dist, params, apply).support()
    for spec, t in zip(specs, targets):
        b = float(spec.get(copy.deepcopy(dict(base))))
        ends = (lo, hi) if apply == "value" else ((b * lo, b * hi) if apply == "factor" else (b + lo, b + hi))
        low, high = min(ends), max(ends)
        if not (spec.low <= low and high <= spec.high):
            where = "unbounded" if not (math.isfinite(low) and math.isfinite(high)) else f"from {low:g} to {high:g}"
            r.fail(path, f"draws {t} {where}, outside its range [{spec.low:g}, {spec.high:g}]: bound the "
                         "distribution with low and high")
    return Dispersion(name, tuple(targets), dist, params, apply)


def _check_name(r, path, target: str, spec: _Target, value: str) -> None:
    if target == "conditions":
        try:
            parse_conditions(value)
        except ValueError as exc:
            r.fail(path + ("values",), str(exc))
    elif spec.choices and value not in spec.choices:
        r.fail(path + ("values",), f"{value!r} is not one of {', '.join(spec.choices)}")


def _check_groups(r, dispersions: Sequence[Dispersion], base: Mapping) -> None:
    """Targets that only make sense together."""
    names = {t: d.name for d in dispersions for t in d.targets}
    if "wind.gust_peak_m_s" in names:
        for need in ("wind.gust_start_s", "wind.gust_duration_s"):
            if need not in names:
                r.fail(("dispersions", *names["wind.gust_peak_m_s"].split(".")),
                       f"a dispersed gust needs {need} too (dist = \"fixed\" will do)")
    elif any(t.startswith("wind.gust_") for t in names):
        first = next(t for t in names if t.startswith("wind.gust_"))
        r.fail(("dispersions", *names[first].split(".")), "disperse wind.gust_peak_m_s with the gust's other terms")
    if "wind.mean_from_deg" in names and "wind.mean_speed_m_s" not in names:
        r.fail(("dispersions", *names["wind.mean_from_deg"].split(".")), "disperse wind.mean_speed_m_s with it")
    if ("wind.mean_speed_m_s" in names and any(t in names for t in ("wind.mean_north_m_s", "wind.mean_east_m_s"))):
        r.fail(("dispersions", *names["wind.mean_speed_m_s"].split(".")),
               "disperse the mean wind by speed and direction or by north and east, not both")
    touched = [t for t in names if t.startswith("disturbance.")]
    has_time = "disturbance.time_s" in names or "time_s" in (base.get("disturbance") or {})
    if (touched or base.get("disturbance") is not None) and not has_time:
        where = ("dispersions", *names[touched[0]].split(".")) if touched else ("vehicle", "disturbance")
        r.fail(where, "a disturbance needs its time: set vehicle.disturbance.time_s or disperse disturbance.time_s")


# ---------------------------------------------------------------------------------- runs
@dataclass(frozen=True)
class Run:
    """One run: its number, its seed, what it sampled and the scenario it flies."""

    run_id: int
    seed: int
    inputs: dict
    scenario: Scenario


def run_seed(campaign_seed: int, run_id: int) -> int:
    """The turbulence and sensor-noise seed of run ``run_id`` (from these two numbers only)."""
    return int(np.random.SeedSequence([int(campaign_seed), int(run_id)]).generate_state(1, np.uint32)[0])


def _stream(campaign_seed: int, run_id: int, name: str) -> np.random.Generator:
    entropy = [int(campaign_seed), int(run_id), zlib.crc32(name.encode("utf-8"))]
    return np.random.Generator(np.random.PCG64(np.random.SeedSequence(entropy)))


def sample_run(spec, run_id: int) -> Run:
    """Run ``run_id`` of ``spec``: its draws applied to the base scenario, validated.

    Raises
    ------
    SpecError
        If the draws make an invalid scenario (a cross-field limit; the message names the run,
        its draws and the limit).
    """
    from .spec import SpecError

    s = copy.deepcopy(spec.base)
    s["seed"] = run_seed(spec.seed, run_id)
    inputs: dict[str, Any] = {}
    design_dispersed = False
    for disp in spec.dispersions:
        value = disp.sample(_stream(spec.seed, run_id, disp.name))
        inputs[disp.name] = value
        for target in disp.targets:
            t = _target(target)
            design_dispersed |= target.startswith(("airframe.", "params."))
            if disp.apply == "factor":
                t.set(s, t.get(s) * value)
            elif disp.apply == "offset":
                t.set(s, t.get(s) + value)
            else:
                t.set(s, value)
    s.pop("_wind_polar", None)  # already applied to the mean wind
    gust = s.pop("_gust", None)
    if gust is not None:
        rad = math.radians(gust["from"])
        peak = [-gust["peak"] * math.cos(rad), -gust["peak"] * math.sin(rad), 0.0]
        s["wind"]["gusts"] = [*s["wind"]["gusts"], {"start_s": gust["start"], "duration_s": gust["duration"],
                                                    "peak_ned_m_s": peak}]
    if design_dispersed:  # the mission was checked for the spec's design: the autopilot checks it per run
        s["mission_checked"] = False
    try:
        scenario = Scenario.from_dict(s)
    except ScenarioError as exc:
        drawn = ", ".join(f"{k} = {v:.6g}" if isinstance(v, float) else f"{k} = {v}" for k, v in inputs.items())
        raise SpecError(f"{spec.source}: run {run_id} draws an invalid vehicle ({exc}); its draws: {drawn}. "
                        "Narrow the dispersions.") from None
    return Run(run_id, s["seed"], inputs, scenario)


def sample_runs(spec, run_ids: Sequence[int] | None = None) -> list[Run]:
    """The runs of ``spec`` (default: all ``spec.runs`` of them), in order."""
    return [sample_run(spec, i) for i in (range(spec.runs) if run_ids is None else run_ids)]
