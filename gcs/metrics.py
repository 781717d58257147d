"""Flight metrics from a recorder table: tracking, actuator use, energy, estimator error.

Everything is computed over a window of vehicle time, normally from the end of the
figure-8's ramp-in to the start of its ramp-out, on the rows where the needed columns
are present (see :data:`gcs.recorder.COLUMNS`). The table is uniformly sampled, so shares
of samples are shares of time. Tracking errors are ground truth minus reference; estimator
errors are estimate minus ground truth. Axes are NED (north, east, down).
"""

from __future__ import annotations

import dataclasses
import logging
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from .recorder import as_table

__all__ = ["DEFAULT_ENERGY_COEFF", "FlightMetrics", "MetricsError", "compute_metrics"]

log = logging.getLogger(__name__)

#: Rotor drag-torque coefficient d of the reference airframe, N m s^2: the shaft power of
#: one rotor is torque times speed, d Omega^2 * Omega = d Omega^3 (W).
DEFAULT_ENERGY_COEFF = 3.5e-5

_XYZ = ("x", "y", "z")


class MetricsError(ValueError):
    """The table cannot give the requested metrics (no usable samples in the window)."""


@dataclass(frozen=True)
class FlightMetrics:
    """Metrics of one flight; NaN where the table lacks the data.

    Lengths in metres, angles in radians, times in seconds of vehicle time, shares in
    [0, 1], energy in joules. ``pos_*``: ground truth against the reference; ``est_*``:
    estimate against ground truth. ``sag_m``: the steady altitude sag, the mean vertical
    error (truth below the reference is positive).
    """

    t_start_s: float
    t_end_s: float
    window_s: float
    sim_s: float
    n_samples: int
    pos_rms_m: float
    pos_max_m: float
    pos_rms_north_m: float
    pos_rms_east_m: float
    pos_rms_down_m: float
    pos_max_north_m: float
    pos_max_east_m: float
    pos_max_down_m: float
    sag_m: float
    chi_peak_m: float
    upsilon_peak_m: float
    mass_peak_m: float
    chi_stop_share: float
    upsilon_stop_share: float
    stop_share: float
    rotor_saturation_share: float
    energy_j: float
    mean_power_w: float
    est_pos_rms_m: float
    est_pos_max_m: float
    est_pos_rms_north_m: float
    est_pos_rms_east_m: float
    est_pos_rms_down_m: float
    est_vel_rms_m_s: float
    est_roll_rms_rad: float
    est_pitch_rms_rad: float
    est_yaw_rms_rad: float
    est_att_max_rad: float

    def to_dict(self) -> dict[str, float | int | None]:
        """Plain, JSON-ready values: floats and ints, None for NaN."""
        out: dict[str, float | int | None] = {}
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            out[f.name] = v if isinstance(v, int) else (float(v) if math.isfinite(v) else None)
        return out


def _rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(x)))) if x.size else math.nan


def _max_abs(x: np.ndarray) -> float:
    return float(np.max(np.abs(x))) if x.size else math.nan


def _wrap(angle: np.ndarray) -> np.ndarray:
    return (angle + np.pi) % (2.0 * np.pi) - np.pi


def _column(table: Mapping[str, np.ndarray], name: str, n: int) -> np.ndarray:
    col = table.get(name)
    return np.full(n, np.nan) if col is None else col


def _vector_errors(a: np.ndarray, b: np.ndarray, mask: np.ndarray) -> tuple[float, float, list[float], list[float]]:
    """RMS and max of |a - b| and per component, over the rows of ``mask`` where both are finite."""
    ok = mask & np.all(np.isfinite(a), axis=1) & np.all(np.isfinite(b), axis=1)
    e = a[ok] - b[ok]
    norm = np.linalg.norm(e, axis=1)
    return _rms(norm), _max_abs(norm), [_rms(e[:, i]) for i in range(e.shape[1])], [_max_abs(e[:, i]) for i in range(e.shape[1])]


