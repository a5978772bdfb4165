"""The netem relay process: the emulated network between agents.

Transparent to agents: any Zenoh program that publishes ``state/<i>`` and subscribes
``link/*/<j>`` gets the emulated network. For every directed link of the formation graph
whose destination belongs to this shard (``dst % shards == shard``) it runs exactly the
simulator's :class:`~delayfleet.netem.links.LinkModel` (same code, same seed: same base
delays and per-message draws), and releases each message at its sender stamp plus the
sampled delay, so the hop into the relay is absorbed. The payload is forwarded
unchanged. Every message's sent, scheduled and released stamps (or its loss) are sent to
the recorder in batches every 0.1 s. One thread does all of it: incoming states wait in a
Zenoh FIFO and are drained at least every 0.5 ms, which costs far less than a Python
callback per sample (each one a GIL hand-off, FACTS.md) and never contends for a lock.
"""

from __future__ import annotations

import time
from typing import Any

import zenoh

from delayfleet.errors import WireError
from delayfleet.keys import Keys
from delayfleet.netem.links import DelayLine, LinkModel, build_links
from delayfleet.role import RECORD, Role
from delayfleet.scenario import Scenario
from delayfleet.wire import LinkEvent, LinkEventsMsg, StateMsg

__all__ = ["relay_main", "shard_links"]

BATCH_S = 0.1  # link events go to the recorder this often [s]
POLL_S = 0.0005  # longest the relay sleeps before looking for new messages [s]
INBOX = 1 << 16  # FIFO of incoming states (drained every POLL_S at most)


def shard_links(scenario: Scenario, shard: int, shards: int) -> dict[tuple[int, int], LinkModel]:
    """The links (src, dst) this shard owns: those with dst % shards == shard."""
    return {k: m for k, m in build_links(scenario).items() if k[1] % shards == shard}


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
    if not (shards >= 1 and 0 <= shard < shards):
        raise ValueError(f"shard {shard} of {shards} is not valid")
    sc = scenario
    keys = Keys(run_id)
    links = shard_links(sc, shard, shards)
    by_src: dict[int, list[tuple[int, LinkModel]]] = {}
    for (src, dst), model in links.items():
        by_src.setdefault(src, []).append((dst, model))
    line: DelayLine[tuple[int, int, int, int, bytes]] = DelayLine()
    events: list[LinkEvent] = []

    with Role(f"netem/{shard}", keys, connect, sc.robots) as role:
        counters = role.counters

        def accept(sample: Any) -> None:
            data = sample.payload.to_bytes()
            try:
                msg = StateMsg.decode(data, sc.robots)
                if msg.robot != keys.index(str(sample.key_expr), 1):
                    raise WireError("robot id disagrees with the key")
            except WireError:
                counters.drop("state/*")
                return
            for dst, model in by_src.get(msg.robot, ()):
                fate = model.schedule(msg.stamp_ns)
                if fate.release_ns is None:
                    events.append((msg.robot, dst, fate.seq, msg.stamp_ns, None, None))
                else:
                    line.push(fate.release_ns, (msg.robot, dst, fate.seq, msg.stamp_ns, data))

        # one thread does everything: incoming states wait in a Zenoh FIFO (no Python
        # callback, no GIL hand-off per sample) and are drained between releases
        inbox = role.session.declare_subscriber(keys.state_all, zenoh.handlers.FifoChannel(INBOX))
        session = role.session
        # one declared publisher per link, before ready(): cheaper per put than resolving
        # the key each time, and the first put does not pay for routing at t0
        publishers = {k: session.declare_publisher(keys.link(*k)) for k in links}
        role.ready()
        start = role.wait_start(start_timeout_s)
        if start is None:
            inbox.undeclare()
            return 0 if role.stopping.is_set() else 3
        next_batch = time.monotonic() + BATCH_S
        released = 0
        while not role.stopping.is_set() and time.time_ns() < start.end_ns + 200_000_000:
            while (sample := inbox.try_recv()) is not None:
                accept(sample)
            for scheduled, (src, dst, seq, sent, data) in line.pop_due(time.time_ns()):
                publishers[(src, dst)].put(data)
                events.append((src, dst, seq, sent, scheduled, time.time_ns()))
                released += 1
            if time.monotonic() >= next_batch:
                _flush(session, keys, shard, events)
                next_batch = time.monotonic() + BATCH_S
            nxt = line.next_release_ns()
            pause = POLL_S if nxt is None else min(POLL_S, (nxt - time.time_ns()) * 1e-9)
            if pause > 0:
                time.sleep(pause)
        _flush(session, keys, shard, events)
        for pub in publishers.values():
            pub.undeclare()
        inbox.undeclare()
        counters.counts["released"] = released
        counters.counts["pending_at_stop"] = len(line)
        role.publish_stats()
    return 0


def _flush(session: Any, keys: Keys, shard: int, events: list[LinkEvent]) -> None:
    batch = tuple(events)
    events.clear()
    for k in range(0, len(batch), 2000):
        session.put(
            keys.netem_events(shard),
            LinkEventsMsg(shard, batch[k : k + 2000]).encode(),
            congestion_control=RECORD,
        )
