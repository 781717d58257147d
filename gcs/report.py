"""Run summaries: summary.json, the condition x controller comparison and Markdown reports.

:func:`write_summary` takes the runs of an experiment (:class:`RunResult` objects or plain
mappings with the keys of :data:`SUMMARY_RUN_KEYS`) and writes into the output folder:

- ``summary.json``: ``{"runs": [{"setting", "condition", "controller", "rmse_m", "max_error_m",
  "mass_peak_m", "sim_s", "wall_s", "sag_m", "ground_contact_s", "stop_share",
  "gear_min_height_m", "flipped", "failure", ...more keys}, ...], ...more keys}`` (issues 6, 13);
- ``comparison.md`` and ``comparison.csv``: one row per setting and condition, per
  controller the RMS error, maximum error and peak mass displacement, and the ratios paper / lqr;
- ``report.md``: the comparison, the settings side by side (:func:`settings_markdown`), the
  overlay plots and links to the per-run reports;
- a ``report.md`` per run (in the run's folder) with its metrics, failure reason and plots.

Non-finite numbers (a run that ended early) are written as ``null``; :func:`validate_summary`
rejects them, as the issue's form asks for floats.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import logging
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Mapping

from firmware_py.interface.conditions import CONDITIONS as _TABLE1

from .events import FlightEvents
from .metrics import FlightMetrics

__all__ = [
    "CONDITION_NAMES",
    "CONTROLLER_NAMES",
    "SETTING_NAMES",
    "SUMMARY_RUN_KEYS",
    "RunResult",
    "comparison_rows",
    "settings_markdown",
    "validate_summary",
    "write_run_report",
    "write_summary",
]

log = logging.getLogger(__name__)

CONDITION_NAMES: tuple[str, ...] = ("nominal", "cond1", "cond2", "cond3", "cond4")
CONTROLLER_NAMES: tuple[str, ...] = ("lqr", "paper")
#: The settings of the paper's experiment (:mod:`gcs.settings`); ``realistic`` is also that of ``mmc-gcs fly``.
SETTING_NAMES: tuple[str, ...] = ("authors", "realistic")
#: Required keys of a summary.json run and their JSON types.
SUMMARY_RUN_KEYS: dict[str, type] = {
    "setting": str,
    "condition": str,
    "controller": str,
    "rmse_m": float,
    "max_error_m": float,
    "mass_peak_m": float,
    "sim_s": float,
    "wall_s": float,
    "sag_m": float,
    "ground_contact_s": float,
    "stop_share": float,
    "gear_min_height_m": float,
    "flipped": bool,
    "failure": str,
}
_COMPARED = (("rmse_m", "RMS error"), ("max_error_m", "max error"), ("mass_peak_m", "mass peak"))
_FIG_TITLES = {
    "fig5_states": "Fig. 5: states against the reference",
    "fig6_trajectory": "Fig. 6: trajectory and desired trajectory",
    "fig7_mass": "Fig. 7: displacement of the moving masses",
    "fig8_trajectories": "Fig. 8: trajectories under the conditions",
    "fig9_mass": "Fig. 9: mass displacement under the conditions",
    "animation": "Animation of the measured window",
}


@dataclass
class RunResult:
    """One flown run.

    Attributes
    ----------
    condition : str
        One of :data:`CONDITION_NAMES`.
    controller : str
        One of :data:`CONTROLLER_NAMES`.
    metrics : FlightMetrics
    wall_s : float
        Wall-clock duration of the run.
    directory : path-like, optional
        The run's folder; its report goes there (else ``report-<condition>-<controller>.md``
        in the summary folder).
    files : mapping of str to path-like
        What the run wrote, by kind (``tlog``, ``csv``, ``fig5_states``, ...).
    label : str, optional
        Legend name (default ``"<condition> / <controller>"``).
    status : str
        ``"ok"``, or a short reason the run ended early.
    setting : str
        One of :data:`SETTING_NAMES`.
    events : FlightEvents, optional
        Mechanism metrics over the manoeuvre (:func:`gcs.events.flight_events`).
    failure : str
        Why the run failed, ``""`` if it did not (:func:`gcs.events.failure_reason`).
    extra : mapping
        More keys for summary.json (e.g. the start state of the ``authors`` setting).
    """

    condition: str
    controller: str
    metrics: FlightMetrics
    wall_s: float
    directory: str | Path | None = None
    files: Mapping[str, str | Path] = field(default_factory=dict)
    label: str | None = None
    status: str = "ok"
    setting: str = "realistic"
    events: FlightEvents | None = None
    failure: str = ""
    extra: Mapping[str, Any] = field(default_factory=dict)

    def entry(self) -> dict[str, Any]:
        """The run as a flat mapping (the summary.json keys plus ``metrics`` and the rest)."""
        m = self.metrics
        ev = self.events
        return {
            "setting": self.setting,
            "condition": self.condition,
            "controller": self.controller,
            "rmse_m": m.pos_rms_m,
            "max_error_m": m.pos_max_m,
            "mass_peak_m": m.mass_peak_m,
            "sim_s": m.sim_s,
            "wall_s": self.wall_s,
            "sag_m": m.sag_m,
            "ground_contact_s": ev.ground_contact_s if ev is not None else math.nan,
            "stop_share": ev.stop_share if ev is not None else math.nan,
            "gear_min_height_m": ev.gear_min_height_m if ev is not None else math.nan,
            "flipped": bool(ev.flipped) if ev is not None else False,
            "failure": self.failure,
            "label": self.label or f"{self.condition} / {self.controller}",
            "status": self.status,
            "metrics": m.to_dict(),
            "events": ev.to_dict() if ev is not None else None,
            **dict(self.extra),
            "files": dict(self.files),
            "directory": self.directory,
        }


def _entry(run: RunResult | Mapping[str, Any]) -> dict[str, Any]:
    entry = run.entry() if isinstance(run, RunResult) else dict(run)
    missing = [k for k in SUMMARY_RUN_KEYS if k not in entry]
    if missing:
        raise ValueError(f"run {entry.get('condition')!r}/{entry.get('controller')!r} lacks {', '.join(missing)}")
    if entry["setting"] not in SETTING_NAMES:
        raise ValueError(f"unknown setting {entry['setting']!r}; expected one of {', '.join(SETTING_NAMES)}")
    if entry["condition"] not in CONDITION_NAMES:
        raise ValueError(f"unknown condition {entry['condition']!r}; expected one of {', '.join(CONDITION_NAMES)}")
    if entry["controller"] not in CONTROLLER_NAMES:
        raise ValueError(f"unknown controller {entry['controller']!r}; expected one of {', '.join(CONTROLLER_NAMES)}")
    for key, kind in SUMMARY_RUN_KEYS.items():
        if kind is float:
            value = entry[key]
            if value is None or (isinstance(value, (int, float)) and not isinstance(value, bool)):
                entry[key] = math.nan if value is None else float(value)
            else:
                raise ValueError(f"{key} of {entry['condition']}/{entry['controller']} is not a number: {value!r}")
        elif not isinstance(entry[key], kind):
            raise ValueError(f"{key} of {entry['condition']}/{entry['controller']} is not a {kind.__name__}: "
                             f"{entry[key]!r}")
    if isinstance(entry.get("metrics"), FlightMetrics):
        entry["metrics"] = entry["metrics"].to_dict()
    entry["files"] = {str(k): Path(v) for k, v in (entry.get("files") or {}).items()}
    if entry.get("directory") is not None:
        entry["directory"] = Path(entry["directory"])
    entry.setdefault("label", f"{entry['condition']} / {entry['controller']}")
    entry.setdefault("status", "ok")
    return entry


def _json_safe(value: Any, base: Path) -> Any:
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, Path):
        return _rel(value, base)
    if isinstance(value, Mapping):
        return {str(k): _json_safe(v, base) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_safe(v, base) for v in value]
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return _json_safe(dataclasses.asdict(value), base)
    return value


def _rel(path: str | Path, base: Path) -> str:
    """``path`` relative to ``base`` with forward slashes (for links and JSON)."""
    return Path(os.path.relpath(Path(path).resolve(), base.resolve())).as_posix()


def _order(entries: Iterable[dict[str, Any]]) -> list[dict[str, Any]]:
    return sorted(entries, key=lambda e: (SETTING_NAMES.index(e["setting"]), CONDITION_NAMES.index(e["condition"]),
                                          CONTROLLER_NAMES.index(e["controller"])))


def _ratio(num: float, den: float) -> float:
    return num / den if math.isfinite(num) and math.isfinite(den) and den > 0.0 else math.nan


def comparison_rows(runs: Iterable[RunResult | Mapping[str, Any]]) -> list[dict[str, Any]]:
    """One row per setting and condition present: ``<metric>_<controller>`` and ``<metric>_ratio_paper_lqr``.

    Raises
    ------
    ValueError
        For an invalid run or two runs of the same setting, condition and controller.
    """
    cells: dict[tuple[str, str, str], dict[str, Any]] = {}
    for entry in map(_entry, runs):
        key = (entry["setting"], entry["condition"], entry["controller"])
        if key in cells:
            raise ValueError(f"two runs of condition {key[1]} with controller {key[2]} in setting {key[0]}")
        cells[key] = entry
    rows = []
    for setting in SETTING_NAMES:
        for condition in CONDITION_NAMES:
            if not any(s == setting and c == condition for s, c, _ in cells):
                continue
            row: dict[str, Any] = {"setting": setting, "condition": condition}
            for metric, _ in _COMPARED:
                for controller in CONTROLLER_NAMES:
                    row[f"{metric}_{controller}"] = cells.get((setting, condition, controller), {}).get(metric,
                                                                                                       math.nan)
                row[f"{metric}_ratio_paper_lqr"] = _ratio(row[f"{metric}_paper"], row[f"{metric}_lqr"])
            rows.append(row)
    return rows


def _fmt(value: Any, digits: int = 4) -> str:
    if isinstance(value, float):
        return f"{value:.{digits}g}" if math.isfinite(value) else "–"
    return str(value)


def _markdown_table(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join(["---"] * len(header)) + "|"]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines) + "\n"


def _condition_text(condition: str) -> str:
    return "nominal plant" if condition == "nominal" else f"{_TABLE1[condition][0]} (Table 1 {condition})"


def _comparison_markdown(rows: list[dict[str, Any]]) -> str:
    header = ["setting", "condition"]
    for _, title in _COMPARED:
        header += [f"{title} lqr (m)", f"{title} paper (m)", "paper / lqr"]
    body = []
    for row in rows:
        cells = [row["setting"], row["condition"]]
        for metric, _ in _COMPARED:
            cells += [_fmt(row[f"{metric}_lqr"]), _fmt(row[f"{metric}_paper"]), _fmt(row[f"{metric}_ratio_paper_lqr"], 3)]
        body.append(cells)
    return _markdown_table(header, body)


def _write_text(path: Path, text: str) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text, encoding="utf-8")
    log.debug("wrote %s", path)
    return path


def _images(files: Mapping[str, Any], base: Path) -> list[str]:
    lines = []
    for kind, path in files.items():
        if str(path).lower().endswith((".png", ".gif")):
            title = _FIG_TITLES.get(kind, kind)
            lines += [f"### {title}", "", f"![{title}]({_rel(path, base)})", ""]
    return lines


_RUN_METRICS = (
    ("pos_rms_m", "position RMS error", "m"),
    ("pos_max_m", "position maximum error", "m"),
    ("pos_rms_north_m", "RMS error north", "m"),
    ("pos_rms_east_m", "RMS error east", "m"),
    ("pos_rms_down_m", "RMS error down", "m"),
    ("sag_m", "altitude sag (mean vertical error, below the reference > 0)", "m"),
    ("mass_peak_m", "peak mass displacement", "m"),
    ("stop_share", "share of time on the stops", "fraction"),
    ("rotor_saturation_share", "rotor saturation share", "fraction"),
    ("energy_j", "rotor shaft energy (proxy)", "J"),
    ("est_pos_rms_m", "estimator position RMS error", "m"),
    ("est_att_max_rad", "estimator maximum attitude error", "rad"),
    ("window_s", "evaluated window", "s"),
    ("sim_s", "simulated time", "s"),
)


_RUN_EVENTS = (
    ("ground_contact_s", "time in ground contact during the manoeuvre", "s"),
    ("gear_min_height_m", "lowest gear height above the ground", "m"),
    ("stop_share", "share of the manoeuvre with a mass on its stop", "fraction"),
    ("flipped", "flipped (|roll| or |pitch| > 90 deg)", ""),
    ("start_speed_m_s", "speed at t = 0 (the paper's start at rest)", "m/s"),
    ("start_offset_m", "offset from the origin at t = 0", "m"),
)


def write_run_report(path: str | Path, run: RunResult | Mapping[str, Any]) -> Path:
    """A short Markdown report of one run (metrics table, linked plots and files)."""
    entry = _entry(run)
    path = Path(path)
    base = path.parent
    metrics = entry.get("metrics") or {}
    lines = [
        f"# {entry['label']}",
        "",
        f"Setting: `{entry['setting']}`. Condition: {_condition_text(entry['condition'])}. "
        f"Controller: `{entry['controller']}`. Status: {entry['status']}. Wall time {_fmt(entry['wall_s'], 3)} s.",
        "",
        f"Outcome: {'failed: ' + entry['failure'] if entry['failure'] else 'no ground strike, no flip'}.",
        "",
        "Errors are the ground truth against the reference over the measured window.",
        "",
    ]
    rows = [[title, _fmt(math.nan if metrics[key] is None else float(metrics[key])), unit]
            for key, title, unit in _RUN_METRICS if key in metrics]
    if not rows:
        rows = [[key, _fmt(entry[key]), ""] for key, kind in SUMMARY_RUN_KEYS.items() if kind is float]
    rows += [[title, _fmt(entry[key]) if not isinstance(entry.get(key), bool) else str(entry[key]).lower(), unit]
             for key, title, unit in _RUN_EVENTS if key in entry]
    lines += [_markdown_table(["metric", "value", "unit"], rows)]
    files = entry.get("files") or {}
    lines += _images(files, base)
    others = [(k, p) for k, p in files.items() if not str(p).lower().endswith((".png", ".gif"))]
    if others:
        lines += ["## Files", ""] + [f"- {k}: [{Path(p).name}]({_rel(p, base)})" for k, p in others] + [""]
    return _write_text(path, "\n".join(lines))


def _run_report_path(entry: Mapping[str, Any], out_dir: Path) -> Path:
    if entry.get("directory"):
        return Path(entry["directory"]) / "report.md"
    return out_dir / f"report-{entry['setting']}-{entry['condition']}-{entry['controller']}.md"


_SIDE_BY_SIDE = (("rmse_m", "RMS (m)"), ("max_error_m", "max (m)"), ("sag_m", "sag (m)"),
                 ("mass_peak_m", "mass peak (m)"), ("stop_share", "on stops"), ("gear_min_height_m", "gear min (m)"))


def settings_markdown(runs: Iterable[RunResult | Mapping[str, Any]],
                      extra_columns: Mapping[str, Mapping[tuple[str, str], str]] | None = None) -> str:
    """The table "authors' setting / realistic setting": one row per condition and controller.

    Per setting: RMS and maximum error, sag, mass peak, share on stops, lowest gear height
    and the failure reason (``ok`` if none); then a row per condition with paper / lqr.
    ``extra_columns`` adds columns (title -> {(condition, controller): text}).
    """
    entries = {(e["setting"], e["condition"], e["controller"]): e for e in map(_entry, runs)}
    settings = [s for s in SETTING_NAMES if any(k[0] == s for k in entries)]
    extra = dict(extra_columns or {})
    header = ["condition", "controller"]
    for setting in settings:
        label = "authors'" if setting == "authors" else setting
        header += [f"{label}: {title}" for _, title in _SIDE_BY_SIDE] + [f"{label}: outcome"]
    header += list(extra)
    body = []
    for condition in CONDITION_NAMES:
        for controller in CONTROLLER_NAMES:
            if not any((s, condition, controller) in entries for s in settings):
                continue
            cells = [condition, controller]
            for setting in settings:
                e = entries.get((setting, condition, controller))
                if e is None:
                    cells += ["–"] * (len(_SIDE_BY_SIDE) + 1)
                    continue
                cells += [_fmt(float(e[key]), 3) for key, _ in _SIDE_BY_SIDE]
                cells.append(e["failure"] or "ok")
            cells += [col.get((condition, controller), "–") for col in extra.values()]
            body.append(cells)
        ratio = [condition, "paper / lqr"]
        if not all((s, condition, c) in entries for s in settings for c in CONTROLLER_NAMES):
            continue
        for setting in settings:
            p, q = entries[(setting, condition, "paper")], entries[(setting, condition, "lqr")]
            ratio += [_fmt(_ratio(float(p["rmse_m"]), float(q["rmse_m"])), 3), _fmt(
                _ratio(float(p["max_error_m"]), float(q["max_error_m"])), 3)] + [""] * (len(_SIDE_BY_SIDE) - 1)
        ratio += [""] * len(extra)
        body.append(ratio)
    return _markdown_table(header, body)


def write_summary(
    out_dir: str | Path,
    runs: Iterable[RunResult | Mapping[str, Any]],
    *,
    overlays: Mapping[str, str | Path] | None = None,
    title: str = "Figure-8 tracking: this autopilot (lqr) against the paper's controller",
    extra_columns: Mapping[str, Mapping[tuple[str, str], str]] | None = None,
) -> dict[str, Path]:
    """Write summary.json, comparison.md/.csv, report.md and one report per run.

    Parameters
    ----------
    out_dir : path-like
        Output folder (created if missing).
    runs : iterable of RunResult or mapping
        The runs; mappings need the keys of :data:`SUMMARY_RUN_KEYS` and may carry
        ``files``, ``directory``, ``metrics``, ``label``, ``status`` and any other key.
    overlays : mapping of str to path-like, optional
        Overlay plots to show in report.md (e.g. from :func:`gcs.plots.plot_overlays`).
    title : str
        Heading of report.md.
    extra_columns : mapping, optional
        More columns of the settings table (see :func:`settings_markdown`).

    Returns
    -------
    dict
        Paths by kind: ``summary``, ``comparison_md``, ``comparison_csv``, ``report`` and
        ``run_reports`` (a list).

    Raises
    ------
    ValueError
        For a run without the required keys, with an unknown condition or controller, or
        a repeated condition and controller.
    OSError
        If a file cannot be written.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    entries = _order(_entry(r) for r in runs)
    rows = comparison_rows(entries)
    run_reports = []
    for entry in entries:
        if any(not math.isfinite(entry[k]) for k, kind in SUMMARY_RUN_KEYS.items() if kind is float):
            log.warning("run %s has missing metrics; written as null", entry["label"])
        run_reports.append(write_run_report(_run_report_path(entry, out), entry))
    doc_runs = []
    for entry, report in zip(entries, run_reports):
        doc = {k: entry[k] for k in SUMMARY_RUN_KEYS}
        doc.update({k: v for k, v in entry.items() if k not in SUMMARY_RUN_KEYS})
        doc["report"] = report
        doc_runs.append(_json_safe(doc, out))
    summary = {
        "runs": doc_runs,
        "comparison": _json_safe(rows, out),
        "overlays": _json_safe({k: Path(v) for k, v in (overlays or {}).items()}, out),
        "generated_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }
    paths = {"summary": _write_text(out / "summary.json", json.dumps(summary, indent=2, allow_nan=False) + "\n")}

    csv_path = out / "comparison.csv"
    with open(csv_path, "w", newline="", encoding="utf-8") as f:
        fieldnames = ["setting", "condition"] + [k for k in (rows[0] if rows else {}) if k not in ("setting",
                                                                                                  "condition")]
        writer = csv.DictWriter(f, fieldnames=fieldnames, lineterminator="\n")
        writer.writeheader()
        for row in rows:
            writer.writerow({k: (f"{v:.6g}" if isinstance(v, float) and math.isfinite(v) else "" if isinstance(v, float) else v)
                             for k, v in row.items()})
    paths["comparison_csv"] = csv_path
    table_md = _comparison_markdown(rows)
    paths["comparison_md"] = _write_text(out / "comparison.md", f"# Comparison\n\n{table_md}")

    lines = [f"# {title}", "", "Errors: ground truth against the reference over the measured window (m). "
             "`paper / lqr` is the paper's controller's value over this autopilot's.", "", table_md]
    if len({e["setting"] for e in entries}) > 1 or extra_columns:
        lines += ["## The authors' setting beside the realistic one", "",
                  "Sag: mean vertical error over the window (below the reference > 0). On stops: share of the "
                  "manoeuvre with a mass on its stop. Gear min: lowest foot above the ground during the manoeuvre. "
                  "Outcome: why a run failed (ground strike, flip, failsafe), in the order it happened; times from "
                  "the start of the figure-8.", "", settings_markdown(entries, extra_columns)]
    lines += ["## Conditions", ""] + [f"- `{c}`: {_condition_text(c)}" for c in CONDITION_NAMES if any(r["condition"] == c for r in rows)]
    lines += [""] + _images(overlays or {}, out)
    animated = [e for e in entries if (e.get("files") or {}).get("animation")]
    if animated:
        lines += ["## Animations", "", "The nominal runs' measured window, at twice real time: the frame with its "
                  "attitude, the four masses where they are, both rotors' thrust, the reference and the flown path.", ""]
        for entry in animated:
            title = f"{entry['setting']}: {entry['label']}"
            lines += [f"### {title}", "", f"![{title}]({_rel(entry['files']['animation'], out)})", ""]
    lines += ["## Runs", ""]
    for entry, report in zip(entries, run_reports):
        outcome = f"failed: {entry['failure']}" if entry["failure"] else entry["status"]
        lines.append(f"- [{entry['setting']}: {entry['label']}]({_rel(report, out)}): RMS {_fmt(entry['rmse_m'])} m, "
                     f"max {_fmt(entry['max_error_m'])} m, mass peak {_fmt(entry['mass_peak_m'])} m, "
                     f"{_fmt(entry['sim_s'], 4)} s simulated in {_fmt(entry['wall_s'], 3)} s ({outcome})")
    paths["report"] = _write_text(out / "report.md", "\n".join(lines) + "\n")
    paths["run_reports"] = run_reports
    log.info("wrote %s", paths["summary"])
    return paths


def validate_summary(doc: Mapping[str, Any]) -> None:
    """Check a loaded summary.json against the issue's form.

    Raises
    ------
    ValueError
        Listing every violation.
    """
    problems = []
    runs = doc.get("runs") if isinstance(doc, Mapping) else None
    if not isinstance(runs, list):
        raise ValueError("summary: 'runs' must be a list")
    for i, run in enumerate(runs):
        if not isinstance(run, Mapping):
            problems.append(f"runs[{i}] is not an object")
            continue
        for key, kind in SUMMARY_RUN_KEYS.items():
            value = run.get(key)
            if key not in run:
                problems.append(f"runs[{i}] lacks {key}")
            elif kind is float and (isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value)):
                problems.append(f"runs[{i}].{key} is not a finite number: {value!r}")
            elif kind is str and not isinstance(value, str):
                problems.append(f"runs[{i}].{key} is not a string: {value!r}")
            elif kind is bool and not isinstance(value, bool):
                problems.append(f"runs[{i}].{key} is not a boolean: {value!r}")
        if run.get("setting") not in SETTING_NAMES:
            problems.append(f"runs[{i}].setting {run.get('setting')!r} is not one of {SETTING_NAMES}")
        if run.get("condition") not in CONDITION_NAMES:
            problems.append(f"runs[{i}].condition {run.get('condition')!r} is not one of {CONDITION_NAMES}")
        if run.get("controller") not in CONTROLLER_NAMES:
            problems.append(f"runs[{i}].controller {run.get('controller')!r} is not one of {CONTROLLER_NAMES}")
    if problems:
        raise ValueError("summary does not match the form: " + "; ".join(problems))
