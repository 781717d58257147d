"""Any recorded flight as the recorder's table: from a .tlog, a .ulg, a recorder CSV or a run folder.

:func:`load_flight` recognises the file by its content (ULog magic, the CSV header, MAVLink
frames), not its name, and returns a :class:`FlightData` whose ``table`` has the columns of
:data:`gcs.recorder.COLUMNS` (NaN where the file has no such data), so that
:mod:`gcs.metrics`, :mod:`gcs.plots` and :mod:`gcs.animate` treat every source alike:

* a CSV is read as it is;
* a .tlog is replayed through :class:`gcs.recorder.Recorder` (the same tabulation as when it
  was flown, at 50 Hz of vehicle time);
* a ULog (the autopilot's or the ground station's) is sampled and held on the times of its
  ``vehicle_local_position`` (else its ground truth): PX4 topics and this vehicle's own
  (docs/logs.md). Its ``figure8_reference`` topic, when present, gives the manoeuvre window.

A folder is searched for ``flight.csv``, ``flight.ulg``, ``flight.tlog`` (in that order), else
its newest ``*.ulg`` (an autopilot ``--log-dir``). A file that holds no flight, is not one
of these formats or is damaged beyond reading raises :class:`FlightDataError`.
"""

from __future__ import annotations

import logging
import math
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .recorder import COLUMNS, load_table
from .ulog_reader import UlogReadError, read_ulog

__all__ = ["FlightData", "FlightDataError", "find_flight_file", "load_flight"]

log = logging.getLogger(__name__)

#: PX4 custom_mode (main << 16 | sub << 24) of each vehicle_status.nav_state this stack writes.
_CUSTOM_MODE = {3: (4 << 16) | (4 << 24), 4: (4 << 16) | (3 << 24), 5: (4 << 16) | (5 << 24), 14: 6 << 16,
                17: (4 << 16) | (2 << 24), 18: (4 << 16) | (6 << 24)}


class FlightDataError(ValueError):
    """The file is not a flight recording this ground station can read."""


@dataclass
class FlightData:
    """A recorded flight.

    Attributes
    ----------
    path : pathlib.Path
        The file read.
    kind : str
        ``"csv"``, ``"tlog"`` or ``"ulg"``.
    table : dict of numpy.ndarray
        The recorder's columns (:data:`gcs.recorder.COLUMNS`).
    manoeuvre, window : tuple of float or None
        Vehicle-time span of the figure-8 and of its full-amplitude part, when the file says.
    notes : list of str
        What the reader had to tolerate (a cut-off file, corrupt messages).
    """

    path: Path
    kind: str
    table: dict
    manoeuvre: tuple[float, float] | None = None
    window: tuple[float, float] | None = None
    notes: list = field(default_factory=list)

    @property
    def duration_s(self) -> float:
        """Vehicle time the table spans."""
        t = self.table["time_s"]
        return float(t[-1] - t[0]) if t.size else 0.0


def find_flight_file(path: str | Path) -> Path:
    """The recording to read for ``path`` (a file, or a run or log folder).

    Raises
    ------
    FlightDataError
        If ``path`` does not exist or a folder holds no recording.
    """
    path = Path(path)
    if path.is_dir():
        for name in ("flight.csv", "flight.ulg", "flight.tlog"):
            if (path / name).is_file():
                return path / name
        logs = sorted(path.glob("*.ulg"), key=lambda p: p.stat().st_mtime)
        if logs:
            return logs[-1]
        raise FlightDataError(f"{path} holds no flight recording (flight.csv, flight.ulg, flight.tlog or *.ulg)")
    if not path.is_file():
        raise FlightDataError(f"{path}: no such file or folder")
    return path


def _sniff(path: Path) -> str:
    with open(path, "rb") as f:
        head = f.read(64)
    if head.startswith(b"ULog"):
        return "ulg"
    if head.startswith(b"time_s,"):
        return "csv"
    if not head:
        raise FlightDataError(f"{path} is empty")
    return "tlog"


def load_flight(path: str | Path) -> FlightData:
    """Read a recorded flight (see the module docstring).

    Raises
    ------
    FlightDataError
        If it is not a readable flight recording.
    """
    path = find_flight_file(path)
    kind = _sniff(path)
    try:
        if kind == "csv":
            data = FlightData(path, kind, load_table(path))
        elif kind == "ulg":
            data = _from_ulog(path)
        else:
            data = _from_tlog(path)
    except (UlogReadError, ValueError) as exc:
        if isinstance(exc, FlightDataError):
            raise
        raise FlightDataError(f"{path}: {exc}") from exc
    except OSError as exc:
        raise FlightDataError(f"cannot read {path}: {exc.strerror or exc}") from exc
    table = data.table
    if "time_s" not in table or table["time_s"].size < 2:
        raise FlightDataError(f"{path} holds no flight data (fewer than two samples)")
    pos = [c for c in ("truth_x_m", "est_x_m") if c in table and np.isfinite(table[c]).any()]
    if not pos:
        raise FlightDataError(f"{path} holds no vehicle position (neither ground truth nor estimate)")
    for name in COLUMNS:
        table.setdefault(name, np.full(table["time_s"].size, np.nan))
    return data


