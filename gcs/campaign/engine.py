"""Running campaigns on dask.distributed: clusters, batches, retries, the journal, progress.

:func:`run_campaign` runs a spec's runs; :func:`fly_runs` any list of runs (scenarios), as
the envelope and fault studies do. Both take a :class:`distributed.Client` or make a
cluster (:func:`cluster`: a ``LocalCluster`` of single-threaded worker processes on
127.0.0.1, or the scheduler at ``tcp://HOST:PORT``) and return the results as a pandas
DataFrame (:mod:`gcs.campaign.table`); with an output folder they write and resume it
(:mod:`gcs.campaign.store`).

Runs travel in batches (:func:`batch_size`: a few seconds of work each, so that the
scheduler's cost per task stays far below 5 % of it); each batch is one task,
:func:`gcs.campaign.worker.fly_batch`, whose rows go to the journal as soon as it returns.
Dask re-runs the tasks of a worker that died on another worker; a batch whose workers keep
dying (``KilledWorker``) is split into single runs, and a run that still kills its worker is
recorded as an ``exception``.
"""

from __future__ import annotations

import contextlib
import logging
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator, Sequence

import pandas as pd

from firmware_py.interface.scenario import Scenario

from .analysis import failed_row
from .sampling import Run
from .table import results_frame, table_columns

__all__ = ["WORKER_CONFIG", "CampaignError", "Execution", "batch_size", "cluster", "fly_runs", "run_campaign"]

log = logging.getLogger(__name__)

#: Target wall time of one task (batch), s.
TASK_TARGET_S = 3.0
#: Expected speed of a run in a worker (vehicle seconds per wall second), for batching.
EXPECTED_SPEED = 100.0
#: Shortest time between two rebuilds of the Parquet and CSV tables, s.
TABLE_INTERVAL_S = 5.0
#: Dask settings of the local cluster's workers. A flight holds the GIL for a run; every wake-up
#: of the worker's event loop takes it from the flight and hands it back (two cross-core
#: wake-ups). The statistical profiler samples every 10 ms and keeps a call tree per second
#: for 1000 s (the worker's memory grew by about 90 MB over 1000 runs with it), the tick
#: watchdog wakes every 20 ms and the memory monitor every 100 ms: a flight in a default
#: worker cost 1.2 s of CPU against 0.7 s in a plain process (docs/performance.md).
WORKER_CONFIG = {
    "distributed.worker.profile.enabled": False,
    "distributed.admin.tick.interval": "1s",
    "distributed.worker.memory.monitor-interval": "500ms",
}


class CampaignError(RuntimeError):
    """The campaign cannot run: no cluster, workers that cannot import the simulator, bad scenarios."""


@dataclass
class Execution:
    """How a campaign ran (also in ``DataFrame.attrs["execution"]``)."""

    workers: int = 0
    scheduler: str = ""
    dashboard: str = ""
    batch_size: int = 0
    tasks: int = 0
    runs_flown: int = 0
    run_wall_s: float = 0.0
    run_cpu_s: float = 0.0
    run_vehicle_s: float = 0.0
    runs_resumed: int = 0
    wall_s: float = math.nan
    retried_batches: int = 0
    worker_info: dict = field(default_factory=dict)

    def as_dict(self) -> dict[str, Any]:
        """Plain values."""
        return dict(self.__dict__)


# ---------------------------------------------------------------------------------- clusters
def _bokeh() -> bool:
    try:
        import bokeh  # noqa: F401  (the dashboard's only extra requirement)
    except ImportError:
        return False
    return True


