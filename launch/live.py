"""The live view: a Foxglove WebSocket server on loopback serving a run's channels as they
are recorded (``delayfleet sim --live``, ``delayfleet run --live``).

The server is foxglove-sdk's (``foxglove.start_server``: the foxglove.websocket.v1
protocol, its I/O on the SDK's own Rust threads), with a :class:`foxglove.Context` of its
own, so its channels are exactly those this module creates: every channel of the log,
with the log's schemas (the delayfleet JSON records with their JSON schemas, the scene
channels as ``foxglove.SceneUpdate`` protobuf) and the log's times. A message is sent to
the clients that subscribed to its channel; with no client a message costs one call.

- In the simulator, :class:`LiveTee` is the world node's sink: it writes each record to
  the recorder and to the server, and :class:`Pacer` holds simulated time to
  ``--speed`` times the wall clock (1 = real time).
- In the fleet the server lives in the launcher, off the physics path: the world only
  puts the records it writes, in batches at the scene rate, on the ``live`` key
  (:mod:`delayfleet.world.live`); the launcher's subscriber hands them to the server
  (:func:`serve_batch`). A slow or stuck client therefore never touches the world's
  loop: the SDK drops the oldest messages of a client whose queue is full.
"""

from __future__ import annotations

import json
import math
import re
import shlex
import time
from collections.abc import Callable
from types import TracebackType
from typing import TYPE_CHECKING, Any

from foxglove import Channel, Context, Schema, start_server

from delayfleet import channels
from delayfleet.channels import SCHEMAS, encode, schema_for_topic
from delayfleet.errors import DelayfleetError, WireError
from delayfleet.scenario import Scenario
from delayfleet.wire import LiveBatchMsg
from delayfleet.world.recorder import ForeignSchema, Recorder

if TYPE_CHECKING:
    from delayfleet.launch.sim import SimResult

__all__ = [
    "DEFAULT_PORT",
    "FleetLive",
    "LiveServer",
    "LiveTee",
    "Pacer",
    "live_banner",
    "serve_batch",
    "simulate_live",
]

DEFAULT_PORT = 8765  # Foxglove's default for a WebSocket connection


