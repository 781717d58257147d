"""The flight logger: a link service that writes one ULog file per armed flight (as PX4's logger).

:class:`FlightLogger` is called after every autopilot step (:data:`firmware_py.hil_link.LinkService`).
Its per-frame cost is one comparison (and a look for a GNSS fix): every ``1 / SDLOG_RATE``
of vehicle time it samples the autopilot's state into the topics of
:mod:`firmware_py.interface.ulog_topics`, packs each into one DATA message and appends them to the
file's buffer. The file is flushed to the operating system at least once per second of
vehicle time and of wall time, so a killed process leaves a readable log (the last message
may be partial: readers skip it).

When a file is open is SDLOG_MODE's business: from arming to disarming (default), from
boot to disarming, or from boot to shutdown; a file per arming otherwise. Parameters are in
the definitions section with their declared defaults, and every later change goes into the
data section at its time; the commander's announcements (the STATUSTEXT of the ground
station) and the flight software's warnings go in as LOGGING messages. A log directory that
cannot be written is reported once and logging stays off: the flight goes on.
"""

from __future__ import annotations

import io
import logging
import math
import os
import platform
import re
import time
from datetime import datetime, timezone
from pathlib import Path

from firmware_py.interface.messages import ActuatorCommand, SensorFrame

from firmware_py.interface.ulog_topics import GROUP_DIVISOR, NAV_STATE, PROFILE_HIGH_RATE, topics_for
from firmware_py.interface.ulog import LOG_LEVELS, Batch, Topic, UlogWriter

__all__ = ["FlightLogger", "log_file_name"]

log = logging.getLogger(__name__)

_NAN = math.nan
_SEVERITY_LEVEL = {"info": LOG_LEVELS["info"], "warning": LOG_LEVELS["warning"], "critical": LOG_LEVELS["critical"]}
_FILE_RE = re.compile(r"^log_(\d+)_.*\.ulg$")
_BUFFER_BYTES = 64 * 1024
_PENDING_MAX = 200


def log_file_name(directory: Path, wall: datetime) -> Path:
    """The next file of ``directory``: ``log_NNN_YYYY-MM-DD_HH-MM-SS.ulg``, NNN one past the highest there."""
    highest = 0
    try:
        for entry in os.scandir(directory):
            m = _FILE_RE.match(entry.name)
            if m:
                highest = max(highest, int(m.group(1)))
    except OSError:
        pass
    return directory / f"log_{highest + 1:03d}_{wall.strftime('%Y-%m-%d_%H-%M-%S')}.ulg"


class _WarningHandler(logging.Handler):
    """Collects the flight software's warnings (other than the commander's, which come as events)."""

    def __init__(self, sink) -> None:
        super().__init__(logging.WARNING)
        self.sink = sink

    def emit(self, record: logging.LogRecord) -> None:
        if record.name.startswith("firmware_py.commander") or record.name.startswith(__name__):
            return
        level = LOG_LEVELS["error"] if record.levelno >= logging.ERROR else LOG_LEVELS["warning"]
        try:
            self.sink(level, f"{record.name.rsplit('.', 1)[-1]}: {record.getMessage()}")
        except Exception:  # a log record must never break the flight
            pass


