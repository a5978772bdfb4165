"""The bus every role talks through: a small protocol with two implementations.

A role's node (agent, world, relay) declares publishers and subscriptions on a
:class:`Bus`, puts messages, and drains what arrived; it never sees Zenoh or a clock.

- :class:`MemoryBus` (here): the simulator's bus, in memory, on a virtual clock. A message
  put at virtual time ``t`` on a key is delivered at ``t + latency(key)``; subscriptions
  hand out only what is delivered by the drain instant. Messages are passed as the objects
  they are (no encoding: the simulator stays fast), in put order.
- ``delayfleet.bus.ZenohBus``: the fleet's bus over a Zenoh session: puts encode,
  subscriptions decode and validate (a message that fails is dropped and counted under
  the subscription's topic pattern), receive times are host-clock nanoseconds.

Key expressions follow Zenoh's: ``/``-separated chunks, ``*`` matches one chunk, ``**``
any number of chunks.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Generic, Protocol, TypeVar

from delayfleet.values import value

__all__ = [
    "Bus",
    "MemoryBus",
    "Publisher",
    "Received",
    "Subscription",
    "VirtualClock",
    "endpoint_problem",
    "key_matches",
]

M = TypeVar("M")


@value
class Received(Generic[M]):
    """One message as a subscription handed it out.

    Attributes
    ----------
    key: the key it was put on.
    msg: the decoded message.
    recv_ns: when it was delivered to this subscription [ns] (host clock or virtual).
    """

    key: str
    msg: M
    recv_ns: int


class Publisher(Protocol):
    def put(self, msg: Any, at_ns: int | None = None) -> None:
        """Send one message (an object with ``encode() -> bytes``) on this key.

        ``at_ns``: the instant the message leaves, when the sender knows it better than
        the clock (the relay releasing at a scheduled instant). A virtual clock honours
        it exactly; a real transport can only send now and ignores it.
        """


class Subscription(Protocol[M]):
    def drain(self) -> list[Received[M]]:
        """Everything delivered since the last drain, oldest first (``newest``: at most 1)."""


class Bus(Protocol):
    def publisher(self, key: str, *, record: bool = False) -> Publisher:
        """Declare a publisher on ``key``; ``record``: the message is only recorded, so a
        congested transport must block rather than drop it."""

    def subscribe(
        self,
        key_expr: str,
        decode: Callable[[str, bytes], M],
        *,
        topic: str,
        newest: bool = False,
        stamp_on_arrival: bool = False,
    ) -> Subscription[M]:
        """Declare a subscription.

        Parameters
        ----------
        key_expr: what to receive (``*``, ``**`` wildcards).
        decode: (key, payload) -> message; raises WireError for anything invalid (the
            message is then dropped and counted under ``topic``). The memory bus does not
            decode: it passes objects.
        topic: the counter name for invalid messages (a pattern such as ``cmd/*``, never
            a key chosen by the sender).
        newest: keep only the newest message (odometry), else a FIFO of all.
        stamp_on_arrival: stamp each message when it arrives rather than when it is
            drained (the fleet then takes a callback per message: use it only where the
            arrival time is measured, i.e. neighbour states).
        """

    def close(self) -> None:
        """Undeclare everything this bus declared."""


def key_matches(expr: str, key: str) -> bool:
    """Whether the key expression ``expr`` (``*``, ``**``) matches the concrete ``key``."""
    return _match(expr.split("/"), key.split("/"))


def _match(e: list[str], k: list[str]) -> bool:
    if not e:
        return not k
    if e[0] == "**":
        return any(_match(e[1:], k[i:]) for i in range(len(k) + 1))
    if not k:
        return False
    return (e[0] == "*" or e[0] == k[0]) and _match(e[1:], k[1:])


IP_PROTOCOLS = ("tcp", "udp", "tls", "quic", "ws")
"""Zenoh link protocols whose address is HOST:PORT."""
OTHER_PROTOCOLS = ("unixsock-stream", "unixpipe", "vsock", "serial")


def endpoint_problem(endpoint: str) -> str | None:
    """What is wrong with a Zenoh endpoint ``<protocol>/<address>[?meta][#config]``
    (None: nothing), checked before any process starts (Zenoh's own message names paths
    inside its Rust sources)."""
    protocol, sep, rest = endpoint.partition("/")
    address = rest.split("?", 1)[0].split("#", 1)[0]
    example = "e.g. tcp/127.0.0.1:7447"
    if not sep or not protocol or not address:
        return f"{endpoint!r} is not <protocol>/<address> ({example})"
    if protocol not in IP_PROTOCOLS + OTHER_PROTOCOLS:
        known = ", ".join(IP_PROTOCOLS + OTHER_PROTOCOLS)
        return f"{endpoint!r}: unknown protocol {protocol!r} (one of {known})"
    if protocol in OTHER_PROTOCOLS:
        return None
    host, colon, port = address.rpartition(":")
    if not colon or not host or not port.isdigit() or not 1 <= int(port) <= 65535:
        return f"{endpoint!r}: the address must be HOST:PORT with a port 1-65535 ({example})"
    if ":" in host and not (host.startswith("[") and host.endswith("]")):
        return f"{endpoint!r}: an IPv6 host goes in brackets (e.g. {protocol}/[::1]:{port})"
    return None


class VirtualClock:
    """The simulator's clock: integer nanoseconds, set by the driver."""

    def __init__(self, now_ns: int = 0) -> None:
        self.now_ns = now_ns


class _MemorySubscription(Generic[M]):
    def __init__(self, clock: VirtualClock, newest: bool) -> None:
        self._clock = clock
        self._newest = newest
        # in put order; publishers append here directly (the simulator's hot path), and
        # keep ``latest_ns`` the latest delivery instant queued
        self.queue: list[Received[M]] = []
        self.latest_ns = 0

    def drain(self) -> list[Received[M]]:
        q = self.queue
        if not q:
            return []
        now = self._clock.now_ns
        if self.latest_ns <= now:  # everything queued is due (the simulator's case)
            self.queue = []
            return q[-1:] if self._newest else q
        due = [r for r in q if r.recv_ns <= now]
        if len(due) == len(q):
            q.clear()
        else:  # keys of different latencies on one subscription: keep what is not due
            q[:] = [r for r in q if r.recv_ns > now]
        if self._newest and len(due) > 1:
            due = due[-1:]
        return due


class _MemoryPublisher:
    def __init__(self, bus: MemoryBus, key: str) -> None:
        self._bus = bus
        self._key = key
        self._generation = -1
        self._latency = 0
        self._subs: list[_MemorySubscription[Any]] = []

    def put(self, msg: Any, at_ns: int | None = None) -> None:
        bus = self._bus
        if self._generation != bus.generation:  # a subscription came or went: re-route
            self._latency, self._subs = bus.route(self._key)
            self._generation = bus.generation
        sent = bus.clock.now_ns if at_ns is None else at_ns
        r = Received(self._key, msg, sent + self._latency)
        for sub in self._subs:
            sub.queue.append(r)
            if r.recv_ns > sub.latest_ns:
                sub.latest_ns = r.recv_ns


class MemoryBus:
    """In-memory bus on a virtual clock (the simulator's).

    Parameters
    ----------
    clock: the driver's virtual clock.
    latency_ns: per-key delivery latency [ns] (default none): a function of the key.
    """

    def __init__(self, clock: VirtualClock, latency_ns: Callable[[str], int] | None = None) -> None:
        self.clock = clock
        self._latency = latency_ns
        self._subs: list[tuple[str, _MemorySubscription[Any]]] = []
        self.generation = 0  # bumped whenever the subscriptions change

    def publisher(self, key: str, *, record: bool = False) -> Publisher:
        del record
        return _MemoryPublisher(self, key)

    def subscribe(
        self,
        key_expr: str,
        decode: Callable[[str, bytes], M],
        *,
        topic: str,
        newest: bool = False,
        stamp_on_arrival: bool = False,
    ) -> Subscription[M]:
        del decode, topic, stamp_on_arrival
        sub: _MemorySubscription[M] = _MemorySubscription(self.clock, newest)
        self._subs.append((key_expr, sub))
        self.generation += 1
        return sub

    def route(self, key: str) -> tuple[int, list[_MemorySubscription[Any]]]:
        """The latency of ``key`` and the subscriptions that receive it."""
        latency = self._latency(key) if self._latency is not None else 0
        return latency, [s for e, s in self._subs if key_matches(e, key)]

    def close(self) -> None:
        self._subs.clear()
        self.generation += 1
