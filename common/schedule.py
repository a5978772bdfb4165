"""When each robot ticks: the schedule the agents keep and the world samples odometry for.

Robot i's tick k is due at ``t0 + phase_i + k * control.period`` [ns]. Both the agent core
(its own ticks) and the world core (odometry sampled for each tick) use this, so it lives
here rather than in either core.
"""

from __future__ import annotations

from delayfleet.scenario import Scenario

__all__ = ["phase_offset_ns", "tick_at_or_after", "ticks_due"]


def phase_offset_ns(scenario: Scenario, robot: int) -> int:
    """Tick phase of a robot within its control period [ns].

    ``spread`` (default): robot i ticks i/N of a period after robot 0, so the fleet does not
    wake all at once (a shared grid costs latency: docs/facts.md); ``aligned``: all at 0.
    """
    if scenario.control.phase == "aligned":
        return 0
    return (robot * scenario.control.period_ns) // scenario.robots


def tick_at_or_after(first_ns: int, period_ns: int, at_ns: int) -> int:
    """The first tick of the grid ``first_ns + k * period_ns`` (k >= 0) at or after
    ``at_ns`` [ns]."""
    if at_ns <= first_ns:
        return first_ns
    return first_ns - ((first_ns - at_ns) // period_ns) * period_ns


def ticks_due(scenario: Scenario, run_time_ns: int) -> int:
    """Ticks the whole fleet has due from t0 through ``run_time_ns`` after it (each robot's
    tick 0 at its phase, then one per period): what a fleet missing no tick has made."""
    if run_time_ns < 0:
        return 0
    period = scenario.control.period_ns
    return sum(
        (run_time_ns - phase) // period + 1
        for i in range(scenario.robots)
        if (phase := phase_offset_ns(scenario, i)) <= run_time_ns
    )
