"""The maneuverability envelope: the fastest figure-8 of each shape this vehicle and autopilot fly.

For each shape (:data:`gcs.study.flights.SHAPES`) a :class:`~gcs.study.bisection.Bisection`
brackets and bisects ω to the tolerance; each probe is several seeded closed-loop flights
(:func:`gcs.study.flights.probe_scenarios`) on the campaign engine
(:func:`gcs.campaign.fly_runs`). The shapes advance together: each round flies the next probe
of every unfinished shape in one call, so the Dask workers stay busy.

The folder is resumable: the flights' journal is ``runs/runs.jsonl`` (the campaign engine's,
one line per finished flight), and a rerun replays the verdicts it holds through the same
bisections, flying only what is missing. ``envelope.json`` holds, per shape, the largest ω
that passed, the smallest that failed, the feasibility check's prediction, the physical
ceilings and every probe (the error-vs-ω curve with the mass peak and saturation shares);
``probes.csv`` the same points as a table, ``runs.csv``/``runs.parquet`` every flight and
``plots/envelope.png`` the curves.
"""

from __future__ import annotations

import json
import logging
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from .bisection import Bisection
from .flights import (
    SHAPES, ProbeConfig, Shape, checker_max_omega, probe_scenarios, probe_verdict, reference_deviation, thrust_ceiling,
    travel_ceiling,
)

__all__ = ["EnvelopeConfig", "ProbeResult", "run_envelope", "shape_envelope_json"]

log = logging.getLogger(__name__)

#: Run ids: shape index x 10^7 + ω in mrad/s x 100 + flight number (below ω = 0.1 rad/s: other flights).
_ID_SHAPE, _ID_OMEGA = 10_000_000, 100


@dataclass(frozen=True)
class EnvelopeConfig:
    """What an envelope study searches.

    Attributes
    ----------
    shapes : tuple of Shape
    probe : ProbeConfig
        Flights per probe, criteria, airframe and parameters.
    tolerance_rad_s : float
        Final bracket width.
    start_rad_s : float
        First probe of every shape (a value expected to pass).
    low_rad_s, high_rad_s : float
        Search limits.
    growth : float
        Bracketing step factor.
    """

    shapes: tuple[Shape, ...] = SHAPES
    probe: ProbeConfig = ProbeConfig()
    tolerance_rad_s: float = 0.02
    start_rad_s: float = 0.6
    low_rad_s: float = 0.1
    high_rad_s: float = 4.0
    growth: float = 1.25

    def canonical(self) -> dict[str, Any]:
        """Plain values: the folder's identity (a resumed study must have the same)."""
        return {"shapes": [[s.plane, s.amplitude_m] for s in self.shapes], "probe": self.probe.canonical(),
                "tolerance_rad_s": self.tolerance_rad_s, "start_rad_s": self.start_rad_s,
                "low_rad_s": self.low_rad_s, "high_rad_s": self.high_rad_s, "growth": self.growth}

    def bisection(self) -> Bisection:
        """A fresh search."""
        return Bisection(self.start_rad_s, self.tolerance_rad_s, self.low_rad_s, self.high_rad_s, self.growth)


@dataclass
class ProbeResult:
    """One probe: its shape, ω, verdict and the worst of its flights."""

    shape: str
    omega_rad_s: float
    passed: bool
    reference_deviation_m: float
    rms_m: float
    max_m: float
    mass_peak_m: float
    stop_share: float
    saturation_share: float
    outcomes: str
    failed_criteria: str
    flights: int
    cpu_s: float
    rows: list = field(default_factory=list, repr=False)

    @classmethod
    def of(cls, name: str, omega: float, rows: Sequence[dict], max_rms_m: float | None = None) -> "ProbeResult":
        def worst(key: str) -> float:
            values = [float(r[key]) for r in rows if r.get(key) is not None and math.isfinite(float(r[key]))]
            return max(values) if values else math.nan

        outcomes = sorted({str(r.get("outcome")) for r in rows})
        crit = sorted({c for r in rows for c in str(r.get("criteria") or "").split("; ") if c})
        cpu = sum(float(r["cpu_s"]) for r in rows if r.get("cpu_s") is not None and math.isfinite(float(r["cpu_s"])))
        return cls(name, omega, probe_verdict(rows, max_rms_m), worst("reference_deviation_m"), worst("rms_m"), worst("max_m"), worst("mass_peak_m"),
                   worst("stop_share"), worst("rotor_saturation_share"), "+".join(outcomes), "; ".join(crit),
                   len(rows), cpu, list(rows))

    def as_dict(self) -> dict[str, Any]:
        """Plain values (NaN as None), without the rows."""
        from ..campaign.store import json_safe

        return json_safe({k: v for k, v in self.__dict__.items() if k != "rows"})


