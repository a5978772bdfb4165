"""A scripted network event in a real fleet: the relay process runs the simulator's link
models, so a partition loses exactly the messages sent during it on the links it hits."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from delayfleet.analysis.reader import read_log
from delayfleet.analysis.report import analyze
from tests.fleet.conftest import Fleet, short

pytestmark = pytest.mark.timeout(180)


def test_a_partition_in_a_fleet_loses_exactly_what_was_sent_during_it(
    tmp_path: Path, no_orphans: list[str]
) -> None:
    sc = short(
        "partition",
        "run.duration_s=5",
        "control.solver=closed_form",
        "netem.event=[{ at_s = 1.5, duration_s = 1.5, robot = 2, partition = true },"
        " { at_s = 3.0, duration_s = 1.0, links = [[0, 1]], delay_ms = 300.0 }]",
    )
    fleet = Fleet(sc, tmp_path / "partition.mcap")
    no_orphans.append(fleet.run_id)
    res = fleet.start().join(120)
    log = read_log(res.out)
    ev = log.link_events
    assert ev is not None
    t_sent = (ev.sent_ns - log.info["t0_ns"]) * 1e-9
    hit = (ev.src == 2) | (ev.dst == 2)
    during = hit & (t_sent >= 1.5) & (t_sent < 3.0)
    assert np.count_nonzero(during) > 10 * 50  # 10 links, 50 Hz, 1.5 s (some slack)
    # the rule itself, message by message: lost if and only if sent in the partition
    assert np.array_equal(ev.lost, during)
    report = analyze(log)
    part, slow = report["network_events"]
    assert part["links"] == 10 and part["lost"] == part["sent"] == np.count_nonzero(during)
    assert slow["links"] == 1 and slow["lost"] == 0
    # the added delay: messages 0 -> 1 sent during the second event were scheduled 300 ms
    # later than the link's base delay (120 ms)
    on01 = (ev.src == 0) & (ev.dst == 1) & ~ev.lost
    sched_ms = (ev.scheduled_ns[on01] - ev.sent_ns[on01]) * 1e-6
    # (robot 0 ticks on the event's edges, 3.0 s and 4.0 s after t0; the log's stamps are
    # float64 ns, 256 ns apart at today's epoch: the messages within 1 us of an edge are
    # left out of the comparison)
    ts = t_sent[on01]
    clear = (np.abs(ts - 3.0) > 1e-6) & (np.abs(ts - 4.0) > 1e-6)
    in_event = clear & (ts >= 3.0) & (ts < 4.0)
    assert np.count_nonzero(in_event) >= 40
    assert np.all(sched_ms[in_event] >= 420.0 - 1e-3)
    assert np.allclose(sched_ms[clear & (ts < 3.0)], 120.0, atol=1e-3)