@contextlib.contextmanager
def cluster(workers: int | None = None, scheduler: str | None = None,
            say: Callable[[str], None] = lambda text: None) -> Iterator[Any]:
    """A :class:`distributed.Client`: on the scheduler at ``scheduler``, else on a new ``LocalCluster``.

    The local cluster has ``workers`` processes (default: one per core) of one thread each,
    scheduler, workers and dashboard on 127.0.0.1. ``say`` gets the dashboard's address (or
    why there is none). Both are closed at the end.

    Raises
    ------
    CampaignError
        If the scheduler cannot be reached or has no workers.
    """
    import os

    import dask
    from distributed import Client, LocalCluster

    if scheduler is not None:
        try:
            client = Client(scheduler, timeout=30)
        except (OSError, TimeoutError) as exc:
            raise CampaignError(f"cannot reach the Dask scheduler at {scheduler}: {exc}") from None
        try:
            client.wait_for_workers(1, timeout=60)
        except TimeoutError:
            client.close()
            raise CampaignError(f"the Dask scheduler at {scheduler} has no workers (start some with "
                                f"`dask worker {scheduler} --nthreads 1`)") from None
        say(f"Dask scheduler {scheduler}, {len(client.scheduler_info()['workers'])} worker(s); its dashboard (if it "
            f"has bokeh): {client.dashboard_link}")
        try:
            yield client
        finally:
            client.close()
        return
    n = workers or os.cpu_count() or 1
    dashboard = "127.0.0.1:0" if _bokeh() else None
    logging.getLogger("distributed").setLevel(max(logging.WARNING, logging.getLogger().getEffectiveLevel()))
    with dask.config.set(WORKER_CONFIG):  # the nannies hand their config to the worker processes
        local = LocalCluster(n_workers=n, threads_per_worker=1, processes=True, host="127.0.0.1",
                             dashboard_address=dashboard, silence_logs=logging.ERROR)
    client = Client(local)
    if dashboard:
        say(f"Dask dashboard: {client.dashboard_link}")
    else:
        say("no Dask dashboard: it needs bokeh (pip install 'mmc-birotor[dashboard]' or bokeh)")
    try:
        yield client
    finally:
        client.close()
        local.close()


def batch_size(runs: int, workers: int, run_vehicle_s: float, requested: int = 0) -> int:
    """Runs per task: about :data:`TASK_TARGET_S` of work, and at least four tasks per worker."""
    if requested:
        return max(1, requested)
    per_run_s = max(run_vehicle_s / EXPECTED_SPEED, 1e-3)
    size = max(1, round(TASK_TARGET_S / per_run_s))
    return max(1, min(size, math.ceil(runs / max(1, 4 * workers))))


# ---------------------------------------------------------------------------------- running
def _check_scenarios(client, simulator: str, runs: Sequence[Run], payload: dict[int, str], workers: int) -> None:
    """The simulator's own validation of every run, split among the workers, before anything flies."""
    from .worker import check_batch

    size = math.ceil(len(runs) / max(1, workers))
    parts = [runs[k:k + size] for k in range(0, len(runs), size)]
    futures = [client.submit(check_batch, simulator, [payload[r.run_id] for r in part], pure=False) for part in parts]
    problems = [p for fut in futures for p in fut.result()]
    bad = [(r.run_id, p) for r, p in zip(runs, problems) if p]
    if bad:
        shown = "; ".join(f"run {i}: {p}" for i, p in bad[:3])
        raise CampaignError(f"the simulator refuses {len(bad)} of {len(runs)} runs: {shown}")


def _execute(client, simulator: str, runs: Sequence[Run], criteria: dict, size: int,
             on_rows: Callable[[list[dict]], None], execution: Execution) -> None:
    """Submit the runs in batches and hand every batch's rows to ``on_rows`` as it completes."""
    from distributed import as_completed
    from distributed.scheduler import KilledWorker

    from .worker import fly_batch

    payload = {r.run_id: r.scenario.to_json() for r in runs}
    _check_scenarios(client, simulator, runs, payload, execution.workers)
    batches = [list(runs[k:k + size]) for k in range(0, len(runs), size)]
    futures = {}

    def submit(batch: list[Run]) -> Any:
        fut = client.submit(fly_batch, simulator, [(r.run_id, payload[r.run_id]) for r in batch], criteria,
                            pure=False, key=f"mmc-runs-{batch[0].run_id}-{batch[-1].run_id}-{time.monotonic_ns()}")
        futures[fut] = batch
        return fut

    pending = as_completed([submit(b) for b in batches])
    execution.tasks = len(batches)
    try:
        for fut in pending:
            batch = futures.pop(fut)
            try:
                rows = fut.result()
            except KilledWorker:
                if len(batch) > 1:
                    log.warning("runs %d-%d kept killing their workers: flying them one by one", batch[0].run_id,
                                batch[-1].run_id)
                    execution.retried_batches += 1
                    for run in batch:
                        pending.add(submit([run]))
                    continue
                rows = [{**failed_row("its worker died each time it flew this run (KilledWorker)"),
                         "run_id": batch[0].run_id, "wall_s": math.nan, "cpu_s": math.nan, "worker": ""}]
            except Exception as exc:  # a task that failed as a whole (the simulator cannot be imported)
                raise CampaignError(f"a batch failed on its worker: {type(exc).__name__}: {exc}") from exc
            on_rows(rows)
    except BaseException:
        client.cancel(list(futures))
        raise


