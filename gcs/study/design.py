"""The moving-mass design study: how the mass fraction, travel and servo speed set the maneuverability.

A design is the reference airframe with its moving masses resized: mass fraction
``mu = 4 m / M`` in one of two families (``fixed_total``: the total mass stays, the body gives
up what the masses gain; ``fixed_body``: the body stays, the vehicle grows heavier), a mass
travel, and a servo (time constant and slew). The body's inertias scale with the body mass
(same geometry); the masses' spread ``m l^2 / 2`` follows from the airframe. For every design
the autopilot designs its gains from the airframe, as it does in any flight.

Per design (:func:`run_design`): the envelope of the paper's figure-8 shape (vertical,
A = 1 m) by bisection on the campaign engine, the RMS error and the energy of one figure-8
at the paper mission (ω = 0.4 rad/s, light turbulence), the roll and pitch authority
(largest angular acceleration at hover, ``2 m g travel / J``), hover power, the feasibility
check's prediction and the travel ceiling, and the robustness of a small dispersion campaign
(plant masses, inertias, thrust coefficient and time constants off by up to a few percent:
success rate within the criteria, p95 of the largest error). A design that cannot be built
(masses outside the frame, a thrust that cannot carry the weight with the check's margin) is
reported as infeasible with the reason, and nothing is flown for it.

Outputs: ``designs.parquet`` and ``designs.csv`` (one row per design), ``report.md`` (the
table and the written answer), ``plots/contour-*.png`` (max ω over μ and travel per family)
and ``plots/pareto.png`` (max ω against the mass penalty).
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import math
import time
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from .envelope import _ID_SHAPE, EnvelopeConfig, ProbeResult, fly_rows, probe_runs, search
from .flights import ProbeConfig, Shape, checker_max_omega, travel_ceiling

__all__ = ["DEFAULT_DESIGN_SPEC", "Design", "DesignSpec", "DesignSpecError", "default_design_spec",
           "load_design_spec", "parse_design_spec", "run_design"]

FAMILIES = ("fixed_total", "fixed_body")
#: The paper's figure-8 shape (the envelope each design is judged by).
PAPER_SHAPE = Shape("vertical", 1.0)

#: The built-in sweep: 2 families x 4 mass fractions x 3 travels (one beyond this frame's half
#: side, reported infeasible) x 2 servos = 48 designs, 32 of them flown; about 8 min on 2 cores.
DEFAULT_DESIGN_SPEC = """\
[study]
name = "default"
seed = 1

[sweep]
families = ["fixed_total", "fixed_body"]   # mu at fixed total mass, and at fixed body mass
mu = [0.05, 0.1, 0.2, 0.4]                 # moving-mass fraction 4 m / M (the reference: 0.1)
travel_m = [0.1, 0.2, 0.25]                # +- travel; the reference frame allows 0.2 (half its side)
servos = [ { time_constant_s = 0.04, slew_m_s = 0.4 },     # the reference servo
           { time_constant_s = 0.02, slew_m_s = 0.8 } ]    # twice as fast

[envelope]                                 # the paper's shape, vertical A = 1 m
seeds = 1
tolerance_rad_s = 0.05
start_rad_s = 0.8
max_rms_m = 0.10

