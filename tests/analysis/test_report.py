"""The report of hand-made logs with known answers: sim logs and run-log extras."""

from __future__ import annotations

import io
import json
import math
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from delayfleet import channels
from delayfleet.analysis.compare import SIMULATOR, column_labels, compare_rows
from delayfleet.analysis.reader import read_stream
from delayfleet.analysis.report import (
    HEALTH_SHOWN_ABOVE,
    Report,
    analyze,
    format_summary,
    relay_error_ms,
    report_json,
    scenario_of,
)
from delayfleet.netem.core import BATCH_GROUP_NS, BATCH_LEAD_NS
from delayfleet.world.recorder import Recorder

from .conftest import T0_NS, TRIANGLE, diag_msg, run_info, to_bytes, truth_msg, write_triangle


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
        "netem_scale": 1.0,
        "scenario_digest": scenario_of(read_stream(io.BytesIO(to_bytes(write_triangle)))).digest(),
        "hold": "applied",  # defaults of the typed scenario, which the log's scenario resolves to
        "solver": "piqp",
        "rate_hz": 10.0,
        "h0": 0.02,
        "version": "test",
        "access": None,  # a simulation's log says nothing of a fleet's protection
        # this hand-made log has no stop event: the analysis cannot call it complete
        "completed": False,
        "outcome": "truncated",
        "outcome_detail": "no stop event: the recorder ended before the run did",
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
    assert q["solve_cpu_us"] is None  # these records carry no CPU time (as older logs)
    flt = r["filter"]
    assert flt["active_fraction"] == 0.5
    assert flt["intervention_mean"] == pytest.approx(2.5)  # |(3, 4)| on every other tick
    assert flt["intervention_mean_per_robot"] == pytest.approx([2.5, 2.5, 2.5])
    # a sim log has no timing, no relay events, no counters
    assert r["timing"] == {
        "tick_late_ms": None,
        "missed_ticks": None,
        "blind_ticks": None,
        "odom_age_ms": None,
    }
    assert r["netem"] is None
    assert r["messages"] == {
        "invalid": None,
        "invalid_by_role": None,
        "commands": None,
        "unrecorded_ticks": None,
    }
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


def test_the_formation_line_says_each_verdict_with_its_time() -> None:
    """converged with its time; converged within 1 cm but never within 5 % of a short d
    over the whole tail (no time to converge); within 5 % but above 1 cm; neither."""
    r = report_of(to_bytes(write_triangle))

    def line(converged: bool, ttc: float | None) -> str:
        form = {**r["formation"], "converged": converged, "time_to_converge_s": ttc}
        text = format_summary({**r, "formation": form})
        return next(ln for ln in text.splitlines() if ln.startswith("  formation"))

    assert "converged (within 5 % of d from 3.25 s)" in line(True, 3.25)
    assert "converged (tail within 1 cm; not within 5 % of d over the whole tail)" in line(
        True, None
    )
    assert "within 5 % of d from 3.25 s, not converged (tail > 1 cm)" in line(False, 3.25)
    assert "formation  not converged;" in line(False, None)


def test_the_summary_warns_of_filter_failures_and_of_a_filter_slower_than_a_period() -> None:
    r = report_of(to_bytes(write_triangle))
    calm = format_summary(r)
    assert "the filter failed" not in calm and "above the control period" not in calm
    qp = {**r["qp"], "failures": 3, "status_counts": {"inactive": 7, "numerical_failure": 3}}
    text = format_summary({**r, "qp": qp})
    assert "WARNING    the filter failed at 3 of " in text and "numerical_failure 3" in text
    assert "3 of them sent zero input (non-finite output)" in text
    period_us = 1e6 / r["run"]["rate_hz"]
    slow = {**r["qp"], "solve_time_us": {**r["qp"]["solve_time_us"], "p99": 1.5 * period_us}}
    assert "is above the control period" in format_summary({**r, "qp": slow})


def write_run_log(rec: Recorder, *, last_without_missed: bool = False) -> None:
    """The triangle as a distributed run: lateness, deliveries, relay events, counters
    (``last_without_missed``: every robot's last diagnostics lack ``missed_ticks``)."""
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
            if last_without_missed and k == 9:
                del msg["missed_ticks"]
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
    rec.write(  # robot 1's first tick came before any odometry: it sent nothing
        channels.STATS,
        {"t": 1.0, "role": "agent/1", "counters": {"ticks": 10, "blind_ticks": 1}},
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
    assert r["timing"]["blind_ticks"] == 1  # from the agents' counters alone
    assert "missed ticks 6, blind ticks 1" in format_summary(r)
    # a last record without the field (read as -1) leaves the count the records have
    cut = report_of(to_bytes(lambda rec: write_run_log(rec, last_without_missed=True)))
    assert cut["timing"]["missed_ticks"] == 1 + 2 + 3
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
    # without /netem/link_stats the counts come from the relay's events (4 sent, 1 lost)
    # and the deliveries (10): sent is never below delivered + lost (a relay that died
    # before it reported what it had forwarded)
    assert (l01["lost"], l01["delivered"]) == (1, 10)
    assert l01["sent"] == 10 + 1
    l20 = links[(2, 0)]
    assert l20["measured_mean_ms"] == pytest.approx(34.5)
    assert l20["sent"] == l20["delivered"] + l20["lost"] > 0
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
        "offered": 10,  # robot 0's diagnostics: ticks 0..9, one state each
        "unforwarded": 0,
        "source": "link_stats",
        # from the log's own scenario (no delay on the triangle's links; the link_stats
        # this test wrote claim 10 ms configured): the model gives exactly 0
        "expected_mean_ms": 0.0,
        "expected_p50_ms": 0.0,
        "expected_p99_ms": 0.0,
        "realized_mean_ms": None,  # no relay events in this log
        "emulation_error_ms": 11.0,
        "hit_by_events": False,
    }
    assert r["link_summary"]["max_abs_mean_error_ms"] == pytest.approx(1.0)


