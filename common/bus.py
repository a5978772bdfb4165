"""Zenoh: connection settings in one helper (after zenoh-python's examples/common), and
:class:`ZenohBus`, the fleet's implementation of the bus protocol
(:mod:`delayfleet.transport`).

Every role is a client of the one router that the launcher hosts in its own process (a
Python session in router mode: no zenohd). Multicast scouting is off everywhere and the
router listens on loopback unless told otherwise, so a run never reaches another host by
accident.

How ZenohBus receives (docs/facts.md has the measurements): every message received
costs a process 30 to 100 us of CPU, mostly Zenoh's thread waking up, and a Python
callback adds a GIL hand-off on top; so subscriptions are Zenoh FIFO or keep-newest
channels drained by the role's own loop, with the drain time as the receive time; only
where asked (``stamp_on_arrival``) a tiny callback stamps and stores each sample (no
fleet role does by default). Decoding happens at drain time, in the role's thread; a message
that fails is dropped and counted under the subscription's topic pattern.
"""

from __future__ import annotations

import json
import re
import socket
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Any, Generic, TypeVar

import zenoh

from delayfleet.errors import FleetError, WireError
from delayfleet.keys import ROOT
from delayfleet.plausibility import Implausible
from delayfleet.security import Credentials, RunSecurity, TlsFiles
from delayfleet.transport import Publisher, Received, Subscription
from delayfleet.wire import MAX_MESSAGE_BYTES, Counters

__all__ = [
    "LIMITS",
    "Limits",
    "ZenohBus",
    "client_config",
    "free_port",
    "open_router",
    "router_config",
    "zenoh_error_text",
]

M = TypeVar("M")
INBOX = 1 << 16  # capacity of a FIFO subscription (drained every loop of its role)
# what is only recorded must not be dropped under load (DROP, the default, lost 65 % of
# puts under overload: docs/facts.md); fresh-state topics keep DROP: newest wins anyway
RECORD = zenoh.CongestionControl.BLOCK
# the receiver refuses (drops) any network message larger than this [bytes]: the
# defragmentation limit transport/link/rx/max_message_size (default 1 GiB). The largest
# honest message is a batch of 2000 link events (~120 kB) or the odometry of 1000 robots
# (~40 kB); 256 KiB leaves room, and bounds what a ring of recorded messages can hold
# (capacity x this: see LIMITS). A 10 MB (or 1 MB) flood never reaches a decoder.
RX_MAX_BYTES = 256 << 10


def _base(mode: str) -> zenoh.Config:
    c = zenoh.Config()
    c.insert_json5("mode", json.dumps(mode))
    c.insert_json5("scouting/multicast/enabled", "false")
    # detect a frozen peer within ~1 s instead of the 10 s default (liveliness: docs/facts.md)
    c.insert_json5("transport/link/tx/lease", "1000")
    # shared memory (on by default) carries payloads over 3 kB between processes of one
    # host outside the transport, bypassing rx/max_message_size (measured: a 10 MB put was
    # delivered); every honest message but the odometry of ~80+ robots is smaller anyway
    c.insert_json5("transport/shared_memory/enabled", "false")
    return c


def client_config(
    connect: str, *, credentials: Credentials | None = None, tls: TlsFiles | None = None
) -> zenoh.Config:
    """A client that connects to one router endpoint, e.g. ``tcp/127.0.0.1:7447``.

    ``credentials``: the role's Zenoh user and password (a secure run's router accepts
    nothing else). ``tls``: present the client certificate and trust the run's CA (for a
    ``tls/`` endpoint)."""
    c = _base("client")
    c.insert_json5("connect/endpoints", json.dumps([connect]))
    if credentials is not None:
        c.insert_json5("transport/auth/usrpwd/user", json.dumps(credentials.user))
        c.insert_json5("transport/auth/usrpwd/password", json.dumps(credentials.password))
    if tls is not None:
        _tls(c, "connect", tls.client_key, tls.client_cert, tls.ca)
    return c