class LiveServer:
    """A Foxglove WebSocket server on ``host:port`` (0: a free port) with the run's channels.

    Use as a context manager; :attr:`port` is the port it listens on.
    """

    def __init__(self, port: int = DEFAULT_PORT, host: str = "127.0.0.1", name: str = "delayfleet"):
        self.context = Context()
        try:
            self.server = start_server(name=name, host=host, port=port, context=self.context)
        except RuntimeError as exc:  # FoxgloveError: e.g. the port is in use
            raise DelayfleetError(
                f"--live-port {port}: cannot serve on {host}:{port}: {exc}"
            ) from None
        self.port = self.server.port
        self.host = host
        self._channels: dict[str, Channel] = {}
        self.messages = 0

    def advertise(self, scenario: Scenario) -> None:
        """Create the channels a run of ``scenario`` will have, so that a client sees (and
        can subscribe to) every topic before the first message."""
        from delayfleet.world.scene import EDGES, ROBOTS, TARGET, ghost_topic, scene_schema

        n = scenario.robots
        for topic in [ROBOTS, EDGES, TARGET, *(ghost_topic(i) for i in range(n))]:
            self._foreign(topic, scene_schema())
        fixed = [channels.TRUTH, channels.EVENTS, channels.EDGE_ERRORS]
        per_robot = [
            t.format(i=i)
            for i in range(n)
            for t in (channels.DIAG, channels.CMD, channels.DELIVERY)
        ]
        for topic in fixed + per_robot:
            self._json(topic)

    def _json(self, topic: str) -> Channel:
        ch = self._channels.get(topic)
        if ch is None:
            name = schema_for_topic(topic)
            schema = Schema(
                name=name, encoding="jsonschema", data=json.dumps(SCHEMAS[name]).encode()
            )
            ch = self._channel(topic, schema, "json")
        return ch

    def _foreign(self, topic: str, schema: ForeignSchema) -> Channel:
        ch = self._channels.get(topic)
        if ch is None:
            s = Schema(name=schema.name, encoding=schema.encoding, data=schema.data)
            ch = self._channel(topic, s, schema.encoding)
        return ch

    def _channel(self, topic: str, schema: Schema, encoding: str) -> Channel:
        ch = self._channels.get(topic)
        if ch is None:
            ch = Channel(topic, schema=schema, message_encoding=encoding, context=self.context)
            self._channels[topic] = ch
        return ch

    def log_json(self, topic: str, data: bytes, log_time_ns: int) -> None:
        """A delayfleet record (JSON bytes) on its channel, with its JSON schema."""
        ch = self._channels.get(topic)
        if ch is None:
            name = schema_for_topic(topic)
            schema = Schema(
                name=name, encoding="jsonschema", data=json.dumps(SCHEMAS[name]).encode()
            )
            ch = self._channel(topic, schema, "json")
        ch.log(data, log_time=log_time_ns)
        self.messages += 1

    def log_encoded(self, topic: str, schema: ForeignSchema, data: bytes, log_time_ns: int) -> None:
        """An encoded message of a foreign schema (the scene: protobuf)."""
        self._foreign(topic, schema).log(data, log_time=log_time_ns)
        self.messages += 1

    def close(self) -> None:
        for ch in self._channels.values():
            ch.close()
        self.server.stop()

    def __enter__(self) -> LiveServer:
        return self

    def __exit__(
        self, et: type[BaseException] | None, ev: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()


class LiveTee:
    """The simulator's sink with ``--live``: every record to the recorder and the server."""

    def __init__(self, recorder: Recorder, server: LiveServer) -> None:
        self.recorder = recorder
        self.server = server

    def write(
        self, topic: str, msg: dict[str, Any], log_time_ns: int, publish_time_ns: int | None = None
    ) -> None:
        self.recorder.write(topic, msg, log_time_ns, publish_time_ns)
        self.server.log_json(topic, encode(msg), log_time_ns)

    def write_encoded(
        self, topic: str, schema: ForeignSchema, data: bytes, log_time_ns: int
    ) -> None:
        self.recorder.write_encoded(topic, schema, data, log_time_ns)
        self.server.log_encoded(topic, schema, data, log_time_ns)


class Pacer:
    """Holds simulated time to ``speed`` x the wall clock: :meth:`__call__` (simulated
    seconds since t0) sleeps while the simulation is ahead by more than ``slack_s``."""

    def __init__(self, speed: float, slack_s: float = 0.005) -> None:
        if not (speed > 0 and math.isfinite(speed)):
            raise DelayfleetError(f"--speed must be a finite number > 0, got {speed}")
        self.speed = speed
        self.slack_s = slack_s
        self.wall0 = time.perf_counter()

    def __call__(self, sim_s: float) -> None:
        ahead = sim_s / self.speed - (time.perf_counter() - self.wall0)
        if ahead > self.slack_s:
            time.sleep(ahead)


def simulate_live(
    scenario: Scenario,
    recorder: Recorder,
    *,
    port: int = DEFAULT_PORT,
    speed: float = 1.0,
    progress: Callable[[float], None] | None = None,
    announce: Callable[[str], None] | None = None,
    on_server: Callable[[LiveServer], None] | None = None,
) -> SimResult:
    """:func:`~delayfleet.launch.sim.simulate` with the live view: the log as usual, every
    record also served on ``ws://127.0.0.1:port``, simulated time paced at ``speed`` x real
    time. ``on_server`` is called once the server listens (tests connect there)."""
    from delayfleet.launch.sim import simulate

    pacer = Pacer(speed)
    with LiveServer(port) as server:
        server.advertise(scenario)
        if announce is not None:
            announce(live_banner(server, scenario))
        if on_server is not None:
            on_server(server)
        pacer.wall0 = time.perf_counter()
        return simulate(scenario, recorder, progress, sink=LiveTee(recorder, server), pace=pacer)


def live_banner(server: LiveServer, scenario: Scenario) -> str:
    """How to watch: the address to open in Foxglove, and how to get the layout of this
    scenario's robots and edges (the shipped one is the hexagon's)."""
    return (
        f"live view: ws://{server.host}:{server.port} (Foxglove: Open connection -> "
        f"Foxglove WebSocket; the layout: {layout_command(scenario)})"
    )


def layout_command(scenario: Scenario) -> str:
    """The command that gives the Foxglove layout of ``scenario``: the shipped file's path
    when that is its layout, else one that writes its own (a layout made for other robots
    and edges plots ones that do not exist)."""
    from delayfleet.launch.layout import layout_text, shipped_layout

    if layout_text(scenario) == shipped_layout().read_text(encoding="utf-8"):
        return "`delayfleet layout`"
    src = scenario.source
    while src.endswith(" --set"):  # what api.override adds: the file it came from
        src = src[: -len(" --set")]
    bundled = re.fullmatch(r"<bundled (\w+)>", src)
    arg = bundled.group(1) if bundled else shlex.quote(src)
    name = shlex.quote(f"{scenario.run.name}-layout.json")
    return f"`delayfleet layout {arg} --out {name}` (with the run's --set options, if any)"


def serve_batch(server: LiveServer, batch: LiveBatchMsg) -> int:
    """Log a batch of the world's records on the server; returns how many were served
    (a record on a topic with no delayfleet or scene schema is skipped)."""
    from delayfleet.world.scene import scene_schema

    served = 0
    for topic, kind, at, data in batch.records:
        try:
            if kind == "json":
                server.log_json(topic, data, at)
            elif topic.startswith("/scene/"):
                server.log_encoded(topic, scene_schema(), data, at)
            else:
                continue
        except KeyError:  # not a topic of the log (schema_for_topic): nothing to serve
            continue
        served += 1
    return served


class FleetLive:
    """The fleet's live view, in the launcher: the server, and a subscriber on the router
    session that serves every batch the world puts on the ``live`` key.

    The subscriber's callback runs on a Zenoh thread of the launcher (decode, then one
    SDK call per record); the world only ever pays its put."""

    def __init__(self, scenario: Scenario, port: int, session: Any, key: str) -> None:
        self.server = LiveServer(port)
        self.server.advertise(scenario)
        self.robots = scenario.robots
        self.batches = 0
        self.dropped = 0
        self._sub = session.declare_subscriber(key, self._on_sample)

    def _on_sample(self, sample: Any) -> None:
        try:
            batch = LiveBatchMsg.decode(sample.payload.to_bytes(), self.robots)
        except WireError:
            self.dropped += 1
            return
        serve_batch(self.server, batch)
        self.batches += 1

    def close(self) -> None:
        self._sub.undeclare()
        self.server.close()
