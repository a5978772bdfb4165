"""The world as a pure state machine: commands as received and ``now`` in; odometry, ground
truth and events out.

No I/O, no Zenoh, no clock of its own: the world process calls :meth:`WorldCore.advance`
every world step on the wall clock, the simulator at every instant something happens on
its virtual clock; both run this code.

:meth:`advance` integrates the damped double integrator exactly (held input, see
:mod:`delayfleet.dynamics`) from the last instant to ``now``, split at every instant
where something changes or is observed, in time order:

- a command acts at ``max(tick stamp + control.actuation_delay_s, receive time)``
  (a command cannot act before it arrives);
- a robot whose newest command was received ``world.command_timeout_s`` ago (or that
  has had none since t0 for that long) gets zero input from then on, with a ``fault``
  event; a command arriving again gives a ``recovered`` event;
- ground truth is recorded on the grid ``t0 + k / world.record_hz``, and at the run's
  end when the grid does not fall on it (:meth:`WorldCore.finish`), with the energy
  peak since the previous record (exact: with a held input |x| peaks at an end of
  each piece);
- odometry, released ``world.odom_latency_s`` after its sample instant: with
  ``world.odom_rate_hz`` > 0 every robot's state on the grid ``t0 + k / odom_rate_hz``
  (one message); with 0 (the default) each robot's own state at each of its ticks
  (:mod:`delayfleet.schedule`), computed the lead (``world.odom_lead_s``, or more if the
  driver asks: the fleet's world needs time to cross Zenoh) before the tick, exactly under
  the inputs the world holds, and sent again if a command of that robot arrives in between
  (``odom_corrections``): an agent receives one small message per tick instead of the
  whole fleet's state every step, and it is its state at the tick, as in the simulator;
- a robot beyond ``run.stop_radius_m`` or a non-finite value stops the world (``diverged``).

With ``robot.model = "unicycle"`` the state is each robot's pose (axle centre z [m],
heading :attr:`WorldCore.theta` [rad]), a command's ``u`` is the held (v [m/s], omega
[rad/s]) and the pose moves along the exact arc (:mod:`delayfleet.unicycle`); ``x`` is
then the axle's velocity v (cos theta, sin theta) [m/s]. Everything else is the same.

At one instant the order is: integrate to it, record and sample, then switch inputs
(arrivals, staleness, then commands acting), so what is observed at ``t`` is the state
under the inputs that acted before ``t``.
"""

from __future__ import annotations

import heapq
from collections import deque
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from delayfleet import unicycle
from delayfleet.dynamics import step
from delayfleet.scenario import Scenario
from delayfleet.schedule import phase_offset_ns
from delayfleet.values import value
from delayfleet.wire import CmdMsg, OdomMsg
from delayfleet.world.truth import EnergyPeak, divergence, initial_state

__all__ = ["TruthSample", "WorldCore", "WorldEvent", "WorldOutput"]

Arr = NDArray[np.float64]
NEVER = 2**63 - 1  # a deadline that never comes [ns]


@value
class WorldEvent:
    """A ``/events`` record: at [ns], kind (fault | recovered | diverged), robot, detail."""

    at_ns: int
    kind: str
    robot: int | None
    detail: str


@value
class TruthSample:
    """Every robot's state at one record instant: z, x (N, 2) [m], [m/s] (the arrays are
    the core's and are never modified in place), energy peaks since the previous record
    (N,) [J/kg], headings theta (N,) [rad] of unicycles (None for the double integrator)."""

    at_ns: int
    z: Arr
    x: Arr
    peak: list[float]
    theta: Arr | None = None


@dataclass
class WorldOutput:
    """What one :meth:`WorldCore.advance` produced.

    Attributes
    ----------
    odometry: odometry messages released by ``now`` (every robot's, or one robot's each).
    truth: ground-truth samples on the record grid (the ``/world/truth`` records).
    events: faults, recoveries, divergence.
    """

    odometry: list[OdomMsg] = field(default_factory=list)
    truth: list[TruthSample] = field(default_factory=list)
    events: list[WorldEvent] = field(default_factory=list)


