"""Link models of the emulated network. Pure and seeded: the simulator and the relay
process use this very code, so the same scenario and seed give the same delays in both.

Per directed link src -> dst (a message from robot ``src`` to robot ``dst``):

- a base delay [ms]: a number, or drawn once per link from the scenario's distribution
  with the stream ``SeedSequence(seed_entropy(seed, STREAM_LINK_BASE, src, dst))``;
- per message, from ``SeedSequence(seed_entropy(seed, STREAM_LINK_MESSAGES, src, dst))``, in message
  order: a loss draw (Bernoulli ``loss``) and a jitter draw, both taken for every
  message so the k-th message of a link always sees the same draws;
- ``netem.scale``: the base delay and every jitter draw are multiplied by it (after the
  draws, so the same seed gives the same links at every scale, only stretched);
- scripted events (``[[netem.event]]``, :class:`~delayfleet.scenario.NetemEvent`): a
  message whose sender stamp falls in [t0 + at_s, t0 + at_s + duration_s) on a link the
  event hits gets its added delay and an extra U[0, jitter_ms] draw, may be lost (loss)
  or is lost (partition); the event draws come from their own stream
  ``SeedSequence(seed_entropy(seed, STREAM_LINK_EVENTS, src, dst))``, so a scenario with events
  gives every other message the draws it has without them. Events need the run's t0
  (:meth:`LinkModel.begin`); before it they are not applied;
- ordering: ``fifo`` never releases a message before an earlier one of the same link
  (its release is pushed back to the previous release), ``any`` lets them overtake.

Times are integer nanoseconds of the shared clock.
"""

from __future__ import annotations

import heapq
import math
from typing import Generic, TypeVar

import numpy as np
from numpy.typing import NDArray

from delayfleet.scenario import (
    STREAM_LINK_BASE,
    STREAM_LINK_EVENTS,
    STREAM_LINK_MESSAGES,
    LinkSpec,
    NetemEvent,
    Scenario,
    seed_entropy,
)
from delayfleet.values import value

DRAWS = 512  # random doubles drawn at once per link (even: uniform jitter takes pairs)
# A message's delay is capped at 2e6 s, twice the longest run (run.duration_s <= 1e6 s):
# one delayed longer is never delivered within any run just the same, and its release
# stamp stays an int64 (and a msgpack integer) on a host clock of ~1.8e18 ns. A heavy
# pareto tail can draw far more (shape 1.01, scale 60 s, netem.scale 100: ~4e19 ns,
# past 2^63, once in about a million messages).
MAX_DELAY_NS = 2 * 10**15

__all__ = ["DelayLine", "LinkModel", "LinkTally", "Scheduled", "build_links"]

T = TypeVar("T")


@value
class Scheduled:
    """The fate of one message on a link.

    Attributes
    ----------
    seq: 0-based message index on this link.
    sent_ns: sender stamp [ns].
    release_ns: when the message is to be released [ns]; None if it is lost.
    """

    seq: int
    sent_ns: int
    release_ns: int | None

    @property
    def lost(self) -> bool:
        return self.release_ns is None


def _draw_base_ms(spec: LinkSpec, rng: np.random.Generator) -> float:
    d = spec.delay
    if d.kind == "fixed":
        return d.values[0]
    if d.kind == "uniform":
        return float(rng.uniform(d.values[0], d.values[1]))
    if d.kind == "normal":
        return float(rng.normal(d.values[0], d.values[1]))  # the caller clamps at 0
    return float(d.values[int(rng.integers(len(d.values)))])


def _clamped_normal_extra_ms(base_ms: float, scale_ms: float) -> float:
    """E[max(0, b + s N(0, 1))] - b [ms] for a base delay b >= 0 and a jitter sigma s >= 0."""
    if scale_ms <= 0.0:
        return 0.0
    beta = base_ms / scale_ms
    pdf = math.exp(-0.5 * beta * beta) / math.sqrt(2.0 * math.pi)
    tail = 0.5 * math.erfc(beta / math.sqrt(2.0))  # Phi(-beta)
    return scale_ms * pdf - base_ms * tail


