"""Nobody gets in by default: the hostile-peer probes of issue 7 against a default
(secure) run, each of which must fail and leave the run unaffected; the same forgery
against an ``insecure`` run, where it must reach the world (so the probes can fail); the
ACL of every role against a real router; and a short fleet over mutual TLS."""

from __future__ import annotations

import json
import os
import shlex
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zenoh
from mcap.reader import make_reader

from delayfleet.analysis.reader import read_log
from delayfleet.analysis.report import analyze, format_summary
from delayfleet.bus import client_config, free_port, open_router
from delayfleet.keys import Keys, new_run_id
from delayfleet.security import (
    Credentials,
    TlsFiles,
    make_certs,
    make_run_security,
    role_permissions,
    roles_of,
    user_of,
)
from delayfleet.wire import CmdMsg, OdomMsg, StopMsg
from tests.fleet.conftest import Fleet, short

pytestmark = pytest.mark.timeout(240)

MARK_TICK = 987_654_321  # the forged command's tick: no honest agent gets near it
FORGED = "forged stop"


def open_as(endpoint: str, cred: Credentials | None, tls: TlsFiles | None = None) -> Any:
    return zenoh.open(client_config(endpoint, credentials=cred, tls=tls))


def forged_cmd(robot: int) -> bytes:
    # plausible in every field (the world's decoder would accept it): only its tick marks it
    return CmdMsg(robot, MARK_TICK, time.time_ns(), (0.05, -0.05), 0.0).encode()


def forged_odom(robots: int) -> bytes:
    # every robot 50 m out and racing: a controller that took it would blow up the fleet
    far = tuple(50.0 + i for i in range(2 * robots))
    return OdomMsg(time.time_ns(), 1, far, tuple(10.0 for _ in range(2 * robots))).encode()


def forged_own_odom(robot: int) -> bytes:
    # the same lie on one robot's own odometry key (odom/<i>, what agents read by default)
    far = (50.0 + robot, 50.0)
    return OdomMsg(time.time_ns(), 1, far, (10.0, 10.0), None, robot).encode()


def command_ticks(path: Path, robot: int) -> list[int]:
    """Ticks of every command of ``robot`` the world recorded (as it received them)."""
    with open(path, "rb") as f:
        return [
            json.loads(m.data)["tick"]
            for _, _, m in make_reader(f).iter_messages(topics=[f"/robot/{robot}/cmd"])
        ]


class Collector:
    """Thread-safe record of (key, kind) per subscription name."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.seen: dict[str, list[tuple[str, str]]] = {}
        self.cond = threading.Condition(self.lock)

    def callback(self, name: str) -> Callable[[Any], None]:
        with self.lock:
            self.seen.setdefault(name, [])

        def on(sample: Any) -> None:
            with self.cond:
                self.seen[name].append((str(sample.key_expr), str(sample.kind)))
                self.cond.notify_all()

        return on

    def get(self, name: str) -> list[tuple[str, str]]:
        with self.lock:
            return list(self.seen[name])

    def wait_for(self, name: str, key: str, timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        with self.cond:
            while not any(k == key for k, _ in self.seen[name]):
                left = deadline - time.monotonic()
                assert left > 0, f"{key} never seen on {name}: {self.seen[name]}"
                self.cond.wait(left)


def start_agent(workdir: Path, robot: int, endpoint: str, run_id: str, cred: Path) -> Any:
    """A robot started by hand as on another host: `delayfleet agent ... --credentials`."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("DELAYFLEET_")}
    return subprocess.Popen(
        [
            sys.executable,
            "-m",
            "delayfleet.launch",
            "agent",
            str(workdir / "scenario.toml"),
            "--id",
            str(robot),
            "--connect",
            endpoint,
            "--run-id",
            run_id,
            "--credentials",
            str(cred),
        ],
        stdin=subprocess.DEVNULL,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        env=env,
    )


@pytest.fixture
def procs() -> Iterator[list[Any]]:
    started: list[Any] = []
    yield started
    for p in started:
        if p.poll() is None:
            p.kill()
        p.communicate(timeout=30)


