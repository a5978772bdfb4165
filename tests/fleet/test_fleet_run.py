"""A real fleet on loopback: the science holds across real asynchrony, per-link delays
are what the scenario says, and a fleet run's log reads like a sim log."""

from __future__ import annotations

import contextlib
import json
import os
import subprocess
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from mcap.reader import make_reader

from delayfleet.analysis.reader import read_log
from delayfleet.analysis.report import analyze, relay_error_ms, scenario_of
from tests.fleet.conftest import (
    Fleet,
    autogroups_on,
    may_use_realtime,
    pid_of,
    remote_agent_cmd,
    short,
)

pytestmark = pytest.mark.timeout(180)


def rms_edge_error(log_path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(t, RMS over edges of |e_ij|) from the log's ground truth."""
    log = read_log(log_path)
    z = log.truth.z
    edges = log.scenario["formation"]["edges"]
    e = np.array([np.hypot(*(z[:, i] - z[:, j]).T) - d for i, j, d in edges]).T
    return log.truth.t, np.sqrt(np.mean(e**2, axis=1))


def test_qp2_fleet_bounded_and_converging_none_fleet_grows(
    tmp_path: Path, no_orphans: list[str]
) -> None:
    qp2 = Fleet(short("hexagon", "run.duration_s=12"), tmp_path / "qp2.mcap")
    no_orphans.append(qp2.run_id)
    res = qp2.start().join(120)
    assert res.failures == []
    report = analyze(read_log(res.out))
    assert report["run"]["mode"] == "run"
    assert not report["formation"]["diverged"]
    t, rms = rms_edge_error(res.out)
    assert t[-1] == pytest.approx(12.0, abs=0.05)
    early, late = rms[t < 1.0].mean(), rms[t > t[-1] - 1.0].mean()
    assert late < 0.5 * early, (early, late)
    z = read_log(res.out).truth.z
    assert np.abs(z).max() < 5.0  # bounded: the formation stays near where it started

    none = Fleet(
        short("hexagon", "run.duration_s=10", "control.passivity=none"), tmp_path / "none.mcap"
    )
    no_orphans.append(none.run_id)
    res = none.start().join(120)
    report = analyze(read_log(res.out))
    t, rms = rms_edge_error(res.out)
    # the nominal law under these delays blows up: in the simulator it diverges on every
    # seed tried (tests/test_science.py: seeds 0, 1, 2, stopped at 100 m within 10 s)
    assert report["formation"]["diverged"] or rms[-1] > 10 * rms[0]
    assert rms[-1] > rms[t < 1.0].mean()
    # a divergence is a result: exit 0, whether the world's stop or its exit reached the
    # launcher first (the world leaves early then, and that alone would be an abort)
    if report["formation"]["diverged"]:
        assert res.stop_reason.startswith("diverged"), res.stop_reason
    assert (res.outcome, res.exit_code) == ("complete", 0), res.stop_reason


def test_measured_link_delays_match_configuration(tmp_path: Path, no_orphans: list[str]) -> None:
    """Per directed link, the delay measured from sender stamp to its first possible use at
    the agent equals the drawn base delay (tick batches: a state that came by the tick
    that should use it counts at its instant; one that came late, at its arrival).

    Tolerance: with no jitter, measured - configured is 0 for states on time, and the
    relay release error plus one client-router-client hop for late ones. On this 2-core machine that floor measured 0.3-0.8 ms at
    the median and under ~3 ms at the mean with other tests running; we allow 5 ms on the
    mean and 3 ms on the median of every link, and require the realized delay to never be
    below the configured one by more than 0.5 ms (the relay never releases early).
    """
    sc = short("hexagon", "run.duration_s=6", "netem.default.delay_ms={ uniform = [20.0, 200.0] }")
    fleet = Fleet(sc, tmp_path / "links.mcap", shards=2)  # two relay shards split the links
    no_orphans.append(fleet.run_id)
    res = fleet.start().join(120)
    log = read_log(res.out)
    report = analyze(log)
    links = report["links"]
    assert len(links) == 30
    ev = log.link_events
    assert ev is not None
    # The condition: the relay kept its schedule. On a loaded machine the relay can be
    # starved of CPU, and then the emulated network is (truthfully) not the configured one;
    # the analysis reports that (netem.release_error_ms). Measure it, and judge the
    # delays only when the relay was on time.
    # tick batches took effect in the running processes: the states reached the agents
    # in their inboxes (counted there)
    agents = [c for role, c in log.stats.items() if role.startswith("agent/")]
    assert len(agents) == 6 and all(c.get("inbox_on_time", 0) > 100 for c in agents), agents
    # released - due (the relay's tick batches leave ahead of the states' instants)
    error_ms = relay_error_ms(log, scenario_of(log))
    # the relay never releases a state before its batch is due (a batch leaves ahead of
    # its states' instants; the agent holds each until its instant)
    assert error_ms.min() > -0.5, "the relay released a message before it was due"
    # The condition: the states came by the ticks that use them. On a loaded machine the
    # relay can be starved of CPU past the batches' 5 ms lead, and then the emulated
    # network is (truthfully) not the configured one; the agents count that (inbox_late),
    # the analysis reports it. Measure it, and judge the delays only when it held.
    late = sum(c.get("inbox_late", 0) for c in agents)
    share = late / (late + sum(c["inbox_on_time"] for c in agents))
    if share > 0.01:
        pytest.skip(f"relay starved in this run: {100 * share:.1f} % of states late (> 1 %)")
    for link in links:
        assert link["delivered"] > 100, link
        assert link["lost"] == 0
        conf = link["configured_mean_ms"]
        assert abs(link["measured_mean_ms"] - conf) < 5.0, link
        assert abs(link["measured_p50_ms"] - conf) < 3.0, link
    override = next(lk for lk in links if lk["from"] == 0 and lk["to"] == 1)
    assert override["configured_mean_ms"] == pytest.approx(120.0)
    # each shard relayed exactly the links whose destination it owns
    assert {"netem/0", "netem/1"} <= set(log.stats)
    assert set(ev.dst[ev.dst % 2 == 0]) == {0, 2, 4} and set(ev.dst[ev.dst % 2 == 1]) == {1, 3, 5}
    released = {r: log.stats[f"netem/{r}"]["released"] for r in (0, 1)}
    # (a message still waiting when its shard stopped is an event with no release: not
    # counted as released)
    done = ~ev.lost & np.isfinite(ev.released_ns)
    assert released[0] == int(np.sum(done & (ev.dst % 2 == 0)))
    assert released[1] == int(np.sum(done & (ev.dst % 2 == 1)))


def test_dtcbf_with_state_prediction_keeps_the_energy_bound_in_a_fleet(
    tmp_path: Path, no_orphans: list[str]
) -> None:
    """In a fleet an input acts a little after the odometry it was computed from (measured
    leak without prediction on this scenario: ~1e-6 J/kg from t ~ 5.5 s). With an
    actuation delay above the transport latency the world applies each command at exactly
    tick + delay, and predicting the state at that instant restores dtcbf's bound."""
    sc = short(
        "hexagon",
        "run.duration_s=8",
        "control.passivity=dtcbf",
        "control.predict_state=true",
        # above the transport latency (~0.5 ms) plus the world's 1 ms step: commands act
        # at exactly tick + 3 ms (the prediction's premise) unless one arrives later
        "control.actuation_delay_s=0.003",
    )
    fleet = Fleet(sc, tmp_path / "pred.mcap")
    no_orphans.append(fleet.run_id)
    res = fleet.start().join(120)
    assert res.failures == []
    log = read_log(res.out)
    report = analyze(log)
    diags = _records(res.out, "/robot/0/diag")
    # the prediction horizon is the odometry's age plus the 1 ms actuation delay, exactly
    horizon = np.array([d["prediction_ms"] for d in diags])
    odom_age = np.array([d["odom_age_ms"] for d in diags])
    assert np.allclose(horizon, odom_age + 1e3 * sc.control.actuation_delay_s, atol=1e-6)
    passivity = report["passivity"]
    if passivity["energy_excess_max"] > 0.0:
        # The prediction is exact only if each command acts when predicted: at
        # actuation_delay_s after its tick. A command that reaches the world later acts
        # late and the previous one acts meanwhile, which leaks (that is the leak this test
        # is about). So a violation fails the test unless a command of a robot over the
        # bound, sent in the three control periods before the violation, reached the world
        # later than the actuation delay.
        t_v = passivity["first_violation_s"]
        delay_ms = 1e3 * sc.control.actuation_delay_s
        over = [i for i, e in enumerate(passivity["energy_excess_max_per_robot"]) if e > 0.0]
        window_s = 3.0 / sc.control.rate_hz
        late = [
            c["age_ms"]
            for i in over
            for c in _records(res.out, f"/robot/{i}/cmd")
            if t_v - window_s <= c["t"] - 1e-3 * c["age_ms"] <= t_v  # sent then
        ]
        assert late and max(late) > delay_ms, (
            f"bound broken at t = {t_v} s with every command on time",
            passivity,
        )
        pytest.skip(
            f"a command reached the world {max(late):.1f} ms after its tick (> the "
            f"{delay_ms:g} ms actuation delay) just before the violation at t = {t_v:.2f} s: "
            "the prediction's premise did not hold"
        )


def _records(path: Path, topic: str) -> list[dict[str, Any]]:
    """Every record of ``topic`` in the log, decoded."""
    with open(path, "rb") as f:
        return [json.loads(m.data) for _, _, m in make_reader(f).iter_messages(topics=[topic])]


def _niceness_of_threads(pid: int) -> set[int]:
    """The niceness of every thread of ``pid`` (field 19 of /proc/<pid>/task/<tid>/stat):
    on Linux niceness belongs to a thread, so every one of them must carry it."""
    found: set[int] = set()
    for tid in os.listdir(f"/proc/{pid}/task"):
        # a thread that just ended has no stat any more
        with contextlib.suppress(OSError), open(f"/proc/{pid}/task/{tid}/stat") as f:
            found.add(int(f.read().rsplit(")", 1)[1].split()[16]))
    return found


def _autogroup_nice(pid: int) -> int | None:
    """The niceness of the session (autogroup) of ``pid``, None without autogroups."""
    try:
        with open(f"/proc/{pid}/autogroup") as f:
            return int(f.read().split()[-1])  # "/autogroup-123 nice 7"
    except (OSError, ValueError, IndexError):
        return None


def test_agent_nice_reaches_the_agents_only(tmp_path: Path, no_orphans: list[str]) -> None:
    """agent_nice = 7: every thread of every agent runs at the launcher's niceness + 7
    (capped at 19), the world and the relay at the launcher's own; with autogroup
    scheduling (where niceness counts only within a session, and every role has a session
    of its own) each role's session has its role's niceness too."""
    fleet = Fleet(short("hexagon", "run.duration_s=4"), tmp_path / "nice.mcap", agent_nice=7)
    no_orphans.append(fleet.run_id)
    base = os.getpriority(os.PRIO_PROCESS, 0)  # what the children inherit
    fleet.start()
    # after t0 every role is past its start-up (an agent renices itself before it connects)
    fleet.wait_run_time(0.5)
    seen: dict[str, set[int]] = {}
    sessions: dict[str, int | None] = {}
    for role, args in [
        ("world", ("world",)),
        ("netem/0", ("netem",)),
        *[(f"agent/{i}", ("--id", str(i))) for i in range(6)],
    ]:
        pid = pid_of(fleet.run_id, *args)
        assert pid is not None, role
        seen[role] = _niceness_of_threads(pid)
        sessions[role] = _autogroup_nice(pid)
    res = fleet.join(120)
    assert res.failures == []
    expected_agent = min(19, base + 7)
    assert seen == {
        "world": {base},
        "netem/0": {base},
        **{f"agent/{i}": {expected_agent} for i in range(6)},
    }
    if autogroups_on():
        assert sessions == {
            "world": base,
            "netem/0": base,
            **{f"agent/{i}": expected_agent for i in range(6)},
        }


def _policies(pid: int, *, native: bool | None = None) -> set[tuple[str, int]]:
    """The scheduling policies of a process's threads (``native``: only the threads a
    library named, or only those named after the process: Python's)."""
    from delayfleet.launch.realtime import policy_of

    own = Path(f"/proc/{pid}/comm").read_text().strip()
    out = set()
    for tid in os.listdir(f"/proc/{pid}/task"):
        with contextlib.suppress(OSError):
            name = Path(f"/proc/{pid}/task/{tid}/comm").read_text().strip()
            if native is None or (name != own) == native:
                out.add(policy_of(int(tid)))
    return out


@pytest.mark.skipif(not may_use_realtime(), reason="SCHED_RR needs CAP_SYS_NICE or an rtprio limit")
def test_realtime_puts_every_role_and_the_router_under_sched_rr(
    tmp_path: Path, no_orphans: list[str]
) -> None:
    """realtime: every thread of the world and the relay at SCHED_RR 20, of every agent at
    10 (each role starts normal and sets its own: the launcher never raises the thread
    that spawns them), the launcher's router threads (Zenoh's, native) at 20 while the run
    lasts and as they were after it; the launcher's Python threads (here the test's own)
    are never touched."""
    from delayfleet.launch.realtime import AGENT_PRIORITY, WORLD_PRIORITY

    python_before = _policies(os.getpid(), native=False)
    assert python_before == {("other", 0)}
    fleet = Fleet(short("hexagon", "run.duration_s=3"), tmp_path / "rt.mcap", realtime=True)
    no_orphans.append(fleet.run_id)
    fleet.start()
    fleet.wait_run_time(0.5)
    seen = {
        role: _policies(pid)
        for role, args in [
            ("world", ("world",)),
            ("netem/0", ("netem",)),
            *[(f"agent/{i}", ("--id", str(i))) for i in range(6)],
        ]
        if (pid := pid_of(fleet.run_id, *args)) is not None
    }
    router = _policies(os.getpid(), native=True)
    python_during = _policies(os.getpid(), native=False)
    res = fleet.join(120)
    assert res.failures == [] and res.outcome == "complete"
    assert seen == {
        "world": {("rr", WORLD_PRIORITY)},
        "netem/0": {("rr", WORLD_PRIORITY)},
        **{f"agent/{i}": {("rr", AGENT_PRIORITY)} for i in range(6)},
    }
    assert router == {("rr", WORLD_PRIORITY)}
    assert python_during == python_before  # the test's threads (and a flooder it forks)
    assert _policies(os.getpid()) == {("other", 0)}  # every thread as it was


def test_realtime_with_agent_nice_is_refused() -> None:
    from delayfleet.errors import FleetError
    from delayfleet.launch.fleet import FleetOptions

    with pytest.raises(FleetError, match="--agent-nice orders nothing among real-time"):
        FleetOptions(Path("x.mcap"), realtime=True, agent_nice=5)


def test_a_robot_with_another_scenario_is_refused(tmp_path: Path, no_orphans: list[str]) -> None:
    """Every role's liveliness token carries the digest of its resolved scenario: a remote
    robot started with another filter is refused, and the error names it."""
    from delayfleet.bus import free_port
    from delayfleet.errors import StartError

    overrides = ("run.duration_s=4", "control.passivity=speed_clip")
    port = free_port()
    fleet = Fleet(
        short("hexagon", *overrides),
        tmp_path / "mismatch.mcap",
        listen=f"tcp/127.0.0.1:{port}",
        remote_agents=frozenset({5}),
        insecure=True,
    )
    no_orphans.append(fleet.run_id)
    fleet.start()
    # the last override differs
    cmd = remote_agent_cmd(fleet.run_id, port, 5, (*overrides, "control.passivity=qp2"))
    stray = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        with pytest.raises(StartError, match="agent/5") as info:
            fleet.join(120)
        # the refused robot says so where it runs, and does not exit 0 (it did, silently)
        _, said = stray.communicate(timeout=60)
        assert stray.returncode == 3, said
        assert (
            "agent/5: the run did not start: stop requested: not started: refused: agent/5" in said
        )
        assert "another scenario" in str(info.value)
        assert "agent/5 (scenario digest " in str(info.value)
        assert "differs in control.passivity:" in str(info.value)  # the one key, named
        # a failed start keeps its work folder only if a child said something there, and
        # then the error names it
        left = list(Path(tempfile.gettempdir()).glob(f"delayfleet-{fleet.run_id}-*"))
        assert len(left) <= 1
        if left:
            assert f"children's stderr kept in {left[0]}" in str(info.value)
            kept = list(left[0].iterdir())
            assert all(p.stat().st_size and p.suffix != ".credentials" for p in kept), kept
    finally:
        stray.kill()
        stray.wait()


def test_a_role_whose_clock_is_off_is_measured_and_flagged(
    tmp_path: Path, no_orphans: list[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    """Agent 3's clock runs 25 ms ahead (the test-only DELAYFLEET_TEST_CLOCK_OFFSET, which
    shifts everything that role times and stamps). The launcher's round-trip measurement
    before t0 finds it: the log's /run/clocks says +25 ms for agent/3 within 1 ms, the
    others within 1 ms of 0, and the analysis flags it. The estimate's error is at most
    half the probe's round trip; where that exceeds 1 ms (a starved machine) the test
    allows half the measured round trip instead, and says so."""
    offset_ms = 25.0
    monkeypatch.setenv("DELAYFLEET_TEST_CLOCK_OFFSET", f"agent/3={round(offset_ms * 1e6)}")
    sc = short("hexagon", "run.duration_s=2", "control.passivity=speed_clip")
    fleet = Fleet(sc, tmp_path / "clock.mcap")
    no_orphans.append(fleet.run_id)
    res = fleet.start().join(120)
    assert res.failures == []
    log = read_log(res.out)
    assert log.clocks is not None
    roles = {r["role"]: r for r in log.clocks}
    assert set(roles) == {"world", "netem/0", *(f"agent/{i}" for i in range(sc.robots))}
    for role, r in roles.items():
        expected = offset_ms if role == "agent/3" else 0.0
        bound = max(1.0, 0.5 * r["rtt_ms"])
        assert abs(r["offset_ms"] - expected) <= bound, (role, r)
    report = analyze(log)
    clk = report["clocks"]
    assert clk["max_offset_role"] == "agent/3" and clk["warning"] is True


def test_the_python_api_runs_a_fleet(tmp_path: Path, no_orphans: list[str]) -> None:
    from delayfleet import api

    sc = api.load("hexagon", ["run.duration_s=2", "control.passivity=speed_clip"])
    res = api.run_fleet(sc, tmp_path / "api.mcap", insecure=True)
    no_orphans.append(res["run_id"])
    assert (res["outcome"], res["exit_code"], res["failures"]) == ("complete", 0, [])
    assert res["workdir"] is None
    report = api.analyze(res["log"])
    assert report["run"]["mode"] == "run" and report["run"]["completed"] is True
    assert report["timing"]["tick_late_ms"] is not None
