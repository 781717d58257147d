"""Animations of recorded flights: the vehicle drawn to scale, moving as it flew.

:func:`animate_flight` draws, frame by frame, in the plane of the figure-8 (the plane
:func:`gcs.plots.detect_plane` finds) or in 3-D: the square frame at its attitude, the four
moving masses at their measured displacements (masses 1 and 3 on the frame sides at body
y = +-l/2, displaced chi along body x; masses 2 and 4 at body x = +-l/2, displaced upsilon
along body y: docs/model.md), the two coaxial rotors above the frame centre with arrows of
their thrust ``b Omega^2`` along body -z, the reference path, the flown trace and a read-out
of time, tracking error and mass displacements. The pose is the ground truth where the
recording has it, else the estimate. Frames are taken every ``speedup / fps`` seconds of
vehicle time (sample and hold of the table), so the animation plays at ``speedup`` times
real time. matplotlib (Agg) draws the picture, and only the moving artists are redrawn per frame
(blitting, about ten times faster than redrawing the figure, which matplotlib.animation's writers
do); Pillow writes the GIF with one palette for all frames; MP4 goes through ffmpeg when the
optional ``imageio-ffmpeg`` package provides it (``pip install 'mmc-birotor[video]'``).
"""

from __future__ import annotations

import logging
import math
from pathlib import Path
from typing import Mapping

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from .plots import PLANES, detect_plane

__all__ = ["AnimationError", "animate_flight", "frame_times", "vehicle_points"]

log = logging.getLogger(__name__)

#: Drawing only (the model has no rotor geometry): rotor discs above the frame centre, m (FRD z, up negative).
ROTOR_Z_M = (-0.06, -0.11)
ROTOR_RADIUS_M = 0.165  # a 13-inch propeller (the airframe's rotor inertia assumption)
#: Thrust-arrow scale: half the weight (one rotor at hover) is drawn this long, m.
ARROW_HOVER_M = 0.25
_AXIS = {"north": (0, 1.0), "east": (1, 1.0), "altitude": (2, -1.0)}
#: The drawing's colours (matplotlib's tab10 ones used below, black and greys).
_COLOURS = ("#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#000000", "#999999", "#cccccc")


class AnimationError(ValueError):
    """The flight cannot be animated (no pose in it, a bad option, no encoder for the format)."""


