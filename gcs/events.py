"""What went wrong in a flight, named from the recording: ground contact, masses on stops, flips.

:func:`flight_events` scans a recorder table (ground truth from HIL_STATE_QUATERNION, the
mass positions from ACTUATOR_OUTPUT_STATUS) over a span of vehicle time, normally the
whole figure-8 manoeuvre, and returns a :class:`FlightEvents`: time in ground contact,
the lowest height of the landing gear above the ground, the share of time with a mass on
its stop and when that first happened, and the first flip (|roll| or |pitch| past 90 deg).
:func:`failure_reason` turns them and the flight's status into one sentence in the order
things happened ("ground strike at t = 18.4 s, then masses on stops at t = 18.9 s, ...").

Geometry: the feet sit at the four frame corners (+-l/2, +-l/2 in the body x/y axes),
``gear_height_m`` below the frame centre (FRD); the ground is the plane ``down = 0`` of the
recorder's NED frame (the SITL's home on flat ground). Times in the sentence are counted
from ``t_zero`` (the start of the figure-8: the paper's t).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np

from .recorder import as_table

__all__ = ["CONTACT_TOLERANCE_M", "FLIP_ANGLE_RAD", "FlightEvents", "failure_reason", "flight_events",
           "gear_heights_m"]

#: A foot closer to the ground than this is in contact (the truth altitude is sent in mm).
CONTACT_TOLERANCE_M = 0.005
#: Past this roll or pitch the vehicle has flipped.
FLIP_ANGLE_RAD = math.pi / 2.0


@dataclass(frozen=True)
class FlightEvents:
    """Mechanism metrics of one flight over a span of vehicle time (NaN where not known).

    Attributes
    ----------
    t_start_s, t_end_s : float
        The span examined (table time).
    ground_contact_s : float
        Time with a foot on (within :data:`CONTACT_TOLERANCE_M` of) the ground.
    first_contact_s : float
        Table time of the first ground contact in the span (NaN: none).
    gear_min_height_m : float
        Lowest height of any foot above the ground (negative: pressed into it).
    mass_peak_m : float
        Largest mass displacement in the span.
    stop_share : float
        Share of the span with a mass within ``stop_tolerance_m`` of its stop.
    first_stop_s : float
        Table time a mass first reached a stop (NaN: never).
    flip_s : float
        Table time of the first |roll| or |pitch| > 90 deg (NaN: no flip).
    tilt_max_rad : float
        Largest tilt (angle of the body z axis from the vertical).
    """

    t_start_s: float
    t_end_s: float
    ground_contact_s: float
    first_contact_s: float
    gear_min_height_m: float
    mass_peak_m: float
    stop_share: float
    first_stop_s: float
    flip_s: float
    tilt_max_rad: float

    @property
    def flipped(self) -> bool:
        """True if the vehicle flipped in the span."""
        return math.isfinite(self.flip_s)

    def to_dict(self) -> dict[str, float | bool | None]:
        """JSON-ready values (None for NaN), with ``flipped``."""
        out: dict[str, float | bool | None] = {}
        for name in self.__dataclass_fields__:
            v = float(getattr(self, name))
            out[name] = v if math.isfinite(v) else None
        out["flipped"] = self.flipped
        return out


def gear_heights_m(north_east_down: np.ndarray, roll_pitch_yaw: np.ndarray, half_side_m: float,
                   gear_height_m: float) -> np.ndarray:
    """Height above the ground (``down = 0``) of the lowest of the four feet, per row.

    Parameters
    ----------
    north_east_down : array (n, 3)
        Frame-centre position, NED (m).
    roll_pitch_yaw : array (n, 3)
        ZYX Euler angles (rad).
    half_side_m, gear_height_m : float
        Feet at (+-half_side, +-half_side, gear_height) in FRD.
    """
    roll, pitch = roll_pitch_yaw[:, 0], roll_pitch_yaw[:, 1]
    # Down components of the body axes (third row of the body-to-NED matrix, ZYX): yaw drops out.
    r20 = -np.sin(pitch)
    r21 = np.sin(roll) * np.cos(pitch)
    r22 = np.cos(roll) * np.cos(pitch)
    deepest = north_east_down[:, 2] + half_side_m * (np.abs(r20) + np.abs(r21)) + gear_height_m * r22
    return -deepest


def _first(t: np.ndarray, hits: np.ndarray) -> float:
    idx = np.flatnonzero(hits)
    return float(t[idx[0]]) if idx.size else math.nan


def flight_events(table: Mapping[str, Any], *, t_start: float | None = None, t_end: float | None = None,
                  half_side_m: float = 0.2, gear_height_m: float = 0.12, travel_limit_m: float = 0.2,
                  stop_tolerance_m: float = 0.002) -> FlightEvents:
    """The mechanism metrics of a recorded flight between ``t_start`` and ``t_end`` (table time).

    Rows without ground truth are skipped (time shares count the rows that have it; the
    table is uniformly sampled). Without any truth in the span every value is NaN.
    """
    tab = as_table(table)
    t = tab.get("time_s", np.zeros(0))
    n = t.size
    lo = -math.inf if t_start is None else t_start
    hi = math.inf if t_end is None else t_end
    window = (t >= lo) & (t <= hi)

    def col(name: str) -> np.ndarray:
        return tab[name] if name in tab else np.full(n, np.nan)

    ned = np.column_stack([col("truth_x_m"), col("truth_y_m"), col("truth_z_m")])
    att = np.column_stack([col("truth_roll_rad"), col("truth_pitch_rad"), col("truth_yaw_rad")])
    ok = window & np.all(np.isfinite(ned), axis=1) & np.all(np.isfinite(att[:, :2]), axis=1)
    if not ok.any():
        nan = math.nan
        return FlightEvents(nan if t_start is None else t_start, nan if t_end is None else t_end,
                            nan, nan, nan, nan, nan, nan, nan, nan)
    tt = t[ok]
    heights = gear_heights_m(ned[ok], att[ok], half_side_m, gear_height_m)
    contact = heights <= CONTACT_TOLERANCE_M
    dt = float(np.median(np.diff(tt))) if tt.size > 1 else 0.0
    roll, pitch = att[ok, 0], att[ok, 1]
    flip = (np.abs(roll) > FLIP_ANGLE_RAD) | (np.abs(pitch) > FLIP_ANGLE_RAD)
    tilt = np.arccos(np.clip(np.cos(roll) * np.cos(pitch), -1.0, 1.0))
    chi, ups = np.abs(col("chi_m")), np.abs(col("upsilon_m"))
    mass_ok = window & (np.isfinite(chi) | np.isfinite(ups))
    on_stop = mass_ok & ((np.nan_to_num(chi) >= travel_limit_m - stop_tolerance_m)
                         | (np.nan_to_num(ups) >= travel_limit_m - stop_tolerance_m))
    stop_share = float(np.count_nonzero(on_stop) / np.count_nonzero(mass_ok)) if mass_ok.any() else math.nan
    return FlightEvents(
        t_start_s=float(tt[0]),
        t_end_s=float(tt[-1]),
        ground_contact_s=float(np.count_nonzero(contact) * dt),
        first_contact_s=_first(tt, contact),
        gear_min_height_m=float(np.min(heights)),
        mass_peak_m=float(np.nanmax(np.fmax(chi[mass_ok], ups[mass_ok]))) if mass_ok.any() else math.nan,
        stop_share=stop_share,
        first_stop_s=_first(t, on_stop),
        flip_s=_first(tt, flip),
        tilt_max_rad=float(np.max(tilt)),
    )


def failure_reason(events: FlightEvents, status: str = "ok", t_zero: float = 0.0) -> str:
    """One sentence naming what went wrong, in the order it happened; ``""`` for a clean flight.

    A flight failed if it touched the ground during the span, flipped, or stopped early
    (``status`` not ``"ok"``); masses on their stops are named only as part of such a
    failure (a brief saturation in a good flight is not one).

    Parameters
    ----------
    events : FlightEvents
    status : str
        The flight's status (``"ok"``, or why it stopped: a failsafe, a lost vehicle).
    t_zero : float
        Table time that counts as t = 0 in the sentence (the start of the figure-8).
    """
    failed = math.isfinite(events.first_contact_s) or events.flipped or status != "ok"
    if not failed:
        return ""
    found = []
    if math.isfinite(events.first_contact_s):
        found.append((events.first_contact_s, f"ground strike at t = {events.first_contact_s - t_zero:.1f} s "
                                              f"({events.ground_contact_s:.1f} s in contact)"))
    if math.isfinite(events.first_stop_s):
        found.append((events.first_stop_s, f"masses on stops at t = {events.first_stop_s - t_zero:.1f} s "
                                           f"({100.0 * events.stop_share:.1f} % of the time)"))
    if events.flipped:
        found.append((events.flip_s, f"flip at t = {events.flip_s - t_zero:.1f} s"))
    found.sort(key=lambda item: item[0])
    parts = [text for _, text in found]
    text = ", then ".join(parts)
    if status != "ok":
        text = f"{text}; the flight ended: {status}" if text else f"the flight ended: {status}"
    return text
