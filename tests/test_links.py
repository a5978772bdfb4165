"""Link models (netem/links.py): exact delays, ordering, loss, seeding, the delay line."""

from __future__ import annotations

import itertools
import math
import random

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from delayfleet.netem.links import DelayLine, LinkModel, build_links
from delayfleet.scenario import DelaySpec, JitterSpec, LinkSpec
from tests.conftest import hexagon

MS = 1_000_000  # ns


def spec(
    delay: DelaySpec | float = 0.0,
    jitter: str = "none",
    scale_ms: float = 0.0,
    loss: float = 0.0,
    order: str = "fifo",
) -> LinkSpec:
    d = delay if isinstance(delay, DelaySpec) else DelaySpec("fixed", (float(delay),))
    return LinkSpec(d, JitterSpec(jitter, scale_ms, 2.0), loss, order)  # type: ignore[arg-type]


@given(
    delay_ms=st.floats(0.0, 1000.0),
    sends=st.lists(st.integers(0, 10**12), min_size=1, max_size=50).map(sorted),
)
def test_fixed_delay_releases_exactly_at_sent_plus_delay(delay_ms: float, sends: list[int]) -> None:
    link = LinkModel(spec(delay_ms), seed=0, src=0, dst=1)
    assert link.base_delay_ms == delay_ms
    delay_ns = round(delay_ms * 1e6)
    for k, sent in enumerate(sends):
        fate = link.schedule(sent)
        assert fate.seq == k and fate.sent_ns == sent and not fate.lost
        assert fate.release_ns == sent + delay_ns


@given(
    seed=st.integers(0, 2**32),
    jitter=st.sampled_from(["uniform", "normal", "exponential", "pareto"]),
    gap_ns=st.integers(1, 5 * MS),
)
def test_fifo_never_reorders(seed: int, jitter: str, gap_ns: int) -> None:
    link = LinkModel(spec(10.0, jitter, 50.0, loss=0.2), seed, 0, 1)
    releases = [link.schedule(k * gap_ns).release_ns for k in range(300)]
    kept = [r for r in releases if r is not None]
    assert kept == sorted(kept)
    # and nothing is released before it was sent
    for k, r in enumerate(releases):
        assert r is None or r >= k * gap_ns


def test_any_order_reorders_with_jitter() -> None:
    link = LinkModel(spec(10.0, "uniform", 50.0, order="any"), 0, 0, 1)
    releases = [link.schedule(k * MS).release_ns for k in range(200)]
    assert all(r is not None for r in releases)
    overtakes = sum(
        1 for a, b in itertools.pairwise(releases) if a is not None and b is not None and b < a
    )
    assert overtakes > 20  # U[0, 50] ms jitter on messages 1 ms apart overtakes often
    # fifo on the very same draws only pushes releases back, never earlier
    fifo = LinkModel(spec(10.0, "uniform", 50.0, order="fifo"), 0, 0, 1)
    pushed = [fifo.schedule(k * MS).release_ns for k in range(200)]
    assert all(
        p is not None and r is not None and p >= r for p, r in zip(pushed, releases, strict=True)
    )
    assert pushed == [max(r for r in releases[: k + 1] if r is not None) for k in range(200)]


@pytest.mark.parametrize("p", [0.0, 0.05, 0.3, 0.9, 1.0])
def test_loss_rate_matches_p(p: float) -> None:
    n = 20_000
    link = LinkModel(spec(5.0, loss=p), 3, 2, 1)
    lost = sum(link.schedule(k * MS).lost for k in range(n))
    # binomial: |lost - n p| <= 5 sigma fails with probability < 1e-6 (and this is seeded)
    assert abs(lost - n * p) <= 5.0 * math.sqrt(n * p * (1 - p)) + 1e-9
    if p in (0.0, 1.0):
        assert lost == n * p


