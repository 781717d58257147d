"""Flight recording: a MAVLink telemetry log (.tlog) and a time-aligned table (CSV).

Every message handed to :meth:`Recorder.record` goes verbatim into ``<name>.tlog`` in the
format MAVProxy and QGroundControl write, so pymavlink's ``mavlogdump.py``, MAVExplorer and
``mavutil.mavlink_connection`` read it: each record is the 8-byte big-endian count of
microseconds since the Unix epoch (wall clock at reception; the two low bits carry the link
number as in MAVProxy: 0 for received messages, 3 for sent ones) followed by the raw MAVLink
frame, ``msg.get_msgbuf()``.

The vehicle's messages also update the *table*, ``<name>.csv``: one row every
``1 / rate_hz`` seconds of vehicle time (``time_boot_ms`` / ``time_usec``), each column
holding the latest value received at or before the row's time (sample-and-hold; empty
before the first value). Columns are in :data:`COLUMNS`; frames are NED (world) and FRD
(body), angles in radians, the ground truth converted from HIL_STATE_QUATERNION around a
given home with :func:`firmware_py.interface.geodesy.geodetic_to_ned`. Rows are written as they are
complete and both files are flushed at least once per second of wall time and of vehicle
time, so a crash loses at most the last second.

With ``ulog`` (the default) the vehicle's messages also go into ``<name>.ulg``, a ULog file
of the same topics as the autopilot's flight log (:class:`gcs.ulog_recorder.GcsUlog`), for
PlotJuggler and Flight Review.
"""

from __future__ import annotations

import contextlib
import csv
import logging
import math
import struct
import time
from pathlib import Path
from typing import Any, Iterable, Mapping

import numpy as np

from firmware_py.interface.geodesy import Home, geodetic_to_ned

__all__ = ["ACTUATOR_OUTPUT_MAP", "COLUMNS", "Recorder", "RecorderError", "as_table", "load_table"]

log = logging.getLogger(__name__)

#: ACTUATOR_OUTPUT_STATUS.actuator index of each actuator column: the autopilot sends the
#: commanded values in [0:4] and the measured ones (ESC telemetry, servo potentiometers) in
#: [4:8] (docs/gcs.md); the table records the measured ones, as the paper's Figs. 7 and 9
#: plot the masses' actual displacement. SI units. Change it here only.
ACTUATOR_OUTPUT_MAP: dict[str, int] = {
    "rotor1_rad_s": 4,
    "rotor2_rad_s": 5,
    "chi_m": 6,
    "upsilon_m": 7,
}

#: Table columns, in CSV order.
COLUMNS: tuple[str, ...] = (
    "time_s",
    "ref_x_m", "ref_y_m", "ref_z_m",
    "est_x_m", "est_y_m", "est_z_m",
    "est_vx_m_s", "est_vy_m_s", "est_vz_m_s",
    "est_roll_rad", "est_pitch_rad", "est_yaw_rad",
    "truth_x_m", "truth_y_m", "truth_z_m",
    "truth_vx_m_s", "truth_vy_m_s", "truth_vz_m_s",
    "truth_roll_rad", "truth_pitch_rad", "truth_yaw_rad",
    *ACTUATOR_OUTPUT_MAP,
    "custom_mode", "base_mode", "armed",
    "mission_seq",
)

_MAV_TYPE_GCS = 6
_MAV_AUTOPILOT_INVALID = 8
_MAV_MODE_FLAG_SAFETY_ARMED = 128
#: POSITION_TARGET_LOCAL_NED type_mask bits that mark x, y, z as ignored.
_IGNORE_POSITION_BITS = (1, 2, 4)
#: A time_usec at or above this (about the year 2001 in Unix microseconds) is wall-clock time.
_EPOCH_USEC = 10**15
#: A vehicle clock that runs back by more than this is taken as a restart.
_CLOCK_RESET_S = 5.0
_LINK_SENT = 3
_VALUE_COLUMNS = COLUMNS[1:]  # a row's values, after its time
_TLOG_TIME = struct.Struct(">Q")  # a .tlog record's timestamp, big-endian microseconds


class RecorderError(Exception):
    """Recording failed (output folder missing or unwritable, disk full).

    Attributes
    ----------
    path : pathlib.Path
        The file or folder that could not be written.
    """

    def __init__(self, message: str, path: Path) -> None:
        super().__init__(message)
        self.path = path


