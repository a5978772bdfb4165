"""The world process: the world's node on the wall clock, over Zenoh, and the run's recorder.
A thin loop.

The physics, the command timeout and its faults, divergence and the record cadence are
:class:`~delayfleet.world.core.WorldCore` (the simulator's code); taking commands,
publishing odometry and recording what every role sends is
:class:`~delayfleet.world.node.WorldNode`. This shell only steps it every
1/world.rate_hz: sleep until the step is due, take the commands that arrived, read the
clock, advance exactly over the interval that actually elapsed (a step more than 1.5
periods after the previous one is counted as late, one more than :data:`STALL_NS` after
it is a ``stall`` event), tell the launcher the progress.
MCAP chunks are flushed every :data:`FLUSH_EVERY_S`, so a crash loses at most that much.
"""

from __future__ import annotations

import contextlib
import sys
import time
from pathlib import Path

from delayfleet.bus import ZenohBus
from delayfleet.errors import LogWriteError
from delayfleet.keys import Keys
from delayfleet.role import Role
from delayfleet.scenario import Scenario
from delayfleet.transport import Publisher
from delayfleet.wire import ProgressMsg, StartMsg
from delayfleet.world.live import LiveBatcher
from delayfleet.world.node import WorldNode
from delayfleet.world.recorder import Recorder

__all__ = ["world_main"]

FLUSH_EVERY_S = 0.5
SETTLE_S = 0.4  # after the end: wait this long for the last diagnostics and counters
PROGRESS_EVERY_NS = 250_000_000
STALL_NS = 100_000_000  # a step this long after the previous one is recorded as a stall
LIVE_EVERY_NS = 50_000_000  # live batches when there is no scene (world.scene_hz = 0)
# per-tick odometry is computed at least this long before the tick it is for [ns], so that
# it crosses Zenoh in time: the world steps every millisecond (an instant is served at the
# first step after it), one hop through the router takes 0.3 to 1 ms on one host, and on
# two busy cores the world itself wakes late (with 2 ms, 6 % of a 6-robot ring's ticks had
# no odometry for themselves and used the previous tick's). Being the state at the tick
# (exact under the inputs the world holds), a longer lead costs no freshness.
ODOM_LEAD_NS = 5_000_000
# ... and computed on a 5 ms grid, so that it leaves in bursts: a put after a pause costs
# ~200 us of CPU (it wakes Zenoh's sender thread), each further put of a burst ~10 us
SEND_GROUP_NS = 5_000_000


def world_main(
    scenario: Scenario,
    connect: str,
    run_id: str,
    out: Path,
    *,
    start_timeout_s: float = 60.0,
    live: bool = False,
) -> int:
    """Run the world until the end of the run (or a stop); returns the exit code.
    ``live``: also put what is recorded on the ``live`` key for the launcher's live view,
    in batches at the scene rate (:class:`~delayfleet.world.live.LiveBatcher`)."""
    keys = Keys(run_id)
    try:
        return _world(scenario, connect, keys, out, start_timeout_s, live)
    except LogWriteError as exc:  # a full disk: one line, no traceback; the run was stopped
        print(f"world: {exc}; the log keeps what was written before", file=sys.stderr)
        return 1


def _world(
    scenario: Scenario, connect: str, keys: Keys, out: Path, start_timeout_s: float, live: bool
) -> int:
    with (
        Role("world", keys, connect, scenario.robots, digest=scenario.identity()) as role,
        Recorder(out, flush_every_s=FLUSH_EVERY_S) as rec,
        ZenohBus(role.session, role.counters, clock=role.clock) as bus,
    ):
        try:
            code = _recorded(scenario, role, rec, bus, keys, start_timeout_s, live)
        except LogWriteError as exc:  # stop the others: a run whose log is gone is over
            role.broadcast_stop(str(exc))
            raise
        started = rec.messages > 0  # /run/info is the first record, written at the start
    if not started:  # stopped (or never started) before t0: the file holds no run
        with contextlib.suppress(OSError):
            out.unlink()
    return code


