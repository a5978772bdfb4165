"""Wire messages and key expressions: symmetric encode/decode, strict rejection."""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import msgpack
import pytest

from delayfleet.errors import WireError
from delayfleet.keys import Keys
from delayfleet.records import DiagRecord
from delayfleet.wire import (
    MAX_INBOX,
    MAX_MESSAGE_BYTES,
    WIRE_VERSION,
    CmdMsg,
    Counters,
    DiagMsg,
    InboxMsg,
    LinkEventsMsg,
    OdomMsg,
    ProgressMsg,
    StartMsg,
    StateMsg,
    StatsMsg,
    StopMsg,
)

N = 4
DIAG = DiagRecord(
    t=0.5,
    robot=1,
    tick=3,
    u_hat=(1.0, -2.0),
    u_t=(0.5, -1.0),
    sigma=0.0,
    u=(0.0, 1.0),
    damping=0.0,
    h=0.02,
    energy=0.1,
    constraint=-0.5,
    status="active",
    solver_status="closed_form",
    iterations=0,
    solve_time_us=3.5,
    neighbours=2,
    neighbour_age_ms={0: 12.5, 2: 3.0},
    stale_neighbours=(3,),
    tick_late_ms=0.25,
    missed_ticks=1,
    odom_age_ms=1.5,
    prediction_ms=0.0,
)
EXAMPLES: list[Any] = [
    StateMsg(2, 7, 1_700_000_000_000_000_000, (0.5, -1.25), (0.01, 0.0)),
    OdomMsg(123, 9, tuple(float(k) for k in range(2 * N)), tuple(0.1 * k for k in range(2 * N))),
    OdomMsg(123, 4, (0.5, -1.0), (0.25, 0.0), None, 2),  # one robot's, per tick
    InboxMsg(
        1,
        (
            (StateMsg(0, 7, 1_000, (0.5, -1.25), (0.01, 0.0)), 1_500),
            (StateMsg(2, 3, 900, (0.0, 1.0), (0.0, -0.5)), 2_000),
        ),
    ),
    InboxMsg(0, ()),
    CmdMsg(3, 11, 456, (1.5, -2.0), 0.25),
    DiagMsg(1, 789, DIAG, ((0, 12.5), (2, 3.0))),
    LinkEventsMsg(0, ((0, 1, 5, 100, 200, 201), (1, 0, 6, 100, None, None))),
    StatsMsg("agent/1", {"link/*/*": 3}, {"ticks": 100}),
    StartMsg(10, 20),
    StopMsg("because"),
    ProgressMsg(1.5, 42, 0.123, 1),
]


@pytest.mark.parametrize("msg", EXAMPLES, ids=lambda m: type(m).__name__)
def test_round_trip(msg: Any) -> None:
    assert type(msg).decode(msg.encode(), N) == msg


def packed(**fields: object) -> bytes:
    data: bytes = msgpack.packb({"v": WIRE_VERSION, **fields})
    return data


GOOD_STATE = {"robot": 1, "tick": 0, "stamp_ns": 5, "z": [0.0, 0.0], "x": [0.0, 0.0]}


@pytest.mark.parametrize(
    ("data", "reason"),
    [
        (b"\xc1", "not msgpack"),
        (b"\x00" * (MAX_MESSAGE_BYTES + 1), "exceeds"),
        (msgpack.packb([1, 2, 3]), "expected a map"),
        (msgpack.packb({"v": 0, **GOOD_STATE}), "wire version"),
        (packed(**{**GOOD_STATE, "robot": N}), "unknown robot"),
        (packed(**{**GOOD_STATE, "robot": -1}), "out of range"),
        (packed(**{**GOOD_STATE, "robot": True}), "expected an integer"),
        (packed(**{**GOOD_STATE, "z": [math.nan, 0.0]}), "finite"),
        (packed(**{**GOOD_STATE, "z": [math.inf, 0.0]}), "finite"),
        (packed(**{**GOOD_STATE, "z": [0.0]}), "expected 2 numbers"),
        (packed(**{**GOOD_STATE, "x": "fast"}), "expected 2 numbers"),
        (packed(**{**GOOD_STATE, "stamp_ns": 1.5}), "expected an integer"),
        (packed(**{k: v for k, v in GOOD_STATE.items() if k != "tick"}), "tick"),
    ],
)
def test_state_rejects(data: bytes, reason: str) -> None:
    with pytest.raises(WireError, match=reason):
        StateMsg.decode(data, N)


