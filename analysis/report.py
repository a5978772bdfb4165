"""The report of one log: a plain JSON-ready dict, and its readable summary text.

:func:`analyze_log` reads a log and returns :func:`analyze` of it; :func:`format_summary`
turns a report into text; :func:`report_json` into one JSON object. Sections (every key
is always present; a value or a whole section is null when the log cannot tell, e.g.
``stats`` in a sim log; the README's Analysis JSON table lists every key, a test keeps it
in step)::

    log, recovered, recovery_note, skipped ({topic: n}: log records that failed validation
               against their record type and were left out; {} when none)
    run        name, mode, passivity, robots, edges, duration_s, configured_duration_s,
               seed, netem_scale, scenario_digest (of the resolved scenario), hold, solver,
               rate_hz, h0, version, access (fleet runs: authenticated, authenticated with
               tls, or insecure; null for a simulation or a log written before it)
    formation  final_rms_error_m, final_max_abs_error_m, tail_max_abs_error_m, converged,
               time_to_converge_s, diverged, diverged_detail
    proximity  min_distance_m, min_distance_t_s, min_distance_pair, radius_m, collisions,
               collision_pairs, first_collision_s
    passivity  h0, h_min, energy_excess_max, energy_excess_max_per_robot, bound_held,
               robots_violating, first_violation_s
    qp         solves, failures, status_counts, solve_time_us and solve_cpu_us
               {mean, p50, p99, max} (null when not recorded)
    filter     active_fraction (status "active"), changed_fraction (|u_t - u_hat| or
               sigma > 1e-6), intervention_mean, intervention_max, applied_change_mean,
               intervention_mean_per_robot, sigma_max, stale_tick_fraction (a neighbour's
               data timed out), unheard_tick_fraction (a neighbour not heard yet, after the start-up: the
               slowest incoming link's mean delay and two control periods)
    timing     tick_late_ms{mean, p50, p99, max} | null, missed_ticks | null, blind_ticks | null
               (ticks before the first odometry, from the agents' counters),
               odom_age_ms{mean, p50, p99, max} | null
    fidelity   missed_pct, tick_late_p99_ms, relay_error_p99_ms, delivery_excess_p99_ms
               (on links without jitter), thresholds{...}, unfaithful_windows, faithful,
               breaches[text] | null (simulations): whether the fleet was the configured
               one (delayfleet.fidelity)
    links      [{from, to, configured_mean_ms, measured_mean_ms, measured_p50_ms,
                 measured_p99_ms, expected_mean_ms, expected_p50_ms, expected_p99_ms,
                 realized_mean_ms, emulation_error_ms, sent, delivered, lost, offered,
                 unforwarded, source, hit_by_events}]
               (expected_*: the delays the link's model alone gives, FIFO push-back and the
               zero clamp included; realized: release - sender stamp at the relay;
               emulation_error_ms: measured mean - expected mean, null on links that
               scripted events hit)
               (offered: states the sender published, one per tick; unforwarded: offered
               but never taken by the relay, e.g. after it died, in a log cut short of
               the states sent long enough before its end; sent >= delivered + lost)
    link_summary  source, count, sent, delivered, lost, offered, unforwarded,
               max_abs_mean_error_ms, max_abs_emulation_error_ms (both over the links
               no scripted event hits), hit_by_events (how many links events hit)
    netem      messages, lost, release_error_ms{...} (released - due: the scheduled instant,
               or the tick batch's) | null (run logs with /netem/events)
    clocks     roles[{role, offset_ms, rtt_ms}], max_abs_offset_ms, max_offset_role,
               max_rtt_ms, warn_above_ms, warning | null (run logs: each role's clock
               against the launcher's, measured before t0)
    messages   invalid, invalid_by_role, commands
    stats      {role: last counters} | null (run logs: ticks, missed_ticks, late_steps, ...)
    events     counts{kind: n}, faults[...], zeroed_robot_s, zeroed_fraction,
               zeroed_after_exit_robot_s
    network_events  [{what, happened, at_s, duration_s, end_s, links, sent, lost, delay_mean_ms,
                     delay_before_mean_ms, error_at_start_m,
               settled_at_start, before_max_m, during_max_m, after_max_m, ended,
               time_to_recover_s}]: each scripted [[netem.event]], messages sent on its
               links during it (null without link events) and max |e_ij| before / during /
               after it (delayfleet.analysis.metrics.EventWindow)

Units are in the key names (``_m``, ``_s``, ``_ms``, ``_us``); energies are J/kg.
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Mapping
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from delayfleet import unicycle
from delayfleet.analysis import metrics as M
from delayfleet.analysis.reader import Diagnostics, LinkEvents, LogData, read_log
from delayfleet.channels import RUN_INFO
from delayfleet.errors import LogError, ScenarioError
from delayfleet.fidelity import (
    DELIVERY_EXCESS_P99_MS_MAX,
    MISSED_PCT_MAX,
    RELAY_ERROR_P99_MS_MAX,
    TICK_LATE_P99_MS_MAX,
    breaches,
)
from delayfleet.netem.core import release_targets_ns
from delayfleet.netem.links import LinkModel, build_links, exact_delays_ms
from delayfleet.netem.node import BATCH_NS
from delayfleet.scenario import Scenario, parse_scenario

__all__ = [
    "Report",
    "analyze",
    "analyze_log",
    "edges_of",
    "format_summary",
    "report_json",
    "scenario_of",
    "simulated",
]

Report = dict[str, Any]

_FAULTS_LISTED = 10


def _plain(obj: Any) -> Any:
    """JSON-ready: numpy scalars to Python, non-finite floats to None, tuples to lists."""
    if isinstance(obj, dict):
        return {str(k): _plain(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_plain(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _plain(obj.tolist())
    if isinstance(obj, np.bool_ | bool):
        return bool(obj)
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, float | np.floating):
        v = float(obj)
        return v if math.isfinite(v) else None
    return obj


def scenario_of(log: LogData) -> Scenario:
    """The log's scenario (``/run/info``), parsed into the typed model.

    Raises
    ------
    LogError: the log's scenario does not parse (every issue is listed).
    """
    try:
        return parse_scenario(log.scenario, f"{log.source} {RUN_INFO} scenario")
    except ScenarioError as exc:
        raise LogError(f"{log.source}: the log's scenario does not parse: {exc}") from None


def edges_of(scenario: Scenario | Mapping[str, Any]) -> tuple[M.I64, M.I64, M.F64]:
    """Formation edges of a scenario (or of its dict form) as (E,) arrays i, j, d [m]."""
    sc = scenario if isinstance(scenario, Scenario) else parse_scenario(scenario)
    edges = sc.formation.edges
    i = np.array([e.i for e in edges], dtype=np.int64)
    j = np.array([e.j for e in edges], dtype=np.int64)
    d = np.array([e.d for e in edges], dtype=np.float64)
    return i, j, d


def _dist(dist: M.Distribution) -> dict[str, Any] | None:
    if dist.count == 0:
        return None
    return {"mean": dist.mean, "p50": dist.p50, "p99": dist.p99, "max": dist.max}


def _run(log: LogData, sc: Scenario) -> dict[str, Any]:
    t = log.truth.t
    c = sc.control
    return {
        "name": sc.run.name,
        "mode": log.info.get("mode"),
        "passivity": c.passivity,
        "robots": log.robots,
        "edges": len(sc.formation.edges),
        "duration_s": _duration_s(t),
        "configured_duration_s": sc.run.duration_s,
        "seed": sc.run.seed,
        "netem_scale": sc.netem.scale,
        # the resolved scenario's digest: two logs of one scenario (and seed) share it
        "scenario_digest": sc.digest(),
        "hold": c.hold,
        "solver": c.solver,
        "rate_hz": c.rate_hz,
        "h0": c.h0,
        "version": log.info.get("version"),
        "access": log.info.get("access"),
        **_outcome(log),
    }


def _duration_s(t: M.F64) -> float:
    """From the first truth record to the last [s], through whole nanoseconds: a record's
    ``t`` is the world's ns since t0 / 1e9 (correctly rounded), but a difference of two
    such need not be (logs written before that used ns * 1e-9, an ulp off: 60e9 * 1e-9 is
    60.00000000000001); rounded to the ns of the log's clock, then divided by 1e9 (one
    rounding), a 60 s run lasts 60.0 s."""
    if not t.size:
        return 0.0
    return round(float(t[-1] - t[0]) * 1e9) / 1e9


def _outcome(log: LogData) -> dict[str, Any]:
    """Whether the run completed, and if not why: from its stop and child_exit events.

    ``outcome``: complete (ran to its end), diverged (stopped at the stop radius: a
    result), failed children (ran to its end while child processes died), interrupted,
    aborted, failed (the simulator: a role's code raised, e.g. a filter of one's own),
    stopped (another stop request), truncated (no stop event: the recorder was killed or
    the world died).
    """
    stops = [str(e.get("detail", "")) for e in log.events if e.get("kind") == "stop"]
    dead = [str(e.get("detail", "")) for e in log.events if e.get("kind") == "child_exit"]
    # the fleet's world stops with "diverged: <why>", the simulator with <why> itself
    # (the detail of its "diverged" event): one outcome either way
    why_diverged = {str(e.get("detail", "")) for e in log.events if e.get("kind") == "diverged"}
    if not stops:
        why = "no stop event: the recorder ended before the run did"
        return {"completed": False, "outcome": "truncated", "outcome_detail": why}
    # the fleet's world records a stop it was sent as "stop requested: <reason>": the
    # reason is the detail ("aborted: stop requested: aborted: agent/3 ..." said it twice)
    detail = stops[-1].removeprefix("stop requested: ")
    if detail == "end of run":
        kind = "failed children" if dead else "complete"
    elif detail.startswith("failed: "):  # first: its error's text may say "interrupted"
        kind = "failed"
    elif detail.startswith("diverged") or detail in why_diverged:
        kind = "diverged"
    elif "interrupted" in detail or "signal" in detail:
        kind = "interrupted"
    elif "aborted" in detail:
        kind = "aborted"
    else:
        kind = "stopped"
    told = [d for d in dead if d not in detail]  # an abort's stop already names its deaths
    if told:
        detail = f"{detail}; " + "; ".join(told)
    return {
        "completed": kind in ("complete", "diverged"),
        "outcome": kind,
        "outcome_detail": None if kind == "complete" else detail,
    }


AGENT_ENDED = "its agent's process ended"
"""What the world's fault event says when it zeroed a robot because the launcher saw its
agent's process end (delayfleet.world.node), not because its commands came late."""