def router_config(
    listen: str, *, security: RunSecurity | None = None, tls: TlsFiles | None = None
) -> zenoh.Config:
    """The run's router. ``security``: accept only the run's users (usrpwd dictionary)
    and apply its access-control list; None leaves the router open (``--insecure``).
    ``tls``: serve the router certificate and require client certificates (mTLS)."""
    c = _base("router")
    c.insert_json5("listen/endpoints", json.dumps([listen]))
    c.insert_json5("scouting/gossip/enabled", "false")
    c.insert_json5("low_pass_filter", json.dumps(size_filters()))
    if security is not None:
        c.insert_json5(
            "transport/auth/usrpwd/dictionary_file", json.dumps(str(security.dictionary))
        )
        c.insert_json5("access_control", json.dumps(security.acl))
    if tls is not None:
        _tls(c, "listen", tls.router_key, tls.router_cert, tls.ca)
    return c


def _tls(c: zenoh.Config, side: str, key: Path, cert: Path, ca: Path) -> None:
    c.insert_json5("transport/link/tls/root_ca_certificate", json.dumps(str(ca)))
    c.insert_json5(f"transport/link/tls/{side}_private_key", json.dumps(str(key)))
    c.insert_json5(f"transport/link/tls/{side}_certificate", json.dumps(str(cert)))
    c.insert_json5("transport/link/tls/enable_mtls", "true")


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago (the OS picks it)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


def open_router(
    listen: str | None = None,
    attempts: int = 5,
    *,
    security: RunSecurity | None = None,
    tls: TlsFiles | None = None,
) -> tuple[Any, str]:
    """Open the run's router session; returns (session, endpoint clients connect to).

    With ``listen`` None a free loopback port is chosen (``tls/`` with ``tls``, else
    ``tcp/``; retried if another process takes it first). Raises FleetError if the
    endpoint cannot be bound. ``security`` and ``tls``: see :func:`router_config`.
    """
    if tls is not None and listen is not None and not listen.startswith("tls/"):
        raise FleetError(f"with TLS the router listens on a tls/ endpoint, got {listen}")
    scheme = "tls" if tls is not None else "tcp"
    last: Exception | None = None
    for _ in range(attempts if listen is None else 1):
        endpoint = listen or f"{scheme}/127.0.0.1:{free_port()}"
        try:
            config = router_config(endpoint, security=security, tls=tls)
            return zenoh.open(config), _connectable(endpoint)
        except zenoh.ZError as exc:
            last = exc
    what = zenoh_error_text(last) if last is not None else "?"
    raise FleetError(f"cannot open the Zenoh router on {listen or 'a loopback port'}: {what}")


_RUST_SOURCE = re.compile(r"\s+at /\S+?\.rs:\d+\.?(?=[\])]|$)")


def zenoh_error_text(exc: BaseException) -> str:
    """A Zenoh error's text without the Rust source location it ends with ("at
    /root/.cargo/git/checkouts/zenoh-.../orchestrator.rs:447.": nothing a user can act on)."""
    return _RUST_SOURCE.sub("", str(exc).strip())


def _connectable(endpoint: str) -> str:
    """The endpoint local clients should connect to (0.0.0.0 -> 127.0.0.1)."""
    return with_host(endpoint, {"0.0.0.0": "127.0.0.1", "[::]": "[::1]"})


WILDCARD_HOSTS = ("0.0.0.0", "[::]", "[::0]", "[0:0:0:0:0:0:0:0]")
"""The addresses a router listens on for every address of the machine."""


def with_host(endpoint: str, hosts: dict[str, str]) -> str:
    """``endpoint`` (``scheme/host:port``) with its whole host replaced by ``hosts[host]``
    when it is one of them (``tcp/10.0.0.0:7447`` is not 0.0.0.0: a substring replace made
    it ``tcp/1127.0.0.1:7447``)."""
    scheme, sep, rest = endpoint.partition("/")
    host, colon, port = rest.rpartition(":")
    if not sep or not colon:
        return endpoint
    if host in WILDCARD_HOSTS and host.startswith("["):
        host = "[::]"  # every spelling of the IPv6 wildcard
    return f"{scheme}/{hosts.get(host, host)}:{port}"


