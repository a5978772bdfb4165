"""``delayfleet sweep``: every grid point x seed in the simulator, in parallel, resumable.

A sweep is a base scenario, grid axes (``KEY=V1,V2,...``, each value read as TOML like
``--set``) and a number of seeds N (``run.seed`` = S .. S + N - 1, S the base scenario's
own ``run.seed``: 0 in the bundled ones). Every combination is resolved and validated
before anything runs (a bad value is reported with its key and the option that gave it,
exit code 2), and is identified by the digest of its resolved scenario.

Runs go to local worker processes (:class:`concurrent.futures.ProcessPoolExecutor`,
fresh interpreters: ``spawn``, one per core by default) or to an existing Dask
distributed cluster (``--scheduler ADDRESS``; its workers need delayfleet installed). A
run sends the resolved scenario's TOML text to its worker and gets back one row: the
seed, the grid values and the analysis fields computed from the ground truth the
simulator produced (:func:`delayfleet.launch.sim.simulate`'s ``observe``), with no
recorder; ``--keep-logs`` also writes each run's full MCAP log.

The sweep folder holds ``sweep.json`` (the plan: every run's digest), ``runs.jsonl``
(one line per finished run, appended as it finishes: an interrupted sweep loses at most
the runs in flight) and the results table, ``results.csv`` (always) and
``results.parquet`` (when pyarrow is installed), rewritten at the end. Nothing is
written before the first run finishes: a sweep that fails to start (no Dask, an
unreachable scheduler) leaves no folder behind. Started again with the same arguments
and folder, a sweep skips every run already done (a failed run is tried again); a folder
that holds another sweep is refused.
"""

from __future__ import annotations

import contextlib
import csv
import ctypes
import dataclasses
import hashlib
import itertools
import json
import math
import multiprocessing
import os
import re
import signal
import sys
import threading
import time
import uuid
from collections.abc import Callable, Generator, Iterable, Iterator, Mapping, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TextIO

import numpy as np

from delayfleet.analysis.sweep import EVENT_COLUMN, events_in
from delayfleet.api import scenario_warnings
from delayfleet.errors import DelayfleetError, Issue, ScenarioError
from delayfleet.launch.signals import SignalsOnce
from delayfleet.outputs import check_dir
from delayfleet.scenario import Scenario, load_scenario, parse_scenario, read_toml
from delayfleet.scenario.reader import override_keys

__all__ = [
    "METRIC_COLUMNS",
    "Axis",
    "RunTask",
    "SweepError",
    "SweepPlan",
    "TruthObserver",
    "parse_grid",
    "plan_sweep",
    "read_results",
    "run_metrics",
    "run_one",
    "run_sweep",
    "split_values",
    "write_table",
]

PLAN_FILE = "sweep.json"
RUNS_FILE = "runs.jsonl"
CSV_FILE = "results.csv"
PARQUET_FILE = "results.parquet"

# the analysis fields of a row, with their types (the CSV reader converts by these)
METRIC_COLUMNS: dict[str, type] = {
    "end_s": float,
    "diverged": bool,
    "converged": bool,
    "time_to_converge_s": float,
    "final_rms_error_m": float,
    "tail_max_abs_error_m": float,
    "energy_excess_max": float,
    "bound_held": bool,
    "robots_violating": int,
    "first_violation_s": float,
    "mean_link_delay_ms": float,
    # proximity, as ``delayfleet analyze`` reports it (lists are JSON text in the CSV)
    "min_distance_m": float,
    "min_distance_t_s": float,
    "min_distance_pair": list,
    "radius_m": float,
    "collisions": int,
    "collision_pairs": list,
    "first_collision_s": float,
    "ticks": int,
    "filter_failures": int,
    "wall_s": float,
}
# every row starts with these; then one ``grid.<key>`` column per axis, then the metrics
HEAD_COLUMNS: dict[str, type] = {
    "run_id": str,
    "point": int,
    "seed": int,
    "status": str,
    "error": str,
}
# ``metrics``: METRICS_VERSION of the row; ``code``: the code digest it was made by
TAIL_COLUMNS: dict[str, type] = {"log": str, "metrics": int, "code": str, "scenario": str}


class SweepError(DelayfleetError):
    """A sweep cannot start: a bad grid, or a folder that holds another sweep."""


@dataclass(frozen=True)
class Axis:
    """One grid axis: a dotted scenario key and its values as written (TOML text)."""

    key: str
    values: tuple[str, ...]

    @property
    def spec(self) -> str:
        """The axis as ``--grid`` takes it: ``KEY=V1,V2,...``."""
        return f"{self.key}={','.join(self.values)}"


@dataclass(frozen=True)
class RunTask:
    """One run, as sent to a worker (picklable, no open resources).

    Attributes
    ----------
    run_id: digest of the resolved scenario.
    point: index of the grid point; seed: ``run.seed``.
    grid: axis key -> value text of this point.
    scenario_toml: the resolved scenario.
    log_path: where to write the MCAP log, or None (no recorder).
    stop_event: on a Dask cluster, the name of the ``distributed.Event`` that the sweep
        sets when it is interrupted: the run stops at its next progress check (Dask cannot
        stop a task that is running) and leaves no log.
    """

    run_id: str
    point: int
    seed: int
    grid: Mapping[str, str]
    scenario_toml: str
    log_path: str | None = None
    stop_event: str | None = None


@dataclass(frozen=True)
class SweepPlan:
    """Every run of a sweep, in order (point-major, then seed)."""

    source: str
    axes: tuple[Axis, ...]
    seeds: int
    tasks: tuple[RunTask, ...]
    overrides: tuple[str, ...] = ()  # --set, applied to every run
    # what delayfleet.scenario.advice says of its points (each once): formations no
    # placement has, events after a run's end
    warnings: tuple[str, ...] = ()

    def to_json(self) -> dict[str, Any]:
        return {
            "source": self.source,
            "axes": [{"key": a.key, "values": list(a.values)} for a in self.axes],
            "seeds": self.seeds,
            "set": list(self.overrides),
            "runs": [t.run_id for t in self.tasks],
        }


# --------------------------------------------------------------------------- the plan


def split_values(text: str) -> list[str]:
    """Split ``V1,V2,...`` at the commas outside brackets, braces and quotes.

    ``0.5,1`` -> ["0.5", "1"]; ``[0, 1],[2, 3]`` -> ["[0, 1]", "[2, 3]"];
    ``{ uniform = [0, 10] },5`` -> ["{ uniform = [0, 10] }", "5"].
    """
    out: list[str] = []
    depth = 0
    quote: str | None = None
    cur: list[str] = []
    for ch in text:
        if quote is not None:
            quote = None if ch == quote else quote
        elif ch in "\"'":
            quote = ch
        elif ch in "[{":
            depth += 1
        elif ch in "]}":
            depth -= 1
        elif ch == "," and depth == 0:
            out.append("".join(cur).strip())
            cur = []
            continue
        cur.append(ch)
    out.append("".join(cur).strip())
    return out