STALL_MS = 100.0
"""The world records a ``stall`` event for a step this much after the previous one [ms]
(delayfleet.world.process.STALL_NS); the analysis counts each as a breach of fidelity."""

ZEROED_WARN_FRACTION = 0.001
"""The summary warns when inputs were zeroed for this share of the robots' time or more."""


def _inbox_late(report: Report) -> str:
    """The share of tick-batched states that came after the tick that should use them
    (the agents' counters), as a clause, when there were any: each such state counts one
    control period late, which is what widens the delivered delay under load."""
    stats = report.get("stats") or {}
    agents = [v for k, v in stats.items() if k.startswith("agent/") and isinstance(v, dict)]
    late = sum(int(a.get("inbox_late") or 0) for a in agents)
    on_time = sum(int(a.get("inbox_on_time") or 0) for a in agents)
    if not late:
        return ""
    return (
        f"; {late} of {late + on_time} states came after the tick that should use them (each "
        "counts as delivered at the next tick, a control period late)"
    )


def _events(log: LogData, robots: int) -> tuple[dict[str, Any], str | None]:
    """Counts by kind, the first faults, and how long inputs were zeroed: from each fault
    (the world zeroed a robot's input) to its robot's next recovered event, or to the end
    of the truth; summed over robots [robot-s] and as a share of robots x the run's span."""
    counts: dict[str, int] = {}
    faults: list[dict[str, Any]] = []
    diverged: str | None = None
    zeroed_since: dict[int, tuple[float, bool]] = {}  # robot -> (since [s], its agent ended)
    zeroed_s = ended_s = 0.0
    for e in log.events:
        kind = str(e.get("kind", "?"))
        counts[kind] = counts.get(kind, 0) + 1
        if kind == "diverged" and diverged is None:
            diverged = str(e.get("detail", ""))
        if kind == "fault" and len(faults) < _FAULTS_LISTED:
            faults.append({"t": e.get("t"), "robot": e.get("robot"), "detail": e.get("detail")})
        robot, t = e.get("robot"), e.get("t")
        if isinstance(robot, int) and isinstance(t, int | float):
            if kind == "fault":
                ended = AGENT_ENDED in str(e.get("detail", ""))
                zeroed_since.setdefault(robot, (float(t), ended))
            elif kind == "child_exit" and robot in zeroed_since:
                # the launcher's word came after its command timeout zeroed it (a remote
                # robot lost: 15 s after): the whole span is its agent's end, not lateness
                zeroed_since[robot] = (zeroed_since[robot][0], True)
            elif kind == "recovered" and robot in zeroed_since:
                since, ended = zeroed_since.pop(robot)
                zeroed_s += float(t) - since
                ended_s += float(t) - since if ended else 0.0
    truth_t = log.truth.t
    span = float(truth_t[-1] - truth_t[0]) if len(truth_t) > 1 else 0.0
    end = float(truth_t[-1]) if len(truth_t) else 0.0
    for since, ended in zeroed_since.values():
        zeroed_s += max(0.0, end - since)
        ended_s += max(0.0, end - since) if ended else 0.0
    fraction = zeroed_s / (robots * span) if robots and span > 0 else None
    return {
        "counts": dict(sorted(counts.items())),
        "faults": faults,
        "zeroed_robot_s": zeroed_s,
        "zeroed_fraction": fraction,
        "zeroed_after_exit_robot_s": ended_s,
    }, diverged


def _filter(log: LogData, sc: Scenario) -> dict[str, Any]:
    per_robot: list[float | None] = []
    all_iv: list[M.F64] = []
    sigma_max: float | None = None
    stale = 0
    not_heard = 0
    ticks = 0
    # whether this log records the believed positions at all (a robot that never heard
    # anyone has none in any tick; in a short run, nobody may have heard anyone)
    beliefs = log.beliefs_recorded or any(d.heard.any() for d in log.diag.values())
    grace = _first_state_due_s(sc)
    for r in range(log.robots):
        dg = log.diag.get(r)
        if dg is None or len(dg) == 0:
            per_robot.append(None)
            continue
        iv = M.intervention(dg.u_t, dg.u_hat)
        all_iv.append(iv)
        per_robot.append(M.distribution(iv).mean)
        s = M.distribution(dg.sigma).max
        if s is not None:
            sigma_max = s if sigma_max is None else max(sigma_max, s)
        timed_out, unheard = _stale_kinds(dg, beliefs)
        unheard &= dg.t > grace.get(r, 0.0)  # not at the start, while first states travel
        stale += int(np.count_nonzero(timed_out))
        not_heard += int(np.count_nonzero(unheard))
        ticks += len(dg)
    overall = M.distribution(np.concatenate(all_iv) if all_iv else np.zeros(0))
    # what the robots were sent against the nominal input: with hold = applied, qp2 acts
    # through sigma (u = u_t - sigma x), which |u_t - u_hat| does not show
    sent = [M.intervention(dg.u, dg.u_hat) for dg in log.diag.values() if len(dg)]
    applied = M.distribution(np.concatenate(sent) if sent else np.zeros(0))
    qp = M.qp_metrics([d.status for d in log.diag.values()], [])
    diags = list(log.diag.values())
    changed = M.changed_fraction(
        [dg.u_t for dg in diags], [dg.u_hat for dg in diags], [dg.sigma for dg in diags]
    )
    return {
        "active_fraction": qp.active_fraction,
        "changed_fraction": changed,
        "intervention_mean": overall.mean,
        "intervention_max": overall.max,
        "applied_change_mean": applied.mean,
        "intervention_mean_per_robot": per_robot,
        "sigma_max": sigma_max,
        "stale_tick_fraction": stale / ticks if ticks else None,
        "unheard_tick_fraction": not_heard / ticks if ticks else None,
    }


