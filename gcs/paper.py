"""The paper's experiment: the vertical figure-8 under Table 1's conditions, both controllers, two settings.

:func:`run_paper` starts its own SITL instances (``mmc-sitl --inprocess`` in lockstep at full
speed, each on a free instance number and its own UDP ports: :mod:`gcs.sitl_process`; the
vehicle and the autopilot in one process, the same flight as the two programs'
(:attr:`PaperConfig.two_programs`) at about twice the speed), flies the
paper's vertical figure-8 under the nominal plant and each of Table 1's conditions with this
autopilot's controller (``lqr``) and the paper's baseline (``paper``) in each setting of
:mod:`gcs.settings` (``authors``: the authors' simulation, airborne at rest at the origin
10 m up, plain first-order servo, the abrupt reference from t = 0; ``realistic``: take-off
from the ground, ramp, slew-limited servo, landing), as many runs at a time as there are
cores, records each run (:class:`gcs.recorder.Recorder`), flies and analyses it with the
flight procedure :mod:`gcs.flight` shares with ``mmc-gcs fly`` (metrics, mechanism events,
Figs. 5-7), and writes the comparison, the settings side by side, the overlay plots
(Figs. 8, 9 per setting and controller), the method text of report.md and ``summary.json``.

A run that fails (a flip, a ground strike, a failsafe) is a result with its reason; a run
that cannot be flown at all (the SITL does not start) is listed as failed; every finished
run's files stay. To keep the experiment short (twenty runs in under a minute on two
cores) the realistic figure-8 is one full-amplitude loop after a one-period amplitude ramp,
preceded by a brisk take-off (:data:`PAPER_PARAMS`), and the authors' runs end after their
measured loop; :attr:`PaperConfig.stop_after_window` (``mmc-gcs paper --measured-only``)
ends the realistic runs after theirs too.
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import logging
import logging.handlers
import math
import multiprocessing
import os
import queue
import signal
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Sequence

from firmware_py.interface.process import pair_cpu

from .connection import FlightAborted, GcsError
from .console import Progress
from .flight import CONTROLLER_MODES, PARAM_DEFAULTS, FlightOutcome, analyse_run, expected_flight_s, fly_mission
from .missions import Figure8Spec, check_mission, figure8_items, figure8_spec, figure8_timing
from .recorder import Recorder, RecorderError, load_table
from .report import CONDITION_NAMES, CONTROLLER_NAMES, SETTING_NAMES, RunResult, write_summary
from .settings import Setting, make_setting, refine_start, start_state
from .sitl_process import SitlProcess, free_instance

__all__ = ["PAPER_PARAMS", "PaperConfig", "paper_spec", "run_paper"]

log = logging.getLogger(__name__)

#: Parameters the paper run sets before each flight: a brisk take-off and landing (the
#: figure-8 has its own timing and is not affected).
PAPER_PARAMS: dict[str, float] = {
    "MPC_TKO_SPEED": 1.5,
    "MPC_LAND_SPEED": 1.0,
    "MPC_ACC_MAX": 1.5,
    "COM_DISARM_LAND": 0.5,
}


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


# ---------------------------------------------------------------------------------- the experiment
@dataclass(frozen=True)
class PaperConfig:
    """What :func:`run_paper` flies.

    Attributes
    ----------
    conditions, controllers : sequence of str
        Table 1's conditions (and ``nominal``); ``lqr`` and/or ``paper``.
    settings : sequence of str
        ``authors`` and/or ``realistic`` (:mod:`gcs.settings`).
    omega_rad_s, loops, ramp_periods : float, int, float
        The figure-8 (see :func:`paper_spec`; loops and ramp: the realistic setting's).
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
        End each realistic run after the measured loop (no ramp-out, no landing: about a
        fifth less wall time; the authors' runs always end there).
    sitl_command : sequence of str, optional
        Launcher (default ``python -m sitl.sitl_main``).
    two_programs : bool
        Fly each run on the two programs (``mmc-vehicle`` and ``mmc-autopilot`` over the sim
        link) instead of ``mmc-sitl --inprocess`` (the default: the same code and flight, at
        about twice the speed when two runs and their ground stations share two cores).
    animations : bool
        Render ``animation.gif`` of each nominal run's measured window (``mmc-gcs paper
        --no-animations`` skips them); the report shows them.
    """

    conditions: Sequence[str] = CONDITION_NAMES
    controllers: Sequence[str] = CONTROLLER_NAMES
    settings: Sequence[str] = SETTING_NAMES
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
    animations: bool = True
    two_programs: bool = False

    def validate(self) -> None:
        """Raise ValueError for unknown settings, conditions or controllers, or bad numbers."""
        bad = [c for c in self.settings if c not in SETTING_NAMES]
        if bad or not self.settings:
            raise ValueError(f"unknown setting(s) {', '.join(bad) or '(none given)'}; known: {', '.join(SETTING_NAMES)}")
        if len(set(self.settings)) != len(self.settings):
            raise ValueError("settings must not repeat")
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


    def make_settings(self) -> dict[str, Setting]:
        """The settings flown, by name."""
        return {name: make_setting(name, omega_rad_s=self.omega_rad_s, loops=self.loops,
                                   ramp_periods=self.ramp_periods, stop_after_window=self.stop_after_window)
                for name in self.settings}


@dataclass(frozen=True)
class _Case:
    setting: str
    condition: str
    controller: str

    @property
    def key(self) -> str:
        return f"{self.setting}/{self.condition}-{self.controller}"


def _fly_case(case: _Case, out_dir: str, config: PaperConfig, setting: Setting) -> dict[str, Any]:
    """One run in a worker process: SITL, session, recording, analysis. Returns a picklable summary."""
    reports = _progress_queue
    started = time.monotonic()
    run_dir = Path(out_dir) / case.setting / f"{case.condition}-{case.controller}"
    run_dir.mkdir(parents=True, exist_ok=True)
    spec = setting.spec
    params = {**config.params, **setting.params}
    if setting.takeoff_controller is not None:
        params["MIS_F8_CTRL"] = CONTROLLER_MODES[case.controller]
    controller = setting.takeoff_controller or case.controller
    expected = expected_flight_s(spec, {**PARAM_DEFAULTS, **params}, setting.stop_after_window, setting.window_s)

    def report(t: float | None, text: str) -> None:
        if reports is not None:
            with contextlib.suppress(Exception):
                reports.put((case.key, t if t is not None else 0.0, expected, text))

    options = ["--condition", case.condition, "--controller", controller, "--sensors", config.sensors,
               "--seed", str(config.seed)]
    if not config.two_programs:
        options.append("--inprocess")
    if _worker_cpu is not None:  # the runs flown at once on different CPUs, whatever their instance
        options += ["--cpu", str(_worker_cpu)]
    if setting.airframe is not None:
        options += ["--airframe", setting.airframe]
    outcome = FlightOutcome(status="not started")
    startup_s = math.nan  # from the SITL's launch to the link up: its imports and LQR design
    used: list[int] = []
    csv_path = run_dir / "flight.csv"
    for attempt in range(3):
        instance = free_instance(used)
        used.append(instance)
        launched = time.monotonic()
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
                    startup_s = time.monotonic() - launched
                    outcome = fly_mission(conn, spec, params=params, controller=controller,
                                          stop_after_window=setting.stop_after_window, window_s=setting.window_s,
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
            extra: dict[str, Any] = {}
            if spec.rise_m > 0.0:
                table = load_table(csv_path)
                outcome = refine_start(table, outcome, setting)
                if outcome.manoeuvre is not None:
                    extra.update(start_state(table, outcome.manoeuvre[0]))
            if outcome.manoeuvre is not None:
                extra["t_zero_s"] = outcome.manoeuvre[0]
            result = analyse_run(run_dir, csv_path, outcome, condition=case.condition, controller=case.controller,
                                 wall_s=wall, label=f"{case.condition} / {case.controller}", setting=case.setting,
                                 extra=extra)
        except (OSError, ValueError) as exc:
            log.error("%s: cannot analyse the recording: %s", case.key, exc)
        if result is not None and case.condition == "nominal" and config.animations:
            report(outcome.sim_s, "animating")
            _animate_run(run_dir, csv_path, result, case.key)
    report(outcome.sim_s, "done")
    notes = list(outcome.notes)
    aborted = isinstance(outcome.error, FlightAborted)
    if aborted:
        notes.append(f"the flight ended early, a result rather than a failure of the run: {outcome.status}")
    return {"case": case, "result": result, "status": outcome.status, "wall_s": time.monotonic() - started,
            "sim_s": outcome.sim_s, "notes": notes, "aborted": aborted, "startup_s": startup_s,
            "flight_speedup": outcome.flight_speedup}


_progress_queue = None
_worker_cpu: int | None = None  # the CPU of this worker and its SITLs (``pair_cpu`` of its number)

#: The animation of a nominal run in the report: the measured window at this speed-up (vehicle
#: seconds per second), frame rate and size; a few seconds of a worker's time per run.
_ANIMATION = {"speedup": 2.0, "fps": 8.0, "size_in": (4.8, 3.6), "dpi": 80}


def _animate_run(run_dir: Path, csv_path: Path, result: RunResult, key: str) -> None:
    """Write ``animation.gif`` of the run's measured window and list it in the run's files (best effort)."""
    from .animate import AnimationError, animate_flight

    metrics = result.metrics
    try:
        out = animate_flight(load_table(csv_path), run_dir / "animation.gif",
                             t_range=(metrics.t_start_s, metrics.t_end_s), title=key, **_ANIMATION)
    except (AnimationError, OSError, ValueError) as exc:
        log.warning("%s: no animation: %s", key, exc)
        return
    result.files["animation"] = out["path"]


def _worker_init(level: int, progress_queue, log_queue, slots) -> None:
    """In each worker: progress reports to ``progress_queue``, log records to ``log_queue``, its slot.

    The records are written by the parent (:func:`_relay_logs`), with its handlers, so that
    they go above its progress bar instead of through it. ``slots`` (a shared counter) numbers
    the workers: worker k and its SITLs run on the CPU ``mmc-sitl --cpu pair`` gives instance
    k, so that the runs flown at once never share a CPU while another stays idle (the instances
    themselves are drawn at random), and a worker's analysis and plots never take the CPU of
    another worker's flight. A worker and its SITL hand over each other's datagrams on one CPU.
    """
    global _progress_queue, _worker_cpu
    _progress_queue = progress_queue
    with slots.get_lock():
        slot = slots.value
        slots.value += 1
    _worker_cpu = pair_cpu(slot)
    with contextlib.suppress(OSError, AttributeError):
        os.sched_setaffinity(0, {_worker_cpu})
    root = logging.getLogger()
    root.handlers = [logging.handlers.QueueHandler(log_queue)]
    root.setLevel(level)
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def _relay_logs(log_queue) -> None:
    """Hand the workers' log records waiting in ``log_queue`` to this process's loggers."""
    while True:
        try:
            record = log_queue.get_nowait()
        except queue.Empty:
            return
        logging.getLogger(record.name).handle(record)


def run_paper(out_dir: str | Path = "results/paper", config: PaperConfig | None = None, *,
              progress: bool = True, log_level: int = logging.WARNING) -> dict[str, Any]:
    """Fly the paper's experiment and write its results into ``out_dir``.

    Parameters
    ----------
    out_dir : path-like
        Output folder (created; files of an earlier run are replaced).
    config : PaperConfig, optional
    progress : bool
        Show a progress bar on stderr (when it is a terminal: see :class:`gcs.console.Progress`).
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
    settings = config.make_settings()
    for setting in settings.values():
        params = {**config.params, **setting.params, "MIS_F8_RISE": setting.spec.rise_m}
        check_mission(figure8_items(setting.spec), params=params)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    probe = out / ".write-test"
    probe.write_bytes(b"")
    probe.unlink()
    # Longest runs first, so that the last ones to finish are short.
    cases = [_Case(name, c, k) for name in sorted(settings, key=lambda n: -_expected(settings[n], config))
             for c in config.conditions for k in config.controllers]
    jobs = config.jobs or os.cpu_count() or 1
    jobs = max(1, min(jobs, len(cases)))
    started = time.monotonic()
    method = "fork" if "fork" in multiprocessing.get_all_start_methods() else "spawn"
    ctx = multiprocessing.get_context(method)
    progress_queue = ctx.Queue()
    log_queue = ctx.Queue()
    live: dict[str, tuple[float, float, str]] = {}
    outputs: list[dict[str, Any]] = []
    with concurrent.futures.ProcessPoolExecutor(max_workers=jobs, mp_context=ctx, initializer=_worker_init,
                                                initargs=(log_level, progress_queue, log_queue,
                                                          ctx.Value("i", 0))) as pool:
        futures = {pool.submit(_fly_case, case, str(out), config, settings[case.setting]): case for case in cases}
        pending = set(futures)
        # The bar (and its hold on console logging) starts after the workers have been forked.
        with Progress(len(cases), "paper", unit="run", enabled=progress) as bar:
            try:
                while pending:
                    done, pending = concurrent.futures.wait(pending, timeout=0.2)
                    for fut in done:
                        case = futures[fut]
                        try:
                            outputs.append(fut.result())
                        except Exception as exc:  # a worker crashed: record the run as failed
                            log.error("%s failed: %s", case.key, exc)
                            outputs.append({"case": case, "result": None, "status": f"error: {exc}",
                                            "wall_s": math.nan, "sim_s": math.nan})
                        live.pop(case.key, None)
                    _relay_logs(log_queue)
                    while not progress_queue.empty():
                        with contextlib.suppress(Exception):
                            key, t, expected, text = progress_queue.get_nowait()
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
    _relay_logs(log_queue)
    runs = [o["result"] for o in outputs if o["result"] is not None]
    failed = [(o["case"].key, o["status"]) for o in outputs
              if o["result"] is None or (o["status"] != "ok" and not o.get("aborted"))]
    notes = [(o["case"].key, note) for o in outputs for note in o.get("notes", ())]
    overlays = _overlays(out, runs, settings)
    paths = write_summary(out, runs, overlays=overlays) if runs else {}
    wall = time.monotonic() - started
    if paths:
        _append_method(Path(paths["report"]), config, settings, jobs, wall, failed, notes)
    speeds = [(o["case"].key, o.get("startup_s", math.nan), o.get("flight_speedup", math.nan)) for o in outputs]
    return {**paths, "runs": runs, "failed": failed, "notes": notes, "wall_s": wall, "overlays": overlays,
            "speeds": speeds, "jobs": jobs}


def _expected(setting: Setting, config: PaperConfig) -> float:
    params = {**PARAM_DEFAULTS, **config.params, **setting.params}
    return expected_flight_s(setting.spec, params, setting.stop_after_window, setting.window_s)


def _append_method(report: Path, config: PaperConfig, settings: Mapping[str, Setting], jobs: int, wall_s: float,
                   failed: Sequence[tuple[str, str]], notes: Sequence[tuple[str, str]]) -> None:
    """Add how the runs were flown to report.md."""
    omega = config.omega_rad_s
    lines = [
        "", "## How the runs were flown", "",
        f"- Figure-8: vertical, east = sin({omega:g} t), altitude = z0 + sin({2 * omega:g} t) m, as one mission item "
        "(MAV_CMD_MMC_FIGURE8); metrics from the ground truth (HIL_STATE_QUATERNION) against the reference "
        "(POSITION_TARGET_LOCAL_NED), both at 50 Hz.",
    ]
    for name, setting in settings.items():
        lines.append(f"- Setting `{name}`: " + " ".join(setting.description))
    lines += [
        f"- SITL: `mmc-sitl --speedup {config.speedup:g} --sensors {config.sensors} --seed {config.seed} "
        "--condition <condition> --controller <controller> [--airframe authors.toml]"
        + ("`, vehicle and autopilot as two programs" if config.two_programs else " --inprocess`")
        + f", lockstep, one instance per run on its own ports, {jobs} at a time; {wall_s:.0f} s wall clock in all.",
        "- Parameters set before each flight: " + ", ".join(f"`{k}` = {v:g}" for k, v in config.params.items())
        + " (a brisk take-off and landing; the figure-8 has its own timing).",
    ]
    for key, text in list(notes) + [(k, f"failed: {t}") for k, t in failed]:
        lines.append(f"- `{key}`: {text}")
    with open(report, "a", encoding="utf-8") as f:
        f.write("\n".join(lines) + "\n")


def _overlays(out: Path, runs: Sequence[RunResult], settings: Mapping[str, Setting]) -> dict[str, Path]:
    """Figs. 8 and 9 per setting and controller (all conditions) and per setting for the nominal plant.

    Each run's time is shifted so that its figure-8 starts at 0; in the ``authors`` setting
    the altitude is counted from the paper's origin (as in the paper's figures).
    """
    from .plots import plot_overlays

    tables: dict[tuple[str, str], Any] = {}
    for r in runs:
        setting = settings.get(r.setting)
        start = r.extra.get("t_zero_s", math.nan) if r.extra else math.nan
        if setting is None or not math.isfinite(start):
            continue
        table = load_table(r.files["csv"])
        table["time_s"] = table["time_s"] - start
        if setting.spec.rise_m > 0.0:
            for name in ("ref_z_m", "est_z_m", "truth_z_m"):
                if name in table:
                    table[name] = table[name] + setting.spec.takeoff_altitude_m
        tables[(r.setting, r.label)] = table
    files: dict[str, Path] = {}

    def plot(prefix: str, name: str, chosen: Sequence[RunResult]) -> None:
        chosen = [r for r in chosen if (name, r.label) in tables]
        if not chosen:
            return
        setting = settings[name]
        try:
            until = setting.window_s[1] if setting.stop_after_window else figure8_timing(setting.spec)[2]
            made = plot_overlays({r.label: tables[(name, r.label)] for r in chosen}, out, prefix=prefix,
                                 t_range=(0.0, until))
        except Exception as exc:  # the numbers matter more than the pictures
            log.error("overlay plots %s failed: %s", prefix, exc)
            return
        for kind, path in made.items():
            files[f"{prefix}{kind}"] = path

    for name in settings:
        in_setting = [r for r in runs if r.setting == name]
        for controller in CONTROLLER_NAMES:
            plot(f"{name}-{controller}-", name, [r for r in in_setting if r.controller == controller])
        plot(f"{name}-nominal-", name, [r for r in in_setting if r.condition == "nominal"])
    return files
