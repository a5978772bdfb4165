"""The world's node: the world core and the run's recorder, wired to a bus.

Shared by the world process (wall clock, Zenoh) and the simulator (virtual clock, memory
bus). One :meth:`WorldNode.step` drains the commands and hands them to the core,
advances the core to ``now``, publishes the odometry it released, and records
everything: ground truth, events, and what the other roles sent (commands, diagnostics
with their neighbour deliveries, link events, counters), in the formats of
:mod:`delayfleet.channels`.
"""

from __future__ import annotations

import re
import time
from collections import deque
from collections.abc import Callable
from dataclasses import replace
from typing import Any, Protocol

from delayfleet import channels
from delayfleet.fidelity import FidelityMonitor
from delayfleet.keys import Keys
from delayfleet.netem.core import TickBatches
from delayfleet.netem.links import LinkTally, build_links, exact_delays_ms
from delayfleet.plausibility import Plausibility
from delayfleet.records import (
    ClockOffset,
    ClocksRecord,
    CommandRecord,
    DeliveryRecord,
    EdgeErrorsRecord,
    EventRecord,
    LinkEventsRecord,
    LinkStat,
    LinkStatsRecord,
    StatsRecord,
)
from delayfleet.scenario import Scenario
from delayfleet.scene_geometry import edge_errors
from delayfleet.transport import Bus, Received
from delayfleet.unicycle import formation_points
from delayfleet.wire import (
    ChildExitMsg,
    ClockReport,
    CmdMsg,
    DiagMsg,
    LinkEventsMsg,
    StatsMsg,
    bus_decoder,
    stats_decoder,
)
from delayfleet.world.core import WorldCore, WorldEvent, WorldOutput
from delayfleet.world.recorder import ForeignSchema
from delayfleet.world.scene import SceneBuilder, scene_schema
from delayfleet.world.truth import truth_message

__all__ = ["Sink", "WorldNode"]


class Sink(Protocol):
    """Where records go (the MCAP :class:`~delayfleet.world.recorder.Recorder`, or a tee of it
    and the live view)."""

    def write(
        self, topic: str, msg: dict[str, Any], log_time_ns: int, publish_time_ns: int | None = None
    ) -> None: ...

    def write_encoded(
        self, topic: str, schema: ForeignSchema, data: bytes, log_time_ns: int
    ) -> None: ...


