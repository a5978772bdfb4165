"""The log contract (delayfleet.records): one definition per record type, from which the
schema, the encoder, the validation and the reader's decoding come; they must agree with
each other, with what the code writes, and with the README's table."""

from __future__ import annotations

import io
import json
import math
import re
from collections import defaultdict
from dataclasses import fields as dataclasses_fields
from pathlib import Path
from typing import Any

import jsonschema
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from mcap.reader import make_reader

from delayfleet import channels, records
from delayfleet.errors import WireError
from delayfleet.launch.sim import simulate
from delayfleet.records import (
    ClockOffset,
    ClocksRecord,
    CommandRecord,
    DeliveryRecord,
    DiagRecord,
    EdgeErrorsRecord,
    EventRecord,
    LinkEventsRecord,
    LinkInfo,
    LinkStat,
    LinkStatsRecord,
    Record,
    RunInfoRecord,
    StatsRecord,
    TruthRecord,
)
from delayfleet.world.recorder import Recorder
from tests.conftest import hexagon

README = Path(__file__).resolve().parents[1] / "README.md"

DIAG = DiagRecord(
    t=0.5,
    robot=1,
    tick=3,
    u_hat=(1.0, -2.0),
    u_t=(0.5, -1.0),
    sigma=0.25,
    u=(0.5, -1.0),
    damping=0.25,
    h=0.02,
    energy=0.1,
    constraint=-0.5,
    status="active",
    solver_status="closed_form",
    iterations=4,
    solve_time_us=3.5,
    neighbours=2,
    intervention=1.25,
    neighbour_age_ms={0: 12.5, 2: 3.0},
    neighbour_z={0: (0.5, -0.25), 2: (1.0, 2.0)},
    stale_neighbours=(3,),
    tick_late_ms=0.25,
    missed_ticks=1,
    odom_age_ms=1.5,
    prediction_ms=2.0,
)
LINK = LinkInfo(0, 1, 10.0, 12.5, "normal", 0.01, "fifo")
STAT = LinkStat(0, 1, 12.5, 10.0, 100, 99, 1, 12.0, 11.5, 20.0)
EXAMPLES: list[Record] = [
    RunInfoRecord(0.0, "sim", "0.1.0", 10**18, {"run": {"name": "x"}}, (LINK, LINK)),
    TruthRecord(
        1.5, ((0.0, 1.0), (2.0, 3.0)), ((0.1, 0.0), (0.0, -0.1)), (0.005, 0.005), (0.01, 0.0)
    ),
    DIAG,
    CommandRecord(0.5, 1, 3, (0.5, -1.0), 0.25, 1.25),
    DeliveryRecord(0.5, 1, (0, 2), (12.5, 3.0)),
    EventRecord(2.0, "fault", 3, "no command for 0.5 s"),
    EventRecord(0.0, "start", None, ""),
    LinkEventsRecord(
        0.1, 0, (0, 1), (1, 0), (5, 6), (100, 101), (200, None), (201, None), (False, True)
    ),
    LinkStatsRecord(60.0, (STAT,)),
    StatsRecord(1.0, "world", {"invalid": {"cmd/*": 2}, "steps": 10}),
    EdgeErrorsRecord(0.5, (0, 1), (1, 2), (0.01, -0.02)),
    ClocksRecord(0.002, (ClockOffset("world", -0.12, 0.9), ClockOffset("agent/3", 25.0, 1.1))),
]


@pytest.mark.parametrize("rec", EXAMPLES, ids=lambda r: type(r).__name__)
def test_round_trip(rec: Record) -> None:
    data = json.loads(channels.encode(rec.to_json()))
    assert type(rec).validate(data, 4) == rec
    assert type(rec).validate(data, 4, partial=True) == rec
    jsonschema.Draft202012Validator(type(rec).schema()).validate(data)


def test_every_record_type_has_a_channel_schema_derived_from_it() -> None:
    assert {type(r) for r in EXAMPLES} == set(records.CHANNEL_RECORDS.values())
    for name, cls in records.CHANNEL_RECORDS.items():
        schema = channels.SCHEMAS[name]
        assert schema == cls.schema() and schema["title"] == name
        jsonschema.Draft202012Validator.check_schema(schema)
        assert set(schema["properties"]) == {f.key for f in cls.fields()}
        for key, prop in schema["properties"].items():
            assert prop["description"], key
    assert (
        "[ms]"
        in channels.SCHEMAS["delayfleet.Diagnostics"]["properties"]["odom_age_ms"]["description"]
    )


