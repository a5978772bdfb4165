"""Fleet commands of the CLI: ``run``, the roles ``agent``, ``world``, ``netem``, and
``certs`` (TLS certificates for multi-host runs).

Registered on the app of :mod:`delayfleet.launch.cli` (imported at its end).
"""

from __future__ import annotations

import contextlib
import os
import random
import sys
import threading
import time
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Literal, cast

import typer
from rich.live import Live
from rich.text import Text

from delayfleet.errors import FleetError
from delayfleet.keys import valid_run_id
from delayfleet.launch.cli import (
    LINE_EVERY_S,
    ForceOpt,
    OutOpt,
    ScenarioArg,
    SetOpt,
    _print_summary,
    app,
    err,
    errors_to_exit,
    released_on_error,
    reserve_log,
    styled,
    warn_about,
)
from delayfleet.outputs import release
from delayfleet.scenario import Scenario, load_scenario
from delayfleet.schedule import ticks_due
from delayfleet.transport import endpoint_problem

if TYPE_CHECKING:
    from delayfleet.wire import ProgressMsg


def _realtime(priority: int) -> None:
    """A role's --realtime: SCHED_RR before its Zenoh session starts any thread."""
    if priority:
        from delayfleet.launch.realtime import set_realtime

        set_realtime(priority)


def _endpoint(value: str | None) -> str | None:
    """A --listen or --connect endpoint, refused before anything starts if malformed."""
    if value is not None and (problem := endpoint_problem(value)) is not None:
        raise typer.BadParameter(problem)
    return value


def _run_id(value: str | None) -> str | None:
    """A --run-id, refused before anything starts unless a valid key segment."""
    if value is not None and not valid_run_id(value):
        raise typer.BadParameter(
            f"{value!r}: letters, digits, '_' and '-' only, 1 to 64 of them (a Zenoh key segment)"
        )
    return value


RealtimeOpt = Annotated[
    int,
    typer.Option(
        "--realtime",
        min=0,
        max=99,
        help="Run under SCHED_RR at this priority (1-99; 0: not real time). Set by `delayfleet run --realtime`.",
    ),
]


ConnectOpt = Annotated[
    str,
    typer.Option(
        "--connect",
        callback=_endpoint,
        help="Router endpoint to connect to, e.g. tcp/127.0.0.1:7447 (printed by `delayfleet run`).",
    ),
]
RunIdOpt = Annotated[
    str,
    typer.Option(
        "--run-id",
        callback=_run_id,
        help="Run id: the key prefix delayfleet/<run-id>/ shared by every role.",
    ),
]
CredentialsOpt = Annotated[
    Path | None,
    typer.Option(
        "--credentials",
        help="This role's credentials file (written by `delayfleet run`, mode 0600). Without it only an --insecure run accepts the connection.",
    ),
]
TlsOpt = Annotated[
    Path | None,
    typer.Option(
        "--tls",
        help="Folder made by `delayfleet certs`: connect over TLS with the client certificate (the endpoint must be tls/...).",
    ),
]


def use_security(credentials: Path | None, tls: Path | None) -> None:
    """Check a role's credentials file and TLS folder, and hand their paths to the role
    (:class:`~delayfleet.role.Role` reads them from the environment: paths, never the
    password)."""
    from delayfleet.security import CREDENTIALS_ENV, TLS_ENV, Credentials, TlsFiles

    if credentials is not None:
        Credentials.read(credentials)  # a clear error now rather than a refused connection
        os.environ[CREDENTIALS_ENV] = str(credentials.resolve())
    if tls is not None:
        os.environ[TLS_ENV] = str(TlsFiles.of(tls, router=False).ca.parent)


AUTOGROUP = Path("/proc/self/autogroup")
# Without CAP_SYS_ADMIN the kernel lets one autogroup niceness change through per 100 ms,
# machine-wide, and refuses the others with EAGAIN (measured: of six agents starting
# together as an ordinary user, four were refused): a refused change is retried.
SESSION_RETRY_S = (0.1, 0.25)  # the wait before each retry: uniform in this range [s]
SESSION_RETRY_FOR_S = 60.0  # then give up (a machine that busy: the process niceness stays)