def _first_state_due_s(sc: Scenario) -> dict[int, float]:
    """Per robot, when every neighbour's first state should have arrived [s after t0]: the
    slowest incoming link's mean delay (as drawn for the run's seed, after netem.scale)
    plus ``world.odom_latency_s`` (a sender's first state waits for its first odometry)
    plus two control periods (the sender's first tick, and the receiver's tick that uses
    it). Before it, a neighbour not heard yet is the start-up, not a fault."""
    period = sc.control.period_ns * 1e-9
    first_odometry = sc.world.odom_latency_s
    slowest: dict[int, float] = {}
    for (_, dst), model in _link_models(sc).items():
        mean = model.mean_delay_ms  # infinite for a Pareto tail index <= 1
        if not math.isfinite(mean):
            mean = model.base_delay_ms + 10.0 * model.scale * model.spec.jitter.scale_ms
        slowest[dst] = max(slowest.get(dst, 0.0), mean * 1e-3)
    return {r: d + first_odometry + 2 * period for r, d in slowest.items()}


def _stale_kinds(dg: Diagnostics, beliefs: bool) -> tuple[NDArray[np.bool_], NDArray[np.bool_]]:
    """Per tick: a neighbour's data dropped as timed out (heard, then older than
    ``control.neighbour_timeout_s``), and a neighbour not heard from yet (at the start,
    a link's first state takes that link's delay). Held but unused neighbours are the timed
    out ones; the rest of the stale ones were never heard. A log without the believed
    positions (``neighbour_z``: ``beliefs`` False, no robot of it has any) cannot tell them
    apart: every stale tick counts as timed out."""
    if not beliefs:
        return dg.stale > 0, np.zeros(len(dg), dtype=np.bool_)
    timed_out = dg.heard - dg.neighbours
    return timed_out > 0, dg.stale - timed_out > 0


def _timing(log: LogData) -> dict[str, Any]:
    late = [d.tick_late_ms for d in log.diag.values()]
    late_dist = M.distribution(np.concatenate(late) if late else np.zeros(0))
    # missed_ticks counts up; -1 marks a record without the field (which may be the last)
    missed = [
        int(d.missed_ticks.max()) for d in log.diag.values() if len(d) and d.missed_ticks.max() >= 0
    ]
    ages = [d.odom_age_ms for d in log.diag.values()]
    age_dist = M.distribution(np.concatenate(ages) if ages else np.zeros(0))
    # ticks with no odometry yet send nothing and leave no diagnostics: only the agents'
    # counters know them
    blind = [
        int(c["blind_ticks"])
        for role, c in log.stats.items()
        if role.startswith("agent/") and isinstance(c.get("blind_ticks"), int | float)
    ]
    return {
        "tick_late_ms": _dist(late_dist),
        "missed_ticks": sum(missed) if missed else None,
        "blind_ticks": sum(blind) if blind else None,
        "odom_age_ms": _dist(age_dist),
    }


ODOM_AGE_EXCESS_P99_MS_MAX = 5.0
"""[ms] The analysis's fifth fidelity threshold (not the world's live monitor): the 99th
percentile of the odometry's age beyond what the scenario configures. A stalled world
sends a tick's odometry late and the tick uses the previous one, a period old."""


def _fidelity(
    log: LogData, sc: Scenario, timing: dict[str, Any], relay: M.F64
) -> dict[str, Any] | None:
    """Whether a fleet run was the configured one (:mod:`delayfleet.fidelity`): over the
    whole run, and the windows the world judged unfaithful while it ran (``relay``: the
    relay's release errors [ms], :func:`relay_error_ms`). None for a simulation (exact by
    construction)."""
    if log.info.get("mode") != "run":
        return None
    slots = sum(len(d) for d in log.diag.values()) + (timing["missed_ticks"] or 0)
    missed_pct = 100 * (timing["missed_ticks"] or 0) / slots if slots else None
    late = (timing["tick_late_ms"] or {}).get("p99")
    exact = exact_delays_ms(sc, _link_models(sc))
    excess = [
        dl.delay_ms - np.array([exact.get((int(s), dst), np.nan) for s in dl.src])
        for dst, dl in log.deliveries.items()
        if dl.src.size
    ]
    ex = np.concatenate(excess) if excess else np.zeros(0)
    ex = ex[np.isfinite(ex)]
    figures = {
        "missed_pct": missed_pct,
        "tick_late_p99_ms": late,
        "relay_error_p99_ms": float(np.percentile(relay, 99)) if relay.size else None,
        "delivery_excess_p99_ms": float(np.percentile(ex, 99)) if ex.size else None,
    }
    found = breaches(*figures.values())
    # odometry older than the scenario says (its latency, plus a sample period when it is
    # sampled at a rate): a tick that used the previous tick's odometry (a stalled world)
    w = sc.world
    expected_ms = 1e3 * (w.odom_latency_s + (1.0 / w.odom_rate_hz if w.odom_rate_hz else 0.0))
    ages = [dg.odom_age_ms[np.isfinite(dg.odom_age_ms)] for dg in log.diag.values()]
    age = np.concatenate(ages) if ages else np.zeros(0)
    odom_excess = float(np.percentile(age, 99)) - expected_ms if age.size else None
    if odom_excess is not None and odom_excess > ODOM_AGE_EXCESS_P99_MS_MAX:
        found.append(
            f"odometry age p99 {odom_excess + expected_ms:.2f} ms, {odom_excess:.2f} ms more "
            f"than configured (> {ODOM_AGE_EXCESS_P99_MS_MAX:g} ms): ticks used older states"
        )
    # a fleet that exchanged no state at all is no emulation of the configured network
    # (e.g. no relay ran): its delays cannot breach a threshold, so say it here
    delivered = sum(int(dl.src.size) for dl in log.deliveries.values())
    offered = sum(len(d) for d in log.diag.values())
    if sc.formation.edges and offered and not delivered and log.link_events is None:
        found.append(f"no neighbour state was delivered ({offered} ticks sent theirs)")
    # a world that stopped (stopped, starved): the physics went on, nobody ran it
    # (the interval is integrated exactly when it resumes), and the ticks meanwhile are
    # often not recorded, so no figure above sees it (a trial's 3 s SIGSTOP read faithful)
    stalls = [
        float(m.group(1))
        for e in log.events
        if e.get("kind") == "stall"
        and (m := re.search(r"step (\d+(?:\.\d+)?) ms after", str(e.get("detail", ""))))
    ]
    if stalls:
        found.append(
            f"the world stalled {len(stalls)} time(s), the longest {max(stalls):.0f} ms "
            f"(a step more than {STALL_MS:g} ms after the previous one)"
        )
    windows = sum(1 for e in log.events if e.get("kind") == "unfaithful")
    return {
        **figures,
        "odom_age_excess_p99_ms": odom_excess,
        "world_stalls": len(stalls),
        "world_stall_max_ms": max(stalls) if stalls else None,
        "thresholds": {
            "missed_pct": MISSED_PCT_MAX,
            "tick_late_p99_ms": TICK_LATE_P99_MS_MAX,
            "relay_error_p99_ms": RELAY_ERROR_P99_MS_MAX,
            "delivery_excess_p99_ms": DELIVERY_EXCESS_P99_MS_MAX,
            "odom_age_excess_p99_ms": ODOM_AGE_EXCESS_P99_MS_MAX,
        },
        "unfaithful_windows": windows,
        # nothing measured (no timing, no releases, no deliveries, no window): cannot tell
        "faithful": None
        if all(v is None for v in figures.values())
        and odom_excess is None
        and not found
        and windows == 0
        else not found and windows == 0,
        "breaches": found,
    }


EVENT_BATCH_S = BATCH_NS * 1e-9
"""[s] A relay sends its link events to the recorder this often (netem.node.BATCH_NS)."""


def _model_delays(
    sc: Scenario | None, model: LinkModel | None, messages: int | None, delivered: Any = None
) -> M.F64 | None:
    """The delays [ms] the link's model alone gives this run's messages: the same seeded
    draws, one message per control period, FIFO push-back and the zero clamp included
    (netem.links.LinkModel.expected_delays_ms), of the first ``delivered`` to arrive if
    that is a count (those still in flight at the end were never measured); None without
    a scenario that parses."""
    if sc is None or model is None:
        return None
    keep = max(1, delivered) if isinstance(delivered, int) else None
    n = max(1, min(messages or 4000, 100_000))
    return model.expected_delays_ms(sc.control.period_ns, n, keep)


