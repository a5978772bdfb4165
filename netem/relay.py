"""The netem relay process: one shard of the emulated network, on the wall clock. A thin loop.

Transparent to agents: any Zenoh program that publishes ``state/<i>`` and subscribes
``link/*/<j>`` gets the emulated network. The links, their seeded models and the release
schedule are :class:`~delayfleet.netem.core.RelayCore` (the simulator's code), wired by
:class:`~delayfleet.netem.node.RelayNode`. This shell only loops: take the states that
arrived (a Zenoh FIFO, no callback per sample), release what is due, and sleep until the
next release or at most :data:`POLL_S`. At the end the messages still waiting are recorded
as never released.
"""

from __future__ import annotations

import time

from delayfleet.bus import ZenohBus
from delayfleet.keys import Keys
from delayfleet.netem.core import BATCH_GROUP_NS, BATCH_LEAD_NS
from delayfleet.netem.node import RelayNode
from delayfleet.role import Role
from delayfleet.scenario import Scenario

__all__ = ["relay_main"]

POLL_S = 0.0005  # longest the relay sleeps before looking for new messages [s]
LINGER_NS = 200_000_000  # keep releasing this long after the end [ns]


def relay_main(
    scenario: Scenario,
    connect: str,
    run_id: str,
    shard: int = 0,
    shards: int = 1,
    *,
    start_timeout_s: float = 60.0,
) -> int:
    """Relay this shard's links until the end of the run; returns the exit code."""
    keys = Keys(run_id)
    with (
        Role(f"netem/{shard}", keys, connect, scenario.robots, digest=scenario.identity()) as role,
        ZenohBus(role.session, role.counters, clock=role.clock) as bus,
    ):
        node = RelayNode(
            scenario,
            bus,
            keys,
            shard,
            shards,
            clock=role.clock,
            batch_lead_ns=BATCH_LEAD_NS,
            batch_group_ns=BATCH_GROUP_NS,
        )
        role.ready()
        start = role.wait_start(start_timeout_s)
        if start is None:
            return 0 if role.stopping.is_set() else 3
        node.t0_ns = start.t0_ns  # the stamp window's lower end
        while not role.stopping.is_set() and role.clock() < start.end_ns + LINGER_NS:
            node.step(role.clock())
            nxt = node.core.next_release_ns
            pause = POLL_S if nxt is None else min(POLL_S, (nxt - role.clock()) * 1e-9)
            if pause > 0:
                time.sleep(pause)
        pending = node.core.pending
        node.flush_events(final=True)
        role.counters.counts["released"] = node.core.released
        role.counters.counts["pending_at_stop"] = pending
        role.publish_stats()
    return 0