def parse_grid(specs: Sequence[str]) -> tuple[Axis, ...]:
    """``KEY=V1,V2,...`` strings into axes (raises :class:`SweepError`)."""
    axes: list[Axis] = []
    for spec in specs:
        key, sep, rest = spec.partition("=")
        key = key.strip()
        values = split_values(rest) if sep else []
        if not override_keys([spec]) or not values or any(not v for v in values):
            raise SweepError(f"--grid needs dotted.KEY=V1,V2,... with no empty value, got {spec!r}")
        if key == "run.seed":
            raise SweepError("run.seed is not a grid axis: use --seeds N")
        if any(a.key == key for a in axes):
            raise SweepError(f"--grid {key} is given twice")
        if len(set(values)) != len(values):
            raise SweepError(f"--grid {key} repeats a value: {spec!r}")
        axes.append(Axis(key, tuple(values)))
    return tuple(axes)


def plan_sweep(
    scenario: str | None,
    grid: Sequence[str],
    seeds: int,
    overrides: Sequence[str] = (),
    logs_dir: Path | None = None,
) -> SweepPlan:
    """Resolve and validate every run of a sweep (every problem raised before any runs).

    ``overrides`` (``--set``) apply to every run, before the grid values. The seeds of
    every point are S .. S + seeds - 1, S the ``run.seed`` of the scenario with the
    overrides (0 unless ``--set run.seed=S`` or the file says otherwise). A problem is
    named by the option that caused it: ``--set``, ``--grid KEY=V1,V2`` or ``--seeds``.
    """
    if seeds < 1:
        raise SweepError(f"--seeds must be >= 1, got {seeds}")
    axes = parse_grid(grid)
    for key, text in override_keys(overrides):
        for a in axes:  # the grid's values come after --set: they would win at every point
            if key == a.key or key.startswith(a.key + "."):
                raise SweepError(
                    f"--set {text} and --grid {a.spec}: the grid sets {a.key} at every point, "
                    "so this --set would have no effect; drop one of them"
                )
    labels = {f"{a.key}={v}": f"--grid {a.spec}" for a in axes for v in a.values}
    points = [
        {a.key: v for a, v in zip(axes, values, strict=True)}
        for values in itertools.product(*(a.values for a in axes))
    ]
    checked = _check_points(scenario, overrides, points, labels)
    # S from the first grid point (run.seed is no axis: the same at every point); not from
    # the --set overrides alone, which may be valid only with a grid value applied
    first = checked[0].run.seed
    labels.update(
        {f"run.seed={s}": f"--seeds {seeds} (run.seed {s})" for s in range(first, first + seeds)}
    )
    tasks: list[RunTask] = []
    warnings: dict[str, None] = {}  # every point's, once each, in order
    seen: dict[str, int] = {}
    for p, (grid_values, own) in enumerate(zip(points, checked, strict=True)):
        for seed in range(first, first + seeds):
            sets = [*overrides, *(f"{k}={v}" for k, v in grid_values.items()), f"run.seed={seed}"]
            # the point as checked, at its own seed; the other seeds are loaded
            sc = own if own.run.seed == seed else load_scenario(scenario, sets, labels=labels)
            digest = sc.digest()
            if seen.setdefault(digest, p) != p:
                raise SweepError(
                    f"grid points {seen[digest]} and {p} resolve to the same scenario "
                    f"({', '.join(f'{k}={v}' for k, v in grid_values.items())}): an axis "
                    "value has no effect"
                )
            log = None if logs_dir is None else str(logs_dir / f"{digest}.mcap")
            tasks.append(RunTask(digest, p, seed, grid_values, sc.to_toml(), log))
            if seed == first:  # the warnings depend on the point, not on the seed
                warnings.update(dict.fromkeys(scenario_warnings(sc)))
    return SweepPlan(
        scenario or "hexagon", axes, seeds, tuple(tasks), tuple(overrides), tuple(warnings)
    )


def _check_points(
    scenario: str | None,
    overrides: Sequence[str],
    points: Sequence[Mapping[str, str]],
    labels: Mapping[str, str],
) -> list[Scenario]:
    """Every grid point's scenario, at the seed its file and ``--set`` give it; or every
    point's problems raised together, each once (one bad axis at a time, as a trial found,
    took three runs of the command to see three mistakes), before anything depends on a
    seed. The error's source is the file if any problem is the file's, else every option
    named."""
    problems: dict[str, Issue] = {}
    sources: dict[str, None] = {}
    out: list[Scenario] = []
    for grid_values in points:
        try:
            out.append(
                load_scenario(
                    scenario,
                    [*overrides, *(f"{k}={v}" for k, v in grid_values.items())],
                    labels=labels,
                )
            )
        except ScenarioError as exc:
            sources[exc.source] = None
            for issue in exc.issues:
                problems.setdefault(str(issue), issue)
    if problems:
        files = [s for s in sources if not s.startswith("--")]  # options' sources do
        named = dict.fromkeys(part for s in sources for part in s.split(" and "))
        raise ScenarioError(list(problems.values()), files[0] if files else " and ".join(named))
    return out


# --------------------------------------------------------------------------- one run


class TruthObserver:
    """Collects the ground truth the world produced (what the report needs, nothing else);
    with unicycles also, from :meth:`tick` (``simulate(on_tick=...)``), each tick's virtual
    energy and budget, which the bound is about."""

    def __init__(self) -> None:
        self.at_ns: list[int] = []
        self.z: list[np.ndarray] = []
        self.theta: list[np.ndarray] = []
        self.peak: list[list[float]] = []
        self.x0: np.ndarray | None = None
        # per robot: (run time [s], virtual energy [J/kg], budget h [J/kg]) of each tick
        self.ticks: dict[int, list[tuple[float, float, float]]] = {}

    def __call__(self, out: Any) -> None:
        for ts in out.truth:
            if self.x0 is None:
                self.x0 = ts.x
            self.at_ns.append(ts.at_ns)
            self.z.append(ts.z)
            self.peak.append(ts.peak)
            if ts.theta is not None:
                self.theta.append(ts.theta)

    def tick(self, out: Any) -> None:
        """One tick's output (its diagnostics record: robot, t, energy, h)."""
        r = out.diag.record
        self.ticks.setdefault(r.robot, []).append((r.t, r.energy, r.h))