def _quaternion_to_euler(w: float, x: float, y: float, z: float) -> tuple[float, float, float]:
    """ZYX (roll, pitch, yaw) of a scalar-first body-to-NED quaternion."""
    roll = math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    s = max(-1.0, min(1.0, 2.0 * (w * y - z * x)))
    yaw = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return roll, math.asin(s), yaw


def _format(value: Any) -> str:
    if value is None:
        return ""
    if isinstance(value, int):
        return str(value)
    if not math.isfinite(value):
        return ""
    return f"{value:.9g}"


class Recorder:
    """Writes a .tlog of all messages and a sample-and-hold CSV table of the vehicle's state.

    Parameters
    ----------
    out_dir : str or path-like
        Output folder, created if missing.
    home : firmware_py.interface.geodesy.Home, optional
        Origin of the NED frame for the ground truth; must be the vehicle's local origin
        (default: :class:`~firmware_py.interface.geodesy.Home`'s default, the SITL's).
    rate_hz : float
        Table rows per second of vehicle time.
    name : str
        File stem: ``<name>.tlog`` and ``<name>.csv`` (overwritten if present).
    system_id : int, optional
        Only this MAVLink system updates the table (default: any system); the .tlog gets all.
    flush_interval_s : float
        Longest time, wall clock or vehicle, between flushes.
    max_gap_s : float
        Longest vehicle-time gap between messages that is filled with held rows.
    keep_rows : bool
        Keep the rows in memory for :meth:`table`.
    ulog : bool
        Also write ``<name>.ulg`` (docs/logs.md).

    Raises
    ------
    RecorderError
        If the folder or the files cannot be created.

    Notes
    -----
    Not thread-safe: call it from one thread. Messages are expected in the order the vehicle
    sent them; one that arrives late is held from the next row on. A longer telemetry gap
    leaves a gap in the table, and a vehicle clock restart continues the table's time
    where it stopped.
    """

    def __init__(
        self,
        out_dir: str | Path,
        *,
        home: Home | None = None,
        rate_hz: float = 50.0,
        name: str = "flight",
        system_id: int | None = None,
        flush_interval_s: float = 1.0,
        max_gap_s: float = 1.0,
        keep_rows: bool = True,
        ulog: bool = True,
    ) -> None:
        if not (math.isfinite(rate_hz) and rate_hz > 0.0):
            raise ValueError(f"rate_hz must be positive, got {rate_hz!r}")
        if not (math.isfinite(flush_interval_s) and flush_interval_s > 0.0):
            raise ValueError(f"flush_interval_s must be positive, got {flush_interval_s!r}")
        self.out_dir = Path(out_dir)
        self.home = home if home is not None else Home()
        self.rate_hz = float(rate_hz)
        self.system_id = system_id
        self.flush_interval_s = float(flush_interval_s)
        self.max_gap_s = float(max_gap_s)
        self.tlog_path = self.out_dir / f"{name}.tlog"
        self.csv_path = self.out_dir / f"{name}.csv"
        self.ulog_path = self.out_dir / f"{name}.ulg" if ulog else None
        self._ulog = None
        self.messages_written = 0
        self.rows_written = 0
        self._rows: list[tuple] | None = [] if keep_rows else None
        self._state: dict[str, Any] = dict.fromkeys(COLUMNS[1:])
        self._clock: float | None = None
        self._offset_s = 0.0
        self._next_k = 0
        self._last_flush_clock = 0.0
        self._last_flush_wall = time.monotonic()
        self._warned: set[str] = set()
        self._error: RecorderError | None = None
        self._closed = False
        try:
            self.out_dir.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise RecorderError(f"cannot create output folder {self.out_dir}: {exc.strerror or exc}", self.out_dir) from exc
        self._tlog = self._open(self.tlog_path, "wb")
        try:
            self._csv_file = self._open(self.csv_path, "w", newline="", encoding="utf-8")
        except RecorderError:
            self._tlog.close()
            raise
        self._csv = csv.writer(self._csv_file, lineterminator="\n")
        if self.ulog_path is not None:
            from .ulog_recorder import GcsUlog

            self._ulog = GcsUlog(self.ulog_path, self.home)
        self._write(self.csv_path, self._csv.writerow, COLUMNS)
        log.info("recording to %s and %s", self.tlog_path, self.csv_path)

    @staticmethod
    def _open(path: Path, mode: str, **kwargs: Any):
        try:
            return open(path, mode, **kwargs)
        except OSError as exc:
            raise RecorderError(f"cannot open {path} for writing: {exc.strerror or exc}", path) from exc

    # ------------------------------------------------------------------ public API
    def record(self, msg: Any, *, timestamp_s: float | None = None, outgoing: bool = False) -> None:
        """Log one MAVLink message and, if it is the vehicle's, update the table.

        Parameters
        ----------
        msg : pymavlink MAVLink_message
            A parsed or packed message (``get_msgbuf()`` must hold its frame).
        timestamp_s : float, optional
            Unix time of reception for the .tlog (default: ``msg._timestamp``, else now).
        outgoing : bool
            A message this ground station sent: logged on link 3, not tabulated.

        Raises
        ------
        RecorderError
            On a write error (after flushing what it can), or after an earlier one.
        ValueError
            If the message has no frame bytes (it was never packed).
        """
        if self._error is not None or self._closed:
            self._check_open()
        mtype = msg.get_type()
        if mtype == "BAD_DATA":
            return
        frame = msg.get_msgbuf()
        if not frame:
            raise ValueError(f"{mtype} has no frame bytes; pack it with msg.pack(mav) first")
        if timestamp_s is None:
            timestamp_s = getattr(msg, "_timestamp", None) or time.time()
        usec = (int(timestamp_s * 1.0e6) & ~3) | (_LINK_SENT if outgoing else 0)
        try:
            self._tlog.write(_TLOG_TIME.pack(usec) + frame)
        except OSError as exc:
            self._fail(self.tlog_path, exc)
        self.messages_written += 1
        if not outgoing and (self.system_id is None or msg.get_srcSystem() == self.system_id):
            handler = _HANDLERS.get(mtype)
            if handler is not None:
                self._tabulate(msg, handler)
            if self._ulog is not None:
                self._write(self.ulog_path, self._ulog.record, msg)
        self._maybe_flush()

    def record_all(self, msgs: Iterable[Any]) -> None:
        """:meth:`record` each received message of an iterable, in order."""
        for msg in msgs:
            self.record(msg)

    def flush(self) -> None:
        """Push both files to the operating system.

        Raises
        ------
        RecorderError
            On a write error.
        """
        self._check_open()
        self._write(self.tlog_path, self._tlog.flush)
        self._write(self.csv_path, self._csv_file.flush)
        if self._ulog is not None:
            self._write(self.ulog_path, self._ulog.flush)
        self._last_flush_wall = time.monotonic()
        if self._clock is not None:
            self._last_flush_clock = self._clock

    def close(self) -> None:
        """Write the row due at the last vehicle time, flush and close both files.

        Idempotent; after an earlier write error it only releases the files.

        Raises
        ------
        RecorderError
            If the final write fails.
        """
        if self._closed:
            return
        try:
            if self._error is None:
                if self._clock is not None:
                    self._emit_until(self._clock, inclusive=True)
                self.flush()
        finally:
            self._release()
        log.info("recorded %d messages and %d rows", self.messages_written, self.rows_written)

    def table(self) -> dict[str, np.ndarray]:
        """The rows written so far as float arrays by column name (NaN where empty).

        Raises
        ------
        RuntimeError
            If the recorder was made with ``keep_rows=False``.
        """
        if self._rows is None:
            raise RuntimeError("this Recorder does not keep rows; read its CSV with load_table()")
        data = np.array(
            [[np.nan if v is None else float(v) for v in row] for row in self._rows], dtype=float
        ).reshape(-1, len(COLUMNS))
        return {name: data[:, i].copy() for i, name in enumerate(COLUMNS)}

    @property
    def closed(self) -> bool:
        """True once :meth:`close` ran or a write error stopped the recorder."""
        return self._closed

    def __enter__(self) -> "Recorder":
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    # ------------------------------------------------------------------ internals
    def _check_open(self) -> None:
        if self._error is not None:
            raise RecorderError(f"recorder stopped after an earlier error: {self._error}", self._error.path)
        if self._closed:
            raise RecorderError(f"recorder for {self.out_dir} is closed", self.out_dir)

    def _write(self, path: Path, func, *args: Any) -> None:
        try:
            func(*args)
        except OSError as exc:
            self._fail(path, exc)

    def _fail(self, path: Path, exc: OSError) -> None:
        self._error = RecorderError(f"cannot write {path}: {exc.strerror or exc}", path)
        log.error("%s; flushing what can be saved and stopping the recording", self._error)
        for handle in (self._tlog, getattr(self, "_csv_file", None)):
            if handle is not None:
                with contextlib.suppress(OSError, ValueError):
                    handle.flush()
        self._release()
        raise self._error from exc

    def _release(self) -> None:
        self._closed = True
        if self._ulog is not None:
            with contextlib.suppress(OSError, ValueError):
                self._ulog.close()
        for handle in (self._tlog, getattr(self, "_csv_file", None)):
            if handle is not None:
                with contextlib.suppress(OSError, ValueError):
                    handle.close()

    def _maybe_flush(self) -> None:
        due_clock = self._clock is not None and self._clock - self._last_flush_clock >= self.flush_interval_s
        if due_clock or time.monotonic() - self._last_flush_wall >= self.flush_interval_s:
            self.flush()

    def _warn_once(self, key: str, message: str, *args: Any) -> None:
        if key not in self._warned:
            self._warned.add(key)
            log.warning(message, *args)

    def _vehicle_time(self, msg: Any) -> float | None:
        ms = getattr(msg, "time_boot_ms", None)
        if ms is not None:
            return ms / 1000.0
        usec = getattr(msg, "time_usec", None)
        if usec is None:
            return None
        if usec >= _EPOCH_USEC:
            self._warn_once(
                "epoch", "%s carries Unix time in time_usec; stamping it with the vehicle's boot time", msg.get_type()
            )
            return None
        return usec / 1.0e6

    def _advance(self, t_vehicle: float) -> None:
        t = t_vehicle + self._offset_s
        if self._clock is None:
            self._clock = t
            self._last_flush_clock = t
            self._next_k = math.ceil(t * self.rate_hz - 1e-9)
            return
        if t < self._clock - _CLOCK_RESET_S:
            log.warning("vehicle clock went back from %.3f s to %.3f s; continuing the table", self._clock, t)
            self._offset_s += self._clock - t
            t = self._clock
        if t <= self._clock:
            return
        if t - self._clock > self.max_gap_s:
            self._emit_until(self._clock, inclusive=True)
            log.warning("no telemetry for %.2f s of vehicle time (%.3f s to %.3f s)", t - self._clock, self._clock, t)
            self._next_k = math.ceil(t * self.rate_hz - 1e-9)
        else:
            self._emit_until(t, inclusive=False)
        self._clock = t

    def _emit_until(self, t: float, *, inclusive: bool) -> None:
        values: tuple | None = None
        while True:
            t_row = self._next_k / self.rate_hz
            if t_row > t or (t_row == t and not inclusive):
                return
            if values is None:
                state = self._state
                values = tuple(state[c] for c in _VALUE_COLUMNS)
                line = [_format(v) for v in values]
            self._write(self.csv_path, self._csv.writerow, [f"{t_row:.6f}", *line])
            if self._rows is not None:
                self._rows.append((t_row, *values))
            self.rows_written += 1
            self._next_k += 1

    def _tabulate(self, msg: Any, handler) -> None:
        updates = handler(self, msg)
        if updates is None:
            return
        t = self._vehicle_time(msg)
        if t is not None:
            self._advance(t)
        self._state.update(updates)

    # one per message type: the columns it sets, or None to ignore the message
    def _on_position_target(self, m: Any) -> dict[str, Any]:
        if m.coordinate_frame != 1:
            self._warn_once("frame", "POSITION_TARGET_LOCAL_NED in frame %d, not LOCAL_NED; logged as is", m.coordinate_frame)
        return {
            col: (math.nan if m.type_mask & bit else float(value))
            for col, bit, value in zip(("ref_x_m", "ref_y_m", "ref_z_m"), _IGNORE_POSITION_BITS, (m.x, m.y, m.z))
        }

    def _on_local_position(self, m: Any) -> dict[str, Any]:
        return {
            "est_x_m": m.x, "est_y_m": m.y, "est_z_m": m.z,
            "est_vx_m_s": m.vx, "est_vy_m_s": m.vy, "est_vz_m_s": m.vz,
        }

    def _on_attitude(self, m: Any) -> dict[str, Any]:
        return {"est_roll_rad": m.roll, "est_pitch_rad": m.pitch, "est_yaw_rad": m.yaw}

    def _on_hil_state(self, m: Any) -> dict[str, Any]:
        north, east, down = geodetic_to_ned(self.home, m.lat * 1e-7, m.lon * 1e-7, m.alt * 1e-3)
        roll, pitch, yaw = _quaternion_to_euler(*m.attitude_quaternion)
        return {
            "truth_x_m": north, "truth_y_m": east, "truth_z_m": down,
            "truth_vx_m_s": m.vx * 0.01, "truth_vy_m_s": m.vy * 0.01, "truth_vz_m_s": m.vz * 0.01,
            "truth_roll_rad": roll, "truth_pitch_rad": pitch, "truth_yaw_rad": yaw,
        }

    def _on_actuator_output(self, m: Any) -> dict[str, Any]:
        return {col: float(m.actuator[i]) for col, i in ACTUATOR_OUTPUT_MAP.items()}

    def _on_heartbeat(self, m: Any) -> dict[str, Any] | None:
        if m.type == _MAV_TYPE_GCS or m.autopilot == _MAV_AUTOPILOT_INVALID:
            return None
        return {
            "custom_mode": int(m.custom_mode),
            "base_mode": int(m.base_mode),
            "armed": int(bool(m.base_mode & _MAV_MODE_FLAG_SAFETY_ARMED)),
        }

    def _on_mission_current(self, m: Any) -> dict[str, Any]:
        return {"mission_seq": int(m.seq)}

    def _on_global_origin(self, m: Any) -> None:
        north, east, down = geodetic_to_ned(self.home, m.latitude * 1e-7, m.longitude * 1e-7, m.altitude * 1e-3)
        if math.hypot(north, east) > 0.5 or abs(down) > 0.5:
            self._warn_once(
                "origin",
                "vehicle's GPS_GLOBAL_ORIGIN is (%.2f, %.2f, %.2f) m NED from the recorder's home; ground truth is off by that",
                north, east, down,
            )
        return None


