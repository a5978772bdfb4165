"""Real-time scheduling for the fleet's processes (``delayfleet run --realtime``).

A flood on one key from a process on the fleet's own host takes CPU from every role:
measured with ``python tools/flood_cost.py 2 calm unbounded realtime`` on this 2-core
machine, an unpaced flood widened the gaps between a robot's commands at the world from
20 to 43 - 51 ms at p99 (58 - 76 ms at worst); niceness cannot help, since the flooder
is not ours to nice. Under ``SCHED_RR`` the fleet's threads run before any normal
(``SCHED_OTHER``) process whenever they are ready, so the flooder gets the CPU the fleet
leaves: the same flood left the p99 gap at 21 ms and the widest at 22 - 33 ms.

Priorities (1 lowest .. 99): the world, the relays and the launcher's router at
:data:`WORLD_PRIORITY`, agents below at :data:`AGENT_PRIORITY`, so that when CPU runs out
the physics and the network keep their clocks and the agents run late (the asynchrony
under study), as ``--agent-nice`` orders them among normal processes. The kernel keeps
5 % of each second for normal processes (``/proc/sys/kernel/sched_rt_runtime_us`` =
950000 of ``sched_rt_period_us`` = 1000000), so a spinning role cannot lock the machine.

Setting a real-time policy needs CAP_SYS_NICE (root) or an ``RLIMIT_RTPRIO`` at least the
priority (``ulimit -r``; ``rtprio`` in /etc/security/limits.conf). Threads inherit their
creator's policy (Linux pthreads, and the Zenoh runtime's threads with them), so a role
sets it first, before it opens its Zenoh session; every thread already running is set
too (/proc/self/task).
"""

from __future__ import annotations

import contextlib
import os

from delayfleet.errors import FleetError

__all__ = ["AGENT_PRIORITY", "WORLD_PRIORITY", "policy_of", "set_normal", "set_realtime"]

WORLD_PRIORITY = 20
"""SCHED_RR priority of the world, the relays and the launcher (its router)."""
AGENT_PRIORITY = 10
"""SCHED_RR priority of the agents: below the world and the relays."""


def _tasks() -> list[int]:
    try:
        return [int(t) for t in os.listdir("/proc/self/task")]
    except OSError:  # no /proc: the calling thread only
        return [0]


def set_realtime(priority: int) -> None:
    """Run every thread of this process, and those it starts, under SCHED_RR at
    ``priority`` (1-99).

    Raises
    ------
    FleetError: the priority is out of range, or this process may not use it.
    """
    if not 1 <= priority <= 99:
        raise FleetError(f"a real-time priority is 1 to 99, got {priority}")
    if not hasattr(os, "sched_setscheduler"):
        raise FleetError("real-time scheduling (--realtime) needs Linux")
    try:
        os.sched_setscheduler(0, os.SCHED_RR, os.sched_param(priority))
    except PermissionError:
        soft, _ = _rtprio_limit()
        raise FleetError(
            f"--realtime needs CAP_SYS_NICE (root) or an RLIMIT_RTPRIO of at least {priority} "
            f"(this process may use {soft}: `ulimit -r`, or rtprio in "
            "/etc/security/limits.conf)"
        ) from None
    for tid in _tasks():
        with contextlib.suppress(OSError):  # a thread that just ended
            os.sched_setscheduler(tid, os.SCHED_RR, os.sched_param(priority))


def set_normal() -> None:
    """Every thread of this process back to SCHED_OTHER (a launcher run in-process, e.g.
    by the API or a test, leaves its caller as it found it)."""
    for tid in _tasks():
        with contextlib.suppress(OSError):
            if os.sched_getscheduler(tid) in (os.SCHED_RR, os.SCHED_FIFO):
                os.sched_setscheduler(tid, os.SCHED_OTHER, os.sched_param(0))


def policy_of(pid: int) -> tuple[str, int]:
    """(policy name, real-time priority) of a thread or process: ("other", 0), ("rr", 20)..."""
    names = {os.SCHED_OTHER: "other", os.SCHED_RR: "rr", os.SCHED_FIFO: "fifo"}
    policy = os.sched_getscheduler(pid)
    return names.get(policy, str(policy)), os.sched_getparam(pid).sched_priority


def _rtprio_limit() -> tuple[int, int]:
    import resource

    soft, hard = resource.getrlimit(resource.RLIMIT_RTPRIO)
    return int(soft), int(hard)
