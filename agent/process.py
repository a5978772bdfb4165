"""The agent process: one robot's node on the wall clock, over Zenoh. A thin loop.

Everything the robot decides is in :class:`~delayfleet.agent.core.AgentCore` (the
simulator's code); the wiring to the bus is :class:`~delayfleet.agent.node.AgentNode`.
This shell only connects, gets ready, and then, for every due tick: sleeps until it,
takes the newest odometry, reads the clock (after the odometry, so the odometry is never
stamped after the tick's ``now``), ticks, and publishes (command, diagnostics and state in
one burst: the first put after a pause costs ~200 us of CPU, the next ones ~10 us). It
never waits for anyone.
"""

from __future__ import annotations

import os
import sys
import time
from typing import Any

import numpy as np

from delayfleet.agent.core import AgentCore, Odometry
from delayfleet.agent.node import AgentNode
from delayfleet.bus import ZenohBus
from delayfleet.keys import Keys
from delayfleet.role import LAUNCHER_PID_ENV, NOT_STARTED, Role, not_ready_roles
from delayfleet.scenario import Scenario

__all__ = ["agent_main", "not_started"]

STATS_EVERY_S = 1.0


def agent_main(
    scenario: Scenario, robot: int, connect: str, run_id: str, *, start_timeout_s: float = 60.0
) -> int:
    """Run robot ``robot`` until the end of the run; returns the process exit code."""
    keys = Keys(run_id)
    with (
        Role(f"agent/{robot}", keys, connect, scenario.robots, digest=scenario.identity()) as role,
        ZenohBus(role.session, role.counters, clock=role.clock) as bus,
    ):
        _warm_up(scenario, robot)
        # declared before ready(): the first put on a key must not pay for routing at t0
        node = AgentNode(scenario, robot, bus, keys, 0, role.counters, clock=role.clock)
        role.ready()
        start = role.wait_start(start_timeout_s)
        if start is None:  # stopped before the run started: say why (a remote robot that the
            # launcher refused, e.g. for another scenario, once exited 0 without a word)
            why = role.stop_reason or f"no start within {start_timeout_s:g} s"
            # a robot the launcher started (not a remote one) has its pid
            remote = LAUNCHER_PID_ENV not in os.environ
            code, text = not_started(robot, why, stopped=role.stopping.is_set(), remote=remote)
            print(text, file=sys.stderr)
            return code
        node.core.begin(start.t0_ns, start.end_ns)
        last_stats = time.monotonic()
        while not role.stopping.is_set():
            due = node.core.next_due_ns
            if due >= start.end_ns or not role.sleep_until(due):  # ticks in [t0, end)
                break
            node.sense()
            if node.core.odometry is None:
                _await_first_odometry(role, node, due)
            now = role.clock()
            node.tick(now)
            if time.monotonic() - last_stats > STATS_EVERY_S:
                _publish_stats(role, node.core)
                last_stats = time.monotonic()
        _publish_stats(role, node.core)
        # past its last tick, up to a period before the end: it stays until the end, as
        # the launcher judges an agent that exits 0 before it (and before any stop) a
        # failed child ("agent/0 exited with code 0", a CI run's flake)
        role.sleep_until(start.end_ns)
    return 0


def not_started(robot: int, why: str, *, stopped: bool, remote: bool) -> tuple[int, str]:
    """(exit code, message) of robot ``robot`` whose run did not start, for ``why`` (the
    launcher's stop reason, or no start in time; ``stopped``: the launcher's stop came;
    ``remote``: started by hand, not by the launcher).

    3 when the start failed because of this robot: refused (another scenario), or, for a
    remote robot, never heard ready by the launcher (started with another robot's
    credentials, the router drops what it sends: it once waited the launcher's 60 s, then
    exited 0); or when no start came at all. 0 when the launcher stopped the run for
    another reason (Ctrl-C while starting, another role refused or not ready), and for a
    robot the launcher started itself (a slow start is the launcher's failure to report,
    not this process's). A robot that hears the stop is on the launcher's router and run:
    only its credentials can be wrong."""
    name = f"agent/{robot}"
    text = f"{name}: {NOT_STARTED} {why}"
    refused = "refused:" in why and f"{name} (scenario digest" in why
    unheard_roles, all_named = not_ready_roles(why)
    unheard = remote and name in unheard_roles
    if unheard:
        text += (
            f"\n{name}: the launcher never heard this robot, though this robot hears the "
            f"launcher: check that --credentials is this robot's (agent-{robot}.credentials)"
        )
    elif remote and not all_named and name > max(unheard_roles, default=""):  # in the cut
        # tail (names are listed in sorted order: one before the last listed was heard)
        text += f"\n{name}: the launcher's list of roles it never heard was cut: this may be one"
    return (0 if stopped and not refused and not unheard else 3), text


FIRST_ODOMETRY_WAIT_NS = 5_000_000
"""How long a tick with no odometry yet waits for the world's first [ns]: the world sends
each tick's odometry ahead of it, except for ticks at t0 itself, whose odometry it can send
no earlier than t0 (it starts then): robot 0 (phase 0) always ticked blind at t0, 0.3 ms
before its odometry came, and sent its first command a period late."""


def _await_first_odometry(role: Any, node: AgentNode, due_ns: int) -> None:
    """Before the first odometry: wait for it up to FIRST_ODOMETRY_WAIT_NS past the tick,
    and less than half a period (so the wait never costs the next slot), then tick: late
    by the wait (its tick_late_ms says so), or blind if none came. ``role``: its
    ``clock()`` and ``stopping`` (a :class:`~delayfleet.role.Role`)."""
    deadline = due_ns + min(FIRST_ODOMETRY_WAIT_NS, node.core.period_ns // 2)
    while node.core.odometry is None and role.clock() < deadline and not role.stopping.is_set():
        time.sleep(0.0001)
        node.sense()


def _publish_stats(role: Role, core: AgentCore) -> None:
    role.counters.counts.update(
        {
            "ticks": core.ticks,
            "missed_ticks": core.missed,
            "blind_ticks": core.blind_ticks,
            "numerical_failures": core.numerical_failures,
            "inbox_on_time": core.inbox_on_time,
            "inbox_late": core.inbox_late,
        }
    )
    role.publish_stats()


def _warm_up(scenario: Scenario, robot: int) -> None:
    """Run one tick on a throwaway core before t0, so that the first real ticks do not
    pay for first calls (lazy imports, PIQP set-up, caches)."""
    core = AgentCore(scenario, robot, 0)
    core.on_odometry(Odometry(0, np.zeros(2), np.array([0.01, 0.0])))
    state, out = core.tick(core.next_due_ns)
    if state is not None and out is not None:
        state.encode()
        out.cmd.encode()
        out.diag.encode()
