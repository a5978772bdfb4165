"""CPU of one agent tick in Python, part by part, without Zenoh.

    python tools/agent_tick_cost.py

Robot 1 of the benchmark's 48-robot ring (qp2 on PIQP) as the agent process runs it
(:class:`~delayfleet.agent.node.AgentNode` over :class:`~delayfleet.bus.ZenohBus`), on a
stand-in session that hands over encoded messages: what its inbox and odometry cost to
decode and check, the core's tick (neighbour states, law, filter, diagnostics record),
and encoding what it sends. Prints us of CPU per call (process time, mean of many).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

from delayfleet.agent.core import Odometry, TickOutput
from delayfleet.agent.node import AgentNode
from delayfleet.bus import ZenohBus
from delayfleet.keys import Keys
from delayfleet.launch.bench_fleet import ring_scenario
from delayfleet.plausibility import Plausibility
from delayfleet.wire import Counters, InboxMsg, OdomMsg, StateMsg, bus_decoder

CALLS = 3000


class _Session:
    """The part of a Zenoh session the bus declares on; nothing is ever received."""

    def declare_subscriber(self, key: str, handler: Any) -> Any:
        del key, handler
        return _Entity()

    def declare_publisher(self, key: str, **kw: Any) -> Any:
        del key, kw
        return _Entity()


class _Entity:
    def undeclare(self) -> None:
        pass

    def put(self, data: bytes) -> None:
        del data

    def try_recv(self) -> None:
        return None


def _cost(label: str, f: Callable[[], object]) -> None:
    f()
    t = time.process_time()
    for _ in range(CALLS):
        f()
    print(f"  {label:48s} {1e6 * (time.process_time() - t) / CALLS:7.1f} us")


def main() -> None:
    sc = ring_scenario(48, 20.0)
    keys, t0 = Keys("cost"), time.time_ns()
    now = t0 + 10**9
    node = AgentNode(sc, 1, ZenohBus(_Session(), Counters()), keys, t0, clock=lambda: now)
    core = node.core
    neighbours = [j for j, _ in sc.formation.neighbours(1)]
    states = tuple(
        (StateMsg(j, 5, now - 5_000_000, (0.4, 0.1 * j), (0.0, 0.0)), now - 1_000_000)
        for j in neighbours
    )
    inbox = InboxMsg(1, states).encode()
    odom = OdomMsg(now, 5, (0.5, 0.1), (0.0, 0.0), None, 1).encode()
    plaus = Plausibility.for_scenario(sc)
    check_inbox = plaus.checker(plaus.inbox, lambda: now, lambda: t0)
    check_odom = plaus.checker(plaus.odom, lambda: now, lambda: t0)
    dec_inbox = bus_decoder(InboxMsg.decode, sc.robots, keys, check_inbox)
    dec_odom = bus_decoder(OdomMsg.decode, sc.robots, keys, check_odom)
    core.on_odometry(Odometry.of(OdomMsg.decode(odom, sc.robots), 1))
    print(f"agent tick parts, robot 1 of a 48-robot ring ({len(neighbours)} neighbours):")
    _cost(
        f"decode and check the inbox ({len(states)} states)",
        lambda: dec_inbox(keys.inbox(1), inbox),
    )
    _cost("decode and check the odometry", lambda: dec_odom(keys.odom_of(1), odom))

    def tick() -> TickOutput | None:
        for m, at in states:
            core.on_neighbour(m, now, at)
        return core.decide(core.next_due_ns)

    _cost("the core's tick (neighbours, law, filter, record)", tick)
    out = tick()
    assert out is not None
    _cost("encode the diagnostics", out.diag.encode)
    _cost("encode the command", out.cmd.encode)
    _cost("build and encode the own state", lambda: core.state(now).encode())  # type: ignore[union-attr]


if __name__ == "__main__":
    main()