def test_compare_rows_put_one_cell_per_report_and_label_repeats_by_file() -> None:
    a = report_of(to_bytes(write_triangle))
    b = report_of(to_bytes(write_run_log))
    rows = dict(compare_rows([a, b, a]))
    assert rows["mode"] == ["sim", "run", "sim"]
    assert rows["converged (tail |e| <= 1 cm)"] == ["yes", "yes", "yes"]
    # the simulator's ticks are exact by construction: not a measured 0.00
    assert rows["tick lateness p50 [ms]"] == [SIMULATOR, "0.55", SIMULATOR]
    assert rows["missed ticks"] == [SIMULATOR, "6", SIMULATOR]
    assert rows["invalid messages"] == ["-", "6", "-"]
    labels = column_labels([a, b, a])
    assert labels[1] == "tri/run/dtcbf"
    assert labels[0] == labels[2] == "tri/sim/dtcbf\nmem.mcap"
    assert np.all([len(cells) == 3 for cells in rows.values()])


def write_moving_triangle(rec: Recorder) -> None:
    """A triangle whose robot 1 drifts 3 cm off at the end, with energies over the bound,
    damping injection and stale neighbours on some ticks, two failures and one fault.

    Records every 0.1 s (11); ticks every 0.1 s (4 per robot).
    energy_peak: robot 0 stays at rest; robot 1 starts at 0.01 J/kg and peaks at
    0.01 + h0 + 0.004 at t = 0.6 s; robot 2 starts at rest and peaks at h0 + 0.001 at
    t = 0.3 s (so the first violation is at 0.3 s, by robot 2).
    """
    rec.write(channels.RUN_INFO, run_info(), T0_NS)
    rec.write(channels.EVENTS, {"t": 0.0, "kind": "start", "robot": None, "detail": ""}, T0_NS)
    for k in range(11):
        z = TRIANGLE.copy()
        if k == 10:
            z[1, 0] += 0.03
        peak = [0.0, 0.01, 0.0]
        if k == 6:
            peak[1] = 0.01 + 0.02 + 0.004
        if k == 3:
            peak[2] = 0.02 + 0.001
        msg = {
            "t": 0.1 * k,
            "z": z.tolist(),
            "x": np.zeros((3, 2)).tolist(),
            "energy": [0.0, 0.01, 0.0],
            "energy_peak": peak,
        }
        rec.write(channels.TRUTH, msg, T0_NS + k * 100_000_000)
    # per robot: (sigma, status, stale neighbours, u_t) of its 4 ticks; u_hat = (3, 4)
    plan: dict[int, list[tuple[float, str, list[int], list[float]]]] = {
        0: [
            (0.0, "inactive", [], [3.0, 4.0]),
            (0.3, "active", [1], [3.0, 4.0]),
            (0.0, "active", [], [0.0, 4.0]),
            (0.1, "active", [], [3.0, 4.0]),
        ],
        1: [
            (0.7, "active", [0, 2], [3.0, 4.0]),
            (0.1, "fallback_closed_form", [], [3.0, 4.0]),
            (0.0, "inactive", [], [3.0, 4.0]),
            (0.0, "inactive", [], [3.0, 4.0]),
        ],
        2: [
            (0.0, "infeasible", [], [0.0, 0.0]),
            (0.0, "inactive", [], [3.0, 4.0]),
            (0.0, "inactive", [], [3.0, 4.0]),
            (1e-9, "inactive", [], [3.0, 4.0 + 1e-9]),  # solver residue only
        ],
    }
    for r, ticks in plan.items():
        for k, (sigma, status, stale, u_t) in enumerate(ticks):
            msg = diag_msg(
                r,
                k,
                0.1 * k,
                sigma=sigma,
                status=status,
                stale_neighbours=stale,
                u_t=u_t,
                h=0.02 - 0.005 * r - 0.001 * k,
                solve_time_us=float(10 * r + k + 1),
                # robot 2 records no CPU time, as an agent of an older release would not
                **({} if r == 2 else {"solve_cpu_us": float(5 * r + k + 1)}),
            )
            rec.write(channels.diag_topic(r), msg, T0_NS + k * 100_000_000)
    rec.write(
        channels.EVENTS,
        {"t": 0.5, "kind": "fault", "robot": 2, "detail": "commands timed out"},
        T0_NS + 500_000_000,
    )


