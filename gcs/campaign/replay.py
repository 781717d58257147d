"""``mmc-gcs replay DIR RUN_ID``: fly one run of a campaign again, as two programs, recorded.

The run's scenario comes from the campaign's journal. :func:`replay` starts ``mmc-sitl
--scenario FILE --record PREFIX`` (vehicle and autopilot as two processes, lockstep at full
speed, :class:`gcs.sitl_process.SitlProcess`), records the ground-station link into a .tlog
and a CSV table (:class:`gcs.recorder.Recorder`) while it flies, draws Figs. 5-7 from that
table, and analyses the record the two programs wrote with the campaign's own function
(:func:`gcs.campaign.analysis.analyse`). Both ends fly the scenario by vehicle time only, in
lockstep, so the record is bit for bit the campaign worker's and so is every metric:
:attr:`ReplayResult.differences` lists any that is not (the wall-clock limit is lifted for
the replay; the run's wall time differs, of course).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

from firmware_py.interface.flight_record import RecordError, load_record
from firmware_py.interface.scenario import Scenario, Timeouts

from .analysis import ROW_COLUMNS, analyse, item_span
from .store import ResultStore, json_safe

__all__ = ["ReplayError", "ReplayResult", "replay"]

log = logging.getLogger(__name__)

#: Columns that depend on the wall clock, not on the flight.
WALL_CLOCK_COLUMNS = ("wall_s", "cpu_s", "worker")
#: Telemetry the recording asks for (Hz of vehicle time), as ``mmc-gcs fly`` does.
RECORDING_RATES = {"POSITION_TARGET_LOCAL_NED": 50.0, "LOCAL_POSITION_NED": 50.0, "SYS_STATUS": 10.0}


class ReplayError(RuntimeError):
    """The run cannot be replayed (not in the journal, the SITL failed, no record)."""


@dataclass
class ReplayResult:
    """What the replay flew and whether it reproduced the campaign's row."""

    run_id: int
    folder: Path
    recorded: dict
    replayed: dict
    differences: list[str]
    files: dict = field(default_factory=dict)
    wall_s: float = math.nan

    @property
    def equal(self) -> bool:
        """Every metric and the outcome are the recorded ones."""
        return not self.differences


def _same(a: Any, b: Any) -> bool:
    if a is None:
        a = math.nan
    if b is None:
        b = math.nan
    if isinstance(a, (int, float)) and isinstance(b, (int, float)) and not isinstance(a, bool):
        return (math.isnan(a) and math.isnan(b)) or float(a) == float(b)
    return a == b


def compare(recorded: dict, replayed: dict, columns: Sequence[str] = ROW_COLUMNS) -> list[str]:
    """``column: recorded -> replayed`` for each column that differs."""
    return [f"{c}: {recorded.get(c)!r} -> {replayed.get(c)!r}" for c in columns
            if c not in WALL_CLOCK_COLUMNS and not _same(recorded.get(c), replayed.get(c))]


def _criteria(store: ResultStore) -> dict:
    try:
        identity = json.loads(store.manifest_path.read_text(encoding="utf-8"))["identity"]
    except (OSError, ValueError, KeyError) as exc:
        raise ReplayError(f"cannot read {store.manifest_path}: {exc}") from None
    return dict((identity.get("spec") or {}).get("criteria") or identity.get("criteria") or {})


