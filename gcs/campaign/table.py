"""The results table: one row per run, as a pandas DataFrame.

Columns, in order: ``run_id``, ``seed``, the sampled inputs (named as their dispersions),
the outcome and metrics of :data:`gcs.campaign.analysis.ROW_COLUMNS`, ``wall_s`` and ``cpu_s``
(the run's wall-clock and processor time in its worker: build, flight and analysis; on a busy
machine the second is the one to compare), ``worker`` (host:pid) and ``scenario`` (the run's
scenario as JSON, for replay).
"""

from __future__ import annotations

from typing import Any, Iterable, Mapping, Sequence

import pandas as pd

from .analysis import ROW_COLUMNS

__all__ = ["TAIL_COLUMNS", "results_frame", "table_columns"]

#: The columns after the metrics.
TAIL_COLUMNS = ("wall_s", "cpu_s", "worker", "scenario")


def table_columns(inputs: Sequence[str]) -> list[str]:
    """The table's columns for a campaign whose runs sample ``inputs``."""
    return ["run_id", "seed", *inputs, *ROW_COLUMNS, *TAIL_COLUMNS]


def results_frame(rows: Iterable[Mapping[str, Any]], columns: Sequence[str]) -> pd.DataFrame:
    """The rows (any order, one per run id) as a DataFrame in run order, with ``columns`` first."""
    rows = sorted(rows, key=lambda r: int(r["run_id"]))
    frame = pd.DataFrame.from_records(rows)
    extra = [c for c in frame.columns if c not in columns]
    frame = frame.reindex(columns=[*columns, *extra])
    for name in frame.columns:
        if frame[name].dtype == object and name not in ("outcome", "reason", "criteria", "failsafes", "ended_by",
                                                        "worker", "scenario"):
            converted = pd.to_numeric(frame[name], errors="coerce")
            if converted.notna().sum() == frame[name].notna().sum():
                frame[name] = converted
    if len(frame):
        frame["run_id"] = frame["run_id"].astype("int64")
        frame["success"] = frame["success"].astype(bool)
    return frame.reset_index(drop=True)