def test_every_formation_passivity_qp_and_filter_field_of_a_moving_triangle() -> None:
    r = report_of(to_bytes(write_moving_triangle))
    assert (r["log"], r["recovered"], r["recovery_note"]) == ("mem.mcap", False, None)
    assert r["run"]["duration_s"] == pytest.approx(1.0)
    f = r["formation"]
    # at the end edge 0-1 is 1.03 m and edge 1-2 runs from (1.03, 0) to (0.5, sqrt(3) / 2)
    e12 = math.hypot(0.53, math.sqrt(3.0) / 2.0) - 1.0
    assert f["final_max_abs_error_m"] == pytest.approx(0.03, rel=1e-9)
    assert f["tail_max_abs_error_m"] == pytest.approx(0.03, rel=1e-9)
    assert f["final_rms_error_m"] == pytest.approx(math.sqrt((0.03**2 + e12**2) / 3.0), rel=1e-9)
    assert f["converged"] is False  # 3 cm > 1 cm over the tail
    assert f["time_to_converge_s"] == 0.0  # within 5 % of d all along
    assert (f["diverged"], f["diverged_detail"]) == (False, None)
    p = r["passivity"]
    assert p["h0"] == 0.02
    assert p["h_min"] == pytest.approx(0.02 - 0.010 - 0.003)
    assert p["energy_excess_max"] == pytest.approx(0.004)
    assert p["energy_excess_max_per_robot"] == pytest.approx([-0.02, 0.004, 0.001])
    assert p["bound_held"] is False
    assert p["robots_violating"] == 2
    assert p["first_violation_s"] == pytest.approx(0.3)
    q = r["qp"]
    assert q["solves"] == 12
    assert q["failures"] == 2
    assert q["status_counts"] == {
        "active": 4,
        "fallback_closed_form": 1,
        "inactive": 6,
        "infeasible": 1,
    }
    times = [10.0 * rr + k + 1 for rr in range(3) for k in range(4)]
    st = q["solve_time_us"]
    assert st["mean"] == pytest.approx(np.mean(times))
    assert st["p50"] == pytest.approx(np.percentile(times, 50))
    assert st["p99"] == pytest.approx(np.percentile(times, 99))
    assert st["max"] == 24.0
    cpu = [5.0 * rr + k + 1 for rr in range(2) for k in range(4)]  # robots 0 and 1 only
    assert q["solve_cpu_us"] == {
        "mean": pytest.approx(np.mean(cpu)),
        "p50": pytest.approx(np.percentile(cpu, 50)),
        "p99": pytest.approx(np.percentile(cpu, 99)),
        "max": 9.0,
    }
    text = format_summary(r)
    assert "solve p50 12.5 us, p99 23.9 us (CPU p50 5.0 us, p99 8.9 us)" in text
    flt = r["filter"]
    assert flt["active_fraction"] == pytest.approx(4 / 12)
    # changed: robot 0 ticks 1, 2, 3 (sigma, u_t, sigma), robot 1 ticks 0, 1 (sigma),
    # robot 2 tick 0 (u_t = 0); robot 2's tick 3 is below 1e-6 in both
    assert flt["changed_fraction"] == pytest.approx(6 / 12)
    # |u_t - u_hat|: robot 0 one tick of 3, robot 2 one tick of 5 (and 1e-9)
    assert flt["intervention_mean"] == pytest.approx((3.0 + 5.0 + 1e-9) / 12)
    assert flt["intervention_max"] == pytest.approx(5.0)
    assert flt["intervention_mean_per_robot"] == pytest.approx([0.75, 0.0, (5.0 + 1e-9) / 4])
    assert flt["sigma_max"] == 0.7  # the max over robots of each robot's max
    assert flt["stale_tick_fraction"] == pytest.approx(2 / 12)
    assert r["events"] == {
        "counts": {"fault": 1, "start": 1},
        "faults": [{"t": 0.5, "robot": 2, "detail": "commands timed out"}],
        # robot 2 zeroed from its fault at 0.5 s to the truth's end at 1 s, of 3 x 1 s
        "zeroed_robot_s": 0.5,
        "zeroed_fraction": pytest.approx(1 / 6),
        "zeroed_after_exit_robot_s": 0.0,  # a timeout's fault, no agent's end
    }
    text = format_summary(r)
    assert (
        "WARNING    inputs zeroed by the world for 0.5 robot-s (16.7 % of the robots' time, 1 "
        "faults): 0.5 robot-s because commands came later than world.command_timeout_s"
    ) in text
    assert "VIOLATED" in text and "2 robot(s), first at 0.30 s" in text
    assert "within 5 % of d from 0.00 s, not converged (tail > 1 cm)" in text


def test_timing_netem_and_link_summary_totals_of_a_run_log() -> None:
    r = report_of(to_bytes(write_run_log))
    late = r["timing"]["tick_late_ms"]
    lateness = [0.1 * (k + 1) for k in range(10)] * 3  # the same on the three robots
    assert late["mean"] == pytest.approx(np.mean(lateness))
    assert late["p99"] == pytest.approx(np.percentile(lateness, 99))
    age = r["timing"]["odom_age_ms"]
    assert age["mean"] == pytest.approx(1.5) and age["p99"] == pytest.approx(2.5, rel=1e-2)
    rel = r["netem"]["release_error_ms"]
    assert rel == {
        "mean": pytest.approx(0.5),
        "p50": pytest.approx(0.5),
        "p99": pytest.approx(0.5),
        "max": pytest.approx(0.5),
    }
    s = r["link_summary"]
    # six directed links; only link 0 -> 1 had relay events (4 sent, 1 lost); every link
    # delivered 10 messages to its receiving agent, so each sent at least 10 (+ 1 lost)
    assert s["count"] == 6
    assert (s["sent"], s["lost"], s["delivered"]) == (6 * 10 + 1, 1, 60)
    assert s["offered"] == 6 * 10 and s["unforwarded"] == 0
    links = {(x["from"], x["to"]): x for x in r["links"]}
    assert links[(1, 2)]["measured_p99_ms"] == pytest.approx(
        np.percentile(20.0 + np.arange(10), 99)
    )


def test_an_aborts_detail_names_its_death_once() -> None:
    """The stop of an abort names the child that died, and so does its child_exit event:
    the outcome said it twice ("... -9; agent/3 exited with code -9")."""
    from delayfleet.analysis.reader import LogData
    from delayfleet.analysis.report import _outcome

    log = LogData.__new__(LogData)
    log.events = [
        {"t": 1.0, "kind": "child_exit", "robot": 3, "detail": "agent/3 exited with code -9"},
        {"t": 1.1, "kind": "stop", "robot": None,
         "detail": "stop requested: aborted: agent/3 exited with code -9"},
    ]  # fmt: skip
    got = _outcome(log)
    assert got["outcome"] == "aborted"
    assert got["outcome_detail"] == "aborted: agent/3 exited with code -9"  # said once


@pytest.mark.parametrize(
    ("events", "completed", "outcome"),
    [
        ([("stop", None, "end of run")], True, "complete"),
        (
            [("diverged", None, "robot 2 is far"), ("stop", None, "diverged: robot 2 is far")],
            True,
            "diverged",
        ),
        (  # the simulator's stop names the divergence itself
            [("diverged", None, "robot 2 is far"), ("stop", None, "robot 2 is far")],
            True,
            "diverged",
        ),
        (
            [("child_exit", 3, "agent/3 exited with code -9"), ("stop", None, "end of run")],
            False,
            "failed children",
        ),
        ([("stop", None, "interrupted (SIGINT)")], False, "interrupted"),
        ([("stop", None, "aborted:\n  agent/4 exited with code -9")], False, "aborted"),
        ([("stop", None, "stop requested: test")], False, "stopped"),
        ([("start", None, "run")], False, "truncated"),
    ],
)
def test_the_report_says_whether_the_run_completed_and_why_not(
    events: list[tuple[str, int | None, str]], completed: bool, outcome: str
) -> None:
    from delayfleet.analysis.reader import LogData
    from delayfleet.analysis.report import _outcome

    log = LogData.__new__(LogData)
    log.events = [{"t": 1.0, "kind": k, "robot": r, "detail": d} for k, r, d in events]
    got = _outcome(log)
    assert (got["completed"], got["outcome"]) == (completed, outcome)
    if outcome == "complete":
        assert got["outcome_detail"] is None
    else:
        assert got["outcome_detail"]
    if outcome == "failed children":
        assert "agent/3 exited with code -9" in str(got["outcome_detail"])


