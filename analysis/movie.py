"""A movie of one log without Foxglove: ``delayfleet analyze LOG --movie out.gif`` (or .mp4).

Each frame shows, at one instant of the run: the trajectories so far (faint trails), the
robots in their colours, the formation edges coloured by length error (the scene
channels' colours, :func:`~delayfleet.scene_geometry.edge_colors`: green right, red too
long, blue too short), the target shape fitted onto the robots (grey, dashed), the
ghosts (where each robot believed each neighbour was at its newest tick, from the
diagnostics' ``neighbour_z``, joined by a thin line to that neighbour's true position),
and the run time with the worst edge error.

Everything comes from the log's ``/world/truth`` and ``/robot/<i>/diag`` records (read by
:mod:`delayfleet.analysis.reader`), not from the scene channels. Frames are drawn with
one matplotlib figure whose artists are updated in place (Agg backend, chosen here),
then written by Pillow (GIF, one palette made of the colours drawn, each blended with
white: quantizing to it is fast and keeps every robot's colour) or piped to ``ffmpeg`` (MP4, only when
it is on PATH: otherwise a clear error, before any frame is drawn).
"""

from __future__ import annotations

import shutil
import subprocess
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from delayfleet.analysis.reader import LogData
from delayfleet.analysis.report import edges_of, formation_points, scenario_of
from delayfleet.errors import DelayfleetError
from delayfleet.scene_geometry import edge_colors, edge_errors, fit_target, robot_colors

__all__ = [
    "MovieResult",
    "check_movie_path",
    "check_movie_speed",
    "frame_times",
    "render_movie",
    "write_movie",
]

Arr = NDArray[np.float64]
FORMATS = (".gif", ".mp4")


@dataclass(frozen=True)
class MovieResult:
    """What was written: the file, its frame count, frames per second, pixel size, and
    the max |e_ij| [m] its last frame shows (of the analysis' points: for unicycles the
    points ahead of the axles; NaN when not finite, 0 without edges)."""

    path: Path
    frames: int
    fps: float
    size: tuple[int, int]
    last_max_error_m: float = float("nan")


def gif_delays_ms(frames: int, fps: float) -> list[int]:
    """Each frame's delay [ms] in a GIF, which stores whole centiseconds: frame k ends at
    k + 1 frame periods rounded to 10 ms, so the movie keeps ``fps`` on average (60 and
    70 ms in turn at 15 fps; one delay of 67 ms, stored as 60, played 10 % fast)."""
    ends = [10 * round((k + 1) * 100 / fps) for k in range(frames)]
    return [max(10, b - a) for a, b in zip([0, *ends[:-1]], ends, strict=True)]


def frame_times(t_end_s: float, fps: float, speed: float) -> Arr:
    """Run times [s] of the frames: ``speed`` seconds of run per second of movie, from 0,
    and ``t_end_s`` itself last (the run's last record: a diverged run's last frame showed
    the state up to a frame period before the divergence)."""
    step = speed / fps
    k = int(np.floor(t_end_s / step + 1e-9))
    times = np.arange(k + 1) * step
    if t_end_s - float(times[-1]) > 1e-9 * max(1.0, t_end_s):
        times = np.append(times, t_end_s)
    return np.asarray(times, dtype=np.float64)


def check_movie_path(path: str | Path) -> str | None:
    """The ffmpeg executable an .mp4 needs (None for a .gif); raises DelayfleetError for
    another suffix or an .mp4 without ffmpeg on PATH (call it before the work starts)."""
    path = Path(path)
    if path.suffix.lower() not in FORMATS:
        raise DelayfleetError(f"--movie {path}: the file must end in .gif or .mp4")
    if path.is_dir():
        raise DelayfleetError(f"--movie {path} is a folder; give a file name ending in .gif")
    for p in path.parents:  # the nearest existing ancestor must be a folder
        if p.exists():
            if not p.is_dir():
                raise DelayfleetError(f"--movie {path}: {p} is a file, not a folder")
            break
    if path.suffix.lower() == ".gif":
        return None
    exe = shutil.which("ffmpeg")
    if exe is None:
        raise DelayfleetError(
            f"--movie {path}: an .mp4 needs ffmpeg on PATH, and there is none here "
            "(install it, e.g. apt-get install ffmpeg), or write a .gif instead"
        )
    return exe


