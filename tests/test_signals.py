"""SIGTERM (``timeout``, batch schedulers, ``kill``) ends ``sim`` and ``sweep`` as Ctrl-C
does, and a sweep killed outright takes its worker processes with it. Real processes:
the command as a user runs it, signalled once it is at work (the log has grown; the
workers exist), every wait bounded."""

from __future__ import annotations

import contextlib
import io
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest

from delayfleet.analysis.report import analyze_log
from delayfleet.launch.signals import interrupt_name

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")

WAIT_S = 120.0  # bound of every wait: generous for a loaded 2-core machine


def _cli(*args: str) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [sys.executable, "-m", "delayfleet.launch", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,  # its own group: the test can clean up whatever is left
    )


def _until(what: str, ok: Callable[[], bool], proc: subprocess.Popen[str] | None = None) -> None:
    """Wait for ``ok``, at most WAIT_S; fail at once if ``proc`` ended meanwhile."""
    end = time.monotonic() + WAIT_S
    while not ok():
        if proc is not None and proc.poll() is not None:
            raise AssertionError(f"ended ({proc.returncode}) before {what}: {proc.communicate()}")
        if time.monotonic() > end:
            raise AssertionError(f"not within {WAIT_S:g} s: {what}")
        time.sleep(0.05)


def _children(pid: int) -> list[int]:
    """The processes whose parent is ``pid`` (a scan of /proc)."""
    out = []
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            stat = Path(f"/proc/{entry}/stat").read_text()
        except OSError:
            continue
        ppid = int(stat.rsplit(")", 1)[1].split()[1])  # the field after the state
        if ppid == pid:
            out.append(int(entry))
    return out


def _workers(pid: int) -> list[int]:
    """A sweep's local workers: its spawned children, not multiprocessing's tracker."""
    found = []
    for c in _children(pid):
        try:
            cmd = Path(f"/proc/{c}/cmdline").read_bytes()
        except OSError:
            continue
        if b"multiprocessing" in cmd and b"resource_tracker" not in cmd:
            found.append(c)
    return found


def _at_work(p: subprocess.Popen[str], out: Path) -> list[int]:
    """Wait until the sweep (run with --keep-logs into ``out``) has two workers and both
    are inside a run (each run's log, ``.part`` while it runs, exists); return them."""
    _until("two workers", lambda: len(_workers(p.pid)) == 2, p)
    workers = _workers(p.pid)
    logs = out / "logs"
    _until("both workers in a run", lambda: len(list(logs.glob("*.mcap.part"))) == 2, p)
    return workers


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"  # a zombie has ended (its parent has not reaped it yet)


@pytest.fixture
def procs() -> Iterator[list[subprocess.Popen[str]]]:
    """Started commands; whatever is left of their groups is killed at the end."""
    started: list[subprocess.Popen[str]] = []
    yield started
    for p in started:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(p.pid, signal.SIGKILL)
        p.communicate(timeout=WAIT_S)  # reaps it and closes its pipes


def test_sigterm_finishes_the_sims_log_as_interrupted(
    tmp_path: Path, procs: list[subprocess.Popen[str]]
) -> None:
    out = tmp_path / "term.mcap"
    p = _cli("sim", "--set", "run.duration_s=3600", "-o", str(out), "-q")
    procs.append(p)
    # the log is flushed every second: once it has grown after its first write (the run's
    # information), the sim is at work
    _until("the sim's log is written", lambda: out.exists() and out.stat().st_size > 0, p)
    first = out.stat().st_size
    _until("the sim's log grows", lambda: out.stat().st_size > first, p)
    p.send_signal(signal.SIGTERM)
    _, stderr = p.communicate(timeout=WAIT_S)
    assert p.returncode == 130, stderr
    assert "interrupted (SIGTERM)" in stderr
    run = analyze_log(out)["run"]
    assert (run["outcome"], run["completed"]) == ("interrupted", False)


def no_parent_watch(parent_pid: int, known: object = None) -> None:
    """A worker initializer that does not ask the kernel to signal the worker when its
    parent dies (what :func:`delayfleet.launch.sweep._die_with_parent` does)."""
    del parent_pid, known


# the CLI with the workers' parent-death signal off: only the sweep's own stopping of its
# workers can end them (the workers unpickle the initializer by name, from this module)
_WITHOUT_PARENT_WATCH = (
    "import sys\n"
    "import delayfleet.launch.sweep as sweep\n"
    "from tests.test_signals import no_parent_watch\n"
    "sweep._die_with_parent = no_parent_watch\n"
    "from delayfleet.launch.cli import main\n"
    "sys.argv = ['delayfleet', *sys.argv[1:]]\n"
    "main()\n"
)

