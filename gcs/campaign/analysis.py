"""The result row of one run: a pure function of its scenario and its flight record.

Campaign workers call :func:`analyse` on the record they just flew; ``mmc-gcs replay`` calls
it on the record of the same scenario flown by two programs, and gets the same row. The
tracking metrics are :func:`gcs.metrics.compute_metrics` over the scenario's window
(:class:`~firmware_py.interface.scenario.Window`); the outcome is the first that applies of:

* ``exception``: an error in either end (its text);
* ``flip``: the vehicle tilted past 90 deg;
* ``ground_strike``: a crash (ground contact faster than the vehicle's crash speed), or any
  ground contact while flying, more than :data:`LIFTOFF_GRACE_S` after lift-off and before
  a landing began (land or return mode, or a landing mission item);
* ``failsafe``: a failsafe fired (their names);
* ``timeout``: the vehicle-time or wall-clock limit ended the run;
* ``aborted``: the flight's sequence did not complete (a refused take-off or mission);
* ``ok``.

``success`` is ``ok`` within the campaign's criteria (:class:`gcs.campaign.spec.Criteria`).
"""

from __future__ import annotations

import math
from typing import Any, Mapping

import numpy as np

from firmware_py.interface.flight_record import MODE_CODES, FlightRecord, failsafe_names
from firmware_py.interface.scenario import Scenario

from ..metrics import MetricsError, compute_metrics

__all__ = ["LIFTOFF_GRACE_S", "OUTCOMES", "ROW_COLUMNS", "analyse", "failed_row", "item_span"]

#: Outcomes, from the worst.
OUTCOMES = ("exception", "flip", "ground_strike", "failsafe", "timeout", "aborted", "ok")
#: Ground contact within this time after lift-off is part of the take-off.
LIFTOFF_GRACE_S = 1.0
#: The columns :func:`analyse` fills (besides the run's number, seed and sampled inputs).
ROW_COLUMNS = (
    "outcome", "reason", "success", "criteria", "rms_m", "max_m", "rms_north_m", "rms_east_m", "rms_down_m",
    "max_north_m", "max_east_m", "max_down_m", "mass_peak_m", "chi_peak_m", "upsilon_peak_m", "stop_share", "stop_s",
    "rotor_saturation_share", "energy_j", "window_energy_j", "window_power_w", "flight_s", "sim_s", "window_s",
    "window_complete", "frames", "est_rms_m", "max_tilt_deg", "failsafes", "ended_by",
)
_METRICS = {"rms_m": "pos_rms_m", "max_m": "pos_max_m", "rms_north_m": "pos_rms_north_m",
            "rms_east_m": "pos_rms_east_m", "rms_down_m": "pos_rms_down_m", "max_north_m": "pos_max_north_m",
            "max_east_m": "pos_max_east_m", "max_down_m": "pos_max_down_m", "mass_peak_m": "mass_peak_m",
            "chi_peak_m": "chi_peak_m", "upsilon_peak_m": "upsilon_peak_m", "stop_share": "stop_share",
            "rotor_saturation_share": "rotor_saturation_share", "window_energy_j": "energy_j",
            "window_power_w": "mean_power_w", "est_rms_m": "est_pos_rms_m"}
_LANDING_COMMANDS = (20, 21)  # MAV_CMD_NAV_RETURN_TO_LAUNCH, MAV_CMD_NAV_LAND
_FLYING_MODES = np.array([MODE_CODES[m] for m in ("hold", "mission", "offboard", "takeoff")], dtype=float)
_LANDING_MODES = np.array([MODE_CODES[m] for m in ("land", "return")], dtype=float)
_MODE_NAMES = {v: k for k, v in MODE_CODES.items()}
_CRITERIA = (("max_rms_m", "rms_m"), ("max_error_m", "max_m"), ("max_stop_share", "stop_share"),
             ("max_saturation_share", "rotor_saturation_share"))


def failed_row(reason: str, outcome: str = "exception") -> dict[str, Any]:
    """The row of a run that produced no record (it could not be built, or its worker died)."""
    row: dict[str, Any] = {c: math.nan for c in ROW_COLUMNS}
    row.update(outcome=outcome, reason=reason, success=False, criteria="", failsafes="", ended_by="none",
               frames=0, window_complete=False)
    return row


def item_span(scenario: Scenario, record: FlightRecord) -> tuple[float, float] | None:
    """Vehicle times of the first and last frame flying the window's mission items (ramps included)."""
    w = scenario.window
    seq, t = record.columns["mission_seq"], record.columns["time_s"]
    inside = (seq >= w.from_item) & (seq < (w.to_item if w.to_item is not None else w.from_item + 1))
    return (float(t[inside][0]), float(t[inside][-1])) if inside.any() else None


def _window(scenario: Scenario, t: np.ndarray, seq: np.ndarray) -> tuple[float, float, bool] | None:
    w = scenario.window
    last = w.to_item if w.to_item is not None else w.from_item + 1
    inside = (seq >= w.from_item) & (seq < last)
    if not inside.any():
        return None
    times = t[inside]
    t0 = times[0] + w.skip_s
    t1 = times[-1] if w.length_s is None else t0 + w.length_s
    dt = float(np.median(np.diff(t))) if len(t) > 1 else 0.0
    complete = times[-1] >= t1 - 1.5 * dt
    return t0, min(t1, times[-1]), bool(complete)


