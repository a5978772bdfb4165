"""``delayfleet bench sim``: how fast the simulator and the passivity filters are, here;
``delayfleet bench analyze``: what the analysis of a large log costs.

Two measurements of ``bench sim``, each taken in one run on this machine (a timing figure is a ratio or a
distribution from one run, never an absolute promise: the machine may be shared):

- simulator speed: simulated seconds per wall-clock second for one scenario (default: the
  bundled hexagon) under every passivity mode, with PIQP and with the closed forms for
  qp1/qp2. A run that diverges stops early; its speed is reported and marked as such.
- filter solve time: the same random problem set, drawn like the controller's own
  inputs, solved by every filter in turn (problem by problem, so machine noise hits every
  filter alike): p50 / p90 / p99 / max in microseconds of the filter's own
  ``solve_time_ns`` (what the diagnostics log), and the PIQP / closed-form ratio.

``bench analyze`` simulates a ring of robots (the scenario of ``bench fleet``) into a log
in a temporary folder (or takes a log), then runs ``delayfleet analyze LOG --json`` in a
child process and reports its wall time, CPU time and peak resident memory.
"""

from __future__ import annotations

import json
import math
import os
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from delayfleet.agent.filters import passivity_qp, solve_passivity
from delayfleet.agent.qp import PiqpSolver
from delayfleet.launch.sim import simulate
from delayfleet.scenario import Scenario, load_scenario
from delayfleet.scenario.model import Passivity, SolverName
from delayfleet.world.recorder import Recorder

__all__ = [
    "SIM_VARIANTS",
    "SOLVERS",
    "AnalyzeCost",
    "BenchReport",
    "FilterProblem",
    "SimSpeed",
    "SolveTimes",
    "analyze_cost",
    "bench_analyze",
    "bench_filters",
    "bench_sim",
    "bench_sim_speed",
    "build_ring_log",
    "format_analyze_cost",
    "format_bench",
    "random_problems",
]

Mode = Passivity
Solver = SolverName

# (passivity, solver) pairs whose simulator speed is measured
SIM_VARIANTS: tuple[tuple[Mode, Solver], ...] = (
    ("none", "closed_form"),
    ("qp1", "piqp"),
    ("qp1", "closed_form"),
    ("qp2", "piqp"),
    ("qp2", "closed_form"),
    ("dtcbf", "closed_form"),
    ("speed_clip", "closed_form"),
)
# filters whose solve time is measured: (label, mode, uses PIQP)
SOLVERS: tuple[tuple[str, Mode, bool], ...] = (
    ("qp1 piqp", "qp1", True),
    ("qp1 closed form", "qp1", False),
    ("qp2 piqp", "qp2", True),
    ("qp2 closed form", "qp2", False),
    ("dtcbf closed form", "dtcbf", False),
)


@dataclass(frozen=True)
class SimSpeed:
    """Speed of one simulator run configuration.

    Attributes
    ----------
    passivity, solver: what ran.
    simulated_s: simulated time reached [s] (less than the duration if it diverged).
    wall_s: wall-clock time of each repeat [s].
    ticks: control ticks over all robots (one repeat).
    diverged: why the run stopped early, or None.
    """

    passivity: str
    solver: str
    simulated_s: float
    wall_s: tuple[float, ...]
    ticks: int
    diverged: str | None

    @property
    def realtime_factor(self) -> float:
        """Simulated seconds per wall-clock second (median over repeats)."""
        wall = statistics.median(self.wall_s)
        return self.simulated_s / wall if wall > 0 else math.inf

    @property
    def tick_us(self) -> float:
        """Wall time per control tick [us] (median over repeats)."""
        return statistics.median(self.wall_s) / self.ticks * 1e6 if self.ticks else math.nan


