"""Faults a fleet must survive: a robot killed mid-run, garbage on every topic, Ctrl-C,
and a second run on the same machine."""

from __future__ import annotations

import contextlib
import functools
import json
import math
import os
import re
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest
import zenoh
from mcap.exceptions import McapError
from mcap.reader import make_reader
from numpy.typing import NDArray

from delayfleet.analysis.reader import read_log
from delayfleet.analysis.report import analyze
from delayfleet.bus import LIMITS, client_config, free_port, open_router
from delayfleet.errors import WireError
from delayfleet.keys import Keys, new_run_id
from delayfleet.launch.fleet import sweep_work_folders
from delayfleet.wire import WIRE_VERSION, ProgressMsg, StartMsg
from tests.fleet.conftest import (
    Fleet,
    may_use_realtime,
    pid_of,
    processes_of,
    remote_agent_cmd,
    short,
    signal_role_at,
)
from tests.fleet.flooder import spawn as spawn_flooder

pytestmark = pytest.mark.timeout(180)

# These tests are about faults, not about the filter: the hexagon (qp2) with a formation
# gain 20 times lower, which a fleet starved of CPU cannot drive away (the same choice as
# the hostile-value tests below). speed_clip without the state prediction diverges when
# its odometry is two periods old (tests/test_science.py), as it was when two fleets
# started at once on 2 cores (odometry ages of 25 to 75 ms); the default gain with qp2
# diverged at odometry ages of ~100 ms on a machine at load 6.
STEADY = "formation.gain=0.05"


# the world's recorder closes its open chunk and hands it to the OS at its first write
# 0.5 s or more after the previous flush (README, "chunks are flushed every 0.5 s")
FLUSH_EVERY_S = 0.5


def connect(port: int, timeout_s: float = 60.0) -> zenoh.Session:
    """A client session to the launcher's router (retried while the router comes up)."""
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            return zenoh.open(client_config(f"tcp/127.0.0.1:{port}"))
        except zenoh.ZError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.1)


def commands_of(path: Path, robot: int) -> list[tuple[float, int]]:
    """(receive time at the world [s since t0], sender stamp [ns]) of every command of
    ``robot`` the world recorded."""
    st = path.stat()
    return list(_receipts(str(path), st.st_mtime_ns, st.st_size).get(robot, ()))


@functools.lru_cache(maxsize=4)
def _receipts(path: str, mtime_ns: int, size: int) -> dict[int, tuple[tuple[float, int], ...]]:
    """Every robot's commands as commands_of gives them, read in one pass (the flood tests
    ask for many windows of one log); keyed on the file's mtime and size as well."""
    del mtime_ns, size  # the cache key only
    out: dict[int, list[tuple[float, int]]] = {}
    with open(path, "rb") as f:
        for _, ch, m in make_reader(f).iter_messages():
            parts = ch.topic.split("/")  # /robot/<i>/cmd
            if len(parts) == 4 and parts[1] == "robot" and parts[3] == "cmd":
                out.setdefault(int(parts[2]), []).append((json.loads(m.data)["t"], m.publish_time))
    return {i: tuple(v) for i, v in out.items()}


def finished(path: Path) -> bool:
    """True if the MCAP file has its summary (the writer finished it)."""
    with open(path, "rb") as f:
        try:
            return make_reader(f).get_summary() is not None
        except McapError:  # a killed writer leaves no footer, maybe a torn record
            return False


# the launcher's word of a child's exit reaches the world within this [s] unless the
# machine is loaded enough to stall the world (measured: the zeroing 42 ms after the last
# command when the word was stamped 40 ms after it; a word stamped 76 ms after it on a
# loaded machine)
WORD_MARGIN_S = 0.1


def test_kill_minus_9_of_one_agent(tmp_path: Path, no_orphans: list[str]) -> None:
    sc = short("hexagon", STEADY, "run.duration_s=8", "world.command_timeout_s=0.2")
    fleet = Fleet(sc, tmp_path / "kill.mcap")
    no_orphans.append(fleet.run_id)
    fleet.start()
    fleet.wait_run_time(3.0)  # well into the run
    pid = pid_of(fleet.run_id, "--id", "2")
    assert pid is not None
    os.kill(pid, signal.SIGKILL)
    killed_at = time.time_ns()
    res = fleet.join(120)
    assert [(f.role, f.exit_code) for f in res.failures] == [("agent/2", -9)]
    assert res.stop_reason == "end of run"  # --on-failure continue: the run goes on
    assert finished(res.out)
    log = read_log(res.out)
    cmds = commands_of(res.out, 2)
    assert cmds
    assert max(stamp for _, stamp in cmds) <= killed_at  # nothing sent after the kill
    t_last_cmd = max(t for t, _ in cmds)
    # the fault that zeroed robot 2's input is its last fault/recovered event (an earlier
    # pair could come from a stall of a niced agent on a loaded machine)
    marks = [e for e in log.events if e["robot"] == 2 and e["kind"] in ("fault", "recovered")]
    assert marks and marks[-1]["kind"] == "fault", log.events
    t_fault = marks[-1]["t"]
    # The world core zeroes a robot's input exactly command_timeout_s after the last command
    # it received from that robot (it integrates piecewise to that instant), however late
    # the world's steps are: both times are the world's own receive times in the log; or
    # earlier, once the launcher's word of the agent's exit has come (its child_exit event):
    # from that instant, or from when the world took the word if that came later.
    timeout_s = sc.world.command_timeout_s
    (exit_event,) = [e for e in log.events if e["kind"] == "child_exit" and e["robot"] == 2]
    print(
        f"robot 2 zeroed {t_fault - t_last_cmd:.3f} s after its last command (its exit "
        f"stamped {exit_event['t'] - t_last_cmd:.3f} s after it; timeout {timeout_s} s)"
    )
    # The word must win when it had time to: stamped WORD_MARGIN_S before the timeout and
    # no world stall in between (a stall, or a word slower than the margin on a loaded
    # machine, lets the timeout come first: then either is right).
    word_s, deadline_s = exit_event["t"], t_last_cmd + timeout_s
    stalls = [
        e for e in log.events if e["kind"] == "stall" and word_s - 0.5 <= e["t"] <= deadline_s
    ]
    if word_s + WORD_MARGIN_S < deadline_s and not stalls:
        assert t_fault < deadline_s - 1e-6, (word_s, t_fault, deadline_s)
    if t_fault < deadline_s - 1e-6:
        assert "its agent's process ended, code -9" in marks[-1]["detail"]
        assert t_fault >= word_s - 1e-6
    else:
        assert t_fault == pytest.approx(deadline_s, abs=1e-6)
    assert log.truth.t[-1] == pytest.approx(8.0, abs=0.05)
    # input zeroed: from the fault on, robot 2 is a free damped mass, x(t) = x(tf) e^{-a (t - tf)}
    a = sc.robot.damping
    after = log.truth.t > t_fault + 0.05
    t, x = log.truth.t[after], log.truth.x[after, 2]
    predicted = x[0] * np.exp(-a * (t - t[0]))[:, None]
    assert np.allclose(x, predicted, atol=1e-6)
    # the others kept ticking after robot 2 was gone
    for i in (0, 1, 3, 4, 5):
        assert log.diag[i].t[-1] > t_fault


def test_a_remote_robot_lost_mid_run_is_a_failed_child(
    tmp_path: Path, no_orphans: list[str]
) -> None:
    """A remote agent is not the launcher's process: when it dies (its host, its process
    or the network lost) only its liveliness token goes. Gone longer than the grace (here
    2 s, FleetOptions.remote_grace_s; REMOTE_GRACE_S = 15 s by default), it is a failed
    child, as a local agent's death is: exit code 1, a child_exit event (a trial's remote
    robot killed mid-run left exit 0, 'complete', 'dead children 0')."""
    overrides = (STEADY, "run.duration_s=9")
    port = free_port()
    fleet = Fleet(
        short("hexagon", *overrides),
        tmp_path / "lost.mcap",
        listen=f"tcp/127.0.0.1:{port}",
        remote_agents=frozenset({5}),
        insecure=True,
        remote_grace_s=2.0,
    )
    no_orphans.append(fleet.run_id)
    fleet.start()
    cmd = remote_agent_cmd(fleet.run_id, port, 5, overrides)
    remote = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        fleet.wait_run_time(1.5)
        remote.kill()  # the other host is gone, at once
        remote.wait(30)
        res = fleet.join(120)
    finally:
        if remote.poll() is None:
            remote.kill()
            remote.wait()
    ((role, code, lost_s),) = [(f.role, f.exit_code, f.lost_s) for f in res.failures]
    assert (role, code) == ("agent/5", None) and lost_s is not None and lost_s > 2.0
    assert (res.outcome, res.exit_code) == ("failed children", 1), res.stop_reason
    assert res.stop_reason == "end of run"  # --on-failure continue: the run went on
    log = read_log(res.out)
    (lost,) = [e for e in log.events if e["kind"] == "child_exit"]
    assert (lost["robot"], lost["detail"]) == (
        5,
        f"agent/5 was lost (no liveliness for {lost_s:g} s)",
    )
    assert 1.5 <= lost["t"] <= 9.0  # stamped when its token went (the kill, ~1.5 s)
    report = analyze(log)
    assert report["run"]["outcome"] == "failed children"


