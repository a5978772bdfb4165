"""delayfleet's Python API: what the command line does, as typed functions.

Everything a script or a notebook needs, in one import::

    from delayfleet import api

    sc = api.load("hexagon", ["control.passivity=dtcbf", "run.duration_s=20"])
    api.simulate(sc, "logs/dtcbf.mcap")
    report = api.analyze("logs/dtcbf.mcap")
    report["passivity"]["bound_held"], report["proximity"]["min_distance_m"]
    print(api.compare(["logs/qp2.mcap", "logs/dtcbf.mcap"], "markdown"))

Errors are :class:`~delayfleet.errors.DelayfleetError` subclasses with the message the
CLI prints (a bad scenario lists every issue with its key path; a bad output path is an
:class:`~delayfleet.errors.OutputError` raised before anything runs). Reports are the
plain dicts of ``delayfleet analyze --json`` (README, "Analysis JSON"); logs are MCAP
files (README, "Log format").
"""

from __future__ import annotations

import math
import tomllib
import warnings
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any, Literal

from delayfleet.analysis.reader import LogData
from delayfleet.errors import DelayfleetError, LogError, ScenarioError, ScenarioWarning
from delayfleet.outputs import release_if_empty, reserve_file
from delayfleet.scenario import Scenario, load_scenario, parse_scenario
from delayfleet.scenario.reader import apply_overrides, override_keys
from delayfleet.scenario.sections import blame_overrides

__all__ = [
    "analyze",
    "compare",
    "load",
    "override",
    "read_log",
    "run_fleet",
    "scenario_warnings",
    "simulate",
]

Report = dict[str, Any]
LogLike = str | Path | LogData


def _overrides(overrides: str | Iterable[str]) -> list[str]:
    """The overrides as a list: one string is one override (not its characters)."""
    if isinstance(overrides, str):
        return [overrides]
    out = list(overrides)  # first: a generator is read once
    if not all(isinstance(o, str) for o in out):
        raise TypeError(f"overrides are 'dotted.key=value' strings, got {out!r}")
    return out


def _scenario(scenario: object) -> Scenario:
    if not isinstance(scenario, Scenario):
        raise TypeError(
            f"expected a Scenario (from delayfleet.api.load or override), got "
            f"{type(scenario).__name__}"
        )
    return scenario


def load(scenario: str | Path | None = None, overrides: str | Iterable[str] = ()) -> Scenario:
    """Read, override and validate a scenario.

    Parameters
    ----------
    scenario: a TOML file, a bundled name (``"hexagon"``, ``"paper"``), or None for
        the default (``hexagon``).
    overrides: ``"dotted.key=value"`` strings, as ``--set`` takes them (the value is
        read as TOML; a bare word is a string); one string is one override.

    Returns
    -------
    The resolved, frozen scenario (every default filled in, random starts drawn).

    Raises
    ------
    ScenarioError: every problem found, each with its key path.

    Warns
    -----
    ScenarioWarning: each of :func:`scenario_warnings` (what ``delayfleet validate``
        prints as ``warning:``; Python shows a repeated one once).
    """
    return _warned(load_scenario(scenario, _overrides(overrides)))


def scenario_warnings(scenario: Scenario) -> list[str]:
    """What is valid in ``scenario`` but probably not meant, exactly ``delayfleet
    validate``'s ``warning:`` lines: e.g. a scripted event that starts after the run's end,
    links whose normal base delay was drawn below 0 and clamped."""
    from delayfleet.netem.links import link_warnings
    from delayfleet.scenario.advice import warnings_of

    scenario = _scenario(scenario)
    return [*warnings_of(scenario), *link_warnings(scenario)]


def _warned(scenario: Scenario) -> Scenario:
    for text in scenario_warnings(scenario):
        warnings.warn(text, ScenarioWarning, stacklevel=3)  # at the caller of load / override
    return scenario


def override(scenario: Scenario, overrides: str | Iterable[str]) -> Scenario:
    """A copy of ``scenario`` with ``"dotted.key=value"`` overrides applied and validated,
    as :func:`load` of its source with these overrides added would give it: random starts
    (``start.random``) and drawn unicycle headings are drawn again, with the result's seed
    and fleet size (``run.seed=3`` gives seed 3's starts, not the old seed's; the same seed
    gives the same draw), unless an override sets them.

    Raises
    ------
    ScenarioError: an override names an unknown key or gives a bad value.

    Warns
    -----
    ScenarioWarning: as :func:`load`.
    """
    scenario, overrides = _scenario(scenario), _overrides(overrides)
    data = tomllib.loads(scenario.to_toml())
    keys = {k for k, _ in override_keys(overrides)}

    def sets(name: str) -> bool:
        return any(k == name or k.startswith(f"{name}.") for k in keys)

    start = data["start"]
    box, sep = scenario.start.random_box, scenario.start.min_separation
    if box is not None and not sets("start.positions"):  # drawn: drawn again
        del start["positions"]
        start["random"] = {"box": [list(box[0]), list(box[1])], "min_separation": sep}
    if scenario.start.headings_drawn and not sets("start.headings"):
        start.pop("headings", None)
    if sets("formation.points"):
        _points_changed(data, scenario, sets("formation.edges"), sets("start.velocities"))
    named = {t: f"--set {t}" for t in overrides}
    try:
        resolved = parse_scenario(
            apply_overrides(data, overrides, named), f"{scenario.source} --set"
        )
    except ScenarioError as exc:  # named by the override that gave it, as load names it
        raise blame_overrides(exc, overrides, named) from None
    return _warned(resolved)