_LINK_MODELS: dict[str, dict[tuple[int, int], LinkModel]] = {}


def _link_models(sc: Scenario) -> dict[tuple[int, int], LinkModel]:
    """The scenario's link models (those of the last scenario asked for are kept: compare
    analyses several logs of one scenario); one digest per call, so once per report."""
    key = sc.digest()
    if key not in _LINK_MODELS:
        _LINK_MODELS.clear()
        _LINK_MODELS[key] = build_links(sc)
    return _LINK_MODELS[key]


_NO_ROWS = np.zeros(0, dtype=np.int64)


def _link_rows(ev: LinkEvents | None) -> dict[tuple[int, int], M.I64]:
    """Per directed link (from, to), the positions of its rows in ``ev``, in order: one
    sort of the M rows instead of a mask over all of them for every link."""
    if ev is None or ev.src.size == 0:
        return {}
    width = int(ev.dst.max()) + 1
    small = int(ev.src.max()) * width + width < 1 << 15
    # 16-bit keys where they fit: numpy's stable sort of those is a radix sort, and the
    # keys of M rows take 2 M bytes
    kind = np.dtype(np.int16 if small else np.int64)
    key: NDArray[np.integer] = ev.src.astype(kind) * width + ev.dst.astype(kind)
    order = np.argsort(key, kind="stable")
    keys, starts = np.unique(key[order], return_index=True)
    ends = np.append(starts[1:], order.size)
    return {
        (int(k) // width, int(k) % width): order[a:b]
        for k, a, b in zip(keys, starts, ends, strict=True)
    }


def _links(
    log: LogData, sc: Scenario | None = None, rows_of: dict[tuple[int, int], M.I64] | None = None
) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    """The per-link rows and their summary; ``rows_of``: :func:`_link_rows` of the log's
    link events (computed here when not given)."""
    configured: dict[tuple[int, int], dict[str, Any]] = {}
    for link in log.info.get("links") or []:
        if isinstance(link, dict) and isinstance(link.get("from"), int):
            configured[(link["from"], link["to"])] = link
    stats: dict[tuple[int, int], dict[str, Any]] = {}
    for link in log.link_stats or []:
        if isinstance(link.get("from"), int) and isinstance(link.get("to"), int):
            stats[(link["from"], link["to"])] = link
    keys = sorted(set(configured) | set(stats))
    ev = log.link_events
    # the links an event hit: one that starts after the log's end never happened, nor
    # one shorter than the relay's 1 ns
    end_s = float(log.truth.t[-1]) if len(log.truth.t) else math.inf
    happened = [] if sc is None else [e for e in sc.netem.events if e.at_s < end_s and not e.empty]
    evented = {(i, j) for i, j in keys if any(e.hits(i, j) for e in happened)}
    models = {} if sc is None else _link_models(sc)
    if rows_of is None:
        rows_of = _link_rows(ev)
    truncated = not any(e.get("kind") == "stop" for e in log.events)
    period_s = 0.0 if sc is None else sc.control.period_ns * 1e-9
    rows: list[dict[str, Any]] = []
    for src, dst in keys:
        cfg = configured.get((src, dst), {})
        st = stats.get((src, dst), {})
        row: dict[str, Any] = {
            "from": src,
            "to": dst,
            "configured_mean_ms": cfg.get("configured_mean_ms", st.get("configured_mean_ms")),
            "measured_mean_ms": None,
            "measured_p50_ms": None,
            "measured_p99_ms": None,
            "expected_mean_ms": None,
            "expected_p50_ms": None,
            "expected_p99_ms": None,
            "realized_mean_ms": None,
            "emulation_error_ms": None,
            "sent": st.get("sent"),
            "delivered": st.get("delivered"),
            "lost": st.get("lost"),
            "source": None,
            # its delays include scripted events': not compared with the configured or
            # the model's (the events' lines judge them)
            "hit_by_events": (src, dst) in evented,
        }
        model = _model_delays(sc, models.get((src, dst)), st.get("sent"), st.get("delivered"))
        if model is not None and model.size:
            row.update(
                expected_mean_ms=float(np.mean(model)),
                expected_p50_ms=float(np.percentile(model, 50)),
                expected_p99_ms=float(np.percentile(model, 99)),
            )
        at = rows_of.get((src, dst), _NO_ROWS)  # this link's rows of the link events
        if ev is not None:  # what the relay did: release - sender stamp of each message
            released, sent = ev.released_ns[at], ev.sent_ns[at]
            m = np.isfinite(released)
            if np.any(m):
                row["realized_mean_ms"] = float(np.mean(released[m] - sent[m]) * 1e-6)
        dl = log.deliveries.get(dst)
        if dl is not None:
            dist = M.distribution(dl.delay_ms[dl.src == src])
            row.update(
                measured_mean_ms=dist.mean,
                measured_p50_ms=dist.p50,
                measured_p99_ms=dist.p99,
                source="delivery",
            )
            if row["delivered"] is None:
                row["delivered"] = dist.count
        elif st:
            row.update(
                measured_mean_ms=st.get("measured_mean_ms"),
                measured_p50_ms=st.get("measured_p50_ms"),
                measured_p99_ms=st.get("measured_p99_ms"),
                source="link_stats",
            )
        if not st and ev is not None:
            row["sent"] = int(at.size)
            row["lost"] = int(np.count_nonzero(ev.lost[at]))
            if log.deliveries.get(dst) is None:
                row["delivered"] = int(np.count_nonzero(np.isfinite(ev.released_ns[at])))
        # what the sender offered the relay: one state per tick (the state's tick counter
        # runs with the diagnostics'), and what the relay never took (a dead relay): sent
        # is at least what arrived or was dropped by the model, whatever the relay managed
        # to report before it died
        dg = log.diag.get(src)
        offered = int(np.max(dg.tick)) + 1 if dg is not None and len(dg.tick) else None
        row["offered"] = offered
        row["unforwarded"] = None
        if isinstance(row["sent"], int):
            done = (row["delivered"] or 0) + (row["lost"] or 0)
            row["sent"] = max(row["sent"], done)
            settled = offered
            if truncated and dg is not None and offered is not None:
                # a log cut short (no stop event) ends with states still in flight, whose
                # link events were never written: only those sent long enough before its
                # end to be released (the link's longest delay) and recorded (the relay's
                # event batch, a period) count
                longest = float(np.max(model)) if model is not None and model.size else None
                if longest is None and isinstance(row["configured_mean_ms"], float):
                    longest = row["configured_mean_ms"]
                settled = None
                if longest is not None:
                    cutoff = end_s - longest * 1e-3 - EVENT_BATCH_S - 2 * period_s
                    before = dg.tick[dg.t <= cutoff]
                    settled = int(np.max(before)) + 1 if before.size else 0
            if settled is not None and (st or not log.damaged_chunks):  # (else sent came
                # from the link events, less those of the damaged chunks: nothing to say)
                row["unforwarded"] = max(0, settled - row["sent"])
        # the emulation's error: measured against what the model itself gives (not
        # judged on links that scripted events hit: their extra delay is the events')
        if (
            isinstance(row["measured_mean_ms"], float)
            and isinstance(row["expected_mean_ms"], float)
            and (src, dst) not in evented
        ):
            row["emulation_error_ms"] = row["measured_mean_ms"] - row["expected_mean_ms"]
        rows.append(row)

    def total(key: str) -> int | None:
        vals = [r[key] for r in rows if isinstance(r[key], int)]
        return sum(vals) if vals else None

    errs = [
        abs(r["measured_mean_ms"] - r["configured_mean_ms"])
        for r in rows
        if isinstance(r["measured_mean_ms"], float)
        and isinstance(r["configured_mean_ms"], float)
        and not r["hit_by_events"]
    ]
    emu = [abs(r["emulation_error_ms"]) for r in rows if isinstance(r["emulation_error_ms"], float)]
    sources = sorted({r["source"] for r in rows if r["source"]})
    summary = {
        "source": "+".join(sources) if sources else None,
        "count": len(rows),
        "sent": total("sent"),
        "delivered": total("delivered"),
        "lost": total("lost"),
        "offered": total("offered"),
        "unforwarded": total("unforwarded"),
        "unrecorded": _unrecorded_releases(log),
        "released": _released_by_the_end(log),
        "max_abs_mean_error_ms": max(errs) if errs else None,
        "max_abs_emulation_error_ms": max(emu) if emu else None,
        "hit_by_events": sum(1 for r in rows if r["hit_by_events"]),
    }
    return rows, summary


def _released_by_the_end(log: LogData) -> int | None:
    """Link events released by the run's end (:func:`run_end_ns`; all without it): the
    relay goes on releasing what falls due while the roles stop, which no agent takes.
    None without link events."""
    ev = log.link_events
    if ev is None:
        return None
    end = run_end_ns(log)
    with np.errstate(invalid="ignore"):
        ok = np.isfinite(ev.released_ns) & (True if end is None else ev.released_ns <= end)
    return int(np.count_nonzero(ok))


def _unrecorded_releases(log: LogData) -> int | None:
    """Releases the relays counted (their ``released`` counters, at their stop) beyond the
    link events the log holds with a release: link events the world never recorded (it
    was stalled, or died), not messages the relay failed to forward. None without the
    counters or the link events."""
    counts = [
        int(c["released"])
        for role, c in log.stats.items()
        if role.startswith("netem/") and isinstance(c.get("released"), int | float)
    ]
    ev = log.link_events
    if not counts or ev is None:
        return None
    return max(0, sum(counts) - int(np.count_nonzero(np.isfinite(ev.released_ns))))


def _unrecorded_ticks(log: LogData) -> int | None:
    """Ticks the agents counted (their ``ticks`` counters) beyond the diagnostics records
    the log holds: records the world never wrote (it was stalled, or died first), which no
    statistic of the analysis sees. None without the counters."""
    missing = [
        max(0, int(c["ticks"]) - (len(d) if (d := log.diag.get(int(role[6:]))) is not None else 0))
        for role, c in log.stats.items()
        if role.startswith("agent/") and role[6:].isdigit() and isinstance(c.get("ticks"), int)
    ]
    return sum(missing) if missing else None


# Above this a role's clock offset from the launcher's is flagged (launch/fleet.py
# announces it at start too): delays between hosts are measured from the sender's stamp to
# the receiver's clock, so the offset adds to them
CLOCK_WARN_MS = 2.0


def _clocks(log: LogData) -> dict[str, Any] | None:
    rows = [
        r
        for r in log.clocks or []
        if isinstance(r.get("offset_ms"), float | int) and isinstance(r.get("rtt_ms"), float | int)
    ]
    if not rows:
        return None
    worst = max(rows, key=lambda r: abs(r["offset_ms"]))
    return {
        "roles": rows,
        "max_abs_offset_ms": abs(float(worst["offset_ms"])),
        "max_offset_role": worst.get("role"),
        "max_rtt_ms": max(float(r["rtt_ms"]) for r in rows),
        "warn_above_ms": CLOCK_WARN_MS,
        "warning": abs(float(worst["offset_ms"])) > CLOCK_WARN_MS,
    }


def relay_error_ms(log: LogData, sc: Scenario) -> M.F64:
    """Released - when the relay meant to release, per released message [ms]
    (:func:`~delayfleet.netem.core.release_targets_ns`: the scheduled instant, or the
    inbox batch's), of the messages due by the run's end (:func:`run_end_ns`): those still
    in flight when the run ended are released while the roles stop, often a few ms late,
    which says nothing about the experiment (and the world's 2 s windows never judge them
    either). All of them when the end is not known."""
    ev = log.link_events
    if ev is None:
        return np.zeros(0)
    ok = np.isfinite(ev.released_ns) & np.isfinite(ev.scheduled_ns) & ~ev.lost
    mode, t0 = str(log.info.get("mode")), int(log.info.get("t0_ns") or 0)
    netem = log.scenario.get("netem")
    if not isinstance(netem, dict) or "delivery" not in netem:
        mode = "per message"  # a log from before tick batches: every release on its own
    due = release_targets_ns(
        sc,
        mode,
        t0,
        ev.dst[ok].astype(np.int64),
        ev.scheduled_ns[ok],
        ev.sent_ns[ok],
        ev.released_ns[ok],
    )
    err = np.asarray((ev.released_ns[ok] - due) * 1e-6, dtype=np.float64)
    end = run_end_ns(log)
    return err if end is None else err[due <= end]


def _configured_means_ms(report: Report) -> list[float]:
    """Every link's configured mean delay [ms] that the report knows (0 ms included)."""
    return [r["configured_mean_ms"] for r in report["links"] if r["configured_mean_ms"] is not None]


def run_end_ns(log: LogData) -> int | None:
    """When the run ended [ns, host clock]: its last ``stop`` event (the world's last step:
    the end, a divergence, a stop), else its last ground-truth record (a log cut short);
    None without t0 or either."""
    t0 = log.info.get("t0_ns")
    if not isinstance(t0, int) or t0 <= 0:
        return None
    stops = [
        e["t"]
        for e in log.events
        if e.get("kind") == "stop" and isinstance(e.get("t"), float | int)
    ]
    if stops:
        return t0 + round(float(stops[-1]) * 1e9)
    t = log.truth.t
    return t0 + round(float(t[-1]) * 1e9) if t.size else None


def _netem(log: LogData, err_ms: M.F64) -> dict[str, Any] | None:
    ev = log.link_events
    if ev is None:
        return None
    return {
        "messages": int(ev.src.shape[0]),
        "lost": int(np.count_nonzero(ev.lost)),
        "release_error_ms": _dist(M.distribution(err_ms)),
    }


def _messages(log: LogData) -> dict[str, Any]:
    invalid_by_role: dict[str, int] = {}
    for role, counters in log.stats.items():
        inv = counters.get("invalid")
        if isinstance(inv, dict):
            invalid_by_role[role] = sum(int(v) for v in inv.values() if isinstance(v, int | float))
        elif isinstance(inv, int | float):
            invalid_by_role[role] = int(inv)
    return {
        "invalid": sum(invalid_by_role.values()) if log.stats else None,
        "invalid_by_role": dict(sorted(invalid_by_role.items())) if log.stats else None,
        "commands": sum(log.commands.values()) if log.commands else None,
        "unrecorded_ticks": _unrecorded_ticks(log),
    }


def _network_events(
    log: LogData, sc: Scenario, err_max: M.F64, rows_of: dict[tuple[int, int], M.I64]
) -> list[dict[str, Any]]:
    out = []
    links = sc.formation.directed_links()
    ev = log.link_events
    windows = M.event_windows(
        log.truth.t,
        err_max,
        [(e.at_s, e.duration_s) for e in sc.netem.events],
        sc.run.duration_s,
        1.0 / sc.world.record_hz,
        stopped_early=any(e.get("kind") == "diverged" for e in log.events),
    )
    for e, win in zip(sc.netem.events, windows, strict=True):
        hit = [k for k in links if e.hits(*k)]
        sent = lost = None
        delay_during = delay_before = None
        if ev is not None:
            # in integer ns from t0, as the relay decides which messages an event hits
            rel_ns = ev.sent_ns - int(log.info.get("t0_ns") or 0)
            lo, hi = round(e.at_s * 1e9), round((e.at_s + e.duration_s) * 1e9)
            on = np.zeros(ev.src.shape, dtype=bool)
            for a, b in hit:
                on[rows_of.get((a, b), _NO_ROWS)] = True
            during = on & (rel_ns >= lo) & (rel_ns < hi)
            sent = int(np.count_nonzero(during))
            lost = int(np.count_nonzero(during & ev.lost))
            before = on & (rel_ns >= 2 * lo - hi) & (rel_ns < lo)
            delay_during = _emulated_delay_mean_ms(ev, during)
            delay_before = _emulated_delay_mean_ms(ev, before)
        out.append(
            {
                "what": e.describe(),
                # False: it starts at or after the end of the log's ground truth (e.g. a run
                # made shorter by --set run.duration_s), or lasts less than the relay's 1 ns:
                # it never happened
                "happened": bool(log.truth.t.size)
                and win.at_s < float(log.truth.t[-1])
                and not e.empty,
                "duration_s": e.duration_s,
                "links": len(hit),
                "sent": sent,
                "lost": lost,
                # the network model's delay (scheduled - sent) of the messages it delivered
                # on the links it hits, sent during it and over as long before it [ms]
                "delay_mean_ms": delay_during,
                "delay_before_mean_ms": delay_before,
                **asdict(win),
            }
        )
    return out


def _emulated_delay_mean_ms(ev: LinkEvents, rows: NDArray[np.bool_]) -> float | None:
    """Mean of scheduled - sent [ms] over the rows that were not lost; None if none."""
    keep = rows & ~ev.lost & np.isfinite(ev.scheduled_ns)
    if not keep.any():
        return None
    return float(np.mean(ev.scheduled_ns[keep] - ev.sent_ns[keep]) * 1e-6)


def formation_points(sc: Scenario, z: M.F64, theta: M.F64 | None) -> M.F64:
    """What the formation is judged on, (T, N, 2) [m]: the positions z, or with unicycles
    (headings theta (T, N) [rad]) the points ahead of the axles, which the law controls.
    The analysis and the sweep's metrics (delayfleet.launch.sweep) both judge these."""
    return unicycle.formation_points(z, theta, sc.robot.projection_distance_m)


def analyze(log: LogData) -> Report:
    """The report of a log that has been read (pure: no I/O). See the module docstring."""
    sc = scenario_of(log)
    truth = log.truth
    events, diverged_detail = _events(log, sc.robots)
    i, j, d = edges_of(sc)
    pts = formation_points(sc, truth.z, truth.theta)
    form = M.formation_metrics(truth.t, pts, i, j, d, diverged_detail is not None)
    err_max = M.max_abs_edge_error(pts, i, j, d)
    h0 = sc.control.h0
    h0f = float(h0)
    energy0 = truth.energy[0] if truth.t.size else np.zeros(truth.robots)
    diags = list(log.diag.values())
    if truth.theta is None:
        en = M.energy_metrics(truth.t, truth.energy_peak, energy0, h0f, [dg.h for dg in diags])
    else:  # what the filter guarantees: the bound on the virtual double integrators
        # one entry per robot, in robot order: a robot without diagnostics is a None there
        per = [log.diag.get(r) for r in range(log.robots)]
        none = np.zeros(0)
        en = M.virtual_energy_metrics(
            [none if dg is None else dg.t for dg in per],
            [none if dg is None else dg.energy for dg in per],
            h0f,
            [dg.h for dg in diags],
        )
    qp = M.qp_metrics(
        [dg.status for dg in diags],
        [dg.solve_time_us for dg in diags],
        [dg.solve_cpu_us for dg in diags],
    )
    rows_of = _link_rows(log.link_events)
    links, link_summary = _links(log, sc, rows_of)
    timing = _timing(log)
    relay = relay_error_ms(log, sc)  # the fidelity's figure and the netem section's
    report: Report = {
        "log": log.source,
        "recovered": log.recovered,
        "recovery_note": log.recovery_note,
        "damaged_chunks": log.damaged_chunks,
        "skipped": dict(log.skipped),
        "run": _run(log, sc),
        "formation": {**asdict(form), "diverged_detail": diverged_detail},
        "proximity": {
            **asdict(M.proximity_metrics(truth.t, truth.z, sc.robot.radius_m)),
            **M.arena_metrics(truth.t, truth.z, sc.world.arena),
        },
        "passivity": {
            "h0": h0,
            "source": "truth" if truth.theta is None else "virtual",
            **asdict(en),
        },
        "unicycle": None
        if truth.theta is None
        else asdict(
            M.unicycle_metrics(
                truth.x,
                truth.energy_peak,
                sc.robot.projection_distance_m,
                [dg.omega for dg in diags],
                [dg.saturated for dg in diags],
                [dg.heading_error for dg in diags],
                [dg.v for dg in diags],
            )
        ),
        "qp": {
            "solves": qp.solves,
            "failures": qp.failures,
            "status_counts": qp.status_counts,
            "solve_time_us": _dist(qp.solve_time_us),
            "solve_cpu_us": _dist(qp.solve_cpu_us),
        },
        "filter": _filter(log, sc),
        "timing": timing,
        "fidelity": _fidelity(log, sc, timing, relay),
        "links": links,
        "link_summary": link_summary,
        "netem": _netem(log, relay),
        "clocks": _clocks(log),
        "messages": _messages(log),
        "stats": log.stats or None,
        "events": events,
        "network_events": _network_events(log, sc, err_max, rows_of),
    }
    out: Report = _plain(report)
    return out


def analyze_log(path: str | Path) -> Report:
    """Read the MCAP log at ``path`` and return its report.

    Raises
    ------
    LogError: the file is missing, not MCAP, lacks ``/run/info`` or ``/world/truth``, or
        its scenario does not parse.
    """
    return analyze(read_log(path))


def report_json(report: Report | list[Report], indent: int | None = 2) -> str:
    """One JSON document (strict: no NaN) of a report or a list of reports."""
    return json.dumps(report, indent=indent, allow_nan=False)


# --------------------------------------------------------------------------- text


def _num(v: Any, fmt: str = ".3g", unit: str = "") -> str:
    if v is None:
        return "n/a"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, int):
        return f"{v}{unit}"
    return f"{v:{fmt}}{unit}"


