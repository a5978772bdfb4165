"""The in-memory bus (the simulator's) and the drivers' loops without a router."""

from __future__ import annotations

import pytest

from delayfleet.keys import Keys
from delayfleet.scenario import parse_scenario
from delayfleet.transport import MemoryBus, VirtualClock, key_matches
from delayfleet.wire import StartMsg
from delayfleet.world.node import WorldNode
from delayfleet.world.process import _loop
from tests.conftest import triangle_data


@pytest.mark.parametrize(
    ("expr", "key", "match"),
    [
        ("a/b/c", "a/b/c", True),
        ("a/*/c", "a/x/c", True),
        ("a/*/c", "a/x/y/c", False),
        ("a/**", "a/x/y", True),
        ("a/**", "a", True),
        ("a/**/c", "a/c", True),
        ("a/*", "a", False),
        ("a/b", "a/bc", False),
        ("a/**/c", "a/x", False),  # what follows ** must still match
        ("**/c", "a/b", False),
        ("a/**/c", "a/x/y/c", True),
        ("a/**/*/c", "a/c", False),
    ],
)
def test_key_expressions_match_like_zenoh(expr: str, key: str, match: bool) -> None:
    assert key_matches(expr, key) is match


def test_memory_bus_delivers_after_the_key_latency_in_put_order() -> None:
    clock = VirtualClock(0)
    bus = MemoryBus(clock, latency_ns=lambda key: 5 if key.startswith("slow/") else 0)

    def never(key: str, data: bytes) -> int:  # the memory bus passes objects: no decoding
        raise AssertionError(key)

    fast = bus.subscribe("fast/*", never, topic="fast/*")
    slow = bus.subscribe("slow/**", never, topic="slow/**")
    newest = bus.subscribe("fast/*", never, topic="fast/*", newest=True)
    for t, key, msg in ((0, "fast/a", 1), (1, "slow/a", 2), (2, "fast/b", 3), (3, "slow/b/c", 4)):
        clock.now_ns = t
        bus.publisher(key).put(msg)
    clock.now_ns = 5
    assert [(r.key, r.msg, r.recv_ns) for r in fast.drain()] == [("fast/a", 1, 0), ("fast/b", 3, 2)]
    assert [r.msg for r in newest.drain()] == [3]
    assert fast.drain() == []
    assert slow.drain() == []  # not yet at t = 5
    clock.now_ns = 6
    assert [(r.msg, r.recv_ns) for r in slow.drain()] == [(2, 6)]
    clock.now_ns = 8
    assert [(r.msg, r.recv_ns) for r in slow.drain()] == [(4, 8)]


def _never(key: str, data: bytes) -> object:  # the memory bus passes objects: no decoding
    raise AssertionError(key)


def test_a_virtual_clock_starts_at_zero_or_where_it_is_told() -> None:
    assert VirtualClock().now_ns == 0
    assert VirtualClock(7).now_ns == 7


def test_without_latencies_a_message_is_delivered_the_instant_it_is_put() -> None:
    clock = VirtualClock(10)
    bus = MemoryBus(clock)
    sub = bus.subscribe("k", _never, topic="k")
    bus.publisher("k").put("a")
    assert [(r.key, r.msg, r.recv_ns) for r in sub.drain()] == [("k", "a", 10)]


def test_a_put_at_a_given_instant_is_delivered_from_that_instant() -> None:
    clock = VirtualClock(0)
    bus = MemoryBus(clock, latency_ns=lambda key: 2)
    sub = bus.subscribe("k", _never, topic="k")
    bus.publisher("k").put("a", at_ns=5)  # the relay releasing at a scheduled instant
    clock.now_ns = 6
    assert sub.drain() == []
    clock.now_ns = 7
    assert [(r.msg, r.recv_ns) for r in sub.drain()] == [("a", 7)]


def test_newest_hands_out_only_the_last_of_many() -> None:
    clock = VirtualClock(0)
    bus = MemoryBus(clock)
    newest = bus.subscribe("k/*", _never, topic="k/*", newest=True)
    every = bus.subscribe("k/*", _never, topic="k/*")
    for k in range(4):
        bus.publisher(f"k/{k}").put(k)
    assert [r.msg for r in newest.drain()] == [3]
    assert [r.msg for r in every.drain()] == [0, 1, 2, 3]
    assert newest.drain() == []


