"""The deterministic simulator (launch/sim.py) end to end, and the MCAP recorder."""

from __future__ import annotations

import contextlib
import io
import json
import os
import signal
from typing import Any

import numpy as np
import pytest
from mcap.reader import make_reader

from delayfleet import channels
from delayfleet.agent.law import nominal_input
from delayfleet.agent.neighbours import NeighbourTable
from delayfleet.launch.sim import simulate
from delayfleet.scenario import Scenario, load_scenario, parse_scenario
from delayfleet.world.recorder import Recorder
from tests.conftest import (
    MEASURED_DIAG,
    NO_SCENE,
    FullDisk,
    Log,
    hexagon,
    read_log,
    run_recorded,
    triangle_data,
)

MS = 1_000_000
T0 = 1_000_000_000


def triangle(**sections: dict[str, Any]) -> Scenario:
    data = triangle_data()
    for name, values in sections.items():
        data.setdefault(name, {}).update(values)
    return parse_scenario(data)


def _diag_values(log: Log) -> dict[int, list[dict[str, Any]]]:
    """Diagnostics without the solve times measured on the machine."""
    return {
        i: [{k: v for k, v in m.items() if k not in MEASURED_DIAG} | {"_log": t} for t, m in d]
        for i, d in log.diag.items()
    }


# ----------------------------------------------------------------------------- determinism


def test_same_scenario_and_seed_give_identical_logs() -> None:
    sc = hexagon("run.duration_s=3")
    r1, a = run_recorded(sc)
    r2, b = run_recorded(sc)
    la, lb = read_log(a), read_log(b)
    assert np.array_equal(la.z, lb.z) and np.array_equal(la.x, lb.x)
    assert np.array_equal(la.energy_peak, lb.energy_peak)
    assert np.array_equal(la.truth_log_ns, lb.truth_log_ns)
    assert _diag_values(la) == _diag_values(lb)
    assert r1.link_stats == r2.link_stats and r1.ticks == r2.ticks
    assert la.events == lb.events


def test_different_seeds_differ() -> None:
    _, a = run_recorded(hexagon("run.duration_s=1"))
    _, b = run_recorded(hexagon("run.duration_s=1", "run.seed=1"))
    la, lb = read_log(a), read_log(b)
    assert not np.array_equal(la.z[0], lb.z[0])  # other starts
    base_a = {(d["from"], d["to"]): d["base_delay_ms"] for d in la.run_info["links"]}
    base_b = {(d["from"], d["to"]): d["base_delay_ms"] for d in lb.run_info["links"]}
    assert base_a[(0, 1)] == base_b[(0, 1)] == 120.0  # the fixed override
    assert sum(base_a[k] != base_b[k] for k in base_a) == len(base_a) - 1


def test_without_recorder_the_run_is_the_same() -> None:
    sc = hexagon("run.duration_s=1")
    bare = simulate(sc)
    recorded, _ = run_recorded(sc)
    assert bare.ticks == recorded.ticks and bare.end_s == recorded.end_s
    assert bare.link_stats == recorded.link_stats


# ----------------------------------------------------------------------------- delivery


def _nominal_from_truth(sc: Scenario, log: Log, i: int, t_ns: int, lag_ns: int) -> np.ndarray:
    """u_hat of robot i at t from the true positions: own at t, neighbours at t - lag."""
    rec = {int(v): k for k, v in enumerate(log.truth_log_ns - T0)}
    nbrs = sc.formation.neighbours(i)
    zj = np.array([log.z[rec[t_ns - lag_ns], j] for j, _ in nbrs])
    d = np.array([dj for _, dj in nbrs])
    return nominal_input(log.z[rec[t_ns], i], zj, d, sc.formation.gain)


def test_zero_delay_link_delivers_the_same_instant_state() -> None:
    sc = triangle(control={"phase": "aligned"}, netem={"default": {"delay_ms": 0.0}})
    _, data = run_recorded(sc)
    log = read_log(data)
    for i, ticks in log.diag.items():
        assert len(ticks) == 50
        for t_log, m in ticks:
            assert m["neighbour_age_ms"] == {str(j): 0.0 for j, _ in sc.formation.neighbours(i)}
            assert m["stale_neighbours"] == [] and m["neighbours"] == 2
            expected = _nominal_from_truth(sc, log, i, t_log - T0, 0)
            np.testing.assert_allclose(m["u_hat"], expected, rtol=1e-13, atol=1e-15)