def _points_changed(
    data: dict[str, Any], scenario: Scenario, edges: bool, velocities: bool
) -> None:
    """Before an override of ``formation.points``: the resolved edges carry the old shape's
    distances, so a derived one (its distance that of the old points) loses it (the new
    points give it), and a complete graph stays complete whatever the number of robots;
    velocities all at rest stay at rest for any number of robots."""
    f = scenario.formation
    pts = f.points
    if not edges:
        n = len(pts)
        if len(f.edges) == n * (n - 1) // 2 and all(
            e.d == math.dist(pts[e.i], pts[e.j]) for e in f.edges
        ):
            data["formation"]["edges"] = "complete"
        else:
            data["formation"]["edges"] = [
                [e.i, e.j] if e.d == math.dist(pts[e.i], pts[e.j]) else [e.i, e.j, e.d]
                for e in f.edges
            ]
    if not velocities and all(v == (0.0, 0.0) for v in scenario.start.velocities):
        data["start"].pop("velocities", None)


def simulate(
    scenario: Scenario, out: str | Path | None = None, *, force: bool = False
) -> dict[str, Any]:
    """Run ``scenario`` in the deterministic simulator.

    Parameters
    ----------
    scenario: from :func:`load` or :func:`override`.
    out: the MCAP log to write (None: run without a log).
    force: overwrite ``out`` if it exists (otherwise an existing file is refused).

    Returns
    -------
    ``end_s`` (simulated time reached [s]), ``diverged`` (why it was stopped, or None),
    ``ticks`` (control ticks, all robots), ``wall_s`` [s], ``log`` (the path or None).
    """
    from delayfleet.launch.sim import simulate as _simulate
    from delayfleet.world.recorder import Recorder

    scenario = _scenario(scenario)
    if out is None:
        res = _simulate(scenario)
        path = None
    else:
        path = reserve_file(out, force=force, what="out", force_hint="force=True")
        rec: Recorder | None = None
        try:
            with Recorder(path, chunk_size=256 << 10, flush_every_s=1.0) as rec:
                res = _simulate(scenario, rec)
        except BaseException:
            if rec is not None and rec.messages == 0:  # closed: a header and no message
                path.unlink(missing_ok=True)
            release_if_empty(path)
            raise
    return {
        "end_s": res.end_s,
        "diverged": res.diverged,
        "ticks": res.ticks,
        "wall_s": res.wall_s,
        "log": None if path is None else str(path),
    }


def run_fleet(
    scenario: Scenario,
    out: str | Path,
    *,
    force: bool = False,
    on_failure: Literal["continue", "abort"] = "continue",
    shards: int = 1,
    insecure: bool = False,
    realtime: bool = False,
) -> dict[str, Any]:
    """Run ``scenario`` as a real fleet (one process per robot over Zenoh, on loopback),
    as ``delayfleet run`` does; returns when every process has ended.

    Parameters
    ----------
    scenario: from :func:`load` or :func:`override`.
    out: the MCAP log the world process writes; refused if it exists unless ``force``.
    on_failure: when a child dies, ``"continue"`` or ``"abort"`` the run.
    shards: netem relay processes.
    insecure: no authentication and no access control (README, "Faults and security").
    realtime: every role and the router under SCHED_RR (``run --realtime``; needs
        CAP_SYS_NICE): a flood from this host then takes only the CPU the fleet leaves.

    Returns
    -------
    ``log``, ``run_id``, ``outcome`` and ``exit_code`` (README, "Exit codes"),
    ``stop_reason``, ``wall_s`` [s], ``failures`` [{role, exit_code, stderr_tail}],
    ``workdir`` (kept only when a failed child left something there, else None).

    Raises
    ------
    OutputError: ``out`` cannot be written (before any process starts).
    FleetError: an option is out of range (shards, on_failure) or not allowed here
        (realtime without CAP_SYS_NICE), before the log is reserved.
    StartError: the fleet could not start.
    """
    from delayfleet.launch.fleet import FleetOptions
    from delayfleet.launch.fleet import run_fleet as _run_fleet

    scenario = _scenario(scenario)
    # the options are checked (FleetError) before the log is reserved
    opts = FleetOptions(
        out=Path(out), on_failure=on_failure, shards=shards, insecure=insecure, realtime=realtime
    )
    path = reserve_file(out, force=force, what="out", force_hint="force=True")
    opts.out = path
    try:
        res = _run_fleet(scenario, opts)
    except BaseException:
        release_if_empty(path)
        raise
    return {
        "log": str(path),
        "run_id": res.run_id,
        "outcome": res.outcome,
        "exit_code": res.exit_code,
        "stop_reason": res.stop_reason,
        "wall_s": res.wall_s,
        "failures": [
            {"role": f.role, "exit_code": f.exit_code, "stderr_tail": f.stderr_tail}
            for f in res.failures
        ],
        "workdir": None if res.workdir is None else str(res.workdir),
    }