def test_a_subscription_over_keys_of_different_latencies_never_hands_out_early() -> None:
    """A slow key's message put before a fast key's is not due when the fast one is."""
    clock = VirtualClock(0)
    bus = MemoryBus(clock, latency_ns=lambda key: 10 if key == "slow" else 0)
    sub = bus.subscribe("*", _never, topic="*")
    bus.publisher("slow").put("s")  # due at 10
    clock.now_ns = 1
    bus.publisher("fast").put("f")  # due at 1
    bus.publisher("fast").put("g")
    clock.now_ns = 2
    assert [(r.msg, r.recv_ns) for r in sub.drain()] == [("f", 1), ("g", 1)]  # every one due
    clock.now_ns = 10
    assert [(r.key, r.recv_ns) for r in sub.drain()] == [("slow", 10)]


def test_newest_over_keys_of_different_latencies_hands_out_the_newest_due_and_keeps_the_rest() -> (
    None
):
    clock = VirtualClock(0)
    bus = MemoryBus(clock, latency_ns=lambda key: 10 if key == "slow" else 0)
    sub = bus.subscribe("*", _never, topic="*", newest=True)
    bus.publisher("slow").put("s")  # due at 10
    bus.publisher("fast").put("f1")
    bus.publisher("fast").put("f2")
    bus.publisher("fast").put("f3")
    clock.now_ns = 1
    assert [r.msg for r in sub.drain()] == ["f3"]  # the newest of those due
    assert sub.drain() == []
    clock.now_ns = 10
    assert [r.msg for r in sub.drain()] == ["s"]  # kept until due


def test_a_subscription_declared_later_gets_only_later_puts_and_close_ends_delivery() -> None:
    clock = VirtualClock(0)
    bus = MemoryBus(clock)
    first = bus.subscribe("k", _never, topic="k")
    bus.publisher("k").put(1)
    second = bus.subscribe("k", _never, topic="k")  # the cached route must see it
    bus.publisher("k").put(2)
    assert [r.msg for r in first.drain()] == [1, 2]
    assert [r.msg for r in second.drain()] == [2]
    bus.close()
    bus.publisher("k").put(3)
    assert first.drain() == [] and second.drain() == []


def test_a_publisher_follows_subscriptions_declared_and_closed_after_it() -> None:
    clock = VirtualClock(0)
    bus = MemoryBus(clock)
    pub = bus.publisher("k")  # declared once, as the nodes do
    first = bus.subscribe("k", _never, topic="k")
    pub.put(1)
    second = bus.subscribe("k", _never, topic="k")
    pub.put(2)
    assert [r.msg for r in first.drain()] == [1, 2]
    assert [r.msg for r in second.drain()] == [2]
    bus.close()
    pub.put(3)
    assert first.drain() == [] and second.drain() == []
    third = bus.subscribe("k", _never, topic="k")
    pub.put(4)
    assert [r.msg for r in third.drain()] == [4]
    assert first.drain() == [] and second.drain() == []


def test_publishers_routed_before_a_close_never_deliver_to_what_was_closed() -> None:
    clock = VirtualClock(0)
    bus = MemoryBus(clock)
    a, b = bus.publisher("k"), bus.publisher("k")
    old = bus.subscribe("k", _never, topic="k")
    a.put(1)
    b.put(2)
    assert [r.msg for r in old.drain()] == [1, 2]
    bus.close()
    a.put(3)  # right after the close
    new = bus.subscribe("k", _never, topic="k")
    b.put(4)  # after a new subscription, with no put in between
    assert old.drain() == []
    assert [r.msg for r in new.drain()] == [4]


class _StoppedRole:
    """A role asked to stop before the first world step (no router needed)."""

    stop_reason = "stop requested: test"

    def sleep_until(self, t_ns: int) -> bool:
        return False

    def broadcast_stop(self, reason: str) -> None:  # pragma: no cover - not reached
        raise AssertionError(reason)


class _Sink:
    def __init__(self) -> None:
        self.topics: list[str] = []

    def write(
        self, topic: str, msg: object, log_time_ns: int, publish_time_ns: int | None = None
    ) -> None:
        self.topics.append(topic)

    def write_encoded(self, topic: str, schema: object, data: bytes, log_time_ns: int) -> None:
        self.topics.append(topic)


def test_a_stop_before_the_first_world_step_ends_the_loop_with_its_reason() -> None:
    sc = parse_scenario(triangle_data())
    clock = VirtualClock(0)
    bus = MemoryBus(clock)
    node = WorldNode(sc, bus, Keys("t"), 0, _Sink())
    node.begin(10)
    reason = _loop(node, _StoppedRole(), bus.publisher("p"), StartMsg(10, 10 + 10**9))  # type: ignore[arg-type]
    assert reason == "stop requested: test"
    assert node.steps == 0 and node.core.t_ns == 10