def test_non_finite_values_are_null_where_they_can_happen_and_refused_elsewhere() -> None:
    bad = DiagRecord.validate({**DIAG.to_json(), "u_hat": [None, 1.0], "h": None})
    assert math.isnan(bad.u_hat[0]) and math.isnan(bad.h)
    nan = DiagRecord(
        **{**{f: getattr(DIAG, f) for f in DIAG.__dataclass_fields__}, "sigma": math.inf}
    )
    assert nan.to_json()["sigma"] is None
    broken = DiagRecord(
        **{**{f: getattr(DIAG, f) for f in DIAG.__dataclass_fields__}, "t": math.nan}
    )
    with pytest.raises(WireError, match=r"Diagnostics\.t: not finite"):
        broken.to_json()
    wrong = DiagRecord(**{**{f: getattr(DIAG, f) for f in DIAG.__dataclass_fields__}, "tick": "3"})
    with pytest.raises(WireError, match=r"tick: expected an integer"):
        wrong.to_json()


def test_validation_names_the_field_and_partial_reading_fills_what_is_absent() -> None:
    with pytest.raises(
        WireError, match=r"delayfleet\.LinkStats\.links: \[0\]\.delayfleet\.LinkStat\.sent"
    ):
        LinkStatsRecord.validate({"t": 1.0, "links": [{**STAT.to_json(), "sent": "many"}]})
    got = DiagRecord.validate({"t": 1.0, "robot": 0, "extra": 1}, partial=True)
    assert got.tick == -1 and math.isnan(got.h) and got.status == "" and got.tick_late_ms is None
    with pytest.raises(WireError, match="unknown field"):
        DiagRecord.validate({**DIAG.to_json(), "extra": 1})
    cols = records.columns(DiagRecord, [DIAG, got])
    assert cols["tick"].tolist() == [3, -1] and cols["u_hat"].shape == (2, 2)
    assert cols["missed_ticks"].tolist() == [1, -1] and math.isnan(cols["odom_age_ms"][1])


def _sim_log(*overrides: str) -> dict[str, list[dict[str, Any]]]:
    buf = io.BytesIO()
    with Recorder(buf) as rec:
        simulate(hexagon("run.duration_s=1.5", *overrides), rec, t0_ns=10**12)
    out: dict[str, list[dict[str, Any]]] = defaultdict(list)
    for schema, channel, message in make_reader(io.BytesIO(buf.getvalue())).iter_messages():
        assert schema is not None
        if channel.message_encoding != "json":  # the Foxglove scene (tests/test_scene.py)
            continue
        out[schema.name].append(json.loads(message.data))
    return out


def _json_shape(v: Any) -> Any:
    """The JSON types of a value, recursively (keys and types of a map, the set of its
    items' shapes and the length of a list): two values of one shape take the same paths
    through a JSON Schema validator."""
    if isinstance(v, dict):
        return tuple(sorted((k, _json_shape(x)) for k, x in v.items()))
    if isinstance(v, list):
        return ("list", len(v), frozenset(map(_json_shape, v)))
    return type(v).__name__


def test_every_field_the_code_writes_is_in_the_schema_and_every_field_is_written() -> None:
    by_schema = _sim_log("netem.default.loss=0.2")
    # the simulator runs the fleet's nodes: every channel of a fleet log but /stats and
    # /run/clocks (the launcher's measurement; tests/fleet/test_fleet_run.py reads it)
    assert set(by_schema) == set(channels.SCHEMAS) - {"delayfleet.Stats", "delayfleet.Clocks"}
    # the unicycles' fields (headings, their commands) are written by a unicycle run only
    for name, msgs in _sim_log("robot.model=unicycle").items():
        by_schema[name].extend(msgs)
    # a fleet's world says how the run was protected (tests/fleet/test_security.py reads it
    # in real runs' logs)
    from delayfleet.world.recorder import run_info

    by_schema["delayfleet.RunInfo"].append(run_info(hexagon(), "run", 1, "insecure"))
    for name, msgs in by_schema.items():
        cls = records.CHANNEL_RECORDS[name]
        validator = jsonschema.Draft202012Validator(cls.schema())
        written: set[str] = set()
        shapes: set[Any] = set()
        for m in msgs:
            shape = _json_shape(m)
            if shape not in shapes:  # the JSON Schema: once per shape (most of the test's time)
                validator.validate(m)  # additionalProperties: false
                shapes.add(shape)
            cls.validate(m, 6)  # strict, every value: required fields, ranges, nothing else
            written |= set(m)
        assert written == {f.key for f in cls.fields()}, name
    diag = by_schema["delayfleet.Diagnostics"][0]
    assert diag["tick_late_ms"] == diag["odom_age_ms"] == diag["missed_ticks"] == 0  # virtual clock
    # /stats comes from the fleet's counters (WorldNode.stats_record)
    stats = StatsRecord(1.0, "world", {"invalid": {}, "ticks": 3}).to_json()
    assert set(stats) == {f.key for f in StatsRecord.fields()}