def _pct(v: Any) -> str:
    return "n/a" if v is None else f"{100 * v:.1f} %"


def _mm(v: Any) -> str:
    """A length [m] in mm below 1 m, else in m."""
    if v is None:
        return "n/a"
    return f"{v * 1e3:.2f} mm" if abs(v) < 1.0 else f"{v:.3g} m"


def _proximity_line(px: Mapping[str, Any]) -> str:
    """``closest    ...``: the minimum distance, and the collisions given a radius."""
    if px["min_distance_m"] is None:
        return "  closest    n/a"
    i, j = px["min_distance_pair"]
    line = (
        f"  closest    {_mm(px['min_distance_m'])} between robots {i} and {j} at "
        f"t = {px['min_distance_t_s']:.2f} s"
    )
    if px["radius_m"] is None:
        return line + "; collisions not counted (no robot.radius_m)"
    n = px["collisions"]
    if not n:
        return line + f"; no collision (radius {_mm(px['radius_m'])})"
    pairs = ", ".join(f"{a}-{b}" for a, b in px["collision_pairs"])
    return line + (
        f"; COLLISIONS: {n} contact episode(s) (distance < 2 x {_mm(px['radius_m'])}) "
        f"of pair(s) {pairs}, first at t = {px['first_collision_s']:.2f} s"
    )


