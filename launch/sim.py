"""The deterministic in-process simulator: a virtual-clock driver of the fleet's own cores.

The agents, the world and the relay are the very nodes the fleet processes run
(:class:`~delayfleet.agent.node.AgentNode`, :class:`~delayfleet.world.node.WorldNode`,
:class:`~delayfleet.netem.node.RelayNode`), over an in-memory bus
(:class:`~delayfleet.transport.MemoryBus`) instead of Zenoh, on a virtual clock instead
of the wall clock. Time jumps from one agent tick to the next (integer nanoseconds); the
world integrates exactly in between (see :mod:`delayfleet.world.core`), the relay
releases each message at its exact scheduled instant.

At one tick instant ``t``, in this order:

1. the world advances to ``t`` (commands that arrived, faults, records, odometry);
2. every agent due at ``t`` takes its odometry and publishes its state;
3. the relay takes those states and releases everything scheduled up to ``t``, each at
   its own scheduled instant (so a zero-delay link delivers the state of this very
   instant, and every delivery delay is exact);
4. every agent due at ``t`` takes its neighbour states, decides and publishes its command
   (acting at ``t + control.actuation_delay_s``) and diagnostics;
5. the recorder takes what was sent.

What the fleet adds on top (transport latency, scheduling jitter, the world's step) the
simulator models with scenario keys both honour: ``world.odom_rate_hz`` and
``world.odom_latency_s`` (when odometry is sampled and how late it arrives),
``control.actuation_delay_s`` (when a command acts), ``world.command_timeout_s`` (faults)
and ``control.predict_state``. With the defaults the odometry is exact at each tick and
commands act at their tick.
"""

from __future__ import annotations

import contextlib
import heapq
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from delayfleet.agent.core import TickOutput
from delayfleet.agent.node import AgentNode
from delayfleet.errors import DelayfleetError
from delayfleet.keys import Keys
from delayfleet.launch.signals import DeferredInterrupt, interrupt_name
from delayfleet.netem.node import RelayNode
from delayfleet.scenario import Scenario
from delayfleet.transport import MemoryBus, VirtualClock
from delayfleet.world.core import WorldOutput
from delayfleet.world.node import Sink, WorldNode
from delayfleet.world.recorder import Recorder

__all__ = ["SimFailed", "SimInterrupted", "SimResult", "simulate"]

SIM_RUN_ID = "sim"


@dataclass
class SimResult:
    """What a simulation did.

    Attributes
    ----------
    end_s: simulated time reached [s].
    diverged: why the run was stopped early, or None.
    ticks: control ticks over all robots.
    wall_s: wall-clock time of the simulation [s].
    link_stats: the per-link summary (the ``/netem/link_stats`` record).
    filter_failures: ticks over all robots whose filter failed (fell back, infeasible, or
        non-finite output: the analysis' ``qp.failures``).
    """

    end_s: float
    diverged: str | None
    ticks: int
    wall_s: float
    link_stats: list[dict[str, object]] = field(default_factory=list)
    filter_failures: int = 0

    @property
    def realtime_factor(self) -> float:
        """Simulated seconds per wall-clock second."""
        return self.end_s / self.wall_s if self.wall_s > 0 else float("inf")


class SimInterrupted(KeyboardInterrupt):
    """Ctrl-C (KeyboardInterrupt) during :func:`simulate`, or SIGTERM inside
    :func:`~delayfleet.launch.signals.sigterm_as_interrupt`: raised once the log was
    finished as a run's end is (link events, statistics, a ``stop`` event "interrupted
    (SIGINT)" or "(SIGTERM)"); ``result`` says how far it got, ``signal`` which one."""

    def __init__(self, result: SimResult, signal: str = "SIGINT") -> None:
        super().__init__(f"interrupted at {result.end_s:.2f} s simulated")
        self.result = result
        self.signal = signal


class SimFailed(DelayfleetError):
    """A role's code raised during :func:`simulate` (e.g. a filter of one's own): raised
    once the log was finished with a ``stop`` event "failed: <who> raised <error>" (the
    analysis' outcome ``failed``); ``result`` says how far it got, ``who`` ("robot 3",
    "the world", "the relay") and ``at_s`` [s] where, ``__cause__`` the error itself."""

    def __init__(self, result: SimResult, who: str, at_s: float, cause: BaseException) -> None:
        self.result, self.who, self.at_s, self.cause = result, who, at_s, cause
        self.error = error_text(cause)  # what raised, without who and when
        self.detail = f"{who} raised {self.error}"
        super().__init__(f"{self.detail} at t = {at_s:.3f} s simulated; the run stopped there")

    def __reduce__(self) -> tuple[Any, ...]:  # picklable (e.g. from a process pool)
        return (SimFailed, (self.result, self.who, self.at_s, self.cause))