def lower_priority(by: int) -> int:
    """Add ``by`` to this process's niceness, in every thread; returns the new niceness.

    On Linux niceness belongs to a thread and os.nice changes the calling thread's only.
    Threads started later inherit it, but threads already running keep theirs (numpy's
    OpenBLAS starts a worker thread at import, before any command runs), so each thread
    listed in /proc/self/task is set too (lowering one's own priority needs no privilege).
    The session's niceness follows (:func:`inherit_niceness`).
    """
    new = os.nice(by)
    with contextlib.suppress(OSError):  # no /proc: the calling thread's niceness only
        for tid in os.listdir("/proc/self/task"):
            with contextlib.suppress(OSError, ValueError):  # a thread that just ended
                os.setpriority(os.PRIO_PROCESS, int(tid), new)
    inherit_niceness()
    return new


def inherit_niceness(path: Path = AUTOGROUP) -> threading.Thread | None:
    """Give this process's session the niceness of this process, if it leads the session.

    With autogroup scheduling (``/proc/sys/kernel/sched_autogroup_enabled`` = 1, the
    default of most distributions and of this machine) the CPU is shared fairly between
    sessions first, and a thread's niceness only counts against the threads of its own
    session. The launcher starts every role in a session of its own, which starts at
    niceness 0: a niced agent would get exactly the share of an un-niced world
    (``python tools/nice_share.py``: a busy loop niced by 10 in its own session made 0.94
    to 1.03 times the iterations of two plain ones, 0.11 to 0.22 in a shared session), and
    ``nice delayfleet run`` would nice nothing. So every role that leads its own session
    raises its session's niceness to its own (the launcher's, plus ``--nice`` for an
    agent): the same loop then made 0.14 to 0.16. A process started by hand in a
    terminal's session leaves that session alone (it would lower the shell's priority
    too): its niceness then orders it only against that session's other processes.
    The launcher itself (and the router in it) stays in the caller's session.
    Returns what :func:`raise_session_niceness` returns (None: nothing left to do)."""
    if not hasattr(os, "getsid") or os.getsid(0) != os.getpid():  # no sessions, or not ours
        return None
    return raise_session_niceness(os.getpriority(os.PRIO_PROCESS, 0), path)


def _say(text: str) -> None:
    """One line on stderr (a role's stderr is the launcher's log of it)."""
    print(f"delayfleet: {text}", file=sys.stderr, flush=True)


def raise_session_niceness(
    target: int,
    path: Path = AUTOGROUP,
    *,
    retry_s: tuple[float, float] = SESSION_RETRY_S,
    give_up_s: float = SESSION_RETRY_FOR_S,
) -> threading.Thread | None:
    """Raise the niceness of this process's session (autogroup ``path``, whose text reads
    ``/autogroup-N nice K``) to ``target`` (at most 19; never lowered: that would raise
    its priority). Returns None when that is done or cannot be (no autogroups: nothing to
    do), else the daemon thread that retries a change the kernel's rate limit refused
    (EAGAIN) until it goes through or ``give_up_s`` passes."""

    def attempt() -> bool:
        """True when done, or when there is nothing to do; False: retry."""
        try:
            current = int(path.read_text().split()[-1])
            wanted = min(19, target)
            if wanted > current:
                path.write_text(str(wanted))
        except BlockingIOError:
            return False
        except (FileNotFoundError, ValueError, IndexError):  # no autogroup (support): no-op
            pass
        except OSError as exc:  # refused
            _say(f"cannot set this session's niceness to {target} ({path}): {exc}")
        return True

    if attempt():
        return None

    def retry() -> None:
        deadline = time.monotonic() + give_up_s
        while time.monotonic() < deadline:
            time.sleep(random.uniform(*retry_s))
            if attempt():
                return
        _say(f"gave up setting this session's niceness to {target} after {give_up_s:g} s")

    thread = threading.Thread(target=retry, name="session-niceness", daemon=True)
    thread.start()
    return thread


def status_line(parts: list[str], width: int) -> str:
    """``parts`` joined by two spaces, as many as fit in ``width`` columns, in order (the
    first ones matter most); the first part alone is cut to ``width`` only when even it
    does not fit."""
    line = parts[0][: max(width, 1)] if parts else ""
    for part in parts[1:]:
        if len(line) + 2 + len(part) > width:
            break
        line += "  " + part
    return line


def progress_parts(sc: Scenario, p: ProgressMsg, dead: int, wall_s: float) -> list[str]:
    """The live status line's parts, most important first: the run time [s], the worst edge
    error, faults, dead children, the ticks the world heard of against those due before
    then (a fleet that misses ticks falls behind them; 0 of 0 at t0), and the wall time [s]."""
    due = ticks_due(sc, round(p.t * 1e9) - 1)
    return [
        f"{sc.run.name} run: {p.t:6.1f}/{sc.run.duration_s:g} s",
        f"worst edge error {p.worst_edge_error_m * 100:6.2f} cm",
        f"faults {p.faults}",
        f"dead children {dead}",
        f"ticks {p.ticks} of {due} due",
        f"wall {wall_s:5.1f} s",
    ]