HEALTH_SHOWN_ABOVE = 0.01
"""The ``health`` line names stale neighbour data (timed out) and neighbours not heard yet
(from the start, or the whole run) above this fraction of the robots' ticks, and late world steps above this fraction of the world's steps: one rule for every
log, simulator or fleet (a simulator log has no ``/stats``, so no world steps)."""


def _health(report: Report) -> str:
    """Stale neighbour data and world lateness, when not negligible
    (> :data:`HEALTH_SHOWN_ABOVE`), else ''."""
    parts = []
    stale = report["filter"].get("stale_tick_fraction")
    if isinstance(stale, float) and stale > HEALTH_SHOWN_ABOVE:
        parts.append(f"stale neighbour data at {stale * 100:.1f} % of ticks")
    unheard = report["filter"].get("unheard_tick_fraction")
    if isinstance(unheard, float) and unheard > HEALTH_SHOWN_ABOVE:
        parts.append(f"a neighbour not heard yet at {unheard * 100:.1f} % of ticks")
    world = (report.get("stats") or {}).get("world") or {}
    steps, late = world.get("steps"), world.get("late_steps")
    if (
        isinstance(steps, int)
        and isinstance(late, int)
        and steps
        and late / steps > HEALTH_SHOWN_ABOVE
    ):
        parts.append(f"world steps late: {late} of {steps} ({late / steps * 100:.1f} %)")
    return "; ".join(parts)


def simulated(report: Report) -> bool:
    """Whether a report is of a simulator log: its ticks come on a virtual clock, exactly
    on time (their lateness and missed ticks are 0 by construction, not measured), and
    its fleet is the configured one by construction (``fidelity`` is null)."""
    return bool(report["run"].get("mode") == "sim")


def _odometry_age(age: Mapping[str, Any]) -> str:
    return f"odometry age p50 {_num(age.get('p50'), '.2f', ' ms')}, p99 {_num(age.get('p99'), '.2f', ' ms')}"