@dataclass(frozen=True)
class SolveTimes:
    """Solve-time distribution of one filter over the problem set.

    Attributes
    ----------
    label: filter and backend.
    us: (P,) solve time of every problem [us].
    statuses: how often each filter status occurred.
    """

    label: str
    us: np.ndarray[Any, np.dtype[np.float64]]
    statuses: dict[str, int] = field(default_factory=dict)

    def percentile(self, q: float) -> float:
        return float(np.percentile(self.us, q))

    @property
    def p50(self) -> float:
        return self.percentile(50)

    @property
    def p90(self) -> float:
        return self.percentile(90)

    @property
    def p99(self) -> float:
        return self.percentile(99)

    @property
    def max(self) -> float:
        return float(self.us.max())


@dataclass(frozen=True)
class FilterProblem:
    """One filter input, as a controller would see it.

    Attributes
    ----------
    u_hat: (2,) nominal input [m/s^2]. x: (2,) velocity [m/s]. h: budget [J/kg].
    """

    u_hat: np.ndarray[Any, np.dtype[np.float64]]
    x: np.ndarray[Any, np.dtype[np.float64]]
    h: float


@dataclass(frozen=True)
class SweepThroughput:
    """Runs of one variant on K local worker processes, as ``delayfleet sweep`` runs them
    (its executor, :func:`~delayfleet.launch.sweep.run_local`: spawned interpreters, their
    start-up included).

    Attributes
    ----------
    workers: K, the processes asked for; processes: how many distinct ones ran a run.
    runs: runs (seeds 0 .. runs - 1); simulated_s: their simulated time, all together [s].
    wall_s: from the first submission to the last row [s].
    """

    workers: int
    processes: int
    runs: int
    simulated_s: float
    wall_s: float

    @property
    def throughput(self) -> float:
        """Simulated seconds per wall second, over all workers."""
        return self.simulated_s / self.wall_s if self.wall_s > 0 else math.inf


THROUGHPUT_VARIANT: tuple[Mode, Solver] = ("dtcbf", "closed_form")


def bench_sweep_throughput(
    scenario: str | None,
    overrides: Sequence[str],
    runs: int,
    workers: Sequence[int],
    variant: tuple[Mode, Solver] = THROUGHPUT_VARIANT,
) -> list[SweepThroughput]:
    """The sweep's throughput with each worker count: ``runs`` runs of the scenario (its
    seeds 0 .. runs - 1) under ``variant`` (passivity, solver)."""
    from delayfleet.launch.sweep import plan_sweep, run_local

    mode, solver = variant
    sets = [*overrides, f"control.passivity={mode}", f"control.solver={solver}"]
    plan = plan_sweep(scenario, [], runs, sets)
    out = []
    for k in workers:
        wall = time.perf_counter()
        rows = list(run_local(plan.tasks, k))
        wall = time.perf_counter() - wall
        failed = [r["error"] for r in rows if r["status"] != "ok"]
        if failed:
            raise RuntimeError(f"a benchmark run failed: {failed[0]}")
        simulated = sum(float(r["end_s"]) for r in rows)
        pids = {r["worker_pid"] for r in rows}
        out.append(SweepThroughput(k, len(pids), len(rows), simulated, wall))
    return out