class LinkModel:
    """One directed link: base delay, jitter, loss and ordering."""

    def __init__(
        self,
        spec: LinkSpec,
        seed: int,
        src: int,
        dst: int,
        scale: float = 1.0,
        events: tuple[NetemEvent, ...] = (),
    ) -> None:
        """``scale``: ``netem.scale``, multiplying the base delay and each jitter draw;
        ``events``: the scripted events of the scenario (those that hit this link act)."""
        self.spec = spec
        self._seed = seed
        self.events = tuple(
            (round(e.at_s * 1e9), round((e.at_s + e.duration_s) * 1e9), e)
            for e in events
            if e.hits(src, dst)
        )  # (start, end) [ns after t0], event
        self._event_rng = np.random.default_rng(
            np.random.SeedSequence(seed_entropy(seed, STREAM_LINK_EVENTS, src, dst))
        )
        self.t0_ns: int | None = None
        self.src = src
        self.dst = dst
        self.scale = scale
        base_rng = np.random.default_rng(
            np.random.SeedSequence(seed_entropy(seed, STREAM_LINK_BASE, src, dst))
        )
        raw = _draw_base_ms(spec, base_rng)  # before the scale and the clamp [ms]
        self.base_clamped = raw < 0.0  # a normal draw below zero, clamped to 0 ms
        self._drawn_base_ms = max(0.0, raw)
        self.base_delay_ms = scale * self._drawn_base_ms
        self.base_delay_ns = round(self.base_delay_ms * 1e6)
        self._rng = np.random.default_rng(
            np.random.SeedSequence(seed_entropy(seed, STREAM_LINK_MESSAGES, src, dst))
        )
        self._seq = 0
        self._last_release_ns: int | None = None
        # loss and uniform jitter each take one double of ``_rng`` per message, in that
        # order: drawn DRAWS at a time (numpy's ``random(k)`` is k successive ``random()``,
        # and ``uniform(0, s)`` is ``s * random()``), they are the same numbers, without a
        # numpy call per draw; the other laws draw a variable count and are drawn one by one
        j = spec.jitter
        self._pairs = j.dist == "uniform"
        self._buffered = j.dist == "none" or self._pairs
        self._draws: list[float] = []
        self._draw_i = 0

    @property
    def mean_delay_ms(self) -> float:
        """Expected delay of a delivered message before fifo push-back [ms].

        Normal jitter is clamped with the base delay b at zero total delay, so its mean is
        E[max(0, b + s N)] = b + s phi(b / s) - b Phi(-b / s), not b (they agree when b >> s).
        The scale multiplies the whole delay, hence its mean.
        """
        j = self.spec.jitter
        extra = {
            "none": 0.0,
            "uniform": 0.5 * j.scale_ms,
            "normal": _clamped_normal_extra_ms(self._drawn_base_ms, j.scale_ms),
            "exponential": j.scale_ms,
            "pareto": j.scale_ms / (j.shape - 1.0) if j.shape > 1.0 else float("inf"),
        }[j.dist]
        return self.scale * (self._drawn_base_ms + extra)

    def _jitter_ms(self) -> float:
        """One jitter draw [ms] of the laws that draw a variable count of numbers (none and
        uniform come from the buffered stream, :meth:`_next_draws`)."""
        j = self.spec.jitter
        if j.dist == "normal":
            return float(self._rng.normal(0.0, j.scale_ms))
        if j.dist == "exponential":
            return float(self._rng.exponential(j.scale_ms))
        return float(j.scale_ms * self._rng.pareto(j.shape))  # Lomax: heavy tail, >= 0

    def expected_delays_ms(
        self, period_ns: int, messages: int = 4000, delivered: int | None = None
    ) -> NDArray[np.float64]:
        """Delays [ms] the delivered ones of ``messages`` messages get under this link's
        model alone, including what the model itself causes: the clamp of the total at
        zero and, with FIFO order, the push-back behind an earlier message still in flight
        (heavy jitter). Drawn by a twin of this link (same spec, seed and scale, so the
        same draws as a run's first ``messages`` messages; its own state, this one's is
        left alone) sending one message every ``period_ns`` (the sender's tick), without
        scripted events. A constant delay needs no draws. What an emulation adds on top
        (transport, a late relay) is what the analysis reports as its error.

        ``delivered``: only the first that many to arrive, in the order of their release
        (a run's end leaves the rest in flight, never measured): with FIFO order the first
        ones sent, with ``order = "any"`` not (the long delays are the ones left)."""
        j = self.spec.jitter
        if j.dist == "none" or j.scale_ms == 0.0:
            return np.full(1, self.base_delay_ms)
        twin = LinkModel(self.spec, self._seed, self.src, self.dst, self.scale)
        out: list[tuple[int, float]] = []  # (release [ns], delay [ms]) in send order
        for k in range(messages):
            sent = k * period_ns
            release = twin.schedule(sent).release_ns
            if release is not None:
                out.append((release, (release - sent) * 1e-6))
        if delivered is not None and delivered < len(out):
            # the first to arrive (a stable sort: ties in send order, as the relay's heap)
            out = sorted(out, key=lambda r: r[0])[: max(0, delivered)]
        return np.asarray([d for _, d in out], dtype=np.float64)

    def begin(self, t0_ns: int) -> None:
        """The run's t0 [ns]: scripted events are placed relative to it."""
        self.t0_ns = t0_ns

    def _event_effect(self, sent_ns: int) -> tuple[bool, int]:
        """(lost, added delay [ns]) of the events active at ``sent_ns``."""
        if self.t0_ns is None:
            return False, 0
        rel = sent_ns - self.t0_ns
        lost = False
        added = 0
        for start, end, e in self.events:
            if not start <= rel < end:
                continue
            lost = lost or e.partition
            if e.loss > 0.0:
                lost = float(self._event_rng.random()) < e.loss or lost
            extra = e.delay_ms
            if e.jitter_ms > 0.0:
                extra += float(self._event_rng.uniform(0.0, e.jitter_ms))
            added += round(extra * 1e6)
        return lost, added

    def _next_draws(self) -> tuple[float, float]:
        """(loss draw, jitter [ms]) of the next message from the buffered stream."""
        i = self._draw_i
        if i >= len(self._draws):
            self._draws = self._rng.random(DRAWS).tolist()
            i = 0
        if self._pairs:
            self._draw_i = i + 2
            return self._draws[i], self.spec.jitter.scale_ms * self._draws[i + 1]
        self._draw_i = i + 1
        return self._draws[i], 0.0

    def schedule(self, sent_ns: int) -> Scheduled:
        """Decide the fate of the next message on this link, sent at ``sent_ns``."""
        seq = self._seq
        self._seq += 1
        if self._buffered:
            draw, jitter_ms = self._next_draws()
            lost = draw < self.spec.loss
        else:
            lost = float(self._rng.random()) < self.spec.loss
            jitter_ms = self._jitter_ms()
        delay_ns = max(0, self.base_delay_ns + round(self.scale * jitter_ms * 1e6))
        if self.events:
            event_lost, added_ns = self._event_effect(sent_ns)
            lost = lost or event_lost
            delay_ns += added_ns
        if lost:
            return Scheduled(seq, sent_ns, None)
        release = sent_ns + min(delay_ns, MAX_DELAY_NS)
        if self.spec.order == "fifo" and self._last_release_ns is not None:
            release = max(release, self._last_release_ns)
        self._last_release_ns = release
        return Scheduled(seq, sent_ns, release)


