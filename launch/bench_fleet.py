"""``delayfleet bench fleet``: what real asynchrony costs on this machine, measured.

For growing fleets it runs a real fleet (one process per robot, a relay, a world) and
reports, from one run each: tick lateness p50/p99 and the share of ticks more than 5 ms
late, missed ticks, filter solve time, the relay's release error (released - scheduled)
p50/p99, the delivered delay minus the configured one p50/p99, CPU share, resident
memory and niceness per process kind (so a run shows that ``agent_nice`` reached the
agents). A zero-delay run of the bundled hexagon gives the latency
floor from an agent's publish to the delivery at its neighbour (two Zenoh hops and the
relay). Figures are distributions from one run: this machine is shared and noisy.
"""

from __future__ import annotations

import os
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from delayfleet.analysis.reader import LogData, read_log
from delayfleet.analysis.report import relay_error_ms
from delayfleet.keys import new_run_id
from delayfleet.launch.fleet import FleetOptions, run_fleet, run_processes
from delayfleet.scenario import Scenario, load_scenario, parse_scenario

__all__ = ["bench_fleet", "format_summary", "ring_scenario", "summarize"]

_TICK = os.sysconf("SC_CLK_TCK")
_PAGE = os.sysconf("SC_PAGE_SIZE")


def ring_scenario(
    n: int,
    duration_s: float,
    neighbours: int = 3,
    passivity: str = "qp2",
    rate_hz: float = 50.0,
) -> Scenario:
    """N robots on a circle (0.3 m apart), each linked to its ``neighbours`` nearest on each
    side (2 x neighbours links per robot), delays U[0, 100] ms per link, starting within
    0.1 m of their places (a timing benchmark: moderate inputs, no blow-up from far-off
    random starts), ticking at ``rate_hz``."""
    radius = 0.3 * n / (2 * np.pi)
    pts = [
        [
            round(radius * float(np.cos(2 * np.pi * k / n)), 6),
            round(radius * float(np.sin(2 * np.pi * k / n)), 6),
        ]
        for k in range(n)
    ]
    hops = max(1, min(neighbours, (n - 1) // 2))  # 2 robots: their one edge
    edges = sorted(
        {(min(i, (i + h) % n), max(i, (i + h) % n)) for i in range(n) for h in range(1, hops + 1)}
    )
    rng = np.random.default_rng(0)
    starts = [
        [p[0] + float(rng.uniform(-0.1, 0.1)), p[1] + float(rng.uniform(-0.1, 0.1))] for p in pts
    ]
    return parse_scenario(
        {
            "run": {"name": f"ring{n}", "duration_s": duration_s, "seed": 0},
            "formation": {"gain": 1.0, "points": pts, "edges": [list(e) for e in edges]},
            "start": {"positions": starts},
            "control": {"passivity": passivity, "rate_hz": rate_hz},
            "netem": {"default": {"delay_ms": {"uniform": [0.0, 100.0]}}},
        },
        f"<ring of {n}>",
    )


@dataclass
class _ProcSample:
    role: str
    first_cpu_s: float
    first_t: float
    last_cpu_s: float
    last_t: float
    rss_max_mb: float
    nice: int  # the process's niceness as sampled (agents: the launcher's + agent_nice)


def _cpu_times() -> tuple[int, int]:
    """(steal, total) jiffies of the whole machine (/proc/stat): the share a hypervisor
    took from this VM during a run is part of what a run measured."""
    try:
        with open("/proc/stat") as f:
            fields = [int(v) for v in f.readline().split()[1:]]
    except (OSError, ValueError):
        return 0, 0
    steal = fields[7] if len(fields) > 7 else 0
    return steal, sum(fields[:8])


def _role(cmd: list[str]) -> str:
    for name in ("agent", "world", "netem"):
        if name in cmd:
            return name
    return "other"


@dataclass
class _CpuSampler:
    run_id: str
    period_s: float = 0.5
    seen: dict[int, _ProcSample] = field(default_factory=dict)
    _stop: threading.Event = field(default_factory=threading.Event)

    def sample(self) -> None:
        now = time.monotonic()
        for pid, cmd in run_processes(self.run_id).items():
            try:
                with open(f"/proc/{pid}/stat") as f:
                    fields = f.read().rsplit(")", 1)[1].split()
                cpu = (int(fields[11]) + int(fields[12])) / _TICK
                rss = int(fields[21]) * _PAGE / 2**20
                nice = int(fields[16])  # field 19 of /proc/<pid>/stat
            except (OSError, IndexError, ValueError):
                continue
            s = self.seen.get(pid)
            if s is None:
                self.seen[pid] = _ProcSample(_role(cmd), cpu, now, cpu, now, rss, nice)
            else:
                s.last_cpu_s, s.last_t, s.rss_max_mb = cpu, now, max(s.rss_max_mb, rss)
                s.nice = nice

    def run(self) -> None:
        while not self._stop.wait(self.period_s):
            self.sample()

    def per_role(self) -> dict[str, dict[str, float]]:
        out: dict[str, dict[str, float]] = {}
        for role in sorted({s.role for s in self.seen.values()}):
            ss = [s for s in self.seen.values() if s.role == role and s.last_t - s.first_t > 1.0]
            if not ss:
                continue
            shares = [100 * (s.last_cpu_s - s.first_cpu_s) / (s.last_t - s.first_t) for s in ss]
            out[role] = {
                "processes": len(ss),
                "cpu_pct_mean": float(np.mean(shares)),
                "cpu_pct_total": float(np.sum(shares)),
                "rss_mb_mean": float(np.mean([s.rss_max_mb for s in ss])),
                "nice_min": min(s.nice for s in ss),
                "nice_max": max(s.nice for s in ss),
            }
        return out


def _own_rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * _PAGE / 2**20


def _pcts(values: np.ndarray) -> dict[str, float | None]:
    v = values[np.isfinite(values)]
    if v.size == 0:
        return {"p50": None, "p99": None}
    return {"p50": float(np.percentile(v, 50)), "p99": float(np.percentile(v, 99))}


def _every_robot(log: LogData, name: str) -> np.ndarray:
    """One diagnostics column (K,) of every robot, concatenated (empty without diagnostics)."""
    return (
        np.concatenate([getattr(d, name) for d in log.diag.values()]) if log.diag else np.zeros(0)
    )


def measure(sc: Scenario, workdir: Path, agent_nice: int = 0, live: bool = False) -> dict[str, Any]:
    """Run one fleet and return its timing figures (``live``: with the live view served
    by this launcher on a free port, as ``delayfleet run --live`` does)."""
    run_id = new_run_id()
    sampler = _CpuSampler(run_id)
    thread = threading.Thread(target=sampler.run, daemon=True)
    thread.start()
    out = workdir / f"{sc.run.name}-{run_id}.mcap"
    cpu0, wall0 = os.times(), time.monotonic()
    steal0 = _cpu_times()
    servers: list[Any] = []  # the live server, when there is one: it says what it served
    try:
        res = run_fleet(
            sc,
            FleetOptions(
                out=out,
                run_id=run_id,
                ready_timeout_s=120.0,
                agent_nice=agent_nice,
                live_port=0 if live else None,
                on_live=servers.append,
            ),
        )
    finally:
        sampler._stop.set()
        thread.join()
    cpu1, wall1 = os.times(), time.monotonic()
    steal1 = _cpu_times()
    total = steal1[1] - steal0[1]
    steal_pct = 100 * (steal1[0] - steal0[0]) / total if total > 0 else None
    # this process hosts the router (and the supervisor loop, and the sampler)
    launcher_pct = 100 * ((cpu1.user - cpu0.user) + (cpu1.system - cpu0.system)) / (wall1 - wall0)
    log = read_log(out)
    late, solve, solve_cpu, age = (
        _every_robot(log, name)
        for name in ("tick_late_ms", "solve_time_us", "solve_cpu_us", "odom_age_ms")
    )
    missed = sum(int(d.missed_ticks[-1]) for d in log.diag.values() if len(d))
    ticks = int(late.size)
    release_err = relay_error_ms(log, sc)
    base = {
        (int(lk["from"]), int(lk["to"])): float(lk["configured_mean_ms"])
        for lk in log.info.get("links", [])
    }
    excess = [
        dl.delay_ms - np.array([base[(int(s), dst)] for s in dl.src])
        for dst, dl in log.deliveries.items()
        if dl.src.size
    ]
    delivery_excess = np.concatenate(excess) if excess else np.zeros(0)
    delivered = (
        np.concatenate([dl.delay_ms for dl in log.deliveries.values()])
        if log.deliveries
        else np.zeros(0)
    )
    queued = sum(
        int(c.get("pending_at_stop", 0))
        for role, c in log.stats.items()
        if role.startswith("netem")
    )
    agents = [c for role, c in log.stats.items() if role.startswith("agent")]
    on_time = sum(int(c.get("inbox_on_time", 0)) for c in agents)
    late_in = sum(int(c.get("inbox_late", 0)) for c in agents)
    return {
        "robots": sc.robots,
        "rate_hz": sc.control.rate_hz,
        "links": len(sc.netem.links),
        "queued_at_end": queued,
        # of this machine's CPU time during the run, the share its hypervisor took
        "cpu_stolen_pct": steal_pct,
        # tick batches: states that reached their robot after the tick that should use them
        "inbox_late_pct": 100 * late_in / (on_time + late_in) if on_time + late_in else None,
        "failures": len(res.failures),
        "ticks": ticks,
        "tick_late_ms": _pcts(late),
        "late_over_5ms_pct": float(100 * np.mean(late > 5.0)) if ticks else None,
        "missed_ticks": missed,
        "missed_pct": 100 * missed / max(1, ticks + missed),
        "solve_time_us": _pcts(solve),
        # the agents' threads' CPU time in the filter: the wall time less any time off the CPU
        "solve_cpu_us": _pcts(solve_cpu),
        "odom_age_ms": _pcts(age),
        "relay_release_error_ms": _pcts(release_err),
        "delivery_minus_configured_ms": _pcts(delivery_excess),
        "delivery_ms": _pcts(delivered),
        "cpu": {
            **sampler.per_role(),
            "launcher": {
                "processes": 1,
                "cpu_pct_mean": launcher_pct,
                "cpu_pct_total": launcher_pct,
                "rss_mb_mean": _own_rss_mb(),
                "nice_min": os.getpriority(os.PRIO_PROCESS, 0),
                "nice_max": os.getpriority(os.PRIO_PROCESS, 0),
            },
        },
        "stop": res.stop_reason,
        "wall_s": res.wall_s,
        "live": live,
        # proof that the live view ran: messages its server sent (None without --live)
        "live_messages": int(servers[0].messages) if servers else None,
    }


def bench_fleet(
    sizes: list[int],
    duration_s: float,
    report: Any = print,
    agent_nice: int = 0,
    floor: bool = True,
    live: bool = False,
    *,
    repeat: int = 1,
    rate_hz: float = 50.0,
) -> list[dict[str, Any]]:
    """Measure the zero-delay floor on the hexagon, then ring fleets of the given sizes at
    ``rate_hz``; the whole sequence ``repeat`` times (round k of every fleet, then round
    k + 1: slow drifts of a shared machine hit every fleet alike). Each result carries
    its ``round``."""
    results: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory(prefix="delayfleet-bench-") as tmp:
        for k in range(repeat):
            if floor:
                floor_sc = load_scenario(
                    "hexagon",
                    [
                        f"run.duration_s={duration_s}",
                        f"control.rate_hz={rate_hz}",
                        "netem.default.delay_ms=0.0",
                        "netem.link=[]",
                    ],
                )
                base = measure(floor_sc, Path(tmp), agent_nice, live)
                base["name"], base["round"] = "hexagon, zero delay", k + 1
                report(base)
                results.append(base)
            for n in sizes:
                sc = ring_scenario(n, duration_s, rate_hz=rate_hz)
                r = measure(sc, Path(tmp), agent_nice, live)
                r["name"], r["round"] = f"ring of {n}", k + 1
                report(r)
                results.append(r)
    return results


# the figures summarized over repeated runs: (label, path into a result, unit)
SUMMARY_FIGURES: tuple[tuple[str, tuple[str, ...], str], ...] = (
    ("tick late p99", ("tick_late_ms", "p99"), "ms"),
    ("missed ticks", ("missed_pct",), "%"),
    ("relay error p99", ("relay_release_error_ms", "p99"), "ms"),
    ("delivered - configured p50", ("delivery_minus_configured_ms", "p50"), "ms"),
    ("delivered - configured p99", ("delivery_minus_configured_ms", "p99"), "ms"),
    ("filter p99", ("solve_time_us", "p99"), "us"),
    ("filter CPU p99", ("solve_cpu_us", "p99"), "us"),
    ("odometry age p99", ("odom_age_ms", "p99"), "ms"),
    ("inbox late", ("inbox_late_pct",), "%"),
    ("queued at end", ("queued_at_end",), ""),
    ("CPU stolen", ("cpu_stolen_pct",), "%"),
)


def _figure(r: dict[str, Any], path: tuple[str, ...]) -> float | None:
    v: Any = r
    for k in path:
        v = v.get(k) if isinstance(v, dict) else None
    return None if v is None else float(v)


def summarize(results: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per fleet (in first-seen order): runs, and per figure of :data:`SUMMARY_FIGURES` the
    median, min and max over its runs."""
    names: dict[str, list[dict[str, Any]]] = {}
    for r in results:
        names.setdefault(r["name"], []).append(r)
    out = []
    for name, runs in names.items():
        row: dict[str, Any] = {"name": name, "runs": len(runs)}
        for label, path, _unit in SUMMARY_FIGURES:
            vals = [v for v in (_figure(r, path) for r in runs) if v is not None]
            row[label] = (
                {"median": float(np.median(vals)), "min": min(vals), "max": max(vals)}
                if vals
                else None
            )
        out.append(row)
    return out


def format_summary(rows: list[dict[str, Any]]) -> str:
    """The summary as a Markdown table: median (min - max) per figure."""
    head = ["fleet", "runs", *(f"{lb} [{u}]" if u else lb for lb, _, u in SUMMARY_FIGURES)]
    lines = ["| " + " | ".join(head) + " |", "|" + " --- |" * len(head)]
    for row in rows:
        cells = [row["name"], str(row["runs"])]
        for label, _, _ in SUMMARY_FIGURES:
            v = row[label]
            cells.append(
                "-" if v is None else f"{v['median']:.2f} ({v['min']:.2f} - {v['max']:.2f})"
            )
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _f(v: Any, digits: int = 2) -> str:
    return "-" if v is None else f"{v:.{digits}f}"


def format_fleet_row(r: dict[str, Any]) -> str:
    """One result as a block of text lines."""
    cpu = r["cpu"]
    parts = [
        f"{r['name']} (round {r.get('round', 1)}): {r['robots']} robots at {_f(r.get('rate_hz'), 0)} Hz, {r['links']} links, {r['ticks']} ticks, {r['failures']} failed children; {r['stop']}; {r.get('queued_at_end', '-')} messages still queued at the relay at the end; CPU stolen by the hypervisor {_f(r.get('cpu_stolen_pct'), 1)} %",
        f"  tick lateness p50/p99 {_f(r['tick_late_ms']['p50'])}/{_f(r['tick_late_ms']['p99'])} ms, "
        f"ticks > 5 ms late {_f(r['late_over_5ms_pct'], 1)} %, missed {r['missed_ticks']} ({_f(r['missed_pct'], 2)} %)",
        f"  filter solve p50/p99 {_f(r['solve_time_us']['p50'], 0)}/{_f(r['solve_time_us']['p99'], 0)} us "
        f"(CPU p50/p99 {_f((r.get('solve_cpu_us') or {}).get('p50'), 0)}/{_f((r.get('solve_cpu_us') or {}).get('p99'), 0)} us); "
        f"odometry age at the tick p50/p99 {_f((r.get('odom_age_ms') or {}).get('p50'))}/{_f((r.get('odom_age_ms') or {}).get('p99'))} ms",
        f"  relay release error (released - due) p50/p99 {_f(r['relay_release_error_ms']['p50'])}/{_f(r['relay_release_error_ms']['p99'])} ms",
        f"  delivered delay - configured p50/p99 {_f(r['delivery_minus_configured_ms']['p50'])}/{_f(r['delivery_minus_configured_ms']['p99'])} ms; "
        f"tick batches: {_f(r.get('inbox_late_pct'), 3)} % of states came after the tick that should use them",
    ]
    if r.get("live_messages") is not None:
        parts.append(f"  live view: {r['live_messages']} messages served")
    for role, c in cpu.items():
        lo, hi = int(c["nice_min"]), int(c["nice_max"])
        nice = f"nice {lo}" if lo == hi else f"nice {lo}..{hi}"
        parts.append(
            f"  {role:8s} x{int(c['processes']):<3d} CPU {c['cpu_pct_mean']:5.1f} % of a core each ({c['cpu_pct_total']:5.1f} % total), RSS {c['rss_mb_mean']:5.1f} MB each, {nice}"
        )
    return "\n".join(parts)
