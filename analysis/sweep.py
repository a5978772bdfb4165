"""The report of a sweep: rows in, per-point statistics, delay margins and figures out.

Pure except :func:`write_sweep_plots` (which writes PNGs). A row is one run of
``delayfleet sweep`` (see :mod:`delayfleet.launch.sweep`): its grid values
(``grid.<key>``), ``status`` and the analysis fields. Failed runs are counted, never
averaged in.

Per grid point: the probability of convergence and of divergence with Wilson 95 %
score intervals, the median time to converge (over the runs that stayed within 5 % of
every d_ij to their end, over their last 20 % at least), the energy
excess (median and max over runs; <= 0: the bound held), the share of runs that kept
the bound, the median of the runs' minimum distance between two robots [m] and, when
the runs counted collisions (``robot.radius_m``), the probability of a collision (a run
with at least one contact episode) with its Wilson interval. The delay margin of a filter is the largest ``netem.scale`` of the grid up to
which the convergence probability stays >= :data:`MARGIN_LEVEL` at every scale.
"""

from __future__ import annotations

import json
import math
import re
import statistics
import tomllib
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass
from fractions import Fraction
from pathlib import Path
from typing import Any

from delayfleet.analysis.metrics import CONVERGED_TOLERANCE_M, TAIL_FRACTION
from delayfleet.scenario import override_value

__all__ = [
    "MARGIN_LEVEL",
    "SCALE_KEY",
    "Margin",
    "PointSummary",
    "canonical_value",
    "delay_margins",
    "format_sweep_report",
    "no_figure_reason",
    "summarize",
    "wilson_interval",
    "write_sweep_plots",
]

Z95 = 1.959963984540054
"""The standard normal quantile of 0.975 (two-sided 95 %)."""
MARGIN_LEVEL = 0.9
"""The delay margin: the largest scale up to which P(converge) >= this."""
SCALE_KEY = "netem.scale"
FILTER_KEY = "control.passivity"


def wilson_interval(k: int, n: int, z: float = Z95) -> tuple[float, float]:
    """The Wilson score interval of a binomial proportion k / n (95 % by default).

    Unlike the normal approximation it stays inside [0, 1] and is not empty at k = 0 or
    k = n. With n = 0 nothing is known: (0, 1).
    """
    if not 0 <= k <= n:
        raise ValueError(f"need 0 <= k <= n, got k={k}, n={n}")
    if n == 0:
        return (0.0, 1.0)
    p = k / n
    z2 = z * z
    denom = 1.0 + z2 / n
    centre = (p + z2 / (2 * n)) / denom
    half = z * math.sqrt(p * (1.0 - p) / n + z2 / (4.0 * n * n)) / denom
    # exact at the ends (the formula gives 5.6e-17 for 0/3 and 1 - 1.1e-16 for 10/10), and
    # never an interval that leaves out its own estimate by a rounding
    lo = 0.0 if k == 0 else min(p, max(0.0, centre - half))
    hi = 1.0 if k == n else max(p, min(1.0, centre + half))
    return (lo, hi)


