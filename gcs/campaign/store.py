"""A campaign's folder: the manifest, the journal of finished runs, and the tables rebuilt from it.

* ``campaign.json``: what the campaign is (the canonical spec, its digest); a campaign
  resumed on the same folder must match it (:class:`SpecChanged` lists what differs).
* ``runs.jsonl``: the journal, the source of truth: one JSON line per finished run (its row
  and its scenario), appended and flushed to disk (``fsync``) as each batch comes back. A
  killed campaign keeps every line written; a torn last line is ignored and its runs flown
  again.
* ``results.parquet`` and ``results.csv``: the rows in run order, rebuilt from the journal
  (replaced atomically) every few seconds while the campaign runs and at its end; the CSV
  leaves out the scenarios.
"""

from __future__ import annotations

import json
import logging
import math
import os
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

__all__ = ["ResultStore", "SpecChanged", "StoreError", "json_safe"]

log = logging.getLogger(__name__)

FORMAT = 1


class StoreError(OSError):
    """The campaign folder cannot be written or holds a foreign manifest."""


class SpecChanged(ValueError):
    """The folder holds a campaign with another spec; ``changes`` lists ``path: old -> new``."""

    def __init__(self, folder: Path, changes: Sequence[str]) -> None:
        lines = "\n  ".join(changes[:40]) + (f"\n  ... and {len(changes) - 40} more" if len(changes) > 40 else "")
        super().__init__(f"{folder} holds a campaign with another spec; rerun with its spec, or another --out "
                         f"(what changed, old -> new):\n  {lines}")
        self.changes = list(changes)


def json_safe(value: Any) -> Any:
    """NaN and infinities as None, numpy scalars as Python numbers, recursively."""
    if isinstance(value, dict):
        return {k: json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_safe(v) for v in value]
    if hasattr(value, "item") and not isinstance(value, (str, bytes)):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


class ResultStore:
    """The files of one campaign folder.

    Parameters
    ----------
    folder : path-like
        Created if missing.
    """

    def __init__(self, folder: str | Path) -> None:
        self.folder = Path(folder)
        self.manifest_path = self.folder / "campaign.json"
        self.journal_path = self.folder / "runs.jsonl"
        self.parquet_path = self.folder / "results.parquet"
        self.csv_path = self.folder / "results.csv"
        self._journal = None
        try:
            self.folder.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise StoreError(f"cannot create {self.folder}: {exc.strerror or exc}") from None

    # ------------------------------------------------------------------ opening
    def open(self, identity: Mapping[str, Any], diff=None) -> dict[int, dict]:
        """Start or resume: check the manifest against ``identity``, return the finished rows by run id.

        Parameters
        ----------
        identity : mapping
            What must match to resume (``{"spec": canonical spec}`` or the like).
        diff : callable, optional
            ``diff(old, new) -> list of str`` for :class:`SpecChanged`.

        Raises
        ------
        SpecChanged
            If the folder holds another campaign.
        StoreError
            If the folder cannot be written or its manifest is unreadable.
        """
        identity = json.loads(json.dumps(json_safe(dict(identity)), sort_keys=True))
        if self.manifest_path.exists():
            try:
                old = json.loads(self.manifest_path.read_text(encoding="utf-8"))
            except (OSError, ValueError) as exc:
                raise StoreError(f"{self.manifest_path} is unreadable ({exc}): move it away to start afresh") from None
            if old.get("format") != FORMAT or old.get("identity") != identity:
                changes = diff(old.get("identity"), identity) if diff is not None else ["the campaign's identity"]
                raise SpecChanged(self.folder, changes or ["the manifest's format"])
        else:
            self._atomic_write(self.manifest_path, json.dumps({"format": FORMAT, "identity": identity}, indent=1,
                                                              sort_keys=True) + "\n")
        rows = self.read_journal()
        try:
            self._cut_torn_tail()
            self._journal = open(self.journal_path, "a", encoding="utf-8")
        except OSError as exc:
            raise StoreError(f"cannot write {self.journal_path}: {exc.strerror or exc}") from None
        return rows

    def read_journal(self) -> dict[int, dict]:
        """The finished rows by run id (the first line of each; a torn or bad line is skipped)."""
        rows: dict[int, dict] = {}
        if not self.journal_path.exists():
            return rows
        with open(self.journal_path, encoding="utf-8", errors="replace") as f:
            for lineno, line in enumerate(f, start=1):
                try:
                    row = json.loads(line)
                    run_id = int(row["run_id"])
                except (ValueError, KeyError, TypeError):
                    log.warning("%s:%d is not a complete run line (a campaign killed while writing it?); that run "
                                "will be flown again", self.journal_path, lineno)
                    continue
                rows.setdefault(run_id, row)
        return rows

    def _cut_torn_tail(self) -> None:
        """Drop a last line without its newline (a write cut by a kill), so that new lines start clean."""
        if not self.journal_path.exists():
            return
        with open(self.journal_path, "rb+") as f:
            data = f.read()
            if data and not data.endswith(b"\n"):
                f.truncate(data.rfind(b"\n") + 1)

    # ------------------------------------------------------------------ writing
    def append(self, rows: Iterable[Mapping[str, Any]]) -> None:
        """Append finished runs to the journal and put them on disk."""
        if self._journal is None:
            raise StoreError("the store is not open")
        try:
            for row in rows:
                self._journal.write(json.dumps(json_safe(dict(row)), allow_nan=False) + "\n")
            self._journal.flush()
            os.fsync(self._journal.fileno())
        except OSError as exc:
            raise StoreError(f"cannot write {self.journal_path}: {exc.strerror or exc}") from None

    def write_tables(self, rows: Iterable[Mapping[str, Any]], columns: Sequence[str]) -> "object":
        """Rebuild ``results.parquet`` and ``results.csv`` from ``rows`` (in run order); returns the DataFrame."""
        from .table import results_frame

        frame = results_frame(rows, columns)
        try:
            tmp = self.parquet_path.with_suffix(".parquet.tmp")
            frame.to_parquet(tmp, engine="pyarrow", index=False)
            os.replace(tmp, self.parquet_path)
            tmp = self.csv_path.with_suffix(".csv.tmp")
            frame.drop(columns=[c for c in ("scenario",) if c in frame.columns]).to_csv(tmp, index=False)
            os.replace(tmp, self.csv_path)
        except OSError as exc:
            raise StoreError(f"cannot write the tables in {self.folder}: {exc.strerror or exc}") from None
        return frame

    def close(self) -> None:
        """Close the journal."""
        if self._journal is not None:
            self._journal.close()
            self._journal = None

    @staticmethod
    def _atomic_write(path: Path, text: str) -> None:
        tmp = path.with_name(path.name + ".tmp")
        try:
            tmp.write_text(text, encoding="utf-8")
            os.replace(tmp, path)
        except OSError as exc:
            raise StoreError(f"cannot write {path}: {exc.strerror or exc}") from None