def check_movie_speed(speed: float) -> None:
    """Raise DelayfleetError unless ``speed`` (seconds of run per second of movie) is > 0
    (call it before the work starts, as :func:`check_movie_path`)."""
    if not speed > 0:  # NaN too
        raise DelayfleetError(
            f"--movie-speed {speed:g}: must be > 0 (seconds of run per second of movie)"
        )


def _limits(z: Arr) -> tuple[float, float, float, float]:
    """The square the frames show, of positions z (T, N, 2) [m]: every start, and the
    middle 99 % of all positions (a diverged run's far-away tail would leave the formation
    a dot; the starts alone, the percentiles left out of the frame when most records
    are at the finished shape: three of the hexagon's six)."""
    finite = z[np.all(np.isfinite(z), axis=-1)]
    if finite.size == 0:
        return (-1.0, 1.0, -1.0, 1.0)
    lo = np.percentile(finite, 0.5, axis=0)  # a diverged run: keep the formation visible
    hi = np.percentile(finite, 99.5, axis=0)
    start = z[0][np.all(np.isfinite(z[0]), axis=-1)]
    if start.size:
        lo, hi = np.minimum(lo, start.min(axis=0)), np.maximum(hi, start.max(axis=0))
    c = 0.5 * (lo + hi)
    half = 0.5 * float(max(hi[0] - lo[0], hi[1] - lo[1])) * 1.15 + 0.05
    return (c[0] - half, c[0] + half, c[1] - half, c[1] + half)