class FlightLogger:
    """Writes ULog files of the flights of one autopilot.

    Parameters
    ----------
    log_dir : str or path-like
        Folder of the logs (created if missing).
    autopilot : firmware_py.autopilot.Autopilot
        Its parameters (SDLOG_*), commander, estimator and controller are read.
    system_id : int
        MAVLink system id, for vehicle_status.
    info : mapping, optional
        Extra INFORMATION key/values (strings), e.g. the airframe file.

    Attributes
    ----------
    files : list of pathlib.Path
        The log files written so far (the last may still be open).
    """

    def __init__(self, log_dir, autopilot, system_id: int = 1, info: dict | None = None) -> None:
        self.log_dir = Path(log_dir)
        self.autopilot = autopilot
        self.params = autopilot.params
        self.system_id = system_id
        self.extra_info = dict(info or {})
        self.files: list[Path] = []
        self.bytes_written = 0
        self._writer: UlogWriter | None = None
        self._stream = None
        self._broken = False
        self._next_us = 0
        self._tick = 0
        self._gps = None
        self._gps_logged = None
        self._pending: list[tuple[int, str]] = []
        self._param_changes: list[tuple[str, float]] = []
        self._last_status = None
        self._last_innov = None
        self._last_truth_us = -1
        self._truth_rates = None
        self._last_mass = None
        self._battery = None
        self._last_flush_us = 0
        self._last_flush_wall = 0.0
        self._t_us = 0
        af = autopilot.airframe
        self._b = af.thrust_coeff_n_s2 * af.rotor_efficiency
        self._max_thrust_n = af.max_thrust_n
        self._g = af.gravity_m_s2
        self._configure()
        self._static = self._static_info()
        from firmware_py.navigation.trajectory import Figure8

        self._figure8_type = Figure8
        self.params.subscribe(self._on_param)
        commander = autopilot.commander
        listeners = getattr(commander, "event_listeners", None)
        if listeners is not None:
            listeners.append(self._on_event)
        self._handler = _WarningHandler(self._queue_text)
        logging.getLogger("firmware_py").addHandler(self._handler)

    # ------------------------------------------------------------------ configuration
    def _configure(self) -> None:
        p = self.params
        self.mode = int(p["SDLOG_MODE"])
        self.profile = int(p["SDLOG_PROFILE"])
        self._period_us = int(round(1e6 / int(p["SDLOG_RATE"])))
        self._every_frame = bool(self.profile & PROFILE_HIGH_RATE)

    def _on_param(self, name: str, value: float) -> None:
        if name.startswith("SDLOG_"):
            self._param_changes.append((name, value))
            if self._writer is None:
                self._configure()  # a new profile or rate applies from the next file on
            return
        if self._writer is not None and len(self._param_changes) < _PENDING_MAX:
            self._param_changes.append((name, value))

    def _on_event(self, event) -> None:
        self._queue_text(_SEVERITY_LEVEL.get(event.severity, LOG_LEVELS["info"]), event.text)

    def _queue_text(self, level: int, text: str) -> None:
        if len(self._pending) < _PENDING_MAX:
            self._pending.append((level, text))

    # ------------------------------------------------------------------ the service
    def __call__(self, software, frame: SensorFrame, command: ActuatorCommand) -> None:
        t_us = frame.time_us
        if frame.gps is not None:
            self._gps = frame.gps
        if t_us < self._next_us:
            if self._every_frame and self._writer is not None:
                self._write_fast(software, frame, command, t_us)
            return
        self._next_us = t_us + self._period_us
        self._t_us = t_us
        self._tick += 1
        armed = self.autopilot.commander.mode.value != "disarmed"
        writer = self._writer
        mode = self.mode
        if writer is None:
            if self._broken or mode < 0 or not (armed or mode == 2 or (mode == 1 and not self.files)):
                self._pending.clear()
                return
            self._open(t_us)
            writer = self._writer
            if writer is None:
                return
        elif mode < 2 and not armed and self._was_armed:
            self._log_tick(software, frame, command, t_us)
            self.end_file()
            return
        self._was_armed = self._was_armed or armed
        self._log_tick(software, frame, command, t_us)

    def _log_tick(self, software, frame, command, t_us: int) -> None:
        try:
            self._write_tick(software, frame, command, t_us)
        except OSError as exc:
            self._fail(exc)
        except Exception:  # a fault of the logger must not stop the flight
            log.exception("flight log: sampling failed; logging is off for this run")
            self._broken = True
            self._release()

    # ------------------------------------------------------------------ files
    def _open(self, t_us: int) -> None:
        wall = datetime.now(timezone.utc)
        try:
            self.log_dir.mkdir(parents=True, exist_ok=True)
            path = log_file_name(self.log_dir, wall.astimezone())
            raw = open(path, "xb", buffering=0)
        except OSError as exc:
            log.error("flight log: cannot write into %s (%s); logging is off for this run", self.log_dir,
                      exc.strerror or exc)
            self._broken = True
            return
        self._stream = io.BufferedWriter(raw, _BUFFER_BYTES)
        self._writer = writer = UlogWriter(self._stream)
        self._configure()
        specs = topics_for(self.profile)
        self._topics = {s.topic.name: (Topic(s.topic.name, s.topic.fields[1:], s.topic.description), s)
                        for s in specs}
        self._was_armed = False
        self._last_status = None
        self._last_innov = None
        self._last_truth_us = -1
        self._truth_rates = None
        self._last_mass = None
        self._gps_logged = None
        self._param_changes.clear()
        self._tick = 0
        self._battery = None
        try:
            writer.start(t_us, self._info(wall), [t for t, _ in self._topics.values()], self._param_values())
            self._bind(writer)
            writer.sync()
            self._stream.flush()
        except OSError as exc:
            self._fail(exc)
            return
        self.files.append(path)
        self._last_flush_us = t_us
        self._last_flush_wall = time.monotonic()
        log.info("flight log: %s", path)

    def _bind(self, writer: UlogWriter) -> None:
        for topic, _ in self._topics.values():
            writer.add_topic(topic)
        t = self._topics
        get = lambda name: t[name][0] if name in t else None  # noqa: E731
        groups: dict[str, list[Topic]] = {"fast": [], "medium": [], "slow": [], "event": []}
        for topic, spec in t.values():
            groups[spec.group].append(topic)
        self._groups = groups
        self._fast_batch, self._fast_headers = _batch(t, _FAST)
        self._medium_batch, self._medium_headers = _batch(t, _MEDIUM)
        self._truth_batch, self._truth_headers = _batch(t, _TRUTH)
        self._tp = {name: get(name) for name in (
            "vehicle_local_position", "vehicle_attitude", "vehicle_angular_velocity", "sensor_combined",
            "actuator_outputs", "trajectory_setpoint", "vehicle_local_position_setpoint", "vehicle_attitude_setpoint",
            "vehicle_status", "battery_status", "vehicle_gps_position", "vehicle_local_position_groundtruth",
            "vehicle_attitude_groundtruth", "vehicle_angular_velocity_groundtruth", "estimator_innovations",
            "moving_mass", "rotor_speed", "control_allocation", "lqr_error", "figure8_reference")}

    def _static_info(self) -> list[tuple[str, object, str]]:
        """The information that does not change during the run (looked up once: it takes milliseconds)."""
        from importlib import metadata

        try:
            version = metadata.version("mmc-birotor")
        except metadata.PackageNotFoundError:
            version = "unknown"
        return [
            ("sys_name", "mmc-birotor", "char[]"),
            ("ver_sw", version, "char[]"),
            ("ver_hw", "SITL", "char[]"),
            ("sys_os_name", platform.system() or "unknown", "char[]"),
            ("sys_toolchain", f"{platform.python_implementation()} {platform.python_version()}", "char[]"),
            ("sys_uuid", f"mmc-birotor-{self.system_id}", "char[]"),
        ]

    def _info(self, wall: datetime) -> list[tuple[str, object, str]]:
        ap = self.autopilot
        info = [
            *self._static,
            ("time_ref_utc", 0, "int32_t"),
            ("log_start_utc", wall.isoformat(timespec="milliseconds"), "char[]"),
            ("airframe", getattr(ap.airframe, "name", "reference"), "char[]"),
            ("controller", "lqr" if int(self.params["SYS_CTRL_MODE"]) == 0 else "paper", "char[]"),
            ("home_lat_deg", float(ap.home.lat_deg), "double"),
            ("home_lon_deg", float(ap.home.lon_deg), "double"),
            ("home_alt_m", float(ap.home.alt_m), "double"),
        ]
        info += [(k, str(v), "char[]") for k, v in self.extra_info.items()]
        return info

    def _param_values(self) -> list[tuple[str, float, bool, float]]:
        store = self.params
        return [(name, store[name], d.kind == "int", d.default) for name, d in store.defs.items()]

    def _fail(self, exc: OSError) -> None:
        log.error("flight log: writing %s failed (%s); logging is off for this run",
                  self.files[-1] if self.files else self.log_dir, exc.strerror or exc)
        self._broken = True
        self._release()

    def _release(self) -> None:
        stream, self._stream, self._writer = self._stream, None, None
        if stream is not None:
            try:
                stream.close()
            except OSError:
                pass

    def flush(self) -> None:
        """Push the buffered messages to the operating system."""
        if self._stream is not None:
            try:
                self._stream.flush()
            except OSError as exc:
                self._fail(exc)

    def end_file(self) -> None:
        """Close the open file (its pending messages written); the next flight starts a new one."""
        if self._writer is not None:
            est = self.autopilot.estimate
            t_us = max(self._t_us, est.time_us if est is not None else 0)  # the last frame's time
            try:
                self._writer.write(b"".join(self._status(t_us, False)))
                self._write_texts(self._writer, t_us)
                self._writer.sync()
                self._stream.flush()
            except OSError as exc:
                self._fail(exc)
                return
            log.info("flight log closed: %s (%d bytes)", self.files[-1], self._stream.tell())
        self._release()
        self._configure()

    def close(self) -> None:
        """Close the file and stop listening to the flight software (at the end of the run)."""
        self.end_file()
        logging.getLogger("firmware_py").removeHandler(self._handler)
        listeners = getattr(self.autopilot.commander, "event_listeners", None)
        if listeners is not None and self._on_event in listeners:
            listeners.remove(self._on_event)

    # ------------------------------------------------------------------ sampling
    def _write_texts(self, writer: UlogWriter, t_us: int) -> None:
        if self._param_changes:
            store = self.params
            for name, _ in self._param_changes:
                writer.parameter_changed(name, store[name], store.defs[name].kind == "int")
            self._param_changes.clear()
        if self._pending:
            for level, text in self._pending:
                writer.log(level, t_us, text)
            self._pending.clear()

    def _write_fast(self, software, frame, command, t_us: int) -> None:
        """The fast group alone (high-rate profile, between ticks)."""
        try:
            self._writer.write(b"".join(self._fast(software, frame, command, t_us, False)))
        except OSError as exc:
            self._fail(exc)

    def _fast(self, software, frame, command, t_us: int, with_truth: bool = True) -> list[bytes]:
        ap = self.autopilot
        est = ap.estimate
        ref = ap.reference
        out = []
        batch = self._fast_batch
        if batch is not None and est is not None and ref is not None:
            h = self._fast_headers
            chi, ups = frame.servo_position_m
            last = self._last_mass
            if last is None or t_us <= last[0]:
                vc = vu = _NAN
            else:
                k = 1e6 / (t_us - last[0])
                vc, vu = (chi - last[1]) * k, (ups - last[2]) * k
            self._last_mass = (t_us, chi, ups)
            m1, m2 = frame.rotor_speed_rad_s
            ok = est.healthy
            dt = self._period_us if not self._every_frame else 0
            out.append(batch(
                *h[0], t_us, *est.position_ned_m, *est.velocity_ned_m_s, est.euler_rad[2], est.position_std_m, ok, ok,
                ok, ok,
                *h[1], t_us, *est.quaternion_wxyz,
                *h[2], t_us, *est.angular_velocity_frd_rad_s,
                *h[3], t_us, *frame.gyro_frd_rad_s, dt, 0, *frame.accel_frd_m_s2, dt,
                *h[4], t_us, *ref.position, *ref.velocity, *ref.acceleration, *ref.jerk, ref.yaw, ref.yaw_rate,
                *h[5], t_us, *command.mass_position_m, chi, ups, vc, vu,
                *h[6], t_us, *command.rotor_speed_rad_s, m1, m2, self._b * (m1 * m1 + m2 * m2)))
        if with_truth and self._truth_batch is not None:
            truth = software.truth
            if truth is not None and truth.time_us != self._last_truth_us:
                self._last_truth_us = ts = truth.time_us
                q = truth.quaternion_wxyz
                qw, qx, qy, qz = q
                heading = math.atan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))
                h = self._truth_headers
                out.append(self._truth_batch(*h[0], ts, *truth.position_ned_m, *truth.velocity_ned_m_s, heading,
                                             *h[1], ts, *q))
                self._truth_rates = (ts, truth.angular_velocity_frd_rad_s)
        return out

    def _medium(self, t_us: int, command) -> list[bytes]:
        ap = self.autopilot
        tp = self._tp
        out = []
        ref = ap.reference
        est = ap.estimate
        batch = self._medium_batch
        if batch is not None and ref is not None and est is not None:
            status = ap.controller.status
            thrust = status.thrust_cmd_n
            ax, ay, az = ref.acceleration
            qw, qx, qy, qz = est.quaternion_wxyz
            k = -thrust / self._max_thrust_n
            h = self._medium_headers
            out.append(batch(
                *h[0], t_us, *ref.position, ref.yaw, ref.yaw_rate, *ref.velocity, ax, ay, az,
                k * 2.0 * (qx * qz + qw * qy), k * 2.0 * (qy * qz - qw * qx), k * (1.0 - 2.0 * (qx * qx + qy * qy)),
                *h[1], t_us, ref.yaw_rate, *_flat_attitude(ax, ay, az - self._g, ref.yaw), 0.0, 0.0, k,
                *h[2], t_us, 4, *command.rotor_speed_rad_s, *command.mass_position_m, *_ZEROS12,
                *h[3], t_us, thrust, *status.torque_cmd_n_m, status.flags & 0xFFFFFFFF,
                status.invalid_inputs & 0xFFFFFFFF,
                *h[4], t_us, *status.position_error_m, *getattr(ap.controller, "integrals", _ZEROS4),
                *h[5], t_us, *self._figure8_values()))
        topic = tp["vehicle_angular_velocity_groundtruth"]
        rates = self._truth_rates
        if topic is not None and rates is not None:
            self._truth_rates = None
            out.append(topic.pack(rates[0], *rates[1]))
        topic = tp["estimator_innovations"]
        if topic is not None:
            innov = getattr(ap.estimator, "innovations", None)
            if innov is not None:
                values = tuple(innov)
                if values != self._last_innov:
                    self._last_innov = values
                    out.append(topic.pack(t_us, *values))
        return out

    def _figure8_values(self) -> tuple:
        c = self.autopilot.commander
        ref = c.reference
        if type(ref) is not self._figure8_type:
            return _FIGURE8_NONE
        t_s = self._t_us * 1e-6 - c.reference_start_s
        env = ref.envelope(t_s)[0] if 0.0 < t_s < ref.duration_s else 0.0
        return (t_s, env, *ref.centre, ref.a1, ref.a2, ref.omega, ref.heading, 0 if ref.plane == "vertical" else 1, 1)

    def _status(self, t_us: int, force: bool) -> list[bytes]:
        c = self.autopilot.commander
        topic = self._tp["vehicle_status"]
        if topic is None:
            return []
        mode = c.mode
        if not force and mode is self._last_status:
            return []
        self._last_status = mode
        name = mode.value
        return [topic.pack(t_us, 1 if name == "disarmed" else 2, NAV_STATE.get(name, 4), bool(c.active_failsafes), 2,
                           self.system_id)]

    def _battery_msg(self, software, t_us: int) -> list[bytes]:
        topic = self._tp["battery_status"]
        if topic is None:
            return []
        if self._battery is None:
            self._battery = next((s.battery for s in software.services if hasattr(s, "battery")), False)
        if not self._battery:
            return []
        s = self._battery.state
        remaining_s = s.time_remaining_s if math.isfinite(s.time_remaining_s) else _NAN
        return [topic.pack(t_us, s.voltage_v, s.current_a, s.consumed_mah, s.remaining, remaining_s, s.cells, True)]

    def _gps_msg(self, t_us: int) -> list[bytes]:
        gps = self._gps
        topic = self._tp["vehicle_gps_position"]
        if gps is None or gps is self._gps_logged or topic is None:
            return []
        self._gps_logged = gps
        return [topic.pack(t_us, gps.time_us, gps.lat_deg, gps.lon_deg, gps.alt_m, gps.eph_m, gps.epv_m,
                           *gps.vel_ned_m_s, gps.fix_type, gps.satellites_visible)]

    def _write_tick(self, software, frame, command, t_us: int) -> None:
        writer = self._writer
        tick = self._tick
        parts = self._fast(software, frame, command, t_us)
        parts += self._gps_msg(t_us)
        if tick % GROUP_DIVISOR["medium"] == 1 or tick == 1:
            parts += self._medium(t_us, command)
        parts += self._status(t_us, tick % GROUP_DIVISOR["slow"] == 1)
        if tick % GROUP_DIVISOR["slow"] == 1:
            parts += self._battery_msg(software, t_us)
        writer.write(b"".join(parts))
        if self._pending or self._param_changes:
            self._write_texts(writer, t_us)
        if t_us - self._last_flush_us >= 1_000_000:
            self._last_flush_us = t_us
            self._last_flush_wall = time.monotonic()
            writer.sync()
            self._stream.flush()
        elif tick % 8 == 0:
            now = time.monotonic()
            if now - self._last_flush_wall >= 1.0:
                self._last_flush_wall = now
                self._stream.flush()

    def __repr__(self) -> str:
        return f"FlightLogger({str(self.log_dir)!r})"