_SWEEP = ("sweep", "hexagon", "--grid", "netem.scale=1,2", "--seeds", "2", "--workers", "2",
          "--set", "run.duration_s=3600")  # fmt: skip


def _sweep(out: Path, *extra: str, parent_watch: bool = True) -> subprocess.Popen[str]:
    if parent_watch:
        return _cli(*_SWEEP, "--out", str(out), *extra)
    return subprocess.Popen(
        [sys.executable, "-c", _WITHOUT_PARENT_WATCH, *_SWEEP, "--out", str(out), *extra],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
        cwd=Path(__file__).resolve().parent.parent,  # where ``tests`` imports from
    )


def test_sigterm_stops_a_sweep_and_its_workers(
    tmp_path: Path, procs: list[subprocess.Popen[str]]
) -> None:
    """The sweep stops its workers' runs itself: here without the parent-death signal,
    which would end them anyway once the sweep's process is gone. The logs of the runs it
    stopped (--keep-logs) are removed: no half run is left to be taken for a whole one."""
    p = _sweep(tmp_path / "sw", "--keep-logs", parent_watch=False)
    procs.append(p)
    workers = _at_work(p, tmp_path / "sw")  # the two runs in flight write their logs
    logs = tmp_path / "sw" / "logs"
    p.send_signal(signal.SIGTERM)
    _, stderr = p.communicate(timeout=WAIT_S)
    assert p.returncode == 130, stderr
    assert "sweep interrupted (SIGTERM) before any run finished: nothing was kept" in stderr
    _until("no worker left", lambda: not any(_alive(w) for w in workers))
    assert not logs.parent.exists()  # neither a part nor a log, nor the folders they were in


def test_a_sweep_killed_outright_takes_its_workers_with_it(
    tmp_path: Path, procs: list[subprocess.Popen[str]]
) -> None:
    """SIGKILL cannot be handled: the workers end because the kernel tells them their
    parent died (PR_SET_PDEATHSIG), not because anyone stops them."""
    p = _sweep(tmp_path / "sw", "--keep-logs")
    procs.append(p)
    workers = _at_work(p, tmp_path / "sw")
    os.kill(p.pid, signal.SIGKILL)  # the process alone, not its group
    p.communicate(timeout=WAIT_S)
    _until("no worker left", lambda: not any(_alive(w) for w in workers))