def analyse(scenario: Scenario, record: FlightRecord, criteria: Mapping[str, float | None] | None = None
            ) -> dict[str, Any]:
    """The result row of one flight (see the module docstring); NaN where the flight gave no value."""
    row = failed_row(record.reason, "ok")
    c = record.columns
    t = c["time_s"]
    row.update(ended_by=record.ended_by, frames=record.frames, sim_s=record.sim_time_s)
    if record.frames == 0:
        row.update(outcome="exception" if record.ended_by == "exception" else "aborted")
        return row
    plant = scenario.plant_airframe()
    dt = float(np.median(np.diff(t))) if len(t) > 1 else 0.0
    armed = c["armed"] > 0.5
    rotors = np.abs(np.column_stack([c["rotor1_rad_s"], c["rotor2_rad_s"]]))
    coeff = plant.drag_torque_coeff_n_m_s2 * plant.rotor_efficiency
    if np.count_nonzero(armed) >= 2:
        row["energy_j"] = float(np.sum(coeff * np.sum(rotors[armed] ** 3, axis=1)) * dt)
    row["flight_s"] = float(np.count_nonzero(armed) * dt)
    tilt = np.degrees(np.arccos(np.clip(np.cos(c["truth_roll_rad"]) * np.cos(c["truth_pitch_rad"]), -1.0, 1.0)))
    row["max_tilt_deg"] = float(np.nanmax(tilt))
    mask = int(np.bitwise_or.reduce(c["failsafes"].astype(np.int64)))
    names = failsafe_names(mask)
    row["failsafes"] = "+".join(names)

    window = _window(scenario, t, c["mission_seq"])
    if window is not None:
        t0, t1, complete = window
        row["window_complete"] = complete
        rows = (t >= t0) & (t <= t1)  # the window's rows only: the same metrics, a third of the work
        try:
            m = compute_metrics({k: v[rows] for k, v in c.items()}, t_start=t0, t_end=t1,
                                travel_limit_m=plant.mass_travel_m, rotor_min_rad_s=plant.rotor_speed_min_rad_s,
                                rotor_max_rad_s=plant.rotor_speed_max_rad_s, energy_coeff=coeff)
        except MetricsError:
            m = None
        if m is not None:
            for key, name in _METRICS.items():
                row[key] = getattr(m, name)
            row["window_s"] = m.window_s
            row["stop_s"] = m.stop_share * m.window_s if math.isfinite(m.stop_share) else math.nan

    outcome, reason = _outcome(scenario, record, c, tilt, names)
    row.update(outcome=outcome, reason=reason)
    failed = _criteria_failed(row, criteria or {})
    row["criteria"] = "; ".join(failed)
    row["success"] = outcome == "ok" and not failed
    return row


def _outcome(scenario: Scenario, record: FlightRecord, c: Mapping[str, np.ndarray], tilt: np.ndarray,
             failsafes: list[str]) -> tuple[str, str]:
    ended_by, reason = record.ended_by, record.reason
    t = c["time_s"]
    if ended_by == "exception":
        return "exception", reason or "error"
    if ended_by == "vehicle":
        kind = reason.split(":", 1)[0]
        return {"flip": "flip", "crash": "ground_strike", "timeout": "timeout"}.get(kind, "exception"), reason
    if tilt.size and np.nanmax(tilt) > 90.0:
        k = int(np.argmax(tilt > 90.0))
        return "flip", f"flip: tilted past 90 deg at t={t[k]:.3f}s"
    strike = _ground_strike(scenario, c)
    if strike is not None:
        return "ground_strike", strike
    if failsafes:
        k = int(np.argmax(c["failsafes"] != 0))
        return "failsafe", f"failsafe {'+'.join(failsafes)} at t={t[k]:.3f}s"
    if ended_by == "duration":
        mode = _MODE_NAMES.get(int(c["mode"][-1]), "?")
        return "timeout", f"vehicle-time limit {scenario.timeouts.vehicle_s:g} s reached (mode {mode})"
    if ended_by == "aborted" or not record.ok:
        return "aborted", reason or "the flight did not complete"
    return "ok", reason


def _ground_strike(scenario: Scenario, c: Mapping[str, np.ndarray]) -> str | None:
    t, ground, armed = c["time_s"], c["on_ground"] > 0.5, c["armed"] > 0.5
    airborne = armed & ~ground
    if not airborne.any():
        return None
    liftoff = t[int(np.argmax(airborne))]
    mode, seq = c["mode"], c["mission_seq"].astype(int)
    commands = np.array([item[2] for item in scenario.mission] or [0])
    item_command = np.where((seq >= 0) & (seq < len(commands)), commands[np.clip(seq, 0, len(commands) - 1)], 0)
    landing = np.isin(mode, _LANDING_MODES) | ((mode == MODE_CODES["mission"]) & np.isin(item_command,
                                                                                       _LANDING_COMMANDS))
    landing_start = t[int(np.argmax(landing))] if landing.any() else math.inf
    hits = ground & np.isin(mode, _FLYING_MODES) & (t > liftoff + LIFTOFF_GRACE_S) & (t < landing_start)
    if not hits.any():
        return None
    k = int(np.argmax(hits))
    return (f"ground contact at t={t[k]:.3f}s in mode {_MODE_NAMES.get(int(mode[k]), '?')}"
            + (f" (mission item {seq[k]})" if seq[k] >= 0 else ""))


def _criteria_failed(row: Mapping[str, Any], criteria: Mapping[str, float | None]) -> list[str]:
    out = []
    for key, column in _CRITERIA:
        limit = criteria.get(key)
        if limit is None:
            continue
        value = row[column]
        if not (isinstance(value, float) and math.isfinite(value)):
            out.append(f"{column} not measured")
        elif value > limit:
            out.append(f"{column} {value:.4g} > {limit:g}")
    return out
