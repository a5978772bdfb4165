"""Figures of one log as PNG (or PDF, SVG) files (matplotlib, Agg backend chosen when
plotting). Colours: tab10 / tab20 up to 20 robots or edges, evenly spaced hues beyond.

:func:`write_plots` writes, into a folder:

- ``edges.png``: every edge length |z_i - z_j| [m] over time with the desired d_ij
  dashed (the paper's Fig. 2 / 3a), and beneath it each edge's error on a log scale;
- ``budget.png``: the passivity budget h_i [J/kg] of every robot (Fig. 3b);
- ``intervention.png``: |u_t - u_hat| [m/s^2] of every robot, log scale (Fig. 3c);
- ``energy.png``: H_i peak - H_i(t0) - h0 [J/kg] with the bound 0 (above 0: violated); for
  unicycles the virtual double integrators' H_i at every tick, the system the bound is about;
- ``trajectories.png``: paths in the plane with the start and end formations drawn (for
  unicycles: the axles' paths, a triangle along the heading at start and end, the
  formation of the points ahead of the axles), and the arena when the scenario sets one
  (Fig. 4).

Nothing is imported or configured at module import; the backend is selected inside
:func:`write_plots` without touching global rc settings.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from delayfleet.analysis import metrics as M
from delayfleet.analysis.reader import LogData
from delayfleet.analysis.report import edges_of, scenario_of
from delayfleet.errors import DelayfleetError
from delayfleet.outputs import prepare_dir
from delayfleet.unicycle import formation_points

__all__ = ["PLOT_FORMATS", "PLOT_NAMES", "write_plots"]

PLOT_NAMES = ("edges", "budget", "intervention", "energy", "trajectories")
_DPI = 110


def _title(log: LogData, what: str) -> str:
    sc = log.scenario
    name = (sc.get("run") or {}).get("name", "?")
    passivity = (sc.get("control") or {}).get("passivity", "?")
    mode = log.info.get("mode", "?")
    note = " (recovered)" if log.recovered else ""
    if any(e.get("kind") == "diverged" for e in log.events):
        note += " DIVERGED"
    # two lines: one ran past the axes into the legend beside them (energy, unicycles)
    return f"{what}\n{name}, {mode}, passivity={passivity}{note}"


def _colours(n: int) -> list[Any]:
    """n colours that can be told apart: tab10 / tab20 up to 20, beyond that n evenly
    spaced hues of a perceptually ordered map (no colour is ever repeated)."""
    import matplotlib

    if n <= 20:
        cmap = matplotlib.colormaps["tab10" if n <= 10 else "tab20"]
        return [cmap(k) for k in range(n)]
    cmap = matplotlib.colormaps["turbo"]
    return [cmap(0.05 + 0.9 * k / (n - 1)) for k in range(n)]


def _robot_legend(fig: Any, log: LogData) -> None:
    if log.diag:
        fig.legend(fontsize=7, loc="outside right upper")


def _event_spans(log: LogData) -> list[tuple[float, float, str]]:
    """(start, end [s], what) of every scripted network event of the log's scenario that
    happened: it starts before the log's last record and lasts at least the relay's 1 ns
    (as the analysis' ``happened``), cut at that record (a run made shorter: its x axis
    is not stretched to an event that never came)."""
    try:
        sc = scenario_of(log)
    except DelayfleetError:
        return []
    t = log.truth.t
    end = float(t[-1]) if t.size else -math.inf
    return [
        (e.at_s, min(e.at_s + e.duration_s, end), e.describe())
        for e in sc.netem.events
        if e.at_s < end and not e.empty
    ]


def _shade(ax: Any, spans: list[tuple[float, float, str]], *, name: bool = False) -> None:
    """Shade each network event's span (labelled once, in the legend if there is one);
    ``name``: also write what each one is at its start, inside the top of the axes (the
    figures whose legend is the figure's, not the axes', would not say it otherwise)."""
    for k, (a, b, what) in enumerate(spans):
        ax.axvspan(
            a, b, color="tab:red", alpha=0.12, lw=0, label=f"network: {what}" if k < 3 else None
        )
        if name and k < 6:  # beyond, the names would crowd the top of the axes
            # an event that starts while an earlier one is on: its name one line lower
            # (two overlapping events' names were printed over each other)
            row = sum(1 for a2, b2, _ in spans[:k] if a2 <= a < b2)
            ax.text(
                a,
                0.98 - 0.06 * row,
                f" {what}",
                transform=ax.get_xaxis_transform(),  # x in data, y in axes fractions
                ha="left",
                va="top",
                fontsize=7,
                color="tab:red",
                clip_on=True,
            )
    if spans and ax.get_legend() is not None:
        ax.legend(fontsize="small", loc="best")


def _energy_excess_series(log: LogData, h0: float) -> list[tuple[M.F64, M.F64]]:
    """Per robot, (times [s], H_i - H_i(t0) - h0 [J/kg]) of the system the passivity bound
    is about, as the analysis judges it: the true energy's peak between records for double
    integrators; for unicycles the virtual double integrator's energy at every tick (from
    the diagnostics; it peaks at a tick), H_i(t0) being the first tick's."""
    truth = log.truth
    if truth.theta is None:
        if not truth.t.size:
            return [(np.zeros(0), np.zeros(0)) for _ in range(truth.robots)]
        excess = M.energy_excess(truth.energy_peak, truth.energy[0], h0)
        return [(truth.t, excess[:, r]) for r in range(truth.robots)]
    out: list[tuple[M.F64, M.F64]] = []
    for r in range(truth.robots):
        dg = log.diag.get(r)
        if dg is None or not dg.energy.size:
            out.append((np.zeros(0), np.zeros(0)))
        else:
            out.append((dg.t, dg.energy - dg.energy[0] - h0))
    return out


