"""The Foxglove layout shipped with the package names only channels and fields that a log
has, and is the layout of the bundled hexagon."""

from __future__ import annotations

import io
import json
import re
from pathlib import Path
from typing import Any

from mcap.reader import make_reader
from typer.testing import CliRunner

from delayfleet.launch.cli import app
from delayfleet.launch.layout import layout, layout_text, shipped_layout
from delayfleet.scenario import parse_scenario
from tests.conftest import hexagon, run_recorded, triangle_data

PATH = re.compile(r"^(/[^.]+)\.([a-z_]+)(?:\[(\d+)\])?$")


def test_the_shipped_layout_is_the_hexagons() -> None:
    f = shipped_layout()
    assert f.is_file()  # installed as package data
    assert f.read_text(encoding="utf-8") == layout_text(hexagon())


def test_every_topic_and_field_of_the_layout_is_in_a_log() -> None:
    _, data = run_recorded(hexagon("run.duration_s=1"))
    summary = make_reader(io.BytesIO(data)).get_summary()
    assert summary is not None
    schemas = {c.topic: summary.schemas[c.schema_id] for c in summary.channels.values()}
    lay = json.loads(shipped_layout().read_text(encoding="utf-8"))
    three_d = lay["configById"]["3D!delayfleet"]
    for topic in three_d["topics"]:
        assert schemas[topic].name == "foxglove.SceneUpdate", topic
    plots = [v for k, v in lay["configById"].items() if k.startswith("Plot!")]
    assert len(plots) == 4
    first: dict[str, Any] = {}
    reader = make_reader(io.BytesIO(data))
    for _s, channel, message in reader.iter_messages():
        if channel.message_encoding == "json":
            first.setdefault(channel.topic, json.loads(message.data))
    for plot in plots:
        assert plot["paths"]
        for p in plot["paths"]:
            m = PATH.match(p["value"])
            assert m, p["value"]
            topic, name, index = m.groups()
            props = json.loads(schemas[topic].data)["properties"]
            assert name in props, p["value"]
            value = first[topic][name]
            if index is not None:
                assert int(index) < len(value), p["value"]
            else:
                assert isinstance(value, float), p["value"]
    # the panels are all placed
    tree = json.dumps(lay["layout"])
    for key in lay["configById"]:
        assert f'"{key}"' in tree


def test_a_layout_per_scenario(tmp_path: Path) -> None:
    tri = parse_scenario(triangle_data())
    lay = layout(tri)
    assert len(lay["configById"]["Plot!budget"]["paths"]) == 3
    assert "/scene/ghosts/2" in lay["configById"]["3D!delayfleet"]["topics"]
    out = tmp_path / "hex.json"
    res = CliRunner().invoke(app, ["layout", "hexagon", "--out", str(out)])
    assert res.exit_code == 0, res.output
    assert out.read_text(encoding="utf-8") == layout_text(hexagon())
    res = CliRunner().invoke(app, ["layout"])
    assert res.exit_code == 0 and res.stdout.strip() == str(shipped_layout())
