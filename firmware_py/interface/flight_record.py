"""The record of a scenario flight: one row per lockstep frame, half from each end.

The vehicle writes its half (:data:`VEHICLE_COLUMNS`: the ground truth each frame was sampled
from and the command that answered it), the autopilot its half (:data:`AUTOPILOT_COLUMNS`:
the reference, the estimate, the mode, the mission item and the active failsafes after its
step on that frame). In-process both halves stay in memory; two programs each write theirs
to a file (:meth:`ColumnLog.save`) and :func:`load_record` joins them. Either way
:class:`FlightRecord` holds the same numbers, bit for bit, and the metrics
(:mod:`gcs.campaign.analysis`) are a function of it alone.

Column names follow the ground station's recorder table (:data:`gcs.recorder.COLUMNS`: x
north, y east, z down) where they mean the same, so its metrics read both.
"""

from __future__ import annotations

import json
import math
from array import array
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

__all__ = [
    "AUTOPILOT_COLUMNS", "FAILSAFE_BITS", "FlightRecord", "ColumnLog", "MODE_CODES", "RecordError",
    "VEHICLE_COLUMNS", "failsafe_mask", "failsafe_names", "load_record", "record_paths", "save_record",
]

#: The vehicle's half: truth (frame centre, NED; ZYX Euler angles), true mass positions and rotor
#: speeds, the commanded actuators, whether the command was armed and the plant on the ground.
VEHICLE_COLUMNS = (
    "time_s", "truth_x_m", "truth_y_m", "truth_z_m", "truth_vx_m_s", "truth_vy_m_s", "truth_vz_m_s",
    "truth_roll_rad", "truth_pitch_rad", "truth_yaw_rad", "chi_m", "upsilon_m", "rotor1_rad_s", "rotor2_rad_s",
    "cmd_rotor1_rad_s", "cmd_rotor2_rad_s", "cmd_chi_m", "cmd_upsilon_m", "armed", "on_ground",
)
#: The autopilot's half: the frame time it stepped, the reference point, the estimate, the mode
#: (:data:`MODE_CODES`), the mission item being flown (-1: none) and the failsafe bits (:data:`FAILSAFE_BITS`).
AUTOPILOT_COLUMNS = (
    "ap_time_s", "ref_x_m", "ref_y_m", "ref_z_m", "est_x_m", "est_y_m", "est_z_m", "est_vx_m_s", "est_vy_m_s",
    "est_vz_m_s", "est_roll_rad", "est_pitch_rad", "est_yaw_rad", "mode", "mission_seq", "failsafes",
)
#: The commander's modes (their ``Mode.value``) as numbers; 99 for any other.
MODE_CODES = {"disarmed": 0, "armed-idle": 1, "takeoff": 2, "hold": 3, "mission": 4, "offboard": 5, "land": 6,
              "return": 7}
#: The commander's failsafes as bits (with the failures firmware_py.failure_detection declares); any other
#: name sets the last one.
FAILSAFE_BITS = {"link": 1, "battery-low": 2, "battery-critical": 4, "estimator": 8, "geofence": 16,
                 "servo1": 32, "servo2": 64, "motor1": 128, "motor2": 256, "motor1-degraded": 512,
                 "motor2-degraded": 1024, "gyro": 2048, "accel": 4096, "mag": 8192, "baro": 16384, "gps": 32768,
                 "vio": 65536, "battery-monitor": 131072, "other": 1 << 20}

_MAGIC = b"MMCREC1\n"


class RecordError(ValueError):
    """A record file is missing, malformed, or its halves do not belong together."""


def failsafe_mask(names) -> int:
    """The bits of a set of failsafe names."""
    mask = 0
    for name in names:
        mask |= FAILSAFE_BITS.get(name, FAILSAFE_BITS["other"])
    return mask


def failsafe_names(mask: int) -> list[str]:
    """The names of the bits set in ``mask``."""
    return [name for name, bit in FAILSAFE_BITS.items() if int(mask) & bit]