def test_a_numerical_failure_is_recorded_with_nulls() -> None:
    # an implausible neighbour makes the nominal law overflow: the agent sends zero input
    # and records numerical_failure; the non-finite fields are null, the record is valid
    import numpy as np

    from delayfleet.agent.core import AgentCore, Odometry
    from delayfleet.wire import DiagMsg, StateMsg

    sc = hexagon("control.passivity=none")
    core = AgentCore(sc, 0, 0)
    core.on_odometry(Odometry(0, np.zeros(2), np.zeros(2)))
    j = next(iter(core.known))
    core.on_neighbour(StateMsg(j, 0, 0, (1e200, 1e200), (0.0, 0.0)), 0)
    out = core.decide(core.next_due_ns)
    assert out is not None and out.diag.record.status == "numerical_failure"
    fields = out.diag.fields
    assert fields["u"] == [0.0, 0.0] and None in fields["u_hat"]
    jsonschema.Draft202012Validator(DiagRecord.schema()).validate(fields)
    back = DiagMsg.decode(out.diag.encode(), sc.robots).record
    assert back.status == "numerical_failure" and math.isnan(back.u_hat[0])


def _readme_log_table() -> dict[str, str]:
    text = README.read_text(encoding="utf-8")
    section = text.split("## Log format (MCAP)", 1)[1].split("\n## ", 1)[0]
    rows: dict[str, str] = {}
    for line in section.splitlines():
        cells = [c.strip() for c in line.split(" | ")]
        if line.startswith("| `/") and len(cells) >= 3:
            rows[cells[1]] = line
    return rows


def test_the_readme_log_table_lists_every_field_of_every_record_type() -> None:
    rows = _readme_log_table()
    nested: dict[str, list[type[Record]]] = {"RunInfo": [LinkInfo], "LinkStats": [LinkStat]}
    for name, cls in records.CHANNEL_RECORDS.items():
        short = name.removeprefix("delayfleet.")
        assert short in rows, f"README log table has no row for {short}"
        listed = set(re.findall(r"`([a-z_0-9]+)`", rows[short]))
        for sub in [cls, *nested.get(short, [])]:
            for f in sub.fields():
                if f.key == "t":
                    continue  # said once above the table: every message carries t
                assert f.key in listed, f"README: {short} does not list `{f.key}`"
                if f.unit:
                    assert f.unit in rows[short], f"README: {short} does not give the unit {f.unit}"


# ----------------------------------------------------------------------------- columns

_ODD = [
    None, True, False, "x", "", 0, -1, 7, 2**63 - 1, 2**63, 2**64, 1e308, math.nan, math.inf,
    0.5, [], [1.0], [1.0, 2.0], [1.0, None], [1.0, 2.0, 3.0], [True, 1.0], {}, {"1": 2.0},
    {"01": 2.0}, {"7": 1.0}, {"1": [0.0, 1.0]}, {"1": [0.0, "y"]}, [0, 2], [0, 9], "a" * 300,
]  # fmt: skip
_SCALARS = [None, 0.5, -3.0, 2, 1e-300, math.nan]