def replay(campaign_dir: str | Path, run_id: int, out_dir: str | Path | None = None, *,
           sitl_command: Sequence[str] | None = None, connect_timeout_s: float = 60.0) -> ReplayResult:
    """Re-fly run ``run_id`` of the campaign in ``campaign_dir`` as two programs; compare its metrics.

    Parameters
    ----------
    campaign_dir : path-like
    run_id : int
    out_dir : path-like, optional
        Default ``campaign_dir/replay/run-<id>``: scenario.json, flight.tlog, flight.csv, the
        two record halves, sitl.log, Figs. 5-7 and replay.json.
    sitl_command : sequence of str, optional
        The launcher (default ``python -m sitl.sitl_main``).

    Raises
    ------
    ReplayError
        If the run is not in the journal, or the SITL or its record fails.
    """
    from ..plots import plot_run
    from ..recorder import Recorder, load_table
    from ..sitl_process import SitlProcess, free_instance

    started = time.monotonic()
    store = ResultStore(campaign_dir)
    rows = store.read_journal()
    if run_id not in rows:
        have = sorted(rows)
        raise ReplayError(f"run {run_id} is not in {store.journal_path} ({len(have)} finished runs"
                          + (f", {have[0]}..{have[-1]})" if have else ")"))
    recorded = rows[run_id]
    scenario = Scenario.from_json(recorded["scenario"])
    scenario = dataclasses.replace(scenario, timeouts=Timeouts(scenario.timeouts.vehicle_s, None))
    folder = Path(out_dir) if out_dir is not None else store.folder / "replay" / f"run-{run_id}"
    folder.mkdir(parents=True, exist_ok=True)
    path = scenario.save(folder / "scenario.json")
    prefix = folder / "record"
    sitl = SitlProcess(free_instance(), ["--scenario", str(path), "--record", str(prefix)],
                       log_path=folder / "sitl.log", speedup=0.0, duration_s=scenario.timeouts.vehicle_s,
                       command=sitl_command)
    recorder = Recorder(folder, rate_hz=50.0, system_id=sitl.system_id, name="flight")
    try:
        with sitl.connection(recorder) as conn:
            conn.connect(timeout_s=connect_timeout_s)
            for name, rate in RECORDING_RATES.items():
                conn.set_message_rate(name, rate)
            guard = time.monotonic() + max(120.0, 2.0 * scenario.timeouts.vehicle_s)
            while sitl.alive() is None:
                if time.monotonic() > guard:
                    raise ReplayError(f"the SITL did not end the run within its wall-clock guard; see {sitl.log_path}")
                time.sleep(0.05)
    except ReplayError:
        raise
    except Exception as exc:  # the ground-station side failed: the SITL's record may still be complete
        log.warning("replay recording: %s: %s", type(exc).__name__, exc)
    finally:
        status = sitl.stop()
        recorder.close()
    try:
        record = load_record(prefix)
    except RecordError as exc:
        raise ReplayError(f"the SITL (exit status {status}) left no usable record: {exc}; "
                          f"see {sitl.log_path}") from None
    replayed = analyse(scenario, record, _criteria(store))
    replayed.update(run_id=run_id, wall_s=record.wall_s)
    differences = compare(recorded, json_safe(replayed))
    files: dict[str, Any] = {"scenario": path, "tlog": recorder.tlog_path, "csv": recorder.csv_path,
                             "log": sitl.log_path}
    try:
        table = load_table(recorder.csv_path)
        t_range = item_span(scenario, record) or (record.columns["time_s"][0], record.columns["time_s"][-1])
        files.update(plot_run(table, folder, t_range=t_range, travel_limit_m=scenario.plant_airframe().mass_travel_m,
                              label=f"run {run_id} (replay)"))
    except Exception as exc:  # the comparison matters more than the pictures
        log.error("replay plots failed: %s", exc)
    result = ReplayResult(run_id, folder, recorded, replayed, differences, files, time.monotonic() - started)
    (folder / "replay.json").write_text(json.dumps(json_safe({
        "run_id": run_id, "equal": result.equal, "differences": differences,
        "recorded": {c: recorded.get(c) for c in ROW_COLUMNS}, "replayed": {c: replayed.get(c) for c in ROW_COLUMNS},
        "files": {k: str(v) for k, v in files.items()}, "wall_s": result.wall_s,
    }), indent=1, allow_nan=False) + "\n", encoding="utf-8")
    return result