def _recorded(
    scenario: Scenario,
    role: Role,
    rec: Recorder,
    bus: ZenohBus,
    keys: Keys,
    start_timeout_s: float,
    live: bool,
) -> int:
    batcher = LiveBatcher(rec, bus.publisher(keys.live)) if live else None
    sink = rec if batcher is None else batcher
    node = WorldNode(
        scenario,
        bus,
        keys,
        0,
        sink,
        clock=role.clock,
        min_odom_lead_ns=ODOM_LEAD_NS,
        odom_group_ns=SEND_GROUP_NS,
        fidelity=True,
    )
    node.spread_scene = True  # one scene message per step: no step waits for a frame
    progress = bus.publisher(keys.progress)  # declared before ready(): routed by t0
    role.ready()
    start = role.wait_start(start_timeout_s)
    if start is None:
        return 0 if role.stopping.is_set() else 3
    t0 = start.t0_ns
    rec.write_run_info(scenario, "run", t0, role.access)
    node.begin(t0)
    sc = scenario
    node.lifecycle(
        t0,
        "start",
        f"run of {sc.run.name}, {sc.robots} robots, world at {sc.world.rate_hz:g} Hz",
    )
    if role.sleep_until(t0):
        reason = _loop(node, role, progress, start, batcher)
    else:
        reason = role.stop_reason or "stopped"
    node.finish()  # the state where it ended, in a record (with the energy peak since)
    end = role.clock()
    node.scene_step(1 << 30)  # the frames still queued
    _settle(node)
    role.counters.counts.update(
        {
            "steps": node.steps,
            "late_steps": node.late_steps,
            "faults": node.core.faults,
            "odom_corrections": node.core.odom_corrections,
            # commands a dead agent sent before its end that came after it: never acted
            "commands_after_end": node.core.commands_after_end,
            # what the Foxglove scene cost the world (wall-clock time in its loop)
            "scene_frames": node.scene_frames,
            "scene_messages": node.scene_messages,
            "scene_us": node.scene_ns // 1000,
        }
    )
    node.stats_record(role.counters.message("world"), end)
    node.link_stats(end)
    node.lifecycle(end, "stop", reason)
    if batcher is not None:
        batcher.flush()
    progress.put(_progress(node))
    return 0


def _loop(
    node: WorldNode,
    role: Role,
    progress: Publisher,
    start: StartMsg,
    live: LiveBatcher | None = None,
) -> str:
    """Step until the end, a divergence or a stop; returns the stop reason."""
    period = round(1e9 / node.scenario.world.rate_hz)
    next_progress = start.t0_ns
    scene_hz = node.scenario.world.scene_hz
    live_period = round(1e9 / scene_hz) if scene_hz > 0 else LIVE_EVERY_NS
    next_live = start.t0_ns
    k = 0
    while True:
        k += 1
        if not role.sleep_until(min(start.t0_ns + k * period, start.end_ns)):
            return role.stop_reason or "stopped"
        node.receive()  # before the clock is read: every command arrived by now
        now = min(role.clock(), start.end_ns)
        gap = now - node.core.t_ns
        if gap > 1.5 * period:
            node.late_steps += 1
        if gap > STALL_NS:  # stopped or starved: say so (the gap is integrated exactly)
            node.lifecycle(
                node.core.t_ns, "stall", f"world step {gap * 1e-6:.0f} ms after the previous one"
            )
        node.advance(now)
        node.steps += 1
        node.record_inputs()
        node.scene_step()
        if node.core.diverged is not None:
            role.broadcast_stop(f"diverged: {node.core.diverged}")
            return f"diverged: {node.core.diverged}"
        unfaithful = node.check_fidelity(now)
        if unfaithful is not None:  # at once, not at the next progress instant
            progress.put(_progress(node, unfaithful))
        if now >= next_progress:
            progress.put(_progress(node))
            next_progress += PROGRESS_EVERY_NS
        if live is not None and now >= next_live:
            live.flush()
            next_live = max(next_live + live_period, now)
        if now >= start.end_ns:
            return "end of run"


def _settle(node: WorldNode) -> None:
    """Let the last diagnostics, commands, link events and counters arrive, and record them."""
    settle = time.monotonic() + SETTLE_S
    while time.monotonic() < settle:
        node.record_late_commands()
        node.record_inputs()
        time.sleep(0.01)
    node.record_late_commands()
    node.record_inputs()


def _progress(node: WorldNode, unfaithful: str = "") -> ProgressMsg:
    return ProgressMsg(
        node.run_time_s(node.core.t_ns),
        node.diag_count,
        node.worst_edge_error_m(),
        node.core.faults,
        unfaithful,
    )