def test_the_report_gives_the_closest_approach_and_counts_collisions_with_a_radius(
    tmp_path: Path, sim_logs: dict[str, Path]
) -> None:
    from delayfleet.analysis import metrics as M
    from delayfleet.analysis.reader import read_log
    from delayfleet.analysis.report import analyze, format_summary

    from .conftest import sim_log

    log = read_log(sim_logs["qp2"])  # the bundled hexagon as it is (qp2), 5 s
    plain = analyze(log)
    px = plain["proximity"]
    z = log.truth.z
    i, j = px["min_distance_pair"]
    row = int(np.flatnonzero(log.truth.t == px["min_distance_t_s"])[0])
    assert float(np.linalg.norm(z[row, i] - z[row, j])) == px["min_distance_m"]
    every = np.linalg.norm(z[:, :, None, :] - z[:, None, :, :], axis=3)
    every[:, range(6), range(6)] = np.inf
    assert px["min_distance_m"] == pytest.approx(float(every.min()), rel=1e-12)
    assert px["radius_m"] is None and px["collisions"] is None
    assert "collisions not counted (no robot.radius_m)" in format_summary(plain)
    # a radius just above half the closest approach: at least that pair collides
    r = px["min_distance_m"] / 2 * 1.01
    touched = analyze(read_log(sim_log(tmp_path / "r.mcap", f"robot.radius_m={r}")))
    tp = touched["proximity"]
    assert tp["radius_m"] == r and [i, j] in tp["collision_pairs"] and tp["collisions"] >= 1
    no_arena = {"outside_arena_fraction": None, "first_outside_arena_s": None}
    assert tp == {**M.proximity_metrics(log.truth.t, z, r).__dict__, **no_arena}
    assert "COLLISIONS" in format_summary(touched)
    small = analyze(read_log(sim_log(tmp_path / "s.mcap", f"robot.radius_m={r / 1.02}")))
    assert small["proximity"]["collisions"] == 0
    assert "no collision" in format_summary(small)


def test_the_relay_error_of_tick_batches_is_measured_against_the_batch_instant() -> None:
    """Released - when the relay meant to release: the scheduled instant one by one, the
    receiver's tick minus the lead with tick batches; a log from before batches (no
    netem.delivery in its scenario) was released one by one."""
    log = read_stream(io.BytesIO(to_bytes(write_run_log)), "mem.mcap")
    sc = scenario_of(log)
    assert relay_error_ms(log, sc).tolist() == pytest.approx([0.5] * 3)
    batched = replace(sc, netem=replace(sc.netem, delivery="tick"))
    log.info["scenario"]["netem"]["delivery"] = "tick"
    # robot 1 ticks at t0 + 33.33 ms + k 100 ms: scheduled at sent + 10 ms, each batch was
    # due at its tick - 5 ms down to the 5 ms grid (25 ms), released at sent + 10.5 ms
    due_ms = 100 / 3 - BATCH_LEAD_NS * 1e-6
    due_ms -= due_ms % (BATCH_GROUP_NS * 1e-6)
    want = 10.5 - due_ms
    assert want == pytest.approx(-14.5)
    assert relay_error_ms(log, batched).tolist() == pytest.approx([want] * 3)
    del log.info["scenario"]["netem"]["delivery"]
    assert relay_error_ms(log, batched).tolist() == pytest.approx([0.5] * 3)


def test_messages_still_in_flight_at_the_end_do_not_count_as_relay_error() -> None:
    """A message due after the run's end (its last ground-truth record, 1.0 s here) is
    released while the roles stop: not part of the experiment, not judged; one due by the
    end is, however late it left."""

    def write(rec: Recorder) -> None:
        write_run_log(rec)
        for seq, sched_ms, late_ms in ((4, 1000.0, 7.0), (5, 1000.5, 9.0)):
            sent = T0_NS + round((sched_ms - 10.0) * 1e6)
            rec.write(
                channels.LINK_EVENTS,
                {
                    "t": (sched_ms - 10.0) * 1e-3,
                    "from": 0,
                    "to": 1,
                    "seq": seq,
                    "sent_ns": sent,
                    "scheduled_ns": sent + 10_000_000,
                    "released_ns": sent + 10_000_000 + round(late_ms * 1e6),
                    "lost": False,
                },
                sent,
            )

    log = read_stream(io.BytesIO(to_bytes(write)), "mem.mcap")
    assert log.truth.t[-1] == pytest.approx(1.0)
    sc = scenario_of(log)
    assert relay_error_ms(log, sc).tolist() == pytest.approx([0.5] * 3 + [7.0])
    # a run stopped (or diverged) at 0.995 s ended there, whatever its records say
    log.events.append({"t": 0.995, "kind": "stop", "robot": None, "detail": "stopped"})
    assert relay_error_ms(log, sc).tolist() == pytest.approx([0.5] * 3)
    # without t0 the end is not known: every release is judged
    del log.info["t0_ns"]
    assert relay_error_ms(log, sc).tolist() == pytest.approx([0.5] * 3 + [7.0, 9.0])


def write_minute(rec: Recorder) -> None:
    """The triangle still for 60 s: truth records every 0.1 s, stamped as the world stamps
    them (world/node.py, run_time_s: ns since t0 times 1e-9)."""
    write_triangle(rec, records=0)
    for k in range(601):
        ns = k * 100_000_000
        rec.write(channels.TRUTH, truth_msg(ns * 1e-9, TRIANGLE), T0_NS + ns)


def test_a_60_s_run_lasts_exactly_60_s() -> None:
    assert 60_000_000_000 * 1e-9 != 60.0  # the last record's t is an ulp off
    r = report_of(to_bytes(write_minute))
    assert r["run"]["duration_s"] == 60.0
    assert '"duration_s": 60.0,' in report_json(r)


