"""The fleet supervisor behind ``delayfleet run``.

It hosts the run's Zenoh router in its own process, starts the world, the netem relay
shard(s) and one process per robot as fresh interpreters (never fork: a forked Zenoh
session hangs), waits until every role has declared its liveliness token, sets t0, shows
progress, watches the children, and stops everything at the end, on Ctrl-C/SIGTERM, or
on a child's failure (``on_failure = "abort"``). Children run in their own process
group, so a terminal Ctrl-C reaches only the supervisor, which then stops them in order
(the world last, so it can finish the MCAP file). If the supervisor itself is killed,
its liveliness token vanishes and every child stops by itself: no orphans.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from types import FrameType
from typing import Any, Literal

import zenoh

from delayfleet.bus import open_router
from delayfleet.errors import FleetError, StartError, WireError
from delayfleet.keys import Keys, new_run_id
from delayfleet.role import LAUNCHER_PID_ENV
from delayfleet.scenario import Scenario
from delayfleet.security import CREDENTIALS_ENV, TLS_ENV, RunSecurity, TlsFiles, make_run_security
from delayfleet.wire import ChildExitMsg, ProgressMsg, StartMsg, StopMsg

__all__ = [
    "EXIT_CODES",
    "ChildFailure",
    "FleetOptions",
    "FleetResult",
    "run_fleet",
    "run_processes",
]

START_MARGIN_S = 1.0  # t0 = ready time + this: every role hears ctl/start and settles first
STOP_GRACE_S = 4.0  # after ctl/stop, SIGTERM; after as long again, SIGKILL


@dataclass
class FleetOptions:
    """How to run a fleet.

    Attributes
    ----------
    out: the MCAP log to write.
    on_failure: ``continue`` (the run goes on; the world zeroes a dead robot's input) or
        ``abort`` (stop the whole run) when a child dies.
    shards: netem relay processes (links split by destination).
    listen: router endpoint (default: a free port on 127.0.0.1).
    run_id: key prefix id (default: random).
    remote_agents: robot ids started elsewhere (``delayfleet agent ... --connect``).
    ready_timeout_s: how long to wait for every role's liveliness token [s].
    agent_nice: niceness added to agent processes, so that when the machine saturates the
        world (the physics) and the relay (the network) keep their clocks and the agents
        are the ones that run late: late agents are the asynchrony under study, a late
        world or relay would corrupt the experiment. 0 disables it. Passed to each local
        agent as ``delayfleet agent --nice N`` (relative to the launcher's niceness);
        remote agents set their own.
    progress: called about 4 times a second with the world's progress.
    insecure: no authentication and no access control (any local user can then read and
        drive the run). By default every role gets its own random credentials, written to
        the run's private work folder, and the router lets each only put and subscribe
        its own keys (:mod:`delayfleet.security`).
    tls: a folder made by ``delayfleet certs``: the router listens on ``tls/`` and every
        client must present a certificate signed by its CA (mutual TLS).
    live_port: serve the live view (:class:`~delayfleet.launch.live.FleetLive`: a Foxglove
        WebSocket server in this launcher process, fed by the world's ``live`` batches)
        on 127.0.0.1 at this port (0: a free one); None: no live view.
    on_live: called with the live server once it listens (its ``port``; ``announce`` gets
        the address too).
    """

    out: Path
    on_failure: Literal["continue", "abort"] = "continue"
    shards: int = 1
    listen: str | None = None
    run_id: str | None = None
    remote_agents: frozenset[int] = frozenset()
    ready_timeout_s: float = 60.0
    agent_nice: int = 0
    progress: Callable[[ProgressMsg, list[ChildFailure]], None] | None = None
    announce: Callable[[str], None] | None = None
    insecure: bool = False
    tls: Path | None = None
    live_port: int | None = None
    on_live: Callable[[Any], None] | None = None


@dataclass(frozen=True)
class ChildFailure:
    """A child that ended badly: its role, exit code and the tail of its stderr."""

    role: str
    exit_code: int
    stderr_tail: str


# How a run ended, and the exit code ``delayfleet run`` gives it (documented in the README;
# 2 is every user mistake, reported before anything starts)
EXIT_CODES: dict[str, int] = {
    "complete": 0,  # ran to its end (or stopped on divergence, a result), every child fine
    "failed children": 1,  # ran on with --on-failure continue while children died
    "aborted": 3,  # a child died and --on-failure abort stopped the run
    "start failed": 4,  # a role died while starting or was not ready in time
    "interrupted": 130,  # Ctrl-C or SIGTERM on the launcher
}


@dataclass
class FleetResult:
    out: Path
    run_id: str
    endpoint: str
    wall_s: float
    stop_reason: str
    failures: list[ChildFailure] = field(default_factory=list)
    workdir: Path | None = None  # the resolved scenario and children's stderr, kept on failure

    @property
    def outcome(self) -> str:
        """complete, failed children, aborted or interrupted (see :data:`EXIT_CODES`)."""
        if self.stop_reason.startswith("interrupted"):
            return "interrupted"
        if self.stop_reason.startswith("aborted"):
            return "aborted"
        return "failed children" if self.failures else "complete"

    @property
    def exit_code(self) -> int:
        return EXIT_CODES[self.outcome]


@dataclass
class _Child:
    role: str
    proc: subprocess.Popen[bytes]
    stderr_path: Path
    reported: bool = False

    def tail(self, lines: int = 15) -> str:
        try:
            text = self.stderr_path.read_text(errors="replace")
        except OSError:
            return ""
        return "\n".join(text.strip().splitlines()[-lines:])


class _Interrupted(Exception):
    pass


@contextlib.contextmanager
def _sigterm_as_interrupt() -> Iterator[None]:
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum: int, frame: FrameType | None) -> None:
        del frame
        raise _Interrupted(signal.Signals(signum).name)

    old_term = signal.signal(signal.SIGTERM, handler)
    old_int = signal.signal(signal.SIGINT, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, old_term)
        signal.signal(signal.SIGINT, old_int)


def _spawn(
    role: str,
    args: list[str],
    workdir: Path,
    security: RunSecurity | None = None,
    tls: TlsFiles | None = None,
) -> _Child:
    stderr_path = workdir / f"{role.replace('/', '-')}.stderr"
    # a secure child gets the path of its own credentials file (the password is only
    # that file's content, readable by this user alone: never an argument or a variable)
    if security is not None:
        args = [*args, "--credentials", str(security.files[role])]
    if tls is not None:
        args = [*args, "--tls", str(tls.ca.parent)]
    cmd = [sys.executable, "-m", "delayfleet.launch", *args]
    # the launcher's pid: a child tells a dead launcher from a liveliness hiccup by it
    env = dict(os.environ, PYTHONUNBUFFERED="1", **{LAUNCHER_PID_ENV: str(os.getpid())})
    for name in (CREDENTIALS_ENV, TLS_ENV):  # never the launcher's own, if it has any
        env.pop(name, None)
    with open(stderr_path, "wb") as err:
        proc = subprocess.Popen(
            cmd,
            stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL,
            stderr=err,
            env=env,
            start_new_session=True,
        )
    return _Child(role, proc, stderr_path)


def run_fleet(scenario: Scenario, opts: FleetOptions) -> FleetResult:
    """Run the scenario as a distributed fleet; returns when every child has ended."""
    wall0 = time.monotonic()
    if not 0 <= opts.agent_nice <= 19:
        raise FleetError(f"agent_nice must be in 0..19, got {opts.agent_nice}")
    run_id = opts.run_id or new_run_id()
    keys = Keys(run_id)
    workdir = Path(tempfile.mkdtemp(prefix=f"delayfleet-{run_id}-"))
    scen_path = workdir / "scenario.toml"
    scen_path.write_text(scenario.to_toml())
    opts.out.parent.mkdir(parents=True, exist_ok=True)
    tls = TlsFiles.of(opts.tls) if opts.tls is not None else None
    security = (
        None if opts.insecure else make_run_security(workdir, keys, scenario.robots, opts.shards)
    )
    router, endpoint = open_router(opts.listen, security=security, tls=tls)
    children: list[_Child] = []
    failures: list[ChildFailure] = []
    alive: set[str] = set()
    alive_lock = threading.Lock()
    latest_progress: list[ProgressMsg] = []
    stop_heard: list[str] = []
    stop_reason = "end of run"
    subs: list[Any] = []

    digest = scenario.digest()
    mismatched: dict[str, str] = {}  # role -> the digest of the scenario it runs

    def on_alive(sample: Any) -> None:
        key = str(sample.key_expr)
        role = keys.role_of_alive(key)
        if role is None:
            return
        with alive_lock:
            if sample.kind == zenoh.SampleKind.PUT:
                other = keys.digest_of_alive(key)
                if other != digest and role != "launcher":
                    mismatched[role] = str(other)
                else:
                    alive.add(role)
            else:
                alive.discard(role)

    def on_progress(sample: Any) -> None:
        with contextlib.suppress(WireError):
            latest_progress[:] = [ProgressMsg.decode(sample.payload.to_bytes(), scenario.robots)]

    def on_stop(sample: Any) -> None:
        with contextlib.suppress(WireError):
            stop_heard.append(StopMsg.decode(sample.payload.to_bytes(), scenario.robots).reason)

    def check_children(running: bool) -> None:
        for c in children:
            code = c.proc.poll()
            if code is None or c.reported:
                continue
            c.reported = True
            # exit 0 is a failure only if the child left a run that nobody stopped
            if code != 0 or (running and not stop_heard):
                failures.append(ChildFailure(c.role, code, c.tail()))
                if c.role != "world":  # the log says who died, when, with which code
                    with contextlib.suppress(zenoh.ZError):
                        router.put(
                            keys.child_exit, ChildExitMsg(c.role, code, time.time_ns()).encode()
                        )

    token = None
    live = None
    try:
        with _sigterm_as_interrupt():
            if opts.live_port is not None:
                from delayfleet.launch.live import FleetLive, live_banner

                live = FleetLive(scenario, opts.live_port, router, keys.live)
                if opts.announce is not None:
                    opts.announce(live_banner(live.server))
                if opts.on_live is not None:
                    opts.on_live(live.server)
            subs.append(
                router.liveliness().declare_subscriber(keys.alive_all, on_alive, history=True)
            )
            subs.append(router.declare_subscriber(keys.progress, on_progress))
            subs.append(router.declare_subscriber(keys.stop, on_stop))
            token = router.liveliness().declare_token(keys.alive("launcher", digest))
            common = ["--connect", endpoint, "--run-id", run_id]
            # the agent adds this niceness to its own (os.nice): agents end up at the
            # launcher's niceness + agent_nice, the world and the relays stay at the launcher's
            nice = ["--nice", str(opts.agent_nice)] if opts.agent_nice else []
            children.append(
                _spawn(
                    "world",
                    [
                        "world",
                        str(scen_path),
                        *common,
                        "--out",
                        str(opts.out),
                        *(["--live"] if live is not None else []),
                    ],
                    workdir,
                    security,
                    tls,
                )
            )
            for k in range(opts.shards):
                children.append(
                    _spawn(
                        f"netem/{k}",
                        [
                            "netem",
                            str(scen_path),
                            *common,
                            "--shard",
                            str(k),
                            "--shards",
                            str(opts.shards),
                        ],
                        workdir,
                        security,
                        tls,
                    )
                )
            for i in range(scenario.robots):
                if i not in opts.remote_agents:
                    children.append(
                        _spawn(
                            f"agent/{i}",
                            ["agent", str(scen_path), "--id", str(i), *common, *nice],
                            workdir,
                            security,
                            tls,
                        )
                    )
            expected = (
                {"world"}
                | {f"netem/{k}" for k in range(opts.shards)}
                | {f"agent/{i}" for i in range(scenario.robots)}
            )
            if opts.remote_agents and opts.announce:
                for i in sorted(opts.remote_agents):
                    how = (
                        f"delayfleet agent SCENARIO --id {i} --connect {endpoint} --run-id {run_id}"
                    )
                    if security is not None:
                        cred = security.files[f"agent/{i}"]
                        opts.announce(f"credentials of remote robot {i}: {cred}")
                        how += f" --credentials {cred.name}"
                    if tls is not None:
                        how += " --tls CERTS_DIR"
                    opts.announce(f"waiting for remote robot {i}: {how}")
            deadline = time.monotonic() + opts.ready_timeout_s
            while True:
                with alive_lock:
                    missing = expected - alive
                    wrong = dict(mismatched)
                if wrong:
                    raise StartError(_mismatch(wrong, digest))
                if not missing:
                    break
                check_children(running=True)
                if failures:
                    raise StartError(_describe("a role died while starting", failures))
                if time.monotonic() > deadline:
                    raise StartError(
                        f"roles not ready after {opts.ready_timeout_s:g} s: {', '.join(sorted(missing))}"
                    )
                time.sleep(0.02)
            t0 = time.time_ns() + int(START_MARGIN_S * 1e9)
            end = t0 + round(scenario.run.duration_s * 1e9)
            start_msg = StartMsg(t0, end).encode()
            world = children[0]
            next_start = 0.0
            while world.proc.poll() is None:
                if time.monotonic() >= next_start:
                    router.put(keys.start, start_msg)  # repeated: a late joiner still hears it
                    next_start = time.monotonic() + 0.5
                n_fail = len(failures)
                check_children(running=time.time_ns() < end)
                if len(failures) > n_fail and opts.on_failure == "abort":
                    stop_reason = _describe("aborted", failures[n_fail:])
                    router.put(keys.stop, StopMsg(stop_reason).encode())
                    break
                if stop_heard and stop_reason == "end of run":
                    stop_reason = stop_heard[0]
                if opts.progress is not None and latest_progress:
                    opts.progress(latest_progress[0], failures)
                time.sleep(0.05)
            if world.proc.returncode not in (0, None) and stop_reason == "end of run":
                stop_reason = f"the world exited with code {world.proc.returncode}: run cut short"
    except _Interrupted as sig:
        stop_reason = f"interrupted ({sig})"
        router.put(keys.stop, StopMsg(stop_reason).encode())
    finally:
        _shutdown(children, router, keys, stop_reason)
        check_children(running=False)
        if live is not None:
            live.close()
        for sub in subs:
            sub.undeclare()
        if token is not None:
            token.undeclare()
        router.close()
    if opts.progress is not None and latest_progress:
        opts.progress(latest_progress[0], failures)
    world_child = children[0] if children else None
    if (
        world_child is not None
        and world_child.proc.returncode not in (0, None)
        and not opts.out.exists()
    ):
        raise FleetError(_describe("the world failed and wrote no log", failures))
    kept: Path | None = workdir
    if not failures:  # the children's stderr is only worth keeping when one failed
        shutil.rmtree(workdir, ignore_errors=True)
        kept = None
    return FleetResult(
        opts.out, run_id, endpoint, time.monotonic() - wall0, stop_reason, failures, kept
    )


def _shutdown(children: list[_Child], router: Any, keys: Keys, reason: str) -> None:
    """Agents and relays first, the world last (it finishes the MCAP file)."""
    if not children:
        return
    others = [c for c in children if c.role != "world"]
    world = [c for c in children if c.role == "world"]
    if any(c.proc.poll() is None for c in children) and reason != "end of run":
        with contextlib.suppress(zenoh.ZError):
            router.put(keys.stop, StopMsg(reason).encode())
    for group in (others, world):
        deadline = time.monotonic() + STOP_GRACE_S
        for c in group:
            _wait(c.proc, deadline)
        for c in group:
            if c.proc.poll() is None:
                c.proc.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + STOP_GRACE_S
        for c in group:
            _wait(c.proc, deadline)
        for c in group:
            if c.proc.poll() is None:
                c.proc.kill()
                c.proc.wait()


def _wait(proc: subprocess.Popen[bytes], deadline: float) -> None:
    with contextlib.suppress(subprocess.TimeoutExpired):
        proc.wait(timeout=max(0.0, deadline - time.monotonic()))


def _mismatch(wrong: dict[str, str], digest: str) -> str:
    roles = ", ".join(f"{r} (scenario digest {d})" for r, d in sorted(wrong.items()))
    return (
        f"refused: {roles} run(s) another scenario than the launcher's (digest {digest}). "
        "Start every role with the same scenario file and the same --set overrides; "
        "`delayfleet validate SCENARIO [--set ...]` prints the resolved scenario on each "
        "host to compare"
    )


def _describe(what: str, failures: list[ChildFailure]) -> str:
    parts = [what + ":"]
    for f in failures:
        parts.append(f"  {f.role} exited with code {f.exit_code}")
        if f.stderr_tail:
            parts.extend("    | " + line for line in f.stderr_tail.splitlines())
    return "\n".join(parts)


def run_processes(run_id: str) -> dict[int, list[str]]:
    """Live processes (pid -> command line) whose command line names this run id (Linux /proc)."""
    found: dict[int, list[str]] = {}
    me = os.getpid()
    for entry in os.listdir("/proc"):
        if not entry.isdigit() or int(entry) == me:
            continue
        try:
            with open(f"/proc/{entry}/cmdline", "rb") as f:
                cmd = [p.decode(errors="replace") for p in f.read().split(b"\0") if p]
            with open(f"/proc/{entry}/stat") as f:
                state = f.read().rsplit(")", 1)[1].split()[0]
        except (OSError, IndexError):
            continue
        if state != "Z" and run_id in cmd:
            found[int(entry)] = cmd
    return found
