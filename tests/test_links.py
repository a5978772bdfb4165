"""Link models (netem/links.py): exact delays, ordering, loss, seeding, the delay line."""

from __future__ import annotations

import itertools
import math
import random
from typing import Any

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from delayfleet.netem.links import (
    DRAWS,
    DelayLine,
    LinkModel,
    LinkTally,
    build_links,
    exact_delays_ms,
)
from delayfleet.scenario import (
    STREAM_LINK_MESSAGES,
    DelaySpec,
    JitterSpec,
    LinkSpec,
    parse_scenario,
)
from tests.conftest import hexagon, triangle_data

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


N_DRAWS = 20_000
Z5 = 5.0  # standard errors: a seeded draw outside 5 SE would have probability < 6e-7


def _delays_ms(link: LinkModel, n: int = N_DRAWS) -> np.ndarray:
    """Per-message delays [ms] of n messages 1 ms apart (order "any": no push-back)."""
    fates = [link.schedule(k * MS) for k in range(n)]
    return np.array([(f.release_ns - f.sent_ns) / MS for f in fates if f.release_ns is not None])


def _check_mean(delays: np.ndarray, mean: float, std: float) -> None:
    """The sample mean within 5 standard errors (std / sqrt(n)) of the law's mean."""
    assert abs(float(delays.mean()) - mean) <= Z5 * std / math.sqrt(delays.size)


def _check_fraction(hits: np.ndarray, p: float) -> None:
    """A binomial share within 5 standard errors of p."""
    n = hits.size
    assert abs(float(np.count_nonzero(hits)) - n * p) <= Z5 * math.sqrt(n * p * (1.0 - p))


def _check_spread(delays: np.ndarray, std: float, kurtosis: float) -> None:
    """The sample standard deviation within 5 of its standard errors,
    SE(s) ~ std sqrt((kurtosis - 1) / (4 n)) (kurtosis: 4th central moment / std^4)."""
    se = std * math.sqrt((kurtosis - 1.0) / (4.0 * delays.size))
    assert abs(float(delays.std(ddof=1)) - std) <= Z5 * se


def test_uniform_jitter_is_u_0_scale_on_top_of_the_base_delay() -> None:
    s, base = 20.0, 5.0
    link = LinkModel(spec(base, "uniform", s, order="any"), 1, 0, 1)
    d = _delays_ms(link)
    assert link.mean_delay_ms == base + s / 2
    assert d.min() >= base and d.max() <= base + s
    _check_mean(d, base + s / 2, s / math.sqrt(12.0))
    _check_spread(d, s / math.sqrt(12.0), 1.8)
    _check_fraction(d <= base + s / 4, 0.25)


def test_normal_jitter_is_n_0_scale_clamped_at_zero_total_delay() -> None:
    """delay = max(0, base + s N(0, 1)): with base = s / 2 about 31 % of the draws clamp.
    Mean of the clamped law: base Phi(b) + s phi(b), b = base / s."""
    s, base = 20.0, 10.0
    link = LinkModel(spec(base, "normal", s, order="any"), 1, 0, 1)
    d = _delays_ms(link)
    b = base / s
    cdf = 0.5 * (1.0 + math.erf(b / math.sqrt(2.0)))
    pdf = math.exp(-0.5 * b * b) / math.sqrt(2.0 * math.pi)
    mean = base * cdf + s * pdf
    second = (base * base + s * s) * cdf + base * s * pdf  # E[max(0, base + s N)^2]
    std = math.sqrt(second - mean * mean)
    assert d.min() == 0.0  # a negative total delay is clamped at zero
    _check_fraction(d == 0.0, 1.0 - cdf)
    _check_mean(d, mean, std)
    assert link.mean_delay_ms == pytest.approx(mean, rel=1e-12)
    # the spread of the unclamped part: among draws above the base, base + s |N| (half-normal)
    upper = d[d > base] - base
    half_std = s * math.sqrt(1.0 - 2.0 / math.pi)
    _check_mean(upper, s * math.sqrt(2.0 / math.pi), half_std)
    _check_fraction(d > base + s, 0.5 * math.erfc(1.0 / math.sqrt(2.0)))


def test_normal_jitter_far_from_zero_keeps_its_mean_and_sigma() -> None:
    s, base = 4.0, 40.0  # 10 sigma from the clamp
    link = LinkModel(spec(base, "normal", s, order="any"), 2, 0, 1)
    d = _delays_ms(link)
    assert link.mean_delay_ms == pytest.approx(base, rel=1e-12)
    _check_mean(d, base, s)
    _check_spread(d, s, 3.0)