def _timed_sim(odom_age_ms: float) -> bytes:
    """The triangle simulated: its diagnostics carry the virtual clock's timing fields."""

    def write(rec: Recorder) -> None:
        write_triangle(rec, ticks=0)
        for k in range(10):
            for r in range(3):
                timing = {"tick_late_ms": 0.0, "missed_ticks": 0, "odom_age_ms": odom_age_ms}
                msg = diag_msg(r, k, 0.1 * k, **timing)
                rec.write(channels.diag_topic(r), msg, T0_NS + k * 10**8)

    return to_bytes(write)


def _timing_line(r: Report) -> str:
    return next(line for line in format_summary(r).splitlines() if line.startswith("  timing"))


def test_the_timing_of_a_simulator_log_is_its_virtual_clock() -> None:
    exact = report_of(_timed_sim(0.0))
    zero = {"mean": 0.0, "p50": 0.0, "p99": 0.0, "max": 0.0}
    # the JSON keeps the recorded figures
    assert exact["timing"] == {
        "tick_late_ms": zero,
        "missed_ticks": 0,
        "blind_ticks": None,
        "odom_age_ms": zero,
    }
    virtual = "  timing     virtual clock (exact ticks: none late, none missed)"
    assert _timing_line(exact) == virtual + "; odometry exact"
    modelled = report_of(_timed_sim(20.0))  # world.odom_latency_s / odom_rate_hz
    assert _timing_line(modelled) == (
        virtual + "; odometry age p50 20.00 ms, p99 20.00 ms (as the scenario models it)"
    )
    # a log without the timing fields: the clock is still virtual, the odometry untold
    assert _timing_line(report_of(to_bytes(write_triangle))) == virtual
    fleet = report_of(to_bytes(write_run_log))
    assert _timing_line(fleet) == (
        "  timing     tick lateness p50 0.55 ms, p99 1.00 ms; missed ticks 6, blind ticks 1; "
        "odometry age p50 1.50 ms, p99 2.50 ms"
    )


def _stale(mode: str, stale_ticks: int) -> Report:
    """The triangle, 64 ticks per robot; robot 0 drops neighbour 1 on its first ticks."""

    def write(rec: Recorder) -> None:
        write_triangle(rec, ticks=0, mode=mode)
        for k in range(64):
            for r in range(3):
                stale = [1] if r == 0 and k < stale_ticks else []
                msg = diag_msg(r, k, 0.01 * k, stale_neighbours=stale)
                rec.write(channels.diag_topic(r), msg, T0_NS + k * 10**7)

    return report_of(to_bytes(write))


def _health_line(r: Report) -> str | None:
    return next((x for x in format_summary(r).splitlines() if x.startswith("  health")), None)


@pytest.mark.parametrize("mode", ["sim", "run"])
def test_stale_neighbour_data_is_shown_above_1_percent_of_ticks_in_every_mode(mode: str) -> None:
    assert HEALTH_SHOWN_ABOVE == 0.01
    over = _stale(mode, 3)  # 3 of 192 ticks: 1.5625 %
    assert over["run"]["mode"] == mode
    assert over["filter"]["stale_tick_fraction"] == 3 / 192
    assert _health_line(over) == "  health     stale neighbour data at 1.6 % of ticks"
    under = _stale(mode, 1)  # 0.52 %
    assert under["filter"]["stale_tick_fraction"] == 1 / 192
    assert _health_line(under) is None


def test_a_neighbour_not_heard_yet_is_told_apart_from_a_timed_out_one() -> None:
    """Robot 0 of the triangle (neighbours 1, 2; no delay, 10 Hz: every first state is due
    by 0.2 s): ticks 0-4 before it heard 2 (1 held and used; ticks 0-2 are the start-up),
    ticks 5-7 with 1 held but timed out, then both used; the log's believed positions say
    which neighbours were held."""

    def write(rec: Recorder) -> None:
        write_triangle(rec, ticks=0)
        for k in range(10):
            for r in range(3):
                held, used, stale = {1: [0.0, 0.0], 2: [1.0, 0.0]}, 2, []
                if r == 0 and k < 5:
                    held, used, stale = {1: [0.0, 0.0]}, 1, [2]
                elif r == 0 and k < 8:
                    used, stale = 1, [1]
                msg = diag_msg(r, k, 0.1 * k, neighbours=used, stale_neighbours=stale)
                rec.write(channels.diag_topic(r), {**msg, "neighbour_z": held}, T0_NS + k * 10**8)

    flt = report_of(to_bytes(write))["filter"]
    assert flt["stale_tick_fraction"] == 3 / 30
    assert flt["unheard_tick_fraction"] == 2 / 30

    def deaf(rec: Recorder) -> None:  # robot 0 never hears anyone (a partition from t0)
        write_triangle(rec, ticks=0)
        for k in range(10):
            for r in range(3):
                msg = diag_msg(r, k, 0.1 * k)
                held = {1: [0.0, 0.0], 2: [1.0, 0.0]}
                if r == 0:
                    msg, held = {**msg, "neighbours": 0, "stale_neighbours": [1, 2]}, {}
                rec.write(channels.diag_topic(r), {**msg, "neighbour_z": held}, T0_NS + k * 10**8)

    flt = report_of(to_bytes(deaf))["filter"]
    assert (flt["stale_tick_fraction"], flt["unheard_tick_fraction"]) == (0.0, 7 / 30)

    def all_deaf(rec: Recorder) -> None:  # nobody hears anyone (delays beyond the run)
        write_triangle(rec, ticks=0)
        for k in range(10):
            for r in range(3):
                msg = {**diag_msg(r, k, 0.1 * k), "neighbours": 0, "stale_neighbours": [1, 2]}
                if r > 0:
                    msg["stale_neighbours"] = [j for j in range(3) if j != r]
                rec.write(channels.diag_topic(r), {**msg, "neighbour_z": {}}, T0_NS + k * 10**8)

    # the believed positions are recorded, empty: never heard, none timed out
    flt = report_of(to_bytes(all_deaf))["filter"]
    assert (flt["stale_tick_fraction"], flt["unheard_tick_fraction"]) == (0.0, 21 / 30)
    # without the believed positions every stale tick counts as timed out
    assert _stale("sim", 3)["filter"]["unheard_tick_fraction"] == 0.0


