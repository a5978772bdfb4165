"""Faults a fleet must survive: a robot killed mid-run, garbage on every topic, Ctrl-C,
and a second run on the same machine."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest
import zenoh
from mcap.exceptions import McapError
from mcap.reader import make_reader

from delayfleet.analysis.reader import read_log
from delayfleet.analysis.report import analyze
from delayfleet.bus import client_config, free_port
from delayfleet.keys import Keys, new_run_id
from delayfleet.wire import MAX_MESSAGE_BYTES, WIRE_VERSION
from tests.fleet.conftest import Fleet, pid_of, processes_of, short

pytestmark = pytest.mark.timeout(180)


def wait_for(predicate: object, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():  # type: ignore[operator]
            return
        time.sleep(0.05)
    raise AssertionError(f"timed out waiting for {what}")


def finished(path: Path) -> bool:
    """True if the MCAP file has its summary (the writer finished it)."""
    with open(path, "rb") as f:
        try:
            return make_reader(f).get_summary() is not None
        except McapError:  # a killed writer leaves no footer, maybe a torn record
            return False


def test_kill_minus_9_of_one_agent(tmp_path: Path, no_orphans: list[str]) -> None:
    sc = short("hexagon", "run.duration_s=8", "world.command_timeout_s=0.2")
    fleet = Fleet(sc, tmp_path / "kill.mcap")
    no_orphans.append(fleet.run_id)
    fleet.start()
    wait_for(lambda: pid_of(fleet.run_id, "agent") is not None, 60, "agent processes")
    time.sleep(0.5)
    wait_for(lambda: (tmp_path / "kill.mcap").exists(), 60, "the log")
    time.sleep(3.0)  # well into the run
    pid = pid_of(fleet.run_id, "--id", "2")
    assert pid is not None
    os.kill(pid, signal.SIGKILL)
    killed_at = time.time_ns()
    res = fleet.join(120)
    assert [(f.role, f.exit_code) for f in res.failures] == [("agent/2", -9)]
    assert res.stop_reason == "end of run"  # --on-failure continue: the run goes on
    assert finished(res.out)
    log = read_log(res.out)
    faults = [e for e in log.events if e["kind"] == "fault" and e["robot"] == 2]
    assert len(faults) == 1, log.events
    t0 = log.info["t0_ns"]
    t_fault = faults[0]["t"]
    assert (killed_at - t0) * 1e-9 < t_fault < (killed_at - t0) * 1e-9 + 0.6
    assert log.truth.t[-1] == pytest.approx(8.0, abs=0.05)
    # input zeroed: from the fault on, robot 2 is a free damped mass, x(t) = x(tf) e^{-a (t - tf)}
    a = sc.robot.damping
    after = log.truth.t > t_fault + 0.05
    t, x = log.truth.t[after], log.truth.x[after, 2]
    predicted = x[0] * np.exp(-a * (t - t[0]))[:, None]
    assert np.allclose(x, predicted, atol=1e-6)
    # the others kept ticking to the end
    for i in (0, 1, 3, 4, 5):
        assert log.diag[i].t[-1] > 7.5


def test_on_failure_abort_stops_the_run(tmp_path: Path, no_orphans: list[str]) -> None:
    fleet = Fleet(
        short("hexagon", "run.duration_s=30"), tmp_path / "abort.mcap", on_failure="abort"
    )
    no_orphans.append(fleet.run_id)
    fleet.start()
    wait_for(lambda: (tmp_path / "abort.mcap").exists(), 60, "the log")
    time.sleep(1.5)
    pid = pid_of(fleet.run_id, "--id", "4")
    assert pid is not None
    os.kill(pid, signal.SIGKILL)
    res = fleet.join(60)
    assert res.stop_reason.startswith("aborted")
    assert "agent/4 exited with code -9" in res.stop_reason
    assert finished(res.out)
    log = read_log(res.out)
    assert log.truth.t[-1] < 15.0
    assert any(e["kind"] == "stop" and "aborted" in e["detail"] for e in log.events)


def _garbage(keys: Keys) -> list[tuple[str, bytes]]:
    def v(d: dict[str, object]) -> bytes:
        packed: bytes = msgpack.packb({"v": WIRE_VERSION, **d})
        return packed

    nan_state = v({"robot": 1, "tick": 0, "stamp_ns": 1, "z": [math.nan, 0.0], "x": [0.0, 0.0]})
    unknown = v({"robot": 99, "tick": 0, "stamp_ns": 1, "z": [0.0, 0.0], "x": [0.0, 0.0]})
    wrong = v({"robot": "one", "tick": 0, "stamp_ns": 1, "z": [0.0], "x": None})
    huge = b"\x00" * (MAX_MESSAGE_BYTES + 10)
    junk = b"\xc1\xff not msgpack"
    old = msgpack.packb({"v": 0, "robot": 1})
    out = []
    for key in (
        keys.odom,
        keys.state(1),
        keys.link(0, 1),
        keys.cmd(1),
        keys.diag(1),
        keys.netem_events(0),
        keys.stats("agent/1"),
        keys.start,
        keys.stop,
    ):
        for payload in (junk, huge, old, nan_state, unknown, wrong):
            out.append((key, payload))
    return out


def test_malformed_messages_on_every_topic(tmp_path: Path, no_orphans: list[str]) -> None:
    port = free_port()
    run_id = new_run_id()
    keys = Keys(run_id)
    fleet = Fleet(
        short("hexagon", "run.duration_s=6"),
        tmp_path / "junk.mcap",
        listen=f"tcp/127.0.0.1:{port}",
        run_id=run_id,
    )
    no_orphans.append(run_id)
    progress: list[bytes] = []
    fleet.start()
    wait_for(lambda: pid_of(run_id, "world") is not None, 60, "the world")

    def connect() -> zenoh.Session:
        deadline = time.monotonic() + 60
        while True:
            try:
                return zenoh.open(client_config(f"tcp/127.0.0.1:{port}"))
            except zenoh.ZError:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.1)

    with connect() as s:
        sub = s.declare_subscriber(
            keys.progress, lambda sample: progress.append(sample.payload.to_bytes())
        )
        wait_for(lambda: len(progress) > 2, 60, "the run to start")
        for _ in range(3):
            for key, payload in _garbage(keys):
                # BLOCK: under DROP the 1 MiB messages would crowd out their neighbours
                s.put(key, payload, congestion_control=zenoh.CongestionControl.BLOCK)
            time.sleep(0.2)
        sub.undeclare()  # type: ignore[no-untyped-call]
    res = fleet.join(120)
    assert res.failures == [] and res.stop_reason == "end of run"
    assert finished(res.out)
    log = read_log(res.out)
    invalid = {role: c.get("invalid", {}) for role, c in log.stats.items()}
    world = invalid["world"]
    for topic in ("cmd/*", "diag/*", "netem/events/*", "stats/agent/*"):
        assert world.get(topic, 0) >= 3 * 6, (topic, world)
    # odom is a keep-newest ring of one drained at each tick: garbage is usually replaced
    # by the next world step (1 ms) before the agent looks, so it may never be counted;
    # what matters is that no garbage state reached a controller
    assert np.isfinite(log.truth.z).all() and np.isfinite(log.truth.x).all()
    assert all(np.isfinite(d.u).all() for d in log.diag.values())
    assert invalid["agent/1"].get("link/*/*", 0) >= 3 * 6
    assert invalid["netem/0"].get("state/*", 0) >= 3 * 6
    for role in ("world", "netem/0", "agent/0"):
        assert invalid[role].get("ctl/start", 0) >= 3 * 6
        assert invalid[role].get("ctl/stop", 0) >= 3 * 6
    report = analyze(log)
    assert report["messages"]["invalid"] >= sum(sum(v.values()) for v in invalid.values())
    assert log.truth.t[-1] == pytest.approx(6.0, abs=0.05)


def test_sigint_leaves_a_finished_log(tmp_path: Path, no_orphans: list[str]) -> None:
    run_id = new_run_id()
    no_orphans.append(run_id)
    out = tmp_path / "int.mcap"
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "delayfleet.launch",
            "run",
            "hexagon",
            "--set",
            "run.duration_s=60",
            "--out",
            str(out),
            "--run-id",
            run_id,
            "--quiet",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )
    try:
        wait_for(lambda: out.exists() and out.stat().st_size > 2000, 90, "the log to grow")
        time.sleep(1.0)
        proc.send_signal(signal.SIGINT)
        stdout, stderr = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, stderr.decode()
    assert b"interrupted" in stderr
    assert finished(out)
    log = read_log(out)
    assert not log.recovered
    assert log.truth.t[-1] < 30.0
    stops = [e for e in log.events if e["kind"] == "stop"]
    assert stops and "interrupted" in stops[-1]["detail"]
    assert b"formation" in stdout  # the analysis summary was printed
    assert processes_of(run_id) == []


def test_two_runs_at_once_do_not_interfere(tmp_path: Path, no_orphans: list[str]) -> None:
    hexagon = Fleet(short("hexagon", "run.duration_s=5"), tmp_path / "a.mcap")
    triangle = Fleet(
        short(
            "hexagon",
            "run.duration_s=5",
            "run.name=triangle",
            "formation.points=[[0.0, 0.3], [-0.26, -0.15], [0.26, -0.15]]",
            "start.random.box=[[-1.0, -1.0], [1.0, 1.0]]",
            "netem.link=[]",
            "control.rate_hz=25",
        ),
        tmp_path / "b.mcap",
    )
    no_orphans.extend([hexagon.run_id, triangle.run_id])
    hexagon.start()
    triangle.start()
    ra, rb = hexagon.join(150), triangle.join(150)
    assert ra.endpoint != rb.endpoint
    for res, robots, rate in ((ra, 6, 50.0), (rb, 3, 25.0)):
        assert res.failures == []
        log = read_log(res.out)
        assert log.robots == robots
        assert sorted(log.diag) == list(range(robots))
        for i, dg in log.diag.items():
            # one run's ticks only: about duration * rate, never the other fleet's too
            assert 0.9 * 5 * rate <= len(dg) <= 5 * rate + 1, (i, len(dg))
        invalid = sum(sum(c.get("invalid", {}).values()) for c in log.stats.values())
        assert invalid == 0
        with open(res.out, "rb") as f:
            info = next(
                json.loads(m.data)
                for _, ch, m in make_reader(f).iter_messages(topics=["/run/info"])
            )
        assert info["scenario"]["run"]["name"] == ("hexagon" if robots == 6 else "triangle")


def test_kill_minus_9_of_the_world_leaves_a_recoverable_log(
    tmp_path: Path, no_orphans: list[str]
) -> None:
    fleet = Fleet(short("hexagon", "run.duration_s=30"), tmp_path / "world.mcap")
    no_orphans.append(fleet.run_id)
    fleet.start()
    wait_for(lambda: (tmp_path / "world.mcap").exists(), 60, "the log")
    time.sleep(3.0)
    pid = pid_of(fleet.run_id, "world")
    assert pid is not None
    os.kill(pid, signal.SIGKILL)
    res = fleet.join(60)
    assert ("world", -9) in [(f.role, f.exit_code) for f in res.failures]
    assert (
        res.workdir is not None and (res.workdir / "world.stderr").exists()
    )  # kept for the post-mortem
    assert not finished(res.out)
    log = read_log(res.out)
    assert log.recovered and log.recovery_note
    # chunks are flushed every 0.5 s: at most about a second is lost
    assert 1.0 < log.truth.t[-1] < 3.5
    assert sorted(log.diag) == list(range(6))
    report = analyze(log)
    assert report["recovered"] is True
