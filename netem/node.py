"""The relay's node: the relay core wired to a bus (shared by the relay process and the
simulator).

It subscribes to every robot's ``state/<i>``, offers each state to the core by its
sender stamp (so the hop into the relay is absorbed), publishes each release on
``link/<src>/<dst>`` (the payload unchanged) or, batched by the receiver's ticks, on
``inbox/<dst>`` (``netem.delivery = "tick"``, :class:`~delayfleet.netem.core.TickBatches`) and sends the link events to the recorder
in batches every :data:`BATCH_NS`.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from delayfleet.keys import Keys
from delayfleet.netem.core import RelayCore, TickBatches
from delayfleet.netem.links import LinkModel, build_links
from delayfleet.plausibility import Plausibility
from delayfleet.scenario import Scenario
from delayfleet.transport import Bus, Publisher
from delayfleet.wire import MAX_INBOX, InboxMsg, LinkEventsMsg, StateMsg, bus_decoder

__all__ = ["BATCH_NS", "MAX_BATCH", "RelayNode", "shard_links"]

BATCH_NS = 100_000_000  # link events go to the recorder this often [ns]
MAX_BATCH = 2000  # link events per message


def shard_links(scenario: Scenario, shard: int, shards: int) -> dict[tuple[int, int], LinkModel]:
    """The links (src, dst) shard ``shard`` of ``shards`` owns: those with dst % shards == shard."""
    if not (shards >= 1 and 0 <= shard < shards):
        raise ValueError(f"shard {shard} of {shards} is not valid")
    return {k: m for k, m in build_links(scenario).items() if k[1] % shards == shard}


class RelayNode:
    """One relay shard on a bus; :meth:`step` at every release instant (or poll)."""

    def __init__(
        self,
        scenario: Scenario,
        bus: Bus,
        keys: Keys,
        shard: int = 0,
        shards: int = 1,
        clock: Callable[[], int] | None = None,
        *,
        batch_lead_ns: int | None = None,
        batch_group_ns: int = 0,
    ) -> None:
        """``clock``: the receiver's clock for the stamp window of the plausibility checks
        (the fleet's ``time.time_ns``; None: stamps are not checked); the lower end of the
        window is :attr:`t0_ns` once the shell sets it. ``batch_lead_ns``: with
        ``netem.delivery = "tick"``, release one inbox message per receiver tick, this
        long before it (the fleet's relay), on a grid of ``batch_group_ns`` if not 0; None:
        each state on its own link key at its instant (the simulator, and
        ``netem.delivery = "message"``)."""
        self.shard = shard
        batches = None
        if batch_lead_ns is not None and scenario.netem.delivery == "tick":
            # t0 is not known yet: RelayCore.begin sets it
            batches = TickBatches.for_scenario(scenario, batch_lead_ns, 0, batch_group_ns)
        self.core: RelayCore[Any] = RelayCore(shard_links(scenario, shard, shards), batches)
        self._t0_ns = 0  # the run's t0, for the stamp window (0: not known yet)
        # implausible states are dropped by the fleet's decoder (delayfleet.plausibility):
        # the relay never forwards them
        plaus = Plausibility.for_scenario(scenario)
        self.plausibility = plaus
        self.states = bus.subscribe(
            keys.state_all,
            bus_decoder(
                StateMsg.decode,
                scenario.robots,
                keys,
                plaus.checker(plaus.state, clock, lambda: self.t0_ns),
            ),
            topic="state/*",
        )
        # one declared publisher per link: cheaper per put than resolving the key each
        # time, and declared before the run so the first put does not pay for routing
        self.links: dict[tuple[int, int], Publisher] = (
            {k: bus.publisher(keys.link(*k)) for k in self.core.links} if batches is None else {}
        )
        self.inboxes: dict[int, Publisher] = (
            {} if batches is None else {j: bus.publisher(keys.inbox(j)) for _, j in self.core.links}
        )
        self.events = bus.publisher(keys.netem_events(shard), record=True)
        self.next_batch_ns: int | None = None

    @property
    def t0_ns(self) -> int:
        """The run's t0 [ns] (0: not known yet)."""
        return self._t0_ns

    @t0_ns.setter
    def t0_ns(self, t0_ns: int) -> None:
        """Set by the driver at the start: the stamp window's lower end, and the instant
        the scripted network events are placed from."""
        self._t0_ns = t0_ns
        self.core.begin(t0_ns)

    def take_states(self) -> None:
        """Offer every state that arrived to the core."""
        for r in self.states.drain():
            self.core.offer(r.msg.robot, r.msg.stamp_ns, r.msg)

    def release(self, now_ns: int, *, on_time: bool = False) -> int:
        """Publish every message due by ``now_ns``; returns how many. ``on_time``: each
        leaves at its scheduled instant (the simulator's virtual clock can do that)."""
        due = self.core.due(now_ns, on_time=on_time)
        if self.core.batches is None:
            links = self.links
            for rel in due:
                links[(rel.src, rel.dst)].put(rel.payload, rel.scheduled_ns if on_time else None)
            return len(due)
        by_dst: dict[int, list[tuple[Any, int]]] = {}
        for rel in due:  # in release order, per receiver
            by_dst.setdefault(rel.dst, []).append((rel.payload, rel.scheduled_ns))
        for dst, states in by_dst.items():
            for k in range(0, len(states), MAX_INBOX):
                self.inboxes[dst].put(InboxMsg(dst, tuple(states[k : k + MAX_INBOX])))
        return len(due)

    def step(self, now_ns: int, *, on_time: bool = False) -> int:
        """Take the states that arrived, release what is due, send the link events when a
        batch is due; returns how many messages were released."""
        self.take_states()
        released = self.release(now_ns, on_time=on_time)
        self.batch(now_ns)
        return released

    def batch(self, now_ns: int) -> None:
        """Send the link events if a batch is due."""
        if self.next_batch_ns is None:
            self.next_batch_ns = now_ns + BATCH_NS
        elif now_ns >= self.next_batch_ns:
            self.flush_events()
            self.next_batch_ns = now_ns + BATCH_NS

    def flush_events(self, *, final: bool = False) -> None:
        """Send the link events gathered so far to the recorder (``final``: also the
        messages still waiting, as never released)."""
        if final:
            self.core.abandon_pending()
        batch = self.core.take_events()
        for k in range(0, len(batch), MAX_BATCH):
            self.events.put(LinkEventsMsg(self.shard, batch[k : k + MAX_BATCH]))
