"""A campaign's written outputs: ``summary.json``, ``report.md`` and its plots (matplotlib, Agg, no display).

Plots (``plots/``): the histogram of the RMS and the largest tracking error over the
window; the RMS error against each sampled input (one scatter each, failed runs marked with
a red cross at the top of the axis, their error being partial or absent); the success rate
per Table 1 condition (when the condition is sampled) and per outcome.
"""

from __future__ import annotations

import json
import logging
import math
import re
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import pandas as pd

from ..plots import _figure, _save
from .store import json_safe

__all__ = ["write_outputs"]

log = logging.getLogger(__name__)


def _slug(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", name)


def _error_histogram(frame: pd.DataFrame, path: Path) -> Path:
    fig = _figure(8.0, 3.4, wspace=0.3, bottom=0.16)
    for k, (column, title) in enumerate((("rms_m", "RMS error over the window"), ("max_m", "largest error"))):
        ax = fig.add_subplot(1, 2, k + 1)
        v = frame[column].to_numpy(dtype=float)
        v = v[np.isfinite(v)] * 100.0
        if v.size:
            ax.hist(v, bins=min(40, max(5, int(np.sqrt(v.size)) * 2)), color="tab:blue", alpha=0.8)
        ax.set_xlabel(f"{title} (cm)")
        ax.set_ylabel("runs")
        ax.set_title(f"{title}: {v.size} runs", fontsize=9)
        ax.grid(alpha=0.3)
    return _save(fig, path)


def _scatter(frame: pd.DataFrame, name: str, path: Path, apply: str = "value") -> Path:
    fig = _figure(5.2, 3.6, bottom=0.15, left=0.14)
    ax = fig.add_subplot(1, 1, 1)
    ok = frame["success"].astype(bool).to_numpy()
    y = frame["rms_m"].to_numpy(dtype=float) * 100.0
    raw = frame[name]
    numeric = pd.api.types.is_numeric_dtype(raw)
    if numeric:
        x = raw.to_numpy(dtype=float)
    else:
        labels = sorted(map(str, raw.dropna().unique()))
        x = np.array([labels.index(str(v)) if v in labels or str(v) in labels else np.nan for v in raw], dtype=float)
        ax.set_xticks(range(len(labels)), labels, rotation=20, fontsize=8)
    finite = np.isfinite(y)
    top = float(np.nanmax(y[finite])) * 1.1 if finite.any() else 1.0
    ax.scatter(x[ok & finite], y[ok & finite], s=10, color="tab:blue", label="success")
    failed = ~ok
    if failed.any():
        ax.scatter(x[failed], np.where(np.isfinite(y[failed]), y[failed], top), s=22, marker="x", color="tab:red",
                   label=f"failed ({int(failed.sum())})")
    ax.set_xlabel(name if apply == "value" else f"{name} ({apply} of the nominal)")
    ax.set_ylabel("RMS error (cm)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    return _save(fig, path)


def _rates(frame: pd.DataFrame, path: Path) -> Path:
    has_condition = "conditions" in frame.columns
    fig = _figure(8.0 if has_condition else 4.5, 3.4, wspace=0.35, bottom=0.22)
    panels = [("outcome", "runs per outcome")]
    if has_condition:
        panels.insert(0, ("conditions", "success rate per condition"))
    for k, (column, title) in enumerate(panels):
        ax = fig.add_subplot(1, len(panels), k + 1)
        if column == "conditions":
            groups = frame.groupby(frame[column].astype(str))["success"].agg(["mean", "count"])
            ax.bar(groups.index, groups["mean"] * 100.0, color="tab:green")
            for i, (rate, count) in enumerate(zip(groups["mean"], groups["count"])):
                ax.text(i, rate * 100.0 + 1.0, f"n={count}", ha="center", fontsize=7)
            ax.set_ylim(0.0, 110.0)
            ax.set_ylabel("success (%)")
        else:
            counts = frame[column].value_counts()
            ax.bar(counts.index, counts.to_numpy(), color="tab:gray")
            ax.set_ylabel("runs")
        ax.set_title(title, fontsize=9)
        ax.tick_params(axis="x", labelrotation=20, labelsize=8)
        ax.grid(alpha=0.3, axis="y")
    return _save(fig, path)


def _fmt(value: Any, scale: float = 1.0, digits: int = 2, unit: str = "") -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "–"
    return f"{value * scale:.{digits}f}{unit}"


def _markdown(frame: pd.DataFrame, spec, summary: Mapping[str, Any], plots: Mapping[str, Path], folder: Path) -> str:
    s, ex = summary, summary["execution"]
    rate = s["success"]["rate"]
    low, high = s["success"]["ci95"]
    criteria = {k: v for k, v in (s["success"].get("criteria") or {}).items() if v is not None}
    lines = [
        f"# Campaign `{s['campaign']}`", "",
        f"{s['finished']} of {s['runs']} runs finished; spec digest `{(s['spec_digest'] or '')[:12]}`, "
        f"source `{getattr(spec, 'source', '')}`.", "",
        "## Result", "",
        f"- success: **{s['success']['count']} of {s['finished']}** ({_fmt(rate, 100, 1, ' %')}, 95 % Wilson "
        f"interval {_fmt(low, 100, 1)}–{_fmt(high, 100, 1)} %); a success is the outcome `ok`"
        + (" within " + ", ".join(f"`{k}` = {v:g}" for k, v in criteria.items()) if criteria else "") + ".",
        "- outcomes: " + ", ".join(f"{k} {v}" for k, v in s["outcomes"].items() if v) + ".",
        f"- RMS error over the window ({s['measured']} runs measured): p50 {_fmt(s['rms_m']['p50'], 100)} cm, "
        f"p95 {_fmt(s['rms_m']['p95'], 100)} cm, p99 {_fmt(s['rms_m']['p99'], 100)} cm, max "
        f"{_fmt(s['rms_m']['max'], 100)} cm; largest error p95 {_fmt(s['max_m']['p95'], 100)} cm, max "
        f"{_fmt(s['max_m']['max'], 100)} cm.",
        f"- run time: {_fmt(ex['wall_s'], 1, 1, ' s')} wall for {ex['runs_flown']} runs flown here "
        f"({ex['runs_resumed']} resumed) on {ex['workers']} workers, {_fmt(ex['runs_per_s'], 1, 2)} runs/s, "
        f"{ex['batch_size']} runs per task; share of the workers' time outside the runs "
        f"{_fmt(ex['overhead_share'], 100, 1, ' %')}.", "",
        "## Worst runs", "",
        "| run | seed | outcome | RMS (cm) | max (cm) | reason | replay |", "|---|---|---|---|---|---|---|",
    ]
    for w in s["worst"]:
        reason = (w["reason"] or "").replace("|", "/")[:90]
        lines.append(f"| {w['run_id']} | {w['seed']} | {w['outcome']} | {_fmt(w['rms_m'], 100)} | "
                     f"{_fmt(w['max_m'], 100)} | {reason} | `mmc-gcs replay {folder} {w['run_id']}` |")
    lines += ["", "## Plots", ""]
    for title, path in plots.items():
        lines.append(f"![{title}]({path.relative_to(folder).as_posix()})")
    lines += ["", "## Dispersions", ""]
    for d in getattr(spec, "dispersions", ()):
        lines.append(f"- `{d.name}`: {d.dist} {json.dumps(d.params)}, applied as {d.apply}"
                     + (f" to {', '.join(d.targets)}" if list(d.targets) != [d.name] else ""))
    lines += ["", "Files: `results.parquet` and `results.csv` (one row per run), `runs.jsonl` (the journal, with each "
              "run's scenario), `summary.json`, `campaign.json` (the spec). docs/campaigns.md explains every column.",
              ""]
    return "\n".join(lines)


def write_outputs(folder: Path, frame: pd.DataFrame, spec, summary: Mapping[str, Any]) -> dict[str, Path]:
    """Write ``summary.json``, the plots and ``report.md`` into ``folder``; returns their paths by name."""
    folder = Path(folder)
    files: dict[str, Path] = {}
    summary = dict(summary)
    summary["worst"] = [{**w, "replay": f"mmc-gcs replay {folder} {w['run_id']}"} for w in summary["worst"]]
    path = folder / "summary.json"
    path.write_text(json.dumps(json_safe(summary), indent=1, allow_nan=False) + "\n", encoding="utf-8")
    files["summary"] = path
    plots: dict[str, Path] = {}
    if len(frame):
        jobs = [("errors", lambda p: _error_histogram(frame, p), folder / "plots" / "errors.png"),
                ("outcomes", lambda p: _rates(frame, p), folder / "plots" / "rates.png")]
        for d in getattr(spec, "dispersions", ()):
            if d.name in frame.columns:
                jobs.append((f"RMS error against {d.name}", lambda p, n=d.name, a=d.apply: _scatter(frame, n, p, a),
                             folder / "plots" / f"rms-vs-{_slug(d.name)}.png"))
        for title, draw, target in jobs:
            try:
                plots[title] = draw(target)
            except Exception as exc:  # a plot must not lose the numbers
                log.error("plot %s failed: %s", target.name, exc)
    report = folder / "report.md"
    report.write_text(_markdown(frame, spec, summary, plots, folder), encoding="utf-8")
    files["report"] = report
    files.update({f"plot:{k}": v for k, v in plots.items()})
    return files
