"""The lifecycle every fleet process shares: connect, get ready, wait for t0, stop.

A role opens one Zenoh client session, listens for ``ctl/start`` (t0 and the end of the
run), ``ctl/stop`` and the launcher's liveliness token, declares its own liveliness token once it is subscribed to
everything it needs (the launcher starts the clock only when every role is ready), and
publishes its counters. SIGTERM and SIGINT ask it to stop; the session is always closed
(an unclosed session hangs the interpreter at exit: docs/facts.md).

When is the launcher gone? A liveliness token disappears ~1 s (the lease) after its
owner stops answering, but also when *this* process was the one stopped (SIGSTOP, a long
GC pause, a starved machine): on resuming it sees every watched token go and come back
within milliseconds (docs/facts.md). So a token's disappearance alone never stops a
role. A role the launcher spawned knows the launcher's pid (``DELAYFLEET_LAUNCHER_PID``)
and checks every :data:`WATCH_S` whether that process still lives: a killed launcher
stops its children within about that long (no orphans), a stalled one does not. A role
started by hand (another host) has no pid to check: it stops when the launcher's token
has been absent for :data:`LAUNCHER_GRACE_S` without interruption.
"""

from __future__ import annotations

import contextlib
import gc
import os
import signal
import threading
import time
from types import FrameType, TracebackType
from typing import Any

import zenoh

from delayfleet.bus import RECORD, client_config, zenoh_error_text
from delayfleet.errors import FleetError, WireError
from delayfleet.keys import Keys
from delayfleet.security import credentials_from_env, tls_from_env
from delayfleet.wire import ClockPing, ClockPong, Counters, StartMsg, StopMsg

__all__ = [
    "LAUNCHER_GRACE_S",
    "LAUNCHER_PID_ENV",
    "NOT_STARTED",
    "WATCH_S",
    "Role",
    "not_ready_reason",
    "not_ready_roles",
]

LAUNCHER_PID_ENV = "DELAYFLEET_LAUNCHER_PID"
NOT_STARTED = "the run did not start:"
"""How a role says it left before t0 (``agent/3: the run did not start: <why>``): a why of
``stop requested: not started: ...`` repeats the launcher's own error, and a stderr of
nothing else is of no use to keep (:func:`delayfleet.launch.fleet._tidy_work_folder`)."""


def connect_hint(endpoint: str, credentials: bool, tls: bool) -> str:
    """What to check when a role cannot connect to its router. A secure router refuses a
    client without its credentials, with a stale run's, or with another CA's certificates
    with the same error as an address nobody listens on, so every likely cause is named:
    the endpoint's scheme against --tls first (certain), then the rest."""
    scheme, _, address = endpoint.partition("/")
    if address.startswith("HOST:"):
        return "HOST is a placeholder: put an address of the launcher's machine there"
    if scheme == "tls" and not tls:
        return "a tls/ endpoint needs --tls CERTS_DIR, with the launcher's ca.pem, client.pem and client.key"
    if scheme != "tls" and tls:
        return f"--tls was given but the endpoint is {scheme}/: connect to the tls/ one the launcher printed"
    creds = (
        "the --credentials file is this run's (a new one each run: an earlier run's, or one "
        "from before the launcher started, is refused)"
        if credentials
        else "the run is secure by default: give the --credentials file the launcher printed "
        "for this role"
    )
    certs = (
        "; the certificates are from the launcher's `delayfleet certs` and the router's "
        "certificate names this address (certs --host)"
        if tls
        else "; a run over TLS listens on a tls/ endpoint (and needs --tls)"
    )
    return f"check that the launcher is running and listens at {endpoint}; {creds}{certs}"


LAUNCHER_GRACE_S = 15.0  # a launcher token absent this long (no pid to check): it is gone
WATCH_S = 0.25  # how often the launcher's presence is checked [s]
_NOT_READY = "roles not ready after "
_NOT_READY_CHARS = 800  # the names listed at most: the stop's reason is cut at 1000


def not_ready_reason(timeout_s: float, missing: set[str]) -> str:
    """The launcher's reason for a start that failed on roles it never heard ready, which
    every role reads (:func:`not_ready_roles`): "roles not ready after 60 s: agent/2,
    agent/4", whole names only, and "and N more" after as many as fit."""
    names = sorted(missing)
    shown: list[str] = []
    width = 0  # of the names shown, each with its ", "
    for name in names:
        if width + len(name) > _NOT_READY_CHARS:
            break
        shown.append(name)
        width += len(name) + 2
    more = len(names) - len(shown)
    tail = f" and {more} more" if more else ""
    return f"{_NOT_READY}{timeout_s:g} s: {', '.join(shown)}{tail}"