def test_exponential_jitter_has_mean_scale() -> None:
    s, base = 20.0, 5.0
    link = LinkModel(spec(base, "exponential", s, order="any"), 1, 0, 1)
    d = _delays_ms(link)
    assert link.mean_delay_ms == base + s
    assert d.min() >= base
    _check_mean(d, base + s, s)
    _check_spread(d, s, 9.0)
    _check_fraction(d - base > s, math.exp(-1.0))


@pytest.mark.parametrize("shape", [3.0, 6.0])
def test_pareto_jitter_is_scale_times_lomax(shape: float) -> None:
    """s Lomax(shape): P(J > j) = (1 + j / s)^-shape, mean s / (shape - 1),
    variance s^2 shape / ((shape - 1)^2 (shape - 2))."""
    s, base = 20.0, 5.0
    link = LinkModel(
        LinkSpec(DelaySpec("fixed", (base,)), JitterSpec("pareto", s, shape), 0.0, "any"), 4, 0, 1
    )
    d = _delays_ms(link)
    mean = s / (shape - 1.0)
    std = s * math.sqrt(shape / ((shape - 1.0) ** 2 * (shape - 2.0)))
    assert link.mean_delay_ms == pytest.approx(base + mean, rel=1e-15)
    assert d.min() >= base
    _check_mean(d, base + mean, std)
    for j in (0.1 * s, s, 3.0 * s):  # the body and the tail of the law
        _check_fraction(d - base > j, (1.0 + j / s) ** -shape)


def test_pareto_mean_is_infinite_for_a_tail_index_of_one_or_less() -> None:
    for shape in (0.5, 1.0):
        link = LinkModel(
            LinkSpec(DelaySpec("fixed", (5.0,)), JitterSpec("pareto", 20.0, shape), 0.0, "any"),
            0,
            0,
            1,
        )
        assert link.mean_delay_ms == math.inf
    assert LinkModel(spec(7.0), 0, 0, 1).mean_delay_ms == 7.0  # no jitter: the base delay


def test_lost_messages_take_their_jitter_draw_too() -> None:
    """The k-th message of a link sees the same draws whatever the loss: the delivered
    messages of a lossy link are released exactly as on the loss-free link."""
    clean = LinkModel(spec(5.0, "exponential", 20.0, order="any"), 9, 1, 2)
    lossy = LinkModel(spec(5.0, "exponential", 20.0, loss=0.4, order="any"), 9, 1, 2)
    a = [clean.schedule(k * MS) for k in range(2000)]
    b = [lossy.schedule(k * MS) for k in range(2000)]
    assert [f.seq for f in b] == list(range(2000))
    kept = [(x.release_ns, y.release_ns) for x, y in zip(a, b, strict=True) if not y.lost]
    assert 1000 < len(kept) < 1400
    assert all(x == y for x, y in kept)
    assert all(f.lost == (f.release_ns is None) for f in b)


def test_fifo_push_back_ignores_lost_messages() -> None:
    """A lost message holds nothing back: the next one is pushed back only to the last
    release of a delivered message."""
    link = LinkModel(spec(10.0, "uniform", 50.0, loss=0.5, order="fifo"), 5, 0, 1)
    free = LinkModel(spec(10.0, "uniform", 50.0, loss=0.5, order="any"), 5, 0, 1)
    last: int | None = None
    for k in range(500):
        got = link.schedule(k * MS)
        raw = free.schedule(k * MS)
        assert got.lost == raw.lost
        if raw.release_ns is None:
            continue
        expect = raw.release_ns if last is None else max(raw.release_ns, last)
        assert got.release_ns == expect
        last = expect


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


def test_delay_line_breaks_ties_by_push_order_not_by_the_items() -> None:
    """Items never compare (dicts cannot): ties keep the order they were pushed in."""
    line: DelayLine[dict[str, int]] = DelayLine()
    items = [{"k": 3}, {"k": 1}, {"k": 2}]
    for item in items:
        line.push(50, item)
    line.push(40, {"k": 0})
    assert [item["k"] for _, item in line.pop_due(50)] == [0, 3, 1, 2]


