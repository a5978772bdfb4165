"""The world process: true dynamics on the wall clock, and the run's recorder.

Each step (1/world.rate_hz) it integrates exactly, over the interval that actually
elapsed, every robot's latest command (held input u plus continuous extra damping),
publishes one odometry message with every robot's state, and records. A robot whose
commands are older than world.command_timeout_s gets zero input and a fault event (and a
recovery event when commands return). If the loop falls behind, the longer interval is
integrated exactly and counted (``late_steps``). Everything the other roles send
(commands, diagnostics, link events, counters) is recorded as received, in the
simulator's format plus the run-only channels; the MCAP chunk is flushed every 0.5 s.
"""

from __future__ import annotations

import collections
import time
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from delayfleet import channels
from delayfleet.errors import WireError
from delayfleet.keys import Keys
from delayfleet.netem.links import LinkTally, build_links
from delayfleet.role import Role
from delayfleet.scenario import Scenario
from delayfleet.wire import CmdMsg, DiagMsg, LinkEventsMsg, OdomMsg, ProgressMsg, StatsMsg
from delayfleet.world.dynamics import step
from delayfleet.world.recorder import Recorder
from delayfleet.world.truth import EnergyPeak, divergence, initial_state, truth_message

__all__ = ["world_main"]

FLUSH_EVERY_S = 0.5
INBOX = 1 << 16  # capacity of each input FIFO (drained every world step)
SETTLE_S = 0.4  # after the end: wait this long for the last diagnostics and counters


def worst_edge_error(scenario: Scenario, z: np.ndarray) -> float:
    """max |(|z_i - z_j| - d_ij)| over formation edges [m]."""
    return max(abs(float(np.hypot(*(z[e.i] - z[e.j]))) - e.d) for e in scenario.formation.edges)