def _timing_line(report: Report) -> str:
    """The ``timing`` line: the fleet's tick lateness, missed ticks and odometry age; in a
    simulator log the virtual clock, and the odometry age only where the scenario models
    one (else exact); '' when the log has no timing to tell."""
    tim = report["timing"]
    age = tim["odom_age_ms"]
    if simulated(report):
        odometry = ""
        if age is not None:
            modelled = _odometry_age(age) + " (as the scenario models it)"
            odometry = "; " + (modelled if age.get("max") else "odometry exact")
        return "virtual clock (exact ticks: none late, none missed)" + odometry
    if tim["tick_late_ms"] is None and tim["missed_ticks"] is None:
        return ""
    late = tim["tick_late_ms"] or {}
    return (
        f"tick lateness p50 {_num(late.get('p50'), '.2f', ' ms')}, "
        f"p99 {_num(late.get('p99'), '.2f', ' ms')}; missed ticks {_num(tim['missed_ticks'])}"
        + (f", blind ticks {tim['blind_ticks']}" if tim.get("blind_ticks") else "")
        + (f"; {_odometry_age(age)}" if age else "")
    )


def format_summary(report: Report) -> str:
    """A readable multi-line summary of a report (plain text, no markup)."""
    run, form, pas = report["run"], report["formation"], report["passivity"]
    qp, flt = report["qp"], report["filter"]
    ls, msg, ev = report["link_summary"], report["messages"], report["events"]
    lines: list[str] = []
    head = (
        f"{run['name']} [{run['mode']}, passivity={run['passivity']}]  {run['robots']} robots, "
        f"{run['edges']} edges, {_num(run['duration_s'], '.2f', ' s')}"
        f" of {_num(run['configured_duration_s'], 'g', ' s')}, seed {run['seed']}"
    )
    lines.append(head)
    lines.append(f"  log        {report['log']}")
    if report["recovered"]:
        lines.append(f"  RECOVERED  {report['recovery_note']}")
    if run.get("access") == "insecure":  # its messages may not all be the roles'
        lines.append(
            "  INSECURE   run with --insecure: no authentication or access control, any "
            "local user could have put messages in it"
        )
    skipped = report.get("skipped") or {}
    if skipped:  # records that failed validation are left out of every figure: say so
        n = sum(skipped.values())
        where = ", ".join(f"{topic} {k}" for topic, k in sorted(skipped.items())[:4])
        more = ", ..." if len(skipped) > 4 else ""
        lines.append(
            f"  SKIPPED    {n} invalid record{'' if n == 1 else 's'} left out ({where}{more})"
        )
    if run.get("outcome") not in (None, "complete", "diverged"):
        detail = " ".join(str(run.get("outcome_detail") or "").split())
        detail = detail.removeprefix(f"{run['outcome']}: ")  # "aborted: agent/2 ...": once
        kind = str(run["outcome"])
        if detail.startswith(f"{kind} ("):  # "interrupted (SIGINT)": INTERRUPTED (SIGINT)
            lines.append(f"  OUTCOME    {kind.upper()} {detail[len(kind) + 1 :]}")
        else:
            lines.append(f"  OUTCOME    {kind.upper()}: {detail}")
    if form["diverged"]:
        verdict = f"DIVERGED ({form['diverged_detail']})"
    elif form["converged"] and form["time_to_converge_s"] is None:  # 1 cm < 5 % of a short d
        verdict = "converged (tail within 1 cm; not within 5 % of d over the whole tail)"
    elif form["converged"]:
        verdict = (
            f"converged (within 5 % of d from {_num(form['time_to_converge_s'], '.2f', ' s')})"
        )
    elif form["time_to_converge_s"] is not None:
        verdict = (
            f"within 5 % of d from {_num(form['time_to_converge_s'], '.2f', ' s')}, "
            "not converged (tail > 1 cm)"
        )
    else:
        verdict = "not converged"
    lines.append(
        f"  formation  {verdict}; final RMS |e| {_mm(form['final_rms_error_m'])}, "
        f"tail max |e| {_mm(form['tail_max_abs_error_m'])}"
    )
    lines.append(_proximity_line(report["proximity"]))
    fid = report.get("fidelity")
    if isinstance(fid, dict) and fid["faithful"] is False:
        why = "; ".join(fid["breaches"]) or "within the thresholds over the whole run"
        cfg = _configured_means_ms(report)
        scale = f" (for scale: the links' mean delay is {np.mean(cfg):.1f} ms)" if cfg else ""
        late = _inbox_late(report)
        lines.append(
            f"  WARNING    the fleet was not the configured one: {why}; "
            f"{fid['unfaithful_windows']} window(s) judged unfaithful while it ran{scale}{late}"
        )
    held = pas["bound_held"]
    bound = "n/a" if held is None else ("held" if held else "VIOLATED")
    viol = ""
    if held is False:
        viol = (
            f", {pas['robots_violating']} robot(s), first at "
            f"{_num(pas['first_violation_s'], '.2f', ' s')}"
        )
    lines.append(
        f"  passivity  energy bound H_i <= H_i(t0) + h0 {bound} "
        f"(max excess {_num(pas['energy_excess_max'], '.3g')} J/kg{viol}); "
        f"h_min {_num(pas['h_min'], '.3g')} J/kg, h0 {_num(pas['h0'], 'g')} J/kg"
    )
    st = qp["solve_time_us"] or {}
    cpu = qp.get("solve_cpu_us")
    cpu_text = (
        ""
        if not cpu
        else f" (CPU p50 {_num(cpu.get('p50'), '.1f')} us, p99 {_num(cpu.get('p99'), '.1f')} us)"
    )
    lines.append(
        f"  filter     {qp['solves']} ticks, {qp['failures']} failures, status active "
        f"{_pct(flt['active_fraction'])} (changed u by > 1e-6: {_pct(flt['changed_fraction'])}); "
        f"mean |u_t - u_hat| {_num(flt['intervention_mean'], '.3g')} m/s^2 (sent: |u - u_hat| "
        f"{_num(flt.get('applied_change_mean'), '.3g')}); "
        f"solve p50 {_num(st.get('p50'), '.1f')} us, p99 {_num(st.get('p99'), '.1f')} us"
        f"{cpu_text}"
    )
    counts = qp.get("status_counts") or {}
    if qp["failures"]:  # the metrics above leave such ticks out of "changed": say it
        kinds = ", ".join(f"{k} {counts[k]}" for k in M.FAILURE_STATUSES if counts.get(k))
        zeroed = counts.get("numerical_failure", 0)
        lines.append(
            f"  WARNING    the filter failed at {qp['failures']} of {qp['solves']} ticks "
            f"({_pct(qp['failures'] / qp['solves'] if qp['solves'] else None)}: {kinds})"
            + (f"; {zeroed} of them sent zero input (non-finite output)" if zeroed else "")
        )
    period_us = 1e6 / float(report["run"]["rate_hz"]) if report["run"].get("rate_hz") else None
    if period_us is not None and (st.get("p99") or 0.0) > period_us:
        lines.append(
            f"  WARNING    the filter's solve time p99 {_num(st.get('p99'), '.0f', ' us')} is "
            f"above the control period ({period_us:.0f} us): a real fleet could not keep up"
            + (" (the simulator's virtual clock waited for it)" if simulated(report) else "")
        )
    if ls["count"]:
        conf = _configured_means_ms(report)
        meas = [r["measured_mean_ms"] for r in report["links"] if r["measured_mean_ms"] is not None]
        # both means over the links that delivered something (a short run's slow links
        # deliver nothing yet: "configured 164.4 ms, measured 36.5 ms" compared two sets)
        both = [
            r
            for r in report["links"]
            if r["measured_mean_ms"] is not None and r["configured_mean_ms"] is not None
        ]
        silent = sum(1 for r in report["links"] if r["measured_mean_ms"] is None)
        same = report["links"]  # the links the means are over (the model's too)
        if meas and silent:
            same = both
            conf = [r["configured_mean_ms"] for r in both]
            meas = [r["measured_mean_ms"] for r in both]
        lost = "" if ls["lost"] is None else f", lost {ls['lost']} of {ls['sent']} sent"
        if meas and silent:
            lost += f"; means over the {len(both)} links that delivered ({silent} delivered none)"
        # a message or so per link is still on its way to the relay when the run ends
        unrecorded = ls.get("unrecorded") or 0
        damaged = report.get("damaged_chunks") or 0
        if damaged and unrecorded > 2 * ls["count"]:  # not the world's doing: the damage
            lost += (
                f"; {unrecorded} releases the relay counted are not in the log (some were in "
                f"the {damaged} damaged chunk(s) left out): sent and lost are short"
            )
        elif (ls["unforwarded"] or 0) > 2 * ls["count"]:
            if unrecorded > ls["unforwarded"] // 2:  # the relay did forward them
                lost += (
                    f"; {unrecorded} releases the relay counted are not in the log (the world "
                    "did not record them, e.g. while it was stalled): sent and lost are short"
                )
            else:
                lost += (
                    f"; {ls['unforwarded']} of {ls['offered']} offered never forwarded "
                    "(the relay stopped taking messages)"
                )
        # released by the relay and never taken by the receiving agent (a state still in
        # flight at the end is not released yet: it does not count)
        released, delivered = ls.get("released"), ls["delivered"]
        undelivered = None if released is None or delivered is None else released - delivered
        if undelivered is not None and undelivered > 2 * ls["count"] and not damaged:
            lost += (
                f"; {undelivered} released and never delivered (their receiver did not take "
                "them: stalled, or gone)"
            )
        lines.append(
            f"  links      {ls['count']} directed ({ls['source'] or 'no measurement'}): "
            f"mean delay configured {_num(float(np.mean(conf)) if conf else None, '.1f', ' ms')}, "
            f"measured {_num(float(np.mean(meas)) if meas else None, '.1f', ' ms')}, "
            f"worst link |measured - configured| {_num(ls['max_abs_mean_error_ms'], '.2f', ' ms')}"
            f"{lost}"
        )
        exp = [r["expected_mean_ms"] for r in same if r["expected_mean_ms"] is not None]
        if exp and conf and abs(float(np.mean(exp)) - float(np.mean(conf))) > 0.05:
            # the model itself delays otherwise than its configured mean (FIFO push-back
            # behind earlier messages, the clamp at zero, and without FIFO the long delays
            # left in flight at the end): say so, and judge the emulation on it
            lines.append(
                f"             the model alone gives a mean of {float(np.mean(exp)):.1f} ms "
                "(FIFO queueing, the clamp at zero, those left in flight at the end); "
                "worst link |measured - model| "
                f"{_num(ls['max_abs_emulation_error_ms'], '.2f', ' ms')}"
            )
        if ls.get("hit_by_events"):
            lines.append(
                f"             the worst-link figures leave out the {ls['hit_by_events']} "
                "link(s) that scripted events hit (their delays include the events': see "
                "network)"
            )
    timing = _timing_line(report)
    if timing:
        lines.append(f"  timing     {timing}")
    health = _health(report)
    if health:
        lines.append(f"  health     {health}")
    net = report["netem"]
    if net is not None:
        rel = net["release_error_ms"] or {}
        lines.append(
            f"  netem      {net['messages']} messages, {net['lost']} lost; release error "
            f"p50 {_num(rel.get('p50'), '.2f', ' ms')}, p99 {_num(rel.get('p99'), '.2f', ' ms')}"
        )
    uni = report.get("unicycle")
    if uni is not None:  # the real robots beside the virtual system the bound is about
        lines.append(
            f"  unicycle   real speed mean {_num(uni.get('speed_mean_m_s'), '.3f', ' m/s')}, max "
            f"{_num(uni.get('speed_max_m_s'), '.3f', ' m/s')}; at a limit "
            f"{_pct(uni.get('saturated_fraction'))} of ticks; heading error mean "
            f"{_num(uni.get('heading_error_mean_rad'), '.2f', ' rad')}, p90 "
            f"{_num(uni.get('heading_error_p90_rad'), '.2f', ' rad')}, backing up (v < -1 mm/s) "
            f"{_pct(uni.get('reversing_fraction'))} of ticks (the energy bound above is the "
            "virtual double integrator's)"
        )
    clk = report.get("clocks")
    if clk is not None:
        flag = (
            f"  WARNING: above {clk['warn_above_ms']:g} ms, delays on its links are off by as much"
            if clk["warning"]
            else ""
        )
        lines.append(
            f"  clocks     max |offset| from the launcher {clk['max_abs_offset_ms']:.2f} ms "
            f"({clk['max_offset_role']}), round trips <= {clk['max_rtt_ms']:.2f} ms{flag}"
        )
    if msg["invalid"] is not None:
        lines.append(f"  messages   invalid (dropped) {msg['invalid']}")
    gone = msg.get("unrecorded_ticks") or 0
    if gone > 2 * report["run"]["robots"]:  # a tick or so each may end after the world
        why = (
            f"some were in the {report['damaged_chunks']} damaged chunk(s) left out"
            if report.get("damaged_chunks")
            else "the world did not record them, e.g. while it was stalled"
        )
        lines.append(
            f"  WARNING    {gone} ticks the agents counted have no diagnostics in the log "
            f"({why}): the filter figures and the timing leave them out"
        )
    counts = ", ".join(f"{k} {v}" for k, v in ev["counts"].items()) or "none"
    lines.append(f"  events     {counts}")
    zeroed = ev.get("zeroed_fraction")
    if zeroed is not None and zeroed >= ZEROED_WARN_FRACTION:
        stalls = ev["counts"].get("stall", 0)
        why = (
            f"; the world stalled {stalls} time(s) (stopped, or starved by a loaded host: "
            "`run --realtime` runs the fleet ahead of other work)"
            if stalls
            else ""
        )
        total, ended = ev["zeroed_robot_s"], ev.get("zeroed_after_exit_robot_s") or 0.0
        causes = []
        if total - ended > 1e-9:
            causes.append(
                f"{total - ended:.1f} robot-s because commands came later than "
                f"world.command_timeout_s{why}"
            )
        if ended > 1e-9:
            causes.append(f"{ended:.1f} robot-s after their agents' processes ended")
        lines.append(
            f"  WARNING    inputs zeroed by the world for {total:.1f} robot-s "
            f"({_pct(zeroed)} of the robots' time, {ev['counts'].get('fault', 0)} faults): "
            + "; ".join(causes)
        )
    for ne in report.get("network_events") or []:
        lost = "" if ne["sent"] is None else f", {ne['lost']} of {ne['sent']} messages lost"
        if ne.get("delay_mean_ms") is not None:
            lost += (
                f", mean delay {_num(ne.get('delay_before_mean_ms'), '.1f', ' ms')} before, "
                f"{ne['delay_mean_ms']:.1f} ms during"
            )
        rec = ne["time_to_recover_s"]
        if not ne.get("happened", True):
            why = (
                "it lasts less than the relay's 1 ns"
                if ne["end_s"] <= ne["at_s"]
                else "it starts after the run's end"
            )
            lines.append(
                f"  network    {ne['at_s']:g}-{ne['end_s']:g} s {ne['what']}: did not happen "
                f"({why})"
            )
            continue
        if not ne.get("ended", True):
            outcome = "still on at the run's end"
        elif ne.get("settled_at_start") is None:  # the span before it reaches the start
            outcome = (
                "no formation before it to recover to: the span before it, as long as the "
                "event, reaches back to the run's start, where the robots were not at the "
                "shape yet (its cost is best seen against a run without it, same seed)"
            )
        else:
            outcome = (
                "not back for good"
                if rec is None
                else f"back within its envelope {rec:.2f} s after"
            )
            if ne.get("settled_at_start") is False:  # still converging or swinging before it
                outcome = (
                    f"not settled before it (max |e| above 1 cm: its cost is best seen "
                    f"against a run without it, same seed); {outcome}"
                )
        lines.append(
            f"  network    {ne['at_s']:g}-{ne['end_s']:g} s {ne['what']} ({ne['links']} links{lost}); "
            f"|e| at its start {_mm(ne.get('error_at_start_m'))}, max before "
            f"{_mm(ne['before_max_m'])}, during {_mm(ne['during_max_m'])}, "
            f"after {_mm(ne['after_max_m'])}; {outcome}"
        )
    return "\n".join(lines)