@app.command()
def run(
    scenario: ScenarioArg = None,
    set_: SetOpt = None,
    out_path: OutOpt = None,
    force: ForceOpt = False,
    on_failure: Annotated[
        str,
        typer.Option(
            "--on-failure",
            help="When a child dies: continue (an agent's robot gets zero input from when the launcher sees its exit) or abort.",
        ),
    ] = "continue",
    shards: Annotated[
        int,
        typer.Option("--shards", min=1, help="netem relay processes (links split by destination)."),
    ] = 1,
    listen: Annotated[
        str | None,
        typer.Option(
            "--listen",
            callback=_endpoint,
            help="Router endpoint (default: a free port on 127.0.0.1). Use tcp/0.0.0.0:PORT to accept other hosts.",
        ),
    ] = None,
    remote: Annotated[
        list[int] | None,
        typer.Option(
            "--remote",
            help=(
                "Robot id started on another host with `delayfleet agent` (repeatable); the "
                "launcher waits up to 60 s for every role, remote ones included, to be ready."
            ),
        ),
    ] = None,
    run_id: Annotated[
        str | None,
        typer.Option("--run-id", callback=_run_id, help="Fixed run id (default: random)."),
    ] = None,
    agent_nice: Annotated[
        int,
        typer.Option(
            "--agent-nice",
            min=0,
            max=19,
            help="Lower the agents' priority by this much, so that the world and relay keep time when CPU runs out.",
        ),
    ] = 0,
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="No live display.")] = False,
    insecure: Annotated[
        bool,
        typer.Option(
            "--insecure",
            help="No authentication, no access control: any local user can read, drive and stop the run.",
        ),
    ] = False,
    tls: Annotated[
        Path | None,
        typer.Option(
            "--tls",
            help="Folder made by `delayfleet certs`: the router listens on tls/ and requires client certificates (mutual TLS).",
        ),
    ] = None,
    realtime: Annotated[
        bool,
        typer.Option(
            "--realtime",
            help="Run every role and the router under SCHED_RR (world and relays above the agents), ahead of every normal process: a flood from this host then takes only the CPU the fleet leaves. Needs CAP_SYS_NICE (root) or an rtprio limit.",
        ),
    ] = False,
    live_view: Annotated[
        bool,
        typer.Option(
            "--live",
            help="Serve the run live to Foxglove (a WebSocket server on 127.0.0.1, in this launcher process).",
        ),
    ] = False,
    live_port: Annotated[
        int,
        typer.Option(
            "--live-port", min=0, max=65535, help="Port of the live view (0: any free one)."
        ),
    ] = 8765,
) -> None:
    """Run a scenario as a real fleet: one OS process per robot over Zenoh, a netem relay, a world process."""
    from delayfleet.launch.fleet import ChildFailure, FleetOptions, run_fleet, shards_problem
    from delayfleet.launch.signals import interrupt_name

    with errors_to_exit():
        if on_failure not in ("continue", "abort"):
            raise FleetError(f"--on-failure must be continue or abort, got {on_failure!r}")
        sc = load_scenario(scenario, set_ or [])
        warn_about(sc)
        bad = [i for i in (remote or []) if not 0 <= i < sc.robots]
        if bad:
            raise FleetError(f"--remote names robot {bad[0]}, but there are {sc.robots} robots")
        # every combination FleetOptions refuses, refused before the log is made (a refusal
        # after it left an empty log that the next try's --out then refused)
        FleetOptions(
            Path(),
            on_failure=cast(Literal["continue", "abort"], on_failure),
            shards=shards,
            listen=listen,
            agent_nice=agent_nice,
            insecure=insecure,
            tls=tls,
            realtime=realtime,
        )
        if (problem := shards_problem(sc, shards)) is not None:
            raise FleetError(problem)
        if tls is not None:  # checked before the log is made
            from delayfleet.security import TlsFiles

            TlsFiles.of(tls)
        path = reserve_log(sc, "run", out_path, force)
        if insecure:
            err.print(
                "WARNING: --insecure: authentication and access control are off; any local "
                "user can read this run, drive its robots and stop it",
                highlight=False,
                markup=False,
            )
        live: Live | None = None
        t_start = time.monotonic()
        next_line = [t_start]  # stderr not a terminal: a plain line every LINE_EVERY_S

        told = [0]  # the failures said so far

        def progress(p: ProgressMsg, failures: list[ChildFailure]) -> None:
            for f in failures[told[0] :]:  # at once, not only after the run's end
                text = f"{f.role} {f.what} (the run at {p.t:.1f} s)"
                (live.console if live is not None else err).print(
                    styled("yellow", "child: ", text), highlight=False
                )
            told[0] = len(failures)
            parts = progress_parts(sc, p, len(failures), time.monotonic() - t_start)
            if live is not None:
                live.update(Text(status_line(parts, err.width - 1)))
            elif not quiet and time.monotonic() >= next_line[0]:
                err.print("  ".join(parts), highlight=False, markup=False)
                next_line[0] = time.monotonic() + LINE_EVERY_S

        local = sc.robots - len(set(remote or [])) + shards + 1
        starting = f"{sc.run.name}: starting {local} processes" + (
            f" (and waiting for {len(set(remote or []))} remote robot(s))" if remote else ""
        )

        def on_spawn() -> None:
            """Once the router (and the live view) are open, as the roles are spawned: a
            port in use is an error before anything starts, with no "starting" before it."""
            if live is not None:
                live.update(Text(starting))
            elif not quiet:
                err.print(starting, highlight=False, markup=False)

        opts = FleetOptions(
            out=path,
            on_failure=cast(Literal["continue", "abort"], on_failure),
            shards=shards,
            listen=listen,
            run_id=run_id,
            remote_agents=frozenset(remote or []),
            agent_nice=agent_nice,
            progress=progress,
            announce=lambda text: err.print(text, highlight=False, markup=False),
            warn=lambda text: err.print(f"WARNING: {text}", highlight=False, markup=False),
            insecure=insecure,
            tls=tls,
            realtime=realtime,
            live_port=live_port if live_view else None,
            on_spawn=on_spawn,
        )
        try:
            if quiet or not err.is_terminal:
                with released_on_error(path):
                    result = run_fleet(sc, opts)
            else:
                with (
                    released_on_error(path),
                    Live(Text(""), console=err, transient=False) as live,
                ):
                    result = run_fleet(sc, opts)
        except KeyboardInterrupt as exc:  # before the launcher took signals over (while it
            # opened its router or spawned the roles): its children were stopped by it
            if path.exists() and path.stat().st_size > 0:  # (not expected: said if so)
                err.print(f"run {sc.run.name} interrupted ({interrupt_name(exc)}); log: {path}")
            else:
                release(path)
                err.print(
                    f"run {sc.run.name} interrupted ({interrupt_name(exc)}) while starting; "
                    "no log: the run was stopped before it started",
                    highlight=False,
                )
            raise typer.Exit(130) from None
        for f in result.failures:
            err.print(styled("red", f"{f.role} {f.what}"))
            for line in f.stderr_tail.splitlines():
                err.print(f"    | {line}", highlight=False, markup=False)
        err.print(
            f"run {sc.run.name} ({sc.control.passivity}): {result.stop_reason}; {result.wall_s:.1f} s wall",
            highlight=False,
        )
        if result.held_signals and result.outcome != "interrupted":
            err.print(
                f"{', '.join(dict.fromkeys(result.held_signals))} came as the run ended: held "
                "until its log was closed (the outcome below is the run's own)",
                highlight=False,
            )
        if result.workdir is not None:
            err.print(f"children's stderr kept in {result.workdir}", highlight=False)
        if path.exists() and path.stat().st_size == 0:  # reserved, never written: the world
            release(path)  # was stopped before it began the log (a Ctrl-C while it started)
        if path.exists():
            err.print(f"log: {path}", highlight=False)
            _print_summary(path)
        else:  # stopped before t0: the world removed the file it had reserved (no run in it)
            err.print("no log: the run was stopped before it started", highlight=False)
        if result.exit_code:  # README, "Exit codes"
            err.print(f"outcome: {result.outcome} (exit code {result.exit_code})", highlight=False)
            raise typer.Exit(result.exit_code)