def run_metrics(
    sc: Scenario,
    t0_ns: int,
    truth: TruthObserver,
    diverged: bool,
    link_stats: Sequence[Mapping[str, Any]],
) -> dict[str, Any]:
    """The analysis fields of one run from its ground truth (the same functions as
    ``delayfleet analyze``: :mod:`delayfleet.analysis.metrics`): its formation, passivity
    and proximity fields (min distance [m], its pair and time [s]; with ``robot.radius_m``
    the collisions), and the links' mean delay [ms]."""
    from dataclasses import asdict

    from delayfleet.analysis import metrics as M
    from delayfleet.analysis.report import edges_of, formation_points
    from delayfleet.dynamics import energy

    n = sc.robots
    t = (np.asarray(truth.at_ns, dtype=np.int64) - t0_ns) / 1e9  # as the records: correctly rounded
    z = np.asarray(truth.z, dtype=np.float64).reshape(-1, n, 2)
    peak = np.asarray(truth.peak, dtype=np.float64).reshape(-1, n)
    i, j, d = edges_of(sc)
    # unicycles, as the analysis: the formation of the points ahead of the axles, and the
    # bound on the virtual double integrators (from the ticks)
    theta = np.asarray(truth.theta, dtype=np.float64).reshape(-1, n) if truth.theta else None
    form = M.formation_metrics(t, formation_points(sc, z, theta), i, j, d, diverged)
    if truth.theta:
        per_robot = [
            np.array(truth.ticks.get(r, []), dtype=np.float64).reshape(-1, 3) for r in range(n)
        ]
        en = M.virtual_energy_metrics(
            [a[:, 0] for a in per_robot],
            [a[:, 1] for a in per_robot],
            float(sc.control.h0),
            [a[:, 2] for a in per_robot],
        )
    else:
        e0 = energy(truth.x0) if truth.x0 is not None else np.zeros(n)
        en = M.energy_metrics(t, peak, np.asarray(e0, dtype=np.float64), float(sc.control.h0), [])
    delays = [
        (float(r["measured_mean_ms"]), int(r["delivered"]))
        for r in link_stats
        if r.get("measured_mean_ms") is not None
    ]
    weight = sum(w for _, w in delays)
    pts = formation_points(sc, z, theta)
    return {
        "diverged": form.diverged,
        "converged": form.converged,
        "time_to_converge_s": form.time_to_converge_s,
        "final_rms_error_m": form.final_rms_error_m,
        "tail_max_abs_error_m": form.tail_max_abs_error_m,
        "energy_excess_max": en.energy_excess_max,
        "bound_held": en.bound_held,
        "robots_violating": en.robots_violating,
        "first_violation_s": en.first_violation_s,
        "mean_link_delay_ms": sum(m * w for m, w in delays) / weight if weight else None,
        **asdict(M.proximity_metrics(t, z, sc.robot.radius_m)),
        **event_columns(sc, t, M.max_abs_edge_error(pts, i, j, d), diverged),
    }


EVENT_FIELDS: dict[str, type] = {
    "ended": bool,
    "settled_at_start": bool,  # None: nothing known before it, no envelope to recover to
    "during_max_m": float,
    "after_max_m": float,
    "time_to_recover_s": float,
}
"""Per scripted network event k, the row's ``event<k>.<field>`` columns (as ``delayfleet
analyze``'s ``network_events[k]``)."""


def event_columns(sc: Scenario, t: Any, err_max: Any, diverged: bool = False) -> dict[str, Any]:
    """The ``event<k>.*`` fields of one run: each scripted event's window, by the same
    function as the analysis (:func:`delayfleet.analysis.metrics.event_window`); a run
    that ``diverged`` ends at its last record."""
    from dataclasses import asdict

    from delayfleet.analysis import metrics as M

    out: dict[str, Any] = {}
    windows = M.event_windows(
        t,
        err_max,
        [(e.at_s, e.duration_s) for e in sc.netem.events],
        sc.run.duration_s,
        1.0 / sc.world.record_hz,
        stopped_early=diverged,
    )
    for k, w in enumerate(windows):
        fields = asdict(w)
        out.update({f"event{k}.{f}": fields[f] for f in EVENT_FIELDS})
    return out


def run_one(task: RunTask) -> dict[str, Any]:
    """Simulate one run and return its row (never raises: a failure is a row too; a real
    interrupt is raised, one of its sweep's stop Event is a failed row nobody records).

    A log (``task.log_path``) is written as ``<log>.part`` and renamed when the run has
    ended (completed, diverged, or failed with its log finished): a run stopped half way
    leaves none, and a log of an earlier attempt stays until a new one is whole."""
    from delayfleet.launch.sim import SimFailed, simulate
    from delayfleet.world.recorder import Recorder

    row: dict[str, Any] = {
        "run_id": task.run_id,
        "point": task.point,
        "seed": task.seed,
        "status": "ok",
        "error": "",
        "metrics": METRICS_VERSION,
        "code": None,
        **{f"grid.{k}": v for k, v in task.grid.items()},
    }
    wall0 = time.perf_counter()
    row["scenario"] = ""
    stop = _StopCheck(task.stop_event)
    part = None if task.log_path is None else Path(f"{task.log_path}{PART_SUFFIX}")
    try:
        row["code"] = code_digest()  # the worker's: another install on a cluster shows here
        data = read_toml(task.scenario_toml, f"<sweep run {task.run_id}>")
        row["scenario"] = json.dumps(data, sort_keys=True)
        sc = parse_scenario(data)
        truth = TruthObserver()
        t0 = time.time_ns()
        ticks = truth.tick if sc.robot.model == "unicycle" else None
        progress = stop.check if task.stop_event is not None else None
        common: dict[str, Any] = {"t0_ns": t0, "observe": truth, "on_tick": ticks}
        if part is None:
            res = simulate(sc, None, progress=progress, defer_signals=False, **common)
        else:
            assert task.log_path is not None
            part.parent.mkdir(parents=True, exist_ok=True)
            rec = Recorder(part)
            try:
                with rec:
                    res = simulate(sc, rec, progress=progress, defer_signals=False, **common)
            except SimFailed:  # its log is whole, with the failure in it, unless the
                if rec.failed is None:  # log itself failed (a full disk): then it is cut
                    part.replace(task.log_path)
                else:
                    part.unlink(missing_ok=True)
                raise
            part.replace(task.log_path)
        row.update(run_metrics(sc, t0, truth, res.diverged is not None, res.link_stats))
        row.update(end_s=res.end_s, ticks=res.ticks, filter_failures=res.filter_failures)
    except SimFailed as exc:  # the run's own code raised: said without who and when too
        row.update(status="failed", error=str(exc), error_kind=exc.error)
    except Exception as exc:  # a failed run is a result of the sweep, not its end
        row.update(status="failed", error=f"{type(exc).__name__}: {exc}")
        if part is not None:  # e.g. the log's own writes failed: no log of half a run
            part.unlink(missing_ok=True)
    except KeyboardInterrupt:
        if part is not None:
            part.unlink(missing_ok=True)  # no log of half a run
        if not stop.fired:  # a real interrupt (Ctrl-C in a process that calls run_one)
            raise
        row.update(status="failed", error="stopped by its sweep")
    for k, v in row.items():  # the table has no NaN: what cannot be told is empty
        if isinstance(v, float) and not math.isfinite(v):
            row[k] = None
    row["wall_s"] = time.perf_counter() - wall0
    row["log"] = task.log_path or ""
    row["worker_pid"] = os.getpid()  # which process ran it (bench sim counts them)
    return row


