"""The paper's experiment, and the recorded figure-8 flight it is made of.

:func:`run_paper` starts its own SITL instances (``mmc-sitl`` in lockstep at full speed,
each on a free instance number and its own UDP ports), flies the paper's vertical
figure-8 under the nominal plant and each of Table 1's conditions with this autopilot's
controller (``lqr``) and the paper's baseline (``paper``), as many runs at a time as there
are cores, records each run (:class:`gcs.recorder.Recorder`), computes its metrics and
plots, and writes the comparison, the overlay plots (Figs. 8, 9) and ``summary.json``.

The same flight procedure serves ``mmc-gcs fly`` against a SITL the user started:
:func:`fly_mission` (upload, arm, fly, land, disarm) and :func:`analyse_run` (metrics,
Figs. 5-7, the run's report).

To keep the experiment short (ten runs in under two minutes on two cores) the figure-8 is
one full-amplitude loop at the paper's omega = 0.4 rad/s after a one-period amplitude ramp,
preceded by a brisk take-off (:data:`PAPER_PARAMS`); the metrics are taken over that loop
(after the ramp-in, as the issue asks). Each run then flies the ramp-out and lands, as a
mission does; :attr:`PaperConfig.stop_after_window` (``mmc-gcs paper --measured-only``)
ends each run after the measured loop instead, about a fifth faster.
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import logging
import math
import multiprocessing
import os
import random
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

from firmware_py.interface.ids import API_LOCAL_PORT, GCS_LOCAL_PORT, SIM_PORT
from firmware_py.interface.process import child_env, die_with_parent, python_module
from firmware_py.mavlink.dialect import mavlink

from .connection import Connection, FlightAborted, GcsError, VehicleLost, WaitTimeout
from .metrics import MetricsError, compute_metrics
from .missions import MAV_CMD_MMC_FIGURE8, Figure8Spec, check_mission, figure8_items, figure8_spec, figure8_timing
from .progress import ProgressBar
from .recorder import Recorder, RecorderError, load_table
from .report import CONDITION_NAMES, CONTROLLER_NAMES, RunResult, write_summary

__all__ = [
    "FlightOutcome",
    "PAPER_PARAMS",
    "PaperConfig",
    "SitlProcess",
    "analyse_run",
    "controller_of",
    "expected_flight_s",
    "fly_mission",
    "paper_spec",
    "run_paper",
]

log = logging.getLogger(__name__)

#: Parameters the paper run sets before each flight: a brisk take-off and landing (the
#: figure-8 has its own timing and is not affected).
PAPER_PARAMS: dict[str, float] = {
    "MPC_TKO_SPEED": 1.5,
    "MPC_LAND_SPEED": 1.0,
    "MPC_ACC_MAX": 1.5,
    "COM_DISARM_LAND": 0.5,
}
#: SYS_CTRL_MODE value of each controller name.
CONTROLLER_MODES = {"lqr": 0, "paper": 1}

#: Telemetry rates (Hz of vehicle time) requested for the flight: the reference and the estimate
#: at the ground-truth rate, so that the table's sample-and-hold compares samples of the same
#: instant (at the default 10 Hz the held reference alone adds ~2.5 cm RMS at the figure-8's
#: speed); SYS_STATUS faster, so that the pre-arm check is seen passing at once.
_RECORDING_RATES = {"POSITION_TARGET_LOCAL_NED": 50.0, "LOCAL_POSITION_NED": 50.0, "SYS_STATUS": 10.0}

_LOOPBACK = "127.0.0.1"


def paper_spec(omega_rad_s: float = 0.4, loops: int = 1, ramp_periods: float = 1.0) -> Figure8Spec:
    """The paper's vertical figure-8 (east = sin w t, altitude = 1.5 + sin 2 w t).

    The heading is the one the vehicle takes off with (north in the SITL, within the
    estimator's alignment error), so the manoeuvre starts with its mission item.

    Parameters
    ----------
    omega_rad_s : float
    loops : int
        Full-amplitude loops.
    ramp_periods : float
        Amplitude ramp-in/out in periods (0: the paper's abrupt start).
    """
    return figure8_spec(omega_rad_s=omega_rad_s, loops=loops, ramp_s=ramp_periods * 2.0 * math.pi / omega_rad_s,
                        heading_deg=None)


def controller_of(mode: int) -> str:
    """Controller name of a SYS_CTRL_MODE value."""
    for name, value in CONTROLLER_MODES.items():
        if int(mode) == value:
            return name
    return f"mode {mode}"


# ---------------------------------------------------------------------------------- the flight
@dataclass
class FlightOutcome:
    """How a recorded flight went.

    Attributes
    ----------
    status : str
        ``"ok"``, or why the flight stopped.
    window : tuple of float or None
        Vehicle-time window of the figure-8's full-amplitude part, if it was flown.
    manoeuvre : tuple of float or None
        Vehicle-time span of the whole figure-8 manoeuvre (ramps included).
    error : BaseException or None
        The exception that stopped the flight.
    sim_s : float
        Vehicle time at the end.
    notes : list of str
        Things worth knowing that did not stop the flight.
    """

    status: str = "ok"
    window: tuple[float, float] | None = None
    manoeuvre: tuple[float, float] | None = None
    error: BaseException | None = None
    sim_s: float = math.nan
    notes: list[str] = field(default_factory=list)


def expected_flight_s(spec: Figure8Spec, params: Mapping[str, float], stop_after_window: bool = False) -> float:
    """Rough vehicle time of a figure-8 flight (for progress and timeouts), s.

    With ``stop_after_window``: until the end of the measured loop (no ramp-out, no landing).
    """
    climb = spec.centre_altitude_m / float(params.get("MPC_TKO_SPEED", 0.5)) + 2.0
    transit = math.hypot(spec.centre_north_m, spec.centre_east_m) / float(params.get("MPC_XY_CRUISE", 1.0)) * 2.5
    ramp, steady, total = figure8_timing(spec)
    if stop_after_window:
        return 2.0 + climb + transit + ramp + steady + 0.5
    descent = spec.centre_altitude_m / float(params.get("MPC_LAND_SPEED", 0.3)) + 3.0
    return 3.0 + climb + transit + total + descent


def fly_mission(conn: Connection, spec: Figure8Spec, *, params: Mapping[str, float] | None = None,
                controller: str | None = None, ready_timeout_s: float = 60.0, force_disarm: bool = True,
                stop_after_window: bool = False, on_phase: Callable[[str], None] | None = None) -> FlightOutcome:
    """Fly the figure-8 ``spec`` on a connected vehicle: upload, arm, fly, land, disarm.

    Parameters
    ----------
    conn : Connection
        Connected (its recorder, if any, records the flight).
    spec : Figure8Spec
    params : mapping, optional
        Parameters set before the flight.
    controller : {"lqr", "paper"}, optional
        Sets SYS_CTRL_MODE (default: the vehicle's setting).
    ready_timeout_s : float
        Vehicle time allowed for the estimator to converge and home to be set.
    force_disarm : bool
        If the autopilot has not disarmed 5 s after the land item although the vehicle is
        on the ground, disarm it (forced) and note it in the outcome.
    stop_after_window : bool
        Return as soon as the measured loop is flown (0.5 s after the window), without the
        ramp-out and the landing (the caller stops the SITL). Needs ``spec.item == "mmc"``
        and ``spec.heading_deg is None``, so that the manoeuvre starts with the item.
    on_phase : callable, optional
        Called with the name of each phase as it starts.

    Returns
    -------
    FlightOutcome
        ``status`` ``"ok"`` when the vehicle landed and disarmed. Errors are not raised but
        returned in ``error`` (the recording stays usable).
    """
    params = dict(params or {})
    if controller is not None:
        params["SYS_CTRL_MODE"] = CONTROLLER_MODES[controller]
    items = figure8_items(spec)
    figure_seq = next(i.seq for i in items if i.command in (MAV_CMD_MMC_FIGURE8, mavlink.MAV_CMD_DO_FIGURE_EIGHT))
    ramp, steady, total = figure8_timing(spec)
    # The MMC item with the current heading starts its manoeuvre at once; otherwise a turn or
    # an approach comes first and only the item's end fixes the timing.
    starts_with_item = spec.item == "mmc" and spec.heading_deg is None
    if stop_after_window and not starts_with_item:
        raise ValueError("stop_after_window needs the MMC figure-8 item with heading None")
    outcome = FlightOutcome()
    phase = "start"

    def enter(name: str) -> None:
        nonlocal phase
        phase = name
        log.info("flight: %s (vehicle t = %s s)", name, conn.state.time_s)
        if on_phase is not None:
            on_phase(name)

    try:
        enter("configuring")
        for name, rate in _RECORDING_RATES.items():
            conn.set_message_rate(name, rate)
        conn.set_params(params)
        enter("uploading the mission")
        conn.upload_mission(items)
        enter("waiting for the estimator and home")
        conn.wait_ready(ready_timeout_s)
        enter("arming")
        conn.arm()
        conn.start_mission(0)
        enter("flying the mission")
        conn.wait_mode("mission", 5.0)
        budget = expected_flight_s(spec, {**_DEFAULTS, **params}) + 30.0
        t0 = conn.wait_mission_current(figure_seq, budget)
        if starts_with_item:
            outcome.manoeuvre = (t0, t0 + total)
            outcome.window = (t0 + ramp, t0 + ramp + steady)
        enter("flying the figure-8")
        if stop_after_window:
            end = t0 + ramp + steady + 0.5
            conn.wait_until(lambda s: s.time_s is not None and s.time_s >= end, end - t0 + 30.0,
                            "end of the measured loop", abort=conn.left_mission)
            outcome.manoeuvre = (t0, end)
            enter("done")
            outcome.sim_s = conn.state.time_s
            return outcome
        reached = conn.wait_mission_item(figure_seq, budget)
        outcome.manoeuvre = (reached - total, reached)
        outcome.window = (reached - ramp - steady, reached - ramp)
        if spec.end != "hold":
            enter("landing")
            conn.wait_mission_item(items[-1].seq, budget)
            _finish_landing(conn, outcome, force_disarm)
        enter("done")
    except (GcsError, RecorderError, OSError) as exc:
        outcome.status = f"{phase}: {exc}"
        outcome.error = exc
        log.info("flight stopped while %s: %s", phase, exc)
        if not isinstance(exc, (VehicleLost, FlightAborted)):  # lost: nobody to tell; aborted: the vehicle acts
            _try_to_land(conn)
    outcome.sim_s = conn.state.time_s if conn.state.time_s is not None else math.nan
    return outcome


def _finish_landing(conn: Connection, outcome: FlightOutcome, force_disarm: bool, grace_s: float = 5.0) -> None:
    """Wait for the autopilot to disarm after the land item; on the ground, disarm it if it does not."""
    try:
        conn.wait_disarmed(grace_s)
        return
    except WaitTimeout:
        state = conn.snapshot()
        on_ground = state.relative_alt_m is not None and state.relative_alt_m < 0.15
        if not (force_disarm and on_ground):
            raise
    note = (f"the autopilot did not detect the landing within {grace_s:g} s (mode {state.mode}, altitude "
            f"{state.relative_alt_m:.2f} m); the ground station disarmed it")
    log.warning("%s", note)
    outcome.notes.append(note)
    conn.disarm(force=True)
    conn.wait_disarmed(5.0)


def _try_to_land(conn: Connection) -> None:
    """Best effort after a failure: land a vehicle that is still flying."""
    try:
        if conn.state.armed and not conn.state.landed:
            log.warning("asking the vehicle to land")
            conn.land()
    except Exception as exc:  # the vehicle may be gone; the original error is what matters
        log.warning("could not command the landing: %s", exc)


def _param_defaults() -> dict[str, float]:
    from firmware_py.params import all_param_defs

    return {d.name: d.default for d in all_param_defs()}


_DEFAULTS = _param_defaults()


def analyse_run(run_dir: str | Path, csv_path: str | Path, outcome: FlightOutcome, *, condition: str,
                controller: str, wall_s: float, label: str | None = None, airframe=None) -> RunResult | None:
    """Metrics, Figs. 5-7 and the report of one recorded flight.

    Returns
    -------
    RunResult or None
        None when the recording holds no usable figure-8 (the reason is logged).
    """
    from firmware_py.interface.airframe import reference_airframe

    from .plots import plot_run

    airframe = airframe if airframe is not None else reference_airframe()
    run_dir = Path(run_dir)
    table = load_table(csv_path)
    window = outcome.window if outcome.window is not None else (None, None)
    if "truth_x_m" in table and not (table["truth_x_m"] == table["truth_x_m"]).any():
        log.warning("%s: no ground truth (HIL_STATE_QUATERNION) in the recording", run_dir)
    windows = [window]
    if outcome.manoeuvre is not None:
        windows.append((outcome.manoeuvre[0], None))
    windows.append((None, None))
    metrics = None
    for t_start, t_end in windows:
        try:
            metrics = compute_metrics(table, t_start=t_start, t_end=t_end, travel_limit_m=airframe.mass_travel_m,
                                      rotor_min_rad_s=airframe.rotor_speed_min_rad_s,
                                      rotor_max_rad_s=airframe.rotor_speed_max_rad_s,
                                      energy_coeff=airframe.drag_torque_coeff_n_m_s2)
        except MetricsError as exc:
            log.warning("%s: no metrics over %s-%s s: %s", run_dir, t_start, t_end, exc)
            continue
        if (t_start, t_end) != tuple(window):
            log.warning("%s: the measured loop was not flown; metrics over %s-%s s", run_dir, t_start, t_end)
        break
    if metrics is None:
        log.error("%s: no metrics (no ground truth against a reference in the recording)", run_dir)
        return None
    label = label or f"{condition} / {controller}"
    files: dict[str, Any] = {"tlog": Path(csv_path).with_suffix(".tlog"), "csv": Path(csv_path)}
    try:
        files.update(plot_run(table, run_dir, t_range=outcome.manoeuvre, travel_limit_m=airframe.mass_travel_m,
                              label=label))
    except Exception as exc:  # a plot must not lose the numbers
        log.error("%s: plots failed: %s", run_dir, exc)
    return RunResult(condition, controller, metrics, wall_s, directory=run_dir, files=files, label=label,
                     status=outcome.status)


# ---------------------------------------------------------------------------------- SITL processes
def _port_free(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        try:
            s.bind((_LOOPBACK, port))
        except OSError:
            return False
    return True


def _instance_free(instance: int) -> bool:
    return all(_port_free(base + instance) for base in (SIM_PORT, GCS_LOCAL_PORT, API_LOCAL_PORT))


def free_instance(exclude: Sequence[int] = (), rng: random.Random | None = None) -> int:
    """A SITL instance number whose sim and ground-station ports are free on loopback.

    Raises
    ------
    GcsError
        If none is.
    """
    candidates = [i for i in range(10, 254) if i not in set(exclude)]
    (rng or random.Random()).shuffle(candidates)
    for instance in candidates:
        if _instance_free(instance):
            return instance
    raise GcsError("no free SITL instance: UDP ports 4570-4813, 14590-14833 and 18580-18823 are all busy")


class SitlProcess:
    """One ``mmc-sitl`` (vehicle + autopilot) started for a ground-station session.

    Binds the session's UDP socket first (any free port), passes it to the SITL as its API
    port, so the vehicle's API link talks to this session only; the QGroundControl link is
    pointed at a second socket of ours that nobody reads. The SITL runs in lockstep at
    ``speedup`` (0: as fast as possible), ends by itself after ``duration_s`` of vehicle
    time, gets SIGTERM if this process dies, and is stopped by :meth:`stop` (SIGTERM, then
    SIGKILL, to the launcher and to its children's process group).

    Parameters
    ----------
    instance : int
        SITL instance (sim port 4560 + N, system id 1 + N).
    options : sequence of str
        More ``mmc-sitl`` options (``--condition``, ``--controller``, ``--sensors``, ...).
    log_path : path-like
        The SITL's stdout and stderr.
    speedup, duration_s : float
    command : sequence of str, optional
        The launcher (default: this Python's ``-m sitl.sitl_main``).
    api_port : int, optional
        Send the API link to this port instead (for a ground station in another process,
        which must bind it); then :meth:`connection` is not available.
    """

    def __init__(self, instance: int, options: Sequence[str] = (), *, log_path: str | Path, speedup: float = 0.0,
                 duration_s: float = 600.0, command: Sequence[str] | None = None,
                 api_port: int | None = None) -> None:
        self.instance = int(instance)
        self.system_id = 1 + self.instance
        self.log_path = Path(log_path)
        self.sock: socket.socket | None = None
        if api_port is None:
            self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            self.sock.bind((_LOOPBACK, 0))
            api_port = self.sock.getsockname()[1]
        self.api_port = int(api_port)
        self.sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sink.bind((_LOOPBACK, 0))
        launcher = list(command) if command is not None else python_module("sitl.sitl_main")
        self.argv = launcher + ["-i", str(self.instance), "--speedup", repr(float(speedup)),
                                "--duration", repr(float(duration_s)), "--api-port", str(self.api_port),
                                "--gcs-port", str(self.sink.getsockname()[1]), *options]
        self._log = open(self.log_path, "wb")
        self.group: int | None = None
        log.info("starting SITL instance %d: %s", self.instance, " ".join(self.argv))
        try:
            self.process = subprocess.Popen(self.argv, stdin=subprocess.DEVNULL, stdout=self._log, env=child_env(),
                                            stderr=subprocess.STDOUT, process_group=0,
                                            preexec_fn=die_with_parent)
        except OSError as exc:
            self._close_files()
            raise GcsError(f"cannot start the SITL ({self.argv[0]}): {exc}") from exc

    def alive(self) -> str | None:
        """None while the SITL runs, else how it ended (for :class:`Connection`'s ``alive``)."""
        code = self.process.poll()
        if code is None:
            return None
        return f"the SITL (instance {self.instance}) exited with status {code}; see {self.log_path}"

    def connection(self, recorder=None, stall_timeout_s: float = 5.0) -> Connection:
        """A session on this SITL's API link (owns the socket from then on)."""
        if self.sock is None:
            raise GcsError("this SITL's API socket is not ours (given api_port, or already in use)")
        conn = Connection(f"udpin:{_LOOPBACK}:{self.api_port}", sock=self.sock, recorder=recorder,
                          target_system=self.system_id, stall_timeout_s=stall_timeout_s, alive=self.alive)
        self.sock = None
        return conn

    def _children_group(self) -> int | None:
        """The process group of the vehicle and autopilot (printed by the launcher)."""
        if self.group is None:
            with contextlib.suppress(OSError):
                for line in self.log_path.read_text(errors="replace").splitlines():
                    if "process group" in line:
                        self.group = int(line.rsplit("process group", 1)[1].split()[0])
                        break
        return self.group

    def kill(self) -> None:
        """SIGKILL the launcher and the vehicle and autopilot at once (fault injection)."""
        group = self._children_group()
        for pgid in (group, self.process.pid):
            if pgid is not None:
                with contextlib.suppress(ProcessLookupError, PermissionError):
                    os.killpg(pgid, signal.SIGKILL)
        with contextlib.suppress(subprocess.TimeoutExpired):
            self.process.wait(timeout=5.0)

    def stop(self, grace_s: float = 5.0) -> int | None:
        """Stop the SITL and its children; returns the launcher's exit status."""
        group = self._children_group()
        for sig in (signal.SIGTERM, signal.SIGKILL):
            if self.process.poll() is not None:
                break
            with contextlib.suppress(ProcessLookupError):
                os.killpg(self.process.pid, sig)
            with contextlib.suppress(subprocess.TimeoutExpired):
                self.process.wait(timeout=grace_s)
        if group is not None:
            deadline = time.monotonic() + grace_s
            while time.monotonic() < deadline:
                try:
                    os.killpg(group, 0)
                except (ProcessLookupError, PermissionError):
                    break
                time.sleep(0.05)
            else:
                with contextlib.suppress(ProcessLookupError, PermissionError):
                    os.killpg(group, signal.SIGKILL)
        self._close_files()
        return self.process.returncode

    def _close_files(self) -> None:
        for s in (self.sock, self.sink):
            if s is not None:
                s.close()
        self.sock = None
        self.sink = None
        self._log.close()

    def __enter__(self) -> "SitlProcess":
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


# ---------------------------------------------------------------------------------- the experiment
@dataclass(frozen=True)
class PaperConfig:
    """What :func:`run_paper` flies.

    Attributes
    ----------
    conditions, controllers : sequence of str
        Table 1's conditions (and ``nominal``); ``lqr`` and/or ``paper``.
    omega_rad_s, loops, ramp_periods : float, int, float
        The figure-8 (see :func:`paper_spec`).
    sensors : str
        ``mmc-sitl --sensors`` preset (``mocap``: the paper's measured states).
    seed : int
        Turbulence and sensor-noise seed (the same for every run).
    jobs : int
        Runs flown at a time (default: the number of cores).
    speedup : float
        ``mmc-sitl --speedup`` (0: as fast as possible).
    params : mapping
        Parameters set before each flight.
    stop_after_window : bool
        End each run after the measured loop (no ramp-out, no landing: about a fifth less
        wall time).
    sitl_command : sequence of str, optional
        Launcher (default ``python -m sitl.sitl_main``).
    """

    conditions: Sequence[str] = CONDITION_NAMES
    controllers: Sequence[str] = CONTROLLER_NAMES
    omega_rad_s: float = 0.4
    loops: int = 1
    ramp_periods: float = 1.0
    sensors: str = "mocap"
    seed: int = 1
    jobs: int = 0
    speedup: float = 0.0
    params: Mapping[str, float] = field(default_factory=lambda: dict(PAPER_PARAMS))
    stop_after_window: bool = False
    sitl_command: Sequence[str] | None = None

    def validate(self) -> None:
        """Raise ValueError for unknown conditions or controllers, or bad numbers."""
        bad = [c for c in self.conditions if c not in CONDITION_NAMES]
        if bad or not self.conditions:
            raise ValueError(f"unknown condition(s) {', '.join(bad) or '(none given)'}; "
                             f"known: {', '.join(CONDITION_NAMES)}")
        bad = [c for c in self.controllers if c not in CONTROLLER_NAMES]
        if bad or not self.controllers:
            raise ValueError(f"unknown controller(s) {', '.join(bad) or '(none given)'}; "
                             f"known: {', '.join(CONTROLLER_NAMES)}")
        if len(set(self.conditions)) != len(self.conditions) or len(set(self.controllers)) != len(self.controllers):
            raise ValueError("conditions and controllers must not repeat")
        if self.jobs < 0:
            raise ValueError(f"jobs must be >= 0 (0: one per core), got {self.jobs}")
        if self.ramp_periods < 0 or not math.isfinite(self.ramp_periods):
            raise ValueError(f"ramp periods must be >= 0, got {self.ramp_periods}")


@dataclass(frozen=True)
class _Case:
    condition: str
    controller: str

    @property
    def key(self) -> str:
        return f"{self.condition}-{self.controller}"


def _fly_case(case: _Case, out_dir: str, config: PaperConfig, spec: Figure8Spec) -> dict[str, Any]:
    """One run in a worker process: SITL, session, recording, analysis. Returns a picklable summary."""
    queue = _progress_queue
    started = time.monotonic()
    run_dir = Path(out_dir) / case.key
    run_dir.mkdir(parents=True, exist_ok=True)
    expected = expected_flight_s(spec, {**_DEFAULTS, **config.params}, config.stop_after_window)

    def report(t: float | None, text: str) -> None:
        if queue is not None:
            with contextlib.suppress(Exception):
                queue.put((case.key, t if t is not None else 0.0, expected, text))

    options = ["--condition", case.condition, "--controller", case.controller, "--sensors", config.sensors,
               "--seed", str(config.seed)]
    outcome = FlightOutcome(status="not started")
    used: list[int] = []
    csv_path = run_dir / "flight.csv"
    for attempt in range(3):
        instance = free_instance(used)
        used.append(instance)
        sitl = SitlProcess(instance, options, log_path=run_dir / "sitl.log", speedup=config.speedup,
                           duration_s=expected + 120.0, command=config.sitl_command)
        try:
            with Recorder(run_dir, rate_hz=50.0, system_id=sitl.system_id) as recorder:
                with sitl.connection(recorder) as conn:
                    conn.on_tick = lambda s: report(s.time_s, "flying")
                    try:
                        conn.connect(timeout_s=60.0)
                    except GcsError as exc:
                        outcome = FlightOutcome(status=f"connect: {exc}", error=exc)
                        if sitl.alive() is not None and attempt < 2:
                            log.warning("%s: SITL did not start (%s); retrying on another instance", case.key, exc)
                            continue
                        break
                    outcome = fly_mission(conn, spec, params=config.params, controller=case.controller,
                                          stop_after_window=config.stop_after_window,
                                          on_phase=lambda p: report(conn.state.time_s, p))
        except RecorderError as exc:
            outcome = FlightOutcome(status=f"recording: {exc}", error=exc)
        finally:
            sitl.stop()
        break
    report(outcome.sim_s, "analysing")
    wall = time.monotonic() - started
    result = None
    if csv_path.exists():
        try:
            result = analyse_run(run_dir, csv_path, outcome, condition=case.condition, controller=case.controller,
                                 wall_s=wall, label=f"{case.condition} / {case.controller}")
        except (OSError, ValueError) as exc:
            log.error("%s: cannot analyse the recording: %s", case.key, exc)
    report(outcome.sim_s, "done")
    notes = list(outcome.notes)
    aborted = isinstance(outcome.error, FlightAborted)
    if aborted:
        notes.append(f"the flight ended early, a result rather than a failure of the run: {outcome.status}")
    return {"case": case, "result": result, "status": outcome.status, "wall_s": time.monotonic() - started,
            "sim_s": outcome.sim_s, "notes": notes, "aborted": aborted}


_progress_queue = None


def _worker_init(level: int, queue) -> None:
    global _progress_queue
    _progress_queue = queue
    logging.basicConfig(level=level, format="%(asctime)s %(processName)s %(name)s %(levelname)s: %(message)s",
                        stream=sys.stderr)
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def run_paper(out_dir: str | Path = "results/paper", config: PaperConfig | None = None, *,
              progress: bool = True, log_level: int = logging.WARNING) -> dict[str, Any]:
    """Fly the paper's experiment and write its results into ``out_dir``.

    Parameters
    ----------
    out_dir : path-like
        Output folder (created; files of an earlier run are replaced).
    config : PaperConfig, optional
    progress : bool
        Show a progress bar on stderr.
    log_level : int
        Logging level of the worker processes.

    Returns
    -------
    dict
        ``summary`` (path of summary.json), ``report``, ``comparison_md``, ``runs`` (list of
        RunResult), ``failed`` and ``notes`` (lists of (run, text)), ``wall_s``. A run whose
        vehicle left the mission (a failsafe after losing control) is a result, not a
        failure: it has metrics over what was flown, its reason in ``status`` and a note.

    Raises
    ------
    ValueError
        For a bad configuration or figure-8 (before anything starts).
    OSError
        If the output folder cannot be written.
    """
    config = config or PaperConfig()
    config.validate()
    spec = paper_spec(config.omega_rad_s, config.loops, config.ramp_periods)
    check_mission(figure8_items(spec), params={**config.params})
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    probe = out / ".write-test"
    probe.write_bytes(b"")
    probe.unlink()
    cases = [_Case(c, k) for c in config.conditions for k in config.controllers]
    jobs = config.jobs or os.cpu_count() or 1
    jobs = max(1, min(jobs, len(cases)))
    started = time.monotonic()
    bar = ProgressBar(len(cases), "paper", enabled=progress)
    method = "fork" if "fork" in multiprocessing.get_all_start_methods() else "spawn"
    ctx = multiprocessing.get_context(method)
    manager_queue = ctx.Queue()
    live: dict[str, tuple[float, float, str]] = {}
    outputs: list[dict[str, Any]] = []
    with concurrent.futures.ProcessPoolExecutor(max_workers=jobs, mp_context=ctx, initializer=_worker_init,
                                                initargs=(log_level, manager_queue)) as pool:
        futures = {pool.submit(_fly_case, case, str(out), config, spec): case for case in cases}
        pending = set(futures)
        try:
            while pending:
                done, pending = concurrent.futures.wait(pending, timeout=0.2)
                for fut in done:
                    case = futures[fut]
                    try:
                        outputs.append(fut.result())
                    except Exception as exc:  # a worker crashed: record the run as failed
                        log.error("%s failed: %s", case.key, exc)
                        outputs.append({"case": case, "result": None, "status": f"error: {exc}", "wall_s": math.nan,
                                        "sim_s": math.nan})
                    live.pop(case.key, None)
                while not manager_queue.empty():
                    with contextlib.suppress(Exception):
                        key, t, expected, text = manager_queue.get_nowait()
                        if any(o["case"].key == key for o in outputs):
                            continue
                        live[key] = (t, expected, text)
                fraction = sum(min(t / e, 0.99) for t, e, _ in live.values() if e > 0)
                bar.update(len(outputs) + fraction,
                           " | ".join(f"{k} {t:4.0f}/{e:.0f} s" for k, (t, e, _) in sorted(live.items())))
        except KeyboardInterrupt:
            for fut in pending:
                fut.cancel()
            raise
    bar.close(f"{len(outputs)} runs in {time.monotonic() - started:.0f} s")
    runs = [o["result"] for o in outputs if o["result"] is not None]
    failed = [(o["case"].key, o["status"]) for o in outputs
              if o["result"] is None or (o["status"] != "ok" and not o.get("aborted"))]
    notes = [(o["case"].key, note) for o in outputs for note in o.get("notes", ())]
    overlays = _overlays(out, runs, spec)
    paths = write_summary(out, runs, overlays=overlays) if runs else {}
    wall = time.monotonic() - started
    if paths:
        _append_method(Path(paths["report"]), config, spec, jobs, wall, failed, notes)
    return {**paths, "runs": runs, "failed": failed, "notes": notes, "wall_s": wall, "overlays": overlays}


def _append_method(report: Path, config: PaperConfig, spec: Figure8Spec, jobs: int, wall_s: float,
                   failed: Sequence[tuple[str, str]], notes: Sequence[tuple[str, str]]) -> None:
    """Add how the runs were flown to report.md."""
    ramp, steady, _ = figure8_timing(spec)
    lines = [
        "", "## How the runs were flown", "",
        f"- Figure-8: vertical, east = {spec.amplitude_lateral_m:g} sin({spec.omega_rad_s:g} t), altitude = "
        f"{spec.centre_altitude_m:g} + {spec.amplitude_second_m:g} sin({2 * spec.omega_rad_s:g} t) m, as one "
        f"mission item (MAV_CMD_MMC_FIGURE8) after a take-off to its centre; amplitude ramp {ramp:.1f} s, then "
        f"{spec.loops} loop(s) ({steady:.1f} s) over which the metrics are taken (ground truth, "
        "HIL_STATE_QUATERNION, against the reference, POSITION_TARGET_LOCAL_NED, both at 50 Hz).",
        "- " + ("Each run ends after the measured loop: the ramp-out and the landing are not flown." if
               config.stop_after_window else "Each run flies the ramp-out and lands."),
        f"- SITL: `mmc-sitl --speedup {config.speedup:g} --sensors {config.sensors} --seed {config.seed} "
        "--condition <condition> --controller <controller>`, lockstep, one instance per run on its own ports, "
        f"{jobs} at a time; {wall_s:.0f} s wall clock in all.",
        "- Parameters set before each flight: " + ", ".join(f"`{k}` = {v:g}" for k, v in config.params.items())
        + " (a brisk take-off and landing; the figure-8 has its own timing).",
    ]
    for key, text in list(notes) + [(k, f"failed: {t}") for k, t in failed]:
        lines.append(f"- `{key}`: {text}")
    with open(report, "a", encoding="utf-8") as f:
        f.write("\n".join(lines) + "\n")


def _overlays(out: Path, runs: Sequence[RunResult], spec: Figure8Spec) -> dict[str, Path]:
    """Figs. 8 and 9 per controller (all conditions) and for the nominal plant (both controllers).

    Each run's time is shifted so that its figure-8 starts at 0 (take-offs differ slightly).
    """
    from .plots import plot_overlays

    ramp, steady, total = figure8_timing(spec)
    tables = {}
    for r in runs:
        if not math.isfinite(r.metrics.t_start_s):
            continue
        table = load_table(r.files["csv"])
        table["time_s"] = table["time_s"] - (r.metrics.t_start_s - ramp)
        tables[r.label] = table
    files: dict[str, Path] = {}

    def plot(prefix: str, chosen: Sequence[RunResult]) -> None:
        chosen = [r for r in chosen if r.label in tables]
        if not chosen:
            return
        try:
            made = plot_overlays({r.label: tables[r.label] for r in chosen}, out, prefix=prefix,
                                 t_range=(0.0, total))
        except Exception as exc:  # the numbers matter more than the pictures
            log.error("overlay plots %s failed: %s", prefix, exc)
            return
        for kind, path in made.items():
            files[f"{prefix}{kind}"] = path

    for controller in CONTROLLER_NAMES:
        plot(f"{controller}-", [r for r in runs if r.controller == controller])
    plot("nominal-", [r for r in runs if r.condition == "nominal"])
    return files