def probe_runs(shape: Shape, omega: float, probe: ProbeConfig, slot: int, inputs: dict) -> list:
    """The campaign runs of one probe: one per seed, ids from the search's ``slot``, ω and the seed's index.

    Each run's inputs are ``inputs``, ω, the flight's index and the reference's deviation.
    """
    from ..campaign.sampling import Run

    deviation = reference_deviation(shape, omega, probe)
    base = slot * _ID_SHAPE + int(round(omega * 1000)) * _ID_OMEGA
    return [Run(base + k, s.seed, {**inputs, "omega_rad_s": omega, "flight": k, "reference_deviation_m": deviation},
                s) for k, s in enumerate(probe_scenarios(shape, omega, probe))]


def _runs_of(config: EnvelopeConfig, shape_index: int, omega: float) -> list:
    shape = config.shapes[shape_index]
    return probe_runs(shape, omega, config.probe, shape_index, {"shape": shape.name})


def predictions(config: EnvelopeConfig) -> dict[str, dict[str, float | None]]:
    """Per shape: the feasibility check's largest ω and the physical ceilings (pure, a few seconds)."""
    from firmware_py.interface.scenario import Scenario

    airframe = Scenario(airframe=dict(config.probe.airframe)).design_airframe()
    out = {}
    for shape in config.shapes:
        out[shape.name] = {
            "checker_max_omega_rad_s": checker_max_omega(shape, airframe, config.probe),
            "thrust_ceiling_rad_s": thrust_ceiling(shape, airframe.gravity_m_s2),
            "travel_ceiling_rad_s": travel_ceiling(shape, airframe, config.probe),
        }
    return out


def run_envelope(config: EnvelopeConfig, client=None, *, out_dir: str | Path | None = None,
                 workers: int | None = None, scheduler: str | None = None, progress: bool = False,
                 say: Callable[[str], None] = lambda text: None) -> dict[str, Any]:
    """Search the envelope of every shape; write the folder if ``out_dir``; return ``envelope.json``'s content.

    Raises
    ------
    gcs.campaign.CampaignError, gcs.campaign.SpecChanged, gcs.campaign.store.StoreError
        From the campaign engine (a folder holding another study is refused with what changed).
    """
    from ..campaign.engine import cluster

    if client is None:
        with cluster(workers, scheduler, say) as own:
            return run_envelope(config, own, out_dir=out_dir, progress=progress, say=say)
    started_wall, started_cpu = time.monotonic(), time.process_time()
    out = Path(out_dir) if out_dir is not None else None
    searches = {k: config.bisection() for k in range(len(config.shapes))}
    identity = {"study": "envelope", **config.canonical()}

    def fly(runs):
        return fly_rows(runs, client, out, identity, config.probe.criteria, progress, say)

    probes, flown = search(searches, lambda k, x: _runs_of(config, k, x), fly,
                           lambda k: config.shapes[k].name, say, max_rms_m=config.probe.max_rms_m)
    say("feasibility check and physical ceilings ...")
    pred = predictions(config)
    from firmware_py.interface.scenario import Scenario

    doc = {
        "config": config.canonical(),
        "travel_m": Scenario(airframe=dict(config.probe.airframe)).design_airframe().mass_travel_m,
        "shapes": [shape_envelope_json(config.shapes[k], searches[k], probes[k], pred[config.shapes[k].name])
                   for k in searches],
        "execution": {"rounds": flown["rounds"], "flights": flown["runs"], "flight_cpu_s": flown["cpu_s"],
                      "wall_s": time.monotonic() - started_wall, "client_cpu_s": time.process_time() - started_cpu},
    }
    if out is not None:
        _write(out, doc, probes)
    return doc


