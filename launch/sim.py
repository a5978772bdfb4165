"""The deterministic in-process simulator.

Runs the very code of the distributed fleet (Controller, NeighbourTable, LinkModel,
DelayLine, exact dynamics, Recorder) without Zenoh and without wall clocks: events are
control ticks (each agent at its own rate and phase) and record instants, integer
nanoseconds of simulated time; between events the dynamics are integrated exactly with
each robot's held input. Message model, as in the fleet: at each tick an agent publishes
its position stamped with the tick time; each directed link delays it (base delay, jitter,
loss, fifo); at its own tick an agent uses the newest released message of each neighbour.
At one instant, publishing happens before delivery, so a zero-delay link is instantaneous.

Unlike the world process, commands take effect at the exact tick instant (the world
process quantizes them to its own step, 1/world.rate_hz).
"""

from __future__ import annotations

import heapq
import time
from collections.abc import Callable
from dataclasses import dataclass, field

from delayfleet import channels
from delayfleet.agent.controller import Controller, diag_message, phase_offset_ns
from delayfleet.agent.neighbours import NeighbourTable
from delayfleet.netem.links import DelayLine, LinkTally, build_links
from delayfleet.scenario import Scenario
from delayfleet.world.dynamics import step
from delayfleet.world.recorder import Recorder
from delayfleet.world.truth import EnergyPeak, divergence, initial_state, truth_message

__all__ = ["SimResult", "simulate"]


@dataclass
class SimResult:
    """What a simulation did.

    Attributes
    ----------
    end_s: simulated time reached [s].
    diverged: why the run was stopped early, or None.
    ticks: control ticks over all robots.
    wall_s: wall-clock time of the simulation [s].
    """

    end_s: float
    diverged: str | None
    ticks: int
    wall_s: float
    link_stats: list[dict[str, object]] = field(default_factory=list)

    @property
    def realtime_factor(self) -> float:
        """Simulated seconds per wall-clock second."""
        return self.end_s / self.wall_s if self.wall_s > 0 else float("inf")


def simulate(
    scenario: Scenario,
    recorder: Recorder | None = None,
    progress: Callable[[float], None] | None = None,
    t0_ns: int | None = None,
) -> SimResult:
    """Simulate a scenario; write the log to ``recorder`` if given.

    Parameters
    ----------
    scenario: a validated scenario.
    recorder: where to write the MCAP log (None: run without recording).
    progress: called with the simulated time [s] about every 0.2 s of wall time.
    t0_ns: the log's t0 (host clock, ns); default: now. Metrics do not depend on it.
    """
    wall0 = time.perf_counter()
    t0 = time.time_ns() if t0_ns is None else t0_ns
    sc = scenario
    n = sc.robots
    z, x, u, extra = initial_state(sc)
    a = sc.robot.damping
    links = build_links(sc)
    lines: dict[tuple[int, int], DelayLine[tuple[int, float, float]]] = {
        k: DelayLine() for k in links
    }
    tally = LinkTally(links)
    out_links = {i: [k for k in links if k[0] == i] for i in range(n)}
    in_links = {i: [k for k in links if k[1] == i] for i in range(n)}
    controllers = [Controller.for_scenario(sc) for _ in range(n)]
    timeout_ns = round(sc.control.neighbour_timeout_s * 1e9)
    tables = [NeighbourTable(sc.formation.neighbours(i), timeout_ns) for i in range(n)]
    period = sc.control.period_ns
    record_period = round(1e9 / sc.world.record_hz)
    end_ns = round(sc.run.duration_s * 1e9)
    ticks_heap = [(phase_offset_ns(sc, i), i, 0) for i in range(n)]
    heapq.heapify(ticks_heap)
    next_record = 0
    peak = EnergyPeak(x)
    t = 0
    ticks = 0
    diverged: str | None = None
    last_progress = wall0

    def log(topic: str, msg: dict[str, object], at_ns: int) -> None:
        if recorder is not None:
            recorder.write(topic, msg, t0 + at_ns, t0 + at_ns)

    if recorder is not None:
        recorder.write_run_info(sc, "sim", t0)
    log(
        channels.EVENTS,
        {"t": 0.0, "kind": "start", "robot": None, "detail": f"sim of {sc.run.name}, {n} robots"},
        0,
    )

    while True:
        t_next = min(ticks_heap[0][0], next_record)
        if t_next > end_ns:
            t_next = end_ns
        if t_next > t:
            z, x = step(z, x, u, a + extra, (t_next - t) * 1e-9)
            t = t_next
            peak.update(x)
            why = divergence(z, x, sc.run.stop_radius_m)
            if why is not None:
                diverged = why
                log(channels.TRUTH, truth_message(t * 1e-9, z, x, peak.take(x)), t)
                log(
                    channels.EVENTS,
                    {"t": t * 1e-9, "kind": "diverged", "robot": None, "detail": why},
                    t,
                )
                break
        if t >= next_record:
            log(channels.TRUTH, truth_message(t * 1e-9, z, x, peak.take(x)), t)
            next_record += record_period
        if t >= end_ns:
            break
        due: list[tuple[int, int]] = []
        while ticks_heap and ticks_heap[0][0] == t:
            _, i, k = heapq.heappop(ticks_heap)
            due.append((i, k))
        for i, _k in due:  # publish first: a zero-delay link delivers at this very instant
            for key in out_links[i]:
                fate = links[key].schedule(t)
                tally.on_sent(key, fate.lost)
                if fate.release_ns is not None:
                    lines[key].push(fate.release_ns, (t, float(z[i, 0]), float(z[i, 1])))
        for i, k in due:
            table = tables[i]
            for key in in_links[i]:
                for release, (stamp, zx, zy) in lines[key].pop_due(t):
                    tally.on_delivered(key, (release - stamp) * 1e-6)
                    table.offer(key[0], stamp, zx, zy)
            view = table.view(t)
            out = controllers[i].step(z[i], x[i], view.z, view.d)
            u[i] = out.u
            extra[i] = out.damping
            if recorder is not None:
                msg = diag_message(i, k, t * 1e-9, out)
                msg["neighbour_age_ms"] = {str(j): age for j, age in view.age_ms.items()}
                msg["stale_neighbours"] = view.stale
                log(channels.diag_topic(i), msg, t)
            ticks += 1
            heapq.heappush(ticks_heap, (phase_offset_ns(sc, i) + (k + 1) * period, i, k + 1))
        if progress is not None:
            now = time.perf_counter()
            if now - last_progress > 0.2:
                progress(t * 1e-9)
                last_progress = now

    stats = tally.summary()
    log(channels.LINK_STATS, {"t": t * 1e-9, "links": stats}, t)
    log(
        channels.EVENTS,
        {"t": t * 1e-9, "kind": "stop", "robot": None, "detail": diverged or "end of run"},
        t,
    )
    if progress is not None:
        progress(t * 1e-9)
    return SimResult(t * 1e-9, diverged, ticks, time.perf_counter() - wall0, stats)