@app.command()
def agent(
    scenario: ScenarioArg = None,
    robot: Annotated[int, typer.Option("--id", help="Robot id (0-based).")] = 0,
    connect: ConnectOpt = "tcp/127.0.0.1:7447",
    run_id: RunIdOpt = "default",
    set_: SetOpt = None,
    nice: Annotated[
        int,
        typer.Option(
            "--nice", min=0, max=19, help="Add this niceness to the process (lower priority)."
        ),
    ] = 0,
    credentials: CredentialsOpt = None,
    tls: TlsOpt = None,
    realtime: RealtimeOpt = 0,
) -> None:
    """One robot's agent process (normally started by `delayfleet run`; start it by hand on another host)."""
    from delayfleet.agent.process import agent_main

    with errors_to_exit():
        _realtime(realtime)
        use_security(credentials, tls)
        sc = load_scenario(scenario, set_ or [])
        if not 0 <= robot < sc.robots:
            raise FleetError(f"--id {robot}: there are {sc.robots} robots (ids 0..{sc.robots - 1})")
        if nice:
            lower_priority(nice)  # and the session's (inherit_niceness)
        else:
            inherit_niceness()  # the launcher's, where sessions are scheduled apart
        raise typer.Exit(agent_main(sc, robot, connect, run_id))


