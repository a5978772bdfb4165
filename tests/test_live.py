"""The live view as Foxglove uses it: a WebSocket client speaking the Foxglove WebSocket
protocol (foxglove-sdk 0.30's server negotiates its current name, foxglove.sdk.v1, and
refuses foxglove.websocket.v1 alone: a client offers both, as the Foxglove app does) connects to ``simulate_live``'s server during a short simulation, subscribes to a scene
channel and a JSON channel, decodes what it receives, and the run ends cleanly."""

from __future__ import annotations

import base64
import io
import json
import pathlib
import struct
import threading
from collections.abc import Callable
from typing import Any, cast

import pytest
from mcap.records import Schema as McapSchema
from mcap_protobuf.decoder import DecoderFactory
from websockets.sync.client import connect

from delayfleet.analysis.reader import read_stream
from delayfleet.errors import DelayfleetError, WireError
from delayfleet.keys import Keys
from delayfleet.launch.live import LiveServer, Pacer, simulate_live
from delayfleet.transport import MemoryBus, VirtualClock
from delayfleet.wire import LiveBatchMsg, pack
from delayfleet.world.live import LiveBatcher
from delayfleet.world.recorder import Recorder
from delayfleet.world.scene import scene_schema
from tests.conftest import hexagon, read_log

SUBPROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"]
MESSAGE_DATA = 0x01  # binary opcode of a message on a subscription


def _client(
    port: int, topics: list[str], subscribed: threading.Event, got: dict[str, list[Any]]
) -> None:
    """Connect, subscribe to ``topics`` once advertised, collect messages until the
    server closes the connection (the end of the run)."""
    # close_timeout: the server may drop the connection without the closing handshake;
    # the client then waits that long for it (websockets' default: 10 s)
    with connect(
        f"ws://127.0.0.1:{port}",
        subprotocols=SUBPROTOCOLS,  # type: ignore[arg-type]
        open_timeout=30,
        close_timeout=1,
    ) as ws:
        assert ws.subprotocol in SUBPROTOCOLS
        subs: dict[int, tuple[str, Any]] = {}
        try:
            for frame in ws:
                if isinstance(frame, str):
                    msg = json.loads(frame)
                    if msg["op"] != "advertise":
                        continue
                    wanted = [c for c in msg["channels"] if c["topic"] in topics]
                    for c in wanted:
                        sid = len(subs) + 1
                        subs[sid] = (c["topic"], c)
                    ws.send(
                        json.dumps(
                            {
                                "op": "subscribe",
                                "subscriptions": [
                                    {"id": sid, "channelId": c["id"]}
                                    for sid, (_t, c) in subs.items()
                                ],
                            }
                        )
                    )
                    if len(subs) == len(topics):
                        subscribed.set()
                elif frame[0] == MESSAGE_DATA:
                    sid, log_time = struct.unpack_from("<IQ", frame, 1)
                    topic, _c = subs[sid]
                    got.setdefault(topic, []).append((log_time, frame[13:], subs[sid][1]))
        except Exception:  # the server going away ends the iteration or raises: both fine
            pass


def scene_decoder(channel: dict[str, Any]) -> Callable[[bytes], Any]:
    """The protobuf decoder of an advertised scene channel, from the schema it carries."""
    assert channel["encoding"] == "protobuf" and channel["schemaName"] == "foxglove.SceneUpdate"
    schema = McapSchema(
        id=1,
        name=channel["schemaName"],
        encoding="protobuf",
        data=base64.b64decode(channel["schema"]),
    )
    decode = DecoderFactory().decoder_for("protobuf", schema)
    assert decode is not None
    return decode


def test_a_client_watches_a_short_sim_live() -> None:
    sc = hexagon("run.duration_s=2")
    topics = ["/scene/robots", "/world/truth"]
    got: dict[str, list[Any]] = {}
    subscribed = threading.Event()
    threads: list[threading.Thread] = []

    def on_server(server: LiveServer) -> None:
        t = threading.Thread(target=_client, args=(server.port, topics, subscribed, got))
        t.start()
        threads.append(t)
        # the simulation starts once the client has subscribed (no race with the run)
        assert subscribed.wait(30.0), "the client did not subscribe"

    buf = io.BytesIO()
    with Recorder(buf) as rec:
        result = simulate_live(sc, rec, port=0, speed=8.0, on_server=on_server)
    for t in threads:
        t.join(30.0)
        assert not t.is_alive(), "the client did not see the server close"
    assert result.end_s == pytest.approx(2.0) and result.diverged is None
    # the scene: protobuf foxglove.SceneUpdate, decoded with the advertised schema
    scene = got["/scene/robots"]
    assert (
        len(scene) >= 10
    )  # 51 frames were sent at 25 Hz; the first ones may precede the subscription
    decode = scene_decoder(scene[0][2])
    times = [t for t, _d, _c in scene]
    assert times == sorted(times)
    for log_time, data, _c in scene:
        upd = decode(data)
        assert [e.id for e in upd.entities] == [f"robot/{i}" for i in range(6)]
        ts = upd.entities[0].timestamp
        assert ts.seconds * 10**9 + ts.nanos == log_time  # the run's time
    # a JSON channel carries the very records of the log
    truth = [json.loads(d) for _t, d, _c in got["/world/truth"]]
    assert len(truth) >= 40 and all(len(m["z"]) == 6 for m in truth)
    log = read_stream(io.BytesIO(buf.getvalue()))
    assert log.truth.t[-1] == pytest.approx(2.0)
    logged = {round(float(t), 9) for t in log.truth.t}
    assert {round(m["t"], 9) for m in truth} <= logged