PART_SUFFIX = ".part"
"""A run's log is written under its name + this until the run has ended."""


class _StopCheck:
    """The progress callback of a run on a Dask cluster (about every 0.2 s of it): raises
    KeyboardInterrupt once the sweep's ``Event`` is set, and says so (:attr:`fired`)."""

    def __init__(self, name: str | None) -> None:
        self.name = name
        self.fired = False
        self._event: Any = None

    def check(self, _t_s: float) -> None:
        if self._event is None:
            from dask.distributed import Event

            self._event = Event(self.name)  # type: ignore[no-untyped-call]
        if self._event.is_set():
            self.fired = True
            raise KeyboardInterrupt("stopped by its sweep")


# --------------------------------------------------------------------------- executors


def _failed(task: RunTask, exc: BaseException) -> dict[str, Any]:
    return {
        "run_id": task.run_id,
        "point": task.point,
        "seed": task.seed,
        "status": "failed",
        "error": f"{type(exc).__name__}: {exc}",
        **{f"grid.{k}": v for k, v in task.grid.items()},
        "log": task.log_path or "",
        "scenario": "",
    }


PR_SET_PDEATHSIG = 1  # linux/prctl.h


def _die_with_parent(parent_pid: int, known: tuple[Stamp, str] | None = None) -> None:
    """A local worker's initializer: on Linux the kernel sends it SIGTERM when the sweep's
    process dies, even by SIGKILL (prctl PR_SET_PDEATHSIG; the worker was spawned by
    the thread that submits the runs, which lives as long as the sweep's loop). A parent
    already gone before that took effect: exit at once. ``known``: the sweep's own
    (:func:`known_digest`), taken as this worker's when its files have the same stamps
    (the same trust as :func:`source_digest`'s cache, across the spawn)."""
    if known is not None:
        _DIGESTS.setdefault(*known)
    if sys.platform.startswith("linux"):
        with contextlib.suppress(OSError, AttributeError):
            libc = ctypes.CDLL(None, use_errno=True)
            libc.prctl(PR_SET_PDEATHSIG, int(signal.SIGTERM), 0, 0, 0)
    if os.getppid() != parent_pid:
        os._exit(1)
    code_digest()  # the code this worker runs, imported now, and its digest (see there)


def run_local(tasks: Sequence[RunTask], workers: int) -> Generator[dict[str, Any], None, None]:
    """Rows as runs finish, on ``workers`` local processes (fresh interpreters: spawn).

    No worker outlives the sweep: an interrupt (Ctrl-C, or SIGTERM under
    :func:`~delayfleet.launch.signals.sigterm_as_interrupt`) or the consumer's leaving
    the loop terminates the workers' runs in flight, and a sweep process killed outright
    takes its workers with it (:func:`_die_with_parent`)."""
    if not tasks:
        return
    ctx = multiprocessing.get_context("spawn")
    # the first signal interrupts; any later one, until the runs are stopped, is held
    with (
        SignalsOnce(redeliver=True) as once,
        ProcessPoolExecutor(
            max_workers=workers,
            mp_context=ctx,
            initializer=_die_with_parent,
            initargs=(os.getpid(), known_digest()),
        ) as pool,
    ):
        pending: dict[Future[dict[str, Any]], RunTask] = {}
        todo = iter(tasks)
        try:
            # at most two runs queued per worker: an interrupt leaves little queued
            for task in itertools.islice(todo, 2 * workers):
                pending[pool.submit(run_one, task)] = task
            while pending:
                done, _ = wait(pending, return_when=FIRST_COMPLETED)
                for fut in done:
                    task = pending.pop(fut)
                    try:
                        row = fut.result()
                    except Exception as exc:  # a worker process died (BrokenProcessPool)
                        row = _failed(task, exc)
                    once.passing = True  # the consumer's code runs: its signals as before
                    yield row
                    once.passing = False
                    nxt = next(todo, None)
                    if nxt is not None:
                        pending[pool.submit(run_one, nxt)] = nxt
        except BaseException:  # KeyboardInterrupt, GeneratorExit: stop the runs
            once.stopping, once.passing = True, False  # first, plain stores (SignalsOnce)
            # not cut by a second signal (timeout(1) sends its to the process and its group,
            # a user presses Ctrl-C twice): one during the join left the runs' logs behind.
            # The futures are not cancelled: the pool, broken by the terminations, fails
            # them all (Python 3.11 then raised InvalidStateError on each cancelled one, a
            # traceback from its thread), and no worker is left to start another run.
            procs = list(pool._processes.values())
            for proc in procs:
                proc.terminate()
            for proc in procs:
                proc.join(5.0)
            for task in pending.values():  # their logs were cut: none of half a run stays
                if task.log_path is not None:  # (an earlier attempt's whole log does)
                    Path(f"{task.log_path}{PART_SUFFIX}").unlink(missing_ok=True)
            raise  # (a signal held while stopping for another reason acts at once's exit)


def run_dask(tasks: Sequence[RunTask], address: str) -> Generator[dict[str, Any], None, None]:
    """Rows as runs finish, on the Dask distributed cluster at ``address``."""
    try:
        from dask.distributed import Client, as_completed
    except ImportError:
        raise SweepError(
            "--scheduler needs dask.distributed: pip install 'delayfleet[sweep]'"
        ) from None
    if not tasks:
        return
    try:
        client = Client(address, timeout=10)  # type: ignore[no-untyped-call]
    except ValueError as exc:  # e.g. "missing port number in address 'foo'"
        raise SweepError(f"--scheduler {address}: {exc} (e.g. tcp://127.0.0.1:8786)") from None
    except OSError as exc:
        raise SweepError(f"cannot reach the Dask scheduler at {address}: {exc}") from None
    from dask.distributed import Event

    stop = f"delayfleet-sweep-stop-{uuid.uuid4().hex}"
    with client:
        futures = {
            client.submit(
                run_one,
                dataclasses.replace(t, stop_event=stop),
                pure=False,
                key=f"delayfleet-sweep-{t.run_id}",
            ): t
            for t in tasks
        }
        finished = False
        try:
            for fut in as_completed(futures):  # type: ignore[no-untyped-call]
                task = futures[fut]
                try:
                    yield fut.result()
                except Exception as exc:  # the worker died or the task was lost
                    yield _failed(task, exc)
            finished = True
        finally:
            client.cancel(list(futures))  # type: ignore[no-untyped-call]
            if not finished:  # running runs stop at their next check (the others never
                # start); a scheduler that is gone must not hide why the loop ended
                with contextlib.suppress(Exception):
                    Event(stop, client=client).set()  # type: ignore[no-untyped-call]


