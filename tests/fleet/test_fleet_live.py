"""``delayfleet run --live``: a Foxglove WebSocket client watches a real fleet through the
launcher's live server (fed by the world's batches over Zenoh), and the run ends cleanly."""

from __future__ import annotations

import json
import threading
from pathlib import Path
from typing import Any

from delayfleet.analysis.reader import read_log
from tests.test_live import _client, scene_decoder

from .conftest import Fleet, short


def test_a_client_watches_a_fleet_live(tmp_path: Path, no_orphans: list[str]) -> None:
    topics = ["/scene/robots", "/robot/0/diag"]
    got: dict[str, list[Any]] = {}
    subscribed = threading.Event()
    threads: list[threading.Thread] = []

    def on_live(server: Any) -> None:
        t = threading.Thread(target=_client, args=(server.port, topics, subscribed, got))
        t.start()
        threads.append(t)

    out = tmp_path / "live.mcap"
    fleet = Fleet(short("hexagon", "run.duration_s=4"), out, live_port=0, on_live=on_live)
    no_orphans.append(fleet.run_id)
    fleet.start()
    # the channels are advertised before the children start: subscribed before t0
    assert subscribed.wait(60.0)
    result = fleet.join(180.0)
    assert result.outcome == "complete", result.stop_reason
    for t in threads:
        t.join(30.0)
        assert not t.is_alive(), "the client did not see the server close"
    log = read_log(out)
    scene = got["/scene/robots"]
    # 25 Hz over 4 s = 100 frames; a loaded machine may drop a few batches (DROP), not most
    assert len(scene) >= 50, len(scene)
    decode = scene_decoder(scene[0][2])
    truth_ns = set((log.truth.t * 1e9).round().astype(int) + int(log.info["t0_ns"]))
    on_truth = 0
    for log_time, data, _c in scene:
        upd = decode(data)
        assert [e.id for e in upd.entities] == [f"robot/{i}" for i in range(6)]
        on_truth += log_time in truth_ns
    assert on_truth >= 0.9 * len(scene)  # the very frames of the log (float rounding aside)
    diag = [json.loads(d) for _t, d, _c in got["/robot/0/diag"]]
    assert len(diag) >= 100 and all(m["robot"] == 0 for m in diag)
    assert all("neighbour_z" in m for m in diag[-10:])
    world = log.stats["world"]
    assert world["scene_frames"] >= 95 and world["scene_us"] > 0
