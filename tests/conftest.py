"""Shared helpers of the core tests: a small valid scenario, an in-memory run, a log reader.

The log reader here is deliberately small and local (``/world/truth``, diagnostics and
events as plain arrays and dicts), so that the core tests do not depend on the analysis
package.
"""

from __future__ import annotations

import errno
import functools
import io
import os
import signal
import sys
from collections import defaultdict
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import orjson
import pytest
import typer.testing
from hypothesis import HealthCheck, settings
from mcap.reader import make_reader
from numpy.typing import NDArray

from delayfleet.errors import Issue, ScenarioError
from delayfleet.launch.sim import SimResult, simulate
from delayfleet.scenario import Scenario, load_scenario, parse_scenario
from delayfleet.world.recorder import Recorder

# typer's CliRunner.invoke builds the click command from the Typer app on every call
# (about 35 ms for delayfleet's commands; the suite invokes the CLI some hundred times):
# build it once per app, as the `delayfleet` executable does once per process. A click
# command is stateless between invocations (each main() call makes its own context).
typer.testing._get_command = functools.cache(typer.testing._get_command)  # type: ignore[attr-defined]

# Two cores shared with other work: wall-clock deadlines would make property tests flaky.
settings.register_profile(
    "delayfleet", deadline=None, suppress_health_check=[HealthCheck.too_slow], max_examples=200
)
# a longer hunt, on demand: pytest --hypothesis-profile=thorough
settings.register_profile("thorough", parent=settings.get_profile("delayfleet"), max_examples=5000)
settings.load_profile("delayfleet")

Arr = NDArray[np.float64]


@pytest.hookimpl(tryfirst=True)
def pytest_cmdline_main(config: pytest.Config) -> None:
    """``-m "not fleet"`` (the fast suite) runs on every core, one test file per worker
    (pytest-xdist, ``--dist loadfile``: a module's fixtures are built once). Any run that
    may include fleet tests stays in one process: a fleet test measures wall-clock timing
    and must not share this machine's two cores with the rest of the suite. An explicit
    ``-n`` (e.g. ``-n 0``) wins."""
    opt = config.option
    if (
        not hasattr(config, "workerinput")  # not inside a worker (which would spawn more)
        and "PYTEST_XDIST_WORKER" not in os.environ
        and getattr(opt, "numprocesses", "absent") is None  # xdist present, -n not given
        and " ".join((opt.markexpr or "").split()) == "not fleet"
        and not getattr(opt, "collectonly", False)
    ):
        opt.numprocesses = "auto"
        opt.dist = "loadfile"
        opt.loadscopereorder = False  # files go out longest first (below), not by test count


# Where PYTHONDONTWRITEBYTECODE is set (this machine's image sets it), pytest cannot cache
# the test modules it rewrites for its assertion messages, and every process rewrites all
# of them from source at collection: 6.4 s of CPU per process here, the fast suite's two
# workers and any later run alike (2.7 s with the cache). Bytecode is written while the
# test modules are collected (theirs, and that of every module first imported meanwhile:
# delayfleet's, beside its sources; __pycache__ is ignored by git) and the setting is
# restored afterwards, so nothing a test runs or starts writes bytecode it would not.
_DONT_WRITE_BYTECODE = sys.dont_write_bytecode


def pytest_collectstart(collector: pytest.Collector) -> None:
    del collector
    sys.dont_write_bytecode = False


def pytest_collection_finish(session: pytest.Session) -> None:
    del session
    sys.dont_write_bytecode = _DONT_WRITE_BYTECODE


# The fast suite's files go to its workers longest first, by what each file's tests took
# the last time they ran (pytest's cache; a test never timed counts as UNTIMED_S): the
# small ones then fill in at the end, and no worker is left with one long file while the
# other has finished (xdist's own order, by test count, sent the two longest files last).
SECONDS_KEY = "delayfleet/test_seconds"
UNTIMED_S = 1.0
_seconds: dict[str, float] = defaultdict(float)


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    if not hasattr(config, "workerinput"):
        return  # in one process the order stays as written
    seconds: dict[str, float] = config.workerinput.get(SECONDS_KEY, {})
    weight: dict[str, float] = defaultdict(float)
    first: dict[str, int] = {}
    for k, item in enumerate(items):
        file = item.nodeid.partition("::")[0]
        weight[file] += seconds.get(item.nodeid, UNTIMED_S)
        first.setdefault(file, k)
    # stable: a file's tests keep their order
    items.sort(key=lambda it: (-weight[f := it.nodeid.partition("::")[0]], first[f]))