def fly_runs(runs: Sequence[Run | Scenario], client=None, *, out_dir: str | Path | None = None,
             simulator: str = "sitl.scenario", criteria: dict | None = None, batch: int = 0, progress: bool = False,
             label: str = "runs", identity: dict | None = None, workers: int | None = None,
             scheduler: str | None = None, expected_vehicle_s: float | None = None,
             say: Callable[[str], None] = lambda text: None) -> pd.DataFrame:
    """Fly runs on Dask and return their rows as a DataFrame (in run order).

    Parameters
    ----------
    runs : sequence of Run or Scenario
        Scenarios get run ids 0, 1, ... and their own seeds.
    client : distributed.Client, optional
        Default: a cluster of ``workers`` local processes, or the scheduler at ``scheduler``.
    out_dir : path-like, optional
        Write the journal and the tables there, and skip the runs already in its journal
        (the folder must hold the same ``identity``, default the simulator and the criteria, and
        each run found there the same scenario).
    simulator : str
        The simulator module the workers import (:mod:`gcs.campaign.worker`).
    criteria : dict, optional
        Success criteria (:class:`gcs.campaign.spec.Criteria` fields).
    batch : int
        Runs per task (0: automatic, :func:`batch_size`).
    progress : bool
        A progress bar (:class:`gcs.console.Progress`) on a terminal.
    expected_vehicle_s : float, optional
        Vehicle time of a typical run, for the batch size (default: half the runs' longest
        vehicle-time limit).
    say : callable, optional
        Gets the lines worth showing a user (the dashboard's address).

    Raises
    ------
    CampaignError, SpecChanged, StoreError
    """
    runs = [r if isinstance(r, Run) else Run(k, r.seed, {}, r) for k, r in enumerate(runs)]
    ids = [r.run_id for r in runs]
    if len(set(ids)) != len(ids):
        raise CampaignError("run ids must be unique")
    if client is None:
        with cluster(workers, scheduler, say) as own:
            return fly_runs(runs, own, out_dir=out_dir, simulator=simulator, criteria=criteria, batch=batch,
                            progress=progress, label=label, identity=identity, expected_vehicle_s=expected_vehicle_s,
                            say=say)
    from ..console import Progress
    from .spec import diff
    from .store import ResultStore, SpecChanged

    started = time.monotonic()
    inputs = list(dict.fromkeys(k for r in runs for k in r.inputs))
    columns = table_columns(inputs)
    by_id = {r.run_id: r for r in runs}
    done: dict[int, dict] = {}
    store = None
    if out_dir is not None:
        store = ResultStore(out_dir)
        if identity is None:
            identity = {"simulator": simulator, "criteria": criteria or {}}
        done = {i: row for i, row in store.open(identity, diff).items() if i in by_id}
        changed = [i for i, row in done.items() if row.get("scenario") != by_id[i].scenario.to_json()]
        if changed:  # the journal's run is not the one asked for (another list of runs, or another sampling)
            store.close()
            raise SpecChanged(store.folder, [f"run {i}: its scenario differs from the journal's" for i in changed])
    todo = [r for r in runs if r.run_id not in done]
    from .worker import warm_up

    try:
        info = client.run(warm_up, simulator)
    except Exception as exc:  # any worker that cannot import the simulator stops the campaign here
        raise CampaignError(f"the workers cannot load the simulator {simulator}: {type(exc).__name__}: {exc}") from exc
    local = type(client.cluster).__name__ == "LocalCluster" if getattr(client, "cluster", None) else False
    profiling = sorted(address for address, w in info.items() if w.get("profiling"))
    if profiling:
        message = (f"{len(profiling)} of {len(info)} Dask workers run the statistical profiler, which slows the runs "
                   "and grows the workers' memory: start them with DASK_DISTRIBUTED__WORKER__PROFILE__ENABLED=False "
                   "(docs/campaigns.md)")
        log.warning(message)
        say(message)
    execution = Execution(workers=len(info), scheduler=client.scheduler.address,
                          dashboard=client.dashboard_link if _bokeh() or not local else "", runs_resumed=len(done),
                          worker_info=info)
    if expected_vehicle_s is None:
        expected_vehicle_s = 0.5 * max((r.scenario.timeouts.vehicle_s for r in todo), default=60.0)
    size = batch_size(len(todo), len(info), expected_vehicle_s, batch)
    execution.batch_size = size
    counts = {"ok": sum(1 for r in done.values() if r.get("success")), "failed": 0}
    counts["failed"] = len(done) - counts["ok"]
    last_table = [time.monotonic()]

    def rows_of(fresh: list[dict]) -> list[dict]:
        out = []
        for row in fresh:
            run = by_id[row["run_id"]]
            out.append({"run_id": run.run_id, "seed": run.seed, **run.inputs, **row,
                        "scenario": run.scenario.to_json()})
        return out

    with Progress(len(runs), label, unit="run", enabled=progress) as bar:
        bar.update(len(done), f"{len(done)} resumed" if done else f"{len(info)} workers, {size} runs per task")

        def on_rows(fresh: list[dict]) -> None:
            rows = rows_of(fresh)
            for row in rows:
                done[row["run_id"]] = row
                counts["ok" if row.get("success") else "failed"] += 1
            execution.runs_flown += len(rows)
            for r in rows:
                for key, total in (("wall_s", "run_wall_s"), ("cpu_s", "run_cpu_s"), ("sim_s", "run_vehicle_s")):
                    value = r.get(key, math.nan)
                    if isinstance(value, (int, float)) and math.isfinite(value):
                        setattr(execution, total, getattr(execution, total) + value)
            if store is not None:
                store.append(rows)
                if time.monotonic() - last_table[0] >= TABLE_INTERVAL_S:
                    store.write_tables(done.values(), columns)
                    last_table[0] = time.monotonic()
            bar.update(len(done), f"{counts['ok']} ok, {counts['failed']} failed")

        try:
            if todo:
                _execute(client, simulator, todo, criteria or {}, size, on_rows, execution)
        finally:
            if store is not None:
                if done:
                    store.write_tables(done.values(), columns)
                store.close()
        bar.close(f"{counts['ok']} ok, {counts['failed']} failed of {len(done)} in {time.monotonic() - started:.0f} s")
    execution.wall_s = time.monotonic() - started
    frame = results_frame(done.values(), columns) if done else pd.DataFrame(columns=columns)
    frame.attrs["execution"] = execution.as_dict()
    return frame