def world_main(
    scenario: Scenario, connect: str, run_id: str, out: Path, *, start_timeout_s: float = 60.0
) -> int:
    """Run the world until the end of the run (or a stop); returns the exit code."""
    sc = scenario
    n = sc.robots
    keys = Keys(run_id)
    inbox: collections.deque[tuple[str, int, Any]] = collections.deque()
    latest: dict[int, tuple[CmdMsg, int]] = {}

    with Role("world", keys, connect, n) as role, Recorder(out, flush_every_s=FLUSH_EVERY_S) as rec:
        counters = role.counters

        def receiver(kind: str, decode: Any) -> Any:
            def handle(sample: Any, now: int) -> None:
                try:
                    msg = decode(sample.payload.to_bytes(), n)
                    if kind in ("cmd", "diag") and msg.robot != keys.index(str(sample.key_expr), 1):
                        raise WireError("robot id disagrees with the key")
                except WireError:
                    counters.drop(keys.topic(str(sample.key_expr)))
                    return
                if kind == "cmd":
                    latest[msg.robot] = (msg, now)
                inbox.append((kind, now, msg))

            return handle

        # everything arrives in Zenoh FIFOs drained by the step loop (every 1/world.rate_hz):
        # no Python callback per sample, so no GIL hand-off per sample (FACTS.md); the
        # receive time is the drain time, at most one world step late
        inputs = [
            (
                role.session.declare_subscriber(key, zenoh.handlers.FifoChannel(INBOX)),
                receiver(kind, dec),
            )
            for key, kind, dec in (
                (keys.cmd_all, "cmd", CmdMsg.decode),
                (keys.diag_all, "diag", DiagMsg.decode),
                (keys.netem_events_all, "events", LinkEventsMsg.decode),
                (keys.stats_all, "stats", StatsMsg.decode),
            )
        ]

        def pump() -> None:
            now = time.time_ns()
            for sub, handle in inputs:
                while (sample := sub.try_recv()) is not None:
                    handle(sample, now)

        odom_pub = role.session.declare_publisher(keys.odom)  # before ready(): routed by t0
        role.ready()
        start = role.wait_start(start_timeout_s)
        if start is None:
            return 0 if role.stopping.is_set() else 3
        t0 = start.t0_ns
        rec.write_run_info(sc, "run", t0)

        def event(kind: str, robot: int | None, detail: str, at_ns: int) -> None:
            rec.write(
                channels.EVENTS,
                {"t": (at_ns - t0) * 1e-9, "kind": kind, "robot": robot, "detail": detail},
                at_ns,
            )

        links = build_links(sc)
        tally = LinkTally(links)
        z, x, u, extra = initial_state(sc)
        a = sc.robot.damping
        peak = EnergyPeak(x)
        period = round(1e9 / sc.world.rate_hz)
        record_period = round(1e9 / sc.world.record_hz)
        timeout_ns = round(sc.world.command_timeout_s * 1e9)
        stale = [False] * n
        faults = 0
        diag_count = 0
        late_steps = 0
        steps = 0
        diverged: str | None = None

        def drain() -> None:
            nonlocal diag_count
            while inbox:
                kind, recv, msg = inbox.popleft()
                t_s = (recv - t0) * 1e-9
                if kind == "cmd":
                    rec.write(
                        channels.cmd_topic(msg.robot),
                        {
                            "t": t_s,
                            "robot": msg.robot,
                            "tick": msg.tick,
                            "u": list(msg.u),
                            "damping": msg.damping,
                            "age_ms": (recv - msg.stamp_ns) * 1e-6,
                        },
                        recv,
                        msg.stamp_ns,
                    )
                elif kind == "diag":
                    diag_count += 1
                    rec.write(channels.diag_topic(msg.robot), msg.fields, recv, msg.stamp_ns)
                    if msg.deliveries:
                        for src, delay in msg.deliveries:
                            tally.on_delivered((src, msg.robot), delay)
                        rec.write(
                            channels.DELIVERY.format(i=msg.robot),
                            {
                                "t": t_s,
                                "robot": msg.robot,
                                "from": [d[0] for d in msg.deliveries],
                                "delay_ms": [d[1] for d in msg.deliveries],
                            },
                            recv,
                            msg.stamp_ns,
                        )
                elif kind == "events":
                    # one record per relay batch, a list per field: 7k rows/s at 24 robots
                    # would cost the world more as single JSON messages than everything else
                    rows = msg.events
                    for src, dst, _seq, _sent, sched, _rel in rows:
                        tally.on_sent((src, dst), sched is None)
                    if rows:
                        rec.write(
                            channels.LINK_EVENTS,
                            {
                                "t": (rows[0][3] - t0) * 1e-9,
                                "shard": msg.shard,
                                "from": [r[0] for r in rows],
                                "to": [r[1] for r in rows],
                                "seq": [r[2] for r in rows],
                                "sent_ns": [r[3] for r in rows],
                                "scheduled_ns": [r[4] for r in rows],
                                "released_ns": [r[5] for r in rows],
                                "lost": [r[4] is None for r in rows],
                            },
                            recv,
                            rows[0][3],
                        )
                else:
                    rec.write(
                        channels.STATS,
                        {
                            "t": t_s,
                            "role": msg.role,
                            "counters": {"invalid": msg.invalid, **msg.counts},
                        },
                        recv,
                    )

        def record_own_stats(at_ns: int) -> None:
            own = counters.message("world")
            rec.write(
                channels.STATS,
                {
                    "t": (at_ns - t0) * 1e-9,
                    "role": "world",
                    "counters": {"invalid": own.invalid, **own.counts},
                },
                at_ns,
            )

        event(
            "start", None, f"run of {sc.run.name}, {n} robots, world at {sc.world.rate_hz:g} Hz", t0
        )
        if not role.sleep_until(t0):
            event("stop", None, role.stop_reason, time.time_ns())
            return 0
        t_last = t0
        next_record = t0
        next_progress = t0
        k = 0
        while True:
            k += 1
            due = min(t0 + k * period, start.end_ns)
            if not role.sleep_until(due):
                break
            pump()
            now = min(time.time_ns(), start.end_ns)
            dt_ns = now - t_last
            if dt_ns > 1.5 * period:
                late_steps += 1
            for i in range(n):  # commands: latest, or zero when stale
                held = latest.get(i)
                if held is None or now - held[1] > timeout_ns:
                    u[i] = 0.0
                    extra[i] = 0.0
                    if not stale[i] and now - t0 > timeout_ns:
                        stale[i] = True
                        faults += 1
                        what = (
                            "no command yet"
                            if held is None
                            else f"last command {(now - held[1]) * 1e-6:.0f} ms ago"
                        )
                        event("fault", i, f"commands stale ({what}): input zeroed", now)
                else:
                    u[i] = held[0].u
                    extra[i] = held[0].damping
                    if stale[i]:
                        stale[i] = False
                        event("recovered", i, "commands resumed", now)
            z, x = step(z, x, u, a + extra, dt_ns * 1e-9)
            t_last = now
            steps += 1
            peak.update(x)
            odom_pub.put(
                OdomMsg(now, steps, tuple(z.ravel().tolist()), tuple(x.ravel().tolist())).encode(),
            )
            why = divergence(z, x, sc.run.stop_radius_m)
            if why is not None:
                diverged = why
                rec.write(channels.TRUTH, truth_message((now - t0) * 1e-9, z, x, peak.take(x)), now)
                event("diverged", None, why, now)
                role.broadcast_stop(f"diverged: {why}")
                break
            if now >= next_record:
                rec.write(channels.TRUTH, truth_message((now - t0) * 1e-9, z, x, peak.take(x)), now)
                next_record += record_period
            if now >= next_progress:
                role.session.put(
                    keys.progress,
                    ProgressMsg(
                        (now - t0) * 1e-9, diag_count, worst_edge_error(sc, z), faults
                    ).encode(),
                )
                next_progress += 250_000_000
            drain()
            if now >= start.end_ns:
                break
        end = time.time_ns()
        if now < start.end_ns and diverged is None:
            event("stop", None, role.stop_reason or "stopped", end)
        # let the last diagnostics, link events and counters arrive
        settle = time.monotonic() + SETTLE_S
        while time.monotonic() < settle:
            pump()
            drain()
            time.sleep(0.01)
        pump()
        drain()
        for sub, _ in inputs:
            sub.undeclare()
        counters.counts.update({"steps": steps, "late_steps": late_steps, "faults": faults})
        record_own_stats(end)
        rec.write(channels.LINK_STATS, {"t": (end - t0) * 1e-9, "links": tally.summary()}, end)
        if now >= start.end_ns and diverged is None:
            event("stop", None, "end of run", end)
        elif diverged is not None:
            event("stop", None, f"diverged: {diverged}", end)
        role.session.put(
            keys.progress,
            ProgressMsg((now - t0) * 1e-9, diag_count, worst_edge_error(sc, z), faults).encode(),
        )
    return 0