class WorldCore:
    """Every robot's true state and the rules that change it."""

    def __init__(
        self,
        scenario: Scenario,
        t0_ns: int,
        *,
        min_odom_lead_ns: int = 0,
        odom_group_ns: int = 0,
    ) -> None:
        """``min_odom_lead_ns``: the driver's floor under ``world.odom_lead_s`` [ns] (the
        fleet's world computes the odometry early enough for it to cross the transport).
        ``odom_group_ns``: compute it at the latest instant of the grid t0 + k group at or
        before tick - lead (0: at tick - lead), so that the odometry of robots with nearby
        ticks leaves together: the fleet's world, where the first put after a pause costs
        ~200 us of CPU (waking Zenoh's sender) and the next ones in a burst ~10 us."""
        sc = scenario
        self.n = sc.robots
        self.t0_ns = t0_ns
        self.t_ns = t0_ns  # the instant z, x hold
        self.z, self.x, self.u, self.extra = initial_state(sc)
        # unicycles: headings (N,) [rad], at rest at t0 (x is the axle's real velocity);
        # None for the double integrator (what scene and analysis code test for)
        self.theta: Arr | None = None
        if sc.robot.unicycle:
            self.theta = np.array(sc.start.headings, dtype=np.float64)
            self.x = np.zeros((self.n, 2))
        self.projection_m = sc.robot.projection_distance_m  # unicycles' point ahead [m]
        self.damping = sc.robot.damping
        self.stop_radius_m = sc.run.stop_radius_m
        self.peak = EnergyPeak(self.x)
        self._extra_damping = False  # whether any robot has extra damping (hold = split)
        self.actuation_ns = round(sc.control.actuation_delay_s * 1e9)
        self.timeout_ns = round(sc.world.command_timeout_s * 1e9)
        self.record_period_ns = round(1e9 / sc.world.record_hz)
        self.next_record_ns = t0_ns
        self._last_truth_ns = t0_ns - 1  # the newest truth record's instant (none yet)
        odom_hz = sc.world.odom_rate_hz
        self.odom_period_ns = round(1e9 / odom_hz) if odom_hz > 0 else 0
        self.next_odom_ns = t0_ns
        self.odom_latency_ns = round(sc.world.odom_latency_s * 1e9)
        # sampled, not yet released: (when it was taken [ns], the message), in that order
        self._odom_out: deque[tuple[int, OdomMsg]] = deque()
        # per-tick odometry (odom_rate_hz = 0): robot i's next sample instant and the tick
        # it is for; a sample due before t0 is taken at t0 (the start state)
        self.odom_lead_ns = max(round(sc.world.odom_lead_s * 1e9), min_odom_lead_ns)
        self.tick_period_ns = sc.control.period_ns
        self._tick_ns = [t0_ns + phase_offset_ns(sc, i) for i in range(self.n)]
        self._tick_k = [0] * self.n
        self.odom_group_ns = odom_group_ns
        self._odom_at = [self._odom_instant(t) for t in self._tick_ns]
        self._odom_next = min(self._odom_at) if self.odom_period_ns == 0 else NEVER
        # per robot: (computed at, stamp, tick) of the newest per-tick odometry sent
        self._predicted: list[tuple[int, int, int] | None] = [None] * self.n
        self.odom_corrections = 0  # per-tick odometry sent again: a command came in between
        self._arrivals: list[tuple[int, int, CmdMsg]] = []  # (receive time, seq, command)
        self._pending: list[tuple[int, int, int, tuple[float, float], float]] = []  # to act
        self._seq = 0
        self.last_recv_ns: list[int | None] = [None] * self.n
        self.stale = [False] * self.n
        # when each robot's input goes stale [ns] (never, once it is stale)
        self._deadline = [t0_ns + self.timeout_ns] * self.n
        self._first_deadline: int | None = t0_ns + self.timeout_ns  # min(_deadline); None: unknown
        # robot -> (when [ns], why) its commands end early (expire), until it is zeroed
        self._expired: dict[int, tuple[int, str]] = {}
        # robot -> when its agent ended [ns] (expire), until a command sent after it comes
        self._ended: dict[int, int] = {}
        self.commands_after_end = 0  # commands sent before an agent's end, received after
        self.faults = 0
        self.samples = 0
        self.diverged: str | None = None

    # -- inputs
    def receive(self, cmd: CmdMsg, recv_ns: int) -> None:
        """A command arrived at ``recv_ns``; it is taken in time order by :meth:`advance`
        (so a robot that went stale before it arrived is zeroed until then: after a stall
        of the world, the stalled interval is integrated as it happened), and it acts at
        its tick stamp + actuation delay."""
        heapq.heappush(self._arrivals, (max(recv_ns, self.t_ns), self._seq, cmd))
        self._seq += 1

    def expire(self, robot: int, at_ns: int, why: str) -> None:
        """Robot ``robot``'s commands end at ``at_ns`` (or now, if that has passed): its
        input is zeroed then with a fault event saying ``why``, rather than at its command
        timeout (the launcher saw its agent's process end: nothing more will come, and
        its last command would be held for up to world.command_timeout_s)."""
        when = max(at_ns, self.t_ns)
        # a command it sent before then, received after its input was zeroed, is no
        # recovery (it was in transit when the agent died): kept until one sent later comes
        self._ended[robot] = when = min(when, self._ended.get(robot, when))
        # the end, and why: a robot already stale (its agent hung before it died) keeps
        # it too, so that a last command arriving before the end is held only until then
        self._expired[robot] = (when, why)
        if not self.stale[robot] and when < self._deadline[robot]:
            self._deadline[robot] = when
            self._first_deadline = None

    def _arrive(self, recv_ns: int, cmd: CmdMsg, out: WorldOutput) -> None:
        i = cmd.robot
        end = self._ended.get(i)
        if end is not None:
            if cmd.stamp_ns <= end and recv_ns >= end:  # sent before the end, came after it:
                self.commands_after_end += 1  # it never acts (its agent is gone)
                return
            if cmd.stamp_ns > end:  # sent after the end: its agent is back (a rejoin)
                del self._ended[i]
        self.last_recv_ns[i] = recv_ns
        if self._deadline[i] == self._first_deadline:
            self._first_deadline = None
        ended = self._expired.get(i)
        if ended is not None and recv_ns <= ended[0]:  # sent before its agent ended: the
            self._deadline[i] = min(recv_ns + self.timeout_ns, ended[0])  # end still holds
            self._first_deadline = None  # it may have come earlier than any other
        else:  # a command from after the end (none come from a dead agent): a recovery
            self._deadline[i] = recv_ns + self.timeout_ns
            self._expired.pop(i, None)
        if self.stale[i]:
            self.stale[i] = False
            out.events.append(WorldEvent(recv_ns, "recovered", i, "commands resumed"))
        act = max(cmd.stamp_ns + self.actuation_ns, recv_ns)
        heapq.heappush(self._pending, (act, self._seq, i, cmd.u, cmd.damping))
        self._seq += 1
        pred = self._predicted[i]
        if pred is not None and pred[0] <= recv_ns and recv_ns < pred[1]:
            # the odometry sent ahead for robot i's tick did not know this command (or the
            # new deadline): send it again, from now, with what the world now holds
            self._predicted[i] = None
            self.odom_corrections += 1
            self._sample_robot(recv_ns, i, pred[2])

    # -- time
    def advance(self, now_ns: int, out: WorldOutput | None = None) -> WorldOutput:
        """Integrate exactly to ``now_ns``; returns (or extends ``out`` with) what happened."""
        out = WorldOutput() if out is None else out
        while self.diverged is None:
            s = self._next_switch()
            final = s is None or s >= now_ns
            at = now_ns if final or s is None else s
            if at > self.t_ns:
                self._integrate_to(at, out)
                if self.diverged is not None:
                    break
            self._observe(at, out)
            self._switch(at, out)
            if final:
                break
        while self._odom_out and self._odom_out[0][0] + self.odom_latency_ns <= now_ns:
            out.odometry.append(self._odom_out.popleft()[1])
        return out

    def finish(self, out: WorldOutput | None = None) -> WorldOutput:
        """The run's last instant (:attr:`t_ns`: its end, or where it stopped): a truth
        record there, with the energy peak since the last one, unless one was taken there
        (or at a divergence). A record grid that does not divide the run would otherwise
        leave its last part in no record (a 5.9 s run at 1 Hz ended its log at 5 s, and an
        energy bound broken at 5.45 s read as held)."""
        out = WorldOutput() if out is None else out
        if self.t_ns > self._last_truth_ns:
            out.truth.append(self._truth(self.t_ns))
        return out

    def _next_switch(self) -> int | None:
        """The next instant after which something changes or is observed (or None)."""
        s = min(
            self.next_record_ns,
            self.next_odom_ns if self.odom_period_ns else self._odom_next,
            self.first_deadline_ns,
        )
        if self._pending and self._pending[0][0] < s:
            s = self._pending[0][0]
        if self._arrivals and self._arrivals[0][0] < s:
            s = self._arrivals[0][0]
        return s if s > self.t_ns else self.t_ns

    @property
    def first_deadline_ns(self) -> int:
        """The earliest instant a robot's input goes stale [ns] (NEVER: none will)."""
        if self._first_deadline is None:
            self._first_deadline = min(self._deadline)
        return self._first_deadline

    def _integrate_to(self, at_ns: int, out: WorldOutput) -> None:
        dt = (at_ns - self.t_ns) * 1e-9
        if self.theta is not None:
            v, omega = self.u[:, 0], self.u[:, 1]
            self.z, self.theta = unicycle.step(self.z, self.theta, v, omega, dt)
            self.x = unicycle.velocity(self.theta, v)
        else:
            damping = self.damping + self.extra if self._extra_damping else self.damping
            self.z, self.x = step(self.z, self.x, self.u, damping, dt)
        self.t_ns = at_ns
        self.peak.update(self.x)
        why = divergence(self.z, self.x, self.stop_radius_m)
        if why is not None:
            self.diverged = why
            out.truth.append(self._truth(at_ns))
            out.events.append(WorldEvent(at_ns, "diverged", None, why))

    def _truth(self, at_ns: int) -> TruthSample:
        self._last_truth_ns = at_ns
        return TruthSample(at_ns, self.z, self.x, self.peak.take(self.x), self.theta)

    def _observe(self, at_ns: int, out: WorldOutput) -> None:
        if at_ns >= self.next_record_ns:
            out.truth.append(self._truth(at_ns))
            self.next_record_ns += self.record_period_ns
        if self.odom_period_ns:
            if at_ns >= self.next_odom_ns:
                self._sample(at_ns)
                self.next_odom_ns += self.odom_period_ns
        elif at_ns >= self._odom_next:
            self._sample_due(at_ns)

    def _sample_due(self, at_ns: int) -> None:
        """Sample every robot whose per-tick odometry is due at ``at_ns`` (each sample
        instant is a switch instant of :meth:`advance`: none is ever skipped)."""
        period = self.tick_period_ns
        for i, due in enumerate(self._odom_at):
            if due <= at_ns:
                k = self._tick_k[i]
                self._sample_robot(at_ns, i, k)
                self._tick_k[i] = k + 1
                self._odom_at[i] = self._odom_instant(self._tick_ns[i] + (k + 1) * period)
        self._odom_next = min(self._odom_at)

    def _odom_instant(self, tick_ns: int) -> int:
        """When the odometry for a tick at ``tick_ns`` is computed and sent [ns]."""
        at = tick_ns - self.odom_lead_ns
        if self.odom_group_ns:
            at -= (at - self.t0_ns) % self.odom_group_ns
        return max(at, self.t0_ns)

    def _sample_robot(self, at_ns: int, i: int, tick: int) -> None:
        """Robot ``i``'s odometry for its tick ``tick``: its state at the tick, computed at
        ``at_ns`` (the lead before it) by integrating exactly under the inputs the world
        already holds for it (:meth:`_predict`). A command of robot ``i`` that arrives
        between the two and acts by the tick makes it wrong: :meth:`_arrive` then sends a
        corrected one (``odom_corrections``)."""
        tick_ns = self._tick_ns[i] + tick * self.tick_period_ns
        stamp = max(tick_ns, at_ns)
        z, x, th = self._predict(i, at_ns, stamp)
        self._predicted[i] = (at_ns, stamp, tick)
        msg = OdomMsg(
            stamp,
            tick,
            (float(z[0]), float(z[1])),
            (float(x[0]), float(x[1])),
            None if th is None else (th,),
            i,
        )
        self._odom_out.append((at_ns, msg))

    def _predict(self, i: int, at_ns: int, until_ns: int) -> tuple[Arr, Arr, float | None]:
        """Robot ``i``'s state at ``until_ns`` from its state at ``at_ns`` (= now), under its
        held input, the commands pending for it (each from the instant it acts) and its
        staleness deadline, as :meth:`advance` will integrate them (exact)."""
        z, x = self.z[i : i + 1], self.x[i : i + 1]
        th = None if self.theta is None else self.theta[i : i + 1]
        if until_ns <= at_ns:
            return z[0], x[0], None if th is None else float(th[0])
        u, extra, stale = self.u[i : i + 1].copy(), float(self.extra[i]), self.stale[i]
        deadline = self._deadline[i]
        acts = sorted((a, seq, uu, d) for a, seq, j, uu, d in self._pending if j == i)
        t = at_ns
        for when, _, uu, d in [*acts, (until_ns, -1, None, 0.0)]:
            cut = min(when, until_ns)
            if not stale and deadline <= cut:  # goes stale first: zero input from then on
                z, x, th = self._piece(z, x, th, u, extra, (deadline - t) * 1e-9)
                t, stale, u, extra = deadline, True, np.zeros((1, 2)), 0.0
            z, x, th = self._piece(z, x, th, u, extra, (cut - t) * 1e-9)
            t = cut
            if when > until_ns or uu is None:
                break
            if not stale:
                u, extra = np.array([uu], dtype=np.float64), d
        return z[0], x[0], None if th is None else float(th[0])

    def _piece(
        self, z: Arr, x: Arr, th: Arr | None, u: Arr, extra: float, dt: float
    ) -> tuple[Arr, Arr, Arr | None]:
        """One robot (arrays of one row) over ``dt`` [s] with ``u`` held."""
        if dt <= 0:
            return z, x, th
        if th is not None:
            v, omega = u[:, 0], u[:, 1]
            z, th = unicycle.step(z, th, v, omega, dt)
            return z, unicycle.velocity(th, v), th
        z, x = step(z, x, u, float(self.damping) + extra, dt)
        return z, x, th

    def _sample(self, at_ns: int) -> None:
        self.samples += 1
        msg = OdomMsg(
            at_ns,
            self.samples,
            tuple(self.z.ravel().tolist()),
            tuple(self.x.ravel().tolist()),
            None if self.theta is None else tuple(self.theta.tolist()),
        )
        self._odom_out.append((at_ns, msg))

    def _switch(self, at_ns: int, out: WorldOutput) -> None:
        # arrivals first: a command arriving exactly at the timeout is in time
        while self._arrivals and self._arrivals[0][0] <= at_ns:
            recv, _, cmd = heapq.heappop(self._arrivals)
            self._arrive(recv, cmd, out)
        for i in range(self.n) if at_ns >= self.first_deadline_ns else ():
            if at_ns >= self._deadline[i]:
                r = self.last_recv_ns[i]
                self._deadline[i] = NEVER
                self._first_deadline = None
                self.stale[i] = True
                self.faults += 1
                self.u[i] = 0.0
                self.extra[i] = 0.0
                what = (
                    self._expired.pop(i)[1]
                    if i in self._expired
                    else "no command yet"
                    if r is None
                    else f"last command {(at_ns - r) * 1e-6:.0f} ms ago"
                )
                out.events.append(
                    WorldEvent(at_ns, "fault", i, f"commands stale ({what}): input zeroed")
                )
        while self._pending and self._pending[0][0] <= at_ns:
            _, _, i, u, damping = heapq.heappop(self._pending)
            if not self.stale[i]:
                self.u[i] = u
                self.extra[i] = damping
                self._extra_damping = self._extra_damping or damping != 0.0

    # -- what the display shows
    def formation_points(self) -> Arr:
        """What the formation is judged on, (N, 2) [m], as the analysis: the positions, or
        for unicycles the points ahead of the axles (which the law controls)."""
        return unicycle.formation_points(self.z, self.theta, self.projection_m)

    def worst_edge_error_m(self, edges: list[tuple[int, int, float]]) -> float:
        """max |(|p_i - p_j| - d_ij)| over the given edges [m], p the formation points."""
        p = self.formation_points()
        return max((abs(float(np.hypot(*(p[i] - p[j]))) - d) for i, j, d in edges), default=0.0)