def exact_delays_ms(
    scenario: Scenario, models: dict[tuple[int, int], LinkModel]
) -> dict[tuple[int, int], float]:
    """The links whose every message should have exactly its base delay (no jitter, and no
    scripted network event that hits them), with that delay [ms]: on those, delivered -
    configured measures what the emulation added."""
    events = scenario.netem.events
    return {
        k: m.base_delay_ms
        for k, m in models.items()
        if m.spec.jitter.dist == "none" and not any(e.hits(*k) for e in events)
    }


def clamped_base_links(models: dict[tuple[int, int], LinkModel]) -> list[tuple[int, int]]:
    """The links whose normal base delay was drawn below zero and clamped to 0 ms (their
    mean delay is then not the configured mean)."""
    return [k for k, m in models.items() if m.base_clamped]


def link_warnings(scenario: Scenario) -> list[str]:
    """What the links drawn for the run's seed do not do as configured: normal base delays
    drawn below zero and clamped to 0 ms (one ``warning:`` text, or none)."""
    normal = any(spec.delay.kind == "normal" for spec in scenario.netem.links.values())
    if not normal:  # the draws only where one can be clamped
        return []
    models = build_links(scenario)
    clamped = clamped_base_links(models)
    if not clamped:
        return []
    shown = ", ".join(f"{a}->{b}" for a, b in clamped[:6]) + (", ..." if len(clamped) > 6 else "")
    return [
        f"netem: {len(clamped)} of {len(models)} links drew a normal base delay below 0 and "
        f"were clamped to 0 ms ({shown}): their delays are not the configured mean "
        "(validate --links shows every link's draw)"
    ]