_ZEROS12 = (0.0,) * 12
_ZEROS4 = (0.0,) * 4
_FIGURE8_NONE = (_NAN,) * 9 + (0, 0)
_FAST = ("vehicle_local_position", "vehicle_attitude", "vehicle_angular_velocity", "sensor_combined",
         "trajectory_setpoint", "moving_mass", "rotor_speed")
_MEDIUM = ("vehicle_local_position_setpoint", "vehicle_attitude_setpoint", "actuator_outputs", "control_allocation",
           "lqr_error", "figure8_reference")
_TRUTH = ("vehicle_local_position_groundtruth", "vehicle_attitude_groundtruth")


def _batch(topics: dict, names: tuple[str, ...]):
    """The packing function of the named topics together and their headers, or (None, ()) unless all are logged."""
    if not all(name in topics for name in names):
        return None, ()
    chosen = [topics[name][0] for name in names]
    return Batch(chosen).pack, tuple(t.header for t in chosen)


def _flat_attitude(fx: float, fy: float, fz: float, yaw: float) -> tuple[float, float, float, float]:
    """FRD-to-NED quaternion whose body z is along ``-f`` (``f`` = acceleration - gravity, NED) at ``yaw``."""
    n = math.sqrt(fx * fx + fy * fy + fz * fz)
    if n < 1e-9:
        return (_NAN, _NAN, _NAN, _NAN)
    zx, zy, zz = -fx / n, -fy / n, -fz / n
    cx, cy = math.cos(yaw), math.sin(yaw)
    # y_b = z_b x x_c, x_b = y_b x z_b
    yx, yy, yz = -zz * cy, zz * cx, zx * cy - zy * cx
    m = math.sqrt(yx * yx + yy * yy + yz * yz)
    if m < 1e-9:
        return (_NAN, _NAN, _NAN, _NAN)
    yx, yy, yz = yx / m, yy / m, yz / m
    xx, xy, xz = yy * zz - yz * zy, yz * zx - yx * zz, yx * zy - yy * zx
    # rotation matrix columns x_b, y_b, z_b -> quaternion (Shepperd)
    r00, r11, r22 = xx, yy, zz
    tr = r00 + r11 + r22
    if tr > 0.0:
        s = math.sqrt(tr + 1.0) * 2.0
        return (0.25 * s, (yz - zy) / s, (zx - xz) / s, (xy - yx) / s)
    if r00 > r11 and r00 > r22:
        s = math.sqrt(1.0 + r00 - r11 - r22) * 2.0
        return ((yz - zy) / s, 0.25 * s, (yx + xy) / s, (zx + xz) / s)
    if r11 > r22:
        s = math.sqrt(1.0 + r11 - r00 - r22) * 2.0
        return ((zx - xz) / s, (yx + xy) / s, 0.25 * s, (zy + yz) / s)
    s = math.sqrt(1.0 + r22 - r00 - r11) * 2.0
    return ((xy - yx) / s, (zx + xz) / s, (zy + yz) / s, 0.25 * s)