@functools.cache
def _last_seconds(config: pytest.Config) -> dict[str, float]:
    cache = getattr(config, "cache", None)
    return dict(cache.get(SECONDS_KEY, {})) if cache is not None else {}


@pytest.hookimpl(optionalhook=True)
def pytest_configure_node(node: Any) -> None:
    """(pytest-xdist's controller, for each worker.) The figures the workers order by, read
    once for all: another run writing the cache meanwhile cannot make two workers collect
    in different orders (which xdist refuses to run)."""
    node.workerinput[SECONDS_KEY] = _last_seconds(node.config)


def pytest_runtest_logreport(report: pytest.TestReport) -> None:
    _seconds[report.nodeid] += report.duration  # setup, call and teardown


def pytest_sessionfinish(session: pytest.Session) -> None:
    config = session.config
    cache = getattr(config, "cache", None)
    if hasattr(config, "workerinput") or cache is None or not _seconds:
        return  # a worker's reports reach the controller, which keeps them
    seconds = cache.get(SECONDS_KEY, {})
    if len(seconds) > 20_000:  # tests renamed many times over: start afresh
        seconds = {}
    seconds.update(_seconds)
    cache.set(SECONDS_KEY, seconds)


def pytest_configure(config: pytest.Config) -> None:
    # A suite started in the background by a shell without job control (`cmd &` in a
    # script) inherits SIGINT ignored, which the code rightly leaves ignored: the tests of
    # what Ctrl-C does (in this process and in the commands they start) would then see
    # nothing. They are about a user who can press it: Python's own handler, as in a
    # terminal.
    if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
        signal.signal(signal.SIGINT, signal.default_int_handler)
    config.addinivalue_line(
        "markers",
        "science: reproduces the planning facts on the bundled scenarios (runs by default; "
        "select with -m science)",
    )
    # Hypothesis imports a deprecated mypy_extensions name while it reports a failure;
    # under "warnings are errors" that would hide the failure behind an INTERNALERROR.
    config.addinivalue_line(
        "filterwarnings", "ignore:mypy_extensions.TypedDict is deprecated:DeprecationWarning"
    )


def triangle_data() -> dict[str, Any]:
    """A small valid scenario dict: three robots on a triangle, fixed starts, 1 s."""
    return {
        "schema": 1,
        "run": {"name": "tri", "duration_s": 1.0, "seed": 0},
        "robot": {"damping": 0.5},
        "formation": {
            "gain": 1.0,
            "points": [[0.0, 0.3], [-0.26, -0.15], [0.26, -0.15]],
            "edges": "complete",
        },
        "start": {"positions": [[0.0, 1.0], [-1.0, -0.5], [1.0, -0.4]]},
        "control": {"rate_hz": 50.0, "passivity": "qp2"},
        "world": {"rate_hz": 1000.0, "record_hz": 100.0},
        "netem": {"default": {"delay_ms": 40.0}},
    }


def issues_of(data: dict[str, Any]) -> list[Issue]:
    """Every issue parse_scenario reports for ``data`` (fails the test if it is valid)."""
    with pytest.raises(ScenarioError) as info:
        parse_scenario(data)
    return info.value.issues


def issue_map(issues: list[Issue]) -> dict[str, str]:
    """path -> message (messages of a repeated path joined with ' | ')."""
    out: dict[str, str] = {}
    for issue in issues:
        out[issue.path] = (
            f"{out[issue.path]} | {issue.message}" if issue.path in out else issue.message
        )
    return out


# Diagnostics fields measured on the machine (wall and CPU time in the filter): they differ
# between two runs of the same scenario and seed, every other field must not.
MEASURED_DIAG = ("solve_time_us", "solve_cpu_us")


# For the many tests about the dynamics, the controller or the analysis: the Foxglove scene
# (``/scene/...``, ``/formation/edge_errors``) is a third of a recorded simulation's time and
# nothing reads it but the viewer; tests/test_scene.py, the log-schema tests of test_sim
# and test_records, and the live view's tests keep it.
NO_SCENE = "world.scene_hz=0"


def hexagon(*overrides: str) -> Scenario:
    """The bundled hexagon scenario with ``--set`` overrides."""
    return load_scenario("hexagon", list(overrides))