ERROR_TEXT_MAX = 500
"""An error's text in a stop event and a sweep's row is cut to this many characters (a
record's detail holds at most 4096: a longer message must not lose the failure itself)."""


def error_text(exc: BaseException) -> str:
    """``Type: message``, its first line only and at most :data:`ERROR_TEXT_MAX` long."""
    lines = str(exc).strip().splitlines()
    text = f"{type(exc).__name__}: {lines[0] if lines else ''}".rstrip(": ")
    return text if len(text) <= ERROR_TEXT_MAX else text[: ERROR_TEXT_MAX - 3] + "..."


class _RoleFailure(Exception):
    """Internal: which role raised, and when [ns]."""

    def __init__(self, who: str, at_ns: int, cause: Exception) -> None:
        super().__init__(who)
        self.who, self.at_ns, self.cause = who, at_ns, cause


def simulate(
    scenario: Scenario,
    recorder: Recorder | None = None,
    progress: Callable[[float], None] | None = None,
    t0_ns: int | None = None,
    observe: Callable[[WorldOutput], None] | None = None,
    *,
    sink: Sink | None = None,
    pace: Callable[[float], None] | None = None,
    on_tick: Callable[[TickOutput], None] | None = None,
    defer_signals: bool = True,
) -> SimResult:
    """Simulate a scenario; write the log to ``recorder`` if given.

    Parameters
    ----------
    scenario: a validated scenario.
    recorder: where to write the MCAP log (None: run without recording).
    progress: called with the simulated time [s] about every 0.2 s of wall time.
    t0_ns: the log's t0 (host clock, ns); default: now. Metrics do not depend on it.
    observe: called with what the world produced at every step (ground truth on the
        record grid and at the run's end, events): a sweep computes its metrics from that
        without a recorder.
    sink: where the world node's records go instead of ``recorder`` (the live view's tee
        of the recorder and the server, :class:`~delayfleet.launch.live.LiveTee`).
    pace: called with the simulated time [s] before each instant is simulated (the live
        view's :class:`~delayfleet.launch.live.Pacer` sleeps there to hold a speed).
    on_tick: called with every tick's output (command and diagnostics, which are then
        built even without a recorder): a sweep of unicycles takes the virtual energies
        from there.
    defer_signals: take SIGINT / SIGTERM between two instants (in the main thread), so
        that an interrupt never cuts a record's write; False: as Python raises them (a
        sweep's worker, which its sweep terminates at once).
    """
    wall0 = time.perf_counter()
    t0 = time.time_ns() if t0_ns is None else t0_ns
    sc = scenario
    n = sc.robots
    keys = Keys(SIM_RUN_ID)
    clock = VirtualClock(t0)
    bus = MemoryBus(clock)
    if recorder is not None:
        recorder.write_run_info(sc, "sim", t0)
    world = WorldNode(sc, bus, keys, t0, recorder if sink is None else sink)
    relay = RelayNode(sc, bus, keys)
    relay.t0_ns = t0  # scripted network events are placed from t0
    # without a recorder nobody reads the diagnostics records: they are not built (the
    # deliveries still reach the world's link tally)
    diagnostics = recorder is not None or on_tick is not None
    agents = [AgentNode(sc, i, bus, keys, t0, diagnostics=diagnostics) for i in range(n)]
    world.lifecycle(t0, "start", f"sim of {sc.run.name}, {n} robots")
    end = t0 + round(sc.run.duration_s * 1e9)
    ticks = [0]  # control ticks over all robots, counted by _run (also when interrupted)
    interrupted: str | None = None  # the signal's name
    failure: _RoleFailure | None = None  # a role's code raised
    # a signal is taken between two instants, never inside a record's write; through the
    # log's finishing writes too (one noted there, or in the last instant, is not lost)
    with DeferredInterrupt(enabled=defer_signals) as signals:
        try:
            _run(
                clock, world, relay, agents, t0, end, ticks, progress, observe, pace, on_tick,
                signals,
            )  # fmt: skip
        except KeyboardInterrupt as exc:  # finish the log as at an end, then say so
            interrupted = interrupt_name(exc)
        except _RoleFailure as exc:  # the same: the log ends where the code failed
            failure = exc
        # after a failure, what failed may fail again: its finishing writes are tried, and
        # the stop event saying why is written whatever they do (both managers reusable)
        guard = contextlib.suppress(Exception) if failure is not None else contextlib.nullcontext()
        if failure is None:  # the state where the run ended, in a record (and observed)
            t_last = world.core.t_ns
            try:
                last = world.finish()
            except Exception as exc:
                failure = _RoleFailure("the world", t_last, exc)
            else:
                if observe is not None:
                    try:
                        observe(last)
                    except Exception as exc:
                        failure = _RoleFailure("the observer (observe=)", t_last, exc)
            guard = contextlib.suppress(Exception) if failure is not None else guard
        with guard:
            relay.flush_events(final=True)
        with guard:
            world.record_inputs()
        interrupted = interrupted or signals.signal
        t_end = world.core.t_ns
        stats: list[dict[str, object]] = []
        with guard:
            stats = world.link_stats(t_end)
        # a failure first: with a signal noted at the same instant, the failure is what
        # the run must say (the signal is said too)
        reason = (
            f"failed: {failure.who} raised {error_text(failure.cause)}"
            + (f"; interrupted ({interrupted})" if interrupted else "")
            if failure is not None
            else f"interrupted ({interrupted})"
            if interrupted
            else world.core.diverged or "end of run"
        )
        with guard:  # after a failure of the log itself, this write fails too
            world.lifecycle(t_end, "stop", reason)
    if progress is not None:
        progress((t_end - t0) * 1e-9)
    result = SimResult(
        # ns / 1e9 is the correctly rounded seconds (30 s, not * 1e-9's 30.000000000000004)
        (t_end - t0) / 1e9,
        world.core.diverged,
        ticks[0],
        time.perf_counter() - wall0,
        stats,
        sum(a.core.filter_failures for a in agents),
    )
    if failure is not None:
        at_s = (failure.at_ns - t0) / 1e9
        raise SimFailed(result, failure.who, at_s, failure.cause) from failure.cause
    if interrupted:
        raise SimInterrupted(result, interrupted)
    return result