def read_log(path: str | Path) -> LogData:
    """Read a delayfleet MCAP log (also one cut short, e.g. by a killed writer: ``recovered``).

    The result holds the time series as numpy arrays: ``truth`` (``t`` (T,) [s], ``z``
    (T, N, 2) [m], ``x`` (T, N, 2) [m/s], ``energy`` (T, N) [J/kg]...), ``diag`` per
    robot, ``scenario`` (the resolved scenario as a dict), ``events``, and more (see
    :class:`~delayfleet.analysis.reader.LogData`).

    Raises
    ------
    LogError: the file is missing, empty, not MCAP, or not a delayfleet log.
    """
    from delayfleet.analysis.reader import read_log as _read_log

    return _read_log(path)


def analyze(log: LogLike) -> Report:
    """The analysis of one log: the dict ``delayfleet analyze --json`` prints (formation
    error, closest approach and collisions, energy bound, filter and QP, links, timing).

    ``log`` is a path or what :func:`read_log` returned.
    """
    from delayfleet.analysis.report import analyze as _analyze

    if not isinstance(log, LogData | str | Path):
        raise TypeError(f"expected a log path or read_log()'s result, got {type(log).__name__}")
    return _analyze(log if isinstance(log, LogData) else read_log(log))


def compare(
    logs: Sequence[LogLike | Report], fmt: Literal["markdown", "csv", "json", "rows"] = "rows"
) -> str | list[tuple[str, list[str]]]:
    """Compare logs (or their reports) side by side, as ``delayfleet compare``.

    Parameters
    ----------
    logs: two or more paths, logs read by :func:`read_log`, or reports of :func:`analyze`
        (a report alone holds no trajectory: the row of how far each log's robots went
        from the first log's is filled only between logs).
    fmt: ``"rows"``: a list of (metric, [one cell per log]) with a first row
        ("metric", [column labels]), each cell the text the table shows (``"0.918"``,
        ``"yes"``, ``"-"``; the numbers themselves are in :func:`analyze`'s reports);
        ``"markdown"``, ``"csv"`` or ``"json"``: text (the CLI's terminal table is its
        ``"markdown"`` here).
    """
    from delayfleet.analysis.compare import (
        add_trajectory_gaps,
        column_labels,
        compare_csv,
        compare_markdown,
        compare_rows,
    )
    from delayfleet.analysis.report import report_json

    if isinstance(logs, str | Path):
        raise TypeError("compare takes a list of two or more logs, got one path")
    if len(logs) < 2:
        raise LogError(f"compare needs two or more logs, got {len(logs)}")
    bad = [x for x in logs if isinstance(x, dict) and not isinstance(x.get("run"), dict)]
    if bad:
        raise TypeError("a dict given to compare must be a report of analyze (with 'run')")
    truths: list[Any] = []  # each log's ground truth (None: a report), not the whole log
    reports: list[Report] = []
    for x in logs:
        if isinstance(x, dict):
            truths.append(None)
            reports.append(x)
            continue
        if not isinstance(x, LogData | str | Path):
            raise TypeError(f"expected a log path, read_log()'s result or a report, got {x!r}")
        data = x if isinstance(x, LogData) else read_log(x)
        truths.append(data.truth)
        reports.append(analyze(data))
    # as the command: logs of the first one's scenario, how far their robots went from its
    add_trajectory_gaps(truths, reports)
    if fmt == "rows":
        return [("metric", column_labels(reports)), *compare_rows(reports)]
    if fmt == "markdown":
        return compare_markdown(reports)
    if fmt == "csv":
        return compare_csv(reports)
    if fmt == "json":
        return report_json(reports)
    raise DelayfleetError(
        f"fmt must be one of rows, markdown, csv, json; got {fmt!r} (the CLI's table: markdown)"
    )