_HANDLERS = {
    "POSITION_TARGET_LOCAL_NED": Recorder._on_position_target,
    "LOCAL_POSITION_NED": Recorder._on_local_position,
    "ATTITUDE": Recorder._on_attitude,
    "HIL_STATE_QUATERNION": Recorder._on_hil_state,
    "ACTUATOR_OUTPUT_STATUS": Recorder._on_actuator_output,
    "HEARTBEAT": Recorder._on_heartbeat,
    "MISSION_CURRENT": Recorder._on_mission_current,
    "GPS_GLOBAL_ORIGIN": Recorder._on_global_origin,
}


def load_table(path: str | Path) -> dict[str, np.ndarray]:
    """Read a recorder CSV (also one still being written) into float arrays by column.

    Empty cells become NaN; a truncated last line (a crash mid-write) is skipped.

    Raises
    ------
    ValueError
        If the file has no header or a cell is not a number.
    """
    path = Path(path)
    with open(path, newline="", encoding="utf-8") as f:
        reader = csv.reader(f)
        header = next(reader, None)
        if not header:
            raise ValueError(f"{path} is empty: no header line")
        rows = []
        for lineno, row in enumerate(reader, start=2):
            if len(row) != len(header):
                log.warning("%s:%d has %d cells, expected %d; skipped", path, lineno, len(row), len(header))
                continue
            try:
                rows.append([float(v) if v else math.nan for v in row])
            except ValueError as exc:
                raise ValueError(f"{path}:{lineno}: {exc}") from exc
    data = np.array(rows, dtype=float).reshape(-1, len(header))
    return {name: data[:, i].copy() for i, name in enumerate(header)}


def as_table(table: Mapping[str, Any] | str | Path) -> dict[str, np.ndarray]:
    """A table given as a mapping of columns or as a CSV path, as float arrays."""
    if isinstance(table, (str, Path)):
        return load_table(table)
    return {k: np.asarray(v, dtype=float) for k, v in table.items()}