def _worst(series: list[tuple[M.F64, M.F64]]) -> tuple[float, int, float] | None:
    """(largest finite excess [J/kg], its robot, its time [s]) over every robot, or None."""
    best: tuple[float, int, float] | None = None
    for r, (tr, er) in enumerate(series):
        finite = np.isfinite(er)
        if not finite.any():
            continue
        k = int(np.argmax(np.where(finite, er, -np.inf)))
        if best is None or er[k] > best[0]:
            best = (float(er[k]), r, float(tr[k]))
    return best


def _distance_m(log: LogData) -> float:
    """A unicycle's projection distance [m] from the log's scenario."""
    return float((log.scenario.get("robot") or {}).get("projection_distance_m", 0.05))


PLOT_FORMATS = ("png", "pdf", "svg")


def write_plots(
    log: LogData, out_dir: str | Path, *, fmt: str = "png", dpi: int = _DPI
) -> list[Path]:
    """Write the figures of ``log`` into ``out_dir`` (created); return their paths.

    Parameters
    ----------
    log: a log read by :func:`delayfleet.analysis.reader.read_log`.
    out_dir: destination folder (created); existing files of the same names are replaced.
    fmt: png, pdf or svg (the vector formats for papers).
    dpi: dots per inch of the PNG (and of any raster part of a PDF or SVG).

    Raises
    ------
    OutputError: ``out_dir`` is a file, or cannot be made or written.
    """
    if fmt not in PLOT_FORMATS:
        raise ValueError(f"plot format {fmt!r}: one of {', '.join(PLOT_FORMATS)}")
    import matplotlib

    matplotlib.use("Agg", force=True)
    from matplotlib.figure import Figure

    out = prepare_dir(out_dir, what="plots folder")
    truth = log.truth
    t = truth.t
    n = truth.robots
    colours = _colours(n)
    i, j, d = edges_of(log.scenario)
    paths: list[Path] = []

    spans = _event_spans(log)

    def save(fig: Any, name: str) -> None:
        if name != "trajectories":  # every other figure has time on its x axis
            for k, ax in enumerate(fig.axes):
                _shade(ax, spans, name=k == 0)
        path = out / f"{name}.{fmt}"
        fig.savefig(path, dpi=dpi)
        paths.append(path)

    # edges: lengths with the desired lengths dashed, and beneath them the errors
    # ||z_i - z_j| - d_ij| on a log scale (convergence is exponential: a straight line)
    fig = Figure(figsize=(8, 6.5), layout="constrained")
    ax, err_ax = fig.subplots(2, 1, sharex=True, height_ratios=(3, 2))
    if d.size:
        pts = formation_points(truth.z, truth.theta, _distance_m(log))
        lengths = M.edge_lengths(pts, i, j)
        ecol = _colours(d.size)
        for k in range(d.size):
            ax.plot(t, lengths[:, k], lw=1.0, color=ecol[k], label=f"{i[k]}-{j[k]}")
            err = np.abs(lengths[:, k] - d[k])
            err_ax.plot(t, np.where(err > 0, err, np.nan), lw=0.8, color=ecol[k])
        if np.any(np.isfinite(lengths)):
            err_ax.set_yscale("log")
        err_ax.axhline(0.01, color="black", ls=":", lw=0.9)  # the convergence threshold
        err_ax.text(
            0.005,
            0.01,
            " 1 cm (converged below)",
            transform=err_ax.get_yaxis_transform(),
            fontsize=7,
            va="bottom",
        )
        for dk in np.unique(np.round(d, 6)):
            ax.axhline(float(dk), color="black", ls="--", lw=0.9)
        if d.size <= 30:
            fig.legend(
                fontsize=7,
                ncols=1 if d.size <= 15 else 2,
                loc="outside right upper",
                title="edge i-j\n(dashed: d_ij)",
                title_fontsize=7,
            )
        finite = lengths[np.isfinite(lengths)]
        top = float(finite.max()) if finite.size else 1.0
        if top > 20.0 * float(d.max()):  # a diverged run: keep the interesting part visible
            top = float(np.percentile(finite, 95.0))
        ax.set_ylim(0.0, 1.05 * max(top, float(d.max())))
    err_ax.set_xlabel("time t [s]")
    ax.set_ylabel("edge length |z_i - z_j| [m]")
    err_ax.set_ylabel("| |z_i - z_j| - d_ij | [m]")
    ax.set_title(_title(log, "Edge lengths and errors"))
    ax.grid(alpha=0.3)
    err_ax.grid(alpha=0.3, which="both")
    save(fig, "edges")

    # budget h_i
    fig = Figure(figsize=(8, 4), layout="constrained")
    ax = fig.add_subplot()
    for r, dg in log.diag.items():
        ax.plot(dg.t, dg.h, lw=1.0, color=colours[r % n], label=f"robot {r}")
    ax.axhline(0.0, color="black", lw=0.8)
    ax.set_xlabel("time t [s]")
    ax.set_ylabel("passivity budget h_i [J/kg]")
    ax.set_title(_title(log, "Budget h"))
    _robot_legend(fig, log)
    ax.grid(alpha=0.3)
    save(fig, "budget")

    # filter intervention |u_t - u_hat|
    fig = Figure(figsize=(8, 4), layout="constrained")
    ax = fig.add_subplot()
    any_positive = False
    for r, dg in log.diag.items():
        iv = M.intervention(dg.u_t, dg.u_hat)
        pos = iv > 0
        any_positive = any_positive or bool(pos.any())
        ax.plot(dg.t, np.where(pos, iv, np.nan), lw=0.8, color=colours[r % n], label=f"robot {r}")
    if any_positive:
        ax.set_yscale("log")
        ax.set_ylabel("|u_t - u_hat| [m/s^2] (log; 0 not drawn)")
    else:
        ax.text(
            0.5,
            0.5,
            "u_t = u_hat at every tick (the filter never changed the input)",
            transform=ax.transAxes,
            ha="center",
            va="center",
        )
        ax.set_ylabel("|u_t - u_hat| [m/s^2]")
    if t.size:
        ax.set_xlim(float(t[0]), float(t[-1]))
    ax.set_xlabel("time t [s]")
    ax.set_title(_title(log, "Filter intervention"))
    _robot_legend(fig, log)
    ax.grid(alpha=0.3, which="both")
    save(fig, "intervention")

    # energy excess over the bound
    fig = Figure(figsize=(8, 4), layout="constrained")
    ax = fig.add_subplot()
    h0 = float((log.scenario.get("control") or {}).get("h0", 0.0))
    # (t, excess) per robot of the system the bound is about: the robots' own energies
    # (double integrators), or the virtual double integrators' at every tick (unicycles,
    # whose real speed is saturated: their energy says nothing about the filter's bound)
    series = _energy_excess_series(log, h0)
    for r, (tr, er) in enumerate(series):
        if tr.size:
            ax.plot(tr, er, lw=1.0, color=colours[r], label=f"robot {r}")
    worst_at = _worst(series)
    if worst_at is not None:  # a tiny violation is invisible at this scale: say it in words
        worst, robot, at = worst_at
        verdict = "bound held" if worst <= M.BOUND_TOLERANCE else "bound VIOLATED"
        ax.text(
            0.99,
            0.03,
            f"max excess {worst:.3g} J/kg (robot {robot}, t = {at:.2f} s): {verdict}",
            transform=ax.transAxes,
            ha="right",
            va="bottom",
            fontsize=8,
            bbox={"facecolor": "white", "alpha": 0.8, "edgecolor": "0.7"},
        )
    ax.axhline(0.0, color="red", ls="--", lw=1.0, label="bound\n(violated above)")
    ax.set_xlabel("time t [s]")
    if truth.theta is None:
        ax.set_ylabel("peak H_i - H_i(t0) - h0 [J/kg]")
        ax.set_title(_title(log, "Energy vs. passivity bound"))
    else:
        ax.set_ylabel("virtual H_i - H_i(t0) - h0 [J/kg]")
        ax.set_title(_title(log, "Virtual energy (at every tick) vs. passivity bound"))
    fig.legend(fontsize=7, loc="outside right upper")
    ax.grid(alpha=0.3)
    save(fig, "energy")

    # trajectories with start and end formations
    fig = Figure(figsize=(8, 6), layout="constrained")
    ax = fig.add_subplot()
    if t.size:
        z = truth.z
        last = (
            int(np.flatnonzero(np.isfinite(z).all(axis=(1, 2)))[-1]) if np.isfinite(z).any() else 0
        )
        styles: tuple[tuple[int, dict[str, Any]], ...] = (
            (0, {"color": "0.55", "ls": ":", "lw": 0.8}),
            (last, {"color": "0.15", "lw": 0.8}),
        )
        th = truth.theta
        # unicycles: the formation is that of the points ahead of the axles
        pts = formation_points(z, th, _distance_m(log))
        for k in range(d.size):
            for idx, style in styles:
                seg = pts[idx, [i[k], j[k]], :]
                ax.plot(seg[:, 0], seg[:, 1], zorder=1, **style)

        def glyph(idx: int, r: int) -> Any:
            # a robot with a heading: a triangle pointing along it (the paper's Fig. 4)
            return "o" if th is None else (3, 0, math.degrees(float(th[idx, r])) - 90.0)

        for r in range(n):
            path = z[: last + 1, r, :]
            ax.plot(path[:, 0], path[:, 1], lw=1.0, color=colours[r], zorder=2, label=f"robot {r}")
            ax.plot(*z[0, r], marker=glyph(0, r), mfc="white", mec=colours[r], ms=8, zorder=3)
            ax.plot(*z[last, r], marker=glyph(last, r), color=colours[r], ms=8, zorder=3)
        mk = "o" if th is None else "^"
        ax.plot(
            [],
            [],
            mk + ":",
            mfc="white",
            mec="black",
            color="0.55",
            label=f"start, t = {t[0]:.1f} s",
        )
        ax.plot([], [], mk + "-", color="0.15", label=f"end, t = {t[last]:.1f} s")
        arena = (log.scenario.get("world") or {}).get("arena")
        if arena is not None:
            (x0, y0), (x1, y1) = arena
            ax.plot([x0, x1, x1, x0, x0], [y0, y0, y1, y1, y0], color="0.3", lw=1.5, label="arena")
        ax.set_aspect("equal", adjustable="datalim")
        fig.legend(
            fontsize=7,
            loc="outside right upper",
            title="edges drawn at\nstart and end",
            title_fontsize=7,
        )
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(_title(log, "Trajectories"))
    ax.grid(alpha=0.3)
    save(fig, "trajectories")
    return paths