class ColumnLog:
    """Rows of float64 values with named columns, kept in memory; one ``extend`` per row.

    Parameters
    ----------
    columns : tuple of str
    """

    def __init__(self, columns: tuple[str, ...]) -> None:
        self.columns = tuple(columns)
        self.data = array("d")
        #: Append one row: ``log.extend((v0, v1, ...))`` with exactly ``len(columns)`` values.
        self.extend = self.data.extend

    @property
    def rows(self) -> int:
        """Complete rows held."""
        return len(self.data) // len(self.columns)

    def arrays(self) -> dict[str, np.ndarray]:
        """The columns as float64 arrays (copies)."""
        n = self.rows
        table = np.frombuffer(self.data, dtype=np.float64, count=n * len(self.columns)).reshape(n, len(self.columns))
        return {name: table[:, k].copy() for k, name in enumerate(self.columns)}

    def save(self, path: str | Path, meta: dict) -> Path:
        """Write the rows and ``meta`` (JSON-serialisable) to ``path``."""
        path = Path(path)
        header = json.dumps({"columns": list(self.columns), "meta": meta}).encode()
        with open(path, "wb") as f:
            f.write(_MAGIC + header + b"\n")
            self.data[:self.rows * len(self.columns)].tofile(f)
        return path

    @staticmethod
    def load(path: str | Path) -> tuple[dict[str, np.ndarray], dict]:
        """Read a file of :meth:`save`: (columns, meta).

        Raises
        ------
        RecordError
            If the file is missing or not a record.
        """
        path = Path(path)
        try:
            data = path.read_bytes()
        except OSError as exc:
            raise RecordError(f"cannot read record {path}: {exc.strerror or exc}") from None
        if not data.startswith(_MAGIC) or b"\n" not in data[len(_MAGIC):]:
            raise RecordError(f"{path}: not a flight record")
        end = data.index(b"\n", len(_MAGIC))
        try:
            header = json.loads(data[len(_MAGIC):end])
            columns = list(header["columns"])
        except (ValueError, KeyError, TypeError) as exc:
            raise RecordError(f"{path}: bad header ({exc})") from None
        body = data[end + 1:]
        n = len(body) // (8 * len(columns))
        table = np.frombuffer(body, dtype="<f8", count=n * len(columns)).reshape(n, len(columns))
        return {name: table[:, k].copy() for k, name in enumerate(columns)}, dict(header.get("meta") or {})


@dataclass
class FlightRecord:
    """A scenario flight: the per-frame columns of both halves and how the run ended.

    Attributes
    ----------
    columns : dict of str to ndarray
        :data:`VEHICLE_COLUMNS` and :data:`AUTOPILOT_COLUMNS`, one value per frame.
    ended_by : str
        ``"autopilot"`` (the script ended it; ``ok`` says whether it completed), ``"aborted"``
        (the script gave up), ``"vehicle"`` (the vehicle stopped it: flip, crash, wall clock),
        ``"duration"`` (the vehicle-time limit), ``"exception"`` (an error in either end).
    reason : str
        The text that goes with it.
    ok : bool
        The script completed its sequence.
    wall_s : float
        Wall-clock time of the flight (not part of the flight itself).
    """

    columns: dict[str, np.ndarray]
    ended_by: str
    reason: str = ""
    ok: bool = False
    wall_s: float = math.nan
    meta: dict = field(default_factory=dict)

    @property
    def frames(self) -> int:
        """Rows (lockstep frames) recorded."""
        return len(self.columns["time_s"])

    @property
    def sim_time_s(self) -> float:
        """Vehicle time of the last frame."""
        t = self.columns["time_s"]
        return float(t[-1]) if len(t) else 0.0

    @classmethod
    def join(cls, vehicle: dict[str, np.ndarray], autopilot: dict[str, np.ndarray], *, ended_by: str, reason: str = "",
             ok: bool = False, wall_s: float = math.nan, meta: dict | None = None) -> "FlightRecord":
        """Join the two halves, frame by frame.

        The autopilot may have stepped one frame more than the vehicle recorded (a run it
        aborted ends before the vehicle logs that frame): the rows are cut to the shorter half.

        Raises
        ------
        RecordError
            If a half lacks columns or the frames' times disagree.
        """
        for half, names in ((vehicle, VEHICLE_COLUMNS), (autopilot, AUTOPILOT_COLUMNS)):
            missing = [c for c in names if c not in half]
            if missing:
                raise RecordError(f"record half lacks column(s) {', '.join(missing)}")
        n = min(len(vehicle["time_s"]), len(autopilot["ap_time_s"]))
        columns = {k: np.asarray(v[:n], dtype=np.float64) for k, v in vehicle.items()}
        columns.update({k: np.asarray(v[:n], dtype=np.float64) for k, v in autopilot.items()})
        if n and np.max(np.abs(columns["time_s"] - columns["ap_time_s"])) > 2e-6:
            k = int(np.argmax(np.abs(columns["time_s"] - columns["ap_time_s"]) > 2e-6))
            raise RecordError(f"the halves disagree at row {k}: vehicle t = {columns['time_s'][k]:.6f} s, "
                              f"autopilot t = {columns['ap_time_s'][k]:.6f} s")
        return cls(columns, ended_by, reason, ok, wall_s, dict(meta or {}))