class _ZenohPublisher:
    def __init__(self, pub: Any) -> None:
        self._pub = pub

    def put(self, msg: Any, at_ns: int | None = None) -> None:
        del at_ns  # a real transport sends now
        self._pub.put(msg.encode())


@dataclass(frozen=True)
class Limits:
    """How much one subscription may hold and hand out.

    max_bytes: a larger payload is dropped (and counted) before it is copied or decoded.
    capacity: samples the Zenoh channel (or the stamping callback's queue) holds.
    per_drain: samples handed out per drain, the rest wait for the next (None: all).
    ring: a full channel drops its oldest sample instead of blocking Zenoh's receive
        thread (a full FIFO stalls every subscription of the session: docs/facts.md).
    """

    max_bytes: int = MAX_MESSAGE_BYTES
    capacity: int = INBOX
    per_drain: int | None = None
    ring: bool = False


# Per topic pattern (the subscriptions' ``topic``). Honest sizes: a state or a command is
# under 100 B, a diagnostics record under 2 kB plus ~12 B per delivery, a link-event
# batch at most MAX_BATCH (2000) events of ~40 B, a counter message under 2 kB.
# Recorded-only topics (diag, netem events, stats) are rings drained at most ``per_drain``
# per loop: a flood on one of them costs the world's step at most that many drops or
# decodes and can never block the session's commands (which are never capped), and what
# they hold is at most capacity x RX_MAX_BYTES (measured figures: README, "Hostile values
# and floods"). Honest rates: 6 robots at 50 Hz send 300 diagnostics/s; at a 1000 Hz
# world step that is 0.3 per drain. The diagnostics ring holds 2048 (at most 2048 x
# 256 KiB = 512 MB under a flood of maximal messages): a world stalled for 1 s with 40
# robots at 50 Hz loses none (a ring drops the oldest silently; with 512, a 12-robot
# fleet lost ~9 % of its diagnostics records in world stalls on this machine).
LIMITS: dict[str, Limits] = {
    "cmd/*": Limits(max_bytes=4096),
    "state/*": Limits(max_bytes=4096),
    "link/*/*": Limits(max_bytes=4096, capacity=4096),
    "inbox/*": Limits(max_bytes=64 << 10, capacity=1024),
    # the own odometry, one per tick: the newest two (the agent core picks the one for now)
    "odom/*": Limits(max_bytes=4096, capacity=2, ring=True),
    "diag/*": Limits(max_bytes=64 << 10, capacity=2048, per_drain=64, ring=True),
    "netem/events/*": Limits(max_bytes=256 << 10, capacity=64, per_drain=8, ring=True),
    "stats/*": Limits(max_bytes=16 << 10, capacity=64, per_drain=8, ring=True),
    "stats/**": Limits(max_bytes=16 << 10, capacity=64, per_drain=8, ring=True),
}


def size_filters() -> list[dict[str, Any]]:
    """The router's ``low_pass_filter`` section: every put on a topic of :data:`LIMITS` larger
    than that topic's ``max_bytes`` is dropped by the router as it comes in, so a flood of
    oversized messages on one key reaches no subscriber (it costs the router and the
    sender, not the roles). The receiving roles check the same limits again before they
    copy a payload (a peer could bypass a router). Zenoh compares the serialized payload
    plus attachment (none here) with ``size_limit``; the key expressions cover every run
    (``delayfleet/*/...``), so the router of a shared deployment filters them all."""
    by_size: dict[int, list[str]] = {}
    for topic, lim in LIMITS.items():
        by_size.setdefault(lim.max_bytes, []).append(f"{ROOT}/*/{topic}")
    return [
        {
            "id": f"size_{size}",
            "flows": ["ingress"],
            "messages": ["put"],
            "key_exprs": sorted(exprs),
            "size_limit": size,
        }
        for size, exprs in sorted(by_size.items())
    ]


def _count(counters: Counters, topic: str, exc: WireError) -> None:
    counters.drop(topic)
    if isinstance(exc, Implausible):
        counters.add("implausible")


