"""``mmc-gcs plot`` and ``mmc-gcs animate``: analysis of flights recorded earlier.

Both read any recording through :func:`gcs.flight_data.load_flight` (.tlog, .ulg, CSV or a
run folder); a damaged or foreign file is a clear error and exit status 1 (2 for bad
options, 4 when the output cannot be written).
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

__all__ = ["animate_command", "plot_command"]

log = logging.getLogger(__name__)

EXIT_OK, EXIT_FAILED, EXIT_USAGE, EXIT_OUTPUT = 0, 1, 2, 4


def _error(message: str, status: int) -> int:
    print(f"mmc-gcs: error: {message}", file=sys.stderr)
    return status


def plot_command(args: argparse.Namespace) -> int:
    """Figs. 5-9 and metrics.json of the given recordings."""
    from firmware_py.interface.airframe import reference_airframe

    from .flight_data import FlightDataError, load_flight
    from .metrics import MetricsError, compute_metrics
    from .plots import PLANES, plot_overlays, plot_run

    if args.plane != "auto" and args.plane not in PLANES:
        return _error(f"--plane must be auto or one of {', '.join(PLANES)}", EXIT_USAGE)
    flights = []
    for name in args.files:
        try:
            flights.append(load_flight(name))
        except FlightDataError as exc:
            return _error(str(exc), EXIT_FAILED)
    first = flights[0].path
    out = Path(args.out) if args.out else first.parent / f"{first.stem}_plots"
    af = reference_airframe()
    summary = {}
    try:
        out.mkdir(parents=True, exist_ok=True)
        for k, flight in enumerate(flights):
            label = flight.path.stem if len(flights) == 1 else f"{k + 1}_{flight.path.stem}"
            for note in flight.notes:
                print(f"mmc-gcs: note: {flight.path}: {note}", file=sys.stderr)
            window = (args.t_start, args.t_end)
            if window == (None, None) and flight.window is not None:
                window = flight.window
            run_dir = out if len(flights) == 1 else out / label
            run_dir.mkdir(parents=True, exist_ok=True)
            entry = {"file": str(flight.path), "kind": flight.kind, "window_s": list(window)}
            try:
                metrics = compute_metrics(flight.table, t_start=window[0], t_end=window[1],
                                          travel_limit_m=af.mass_travel_m, rotor_min_rad_s=af.rotor_speed_min_rad_s,
                                          rotor_max_rad_s=af.rotor_speed_max_rad_s,
                                          energy_coeff=af.drag_torque_coeff_n_m_s2)
                entry["metrics"] = metrics.to_dict()
                print(f"{flight.path}: RMS error {metrics.pos_rms_m:.4f} m, max {metrics.pos_max_m:.4f} m, "
                      f"mass peak {metrics.mass_peak_m:.4f} m over {metrics.window_s:.1f} s")
            except MetricsError as exc:
                entry["metrics"] = None
                print(f"mmc-gcs: note: {flight.path}: no metrics: {exc}", file=sys.stderr)
            entry["figures"] = {k2: str(v) for k2, v in plot_run(
                flight.table, run_dir, plane=args.plane, travel_limit_m=af.mass_travel_m,
                t_range=flight.manoeuvre, label=flight.path.name).items()}
            summary[label] = entry
        overlays = plot_overlays({label: f.table for label, f in zip(summary, flights)}, out, plane=args.plane,
                                 travel_limit_m=af.mass_travel_m, t_range=flights[0].manoeuvre
                                 if len(flights) == 1 else None)
        (out / "metrics.json").write_text(json.dumps({"flights": summary,
                                                      "overlays": {k: str(v) for k, v in overlays.items()}},
                                                     indent=2, default=str) + "\n", encoding="utf-8")
    except OSError as exc:
        return _error(f"cannot write into {out}: {exc.strerror or exc}", EXIT_OUTPUT)
    print(f"plots and metrics: {out}")
    return EXIT_OK


def animate_command(args: argparse.Namespace) -> int:
    """An animation of one recording."""
    from .animate import AnimationError, animate_flight
    from .flight_data import FlightDataError, load_flight

    try:
        flight = load_flight(args.file)
    except FlightDataError as exc:
        return _error(str(exc), EXIT_FAILED)
    out = Path(args.out) if args.out else flight.path.parent / "flight.gif"
    if out.suffix.lower() not in (".gif", ".mp4"):
        return _error(f"--out must end in .gif or .mp4, got {out.name}", EXIT_USAGE)
    t_range = None
    if args.t_start is not None or args.t_end is not None:
        t = flight.table["time_s"]
        t_range = (args.t_start if args.t_start is not None else float(t[0]),
                   args.t_end if args.t_end is not None else float(t[-1]))
    for note in flight.notes:
        print(f"mmc-gcs: note: {flight.path}: {note}", file=sys.stderr)
    try:
        result = animate_flight(flight.table, out, fps=args.fps, speedup=args.speedup, view=args.view,
                                plane=args.plane, t_range=t_range)
    except AnimationError as exc:
        return _error(f"{flight.path}: {exc}", EXIT_FAILED)
    except OSError as exc:
        return _error(f"cannot write {out}: {exc.strerror or exc}", EXIT_OUTPUT)
    w, h = result["size_px"]
    print(f"animation: {out} ({result['frames']} frames, {w}x{h}, {args.fps:g} fps, "
          f"{'real time' if args.speedup == 1 else f'{args.speedup:g}x real time'})")
    return EXIT_OK