def render_movie(
    log: LogData,
    path: str | Path,
    *,
    fps: float = 15.0,
    speed: float = 4.0,
    size_px: int = 560,
    progress: Callable[[int, int], None] | None = None,
) -> MovieResult:
    """Render ``log`` to ``path`` (.gif, or .mp4 with ffmpeg).

    Parameters
    ----------
    log: a log read by :func:`delayfleet.analysis.reader.read_log`.
    path: the output file; its suffix picks the format.
    fps: frames per second of the movie.
    speed: seconds of run time per second of movie (4: a 60 s run plays in 15 s).
    size_px: width and height of a frame [pixels].
    progress: called with (frames done, frames in all) after each frame.

    Raises
    ------
    DelayfleetError: an unknown suffix, or .mp4 without ffmpeg (before anything is drawn).
    """
    out = Path(path)
    ffmpeg = check_movie_path(out)
    check_movie_speed(speed)
    if not fps > 0:
        raise DelayfleetError(f"a movie's frames per second must be > 0, not {fps:g}")
    import matplotlib

    matplotlib.use("Agg", force=True)
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.collections import LineCollection
    from matplotlib.figure import Figure
    from PIL import Image

    truth = log.truth
    n = truth.robots
    t_rec, z_all = truth.t, truth.z
    # what the formation is judged on (the analysis' points): the positions, or for
    # unicycles the points ahead of the axles, which the edges, the error and the target
    # follow; the discs and trails stay on the axles
    p_all = formation_points(scenario_of(log), z_all, truth.theta)
    ei, ej, d = edges_of(log.scenario)
    edges = np.stack([ei, ej, d], axis=1).astype(np.float64) if d.size else np.zeros((0, 3))
    points = np.array(log.scenario["formation"]["points"], dtype=np.float64)
    times = frame_times(float(t_rec[-1]) if t_rec.size else 0.0, fps, speed)
    colours = robot_colors(n)
    dpi = 80
    fig = Figure(figsize=(size_px / dpi, size_px / dpi), dpi=dpi)
    ax = fig.add_axes((0.08, 0.07, 0.9, 0.86))
    x0, x1, y0, y1 = _limits(z_all)
    ax.set_xlim(x0, x1)
    ax.set_ylim(y0, y1)
    ax.set_aspect("equal")
    ax.grid(alpha=0.25)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    sc = log.scenario
    name = (sc.get("run") or {}).get("name", "?")
    passivity = (sc.get("control") or {}).get("passivity", "?")
    ax.set_title(f"{name}, {log.info.get('mode', '?')}, passivity={passivity}", fontsize=10)
    trails = [ax.plot([], [], lw=0.8, alpha=0.35, color=colours[r])[0] for r in range(n)]
    target: Any = LineCollection([], linewidths=0.8, linestyles="--", colors="0.6", zorder=1)
    ax.add_collection(target)
    edge_lines: Any = LineCollection([], linewidths=2.0, zorder=2)
    ax.add_collection(edge_lines)
    ghost_lines: Any = LineCollection([], linewidths=0.6, zorder=3, alpha=0.7)
    ax.add_collection(ghost_lines)
    ghosts = ax.scatter(np.zeros(0), np.zeros(0), s=28, facecolors="none", linewidths=1.0, zorder=4)
    robots = ax.scatter(
        z_all[0, :, 0] if t_rec.size else np.zeros(n),
        z_all[0, :, 1] if t_rec.size else np.zeros(n),
        s=70,
        c=colours,
        edgecolors="black",
        linewidths=0.6,
        zorder=5,
    )
    stamp = ax.text(
        0.02, 0.97, "", transform=ax.transAxes, va="top", fontsize=10, family="monospace"
    )
    ax.text(
        0.98,
        0.02,
        "edges: green right length, red too long, blue too short\n"
        + ("(between the points ahead of the axles)\n" if truth.theta is not None else "")
        + "rings: where each robot believes its neighbours are (ghosts)",
        transform=ax.transAxes,
        ha="right",
        va="bottom",
        fontsize=7,
        color="0.3",
    )
    # the diagnostics, per robot: tick times and beliefs (K, N, 2)
    beliefs = {
        r: (dg.t, dg.neighbour_z) for r, dg in log.diag.items() if dg.neighbour_z.shape[0] > 0
    }
    canvas: Any = FigureCanvasAgg(fig)  # matplotlib's Agg methods are untyped
    # blitting: the axes, ticks and labels are drawn once; each frame restores them and
    # draws only what moves (text layout was half of the time per frame)
    moving = [*trails, target, edge_lines, ghost_lines, ghosts, robots, stamp]
    for a in moving:
        a.set_animated(True)
    canvas.draw()
    background = canvas.copy_from_bbox(fig.bbox)
    frames: list[Any] = []
    proc = None
    if ffmpeg is not None:
        proc = subprocess.Popen(
            [
                ffmpeg, "-y", "-loglevel", "error", "-f", "rawvideo", "-pix_fmt", "rgb24",
                "-s", f"{size_px}x{size_px}", "-r", f"{fps:g}", "-i", "-",
                "-pix_fmt", "yuv420p", "-vcodec", "libx264", str(out),
            ],
            stdin=subprocess.PIPE,
        )  # fmt: skip
    palette = None
    worst = float("nan")  # max |e| of the frame drawn last [m]
    try:
        for k, t in enumerate(times):
            idx = int(np.searchsorted(t_rec, t, side="right")) - 1
            idx = max(idx, 0)
            z, p = z_all[idx], p_all[idx]
            for r in range(n):
                trails[r].set_data(z_all[: idx + 1, r, 0], z_all[: idx + 1, r, 1])
            robots.set_offsets(np.nan_to_num(z, nan=1e9))
            if edges.shape[0]:
                err = edge_errors(p, edges)
                edge_lines.set_segments(np.stack([p[ei], p[ej]], axis=1))
                edge_lines.set_colors(edge_colors(err, d))
                worst = float(np.nanmax(np.abs(err))) if np.any(np.isfinite(err)) else np.nan
                tp = fit_target(points, p)
                target.set_segments(np.stack([tp[ei], tp[ej]], axis=1))
            else:
                worst = 0.0
            g_xy, g_col, g_seg = _ghosts(beliefs, float(t_rec[idx]), p, colours)
            ghosts.set_offsets(g_xy if len(g_xy) else np.zeros((0, 2)))
            ghosts.set_edgecolor(g_col if len(g_col) else "none")
            ghost_lines.set_segments(g_seg)
            ghost_lines.set_colors(g_col if len(g_col) else "none")
            stamp.set_text(f"t = {t_rec[idx]:6.2f} s\nmax |e| = {worst * 1e3:7.1f} mm")
            canvas.restore_region(background)
            for a in moving:
                ax.draw_artist(a)
            rgb = np.asarray(canvas.buffer_rgba())[:, :, :3]
            if proc is not None:
                assert proc.stdin is not None
                proc.stdin.write(np.ascontiguousarray(rgb).tobytes())
            else:
                if palette is None:
                    palette = _palette(colours, Image)
                frames.append(
                    Image.fromarray(rgb).quantize(palette=palette, dither=Image.Dither.NONE)
                )
            if progress is not None:
                progress(k + 1, len(times))
    finally:
        if proc is not None:
            assert proc.stdin is not None
            proc.stdin.close()
            code = proc.wait()
            if code != 0:
                raise DelayfleetError(f"--movie {out}: ffmpeg failed (exit code {code})")
    if proc is None:
        out.parent.mkdir(parents=True, exist_ok=True)
        frames[0].save(
            out,
            save_all=True,
            append_images=frames[1:],
            duration=gif_delays_ms(len(frames), fps),
            loop=0,
            optimize=False,
        )
    return MovieResult(out, len(times), fps, (size_px, size_px), worst)