@given(
    st.lists(
        st.tuples(
            st.sampled_from([f.key for f in DiagRecord.fields()]),
            st.sampled_from(_ODD),
            st.booleans(),
        ),
        max_size=4,
    ),
    st.integers(1, 6),
)
def test_columns_of_a_batch_are_what_validating_each_record_gives(
    changes: list[tuple[str, Any, bool]], k: int
) -> None:
    """decode_columns gives the columns of the validated records or gives up (None): never
    a column of a record that does not validate, never other values."""
    base = DIAG.to_json()
    batch = [dict(base, t=0.1 * i) for i in range(k)]
    for j, (key, value, all_records) in enumerate(changes):
        for m in batch if all_records else batch[j % k : j % k + 1]:
            if value is None and key in ("tick_late_ms", "prediction_ms") and j % 2:
                m.pop(key, None)  # absent, not null
            else:
                m[key] = value
    names = [f.name for f in dataclasses_fields(DiagRecord)]
    got = DiagRecord.decode_columns(batch, 4, names)
    try:
        recs = [DiagRecord.validate(m, 4, partial=True) for m in batch]
    except WireError:
        assert got is None
        return
    if got is None:
        return  # given up: the reader validates record by record
    want = DiagRecord.record_columns(recs, names)
    for name in names:
        for part in ("values", "lengths", "keys"):
            a, b = getattr(got[name], part), getattr(want[name], part)
            assert (a is None) == (b is None), (name, part)
            if a is not None:
                np.testing.assert_array_equal(a, b, err_msg=f"{name}.{part}")


@given(st.lists(st.sampled_from(_SCALARS), min_size=1, max_size=6))
def test_a_nullable_number_column_is_the_records_numbers(values: list[Any]) -> None:
    batch = [dict(DIAG.to_json(), sigma=v) for v in values]
    got = DiagRecord.decode_columns(batch, None, ["sigma"])
    assert got is not None
    want = [math.nan if v is None else float(v) for v in values]
    np.testing.assert_array_equal(got["sigma"].values, want)


def test_a_batch_of_valid_records_takes_the_columns() -> None:
    batch = [dict(DIAG.to_json(), t=0.1 * i, tick=i) for i in range(50)]
    got = DiagRecord.decode_columns(batch, 4, ["tick", "neighbour_z", "status"])
    assert got is not None and got["tick"].values.tolist() == list(range(50))
    z = got["neighbour_z"]
    assert z.lengths is not None and z.lengths.tolist() == [2] * 50
    assert z.keys is not None and z.keys[:2].tolist() == [0, 2]
    assert z.values[:2].tolist() == [[0.5, -0.25], [1.0, 2.0]]
    assert DiagRecord.decode_columns(batch, 3, ["tick"]) is None  # stale robot 3 of 3


# Kind.encode has hot paths for what the agents and the world build (int robot ids, Python
# floats, tuples): their results must be the general path's, and anything else (numpy
# scalars, non-finite values, a bad key) must still go the general way, to the same values
# or the same error.
def test_the_hot_paths_of_the_map_and_list_encoders_give_the_general_results() -> None:
    ListOf, Integer = records.ListOf, records.Integer
    ages, points, pairs = records.AgeMap(), records.PointMap(), ListOf(records.Vec2(nullable=True))
    assert ages.encode({1: 2.5, 0: 0.0}) == {"1": 2.5, "0": 0.0}
    assert ages.encode({1: np.float64(2.5), 2: 3}) == {"1": 2.5, "2": 3.0}  # not the hot path
    assert ages.encode({}) == {}
    bad: Any
    for bad, what in (({1: math.nan}, "not finite"), ({-1: 1.0}, "robot id"), ([1.0], "a map")):
        with pytest.raises(WireError, match=what):
            ages.encode(bad)
    assert points.encode({3: (1.0, -2.0)}) == {"3": [1.0, -2.0]}
    assert points.encode({3: [np.float64(1.0), 2]}) == {"3": [1.0, 2.0]}  # not the hot path
    for bad, what in (
        ({3: (1.0, math.inf)}, "not finite"),
        ({3: (1.0,)}, "2 numbers"),
        ({True: (1.0, 2.0)}, "robot id"),
    ):
        with pytest.raises(WireError, match=what):
            points.encode(bad)
    assert pairs.encode(((1.0, 2.0), (math.nan, 3.0), [np.float64(4.0), 5])) == [
        [1.0, 2.0],
        [None, 3.0],
        [4.0, 5.0],
    ]
    with pytest.raises(WireError, match="3 entries exceed 2"):
        pairs.encode(((1.0, 2.0, 3.0),))
    assert ListOf(Integer()).encode(()) == [] and ListOf(Integer()).encode([]) == []
    with pytest.raises(WireError, match="a list"):
        ListOf(Integer()).encode("")
    for array in (np.zeros(0), np.zeros(2)):  # the general path's error, not numpy's
        with pytest.raises(WireError, match="expected a list, got ndarray"):
            ListOf(Integer()).encode(array)