class WorldNode:
    """The world core plus recording, on a bus.

    Parameters
    ----------
    scenario, bus, keys: what to run, on what.
    t0_ns: the run's t0.
    sink: the recorder, or None (nothing is recorded; the link tally is still kept).
    clock: the receiver's clock for the stamp window of the plausibility checks (the
        fleet's ``time.time_ns``; None: stamps are not checked).
    min_odom_lead_ns, odom_group_ns: the driver's floor under ``world.odom_lead_s`` and
        grouping of the odometry sends [ns] (:class:`~delayfleet.world.core.WorldCore`).
    fidelity: judge whether the fleet is still the configured one
        (:class:`~delayfleet.fidelity.FidelityMonitor`, :meth:`check_fidelity`); the
        fleet's world does, the simulator (exact by construction) does not.
    """

    def __init__(
        self,
        scenario: Scenario,
        bus: Bus,
        keys: Keys,
        t0_ns: int,
        sink: Sink | None,
        clock: Callable[[], int] | None = None,
        *,
        min_odom_lead_ns: int = 0,
        odom_group_ns: int = 0,
        fidelity: bool = False,
    ) -> None:
        n = scenario.robots
        self.scenario = scenario
        links = build_links(scenario)
        self.fidelity = FidelityMonitor() if fidelity else None
        # what the monitor compares with (only a fleet's world judges its fidelity): the
        # exact links' delays, and when the relay's tick batches are due
        self.exact_links = exact_delays_ms(scenario, links) if fidelity else {}
        self.batches = (
            TickBatches.fleet(scenario, t0_ns)
            if fidelity and scenario.netem.delivery == "tick"
            else None
        )
        self.min_odom_lead_ns = min_odom_lead_ns
        self.odom_group_ns = odom_group_ns
        self.core = self._core(t0_ns)
        self.t0_ns = t0_ns
        self.sink = sink
        self.tally = LinkTally(links)
        self.diag_count = 0
        self.steps = 0  # world steps taken by the driver (fleet)
        self.late_steps = 0  # of which more than 1.5 periods after the previous one
        # every robot's odometry on one key (world.odom_rate_hz > 0), or each robot's own
        self.odom = bus.publisher(keys.odom)
        self.odom_of = (
            [bus.publisher(keys.odom_of(i)) for i in range(n)]
            if scenario.world.odom_rate_hz == 0
            else []
        )
        # implausible messages are dropped by the fleet's decoders (delayfleet.plausibility)
        plaus = Plausibility.for_scenario(scenario)
        self.plausibility = plaus

        def t0() -> int:
            return self.t0_ns

        self.cmds = bus.subscribe(
            keys.cmd_all,
            bus_decoder(CmdMsg.decode, n, keys, plaus.checker(plaus.cmd, clock, t0)),
            topic="cmd/*",
        )
        # diagnostics and link events feed the link tally even when nothing is recorded
        self._recorded: list[tuple[Any, Any]] = [
            (
                bus.subscribe(
                    keys.diag_all,
                    bus_decoder(DiagMsg.decode, n, keys, plaus.checker(plaus.diag, clock, t0)),
                    topic="diag/*",
                ),
                self._diag,
            ),
            (
                bus.subscribe(
                    keys.netem_events_all,
                    bus_decoder(
                        LinkEventsMsg.decode,
                        n,
                        check=plaus.checker(plaus.link_events, clock, t0),
                    ),
                    topic="netem/events/*",
                ),
                self._link_events,
            ),
            (
                bus.subscribe(keys.stats_all, stats_decoder(n, keys), topic="stats/**"),
                self._stats,
            ),
            (  # the launcher tells which child processes died (the log must say so)
                bus.subscribe(
                    keys.child_exit, bus_decoder(ChildExitMsg.decode, n), topic="ctl/child"
                ),
                self._child_exit,
            ),
            (  # the launcher's measurement of every role's clock, before t0
                bus.subscribe(
                    keys.clock_report, bus_decoder(ClockReport.decode, n), topic="ctl/clocks"
                ),
                self._clocks,
            ),
        ]
        self.edges = [(e.i, e.j, e.d) for e in scenario.formation.edges]
        # the Foxglove scene (delayfleet.world.scene), from the truth records at scene_hz
        self.scene = SceneBuilder(scenario)
        self.beliefs: dict[int, dict[int, tuple[float, float]]] = {}  # newest neighbour_z
        self.scene_frames = 0
        self.scene_messages = 0
        self.scene_ns = 0  # time spent building and writing them [ns, perf counter]
        # spread_scene (the fleet): a frame's messages are built one per world step
        # (scene_step), so that no step is held up by a whole frame; else all at once
        self.spread_scene = False
        self._pending: deque[tuple[int, str, Callable[[], bytes]]] = deque()

    def begin(self, t0_ns: int) -> None:
        """Start the world at ``t0_ns`` (the fleet learns t0 after its node is declared)."""
        self.core = self._core(t0_ns)
        self.t0_ns = t0_ns
        if self.batches is not None:
            self.batches = replace(self.batches, t0_ns=t0_ns)

    def _core(self, t0_ns: int) -> WorldCore:
        return WorldCore(
            self.scenario,
            t0_ns,
            min_odom_lead_ns=self.min_odom_lead_ns,
            odom_group_ns=self.odom_group_ns,
        )

    # -- the step
    def step(self, now_ns: int) -> WorldOutput:
        """Take the commands that arrived, advance to ``now_ns``, publish, record."""
        self.receive()
        return self.advance(now_ns)

    def receive(self) -> None:
        """Hand the commands that arrived to the core (and record them)."""
        for r in self.cmds.drain():
            self.core.receive(r.msg, r.recv_ns)
            self._cmd(r)

    def record_late_commands(self) -> None:
        """After the end: record the commands that still arrive, without applying them."""
        for r in self.cmds.drain():
            self._cmd(r)

    def advance(self, now_ns: int) -> WorldOutput:
        """Advance the core to ``now_ns``; publish the odometry it released; record."""
        return self._out(self.core.advance(now_ns))

    def finish(self) -> WorldOutput:
        """The run's last truth record, where the core stopped (:meth:`WorldCore.finish`)."""
        return self._out(self.core.finish())

    def _out(self, out: WorldOutput) -> WorldOutput:
        """Publish the odometry the core released; record its truth, scene and events."""
        for o in out.odometry:
            (self.odom if o.robot is None else self.odom_of[o.robot]).put(o)
        if self.sink is not None:
            for ts in out.truth:
                msg = truth_message(self.run_time_s(ts.at_ns), ts.z, ts.x, ts.peak, ts.theta)
                self.sink.write(channels.TRUTH, msg, ts.at_ns)
                if self.scene.due(ts.at_ns):
                    self._scene(ts.at_ns, ts.z, ts.x, ts.theta)
            for e in out.events:
                self.event(e)
        return out

    def _scene(self, at_ns: int, z: Any, x: Any, theta: Any = None) -> None:
        """Write (or queue, with spread_scene) the scene channels of one truth sample, and
        write its edge errors (of the formation points: for unicycles, with headings
        ``theta``, the points ahead of the axles, as the analysis judges them)."""
        assert self.sink is not None
        t_start = time.perf_counter_ns()
        p = formation_points(z, theta, self.core.projection_m)
        for topic, build in self.scene.parts(at_ns, z, x, self.beliefs, p):
            self._pending.append((at_ns, topic, build))
        err = edge_errors(p, self.scene.edges)
        e = self.scene.edges
        rec = EdgeErrorsRecord(
            self.run_time_s(at_ns),
            tuple(e[:, 0].astype(int).tolist()),
            tuple(e[:, 1].astype(int).tolist()),
            tuple(err.tolist()),
        )
        self.sink.write(channels.EDGE_ERRORS, rec.to_json(), at_ns)
        self.scene_frames += 1
        self.scene_ns += time.perf_counter_ns() - t_start
        if not self.spread_scene:
            self.scene_step(len(self._pending))

    def scene_step(self, k: int | None = None) -> int:
        """Build and write up to ``k`` queued scene messages (default: one, and one more per
        16 queued, so a starved world does not fall ever further behind); returns how many
        remain."""
        if k is None:
            k = 1 + len(self._pending) // 16
        assert self.sink is not None or not self._pending
        schema = scene_schema()
        for _ in range(min(k, len(self._pending))):
            t_start = time.perf_counter_ns()
            at_ns, topic, build = self._pending.popleft()
            self.sink.write_encoded(topic, schema, build(), at_ns)  # type: ignore[union-attr]
            self.scene_messages += 1
            self.scene_ns += time.perf_counter_ns() - t_start
        return len(self._pending)

    def record_inputs(self) -> None:
        """Record what the other roles sent since the last call."""
        for sub, handle in self._recorded:
            for r in sub.drain():
                handle(r)

    # -- records
    def run_time_s(self, at_ns: int) -> float:
        """Seconds since t0 (ns / 1e9: correctly rounded, 5.51 and not * 1e-9's
        5.510000000000001, in every record and in what the analysis derives from them)."""
        return (at_ns - self.t0_ns) / 1e9

    def event(self, e: WorldEvent) -> None:
        if self.sink is not None:
            rec = EventRecord(self.run_time_s(e.at_ns), e.kind, e.robot, e.detail)
            self.sink.write(channels.EVENTS, rec.to_json(), e.at_ns)

    def _cmd(self, r: Received[CmdMsg]) -> None:
        if self.sink is None:
            return
        m = r.msg
        rec = CommandRecord(
            self.run_time_s(r.recv_ns),
            m.robot,
            m.tick,
            m.u,
            m.damping,
            (r.recv_ns - m.stamp_ns) * 1e-6,
        )
        self.sink.write(channels.cmd_topic(m.robot), rec.to_json(), r.recv_ns, m.stamp_ns)

    def _diag(self, r: Received[DiagMsg]) -> None:
        m = r.msg
        self.diag_count += 1
        believed = m.record.neighbour_z
        if believed is not None:
            self.beliefs[m.robot] = believed
        for src, delay in m.deliveries:
            self.tally.on_delivered((src, m.robot), delay)
        mon = self.fidelity
        if mon is not None:
            diag = m.record
            if diag.tick_late_ms is not None and diag.missed_ticks is not None:
                mon.tick(m.robot, diag.tick_late_ms, diag.missed_ticks)
            exact = self.exact_links
            for src, delay in m.deliveries:
                configured = exact.get((src, m.robot))
                if configured is not None:
                    mon.delivery(delay - configured)
        if self.sink is None:
            return
        # a record from the wire was validated field by field on decoding and is written
        # in the form it came in; one the simulator's agents built is checked here by
        # to_json (delayfleet.records; a bad one raises WireError)
        fields = m.fields
        self.sink.write(channels.diag_topic(m.robot), fields, r.recv_ns, m.stamp_ns)
        if m.deliveries:
            rec = DeliveryRecord(
                fields["t"],
                m.robot,
                tuple([p[0] for p in m.deliveries]),
                tuple([p[1] for p in m.deliveries]),
            )
            delivery = channels.DELIVERY.format(i=m.robot)
            self.sink.write(delivery, rec.to_json(), r.recv_ns, m.stamp_ns)

    def _link_events(self, r: Received[LinkEventsMsg]) -> None:
        # one record per relay batch, a list per field: 7k rows/s at 24 robots would cost
        # the recorder more as single JSON messages than everything else
        rows = r.msg.events
        for src, dst, _seq, _sent, sched, _rel in rows:
            self.tally.on_sent((src, dst), sched is None)
        mon, batches = self.fidelity, self.batches
        if mon is not None:
            for _src, dst, _seq, sent, sched, rel in rows:
                if sched is not None and rel is not None:
                    due = sched if batches is None else batches.due_ns(dst, sched, sent)
                    mon.release((rel - due) * 1e-6)
        if rows and self.sink is not None:
            rec = LinkEventsRecord(
                self.run_time_s(rows[0][3]),
                r.msg.shard,
                tuple([e[0] for e in rows]),
                tuple([e[1] for e in rows]),
                tuple([e[2] for e in rows]),
                tuple([e[3] for e in rows]),
                tuple([e[4] for e in rows]),
                tuple([e[5] for e in rows]),
                tuple([e[4] is None for e in rows]),
            )
            self.sink.write(channels.LINK_EVENTS, rec.to_json(), r.recv_ns, rows[0][3])

    def _stats(self, r: Received[StatsMsg]) -> None:
        self.stats_record(r.msg, r.recv_ns)

    def stats_record(self, m: StatsMsg, at_ns: int) -> None:
        if self.sink is not None:
            rec = StatsRecord(self.run_time_s(at_ns), m.role, {"invalid": m.invalid, **m.counts})
            self.sink.write(channels.STATS, rec.to_json(), at_ns)

    def link_stats(self, at_ns: int) -> list[dict[str, object]]:
        """Record (and return) the per-link summary."""
        stats = self.tally.summary()
        if self.sink is not None:
            links = tuple(LinkStat.validate(s, self.scenario.robots) for s in stats)
            rec = LinkStatsRecord(self.run_time_s(at_ns), links)
            self.sink.write(channels.LINK_STATS, rec.to_json(), at_ns)
        return stats

    def _child_exit(self, r: Received[ChildExitMsg]) -> None:
        m = r.msg
        robot = None
        if (agent := re.fullmatch(r"agent/([0-9]{1,6})", m.role)) is not None:
            robot = int(agent.group(1))  # (isdigit() took "agent/²", which int() refuses)
        self.event(WorldEvent(m.at_ns, "child_exit", robot, f"{m.role} {m.what}"))
        if robot is not None and 0 <= robot < self.core.n:  # nothing more will come from it
            # the analysis tells these faults by this text (analysis.report.AGENT_ENDED)
            why = (
                f"its agent's process ended, code {m.exit_code}"
                if m.exit_code is not None
                else f"its remote agent was lost: no liveliness for {m.lost_s:g} s"
            )
            self.core.expire(robot, m.at_ns, why)

    def _clocks(self, r: Received[ClockReport]) -> None:
        if self.sink is not None:
            roles = tuple(
                ClockOffset(role, off * 1e-6, rtt * 1e-6) for role, off, rtt in r.msg.roles
            )
            rec = ClocksRecord(self.run_time_s(r.recv_ns), roles)
            self.sink.write(channels.CLOCKS, rec.to_json(), r.recv_ns)

    def check_fidelity(self, now_ns: int) -> str | None:
        """At the end of a monitor window: what made the fleet unfaithful in it (recorded
        as an ``unfaithful`` event), or None (faithful, or no window ended)."""
        if self.fidelity is None:
            return None
        found = self.fidelity.due(now_ns)
        if not found:
            return None
        what = "; ".join(found)
        self.event(
            WorldEvent(now_ns, "unfaithful", None, f"the fleet is not the configured one: {what}")
        )
        return what

    def lifecycle(self, at_ns: int, kind: str, detail: str) -> None:
        """A start or stop event."""
        self.event(WorldEvent(at_ns, kind, None, detail))

    def worst_edge_error_m(self) -> float:
        return self.core.worst_edge_error_m(self.edges)
