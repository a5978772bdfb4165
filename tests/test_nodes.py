"""The relay and agent nodes on the in-memory bus: tick batches end to end (the fleet's
``netem.delivery = "tick"``) against one message per state (the simulator's)."""

from __future__ import annotations

from typing import Any

import numpy as np

from delayfleet.agent.core import Odometry
from delayfleet.agent.node import AgentNode
from delayfleet.keys import Keys
from delayfleet.netem.node import RelayNode
from delayfleet.scenario import Scenario, parse_scenario
from delayfleet.transport import MemoryBus, VirtualClock
from delayfleet.wire import InboxMsg, StateMsg
from tests.conftest import triangle_data

MS = 1_000_000
T0 = 5_000_000_000
KEYS = Keys("nodes")


def tri(**netem: Any) -> Scenario:
    data = triangle_data()
    data.setdefault("netem", {}).update(netem)
    data["netem"]["default"] = {"delay_ms": 5.0}
    return parse_scenario(data)


def _run(sc: Scenario, batch_lead_ns: int | None) -> tuple[list[Any], AgentNode, list[Any]]:
    """Robot 0 publishes one state at T0; robot 1 (ticks at T0 + 6.67 ms) reads it."""
    clock = VirtualClock(T0)
    bus = MemoryBus(clock)
    relay = RelayNode(sc, bus, KEYS, batch_lead_ns=batch_lead_ns)
    relay.t0_ns = T0
    agent = AgentNode(sc, 1, bus, KEYS, T0)
    inbox = bus.subscribe(KEYS.inbox(1), lambda k, d: d, topic="inbox/*")
    links = bus.subscribe(KEYS.link(0, 1), lambda k, d: d, topic="link/*/*")
    bus.publisher(KEYS.state(0)).put(StateMsg(0, 0, T0, (1.0, 0.0), (0.0, 0.0)))
    seen_inbox, released = [], []
    for t in range(0, 7):  # the relay polls every millisecond
        clock.now_ns = T0 + t * MS
        released.append(relay.step(clock.now_ns))
        seen_inbox += [(r.recv_ns, r.msg) for r in inbox.drain()]
    released.append(len(links.drain()))
    tick = agent.core.next_due_ns
    clock.now_ns = tick
    agent.core.on_odometry(Odometry(T0, np.zeros(2), np.zeros(2)))
    out = agent.decide(tick)
    assert out is not None
    return seen_inbox, agent, [released, out.diag.deliveries]


def test_a_tick_batch_reaches_the_agent_the_lead_before_its_tick_with_the_instant() -> None:
    sc = tri()
    seen, agent, (released, deliveries) = _run(sc, batch_lead_ns=2 * MS)
    tick = T0 + 6_666_666
    # scheduled at 5 ms, its receiver's tick is at 6.67 ms: the batch leaves at 4.67 ms,
    # i.e. at the relay's first poll after it (5 ms here)
    ((at, msg),) = seen
    assert at == T0 + 5 * MS and isinstance(msg, InboxMsg) and msg.dst == 1
    ((state, scheduled),) = msg.states
    assert (state.robot, scheduled) == (0, T0 + 5 * MS)
    assert released[-1] == 0  # nothing on link/0/1
    assert deliveries == ((0, 5.0),)  # delivered at its instant: it came before the tick
    assert agent.core.table.view(tick).z.shape[0] == 1


def test_per_message_delivery_is_the_simulators_and_gives_the_same_delivery() -> None:
    for sc, lead in ((tri(delivery="message"), 2 * MS), (tri(), None)):
        seen, _agent, (released, deliveries) = _run(sc, batch_lead_ns=lead)
        assert seen == [] and released[-1] == 1  # on link/0/1, not in an inbox
        assert deliveries == ((0, 5.0),)


class _Events:
    """A sink that keeps the events written."""

    def __init__(self) -> None:
        self.events: list[dict[str, Any]] = []

    def write(
        self, topic: str, msg: Any, log_time_ns: int, publish_time_ns: int | None = None
    ) -> None:
        if topic == "/events":
            self.events.append(dict(msg))

    def write_encoded(self, *args: Any, **kwargs: Any) -> None:
        pass


def test_the_launchers_word_of_an_agents_exit_zeroes_its_robot_then() -> None:
    """The world node takes the launcher's ctl/child word (child_exit event) and zeroes the
    robot from the exit's instant, before its command timeout (the path the fleet uses)."""
    from delayfleet.wire import ChildExitMsg, CmdMsg
    from delayfleet.world.node import WorldNode

    sc = tri()
    clock = VirtualClock(T0)
    bus = MemoryBus(clock)
    sink = _Events()
    world = WorldNode(sc, bus, KEYS, T0, sink)
    for i in range(3):
        world.core.receive(CmdMsg(i, 0, T0, (0.2, 0.0), 0.0), T0)
    world.step(T0 + 10 * MS)
    clock.now_ns = T0 + 12 * MS
    bus.publisher(KEYS.child_exit).put(ChildExitMsg("agent/1", -9, T0 + 12 * MS))
    world.record_inputs()
    world.step(T0 + 20 * MS)
    kinds = [(e["kind"], e["robot"], e["t"]) for e in sink.events if e["kind"] != "start"]
    assert kinds == [("child_exit", 1, 0.012), ("fault", 1, 0.012)]
    assert world.core.stale[1] and world.core.u[1].tolist() == [0.0, 0.0]
    assert not world.core.stale[0]
    # a role that only looks like an agent's ("agent/²": str.isdigit() is True, int()
    # refuses it) is recorded for no robot, and the world goes on (it died of it)
    clock.now_ns = T0 + 22 * MS
    bus.publisher(KEYS.child_exit).put(ChildExitMsg("agent/\u00b2", 1, T0 + 22 * MS))
    world.record_inputs()
    world.step(T0 + 30 * MS)
    assert [(e["kind"], e["robot"]) for e in sink.events][-1] == ("child_exit", None)