def test_hostile_peer_probes_fail_against_a_default_run(
    tmp_path: Path, no_orphans: list[str], procs: list[Any]
) -> None:
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    run_id = new_run_id()
    keys = Keys(run_id)
    creds: dict[int, Path] = {}
    announced = threading.Event()

    def announce(text: str) -> None:
        head = "credentials of remote robot "
        if text.startswith(head):
            robot, _, path = text[len(head) :].partition(": ")
            creds[int(robot)] = Path(path)
            if len(creds) == 2:
                announced.set()

    # speed_clip with the state prediction: no robot can leave the formation's neighbourhood
    # (|x| <= 0.2 m/s) even when a loaded machine delivers its odometry periods late (without
    # the prediction, speed_clip's deadbeat loop diverges on two-period-old odometry:
    # tests/test_science.py), so a divergence or a fast robot could only come from a forgery
    sc = short(
        "hexagon",
        "run.duration_s=8",
        "control.passivity=speed_clip",
        "control.predict_state=true",
    )
    fleet = Fleet(
        sc,
        tmp_path / "secure.mcap",
        listen=endpoint,
        run_id=run_id,
        remote_agents=frozenset({4, 5}),
        announce=announce,
    )
    no_orphans.append(run_id)
    fleet.start()
    assert announced.wait(60), "the launcher never announced the remote robots' credentials"
    workdir = creds[5].parent
    assert (os.stat(workdir).st_mode & 0o777) == 0o700
    for p in workdir.glob("*.credentials"):
        assert (p.stat().st_mode & 0o777) == 0o600, p
    assert (workdir / "users.txt").stat().st_mode & 0o777 == 0o600
    agent5 = Credentials.read(creds[5])
    assert agent5.user == "agent-5"
    # the password is on no command line of the run
    from delayfleet.launch.fleet import run_processes

    for cmd in run_processes(run_id).values():
        assert agent5.password not in " ".join(cmd)

    # probe 1: no credentials, and a wrong password: the router refuses the session
    with pytest.raises(zenoh.ZError):
        open_as(endpoint, None)
    with pytest.raises(zenoh.ZError):
        open_as(endpoint, Credentials("agent-5", agent5.password[::-1]))
    with pytest.raises(zenoh.ZError):
        open_as(endpoint, Credentials("intruder", agent5.password))

    seen = Collector()
    launcher = Credentials.read(workdir / "launcher.credentials")
    observer = open_as(endpoint, launcher)  # watches every token (the launcher's rights)
    hostile = open_as(endpoint, agent5)
    eavesdropper = open_as(endpoint, agent5)
    control = open_as(endpoint, agent5)  # a session hears its own keys locally: keep apart
    entities: list[Any] = []
    try:
        entities.append(
            observer.liveliness().declare_subscriber(
                keys.alive_all, seen.callback("alive"), history=True
            )
        )
        # probe 2: tokens for other roles (robot 4 is not started yet: a fake token that
        # counted would make the launcher start the run without it)
        digest = sc.identity()  # the right scenario: a fake that counted would start the run
        fakes = [keys.alive(r, digest) for r in ("agent/4", "world2", "netem/9")]
        entities += [hostile.liveliness().declare_token(k) for k in fakes]
        # probe 3: eavesdropping on keys that are not agent 5's; its own odometry is
        # (positive control)
        spy = {
            "all": f"{keys.prefix}/**",
            "everything": "**",
            "cmd": keys.cmd_all,
            "state": keys.state_all,
            "diag": keys.diag_all,
            "link to 1": keys.link_to(1),
            "inbox of 1": keys.inbox(1),
            "odom of 1": keys.odom_of(1),
            "progress": keys.progress,
            "stats": keys.stats_all,
        }
        for name, key in spy.items():
            entities.append(eavesdropper.declare_subscriber(key, seen.callback(name)))
        entities.append(control.declare_subscriber(keys.odom_of(5), seen.callback("odom")))

        procs.append(start_agent(workdir, 5, endpoint, run_id, creds[5]))
        seen.wait_for("alive", keys.alive("agent/5", digest), 60)  # long after the fakes
        alive = {k for k, _ in seen.get("alive")}
        assert not alive & set(fakes), alive
        assert fleet.progress is None, "the run started without robot 4: a fake token counted"

        procs.append(start_agent(workdir, 4, endpoint, run_id, creds[4]))
        t = fleet.wait_run_time(1.0)
        # probe 4: forged command for robot 1, forged odometry, forged stops (wildcards too)
        stop = StopMsg(FORGED).encode()
        for _ in range(3):
            hostile.put(keys.cmd(1), forged_cmd(1))
            hostile.put(keys.odom, forged_odom(sc.robots))
            for j in range(sc.robots):
                hostile.put(keys.odom_of(j), forged_own_odom(j))
            for key in (keys.stop, f"{keys.prefix}/ctl/*", f"{keys.prefix}/**", "delayfleet/**"):
                hostile.put(key, stop)
            t = fleet.wait_run_time(t + 0.5)  # spread over the run, paced by the run itself
        t_probed = t
    finally:
        for e in reversed(entities):
            e.undeclare()
        for s in (observer, hostile, eavesdropper, control):
            s.close()

    res = fleet.join(150)
    for p in procs:
        assert p.wait(60) == 0, p.stderr.read().decode()
    assert res.failures == [] and res.stop_reason == "end of run", res
    assert t_probed < sc.run.duration_s  # the probes happened while the run ran
    log = read_log(res.out)
    assert MARK_TICK not in command_ticks(res.out, 1)  # no forged command reached the world
    assert command_ticks(res.out, 1)  # while robot 1's own did
    report = analyze(log)
    assert log.info["access"] == report["run"]["access"] == "authenticated"  # said in the log
    assert not report["formation"]["diverged"]
    assert np.abs(log.truth.z).max() < 5.0
    # nobody acted on the forged odometry: each agent's energy is the one of the velocity
    # its odometry said (the forgery says 10 m/s on each axis: 100 J/kg)
    for i, d in log.diag.items():
        assert np.nanmax(d.energy) < 1.0, i  # speed_clip keeps it near 0.02 J/kg
    assert not [e for e in log.events if FORGED in str(e["detail"])], log.events
    assert log.truth.t[-1] == pytest.approx(sc.run.duration_s, abs=0.05)
    for name in spy:
        assert seen.get(name) == [], (name, seen.get(name)[:5])
    assert seen.get("odom"), "the eavesdropper's own odometry never arrived: probe broken"