def _run(
    clock: VirtualClock,
    world: WorldNode,
    relay: RelayNode,
    agents: list[AgentNode],
    t0: int,
    end: int,
    ticks: list[int],
    progress: Callable[[float], None] | None,
    observe: Callable[[WorldOutput], None] | None,
    pace: Callable[[float], None] | None,
    on_tick: Callable[[TickOutput], None] | None,
    signals: DeferredInterrupt,
) -> None:
    """The instants from t0 to the end (or a divergence), in the order of the module's
    docstring; counts the control ticks in ``ticks[0]``; raises a signal ``signals``
    noted (KeyboardInterrupt) before an instant."""
    heap = [(a.core.next_due_ns, i) for i, a in enumerate(agents)]
    heapq.heapify(heap)
    last_progress = time.perf_counter()
    while True:
        if signals.pending is not None:
            signals.check()
        t = min(heap[0][0], end)
        if pace is not None:
            pace((t - t0) * 1e-9)
        clock.now_ns = t
        try:
            world.record_inputs()  # first: the scene's ghosts are the newest diagnostics
            out = world.step(t)
        except Exception as exc:
            raise _RoleFailure("the world", t, exc) from exc
        if observe is not None:
            try:
                observe(out)
            except Exception as exc:
                raise _RoleFailure("the observer (observe=)", t, exc) from exc
        if world.core.diverged is not None or t >= end:
            break
        due: list[int] = []
        while heap and heap[0][0] == t:
            due.append(heapq.heappop(heap)[1])
        for i in due:
            try:
                agents[i].sense()
                agents[i].broadcast(t)
            except Exception as exc:
                raise _RoleFailure(f"robot {i}", t, exc) from exc
        try:
            relay.step(t, on_time=True)  # each message leaves at its exact scheduled instant
        except Exception as exc:
            raise _RoleFailure("the relay", t, exc) from exc
        for i in due:
            try:
                tick = agents[i].decide(t)
            except Exception as exc:
                raise _RoleFailure(f"robot {i}", t, exc) from exc
            if tick is not None:
                ticks[0] += 1
                if on_tick is not None:
                    try:
                        on_tick(tick)
                    except Exception as exc:
                        raise _RoleFailure("the observer (on_tick=)", t, exc) from exc
            heapq.heappush(heap, (agents[i].core.next_due_ns, i))
        if progress is not None:
            now = time.perf_counter()
            if now - last_progress > 0.2:
                progress((t - t0) * 1e-9)
                last_progress = now