def not_ready_roles(reason: str) -> tuple[set[str], bool]:
    """The roles a stop's ``reason`` names as never heard ready (:func:`not_ready_reason`),
    and whether it names them all (False: "and N more" were left out)."""
    _, found, listed = reason.partition(_NOT_READY)
    if not found:
        return set(), True
    names, more, _ = listed.partition(": ")[2].partition(" and ")
    return set(names.split(", ")), not more


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # exists, owned by someone else
        return True
    return True


def launcher_pid_from_env() -> int | None:
    """The launcher's pid if this process was spawned by one (else None)."""
    raw = os.environ.get(LAUNCHER_PID_ENV, "")
    return int(raw) if raw.isdigit() else None


CLOCK_OFFSET_ENV = "DELAYFLEET_TEST_CLOCK_OFFSET"
"""Test-only: ``ROLE=NS[,ROLE=NS...]`` shifts the clock of the named roles by NS
nanoseconds (everything the role times and stamps, and its answers to the launcher's clock
probes), as a host whose clock is off would. Never set by delayfleet itself."""


def clock_offset_from_env(role: str) -> int:
    """The test-only clock offset of ``role`` [ns] (0 unless :data:`CLOCK_OFFSET_ENV` names it)."""
    for item in os.environ.get(CLOCK_OFFSET_ENV, "").split(","):
        name, _, raw = item.strip().partition("=")
        if name == role:
            try:
                return int(raw)
            except ValueError:
                raise FleetError(f"{CLOCK_OFFSET_ENV}: {item!r} is not ROLE=NS") from None
    return 0