def test_fixed_delay_delivers_the_state_of_exactly_delay_ago() -> None:
    sc = triangle(control={"phase": "aligned"}, netem={"default": {"delay_ms": 40.0}})
    _, data = run_recorded(sc)
    log = read_log(data)
    for i, ticks in log.diag.items():
        for t_log, m in ticks:
            t = t_log - T0
            if t < 40 * MS:  # nothing has arrived yet
                assert m["neighbours"] == 0 and m["u_hat"] == [0.0, 0.0]
                assert sorted(m["stale_neighbours"]) == [j for j, _ in sc.formation.neighbours(i)]
                continue
            assert set(m["neighbour_age_ms"].values()) == {40.0}
            expected = _nominal_from_truth(sc, log, i, t, 40 * MS)
            np.testing.assert_allclose(m["u_hat"], expected, rtol=1e-13, atol=1e-15)


def test_spread_phases_with_zero_delay_see_the_latest_tick_of_each_neighbour() -> None:
    sc = triangle(netem={"default": {"delay_ms": 0.0}})
    period = sc.control.period_ns
    phase = [i * period // 3 for i in range(3)]
    _, data = run_recorded(sc)
    log = read_log(data)
    for i, ticks in log.diag.items():
        assert ticks[0][0] - T0 == phase[i]
        for _, m in ticks[1:]:
            for j, age in m["neighbour_age_ms"].items():
                assert age == pytest.approx(((phase[i] - phase[int(j)]) % period) * 1e-6, abs=1e-9)


def test_stale_neighbours_are_not_used() -> None:
    sc = triangle(control={"neighbour_timeout_s": 0.2}, netem={"default": {"delay_ms": 300.0}})
    _, data = run_recorded(sc)
    log = read_log(data)
    for ticks in log.diag.values():
        for _, m in ticks:
            assert m["neighbours"] == 0 and len(m["stale_neighbours"]) == 2
            assert all(age > 200.0 for age in m["neighbour_age_ms"].values())
    assert np.array_equal(log.z[-1], log.z[0])  # no usable data: nobody moves


def test_neighbour_table_never_goes_back_in_time() -> None:
    table = NeighbourTable([(1, 0.5), (2, 0.5)], timeout_ns=100 * MS)
    assert table.offer(1, 50 * MS, 1.0, 2.0)
    assert not table.offer(1, 40 * MS, 9.0, 9.0)  # overtaken message: older stamp
    assert not table.offer(1, 50 * MS, 9.0, 9.0)
    view = table.view(120 * MS)
    assert view.ids == [1] and view.z.tolist() == [[1.0, 2.0]] and view.stale == [2]
    assert view.age_ms == {1: 70.0}
    assert table.view(151 * MS).ids == []  # older than the timeout


def test_link_counts_add_up() -> None:
    sc = triangle(netem={"default": {"delay_ms": 30.0, "loss": 0.3}})
    result, _ = run_recorded(sc)
    for s in result.link_stats:
        sent, delivered, lost = int(s["sent"]), int(s["delivered"]), int(s["lost"])  # type: ignore[call-overload]
        assert sent == 50
        assert 0 < lost < sent
        assert sent - lost - delivered in (0, 1, 2)  # still in flight at the end
        assert s["measured_mean_ms"] == 30.0


# ----------------------------------------------------------------------------- stopping


def test_a_diverging_run_stops_with_the_reason() -> None:
    sc = hexagon("control.passivity=none", "run.stop_radius_m=5")
    result, data = run_recorded(sc)
    assert result.diverged is not None
    assert "m from the origin (> 5 m)" in result.diverged
    assert result.end_s < sc.run.duration_s
    log = read_log(data)
    kinds = [e["kind"] for e in log.events]
    assert kinds == ["start", "diverged", "stop"]
    assert log.events[1]["detail"] == result.diverged == log.events[2]["detail"]
    assert log.events[1]["t"] == pytest.approx(result.end_s)
    # the last truth record is the state that tripped the check
    assert np.hypot(*log.z[-1].T).max() > 5.0
    assert log.truth_t[-1] == pytest.approx(result.end_s)
    assert np.hypot(*log.z[-2].T).max() <= 5.0


def test_a_completed_run_says_so() -> None:
    result, data = run_recorded(triangle())
    assert result.diverged is None and result.end_s == pytest.approx(1.0)
    log = read_log(data)
    assert [e["kind"] for e in log.events] == ["start", "stop"]
    assert log.events[-1]["detail"] == "end of run"


# ----------------------------------------------------------------------------- cadence


@pytest.mark.parametrize("record_hz", [100.0, 40.0, 30.0])
def test_record_cadence_equals_record_hz(record_hz: float) -> None:
    sc = triangle(run={"duration_s": 2.0}, world={"record_hz": record_hz})
    _, data = run_recorded(sc)
    log = read_log(data)
    period = round(1e9 / record_hz)
    # the grid from t0, then the run's end if the grid does not fall on it (30 Hz: 20 ns
    # after the grid's last instant), so that no part of the run is in no record
    grid = T0 + period * np.arange(int(2e9 // period) + 1)
    end = [] if grid[-1] == T0 + 2 * 10**9 else [T0 + 2 * 10**9]
    assert log.truth_log_ns.tolist() == [*grid.tolist(), *end]
    assert bool(end) == (record_hz == 30.0)
    np.testing.assert_allclose(log.truth_t, (log.truth_log_ns - T0) * 1e-9)


@pytest.mark.parametrize(
    ("scenario", "sets", "period_ns"),
    [
        ("paper", [], 33_000_000),  # 30.303... Hz: the authors' 33 ms, not a divisor of 10 ms
        ("hexagon", [], 20_000_000),
        ("hexagon", ["control.rate_hz=30"], 33_333_333),
        ("hexagon", ["control.rate_hz=7"], 142_857_143),
    ],
)
def test_tick_cadence_equals_rate_hz_per_robot(
    scenario: str, sets: list[str], period_ns: int
) -> None:
    sc = load_scenario(scenario, ["run.duration_s=1.5", "control.passivity=dtcbf", NO_SCENE, *sets])
    assert sc.control.period_ns == period_ns
    result, data = run_recorded(sc)
    log = read_log(data)
    assert sorted(log.diag) == list(range(sc.robots))
    total = 0
    for i, ticks in log.diag.items():
        stamps = np.array([t for t, _ in ticks]) - T0
        phase = 0 if sc.control.phase == "aligned" else i * period_ns // sc.robots
        assert stamps[0] == phase
        assert np.all(np.diff(stamps) == period_ns)
        assert [m["tick"] for _, m in ticks] == list(range(len(ticks)))
        assert len(ticks) == -(-(1_500_000_000 - phase) // period_ns)  # ticks before the end
        np.testing.assert_allclose([m["t"] for _, m in ticks], stamps * 1e-9)
        total += len(ticks)
    assert result.ticks == total


# ----------------------------------------------------------------------------- hold modes


@pytest.mark.parametrize("hold", ["applied", "split"])
def test_hold_modes_send_what_they_say(hold: str) -> None:
    sc = hexagon("run.duration_s=2", f"control.hold={hold}", NO_SCENE)
    _, data = run_recorded(sc)
    log = read_log(data)
    rec = {int(v): k for k, v in enumerate(log.truth_log_ns)}
    sigmas = 0
    for i, ticks in log.diag.items():
        for t_log, m in ticks:
            sigma = m["sigma"]
            sigmas += sigma > 0
            if hold == "split":
                assert m["damping"] == sigma and m["u"] == m["u_t"]
            elif t_log in rec:
                x = log.x[rec[t_log], i]
                assert m["damping"] == 0.0
                np.testing.assert_allclose(m["u"], np.array(m["u_t"]) - sigma * x, atol=1e-15)
    assert sigmas > 0  # qp2 did inject damping somewhere


# ----------------------------------------------------------------------------- MCAP


def test_recorder_writes_json_with_jsonschema_readable_by_mcap() -> None:
    buf = io.BytesIO()
    with Recorder(buf, chunk_size=256) as rec:
        rec.write(channels.EVENTS, {"t": 0.0, "kind": "start", "robot": None, "detail": ""}, 10, 5)
        rec.write(channels.diag_topic(3), {"t": 0.5, "robot": 3, "h": float("nan")}, 20)
        rec.write(channels.EVENTS, {"t": 1.0, "kind": "stop", "robot": None, "detail": "x"}, 30)
    assert not buf.closed  # a stream the caller owns stays open
    reader = make_reader(io.BytesIO(buf.getvalue()))
    summary = reader.get_summary()
    assert summary is not None
    assert {s.name for s in summary.schemas.values()} == {
        "delayfleet.Event",
        "delayfleet.Diagnostics",
    }
    for schema in summary.schemas.values():
        assert schema.encoding == "jsonschema"
        assert json.loads(schema.data) == channels.SCHEMAS[schema.name]
    assert {c.topic: c.message_encoding for c in summary.channels.values()} == {
        "/events": "json",
        "/robot/3/diag": "json",
    }
    got = [
        (ch.topic, msg.log_time, msg.publish_time, msg.sequence, json.loads(msg.data))
        for _, ch, msg in reader.iter_messages()
    ]
    assert got == [
        ("/events", 10, 5, 0, {"t": 0.0, "kind": "start", "robot": None, "detail": ""}),
        ("/robot/3/diag", 20, 20, 0, {"t": 0.5, "robot": 3, "h": None}),  # NaN -> null
        ("/events", 30, 30, 1, {"t": 1.0, "kind": "stop", "robot": None, "detail": "x"}),
    ]


def test_a_sim_log_has_every_channel_with_delayfleet_schemas() -> None:
    """The simulator runs the fleet's nodes, so its log has the fleet's channels (all but
    the per-process counters, /stats)."""
    _, data = run_recorded(triangle())
    log = read_log(data)
    scene = ["/scene/robots", "/scene/edges", "/scene/target"]
    scene += [f"/scene/ghosts/{i}" for i in range(3)]
    per_robot = {
        f"/robot/{i}/{what}": (f"delayfleet.{schema}", "jsonschema", "json")
        for i in range(3)
        for what, schema in (("diag", "Diagnostics"), ("cmd", "Command"), ("delivery", "Delivery"))
    }
    assert log.schemas == {
        "/run/info": ("delayfleet.RunInfo", "jsonschema", "json"),
        "/events": ("delayfleet.Event", "jsonschema", "json"),
        "/world/truth": ("delayfleet.Truth", "jsonschema", "json"),
        "/netem/link_stats": ("delayfleet.LinkStats", "jsonschema", "json"),
        "/netem/events": ("delayfleet.LinkEvent", "jsonschema", "json"),
        "/formation/edge_errors": ("delayfleet.EdgeErrors", "jsonschema", "json"),
        **per_robot,
        **{t: ("foxglove.SceneUpdate", "protobuf", "protobuf") for t in scene},
    }
    info = log.run_info
    assert info["mode"] == "sim" and info["t0_ns"] == T0
    assert parse_scenario(info["scenario"]) == triangle()  # the resolved scenario, replayable
    assert log.z.shape == (101, 3, 2) and log.energy.shape == (101, 3)


def test_the_log_carries_the_resolved_scenario_as_attachment_and_metadata() -> None:
    import io
    import tomllib

    from mcap.reader import make_reader

    from delayfleet.launch.sim import simulate
    from delayfleet.scenario import load_scenario, parse_scenario
    from delayfleet.world.recorder import Recorder

    sc = load_scenario(None, ["run.duration_s=0.5", "control.passivity=dtcbf"])
    buf = io.BytesIO()
    with Recorder(buf) as rec:
        simulate(sc, rec)
    buf.seek(0)
    reader = make_reader(buf)
    (att,) = list(reader.iter_attachments())
    assert att.name == "scenario.toml" and att.media_type == "application/toml"
    assert parse_scenario(tomllib.loads(att.data.decode())) == sc
    (meta,) = list(reader.iter_metadata())
    assert (
        meta.name == "delayfleet"
        and meta.metadata["mode"] == "sim"
        and meta.metadata["name"] == "hexagon"
    )


def test_no_scene_leaves_the_scene_and_the_edge_errors_out_of_the_log() -> None:
    """tests/conftest.NO_SCENE takes effect: the tests that use it record no Foxglove scene
    (and test_log_schemas above still sees every scene channel with the default)."""
    log = read_log(run_recorded(hexagon("run.duration_s=0.5", NO_SCENE))[1])
    assert log.schemas and not [t for t in log.schemas if t.startswith(("/scene/", "/formation/"))]
    with_scene = read_log(run_recorded(hexagon("run.duration_s=0.5"))[1])
    assert "/scene/robots" in with_scene.schemas and "/formation/edge_errors" in with_scene.schemas


def _failing_filter(monkeypatch: pytest.MonkeyPatch, result: Any) -> None:
    """Robot 2's filter fails from its 5th tick on: raises ``result`` if it is an
    exception, else returns it as its (u_t, sigma, ...)."""
    import delayfleet.agent.filters as filters

    real = filters._decide
    calls = {"n": 0}

    def decide(mode: str, u_hat: Any, x: Any, *args: Any) -> Any:
        calls["n"] += 1
        if calls["n"] > 5 * 3:  # a few ticks of every robot of the triangle first
            if isinstance(result, BaseException):
                raise result
            return result
        return real(mode, u_hat, x, *args)  # type: ignore[arg-type]

    monkeypatch.setattr(filters, "_decide", decide)


def test_a_filter_that_raises_ends_the_run_as_failed_with_a_whole_log(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """A role's code that raises (a filter of one's own) ends the simulation with the log
    finished and a stop event naming the robot and the error: the analysis says 'failed'
    (the log said the recorder had ended before the run, and the sim ended in a bare
    traceback)."""
    from delayfleet.analysis.reader import read_stream
    from delayfleet.analysis.report import analyze
    from delayfleet.launch.sim import SimFailed

    _failing_filter(monkeypatch, RuntimeError("boom"))
    buf = io.BytesIO()
    with Recorder(buf) as rec, pytest.raises(SimFailed) as info:
        simulate(parse_scenario(triangle_data()), rec, t0_ns=10**12)
    exc = info.value
    assert exc.who.startswith("robot ") and isinstance(exc.__cause__, RuntimeError)
    assert 0.0 < exc.at_s < 1.0 and exc.result.end_s == exc.at_s
    run = analyze(read_stream(io.BytesIO(buf.getvalue())))["run"]
    assert run["outcome"] == "failed" and run["completed"] is False
    assert run["outcome_detail"] == f"failed: {exc.who} raised RuntimeError: boom"


@pytest.mark.parametrize(
    ("bad", "text"),
    [
        ((np.zeros(3), 0.0, 0.0, "active", "", 0), r"returned u_t of shape \(3,\), not a \(2,\)"),
        ((np.zeros(1), 0.0, 0.0, "active", "", 0), r"returned u_t of shape \(1,\)"),
        ((np.zeros(2), -0.5, 0.0, "active", "", 0), r"sigma = -0.5 < 0"),
    ],
)
def test_a_filter_output_no_robot_can_take_is_refused_by_name(
    monkeypatch: pytest.MonkeyPatch, bad: Any, text: str
) -> None:
    """A wrong shape was broadcast ((1,) -> [u0, u0]) or failed deep in numpy; a negative
    sigma was taken silently. Both are a FilterOutputError naming the filter."""
    from delayfleet.errors import FilterOutputError
    from delayfleet.launch.sim import SimFailed

    _failing_filter(monkeypatch, bad)
    with pytest.raises(SimFailed, match=text) as info:
        simulate(parse_scenario(triangle_data()), t0_ns=10**12)
    assert isinstance(info.value.__cause__, FilterOutputError)
    assert "filter 'qp2'" in str(info.value)


def test_the_sim_command_prints_the_traceback_and_exits_1_with_the_log(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Any
) -> None:
    import tomli_w
    from typer.testing import CliRunner

    from delayfleet.analysis.report import analyze_log
    from delayfleet.launch.cli import app

    _failing_filter(monkeypatch, RuntimeError("my filter broke"))
    path = tmp_path / "tri.toml"
    path.write_text(tomli_w.dumps(triangle_data()))
    out = tmp_path / "f.mcap"
    res = CliRunner().invoke(app, ["sim", str(path), "--out", str(out)])
    assert res.exit_code == 1, res.output
    assert "Traceback" in res.stderr and "RuntimeError: my filter broke" in res.stderr
    assert "FAILED: robot " in res.stderr and f"log: {out}" in res.stderr
    assert analyze_log(out)["run"]["outcome"] == "failed"


def test_a_long_error_or_a_failing_world_still_ends_as_failed(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """An error of 5000 characters (a stop event's detail holds 4096) and a world that
    raises again while the log is finished both end as outcome failed, with a whole log
    (the first ended in a WireError and no stop event)."""
    from delayfleet.analysis.reader import read_stream
    from delayfleet.analysis.report import analyze
    from delayfleet.launch.sim import ERROR_TEXT_MAX, SimFailed
    from delayfleet.world.node import WorldNode

    _failing_filter(monkeypatch, ValueError("x" * 5000))
    buf = io.BytesIO()
    with Recorder(buf) as rec, pytest.raises(SimFailed):
        simulate(parse_scenario(triangle_data()), rec, t0_ns=10**12)
    run = analyze(read_stream(io.BytesIO(buf.getvalue())))["run"]
    assert run["outcome"] == "failed" and len(run["outcome_detail"]) < ERROR_TEXT_MAX + 40
    monkeypatch.undo()

    real = WorldNode.record_inputs
    calls = {"n": 0}

    def broken(self: WorldNode) -> None:
        calls["n"] += 1
        if calls["n"] > 30:  # after some records: then at every call
            raise OSError("interrupted system call")  # must not read as interrupted
        real(self)

    monkeypatch.setattr(WorldNode, "record_inputs", broken)
    buf = io.BytesIO()
    with Recorder(buf) as rec, pytest.raises(SimFailed) as info:
        simulate(parse_scenario(triangle_data()), rec, t0_ns=10**12)
    assert info.value.who == "the world"
    run = analyze(read_stream(io.BytesIO(buf.getvalue())))["run"]
    assert run["outcome"] == "failed"
    assert run["outcome_detail"] == "failed: the world raised OSError: interrupted system call"


def test_a_log_that_fills_its_disk_ends_the_sim_as_failed_with_its_result() -> None:
    """The log's own writes fail mid-run (ENOSPC): the world's failure is a SimFailed with
    the simulated time, although the stop event cannot be written either (it raised a
    second LogWriteError, and the failure and its time were lost: a review)."""
    from delayfleet.errors import LogError
    from delayfleet.launch.sim import SimFailed

    sc = parse_scenario(triangle_data())
    failed: SimFailed | None = None
    # the recorder's own close fails too
    with contextlib.suppress(LogError), Recorder(FullDisk(20_000), chunk_size=4096) as rec:
        try:
            simulate(sc, rec, t0_ns=10**12)
        except SimFailed as e:
            failed = e
    assert failed is not None, "the sim did not fail"
    exc = failed
    assert exc.who == "the world" and "No space left on device" in str(exc)
    assert 0.0 < exc.result.end_s <= exc.at_s < sc.run.duration_s  # the world stood before it


def test_a_failure_and_a_signal_at_once_end_as_the_failure(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """A role fails at the instant a signal is noted: the run ends as failed (the error and
    its traceback are kept), and its stop event says it was interrupted too."""
    from delayfleet.analysis.reader import read_stream
    from delayfleet.analysis.report import analyze
    from delayfleet.launch.sim import SimFailed

    calls = {"n": 0}

    def observe(out: object) -> None:
        calls["n"] += 1
        if calls["n"] == 40:
            os.kill(os.getpid(), signal.SIGINT)  # noted by the deferral, taken later
            raise RuntimeError("observer broke")

    buf = io.BytesIO()
    with Recorder(buf) as rec, pytest.raises(SimFailed) as info:
        simulate(parse_scenario(triangle_data()), rec, t0_ns=10**12, observe=observe)
    assert isinstance(info.value.__cause__, RuntimeError)
    run = analyze(read_stream(io.BytesIO(buf.getvalue())))["run"]
    assert run["outcome"] == "failed"
    assert run["outcome_detail"].endswith("observer broke; interrupted (SIGINT)")