def test_the_health_line_names_neighbours_not_heard_yet() -> None:
    r = report_of(to_bytes(write_triangle))
    r["filter"]["unheard_tick_fraction"] = 0.031
    assert _health_line(r) == "  health     a neighbour not heard yet at 3.1 % of ticks"


def write_unfaithful_run(rec: Recorder) -> None:
    """The run log above, judged unfaithful in two 2 s windows while it ran, to its end."""
    write_run_log(rec)
    for t in (2.0, 4.0):
        what = {"t": t, "kind": "unfaithful", "robot": None, "detail": "missed 3.20 % of ticks"}
        rec.write(channels.EVENTS, what, T0_NS + int(t * 1e9))
    stop = {"t": 5.0, "kind": "stop", "robot": None, "detail": "end of run"}
    rec.write(channels.EVENTS, stop, T0_NS + 5 * 10**9)


def test_compare_shows_the_outcome_and_the_fidelity_of_a_sim_and_a_fleet_log() -> None:
    sim = report_of(to_bytes(write_triangle))
    fleet = report_of(to_bytes(write_unfaithful_run))
    # no timing fields, and no state delivered (no relay ran): not the configured network
    quiet = report_of(to_bytes(lambda rec: write_triangle(rec, mode="run")))
    rows = dict(compare_rows([sim, fleet, quiet]))
    truncated = "truncated: no stop event: the recorder ended before the run did"
    assert rows["outcome (complete, or why not)"] == [truncated, "complete", truncated]
    assert rows["fleet faithful (the configured one)"] == [SIMULATOR, "no", "no"]
    assert rows["seed"] == ["7"] * 3 and rows["netem.scale"] == ["1"] * 3
    digests = rows["scenario digest (equal digests: one scenario)"]
    assert digests[0] == sim["run"]["scenario_digest"] and len(digests[0]) == 16
    assert rows["unfaithful 2 s windows"] == [SIMULATOR, "2", "0"]
    # the report's own figures: 3 releases 0.5 ms late; the triangle's links have no delay
    # and no jitter, so each delivery's whole delay, 10 (j + 1) + k ms, is excess
    fid = fleet["fidelity"]
    assert fid["relay_error_p99_ms"] == pytest.approx(0.5)
    excess = [10.0 * (j + 1) + k for k in range(10) for r in range(3) for j in range(3) if j != r]
    assert fid["delivery_excess_p99_ms"] == pytest.approx(np.percentile(excess, 99))
    assert rows["relay release error p99 [ms]"] == [SIMULATOR, "0.50", "-"]
    p99 = f"{np.percentile(excess, 99):.2f}"
    assert rows["delivered - configured delay p99 [ms]"] == [SIMULATOR, p99, "-"]
    # missed 6 of 36 slots, and the two windows: unfaithful (the summary's WARNING too)
    assert fid["faithful"] is False and fid["unfaithful_windows"] == 2
    assert "2 window(s) judged unfaithful" in format_summary(fleet)
    assert "(for scale: the links' mean delay is 20.0 ms)" in format_summary(fleet)
    delayed = {**fleet, "links": [{**r, "configured_mean_ms": 100.0} for r in fleet["links"]]}
    assert fleet["links"] and "(for scale: the links' mean delay is 100.0 ms)" in format_summary(
        delayed
    )
    assert quiet["fidelity"]["faithful"] is False
    assert quiet["fidelity"]["breaches"] == [
        "no neighbour state was delivered (30 ticks sent theirs)"
    ]


@pytest.mark.parametrize(
    ("outcome", "detail", "cell"),
    [
        ("complete", None, "complete"),
        ("diverged", "diverged: robot 2 is far", "diverged: robot 2 is far"),
        (
            "aborted",
            "aborted:\n  agent/4 exited with code -9",
            "aborted: agent/4 exited with code -9",
        ),
        (
            "failed children",
            "end of run; agent/3 exited",
            "failed children: end of run; agent/3 exited",
        ),
    ],
)
def test_the_outcome_cell_says_why_a_run_did_not_complete(
    outcome: str, detail: str | None, cell: str
) -> None:
    r = report_of(to_bytes(write_triangle))
    r["run"].update(outcome=outcome, outcome_detail=detail)
    assert dict(compare_rows([r]))["outcome (complete, or why not)"] == [cell]


def test_a_fleet_log_that_measured_nothing_is_neither_faithful_nor_unfaithful() -> None:
    """No tick, no release, no delivery, no window: the fidelity cannot be told (null, and
    compare's '-'), never 'faithful'."""
    log = read_stream(
        io.BytesIO(to_bytes(lambda rec: write_triangle(rec, ticks=0, mode="run"))), "m"
    )
    r = analyze(log)
    assert r["fidelity"]["faithful"] is None and r["fidelity"]["breaches"] == []
    assert "WARNING" not in format_summary(r)
    assert dict(compare_rows([r]))["fleet faithful (the configured one)"] == ["-"]


def test_odometry_older_than_configured_makes_a_fleet_unfaithful() -> None:
    """A stalled world sends a tick's odometry late and the tick uses the previous one, a
    period old (20 ms at 50 Hz): judged against the scenario's own odometry latency."""

    def write(ages: list[float]) -> Callable[[Recorder], None]:
        def w(rec: Recorder) -> None:
            write_triangle(rec, ticks=0, mode="run")
            for k, age in enumerate(ages):
                for r in range(3):
                    msg = diag_msg(r, k, 0.1 * k, odom_age_ms=age, tick_late_ms=0.1)
                    rec.write(channels.diag_topic(r), msg, T0_NS + k * 10**8)

        return w

    fresh = report_of(to_bytes(write([0.3] * 10)))["fidelity"]
    assert fresh["odom_age_excess_p99_ms"] == pytest.approx(0.3)
    assert not any("odometry age" in b for b in fresh["breaches"])
    stale = report_of(to_bytes(write([0.3] * 8 + [20.3] * 2)))["fidelity"]
    assert stale["odom_age_excess_p99_ms"] == pytest.approx(20.3)
    assert stale["faithful"] is False
    assert "odometry age p99 20.30 ms, 20.30 ms more than configured (> 5 ms)" in " ".join(
        stale["breaches"]
    )