@app.command()
def world(
    scenario: ScenarioArg = None,
    connect: ConnectOpt = "tcp/127.0.0.1:7447",
    run_id: RunIdOpt = "default",
    out_path: Annotated[
        Path,
        typer.Option(
            "--out", "-o", help="MCAP log to write (refused if it exists, unless --force)."
        ),
    ] = Path("logs/world.mcap"),
    force: ForceOpt = False,
    set_: SetOpt = None,
    credentials: CredentialsOpt = None,
    tls: TlsOpt = None,
    live: Annotated[
        bool, typer.Option("--live", help="Also publish the records for the launcher's live view.")
    ] = False,
    realtime: RealtimeOpt = 0,
) -> None:
    """The world process: true dynamics on the wall clock and the MCAP recorder."""
    from delayfleet.outputs import reserve_file
    from delayfleet.world.process import world_main

    with errors_to_exit():
        _realtime(realtime)
        use_security(credentials, tls)
        sc = load_scenario(scenario, set_ or [])
        reserve_file(out_path, force=force)
        inherit_niceness()  # the launcher's, where sessions are scheduled apart
        raise typer.Exit(world_main(sc, connect, run_id, out_path, live=live))


@app.command()
def netem(
    scenario: ScenarioArg = None,
    connect: ConnectOpt = "tcp/127.0.0.1:7447",
    run_id: RunIdOpt = "default",
    shard: Annotated[
        int,
        typer.Option(
            "--shard", min=0, help="This relay's shard (links with dst % shards == shard)."
        ),
    ] = 0,
    shards: Annotated[int, typer.Option("--shards", min=1, help="Number of relay shards.")] = 1,
    set_: SetOpt = None,
    credentials: CredentialsOpt = None,
    tls: TlsOpt = None,
    realtime: RealtimeOpt = 0,
) -> None:
    """One netem relay shard: the emulated network between the agents."""
    from delayfleet.netem.relay import relay_main

    with errors_to_exit():
        _realtime(realtime)
        use_security(credentials, tls)
        if shard >= shards:
            raise FleetError(f"--shard {shard} must be < --shards {shards}")
        sc = load_scenario(scenario, set_ or [])
        inherit_niceness()  # the launcher's, where sessions are scheduled apart
        raise typer.Exit(relay_main(sc, connect, run_id, shard, shards))


@app.command()
def certs(
    folder: Annotated[Path, typer.Argument(help="Folder to create (mode 0700) for the files.")],
    host: Annotated[
        list[str] | None,
        typer.Option(
            "--host",
            help="Another name or IP address of the launcher's host for the router certificate (repeatable; localhost and 127.0.0.1 are always in it).",
        ),
    ] = None,
    # help is rich markup: "\\[" is a literal bracket ("[days]" alone would be a style tag)
    days: Annotated[int, typer.Option("--days", min=1, help="Validity \\[days].")] = 365,
) -> None:
    """TLS files for `run --tls` / `agent --tls`: a CA, a router and a client certificate."""
    from delayfleet.security import make_certs

    with errors_to_exit():
        files = make_certs(folder, host or [], days)
        for p in (
            files.ca,
            files.router_cert,
            files.router_key,
            files.client_cert,
            files.client_key,
        ):
            typer.echo(str(p))
        err.print(
            f"copy {files.ca.name}, {files.client_cert.name} and {files.client_key.name} to each "
            f"remote host's copy of {folder}; keep ca.key private",
            highlight=False,
            markup=False,
        )