class _TornStream(io.BytesIO):
    """A log stream that is interrupted (SIGINT to this process) half way through one of
    its writes, as a Ctrl-C can land anywhere."""

    def __init__(self, at_write: int) -> None:
        super().__init__()
        self.writes = 0
        self.at_write = at_write
        self.torn = 0  # the size of the write torn [bytes]
        self.completed = False  # its second half written after the signal

    def write(self, b: Any) -> int:
        self.writes += 1
        data = bytes(b)
        if self.torn or self.writes < self.at_write or len(data) < 100:  # a chunk's, at least
            return super().write(data)
        self.torn = len(data)
        n = super().write(data[: len(data) // 2])
        os.kill(os.getpid(), signal.SIGINT)  # Python would raise right here, mid-record
        n += super().write(data[len(data) // 2 :])
        self.completed = True
        return n


def test_an_interrupt_inside_a_records_write_leaves_a_whole_log() -> None:
    """simulate takes SIGINT / SIGTERM between two instants (delayfleet.launch.signals.
    DeferredInterrupt): a Ctrl-C that lands in the middle of the MCAP writer's write
    once left 'a message record of 0 bytes' that the analysis could not get past."""
    from delayfleet.analysis.reader import read_stream
    from delayfleet.launch.sim import SimInterrupted, simulate
    from delayfleet.scenario import load_scenario
    from delayfleet.world.recorder import Recorder

    sc = load_scenario(None, ["run.duration_s=30"])
    stream = _TornStream(at_write=40)
    with pytest.raises(SimInterrupted) as stop, Recorder(stream, chunk_size=1 << 12) as rec:
        simulate(sc, rec, t0_ns=10**18)
    assert stream.torn > 100 and 0 < stop.value.result.end_s < 30
    assert stream.completed  # the signal did not cut the write: it was taken after it
    log = read_stream(io.BytesIO(stream.getvalue()))
    assert not log.recovered and log.events[-1]["detail"] == "interrupted (SIGINT)"


def test_a_signal_in_the_last_instant_is_not_lost() -> None:
    """Noted in the run's last instant (no check follows it), it still ends the run as
    interrupted: the log said 'end of run' and the command exited 0."""
    from delayfleet.launch.sim import SimInterrupted, simulate
    from delayfleet.scenario import load_scenario

    sc = load_scenario(None, ["run.duration_s=0.5"])

    def pace(t_s: float) -> None:
        if t_s >= sc.run.duration_s:  # the last instant
            os.kill(os.getpid(), signal.SIGTERM)

    with pytest.raises(SimInterrupted) as stop:
        simulate(sc, None, pace=pace)
    assert stop.value.signal == "SIGTERM" and stop.value.result.end_s == 0.5


def test_an_ignored_sigint_stays_ignored() -> None:
    """A process started with SIGINT ignored (a background job of a script) is not made
    interruptible by the simulation's deferral."""
    from delayfleet.launch.signals import DeferredInterrupt

    old = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        with DeferredInterrupt() as d:
            # ignored at the kernel: discarded; were a handler installed, Python would run
            # it at the next call (__exit__), before the assertion
            os.kill(os.getpid(), signal.SIGINT)
        assert d.signal is None and signal.getsignal(signal.SIGINT) is signal.SIG_IGN
    finally:
        signal.signal(signal.SIGINT, old)


def test_a_second_interrupt_while_a_sweep_stops_its_runs_cuts_nothing_short(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """timeout(1) signals the sweep and its process group (so the sweep hears it twice),
    and a user may press Ctrl-C twice: a second interrupt while the workers were being
    joined cut the stopping short and left the runs' half-written logs (a trial found
    two .mcap.part files after `timeout -s INT 3 delayfleet sweep ... --keep-logs`).
    Here the second comes, for certain, during each join."""
    import threading
    from multiprocessing.context import SpawnProcess

    from delayfleet.launch.sweep import plan_sweep, run_local

    logs = tmp_path / "logs"
    plan = plan_sweep("hexagon", ["netem.scale=1,2"], 1, ["run.duration_s=3600"], logs)
    real_join = SpawnProcess.join
    joins: list[int] = []

    def interrupted_join(self: SpawnProcess, timeout: float | None = None) -> None:
        if threading.current_thread() is threading.main_thread():  # the sweep's, not the
            joins.append(self.pid or 0)  # pool's own thread joining its broken workers
            signal.raise_signal(signal.SIGINT)  # the second Ctrl-C, now
        real_join(self, timeout)

    def first_ctrl_c() -> None:
        deadline = time.monotonic() + WAIT_S
        while len(list(logs.glob("*.mcap.part"))) < 2 and time.monotonic() < deadline:
            time.sleep(0.05)  # both workers inside a run (bounded)
        monkeypatch.setattr(SpawnProcess, "join", interrupted_join)
        os.kill(os.getpid(), signal.SIGINT)

    rows = run_local(plan.tasks, 2)
    threading.Thread(target=first_ctrl_c, daemon=True).start()
    with pytest.raises(KeyboardInterrupt):
        next(rows)
    monkeypatch.undo()
    assert len(joins) == 2  # each worker's join by the sweep was interrupted
    assert list(logs.iterdir()) == []  # no half run is left
    # stopping for another reason (the consumer left the loop): a Ctrl-C held meanwhile is
    # raised once the stopping is done, not lost
    joins.clear()
    mixed = plan_sweep("hexagon", ["run.duration_s=0.2,3600"], 1, [], logs)
    rows = run_local(mixed.tasks, 1)
    assert next(rows)["status"] == "ok"  # the short run; the long one starts on the worker
    deadline = time.monotonic() + WAIT_S
    while not list(logs.glob("*.mcap.part")) and time.monotonic() < deadline:
        time.sleep(0.05)
    monkeypatch.setattr(SpawnProcess, "join", interrupted_join)
    with pytest.raises(KeyboardInterrupt):
        rows.close()
    monkeypatch.undo()
    assert len(joins) == 1 and not list(logs.glob("*.mcap.part"))


# ----------------------------------------------------------------------------- SignalsOnce


def _both_at_once(*sigs: signal.Signals) -> None:
    """Deliver ``sigs`` to this process as one burst: blocked, sent, then unblocked, so
    that Python runs their handlers back to back (a raising one leaves the rest for the
    very next bytecodes: the gap two signals 100 us apart fall into)."""
    signal.pthread_sigmask(signal.SIG_BLOCK, set(sigs))
    try:
        for sig in sigs:  # to this (the main) thread: no other thread takes one meanwhile
            signal.raise_signal(sig)
    finally:
        signal.pthread_sigmask(signal.SIG_UNBLOCK, set(sigs))


def test_signals_once_lets_the_first_act_and_holds_every_later_one() -> None:
    from delayfleet.launch.signals import SignalsOnce, sigterm_as_interrupt

    before = signal.getsignal(signal.SIGINT)
    with sigterm_as_interrupt(), SignalsOnce() as once:
        with pytest.raises(KeyboardInterrupt) as first:  # Python's own: what it did before
            _both_at_once(signal.SIGINT, signal.SIGTERM)
        assert interrupt_name(first.value) == "SIGINT"  # Python runs them in number order
        signal.raise_signal(signal.SIGINT)  # later ones: noted
        # the SIGTERM of the burst, left pending by the raise, is run at one of Python's
        # later signal checks (sleep makes them; bounded)
        deadline = time.monotonic() + 10.0
        while len(once.noted) < 2 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert sorted(once.noted) == ["SIGINT", "SIGTERM"] and once.fired
    assert signal.getsignal(signal.SIGINT) is before  # restored
    # stopping: even a first one is only noted; dropped at the end, or sent again then
    with SignalsOnce() as once:
        once.stopping = True
        signal.raise_signal(signal.SIGINT)
        assert once.noted == ["SIGINT"] and not once.fired
    with pytest.raises(KeyboardInterrupt), SignalsOnce(redeliver=True) as once:
        once.stopping = True
        signal.raise_signal(signal.SIGINT)
        assert once.noted == ["SIGINT"]
    # passing: each acts as it did before, none is held
    with SignalsOnce() as once:
        once.passing = True
        for _ in range(2):
            with pytest.raises(KeyboardInterrupt):
                signal.raise_signal(signal.SIGINT)
        assert not once.fired and once.noted == []
    # with make: the first raises what it makes, an ignored one stays ignored by default
    old = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        with SignalsOnce(RuntimeError) as once:
            assert signal.getsignal(signal.SIGINT) is signal.SIG_IGN
            with pytest.raises(RuntimeError, match="SIGTERM"):
                signal.raise_signal(signal.SIGTERM)
        # taken over: it raises
        with (
            SignalsOnce(RuntimeError, keep_ignored=False),
            pytest.raises(RuntimeError, match="SIGINT"),
        ):
            signal.raise_signal(signal.SIGINT)
        assert signal.getsignal(signal.SIGINT) is signal.SIG_IGN
    finally:
        signal.signal(signal.SIGINT, old)


def test_signals_once_left_out_of_order_or_from_another_thread_harms_no_handler() -> None:
    """A block exited after an outer one restored its own handler leaves that one (it put
    back what it saved over it); a block exited in another thread (a generator closed
    there) cannot restore: its handler stays and passes every signal on as the old did."""
    import threading

    from delayfleet.launch.signals import SignalsOnce, sigterm_as_interrupt

    inner = SignalsOnce()
    with sigterm_as_interrupt():
        inner.__enter__()
    assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL  # the outer's, restored
    inner.__exit__(None, None, None)
    assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL  # not the dead outer's back
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
    elsewhere = SignalsOnce()
    elsewhere.__enter__()
    try:
        closer = threading.Thread(target=elsewhere.__exit__, args=(None, None, None))
        closer.start()
        closer.join()
        for _ in range(2):  # each acts, as Python's own did
            with pytest.raises(KeyboardInterrupt):
                signal.raise_signal(signal.SIGINT)
        assert elsewhere.noted == []
    finally:
        signal.signal(signal.SIGINT, signal.default_int_handler)
        signal.signal(signal.SIGTERM, signal.SIG_DFL)


def test_signals_once_keeps_a_default_sigterm_deadly() -> None:
    """A SIGTERM at its default action (no sigterm_as_interrupt: a program of the user's
    calling the API) still ends the process at once, as without SignalsOnce."""
    code = (
        "import os, signal, time\n"
        "from delayfleet.launch.signals import SignalsOnce\n"
        "with SignalsOnce():\n"
        "    os.kill(os.getpid(), signal.SIGTERM)\n"
        "    time.sleep(5)\n"
        "print('survived')\n"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert done.returncode == -signal.SIGTERM and "survived" not in done.stdout


def _runs_in_flight(logs: Path, n: int) -> None:
    """Until ``n`` runs write their logs (bounded)."""
    deadline = time.monotonic() + WAIT_S
    while len(list(logs.glob("*.mcap.part"))) < n and time.monotonic() < deadline:
        time.sleep(0.05)


@pytest.mark.timeout(300)  # without the fix: the pool waits for an hour's run
def test_two_signals_in_one_burst_leave_a_sweeps_stopping_whole(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The second of two signals ~100 us apart (timeout(1): the process, then its group)
    came in the bytecodes between the first's KeyboardInterrupt and the holding of the
    stopping, and cut it: the workers' join skipped, a half-written log left (a review
    reproduced it twice in fourteen tries). Here both come in one burst, for certain."""
    from concurrent import futures

    from delayfleet.launch import sweep
    from delayfleet.launch.signals import sigterm_as_interrupt

    logs = tmp_path / "logs"
    plan = sweep.plan_sweep("hexagon", ["netem.scale=1,2"], 1, ["run.duration_s=3600"], logs)

    def burst_wait(fs: Any, timeout: float | None = None, return_when: str = "") -> Any:
        _runs_in_flight(logs, 2)
        _both_at_once(signal.SIGINT, signal.SIGTERM)
        return futures.wait(fs, timeout, return_when)  # not reached

    monkeypatch.setattr(sweep, "wait", burst_wait)
    procs: list[Any] = []

    class Pool(futures.ProcessPoolExecutor):
        def submit(self, *args: Any, **kw: Any) -> Any:
            fut = super().submit(*args, **kw)
            procs[:] = list(self._processes.values())
            return fut

    monkeypatch.setattr(sweep, "ProcessPoolExecutor", Pool)
    with sigterm_as_interrupt(), pytest.raises(KeyboardInterrupt) as stop:
        next(sweep.run_local(plan.tasks, 2))
    assert interrupt_name(stop.value) in ("SIGINT", "SIGTERM")  # the first of the two
    assert len(procs) == 2 and all(p.exitcode is not None for p in procs)  # stopped, joined
    assert list(logs.iterdir()) == []  # no half run is left


@pytest.mark.timeout(300)  # without the fix: the pool waits for an hour's run
def test_a_signal_held_while_a_failed_sweep_stops_its_runs_is_raised(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The sweep's loop fails (its table's disk is full) while a run is in flight, and a
    Ctrl-C comes while the runs are stopped: it was held, then raised in the generator's
    finalizer, which Python prints ('Exception ignored in') and drops."""
    import threading
    from multiprocessing.context import SpawnProcess

    from delayfleet.launch import sweep

    logs = tmp_path / "logs"
    real_append = sweep._RunsLog.append

    def full_disk(self: Any, row: dict[str, Any]) -> None:
        real_append(self, row)
        _runs_in_flight(logs, 1)  # the long run has begun on the worker
        raise OSError(28, "No space left on device")

    real_join = SpawnProcess.join

    def interrupted_join(self: SpawnProcess, timeout: float | None = None) -> None:
        if threading.current_thread() is threading.main_thread():
            signal.raise_signal(signal.SIGINT)
        real_join(self, timeout)

    monkeypatch.setattr(sweep._RunsLog, "append", full_disk)
    monkeypatch.setattr(SpawnProcess, "join", interrupted_join)
    unraisable: list[Any] = []
    monkeypatch.setattr(sys, "unraisablehook", unraisable.append)
    with pytest.raises(KeyboardInterrupt) as stop:
        plan = sweep.plan_sweep("hexagon", ["run.duration_s=0.2,3600"], 1, [], logs)
        sweep.run_sweep(plan, tmp_path / "out", workers=1, stream=io.StringIO())
    told: BaseException | None = stop.value
    while told is not None and not isinstance(told, OSError):
        told = told.__context__
    assert told is not None  # the failure stays told (GeneratorExit's context)
    assert unraisable == [] and not list(logs.glob("*.mcap.part"))


@pytest.mark.timeout(300)
def test_a_first_ctrl_c_the_sweeps_consumer_catches_leaves_the_next_ones_acting(
    tmp_path: Path,
) -> None:
    """A Ctrl-C in the consumer's code (between two rows) that the consumer catches and
    keeps the generator (an interactive prompt does) left every later SIGINT and SIGTERM
    noted and ignored while the generator lived."""
    from delayfleet.launch import sweep

    logs = tmp_path / "logs"
    plan = sweep.plan_sweep("hexagon", ["run.duration_s=0.2,3600"], 1, [], logs)
    rows = sweep.run_local(plan.tasks, 1)
    try:
        assert next(rows)["status"] == "ok"
        for _ in range(2):  # each one acts in the consumer's code
            with pytest.raises(KeyboardInterrupt):
                signal.raise_signal(signal.SIGINT)
    finally:
        rows.close()
    assert not list(logs.glob("*.mcap.part"))