def test_records_the_world_never_wrote_are_told_apart_from_the_relays_and_agents_work() -> None:
    """A world stalled for seconds misses records while the others go on: the agents'
    tick counters and the relay's release counter say how many, and the summary names the
    gap instead of blaming the relay (a new user's 3 s world stall read as 'the relay
    stopped taking messages', and 3600 ticks as 2697 without a word)."""

    def stalled(rec: Recorder) -> None:
        write_run_log(rec)
        for role, counters in (
            ("agent/1", {"ticks": 40, "blind_ticks": 0}),  # 30 more than its 10 records
            ("netem/0", {"released": 50}),  # 47 more than the 3 releases logged
        ):
            rec.write(channels.STATS, {"t": 2.0, "role": role, "counters": counters},
                      T0_NS + 2 * 10**9)  # fmt: skip

    r = report_of(to_bytes(stalled))
    assert r["messages"]["unrecorded_ticks"] == 30
    assert r["link_summary"]["unrecorded"] == 47
    text = format_summary(r)
    assert "WARNING    30 ticks the agents counted have no diagnostics in the log" in text
    whole = report_of(to_bytes(write_run_log))
    assert (
        whole["messages"]["unrecorded_ticks"] == 0 and whole["link_summary"]["unrecorded"] is None
    )
    assert "have no diagnostics in the log" not in format_summary(whole)


def test_releases_after_the_runs_end_are_not_states_a_robot_failed_to_take() -> None:
    """The relay goes on releasing what falls due while the roles stop (its linger): those
    are not 'released and never delivered' (a normal fleet run read ~7 per link so)."""
    r = report_of(to_bytes(write_run_log))
    assert r["link_summary"]["released"] == 3  # link 0 -> 1: 3 of its 4 messages released

    def stopped_early(rec: Recorder) -> None:
        write_run_log(rec)
        rec.write(  # the run's end at 0.15 s: the release at 0.21 s came after it
            channels.EVENTS,
            {"t": 0.15, "kind": "stop", "robot": None, "detail": "end of run"},
            T0_NS + 150_000_000,
        )

    assert report_of(to_bytes(stopped_early))["link_summary"]["released"] == 2


def test_zeroed_time_runs_from_each_fault_to_its_robots_recovery_or_the_end() -> None:
    """events.zeroed_robot_s: robot 0 zeroed 1 -> 1.5 s and 3 s -> the end (4 s), robot 1
    2 -> 2.25 s; a recovered without a fault before it counts nothing; the share is of
    2 robots x 4 s."""
    from types import SimpleNamespace
    from typing import Any

    from delayfleet.analysis.report import _events

    ev: list[dict[str, Any]] = [
        {"kind": "recovered", "robot": 1, "t": 0.5},
        {"kind": "fault", "robot": 0, "t": 1.0},
        {"kind": "recovered", "robot": 0, "t": 1.5},
        {"kind": "stall", "robot": None, "t": 1.9},
        {"kind": "fault", "robot": 1, "t": 2.0},
        {"kind": "recovered", "robot": 1, "t": 2.25},
        {"kind": "fault", "robot": 0, "t": 3.0},
    ]
    log = SimpleNamespace(events=ev, truth=SimpleNamespace(t=np.linspace(0.0, 4.0, 41)))
    out, _ = _events(log, 2)  # type: ignore[arg-type]
    assert out["zeroed_robot_s"] == pytest.approx(0.5 + 1.0 + 0.25)
    assert out["zeroed_fraction"] == pytest.approx(1.75 / 8)
    assert out["zeroed_after_exit_robot_s"] == 0.0
    ev[-1]["detail"] = "commands stale (its agent's process ended, code -9): input zeroed"
    out, _ = _events(log, 2)  # type: ignore[arg-type]
    assert out["zeroed_after_exit_robot_s"] == pytest.approx(1.0)  # robot 0 from 3 s on
    assert out["counts"] == {"fault": 3, "recovered": 3, "stall": 1}
    # the word of its end after the timeout's fault (a remote robot lost: 15 s later) makes
    # the span its agent's end too
    ev[-1].pop("detail")
    ev.append({"kind": "child_exit", "robot": 0, "t": 3.5, "detail": "agent/0 was lost"})
    out, _ = _events(log, 2)  # type: ignore[arg-type]
    assert out["zeroed_after_exit_robot_s"] == pytest.approx(1.0)


def test_an_unfaithful_fleet_is_said_with_its_late_tick_batched_states() -> None:
    """The summary's warning of an unfaithful fleet gives the breaches, the windows, and
    how many tick-batched states came after the tick that should use them (each counts a
    control period late: what widens the delivered delay under load; a trial's p99 of 57 ms
    on a 20 ms link was that, seen only in the stats)."""
    import copy
    import io

    from delayfleet.analysis.reader import read_stream
    from delayfleet.analysis.report import analyze, format_summary
    from delayfleet.launch.sim import simulate
    from delayfleet.scenario import parse_scenario
    from delayfleet.world.recorder import Recorder
    from tests.conftest import triangle_data

    buf = io.BytesIO()
    with Recorder(buf) as rec:
        simulate(parse_scenario(triangle_data()), rec, t0_ns=10**12)
    base = analyze(read_stream(io.BytesIO(buf.getvalue())))
    r = copy.deepcopy(base)
    r["fidelity"] = {
        "faithful": False,
        "breaches": ["delivered - configured delay p99 36.82 ms (> 5 ms)"],
        "unfaithful_windows": 2,
    }
    r["stats"] = {
        "agent/0": {"inbox_on_time": 90, "inbox_late": 6},
        "agent/1": {"inbox_on_time": 100, "inbox_late": 4},
        "world": {"invalid": {}},
    }
    text = format_summary(r)
    assert "WARNING    the fleet was not the configured one: delivered - configured" in text
    assert "2 window(s) judged unfaithful" in text
    assert "10 of 200 states came after the tick that should use them" in text
    r["stats"] = {"agent/0": {"inbox_on_time": 90, "inbox_late": 0}}
    assert "came after the tick" not in format_summary(r)