# --------------------------------------------------------------------------- the folder


def _check_folder(out: Path, plan: SweepPlan) -> None:
    """Refuse a folder that holds another sweep (writes nothing: see :class:`_RunsLog`).
    A plan that holds every run of the folder's (more seeds, more grid values) extends it:
    the runs done stay done, the new ones run, and the plan is the larger one from then on."""
    if out.exists() and not out.is_dir():
        raise SweepError(f"{out} is not a folder: give --out a folder for the sweep")
    path = out / PLAN_FILE
    if not path.exists():
        return
    try:
        theirs = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise SweepError(f"{path}: not a sweep plan ({exc})") from None
    runs = theirs.get("runs") if isinstance(theirs, dict) else None
    if not isinstance(runs, list):
        raise SweepError(f"{path}: not a sweep plan (no list of runs)")
    ours = {t.run_id for t in plan.tasks}
    if set(runs) <= ours:
        return  # the same sweep, or one that extends it
    if ours < set(runs):
        raise SweepError(
            f"{out} holds a larger sweep ({len(runs)} runs, this one {len(ours)}): give its "
            "arguments (e.g. its --seeds) to resume it, or another --out"
        )
    raise SweepError(
        f"{out} holds another sweep ({_differences(theirs, plan)}): "
        "give another --out, the same arguments to resume it, or more seeds or grid values "
        "to extend it"
    )


def _differences(theirs: Mapping[str, Any], plan: SweepPlan) -> str:
    """What tells the folder's plan (its ``sweep.json``) from this one, as options."""
    ours = plan.to_json()
    out: list[str] = []
    if theirs.get("source") != ours["source"]:
        out.append(f"scenario {theirs.get('source')} there, {ours['source']} here")

    def grids(doc: Mapping[str, Any]) -> str:
        axes = [a for a in doc.get("axes") or [] if isinstance(a, Mapping)]  # a hand edit
        specs = [f"{a.get('key')}={','.join(map(str, a.get('values') or []))}" for a in axes]
        return " ".join(f"--grid {g}" for g in specs) or "no --grid"

    if grids(theirs) != grids(ours):
        out.append(f"{grids(theirs)} there, {grids(ours)} here")
    if theirs.get("seeds") != ours["seeds"]:
        out.append(f"--seeds {theirs.get('seeds')} there, {ours['seeds']} here")

    def sets(doc: Mapping[str, Any]) -> str:
        return " ".join(f"--set {o}" for o in doc["set"]) or "no --set"

    if not isinstance(theirs.get("set"), list):  # an older release's plan: --set not known
        if not out:
            out.append("another resolved scenario: a --set or the scenario file differs")
    elif theirs["set"] != ours["set"]:
        out.append(f"{sets(theirs)} there, {sets(ours)} here")
    if not out:
        out.append("the same options, another resolved scenario: the scenario file changed")
    return "; ".join(out)


def _ends_with_newline(path: Path) -> bool:
    with open(path, "rb") as f:
        f.seek(-1, os.SEEK_END)
        return f.read(1) == b"\n"


class _RunsLog:
    """``runs.jsonl``, opened at the first row: a sweep that fails before any run ends
    (no Dask, an unreachable scheduler) leaves no folder, plan or table behind. The plan
    (``sweep.json``) is written with that first row, if the folder has none yet."""

    def __init__(self, out: Path, plan: SweepPlan) -> None:
        self.out = out
        self.plan = plan
        self._file: TextIO | None = None

    def write_plan(self) -> None:
        """``sweep.json``: written when there is none yet, or it is a smaller one that this
        plan extends (:func:`_check_folder`), or the same runs under other axes (e.g. a
        one-value axis added, all runs done already): the report follows the newest
        command's plan."""
        self.out.mkdir(parents=True, exist_ok=True)
        path = self.out / PLAN_FILE
        doc = self.plan.to_json()
        if not path.exists() or json.loads(path.read_text("utf-8")) != doc:
            path.write_text(json.dumps(doc, indent=1) + "\n", "utf-8")

    def append(self, row: Mapping[str, Any]) -> None:
        if self._file is None:
            self.write_plan()
            runs = self.out / RUNS_FILE
            # a line cut by a kill mid-write has no newline: end it first, or this row
            # would be glued onto it (and lost with it)
            cut = runs.exists() and runs.stat().st_size > 0 and not _ends_with_newline(runs)
            self._file = open(runs, "a", encoding="utf-8")  # noqa: SIM115
            if cut:
                self._file.write("\n")
        self._file.write(json.dumps(row, allow_nan=False, default=_json_default) + "\n")
        self._file.flush()

    def close(self) -> None:
        if self._file is not None:
            self._file.close()


# What a row's metrics mean; a row of another version (an older release's, e.g. before the
# proximity fields, before unicycles were judged on their virtual integrators, or before
# each scripted event's settled_at_start) is not done: a resumed sweep runs it again
# rather than mix two definitions in one table
METRICS_VERSION = 5


def read_rows(out: Path) -> dict[str, dict[str, Any]]:
    """The newest row of every run in ``runs.jsonl`` (a line cut by an interrupt is skipped)."""
    rows: dict[str, dict[str, Any]] = {}
    path = out / RUNS_FILE
    if not path.exists():
        return rows
    for line in path.read_text(encoding="utf-8").splitlines():
        try:
            row = json.loads(line)
        except ValueError:
            continue
        if isinstance(row, dict) and isinstance(row.get("run_id"), str):
            rows[row["run_id"]] = row
    return rows


def columns_of(plan_axes: Iterable[str], events: int = 0) -> list[str]:
    """The table's columns: head, grid values, metrics, ``events`` scripted events' columns
    (the most any run has: a grid over netem.event may vary it), tail."""
    ev = [f"event{k}.{f}" for k in range(events) for f in EVENT_FIELDS]
    return [*HEAD_COLUMNS, *(f"grid.{k}" for k in plan_axes), *METRIC_COLUMNS, *ev, *TAIL_COLUMNS]


