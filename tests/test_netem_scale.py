"""``netem.scale``: one knob that stretches every link's delay and jitter, overrides included."""

from __future__ import annotations

import pytest

from delayfleet.launch.sim import simulate
from delayfleet.netem.links import build_links
from delayfleet.scenario import load_scenario, parse_scenario
from tests.conftest import issue_map, issues_of, triangle_data


def _jittery(scale: float) -> dict[str, object]:
    data = triangle_data()
    data["netem"] = {
        "scale": scale,
        "default": {
            "delay_ms": {"uniform": [10.0, 50.0]},
            "jitter": {"dist": "exponential", "scale_ms": 5.0},
            "order": "any",  # fifo push-back depends on the send times, which do not scale
        },
        "link": [{"from": 0, "to": 1, "delay_ms": 120.0, "jitter": {"dist": "none"}}],
    }
    return data


@pytest.mark.parametrize("scale", [0.0, 0.5, 2.0, 7.25])
def test_scale_multiplies_base_delay_jitter_and_mean_of_every_link(scale: float) -> None:
    one = build_links(parse_scenario(_jittery(1.0)))
    scaled = build_links(parse_scenario(_jittery(scale)))
    assert one.keys() == scaled.keys()
    assert one[(0, 1)].base_delay_ms == 120.0  # the override is scaled as well
    for link, m1 in one.items():
        ms = scaled[link]
        assert ms.base_delay_ms == pytest.approx(scale * m1.base_delay_ms, rel=1e-12, abs=0)
        assert ms.mean_delay_ms == pytest.approx(scale * m1.mean_delay_ms, rel=1e-12, abs=0)
        for k in range(50):
            sent = k * 20_000_000
            d1 = m1.schedule(sent).release_ns
            ds = ms.schedule(sent).release_ns
            assert d1 is not None and ds is not None
            # the same draws, stretched
            # two roundings to ns of the unscaled delay, stretched
            assert ds - sent == pytest.approx(scale * (d1 - sent), abs=scale + 1)


def test_default_scale_is_one_and_leaves_the_links_unchanged() -> None:
    data = _jittery(1.0)
    del data["netem"]["scale"]  # type: ignore[attr-defined]
    sc = parse_scenario(data)
    assert sc.netem.scale == 1.0
    assert "scale = 1.0" in sc.to_toml()
    assert parse_scenario(_jittery(1.0)).digest() == sc.digest()
    assert parse_scenario(_jittery(2.0)).digest() != sc.digest()


@pytest.mark.parametrize(
    ("value", "text"), [(-0.5, "allowed: in [0, 100]"), (101.0, "in [0, 100]"), ("x", "number")]
)
def test_bad_scales_are_rejected_with_their_key(value: object, text: str) -> None:
    assert text in issue_map(issues_of(_jittery(value)))["netem.scale"]  # type: ignore[arg-type]


def test_scale_shows_in_the_measured_link_delays_of_a_simulation() -> None:
    base = load_scenario("hexagon", ["run.duration_s=2"])
    double = load_scenario("hexagon", ["run.duration_s=2", "netem.scale=2"])
    s1 = {(r["from"], r["to"]): r for r in simulate(base).link_stats}
    s2 = {(r["from"], r["to"]): r for r in simulate(double).link_stats}
    for link, r1 in s1.items():
        r2 = s2[link]
        assert r2["configured_mean_ms"] == pytest.approx(2 * r1["configured_mean_ms"])  # type: ignore[operator]
        assert r2["measured_mean_ms"] == pytest.approx(r2["configured_mean_ms"], abs=1e-6)
