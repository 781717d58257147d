"""A campaign's summary: success rate with its confidence interval, error percentiles, the worst runs.

:func:`summarise` is a function of the results table (and how the campaign ran); it is what
``summary.json`` holds:

* ``runs``, ``finished``, ``outcomes`` (count per outcome), ``success`` (count, rate and its
  95 % Wilson score interval);
* ``rms_m`` and ``max_m``: p50, p95, p99 and max over the runs that measured their window
  (``measured``: how many);
* ``worst``: the ten worst runs (failures first, then by RMS error), with seeds and the
  command that replays each;
* ``execution``: wall time, runs per second, workers, batch size, the share of the workers'
  time not spent in runs (scheduling, imports, start-up), and how fast the runs flew (vehicle
  seconds per wall-clock and per processor second in the workers).
"""

from __future__ import annotations

import math
from typing import Any, Mapping

import numpy as np
import pandas as pd

from .analysis import OUTCOMES

__all__ = ["summarise", "wilson_interval"]

_Z95 = 1.959963984540054


def wilson_interval(successes: int, n: int, z: float = _Z95) -> tuple[float, float]:
    """The Wilson score interval of a binomial proportion (95 % by default); (nan, nan) for n = 0."""
    if n <= 0:
        return math.nan, math.nan
    p = successes / n
    denominator = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / denominator
    half = z * math.sqrt(p * (1.0 - p) / n + z * z / (4 * n * n)) / denominator
    return max(0.0, centre - half), min(1.0, centre + half)


def _percentiles(values: pd.Series) -> dict[str, float | None]:
    v = values.to_numpy(dtype=float)
    v = v[np.isfinite(v)]
    if not v.size:
        return {"p50": None, "p95": None, "p99": None, "max": None}
    p50, p95, p99 = np.percentile(v, [50, 95, 99])
    return {"p50": float(p50), "p95": float(p95), "p99": float(p99), "max": float(v.max())}


def _number(value: Any) -> float | None:
    try:
        value = float(value)
    except (TypeError, ValueError):
        return None
    return value if math.isfinite(value) else None


def summarise(frame: pd.DataFrame, spec=None, execution: Mapping[str, Any] | None = None,
              folder: str = "DIR") -> dict[str, Any]:
    """The summary of a results table (see the module docstring); JSON-ready values."""
    execution = dict(execution or {})
    n = len(frame)
    success = int(frame["success"].sum()) if n else 0
    low, high = wilson_interval(success, n)
    outcomes = {k: int((frame["outcome"] == k).sum()) for k in OUTCOMES} if n else {k: 0 for k in OUTCOMES}
    order = frame.assign(_fail=~frame["success"].astype(bool), _rms=frame["rms_m"].fillna(np.inf)) if n else frame
    worst = order.sort_values(["_fail", "_rms", "run_id"], ascending=[False, False, True]).head(10) if n else order
    worst_rows = [{
        "run_id": int(r.run_id), "seed": int(r.seed), "outcome": r.outcome, "reason": r.reason,
        "success": bool(r.success), "rms_m": _number(r.rms_m), "max_m": _number(r.max_m),
        "replay": f"mmc-gcs replay {folder} {int(r.run_id)}",
    } for r in worst.itertuples()]
    wall = _number(execution.get("wall_s"))
    workers = int(execution.get("workers") or 0)
    run_wall = float(frame["wall_s"].sum()) if n and "wall_s" in frame else math.nan
    flown = int(execution.get("runs_flown") or 0)
    flown_wall = float(execution.get("run_wall_s") or math.nan)
    measured = frame["rms_m"].notna() if n else pd.Series([], dtype=bool)
    out = {
        "campaign": getattr(spec, "name", None),
        "spec_digest": spec.digest() if spec is not None else None,
        "runs": int(getattr(spec, "runs", n) or n),
        "finished": n,
        "outcomes": outcomes,
        "success": {"count": success, "rate": success / n if n else None, "ci95": [_number(low), _number(high)],
                    "criteria": dict(spec.criteria.__dict__) if spec is not None else None},
        "measured": int(measured.sum()),
        "rms_m": _percentiles(frame["rms_m"]) if n else _percentiles(pd.Series([], dtype=float)),
        "max_m": _percentiles(frame["max_m"]) if n else _percentiles(pd.Series([], dtype=float)),
        "worst": worst_rows,
        "execution": {
            "wall_s": wall,
            "runs_flown": flown,
            "runs_resumed": int(execution.get("runs_resumed") or 0),
            "runs_per_s": flown / wall if wall and flown else None,
            "workers": workers,
            "batch_size": execution.get("batch_size"),
            "tasks": execution.get("tasks"),
            "mean_run_wall_s": _number(run_wall / n) if n else None,
            "vehicle_s_per_wall_s": _number(execution.get("run_vehicle_s", 0.0) / flown_wall) if flown else None,
            "vehicle_s_per_cpu_s": (_number(execution.get("run_vehicle_s", 0.0) / execution["run_cpu_s"])
                                    if flown and execution.get("run_cpu_s") else None),
            "overhead_share": (_number(1.0 - flown_wall / (wall * workers))
                               if wall and workers and flown and math.isfinite(flown_wall) else None),
            "scheduler": execution.get("scheduler"),
            "dashboard": execution.get("dashboard"),
        },
    }
    return out
