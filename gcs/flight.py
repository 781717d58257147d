"""The recorded flight: fly a figure-8 mission on a connected vehicle, then analyse the recording.

The building block of every flight the ground station makes (``mmc-gcs fly`` on a SITL the
user started, each run of the paper's experiment, and campaigns of many runs):

* :func:`fly_mission` configures the vehicle (telemetry rates, parameters, controller),
  uploads the figure-8 mission, waits for the estimator and home, arms, flies the mission
  and lands, and returns a :class:`FlightOutcome` (errors are returned, not raised, so
  that the recording up to then stays usable);
* :func:`expected_flight_s` estimates the vehicle time the flight takes (for progress
  bars, timeouts and SITL durations);
* :func:`analyse_run` computes the metrics over the measured loop, draws Figs. 5-7 and
  returns the run's :class:`gcs.report.RunResult`.

The caller owns the connection and the recorder (see :class:`gcs.sitl_process.SitlProcess`
for a SITL started for one flight).
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping

from firmware_py.mavlink.dialect import mavlink
from firmware_py.params import param_defaults

from .connection import Connection, FlightAborted, GcsError, VehicleLost, WaitTimeout
from .events import failure_reason, flight_events
from .metrics import MetricsError, compute_metrics
from .missions import MAV_CMD_MMC_FIGURE8, Figure8Spec, figure8_items, figure8_timing
from .recorder import RecorderError, load_table
from .report import RunResult

__all__ = [
    "CONTROLLER_MODES",
    "PARAM_DEFAULTS",
    "FlightOutcome",
    "analyse_run",
    "controller_of",
    "expected_flight_s",
    "fly_mission",
    "measured_window",
]

log = logging.getLogger(__name__)

#: SYS_CTRL_MODE value of each controller name.
CONTROLLER_MODES = {"lqr": 0, "paper": 1}

#: The autopilot's parameter defaults (name -> value), for timing a flight with the parameters it will have.
PARAM_DEFAULTS: Mapping[str, float] = param_defaults()

#: Telemetry rates (Hz of vehicle time) requested for the flight: the reference and the estimate
#: at the ground-truth rate, so that the table's sample-and-hold compares samples of the same
#: instant (at the default 10 Hz the held reference alone adds ~2.5 cm RMS at the figure-8's
#: speed); SYS_STATUS faster, so that the pre-arm check is seen passing at once.
_RECORDING_RATES = {"POSITION_TARGET_LOCAL_NED": 50.0, "LOCAL_POSITION_NED": 50.0, "SYS_STATUS": 10.0}


def controller_of(mode: int) -> str:
    """Controller name of a SYS_CTRL_MODE value."""
    for name, value in CONTROLLER_MODES.items():
        if int(mode) == value:
            return name
    return f"mode {mode}"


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
    flight_sim_s, flight_wall_s : float
        The flight itself, from the arm command to the end: vehicle seconds and wall-clock
        seconds (NaN if it never armed). What comes before (connecting, parameters, the
        upload, the estimator) is the set-up.
    """

    status: str = "ok"
    window: tuple[float, float] | None = None
    manoeuvre: tuple[float, float] | None = None
    error: BaseException | None = None
    sim_s: float = math.nan
    notes: list[str] = field(default_factory=list)
    flight_sim_s: float = math.nan
    flight_wall_s: float = math.nan

    @property
    def flight_speedup(self) -> float:
        """Vehicle seconds per wall-clock second during the flight (NaN if it never armed)."""
        if not (self.flight_wall_s > 0.0):
            return math.nan
        return self.flight_sim_s / self.flight_wall_s


def measured_window(spec: Figure8Spec, window_s: tuple[float, float] | None = None) -> tuple[float, float]:
    """The measured window, in seconds from the start of the figure-8 manoeuvre.

    ``window_s`` if given (checked to lie within the manoeuvre), else the full-amplitude part.
    """
    ramp, steady, total = figure8_timing(spec)
    if window_s is None:
        return ramp, ramp + steady
    w0, w1 = (float(w) for w in window_s)
    if not 0.0 <= w0 < w1 <= total + 1e-9:
        raise ValueError(f"measured window {w0:g}-{w1:g} s is not within the {total:g} s figure-8")
    return w0, w1


def expected_flight_s(spec: Figure8Spec, params: Mapping[str, float], stop_after_window: bool = False,
                      window_s: tuple[float, float] | None = None) -> float:
    """Rough vehicle time of a figure-8 flight (for progress and timeouts), s.

    With ``stop_after_window``: until the end of the measured window (see
    :func:`measured_window`; no ramp-out, no landing).
    """
    climb = spec.takeoff_altitude_m / float(params.get("MPC_TKO_SPEED", 0.5)) + 2.0 + spec.settle_s
    transit = math.hypot(spec.centre_north_m, spec.centre_east_m) / float(params.get("MPC_XY_CRUISE", 1.0)) * 2.5
    ramp, steady, total = figure8_timing(spec)
    if stop_after_window:
        return 2.0 + climb + transit + measured_window(spec, window_s)[1] + 0.5
    descent = spec.centre_altitude_m / float(params.get("MPC_LAND_SPEED", 0.3)) + 3.0
    return 3.0 + climb + transit + total + descent