[robustness]                               # a small dispersion campaign of the paper mission
runs = 4
spread = 0.1                               # +- fraction on masses, inertias, thrust coefficient, time constants
max_rms_m = 0.03
"""


class DesignSpecError(ValueError):
    """A design-study spec is malformed; the message names the file, the line and the field."""


@dataclass(frozen=True)
class Design:
    """One design: its family, mass fraction, travel and servo."""

    index: int
    family: str
    mu: float
    travel_m: float
    servo_time_constant_s: float
    servo_slew_m_s: float

    @property
    def name(self) -> str:
        """``fixed_total-mu0.1-t0.2-s0.04``."""
        return f"{self.family}-mu{self.mu:g}-t{self.travel_m:g}-s{self.servo_time_constant_s:g}"

    def describe(self) -> str:
        """In words."""
        return (f"mu = {self.mu:g} ({self.family.replace('_', ' ')} mass), travel +-{self.travel_m:g} m, servo "
                f"{self.servo_time_constant_s * 1000:g} ms / {self.servo_slew_m_s:g} m/s")

    def overrides(self) -> dict[str, float]:
        """The airframe fields this design changes (the scenario's ``airframe``)."""
        from firmware_py.interface.airframe import reference_airframe

        ref = reference_airframe()
        total = ref.total_mass_kg if self.family == "fixed_total" else ref.body_mass_kg / (1.0 - self.mu)
        moving = self.mu * total / 4.0
        body = total - 4.0 * moving
        k = body / ref.body_mass_kg
        return {"body_mass_kg": body, "moving_mass_kg": moving, "mass_travel_m": self.travel_m,
                "body_inertia_xx_kg_m2": ref.body_inertia_xx_kg_m2 * k,
                "body_inertia_yy_kg_m2": ref.body_inertia_yy_kg_m2 * k,
                "body_inertia_zz_kg_m2": ref.body_inertia_zz_kg_m2 * k,
                "moving_mass_inertia_kg_m2": ref.moving_mass_inertia_kg_m2 * moving / ref.moving_mass_kg,
                "servo_time_constant_s": self.servo_time_constant_s, "servo_slew_m_s": self.servo_slew_m_s}

    def infeasible(self) -> str | None:
        """Why this design cannot fly (None: it can be built and can hover with the check's thrust margin)."""
        from firmware_py.interface.scenario import Scenario, ScenarioError
        from firmware_py.params import param_defaults

        try:
            airframe = Scenario(airframe=self.overrides()).design_airframe()
        except ScenarioError as exc:
            return f"cannot be built: {str(exc).split(': ', 1)[-1]}"
        thr_max = param_defaults()["FEAS_THR_MAX"]
        weight = airframe.total_mass_kg * airframe.gravity_m_s2
        if weight >= thr_max * airframe.max_thrust_n:
            return (f"cannot hover: weight {weight:.1f} N above {thr_max:g} x the rotors' {airframe.max_thrust_n:.1f} N "
                    "(FEAS_THR_MAX)")
        return None


@dataclass(frozen=True)
class DesignSpec:
    """A validated design study (see :data:`DEFAULT_DESIGN_SPEC`)."""

    name: str = "default"
    seed: int = 1
    families: tuple[str, ...] = FAMILIES
    mu: tuple[float, ...] = (0.05, 0.1, 0.2, 0.4)
    travel_m: tuple[float, ...] = (0.1, 0.2, 0.25)
    servos: tuple[tuple[float, float], ...] = ((0.04, 0.4), (0.02, 0.8))
    seeds: int = 1
    tolerance_rad_s: float = 0.05
    start_rad_s: float = 0.8
    max_rms_m: float = 0.10
    robustness_runs: int = 4
    robustness_spread: float = 0.1
    robustness_max_rms_m: float = 0.03
    source: str = "<design spec>"

    def designs(self) -> list[Design]:
        """Every design of the sweep, numbered in order."""
        grid = itertools.product(self.families, self.mu, self.travel_m, self.servos)
        return [Design(k, fam, mu, t, tau, slew) for k, (fam, mu, t, (tau, slew)) in enumerate(grid)]

    def canonical(self) -> dict[str, Any]:
        """What the results depend on (a resumed study must have the same)."""
        d = dataclasses.asdict(self)
        d.pop("source")
        return json.loads(json.dumps(d))

    def probe_config(self, design: Design) -> ProbeConfig:
        """The envelope probes of one design."""
        return ProbeConfig(seeds=self.seeds, seed=self.seed, max_rms_m=self.max_rms_m, airframe=design.overrides())


# ---------------------------------------------------------------------------------- the spec
def default_design_spec() -> DesignSpec:
    """The built-in sweep."""
    return parse_design_spec(DEFAULT_DESIGN_SPEC, "<default design study>")


def load_design_spec(path: str | Path) -> DesignSpec:
    """Read and validate a spec file.

    Raises
    ------
    DesignSpecError
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise DesignSpecError(f"cannot read design spec {path}: {exc}") from None
    return parse_design_spec(text, str(path))


def parse_design_spec(text: str, source: str = "<design spec>") -> DesignSpec:
    """Validate a spec's TOML text; every error names the source, the line and the field.

    Raises
    ------
    DesignSpecError
    """
    from ..campaign.spec import SpecError, _Reader, key_lines

    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise DesignSpecError(f"{source}: not valid TOML: {exc}") from None
    r = _Reader(source, key_lines(text))
    try:
        return _parse(r, doc, source)
    except SpecError as exc:
        raise DesignSpecError(str(exc)) from None


def _numbers(r, d: dict, path: tuple[str, ...], default: tuple, low: float, high: float) -> tuple[float, ...]:
    value = d.get(path[-1], list(default))
    if not isinstance(value, list) or not value:
        r.fail(path, f"expected a non-empty list of numbers, got {value!r}")
    out = []
    for v in value:
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or not low <= v <= high:
            r.fail(path, f"each value must be a number in [{low:g}, {high:g}], got {v!r}")
        out.append(float(v))
    return tuple(out)


def _parse(r, doc: dict, source: str) -> DesignSpec:
    base = DesignSpec()
    r.table(doc, (), ("study", "sweep", "envelope", "robustness"))
    study = r.table(doc.get("study"), ("study",), ("name", "seed"))
    sweep = r.table(doc.get("sweep"), ("sweep",), ("families", "mu", "travel_m", "servos"))
    env = r.table(doc.get("envelope"), ("envelope",), ("seeds", "tolerance_rad_s", "start_rad_s", "max_rms_m"))
    rob = r.table(doc.get("robustness"), ("robustness",), ("runs", "spread", "max_rms_m"))
    families = sweep.get("families", list(FAMILIES))
    if not isinstance(families, list) or not families or any(f not in FAMILIES for f in families):
        r.fail(("sweep", "families"), f"expected a list of {' and '.join(FAMILIES)}, got {families!r}")
    servos = sweep.get("servos", [{"time_constant_s": t, "slew_m_s": s} for t, s in base.servos])
    if not isinstance(servos, list) or not servos:
        r.fail(("sweep", "servos"), "expected a list of { time_constant_s = ..., slew_m_s = ... }")
    pairs = []
    for k, servo in enumerate(servos):
        path = ("sweep", "servos")
        if not isinstance(servo, dict) or set(servo) - {"time_constant_s", "slew_m_s"}:
            r.fail(path, f"servos[{k}]: expected {{ time_constant_s = ..., slew_m_s = ... }}, got {servo!r}")
        tau = r.number(servo, path + ("time_constant_s",), 0.04, 1e-4, 5.0)
        slew = r.number(servo, path + ("slew_m_s",), 0.4, 0.0, 100.0)
        pairs.append((tau, slew))
    return DesignSpec(
        name=r.text(study, ("study", "name"), base.name), seed=r.integer(study, ("study", "seed"), 1, 0, 2**63 - 1),
        families=tuple(families), mu=_numbers(r, sweep, ("sweep", "mu"), base.mu, 0.001, 0.95),
        travel_m=_numbers(r, sweep, ("sweep", "travel_m"), base.travel_m, 0.001, 5.0), servos=tuple(pairs),
        seeds=r.integer(env, ("envelope", "seeds"), base.seeds, 1, 100),
        tolerance_rad_s=r.number(env, ("envelope", "tolerance_rad_s"), base.tolerance_rad_s, 0.001, 1.0),
        start_rad_s=r.number(env, ("envelope", "start_rad_s"), base.start_rad_s, 0.1, 4.0),
        max_rms_m=r.number(env, ("envelope", "max_rms_m"), base.max_rms_m, 1e-4, 10.0),
        robustness_runs=r.integer(rob, ("robustness", "runs"), base.robustness_runs, 0, 99),
        robustness_spread=r.number(rob, ("robustness", "spread"), base.robustness_spread, 0.0, 0.5),
        robustness_max_rms_m=r.number(rob, ("robustness", "max_rms_m"), base.robustness_max_rms_m, 1e-4, 10.0),
        source=source)


# ---------------------------------------------------------------------------------- the flights
def _paper_runs(spec: DesignSpec, design: Design, slot: int):
    """The paper mission (flight 0, nominal) and the dispersion campaign (1 ..) of one design."""
    from ..campaign.sampling import Run, sample_runs
    from ..campaign.spec import parse_spec

    airframe = ", ".join(f"{k} = {v!r}" for k, v in design.overrides().items())
    factors = "\n".join(f"{name} = {{ dist = \"uniform\", low = {1 - spec.robustness_spread!r}, high = "
                        f"{1 + spec.robustness_spread!r}, apply = \"factor\" }}" for name in (
                            "body_mass_kg", "moving_mass_kg", "body_inertia_xx_kg_m2", "body_inertia_yy_kg_m2",
                            "thrust_coeff_n_s2", "servo_time_constant_s", "rotor_time_constant_s"))
    text = (f"[campaign]\nname = \"design-{design.index}\"\nseed = {spec.seed}\n[mission]\nkind = \"paper\"\n"
            f"[vehicle]\nsensors = \"mocap\"\nairframe = {{ {airframe} }}\n"
            "wind = { turbulence_sigma_ned_m_s = [0.3, 0.3, 0.15], turbulence_length_m = 20.0 }\n")
    nominal = parse_spec(text, f"design {design.name}").with_runs(1)
    runs = [Run(slot, r.seed, {"design": design.index, "role": "paper"}, r.scenario) for r in sample_runs(nominal)]
    if spec.robustness_runs and spec.robustness_spread > 0.0:
        dispersed = parse_spec(text + "[dispersions.plant]\n" + factors + "\n",
                               f"design {design.name}").with_runs(spec.robustness_runs)
        runs += [Run(slot + 1 + r.run_id, r.seed, {"design": design.index, "role": "robustness"}, r.scenario)
                 for r in sample_runs(dispersed)]
    return runs


def _predict(config: ProbeConfig) -> dict[str, float | None]:
    """The feasibility check's largest ω and the travel ceiling of the paper's shape (runs on a worker)."""
    from firmware_py.interface.scenario import Scenario

    airframe = Scenario(airframe=config.airframe).design_airframe()
    return {"checker_max_omega_rad_s": checker_max_omega(PAPER_SHAPE, airframe, config, tolerance=0.05),
            "travel_ceiling_rad_s": travel_ceiling(PAPER_SHAPE, airframe, config, tolerance=0.05)}


def _static(design: Design) -> dict[str, float]:
    """Authority and hover power from the airframe alone."""
    from firmware_py.interface.scenario import Scenario

    a = Scenario(airframe=design.overrides()).design_airframe()
    jxx, jyy, _ = a.hover_inertia_kg_m2()
    torque = 2.0 * a.moving_mass_kg * a.gravity_m_s2 * a.mass_travel_m  # T (2 m / M) travel at T = M g
    omega_h = a.hover_rotor_speed_rad_s
    return {"total_mass_kg": a.total_mass_kg, "body_mass_kg": a.body_mass_kg, "moving_mass_kg": a.moving_mass_kg,
            "mass_penalty_kg": 4.0 * a.moving_mass_kg, "inertia_xx_kg_m2": jxx,
            "roll_authority_rad_s2": torque / jxx, "pitch_authority_rad_s2": torque / jyy,
            "hover_power_w": 2.0 * a.rotor_efficiency * a.drag_torque_coeff_n_m_s2 * omega_h ** 3}


def run_design(spec: DesignSpec, client=None, *, out_dir: str | Path | None = None, workers: int | None = None,
               scheduler: str | None = None, progress: bool = False, say: Callable[[str], None] = lambda t: None):
    """Run the sweep; return the designs table (a pandas DataFrame) and write the folder if ``out_dir``.

    ``table.attrs["answer"]`` holds the written answer (also in ``report.md``).

    Raises
    ------
    gcs.campaign.CampaignError, gcs.campaign.SpecChanged, gcs.campaign.store.StoreError
    """
    import pandas as pd

    from ..campaign.engine import cluster

    if client is None:
        with cluster(workers, scheduler, say) as own:
            return run_design(spec, own, out_dir=out_dir, progress=progress, say=say)
    started = time.monotonic()
    out = Path(out_dir) if out_dir is not None else None
    designs = spec.designs()
    by_index = {d.index: d for d in designs}
    reasons = {d.index: d.infeasible() for d in designs}
    from ..campaign.spec import SpecError

    extra, slots = [], []
    for d in designs:
        if reasons[d.index] is None:
            try:
                extra += _paper_runs(spec, d, _ID_SHAPE * len(slots))
                slots.append(d.index)
            except SpecError as exc:
                reasons[d.index] = f"the paper mission is refused: {str(exc).split(': ', 2)[-1]}"
        if reasons[d.index]:
            say(f"{d.name}: infeasible ({reasons[d.index]}); not flown")
    feasible = [by_index[i] for i in slots]
    # after the flights in each worker's queue (priority below theirs): they fill the gaps between rounds
    predicted = {d.index: client.submit(_predict, spec.probe_config(d), pure=False, priority=-10) for d in feasible}
    searches = {d.index: _bisection(spec) for d in feasible}

    def runs_for(index: int, omega: float):
        return probe_runs(PAPER_SHAPE, omega, spec.probe_config(by_index[index]), slots.index(index),
                          {"design": index, "role": "envelope"})

    identity = {"study": "design", **spec.canonical()}
    probes, flown = search(searches, runs_for, lambda runs: fly_rows(runs, client, out, identity,
                                                                    ProbeConfig(max_rms_m=spec.max_rms_m).criteria,
                                                                    progress, say),
                           lambda i: by_index[i].name, say, extra, max_rms_m=spec.max_rms_m)
    predictions = {i: f.result() for i, f in predicted.items()}
    rows = [_design_row(spec, d, reasons[d.index], searches.get(d.index), probes.get(d.index, []),
                        [r for r in flown["extra"] if r.get("design") == d.index], predictions.get(d.index, {}))
            for d in designs]
    table = pd.DataFrame(rows)
    table.attrs["answer"] = answer(table)
    table.attrs["execution"] = {"flights": flown["runs"] + len(flown["extra"]), "rounds": flown["rounds"],
                                "wall_s": time.monotonic() - started,
                                "flight_cpu_s": flown["cpu_s"] + sum(float(r.get("cpu_s") or 0.0)
                                                                     for r in flown["extra"])}
    if out is not None:
        write_design_outputs(out, spec, table)
    return table


def _bisection(spec: DesignSpec):
    return EnvelopeConfig(start_rad_s=spec.start_rad_s, tolerance_rad_s=spec.tolerance_rad_s).bisection()


def _design_row(spec: DesignSpec, design: Design, reason: str | None, search_, probes: Sequence[ProbeResult],
                extra: Sequence[dict], prediction: dict) -> dict[str, Any]:
    row: dict[str, Any] = {"design": design.index, "name": design.name, "family": design.family, "mu": design.mu,
                           "travel_m": design.travel_m, "servo_time_constant_s": design.servo_time_constant_s,
                           "servo_slew_m_s": design.servo_slew_m_s, "feasible": reason is None,
                           "infeasible_reason": reason or ""}
    nan = math.nan
    row.update({k: nan for k in ("total_mass_kg", "body_mass_kg", "moving_mass_kg", "mass_penalty_kg",
                                 "inertia_xx_kg_m2", "roll_authority_rad_s2", "pitch_authority_rad_s2",
                                 "hover_power_w", "max_omega_rad_s", "first_failure_rad_s", "checker_max_omega_rad_s",
                                 "travel_ceiling_rad_s", "paper_rms_m", "paper_max_m", "paper_mass_peak_m",
                                 "figure8_energy_j", "robust_success_rate", "robust_p95_error_m", "robust_runs")})
    row["paper_outcome"] = ""
    if reason is not None:
        return row
    row.update(_static(design))
    row["max_omega_rad_s"] = search_.answer if search_.answer is not None else nan
    row["first_failure_rad_s"] = search_.hi if search_.hi is not None else nan
    row["envelope_probes"] = len(probes)
    for key in ("checker_max_omega_rad_s", "travel_ceiling_rad_s"):
        value = prediction.get(key)
        row[key] = value if value is not None else nan
    paper = [r for r in extra if r.get("role") == "paper"]
    if paper:
        p = paper[0]
        row.update(paper_outcome=p["outcome"], paper_rms_m=p["rms_m"], paper_max_m=p["max_m"],
                   paper_mass_peak_m=p["mass_peak_m"], figure8_energy_j=p["window_energy_j"])
    robust = [r for r in extra if r.get("role") == "robustness"]
    if robust:
        ok = [r["outcome"] == "ok" and r["rms_m"] is not None and r["rms_m"] <= spec.robustness_max_rms_m
              for r in robust]
        errors = np.array([r["max_m"] if r["outcome"] == "ok" and r["max_m"] is not None else np.inf
                           for r in robust], dtype=float)
        row.update(robust_runs=len(robust), robust_success_rate=float(np.mean(ok)),
                   robust_p95_error_m=float(np.percentile(errors, 95)) if np.isfinite(errors).all() else math.inf)
    return row


# ---------------------------------------------------------------------------------- the answer
def answer(table) -> str:
    """The written answer: the best design per family, where the gains level off, and why."""
    flown = table[table["feasible"] & np.isfinite(table["max_omega_rad_s"].astype(float))]
    if flown.empty:
        return "No design of the sweep could be flown."
    lines = []
    ref = flown[(np.isclose(flown["mu"], 0.1)) & (np.isclose(flown["travel_m"], 0.2))
                & np.isclose(flown["servo_time_constant_s"], 0.04)]
    if not ref.empty:
        lines.append(f"Reference design (mu = 0.1, travel +-0.2 m, 40 ms servo): max omega "
                     f"{ref['max_omega_rad_s'].max():.2f} rad/s on the paper's figure-8.")
    for family, part in flown.groupby("family"):
        best = part.sort_values(["max_omega_rad_s", "mass_penalty_kg"], ascending=[False, True]).iloc[0]
        lines.append(f"{family.replace('_', ' ')} mass: the fastest is mu = {best['mu']:g}, travel +-"
                     f"{best['travel_m']:g} m, servo {best['servo_time_constant_s'] * 1000:g} ms: max omega "
                     f"{best['max_omega_rad_s']:.2f} rad/s (authority {best['roll_authority_rad_s2']:.1f} rad/s^2, "
                     f"hover {best['hover_power_w']:.0f} W, mass penalty {best['mass_penalty_kg']:+.2f} kg).")
        by_mu = part.groupby("mu")["max_omega_rad_s"].max().sort_index()
        if len(by_mu) > 1:
            steps = ", ".join(f"{mu:g}: {w:.2f}" for mu, w in by_mu.items())
            top = by_mu.max()
            near = ", ".join(f"{mu:g}" for mu, w in by_mu.items() if w >= top - 0.05)
            lines.append(f"  max omega by mu (best over travel and servo): {steps}; within 0.05 rad/s of the best: "
                         f"mu = {near}.")
        by_travel = part.groupby("travel_m")["max_omega_rad_s"].max().sort_index()
        if len(by_travel) > 1:
            lines.append("  by travel: " + ", ".join(f"+-{t:g} m: {w:.2f}" for t, w in by_travel.items()) + ".")
    inertia = flown.groupby("family")["inertia_xx_kg_m2"].agg(["min", "max"])
    spans = "; ".join(f"{f.replace('_', ' ')} {r['min']:.3f}-{r['max']:.3f} kg m^2" for f, r in inertia.iterrows())
    lines.append("Why: the roll/pitch torque is T * mu/2 * travel, so the authority grows with mu and travel, while "
                 f"the inertia moves with the masses' spread m l^2/2 and the body ({spans}) and, at fixed body "
                 "mass, the weight and the hover power grow as 1 / (1 - mu); the figure-8's top, where the thrust "
                 "is lowest, needs the most mass shift, so authority buys omega ever more slowly, and the thrust "
                 "ceiling sqrt(g / 4A) bounds every design.")
    return "\n".join(lines)


def write_design_outputs(out: Path, spec: DesignSpec, table) -> dict[str, Path]:
    """designs.parquet/.csv, report.md and the plots."""
    out.mkdir(parents=True, exist_ok=True)
    files = {"parquet": out / "designs.parquet", "csv": out / "designs.csv", "report": out / "report.md"}
    table.to_parquet(files["parquet"], index=False)
    table.to_csv(files["csv"], index=False)
    files.update(_plots(out / "plots", table))
    ex = table.attrs.get("execution", {})
    cols = ["name", "feasible", "max_omega_rad_s", "checker_max_omega_rad_s", "paper_rms_m", "roll_authority_rad_s2",
            "hover_power_w", "figure8_energy_j", "robust_success_rate", "robust_p95_error_m", "infeasible_reason"]
    lines = [f"# Design study {spec.name}", "", f"{len(table)} designs ({int(table['feasible'].sum())} feasible), "
             f"{ex.get('flights', 0)} flights, {ex.get('flight_cpu_s', 0.0):.0f} s of processor time in the workers, "
             f"{ex.get('wall_s', 0.0):.0f} s wall.", "", "## Answer", "", table.attrs.get("answer", ""), "",
             "## Designs", "", "| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for _, r in table.iterrows():
        lines.append("| " + " | ".join(_cell(r.get(c)) for c in cols) + " |")
    lines += ["", "Plots: " + ", ".join(str(p.relative_to(out)) for k, p in files.items() if k.startswith("plot")), ""]
    files["report"].write_text("\n".join(lines), encoding="utf-8")
    return files


def _cell(v) -> str:
    if isinstance(v, float):
        return "-" if not math.isfinite(v) else f"{v:.4g}"
    return str(v)


def _plots(folder: Path, table) -> dict[str, Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    folder.mkdir(parents=True, exist_ok=True)
    files = {}
    flown = table[table["feasible"]]
    for family, part in flown.groupby("family"):
        grid = part.groupby(["mu", "travel_m"])["max_omega_rad_s"].max().unstack()
        if grid.shape[0] < 2 or grid.shape[1] < 2:
            continue
        fig, ax = plt.subplots(figsize=(5.5, 4.2))
        travel, mu = np.meshgrid(grid.columns.to_numpy(float), grid.index.to_numpy(float))
        z = grid.to_numpy(float)
        cs = ax.contourf(travel, mu, z, levels=12, cmap="viridis") if np.isfinite(z).sum() >= 4 else None
        ax.scatter(travel.ravel(), mu.ravel(), c="w", s=8)
        if cs is not None:
            fig.colorbar(cs, ax=ax, label="max omega (rad/s), best servo")
        ax.set_xlabel("mass travel (m)")
        ax.set_ylabel("moving-mass fraction mu = 4m/M")
        ax.set_title(f"paper figure-8 envelope, {family.replace('_', ' ')} mass")
        path = folder / f"contour-{family}.png"
        fig.tight_layout()
        fig.savefig(path, dpi=110)
        plt.close(fig)
        files[f"plot_contour_{family}"] = path
    fig, ax = plt.subplots(figsize=(6, 4.2))
    for family, part in flown.groupby("family"):
        ax.scatter(part["mass_penalty_kg"], part["max_omega_rad_s"], label=family.replace("_", " "), s=18)
        pts = part[["mass_penalty_kg", "max_omega_rad_s"]].dropna().sort_values("mass_penalty_kg").to_numpy()
        front, best = [], -math.inf
        for penalty, omega in pts:
            if omega > best:
                front.append((penalty, omega))
                best = omega
        if front:
            ax.step(*zip(*front), where="post", lw=1)
    ax.set_xlabel("mass penalty: the four moving masses, 4 m (kg)")
    ax.set_ylabel("max omega, paper figure-8 (rad/s)")
    ax.set_title("agility against mass penalty (Pareto fronts)")
    ax.legend()
    path = folder / "pareto.png"
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    files["plot_pareto"] = path
    return files
