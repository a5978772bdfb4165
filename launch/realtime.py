"""Real-time scheduling for the fleet's processes (``delayfleet run --realtime``).

A flood on one key from a process on the fleet's own host takes CPU from every role, and
niceness cannot help: the flooder is not ours to nice. Under ``SCHED_RR`` the fleet's
threads run before any normal (``SCHED_OTHER``) process whenever they are ready, so the
flooder gets the CPU the fleet leaves (README, "Does a flood on one key starve the
others?", for what ``python tools/flood_cost.py`` measured).

Priorities (1 lowest .. 99): the world, the relays and the launcher's router at
:data:`WORLD_PRIORITY`, agents below at :data:`AGENT_PRIORITY`, so that when CPU runs out
the physics and the network keep their clocks and the agents run late (the asynchrony
under study). Unlike niceness this is strict: an agent that is ready waits while any
higher-priority thread runs, and ``--agent-nice`` orders nothing among real-time threads
(the two are refused together). The kernel keeps 5 % of each second for normal processes
(``/proc/sys/kernel/sched_rt_runtime_us`` = 950000 of ``sched_rt_period_us`` = 1000000):
a spinning role cannot lock the machine, but real-time work beyond 95 % of a CPU is
stopped for the rest of that second (a stall of the whole fleet), and threads of one
priority share a CPU in turns of ``/proc/sys/kernel/sched_rr_timeslice_ms`` (100 ms here).

Setting a real-time policy needs CAP_SYS_NICE or an ``RLIMIT_RTPRIO`` at least the
priority (``ulimit -r``; ``rtprio`` in /etc/security/limits.conf); root in a container
may lack CAP_SYS_NICE: :func:`realtime_problem` tries, on a thread of its own. Threads
inherit their creator's policy (Linux pthreads, the Zenoh runtime's threads with them),
and so do the processes a thread forks. So:

- a role (world, relay, agent) sets every thread of its process first, before it opens
  its Zenoh session (:func:`set_realtime`);
- the launcher raises only its router's threads, the native threads of its process
  (:func:`raise_native_threads`: named by the library that started them), never a Python
  thread: not the one that spawns the roles (each role starts normal and sets its own
  priority), nor a caller's (the API's, a test's), and it puts back exactly what it
  changed after the run (:class:`Raised`).
"""

from __future__ import annotations

import contextlib
import os
import threading
from dataclasses import dataclass, field

from delayfleet.errors import FleetError

__all__ = [
    "AGENT_PRIORITY",
    "WORLD_PRIORITY",
    "Raised",
    "policy_of",
    "raise_native_threads",
    "realtime_problem",
    "set_realtime",
]

WORLD_PRIORITY = 20
"""SCHED_RR priority of the world, the relays and the launcher's router."""
AGENT_PRIORITY = 10
"""SCHED_RR priority of the agents: below the world and the relays."""


def _tasks() -> list[int]:
    try:
        return [int(t) for t in os.listdir("/proc/self/task")]
    except OSError:  # no /proc: the calling thread only
        return [0]


def realtime_problem(priority: int) -> str | None:
    """Why this process cannot run threads under SCHED_RR at ``priority`` (None: it can),
    found by trying on a short-lived thread of its own."""
    if not 1 <= priority <= 99:
        return f"a real-time priority is 1 to 99, got {priority}"
    if not hasattr(os, "sched_setscheduler"):
        return "real-time scheduling (--realtime) needs Linux"
    found: list[str] = []

    def probe() -> None:
        try:
            os.sched_setscheduler(0, os.SCHED_RR, os.sched_param(priority))
        except PermissionError:
            soft, _ = _rtprio_limit()
            found.append(
                f"--realtime needs CAP_SYS_NICE or an RLIMIT_RTPRIO of at least {priority} "
                f"(this process may use {soft}: `ulimit -r`, or rtprio in "
                "/etc/security/limits.conf; root in a container may lack CAP_SYS_NICE)"
            )
        except OSError as exc:  # e.g. a cgroup without real-time runtime
            found.append(f"--realtime: the kernel refused SCHED_RR: {exc}")

    t = threading.Thread(target=probe, name="rt-probe")
    t.start()
    t.join()
    return found[0] if found else None


def set_realtime(priority: int) -> None:
    """Run every thread of this process, and those it starts, under SCHED_RR at
    ``priority`` (1-99): for a role, at its start.

    Raises
    ------
    FleetError: the priority is out of range, or this process may not use it.
    """
    problem = realtime_problem(priority)
    if problem is not None:
        raise FleetError(problem)
    os.sched_setscheduler(0, os.SCHED_RR, os.sched_param(priority))
    for tid in _tasks():
        with contextlib.suppress(OSError):  # a thread that just ended
            os.sched_setscheduler(tid, os.SCHED_RR, os.sched_param(priority))


@dataclass
class Raised:
    """The threads :func:`raise_native_threads` raised, each with the policy it had."""

    priority: int
    before: dict[int, tuple[int, int]] = field(default_factory=dict)  # tid: (policy, prio)

    def restore(self) -> None:
        """Every raised thread back to what it had; a thread born meanwhile from a raised
        one (it inherited the real-time policy) back to normal. Repeated until a pass
        changes nothing (a raised thread may start one while the pass runs)."""
        for _ in range(10):
            changed = False
            for tid in _tasks():
                with contextlib.suppress(OSError):
                    if _policy(tid) != (os.SCHED_RR, self.priority):
                        continue  # not ours: left as it is
                    old_policy, old_prio = self.before.get(tid, (os.SCHED_OTHER, 0))
                    if (old_policy, old_prio) == (os.SCHED_RR, self.priority):
                        continue  # it had this before the run
                    os.sched_setscheduler(tid, old_policy, os.sched_param(old_prio))
                    changed = True
            if not changed:
                return


def raise_native_threads(priority: int) -> Raised:
    """Put this process's native threads (those a library started and named, e.g. the
    Zenoh runtime's ``net-0``, ``rx-1``: every thread whose name is not the process's own)
    under SCHED_RR at ``priority``; returns what to put back. Python threads (named after
    the process: Python 3.11 does not name them) are left alone.

    Raises
    ------
    FleetError: this process may not use that priority (:func:`realtime_problem`).
    """
    problem = realtime_problem(priority)
    if problem is not None:
        raise FleetError(problem)
    own = _comm("self")
    raised = Raised(priority)
    for tid in _tasks():
        with contextlib.suppress(OSError):  # a thread that just ended
            if _comm(f"self/task/{tid}") == own:
                continue
            raised.before[tid] = _policy(tid)
            os.sched_setscheduler(tid, os.SCHED_RR, os.sched_param(priority))
    return raised


def policy_of(pid: int) -> tuple[str, int]:
    """(policy name, real-time priority) of a thread or process: ("other", 0), ("rr", 20)..."""
    names = {os.SCHED_OTHER: "other", os.SCHED_RR: "rr", os.SCHED_FIFO: "fifo"}
    policy, priority = _policy(pid)
    return names.get(policy, str(policy)), priority


def _policy(tid: int) -> tuple[int, int]:
    """(policy without the reset-on-fork flag, priority) of a thread."""
    flag = getattr(os, "SCHED_RESET_ON_FORK", 0)
    return os.sched_getscheduler(tid) & ~flag, os.sched_getparam(tid).sched_priority


def _comm(where: str) -> str:
    with open(f"/proc/{where}/comm", encoding="utf-8") as f:
        return f.read().strip()


def _rtprio_limit() -> tuple[int, int]:
    import resource

    soft, hard = resource.getrlimit(resource.RLIMIT_RTPRIO)
    return int(soft), int(hard)