def test_jitter_statistics_and_never_negative_delay() -> None:
    n = 20_000
    for jitter, mean in (("uniform", 10.0), ("exponential", 20.0), ("normal", 0.0)):
        base = 0.0 if jitter == "normal" else 5.0
        link = LinkModel(spec(base, jitter, 20.0, order="any"), 1, 0, 1)
        delays = np.array([(link.schedule(k * MS).release_ns or 0) - k * MS for k in range(n)])
        assert delays.min() >= 0  # a negative jitter is clamped at zero delay
        if jitter != "normal":
            expected = link.base_delay_ms + mean
            assert link.mean_delay_ms == expected
            assert delays.mean() / MS == pytest.approx(expected, rel=0.03)


def _draws(link: LinkModel, n: int = 40) -> list[int | None]:
    return [link.schedule(k * 7 * MS).release_ns for k in range(n)]


def test_same_seed_same_draws_whatever_the_build_order() -> None:
    s = spec(DelaySpec("uniform", (0.0, 333.0)), "exponential", 15.0, loss=0.1, order="any")
    pairs = [(i, j) for i in range(6) for j in range(6) if i != j]
    forward = {k: LinkModel(s, 42, *k) for k in pairs}
    shuffled = pairs[:]
    random.Random(1).shuffle(shuffled)
    backward = {k: LinkModel(s, 42, *k) for k in shuffled}
    for k in pairs:
        assert forward[k].base_delay_ms == backward[k].base_delay_ms
    # per-message draws: one link at a time versus all links interleaved
    one_by_one = {k: _draws(forward[k]) for k in pairs}
    streams: dict[tuple[int, int], list[int | None]] = {k: [] for k in pairs}
    for m in range(40):
        for k in shuffled:
            streams[k].append(backward[k].schedule(m * 7 * MS).release_ns)
    assert streams == one_by_one
    # links differ from each other, and another seed draws differently
    bases = [forward[k].base_delay_ms for k in pairs]
    assert len(set(bases)) == len(bases)
    other = {k: LinkModel(s, 43, *k).base_delay_ms for k in pairs}
    assert all(other[k] != forward[k].base_delay_ms for k in pairs)
    assert all(0.0 <= b <= 333.0 for b in bases)


def test_build_links_follows_the_scenario() -> None:
    sc = hexagon()
    links = build_links(sc)
    assert set(links) == set(sc.formation.directed_links())
    assert len(links) == 30  # K6, both directions
    assert links[(0, 1)].base_delay_ms == 120.0  # the per-link override of hexagon.toml
    assert links[(1, 0)].base_delay_ms != 120.0
    again = build_links(hexagon())
    assert {k: m.base_delay_ms for k, m in links.items()} == {
        k: m.base_delay_ms for k, m in again.items()
    }
    seeded = build_links(hexagon("run.seed=1"))
    assert seeded[(1, 0)].base_delay_ms != links[(1, 0)].base_delay_ms
    assert seeded[(0, 1)].base_delay_ms == 120.0


def test_choice_and_normal_base_delays() -> None:
    choice = DelaySpec("choice", (0.0, 33.0, 66.0))
    drawn = {LinkModel(spec(choice), seed, 0, 1).base_delay_ms for seed in range(50)}
    assert drawn == {0.0, 33.0, 66.0}
    normal = DelaySpec("normal", (1.0, 10.0))
    assert all(LinkModel(spec(normal), seed, 0, 1).base_delay_ms >= 0.0 for seed in range(50))


def test_delay_line_pops_in_release_order_ties_in_push_order() -> None:
    line: DelayLine[str] = DelayLine()
    assert line.next_release_ns() is None and line.pop_due(10**18) == []
    for release, item in ((30, "c"), (10, "a"), (20, "b1"), (20, "b2"), (40, "d"), (20, "b3")):
        line.push(release, item)
    assert len(line) == 6 and line.next_release_ns() == 10
    assert line.pop_due(9) == []
    assert line.pop_due(20) == [(10, "a"), (20, "b1"), (20, "b2"), (20, "b3")]
    assert line.next_release_ns() == 30
    assert line.pop_due(35) == [(30, "c")]
    assert line.pop_due(10**9) == [(40, "d")]
    assert len(line) == 0
