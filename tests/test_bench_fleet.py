"""The fleet benchmark's pure parts: the ring scenario and the summary over rounds (the
fleets themselves are measured by ``delayfleet bench fleet``, never asserted on)."""

from __future__ import annotations

from typing import Any

from delayfleet.launch.bench_fleet import format_summary, ring_scenario, summarize


def test_the_ring_links_each_robot_to_its_nearest_three_on_each_side_at_the_rate() -> None:
    sc = ring_scenario(48, 20.0, rate_hz=20.0)
    assert sc.robots == 48 and sc.control.rate_hz == 20.0 and sc.control.passivity == "qp2"
    assert len(sc.netem.links) == 48 * 6
    assert {j for j, _ in sc.formation.neighbours(0)} == {1, 2, 3, 45, 46, 47}
    assert sc.netem.delivery == "tick" and sc.world.odom_rate_hz == 0
    # the smallest sizes bench fleet takes (-n 2 had no edge: "formation.edges: must not
    # be empty"): each robot linked to every other
    for n in (2, 3):
        small = ring_scenario(n, 1.0)
        assert {j for j, _ in small.formation.neighbours(0)} == set(range(1, n)), n


def _run(name: str, late: float, missed: float, queued: int = 0) -> dict[str, Any]:
    return {
        "name": name,
        "tick_late_ms": {"p50": 0.1, "p99": late},
        "missed_pct": missed,
        "relay_release_error_ms": {"p50": 0.0, "p99": None},
        "queued_at_end": queued,
    }


def test_the_summary_gives_median_and_range_per_fleet_in_first_seen_order() -> None:
    runs = [_run("ring of 48", 3.0, 0.1), _run("ring of 6", 1.0, 0.0), _run("ring of 48", 9.0, 0.3)]
    runs.append(_run("ring of 48", 4.0, 0.2, queued=5))
    rows = summarize(runs)
    assert [(r["name"], r["runs"]) for r in rows] == [("ring of 48", 3), ("ring of 6", 1)]
    r48 = rows[0]
    assert r48["tick late p99"] == {"median": 4.0, "min": 3.0, "max": 9.0}
    assert r48["missed ticks"] == {"median": 0.2, "min": 0.1, "max": 0.3}
    assert r48["queued at end"] == {"median": 0.0, "min": 0.0, "max": 5.0}
    assert r48["relay error p99"] is None and r48["filter p99"] is None  # absent figures
    table = format_summary(rows).splitlines()
    assert table[0].startswith("| fleet | runs | tick late p99 [ms] | missed ticks [%] |")
    assert "| ring of 48 | 3 | 4.00 (3.00 - 9.00) | 0.20 (0.10 - 0.30) | - |" in table[2]