@dataclass(frozen=True)
class PointSummary:
    """One grid point over its seeds (probabilities of the runs that completed, ``runs``).

    The collision fields are over the ``collision_runs`` of them that counted collisions
    (``robot.radius_m`` set): ``collided`` (None when none did) runs had a contact.

    Per scripted event k (the table's ``event<k>.*`` columns): ``event_ended`` runs in which
    it ended within the run, ``event_no_envelope`` of them with nothing to recover to (no
    formation known before it: ``settled_at_start`` null, e.g. an event from the run's
    start), ``recovered`` of the others back within their envelope, and the median of those
    times (``median_time_to_recover_s``).

    ``median_time_to_converge_s`` is over the runs that stayed within 5 % of every d_ij to
    their end, over their last 20 % at least (``time_to_converge_s``), converged (1 cm
    over the last 20 %) or not;
    ``settled_not_converged`` of them did not converge: within 5 % but above 1 cm in the
    tail, which a longer run may still turn into convergence. ``run_lengths_s``: the
    lengths of the runs that did not diverge (``end_s``), which the judgement depends on.
    """

    values: dict[str, str]
    runs: int
    failed: int
    converged: int
    settled_not_converged: int
    run_lengths_s: tuple[float, ...]
    p_converge: float | None
    p_converge_ci: tuple[float, float]
    diverged: int
    p_diverge: float | None
    p_diverge_ci: tuple[float, float]
    median_time_to_converge_s: float | None
    energy_excess_median: float | None
    energy_excess_max: float | None
    kept_bound: int
    share_kept_bound: float | None
    median_min_distance_m: float | None
    collision_runs: int
    collided: int | None
    p_collision: float | None
    p_collision_ci: tuple[float, float]
    recovered: tuple[int, ...] = ()
    median_time_to_recover_s: tuple[float | None, ...] = ()
    event_ended: tuple[int, ...] = ()
    event_no_envelope: tuple[int, ...] = ()
    errors: tuple[str, ...] = ()
    filter_failure_runs: int = 0


EVENT_COLUMN = re.compile(r"event(\d+)\.([a-z_]+)")
"""A row's column of scripted event k (``event<k>.<field>``, launch/sweep.py's)."""


_WHO_WHEN = re.compile(
    r"^(?:SimFailed: )?(?:robot \d+|the [a-z]+(?: \([a-z_]+=\))?) raised |"
    r" at t = [0-9.]+ s simulated; the run stopped there$"
)


def error_kind(error: object) -> str:
    """A failed run's error without the robot and the time it names (the same error of a
    filter at robot 2 at 3.1 s and robot 4 at 2.8 s is one kind)."""
    return _WHO_WHEN.sub("", str(error or "?"))


def events_in(rows: Iterable[Mapping[str, Any]]) -> int:
    """How many scripted events the rows' columns cover (1 + the largest k)."""
    ks = [int(m.group(1)) for r in rows for c in r if (m := EVENT_COLUMN.fullmatch(c))]
    return 1 + max(ks) if ks else 0


def _no_envelope(row: Mapping[str, Any], k: int) -> bool:
    """Whether event k of a run had nothing to recover to (no formation known before it).
    A row without the column (made before it existed) counts as having one."""
    key = f"event{k}.settled_at_start"
    return key in row and row[key] is None


def canonical_value(text: str) -> str:
    """A grid value's text as the value it reads as (TOML: ``1`` and ``1.0`` are one
    number, ``"qp2"`` and ``qp2`` one string), to match a plan's points with a table's
    and rows that spell one point two ways; tagged by kind, so a string never matches a
    number."""
    try:
        v = tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return f"str:{text}"  # a bare word (qp2), as the grid options take it
    if isinstance(v, int | float) and not isinstance(v, bool):
        if isinstance(v, float) and not math.isfinite(v):
            return f"num:{v!r}"
        # exact: 1 and 1.0 one value, 2**53 and 2**53 + 1 two (floats merged them)
        return f"num:{Fraction(v)}"
    if isinstance(v, str):
        return f"str:{v}"
    return "toml:" + json.dumps(v, sort_keys=True, default=str)