@dataclass(frozen=True)
class BenchReport:
    """Everything ``bench sim`` measured."""

    scenario: str
    repeat: int
    speeds: list[SimSpeed]
    solve_times: list[SolveTimes]
    problems: int
    sweep: list[SweepThroughput] = field(default_factory=list)
    calibration_s: tuple[tuple[float, float], ...] = ()  # machine_speed_s(), before, after

    def single_run(self, variant: tuple[str, str] = THROUGHPUT_VARIANT) -> float | None:
        """The one-run speed of ``variant`` in this process (simulated s per wall s)."""
        return next(
            (s.realtime_factor for s in self.speeds if (s.passivity, s.solver) == variant), None
        )

    def ratio(self, mode: str, q: float = 50) -> float:
        """PIQP / closed form solve-time ratio of qp1 or qp2 at percentile ``q``."""
        by = {s.label: s for s in self.solve_times}
        return by[f"{mode} piqp"].percentile(q) / by[f"{mode} closed form"].percentile(q)

    def to_dict(self) -> dict[str, Any]:
        return {
            "scenario": self.scenario,
            "repeat": self.repeat,
            "sim": [
                {
                    "passivity": s.passivity,
                    "solver": s.solver,
                    "simulated_s": s.simulated_s,
                    "wall_s": list(s.wall_s),
                    "realtime_factor": s.realtime_factor,
                    "tick_us": s.tick_us,
                    "ticks": s.ticks,
                    "diverged": s.diverged,
                }
                for s in self.speeds
            ],
            "problems": self.problems,
            "calibration_s": [{"cpu": c, "wall": w} for c, w in self.calibration_s],
            "sweep": {
                "passivity": THROUGHPUT_VARIANT[0],
                "solver": THROUGHPUT_VARIANT[1],
                "single_run_realtime_factor": self.single_run(),
                "by_workers": [{**asdict(t), "throughput": t.throughput} for t in self.sweep],
            },
            "solve_time_us": {
                s.label: {
                    "p50": s.p50,
                    "p90": s.p90,
                    "p99": s.p99,
                    "max": s.max,
                    "statuses": s.statuses,
                }
                for s in self.solve_times
            },
            "piqp_over_closed_form_p50": {m: self.ratio(m) for m in ("qp1", "qp2")},
            "piqp_over_closed_form_p99": {m: self.ratio(m, 99) for m in ("qp1", "qp2")},
        }


def bench_sim_speed(
    scenario: Scenario,
    variants: Sequence[tuple[Mode, Solver]] = SIM_VARIANTS,
    repeat: int = 1,
) -> list[SimSpeed]:
    """Simulate ``scenario`` (no recorder: the engine alone) once per variant and repeat."""
    if repeat < 1:
        raise ValueError(f"repeat must be >= 1, got {repeat}")
    out: list[SimSpeed] = []
    for mode, solver in variants:
        sc = _with_control(scenario, mode, solver)
        walls: list[float] = []
        result = None
        for _ in range(repeat):
            result = simulate(sc)
            walls.append(result.wall_s)
        assert result is not None
        out.append(
            SimSpeed(mode, solver, result.end_s, tuple(walls), result.ticks, result.diverged)
        )
    return out


def _with_control(scenario: Scenario, mode: Mode, solver: Solver) -> Scenario:
    control = replace(scenario.control, passivity=mode, solver=solver)
    return replace(scenario, control=control)


def random_problems(scenario: Scenario, n: int, seed: int = 0) -> list[FilterProblem]:
    """``n`` filter inputs drawn like the controller's: robots that started at rest.

    |x| uniform in [0, 1.25 v0] with v0 = sqrt(2 h0) (so some robots are beyond the energy
    bound: h < 0), h = h0 - |x|^2 / 2 (the energy identity with H(t0) = 0), u_hat of
    random direction and log-uniform magnitude in [0.01, 10] m/s^2. Some of them make
    qp1/qp2 active (the report counts the statuses).
    """
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0xBE7C]))
    h0 = scenario.control.h0
    v0 = math.sqrt(2.0 * h0) if h0 > 0 else 0.2
    problems: list[FilterProblem] = []
    for _ in range(n):
        speed = 1.25 * v0 * float(rng.random())
        ax, au = rng.uniform(0.0, 2.0 * math.pi, 2)
        mag = 10.0 ** float(rng.uniform(-2.0, 1.0))
        x = speed * np.array([math.cos(ax), math.sin(ax)])
        u_hat = mag * np.array([math.cos(au), math.sin(au)])
        problems.append(FilterProblem(u_hat, x, h0 - 0.5 * speed * speed))
    return problems


