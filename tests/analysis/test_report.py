"""The report of hand-made logs with known answers: sim logs and run-log extras."""

from __future__ import annotations

import io
import json

import numpy as np
import pytest

from delayfleet import channels
from delayfleet.analysis.compare import column_labels, compare_rows
from delayfleet.analysis.reader import read_stream
from delayfleet.analysis.report import Report, analyze, format_summary, report_json
from delayfleet.world.recorder import Recorder

from .conftest import T0_NS, to_bytes, write_triangle


def report_of(data: bytes) -> Report:
    return analyze(read_stream(io.BytesIO(data), "mem.mcap"))


def test_a_triangle_at_its_target_reports_zero_error_and_convergence() -> None:
    r = report_of(to_bytes(write_triangle))
    assert r["run"] == {
        "name": "tri",
        "mode": "sim",
        "passivity": "dtcbf",
        "robots": 3,
        "edges": 3,
        "duration_s": pytest.approx(1.0),
        "configured_duration_s": 1.0,
        "seed": 7,
        "hold": None,
        "solver": None,
        "rate_hz": 10.0,
        "h0": 0.02,
        "version": "test",
    }
    f = r["formation"]
    assert f["final_rms_error_m"] == pytest.approx(0.0, abs=1e-12)
    assert f["converged"] is True
    assert f["time_to_converge_s"] == 0.0
    assert f["diverged"] is False
    p = r["passivity"]
    assert p["energy_excess_max"] == pytest.approx(-0.02)
    assert p["bound_held"] is True
    assert p["h_min"] == pytest.approx(0.02 - 0.009)
    q = r["qp"]
    assert q["solves"] == 30
    assert q["failures"] == 0
    assert q["status_counts"] == {"active": 15, "inactive": 15}
    assert q["solve_time_us"]["p50"] == pytest.approx(5.5)
    flt = r["filter"]
    assert flt["active_fraction"] == 0.5
    assert flt["intervention_mean"] == pytest.approx(2.5)  # |(3, 4)| on every other tick
    assert flt["intervention_mean_per_robot"] == pytest.approx([2.5, 2.5, 2.5])
    # a sim log has no timing, no relay events, no counters
    assert r["timing"] == {"tick_late_ms": None, "missed_ticks": None, "odom_age_ms": None}
    assert r["netem"] is None
    assert r["messages"] == {"invalid": None, "invalid_by_role": None, "commands": None}
    assert r["stats"] is None
    assert r["recovered"] is False
    # links known only from /run/info: configured, nothing measured
    assert len(r["links"]) == 6
    assert r["links"][0]["configured_mean_ms"] == 10.0
    assert r["links"][0]["measured_mean_ms"] is None
    assert r["link_summary"]["source"] is None
    json.loads(report_json(r))  # strict JSON (no NaN)


def test_a_diverged_event_makes_the_run_diverged() -> None:
    def write(rec: Recorder) -> None:
        write_triangle(rec)
        rec.write(
            channels.EVENTS,
            {"t": 1.0, "kind": "diverged", "robot": None, "detail": "robot 2 is far"},
            T0_NS + 10**9,
        )

    r = report_of(to_bytes(write))
    assert r["formation"]["diverged"] is True
    assert r["formation"]["diverged_detail"] == "robot 2 is far"
    assert r["formation"]["converged"] is False
    assert r["events"]["counts"] == {"diverged": 1, "start": 1}
    assert "DIVERGED (robot 2 is far)" in format_summary(r)


def write_run_log(rec: Recorder) -> None:
    """The triangle as a distributed run: lateness, deliveries, relay events, counters."""
    write_triangle(rec, ticks=0, mode="run")
    for k in range(10):
        for r in range(3):
            msg = {
                "t": 0.1 * k,
                "robot": r,
                "tick": k,
                "u_hat": [0.0, 0.0],
                "u_t": [0.0, 0.0],
                "sigma": 0.0,
                "u": [0.0, 0.0],
                "h": 0.02,
                "status": "inactive",
                "solve_time_us": 2.0,
                "tick_late_ms": 0.1 * (k + 1),
                "missed_ticks": k // 5 + r,  # cumulative: robot r ends with 1 + r
                "odom_age_ms": 0.5 + r,  # robots 0, 1, 2: 0.5, 1.5, 2.5 ms
            }
            rec.write(channels.diag_topic(r), msg, T0_NS + k * 10**8)
            # robot r hears every other robot j with a delay of 10 (j + 1) + k ms
            src = [j for j in range(3) if j != r]
            rec.write(
                channels.DELIVERY.format(i=r),
                {
                    "t": 0.1 * k,
                    "robot": r,
                    "from": src,
                    "delay_ms": [10.0 * (j + 1) + k for j in src],
                },
                T0_NS + k * 10**8,
            )
    for seq in range(4):  # link 0 -> 1: 4 messages, the last lost; released 0.5 ms late
        sent = T0_NS + seq * 10**8
        lost = seq == 3
        rec.write(
            channels.LINK_EVENTS,
            {
                "t": seq * 0.1,
                "from": 0,
                "to": 1,
                "seq": seq,
                "sent_ns": sent,
                "scheduled_ns": None if lost else sent + 10_000_000,
                "released_ns": None if lost else sent + 10_500_000,
                "lost": lost,
            },
            sent,
        )
    for t, n in ((0.5, 1), (1.0, 3)):  # counters are cumulative: the last message counts
        rec.write(
            channels.STATS,
            {"t": t, "role": "agent-0", "counters": {"invalid": {"link/*/*": n}}},
            T0_NS + int(t * 1e9),
        )
    rec.write(
        channels.STATS,
        {"t": 1.0, "role": "world", "counters": {"invalid": {"cmd": 2, "diag": 1}, "steps": 10}},
        T0_NS + 10**9,
    )
    rec.write(channels.cmd_topic(0), {"t": 0.0, "robot": 0, "tick": 0, "u": [0.0, 0.0]}, T0_NS)