def test_link_tally_counts_per_link_and_summarizes_realized_delays() -> None:
    links = {
        (0, 1): LinkModel(spec(10.0, "uniform", 4.0), 0, 0, 1),
        (1, 0): LinkModel(spec(DelaySpec("fixed", (3.0,))), 0, 1, 0),
    }
    tally = LinkTally(links)
    for lost in (False, True, False, False, True):
        tally.on_sent((0, 1), lost)
    tally.on_sent((2, 0), False)  # not a link of this tally: ignored
    for d in (10.0, 12.0, 14.0):
        tally.on_delivered((0, 1), d)
    tally.on_delivered((0, 2), 1.0)  # ignored too
    stat01, stat10 = tally.summary()
    assert stat01 == {
        "from": 0,
        "to": 1,
        "configured_mean_ms": 12.0,  # base + E[U(0, 4)]
        "base_delay_ms": 10.0,
        "sent": 5,
        "delivered": 3,
        "lost": 2,
        "measured_mean_ms": 12.0,
        "measured_p50_ms": 12.0,
        "measured_p99_ms": pytest.approx(10.0 + 4.0 * 0.99),
    }
    # a link that carried nothing: zero counts (not missing), no measured delays
    assert stat10 == {
        "from": 1,
        "to": 0,
        "configured_mean_ms": 3.0,
        "base_delay_ms": 3.0,
        "sent": 0,
        "delivered": 0,
        "lost": 0,
        "measured_mean_ms": None,
        "measured_p50_ms": None,
        "measured_p99_ms": None,
    }


def test_link_tally_of_no_links_summarizes_to_nothing() -> None:
    tally = LinkTally({})
    tally.on_sent((0, 1), True)
    tally.on_delivered((0, 1), 5.0)
    assert tally.summary() == []


def test_uniform_and_normal_base_delays_follow_their_parameters() -> None:
    uniform = [LinkModel(spec(DelaySpec("uniform", (10.0, 20.0))), s, 0, 1) for s in range(100)]
    u = np.array([m.base_delay_ms for m in uniform])
    assert u.min() >= 10.0 and u.max() <= 20.0 and u.max() - u.min() > 9.0
    normal = [LinkModel(spec(DelaySpec("normal", (50.0, 10.0))), s, 0, 1) for s in range(400)]
    n = np.array([m.base_delay_ms for m in normal])
    assert len(set(n.tolist())) == 400  # drawn, not one of the two parameters
    assert abs(n.mean() - 50.0) < 4 * 10.0 / math.sqrt(400)
    assert 8.0 < n.std() < 12.0
    near_zero = [LinkModel(spec(DelaySpec("normal", (0.0, 0.1))), s, 0, 1) for s in range(50)]
    z = [m.base_delay_ms for m in near_zero]
    assert min(z) == 0.0 and 0.0 < max(z) < 1.0  # clamped at zero, not above


def test_messages_take_exactly_their_loss_then_jitter_draws() -> None:
    """The k-th message's delay is base + round(jitter draw in ns), from the link's own
    message stream: one uniform loss draw, then one jitter draw, per message (drawn
    DRAWS at a time by the link: 700 messages take that buffer across three refills)."""
    link = LinkModel(spec(5.0, "uniform", 40.0, loss=0.3), 7, 2, 1)
    rng = np.random.default_rng(np.random.SeedSequence([7, STREAM_LINK_MESSAGES, 2, 1]))
    assert 2 * DRAWS < 2 * 700
    for k in range(700):
        lost = float(rng.random()) < 0.3
        jitter_ns = round(float(rng.uniform(0.0, 40.0)) * 1e6)
        fate = link.schedule(k * 100 * MS)  # far apart: fifo never pushes back
        assert fate.sent_ns == k * 100 * MS and fate.lost is lost
        if not lost:
            assert fate.release_ns == k * 100 * MS + 5 * MS + jitter_ns


def test_no_jitter_takes_no_draw_whatever_its_scale() -> None:
    link = LinkModel(spec(3.0, "none", 25.0, loss=0.5), 1, 0, 1)
    rng = np.random.default_rng(np.random.SeedSequence([1, STREAM_LINK_MESSAGES, 0, 1]))
    for k in range(3 * DRAWS + 7):  # one loss draw each, across refills of the buffer
        fate = link.schedule(k * MS)
        assert fate.lost is (float(rng.random()) < 0.5)
        assert fate.lost or fate.release_ns == k * MS + 3 * MS
    assert link.mean_delay_ms == 3.0


