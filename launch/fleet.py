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
import math
import os
import shlex
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import zenoh

from delayfleet.bus import open_router, with_host
from delayfleet.errors import FleetError, StartError, WireError
from delayfleet.fidelity import WarningThrottle
from delayfleet.keys import Keys, new_run_id
from delayfleet.launch.realtime import (
    AGENT_PRIORITY,
    WORLD_PRIORITY,
    Raised,
    raise_native_threads,
    realtime_problem,
)
from delayfleet.launch.signals import SignalsOnce
from delayfleet.outputs import reserve_file
from delayfleet.role import LAUNCHER_GRACE_S, LAUNCHER_PID_ENV, NOT_STARTED, not_ready_reason
from delayfleet.scenario import Scenario
from delayfleet.security import CREDENTIALS_ENV, TLS_ENV, RunSecurity, TlsFiles, make_run_security
from delayfleet.wire import (
    ChildExitMsg,
    ClockPing,
    ClockPong,
    ClockReport,
    ProgressMsg,
    StartMsg,
    StopMsg,
    child_exit_text,
)

__all__ = [
    "EXIT_CODES",
    "ChildFailure",
    "FleetOptions",
    "FleetResult",
    "run_fleet",
    "run_processes",
    "sweep_work_folders",
]

WORK_PREFIX = "delayfleet-"  # work folders: <temp dir>/delayfleet-<run-id>-<random>
LAUNCHER_FILE = "launcher.pid"  # in a work folder: "<pid> <start time>" of its launcher
START_MARGIN_S = 1.0  # t0 = ready time + this: every role hears ctl/start and settles first
STOP_GRACE_S = 4.0  # after ctl/stop, SIGTERM; after as long again, SIGKILL
END_HOLD_S = 10.0
"""From the run's end (or a stop heard), signals are held while the world settles and
closes its log (well under a second on this machine), for at most this long [s]: a world
still running then (hung, or stopped by SIGSTOP) no longer shields the launcher. A signal
held meanwhile acts then, as an interrupt (the fleet is stopped within the shutdown's
graces), and so does any later one."""
REMOTE_GRACE_S = LAUNCHER_GRACE_S
"""A remote agent's liveliness token gone this long during the run [s]: it is lost (the
grace an agent gives its launcher's token, :data:`~delayfleet.role.LAUNCHER_GRACE_S`: a
stall or a lease hiccup shorter than this is survived on both sides)."""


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
    remote_grace_s: a remote agent whose liveliness token has been gone this long during
        the run is lost [s] (a child failure, a ``child_exit`` event): the launcher cannot
        see its process, and a shorter absence is a stall it survives (default
        :data:`REMOTE_GRACE_S`).
    end_hold_s: how long signals are held from the run's end or a stop heard, while the
        world closes its log [s] (default :data:`END_HOLD_S`).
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
    realtime: the router (this process's threads, for the run) and every local role
        under SCHED_RR, the world and relays above the agents
        (:mod:`delayfleet.launch.realtime`).
    live_port: serve the live view (:class:`~delayfleet.launch.live.FleetLive`: a Foxglove
        WebSocket server in this launcher process, fed by the world's ``live`` batches)
        on 127.0.0.1 at this port (0: a free one); None: no live view.
    on_live: called with the live server once it listens (its ``port``; ``announce`` gets
        the address too).
    on_spawn: called once the router (and the live view) are open, before the roles are
        spawned (the command says "starting N processes" then, not before a port in use
        refuses the run).
    warn: called with a text each time the world judges the fleet unfaithful (missed
        ticks, relay error or delivered delay beyond :mod:`delayfleet.fidelity`'s
        thresholds in a window of the run).
    """

    out: Path
    on_failure: Literal["continue", "abort"] = "continue"
    shards: int = 1
    listen: str | None = None
    run_id: str | None = None
    remote_agents: frozenset[int] = frozenset()
    ready_timeout_s: float = 60.0
    remote_grace_s: float = REMOTE_GRACE_S
    end_hold_s: float = END_HOLD_S
    agent_nice: int = 0
    progress: Callable[[ProgressMsg, list[ChildFailure]], None] | None = None
    announce: Callable[[str], None] | None = None
    insecure: bool = False
    tls: Path | None = None
    realtime: bool = False
    live_port: int | None = None
    on_live: Callable[[Any], None] | None = None
    warn: Callable[[str], None] | None = None
    on_spawn: Callable[[], None] | None = None

    def __post_init__(self) -> None:
        if self.realtime and self.agent_nice:
            raise FleetError(
                "--agent-nice orders nothing among real-time threads (--realtime already "
                "puts the agents below the world and the relays): give one of them"
            )
        if self.realtime and (problem := realtime_problem(WORLD_PRIORITY)) is not None:
            raise FleetError(problem)  # before anything is made
        if self.on_failure not in ("continue", "abort"):
            raise FleetError(f"on_failure must be continue or abort, got {self.on_failure!r}")
        if self.shards < 1:
            raise FleetError(f"shards must be >= 1 (netem relay processes), got {self.shards}")
        if not self.end_hold_s >= 0:  # (NaN too); inf: held until the world is done
            raise FleetError(f"end_hold_s must be >= 0 [s] (inf: no limit), got {self.end_hold_s}")
        if self.tls is not None and self.insecure:
            raise FleetError(
                "--tls and --insecure contradict each other (--insecure turns authentication "
                "and access control off): give one of them"
            )
        if self.tls is not None and self.listen is not None and not self.listen.startswith("tls/"):
            raise FleetError(f"with TLS the router listens on a tls/ endpoint, got {self.listen}")
        if self.tls is None and self.listen is not None and self.listen.startswith("tls/"):
            # (Zenoh's own error came after the roles were spawned: "Missing TLS private key")
            raise FleetError(
                f"--listen {self.listen} needs --tls DIR, the certificates the router serves "
                "(make them with `delayfleet certs DIR`)"
            )


END_MARGIN_NS = 2_000_000_000
"""A remote agent's token gone this long before the run's end [ns] and not back is lost
(one gone later may be its agent leaving at the end, on a clock up to a few ms off)."""
WORLD_EARLY_NS = 1_000_000_000
"""A world that exits this long before the run's end without a stop request left it [ns]."""
STOP_HEARD_WAIT_S = 0.5
"""How long a world that left early is given for its stop request (a divergence, put just
before it exited) to reach the launcher [s]."""


class Tokens:
    """The liveliness tokens each role holds with the run's scenario digest, and when each
    remote role (``remote``) last lost its last one: a role is gone only when it holds
    none (a second token under its key, e.g. a stray agent with a stale scenario, that
    goes does not make the role gone). Times are wall-clock ns (the run's ``end`` is)."""

    def __init__(self, remote: set[str]) -> None:
        self.remote = remote
        self.held: dict[str, set[str]] = {}
        self.gone_since: dict[str, int] = {}  # remote role -> when it lost its last token
        self.counted: set[str] = set()  # remote roles reported lost (once each)

    def put(self, role: str, key: str) -> None:
        self.held.setdefault(role, set()).add(key)
        self.gone_since.pop(role, None)

    def delete(self, role: str, key: str, now_ns: int) -> bool:
        """Forget ``key``; whether ``role`` still holds a token of the run."""
        keys = self.held.get(role, set())
        if key not in keys:
            return bool(keys)  # not one of the run's (another digest): changes nothing
        keys.discard(key)
        if not keys and role in self.remote:
            self.gone_since.setdefault(role, now_ns)
        return bool(keys)

    def lost(
        self, now_ns: int, grace_s: float, before_ns: int | None = None
    ) -> list[tuple[str, int, float]]:
        """(role, when it went [ns], how long it has been gone [s]) of each remote role not
        yet reported that has been gone longer than ``grace_s`` (or, with ``before_ns``,
        since before that instant, however long), each once."""
        out = []
        for role, since in sorted(self.gone_since.items()):
            if role in self.counted:
                continue
            gone_s = round((now_ns - since) / 1e9, 1)
            if gone_s > grace_s or (before_ns is not None and since < before_ns):
                self.counted.add(role)
                out.append((role, since, gone_s))
        return out


@dataclass(frozen=True)
class ChildFailure:
    """A child that ended badly: its role, exit code and the tail of its stderr; or (exit
    code None) a remote role lost: no liveliness for ``lost_s`` [s]."""

    role: str
    exit_code: int | None
    stderr_tail: str
    lost_s: float | None = None

    @property
    def what(self) -> str:
        return child_exit_text(self.exit_code, self.lost_s)


# How a run ended, and the exit code ``delayfleet run`` gives it (documented in the README;
# 2 is every user mistake, reported before anything starts)
EXIT_CODES: dict[str, int] = {
    "complete": 0,  # ran to its end (or stopped on divergence, a result), every child fine
    "failed children": 1,  # ran on with --on-failure continue while children died
    "aborted": 3,  # a child died and --on-failure abort stopped the run, or a stop request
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
    # signals held while the run ended or stopped (a Ctrl-C after its end, while the world
    # closed its log; a second one during a stop): they changed nothing
    held_signals: tuple[str, ...] = ()

    @property
    def outcome(self) -> str:
        """complete, failed children, aborted or interrupted (see :data:`EXIT_CODES`)."""
        if self.stop_reason.startswith("interrupted"):
            return "interrupted"
        # the world's death ends the run whatever --on-failure says (and whether its own
        # last word, e.g. a full disk, or the launcher's notice of its exit came first)
        if self.stop_reason.startswith("aborted") or any(f.role == "world" for f in self.failures):
            return "aborted"
        # stopped before its end by a stop request that was neither its end nor the world's
        # divergence (only the roles may send one; with --insecure, anyone): cut short
        if self.stop_reason != "end of run" and not self.stop_reason.startswith("diverged"):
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
    # stopped by the launcher before it was ready (it could not hear ctl/stop): its exit is
    # no failure
    stopped_starting: bool = False

    def tail(self, lines: int = 15) -> str:
        try:
            text = self.stderr_path.read_text(errors="replace")
        except OSError:
            return ""
        return "\n".join(text.strip().splitlines()[-lines:])


class _Interrupted(Exception):
    pass


class _Hold:
    """Holds the launcher's signals from the run's end (a timer's thread) or a stop heard
    (Zenoh's), for at most ``hold_s`` (:data:`END_HOLD_S`): the wait loop then releases
    them (:meth:`expired`, :meth:`release`), for good. Under a lock, so that a hold that
    comes as the release is made cannot undo it."""

    def __init__(self, hold_s: float) -> None:
        self.once: SignalsOnce | None = None
        ns = hold_s * 1e9  # (1e300 s is finite, its ns are not)
        self.hold_ns = round(ns) if math.isfinite(ns) else None  # None: no limit
        self.since_ns: int | None = None  # when the hold began (host clock)
        self.released = False
        self._lock = threading.Lock()

    def hold(self) -> None:
        """From now on every signal is held (the run has reached its end, or stops)."""
        with self._lock:
            if self.once is not None and not self.released:
                self.once.stopping = True
                if self.since_ns is None:
                    self.since_ns = time.time_ns()

    def expired(self, now_ns: int) -> bool:
        """Whether signals have been held for ``hold_s`` by ``now_ns`` (and still are)."""
        since, hold = self.since_ns, self.hold_ns
        return (
            not self.released and since is not None and hold is not None and now_ns - since >= hold
        )

    def release(self) -> str | None:
        """Let signals act again (in the main thread); the first one held meanwhile, which
        the caller then acts on (none of those held stays in the noted ones), or None."""
        with self._lock:
            self.released = True
            once = self.once
            if once is None:
                return None
            first = once.noted[0] if once.noted else None
            if first is not None:  # it acts, for every one held (a second, from timeout(1)'s
                once.noted.clear()  # signal to the group, changes nothing more)
                once.fired = True  # a plain store: any later one is noted, as after a first
            once.stopping = False
            return first


def _signals_once() -> SignalsOnce:
    """The first SIGTERM or SIGINT raises _Interrupted while the launcher runs its fleet,
    even if SIGINT was ignored when it started (a launcher started in a shell's background,
    or by a harness that ignores SIGINT, must still stop its fleet on kill -INT); any later
    one until the fleet is stopped is held (:meth:`SignalsOnce.held` around the stopping)."""
    return SignalsOnce(_Interrupted, (signal.SIGTERM, signal.SIGINT), keep_ignored=False)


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


def shards_problem(scenario: Scenario, shards: int) -> str | None:
    """Why ``shards`` relays do not fit ``scenario`` (links are split by destination, so
    a relay beyond one per robot would own no link), else None."""
    if shards > scenario.robots:
        return (
            f"--shards {shards} exceeds the {scenario.robots} robots: links are split among "
            "the relays by destination, so at most one relay per robot has any"
        )
    return None


def run_fleet(scenario: Scenario, opts: FleetOptions) -> FleetResult:
    """Run the scenario as a distributed fleet; returns when every child has ended."""
    wall0 = time.monotonic()
    if not 0 <= opts.agent_nice <= 19:
        raise FleetError(f"agent_nice must be in 0..19, got {opts.agent_nice}")
    if (problem := shards_problem(scenario, opts.shards)) is not None:
        raise FleetError(problem)
    run_id = opts.run_id or new_run_id()
    keys = Keys(run_id)
    # the log is checked (and created) before any child exists: a world that cannot write
    # its log is never started
    reserve_file(opts.out, force=True, what="log")
    tls = TlsFiles.of(opts.tls) if opts.tls is not None else None
    sweep_work_folders()
    workdir = Path(tempfile.mkdtemp(prefix=f"{WORK_PREFIX}{run_id}-"))
    raised: list[Raised] = []  # the router's threads, raised by _run_in (realtime)
    try:
        (workdir / LAUNCHER_FILE).write_text(_launcher_stamp(os.getpid()))
        scen_path = workdir / "scenario.toml"
        scen_path.write_text(scenario.to_toml())
        security = (
            None
            if opts.insecure
            else make_run_security(workdir, keys, scenario.robots, opts.shards)
        )
        return _run_in(
            scenario, opts, run_id, keys, workdir, scen_path, tls, security, wall0, raised
        )
    except BaseException as exc:
        kept = _tidy_work_folder(workdir, keep=True)  # a failed start: keep what explains it
        if kept is not None and isinstance(exc, FleetError):
            exc.args = (f"{exc}\nchildren's stderr kept in {kept}",)
        raise
    finally:
        for r in raised:  # as they were (a caller's process is left as it was)
            r.restore()


def _run_in(
    scenario: Scenario,
    opts: FleetOptions,
    run_id: str,
    keys: Keys,
    workdir: Path,
    scen_path: Path,
    tls: TlsFiles | None,
    security: RunSecurity | None,
    wall0: float,
    raised: list[Raised],
) -> FleetResult:
    router, endpoint = open_router(opts.listen, security=security, tls=tls)
    if opts.realtime:  # the router's threads (Zenoh's, started by the open), not ours
        raised.append(raise_native_threads(WORLD_PRIORITY))
    children: list[_Child] = []
    failures: list[ChildFailure] = []
    alive: set[str] = set()
    ever_alive: set[str] = set()  # every role whose token was seen: it hears ctl/stop
    alive_lock = threading.Lock()
    latest_progress: list[ProgressMsg] = []
    unfaithful: list[ProgressMsg] = []  # the progress messages that judged it so
    throttle = WarningThrottle()  # at most one warning every WARN_EVERY_S of run time

    def show_unfaithful(*, final: bool = False) -> None:
        """Warn of the unfaithful windows judged since the last call (throttled); ``final``:
        also of what the throttle held back."""
        while unfaithful:
            p = unfaithful.pop(0)
            text = throttle.offer(p.t, p.unfaithful)
            if opts.warn is not None and text is not None:
                opts.warn(text)
        held = throttle.flush() if final else None
        if opts.warn is not None and held is not None:
            opts.warn(held)

    stop_heard: list[str] = []
    stop_heard_ns: list[int] = []  # when each was heard (host clock)
    stop_reason = "end of run"
    # the fleet's SignalsOnce, once made: a stop heard (the world's divergence, its end, an
    # abort) makes every later signal held, as the run's end does (at_end), for a while
    hold = _Hold(opts.end_hold_s)
    at_end: threading.Timer | None = None  # holds every signal from the run's end on
    subs: list[Any] = []

    digest = scenario.digest()
    mismatched: dict[
        str, str
    ] = {}  # role -> the identity (digest.fingerprint) of the scenario it runs

    tokens = Tokens({f"agent/{i}" for i in opts.remote_agents})

    def on_alive(sample: Any) -> None:
        key = str(sample.key_expr)
        role = keys.role_of_alive(key)
        if role is None:
            return
        with alive_lock:
            if sample.kind == zenoh.SampleKind.PUT:
                other = str(keys.digest_of_alive(key))
                if other.partition(".")[0] != digest and role != "launcher":
                    mismatched[role] = other
                else:
                    tokens.put(role, key)
                    alive.add(role)
                    ever_alive.add(role)
            elif not tokens.delete(role, key, time.time_ns()):  # its last token of the run
                alive.discard(role)

    def report_lost(found: list[tuple[str, int, float]]) -> None:
        for role, at_ns, lost_s in found:
            failures.append(ChildFailure(role, None, "", lost_s=lost_s))
            with contextlib.suppress(zenoh.ZError):
                msg = ChildExitMsg(role, None, at_ns, lost_s=lost_s)
                router.put(keys.child_exit, msg.encode())

    def check_remote() -> None:
        """A remote agent gone longer than the grace is a failed child (once)."""
        with alive_lock:
            found = tokens.lost(time.time_ns(), opts.remote_grace_s)
        report_lost(found)

    def on_progress(sample: Any) -> None:
        with contextlib.suppress(WireError):
            p = ProgressMsg.decode(sample.payload.to_bytes(), scenario.robots)
            latest_progress[:] = [p]
            if p.unfaithful:
                unfaithful.append(p)

    def on_stop(sample: Any) -> None:
        with contextlib.suppress(WireError):
            stop_heard.append(StopMsg.decode(sample.payload.to_bytes(), scenario.robots).reason)
            stop_heard_ns.append(time.time_ns())
            hold.hold()  # the run is ending: a signal from now on cuts nothing short

    def check_children(running: bool) -> None:
        for c in children:
            code = c.proc.poll()
            if code is None or c.reported:
                continue
            if c.stopped_starting:  # asked to (it started too late to hear ctl/stop)
                c.reported = True
                continue
            # exit 0 is a failure only if the child left a run that nobody stopped
            if code != 0 or (running and not stop_heard):
                # recorded before it is marked (a signal in between loses no failure), and
                # its stderr's tail read last (reading a file is where a signal lands)
                failures.append(ChildFailure(c.role, code, ""))
                c.reported = True
                failures[-1] = ChildFailure(c.role, code, c.tail())
                if c.role != "world":  # the log says who died, when, with which code
                    with contextlib.suppress(zenoh.ZError):
                        router.put(
                            keys.child_exit, ChildExitMsg(c.role, code, time.time_ns()).encode()
                        )
            else:
                c.reported = True

    token = None
    live = None
    # the first Ctrl-C or SIGTERM interrupts; any later one, until the fleet is stopped, is
    # held (one in the gap before the stopping began could cut it short)
    with _signals_once() as once:
        hold.once = once
        try:
            if opts.live_port is not None:
                from delayfleet.launch.live import FleetLive, live_banner

                live = FleetLive(scenario, opts.live_port, router, keys.live)
                if opts.announce is not None:
                    opts.announce(live_banner(live.server, scenario))
                if opts.on_live is not None:
                    opts.on_live(live.server)
            subs.append(
                router.liveliness().declare_subscriber(keys.alive_all, on_alive, history=True)
            )
            subs.append(router.declare_subscriber(keys.progress, on_progress))
            subs.append(router.declare_subscriber(keys.stop, on_stop))
            token = router.liveliness().declare_token(keys.alive("launcher", digest))
            common = ["--connect", endpoint, "--run-id", run_id]
            if opts.on_spawn is not None:
                opts.on_spawn()
            # the agent adds this niceness to its own (os.nice): agents end up at the
            # launcher's niceness + agent_nice, the world and the relays stay at the launcher's
            nice = ["--nice", str(opts.agent_nice)] if opts.agent_nice else []
            rt_world = ["--realtime", str(WORLD_PRIORITY)] if opts.realtime else []
            rt_agent = ["--realtime", str(AGENT_PRIORITY)] if opts.realtime else []
            children.append(
                _spawn(
                    "world",
                    [
                        "world",
                        str(scen_path),
                        *common,
                        "--out",
                        str(opts.out),
                        "--force",
                        *(["--live"] if live is not None else []),
                        *rt_world,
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
                            *rt_world,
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
                            ["agent", str(scen_path), "--id", str(i), *common, *nice, *rt_agent],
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
                # the resolved scenario (every --set applied): the remote robot must run
                # exactly it, and the launcher alone knows the overrides it was given
                opts.announce(
                    f"this run's resolved scenario (every --set applied): {scen_path}; copy it "
                    "to each remote robot's host"
                )
                remote_endpoint = _remote_endpoint(opts.listen, endpoint)
                if remote_endpoint != endpoint:
                    opts.announce(
                        f"HOST below: an address of this machine that the robot's host "
                        f"reaches (the router listens on every address: {opts.listen})"
                    )
                # the command with this host's paths (as printed, it runs here: a robot on
                # loopback); on another host, the paths of the copies
                opts.announce(
                    "on another host, copy the files each command names there and give "
                    "their paths"
                    + (
                        f" (for --tls, a folder holding ca.pem, client.pem and client.key of "
                        f"{opts.tls.resolve()}: not one of its own, whose CA the router does not trust)"
                        if opts.tls is not None
                        else ""
                    )
                )
                for i in sorted(opts.remote_agents):
                    # quoted for a shell: a path with a space (TMPDIR) runs as printed
                    how = (
                        f"delayfleet agent {shlex.quote(str(scen_path))} --id {i} --connect "
                        f"{remote_endpoint} --run-id {run_id}"
                    )
                    if security is not None:
                        cred = security.files[f"agent/{i}"]
                        opts.announce(f"credentials of remote robot {i}: {cred}")
                        how += f" --credentials {shlex.quote(str(cred))}"
                    if opts.tls is not None:
                        how += f" --tls {shlex.quote(str(opts.tls.resolve()))}"
                    if opts.realtime:  # as the local agents are (where its host allows it)
                        how += f" --realtime {AGENT_PRIORITY}"
                    opts.announce(f"waiting for remote robot {i}: {how}")
            deadline = time.monotonic() + opts.ready_timeout_s
            while True:
                with alive_lock:
                    missing = expected - alive
                    wrong = dict(mismatched)
                if wrong:
                    raise StartError(_mismatch(wrong, scenario))
                if not missing:
                    break
                check_children(running=True)
                if failures:
                    raise StartError(_describe("a role died while starting", failures))
                if time.monotonic() > deadline:
                    raise StartError(not_ready_reason(opts.ready_timeout_s, missing))
                time.sleep(0.02)
            clocks = measure_clocks(router, keys, sorted(expected), scenario.robots)
            router.put(keys.clock_report, ClockReport(tuple(clocks)).encode())
            for role, offset, rtt in clocks:
                if abs(offset) > CLOCK_WARN_NS and opts.announce is not None:
                    opts.announce(
                        f"warning: the clock of {role} is {offset * 1e-6:+.1f} ms off the "
                        f"launcher's (+- {rtt * 0.5e-6:.1f} ms): delays measured on its links "
                        "are off by as much"
                    )
            t0 = time.time_ns() + int(START_MARGIN_S * 1e9)
            end = t0 + round(scenario.run.duration_s * 1e9)
            # from the run's end on, the world settles and closes its log: a signal then
            # is held, not taken as an interrupt of a run that is whole (it read as
            # "interrupted", exit 130, beside a log saying "end of run"), and the outcome
            # is judged as without it. A plain store, from a timer's thread (the wait loop
            # below may wake late on a busy machine); released after opts.end_hold_s
            at_end = threading.Timer(max(0.0, (end - time.time_ns()) * 1e-9), hold.hold)
            at_end.daemon = True
            at_end.start()
            start_msg = StartMsg(t0, end).encode()
            world = children[0]
            next_start = 0.0
            while world.proc.poll() is None:
                if time.monotonic() >= next_start:
                    router.put(keys.start, start_msg)  # repeated: a late joiner still hears it
                    next_start = time.monotonic() + 0.5
                n_fail = len(failures)
                check_children(running=time.time_ns() < end)
                if time.time_ns() < end:
                    check_remote()
                if len(failures) > n_fail and opts.on_failure == "abort":
                    # one line (the CLI prints each failure's stderr tail on its own)
                    stop_reason = "aborted: " + "; ".join(
                        f"{f.role} {f.what}" for f in failures[n_fail:]
                    )
                    router.put(keys.stop, StopMsg(stop_reason).encode())
                    break
                if stop_heard and stop_reason == "end of run":
                    stop_reason = stop_heard[0]
                if opts.progress is not None and latest_progress:
                    opts.progress(latest_progress[0], failures)
                show_unfaithful()
                if hold.expired(time.time_ns()):  # the world is still not done: a signal
                    held = hold.release()  # held meanwhile acts now, as any later one will
                    if held is not None:
                        raise _Interrupted(held)
                time.sleep(0.05)
            left_ns = time.time_ns()  # the world's exit, seen
            # a stop the world put just before it exited may still be on its way here
            hear_by = time.monotonic() + STOP_HEARD_WAIT_S
            while stop_reason == "end of run" and not stop_heard and time.monotonic() < hear_by:
                if left_ns >= end - WORLD_EARLY_NS:
                    break  # it left at the end: nothing to wait for
                time.sleep(0.01)
            if stop_heard and stop_reason == "end of run":
                stop_reason = stop_heard[0]
            if world.proc.returncode not in (0, None) and stop_reason == "end of run":
                # the run cannot go on without it, whatever --on-failure says: aborted
                stop_reason = (
                    f"aborted: the world exited with code {world.proc.returncode}: run cut short"
                )
            elif stop_reason == "end of run" and left_ns < end - WORLD_EARLY_NS:
                # it left the run before its end, and nobody said why (its SIGTERM, say)
                stop_reason = (
                    f"aborted: the world left {(end - left_ns) / 1e9:.1f} s before the run's end"
                )
            # gone before the run's last END_MARGIN_NS (its end, or a stop: the agents leave
            # when they hear it) and not back: lost, even within the last grace
            ended = min([end, left_ns, *stop_heard_ns[:1]])
            with alive_lock:
                found = tokens.lost(ended, opts.remote_grace_s, before_ns=ended - END_MARGIN_NS)
            report_lost(found)
        except _Interrupted as sig:
            stop_reason = f"interrupted ({sig})"
            router.put(keys.stop, StopMsg(stop_reason).encode())
        except StartError as exc:  # every role, a remote one too, is told why (_shutdown):
            once.stopping = True  # first, a plain store (see SignalsOnce): the error is raised
            # in one line within StopMsg's 1024 characters (a longer one is dropped as invalid)
            first = str(exc).splitlines()[0] if str(exc) else "start failed"
            stop_reason = f"not started: {first}"[:1000]
            raise
        finally:
            # a second Ctrl-C must not cut the stop short: the children are waited for (or
            # killed) and the router closed whatever arrives meanwhile (bounded: the graces)
            once.stopping = True  # first, a plain store (see SignalsOnce)
            if at_end is not None:
                at_end.cancel()
            with alive_lock:
                ready = set(ever_alive)
            _shutdown(children, router, keys, stop_reason, ready)
            check_children(running=False)
            show_unfaithful(final=True)  # what the world judged last, and what was held back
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
        and not _written(opts.out)
        and not stop_reason.startswith("interrupted")  # stopped by the user: no failure
    ):
        raise FleetError(_describe("the world failed and wrote no log", failures))
    # the children's stderr is only worth keeping when one failed
    kept = _tidy_work_folder(workdir, keep=bool(failures))
    return FleetResult(
        opts.out,
        run_id,
        endpoint,
        time.monotonic() - wall0,
        stop_reason,
        failures,
        kept,
        tuple(once.noted),
    )


def _remote_endpoint(listen: str | None, endpoint: str) -> str:
    """The endpoint a robot on another host connects to: the one listened on, with HOST
    for a wildcard address (0.0.0.0 or [::]: every address of this machine, none of which
    the launcher can know the robot's host reaches; 127.0.0.1, what local roles use, is
    never it)."""
    if listen is None:
        return endpoint
    return with_host(listen, {"0.0.0.0": "HOST", "[::]": "HOST"})


NOT_READY_GRACE_S = 0.5
"""A child not ready when the run is stopped (still starting: perhaps not subscribed to
ctl/stop yet, so it may never hear it) gets SIGTERM this long after the stop [s], not after
STOP_GRACE_S: a Ctrl-C during start-up took 8 to 9 s (two graces) to end the command."""


def _shutdown(
    children: list[_Child], router: Any, keys: Keys, reason: str, ready: set[str]
) -> None:
    """Agents and relays first, the world last (it finishes the MCAP file); a child that
    was never ready (``ready``: the roles whose token was seen) is terminated at once."""
    if not children:
        return
    others = [c for c in children if c.role != "world"]
    world = [c for c in children if c.role == "world"]
    if any(c.proc.poll() is None for c in children) and reason != "end of run":
        with contextlib.suppress(zenoh.ZError):
            router.put(keys.stop, StopMsg(reason).encode())
    # (a role subscribes to ctl/stop before it declares its token, so one not ready may
    # have heard it, or may not have subscribed yet: either way it stops on SIGTERM)
    starting = [c for c in children if c.role not in ready and c.proc.poll() is None]
    if starting:
        deadline = time.monotonic() + NOT_READY_GRACE_S  # one that just became ready
        for c in starting:
            _wait(c.proc, deadline)
        for c in starting:
            if c.proc.poll() is None:
                c.stopped_starting = True
                c.proc.send_signal(signal.SIGTERM)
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


CLOCK_PROBES = 5  # round trips per measurement; the shortest one is kept
CLOCK_PROBE_GAP_S = 0.02
CLOCK_WAIT_S = 1.0  # for the answers to the last probe
# Above this a role's clock offset is announced and flagged by the analysis: delays on a
# link between two hosts are measured from the sender's stamp to the receiver's clock, so
# an offset adds to them; on one host the measured offset is within the round trip
CLOCK_WARN_NS = 2_000_000


def measure_clocks(
    session: Any, keys: Keys, roles: list[str], robots: int
) -> list[tuple[str, int, int]]:
    """Each role's clock offset from this process's [ns] and the round trip it was
    measured with [ns]: ``CLOCK_PROBES`` probes on ``ctl/clock``; a role answers each with
    its own clock on ``clock/<role>``; offset = t_role - (t_sent + t_received) / 2 at the
    probe with the shortest round trip (NTP's estimate: exact when the two legs take equally
    long, off by at most half the round trip otherwise). Roles that never answer are left
    out (they are reported missing by the start-up checks)."""
    sent: dict[int, int] = {}
    answers: dict[str, list[tuple[int, int, int]]] = {r: [] for r in roles}  # (t1, t2, t_role)
    lock = threading.Lock()

    def on_pong(sample: Any) -> None:
        t2 = time.time_ns()
        try:
            pong = ClockPong.decode(sample.payload.to_bytes(), robots)
        except WireError:
            return
        with lock:
            t1 = sent.get(pong.seq)
            if t1 is not None and pong.role in answers:
                answers[pong.role].append((t1, t2, pong.t_ns))

    sub = session.declare_subscriber(keys.clock_all, on_pong)
    try:
        for seq in range(CLOCK_PROBES):
            with lock:
                sent[seq] = time.time_ns()
            session.put(keys.clock_ping, ClockPing(seq).encode())
            time.sleep(CLOCK_PROBE_GAP_S)
        deadline = time.monotonic() + CLOCK_WAIT_S
        while time.monotonic() < deadline:
            with lock:
                if all(len(a) >= CLOCK_PROBES for a in answers.values()):
                    break
            time.sleep(0.01)
    finally:
        sub.undeclare()
    out: list[tuple[str, int, int]] = []
    with lock:
        for role, got in answers.items():
            if got:
                t1, t2, tr = min(got, key=lambda a: a[1] - a[0])
                out.append((role, tr - (t1 + t2) // 2, t2 - t1))
    return out


def _mismatch(wrong: dict[str, str], scenario: Scenario) -> str:
    """Who runs another scenario, and in which keys it differs from the launcher's."""
    parts = []
    for role, identity in sorted(wrong.items()):
        differ = scenario.differing_keys(identity)
        what = (
            f"differs in {', '.join(differ)}"
            if differ
            else "differs (its keys cannot be compared: another delayfleet version?)"
        )
        parts.append(f"{role} (scenario digest {identity.partition('.')[0]}) {what}")
    return (
        f"refused: {'; '.join(parts)}: another scenario than the launcher's (digest "
        f"{scenario.digest()}). Start every role with the same scenario file and the same "
        "--set overrides; `delayfleet validate SCENARIO [--set ...]` prints the resolved "
        "scenario on each host to compare"
    )


def _describe(what: str, failures: list[ChildFailure]) -> str:
    parts = [what + ":"]
    for f in failures:
        parts.append(f"  {f.role} {f.what}")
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


def _written(path: Path) -> bool:
    try:
        return path.stat().st_size > 0
    except OSError:
        return False


def _tidy_work_folder(workdir: Path, keep: bool) -> Path | None:
    """Remove the run's work folder, or keep it when ``keep`` and it holds something
    useful: a child's non-empty ``*.stderr``.

    A kept folder loses its credentials (the run is over: they open nothing any more)
    and its empty files. Returns the kept folder, or None when it was removed.
    """
    if not (keep and any(_useful(p) for p in workdir.glob("*.stderr"))):
        shutil.rmtree(workdir, ignore_errors=True)
        return None
    for p in workdir.iterdir():
        if p.suffix == ".credentials" or p.name in ("users.txt", LAUNCHER_FILE) or not _written(p):
            with contextlib.suppress(OSError):
                p.unlink()
    return workdir


_ECHO = f"{NOT_STARTED} stop requested: not started: "


def _useful(stderr: Path) -> bool:
    """Whether a child's stderr says something: written, and not only the launcher's own
    start error echoed back (``agent/3: the run did not start: stop requested: not
    started: roles not ready ...``: a failed remote start kept a folder of those alone)."""
    if not _written(stderr):
        return False
    with contextlib.suppress(OSError, UnicodeDecodeError):
        lines = stderr.read_text(encoding="utf-8").splitlines()
        return any(line.strip() and _ECHO not in line for line in lines)
    return True


def _launcher_stamp(pid: int) -> str:
    """``"<pid> <start time>"``: a pid with its start time in clock ticks since boot
    (Linux ``/proc/<pid>/stat``), so a reused pid is not taken for the launcher."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            start = f.read().rsplit(")", 1)[1].split()[19]
    except (OSError, IndexError):
        start = "?"
    return f"{pid} {start}"


def sweep_work_folders(tmp: Path | None = None) -> list[Path]:
    """Remove the work folders of launchers that are gone (``kill -9`` of a launcher
    leaves its folder behind: nothing of it runs any more to remove it).

    Only folders ``delayfleet-*`` in the temp dir that are this user's and name their
    launcher (``launcher.pid``) are touched, and only when that process (same pid, same
    start time) no longer exists. Returns the folders removed.
    """
    base = Path(tmp or tempfile.gettempdir())
    removed: list[Path] = []
    for d in base.glob(f"{WORK_PREFIX}*"):
        stamp_file = d / LAUNCHER_FILE
        try:
            if d.is_symlink() or d.stat().st_uid != os.getuid():
                continue
            stamp = stamp_file.read_text().strip()
            pid = int(stamp.split()[0])
        except (OSError, ValueError, IndexError):
            continue  # not a work folder of this kind, or its launcher is still starting
        if "?" in stamp or _launcher_stamp(pid) == stamp:
            continue  # that launcher still runs (or this system cannot tell)
        shutil.rmtree(d, ignore_errors=True)
        removed.append(d)
    return removed