def _rotation(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """FRD-to-NED rotation of ZYX Euler angles."""
    cr, sr, cp, sp, cy, sy = math.cos(roll), math.sin(roll), math.cos(pitch), math.sin(pitch), math.cos(yaw), \
        math.sin(yaw)
    return np.array([[cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
                     [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
                     [-sp, cp * sr, cp * cr]])


def vehicle_points(position_ned_m, euler_rad, chi_m: float, upsilon_m: float, thrust_n: tuple[float, float],
                   frame_side_m: float, weight_n: float) -> dict[str, np.ndarray]:
    """NED points of the vehicle's drawing at one instant.

    Returns
    -------
    dict
        ``frame`` (5 x 3, the closed square), ``masses`` (4 x 3, masses 1-4), ``rotors`` (2 x 2 x 3, the
        ends of each rotor disc seen edge-on), ``arrows`` (2 x 2 x 3, base and tip of each thrust arrow).
    """
    r = _rotation(*euler_rad)
    p = np.asarray(position_ned_m, dtype=float)
    h = frame_side_m / 2.0
    body = {
        "frame": np.array([[h, h, 0], [h, -h, 0], [-h, -h, 0], [-h, h, 0], [h, h, 0]], dtype=float),
        "masses": np.array([[chi_m, h, 0], [h, upsilon_m, 0], [chi_m, -h, 0], [-h, upsilon_m, 0]], dtype=float),
        "rotors": np.array([[[0, -ROTOR_RADIUS_M, z], [0, ROTOR_RADIUS_M, z]] for z in ROTOR_Z_M], dtype=float),
    }
    scale = ARROW_HOVER_M / (weight_n / 2.0)
    body["arrows"] = np.array([[[0, 0, z], [0, 0, z - max(t, 0.0) * scale]] for z, t in zip(ROTOR_Z_M, thrust_n)])
    return {k: v @ r.T + p for k, v in body.items()}


def frame_times(t_s: np.ndarray, fps: float, speedup: float, t_range=None) -> np.ndarray:
    """Vehicle times of the animation frames: every ``speedup / fps`` s over the table (or ``t_range``)."""
    if not (math.isfinite(fps) and fps > 0 and math.isfinite(speedup) and speedup > 0):
        raise AnimationError(f"fps and speed-up must be positive, got {fps!r} and {speedup!r}")
    lo, hi = float(t_s[0]), float(t_s[-1])
    if t_range is not None:
        lo, hi = max(lo, t_range[0]), min(hi, t_range[1])
    if hi <= lo:
        raise AnimationError("the recording spans no time to animate")
    step = speedup / fps
    return lo + step * np.arange(int(math.floor((hi - lo) / step)) + 1)


def _pose_columns(tab: Mapping[str, np.ndarray]) -> str:
    for prefix in ("truth", "est"):
        cols = [f"{prefix}_{a}_m" for a in "xyz"] + [f"{prefix}_{a}_rad" for a in ("roll", "pitch", "yaw")]
        if all(c in tab for c in cols) and np.isfinite(tab[f"{prefix}_x_m"]).any() \
                and np.isfinite(tab[f"{prefix}_roll_rad"]).any():
            return prefix
    raise AnimationError("the recording has no pose (position and attitude, truth or estimate) to draw")


def animate_flight(table: Mapping[str, np.ndarray], out: str | Path, *, fps: float = 10.0, speedup: float = 1.0,
                   view: str = "plane", plane: str = "auto", t_range=None, airframe=None, dpi: int = 80,
                   size_in: tuple[float, float] = (6.4, 4.8), title: str | None = None) -> dict:
    """Render an animation of a recorded flight into ``out`` (.gif or .mp4).

    Parameters
    ----------
    table : mapping
        The recorder's columns (:func:`gcs.flight_data.load_flight`'s table).
    fps : float
        Frames per second of the animation.
    speedup : float
        Vehicle seconds per second of animation (1: real time).
    view : {"plane", "3d"}
    plane : str
        ``"auto"`` or a key of :data:`gcs.plots.PLANES` (for the plane view).
    t_range : (float, float), optional
        Vehicle-time span to animate (default: the whole recording).
    airframe : Airframe, optional
        For the frame size and the thrust (default: the reference airframe).
    dpi, size_in : int, (float, float)
        The picture is ``size_in * dpi`` pixels.

    Returns
    -------
    dict
        ``path``, ``frames``, ``size_px`` (width, height), ``fps``, ``speedup``.

    Raises
    ------
    AnimationError
        If the table has no pose, the options are bad or no encoder writes the format.
    """
    from firmware_py.interface.airframe import reference_airframe

    out = Path(out)
    suffix = out.suffix.lower()
    if suffix not in (".gif", ".mp4"):
        raise AnimationError(f"{out.name}: the animation is written as .gif or .mp4")
    if view not in ("plane", "3d"):
        raise AnimationError(f"view must be 'plane' or '3d', got {view!r}")
    af = airframe if airframe is not None else reference_airframe()
    tab = {k: np.asarray(v, dtype=float) for k, v in table.items()}
    prefix = _pose_columns(tab)
    t = tab["time_s"]
    times = frame_times(t, fps, speedup, t_range)
    idx = np.clip(np.searchsorted(t, times, side="right") - 1, 0, t.size - 1)
    pos = np.column_stack([tab[f"{prefix}_{a}_m"] for a in "xyz"])
    euler = np.column_stack([tab[f"{prefix}_{a}_rad"] for a in ("roll", "pitch", "yaw")])
    ref = np.column_stack([tab.get(f"ref_{a}_m", np.full(t.size, np.nan)) for a in "xyz"])
    chi = np.nan_to_num(tab.get("chi_m", np.zeros(t.size)))
    ups = np.nan_to_num(tab.get("upsilon_m", np.zeros(t.size)))
    b = af.thrust_coeff_n_s2 * af.rotor_efficiency
    w1 = np.nan_to_num(tab.get("rotor1_rad_s", np.zeros(t.size)))
    w2 = np.nan_to_num(tab.get("rotor2_rad_s", np.zeros(t.size)))
    weight = af.total_mass_kg * af.gravity_m_s2
    if plane == "auto":
        plane = detect_plane(tab, t_range)
    if plane not in PLANES:
        raise AnimationError(f"plane must be 'auto' or one of {', '.join(PLANES)}, got {plane!r}")
    h_name, v_name = PLANES[plane][0], PLANES[plane][1]

    def project(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        (ih, sh), (iv, sv) = _AXIS[h_name], _AXIS[v_name]
        return sh * points[..., ih], sv * points[..., iv]

    fig = Figure(figsize=size_in, dpi=dpi)
    FigureCanvasAgg(fig)
    finite = np.isfinite(pos).all(axis=1)
    if not finite.any():
        raise AnimationError("the recording has no finite position to draw")
    reach = np.vstack([pos[finite], ref[np.isfinite(ref).all(axis=1)]])
    margin = af.frame_side_m
    if view == "3d":
        ax = fig.add_subplot(projection="3d")
        east, north, up = reach[:, 1], reach[:, 0], -reach[:, 2]
        centre = np.array([east.mean(), north.mean(), up.mean()])
        half = max(np.ptp(east), np.ptp(north), np.ptp(up)) / 2 + margin
        ax.set_xlim(centre[0] - half, centre[0] + half)
        ax.set_ylim(centre[1] - half, centre[1] + half)
        ax.set_zlim(max(0.0, centre[2] - half), centre[2] + half)
        ax.set_xlabel("east (m)")
        ax.set_ylabel("north (m)")
        ax.set_zlabel("altitude (m)")

        def xyz(points):
            return points[..., 1], points[..., 0], -points[..., 2]

        ax.plot(*xyz(ref), color="0.6", lw=1.0, ls="--", label="reference")
        trace, = ax.plot([], [], [], color="tab:blue", lw=1.0, label="flown")
        frame_line, = ax.plot([], [], [], color="k", lw=2.0)
        masses = [ax.plot([], [], [], "o", color=c, ms=6)[0] for c in ("tab:red", "tab:green", "tab:red", "tab:green")]
        rotors = [ax.plot([], [], [], color="tab:purple", lw=2.0)[0] for _ in range(2)]
        arrows = [ax.plot([], [], [], color="tab:orange", lw=2.0)[0] for _ in range(2)]
        readout = ax.text2D(0.02, 0.95, "", transform=ax.transAxes, family="monospace", fontsize=8, va="top")

        def put(line, points):
            x, y, z = xyz(points)
            line.set_data(np.atleast_1d(x), np.atleast_1d(y))
            line.set_3d_properties(np.atleast_1d(z))
    else:
        ax = fig.add_subplot()
        hh, vv = project(reach)
        ax.set_xlim(hh.min() - margin, hh.max() + margin)
        ax.set_ylim(vv.min() - margin, vv.max() + margin)
        ax.set_aspect("equal")
        ax.set_xlabel(f"{h_name} (m)")
        ax.set_ylabel(f"{v_name} (m)")
        ax.grid(True, lw=0.3)
        ax.plot(*project(ref), color="0.6", lw=1.0, ls="--", label="reference")
        trace, = ax.plot([], [], color="tab:blue", lw=1.0, label="flown")
        frame_line, = ax.plot([], [], color="k", lw=2.0)
        masses = [ax.plot([], [], "o", color=c, ms=6)[0] for c in ("tab:red", "tab:green", "tab:red", "tab:green")]
        rotors = [ax.plot([], [], color="tab:purple", lw=2.0)[0] for _ in range(2)]
        arrows = [ax.plot([], [], color="tab:orange", lw=2.0)[0] for _ in range(2)]
        readout = ax.text(0.02, 0.97, "", transform=ax.transAxes, family="monospace", fontsize=8, va="top")

        def put(line, points):
            x, y = project(points)
            line.set_data(np.atleast_1d(x), np.atleast_1d(y))
    ax.legend(loc="lower right", fontsize=7)
    speed_text = "real time" if speedup == 1 else f"{speedup:g}x real time"
    fig.suptitle(title or f"Flight ({speed_text}; frame {af.frame_side_m:g} m to scale)", fontsize=9)

    def draw(k: int):
        i = idx[k]
        pts = vehicle_points(pos[i], euler[i], chi[i], ups[i], (b * w1[i] ** 2, b * w2[i] ** 2), af.frame_side_m,
                             weight)
        put(trace, pos[:i + 1][finite[:i + 1]])
        put(frame_line, pts["frame"])
        for j, line in enumerate(masses):
            put(line, pts["masses"][j:j + 1])
        for j in range(2):
            put(rotors[j], pts["rotors"][j])
            put(arrows[j], pts["arrows"][j])
        err = float(np.linalg.norm(pos[i] - ref[i])) if np.isfinite(ref[i]).all() else math.nan
        readout.set_text(f"t {t[i]:7.2f} s   error {err * 100:6.1f} cm\n"
                         f"chi {chi[i] * 100:+6.1f} cm  ups {ups[i] * 100:+6.1f} cm")
        return [trace, frame_line, *masses, *rotors, *arrows, readout]

    out.parent.mkdir(parents=True, exist_ok=True)
    canvas = fig.canvas
    animated = draw(0)
    for artist in animated:
        artist.set_animated(True)
    canvas.draw()  # the static picture: axes, grid, reference, legend
    background = canvas.copy_from_bbox(fig.bbox)
    width, height = canvas.get_width_height()

    def render(k: int) -> bytes:
        canvas.restore_region(background)
        for artist in draw(k):
            ax.draw_artist(artist)
        return bytes(canvas.buffer_rgba())

    if suffix == ".gif":
        _write_gif(out, (render(k) for k in range(len(times))), (width, height), fps)
    else:
        _write_mp4(out, (render(k) for k in range(len(times))), (width, height), fps)
    return {"path": out, "frames": len(times), "size_px": (width, height), "fps": fps, "speedup": speedup}


def _write_gif(out: Path, frames, size: tuple[int, int], fps: float) -> None:
    """A looping GIF through Pillow; one palette (the first frame's) for all frames, no dithering."""
    from PIL import Image

    images = []
    palette = None
    for rgba in frames:
        im = Image.frombuffer("RGBA", size, rgba, "raw", "RGBA", 0, 1).convert("RGB")
        if palette is None:  # the first frame and a swatch of every drawing colour, so none is merged away
            sample = Image.new("RGB", (size[0], size[1] + 8), "white")
            sample.paste(im, (0, 0))
            for j, colour in enumerate(_COLOURS):
                sample.paste(Image.new("RGB", (8, 8), colour), (8 * j, size[1]))
            palette = sample.quantize(colors=96, method=Image.Quantize.MEDIANCUT)
        images.append(im.quantize(palette=palette, dither=Image.Dither.NONE))
    images[0].save(out, save_all=True, append_images=images[1:], duration=int(round(1000.0 / fps)), loop=0,
                   optimize=False)


def _write_mp4(out: Path, frames, size: tuple[int, int], fps: float) -> None:
    """An H.264 MP4 through the ffmpeg binary of the optional imageio-ffmpeg package."""
    try:
        import imageio_ffmpeg
    except ImportError:
        raise AnimationError("MP4 needs ffmpeg: pip install 'mmc-birotor[video]' (imageio-ffmpeg), or write .gif") \
            from None
    writer = imageio_ffmpeg.write_frames(str(out), size, pix_fmt_in="rgba", fps=fps, codec="libx264",
                                         output_params=["-pix_fmt", "yuv420p"], macro_block_size=1)
    writer.send(None)
    try:
        for rgba in frames:
            writer.send(rgba)
    finally:
        writer.close()
