"""Side-by-side comparison of several reports (one column per log, one row per metric).

:func:`compare_rows` is pure (reports in, formatted cells out); :func:`compare_table`
wraps it in a rich Table, :func:`compare_markdown` and :func:`compare_csv` in text (every
cell whole: nothing is cut to a terminal's width). The typical use is one scenario under passivity none, qp2,
dtcbf and speed_clip, or a sim log against a run log of the same scenario.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from rich.table import Table
from rich.text import Text

from delayfleet.analysis.report import Report, simulated
from delayfleet.fidelity import WINDOW_NS

__all__ = [
    "FORMATS",
    "ROWS",
    "SIMULATOR",
    "column_labels",
    "compare_csv",
    "compare_markdown",
    "compare_rows",
    "compare_table",
]

FORMATS = ("table", "markdown", "csv", "json")
"""Output formats of ``delayfleet compare --format``."""


def _g(report: Report, path: str) -> Any:
    cur: Any = report
    for key in path.split("."):
        if not isinstance(cur, dict):
            return None
        cur = cur.get(key)
    return cur


def _fmt(v: Any, spec: str = ".3g", scale: float = 1.0) -> str:
    if v is None:
        return "-"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return f"{v * scale:{spec}}"
    return str(v)


def _field(path: str, spec: str = ".3g", scale: float = 1.0) -> Callable[[Report], str]:
    return lambda r: _fmt(_g(r, path), spec, scale)


SIMULATOR = "n/a (simulator)"
"""The cell of a figure a simulator log has by construction, not by measurement (its
virtual clock's tick lateness and missed ticks, its fidelity)."""


def _fleet(path: str, spec: str = ".3g") -> Callable[[Report], str]:
    """A figure only a fleet measures: :data:`SIMULATOR` in a simulator log."""
    return lambda r: SIMULATOR if simulated(r) else _fmt(_g(r, path), spec)


def _outcome(r: Report) -> str:
    """``complete``, or the outcome and why (the stop reason, the children that died)."""
    outcome, detail = _g(r, "run.outcome"), _g(r, "run.outcome_detail")
    if outcome is None or not detail:
        return _fmt(outcome)
    detail = " ".join(str(detail).split())
    return detail if detail.startswith(str(outcome)) else f"{outcome}: {detail}"


def _mean_measured_delay(r: Report) -> str:
    """The mean of the links' measured means (each link counts once; a sweep's
    ``mean_link_delay_ms`` weighs each delivered message instead)."""
    vals = [
        x["measured_mean_ms"] for x in r.get("links") or [] if x.get("measured_mean_ms") is not None
    ]
    return _fmt(sum(vals) / len(vals), ".1f") if vals else "-"


def _recovery(r: Report) -> str:
    """Each scripted network event's time to recover [s], in scenario order ("; ")."""
    evs = r.get("network_events") or []
    cells = []
    for e in evs:
        ttr = e.get("time_to_recover_s")
        if not e.get("happened", True):
            cells.append("did not happen")
        elif not e.get("ended", True):
            cells.append("still on at the end")
        else:
            cell = "not back" if ttr is None else _fmt(ttr, ".2f")
            # against an envelope it had not settled into: the caveat the analysis gives
            cells.append(cell + (" (not settled)" if e.get("settled_at_start") is False else ""))
    return "; ".join(cells) if cells else "-"


def trajectory_gap(ref: Any, other: Any) -> dict[str, Any] | None:
    """How far ``other``'s robots went from ``ref``'s, two logs of one scenario (their
    :class:`~delayfleet.analysis.reader.Truth`): max over the record times both have (to
    the microsecond) of max_i |z_i - z_i^ref| [m], and when [s]. None without a common
    record. A simulator log against a fleet run of the same scenario and seed: what real
    asynchrony moved the robots by (a fleet's first commands act a little later)."""
    a = {round(float(t) * 1e6): k for k, t in enumerate(ref.t)}
    pairs = [(a[key], j) for j, t in enumerate(other.t) if (key := round(float(t) * 1e6)) in a]
    if not pairs or ref.z.shape[1:] != other.z.shape[1:]:
        return None
    ia, ib = (np.array(x, dtype=np.int64) for x in zip(*pairs, strict=True))
    with np.errstate(invalid="ignore"):
        gap = np.max(np.hypot(*(other.z[ib] - ref.z[ia]).transpose(2, 0, 1)), axis=1)
    if not np.isfinite(gap).any():
        return None
    k = int(np.nanargmax(gap))
    return {"max_m": float(gap[k]), "at_s": float(ref.t[ia[k]]), "records": len(pairs)}


def add_trajectory_gaps(truths: Sequence[Any], reports: Sequence[Report]) -> None:
    """Give every report after the first, of a log of the first one's scenario, its
    ``trajectory_vs_first`` (:func:`trajectory_gap`); ``truths``: each log's
    :class:`~delayfleet.analysis.reader.Truth`, None where only a report is known."""
    first = reports[0]["run"].get("scenario_digest") if reports else None
    if first is None or truths[0] is None:
        return
    for truth, r in zip(truths[1:], reports[1:], strict=True):
        if truth is not None and r["run"].get("scenario_digest") == first:
            r["trajectory_vs_first"] = trajectory_gap(truths[0], truth)


def _gap(r: Report) -> str:
    g = r.get("trajectory_vs_first")
    if g is None:
        return "-"
    return f"{_fmt(g['max_m'], '.3g', 1e3)} at {_fmt(g['at_s'], '.2f')} s"


def _failures(r: Report) -> str:
    return f"{_fmt(_g(r, 'qp.failures'))} / {_fmt(_g(r, 'qp.solves'))}"


def _faults(r: Report) -> str:
    counts = _g(r, "events.counts")
    return "-" if not isinstance(counts, dict) else str(counts.get("fault", 0))


def _lost(r: Report) -> str:
    lost, sent = _g(r, "link_summary.lost"), _g(r, "link_summary.sent")
    return "-" if lost is None else f"{lost} / {_fmt(sent)}"


ROWS: list[tuple[str, Callable[[Report], str]]] = [
    ("mode", _field("run.mode")),
    ("passivity", _field("run.passivity")),
    ("seed", _field("run.seed")),
    ("netem.scale", _field("run.netem_scale", "g")),
    ("scenario digest (equal digests: one scenario)", _field("run.scenario_digest")),
    ("max |z - z of the first log| [mm] (same scenario)", _gap),
    ("duration [s]", _field("run.duration_s", ".2f")),
    ("recovered (file cut short)", _field("recovered")),
    ("outcome (complete, or why not)", _outcome),
    ("fleet faithful (the configured one)", _fleet("fidelity.faithful")),
    ("diverged", _field("formation.diverged")),
    ("converged (tail |e| <= 1 cm)", _field("formation.converged")),
    ("time to converge (5 % of d) [s]", _field("formation.time_to_converge_s", ".2f")),
    ("final RMS |e| [mm]", _field("formation.final_rms_error_m", ".3g", 1e3)),
    ("tail max |e| [mm]", _field("formation.tail_max_abs_error_m", ".3g", 1e3)),
    ("min distance between robots [mm]", _field("proximity.min_distance_m", ".3g", 1e3)),
    ("collisions (contact episodes)", _field("proximity.collisions")),
    ("energy bound of", _field("passivity.source")),
    ("energy bound held", _field("passivity.bound_held")),
    ("max energy excess [J/kg]", _field("passivity.energy_excess_max", ".3g")),
    ("robots over the bound", _field("passivity.robots_violating")),
    ("h_min [J/kg]", _field("passivity.h_min", ".3g")),
    ("robot speed max [m/s]", _field("unicycle.speed_max_m_s", ".3g")),
    ("(v, omega) at a limit [% of ticks]", _field("unicycle.saturated_fraction", ".1f", 100.0)),
    ("heading error mean [rad]", _field("unicycle.heading_error_mean_rad", ".3g")),
    ("backing up (v < -1 mm/s) [% of ticks]", _field("unicycle.reversing_fraction", ".1f", 100.0)),
    ("records outside the arena [%]", _field("proximity.outside_arena_fraction", ".1f", 100.0)),
    ("filter failures / ticks", _failures),
    ("filter status active [%]", _field("filter.active_fraction", ".1f", 100.0)),
    ("input changed > 1e-6 [%]", _field("filter.changed_fraction", ".1f", 100.0)),
    ("mean |u_t - u_hat| [m/s^2]", _field("filter.intervention_mean", ".3g")),
    ("mean |u - u_hat|, u as sent [m/s^2]", _field("filter.applied_change_mean", ".3g")),
    ("solve time p50 [us]", _field("qp.solve_time_us.p50", ".1f")),
    ("solve time p99 [us]", _field("qp.solve_time_us.p99", ".1f")),
    ("solve CPU p50 [us]", _field("qp.solve_cpu_us.p50", ".1f")),
    ("solve CPU p99 [us]", _field("qp.solve_cpu_us.p99", ".1f")),
    ("link delay source", _field("link_summary.source")),
    ("mean measured link delay [ms]", _mean_measured_delay),
    ("worst link |meas - conf| mean [ms]", _field("link_summary.max_abs_mean_error_ms", ".2f")),
    ("messages lost / sent", _lost),
    ("scripted events: time to recover [s]", _recovery),
    ("tick lateness p50 [ms]", _fleet("timing.tick_late_ms.p50", ".2f")),
    ("tick lateness p99 [ms]", _fleet("timing.tick_late_ms.p99", ".2f")),
    ("odometry age p50 [ms]", _field("timing.odom_age_ms.p50", ".2f")),
    ("odometry age p99 [ms]", _field("timing.odom_age_ms.p99", ".2f")),
    ("missed ticks", _fleet("timing.missed_ticks")),
    ("faults (input zeroed by the world)", _faults),
    ("inputs zeroed [robot-s]", _field("events.zeroed_robot_s", ".2f")),
    ("world stalls (a step > 100 ms late)", _fleet("fidelity.world_stalls")),
    (f"unfaithful {WINDOW_NS / 1e9:g} s windows", _fleet("fidelity.unfaithful_windows")),
    ("relay release error p99 [ms]", _fleet("fidelity.relay_error_p99_ms", ".2f")),
    ("delivered - configured delay p99 [ms]", _fleet("fidelity.delivery_excess_p99_ms", ".2f")),
    ("invalid messages", _field("messages.invalid")),
]
"""(row label, cell formatter) of every compared metric; "-" where a log cannot tell,
:data:`SIMULATOR` where a simulator log has the figure by construction."""


def column_labels(reports: Sequence[Report]) -> list[str]:
    """``name/mode/passivity`` per report; the file name is added where labels repeat."""
    base = [f"{_g(r, 'run.name')}/{_g(r, 'run.mode')}/{_g(r, 'run.passivity')}" for r in reports]
    out = []
    for label, r in zip(base, reports, strict=True):
        if base.count(label) > 1:
            label = f"{label}\n{Path(str(r.get('log', '?'))).name}"
        out.append(label)
    return out


def compare_rows(reports: Sequence[Report]) -> list[tuple[str, list[str]]]:
    """Every row of :data:`ROWS` as (label, one formatted cell per report)."""
    return [(label, [cell(r) for r in reports]) for label, cell in ROWS]


def compare_table(reports: Sequence[Report], title: str | None = None) -> Table:
    """A rich Table: first column the metric, then one column per report."""
    table = Table(title=title, show_lines=False, header_style="bold")
    # a table wider than the console folds cells onto more lines: no character is cut
    table.add_column("metric", style="bold", overflow="fold")
    for label in column_labels(reports):
        table.add_column(Text(label), justify="right", overflow="fold")
    for label, cells in compare_rows(reports):  # Text: "[s]" is a unit, not rich markup
        table.add_row(Text(label), *(Text(c) for c in cells))
    return table


def _one_line(label: str) -> str:
    return " ".join(label.split())


def compare_markdown(reports: Sequence[Report]) -> str:
    """A GitHub-flavoured Markdown table (``|`` in a cell escaped), one line per metric."""

    def row(cells: Sequence[str]) -> str:
        return "| " + " | ".join(c.replace("|", "\\|") for c in cells) + " |"

    labels = [_one_line(x) for x in column_labels(reports)]
    lines = [row(["metric", *labels]), row(["---"] * (len(labels) + 1))]
    lines += [row([label, *cells]) for label, cells in compare_rows(reports)]
    return "\n".join(lines) + "\n"


def compare_csv(reports: Sequence[Report]) -> str:
    """CSV (RFC 4180 quoting): a header ``metric,<label>...``, then one row per metric;
    cells are the formatted values of the table ("-" where a log cannot tell)."""
    import csv
    import io

    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["metric", *(_one_line(x) for x in column_labels(reports))])
    for label, cells in compare_rows(reports):
        w.writerow([label, *cells])
    return buf.getvalue()
