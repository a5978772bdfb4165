"""The emulated network as a pure state machine: messages and ``now`` in, releases out.

No I/O, no Zenoh, no clock of its own. :class:`RelayCore` holds the seeded
:class:`~delayfleet.netem.links.LinkModel` of every directed link it owns and one
:class:`~delayfleet.netem.links.DelayLine`; the relay process drives it on the wall
clock, the simulator at the exact release instants of its virtual clock. Every
message's fate is kept as a link event (src, dst, seq, sent, scheduled, released; the
last two None when it was lost) for the recorder.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Generic, TypeVar

from delayfleet.netem.links import DelayLine, LinkModel
from delayfleet.wire import LinkEvent

__all__ = ["RelayCore", "Release"]

P = TypeVar("P")


@dataclass(frozen=True, slots=True)
class Release(Generic[P]):
    """A message to forward now: on link src -> dst, scheduled for ``scheduled_ns``."""

    src: int
    dst: int
    scheduled_ns: int
    payload: P


class RelayCore(Generic[P]):
    """The links (src, dst) -> model this relay owns; payloads are forwarded unchanged."""

    def __init__(self, links: dict[tuple[int, int], LinkModel]) -> None:
        self.links = links
        self._by_src: dict[int, list[tuple[int, LinkModel]]] = {}
        for (src, dst), model in links.items():
            self._by_src.setdefault(src, []).append((dst, model))
        self._line: DelayLine[tuple[int, int, int, int, P]] = DelayLine()
        self.events: list[LinkEvent] = []
        self.released = 0

    def begin(self, t0_ns: int) -> None:
        """The run's t0 [ns]: every link places its scripted events relative to it."""
        for model in self.links.values():
            model.begin(t0_ns)

    def offer(self, src: int, sent_ns: int, payload: P) -> None:
        """Robot ``src`` sent ``payload`` stamped ``sent_ns``: schedule it on each link."""
        for dst, model in self._by_src.get(src, ()):
            fate = model.schedule(sent_ns)
            if fate.release_ns is None:
                self.events.append((src, dst, fate.seq, sent_ns, None, None))
            else:
                self._line.push(fate.release_ns, (src, dst, fate.seq, sent_ns, payload))

    def due(self, now_ns: int, *, on_time: bool = False) -> list[Release[P]]:
        """Every message whose release time has come, in release order.

        Released now, or with ``on_time`` at its scheduled instant (a driver on a virtual
        clock, which can deliver each message at that instant).
        """
        out: list[Release[P]] = []
        for scheduled, (src, dst, seq, sent, payload) in self._line.pop_due(now_ns):
            out.append(Release(src, dst, scheduled, payload))
            self.events.append((src, dst, seq, sent, scheduled, scheduled if on_time else now_ns))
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
        left = self._line.pop_due(2**63 - 1)
        for scheduled, (src, dst, seq, sent, _) in left:
            self.events.append((src, dst, seq, sent, scheduled, None))
        return len(left)

    def take_events(self) -> tuple[LinkEvent, ...]:
        """The link events since the last take."""
        batch = tuple(self.events)
        self.events.clear()
        return batch