def test_on_failure_abort_stops_the_run(tmp_path: Path, no_orphans: list[str]) -> None:
    fleet = Fleet(
        short("hexagon", STEADY, "run.duration_s=30"), tmp_path / "abort.mcap", on_failure="abort"
    )
    no_orphans.append(fleet.run_id)
    fleet.start()
    t_before_kill = fleet.wait_run_time(1.5)
    pid = pid_of(fleet.run_id, "--id", "4")
    assert pid is not None
    os.kill(pid, signal.SIGKILL)
    res = fleet.join(60)
    assert res.stop_reason.startswith("aborted")
    assert "agent/4 exited with code -9" in res.stop_reason
    assert finished(res.out)
    log = read_log(res.out)
    stops = [e for e in log.events if e["kind"] == "stop" and "aborted" in e["detail"]]
    assert stops, log.events
    # the launcher aborts when it sees the child gone and the world stops on ctl/stop: after
    # the kill and before the scheduled end (how soon depends on the load, so no bound)
    assert t_before_kill <= stops[0]["t"] < fleet.scenario.run.duration_s
    assert log.truth.t[-1] < fleet.scenario.run.duration_s


HUGE = 100 << 10  # [bytes]
KINDS = 6  # kinds of garbage per key (_garbage)


def _reaching(topic: str) -> int:
    """How many of the kinds of garbage reach a role subscribed to ``topic``: the router
    drops the huge one where the topic's limit is smaller (delayfleet.bus.size_filters)."""
    limit = LIMITS[topic].max_bytes if topic in LIMITS else None
    return KINDS - (limit is not None and limit < HUGE)


def _garbage(keys: Keys) -> list[tuple[str, bytes]]:
    def v(d: dict[str, object]) -> bytes:
        packed: bytes = msgpack.packb({"v": WIRE_VERSION, **d})
        return packed

    nan_state = v({"robot": 1, "tick": 0, "stamp_ns": 1, "z": [math.nan, 0.0], "x": [0.0, 0.0]})
    unknown = v({"robot": 99, "tick": 0, "stamp_ns": 1, "z": [0.0, 0.0], "x": [0.0, 0.0]})
    wrong = v({"robot": "one", "tick": 0, "stamp_ns": 1, "z": [0.0], "x": None})
    # over the per-topic size limits (4 to 64 KiB) and under the transport's (256 KiB, which
    # refuses larger messages before any role sees them): the router drops it on the
    # topics it limits (no role sees it); on the others the role drops and counts it
    huge = b"\x00" * HUGE
    junk = b"\xc1\xff not msgpack"
    old = msgpack.packb({"v": 0, "robot": 1})
    out = []
    for key in (
        keys.odom,
        keys.odom_of(1),
        keys.state(1),
        keys.link(0, 1),
        keys.inbox(1),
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
        short("hexagon", STEADY, "run.duration_s=6"),
        tmp_path / "junk.mcap",
        listen=f"tcp/127.0.0.1:{port}",
        run_id=run_id,
        # garbage from a peer the ACL would have let in: decoding is what is tested here
        # (tests/fleet/test_security.py tests that a stranger gets nowhere)
        insecure=True,
    )
    no_orphans.append(run_id)
    fleet.start()
    fleet.wait_run_time(0.5)  # every role is past t0 and listening
    with connect(port) as s:
        for _ in range(3):
            for key, payload in _garbage(keys):
                # BLOCK: under DROP the 1 MiB messages would crowd out their neighbours
                s.put(key, payload, congestion_control=zenoh.CongestionControl.BLOCK)
            time.sleep(0.2)  # pacing: three separate bursts, not a synchronization
    sent_by = fleet.run_time()
    assert sent_by is not None
    # the counts below need the roles to receive it all while they run (they publish their
    # counters until the end): a machine too slow for that shows here, not as a bad count
    assert sent_by < fleet.scenario.run.duration_s - 1.0, f"garbage sent only by t = {sent_by}"
    res = fleet.join(120)
    assert res.failures == [] and res.stop_reason == "end of run"
    assert finished(res.out)
    log = read_log(res.out)
    invalid = {role: c.get("invalid", {}) for role, c in log.stats.items()}
    world = invalid["world"]
    # counters are named after the subscription's pattern, never after the sender's key
    for topic in ("cmd/*", "diag/*", "netem/events/*", "stats/**"):
        assert world.get(topic, 0) >= 3 * _reaching(topic), (topic, world)
    # odom is a keep-newest ring of one drained at each tick: garbage is usually replaced
    # by the next world step (1 ms) before the agent looks, so it may never be counted;
    # what matters is that no garbage state reached a controller
    assert np.isfinite(log.truth.z).all() and np.isfinite(log.truth.x).all()
    assert all(np.isfinite(d.u).all() for d in log.diag.values())
    assert invalid["agent/1"].get("link/*/*", 0) >= 3 * _reaching("link/*/*")
    assert invalid["agent/1"].get("inbox/*", 0) >= 3 * _reaching("inbox/*")
    assert invalid["netem/0"].get("state/*", 0) >= 3 * _reaching("state/*")
    for role in ("world", "netem/0", "agent/0"):
        assert invalid[role].get("ctl/start", 0) >= 3 * KINDS
        assert invalid[role].get("ctl/stop", 0) >= 3 * KINDS
    report = analyze(log)
    assert report["messages"]["invalid"] >= sum(sum(v.values()) for v in invalid.values())
    assert log.truth.t[-1] == pytest.approx(6.0, abs=0.05)


def _reap(proc: subprocess.Popen[bytes]) -> None:
    """Kill ``proc`` if it still runs (a test that failed before it ended) and collect it."""
    if proc.poll() is None:
        proc.kill()
        proc.communicate()