def build_links(scenario: Scenario) -> dict[tuple[int, int], LinkModel]:
    """A seeded LinkModel for every directed link (src, dst) of the formation graph."""
    seed = scenario.run.seed
    return {
        (src, dst): LinkModel(spec, seed, src, dst, scenario.netem.scale, scenario.netem.events)
        for (src, dst), spec in sorted(scenario.netem.links.items())
    }


class DelayLine(Generic[T]):
    """Messages waiting for their release time (a heap; ties released in push order)."""

    def __init__(self) -> None:
        # (release_ns, push count, item): the unique count breaks ties, items never compare
        self._heap: list[tuple[int, int, T]] = []
        self._count = 0

    def __len__(self) -> int:
        return len(self._heap)

    def push(self, release_ns: int, item: T) -> None:
        heapq.heappush(self._heap, (release_ns, self._count, item))
        self._count += 1

    def next_release_ns(self) -> int | None:
        return self._heap[0][0] if self._heap else None

    def pop_all(self) -> list[tuple[int, T]]:
        """Every (release_ns, item) still waiting, in release order."""
        out = [(release, item) for release, _, item in sorted(self._heap)]
        self._heap.clear()
        return out

    def pop_due(self, now_ns: int) -> list[tuple[int, T]]:
        """Every (release_ns, item) with release_ns <= now_ns, in release order."""
        out: list[tuple[int, T]] = []
        while self._heap and self._heap[0][0] <= now_ns:
            release, _, item = heapq.heappop(self._heap)
            out.append((release, item))
        return out


class LinkTally:
    """Per-link counts and realized delays, summarized in the ``/netem/link_stats`` format.

    Shared by the simulator and the world process so both logs say the same thing.
    """

    def __init__(self, links: dict[tuple[int, int], LinkModel]) -> None:
        self.links = links
        self.sent = dict.fromkeys(links, 0)
        self.lost = dict.fromkeys(links, 0)
        self.delays_ms: dict[tuple[int, int], list[float]] = {k: [] for k in links}

    def on_sent(self, link: tuple[int, int], lost: bool) -> None:
        if link in self.sent:
            self.sent[link] += 1
            if lost:
                self.lost[link] += 1

    def on_delivered(self, link: tuple[int, int], delay_ms: float) -> None:
        if link in self.delays_ms:
            self.delays_ms[link].append(delay_ms)

    def summary(self) -> list[dict[str, object]]:
        out: list[dict[str, object]] = []
        for key, model in self.links.items():
            d = self.delays_ms[key]
            out.append(
                {
                    "from": key[0],
                    "to": key[1],
                    "configured_mean_ms": model.mean_delay_ms,
                    "base_delay_ms": model.base_delay_ms,
                    "sent": self.sent[key],
                    "delivered": len(d),
                    "lost": self.lost[key],
                    "measured_mean_ms": float(np.mean(d)) if d else None,
                    "measured_p50_ms": float(np.percentile(d, 50)) if d else None,
                    "measured_p99_ms": float(np.percentile(d, 99)) if d else None,
                }
            )
        return out