def search(searches: dict, runs_for: Callable, fly: Callable, name_of: Callable, say: Callable = lambda t: None,
           extra: Sequence = (), max_rms_m: float | None = None) -> tuple[dict, dict]:
    """Advance every search together: each round flies the next probe of each unfinished one in one call.

    Parameters
    ----------
    searches : dict
        Key to :class:`Bisection`.
    runs_for : callable
        ``runs_for(key, omega)``: the runs (:class:`gcs.campaign.Run`) of one probe; their run
        ids must lie in ``[key_index * 10^7, (key_index + 1) * 10^7)`` with the key's position
        in ``searches`` as ``key_index``, and their inputs hold ``omega_rad_s``.
    fly : callable
        ``fly(runs)``: their result rows.
    name_of : callable
        ``name_of(key)``: the search's name (the probes' and the messages').
    extra : sequence of Run
        Flown with the first round (the design study's other flights); their rows are
        returned under the key ``"extra"`` of the second result.
    max_rms_m : float, optional
        The RMS bound on the error against the nominal curve (:func:`probe_verdict`).

    Returns
    -------
    probes : dict
        Key to its :class:`ProbeResult` s in probe order.
    flown : dict
        ``rounds``, ``flights``, ``cpu_s`` and ``extra`` (the extra runs' rows).
    """
    keys = list(searches)
    probes: dict = {k: [] for k in keys}
    flown: dict = {"runs": 0, "cpu_s": 0.0, "rounds": 0, "extra": []}
    extra = list(extra)
    while True:
        todo = {k: searches[k].next() for k in keys}
        todo = {k: x for k, x in todo.items() if x is not None}
        if not todo and not extra:
            break
        runs = [r for k, x in todo.items() for r in runs_for(k, x)]
        rows = fly(runs + extra)
        flown["rounds"] += 1
        if extra:
            ids = {r.run_id for r in extra}
            flown["extra"] = [r for r in rows if r["run_id"] in ids]
            extra = []
        for k, x in todo.items():
            lo = _ID_SHAPE * keys.index(k)
            mine = [r for r in rows if lo <= r["run_id"] < lo + _ID_SHAPE and r.get("omega_rad_s") == x]
            result = ProbeResult.of(name_of(k), x, mine, max_rms_m)
            searches[k].record(x, result.passed)
            probes[k].append(result)
            flown["cpu_s"] += result.cpu_s
            flown["runs"] += len(mine)
            say(f"{name_of(k)}: omega {x:.2f} rad/s {'passes' if result.passed else 'fails'} (worst RMS "
                f"{result.rms_m * 100:.1f} cm, mass peak {result.mass_peak_m * 100:.1f} cm, {result.outcomes}"
                + (f"; {result.failed_criteria}" if result.failed_criteria else "") + ")")
    return probes, flown


def fly_rows(runs, client, out: Path | None, identity: dict, criteria: dict, progress: bool, say) -> list[dict]:
    """Fly runs on the campaign engine, journaled in ``out/runs`` (resumable); their rows as dicts."""
    from ..campaign.engine import fly_runs

    if not runs:
        return []
    frame = fly_runs(runs, client, out_dir=None if out is None else out / "runs", criteria=criteria,
                     progress=progress, label="study", identity=identity,
                     expected_vehicle_s=0.6 * max(r.scenario.timeouts.vehicle_s for r in runs), say=say)
    return frame.to_dict("records")


def shape_envelope_json(shape: Shape, search: Bisection, probes: Sequence[ProbeResult],
                        prediction: dict[str, float | None]) -> dict[str, Any]:
    """One shape's entry of ``envelope.json``."""
    from ..campaign.store import json_safe

    best = search.answer
    checker = prediction.get("checker_max_omega_rad_s")
    agreement = None
    if best is not None and checker is not None:
        agreement = {"checker_minus_flown_rad_s": checker - best, "checker_over_flown": checker / best,
                     "conservative": checker <= best + search.tolerance}
    return json_safe({
        "shape": shape.name, "plane": shape.plane, "amplitude_m": shape.amplitude_m,
        "max_omega_rad_s": best, "first_failure_rad_s": search.hi,
        "tolerance_rad_s": search.tolerance, "bracket_complete": search.done,
        **prediction, "checker_agreement": agreement,
        "probes": [p.as_dict() for p in sorted(probes, key=lambda p: p.omega_rad_s)],
    })