def _cli_run(run_id: str, port: int, out: Path, duration_s: float) -> subprocess.Popen[bytes]:
    """``delayfleet run`` as a user starts it, in a child process (insecure: the test
    watches the run's progress with a plain client)."""
    return subprocess.Popen(
        [
            sys.executable,
            "-m",
            "delayfleet.launch",
            "run",
            "hexagon",
            "--set",
            f"run.duration_s={duration_s}",
            "--set",
            STEADY,
            "--out",
            str(out),
            "--run-id",
            run_id,
            "--listen",
            f"tcp/127.0.0.1:{port}",
            "--quiet",
            "--insecure",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )


def _cli_started(
    no_orphans: list[str], out: Path, duration_s: float
) -> tuple[str, Keys, int, subprocess.Popen[bytes]]:
    """(run id, its keys, the router's port, the process) of a run started as a user
    starts it (:func:`_cli_run`) on a free port, its processes checked by ``no_orphans``."""
    run_id = new_run_id()
    port = free_port()
    no_orphans.append(run_id)
    return run_id, Keys(run_id), port, _cli_run(run_id, port, out, duration_s)


def _wait_run_time(port: int, keys: Keys, t_s: float) -> None:
    """Block until the world reports run time >= t_s on the run's own progress key
    (bounded: 90 s, start-up included)."""
    reached = threading.Event()

    def on_progress(sample: zenoh.Sample) -> None:
        with contextlib.suppress(WireError):
            if ProgressMsg.decode(sample.payload.to_bytes(), 6).t >= t_s:
                reached.set()

    with connect(port, timeout_s=90) as s:
        sub = s.declare_subscriber(keys.progress, on_progress)
        assert reached.wait(90), f"the run never reached t = {t_s} s"
        sub.undeclare()  # type: ignore[no-untyped-call]


def test_kill_minus_9_of_the_launcher_leaves_no_orphans(
    tmp_path: Path, no_orphans: list[str]
) -> None:
    """Children check every 0.25 s that the launcher's process lives: after its SIGKILL
    every child of the run is gone within seconds (bounded polling, no sleep-and-hope)."""
    run_id = new_run_id()
    port = free_port()
    no_orphans.append(run_id)
    proc = _cli_run(run_id, port, tmp_path / "orphans.mcap", 60)
    try:
        _wait_run_time(port, Keys(run_id), 1.0)
        assert len(processes_of(run_id)) >= 8  # the launcher, a world, a relay, six agents
        proc.kill()
        proc.communicate(timeout=30)
        deadline = time.monotonic() + 30
        while processes_of(run_id) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert processes_of(run_id) == []
        # its work folder outlives it; the next launcher (here: its sweep) removes it
        left = list(Path(tempfile.gettempdir()).glob(f"delayfleet-{run_id}-*"))
        assert len(left) == 1
        assert left[0] in sweep_work_folders()
        assert not left[0].exists()
    finally:
        _reap(proc)


@pytest.mark.parametrize("twice", [False, True], ids=["once", "twice"])
def test_sigint_leaves_a_finished_log(tmp_path: Path, no_orphans: list[str], twice: bool) -> None:
    """Ctrl-C in a run: exit 130, the log finished with a stop event saying so, the summary
    printed, nothing left running; pressed twice (0.3 s apart, while the launcher stops its
    children), the same (the second one cut the stop short: children unwaited for, and the
    command said the run had not started beside a log of 760 kB)."""
    out = tmp_path / "int.mcap"
    run_id, keys, port, proc = _cli_started(no_orphans, out, 60)
    try:
        _wait_run_time(port, keys, 1.0)  # on what the run says: 1 s of run time
        proc.send_signal(signal.SIGINT)
        if twice:
            time.sleep(0.3)  # the user's second press, not a wait for anything
            proc.send_signal(signal.SIGINT)
        stdout, stderr = proc.communicate(timeout=30)
    finally:
        _reap(proc)
    assert proc.returncode == 130, stderr.decode()  # README, "Exit codes": interrupted
    assert b"interrupted" in stderr
    assert finished(out)
    log = read_log(out)
    assert not log.recovered
    # interrupted after t = 1 s (the world had recorded up to there) and before the end
    assert 1.0 - 1.0 / log.scenario["world"]["record_hz"] <= log.truth.t[-1] < 60.0
    stops = [e for e in log.events if e["kind"] == "stop"]
    assert stops and "interrupted" in stops[-1]["detail"]
    assert b"formation" in stdout  # the analysis summary was printed
    assert b"while starting" not in stderr and b"Traceback" not in stderr, stderr.decode()
    assert processes_of(run_id) == []


def test_sigint_after_the_runs_end_leaves_it_complete(
    tmp_path: Path, no_orphans: list[str]
) -> None:
    """Ctrl-C once the run has reached its end, while the world settles and closes its
    log (~0.4 s): the run is whole, exit 0, and the launcher says the signal was held
    (it said "interrupted", exit 130, beside a log whose stop is "end of run"). The
    launcher holds signals from the end on (a timer at the end, and its wait loop): the
    signal is sent once the world's own report of the end has reached the test. The
    condition: the world was still running when the signal was sent (else the signal came
    in the launcher's own shutdown, where it is held too, and the window was not met)."""
    out = tmp_path / "end.mcap"
    run_id, keys, port, proc = _cli_started(no_orphans, out, 3)
    try:
        _wait_run_time(port, keys, 3.0)  # the world's progress at the end itself
        world_alive = pid_of(run_id, "world") is not None
        proc.send_signal(signal.SIGINT)
        _, stderr = proc.communicate(timeout=60)
    finally:
        _reap(proc)
    assert proc.returncode == 0, stderr.decode()
    assert finished(out)
    stops = [e["detail"] for e in read_log(out).events if e["kind"] == "stop"]
    assert stops == ["end of run"]
    assert b"interrupted" not in stderr, stderr.decode()
    if not world_alive:
        pytest.skip("the world had left before the signal: its settling window was not met")
    assert b"SIGINT came as the run ended: held until its log was closed" in stderr


_HOLD_DRIVER = """
import json, sys
from pathlib import Path
from delayfleet.launch.fleet import FleetOptions, run_fleet
from delayfleet.scenario import load_scenario
out, run_id, port, hold = sys.argv[1:5]
sc = load_scenario("hexagon", ["run.duration_s=3", "formation.gain=0.05"])
opts = FleetOptions(out=Path(out), run_id=run_id, listen=f"tcp/127.0.0.1:{port}",
                    insecure=True, end_hold_s=float(hold))
r = run_fleet(sc, opts)
print(json.dumps({"outcome": r.outcome, "stop": r.stop_reason, "held": list(r.held_signals)}))
"""


def _run_end_ns(port: int, keys: Keys) -> int:
    """The run's end [ns, host clock], from the launcher's repeated start message."""
    got: list[int] = []
    heard = threading.Event()

    def on_start(sample: zenoh.Sample) -> None:
        with contextlib.suppress(WireError):
            got.append(StartMsg.decode(sample.payload.to_bytes(), 6).end_ns)
            heard.set()

    with connect(port, timeout_s=30) as s:
        sub = s.declare_subscriber(keys.start, on_start)
        assert heard.wait(30), "no start message"
        sub.undeclare()  # type: ignore[no-untyped-call]
    return got[0]


def test_a_signal_after_the_end_acts_once_the_hold_is_over_if_the_world_is_not_done(
    tmp_path: Path, no_orphans: list[str]
) -> None:
    """Signals are held from the run's end while the world closes its log, for at most
    FleetOptions.end_hold_s (here 1 s): a world that is not done by then (here stopped by
    SIGSTOP during the run) no longer shields the launcher. The SIGINT sent after the end
    acts once the hold is over: interrupted, and the launcher ends (within its shutdown's
    graces: it kills the stopped world). Before, every signal was held for as long as the
    world lived: only SIGKILL stopped the launcher. Run through the API in a process of its
    own, whose main thread takes the signals."""
    run_id, port = new_run_id(), free_port()
    no_orphans.append(run_id)
    keys = Keys(run_id)
    out = tmp_path / "hold.mcap"
    cmd = [sys.executable, "-c", _HOLD_DRIVER, str(out), run_id, str(port), "1.0"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    world = None
    try:
        _wait_run_time(port, keys, 1.0)
        end_ns = _run_end_ns(port, keys)
        world = pid_of(run_id, "world")
        assert world is not None
        os.kill(world, signal.SIGSTOP)
        while time.time_ns() < end_ns + 300_000_000:  # the host clock past the end
            time.sleep(0.05)
        sent = time.monotonic()
        proc.send_signal(signal.SIGINT)
        stdout, stderr = proc.communicate(timeout=60)
        took = time.monotonic() - sent
    finally:
        if world is not None:
            with contextlib.suppress(ProcessLookupError):
                os.kill(world, signal.SIGCONT)
        _reap(proc)
    assert proc.returncode == 0, stderr.decode()
    res = json.loads(stdout.decode().strip().splitlines()[-1])
    assert (res["outcome"], res["stop"], res["held"]) == (
        "interrupted",
        "interrupted (SIGINT)",
        [],
    ), res
    # held until the hold was over: 1 s from the end, which was 0.3 s before the signal
    assert took >= 0.6, took


_END_DRIVER = """
import json, sys
from pathlib import Path
from delayfleet.launch.fleet import FleetOptions, run_fleet
from delayfleet.scenario import load_scenario
out, run_id, port = sys.argv[1:4]
sc = load_scenario("hexagon", ["run.duration_s=3", "formation.gain=0.05",
                               "control.rate_hz=5", "world.command_timeout_s=1"])
opts = FleetOptions(out=Path(out), run_id=run_id, listen=f"tcp/127.0.0.1:{port}",
                    insecure=True)
r = run_fleet(sc, opts)
print(json.dumps({"outcome": r.outcome, "failures": [f.role for f in r.failures]}))
"""


def _exited(pid: int) -> bool:
    """Whether process ``pid`` has ended (gone, or a zombie its parent has not reaped)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] == "Z"
    except OSError:
        return True


def test_every_agent_stays_until_the_runs_end(tmp_path: Path, no_orphans: list[str]) -> None:
    """At 5 Hz an agent's last tick comes up to 200 ms before the run's end. It left then,
    and a launcher poll in between (before the end, no stop heard yet) judged its exit 0 a
    failed child: "agent/0 exited with code 0", a CI flake at 25 Hz. Every agent now stays
    until the end: all six are running 40 ms before it. The condition: the check was made
    before the end (on a machine too loaded for that the test is skipped)."""
    run_id, port = new_run_id(), free_port()
    no_orphans.append(run_id)
    keys = Keys(run_id)
    cmd = [sys.executable, "-c", _END_DRIVER, str(tmp_path / "end.mcap"), run_id, str(port)]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        _wait_run_time(port, keys, 1.0)
        end_ns = _run_end_ns(port, keys)
        agents = {i: pid_of(run_id, "--id", str(i)) for i in range(6)}
        assert None not in agents.values(), agents
        while time.time_ns() < end_ns - 40_000_000:
            time.sleep(0.002)
        gone = [i for i, pid in agents.items() if pid is not None and _exited(pid)]
        checked_ns = time.time_ns()
        stdout, stderr = proc.communicate(timeout=60)
    finally:
        _reap(proc)
    assert proc.returncode == 0, stderr.decode()
    res = json.loads(stdout.decode().strip().splitlines()[-1])
    assert res == {"outcome": "complete", "failures": []}, res
    if checked_ns >= end_ns:
        pytest.skip(f"the check came {(checked_ns - end_ns) * 1e-6:.1f} ms after the end")
    assert gone == [], f"agents {gone} had left before the run's end"


def test_a_dead_child_is_said_while_the_run_goes_on(tmp_path: Path, no_orphans: list[str]) -> None:
    """kill -9 of an agent at 1 s of a 6 s run: the command names it as soon as the
    launcher sees it, with the run time then (it was named only after the run's end, a
    minute late in a 60 s run), and the run goes on to its end (exit 1)."""
    run_id, keys, port, proc = _cli_started(no_orphans, tmp_path / "dead.mcap", 6)
    try:
        _wait_run_time(port, keys, 1.0)
        agent = pid_of(run_id, "--id", "2")
        assert agent is not None
        os.kill(agent, signal.SIGKILL)
        _, stderr = proc.communicate(timeout=90)
    finally:
        _reap(proc)
    assert proc.returncode == 1, stderr.decode()
    text = stderr.decode()
    said = re.search(r"child: agent/2 exited with code -9 \(the run at ([0-9.]+) s\)", text)
    assert said is not None, text
    assert 1.0 <= float(said.group(1)) < 6.0  # said during the run
    assert said.start() < text.index("run hexagon (qp2):")  # before the end's summary


def test_sigint_as_the_roles_are_spawned_exits_130_says_so_and_leaves_nothing(
    tmp_path: Path, no_orphans: list[str]
) -> None:
    """Ctrl-C as soon as the launcher says it is starting its processes (on what it says,
    its "starting" line), before any role is ready: exit 130 with a word of it and no log,
    whichever instant the signal lands at (before the launcher takes signals over it
    ended silently with 130; after, roles not ready yet never hear ctl/stop and are
    terminated after NOT_READY_GRACE_S, not two STOP_GRACE_S); nothing left running."""
    run_id = new_run_id()
    no_orphans.append(run_id)
    out = tmp_path / "spawned.mcap"
    proc = subprocess.Popen(
        [sys.executable, "-m", "delayfleet.launch", "run", "hexagon", "--set",
         "run.duration_s=10", "--out", str(out), "--run-id", run_id, "--listen",
         f"tcp/127.0.0.1:{free_port()}"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE,
    )  # fmt: skip
    try:
        assert proc.stderr is not None
        first = proc.stderr.readline()
        assert b"starting" in first, first
        proc.send_signal(signal.SIGINT)
        _, rest = proc.communicate(timeout=60)
    finally:
        _reap(proc)
    stderr = first + rest
    assert proc.returncode == 130, stderr.decode()
    assert b"no log: the run was stopped before it started" in stderr, stderr.decode()
    assert b"Traceback" not in stderr and b"exited with code" not in stderr, stderr.decode()
    assert not out.exists()
    assert processes_of(run_id) == []


def test_sigint_during_start_up_exits_130_and_leaves_no_log(
    tmp_path: Path, no_orphans: list[str]
) -> None:
    """Ctrl-C while the roles start (on what the run says: the world's liveliness token,
    declared once its recorder is open, before any t0): exit code 130, and the log the
    world had opened holds no run, so it is removed (it once stayed behind as 306 bytes
    without /run/info, and the launcher exited 2 failing to summarise it). Should the run
    have passed t0 by the time the signal lands, its log must be a finished one instead."""
    run_id = new_run_id()
    keys = Keys(run_id)
    port = free_port()
    no_orphans.append(run_id)
    out = tmp_path / "early.mcap"
    proc = _cli_run(run_id, port, out, 60)
    world_alive = threading.Event()

    def on_alive(sample: zenoh.Sample) -> None:
        if keys.role_of_alive(str(sample.key_expr)) == "world":
            world_alive.set()

    try:
        with connect(port, timeout_s=90) as s:
            sub = s.liveliness().declare_subscriber(keys.alive_all, on_alive, history=True)
            assert world_alive.wait(90), "the world never became ready"
            proc.send_signal(signal.SIGINT)
            sub.undeclare()  # type: ignore[no-untyped-call]
        _, stderr = proc.communicate(timeout=60)
    finally:
        _reap(proc)
    assert proc.returncode == 130, stderr.decode()
    if out.exists():  # the signal came after t0 (a slow machine): then a finished log
        assert finished(out), stderr.decode()
        assert any(e["kind"] == "stop" for e in read_log(out).events)
    else:
        assert b"no log: the run was stopped before it started" in stderr
    assert b"Traceback" not in stderr
    assert processes_of(run_id) == []


def test_two_runs_at_once_do_not_interfere(tmp_path: Path, no_orphans: list[str]) -> None:
    hexagon = Fleet(short("hexagon", STEADY, "run.duration_s=5"), tmp_path / "a.mcap")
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
        assert [e for e in log.events if e["kind"] == "diverged"] == []
        assert sorted(log.diag) == list(range(robots))
        for i, dg in log.diag.items():
            # one run's ticks only, never the other fleet's too: every tick slot of the 5 s
            # is either a tick or a missed tick (the agent counts those), so ticks + missed
            # is duration * rate up to the slots at the ends (no odometry yet at the first
            # slot, the last diagnostics arriving after the world's settle time) however
            # loaded the machine; the ticks alone are never more than the slots
            # (blind: ticks before the first odometry, e.g. when the world's first step came
            # late on a loaded machine: they send nothing, the agent counts them)
            slots = 5 * rate
            blind = int(log.stats[f"agent/{i}"].get("blind_ticks", 0))
            assert len(dg) <= slots + 1, (i, len(dg))
            assert slots - 3 <= len(dg) + int(dg.missed_ticks[-1]) + blind <= slots + 1, (
                i,
                len(dg),
                int(dg.missed_ticks[-1]),
                blind,
            )
        invalid = sum(sum(c.get("invalid", {}).values()) for c in log.stats.values())
        assert invalid == 0
        with open(res.out, "rb") as f:
            info = next(
                json.loads(m.data)
                for _, ch, m in make_reader(f).iter_messages(topics=["/run/info"])
            )
        assert info["scenario"]["run"]["name"] == ("hexagon" if robots == 6 else "triangle")


def test_a_world_that_leaves_before_the_end_aborts_the_run(
    tmp_path: Path, no_orphans: list[str]
) -> None:
    """A SIGTERM to the world alone: it finishes its log and exits 0, with nobody's stop
    request. That was 'end of run', exit 0 (a review, by enumerating the stop reasons):
    the run was cut short, so it is aborted, exit 3."""
    fleet = Fleet(short("hexagon", STEADY, "run.duration_s=8"), tmp_path / "left.mcap")
    no_orphans.append(fleet.run_id)
    fleet.start()
    signal_role_at(fleet, 2.0, signal.SIGTERM, "world")
    res = fleet.join(60)
    assert (res.outcome, res.exit_code) == ("aborted", 3), (res.stop_reason, res.failures)
    assert finished(res.out)  # its own log is whole: the world stopped as asked


def test_kill_minus_9_of_the_world_leaves_a_recoverable_log(
    tmp_path: Path, no_orphans: list[str]
) -> None:
    fleet = Fleet(short("hexagon", STEADY, "run.duration_s=30"), tmp_path / "world.mcap")
    no_orphans.append(fleet.run_id)
    fleet.start()
    t_seen = fleet.wait_run_time(3.0)  # the world had stepped to here before the kill
    pid = pid_of(fleet.run_id, "world")
    assert pid is not None
    os.kill(pid, signal.SIGKILL)
    killed_at = time.time_ns()
    res = fleet.join(60)
    assert ("world", -9) in [(f.role, f.exit_code) for f in res.failures]
    # the run stopped with it: aborted (exit code 3), not "ran on with failed children"
    assert res.outcome == "aborted" and res.exit_code == 3, res.stop_reason
    # the work folder is kept for the post-mortem only if a child said something there
    if res.workdir is not None:
        kept = list(res.workdir.iterdir())
        assert kept and all(p.stat().st_size > 0 for p in kept), kept
        assert not any(p.suffix == ".credentials" for p in kept)
    assert not finished(res.out)
    log = read_log(res.out)
    assert log.recovered and log.recovery_note
    # Nothing after the kill, and at most a flush period (plus the truth record at the
    # flush, one record period apart) lost before the last progress we saw: the world
    # writes a truth record at least every record period of its run time and flushes at
    # its first write FLUSH_EVERY_S after the previous flush, so before it reported t_seen
    # it had flushed everything up to t_seen - FLUSH_EVERY_S - 2 record periods. A stalled
    # world shifts both, so the bound holds on a loaded machine too.
    record_period_s = 1.0 / log.scenario["world"]["record_hz"]
    t_killed = (killed_at - log.info["t0_ns"]) * 1e-9
    assert t_seen - FLUSH_EVERY_S - 2 * record_period_s < log.truth.t[-1] <= t_killed
    assert sorted(log.diag) == list(range(6))
    report = analyze(log)
    assert report["recovered"] is True


def _stop_for(pid: int, seconds: float) -> None:
    """SIGSTOP a process, wait (a bounded sleep is the fault itself), SIGCONT it."""
    os.kill(pid, signal.SIGSTOP)
    try:
        time.sleep(seconds)
    finally:
        os.kill(pid, signal.SIGCONT)


# A role spawned by the launcher survives a stop of any length while the launcher lives
# (it checks the launcher's pid); one started by hand waits 15 s for the launcher's token
# (common/role.py). The tests stop a role for the 10 s the README promises at least.
STALL_S = 10.0


def test_an_agent_stopped_for_ten_seconds_rejoins(tmp_path: Path, no_orphans: list[str]) -> None:
    """SIGSTOP of one agent for 10 s (the documented minimum a role survives; ten times the
    liveliness lease): it must not take the lease hiccup for a dead launcher. Its robot's input is zeroed meanwhile (fault), and its
    commands resume (recovered) and go on to the end."""
    sc = short("hexagon", STEADY, "run.duration_s=16", "world.command_timeout_s=0.25")
    warnings: list[str] = []
    fleet = Fleet(sc, tmp_path / "stop.mcap", warn=warnings.append)
    no_orphans.append(fleet.run_id)
    fleet.start()
    fleet.wait_run_time(2.0)
    pid = pid_of(fleet.run_id, "--id", "3")
    assert pid is not None
    _stop_for(pid, STALL_S)
    res = fleet.join(120)
    assert res.failures == [] and res.stop_reason == "end of run"
    log = read_log(res.out)
    marks = [(e["kind"], e["t"]) for e in log.events if e["robot"] == 3]
    kinds = [k for k, _ in marks]
    assert "fault" in kinds and "recovered" in kinds, log.events
    t_fault = next(t for k, t in marks if k == "fault")
    t_back = next(t for k, t in marks if k == "recovered" and t > t_fault)
    assert t_back - t_fault > STALL_S - 1.0  # the stall, less the timeout, at least
    assert log.diag[3].t[-1] > sc.run.duration_s - 1.0  # it kept ticking after the stall
    assert log.diag[3].missed_ticks[-1] > 0.8 * STALL_S * 50  # and counts the slots it missed
    # a fleet with a robot that missed 10 s of ticks is not the configured one: the world
    # said so while it ran (an event, and a warning on the launcher's display), and the
    # analysis says so
    unfaithful = [e for e in log.events if e["kind"] == "unfaithful"]
    assert unfaithful and any("missed" in str(e["detail"]) for e in unfaithful), log.events
    # (the first window's warning may name another breach first, e.g. a relay error on a
    # loaded machine; the missed ticks are then in a later window's, "1 more unfaithful
    # window(s) ...": seen in CI)
    assert any("not the configured one" in w for w in warnings), warnings
    assert any("missed" in w for w in warnings), warnings
    fid = analyze(log)["fidelity"]
    assert fid["faithful"] is False and fid["unfaithful_windows"] == len(unfaithful)
    assert fid["missed_pct"] > 0.1 and any("missed" in b for b in fid["breaches"])


def test_the_world_stopped_for_ten_seconds_carries_on(
    tmp_path: Path, no_orphans: list[str]
) -> None:
    """SIGSTOP of the world for 10 s: the run is not cut short; the world integrates the
    stalled interval when it resumes and records a stall event."""
    sc = short("hexagon", STEADY, "run.duration_s=16")
    fleet = Fleet(sc, tmp_path / "wstop.mcap")
    no_orphans.append(fleet.run_id)
    fleet.start()
    fleet.wait_run_time(2.0)
    pid = pid_of(fleet.run_id, "world")
    assert pid is not None
    _stop_for(pid, STALL_S)
    res = fleet.join(120)
    assert res.failures == [] and res.stop_reason == "end of run"
    log = read_log(res.out)
    stalls = [e for e in log.events if e["kind"] == "stall"]
    assert stalls and any("ms after the previous one" in e["detail"] for e in stalls)
    assert log.truth.t[-1] == pytest.approx(sc.run.duration_s, abs=0.05)
    assert np.all(np.isfinite(log.truth.z))


# --------------------------------------------------------------------------- issue 7
# hostile values and floods: a peer that speaks the protocol but sends what the run
# cannot honestly produce, or far too much of it


def _secure_opts() -> dict[str, object]:
    """Options for a run that a test may inject into: insecure when runs have access
    control (only the run's roles may publish then), else the default."""
    from delayfleet.launch.fleet import FleetOptions

    return {"insecure": True} if "insecure" in FleetOptions.__dataclass_fields__ else {}


def client_for(fleet: Fleet, role: str) -> zenoh.Session:
    """A client session of the run ``fleet`` publishing as ``role`` would. The run is
    insecure (``_secure_opts``), so any client of its router may; ``fleet.options.listen``
    is the router's loopback endpoint."""
    del role  # with access control, the role's credentials would be chosen here
    listen = fleet.options.listen
    assert listen is not None and listen.startswith("tcp/127.0.0.1:")
    return connect(int(listen.rsplit(":", 1)[1]))


def _hostile_fleet(
    tmp_path: Path, name: str, duration_s: int, **extra: object
) -> tuple[Fleet, Keys]:
    run_id = new_run_id()
    fleet = Fleet(
        # a gain 20 times lower than the hexagon's: on a machine loaded enough to age
        # odometry by hundreds of ms the default fleet can diverge by itself (measured:
        # 100 m in 1.4 s at load 13 on 2 cores, with or without injection); this slow one
        # cannot, so a divergence here is the injected values' doing
        short("hexagon", f"run.duration_s={duration_s}", "formation.gain=0.05"),
        tmp_path / f"{name}.mcap",
        listen=f"tcp/127.0.0.1:{free_port()}",
        run_id=run_id,
        **_secure_opts(),
        **extra,
    )
    return fleet, Keys(run_id)


def test_hostile_values_are_dropped_and_the_run_completes(
    tmp_path: Path, no_orphans: list[str]
) -> None:
    """Issue 7's probe: a neighbour state at 1e300, one stamped in the future, 0.3 s of
    odometry at 1e300 and commands with u = 1e308, into a real run. They are dropped and
    counted where they arrive; nothing diverges; the analysis succeeds."""
    from delayfleet.wire import CmdMsg, OdomMsg, StateMsg

    fleet, keys = _hostile_fleet(tmp_path, "hostile", 6)
    no_orphans.append(fleet.run_id)
    fleet.start()
    fleet.wait_run_time(1.0)
    n = fleet.scenario.robots
    with client_for(fleet, "netem/0") as relay, client_for(fleet, "world") as world:
        now = time.time_ns()
        for k in range(5):  # as the relay would release them to robot 1
            relay.put(keys.link(0, 1), StateMsg(0, k, now, (1e300, 1e300), (0.0, 0.0)).encode())
            relay.put(keys.state(3), StateMsg(3, k, now, (1e300, 1e300), (0.0, 0.0)).encode())
            relay.put(
                keys.link(2, 1),
                StateMsg(2, k, now + 2_800_000_000_000_000_000, (0.1, 0.1), (0.0, 0.0)).encode(),
            )
            relay.put(keys.cmd(4), CmdMsg(4, 10**6 + k, now, (1e308, 0.0), 0.0).encode())
        huge = [  # on each robot's own odometry key, which agents read by default
            OdomMsg(time.time_ns(), 10**9, (1e300, 1e300), (0.0, 0.0), None, i).encode()
            for i in range(n)
        ]
        end = time.monotonic() + 0.3
        while time.monotonic() < end:  # 0.3 s of odometry at 1e300, about every ms
            for i in range(n):
                world.put(keys.odom_of(i), huge[i])
            time.sleep(0.001)
    res = fleet.join(120)
    assert res.failures == [] and res.stop_reason == "end of run"
    log = read_log(res.out)
    # (faults are not asserted here: on a loaded machine a stalled world or agent makes
    # commands stale for reasons of its own; the flood test below is about staleness)
    assert not [e for e in log.events if e["kind"] == "diverged"], log.events
    assert np.all(np.isfinite(log.truth.z)) and np.abs(log.truth.z).max() < 10.0
    invalid = {role: c.get("invalid", {}) for role, c in log.stats.items()}
    assert invalid["agent/1"].get("link/*/*", 0) >= 10  # 5 at 1e300, 5 from the future
    assert invalid["netem/0"].get("state/*", 0) >= 5
    assert invalid["world"].get("cmd/*", 0) >= 5
    # odometry is a keep-newest ring drained at each tick (50 Hz): over 0.3 s of hostile
    # odometry every ~ms, some ticks find it the newest, drop it and keep the last good one
    assert sum(invalid[f"agent/{i}"].get("odom/*", 0) for i in range(n)) >= 1
    for i in range(n):
        assert log.stats[f"agent/{i}"].get("numerical_failures", 0) == 0
    assert log.stats["agent/1"].get("implausible", 0) >= 10
    # the future-stamped state was never used: every age the agent reports is >= 0 ms
    # less the tolerance (1 s), never -2.8e12 ms, and every measured delay is sane
    report = analyze(log)
    assert report["formation"]["diverged"] is False
    for link in report["links"]:
        if link["measured_mean_ms"] is not None:
            assert -1000.0 < link["measured_mean_ms"] < 1000.0, link
    assert report["messages"]["invalid"] >= 20


def _vm(pid: int, field: str) -> int:
    """A /proc/<pid>/status memory figure [kB] (0 if the process is gone)."""
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith(field + ":"):
                    return int(line.split()[1])
    except FileNotFoundError:
        pass
    return 0


def test_the_router_drops_puts_over_each_topics_size_limit() -> None:
    """The run's router (``low_pass_filter``, delayfleet.bus.size_filters) forwards a put
    of exactly a topic's limit (LIMITS) and drops one byte more, on every limited topic;
    unlimited keys (ctl/*) pass up to the transport's maximum."""
    router, endpoint = open_router()
    keys = Keys(new_run_id())
    cases = {
        keys.cmd(1): LIMITS["cmd/*"].max_bytes,
        keys.state(2): LIMITS["state/*"].max_bytes,
        keys.link(0, 1): LIMITS["link/*/*"].max_bytes,
        keys.odom_of(3): LIMITS["odom/*"].max_bytes,
        keys.inbox(1): LIMITS["inbox/*"].max_bytes,
        keys.diag(1): LIMITS["diag/*"].max_bytes,
        keys.stats("agent/1"): LIMITS["stats/**"].max_bytes,
        keys.netem_events(0): LIMITS["netem/events/*"].max_bytes,
    }
    got: dict[str, list[int]] = {}
    lock = threading.Lock()

    def heard(sample: zenoh.Sample) -> None:
        with lock:
            got.setdefault(str(sample.key_expr), []).append(len(sample.payload.to_bytes()))

    try:
        with zenoh.open(client_config(endpoint)) as rx, zenoh.open(client_config(endpoint)) as tx:
            sub = rx.declare_subscriber(f"{keys.prefix}/**", heard)
            deadline = time.monotonic() + 10.0
            while keys.stop not in got and time.monotonic() < deadline:  # routes are up
                tx.put(keys.stop, b"?")
                time.sleep(0.05)
            for key, limit in cases.items():
                tx.put(key, b"x" * (limit + 1))
                tx.put(key, b"x" * limit)
                tx.put(key, b".")  # the end of this key's case
            tx.put(keys.stop, b"x" * (200 << 10))  # a key without a limit of its own
            deadline = time.monotonic() + 10.0
            while time.monotonic() < deadline:
                with lock:
                    if all(got.get(k, [])[-1:] == [1] for k in cases):
                        break
                time.sleep(0.05)
            time.sleep(0.2)
            sub.undeclare()  # type: ignore[no-untyped-call]
    finally:
        router.close()
    for key, limit in cases.items():
        assert got.get(key) == [limit, 1], (key, got.get(key))
    assert got[keys.stop][-1] == 200 << 10


def test_a_flood_on_one_key_starves_nothing_and_bounds_memory(
    tmp_path: Path, no_orphans: list[str]
) -> None:
    """2 s of 60 KiB messages of garbage (under the diagnostics limit of 64 KiB, so the
    router lets them through: larger ones it drops, see the test above) as fast as one
    client can send them (BLOCK: no loss) on diag/1, in the middle of a run: every one is
    dropped and counted by the world, no robot's commands go stale (the world may be late:
    stall events are allowed and printed), and its peak RSS stays bounded.

    Condition: the machine must leave the world on time before the flood; if the widest
    gap between two commands the world received in the 2 s before the flood is over
    0.1 s (a loaded machine), starvation by the flood cannot be told from the load's, and
    only the drops and the memory bound are judged."""
    fleet, keys = _hostile_fleet(tmp_path, "flood", 8)
    no_orphans.append(fleet.run_id)
    fleet.start()
    fleet.wait_run_time(2.0)
    pid = pid_of(fleet.run_id, "world")
    assert pid is not None
    before_kb = _vm(pid, "VmRSS")
    payload = b"\x00" * (LIMITS["diag/*"].max_bytes - 4096)
    sent = 0
    peak_kb = before_kb
    with client_for(fleet, "agent/1") as s:
        pub = s.declare_publisher(keys.diag(1), congestion_control=zenoh.CongestionControl.BLOCK)
        t_start = fleet.run_time()
        end = time.monotonic() + 2.0
        while time.monotonic() < end:
            pub.put(payload)
            sent += 1
            if sent % 50 == 0:
                peak_kb = max(peak_kb, _vm(pid, "VmRSS"))
        pub.undeclare()  # type: ignore[no-untyped-call]
    hwm_kb = _vm(pid, "VmHWM")
    res = fleet.join(120)
    assert res.failures == [] and res.stop_reason == "end of run"
    log = read_log(res.out)
    assert t_start is not None
    faults = [
        e
        for e in log.events
        if e["kind"] in ("fault", "diverged") and t_start <= e["t"] <= t_start + 2.5
    ]
    # the widest gap between two commands of one robot as the world received them, over
    # the flood (50 Hz: 20 ms when nothing interferes)
    assert t_start is not None
    gaps = []  # between two receipts at the world [s]
    sent_gaps = []  # between two sendings by the agent (its stamps) [s]
    transit = []  # each command's receipt - its stamp [s]
    t0_ns = int(log.info["t0_ns"])
    for i in range(fleet.scenario.robots):
        c = [(t, (s - t0_ns) * 1e-9) for t, s in commands_of(res.out, i)]
        recv, stamps = np.array([p for p in c if t_start < p[0] < t_start + 2.5]).T
        gaps.append(float(np.diff(recv).max()))
        sent_gaps.append(float(np.diff(stamps).max()))
        transit.append(float((recv - stamps).max()))
    print(
        f"flood: {sent} messages of {len(payload)} B in 2 s ({sent * len(payload) / 2e6:.0f} MB/s); "
        f"world RSS {before_kb / 1024:.0f} MB before, peak sampled {peak_kb / 1024:.0f} MB, "
        f"VmHWM {hwm_kb / 1024:.0f} MB; widest command gap {max(gaps) * 1e3:.1f} ms; "
        f"invalid {log.stats['world'].get('invalid')}"
    )
    assert sent > 100  # it was a flood
    assert log.stats["world"]["invalid"].get("diag/*", 0) > 0
    # the condition: how the world kept time before the flood
    calm = []
    for i in range(fleet.scenario.robots):
        t = np.array([t for t, _ in commands_of(res.out, i)])
        t = t[(t > t_start - 2.0) & (t < t_start)]
        calm.append(float(np.diff(t).max()) if t.size > 1 else 0.0)
    # The flood costs CPU on a 2-core machine (the flooder, the router and the world's
    # receive threads copy ~400 MB/s): measured, the world's own steps came up to ~200 ms
    # late during it (stall events), more on a loaded machine. A world that is itself
    # starved of CPU takes the commands that arrived meanwhile late, and may see a robot
    # stale: that is CPU starvation of the process, not the flooded key starving the
    # command keys in the transport. So the condition for judging the transport: calm
    # before the flood, and no world step over world.command_timeout_s late during it.
    timeout = fleet.scenario.world.command_timeout_s
    starved = [
        e
        for e in log.events
        if e["kind"] == "stall"
        and t_start <= e["t"] <= t_start + 2.5
        and float(e["detail"].split(" ms ")[0].split()[-1]) * 1e-3 >= timeout
    ]
    # An agent (niced) that the flood's CPU starved sends late itself: its own stamps show
    # the gap, which is not the transport's doing. Measured in CI on a machine at half its
    # speed: agent 1 sent nothing for 204 ms, and its commands then took 104 ms more to
    # arrive, a 250 ms fault. So staleness is judged only when every agent kept sending
    # (stamp gaps under half the timeout); the transport's own share, each command's
    # transit from its stamp to the world, is judged whenever the machine was calm before.
    print(
        f"flood: widest gap between sendings {max(sent_gaps) * 1e3:.1f} ms, "
        f"longest transit {max(transit) * 1e3:.1f} ms"
    )
    if max(calm) <= 0.1 and not starved:
        assert max(transit) < timeout  # no command held up by the flood for a timeout
        if max(sent_gaps) < timeout / 2:
            # what must hold: no robot's commands went stale (no fault: every gap under
            # world.command_timeout_s) and nothing diverged
            assert faults == [], faults
            assert max(gaps) < timeout
        else:
            print("flood: not judged for staleness (an agent was starved of CPU itself)")
    else:
        print(f"flood: not judged for staleness (calm gap {max(calm):.3f} s, stalls {starved})")
    # The bound: the diagnostics ring full of maximal messages, capacity (2048) x
    # RX_MAX_BYTES (256 KiB) = 512 MB, over the ~75 MB baseline, plus Zenoh's own receive
    # buffers. Measured with a ring of 512 (384 MB/s of 200 KiB messages, load ~8 on 2
    # cores): RSS 74 MB before, VmHWM 210 MB. Before the limits the probe's 10 MB messages
    # took the world from 86 to 242 MB and nothing bounded it.
    assert hwm_kb < 700 * 1024


def _command_gaps(out: Path, robots: int, lo: float, hi: float) -> list[NDArray[np.float64]]:
    """Per robot, the gaps [s] between its consecutive commands as the world received
    them in (lo, hi) [s since t0], the window's edges counted as receipts: a robot whose
    commands stopped shows one gap as wide as its silence (hi - lo if it sent none)."""
    gaps = []
    for i in range(robots):
        t = np.array([t for t, _ in commands_of(out, i)])
        t = np.concatenate(([lo], t[(t > lo) & (t < hi)], [hi]))
        gaps.append(np.diff(t))
    return gaps


def _widest_gaps(out: Path, robots: int, lo: float, hi: float) -> list[float]:
    """Per robot, the widest gap [s] between two of its commands at the world in (lo, hi)
    [s since t0] (the edges counted: see _command_gaps)."""
    return [float(g.max()) for g in _command_gaps(out, robots, lo, hi)]


def _p99_gap(out: Path, robots: int, lo: float, hi: float) -> float:
    """The 99th percentile [s] of every robot's gaps between commands at the world in
    (lo, hi): ~100 per robot and second at 50 Hz, so a step late for one robot does not
    move it, and a transport that delays many does. (A stall that delays every robot's
    receipts at once moves it by up to the stall; one robot silent for a long time does
    not: the widest gap is bounded for that.)"""
    return float(np.percentile(np.concatenate(_command_gaps(out, robots, lo, hi)), 99))


def _p99_latency(out: Path, robots: int, t0_ns: int, lo: float, hi: float) -> float:
    """The 99th percentile [s] of every robot's command latencies (the world's receipt
    less the agent's stamp, one clock on one host) for receipts in (lo, hi) [s since t0]."""
    lat = []
    for i in range(robots):
        for t, stamp in commands_of(out, i):
            if lo < t < hi:
                lat.append(t - (stamp - t0_ns) * 1e-9)
    return float(np.percentile(lat, 99)) if lat else math.nan  # NaN: no command came


def _cpu_times() -> tuple[int, int]:
    """(idle, total) jiffies of every CPU of the machine so far (/proc/stat: user, nice,
    system, idle, iowait, irq, softirq, steal; guest time is already in user and nice)."""
    with open("/proc/stat") as f:
        fields = [int(v) for v in f.readline().split()[1:9]]
    return fields[3] + fields[4], sum(fields)  # idle + iowait


# what a gigabit link carries: a flood from another host cannot arrive faster than this
GIGABIT_BYTES_PER_S = 125e6
FLOOD_PACE_BYTES_PER_S = 0.8 * GIGABIT_BYTES_PER_S  # 100 MB/s
# Receiving it costs CPU: on this 2-core machine (tools/flood_cost.py) the flooder ~18 % of
# a core, the launcher (its router) ~15 % and the world ~16 % more than calm. Judged only
# when the machine had that to spare: at least this share of all its CPUs idle in the
# second before.
IDLE_TO_JUDGE = 0.30
# ... and during the flood, with the flood's own cost taken (measured on a calm machine: 13
# and 20 % idle then, 37 and 51 % in the second before): below this, work beside the test
# starved the fleet's processes, which is CPU starvation, not the flooded key starving the
# command keys (a CI run once saw p99 34.9 ms during against 22.7 before)
IDLE_DURING_TO_JUDGE = 0.10


# the bursts: run times [s] at which each 2 s flood starts (the first seconds have wider
# gaps of their own); three, so that the bound holds for their median
FLOOD_STARTS_S = (5.0, 10.5, 16.0)


def test_a_network_rate_flood_on_one_key_widens_the_command_gaps_by_a_few_ms(
    tmp_path: Path, no_orphans: list[str]
) -> None:
    """A flood at the rate a gigabit link can carry (100 MB/s of 60 KiB diagnostics, under
    that topic's size limit, so the router lets them through to the world, which drops and
    counts them) from a peer in a process and session of its own, three times for 2 s
    (FLOOD_STARTS_S) in one run. For each burst: the excess, how much the 99th percentile
    of the gaps between the commands of every robot at the world grows over the calm
    window of the same length before it, less the drift between that window and the one
    after the flood (an A/A pair; at most 10 ms of it counts). The median excess of the
    bursts is at most 10 ms (half a control period), none exceeds 20 ms (one period), and
    the widest gap of any robot stays under the world's command timeout (README, "Does a
    flood on one key starve the others?", gives what was seen). The windows come from the
    flooder's own clock (when its first put began and its last returned), not from the
    run's progress, which ticks every 0.25 s.

    Why a median of three: one burst's excess has a tail (seen +1.2 to +15.4 ms, median
    +4.7, in eight single-burst runs; a CI run +10.6 against a 10 ms bound) from the CPU
    the flood costs the fleet's own processes on 2 cores (the delay is CPU, not a queue:
    README); the median of three bursts is what the claim "a few ms" is about.

    Condition, per burst: a machine calm enough to tell: at least IDLE_TO_JUDGE of its CPU
    idle in the second before the burst and IDLE_DURING_TO_JUDGE during it, and a p99 gap
    of at most 30 ms in the calm window before it; the test is judged when every burst
    met it, and skipped (after the drops are judged) otherwise. A flooder on
    the same host that sends as fast as it can is not this case (README).
    """
    duration_s = 22
    fleet, keys = _hostile_fleet(tmp_path, "paced-flood", duration_s)
    no_orphans.append(fleet.run_id)
    size = LIMITS["diag/*"].max_bytes - 4096
    rate = FLOOD_PACE_BYTES_PER_S / size  # puts per second
    listen = fleet.options.listen
    assert listen is not None
    fleet.start()
    # per burst: (puts, elapsed [s], first put [ns], last put [ns], idle before, idle during)
    bursts: list[tuple[int, float, int, int, float, float]] = []
    with spawn_flooder(listen, keys.diag(1), size, 2.0, rate) as flooder:
        assert flooder.stdin is not None and flooder.stdout is not None
        for at_s in FLOOD_STARTS_S:
            fleet.wait_run_time(at_s - 1.0)
            # the machine's idle share over the second before the flood (a measurement
            # interval, not a wait for the run: the run has reached at_s - 1 above)
            idle0, total0 = _cpu_times()
            time.sleep(1.0)
            idle1, total1 = _cpu_times()
            flooder.stdin.write("go\n")
            flooder.stdin.flush()
            sent_s, elapsed_s, _, first_s, last_s = flooder.stdout.readline().split()
            idle2, total2 = _cpu_times()  # over the flood: the machine's idle share then
            bursts.append((
                int(sent_s), float(elapsed_s), int(first_s), int(last_s),
                (idle1 - idle0) / max(total1 - total0, 1),
                (idle2 - idle1) / max(total2 - total1, 1),
            ))  # fmt: skip
    res = fleet.join(120)
    assert res.failures == [] and res.stop_reason == "end of run"
    log = read_log(res.out)
    n = fleet.scenario.robots
    dropped = log.stats["world"]["invalid"].get("diag/*", 0)
    sent_all = sum(b[0] for b in bursts)
    assert all(b[0] > 100 for b in bursts)  # each was a flood
    assert dropped >= 0.9 * sent_all  # the floods reached the world, which dropped them
    t0_ns = int(log.info["t0_ns"])
    excesses, unmet_all, widest_during = [], [], []
    for k, (sent, elapsed, first_ns, last_ns, idle, idle_during) in enumerate(bursts):
        start, end = (first_ns - t0_ns) * 1e-9, (last_ns - t0_ns) * 1e-9
        span = end + 0.05 - start  # + the last put's way to the world
        assert end + 0.5 + span < duration_s  # every window inside the run
        windows = {  # [s since t0], each as long as the flood
            "before": (start - span, start),
            "during": (start, start + span),
            "after": (end + 0.5, end + 0.5 + span),
        }
        p99 = {w: _p99_gap(res.out, n, lo, hi) for w, (lo, hi) in windows.items()}
        widest = {w: max(_widest_gaps(res.out, n, lo, hi)) for w, (lo, hi) in windows.items()}
        lat = {w: _p99_latency(res.out, n, t0_ns, lo, hi) for w, (lo, hi) in windows.items()}
        # The two calm windows differ by the machine's own drift (an A/A pair): up to 10 ms
        # of that difference widens the allowance (measured once: +11 ms after a flood
        # whose p99 had risen by 15, on a machine whose load changed during the run).
        drift = min(0.010, abs(p99["after"] - p99["before"]))
        excess = p99["during"] - p99["before"] - drift
        print(
            f"paced flood {k + 1}: {sent} puts of {size} B, {sent * size / elapsed / 1e6:.0f} "
            f"MB/s; command gaps p99 {p99['before'] * 1e3:.1f} ms before, "
            f"{p99['during'] * 1e3:.1f} during, {p99['after'] * 1e3:.1f} after (excess "
            f"{excess * 1e3:+.1f}; widest {widest['before'] * 1e3:.1f}, "
            f"{widest['during'] * 1e3:.1f}, {widest['after'] * 1e3:.1f} ms); command latency "
            f"p99 {lat['before'] * 1e3:.1f}, {lat['during'] * 1e3:.1f}, "
            f"{lat['after'] * 1e3:.1f} ms; machine idle {100 * idle:.0f} % in the second "
            f"before, {100 * idle_during:.0f} % during"
        )
        unmet = []
        if idle < IDLE_TO_JUDGE:
            unmet.append(f"{100 * idle:.0f} % of the CPU idle (needs {100 * IDLE_TO_JUDGE:.0f} %)")
        if p99["before"] > 0.030:
            unmet.append(f"p99 gap {p99['before'] * 1e3:.1f} ms (needs <= 30)")
        if idle_during < IDLE_DURING_TO_JUDGE:  # other work took the CPU the flood left
            unmet.append(
                f"{100 * idle_during:.0f} % of the CPU idle during the flood "
                f"(needs {100 * IDLE_DURING_TO_JUDGE:.0f} %)"
            )
        if k + 1 < len(bursts):  # a calm window must be calm: not into the next burst
            next_start = (bursts[k + 1][2] - t0_ns) * 1e-9
            if windows["after"][1] > next_start:
                unmet.append(f"its calm window after it ran into burst {k + 2} (a slow burst)")
        if unmet:
            unmet_all.append(f"burst {k + 1}: " + ", ".join(unmet))
        else:
            excesses.append(excess)
            widest_during.append(widest["during"])
    print(f"world dropped {dropped} of {sent_all} put")
    if unmet_all:  # a median of three, or nothing (a median of two is their mean)
        pytest.skip("not judged: " + "; ".join(unmet_all))
    median = float(np.median(excesses))
    assert median <= 0.010, (excesses, unmet_all)
    assert max(excesses) <= 0.020, (excesses, unmet_all)
    assert max(widest_during) < fleet.scenario.world.command_timeout_s, widest_during


@pytest.mark.skipif(not may_use_realtime(), reason="--realtime needs root or an rtprio limit")
def test_with_realtime_an_unpaced_flood_from_this_host_starves_nobody(
    tmp_path: Path, no_orphans: list[str]
) -> None:
    """The flooder on the fleet's own host, as fast as it can send (60 KiB diagnostics on
    diag/1, 2 s from run time 5 s), against a fleet run with realtime (every role and the
    router under SCHED_RR): the fleet's threads run before any normal process, so the
    flood gets only the CPU the fleet leaves. The 99th percentile of every robot's command
    gaps at the world grows by at most 3 ms over the calm window before the flood, and the
    widest gap of any robot stays within 10 ms of a control period (20 ms). README, "Does
    a flood on one key starve the others?", gives what tools/flood_cost.py measured. No
    load condition on the machine's normal work: real-time threads come before it,
    whatever it is (not before another real-time process's, e.g. another session's
    real-time fleet: none runs beside this suite)."""
    fleet, keys = _hostile_fleet(tmp_path, "rt-flood", 12, realtime=True)
    no_orphans.append(fleet.run_id)
    size = LIMITS["diag/*"].max_bytes - 4096
    listen = fleet.options.listen
    assert listen is not None
    fleet.start()
    with spawn_flooder(listen, keys.diag(1), size, 2.0, 0.0) as flooder:  # 0.0: unpaced
        assert flooder.stdin is not None and flooder.stdout is not None
        from delayfleet.launch.realtime import policy_of

        assert policy_of(flooder.pid) == ("other", 0)  # a normal process floods
        fleet.wait_run_time(5.0)
        flooder.stdin.write("go\n")
        flooder.stdin.flush()
        sent_s, elapsed_s, _, first_ns, last_ns = flooder.stdout.readline().split()
    res = fleet.join(120)
    assert res.failures == [] and res.stop_reason == "end of run"
    sent = int(sent_s)
    log = read_log(res.out)
    assert sent > 100 and log.stats["world"]["invalid"].get("diag/*", 0) >= 0.9 * sent
    n = fleet.scenario.robots
    t0_ns = int(log.info["t0_ns"])
    start, end = (int(first_ns) - t0_ns) * 1e-9, (int(last_ns) - t0_ns) * 1e-9
    span = end + 0.05 - start
    before = (
        _p99_gap(res.out, n, start - span, start),
        max(_widest_gaps(res.out, n, start - span, start)),
    )
    during = (
        _p99_gap(res.out, n, start, start + span),
        max(_widest_gaps(res.out, n, start, start + span)),
    )
    print(
        f"unpaced flood against a real-time fleet: {sent} puts of {size} B, "
        f"{sent * size / float(elapsed_s) / 1e6:.0f} MB/s; command gaps p99 "
        f"{before[0] * 1e3:.1f} ms before, {during[0] * 1e3:.1f} during (widest "
        f"{before[1] * 1e3:.1f}, {during[1] * 1e3:.1f} ms)"
    )
    period = fleet.scenario.control.period_ns * 1e-9
    assert during[0] <= before[0] + 0.003, (before, during)
    assert during[1] <= period + 0.010, (before, during)


def test_a_full_disk_stops_the_run_with_one_clear_message(
    tmp_path: Path, no_orphans: list[str]
) -> None:
    """The log's folder is a 256 KiB tmpfs (root only): the world's write fails with ENOSPC
    a few seconds in. The world stops the run and says why in one line (no traceback), the
    launcher exits 3 (aborted: the run cannot go on without its world; README, "Exit
    codes"), and the log keeps its flushed chunks, which the reader recovers."""
    disk = tmp_path / "disk"
    disk.mkdir()
    mounted = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", "size=256k", "tmpfs", str(disk)], capture_output=True
    )
    if os.geteuid() != 0 or mounted.returncode != 0:
        pytest.skip(f"cannot mount a small tmpfs here: {mounted.stderr.decode().strip()}")
    try:
        run_id = new_run_id()
        no_orphans.append(run_id)
        out = disk / "full.mcap"
        proc = _cli_run(run_id, free_port(), out, 60)
        try:
            _, stderr = proc.communicate(timeout=120)
        finally:
            _reap(proc)
        text = stderr.decode()
        assert proc.returncode == 3, text
        assert "No space left on device" in text
        assert "Traceback" not in text
        log = read_log(out)  # recovered from the complete chunks
        assert log.recovered
        assert 0.0 < log.truth.t[-1] < 60.0
        assert processes_of(run_id) == []
    finally:
        subprocess.run(["umount", "-l", str(disk)], capture_output=True)


def test_kill_minus_9_of_the_relay_counts_what_was_never_forwarded(
    tmp_path: Path, no_orphans: list[str]
) -> None:
    """The relay dies at about 3 s of 8: the log has a child_exit event for it, the agents'
    states offered after it are counted as never forwarded (not as sent, not as lost), and
    the counts stay consistent (sent >= delivered + lost; offered = sent + unforwarded)."""
    fleet = Fleet(short("hexagon", STEADY, "run.duration_s=8"), tmp_path / "relay.mcap")
    no_orphans.append(fleet.run_id)
    fleet.start()
    signal_role_at(fleet, 3.0, signal.SIGKILL, "netem")
    res = fleet.join(120)
    assert [(f.role, f.exit_code) for f in res.failures] == [("netem/0", -9)]
    log = read_log(res.out)
    exits = [e for e in log.events if e["kind"] == "child_exit"]
    assert exits and "netem/0" in exits[0]["detail"], log.events
    report = analyze(log)
    ls = report["link_summary"]
    assert ls["sent"] >= ls["delivered"] + ls["lost"]
    for row in report["links"]:
        assert row["sent"] >= (row["delivered"] or 0) + (row["lost"] or 0)
        assert row["offered"] is not None and row["unforwarded"] is not None
        assert row["offered"] >= row["sent"] - 1  # the state of a tick in flight
    # robots tick 50 times a second for the ~5 s after the kill, each state offered to
    # every out-link: at least half of that is counted as never forwarded, whatever the
    # machine's load (30 directed links x 50 Hz x 5 s = 7500)
    t_exit = exits[0]["t"]
    assert ls["unforwarded"] >= 0.5 * 30 * 50 * (8.0 - t_exit)