def test_odom_needs_every_robot_and_finite_values() -> None:
    good = OdomMsg(1, 1, (0.0,) * (2 * N), (0.0,) * (2 * N))
    with pytest.raises(WireError):
        OdomMsg.decode(good.encode(), N + 1)  # a different fleet size
    bad = packed(stamp_ns=1, step=1, z=[0.0] * (2 * N - 1) + [math.nan], x=[0.0] * (2 * N))
    with pytest.raises(WireError, match="finite"):
        OdomMsg.decode(bad, N)


def test_inbox_and_per_robot_odometry_reject_garbage() -> None:
    row = [0, 7, 1_000, 0.5, -1.25, 0.01, 0.0, 1_500]
    assert InboxMsg.decode(packed(dst=1, states=[row]), N).states[0][1] == 1_500
    for bad, reason in [
        (packed(dst=N, states=[row]), "unknown robot"),
        (packed(dst=1, states=[row[:7]]), "8-element"),
        (packed(dst=1, states=[[N, *row[1:]]]), "unknown robot"),
        (packed(dst=1, states=[[*row[:7], 999]]), "delivered before it was sent"),
        (packed(dst=1, states=[[*row[:3], math.inf, *row[4:]]]), "finite"),
        (packed(dst=1, states=[row] * (MAX_INBOX + 1)), "at most"),
        (packed(dst=1, states={}), "list"),
    ]:
        with pytest.raises(WireError, match=reason):
            InboxMsg.decode(bad, N)
    own = OdomMsg(1, 1, (0.0, 0.0, 0.0, 0.0), (0.0,) * 4, None, 1).encode()
    with pytest.raises(WireError, match="z"):  # one robot's carries one position
        OdomMsg.decode(own, N)
    with pytest.raises(WireError, match="unknown robot"):
        OdomMsg.decode(OdomMsg(1, 1, (0.0, 0.0), (0.0, 0.0), None, N).encode(), N)


def test_cmd_and_diag_and_events_reject_garbage() -> None:
    with pytest.raises(WireError, match="damping"):
        CmdMsg.decode(packed(robot=0, tick=0, stamp_ns=0, u=[0.0, 0.0], damping=-1.0), N)
    with pytest.raises(WireError, match="fields"):
        DiagMsg.decode(packed(robot=0, stamp_ns=0, fields=[1, 2]), N)
    with pytest.raises(WireError, match="tick_late_ms: not finite"):
        DiagMsg.decode(diag_packed(tick_late_ms=math.nan), N)
    with pytest.raises(WireError, match="disagrees"):
        DiagMsg.decode(diag_packed(robot=2), N)
    with pytest.raises(WireError, match="unknown robot"):
        DiagMsg.decode(packed(robot=1, stamp_ns=0, fields=DIAG.to_json(), deliveries=[[9, 1.0]]), N)
    with pytest.raises(WireError, match="6-element"):
        LinkEventsMsg.decode(packed(shard=0, events=[[0, 1, 2]]), N)
    with pytest.raises(WireError, match="end_ns before"):
        StartMsg.decode(packed(t0_ns=10, end_ns=5), N)
    with pytest.raises(WireError, match="string"):
        StopMsg.decode(packed(reason="x" * 5000), N)


def diag_packed(**fields: object) -> bytes:
    return packed(robot=1, stamp_ns=5, fields={**DIAG.to_json(), **fields})