def record_paths(prefix: str | Path) -> tuple[Path, Path]:
    """The files the two programs write for ``--record PREFIX``: (vehicle half, autopilot half)."""
    prefix = Path(prefix)
    return prefix.with_name(prefix.name + ".vehicle.rec"), prefix.with_name(prefix.name + ".autopilot.rec")


def load_record(prefix: str | Path) -> FlightRecord:
    """Join the halves two programs wrote with ``--record PREFIX`` (see :func:`record_paths`).

    The end of the run is the vehicle's (it ends the lockstep) unless the autopilot failed
    with an error or ended the run, whose own words are then taken (a vehicle only sees a
    STATUSTEXT of 50 characters).

    Raises
    ------
    RecordError
        If a half is missing or malformed.
    """
    vehicle_path, autopilot_path = record_paths(prefix)
    vehicle, vmeta = ColumnLog.load(vehicle_path)
    autopilot, ameta = ColumnLog.load(autopilot_path)
    ended_by, reason, ok = vmeta.get("ended_by", "exception"), vmeta.get("reason", ""), False
    if ameta.get("error"):
        ended_by, reason = "exception", ameta["error"]
    elif ended_by in ("autopilot", "aborted"):
        reason, ok = ameta.get("finish_reason") or reason, bool(ameta.get("finish_ok", False))
    return FlightRecord.join(vehicle, autopilot, ended_by=ended_by, reason=reason, ok=ok,
                             wall_s=float(vmeta.get("wall_s", math.nan)), meta={"vehicle": vmeta, "autopilot": ameta})


def save_record(record: FlightRecord, prefix: str | Path) -> tuple[Path, Path]:
    """Write a record as the two halves two programs write (``mmc-sitl --inprocess --record``).

    :func:`load_record` reads them back to an equal record.
    """
    vehicle_path, autopilot_path = record_paths(prefix)
    halves = []
    for names in (VEHICLE_COLUMNS, AUTOPILOT_COLUMNS):
        log = ColumnLog(names)
        table = np.column_stack([record.columns[c] for c in names]) if record.frames else np.zeros((0, len(names)))
        log.data.frombytes(np.ascontiguousarray(table, dtype=np.float64).tobytes())
        halves.append(log)
    exception = record.ended_by == "exception"
    halves[0].save(vehicle_path, {"ended_by": record.ended_by, "reason": record.reason, "wall_s": record.wall_s})
    halves[1].save(autopilot_path, {
        "finish_reason": record.reason if record.ended_by in ("autopilot", "aborted") else None,
        "finish_ok": record.ok, "error": record.reason if exception else None})
    return vehicle_path, autopilot_path