def summarize(
    axes: Sequence[str],
    rows: Sequence[Mapping[str, Any]],
    planned: Sequence[tuple[str, ...]] = (),
) -> list[PointSummary]:
    """One summary per grid point, in the order the points first appear; ``planned``: the
    plan's points (their grid values as text), in its order, each summarized even with no
    row (no run finished there yet: no figure, and no evidence for a delay margin)."""
    # a point is one value however it is spelled (rows of a sweep extended with 1.0 where
    # it first said 1, read from runs.jsonl), shown as first spelled; by the table, or,
    # for a planned point not run yet, value by value as the table spells it (so that it
    # joins its series), else as the plan does
    by_canon: dict[tuple[str, ...], list[Mapping[str, Any]]] = {}
    spelled: dict[tuple[str, ...], tuple[str, ...]] = {}
    for r in rows:
        raw = tuple(str(r[f"grid.{a}"]) for a in axes)
        canon = tuple(map(canonical_value, raw))
        spelled.setdefault(canon, raw)
        by_canon.setdefault(canon, []).append(r)
    if planned:  # in the plan's order
        spelling = [{c[a]: k[a] for c, k in spelled.items()} for a in range(len(axes))]
        order: dict[tuple[str, ...], int] = {}
        for p in planned:
            canon = tuple(map(canonical_value, p))
            order.setdefault(canon, len(order))
            if canon not in by_canon:
                spelled[canon] = tuple(
                    spelling[a].get(c, v) for a, (c, v) in enumerate(zip(canon, p, strict=True))
                )
                by_canon[canon] = []
        by_canon = dict(sorted(by_canon.items(), key=lambda kv: order.get(kv[0], len(order))))
    groups = {spelled[c]: rs for c, rs in by_canon.items()}
    out = []
    events = events_in(rows)
    for key, rs in groups.items():
        ok = [r for r in rs if r["status"] == "ok"]
        # per event: the runs in which it ended (not still on at the end, not missing from
        # this point's scenario), and the times to recover of those back within the run
        ended = [[r for r in ok if r.get(f"event{k}.ended")] for k in range(events)]
        back = [
            [v for r in e if (v := r.get(f"event{k}.time_to_recover_s")) is not None]
            for k, e in enumerate(ended)
        ]
        n = len(ok)
        conv = sum(1 for r in ok if r["converged"])
        div = sum(1 for r in ok if r["diverged"])
        kept = sum(1 for r in ok if r["bound_held"])
        ttc = [r["time_to_converge_s"] for r in ok if r.get("time_to_converge_s") is not None]
        settled = sum(
            1 for r in ok if r.get("time_to_converge_s") is not None and not r["converged"]
        )
        lengths = sorted(
            {round(float(r["end_s"]), 9) for r in ok if not r["diverged"] and r.get("end_s")}
        )
        excess = [r["energy_excess_max"] for r in ok if r["energy_excess_max"] is not None]
        out.append(
            PointSummary(
                values=dict(zip(axes, key, strict=True)),
                runs=n,
                failed=len(rs) - n,
                converged=conv,
                settled_not_converged=settled,
                run_lengths_s=tuple(lengths),
                p_converge=conv / n if n else None,
                p_converge_ci=wilson_interval(conv, n),
                diverged=div,
                p_diverge=div / n if n else None,
                p_diverge_ci=wilson_interval(div, n),
                median_time_to_converge_s=statistics.median(ttc) if ttc else None,
                energy_excess_median=statistics.median(excess) if excess else None,
                energy_excess_max=max(excess) if excess else None,
                kept_bound=kept,
                share_kept_bound=kept / n if n else None,
                **_proximity(ok),
                recovered=tuple(len(b) for b in back),
                event_ended=tuple(len(e) for e in ended),
                event_no_envelope=tuple(
                    sum(1 for r in e if _no_envelope(r, k)) for k, e in enumerate(ended)
                ),
                median_time_to_recover_s=tuple(statistics.median(b) if b else None for b in back),
                errors=tuple(
                    dict.fromkeys(error_kind(r.get("error")) for r in rs if r["status"] != "ok")
                ),
                filter_failure_runs=sum(1 for r in ok if (r.get("filter_failures") or 0) > 0),
            )
        )
    return out


