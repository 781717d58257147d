"""The two settings of the paper's experiment: the authors' simulation and this stack's realistic flight.

Both fly the paper's vertical figure-8 (east = sin w t, altitude = z0 + sin 2w t, w = 0.4
rad/s) on the two-process SITL with the estimator; they differ in how close they stay to
the authors' Simulink experiment (paper sec. 6, "initial condition in the origin"):

``authors``
    The whole experiment shifted up by :data:`AUTHORS_ORIGIN_ALTITUDE_M`: the airframe of
    the authors' model (``airframes/authors.toml``: a plain first-order servo without slew
    limit, no air drag); this autopilot's LQR takes off to the paper's origin and holds it
    for :data:`AUTHORS_SETTLE_S`; at t = 0 of the experiment the controller under test
    takes over (MIS_F8_CTRL, at the same control step as the reference starts) and the
    reference y = sin 0.4 t, z = 1.5 + sin 0.8 t (about the origin) starts abruptly, with
    no ramp, 1.5 m above the vehicle at rest. Metrics over :data:`AUTHORS_WINDOW_S` (one
    loop after the start transient); the run ends there, far above the ground. t = 0 is
    taken from the recorded reference's 1.5 m jump (:func:`refine_start`), and the
    vehicle's speed and offset from the origin at that instant are reported.
``realistic``
    Today's flight: take-off from the ground with the controller under test, the reference
    airframe (0.12 m gear, 0.4 m/s servo slew limit, body drag), a one-period amplitude
    ramp into one measured loop centred 1.5 m above the ground (its low point puts the frame
    centre 0.5 m up), the ramp-out and the landing.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from .flight import FlightOutcome
from .missions import Figure8Spec, figure8_spec, figure8_timing
from .report import SETTING_NAMES

__all__ = [
    "AUTHORS_ORIGIN_ALTITUDE_M", "AUTHORS_SETTLE_S", "AUTHORS_WINDOW_S", "PAPER_RISE_M", "SETTING_NAMES", "Setting",
    "airframe_file", "authors_setting", "make_setting", "realistic_setting", "refine_start", "start_state",
]

#: Height of the paper's origin above the ground in the ``authors`` setting (m): the lowest
#: point of the figure-8 is 10.5 m up, and the largest sag of the paper's controller (cond4,
#: 0.84 m) and its start transient stay many metres clear of the ground.
AUTHORS_ORIGIN_ALTITUDE_M = 10.0
#: The paper's figure-8 starts this far above the origin (z = 1.5 + sin 0.8 t at t = 0).
PAPER_RISE_M = 1.5
#: Hold at the origin before t = 0 (s): long enough for the LQR's take-off transient to die out.
AUTHORS_SETTLE_S = 4.0
#: The measured window of the ``authors`` setting, s after t = 0: the loop after 20 s.
AUTHORS_WINDOW_S = (20.0, 20.0 + 2.0 * math.pi / 0.4)


def airframe_file(name: str) -> Path:
    """Path of a packaged airframe file (``firmware_py/interface/airframes/<name>.toml``)."""
    path = Path(str(resources.files("firmware_py.interface").joinpath(f"airframes/{name}.toml")))
    if not path.is_file():
        raise FileNotFoundError(f"no packaged airframe {name!r} ({path})")
    return path


@dataclass(frozen=True)
class Setting:
    """How the runs of one setting are flown.

    Attributes
    ----------
    name : str
        One of :data:`SETTING_NAMES`.
    spec : Figure8Spec
        The mission.
    window_s : tuple of float
        The measured window, s from the start of the figure-8.
    airframe : str, optional
        ``mmc-sitl --airframe`` file (None: the reference airframe).
    takeoff_controller : str, optional
        The controller that takes off and settles; the one under test takes over at the
        figure-8 (MIS_F8_CTRL). None: the controller under test flies everything.
    stop_after_window : bool
        End each run after the measured window.
    params : mapping
        Parameters set before each flight, on top of the experiment's.
    description : tuple of str
        Lines for the report's method section.
    """

    name: str
    spec: Figure8Spec
    window_s: tuple[float, float]
    airframe: str | None = None
    takeoff_controller: str | None = None
    stop_after_window: bool = False
    params: Mapping[str, float] = field(default_factory=dict)
    description: tuple[str, ...] = ()


def authors_setting(omega_rad_s: float = 0.4, origin_altitude_m: float = AUTHORS_ORIGIN_ALTITUDE_M,
                    settle_s: float = AUTHORS_SETTLE_S,
                    window_s: tuple[float, float] | None = None) -> Setting:
    """The ``authors`` setting (see the module docstring)."""
    period = 2.0 * math.pi / omega_rad_s
    w0, w1 = window_s if window_s is not None else (20.0, 20.0 + period)
    loops = max(1, math.ceil((w1 + 0.5) / period))
    spec = figure8_spec(omega_rad_s=omega_rad_s, loops=loops, ramp_s=0.0, heading_deg=None,
                        centre_altitude_m=origin_altitude_m + PAPER_RISE_M, rise_m=PAPER_RISE_M, settle_s=settle_s,
                        end="hold")
    text = (
        f"Origin {origin_altitude_m:g} m above the ground (the whole experiment shifted up); airframe "
        "`authors.toml` (a plain first-order servo, tau 0.04 s, no slew limit; no air drag); this autopilot's LQR "
        f"takes off to the origin and holds it {settle_s:g} s; at t = 0 the controller under test takes over "
        "(MIS_F8_CTRL, at the control step the reference starts) and the reference east = sin "
        f"{omega_rad_s:g} t, altitude = origin + {PAPER_RISE_M:g} + sin {2 * omega_rad_s:g} t starts with no ramp.",
        f"Metrics over t = {w0:g}-{w1:.1f} s after the start (one loop after the start transient); "
        "the run ends there.",
    )
    return Setting("authors", spec, (float(w0), float(w1)), airframe=str(airframe_file("authors")),
                   takeoff_controller="lqr", stop_after_window=True, description=text)


def realistic_setting(omega_rad_s: float = 0.4, loops: int = 1, ramp_periods: float = 1.0,
                      stop_after_window: bool = False) -> Setting:
    """The ``realistic`` setting (see the module docstring)."""
    spec = figure8_spec(omega_rad_s=omega_rad_s, loops=loops, ramp_s=ramp_periods * 2.0 * math.pi / omega_rad_s,
                        heading_deg=None)
    ramp, steady, _ = figure8_timing(spec)
    text = (
        "Take-off from the ground with the controller under test; reference airframe (0.12 m gear, servo slew "
        f"limit 0.4 m/s, body drag); figure-8 centred {spec.centre_altitude_m:g} m above the ground with a "
        f"{ramp:.1f} s amplitude ramp-in and -out.",
        f"Metrics over the full-amplitude loop(s) ({steady:.1f} s after the ramp-in); "
        + ("the run ends there." if stop_after_window else "the run then flies the ramp-out and lands."),
    )
    return Setting("realistic", spec, (ramp, ramp + steady), stop_after_window=stop_after_window, description=text)


def make_setting(name: str, *, omega_rad_s: float = 0.4, loops: int = 1, ramp_periods: float = 1.0,
                 stop_after_window: bool = False) -> Setting:
    """The setting called ``name``; ValueError for an unknown one."""
    if name == "authors":
        return authors_setting(omega_rad_s)
    if name == "realistic":
        return realistic_setting(omega_rad_s, loops, ramp_periods, stop_after_window)
    raise ValueError(f"unknown setting {name!r}; known: {', '.join(SETTING_NAMES)}")


def refine_start(table: Mapping[str, np.ndarray], outcome: FlightOutcome, setting: Setting,
                 search_s: float = 3.0) -> FlightOutcome:
    """Put t = 0 of a run with the paper's start at the recorded reference's jump.

    The ground station learns that the figure-8 item started from MISSION_CURRENT, a little
    late; the reference (POSITION_TARGET_LOCAL_NED, 50 Hz) jumps up by the rise at the
    control step the item starts. The outcome's manoeuvre and window are moved to that
    instant: the first sample after the jump, less the time the curve took to rise to it.
    Unchanged without a rise or a jump.
    """
    if setting.spec.rise_m <= 0.0 or outcome.manoeuvre is None:
        return outcome
    t = table["time_s"]
    ref_d = table.get("ref_z_m")
    if ref_d is None:
        return outcome
    t_est = outcome.manoeuvre[0]
    near = np.flatnonzero((t >= t_est - search_s) & (t <= t_est + 1.0) & np.isfinite(ref_d))
    if near.size < 2:
        return outcome
    jumps = near[1:][np.diff(ref_d[near]) < -0.5 * setting.spec.rise_m]
    if jumps.size == 0:
        return outcome
    k = int(jumps[0])
    t0 = float(t[k])
    # The sample after the jump is late by tau, where the curve's second term, A2 sin(2 w tau), has risen by
    # (altitude now - altitude before - rise).
    spec = setting.spec
    rise_now = float(ref_d[k - 1] - ref_d[k]) - spec.rise_m
    if spec.amplitude_second_m > 0.0 and abs(rise_now) < spec.amplitude_second_m:
        t0 -= math.asin(rise_now / spec.amplitude_second_m) / (2.0 * spec.omega_rad_s)
    shift = t0 - t_est
    out = FlightOutcome(**outcome.__dict__)
    out.manoeuvre = (outcome.manoeuvre[0] + shift, outcome.manoeuvre[1] + shift)
    if outcome.window is not None:
        out.window = (outcome.window[0] + shift, outcome.window[1] + shift)
    return out


def start_state(table: Mapping[str, np.ndarray], t_zero: float) -> dict[str, Any]:
    """The vehicle at t = 0: truth speed (m/s) and offset from the reference point it held (m).

    Taken at the last sample before ``t_zero`` (the reference there is the origin).
    """
    t = table["time_s"]
    idx = np.flatnonzero(t < t_zero)
    nan = {"start_speed_m_s": math.nan, "start_offset_m": math.nan}
    if idx.size == 0:
        return nan
    k = int(idx[-1])
    try:
        v = np.array([table[f"truth_v{a}_m_s"][k] for a in "xyz"])
        p = np.array([table[f"truth_{a}_m"][k] for a in "xyz"])
        r = np.array([table[f"ref_{a}_m"][k] for a in "xyz"])
    except KeyError:
        return nan
    return {"start_speed_m_s": float(np.linalg.norm(v)), "start_offset_m": float(np.linalg.norm(p - r))}
