"""PNG plots of recorded flights in the style of the paper's Figs. 5-9.

Built on matplotlib's object API with the Agg canvas: no pyplot, no display, no global
backend change. ``*_figure`` functions return the :class:`matplotlib.figure.Figure`;
``plot_*`` functions write it as PNG and return the path.

Plot coordinates come from the NED table: north = x, east = y, altitude = -z (above the
home). The flight plane is ``"east-up"`` (the paper's vertical figure-8: its y is east and
its z altitude), ``"north-up"`` (vertical, heading north) or ``"north-east"`` (horizontal;
drawn as a map, east to the right, north up); ``"auto"`` picks the two NED axes along which
the reference (else the flown path) spreads most.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from .recorder import as_table

__all__ = [
    "PLANES",
    "detect_plane",
    "mass_figure",
    "mass_overlay_figure",
    "plot_mass",
    "plot_mass_overlay",
    "plot_overlays",
    "plot_run",
    "plot_states",
    "plot_trajectories_overlay",
    "plot_trajectory",
    "states_figure",
    "trajectories_overlay_figure",
    "trajectory_figure",
]

log = logging.getLogger(__name__)

#: plane -> (horizontal plot axis, vertical plot axis, attitude angles, masses that steer it)
PLANES: dict[str, tuple[str, str, tuple[str, ...], tuple[str, ...]]] = {
    "east-up": ("east", "altitude", ("roll",), ("upsilon",)),
    "north-up": ("north", "altitude", ("pitch",), ("chi",)),
    "north-east": ("east", "north", ("roll", "pitch"), ("chi", "upsilon")),
}
_AXIS = {"north": ("x", 1.0), "east": ("y", 1.0), "altitude": ("z", -1.0)}
_LABEL = {"north": "north (m)", "east": "east (m)", "altitude": "altitude (m)"}
_MASS = {"chi": ("chi_m", "χ"), "upsilon": ("upsilon_m", "Υ")}
_DPI = 120

Table = Mapping[str, Any] | str | Path


def _coord(tab: Mapping[str, np.ndarray], prefix: str, axis: str) -> np.ndarray:
    suffix, sign = _AXIS[axis]
    col = tab.get(f"{prefix}_{suffix}_m")
    return np.full(tab["time_s"].shape, np.nan) if col is None else sign * col


def _has(tab: Mapping[str, np.ndarray], prefix: str) -> bool:
    return any(np.isfinite(tab.get(f"{prefix}_{a}_m", np.array([np.nan]))).any() for a in "xyz")


def _actual(tab: Mapping[str, np.ndarray]) -> tuple[str, str]:
    """Column prefix and legend name of the flown path: the ground truth, else the estimate."""
    if _has(tab, "truth"):
        return "truth", "actual"
    log.warning("no ground truth in the table; plotting the estimate")
    return "est", "estimate"


def _window(tab: Mapping[str, np.ndarray], t_range: Sequence[float] | None) -> dict[str, np.ndarray]:
    if t_range is None:
        return dict(tab)
    t = tab["time_s"]
    keep = (t >= t_range[0]) & (t <= t_range[1])
    return {k: v[keep] for k, v in tab.items()}


def detect_plane(table: Table, t_range: Sequence[float] | None = None) -> str:
    """The flight plane (a key of :data:`PLANES`) from the spread of the reference or path."""
    tab = _window(as_table(table), t_range)
    prefix = "ref" if _has(tab, "ref") else "truth" if _has(tab, "truth") else "est"
    spread = {}
    for axis in ("north", "east", "altitude"):
        v = _coord(tab, prefix, axis)
        v = v[np.isfinite(v)]
        spread[axis] = float(v.max() - v.min()) if v.size else 0.0
    if not any(spread.values()):
        log.warning("no position data to detect the flight plane; assuming the paper's east-up plane")
        return "east-up"
    smallest = min(spread, key=spread.get)
    return {"north": "east-up", "east": "north-up", "altitude": "north-east"}[smallest]


def _resolve_plane(tab: Mapping[str, np.ndarray], plane: str, t_range: Sequence[float] | None) -> str:
    if plane == "auto":
        return detect_plane(tab, t_range)
    if plane not in PLANES:
        raise ValueError(f"unknown plane {plane!r}; choose auto or one of {', '.join(PLANES)}")
    return plane


def _figure(width: float, height: float, **margins: float) -> Figure:
    """A figure with fixed margins (a layout engine would double the drawing time)."""
    fig = Figure(figsize=(width, height))
    fig.subplots_adjust(**{"left": 0.11, "right": 0.97, "bottom": 0.1, "top": 0.9, **margins})
    return fig


def _save(fig: Figure, path: str | Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    FigureCanvasAgg(fig)
    fig.savefig(path, dpi=_DPI, pil_kwargs={"compress_level": 1})
    log.debug("wrote %s", path)
    return path


def states_figure(table: Table, *, plane: str = "auto", t_range: Sequence[float] | None = None,
                  title: str | None = None) -> Figure:
    """Fig. 5: the in-plane positions and the attitude against the reference over time."""
    tab = _window(as_table(table), t_range)
    plane = _resolve_plane(tab, plane, None)
    h, v, angles, _ = PLANES[plane]
    prefix, name = _actual(tab)
    t = tab["time_s"]
    fig = _figure(8.0, 7.0, bottom=0.08, top=0.93, hspace=0.12)
    axes = fig.subplots(3, 1, sharex=True)
    for ax, axis in zip(axes[:2], (h, v)):
        ax.plot(t, _coord(tab, prefix, axis), label=name)
        ax.plot(t, _coord(tab, "ref", axis), "--", label="desired")
        ax.set_ylabel(_LABEL[axis])
        ax.legend(loc="upper right")
        ax.grid(True, alpha=0.3)
    ax = axes[2]
    for angle in angles:
        col = tab.get(f"{prefix}_{angle}_rad")
        if col is not None:
            ax.plot(t, np.degrees(col), label=f"{angle} ({name})")
    ax.set_ylabel("attitude (deg)")
    ax.set_xlabel("time (s)")
    ax.legend(loc="upper right")
    ax.grid(True, alpha=0.3)
    fig.suptitle(title or "Response to the figure-8 reference")
    return fig


def plot_states(table: Table, path: str | Path, **kwargs: Any) -> Path:
    """Write :func:`states_figure` as PNG; returns the path."""
    return _save(states_figure(table, **kwargs), path)


def _plane_axes(ax, plane: str) -> None:
    h, v, _, _ = PLANES[plane]
    ax.set_xlabel(_LABEL[h])
    ax.set_ylabel(_LABEL[v])
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, alpha=0.3)


def trajectory_figure(table: Table, *, plane: str = "auto", t_range: Sequence[float] | None = None,
                      title: str | None = None) -> Figure:
    """Fig. 6: the flown path against the desired one in the flight plane."""
    tab = _window(as_table(table), t_range)
    plane = _resolve_plane(tab, plane, None)
    h, v, _, _ = PLANES[plane]
    prefix, name = _actual(tab)
    fig = _figure(7.0, 5.5, left=0.12)
    ax = fig.subplots()
    ax.plot(_coord(tab, prefix, h), _coord(tab, prefix, v), label=name)
    ax.plot(_coord(tab, "ref", h), _coord(tab, "ref", v), "k--", label="desired")
    _plane_axes(ax, plane)
    ax.legend(loc="upper right")
    ax.set_title(title or f"Trajectory in the {plane} plane")
    return fig


def plot_trajectory(table: Table, path: str | Path, **kwargs: Any) -> Path:
    """Write :func:`trajectory_figure` as PNG; returns the path."""
    return _save(trajectory_figure(table, **kwargs), path)


def _limit_lines(ax, travel_limit_m: float | None) -> None:
    if travel_limit_m is not None:
        for sign in (1.0, -1.0):
            ax.axhline(sign * travel_limit_m, color="grey", linestyle=":", linewidth=1.0)


def mass_figure(table: Table, *, travel_limit_m: float | None = 0.2, t_range: Sequence[float] | None = None,
                title: str | None = None) -> Figure:
    """Fig. 7: both mass displacements over time, with the travel limits dotted."""
    tab = _window(as_table(table), t_range)
    fig = _figure(8.0, 4.0, bottom=0.13, top=0.9)
    ax = fig.subplots()
    for column, symbol in _MASS.values():
        if column in tab:
            ax.plot(tab["time_s"], tab[column], label=f"{symbol} ({column[:-2]})")
    _limit_lines(ax, travel_limit_m)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("mass displacement (m)")
    ax.legend(loc="upper right")
    ax.grid(True, alpha=0.3)
    ax.set_title(title or "Displacement of the moving masses")
    return fig


def plot_mass(table: Table, path: str | Path, **kwargs: Any) -> Path:
    """Write :func:`mass_figure` as PNG; returns the path."""
    return _save(mass_figure(table, **kwargs), path)


def _tables(runs: Mapping[str, Table]) -> dict[str, dict[str, np.ndarray]]:
    if not runs:
        raise ValueError("no runs to overlay")
    return {label: as_table(table) for label, table in runs.items()}


def trajectories_overlay_figure(runs: Mapping[str, Table], *, plane: str = "auto",
                                t_range: Sequence[float] | None = None, title: str | None = None) -> Figure:
    """Fig. 8: the paths of several runs (by label) and the desired one in the flight plane."""
    tabs = {label: _window(tab, t_range) for label, tab in _tables(runs).items()}
    first = next(iter(tabs.values()))
    plane = _resolve_plane(first, plane, None)
    h, v, _, _ = PLANES[plane]
    fig = _figure(7.5, 6.0, left=0.12)
    ax = fig.subplots()
    ref = next((tab for tab in tabs.values() if _has(tab, "ref")), None)
    if ref is not None:
        ax.plot(_coord(ref, "ref", h), _coord(ref, "ref", v), "k--", linewidth=1.5, label="desired", zorder=3)
    for label, tab in tabs.items():
        prefix, _ = _actual(tab)
        ax.plot(_coord(tab, prefix, h), _coord(tab, prefix, v), linewidth=1.0, label=label)
    _plane_axes(ax, plane)
    ax.legend(loc="upper right", fontsize="small")
    ax.set_title(title or "Trajectories under the conditions")
    return fig


def plot_trajectories_overlay(runs: Mapping[str, Table], path: str | Path, **kwargs: Any) -> Path:
    """Write :func:`trajectories_overlay_figure` as PNG; returns the path."""
    return _save(trajectories_overlay_figure(runs, **kwargs), path)


def mass_overlay_figure(runs: Mapping[str, Table], *, masses: str | Sequence[str] = "auto", plane: str = "auto",
                        travel_limit_m: float | None = 0.2, t_range: Sequence[float] | None = None,
                        title: str | None = None) -> Figure:
    """Fig. 9: the mass displacement of several runs (by label) over time.

    ``masses`` is ``"chi"``, ``"upsilon"``, a sequence of them, or ``"auto"``: the masses
    that steer in the flight plane (Υ for east-up, χ for north-up, both for horizontal).
    """
    tabs = {label: _window(tab, t_range) for label, tab in _tables(runs).items()}
    if masses == "auto":
        masses = PLANES[_resolve_plane(next(iter(tabs.values())), plane, None)][3]
    elif isinstance(masses, str):
        masses = (masses,)
    unknown = [m for m in masses if m not in _MASS]
    if unknown or not masses:
        raise ValueError(f"unknown masses {unknown}; choose from {', '.join(_MASS)}")
    height = 3.2 * len(masses) + 0.8
    fig = _figure(8.0, height, bottom=0.5 / height, top=1.0 - 0.45 / height, hspace=0.15)
    axes = np.atleast_1d(fig.subplots(len(masses), 1, sharex=True, squeeze=False)[:, 0])
    for ax, mass in zip(axes, masses):
        column, symbol = _MASS[mass]
        for label, tab in tabs.items():
            if column in tab:
                ax.plot(tab["time_s"], tab[column], linewidth=1.0, label=label)
        _limit_lines(ax, travel_limit_m)
        ax.set_ylabel(f"{symbol} (m)")
        ax.legend(loc="upper right", fontsize="small")
        ax.grid(True, alpha=0.3)
    axes[-1].set_xlabel("time (s)")
    fig.suptitle(title or "Displacement of the moving masses under the conditions")
    return fig


def plot_mass_overlay(runs: Mapping[str, Table], path: str | Path, **kwargs: Any) -> Path:
    """Write :func:`mass_overlay_figure` as PNG; returns the path."""
    return _save(mass_overlay_figure(runs, **kwargs), path)


def plot_run(table: Table, out_dir: str | Path, *, plane: str = "auto", travel_limit_m: float | None = 0.2,
             t_range: Sequence[float] | None = None, label: str | None = None) -> dict[str, Path]:
    """Figs. 5, 6 and 7 of one run into ``out_dir``.

    Returns
    -------
    dict
        ``{"fig5_states": path, "fig6_trajectory": path, "fig7_mass": path}``.
    """
    tab = as_table(table)
    plane = _resolve_plane(_window(tab, t_range), plane, None)
    out = Path(out_dir)
    suffix = f" ({label})" if label else ""
    return {
        "fig5_states": plot_states(tab, out / "fig5_states.png", plane=plane, t_range=t_range,
                                   title=f"Response to the figure-8 reference{suffix}"),
        "fig6_trajectory": plot_trajectory(tab, out / "fig6_trajectory.png", plane=plane, t_range=t_range,
                                           title=f"Trajectory in the {plane} plane{suffix}"),
        "fig7_mass": plot_mass(tab, out / "fig7_mass.png", travel_limit_m=travel_limit_m, t_range=t_range,
                               title=f"Displacement of the moving masses{suffix}"),
    }


def plot_overlays(runs: Mapping[str, Table], out_dir: str | Path, *, plane: str = "auto",
                  travel_limit_m: float | None = 0.2, t_range: Sequence[float] | None = None,
                  prefix: str = "") -> dict[str, Path]:
    """Figs. 8 and 9 of several runs (label -> table) into ``out_dir``.

    Returns
    -------
    dict
        ``{"fig8_trajectories": path, "fig9_mass": path}`` (file names start with ``prefix``).
    """
    tabs = _tables(runs)
    plane = _resolve_plane(_window(next(iter(tabs.values())), t_range), plane, None)
    out = Path(out_dir)
    return {
        "fig8_trajectories": plot_trajectories_overlay(tabs, out / f"{prefix}fig8_trajectories.png", plane=plane,
                                                       t_range=t_range),
        "fig9_mass": plot_mass_overlay(tabs, out / f"{prefix}fig9_mass.png", plane=plane,
                                       travel_limit_m=travel_limit_m, t_range=t_range),
    }