class _ChannelSubscription(Generic[M]):
    """A FIFO (or keep-newest ring) drained by the role's loop; received = drained."""

    def __init__(
        self,
        sub: Any,
        decode: Callable[[str, bytes], M],
        topic: str,
        counters: Counters,
        limits: Limits,
        clock: Callable[[], int],
    ) -> None:
        self._sub = sub
        self._decode = decode
        self._topic = topic
        self._clock = clock
        self._counters = counters
        self._max_bytes = limits.max_bytes
        self._per_drain = limits.per_drain if limits.per_drain is not None else -1

    def drain(self) -> list[Received[M]]:
        out: list[Received[M]] = []
        now = self._clock()
        left = self._per_drain  # -1: no cap
        while left != 0 and (sample := self._sub.try_recv()) is not None:
            left -= 1
            payload = sample.payload
            if len(payload) > self._max_bytes:  # never copied, never decoded
                self._counters.drop(self._topic)
                self._counters.add("oversized")
                continue
            key = str(sample.key_expr)
            try:
                out.append(Received(key, self._decode(key, payload.to_bytes()), now))
            except WireError as exc:
                _count(self._counters, self._topic, exc)
        return out


class _StampedSubscription(Generic[M]):
    """A tiny callback stamps each sample on arrival and stores it; decoded at drain.
    Oversized payloads are dropped in the callback, before they are copied; the queue
    keeps at most ``capacity`` samples (the oldest go first)."""

    def __init__(
        self,
        decode: Callable[[str, bytes], M],
        topic: str,
        counters: Counters,
        limits: Limits,
        clock: Callable[[], int],
    ) -> None:
        self._decode = decode
        self._topic = topic
        self._clock = clock
        self._counters = counters
        self._max_bytes = limits.max_bytes
        self._capacity = limits.capacity
        self._lock = threading.Lock()
        self._raw: deque[tuple[str, bytes, int]] = deque(maxlen=self._capacity)
        self.sub: Any = None

    def on_sample(self, sample: Any) -> None:
        at = self._clock()
        payload = sample.payload
        if len(payload) > self._max_bytes:
            self._counters.drop(self._topic)
            self._counters.add("oversized")
            return
        item = (str(sample.key_expr), payload.to_bytes(), at)
        with self._lock:
            self._raw.append(item)

    def drain(self) -> list[Received[M]]:
        with self._lock:
            raw, self._raw = self._raw, deque(maxlen=self._capacity)
        out: list[Received[M]] = []
        for key, data, at in raw:
            try:
                out.append(Received(key, self._decode(key, data), at))
            except WireError as exc:
                _count(self._counters, self._topic, exc)
        return out


class ZenohBus:
    """The bus over one Zenoh session (a context manager: undeclares what it declared).

    Parameters
    ----------
    session: an open Zenoh session (the role's).
    counters: where dropped (invalid) messages are counted, per topic pattern.
    limits: per topic pattern, what a subscription may hold and hand out per drain
        (default :data:`LIMITS`; other topics get ``Limits()``).
    """

    def __init__(
        self,
        session: Any,
        counters: Counters,
        limits: dict[str, Limits] | None = None,
        *,
        clock: Callable[[], int] = time.time_ns,
    ) -> None:
        self.session = session
        self.clock = clock  # the arrival stamps' clock [ns] (the role's)
        self.counters = counters
        self.limits = LIMITS if limits is None else limits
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
        lim = self.limits.get(topic, Limits())
        if stamp_on_arrival:
            stamped: _StampedSubscription[M] = _StampedSubscription(
                decode, topic, self.counters, lim, self.clock
            )
            stamped.sub = self.session.declare_subscriber(key_expr, stamped.on_sample)
            self._entities.append(stamped.sub)
            return stamped
        handler: Any
        if newest:
            handler = zenoh.handlers.RingChannel(1)
        elif lim.ring:
            handler = zenoh.handlers.RingChannel(lim.capacity)
        else:
            handler = zenoh.handlers.FifoChannel(lim.capacity)
        sub = self.session.declare_subscriber(key_expr, handler)
        self._entities.append(sub)
        return _ChannelSubscription(sub, decode, topic, self.counters, lim, self.clock)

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