def compute_metrics(
    table: Mapping[str, Any] | str | Path,
    *,
    t_start: float | None = None,
    t_end: float | None = None,
    travel_limit_m: float = 0.2,
    stop_tolerance_m: float = 0.002,
    rotor_min_rad_s: float | None = None,
    rotor_max_rad_s: float | None = None,
    rotor_tolerance_rad_s: float = 1.0,
    energy_coeff: float = DEFAULT_ENERGY_COEFF,
) -> FlightMetrics:
    """Metrics of one flight from its table.

    Parameters
    ----------
    table : mapping of column name to array, or path of a recorder CSV
    t_start, t_end : float, optional
        Window in table time (s): end of the ramp-in, start of the ramp-out (default: all).
    travel_limit_m : float
        Mass travel limit (+-); a mass within ``stop_tolerance_m`` of it is on its stop.
    rotor_min_rad_s, rotor_max_rad_s : float, optional
        Rotor speed range; a rotor within ``rotor_tolerance_rad_s`` of either end is
        saturated. Without both, ``rotor_saturation_share`` is NaN.
    energy_coeff : float
        c in the energy proxy E = integral of c (|Omega_1|^3 + |Omega_2|^3) dt (trapezoidal);
        the default makes it the rotors' shaft energy (see :data:`DEFAULT_ENERGY_COEFF`).

    Returns
    -------
    FlightMetrics

    Raises
    ------
    MetricsError
        If no row in the window has both the ground truth and the reference.
    """
    tab = as_table(table)
    if "time_s" not in tab or tab["time_s"].size == 0:
        raise MetricsError("the table has no rows (no time_s column or no data)")
    t = tab["time_s"]
    n = t.size
    lo = -math.inf if t_start is None else t_start
    hi = math.inf if t_end is None else t_end
    if hi <= lo:
        raise MetricsError(f"empty window: t_end {t_end} is not after t_start {t_start}")
    window = (t >= lo) & (t <= hi)

    def vec(*names: str) -> np.ndarray:
        return np.column_stack([_column(tab, name, n) for name in names])

    ref, truth, est = (vec(*(f"{p}_{a}_m" for a in _XYZ)) for p in ("ref", "truth", "est"))
    tracked = window & np.all(np.isfinite(ref), axis=1) & np.all(np.isfinite(truth), axis=1)
    if not tracked.any():
        raise MetricsError(f"no row between t = {lo} s and {hi} s has both the ground truth and the reference")
    pos_rms, pos_max, pos_rms_axes, pos_max_axes = _vector_errors(truth, ref, tracked)
    sag = float(np.mean(truth[tracked, 2] - ref[tracked, 2]))

    chi, ups = np.abs(_column(tab, "chi_m", n)), np.abs(_column(tab, "upsilon_m", n))
    on_limit = travel_limit_m - stop_tolerance_m
    chi_ok, ups_ok = window & np.isfinite(chi), window & np.isfinite(ups)
    either_ok = chi_ok | ups_ok
    chi_peak = _max_abs(chi[chi_ok])
    ups_peak = _max_abs(ups[ups_ok])
    on_stop = (chi_ok & (chi >= on_limit)) | (ups_ok & (ups >= on_limit))

    def share(hits: np.ndarray, of: np.ndarray) -> float:
        return float(np.count_nonzero(hits & of) / np.count_nonzero(of)) if of.any() else math.nan

    rotors = np.abs(np.column_stack([_column(tab, "rotor1_rad_s", n), _column(tab, "rotor2_rad_s", n)]))
    rot_ok = window & np.all(np.isfinite(rotors), axis=1)
    if rotor_min_rad_s is None or rotor_max_rad_s is None:
        saturation = math.nan
    else:
        sat = np.any((rotors <= rotor_min_rad_s + rotor_tolerance_rad_s) | (rotors >= rotor_max_rad_s - rotor_tolerance_rad_s), axis=1)
        saturation = share(sat, rot_ok)
    if np.count_nonzero(rot_ok) >= 2:
        t_rot = t[rot_ok]
        energy = float(np.trapezoid(energy_coeff * np.sum(rotors[rot_ok] ** 3, axis=1), t_rot))
        span = float(t_rot[-1] - t_rot[0])
        mean_power = energy / span if span > 0.0 else math.nan
    else:
        energy = mean_power = math.nan

    est_rms, est_max, est_rms_axes, _ = _vector_errors(est, truth, window)
    vel_rms = _vector_errors(
        vec(*(f"est_v{a}_m_s" for a in _XYZ)), vec(*(f"truth_v{a}_m_s" for a in _XYZ)), window
    )[0]
    att_est = vec("est_roll_rad", "est_pitch_rad", "est_yaw_rad")
    att_truth = vec("truth_roll_rad", "truth_pitch_rad", "truth_yaw_rad")
    att_ok = window & np.all(np.isfinite(att_est), axis=1) & np.all(np.isfinite(att_truth), axis=1)
    att_err = _wrap(att_est[att_ok] - att_truth[att_ok])

    t_win = t[tracked]
    metrics = FlightMetrics(
        t_start_s=float(t_win[0]),
        t_end_s=float(t_win[-1]),
        window_s=float(t_win[-1] - t_win[0]),
        sim_s=float(np.nanmax(t) - np.nanmin(t)),
        n_samples=int(np.count_nonzero(tracked)),
        pos_rms_m=pos_rms,
        pos_max_m=pos_max,
        pos_rms_north_m=pos_rms_axes[0],
        pos_rms_east_m=pos_rms_axes[1],
        pos_rms_down_m=pos_rms_axes[2],
        pos_max_north_m=pos_max_axes[0],
        pos_max_east_m=pos_max_axes[1],
        pos_max_down_m=pos_max_axes[2],
        sag_m=sag,
        chi_peak_m=chi_peak,
        upsilon_peak_m=ups_peak,
        mass_peak_m=float(np.nanmax([chi_peak, ups_peak])) if either_ok.any() else math.nan,
        chi_stop_share=share(chi >= on_limit, chi_ok),
        upsilon_stop_share=share(ups >= on_limit, ups_ok),
        stop_share=share(on_stop, either_ok),
        rotor_saturation_share=saturation,
        energy_j=energy,
        mean_power_w=mean_power,
        est_pos_rms_m=est_rms,
        est_pos_max_m=est_max,
        est_pos_rms_north_m=est_rms_axes[0],
        est_pos_rms_east_m=est_rms_axes[1],
        est_pos_rms_down_m=est_rms_axes[2],
        est_vel_rms_m_s=vel_rms,
        est_roll_rms_rad=_rms(att_err[:, 0]),
        est_pitch_rms_rad=_rms(att_err[:, 1]),
        est_yaw_rms_rad=_rms(att_err[:, 2]),
        est_att_max_rad=_max_abs(att_err),
    )
    log.debug("metrics over %.2f s (%d samples): RMS %.4f m, max %.4f m", metrics.window_s, metrics.n_samples, pos_rms, pos_max)
    return metrics