def fly_mission(conn: Connection, spec: Figure8Spec, *, params: Mapping[str, float] | None = None,
                controller: str | None = None, ready_timeout_s: float = 60.0, force_disarm: bool = True,
                stop_after_window: bool = False, on_phase: Callable[[str], None] | None = None,
                window_s: tuple[float, float] | None = None) -> FlightOutcome:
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
    window_s : tuple of float, optional
        The measured window in seconds from the start of the figure-8 (default: its
        full-amplitude part; see :func:`measured_window`).

    Returns
    -------
    FlightOutcome
        ``status`` ``"ok"`` when the vehicle landed and disarmed. Errors are not raised but
        returned in ``error`` (the recording stays usable).
    """
    params = dict(params or {})
    if controller is not None:
        params["SYS_CTRL_MODE"] = CONTROLLER_MODES[controller]
    if spec.item == "mmc":
        params["MIS_F8_RISE"] = spec.rise_m
    items = figure8_items(spec)
    figure_seq = next(i.seq for i in items if i.command in (MAV_CMD_MMC_FIGURE8, mavlink.MAV_CMD_DO_FIGURE_EIGHT))
    ramp, steady, total = figure8_timing(spec)
    w0, w1 = measured_window(spec, window_s)
    # The MMC item with the current heading starts its manoeuvre at once; otherwise a turn or
    # an approach comes first and only the item's end fixes the timing.
    starts_with_item = spec.item == "mmc" and spec.heading_deg is None
    if stop_after_window and not starts_with_item:
        raise ValueError("stop_after_window needs the MMC figure-8 item with heading None")
    outcome = FlightOutcome()
    phase = "start"
    armed_at: list[float] = []  # wall clock and vehicle time of the arm command

    def enter(name: str) -> None:
        nonlocal phase
        phase = name
        log.info("flight: %s (vehicle t = %s s)", name, conn.state.time_s)
        if name == "arming" and conn.state.time_s is not None:
            armed_at[:] = [time.monotonic(), conn.state.time_s]
        elif name == "done":
            _time_flight(outcome, armed_at, conn.state.time_s)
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
        budget = expected_flight_s(spec, {**PARAM_DEFAULTS, **params}) + 30.0
        t0 = conn.wait_mission_current(figure_seq, budget)
        if starts_with_item:
            outcome.manoeuvre = (t0, t0 + total)
            outcome.window = (t0 + w0, t0 + w1)
        enter("flying the figure-8")
        if stop_after_window:
            end = t0 + w1 + 0.5
            conn.wait_until(lambda s: s.time_s is not None and s.time_s >= end, end - t0 + 30.0,
                            "end of the measured loop", abort=conn.left_mission)
            outcome.manoeuvre = (t0, end)
            enter("done")
            outcome.sim_s = conn.state.time_s
            return outcome
        reached = conn.wait_mission_item(figure_seq, budget)
        outcome.manoeuvre = (reached - total, reached)
        outcome.window = (reached - total + w0, reached - total + w1)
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
        _time_flight(outcome, armed_at, conn.state.time_s)
    outcome.sim_s = conn.state.time_s if conn.state.time_s is not None else math.nan
    return outcome


def _time_flight(outcome: FlightOutcome, armed_at: list[float], sim_now_s: float | None) -> None:
    """The flight's vehicle and wall-clock time from the arm command (``armed_at``: wall, vehicle) to now."""
    if armed_at and sim_now_s is not None:
        outcome.flight_wall_s = time.monotonic() - armed_at[0]
        outcome.flight_sim_s = sim_now_s - armed_at[1]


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


def analyse_run(run_dir: str | Path, csv_path: str | Path, outcome: FlightOutcome, *, condition: str,
                controller: str, wall_s: float, label: str | None = None, airframe=None, setting: str = "realistic",
                extra: Mapping[str, Any] | None = None) -> RunResult | None:
    """Metrics, mechanism events, Figs. 5-7 and the report of one recorded flight.

    The tracking metrics are over the outcome's window; the events (ground contact, masses
    on stops, flips: :func:`gcs.events.flight_events`) over the whole manoeuvre, and the
    failure reason counts its times from the manoeuvre's start.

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
    span = outcome.manoeuvre if outcome.manoeuvre is not None else (None, None)
    events = flight_events(table, t_start=span[0], t_end=span[1], half_side_m=airframe.frame_side_m / 2.0,
                           gear_height_m=airframe.gear_height_m, travel_limit_m=airframe.mass_travel_m)
    failure = failure_reason(events, outcome.status, t_zero=span[0] if span[0] is not None else 0.0)
    label = label or f"{condition} / {controller}"
    files: dict[str, Any] = {"tlog": Path(csv_path).with_suffix(".tlog"), "csv": Path(csv_path)}
    try:
        files.update(plot_run(table, run_dir, t_range=outcome.manoeuvre, travel_limit_m=airframe.mass_travel_m,
                              label=label))
    except Exception as exc:  # a plot must not lose the numbers
        log.error("%s: plots failed: %s", run_dir, exc)
    return RunResult(condition, controller, metrics, wall_s, directory=run_dir, files=files, label=label,
                     status=outcome.status, setting=setting, events=events, failure=failure, extra=dict(extra or {}))