def test_clamped_normal_jitter_mean_for_small_and_zero_scales() -> None:
    half = LinkModel(spec(0.0, "normal", 0.5), 0, 0, 1)
    assert half.mean_delay_ms == pytest.approx(0.5 / math.sqrt(2.0 * math.pi), rel=1e-12)
    none = LinkModel(spec(2.0, "normal", 0.0), 0, 0, 1)
    assert none.mean_delay_ms == 2.0


def test_expected_delays_are_the_models_own_fifo_and_clamp_included() -> None:
    period = 20_000_000  # one message per 20 ms tick
    base = DelaySpec("fixed", (10.0,))
    # no jitter: one constant delay, no draws
    const = LinkModel(LinkSpec(base, JitterSpec("none", 0.0, 2.0), 0.0, "fifo"), 1, 0, 1)
    assert const.expected_delays_ms(period).tolist() == [10.0]
    # uniform jitter, any order: the analytic mean b + s/2 (no push-back)
    uni = LinkModel(LinkSpec(base, JitterSpec("uniform", 40.0, 2.0), 0.0, "any"), 1, 0, 1)
    d = uni.expected_delays_ms(period, 20_000)
    assert d.mean() == pytest.approx(uni.mean_delay_ms, abs=0.5)  # 40 / sqrt(12 * 20000) ~ 0.08
    # heavy jitter in FIFO order: a message waits behind an earlier, slower one, so the
    # model alone delays more than its configured mean (the analysis used to report this
    # as an emulation error)
    spec = LinkSpec(base, JitterSpec("exponential", 60.0, 2.0), 0.0, "fifo")
    fifo = LinkModel(spec, 3, 2, 5)
    d = fifo.expected_delays_ms(period, 5000)
    assert d.mean() > fifo.mean_delay_ms + 10.0
    assert np.all(np.diff(np.arange(d.size) * 20.0 + d) >= -1e-9)  # released in order
    # the twin draws what the link itself draws for the same messages, and leaves it alone
    live = LinkModel(spec, 3, 2, 5)
    got = []
    for k in range(200):
        r = live.schedule(k * period).release_ns
        assert r is not None
        got.append((r - k * period) * 1e-6)
    assert fifo.expected_delays_ms(period, 200) == pytest.approx(got, abs=1e-9)
    assert fifo.schedule(0).release_ns == LinkModel(spec, 3, 2, 5).schedule(0).release_ns
    # no jitter (dist none, whatever its scale; or a scale of 0): the constant, with no
    # draws, also on a link that loses everything (no message to draw a delay from)
    for jit in (JitterSpec("none", 5.0, 2.0), JitterSpec("normal", 0.0, 2.0)):
        lossy = LinkModel(LinkSpec(base, jit, 1.0, "any"), 1, 0, 1)
        assert lossy.expected_delays_ms(period).tolist() == [10.0]
    # a jitter of 1 ms is a jitter (drawn), and the twin has the link's netem.scale
    one = LinkModel(LinkSpec(base, JitterSpec("uniform", 1.0, 2.0), 0.0, "any"), 1, 0, 1)
    d = one.expected_delays_ms(period, 2000)
    assert d.min() >= 10.0 and d.max() <= 11.0 and d.max() - d.min() > 0.9
    scaled = LinkModel(uni.spec, 1, 0, 1, scale=2.0)
    assert scaled.expected_delays_ms(period, 300) == pytest.approx(
        2.0 * uni.expected_delays_ms(period, 300),
        abs=2e-6,  # release instants are whole ns
    )
    # the first ones delivered are the first to arrive: in FIFO order the first sent, in
    # any order not (a short delay sent later overtakes a long one)
    assert fifo.expected_delays_ms(period, 200, 150).tolist() == got[:150]
    heavy = LinkModel(LinkSpec(base, JitterSpec("exponential", 100.0, 2.0), 0.0, "any"), 3, 0, 1)
    every = heavy.expected_delays_ms(period, 300)
    arrival = np.arange(300) * 20.0 + every
    first = heavy.expected_delays_ms(period, 300, 250)
    assert sorted(first.tolist()) == sorted(every[np.argsort(arrival, kind="stable")][:250])
    assert first.tolist() != every[:250].tolist()  # not the first ones sent


def _analysis_of(*sets: str) -> dict[str, Any]:
    """The analysis of a recorded simulation of the hexagon with ``sets``."""
    import io

    from delayfleet.analysis.reader import read_stream
    from delayfleet.analysis.report import analyze
    from tests.conftest import run_recorded

    _, data = run_recorded(hexagon(*sets))
    return analyze(read_stream(io.BytesIO(data)))


