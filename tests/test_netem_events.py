"""Scripted network events (``[[netem.event]]``): validation, the link models and relay
core (the code the simulator and the fleet's relay share), the simulator, the analysis."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from delayfleet.analysis.metrics import event_window
from delayfleet.analysis.report import analyze_log, format_summary
from delayfleet.launch.sim import simulate
from delayfleet.netem.core import RelayCore
from delayfleet.netem.links import build_links
from delayfleet.scenario import load_scenario, parse_scenario
from delayfleet.world.recorder import Recorder
from tests.conftest import issue_map, issues_of, triangle_data

T0 = 1_000_000_000_000  # an arbitrary t0 [ns]
MS = 1_000_000


def _with_events(*events: dict[str, Any], delay_ms: float = 40.0) -> dict[str, Any]:
    data = triangle_data()
    data["netem"] = {"default": {"delay_ms": delay_ms}, "event": list(events)}
    return data


def _relay(*events: dict[str, Any], delay_ms: float = 40.0) -> RelayCore[str]:
    core: RelayCore[str] = RelayCore(
        build_links(parse_scenario(_with_events(*events, delay_ms=delay_ms)))
    )
    core.begin(T0)
    return core


def _send_every_10ms(core: RelayCore[str], until_ms: int) -> None:
    for k in range(until_ms // 10):
        core.offer(0, T0 + k * 10 * MS, f"m{k}")


def test_a_partition_loses_every_message_sent_during_it_and_nothing_else() -> None:
    core = _relay({"at_s": 0.1, "duration_s": 0.05, "robot": 0, "partition": True})
    _send_every_10ms(core, 300)
    core.due(T0 + 10**10)
    events = core.take_events()
    for src, dst, _seq, sent, sched, _rel in events:
        during = T0 + 100 * MS <= sent < T0 + 150 * MS
        assert (sched is None) == during, (src, dst, sent)
    assert sum(e[4] is None for e in events) == 2 * 5  # two links out of robot 0, 5 messages


def test_added_delay_and_jitter_only_inside_the_span_and_only_on_the_links_hit() -> None:
    core = _relay(
        {"at_s": 0.1, "duration_s": 0.1, "links": [[0, 1]], "delay_ms": 200.0, "jitter_ms": 5.0},
        delay_ms=40.0,
    )
    _send_every_10ms(core, 400)
    core.due(T0 + 10**10)
    for src, dst, _seq, sent, sched, _rel in core.take_events():
        assert sched is not None  # no loss here
        delay = (sched - sent) / MS
        during = T0 + 100 * MS <= sent < T0 + 200 * MS
        if (src, dst) == (0, 1) and during:
            assert 240.0 <= delay <= 245.0
        elif (src, dst) == (0, 2) or sent < T0 + 100 * MS:
            assert delay == 40.0
        else:  # fifo: after the event, 0 -> 1 drains behind the delayed messages
            assert delay >= 40.0


def test_event_loss_is_bernoulli_and_overlaps_combine() -> None:
    core = _relay(
        {"at_s": 0.0, "duration_s": 100.0, "loss": 0.5},
        {"at_s": 0.0, "duration_s": 100.0, "loss": 0.5, "delay_ms": 10.0},
        {"at_s": 0.0, "duration_s": 100.0, "delay_ms": 5.0},
    )
    _send_every_10ms(core, 40_000)
    core.due(T0 + 10**12)
    events = core.take_events()
    lost = np.array([e[4] is None for e in events])
    assert lost.mean() == pytest.approx(0.75, abs=0.02)  # 1 - (1 - 0.5)^2
    delays = {(e[4] - e[3]) / MS for e in events if e[4] is not None}
    assert min(delays) == 55.0  # the added delays add up: 40 + 10 + 5


def test_events_leave_every_other_message_its_draws() -> None:
    base = triangle_data()
    base["netem"] = {
        "default": {
            "delay_ms": 40.0,
            "jitter": {"dist": "uniform", "scale_ms": 20.0},
            "loss": 0.2,
            "order": "any",
        }
    }
    with_ev = {
        **base,
        "netem": {
            **base["netem"],
            "event": [{"at_s": 0.1, "duration_s": 0.1, "loss": 0.9, "jitter_ms": 3.0}],
        },
    }
    a = build_links(parse_scenario(base))[(0, 1)]
    b = build_links(parse_scenario(with_ev))[(0, 1)]
    b.begin(T0)
    for k in range(100):
        sent = T0 + k * 10 * MS
        fa, fb = a.schedule(sent), b.schedule(sent)
        if not T0 + 100 * MS <= sent < T0 + 200 * MS:
            assert fa == fb


def test_events_wait_for_t0() -> None:
    core: RelayCore[str] = RelayCore(
        build_links(
            parse_scenario(_with_events({"at_s": 0.0, "duration_s": 1.0, "partition": True}))
        )
    )
    core.offer(0, T0, "before t0 is known")
    assert core.pending == 2
    # and add nothing: released at exactly the link's delay
    assert [r.scheduled_ns for r in core.due(T0 + 10**10)] == [T0 + 40 * MS] * 2


@pytest.mark.parametrize(
    ("event", "path", "text"),
    [
        ({"at_s": 1.0, "duration_s": 1.0}, "netem.event[0]", "does nothing"),
        ({"duration_s": 1.0, "partition": True}, "netem.event[0].at_s", "required"),
        (
            {"at_s": 1.0, "duration_s": 0.0, "partition": True},
            "netem.event[0].duration_s",
            "(0, 1000000]",
        ),
        ({"at_s": 1.0, "duration_s": 1.0, "loss": 1.5}, "netem.event[0].loss", "[0, 1]"),
        (
            {"at_s": 1.0, "duration_s": 1.0, "partition": True, "robot": 3},
            "netem.event[0].robot",
            "3 robots",
        ),
        (
            {"at_s": 1.0, "duration_s": 1.0, "partition": True, "robot": 1, "links": [[0, 1]]},
            "netem.event[0].links",
            "not both",
        ),
        (
            {"at_s": 1.0, "duration_s": 1.0, "partition": True, "links": [[0, 0]]},
            "netem.event[0].links[0]",
            "not a directed link",
        ),
        (
            {"at_s": 1.0, "duration_s": 1.0, "partition": True, "links": "some"},
            "netem.event[0].links",
            '"all"',
        ),
        (
            {"at_s": 1.0, "duration_s": 1.0, "partition": True, "kind": "x"},
            "netem.event[0].kind",
            "unknown key",
        ),
    ],
)
def test_bad_events_are_reported_with_their_key(
    event: dict[str, Any], path: str, text: str
) -> None:
    assert text in issue_map(issues_of(_with_events(event)))[path]


def test_an_event_after_the_run_is_a_warning_and_the_analysis_says_it_did_not_happen(
    tmp_path: Path,
) -> None:
    """Not refused: a log's resolved scenario must parse as it ran (e.g. the partition
    scenario run for 10 s with --set run.duration_s=10, its event at 30 s)."""
    from delayfleet.scenario.advice import event_warnings

    sc = load_scenario("partition", ["run.duration_s=2", "control.solver=closed_form"])
    assert event_warnings(sc) == [
        "netem.event[0] starts at 30 s, at or after the run's end (run.duration_s = 2 s): "
        "it never happens"
    ]
    assert event_warnings(load_scenario("partition")) == []
    path = tmp_path / "short.mcap"
    with Recorder(path) as rec:
        simulate(sc, rec)
    report = analyze_log(path)
    (ne,) = report["network_events"]
    assert ne["happened"] is False
    assert "30-34 s partition of robot 2: did not happen (it starts after the run's end)" in (
        format_summary(report)
    )


def test_events_round_trip_through_the_resolved_toml() -> None:
    sc = parse_scenario(
        _with_events(
            {"at_s": 0.2, "duration_s": 0.3, "links": [[1, 0]], "delay_ms": 50.0},
            {"at_s": 0.5, "duration_s": 0.1, "robot": 2, "partition": True},
        )
    )
    from delayfleet.scenario import read_toml

    assert parse_scenario(read_toml(sc.to_toml(), "x")) == sc
    assert [e.describe() for e in sc.netem.events] == [
        "+50 ms delay on 1->0",
        "partition of robot 2",
    ]


def test_event_window_before_during_after_and_recovery() -> None:
    t = np.arange(0.0, 10.0, 0.5)
    err = np.where((t > 4.0) & (t < 7.0), 0.05, 0.005)  # disturbed after 4 s until 7 s
    w = event_window(t, err, at_s=4.0, duration_s=2.0)
    assert (w.error_at_start_m, w.before_max_m, w.during_max_m) == (0.005, 0.005, 0.05)
    assert w.after_max_m == 0.05 and w.time_to_recover_s == 1.0  # back at 7 s, the end is 6 s
    never = event_window(t, np.where(t > 4.0, 0.05, 0.005), 4.0, 2.0)
    assert never.time_to_recover_s is None


def test_the_simulator_honours_a_partition_and_the_analysis_lists_it(tmp_path: Path) -> None:
    sc = load_scenario(
        "partition",
        [
            "run.duration_s=4",
            "netem.event=[{at_s = 1.0, duration_s = 1.5, robot = 2, partition = true}, {at_s = 2.5, duration_s = 1.0, links = [[0, 1]], delay_ms = 300.0}]",
            "control.solver=closed_form",
        ],
    )
    path = tmp_path / "p.mcap"
    with Recorder(path) as rec:
        simulate(sc, rec)
    report = analyze_log(path)
    part, slow = report["network_events"]
    assert part["links"] == 10 and part["sent"] == 10 * 75 and part["lost"] == part["sent"]
    assert slow["links"] == 1 and slow["lost"] == 0 and slow["sent"] == 50
    assert part["during_max_m"] is not None and part["end_s"] == 2.5
    # the added delay shows in the measured link delays
    link01 = next(r for r in report["links"] if (r["from"], r["to"]) == (0, 1))
    assert link01["measured_p99_ms"] == pytest.approx(420.0, abs=1.0)  # 120 ms + 300 ms
    # ... and in the event's own entry: the model's delay during it and before it
    assert slow["delay_mean_ms"] == pytest.approx(420.0, abs=1e-3)
    assert slow["delay_before_mean_ms"] == pytest.approx(120.0, abs=1e-3)
    assert part["delay_mean_ms"] is None  # every message lost
    assert "mean delay 120.0 ms before, 420.0 ms during" in format_summary(report)
    assert (
        "network    1-2.5 s partition of robot 2 (10 links, 750 of 750 messages lost)"
        in format_summary(report)
    )
    # the worst-link figures judge only the links no event hits (0 -> 1's 300 ms spike is
    # the event's, not an emulation error), and say so
    hit = {(r["from"], r["to"]) for r in report["links"] if r["hit_by_events"]}
    assert len(hit) == 11 and (0, 1) in hit
    assert report["link_summary"]["hit_by_events"] == 11
    assert report["link_summary"]["max_abs_mean_error_ms"] < 1e-5  # ns rounding, not 300 ms
    assert "leave out the 11 link(s) that scripted events hit" in format_summary(report)


def _fates(*events: dict[str, Any], n: int = 400) -> list[tuple[int, int | None]]:
    """(sent, scheduled) of ``n`` messages on link 0 -> 1, one every ms from t0."""
    data = _with_events(*events)
    data["netem"]["default"]["order"] = "any"
    link = build_links(parse_scenario(data))[(0, 1)]
    link.begin(T0)
    return [(f.sent_ns, f.release_ns) for f in (link.schedule(T0 + k * MS) for k in range(n))]


def test_event_jitter_is_uniform_over_its_whole_span() -> None:
    fates = _fates({"at_s": 0.0, "duration_s": 10.0, "jitter_ms": 0.5}, n=4000)
    added = np.array([(r - s) / MS - 40.0 for s, r in fates if r is not None])
    assert len(added) == 4000  # no loss
    assert added.min() >= 0.0 and added.max() <= 0.5
    assert added.min() < 0.01 and added.max() > 0.49  # the whole of [0, 0.5] ms
    assert added.mean() == pytest.approx(0.25, abs=0.01)  # U[0, 0.5]: mean 0.25 (sd 0.0023)


def test_an_event_that_draws_nothing_leaves_the_others_their_draws() -> None:
    lossy = {"at_s": 0.0, "duration_s": 10.0, "loss": 0.5, "jitter_ms": 2.0}
    alone = _fates(lossy)
    # a delay-only event before it draws no random number: the lossy one's fates are the
    # same, each 3 ms later
    with_delay = _fates({"at_s": 0.0, "duration_s": 10.0, "delay_ms": 3.0}, lossy)
    assert [(s, None if r is None else r - 3 * MS) for s, r in with_delay] == alone
    assert 0 < sum(r is None for _, r in alone) < len(alone)


@pytest.mark.parametrize("early_first", [True, False])
def test_events_act_whatever_their_order_in_the_file(early_first: bool) -> None:
    early = {"at_s": 0.0, "duration_s": 0.1, "delay_ms": 5.0}
    late = {"at_s": 0.2, "duration_s": 0.1, "delay_ms": 7.0}
    fates = _fates(*((early, late) if early_first else (late, early)))
    added = {s - T0: (r - s) / MS - 40.0 for s, r in fates if r is not None}
    assert added[50 * MS] == 5.0 and added[250 * MS] == 7.0 and added[150 * MS] == 0.0


def test_an_event_spans_from_its_start_to_just_before_its_end_to_the_nanosecond() -> None:
    data = _with_events({"at_s": 1.0, "duration_s": 1.0, "partition": True})
    link = build_links(parse_scenario(data))[(0, 1)]
    link.begin(T0)
    s = 1_000_000_000
    fates = {dt: link.schedule(T0 + dt).release_ns for dt in (s - 1, s, 2 * s - 1, 2 * s)}
    assert [r is None for r in fates.values()] == [False, True, True, False]


def test_event_draws_are_the_same_in_every_run_of_a_scenario() -> None:
    ev = {"at_s": 0.0, "duration_s": 10.0, "loss": 0.3, "jitter_ms": 4.0}
    assert _fates(ev) == _fates(ev)


def test_an_event_that_never_happens_hits_no_link(tmp_path: Path) -> None:
    """partition's cut starts at 30 s: in a 3 s run it never happens, and no link counts
    as hit by it (the summary said the worst-link figures left out its 10 links)."""
    sc = load_scenario("partition", ["run.duration_s=3", "world.record_hz=10"])
    path = tmp_path / "short.mcap"
    with Recorder(path) as rec:
        simulate(sc, rec)
    report = analyze_log(path)
    assert report["link_summary"]["hit_by_events"] == 0
    assert not any(r["hit_by_events"] for r in report["links"])
    assert "scripted events hit" not in format_summary(report)
    assert report["network_events"][0]["happened"] is False


def test_an_event_shorter_than_a_nanosecond_leaves_every_link_in_the_figures() -> None:
    """It hits no message (the validator says so): its links are judged as any other's,
    and its line says it did not happen (all 30 links were left out of the worst-link
    figures, which read n/a)."""
    import io

    from delayfleet.analysis.reader import read_stream
    from delayfleet.analysis.report import analyze, format_summary
    from tests.conftest import hexagon, run_recorded

    ev = "netem.event=[{ at_s = 1.0, duration_s = 1e-10, loss = 0.5 }]"
    sc = hexagon("run.duration_s=2", "control.solver=closed_form", ev)
    report = analyze(read_stream(io.BytesIO(run_recorded(sc)[1])))
    assert report["link_summary"]["hit_by_events"] == 0
    err = report["link_summary"]["max_abs_mean_error_ms"]
    assert err is not None and err < 1e-3  # every link judged (exact: ns rounding only)
    (ne,) = report["network_events"]
    assert ne["happened"] is False
    assert "did not happen (it lasts less than the relay's 1 ns)" in format_summary(report)
    # and nothing is measured of it: no recovery of 0 s (a sweep's median read it so)
    window = [ne[k] for k in ("ended", "during_max_m", "after_max_m", "time_to_recover_s")]
    assert window == [False, None, None, None] and ne["settled_at_start"] is None


def test_an_event_whose_span_before_reaches_the_start_says_so_not_that_it_starts_with_it() -> None:
    """An event at 0.5 s lasting 1 s, the robots not at the shape yet: its span before
    (as long as the event) reaches back past the run's start, so it has nothing to recover
    to; its line said "it starts with the run", of an event that does not."""
    import io

    from delayfleet.analysis.reader import read_stream
    from delayfleet.analysis.report import analyze
    from tests.conftest import hexagon, run_recorded

    ev = "netem.event=[{ at_s = 0.5, duration_s = 1.0, robot = 2, partition = true }]"
    sc = hexagon("run.duration_s=2.5", "control.solver=closed_form", ev)
    report = analyze(read_stream(io.BytesIO(run_recorded(sc)[1])))
    (ne,) = report["network_events"]
    assert (ne["at_s"], ne["settled_at_start"], ne["time_to_recover_s"]) == (0.5, None, None)
    assert ne["before_max_m"] is not None  # measured: 0.5 s of it, the start's transient
    text = format_summary(report)
    assert "reaches back to the run's start, where the robots were not at the shape" in text
    assert "starts with the run" not in text