def test_the_pacer_holds_the_speed_and_refuses_nonsense() -> None:
    p = Pacer(1000.0)  # 1 simulated second = 1 ms
    p(0.05)  # 50 ms simulated: 50 us of wall clock at most to wait
    with pytest.raises(DelayfleetError, match="--speed"):
        Pacer(0.0)


def test_live_batches_round_trip_and_bad_ones_are_refused() -> None:
    m = LiveBatchMsg(
        (("/scene/robots", "protobuf", 5, b"\x01\x02"), ("/world/truth", "json", 6, b"{}"))
    )
    assert LiveBatchMsg.decode(m.encode(), 6) == m
    for bad in (
        [["/x", "xml", 1, b""]],
        [["no-slash", "json", 1, b""]],
        [["/x", "json", -1, b""]],
        [["/x", "json", 1, "text"]],
        [["/x", "json", 1]],
    ):
        with pytest.raises(WireError):
            LiveBatchMsg.decode(pack({"r": bad}), 6)


def test_the_world_batches_what_it_records_and_flushes_on_demand() -> None:
    bus = MemoryBus(VirtualClock(0))
    keys = Keys("t")
    # the memory bus passes the message objects themselves
    sub = bus.subscribe(keys.live, lambda _k, m: cast(LiveBatchMsg, m), topic="live")
    buf = io.BytesIO()
    with Recorder(buf) as rec:
        batcher = LiveBatcher(rec, bus.publisher(keys.live))
        batcher.write("/events", {"t": 0.0, "kind": "start", "robot": None, "detail": ""}, 7)
        batcher.write_encoded("/scene/robots", scene_schema(), b"\x0a\x00", 8)
        assert sub.drain() == []  # nothing leaves before the flush
        batcher.flush()
        batcher.flush()  # nothing new: nothing sent
    (r,) = sub.drain()
    assert [(t, k, at) for t, k, at, _d in r.msg.records] == [
        ("/events", "json", 7),
        ("/scene/robots", "protobuf", 8),
    ]
    assert json.loads(r.msg.records[0][3])["kind"] == "start"
    # the log got the same records
    got = read_log(buf.getvalue())
    assert got.events[0]["kind"] == "start"


def test_a_port_in_use_is_a_clear_error() -> None:
    with LiveServer(0) as first, pytest.raises(DelayfleetError, match="--live-port"):
        LiveServer(first.port)


def test_speed_without_live_is_refused() -> None:
    from typer.testing import CliRunner

    from delayfleet.launch.cli import app

    res = CliRunner().invoke(app, ["sim", "--speed", "2", "--set", "run.duration_s=0.1"])
    assert res.exit_code == 2 and "need --live" in res.output


def test_the_banner_names_the_layout_of_the_scenario_it_serves(
    tmp_path: pathlib.Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The shipped layout is the hexagon's: for other robots and edges the banner gives the
    command that writes theirs (a trial's 4 robots got `delayfleet layout`, whose plots
    name robots and edges that do not exist), and that command writes the right one."""
    import shlex

    from typer.testing import CliRunner

    from delayfleet import api
    from delayfleet.launch.cli import app
    from delayfleet.launch.layout import layout_text
    from delayfleet.launch.live import layout_command
    from delayfleet.scenario import bundled_scenario, load_scenario

    assert layout_command(hexagon("control.rate_hz=20")) == "`delayfleet layout`"
    cmd = layout_command(load_scenario("paper"))
    assert cmd.startswith("`delayfleet layout paper --out paper-layout.json`"), cmd
    overridden = api.override(
        api.override(load_scenario("paper"), "formation.gain=2"), "run.seed=3"
    )
    assert layout_command(overridden) == cmd  # its source: "<bundled paper> --set --set"
    own = tmp_path / "my scenario.toml"  # a path a shell must quote
    own.write_text(bundled_scenario("paper"), encoding="utf-8")
    cmd = layout_command(load_scenario(own))
    args = shlex.split(cmd.split("`")[1])
    assert args == ["delayfleet", "layout", str(own), "--out", "paper-layout.json"]
    monkeypatch.chdir(tmp_path)
    res = CliRunner().invoke(app, args[1:])
    assert res.exit_code == 0, res.output
    written = (tmp_path / "paper-layout.json").read_text(encoding="utf-8")
    assert written == layout_text(load_scenario(own)) != layout_text(hexagon())