def _palette(colours: Arr, image: Any) -> Any:
    """A 256-colour palette image: the robot colours, the edge-error ramp, black and greys,
    each blended with white in 8 steps (antialiasing and alpha produce such blends)."""
    ramp = np.linspace(-1.0, 1.0, 17)
    base = np.concatenate(
        [
            colours[:10],
            edge_colors(ramp, np.ones_like(ramp)),
            np.array([[0.0, 0.0, 0.0], [0.3, 0.3, 0.3], [0.6, 0.6, 0.6]]),
        ]
    )
    w = np.linspace(0.0, 1.0, 8)[:, None, None]
    rgb = (base[None] * (1 - w) + w).reshape(-1, 3)[:256]
    flat = np.round(rgb * 255).astype(np.uint8).reshape(-1)
    pal = image.new("P", (1, 1))
    pal.putpalette(flat.tolist() + [255] * (768 - flat.size))
    return pal


def _ghosts(
    beliefs: dict[int, tuple[Arr, Arr]], t: float, z: Arr, colours: Arr
) -> tuple[Arr, list[Any], list[Any]]:
    """Believed positions (G, 2), their colours (the neighbour's), and segments ghost ->
    true position, from each robot's newest diagnostics at or before ``t``."""
    xy: list[Any] = []
    col: list[Any] = []
    seg: list[Any] = []
    for _i, (tk, bz) in beliefs.items():
        k = int(np.searchsorted(tk, t, side="right")) - 1
        if k < 0:
            continue
        for j in range(bz.shape[1]):
            p = bz[k, j]
            if np.all(np.isfinite(p)):
                xy.append(p)
                col.append(colours[j])
                seg.append([p, z[j]])
    return np.array(xy, dtype=np.float64).reshape(-1, 2), col, seg


def write_movie(log: LogData, path: str | Path, console: Any, *, speed: float = 4.0) -> MovieResult:
    """:func:`render_movie` with a progress bar on ``console`` (a rich Console, stderr)."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TimeElapsedColumn

    with Progress(
        "movie",
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        console=console,
        transient=False,
    ) as bar:
        task = bar.add_task("frames", total=None)

        def step(done: int, total: int) -> None:
            bar.update(task, completed=done, total=total)

        return render_movie(log, path, speed=speed, progress=step)