def test_a_stalled_world_is_unfaithful_and_compare_shows_faults_and_zeroing() -> None:
    """A world that stopped 3 s (SIGSTOP): its stall event is a breach of fidelity (a
    trial's run read faithful: the ticks meanwhile were not recorded, so no figure saw
    it); compare shows the faults, the zeroed time and the stalls."""

    def stalled(rec: Recorder) -> None:
        write_run_log(rec)
        for kind, robot, t, detail in (
            ("stall", None, 2.0, "world step 3003 ms after the previous one"),
            ("fault", 1, 1.2, "commands stale (last command 250 ms ago): input zeroed"),
            ("recovered", 1, 2.0, "commands resumed"),
        ):
            e = {"t": t, "kind": kind, "robot": robot, "detail": detail}
            rec.write(channels.EVENTS, e, T0_NS + int(t * 1e9))
        stop = {"t": 5.0, "kind": "stop", "robot": None, "detail": "end of run"}
        rec.write(channels.EVENTS, stop, T0_NS + 5 * 10**9)

    fleet = report_of(to_bytes(stalled))
    fid = fleet["fidelity"]
    assert fid["faithful"] is False and (fid["world_stalls"], fid["world_stall_max_ms"]) == (
        1,
        3003.0,
    )
    assert any("the world stalled 1 time(s), the longest 3003 ms" in b for b in fid["breaches"])
    sim = report_of(to_bytes(write_triangle))
    rows = dict(compare_rows([sim, fleet]))
    assert rows["faults (input zeroed by the world)"] == ["0", "1"]
    assert rows["inputs zeroed [robot-s]"] == ["0.00", "0.80"]
    assert rows["world stalls (a step > 100 ms late)"] == [SIMULATOR, "1"]


def test_the_analysis_stall_threshold_is_the_worlds() -> None:
    from delayfleet.analysis.report import STALL_MS
    from delayfleet.world.process import STALL_NS

    assert STALL_MS * 1e6 == STALL_NS


def test_a_log_cut_short_blames_no_relay_for_the_states_in_flight(
    sim_logs: dict[str, Path],
) -> None:
    """The simulator's relay is exact; cut, its log ends with states in flight (up to the
    links' 333 ms) whose link events were never written: only the states sent long enough
    before the end count, and none of them is unforwarded (it said "251 of 2405 offered
    never forwarded (the relay stopped taking messages)")."""
    data = sim_logs["qp2"].read_bytes()
    whole = report_of(data)
    assert whole["link_summary"]["unforwarded"] == 0
    cut = report_of(data[: len(data) // 2])
    assert cut["run"]["outcome"] == "truncated"
    ls = cut["link_summary"]
    assert ls["offered"] > ls["sent"] + 2 * ls["count"]  # states in flight at the cut
    assert ls["unforwarded"] == 0
    assert all(r["unforwarded"] == 0 for r in cut["links"])
    assert "never forwarded" not in format_summary(cut)


def test_a_senders_first_odometry_is_part_of_the_start_up() -> None:
    """With world.odom_latency_s a sender's first state waits for its first odometry: its
    neighbours not heard before then are the start-up, not a fault (2 s at 0.1 s said "a
    neighbour not heard yet at 3.9 % of ticks" of an exact simulation)."""
    from tests.conftest import hexagon, run_recorded

    sets = ("run.duration_s=2", "control.solver=closed_form", "world.odom_latency_s=0.1")
    report = report_of(run_recorded(hexagon(*sets))[1])
    assert report["filter"]["unheard_tick_fraction"] == 0.0
    assert _health_line(report) is None


def test_the_headline_link_means_are_over_the_same_links() -> None:
    """A 0.1 s hexagon: the slow links deliver nothing yet. Configured and measured are
    averaged over the links that delivered, and the line says how many did not (it
    compared the mean of all 30 configured with that of the 10 measured)."""
    from tests.conftest import hexagon, run_recorded

    report = report_of(run_recorded(hexagon("run.duration_s=0.1"))[1])
    rows = report["links"]
    heard = [r for r in rows if r["measured_mean_ms"] is not None]
    assert 0 < len(heard) < len(rows)
    conf = float(np.mean([r["configured_mean_ms"] for r in heard]))
    meas = float(np.mean([r["measured_mean_ms"] for r in heard]))
    line = next(x for x in format_summary(report).splitlines() if x.startswith("  links"))
    assert f"mean delay configured {conf:.1f} ms, measured {meas:.1f} ms" in line
    assert line.endswith(
        f"; means over the {len(heard)} links that delivered ({len(rows) - len(heard)} "
        "delivered none)"
    )
    # the model's mean over the same links: constant delays, no line of its own (it
    # compared the model's mean of all 30 with the configured of the 10)
    assert "the model alone" not in format_summary(report)


def test_the_outcome_line_says_the_outcome_once() -> None:
    """The world's stop after an abort reads "stop requested: aborted: agent/2 ..."; the
    summary said "OUTCOME ABORTED: stop requested: aborted: agent/2 ...". Only the cause."""

    def write(rec: Recorder) -> None:
        write_triangle(rec)
        stop = {"t": 1.0, "kind": "stop", "robot": None}
        stop["detail"] = "stop requested: aborted: agent/2 exited with code -9"
        rec.write(channels.EVENTS, stop, T0_NS + 10**9)

    line = next(
        x for x in format_summary(report_of(to_bytes(write))).splitlines() if "OUTCOME" in x
    )
    assert line == "  OUTCOME    ABORTED: agent/2 exited with code -9"

    def interrupted(rec: Recorder) -> None:  # a fleet's world: "stop requested: ..."
        write_triangle(rec)
        stop = {"t": 1.0, "kind": "stop", "robot": None}
        stop["detail"] = "stop requested: interrupted (SIGINT)"
        rec.write(channels.EVENTS, stop, T0_NS + 10**9)

    summary = format_summary(report_of(to_bytes(interrupted)))
    assert next(x for x in summary.splitlines() if "OUTCOME" in x) == (
        "  OUTCOME    INTERRUPTED (SIGINT)"
    )
