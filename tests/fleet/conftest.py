"""Helpers for fleet tests: run a real fleet (router in this process, every role a fresh
interpreter), bounded in time, on a free loopback port, under a unique run id; and check
that no process of the run survives it."""

from __future__ import annotations

import os
import shutil
import sys
import tempfile
import threading
import time
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import pytest

from delayfleet.keys import new_run_id
from delayfleet.launch.fleet import (
    ChildFailure,
    FleetOptions,
    FleetResult,
    run_fleet,
    run_processes,
)
from delayfleet.scenario import Scenario, load_scenario
from delayfleet.wire import ProgressMsg

_HERE = Path(__file__).parent


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """Mark every test under tests/fleet/ ``fleet`` (``-m "not fleet"`` skips them all).

    pytest calls this hook of every conftest with all collected items, so filter by path."""
    for item in items:
        if item.path.is_relative_to(_HERE):
            item.add_marker(pytest.mark.fleet)


def autogroups_on() -> bool:
    """Whether the kernel schedules by session (``sched_autogroup_enabled`` = 1)."""
    try:
        with open("/proc/sys/kernel/sched_autogroup_enabled") as f:
            return f.read().strip() == "1"
    except OSError:
        return False


def processes_of(run_id: str) -> list[int]:
    """PIDs of live processes whose command line names this run id."""
    return sorted(run_processes(run_id))


def pid_of(run_id: str, *args: str) -> int | None:
    """PID of the live process of this run whose command line holds ``args`` in order."""
    for pid, cmd in run_processes(run_id).items():
        if any(cmd[k : k + len(args)] == list(args) for k in range(len(cmd))):
            return pid
    return None


def signal_role_at(fleet: Fleet, t_s: float, sig: int, *args: str) -> int:
    """Once the run has reached ``t_s`` of run time, send ``sig`` to its process whose
    command line holds ``args`` (``"world"``, ``"netem"``, ``"--id", "2"``); its PID."""
    fleet.wait_run_time(t_s)
    pid = pid_of(fleet.run_id, *args)
    assert pid is not None, args
    os.kill(pid, sig)
    return pid


def remote_agent_cmd(run_id: str, port: int, robot: int, overrides: Sequence[str]) -> list[str]:
    """The command a user runs on another host for robot ``robot`` of the hexagon run
    ``run_id`` on loopback ``port`` (insecure: no credentials), with the run's ``--set``."""
    cmd = [sys.executable, "-m", "delayfleet.launch", "agent", "hexagon", "--id", str(robot)]
    cmd += ["--connect", f"tcp/127.0.0.1:{port}", "--run-id", run_id]
    for o in overrides:
        cmd += ["--set", o]
    return cmd


def short(name: str = "hexagon", *overrides: str) -> Scenario:
    return load_scenario(name, list(overrides))


class Fleet:
    """A fleet run in a background thread (so the test can act on it meanwhile).

    The run's own progress (FleetOptions.progress, about 4 times a second: ``t`` is the
    world's run time, seconds since t0) is kept, so a test synchronizes on what the run
    says (``wait_run_time``), never on a sleep that hopes the run got somewhere."""

    def __init__(self, scenario: Scenario, out: Path, **opts: Any) -> None:
        self.run_id = str(opts.pop("run_id", None) or new_run_id())
        _RUN_IDS.append(self.run_id)
        self._user_progress = opts.pop("progress", None)
        # Agents at the launcher's niceness unless a test asks otherwise: niceness is
        # relative to every process on the machine, and next to other CPU-bound work (other
        # test runs on a shared 2-core machine) agents niced by 10 get about a tenth of a
        # core's share each, so their odometry ages to tens of ms and the timing-sensitive
        # assertions (dtcbf's energy bound) measure the neighbours' load, not the fleet.
        opts.setdefault("agent_nice", 0)
        self.options = FleetOptions(
            out=out, run_id=self.run_id, ready_timeout_s=60.0, progress=self._on_progress, **opts
        )
        self.scenario = scenario
        self.result: FleetResult | None = None
        self.error: BaseException | None = None
        self._progress: ProgressMsg | None = None
        self._done = False
        self._cond = threading.Condition()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _on_progress(self, msg: ProgressMsg, failures: list[ChildFailure]) -> None:
        with self._cond:
            self._progress = msg
            self._cond.notify_all()
        if callable(self._user_progress):
            self._user_progress(msg, failures)

    def _run(self) -> None:
        try:
            self.result = run_fleet(self.scenario, self.options)
        except BaseException as exc:  # reported by join()
            self.error = exc
        finally:
            with self._cond:
                self._done = True
                self._cond.notify_all()

    def start(self) -> Fleet:
        self._thread.start()
        return self

    @property
    def progress(self) -> ProgressMsg | None:
        """The newest progress the run reported (None before t0)."""
        with self._cond:
            return self._progress

    def run_time(self) -> float | None:
        """The newest run time the world reported [s since t0] (None before t0)."""
        p = self.progress
        return None if p is None else p.t

    def wait_run_time(self, t_s: float, timeout_s: float = 90.0) -> float:
        """Block until the world reports run time >= ``t_s``; returns the time reported.

        Fails if the run ends first or nothing gets there within ``timeout_s`` (wall
        clock, start-up included: a generous bound, not a timing assertion)."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while self._progress is None or self._progress.t < t_s:
                if self._done:
                    raise AssertionError(
                        f"fleet {self.run_id} ended at run time {self._run_time_locked()} "
                        f"before {t_s} s (error: {self.error!r}; "
                        f"stop: {self.result.stop_reason if self.result else None}; "
                        f"failures: {self.result.failures if self.result else None})"
                    )
                left = deadline - time.monotonic()
                if left <= 0:
                    raise AssertionError(
                        f"fleet {self.run_id} not at run time {t_s} s within {timeout_s} s "
                        f"(last reported: {self._run_time_locked()})"
                    )
                self._cond.wait(left)
            return self._progress.t

    def _run_time_locked(self) -> float | None:
        return None if self._progress is None else self._progress.t

    def join(self, timeout_s: float) -> FleetResult:
        self._thread.join(timeout_s)
        assert not self._thread.is_alive(), (
            f"fleet {self.run_id} did not finish within {timeout_s} s"
        )
        if self.error is not None:
            raise self.error
        assert self.result is not None
        return self.result


_RUN_IDS: list[str] = []


@pytest.fixture(autouse=True)
def _remove_kept_work_folders() -> Iterator[None]:
    """A run with failed children keeps its work folder for the post-mortem (the
    children's stderr); a test has asserted what it needs by its end, so remove the
    folders of the runs it started (never another run's)."""
    yield
    while _RUN_IDS:
        run_id = _RUN_IDS.pop()
        for d in Path(tempfile.gettempdir()).glob(f"delayfleet-{run_id}-*"):
            shutil.rmtree(d, ignore_errors=True)


@pytest.fixture
def no_orphans() -> Iterator[list[str]]:
    """Register run ids; after the test, no process of those runs may be alive."""
    runs: list[str] = []
    yield runs
    left = {r: processes_of(r) for r in runs}
    assert not any(left.values()), f"orphan processes after the test: {left}"


def may_use_realtime() -> bool:
    """Whether this process may run threads under SCHED_RR at the fleet's priority (the
    probe `delayfleet run --realtime` makes: root in a container may lack CAP_SYS_NICE)."""
    from delayfleet.launch.realtime import WORLD_PRIORITY, realtime_problem

    return realtime_problem(WORLD_PRIORITY) is None
