"""The emulated network as a pure state machine: messages and ``now`` in, releases out.

No I/O, no Zenoh, no clock of its own. :class:`RelayCore` holds the seeded
:class:`~delayfleet.netem.links.LinkModel` of every directed link it owns and one
:class:`~delayfleet.netem.links.DelayLine`; the relay process drives it on the wall
clock, the simulator at the exact release instants of its virtual clock. Every
message's fate is kept as a link event (src, dst, seq, sent, scheduled, released; the
last two None when it was lost) for the recorder.

With :class:`TickBatches` (the fleet's ``netem.delivery = "tick"``) a message is not
released at its scheduled instant ``s`` but with everything else its receiver will use at
the same tick: at ``T - lead``, where ``T`` is the receiver's first tick at or after ``s``
(:meth:`TickBatches.release_ns`). A controller that reads its inbox at its ticks sees the
same states at the same ticks as with one message at each ``s``, as long as the batch
arrives before ``T``; the receiver measures that (``delayfleet.agent.core``). One message
per receiver tick instead of one per state is what lets a fleet of 48 robots run on two
cores (each received message costs some 50 us of CPU: docs/facts.md).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any, Generic, TypeVar

import numpy as np
from numpy.typing import NDArray

from delayfleet.netem.links import DelayLine, LinkModel
from delayfleet.scenario import Scenario
from delayfleet.schedule import phase_offset_ns, tick_at_or_after
from delayfleet.values import value
from delayfleet.wire import LinkEvent

__all__ = [
    "BATCH_GROUP_NS",
    "BATCH_LEAD_NS",
    "RelayCore",
    "Release",
    "TickBatches",
    "release_targets_ns",
]

P = TypeVar("P")
# the fleet's relay releases a receiver's inbox this long before the tick [ns]: one Zenoh
# hop through the router takes 0.3 to 1 ms on one host and the relay polls every 0.5 ms,
# but on two busy cores the relay itself wakes late: with a 2 ms lead, 8 % of the states
# of a 6-robot ring came after their tick (release error p90 ~2 ms); more lead costs
# nothing (a state released ahead of its instant is held by the agent until then)
BATCH_LEAD_NS = 5_000_000
BATCH_GROUP_NS = 5_000_000  # ... on a 5 ms grid (TickBatches.group_ns)


@value
class Release(Generic[P]):
    """A message to forward now: on link src -> dst, scheduled for ``scheduled_ns`` (its
    emulated delivery), released for ``due_ns`` (the same, or its tick batch's instant)."""

    src: int
    dst: int
    scheduled_ns: int
    payload: P
    due_ns: int


FLOAT_ROUNDING_NS = 512
"""Twice the float64 rounding of a host-clock instant near 1.8e18 ns (steps of 256 ns): an
instant read from the log within this of a tick may lie on either side of it."""


@dataclass(frozen=True)
class TickBatches:
    """Releases grouped by the receiver's ticks (see the module's docstring).

    period_ns: the control period [ns]; phase_ns: each receiver's tick phase [ns]
    (:func:`delayfleet.schedule.phase_offset_ns`); lead_ns: how long before the tick its
    batch is released [ns]; t0_ns: the run's t0 (ticks at t0 + phase + k period).
    """

    period_ns: int
    phase_ns: dict[int, int]
    lead_ns: int
    t0_ns: int = 0
    group_ns: int = 0  # release on the grid t0 + k group, at or before tick - lead (0: off)

    @classmethod
    def for_scenario(
        cls, scenario: Scenario, lead_ns: int, t0_ns: int, group_ns: int = 0
    ) -> TickBatches:
        phases = {i: phase_offset_ns(scenario, i) for i in range(scenario.robots)}
        return cls(scenario.control.period_ns, phases, lead_ns, t0_ns, group_ns)

    @classmethod
    def fleet(cls, scenario: Scenario, t0_ns: int) -> TickBatches:
        """The fleet relay's batches (:data:`BATCH_LEAD_NS` on a :data:`BATCH_GROUP_NS` grid)."""
        return cls.for_scenario(scenario, BATCH_LEAD_NS, t0_ns, BATCH_GROUP_NS)

    def tick_ns(self, dst: int, at_ns: int) -> int:
        """Receiver ``dst``'s first tick at or after ``at_ns`` [ns]."""
        return tick_at_or_after(self.t0_ns + self.phase_ns[dst], self.period_ns, at_ns)

    def release_ns(self, dst: int, scheduled_ns: int) -> int:
        """When the batch that carries a message scheduled for ``scheduled_ns`` is due: the
        lead before the receiver's tick, on the group grid if there is one (batches of
        receivers with nearby ticks leave together: cheaper puts, see the world's odometry)."""
        at = self.tick_ns(dst, scheduled_ns) - self.lead_ns
        if self.group_ns:
            at -= (at - self.t0_ns) % self.group_ns
        return at

    def due_ns(self, dst: int, scheduled_ns: int, sent_ns: int) -> int:
        """When the relay releases it: its batch's instant, or its sending if that is later
        (a state that reaches the relay after its batch left goes at once)."""
        return max(self.release_ns(dst, scheduled_ns), sent_ns)

    def due_ns_array(
        self,
        dst: NDArray[np.int64],
        scheduled_ns: NDArray[np.float64],
        sent_ns: NDArray[np.int64],
        released_ns: NDArray[np.float64] | None = None,
    ) -> NDArray[np.float64]:
        """:meth:`due_ns` of many messages (M,) [ns] at once (the analysis's).

        The instants come as float64 (the log's columns), which at a host clock's ~1.8e18 ns
        hold steps of 256 ns: the tick and grid arithmetic (a ceiling, a remainder) runs on
        int64 offsets from t0, as :meth:`due_ns` does on ints; it agrees with
        :meth:`due_ns` except for an instant within that rounding of a tick (below). (Done in float64 on the
        absolute instants it put some receivers' batches a whole 5 ms grid step early.)
        """
        phase = np.array([self.phase_ns[i] for i in range(max(self.phase_ns) + 1)], np.int64)
        t0 = float(self.t0_ns)
        # a difference of two floats within a factor of 2 is exact (Sterbenz): only the
        # rounding of the instants themselves is left, <= 128 ns each (256 ns steps at
        # ~1.8e18): a message scheduled within that of a receiver's tick can land on the
        # wrong side of it and be put a period off. The relay's own due_ns (ints) and the
        # world's monitor never are; a fleet's wall-clock sender stamps make an exact
        # coincidence rare, though not negligible: a 256 ns window in a 20 ms period is
        # 1.3e-5 of the messages, about one run in ten of ~9000 (a CI run's relay "released
        # a message 19 ms before it was due"). Given ``released_ns``, such a message takes
        # the batch of the two whose instant its release is nearer: the log cannot tell
        # them apart, the relay's ints could (int64 columns would remove it: not done)
        rel = np.rint(np.asarray(scheduled_ns, np.float64) - t0).astype(np.int64)
        first = phase[np.asarray(dst, np.int64)]
        k = np.maximum(0, -((first - rel) // self.period_ns))  # ceil((rel - first) / period)
        due = self._batch_at(first, k, t0, sent_ns)
        if released_ns is None:
            return due
        off = rel - (first + k * self.period_ns)  # in (-period, 0]: its tick at or after rel
        # just before its tick: it may have been just after it (the next tick's batch);
        # just after the tick before: it may have been on it (that tick's batch)
        maybe_next = off > -FLOAT_ROUNDING_NS
        maybe_previous = (-off > self.period_ns - FLOAT_ROUNDING_NS) & (k > 0)
        released = np.asarray(released_ns, np.float64)
        for near, other in ((maybe_next, k + 1), (maybe_previous, k - 1)):
            if near.any():
                alt = self._batch_at(first, other, t0, sent_ns)
                use = near & (np.abs(released - alt) < np.abs(released - due))
                due = np.where(use, alt, due)
        return due

    def _batch_at(
        self, first: NDArray[np.int64], k: NDArray[np.int64], t0: float, sent_ns: Any
    ) -> NDArray[np.float64]:
        """The batch instants of ticks ``first + k period`` (from t0) [ns, host clock], or
        the sendings if later."""
        at = first + k * self.period_ns - self.lead_ns
        if self.group_ns:
            at -= at % self.group_ns  # floor modulo on ints, as Python's % in release_ns
        return np.asarray(np.maximum(at.astype(np.float64) + t0, sent_ns), dtype=np.float64)


class RelayCore(Generic[P]):
    """The links (src, dst) -> model this relay owns; payloads are forwarded unchanged."""

    def __init__(
        self, links: dict[tuple[int, int], LinkModel], batches: TickBatches | None = None
    ) -> None:
        """``batches``: release by the receivers' ticks (None: each at its instant)."""
        self.links = links
        self.batches = batches
        self._by_src: dict[int, list[tuple[int, LinkModel]]] = {}
        for (src, dst), model in links.items():
            self._by_src.setdefault(src, []).append((dst, model))
        self._line: DelayLine[tuple[int, int, int, int, int, P]] = DelayLine()
        self.events: list[LinkEvent] = []
        self.released = 0

    def begin(self, t0_ns: int) -> None:
        """The run's t0 [ns]: every link places its scripted events relative to it."""
        for model in self.links.values():
            model.begin(t0_ns)
        if self.batches is not None:
            self.batches = replace(self.batches, t0_ns=t0_ns)

    def offer(self, src: int, sent_ns: int, payload: P) -> None:
        """Robot ``src`` sent ``payload`` stamped ``sent_ns``: schedule it on each link."""
        batches = self.batches
        for dst, model in self._by_src.get(src, ()):
            fate = model.schedule(sent_ns)
            s = fate.release_ns
            if s is None:
                self.events.append((src, dst, fate.seq, sent_ns, None, None))
            else:
                due = s if batches is None else batches.due_ns(dst, s, sent_ns)
                self._line.push(due, (src, dst, fate.seq, sent_ns, s, payload))

    def due(self, now_ns: int, *, on_time: bool = False) -> list[Release[P]]:
        """Every message whose release time has come, in release order.

        Released now, or with ``on_time`` at its scheduled instant (a driver on a virtual
        clock, which can deliver each message at that instant).
        """
        out: list[Release[P]] = []
        for due, (src, dst, seq, sent, scheduled, payload) in self._line.pop_due(now_ns):
            out.append(Release(src, dst, scheduled, payload, due))
            self.events.append((src, dst, seq, sent, scheduled, due if on_time else now_ns))
        self.released += len(out)
        return out

    @property
    def next_release_ns(self) -> int | None:
        return self._line.next_release_ns()

    @property
    def pending(self) -> int:
        """Messages scheduled and not yet released."""
        return len(self._line)

    def abandon_pending(self) -> int:
        """At the end of the run: record every message still waiting as never released
        (scheduled, released None: it was sent and not lost, it never arrived)."""
        left = self._line.pop_all()
        for _, (src, dst, seq, sent, scheduled, _) in left:
            self.events.append((src, dst, seq, sent, scheduled, None))
        return len(left)

    def take_events(self) -> tuple[LinkEvent, ...]:
        """The link events since the last take."""
        batch = tuple(self.events)
        self.events.clear()
        return batch


def release_targets_ns(
    scenario: Scenario,
    mode: str,
    t0_ns: int,
    dst: NDArray[np.int64],
    scheduled_ns: NDArray[np.float64],
    sent_ns: NDArray[np.int64],
    released_ns: NDArray[np.float64] | None = None,
) -> NDArray[np.float64]:
    """When the relay meant to release each message (M,) [ns]: its scheduled instant, or in a
    fleet run (``mode`` "run") with ``netem.delivery = "tick"`` its inbox batch's instant
    (:meth:`TickBatches.fleet`, :meth:`TickBatches.due_ns`). Released - this is the relay's
    error. ``released_ns``: when each was released, which settles the batch of one
    scheduled within the log's float rounding of a tick (:meth:`TickBatches.due_ns_array`)."""
    if mode != "run" or scenario.netem.delivery != "tick":
        return scheduled_ns
    batches = TickBatches.fleet(scenario, t0_ns)
    return batches.due_ns_array(dst, scheduled_ns, sent_ns, released_ns)