def bench_filters(
    scenario: Scenario,
    problems: Sequence[FilterProblem],
    solvers: Sequence[tuple[str, Mode, bool]] = SOLVERS,
) -> list[SolveTimes]:
    """Solve every problem with every filter, problem by problem; solve times in us.

    Besides the filters' own times (QP build, validation, PIQP, fallback), the bare PIQP
    call (``QpSolution.solve_time_ns``: setup + solve) is reported as ``qpN piqp call``.
    """
    c = scenario.control
    piqp = PiqpSolver()
    energy_max = c.h0  # H(t0) = 0: started at rest
    labels = [label for label, _, _ in solvers] + ["qp1 piqp call", "qp2 piqp call"]
    times = {label: np.empty(len(problems)) for label in labels}
    statuses: dict[str, dict[str, int]] = {label: {} for label in labels}
    a = scenario.robot.damping
    for k, p in enumerate(problems):
        for label, with_sigma in (("qp1 piqp call", False), ("qp2 piqp call", True)):
            sol = piqp.solve(passivity_qp(p.u_hat, p.x, a, c.alpha, p.h, c.kappa, with_sigma))
            times[label][k] = sol.solve_time_ns * 1e-3
            statuses[label][sol.status] = statuses[label].get(sol.status, 0) + 1
        for label, mode, uses_piqp in solvers:
            out = solve_passivity(
                mode,
                p.u_hat,
                p.x,
                p.h,
                damping=a,
                alpha=c.alpha,
                kappa=c.kappa,
                period_s=c.period_ns * 1e-9,
                energy_max=energy_max,
                speed_limit=c.speed_limit,
                solver=piqp if uses_piqp else None,
            )
            times[label][k] = out.solve_time_ns * 1e-3
            statuses[label][out.status] = statuses[label].get(out.status, 0) + 1
    return [SolveTimes(label, times[label], statuses[label]) for label in labels]


def bench_sim(
    scenario: str | None = None,
    overrides: Sequence[str] = (),
    *,
    repeat: int = 1,
    problems: int = 2000,
    seed: int = 0,
    sweep_runs: int = 0,
    workers: Sequence[int] = (),
) -> BenchReport:
    """Run both measurements of ``delayfleet bench sim``.

    Parameters
    ----------
    scenario: a TOML file or bundled name (default: hexagon); ``overrides`` as ``--set``.
    repeat: simulator runs per variant (the median wall time is reported).
    problems: size of the random filter problem set.
    seed: seed of the problem set.
    sweep_runs: runs of the sweep throughput, with each count of ``workers`` (0: none).
    """
    if problems < 1:
        raise ValueError(f"problems must be >= 1, got {problems}")
    sc = load_scenario(scenario, list(overrides))
    before = machine_speed_s()
    speeds = bench_sim_speed(sc, repeat=repeat)
    solve_times = bench_filters(sc, random_problems(sc, problems, seed))
    sweep = bench_sweep_throughput(scenario, overrides, sweep_runs, workers) if sweep_runs else []
    calibration = (before, machine_speed_s())
    return BenchReport(sc.source, repeat, speeds, solve_times, problems, sweep, calibration)


def machine_speed_s() -> tuple[float, float]:
    """(CPU, wall) seconds of 3 million integer multiply-adds in the interpreter: how fast
    this machine runs Python now. CPU time shows a slow core (a throttled or oversubscribed
    host: 0.19 to 0.25 s on the 2-core machine the README's figures come from, when it was
    quiet); wall time beyond it, the share of a core other work takes (every figure of
    the benchmark is wall time)."""
    t, w = time.process_time(), time.perf_counter()
    acc = 0
    for i in range(3_000_000):
        acc += i * i
    return time.process_time() - t, time.perf_counter() - w