def write_table(out: Path, plan: SweepPlan, rows: Mapping[str, Mapping[str, Any]]) -> list[Path]:
    """``results.csv`` (and ``results.parquet`` with pyarrow): one row per run, plan order,
    each with its point and grid values as this plan names them (a row made by a smaller
    plan that this one extends may have had another point index, or fewer axes)."""
    cols = columns_of((a.key for a in plan.axes), events_in(rows.values()))
    ordered = [
        {**rows[t.run_id], "point": t.point, **{f"grid.{k}": v for k, v in t.grid.items()}}
        for t in plan.tasks
        if t.run_id in rows
    ]
    path = out / CSV_FILE
    with open(path, "w", newline="", encoding="utf-8") as f:
        w = csv.writer(f)
        w.writerow(cols)
        for r in ordered:
            w.writerow([_text(r.get(c)) for c in cols])
    written = [path]
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError:
        return written
    table = pa.Table.from_pylist([{c: r.get(c) for c in cols} for r in ordered])
    pq.write_table(table, out / PARQUET_FILE)
    written.append(out / PARQUET_FILE)
    return written


def _text(v: Any) -> Any:
    """A CSV cell: None empty, a list as JSON (``[0, 2]``), anything else as is."""
    if v is None:
        return ""
    return json.dumps(v) if isinstance(v, list) else v


def _cell(text: str, tp: type) -> Any:
    if text == "":
        return "" if tp is str else None
    if tp is list:
        return json.loads(text)
    if tp is bool:
        return text == "True"
    if tp is int:
        return int(text)
    if tp is float:
        return float(text)
    return text


