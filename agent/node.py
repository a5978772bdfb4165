"""The agent's node: the agent core wired to a bus (shared by the agent process and the
simulator).

Subscriptions: the world's odometry (keep-newest; the own ``odom/<i>`` by default), the neighbour states that the relay
releases on ``link/*/<i>`` or, batched per tick, on ``inbox/<i>`` (stamped on arrival:
their delay is measured). Publishers:
``cmd/<i>`` to the world, ``state/<i>`` to the relay, ``diag/<i>`` to the recorder.
"""

from __future__ import annotations

from collections.abc import Callable

from delayfleet.agent.core import AgentCore, Odometry, TickOutput
from delayfleet.keys import Keys
from delayfleet.plausibility import Plausibility
from delayfleet.scenario import Scenario
from delayfleet.transport import Bus
from delayfleet.wire import Counters, InboxMsg, OdomMsg, StateMsg, bus_decoder

__all__ = ["AgentNode"]


class AgentNode:
    """Robot ``robot`` on a bus."""

    def __init__(
        self,
        scenario: Scenario,
        robot: int,
        bus: Bus,
        keys: Keys,
        t0_ns: int,
        counters: Counters | None = None,
        clock: Callable[[], int] | None = None,
        *,
        diagnostics: bool = True,
    ) -> None:
        """``clock``: the receiver's clock for the stamp window of the plausibility checks
        (the fleet's ``time.time_ns``; None: stamps are not checked)."""
        n = scenario.robots
        self.robot = robot
        self.core = AgentCore(scenario, robot, t0_ns, diagnostics=diagnostics)
        self.counters = counters if counters is not None else Counters()

        # implausible messages are dropped by the fleet's decoders (delayfleet.plausibility)
        plaus = Plausibility.for_scenario(scenario)
        self.plausibility = plaus

        def t0() -> int:
            return self.core.t0_ns

        # the own odometry once per tick (world.odom_rate_hz = 0), else every robot's
        own = scenario.world.odom_rate_hz == 0
        self.odom = bus.subscribe(
            keys.odom_of(robot) if own else keys.odom,
            bus_decoder(
                OdomMsg.decode, n, keys if own else None, plaus.checker(plaus.odom, clock, t0)
            ),
            topic="odom/*" if own else "odom",
            # the own odometry: the newest two (a late tick may find the next tick's too)
            newest=not own,
        )
        # link/<src>/<dst>: the message must be src's state
        self.links = bus.subscribe(
            keys.link_to(robot),
            bus_decoder(StateMsg.decode, n, keys, plaus.checker(plaus.state, clock, t0)),
            topic="link/*/*",
            stamp_on_arrival=True,
        )
        # the relay's batch for each tick (netem.delivery = "tick"): one message per tick
        # instead of one per neighbour state, drained at the tick (no callback, whose
        # wake-up and GIL hand-off is the main cost of receiving: docs/facts.md); the
        # drain instant tells whether a state came by the tick that should use it
        self.inbox = bus.subscribe(
            keys.inbox(robot),
            bus_decoder(InboxMsg.decode, n, keys, plaus.checker(plaus.inbox, clock, t0)),
            topic="inbox/*",
        )
        self.pub_cmd = bus.publisher(keys.cmd(robot))
        self.pub_state = bus.publisher(keys.state(robot))
        self.pub_diag = bus.publisher(keys.diag(robot), record=True)

    def sense(self) -> None:
        """Take the newest odometry."""
        for r in self.odom.drain():
            self.core.on_odometry(Odometry.of(r.msg, self.robot))

    def broadcast(self, now_ns: int) -> None:
        """Publish the own state (the first half of a tick)."""
        state = self.core.state(now_ns)
        if state is not None:
            self.pub_state.put(state)

    def tick(self, now_ns: int) -> TickOutput | None:
        """A whole tick at once (the fleet's agent): the own state as :meth:`broadcast`
        would publish it, then :meth:`decide`, then the state, so that the three puts of a
        tick leave in one burst. (The simulator calls the two halves, so that at one
        instant every robot publishes before any decides.)"""
        state = self.core.state(now_ns)
        out = self.decide(now_ns)
        if state is not None:
            self.pub_state.put(state)
        return out

    def decide(self, now_ns: int) -> TickOutput | None:
        """Take the neighbour states that arrived, tick, publish command and diagnostics."""
        for r in self.links.drain():
            if not self.core.on_neighbour(r.msg, r.recv_ns):
                self.counters.drop("link/*/*")
        for b in self.inbox.drain():
            for msg, scheduled_ns in b.msg.states:
                if not self.core.on_neighbour(msg, b.recv_ns, scheduled_ns):
                    self.counters.drop("inbox/*")
        out = self.core.decide(now_ns)
        if out is not None:
            self.pub_cmd.put(out.cmd)
            self.pub_diag.put(out.diag)
        return out