def format_bench(report: BenchReport) -> str:
    """The report as plain-text tables."""
    lines = []
    if report.calibration_s:
        shown = " and ".join(f"{c:.2f} s of CPU in {w:.2f} s" for c, w in report.calibration_s)
        lines += [
            f"machine speed: a pure-Python loop took {shown}, before and after (0.19 to 0.25 "
            "s of CPU where the README's figures were measured, when quiet; more CPU: a "
            "slower core; more wall than CPU: other work shares it; either way a slower "
            "machine, not slower code)",
            "",
        ]
    lines += [
        f"simulator speed: {report.scenario}, no recorder, median of {report.repeat} run(s)",
        f"  {'passivity':<11} {'solver':<12} {'simulated':>10} {'wall':>8} {'sim s / wall s':>15} "
        f"{'us / tick':>10}  outcome",
    ]
    for s in report.speeds:
        outcome = f"diverged: {s.diverged}" if s.diverged else "completed"
        lines.append(
            f"  {s.passivity:<11} {s.solver:<12} {s.simulated_s:>9.2f}s "
            f"{statistics.median(s.wall_s):>7.2f}s {s.realtime_factor:>15.1f} {s.tick_us:>10.1f}  "
            f"{outcome}"
        )
    lines.append("")
    lines.append(
        f"filter solve time [us], {report.problems} random problems, each solved by every "
        "filter in turn (the diagnostics' solve_time_us)"
    )
    lines.append(f"  {'filter':<18} {'p50':>7} {'p90':>7} {'p99':>7} {'max':>8}  statuses")
    for t in report.solve_times:
        st = ", ".join(f"{k} {v}" for k, v in sorted(t.statuses.items()))
        lines.append(
            f"  {t.label:<18} {t.p50:>7.2f} {t.p90:>7.2f} {t.p99:>7.2f} {t.max:>8.1f}  {st}"
        )
    lines.append("")
    for m in ("qp1", "qp2"):
        lines.append(
            f"  {m}: PIQP / closed form = {report.ratio(m):.1f}x at p50, "
            f"{report.ratio(m, 99):.1f}x at p99"
        )
    if report.sweep:
        lines += ["", *_format_sweep(report)]
    return "\n".join(lines)


def _format_sweep(report: BenchReport) -> list[str]:
    mode, solver = THROUGHPUT_VARIANT
    one = report.single_run()
    t0 = report.sweep[0]
    lines = [
        f"sweep throughput: {mode} {solver.replace('_', ' ')}, {t0.runs} runs (seeds 0-"
        f"{t0.runs - 1}) on local worker processes as `delayfleet sweep` runs them (spawn: "
        "start-up included); one run in this process: "
        + ("-" if one is None else f"{one:.1f} sim s / wall s"),
        f"  {'workers':>7} {'processes':>9} {'wall':>8} {'sim s / wall s':>15} "
        f"{'per worker':>10} {'/ one run':>9}",
    ]
    for t in report.sweep:
        ratio = "-" if one is None else f"{t.throughput / one:.2f}"
        lines.append(
            f"  {t.workers:>7} {t.processes:>9} {t.wall_s:>7.2f}s {t.throughput:>15.1f} "
            f"{t.throughput / t.workers:>10.1f} {ratio:>9}"
        )
    return lines


# --------------------------------------------------------------------------- bench analyze


@dataclass(frozen=True)
class AnalyzeCost:
    """What ``delayfleet analyze LOG --json`` cost, run once in a child process.

    Attributes
    ----------
    log: the log analysed; log_bytes: its size [bytes].
    robots, duration_s: the report's ``run.robots`` and ``run.duration_s`` [s].
    ticks: control ticks of all robots (diagnostics records: ``qp.solves``).
    link_messages: messages through the emulated network (``netem.messages``; None
        without link events).
    build_wall_s: wall time of the simulation that wrote the log [s], None when given.
    wall_s: wall time of the child, from its start to its exit [s] (interpreter start and
        imports included: what a user waits for).
    cpu_s: the child's CPU time, user + system [s] (less sensitive to a shared machine).
    peak_rss_mb: the child's peak resident memory (``ru_maxrss``) [MiB].
    """

    log: str
    log_bytes: int
    robots: int
    duration_s: float
    ticks: int
    link_messages: int | None
    build_wall_s: float | None
    wall_s: float
    cpu_s: float
    peak_rss_mb: float

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def build_ring_log(robots: int, duration_s: float, path: Path) -> float:
    """Simulate ``ring_scenario(robots, duration_s)`` of ``bench fleet`` into the MCAP log
    ``path`` (the recorder's defaults, as ``delayfleet run`` writes); returns the wall time
    [s]. The simulator runs the fleet's own world node, so the log has a fleet's channels at
    a fleet's rates (truth at ``world.record_hz``, every command, diagnostics record and
    relay batch), without the ticks a loaded machine misses."""
    from delayfleet.launch.bench_fleet import ring_scenario

    t0 = time.perf_counter()
    with Recorder(path) as rec:
        simulate(ring_scenario(robots, duration_s), rec)
    return time.perf_counter() - t0