def test_the_analysis_judges_the_emulation_against_the_model_not_its_configured_mean() -> None:
    report = _analysis_of(
        "run.duration_s=6",
        "netem.default.jitter.dist=pareto",
        "netem.default.jitter.scale_ms=20",
        "netem.default.jitter.shape=2.5",
    )
    ls = report["link_summary"]
    # heavy-tailed jitter in FIFO order: measured - configured is the model's own queueing
    assert ls["max_abs_mean_error_ms"] > 5.0
    # the simulator emulates exactly: measured = what the model gives, to the rounding
    assert ls["max_abs_emulation_error_ms"] < 1e-6
    row = report["links"][0]
    assert row["expected_mean_ms"] > row["configured_mean_ms"]
    assert row["expected_p99_ms"] >= row["expected_p50_ms"]


def test_without_fifo_the_emulation_is_judged_on_the_states_delivered_by_the_end() -> None:
    """With ``order = "any"`` the states left in flight at the end are the long delays, not
    the last ones sent: the model's first to arrive are compared, and the exact simulator
    shows no emulation error (the first ones sent gave up to 9 ms)."""
    from delayfleet.analysis.report import format_summary

    report = _analysis_of(
        "run.duration_s=3",
        "netem.default.jitter.dist=exponential",
        "netem.default.jitter.scale_ms=100",
        "netem.default.order=any",
        "control.solver=closed_form",
    )
    rows = [r for r in report["links"] if r["expected_mean_ms"] is not None]
    assert rows and all(r["delivered"] < r["sent"] for r in rows)  # some left in flight
    assert report["link_summary"]["max_abs_emulation_error_ms"] < 1e-6
    assert "worst link |measured - model| 0.00 ms" in format_summary(report)


def test_exact_delays_are_the_links_without_jitter_or_events() -> None:
    data = triangle_data()
    data["netem"] = {
        "default": {"delay_ms": 12.0},
        "link": [
            {"from": 0, "to": 1, "delay_ms": 30.0, "jitter": {"dist": "uniform", "scale_ms": 4.0}}
        ],
    }
    sc = parse_scenario(data)
    exact = exact_delays_ms(sc, build_links(sc))
    assert exact == {k: 12.0 for k in build_links(sc) if k != (0, 1)} and len(exact) == 5
    data["run"]["duration_s"] = 3.0
    data["netem"]["event"] = [{"at_s": 1.0, "duration_s": 1.0, "delay_ms": 5.0, "robot": 2}]
    one_robot = parse_scenario(data)  # every link to or from robot 2
    assert exact_delays_ms(one_robot, build_links(one_robot)) == {(1, 0): 12.0}
    data["netem"]["event"] = [{"at_s": 1.0, "duration_s": 1.0, "delay_ms": 5.0}]
    every_link = parse_scenario(data)
    assert exact_delays_ms(every_link, build_links(every_link)) == {}


def test_a_seed_of_2_to_the_32_or_more_shares_no_stream_with_a_smaller_one() -> None:
    """numpy splits a seed >= 2^32 into 32-bit words and drops trailing zero words, so
    [7 + 3 * 2^32, STREAM_START] was [7, 3, 1, 0]: seed 7's messages on link 1 -> 0. Seeds
    below 2^32 keep their entropy lists (every draw they gave)."""
    from delayfleet.scenario import STREAM_LINK_MESSAGES, STREAM_START, seed_entropy

    def state(words: list[int]) -> list[int]:
        return [int(x) for x in np.random.SeedSequence(words).generate_state(4)]

    assert seed_entropy(7, STREAM_START) == [7, STREAM_START]
    assert seed_entropy(2**32 - 1, STREAM_LINK_MESSAGES, 1, 0) == [2**32 - 1, 3, 1, 0]
    wide = state(seed_entropy(7 + 3 * 2**32, STREAM_START))
    assert wide != state(seed_entropy(7, 3, 1, 0)) and STREAM_LINK_MESSAGES == 3
    big = 2**63 - 1
    lists = {
        tuple(state(seed_entropy(s, k, *link)))
        for s in (0, 7, 2**32 - 1, 2**32, 7 + 3 * 2**32, big)
        for k in (1, 2, 3, 4, 5)
        for link in ((), (0, 1), (1, 0), (3, 0))
    }
    assert len(lists) == 6 * 5 * 4  # every one distinct
