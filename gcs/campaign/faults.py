"""Fault campaigns: a campaign's runs, each with one random fault at a random time, and the share of safe outcomes.

:func:`fault_runs` takes the runs of a spec (its dispersions and seeds, :func:`gcs.campaign.sample_runs`) and
schedules in each one fault drawn uniformly from ``faults`` at a time drawn uniformly in the window, both
from the run's own random stream (the same spec and run id give the same fault); :func:`gcs.campaign.fly_runs`
flies them. :func:`safe_outcomes` summarises the rows: a run is *safe* when its outcome is ``ok`` or
``failsafe`` (:mod:`gcs.campaign.analysis`; a failsafe is the expected outcome of a fault; a flip, a ground
strike, a timeout, an abort or an exception is not), per fault and
overall, with Wilson 95 % intervals. docs/faults.md has the measured figures.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Any

import pandas as pd

from firmware_py.interface.faults import Fault, check, format_fault
from firmware_py.interface.scenario import Fault as ScenarioFault

from .sampling import Run, _stream, sample_runs
from .summary import wilson_interval

__all__ = ["DEFAULT_FAULTS", "SAFE_OUTCOMES", "fault_runs", "safe_outcomes"]

#: The faults a default fault campaign draws from: every servo and motor failure, and one of each sensor.
DEFAULT_FAULTS = (
    Fault("servo", "stuck", 1), Fault("servo", "stuck", 2), Fault("servo", "slow", 1), Fault("servo", "slow", 2),
    Fault("servo", "off", 1), Fault("servo", "off", 2), Fault("motor", "off", 1), Fault("motor", "wrong", 2),
    Fault("gyro", "garbage"), Fault("accel", "off"), Fault("mag", "stuck"), Fault("baro", "stuck"),
    Fault("gps", "off"), Fault("vio", "off"),
)
#: Outcomes that count as safe (any other: a flip, a ground strike, a timeout, an abort, an exception).
SAFE_OUTCOMES = ("failsafe", "ok")


def fault_runs(spec, run_ids: Sequence[int] | None = None, faults: Sequence[Fault] = DEFAULT_FAULTS,
               window_s: tuple[float, float] | None = None) -> list[Run]:
    """The runs of ``spec``, each with one fault of ``faults`` at a time in ``window_s`` (vehicle s).

    The default window is from 10 s (after the take-off) to the end of the planned mission
    (the run's vehicle-time limit less the spec's 60 s margin). ``inputs`` of each run gains
    ``fault`` (text form) and ``fault_at_s``.

    Raises
    ------
    ValueError
        For an empty fault list, an unsupported fault or an empty window.
    """
    if not faults:
        raise ValueError("a fault campaign needs at least one fault")
    for fault in faults:
        problem = check(fault.unit, fault.type, fault.instance)
        if problem:
            raise ValueError(problem)
    out = []
    for run in sample_runs(spec, run_ids):
        low, high = window_s if window_s is not None else (10.0, run.scenario.timeouts.vehicle_s - 60.0)
        if not high > low:
            raise ValueError(f"fault window [{low:g}, {high:g}] s is empty")
        rng = _stream(spec.seed, run.run_id, "fault")
        fault = faults[int(rng.integers(len(faults)))]
        at_s = float(rng.uniform(low, high))
        entry = {"at_s": at_s, "unit": fault.unit, "type": fault.type, "instance": fault.instance}
        scenario = dataclasses.replace(run.scenario, faults=(*run.scenario.faults, ScenarioFault(**entry)))
        out.append(Run(run.run_id, run.seed, {**run.inputs, "fault": format_fault(fault), "fault_at_s": at_s},
                       scenario))
    return out


def safe_outcomes(frame: pd.DataFrame) -> dict[str, Any]:
    """The share of safe runs, overall and per fault, from a fault campaign's rows (``fault`` column needed)."""
    def share(rows: pd.DataFrame) -> dict[str, Any]:
        n = len(rows)
        safe = int(rows["outcome"].isin(SAFE_OUTCOMES).sum())
        low, high = wilson_interval(safe, n)
        return {"runs": n, "safe": safe, "share": safe / n if n else None, "ci95": [low, high],
                "outcomes": {k: int(v) for k, v in rows["outcome"].value_counts().items()}}

    out = share(frame)
    out["by_fault"] = {name: share(rows) for name, rows in frame.groupby("fault", sort=True)}
    return out