def analyze_cost(log: Path, build_wall_s: float | None = None) -> AnalyzeCost:
    """Run ``delayfleet analyze LOG --json`` in a child process; its figures.

    Raises
    ------
    RuntimeError: the analysis failed (its stderr is in the message).
    """
    cmd = [sys.executable, "-m", "delayfleet.launch", "analyze", str(log), "--json"]
    with tempfile.TemporaryFile() as out, tempfile.TemporaryFile() as err:
        t0 = time.perf_counter()
        child = subprocess.Popen(cmd, stdout=out, stderr=err, stdin=subprocess.DEVNULL)
        _, status, usage = os.wait4(child.pid, 0)  # the child's own rusage, not the sum
        wall_s = time.perf_counter() - t0
        child.returncode = os.waitstatus_to_exitcode(status)
        if child.returncode != 0:
            err.seek(0)
            raise RuntimeError(f"{' '.join(cmd)} failed: {err.read().decode(errors='replace')}")
        out.seek(0)
        report = json.loads(out.read())
    return AnalyzeCost(
        log=str(log),
        log_bytes=log.stat().st_size,
        robots=int(report["run"]["robots"]),
        duration_s=float(report["run"]["duration_s"]),
        ticks=int(report["qp"]["solves"]),
        link_messages=None if report["netem"] is None else int(report["netem"]["messages"]),
        build_wall_s=build_wall_s,
        wall_s=wall_s,
        cpu_s=usage.ru_utime + usage.ru_stime,
        peak_rss_mb=usage.ru_maxrss / 1024,  # KiB on Linux
    )


def bench_analyze(
    robots: int = 6, duration_s: float = 60.0, log: Path | None = None, keep: Path | None = None
) -> AnalyzeCost:
    """The cost of analysing ``log``, or of a ring log of ``robots`` over ``duration_s`` [s]
    simulated first into a temporary folder (``keep``: into this path instead, kept)."""
    if log is not None:
        return analyze_cost(log)
    if robots < 2 or duration_s <= 0:
        raise ValueError(f"need >= 2 robots and a positive duration, got {robots}, {duration_s}")
    if keep is not None:
        return analyze_cost(keep, build_ring_log(robots, duration_s, keep))
    with tempfile.TemporaryDirectory(prefix="delayfleet-bench-") as tmp:
        path = Path(tmp) / f"ring{robots}-{duration_s:g}s.mcap"
        return analyze_cost(path, build_ring_log(robots, duration_s, path))


def format_analyze_cost(c: AnalyzeCost) -> str:
    """One line per figure."""
    built = "" if c.build_wall_s is None else f" (simulated in {c.build_wall_s:.1f} s)"
    return "\n".join(
        [
            f"log: {c.log}, {c.log_bytes / 1e6:.1f} MB, {c.robots} robots, "
            f"{c.duration_s:.1f} s{built}: {c.ticks} ticks, {c.link_messages} link messages",
            f"delayfleet analyze --json: {c.wall_s:.2f} s wall, {c.cpu_s:.2f} s CPU, "
            f"peak RSS {c.peak_rss_mb:.0f} MiB",
        ]
    )