def _proximity(ok: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """The median min distance [m] of completed runs, and how many of those that counted
    collisions had one (a table written before these columns has neither: None)."""
    dist = [r["min_distance_m"] for r in ok if r.get("min_distance_m") is not None]
    counted = [r["collisions"] for r in ok if r.get("collisions") is not None]
    hit = sum(1 for c in counted if c > 0)
    return {
        "median_min_distance_m": statistics.median(dist) if dist else None,
        "collision_runs": len(counted),
        "collided": hit if counted else None,
        "p_collision": hit / len(counted) if counted else None,
        "p_collision_ci": wilson_interval(hit, len(counted)),
    }


def _number(text: str) -> float | None:
    """A grid value as a number, if it is one (TOML, like ``--set``)."""
    v = override_value(text)
    return float(v) if isinstance(v, int | float) and not isinstance(v, bool) else None


def _series_label(values: Mapping[str, str], x_axis: str) -> str:
    rest = {k: v for k, v in values.items() if k != x_axis}
    if list(rest) == [FILTER_KEY]:
        return rest[FILTER_KEY]
    return ", ".join(f"{k}={v}" for k, v in rest.items()) or "all"


def _x_axis(axes: Sequence[str], points: Sequence[PointSummary]) -> str | None:
    """The axis to plot along: netem.scale if swept, else the first numeric axis."""
    numeric = [a for a in axes if all(_number(p.values[a]) is not None for p in points)]
    if SCALE_KEY in numeric:
        return SCALE_KEY
    return numeric[0] if numeric else None


def _series(
    points: Sequence[PointSummary], x_axis: str
) -> dict[str, list[tuple[float, PointSummary]]]:
    out: dict[str, list[tuple[float, PointSummary]]] = {}
    for p in points:
        x = _number(p.values[x_axis])
        assert x is not None
        out.setdefault(_series_label(p.values, x_axis), []).append((x, p))
    for s in out.values():
        s.sort(key=lambda item: item[0])
    return out


@dataclass(frozen=True)
class Margin:
    """The delay margin of one series (a filter, and any other axis values).

    margin: the largest scale up to which P(converge) >= the level at every scale of the
        grid that has a completed run, or None when it is below the level already at the
        smallest such scale (or no scale has a completed run).
    reached: False when P(converge) never fell below the level (the margin is at least
        the largest scale swept).
    first_below: the smallest scale where it fell below, and P(converge) there.
    no_data: the scales up to ``first_below`` (all, when it never fell below) without a
        completed run (every run failed, or none has run yet): no evidence either way, so
        they neither end nor extend the margin (a failed run is never counted as one that
        did not converge).
    failed: failed runs at the scales up to ``first_below`` (all, when it never fell
        below), left out of the probabilities the margin rests on.
    not_run: those of ``no_data`` with no row at all (planned, not run yet).
    """

    series: str
    margin: float | None
    reached: bool
    first_below: tuple[float, float] | None
    no_data: tuple[float, ...] = ()
    failed: int = 0
    not_run: tuple[float, ...] = ()


def delay_margins(
    axes: Sequence[str], points: Sequence[PointSummary], level: float = MARGIN_LEVEL
) -> list[Margin]:
    """The delay margin of every series; [] if ``netem.scale`` is not a numeric axis."""
    if SCALE_KEY not in axes or _x_axis(axes, points) != SCALE_KEY:
        return []
    out = []
    for label, pts in _series(points, SCALE_KEY).items():
        margin: float | None = None
        below: tuple[float, float] | None = None
        no_data: list[float] = []
        not_run: list[float] = []
        failed = 0
        for x, p in pts:
            failed += p.failed
            if p.p_converge is None:  # every run at this scale failed, or none ran
                no_data.append(x)
                if p.runs + p.failed == 0:
                    not_run.append(x)
                continue
            if p.p_converge < level:
                below = (x, p.p_converge)
                break
            margin = x
        out.append(
            Margin(label, margin, below is not None, below, tuple(no_data), failed, tuple(not_run))
        )
    return out


# --------------------------------------------------------------------------- text


def _g(v: float | None, fmt: str = ".3g") -> str:
    return "-" if v is None else format(v, fmt)


def _recovery_cell(p: PointSummary, k: int) -> str:
    """Event k's cell: the median time to recover (back / ended with an envelope), and how
    many runs had nothing to recover to ("n/a": it ended in no run)."""
    ended = p.event_ended[k]
    if not ended:
        return "n/a"
    none = p.event_no_envelope[k] if k < len(p.event_no_envelope) else 0
    if none == ended:
        return f"nothing to recover to (all {ended} ended)"
    cell = f"{_g(p.median_time_to_recover_s[k], '.2f')} ({p.recovered[k]}/{ended - none})"
    return cell + (f", {none} with nothing to recover to" if none else "")


def _p(p: float | None, ci: tuple[float, float]) -> str:
    return "-" if p is None else f"{p:.2f} [{ci[0]:.2f}, {ci[1]:.2f}]"


def format_sweep_report(axes: Sequence[str], points: Sequence[PointSummary]) -> str:
    """A Markdown table (one row per grid point) and the delay margins. The P(collision)
    column is there when some run counted collisions (``robot.radius_m``)."""
    collisions = any(p.collided is not None for p in points)
    events = max((len(p.recovered) for p in points), default=0)
    head = [
        *axes,
        "completed",
        "failed",
        "P(converge) [95 % CI]",
        "P(diverge) [95 % CI]",
        "median time to converge (5 % of d) [s]",
        "energy excess median / max [J/kg]",
        "kept the bound",
        "median min distance [m]",
        *(["P(collision) [95 % CI]"] if collisions else []),
        *(
            f"event {k}: median time to recover [s] (back / ended with a formation before it)"
            for k in range(events)
        ),
    ]
    lines = ["| " + " | ".join(head) + " |", "|" + " --- |" * len(head)]
    for p in points:
        cells = [
            *(p.values[a] for a in axes),
            str(p.runs),
            str(p.failed),
            _p(p.p_converge, p.p_converge_ci),
            _p(p.p_diverge, p.p_diverge_ci),
            _g(p.median_time_to_converge_s, ".2f"),
            f"{_g(p.energy_excess_median)} / {_g(p.energy_excess_max)}",
            "-" if p.share_kept_bound is None else f"{p.kept_bound}/{p.runs}",
            _g(p.median_min_distance_m),
            *([_p(p.p_collision, p.p_collision_ci)] if collisions else []),
            *(_recovery_cell(p, k) for k in range(min(events, len(p.recovered)))),
        ]
        lines.append("| " + " | ".join(cells) + " |")
    lines.extend(_judgement(points))
    margins = delay_margins(axes, points)
    if margins:
        lines.append("")
        lines.append(
            f"delay margin (largest {SCALE_KEY} up to which P(converge) stays >= {MARGIN_LEVEL:g}):"
        )
        for m in margins:
            if m.margin is None and m.first_below is None:
                text = "unknown (no completed run at any scale)"
            elif m.margin is None:
                assert m.first_below is not None
                at, prob = m.first_below
                smallest = "the smallest scale" + (" with a completed run" if m.no_data else "")
                text = f"none (P(converge) = {prob:.2f} at {at:g}, {smallest})"
            elif not m.reached:
                text = f">= {m.margin:g} (never below {MARGIN_LEVEL:g} in the grid)"
            else:
                assert m.first_below is not None
                text = (
                    f"{m.margin:g} (P(converge) = {m.first_below[1]:.2f} at {m.first_below[0]:g})"
                )
            if m.no_data:
                gone = [x for x in m.no_data if x not in m.not_run]
                if gone:
                    text += "; every run failed at " + ", ".join(f"{x:g}" for x in gone)
                if m.not_run:
                    text += "; not run yet at " + ", ".join(f"{x:g}" for x in m.not_run)
            elif m.failed:
                text += f"; {m.failed} failed run(s) left out"
            lines.append(f"  {m.series}: {text}")
    return "\n".join(lines)


def _judgement(points: Sequence[PointSummary]) -> list[str]:
    """What "converged" was judged on (the runs' length); notes of the failed runs (left
    out of every figure: their first error), of runs whose filter failed at some ticks,
    of runs that neither diverged nor came near the shape, and of runs within 5 % of d
    without converging (the probabilities, and the delay margins with them, then depend
    on how long the runs were)."""
    lengths = sorted({x for p in points for x in p.run_lengths_s})
    out = [""]
    if lengths:
        shown = ", ".join(f"{x:g}" for x in lengths[:6]) + (", ..." if len(lengths) > 6 else "")
        out.append(
            f"converged: every |e_ij| <= {CONVERGED_TOLERANCE_M * 100:g} cm over the last "
            f"{TAIL_FRACTION:.0%} of each run; runs of {shown} s"
        )
    failed = sum(p.failed for p in points)
    if failed:
        errors = list(dict.fromkeys(e for p in points for e in p.errors))
        out.append(
            f"note: {failed} run(s) failed and are left out of the probabilities, the margins "
            f"and the energy figures (column error of results.csv); first: {errors[0]}"
            + (f" (and {len(errors) - 1} other error(s))" if len(errors) > 1 else "")
        )
    flawed = sum(p.filter_failure_runs for p in points)
    if flawed:
        out.append(
            f"note: in {flawed} run(s) the filter failed at some ticks (fell back, infeasible, "
            "or non-finite: zero input sent then); column filter_failures of results.csv"
        )
    far = sum(p.runs - p.converged - p.settled_not_converged - p.diverged for p in points)
    if far:
        out.append(
            f"note: {far} run(s) neither diverged nor stayed within 5 % of every d_ij over the "
            f"last {TAIL_FRACTION:.0%}: not at the shape at their end, or not for long (too "
            "short a run for the delays, or a filter that holds the formation off it); they "
            "count as not converged, in the probabilities and the delay margins alike"
        )
    late = sum(p.settled_not_converged for p in points)
    if late:
        out.append(
            f"note: {late} run(s) stayed within 5 % of every d_ij over the last "
            f"{TAIL_FRACTION:.0%} without converging: longer runs (run.duration_s) may "
            "converge, and the probabilities and delay margins move with the run length"
        )
    return out if len(out) > 1 else []


def report_dict(axes: Sequence[str], points: Sequence[PointSummary]) -> dict[str, Any]:
    """The report as plain JSON-ready data (grid values typed: 0.5, not "0.5")."""
    return {
        "axes": list(axes),
        "points": [
            {**asdict(p), "values": {k: override_value(v) for k, v in p.values.items()}}
            for p in points
        ],
        "margin_level": MARGIN_LEVEL,
        "delay_margins": [asdict(m) for m in delay_margins(axes, points)],
    }


# --------------------------------------------------------------------------- figures


def write_sweep_plots(
    axes: Sequence[str], points: Sequence[PointSummary], out_dir: str | Path
) -> list[Path]:
    """``delay_margin.png`` (P(converge) against the x axis, one curve per series, Wilson
    intervals) when an axis is numeric, ``heatmap.png`` when the grid has two axes;
    neither (and no folder made) otherwise: :func:`no_figure_reason` says why."""
    x_axis = _x_axis(axes, points)
    if x_axis is None and len(axes) != 2:
        return []
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from delayfleet.outputs import prepare_dir

    out = prepare_dir(out_dir, what="--plots")
    written: list[Path] = []
    if x_axis is not None:
        fig, ax = plt.subplots(figsize=(7, 4.5))
        series = _series(points, x_axis)
        all_x = [x for pts in series.values() for x, _ in pts]
        step = 0.008 * ((max(all_x) - min(all_x)) or 1.0)  # side by side, not on top
        for k, (label, pts) in enumerate(series.items()):
            dodge = (k - (len(series) - 1) / 2) * step
            xs = [x + dodge for x, p in pts if p.p_converge is not None]
            ps = [p.p_converge for _, p in pts if p.p_converge is not None]
            # error bars are lengths: never below 0 (an interval holds its estimate)
            lo = [
                max(0.0, p.p_converge - p.p_converge_ci[0])
                for _, p in pts
                if p.p_converge is not None
            ]
            hi = [
                max(0.0, p.p_converge_ci[1] - p.p_converge)
                for _, p in pts
                if p.p_converge is not None
            ]
            ax.errorbar(xs, ps, yerr=[lo, hi], marker="o", capsize=4, label=label)
        ax.axhline(MARGIN_LEVEL, color="grey", linestyle="--", linewidth=1)
        ax.text(ax.get_xlim()[0], MARGIN_LEVEL, f" {MARGIN_LEVEL:g}", va="bottom", color="grey")
        ax.set_xlabel("delay scale (netem.scale)" if x_axis == SCALE_KEY else x_axis)
        ax.set_ylabel("P(converge), Wilson 95 % CI")
        ax.set_ylim(-0.05, 1.05)
        runs = sorted({p.runs for p in points})
        per = str(runs[0]) if len(runs) == 1 else f"{runs[0]} to {runs[-1]}"
        ax.set_title(f"convergence probability ({per} completed runs per point)")
        ax.grid(True, alpha=0.3)
        ax.legend(title=FILTER_KEY if FILTER_KEY in axes else None)
        fig.tight_layout()
        path = out / "delay_margin.png"
        fig.savefig(path, dpi=120)
        plt.close(fig)
        written.append(path)
    if len(axes) == 2:
        written.append(_heatmap(axes, points, out, plt))
    return written


def no_figure_reason(axes: Sequence[str]) -> str:
    """Why a sweep has no figure (:func:`write_sweep_plots` wrote none)."""
    return (
        f"no figure: the delay-margin figure needs a numeric grid axis (e.g. {SCALE_KEY}) "
        f"and the heat map two axes; this grid has {len(axes)} ({', '.join(axes) or 'none'})"
        ", none numeric"
    )


def _ordered(axis: str, points: Sequence[PointSummary]) -> list[str]:
    vals = list(dict.fromkeys(p.values[axis] for p in points))
    if all(_number(v) is not None for v in vals):
        vals.sort(key=lambda v: _number(v) or 0.0)
    return vals


def _heatmap(axes: Sequence[str], points: Sequence[PointSummary], out: Path, plt: Any) -> Path:
    import numpy as np

    ya, xa = (axes[0], axes[1]) if axes[1] == SCALE_KEY else (axes[1], axes[0])
    xs, ys = _ordered(xa, points), _ordered(ya, points)
    grid = np.full((len(ys), len(xs)), np.nan)
    for p in points:
        if p.p_converge is not None:
            grid[ys.index(p.values[ya]), xs.index(p.values[xa])] = p.p_converge
    fig, ax = plt.subplots(figsize=(1.2 * len(xs) + 3, 0.7 * len(ys) + 2))
    im = ax.imshow(grid, vmin=0.0, vmax=1.0, cmap="viridis", aspect="auto")
    for r in range(len(ys)):
        for c in range(len(xs)):
            v = grid[r, c]
            text = "-" if np.isnan(v) else f"{v:.2f}"
            ax.text(c, r, text, ha="center", va="center", color="white" if v < 0.5 else "black")
    ax.set_xticks(range(len(xs)), xs)
    ax.set_yticks(range(len(ys)), ys)
    ax.set_xlabel(xa)
    ax.set_ylabel(ya)
    ax.set_title("P(converge)")
    fig.colorbar(im, ax=ax)
    fig.tight_layout()
    path = out / "heatmap.png"
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
