"""Zenoh: connection settings in one helper (after zenoh-python's examples/common), and
:class:`ZenohBus`, the fleet's implementation of the bus protocol
(:mod:`delayfleet.transport`).

Every role is a client of the one router that the launcher hosts in its own process (a
Python session in router mode: no zenohd). Multicast scouting is off everywhere and the
router listens on loopback unless told otherwise, so a run never reaches another host by
accident.

How ZenohBus receives (docs/facts.md has the measurements): a Python callback per sample
costs a GIL hand-off (~90 us), so subscriptions are Zenoh FIFO or keep-newest channels
drained by the role's own loop, with the drain time as the receive time; only where the
arrival time itself is measured (neighbour states at an agent) a tiny callback stamps
and stores each sample. Decoding happens at drain time, in the role's thread; a message
that fails is dropped and counted under the subscription's topic pattern.
"""

from __future__ import annotations

import json
import socket
import threading
import time
from collections import deque
from collections.abc import Callable
from types import TracebackType
from typing import Any, Generic, TypeVar

import zenoh

from delayfleet.errors import FleetError, WireError
from delayfleet.transport import Publisher, Received, Subscription
from delayfleet.wire import Counters

__all__ = ["ZenohBus", "client_config", "free_port", "open_router", "router_config"]

M = TypeVar("M")
INBOX = 1 << 16  # capacity of a FIFO subscription (drained every loop of its role)
# what is only recorded must not be dropped under load (DROP, the default, lost 65 % of
# puts under overload: docs/facts.md); fresh-state topics keep DROP: newest wins anyway
RECORD = zenoh.CongestionControl.BLOCK


def _base(mode: str) -> zenoh.Config:
    c = zenoh.Config()
    c.insert_json5("mode", json.dumps(mode))
    c.insert_json5("scouting/multicast/enabled", "false")
    # detect a frozen peer within ~1 s instead of the 10 s default (liveliness: docs/facts.md)
    c.insert_json5("transport/link/tx/lease", "1000")
    return c


def client_config(connect: str) -> zenoh.Config:
    """A client that connects to one router endpoint, e.g. ``tcp/127.0.0.1:7447``."""
    c = _base("client")
    c.insert_json5("connect/endpoints", json.dumps([connect]))
    return c


def router_config(listen: str) -> zenoh.Config:
    c = _base("router")
    c.insert_json5("listen/endpoints", json.dumps([listen]))
    c.insert_json5("scouting/gossip/enabled", "false")
    return c


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago (the OS picks it)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


def open_router(listen: str | None = None, attempts: int = 5) -> tuple[Any, str]:
    """Open the run's router session; returns (session, endpoint clients connect to).

    With ``listen`` None a free loopback port is chosen (retried if another process takes
    it first). Raises FleetError if the endpoint cannot be bound.
    """
    last: Exception | None = None
    for _ in range(attempts if listen is None else 1):
        endpoint = listen or f"tcp/127.0.0.1:{free_port()}"
        try:
            return zenoh.open(router_config(endpoint)), _connectable(endpoint)
        except zenoh.ZError as exc:
            last = exc
    raise FleetError(f"cannot open the Zenoh router on {listen or 'a loopback port'}: {last}")


def _connectable(endpoint: str) -> str:
    """The endpoint local clients should connect to (0.0.0.0 -> 127.0.0.1)."""
    return endpoint.replace("0.0.0.0", "127.0.0.1").replace("[::]", "[::1]")


class _ZenohPublisher:
    def __init__(self, pub: Any) -> None:
        self._pub = pub

    def put(self, msg: Any, at_ns: int | None = None) -> None:
        del at_ns  # a real transport sends now
        self._pub.put(msg.encode())


class _ChannelSubscription(Generic[M]):
    """A FIFO (or keep-newest ring) drained by the role's loop; received = drained."""

    def __init__(
        self, sub: Any, decode: Callable[[str, bytes], M], topic: str, counters: Counters
    ) -> None:
        self._sub = sub
        self._decode = decode
        self._topic = topic
        self._counters = counters

    def drain(self) -> list[Received[M]]:
        out: list[Received[M]] = []
        now = time.time_ns()
        while (sample := self._sub.try_recv()) is not None:
            key = str(sample.key_expr)
            try:
                out.append(Received(key, self._decode(key, sample.payload.to_bytes()), now))
            except WireError:
                self._counters.drop(self._topic)
        return out


class _StampedSubscription(Generic[M]):
    """A tiny callback stamps each sample on arrival and stores it; decoded at drain."""

    def __init__(self, decode: Callable[[str, bytes], M], topic: str, counters: Counters) -> None:
        self._decode = decode
        self._topic = topic
        self._counters = counters
        self._lock = threading.Lock()
        self._raw: deque[tuple[str, bytes, int]] = deque(maxlen=INBOX)
        self.sub: Any = None

    def on_sample(self, sample: Any) -> None:
        item = (str(sample.key_expr), sample.payload.to_bytes(), time.time_ns())
        with self._lock:
            self._raw.append(item)

    def drain(self) -> list[Received[M]]:
        with self._lock:
            raw, self._raw = self._raw, deque(maxlen=INBOX)
        out: list[Received[M]] = []
        for key, data, at in raw:
            try:
                out.append(Received(key, self._decode(key, data), at))
            except WireError:
                self._counters.drop(self._topic)
        return out


class ZenohBus:
    """The bus over one Zenoh session (a context manager: undeclares what it declared).

    Parameters
    ----------
    session: an open Zenoh session (the role's).
    counters: where dropped (invalid) messages are counted, per topic pattern.
    """

    def __init__(self, session: Any, counters: Counters) -> None:
        self.session = session
        self.counters = counters
        self._entities: list[Any] = []

    def publisher(self, key: str, *, record: bool = False) -> Publisher:
        pub = (
            self.session.declare_publisher(key, congestion_control=RECORD)
            if record
            else self.session.declare_publisher(key)
        )
        self._entities.append(pub)
        return _ZenohPublisher(pub)

    def subscribe(
        self,
        key_expr: str,
        decode: Callable[[str, bytes], M],
        *,
        topic: str,
        newest: bool = False,
        stamp_on_arrival: bool = False,
    ) -> Subscription[M]:
        if stamp_on_arrival:
            stamped: _StampedSubscription[M] = _StampedSubscription(decode, topic, self.counters)
            stamped.sub = self.session.declare_subscriber(key_expr, stamped.on_sample)
            self._entities.append(stamped.sub)
            return stamped
        handler: Any = (
            zenoh.handlers.RingChannel(1) if newest else zenoh.handlers.FifoChannel(INBOX)
        )
        sub = self.session.declare_subscriber(key_expr, handler)
        self._entities.append(sub)
        return _ChannelSubscription(sub, decode, topic, self.counters)

    def close(self) -> None:
        for entity in reversed(self._entities):
            entity.undeclare()
        self._entities.clear()

    def __enter__(self) -> ZenohBus:
        return self

    def __exit__(
        self, et: type[BaseException] | None, ev: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()