@dataclass
class Log:
    """A decoded delayfleet log.

    Attributes
    ----------
    truth_t: (T,) [s]; truth_log_ns: (T,) log_time [ns].
    z, x: (T, N, 2) positions [m] and velocities [m/s]; energy, energy_peak: (T, N) [J/kg].
    diag: robot -> list of (log_time_ns, message).
    events: every /events message.
    run_info: the /run/info message.
    schemas: topic -> (schema name, schema encoding, message encoding).
    """

    truth_t: Arr
    truth_log_ns: NDArray[np.int64]
    z: Arr
    x: Arr
    energy: Arr
    energy_peak: Arr
    diag: dict[int, list[tuple[int, dict[str, Any]]]] = field(default_factory=dict)
    events: list[dict[str, Any]] = field(default_factory=list)
    run_info: dict[str, Any] = field(default_factory=dict)
    schemas: dict[str, tuple[str, str, str]] = field(default_factory=dict)


def read_log(data: bytes, topics: list[str] | None = None) -> Log:
    """Decode an MCAP log (bytes) with mcap's own reader (only ``topics``, if given)."""
    reader = make_reader(io.BytesIO(data))
    t: list[float] = []
    log_ns: list[int] = []
    z: list[Any] = []
    x: list[Any] = []
    energy: list[Any] = []
    peak: list[Any] = []
    diag: dict[int, list[tuple[int, dict[str, Any]]]] = defaultdict(list)
    events: list[dict[str, Any]] = []
    run_info: dict[str, Any] = {}
    schemas: dict[str, tuple[str, str, str]] = {}
    # in file order, then stably by log time: the order of mcap's log_time_order=True
    # (ties in file order), without its heap of Python objects (a third of the reading)
    messages = sorted(
        reader.iter_messages(topics=topics, log_time_order=False), key=lambda m: m[2].log_time
    )
    for schema, channel, message in messages:
        assert schema is not None
        schemas[channel.topic] = (schema.name, schema.encoding, channel.message_encoding)
        if channel.message_encoding != "json":  # the Foxglove scene (tests/test_scene.py)
            continue
        msg = orjson.loads(message.data)
        if channel.topic == "/world/truth":
            t.append(msg["t"])
            log_ns.append(message.log_time)
            z.append(msg["z"])
            x.append(msg["x"])
            energy.append(msg["energy"])
            peak.append(msg["energy_peak"])
        elif channel.topic.endswith("/diag"):
            diag[int(msg["robot"])].append((message.log_time, msg))
        elif channel.topic == "/events":
            events.append(msg)
        elif channel.topic == "/run/info":
            run_info = msg
    return Log(
        np.array(t),
        np.array(log_ns, dtype=np.int64),
        np.array(z, dtype=np.float64),
        np.array(x, dtype=np.float64),
        np.array(energy, dtype=np.float64),
        np.array(peak, dtype=np.float64),
        dict(diag),
        events,
        run_info,
        schemas,
    )


def run_recorded(scenario: Scenario, t0_ns: int = 1_000_000_000) -> tuple[SimResult, bytes]:
    """Simulate into an in-memory MCAP file; returns the result and the file's bytes."""
    buf = io.BytesIO()
    with Recorder(buf) as rec:
        result = simulate(scenario, rec, t0_ns=t0_ns)
    return result, buf.getvalue()


def edge_errors(scenario: Scenario, z: Arr) -> Arr:
    """(T, E) edge errors |z_i - z_j| - d_ij [m] of every formation edge."""
    cols = [np.hypot(*(z[:, e.i] - z[:, e.j]).T) - e.d for e in scenario.formation.edges]
    return np.stack(cols, axis=1)


def _no_room(stream: io.IOBase, room: int, b: Any) -> None:
    """Raise ENOSPC (a full disk) if writing ``b`` would take ``stream`` past ``room`` bytes."""
    if stream.tell() + len(bytes(b)) > room:
        raise OSError(errno.ENOSPC, "No space left on device")


class FullDisk(io.BytesIO):
    """A stream that takes ``room`` bytes, then fails every write with ENOSPC (a full disk)."""

    def __init__(self, room: int) -> None:
        super().__init__()
        self.room = room

    def write(self, b: Any) -> int:
        _no_room(self, self.room, b)
        return super().write(b)


class FullFile(io.FileIO):
    """A file on a disk with ``room`` bytes left: past them every write fails with ENOSPC."""

    def __init__(self, path: str, mode: str, room: int) -> None:
        super().__init__(path, mode)
        self.room = room

    def write(self, b: Any) -> int:
        _no_room(self, self.room, b)
        return super().write(b)