def _saved_plan(out: Path) -> Any:
    """The folder's plan (``sweep.json``) as decoded JSON, or None when it does not read."""
    try:
        return json.loads((Path(out) / PLAN_FILE).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None


def _results_from_runs(out: Path) -> tuple[list[str], list[dict[str, Any]]] | None:
    """The axes and rows of a sweep that wrote no table (killed outright: the table is
    written as it ends) from its plan and ``runs.jsonl``, in the plan's order; None
    without both, or without a row."""
    try:
        plan = _saved_plan(out)
        axes = [str(a["key"]) for a in plan["axes"]]
        order = {str(r): k for k, r in enumerate(plan["runs"])}
    except (KeyError, TypeError):  # (no plan: None)
        return None
    rows = [r for r in read_rows(out).values() if all(f"grid.{a}" in r for a in axes)]
    if not rows:
        return None
    rows.sort(key=lambda r: order.get(str(r["run_id"]), len(order)))
    return axes, rows


def planned_points(out: Path, axes: Sequence[str]) -> list[tuple[str, ...]]:
    """The grid points of the folder's plan (``sweep.json``), their values as text in the
    plan's order, if its axes are ``axes``; [] without a plan that reads."""
    try:
        plan = _saved_plan(out)
        grid = [(str(a["key"]), [str(v) for v in a["values"]]) for a in plan["axes"]]
    except (KeyError, TypeError):  # (no plan: None)
        return []
    if [k for k, _ in grid] != list(axes):
        return []
    return list(itertools.product(*(values for _, values in grid)))


def missing_runs(out: Path, rows: Sequence[Mapping[str, Any]]) -> list[str]:
    """What the table lacks against the folder's plan (``sweep.json``): planned runs with
    no row (not run yet, or a table cut short), lines of the table that could not be
    read, and runs measured by another release's metrics (:data:`METRICS_VERSION`, in
    ``runs.jsonl``); [] when it is whole (or there is no plan to check against)."""
    out_texts = []
    if rows and not (Path(out) / CSV_FILE).exists():
        out_texts.append(
            f"no {CSV_FILE}: the sweep was stopped before it wrote its table (killed); this "
            f"report is of the {len(rows)} run(s) in {RUNS_FILE}: run the sweep again with "
            "its arguments to resume it and write the table"
        )
    try:
        plan = _saved_plan(out)
        planned = [str(r) for r in plan["runs"]]
    except (KeyError, TypeError):  # (no plan: None)
        planned = []
    have = {r.get("run_id") for r in rows}
    gone = [r for r in planned if r not in have]
    if gone:
        out_texts.append(
            f"{len(gone)} of {len(planned)} planned runs have no row in the table (not run "
            "yet, or the table was cut short): run the sweep again with its arguments to "
            "complete it"
        )
    try:
        with open(Path(out) / CSV_FILE, newline="", encoding="utf-8") as f:
            lines = list(csv.reader(f))
    except OSError:
        lines = []
    bad = sum(1 for line in lines[1:] if len(line) != len(lines[0]))
    if bad:
        out_texts.append(f"{bad} line(s) of {CSV_FILE} could not be read and were left out")
    # the table's own columns say how each row was made (runs.jsonl for a table older
    # than those columns)
    jsonl = read_rows(Path(out))

    def made(r: Mapping[str, Any], key: str) -> Any:
        v = r.get(key)
        return v if v not in (None, "") else jsonl.get(str(r.get("run_id")), {}).get(key)

    ok_rows = [r for r in rows if r.get("status") == "ok"]
    older = [r for r in ok_rows if made(r, "metrics") != METRICS_VERSION]
    if older:
        out_texts.append(
            f"{len(older)} run(s) were measured by an older release's metrics (e.g. its time "
            "to converge): run the sweep again with its arguments to measure them again"
        )
    code = source_digest()
    other = [
        r for r in ok_rows if made(r, "metrics") == METRICS_VERSION and made(r, "code") != code
    ]
    if other:
        out_texts.append(
            f"{len(other)} run(s) were made by other code than this install's (a filter, the "
            "law or the simulator changed since): run the sweep again with its arguments to "
            "make them again with this code"
        )
    return out_texts


def read_results(out: Path) -> tuple[list[str], list[dict[str, Any]]]:
    """The grid axes and the rows of ``results.csv`` in ``out``, typed. A line with the
    wrong number of cells (a table cut short) is left out (:func:`missing_runs` says so)."""
    path = Path(out) / CSV_FILE
    try:
        with open(path, newline="", encoding="utf-8") as f:
            reader = csv.reader(f)
            header = next(reader)
            body = list(reader)
    except (OSError, StopIteration) as exc:
        found = _results_from_runs(Path(out)) if not path.exists() else None
        if found is not None:  # a sweep killed before it wrote its table: its runs' rows
            return found
        raise SweepError(f"{path}: no sweep results here ({exc})") from None
    types = {**HEAD_COLUMNS, **METRIC_COLUMNS, **TAIL_COLUMNS}
    for c in header:
        m = EVENT_COLUMN.fullmatch(c)
        if m:
            types[c] = EVENT_FIELDS.get(m.group(2), str)
    axes = [c[5:] for c in header if c.startswith("grid.")]
    rows = [
        {c: _cell(v, types.get(c, str)) for c, v in zip(header, line, strict=True)}
        for line in body
        if len(line) == len(header)
    ]
    return axes, rows


# --------------------------------------------------------------------------- the driver


class Progress:
    """Runs done, failed and the ETA on one line (rewritten on a terminal)."""

    def __init__(self, total: int, skipped: int, stream: TextIO) -> None:
        self.total = total
        self.done = skipped
        self.failed = 0
        self.fresh = 0
        self.t0 = time.monotonic()
        self.stream = stream
        self.tty = stream.isatty()
        self._last = 0.0
        self._shown = -1  # ``done`` when the line was last shown

    def update(self, ok: bool) -> None:
        self.done += 1
        self.fresh += 1
        self.failed += 0 if ok else 1
        now = time.monotonic()
        if self.tty or now - self._last >= 2.0 or self.done == self.total:
            self._last = now
            self.show()

    def line(self) -> str:
        elapsed = time.monotonic() - self.t0
        left = self.total - self.done
        eta = elapsed / self.fresh * left if self.fresh else math.nan
        eta_text = "-" if math.isnan(eta) else f"{eta:.0f} s"
        return (
            f"sweep: {self.done}/{self.total} done, {self.failed} failed, "
            f"{elapsed:.0f} s elapsed, ETA {eta_text}"
        )

    def note(self, text: str) -> None:
        """A line of its own above the count (on a terminal the count is redrawn below)."""
        self.stream.write(("\r\033[K" if self.tty else "") + text + "\n")
        if self.tty:
            self.show()
        self.stream.flush()

    def finish(self) -> None:
        """Show the final count (if the last update was not shown)."""
        if self._shown != self.done:
            self.show()

    def show(self) -> None:
        self._shown = self.done
        end = "\r" if self.tty and self.done < self.total else "\n"
        self.stream.write(self.line() + end)
        self.stream.flush()


def run_sweep(
    plan: SweepPlan,
    out: Path,
    *,
    workers: int | None = None,
    scheduler: str | None = None,
    stream: TextIO | None = None,
    limit: int | None = None,
    executor: Callable[[Sequence[RunTask]], Iterator[dict[str, Any]]] | None = None,
) -> dict[str, Any]:
    """Run what is not done yet; append each row as it arrives; write the table.

    ``limit``: run at most this many runs now (the rest stays to resume). Returns
    counts: total, skipped (done before), ran, failed.
    """
    stream = stream or sys.stderr
    check_dir(out, what="--out")  # before any run: a folder that cannot be made fails now
    _check_folder(out, plan)
    rows = read_rows(out)
    code = source_digest()  # once: the code this sweep's new workers run
    todo = [t for t in plan.tasks if not _done(rows.get(t.run_id), code)]
    older = sum(1 for t in todo if rows.get(t.run_id, {}).get("status") == "ok")
    metrics_older = sum(
        1
        for t in todo
        if rows.get(t.run_id, {}).get("status") == "ok"
        and rows[t.run_id].get("metrics") != METRICS_VERSION
    )
    skipped = len(plan.tasks) - len(todo)
    if limit is not None:
        todo = todo[:limit]
    if executor is None:
        if scheduler is not None:

            def executor(ts: Sequence[RunTask]) -> Iterator[dict[str, Any]]:
                return run_dask(ts, scheduler)
        else:
            k = workers or os.cpu_count() or 1

            def executor(ts: Sequence[RunTask]) -> Iterator[dict[str, Any]]:
                return run_local(ts, k)

    progress = Progress(len(plan.tasks), skipped, stream)
    for text in _logs_mismatch(plan, rows, code, todo):
        stream.write(f"warning: {text}\n")
    if skipped:
        stream.write(f"sweep: {skipped} of {len(plan.tasks)} runs already done in {out}\n")
    if metrics_older:
        stream.write(
            f"sweep: {metrics_older} run(s) done by an older release, whose metrics meant "
            "something else, run again\n"
        )
    if older - metrics_older:
        stream.write(
            f"sweep: {older - metrics_older} run(s) done by other code (a filter, the law or "
            "the simulator changed since: its code digest differs), run again\n"
        )
    failed = 0
    said: set[object] = set()  # the errors shown (each distinct one, and the first three)
    strangers = 0  # rows made by other code than ours (a cluster's other install)
    log = _RunsLog(out, plan)
    results = executor(todo)
    try:
        for row in results:
            log.append(row)
            rows[row["run_id"]] = row
            ok = row["status"] == "ok"
            failed += 0 if ok else 1
            kind = row.get("error_kind") or row.get("error")  # the same error, any robot
            if not ok and (failed <= 3 or kind not in said):  # the first three, then each kind
                said.add(kind)
                progress.note(
                    f"sweep: run {row['run_id']} (point {row.get('point')}, seed "
                    f"{row.get('seed')}) failed: {row.get('error')}"
                )
            progress.update(ok)
            if row.get("code") is not None and row["code"] != code:  # (a lost task: none)
                strangers += 1
        progress.finish()
        if strangers:
            stream.write(
                f"sweep: warning: {strangers} run(s) were made by workers running other code "
                f"than this delayfleet (code digest {code}): install the same on every "
                "worker, or they run again each time the sweep is resumed\n"
            )
    finally:
        # stopped now, not whenever the garbage collector finalizes it: a signal held while
        # it stops its runs is raised here (a finalizer would print it and lose it)
        close = getattr(results, "close", None)
        try:
            if close is not None:
                close()
        finally:
            log.close()
            if rows:  # nothing ran and nothing was done before: no table
                log.write_plan()
                write_table(out, plan, rows)
    return {"total": len(plan.tasks), "skipped": skipped, "ran": progress.fresh, "failed": failed}


def _logs_mismatch(
    plan: SweepPlan, rows: Mapping[str, Mapping[str, Any]], code: str, todo: Sequence[RunTask]
) -> list[str]:
    """A resumed sweep whose runs done kept their logs and whose runs to make now will
    not (no --keep-logs), or the other way round: said, since the table then mixes runs
    with and without one (nothing when nothing is left to run)."""
    done = [rows[t.run_id] for t in plan.tasks if _done(dict(rows.get(t.run_id) or {}), code)]
    if not todo or not done:
        return []
    logged = sum(1 for r in done if r.get("log"))
    keeps = any(t.log_path for t in todo)
    if logged and not keeps:
        return [
            f"{logged} of the {len(done)} runs already done kept their logs (--keep-logs); "
            f"the {len(todo)} made now keep none: give --keep-logs to keep theirs too"
        ]
    if keeps and logged < len(done):
        return [
            f"{len(done) - logged} of the {len(done)} runs already done kept no log; only "
            f"the {len(todo)} made now keep theirs (--keep-logs)"
        ]
    return []


def _done(row: dict[str, Any] | None, code: str) -> bool:
    """A run is done when it succeeded with this release's metrics (:data:`METRICS_VERSION`)
    and this code (``code``, :func:`code_digest`: a filter edited since is run again)."""
    return (
        row is not None
        and row.get("status") == "ok"
        and row.get("metrics") == METRICS_VERSION
        and row.get("code") == code
    )


# The modules a run's numbers come from: the cores, the simulator, the scenario reader, the
# metrics. Not the command line, the fleet's process shells and transport, security, the
# figures, the API or the scenario's advice and JSON Schema: editing those does not make a
# sweep run again. (launch/sweep.py and analysis/report.py are in: they hold what a row's
# metrics are, beside texts; their comments and docstrings do not count, see _source_key.)
_RESULT_MODULES = (
    "delayfleet", "delayfleet.scenario", "delayfleet.agent", "delayfleet.world",
    "delayfleet.netem",
)  # fmt: skip
_NOT_RESULTS = frozenset({
    "delayfleet/api.py", "delayfleet/bus.py", "delayfleet/security.py", "delayfleet/role.py",
    "delayfleet/outputs.py", "delayfleet/errors.py", "delayfleet/fidelity.py",
    "delayfleet.scenario/advice.py", "delayfleet.scenario/json_schema.py",
    "delayfleet.agent/process.py", "delayfleet.world/process.py", "delayfleet.world/live.py",
    "delayfleet.world/scene.py", "delayfleet.world/recorder.py", "delayfleet.netem/relay.py",
})  # fmt: skip
_RESULT_FILES = ("delayfleet.launch.sim", "delayfleet.launch.sweep", "delayfleet.analysis.metrics",
                 "delayfleet.analysis.report")  # fmt: skip
_MODULE_FILE = re.compile(r"[A-Za-z_][A-Za-z0-9_]*\.py")  # not .#filters.py, an editor's lock


def source_digest() -> str:
    """A digest of the source a run's numbers come from (:data:`_RESULT_MODULES` and
    :data:`_RESULT_FILES` as installed here, their code without comments or docstrings)
    and of what else decides them (Python's, numpy's and PIQP's versions), as the files
    are now: what a new worker process runs. A sweep judges its rows against it: a row made
    by other code (a filter of one's own edited since, another release, another numpy) is
    not done. Cached by the files' sizes and times of change (an edit is seen)."""
    return _digest_for(_stamp())


def _digest_for(stamp: Stamp) -> str:
    with _DIGEST_LOCK:
        digest = _DIGESTS.get(stamp)
        if digest is None:
            if len(_DIGESTS) >= 8:
                _DIGESTS.clear()
            digest = _DIGESTS[stamp] = _digest_of(stamp)
        return digest


# ("versions", the versions, 0, 0), then (label, path, size [B], mtime [ns]) per file
Stamp = tuple[tuple[str, str, int, int], ...]


def _stamp() -> Stamp:
    """What :func:`source_digest` is cached by: the versions it covers (an upgrade of numpy
    while a sweep runs reaches the workers spawned after it) and each covered file's size
    and time of change."""
    out = [("versions", _versions(), 0, 0)]
    for label, path in sorted(_result_files()):
        st = path.stat()
        out.append((label, str(path), st.st_size, st.st_mtime_ns))
    return tuple(out)


# source digests by the stamps of the files they were taken from; a local worker starts
# with its sweep's (hashing the files costs a fresh interpreter 0.3 to 0.5 s of CPU)
_DIGESTS: dict[Stamp, str] = {}


def known_digest() -> tuple[Stamp, str]:
    """(stamps, digest) of the files as they are now, for :func:`_die_with_parent`."""
    stamp = _stamp()
    return stamp, _digest_for(stamp)


def code_digest() -> str:
    """:func:`source_digest` of the code this process runs, which a run's row carries:
    taken once, at the first call (a local worker's start, a Dask worker's first run),
    after every module it covers is imported. A process runs the code it imported, and a
    file edited after that does not change what it runs: its rows keep the digest of that
    code, and a sweep resumed after the edit runs them again (a review found rows of old
    code tagged with the edited files' digest)."""
    global _FROZEN
    if _FROZEN is None:
        _import_result_modules()
        _FROZEN = source_digest()
    return _FROZEN


_FROZEN: str | None = None


def _import_result_modules() -> None:
    """Import every module :func:`source_digest` covers (some are imported lazily, e.g.
    the analysis' report at a run's end), so that the digest taken next is of the code
    this process will run."""
    import importlib

    for label, _ in _result_files():
        pkg, _, name = label.partition("/")
        module = pkg if not name else pkg if name == "__init__.py" else f"{pkg}.{name[:-3]}"
        with contextlib.suppress(ImportError):
            importlib.import_module(module)


# one thread at a time: a Dask worker runs runs on threads, and CPython 3.11's ast.parse is
# not safe from several at once ("AST constructor recursion depth mismatch", seen on
# 3.11.7 with two threads)
_DIGEST_LOCK = threading.Lock()


def _versions() -> str:
    """Python's, numpy's and PIQP's versions, which decide a run's numbers too."""
    import platform
    from importlib import metadata

    out = []
    for name in ("numpy", "piqp"):
        try:
            out.append(f"{name} {metadata.version(name)}")
        except metadata.PackageNotFoundError:
            out.append(f"{name} -")
    return "; ".join([*out, f"python {platform.python_version()}"])


def _digest_of(stamp: Stamp) -> str:
    h = hashlib.sha256()
    for label, path, _, _ in stamp:
        h.update(label.encode())
        h.update(path.encode() if label == "versions" else _source_key(Path(path).read_bytes()))
    return h.hexdigest()[:16]


def _source_key(source: bytes) -> bytes:
    """What of a module's source decides its behaviour: its syntax tree without docstrings
    (comments are not in it; a file that does not parse counts as written)."""
    import ast

    try:
        tree = ast.parse(source)
    except SyntaxError:
        return source
    for node in ast.walk(tree):
        body = getattr(node, "body", None)
        if (
            isinstance(node, ast.Module | ast.ClassDef | ast.FunctionDef | ast.AsyncFunctionDef)
            and body
            and isinstance(body[0], ast.Expr)
            and isinstance(body[0].value, ast.Constant)
            and isinstance(body[0].value.value, str)
        ):
            node.body = body[1:] or [ast.Pass()]
    return ast.dump(tree, annotate_fields=False).encode()


def _result_files() -> list[tuple[str, Path]]:
    """(label, path) of every source file :func:`code_digest` covers, as installed."""
    import importlib.util

    files: list[tuple[str, Path]] = []
    for name in _RESULT_MODULES:
        spec = importlib.util.find_spec(name)
        for folder in (spec.submodule_search_locations or []) if spec else []:
            for p in sorted(Path(folder).iterdir()):
                label = f"{name}/{p.name}"
                if _MODULE_FILE.fullmatch(p.name) and p.is_file() and label not in _NOT_RESULTS:
                    files.append((label, p))
    for name in _RESULT_FILES:
        spec = importlib.util.find_spec(name)
        if spec is not None and spec.origin:
            files.append((name, Path(spec.origin)))
    return files


def _json_default(v: Any) -> Any:
    if isinstance(v, np.generic):
        return v.item()
    raise TypeError(f"not JSON: {type(v).__name__}")