def _write(out: Path, doc: dict, probes: dict[int, list[ProbeResult]]) -> None:
    import pandas as pd

    out.mkdir(parents=True, exist_ok=True)
    (out / "envelope.json").write_text(json.dumps(doc, indent=1, allow_nan=False) + "\n", encoding="utf-8")
    points = [p.as_dict() for k in sorted(probes) for p in sorted(probes[k], key=lambda p: p.omega_rad_s)]
    pd.DataFrame(points).to_csv(out / "probes.csv", index=False)
    rows = [{k: v for k, v in r.items() if k != "scenario"} for k in sorted(probes) for p in probes[k] for r in p.rows]
    table = pd.DataFrame(rows)
    table.to_csv(out / "runs.csv", index=False)
    full = pd.DataFrame([r for k in sorted(probes) for p in probes[k] for r in p.rows])
    if not full.empty:
        full.to_parquet(out / "runs.parquet", index=False)
    plot_envelope(doc, out / "plots" / "envelope.png")


def plot_envelope(doc: dict, path: Path) -> Path:
    """Error against ω per shape, with the mass peak and saturation shares, the prediction and ceilings."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    shapes = doc["shapes"]
    cols = 3
    rows = math.ceil(len(shapes) / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(5.2 * cols, 3.8 * rows), squeeze=False)
    bound = doc["config"]["probe"]["max_rms_m"]
    for ax, entry in zip(axes.flat, shapes):
        pts = entry["probes"]
        w = np.array([p["omega_rad_s"] for p in pts], dtype=float)
        rms = np.array([np.nan if p["rms_m"] is None else p["rms_m"] for p in pts], dtype=float)
        ok = np.array([p["passed"] for p in pts], dtype=bool)
        ax.semilogy(w, np.clip(rms, 1e-3, None) * 100, "-", color="0.6", lw=1)
        ax.semilogy(w[ok], np.clip(rms[ok], 1e-3, None) * 100, "o", color="tab:green", label="passes")
        ax.semilogy(w[~ok], np.clip(np.nan_to_num(rms[~ok], nan=10.0), 1e-3, None) * 100, "x", color="tab:red",
                    label="fails")
        ax.axhline(bound * 100, color="k", ls=":", lw=1)
        for key, style, label in (("max_omega_rad_s", "tab:green", "envelope"),
                                  ("checker_max_omega_rad_s", "tab:blue", "feasibility check"),
                                  ("travel_ceiling_rad_s", "tab:orange", "travel ceiling"),
                                  ("thrust_ceiling_rad_s", "tab:purple", "thrust ceiling")):
            if entry.get(key) is not None:
                ax.axvline(entry[key], color=style, ls="--", lw=1, label=label)
        ax.set_xlabel("omega (rad/s)")
        ax.set_ylabel("worst RMS error (cm)")
        ax.set_title(f"{entry['shape']}: max {entry['max_omega_rad_s']:.2f} rad/s" if entry["max_omega_rad_s"]
                     else entry["shape"])
        twin = ax.twinx()
        travel = doc.get("travel_m") or 0.2
        twin.plot(w, [np.nan if p["mass_peak_m"] is None else p["mass_peak_m"] / travel * 100 for p in pts], "s",
                  ms=3, color="tab:orange", alpha=0.6, label="mass peak (% travel)")
        twin.plot(w, [np.nan if p["saturation_share"] is None else p["saturation_share"] * 100 for p in pts], "^",
                  ms=3, color="tab:purple", alpha=0.6, label="rotor saturation (% window)")
        twin.set_ylim(0, 110)
        twin.set_ylabel("% (mass peak of travel; saturation of window)", fontsize=7)
    for ax in list(axes.flat)[len(shapes):]:
        ax.axis("off")
    handles, labels = axes.flat[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=6, fontsize=8)
    fig.tight_layout(rect=(0, 0.05, 1, 1))
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