@pytest.mark.parametrize(
    ("fields", "reason"),
    [
        ({"odom_age_ms": "late"}, r"odom_age_ms: expected a number"),
        ({"prediction_ms": math.inf}, r"prediction_ms: not finite"),
        ({"stale_neighbours": 3}, r"stale_neighbours: expected a list"),
        ({"stale_neighbours": [N]}, r"stale_neighbours: unknown robot"),
        ({"stale_neighbours": [True]}, r"stale_neighbours: expected an integer"),
        ({"neighbour_age_ms": [1.0]}, r"neighbour_age_ms: expected a map"),
        ({"neighbour_age_ms": {"x": 1.0}}, r"neighbour_age_ms: key 'x'"),
        ({"neighbour_age_ms": {"01": 1.0}}, r"neighbour_age_ms: key '01'"),
        ({"neighbour_age_ms": {str(N): 1.0}}, r"neighbour_age_ms: unknown robot"),
        ({"neighbour_age_ms": {"0": "old"}}, r"neighbour_age_ms: \[0\]: expected a number"),
        ({"u": [0.0, math.nan]}, r"\.u: not finite"),
        ({"u_hat": [0.0]}, r"u_hat: expected 2 numbers"),
        ({"status": 7}, r"status: expected a string"),
        ({"missed_ticks": -1}, r"missed_ticks: -1 out of range"),
        ({"iterations": 1.5}, r"iterations: expected an integer"),
        ({"extra": 1}, r"unknown field 'extra'"),
    ],
)
def test_diag_checks_every_field(fields: dict[str, object], reason: str) -> None:
    with pytest.raises(WireError, match=reason):
        DiagMsg.decode(diag_packed(**fields), N)


def test_diag_requires_the_controller_fields_and_allows_non_finite_filter_values() -> None:
    for key in ("t", "u", "status", "neighbours"):
        fields = {k: v for k, v in DIAG.to_json().items() if k != key}
        with pytest.raises(WireError, match=f"{key}: is required"):
            DiagMsg.decode(packed(robot=1, stamp_ns=5, fields=fields), N)
    # a numerical failure (agent.core) sends zero input but its diagnostics keep the
    # non-finite nominal input and budget: they travel (null) and come back as NaN
    bad = DiagMsg(1, 5, dataclasses.replace(DIAG, u_hat=(math.inf, 0.0), h=math.nan))
    got = DiagMsg.decode(bad.encode(), N).record
    assert math.isnan(got.u_hat[0]) and math.isnan(got.h) and got.u_hat[1] == 0.0
    assert bad.fields["u_hat"] == [None, 0.0] and bad.fields["h"] is None


def test_counters_are_per_topic_and_cumulative() -> None:
    c = Counters()
    c.drop("cmd/*")
    c.drop("cmd/*")
    c.drop("odom")
    c.add("ticks", 5)
    m = c.message("world")
    assert m.invalid == {"cmd/*": 2, "odom": 1} and m.counts == {"ticks": 5}
    assert StatsMsg.decode(m.encode(), N) == m


def test_keys_sit_under_the_run_prefix() -> None:
    k = Keys("abc123")
    assert k.state(3) == "delayfleet/abc123/state/3"
    assert k.link(1, 2) == "delayfleet/abc123/link/1/2"
    assert k.link_to(2) == "delayfleet/abc123/link/*/2"
    assert k.index(k.cmd(7), 1) == 7
    assert k.role_of_alive(k.alive("netem/0")) == "netem/0"
    assert all(
        key.startswith(k.prefix + "/") for key in (k.odom, k.start, k.stop, k.progress, k.diag(0))
    )
    with pytest.raises(ValueError, match="run id"):
        Keys("a/b")
    with pytest.raises(ValueError, match="run id"):
        Keys("**")


def test_clock_messages_round_trip_and_refuse_garbage() -> None:
    from delayfleet.wire import ClockPing, ClockPong, ClockReport

    assert ClockPing.decode(ClockPing(3).encode(), 6) == ClockPing(3)
    pong = ClockPong("agent/3", 4, 1_700_000_000_000_000_000)
    assert ClockPong.decode(pong.encode(), 6) == pong
    report = ClockReport((("world", -120_000, 900_000), ("agent/0", 25_000_000, 1_100_000)))
    assert ClockReport.decode(report.encode(), 6) == report
    with pytest.raises(WireError):
        ClockReport.decode(packed(roles=[["world", 1]]), 6)
    with pytest.raises(WireError):
        ClockReport.decode(packed(roles=[["world", 0, 0]] * 100), 6)
    with pytest.raises(WireError):
        ClockPong.decode(packed(role="x", seq=-1, t_ns=0), 6)