# ---------------------------------------------------------------------------------- tlog
def _from_tlog(path: Path) -> FlightData:
    from pymavlink import mavutil

    from .recorder import Recorder

    try:
        conn = mavutil.mavlink_connection(str(path), dialect="common", robust_parsing=True)
    except Exception as exc:  # pymavlink raises anything on a foreign file
        raise FlightDataError(f"{path} is not a MAVLink telemetry log: {exc}") from exc
    good = bad = 0
    with tempfile.TemporaryDirectory() as tmp:
        rec = Recorder(tmp, rate_hz=50.0, ulog=False)
        try:
            while True:
                try:
                    msg = conn.recv_msg()
                except Exception:  # a damaged frame pymavlink cannot even skip
                    bad += 1
                    if bad > 1000:
                        break
                    continue
                if msg is None:
                    break
                if msg.get_type() == "BAD_DATA":
                    bad += 1
                    continue
                good += 1
                rec.record(msg, timestamp_s=getattr(msg, "_timestamp", None) or 0.0)
        finally:
            rec.close()
            conn.close()
        table = rec.table()
    if good == 0:
        raise FlightDataError(f"{path} is not a MAVLink telemetry log (no valid MAVLink message in it)")
    data = FlightData(path, "tlog", table)
    if bad:
        data.notes.append(f"{bad} unreadable stretch(es) of the .tlog skipped")
    return data


# ---------------------------------------------------------------------------------- ulog
def _euler(q0, q1, q2, q3):
    roll = np.arctan2(2.0 * (q0 * q1 + q2 * q3), 1.0 - 2.0 * (q1 * q1 + q2 * q2))
    pitch = np.arcsin(np.clip(2.0 * (q0 * q2 - q3 * q1), -1.0, 1.0))
    yaw = np.arctan2(2.0 * (q0 * q3 + q1 * q2), 1.0 - 2.0 * (q2 * q2 + q3 * q3))
    return roll, pitch, yaw


def _held(t_us: np.ndarray, source_t: np.ndarray, values: np.ndarray) -> np.ndarray:
    """Sample and hold ``values`` (at ``source_t``) at ``t_us``; NaN before the first sample."""
    idx = np.searchsorted(source_t, t_us, side="right") - 1
    out = values.astype(float)[np.clip(idx, 0, None)]
    out[idx < 0] = np.nan
    return out


def _from_ulog(path: Path) -> FlightData:
    u = read_ulog(path)
    base = next((name for name in ("vehicle_local_position", "vehicle_local_position_groundtruth") if u.has(name)),
                None)
    if base is None:
        raise FlightDataError(f"{path} has no vehicle_local_position (nor ground truth): not a flight log")
    t_us = u.topic(base)["timestamp"]
    tab: dict[str, np.ndarray] = {"time_s": t_us * 1e-6}

    def take(topic: str, mapping: dict) -> dict | None:
        if not u.has(topic):
            return None
        d = u.topic(topic)
        for column, fieldname in mapping.items():
            if fieldname in d:
                tab[column] = _held(t_us, d["timestamp"], d[fieldname])
        return d

    take("vehicle_local_position", {f"est_{a}_m": a for a in "xyz"} | {f"est_v{a}_m_s": f"v{a}" for a in "xyz"})
    if u.has("vehicle_attitude"):
        q = u.topic("vehicle_attitude")
        for column, angle in zip(("est_roll_rad", "est_pitch_rad", "est_yaw_rad"),
                                 _euler(*(q[f"q[{i}]"].astype(float) for i in range(4)))):
            tab[column] = _held(t_us, q["timestamp"], angle)
    take("vehicle_local_position_groundtruth",
         {f"truth_{a}_m": a for a in "xyz"} | {f"truth_v{a}_m_s": f"v{a}" for a in "xyz"})
    if u.has("vehicle_attitude_groundtruth"):
        q = u.topic("vehicle_attitude_groundtruth")
        for column, angle in zip(("truth_roll_rad", "truth_pitch_rad", "truth_yaw_rad"),
                                 _euler(*(q[f"q[{i}]"].astype(float) for i in range(4)))):
            tab[column] = _held(t_us, q["timestamp"], angle)
    if take("trajectory_setpoint", {"ref_x_m": "position[0]", "ref_y_m": "position[1]",
                                    "ref_z_m": "position[2]"}) is None:
        take("vehicle_local_position_setpoint", {"ref_x_m": "x", "ref_y_m": "y", "ref_z_m": "z"})
    if take("moving_mass", {"chi_m": "chi_m", "upsilon_m": "upsilon_m"}) is None:
        take("actuator_outputs", {"chi_m": "output[2]", "upsilon_m": "output[3]"})
    if take("rotor_speed", {"rotor1_rad_s": "omega1_rad_s", "rotor2_rad_s": "omega2_rad_s"}) is None:
        take("actuator_outputs", {"rotor1_rad_s": "output[0]", "rotor2_rad_s": "output[1]"})
    if u.has("vehicle_status"):
        s = u.topic("vehicle_status")
        armed = (s["arming_state"] == 2).astype(float)
        tab["armed"] = _held(t_us, s["timestamp"], armed)
        custom = np.array([_CUSTOM_MODE.get(int(v), math.nan) for v in s["nav_state"]], dtype=float)
        tab["custom_mode"] = _held(t_us, s["timestamp"], custom)
    data = FlightData(path, "ulg", tab)
    if u.has("figure8_reference"):
        f8 = u.topic("figure8_reference")
        active = f8["active"] == 1
        if active.any():
            t = f8["timestamp"][active] * 1e-6
            data.manoeuvre = (float(t[0]), float(t[-1]))
            full = active & (f8["envelope"] >= 1.0 - 1e-6)
            if full.any():
                tf = f8["timestamp"][full] * 1e-6
                data.window = (float(tf[0]), float(tf[-1]))
    if u.truncated:
        data.notes.append("the file ends inside a message (a cut-off log); the partial message was dropped")
    if u.corrupt:
        data.notes.append(f"{u.corrupt} corrupt message(s) skipped")
    return data