def test_run_log_extras_are_reported() -> None:
    r = report_of(to_bytes(write_run_log))
    assert r["run"]["mode"] == "run"
    late = r["timing"]["tick_late_ms"]
    assert late["p50"] == pytest.approx(0.55)
    assert late["max"] == pytest.approx(1.0)
    assert r["timing"]["missed_ticks"] == 1 + 2 + 3
    age = r["timing"]["odom_age_ms"]
    assert age["p50"] == pytest.approx(1.5) and age["max"] == pytest.approx(2.5)
    assert r["messages"]["invalid"] == 3 + 3
    assert r["messages"]["invalid_by_role"] == {"agent-0": 3, "world": 3}
    assert r["messages"]["commands"] == 1
    assert r["stats"]["world"] == {"invalid": {"cmd": 2, "diag": 1}, "steps": 10}
    links = {(x["from"], x["to"]): x for x in r["links"]}
    l01 = links[(0, 1)]
    assert l01["source"] == "delivery"
    assert l01["measured_mean_ms"] == pytest.approx(10.0 + 4.5)
    assert l01["measured_p50_ms"] == pytest.approx(14.5)
    assert l01["configured_mean_ms"] == 10.0
    # without /netem/link_stats the counts come from the relay's events (and deliveries)
    assert (l01["sent"], l01["lost"], l01["delivered"]) == (4, 1, 10)
    assert links[(2, 0)]["measured_mean_ms"] == pytest.approx(34.5)
    assert links[(2, 0)]["sent"] == 0
    assert r["link_summary"]["source"] == "delivery"
    assert r["link_summary"]["max_abs_mean_error_ms"] == pytest.approx(4.5)
    net = r["netem"]
    assert (net["messages"], net["lost"]) == (4, 1)
    assert net["release_error_ms"]["p50"] == pytest.approx(0.5)
    text = format_summary(r)
    assert "tick lateness p50 0.55 ms" in text
    assert "invalid (dropped) 6" in text


def test_link_stats_are_used_when_there_are_no_deliveries() -> None:
    def write(rec: Recorder) -> None:
        write_triangle(rec)
        stats = [
            {
                "from": 0,
                "to": 1,
                "configured_mean_ms": 10.0,
                "base_delay_ms": 10.0,
                "sent": 10,
                "delivered": 8,
                "lost": 1,
                "measured_mean_ms": 11.0,
                "measured_p50_ms": 10.5,
                "measured_p99_ms": 20.0,
            }
        ]
        rec.write(channels.LINK_STATS, {"t": 1.0, "links": stats}, T0_NS + 10**9)

    r = report_of(to_bytes(write))
    l01 = next(x for x in r["links"] if (x["from"], x["to"]) == (0, 1))
    assert l01 == {
        "from": 0,
        "to": 1,
        "configured_mean_ms": 10.0,
        "measured_mean_ms": 11.0,
        "measured_p50_ms": 10.5,
        "measured_p99_ms": 20.0,
        "sent": 10,
        "delivered": 8,
        "lost": 1,
        "source": "link_stats",
    }
    assert r["link_summary"]["max_abs_mean_error_ms"] == pytest.approx(1.0)


def test_compare_rows_put_one_cell_per_report_and_label_repeats_by_file() -> None:
    a = report_of(to_bytes(write_triangle))
    b = report_of(to_bytes(write_run_log))
    rows = dict(compare_rows([a, b, a]))
    assert rows["mode"] == ["sim", "run", "sim"]
    assert rows["converged (tail |e| <= 1 cm)"] == ["yes", "yes", "yes"]
    assert rows["tick lateness p50 [ms]"] == ["-", "0.55", "-"]
    assert rows["invalid messages"] == ["-", "6", "-"]
    labels = column_labels([a, b, a])
    assert labels[1] == "tri/run/dtcbf"
    assert labels[0] == labels[2] == "tri/sim/dtcbf\nmem.mcap"
    assert np.all([len(cells) == 3 for cells in rows.values()])
