"""What a campaign runs inside a Dask worker: batches of runs, each flown and analysed there.

The simulator is named, not imported, here: ``simulator`` is a module path
(``"sitl.scenario"``, the default) resolved in the worker with :mod:`importlib` and kept for
the worker's life, as ``mmc-gcs paper`` starts ``python -m sitl.sitl_main`` by name. It must
offer ``fly(scenario) -> FlightRecord`` and ``check(scenario)`` (raising
:class:`~firmware_py.interface.scenario.ScenarioError`). So the ground station never imports
the plant, and a worker imports the simulator once and flies many runs.

Each run's record is analysed where it was flown (:func:`gcs.campaign.analysis.analyse`) and
dropped: a batch returns one small row per run, never the per-frame records. A collection after
each run frees the reference cycles a flight leaves (the autopilot and its parameter callbacks,
the flight software and its services) at once: left to the collector's thresholds they pile up
for hundreds of runs and the worker's memory grows (measured: 160 MB flat with it, +30 MB per
120 runs without).
"""

from __future__ import annotations

import gc
import importlib
import logging
import os
import socket
import time
from types import ModuleType
from typing import Any, Mapping, Sequence

from firmware_py.interface.scenario import Scenario, ScenarioError

from .analysis import analyse, failed_row

__all__ = ["check_batch", "fly_batch", "resident_mb", "simulator", "warm_up"]

log = logging.getLogger(__name__)

_LOADED: dict[str, ModuleType] = {}
#: Loggers of the flight code, kept to errors in a worker: without a handler there, Python prints
#: each warning bare on the worker's stderr (every failsafe of every run on the user's terminal).
_QUIET = ("firmware_py", "sitl")


def simulator(name: str) -> ModuleType:
    """The simulator module ``name``, imported once per process.

    Raises
    ------
    ImportError
        If it cannot be imported or lacks ``fly`` and ``check``.
    """
    module = _LOADED.get(name)
    if module is None:
        for package in _QUIET:  # a flight's warnings (a failsafe, a disarm in the air) are its result, in its row
            logging.getLogger(package).setLevel(logging.ERROR)
        module = importlib.import_module(name)
        missing = [f for f in ("fly", "check") if not callable(getattr(module, f, None))]
        if missing:
            raise ImportError(f"simulator {name} has no {' or '.join(missing)}()")
        _LOADED[name] = module
        gc.freeze()  # the imported modules never become garbage: keep them out of every collection
    return module


def resident_mb() -> float:
    """This process's resident set size (MB; Linux, else NaN)."""
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 1e6
    except (OSError, ValueError, IndexError):
        return float("nan")


def warm_up(name: str) -> dict[str, Any]:
    """Import the simulator (and let it build what it builds once: its ``prepare()``, if any); return where
    this worker is (host, pid), how long it took and its RSS."""
    started = time.perf_counter()
    prepare = getattr(simulator(name), "prepare", None)
    if callable(prepare):
        prepare()
    import dask

    return {"host": socket.gethostname(), "pid": os.getpid(), "import_s": time.perf_counter() - started,
            "rss_mb": resident_mb(), "profiling": bool(dask.config.get("distributed.worker.profile.enabled", False))}


def check_batch(name: str, scenarios: Sequence[str]) -> list[str | None]:
    """The simulator's complaint about each scenario (JSON text), None where it has none."""
    sim = simulator(name)
    out: list[str | None] = []
    for text in scenarios:
        try:
            sim.check(Scenario.from_json(text))
            out.append(None)
        except (ScenarioError, ValueError) as exc:
            out.append(str(exc))
    return out


def fly_batch(name: str, batch: Sequence[tuple[int, str]], criteria: Mapping[str, float | None]) -> list[dict]:
    """Fly and analyse each ``(run_id, scenario JSON)``; one row per run, in order.

    A run whose scenario cannot be built, or whose flight raises, is a row with outcome
    ``exception`` and the error's text: a batch only raises if the simulator cannot be
    imported.
    """
    sim = simulator(name)
    where = f"{socket.gethostname()}:{os.getpid()}"
    rows = []
    for run_id, text in batch:
        started, cpu = time.perf_counter(), time.process_time()
        try:
            scenario = Scenario.from_json(text)
            record = sim.fly(scenario)
            row = analyse(scenario, record, criteria)
            del record
        except Exception as exc:  # a run's failure is its result; the batch goes on
            log.warning("run %d failed: %s: %s", run_id, type(exc).__name__, exc)
            row = failed_row(f"{type(exc).__name__}: {exc}")
        row.update(run_id=int(run_id), wall_s=time.perf_counter() - started, cpu_s=time.process_time() - cpu,
                   worker=where)
        rows.append(row)
        gc.collect()  # a run leaves reference cycles (the autopilot and its parameter callbacks): free them now
    return rows