class Role:
    """One fleet process's connection and lifecycle (use as a context manager)."""

    def __init__(
        self,
        name: str,
        keys: Keys,
        connect: str,
        robots: int,
        *,
        digest: str = "0",
        handle_signals: bool = True,
    ) -> None:
        self.name = name
        self.digest = digest  # of the resolved scenario: the launcher refuses a mismatch
        self.keys = keys
        self.connect = connect
        self.robots = robots
        self.counters = Counters()
        self.stopping = threading.Event()
        self.started = threading.Event()
        self.stop_reason = ""
        self.start: StartMsg | None = None
        self.session: Any = None
        self._handle_signals = handle_signals
        self._token: Any = None
        self._subs: list[Any] = []
        self._launcher_seen = False
        self._launcher_lost_at: float | None = None  # monotonic time the token went away
        self.launcher_pid = launcher_pid_from_env()
        self._watch: threading.Thread | None = None
        self.clock_offset_ns = clock_offset_from_env(name)
        self.access = "insecure"  # set when it connects (see __enter__)

    # -- lifecycle
    def __enter__(self) -> Role:
        if self._handle_signals and threading.current_thread() is threading.main_thread():
            signal.signal(signal.SIGTERM, self._on_signal)
            signal.signal(signal.SIGINT, self._on_signal)
        try:
            # a secure run's child gets the path of its credentials file (and the TLS
            # folder) in its environment, never the password itself (delayfleet.security)
            credentials = credentials_from_env()
            config = client_config(self.connect, credentials=credentials, tls=tls_from_env())
            self.session = zenoh.open(config)
            # how this connection is protected (the world's log says it): with the run's
            # credentials, over TLS (a tls/ endpoint), or neither (--insecure)
            self.access = (
                "insecure"
                if credentials is None
                else "authenticated with tls"
                if self.connect.startswith("tls/")
                else "authenticated"
            )
        except zenoh.ZError as exc:
            hint = connect_hint(
                self.connect, credentials_from_env() is not None, tls_from_env() is not None
            )
            raise FleetError(
                f"{self.name}: cannot connect to the router at {self.connect}: "
                f"{zenoh_error_text(exc)} ({hint})"
            ) from None
        self.subscribe(self.keys.start, self._on_start)
        self.subscribe(self.keys.stop, self._on_stop)
        self.subscribe(self.keys.clock_ping, self._on_clock_ping)
        self._subs.append(
            self.session.liveliness().declare_subscriber(
                self.keys.alive("launcher"), self._on_launcher, history=True
            )
        )
        self._watch = threading.Thread(target=self._watch_launcher, daemon=True)
        self._watch.start()
        return self

    def __exit__(
        self, et: type[BaseException] | None, ev: BaseException | None, tb: TracebackType | None
    ) -> None:
        try:
            if self._token is not None:
                self._token.undeclare()
            for sub in self._subs:
                sub.undeclare()
        finally:
            self.session.close()

    def ready(self) -> None:
        """Declare this role's liveliness token: it is subscribed and can start.

        Everything allocated so far (imported modules, the scenario, the solver) is moved
        out of the garbage collector's reach first: a full collection over that heap
        took tens of milliseconds, which in a relay or world loop is a stall of the
        emulated network or of the physics.
        """
        gc.collect()
        gc.freeze()
        self._token = self.session.liveliness().declare_token(
            self.keys.alive(self.name, self.digest)
        )

    def wait_start(self, timeout_s: float) -> StartMsg | None:
        """Block until ``ctl/start`` arrives (None on stop or timeout)."""
        deadline = time.monotonic() + timeout_s
        while not self.started.is_set():
            if self.stopping.is_set() or time.monotonic() > deadline:
                return None
            self.started.wait(0.05)
        return self.start

    def request_stop(self, reason: str) -> None:
        if not self.stopping.is_set():
            self.stop_reason = reason
            self.stopping.set()

    def clock(self) -> int:
        """This role's clock [ns]: the host's (plus the test-only offset)."""
        return time.time_ns() + self.clock_offset_ns

    def sleep_until(self, t_ns: int) -> bool:
        """Sleep until this role's clock reads ``t_ns``; False if asked to stop meanwhile."""
        while True:
            remaining = (t_ns - self.clock()) * 1e-9
            if self.stopping.is_set():
                return False
            if remaining <= 0:
                return True
            if remaining > 0.05:
                self.stopping.wait(remaining - 0.01)
            else:
                time.sleep(remaining)

    # -- messaging helpers
    def subscribe(self, key: str, handler: Any) -> Any:
        sub = self.session.declare_subscriber(key, handler)
        self._subs.append(sub)
        return sub

    def publish_stats(self) -> None:
        self.session.put(
            self.keys.stats(self.name),
            self.counters.message(self.name).encode(),
            congestion_control=RECORD,
        )

    def broadcast_stop(self, reason: str) -> None:
        self.session.put(self.keys.stop, StopMsg(reason).encode())

    # -- callbacks (tiny: decode, store, set a flag)
    def _on_clock_ping(self, sample: Any) -> None:
        t_ns = self.clock()  # first: the answer's stamp is the probe's arrival
        try:
            ping = ClockPing.decode(sample.payload.to_bytes(), self.robots)
        except WireError:
            self.counters.drop("ctl/clock")
            return
        with contextlib.suppress(zenoh.ZError):
            self.session.put(
                self.keys.clock(self.name), ClockPong(self.name, ping.seq, t_ns).encode()
            )

    def _on_start(self, sample: Any) -> None:
        try:
            msg = StartMsg.decode(sample.payload.to_bytes(), self.robots)
        except WireError:
            self.counters.drop("ctl/start")
            return
        if self.start is None:
            self.start = msg
            self.started.set()

    def _on_stop(self, sample: Any) -> None:
        try:
            msg = StopMsg.decode(sample.payload.to_bytes(), self.robots)
        except WireError:
            self.counters.drop("ctl/stop")
            return
        self.request_stop(f"stop requested: {msg.reason}")

    def _on_launcher(self, sample: Any) -> None:
        if sample.kind == zenoh.SampleKind.PUT:
            self._launcher_seen = True
            self._launcher_lost_at = None
        elif self._launcher_seen and self._launcher_lost_at is None:
            self._launcher_lost_at = time.monotonic()  # maybe gone, maybe a lease hiccup

    def launcher_gone(self, now: float) -> str | None:
        """Why the launcher counts as gone at monotonic time ``now``, else None."""
        if self.launcher_pid is not None:
            if not _pid_alive(self.launcher_pid):
                return f"the launcher (pid {self.launcher_pid}) is gone"
            return None
        lost = self._launcher_lost_at
        if lost is not None and now - lost > LAUNCHER_GRACE_S:
            return f"the launcher is gone (no liveliness for {LAUNCHER_GRACE_S:g} s)"
        return None

    def _watch_launcher(self) -> None:
        while not self.stopping.wait(WATCH_S):
            why = self.launcher_gone(time.monotonic())
            if why is not None:
                self.request_stop(why)

    def _on_signal(self, signum: int, frame: FrameType | None) -> None:
        del frame
        self.request_stop(f"signal {signal.Signals(signum).name}")