def test_an_insecure_run_lets_a_forged_command_reach_the_world(
    tmp_path: Path, no_orphans: list[str]
) -> None:
    port = free_port()
    run_id = new_run_id()
    keys = Keys(run_id)
    sc = short(
        "hexagon",
        "run.duration_s=4",
        "control.passivity=speed_clip",
        "control.predict_state=true",  # bounded even with late odometry (tests/test_science.py)
    )
    fleet = Fleet(
        sc, tmp_path / "open.mcap", listen=f"tcp/127.0.0.1:{port}", run_id=run_id, insecure=True
    )
    no_orphans.append(run_id)
    fleet.start()
    t = fleet.wait_run_time(0.5)
    with open_as(f"tcp/127.0.0.1:{port}", None) as s:  # no credentials at all
        for _ in range(3):
            s.put(keys.cmd(1), forged_cmd(1))
            t = fleet.wait_run_time(t + 0.3)
        s.put(keys.stop, StopMsg(FORGED).encode())  # and a stop: the run is cut short
        res = fleet.join(120)
    assert res.failures == []
    assert MARK_TICK in command_ticks(res.out, 1)
    # cut short by a stop no role sent: aborted (exit 3), not 'complete' (a trial's exit 0)
    assert FORGED in res.stop_reason
    assert (res.outcome, res.exit_code) == ("aborted", 3)
    report = analyze(read_log(res.out))
    assert report["run"]["outcome"] == "stopped"
    # the log says it was open to anyone, and its summary too
    assert report["run"]["access"] == "insecure"
    assert "  INSECURE   run with --insecure" in format_summary(report)


