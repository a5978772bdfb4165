"""Helpers for fleet tests: run a real fleet (router in this process, every role a fresh
interpreter), bounded in time, on a free loopback port, under a unique run id; and check
that no process of the run survives it."""

from __future__ import annotations

import threading
from collections.abc import Iterator
from pathlib import Path

import pytest

from delayfleet.keys import new_run_id
from delayfleet.launch.fleet import FleetOptions, FleetResult, run_fleet, run_processes
from delayfleet.scenario import Scenario, load_scenario

_HERE = Path(__file__).parent


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """Mark every test under tests/fleet/ ``fleet`` (``-m "not fleet"`` skips them all).

    pytest calls this hook of every conftest with all collected items, so filter by path."""
    for item in items:
        if item.path.is_relative_to(_HERE):
            item.add_marker(pytest.mark.fleet)


def processes_of(run_id: str) -> list[int]:
    """PIDs of live processes whose command line names this run id."""
    return sorted(run_processes(run_id))


def pid_of(run_id: str, *args: str) -> int | None:
    """PID of the live process of this run whose command line holds ``args`` in order."""
    for pid, cmd in run_processes(run_id).items():
        if any(cmd[k : k + len(args)] == list(args) for k in range(len(cmd))):
            return pid
    return None


def short(name: str = "hexagon", *overrides: str) -> Scenario:
    return load_scenario(name, list(overrides))


class Fleet:
    """A fleet run in a background thread (so the test can act on it meanwhile)."""

    def __init__(self, scenario: Scenario, out: Path, **opts: object) -> None:
        self.run_id = str(opts.pop("run_id", None) or new_run_id())
        self.options = FleetOptions(out=out, run_id=self.run_id, ready_timeout_s=60.0, **opts)  # type: ignore[arg-type]
        self.scenario = scenario
        self.result: FleetResult | None = None
        self.error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        try:
            self.result = run_fleet(self.scenario, self.options)
        except BaseException as exc:  # reported by join()
            self.error = exc

    def start(self) -> Fleet:
        self._thread.start()
        return self

    def join(self, timeout_s: float) -> FleetResult:
        self._thread.join(timeout_s)
        assert not self._thread.is_alive(), (
            f"fleet {self.run_id} did not finish within {timeout_s} s"
        )
        if self.error is not None:
            raise self.error
        assert self.result is not None
        return self.result


@pytest.fixture
def no_orphans() -> Iterator[list[str]]:
    """Register run ids; after the test, no process of those runs may be alive."""
    runs: list[str] = []
    yield runs
    left = {r: processes_of(r) for r in runs}
    assert not any(left.values()), f"orphan processes after the test: {left}"