def run_campaign(spec, client=None, *, out_dir: str | Path | None = None, progress: bool = False,
                 workers: int | None = None, scheduler: str | None = None, batch: int | None = None,
                 say: Callable[[str], None] = lambda text: None) -> pd.DataFrame:
    """Run a campaign spec; return the results table (and write the folder, summary and report if ``out_dir``).

    Parameters
    ----------
    spec : CampaignSpec
    client : distributed.Client, optional
    out_dir : path-like, optional
        The campaign folder: written incrementally, resumed if it holds the same spec (the
        run count may differ: runs keep their draws), refused with the changes otherwise.
    batch : int, optional
        Runs per task (default: the spec's ``batch_size``, 0 automatic).

    Returns
    -------
    pandas.DataFrame
        One row per run; ``attrs["summary"]`` is the summary, ``attrs["execution"]`` how it ran.

    Raises
    ------
    SpecError, SpecChanged, CampaignError, StoreError
    """
    from .report import write_outputs
    from .sampling import sample_runs
    from .summary import summarise

    runs = sample_runs(spec)
    identity = {"spec": spec.canonical(), "digest": spec.digest()}
    criteria = {k: v for k, v in spec.criteria.__dict__.items()}
    frame = fly_runs(runs, client, out_dir=out_dir, simulator=spec.simulator, criteria=criteria,
                     batch=spec.batch_size if batch is None else batch, progress=progress, label="campaign",
                     identity=identity, workers=workers, scheduler=scheduler,
                     expected_vehicle_s=spec.mission.planned_s + 4.0, say=say)
    execution = frame.attrs.get("execution", {})
    summary = summarise(frame, spec, execution)
    frame.attrs["summary"] = summary
    if out_dir is not None:
        frame.attrs["files"] = write_outputs(Path(out_dir), frame, spec, summary)
    return frame