def test_each_role_puts_and_hears_only_its_own_keys(tmp_path: Path) -> None:
    """Every put rule of the ACL against a real router, one session per role: first every
    role puts on every key of the run that it may not put, then on each key it may; every
    allowed put reaches every role that reads that key (bounded wait), and no forbidden
    one reached anybody."""
    robots, shards = 3, 2
    keys = Keys(new_run_id())
    work = tmp_path / "run"
    work.mkdir(mode=0o700)
    security = make_run_security(work, keys, robots, shards)
    router, endpoint = open_router(security=security)
    roles = roles_of(robots, shards)
    perms = {r: role_permissions(r, keys, robots, shards) for r in roles}
    lock = threading.Condition()
    got: dict[str, set[bytes]] = {r: set() for r in roles}

    def on(role: str) -> Callable[[Any], None]:
        def cb(sample: Any) -> None:
            with lock:
                got[role].add(sample.payload.to_bytes())
                lock.notify_all()

        return cb

    def own(role: str) -> list[str]:
        """Concrete keys ``role`` may put (a wildcard filled with a robot it may name)."""
        j = next(
            j for j in range(robots) if not role.startswith("netem") or j % shards == int(role[-1])
        )
        return [e.replace("*", str(j)) for e in perms[role].put]

    sessions = {r: open_as(endpoint, Credentials.read(security.files[r])) for r in roles}
    subs: list[Any] = []
    try:
        for r in roles:
            subs += [sessions[r].declare_subscriber(e, on(r)) for e in perms[r].subscribe]
        every_key = sorted({k for r in roles for k in own(r)})
        forbidden = []
        for r in roles:
            for key in every_key:
                if not any(zenoh.KeyExpr(e).includes(zenoh.KeyExpr(key)) for e in perms[r].put):
                    payload = f"forbidden {r} {key}".encode()
                    sessions[r].put(key, payload)
                    forbidden.append(payload)
        expected: dict[str, set[bytes]] = {r: set() for r in roles}
        allowed: list[tuple[str, str, bytes]] = []
        for r in roles:
            for key in own(r):
                payload = f"allowed {r} {key}".encode()
                sessions[r].put(key, payload)
                allowed.append((r, key, payload))
                for reader in roles:
                    if reader != r and any(
                        zenoh.KeyExpr(e).intersects(zenoh.KeyExpr(key))
                        for e in perms[reader].subscribe
                    ):
                        expected[reader].add(payload)
        assert sum(len(v) for v in expected.values()) > 20 and len(forbidden) > 50
        deadline = time.monotonic() + 30
        with lock:
            while any(not expected[r] <= got[r] for r in roles):
                left = deadline - time.monotonic()
                missing = {r: expected[r] - got[r] for r in roles if expected[r] - got[r]}
                assert left > 0, f"allowed puts that never arrived: {missing}"
                lock.wait(min(left, 0.5))
                # a put made before the router had propagated a fresh subscription is not
                # delivered to it (no history): put what is still missing again
                lost = set().union(*missing.values())
                for r, key, payload in allowed:
                    if payload in lost:
                        sessions[r].put(key, payload)
            # (a session hears its own puts locally, before any router: not a leak)
            leaked = {
                r: {
                    p
                    for p in got[r] & set(forbidden)
                    if not p.startswith(f"forbidden {r} ".encode())
                }
                for r in roles
            }
            leaked = {r: v for r, v in leaked.items() if v}
        assert not leaked, leaked
        assert user_of("netem/1") == "netem-1"
    finally:
        for s in reversed(subs):
            s.undeclare()
        for s in sessions.values():
            s.close()
        router.close()


def test_a_short_fleet_over_mutual_tls(
    tmp_path: Path, no_orphans: list[str], procs: list[Any]
) -> None:
    """A TLS run with one robot started by hand, by the very command the launcher prints
    (it said ``--tls CERTS_DIR`` and bare file names, which failed as printed)."""
    certs = make_certs(tmp_path / "certs", ["fleet.example"])
    for key in (certs.router_key, certs.client_key, tmp_path / "certs" / "ca.key"):
        assert key.stat().st_mode & 0o777 == 0o600
    sc = short("hexagon", "run.duration_s=3", "control.passivity=speed_clip")
    printed: list[str] = []
    told = threading.Event()

    def announce(text: str) -> None:
        head = "waiting for remote robot 5: "
        if text.startswith(head):
            printed.append(text[len(head) :])
            told.set()

    fleet = Fleet(
        sc,
        tmp_path / "tls.mcap",
        tls=tmp_path / "certs",
        remote_agents=frozenset({5}),
        announce=announce,
    )
    no_orphans.append(fleet.run_id)
    fleet.start()
    assert told.wait(60), "the launcher never printed the remote robot's command"
    cmd = shlex.split(printed[0])
    assert cmd[0] == "delayfleet" and "CERTS_DIR" not in cmd
    remote = subprocess.Popen(
        [sys.executable, "-m", "delayfleet.launch", *cmd[1:]],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )
    procs.append(remote)
    res = fleet.join(120)
    _, remote_err = remote.communicate(timeout=60)
    assert remote.returncode == 0, remote_err.decode()
    assert res.endpoint.startswith("tls/127.0.0.1:")
    assert res.failures == [] and res.stop_reason == "end of run"
    log = read_log(res.out)
    assert log.info["access"] == "authenticated with tls"
    assert sorted(log.diag) == list(range(sc.robots))
    assert all(len(d) > 0 for d in log.diag.values())
    assert log.truth.t[-1] == pytest.approx(3.0, abs=0.05)
