"""Scenario files, schema v1: typed, validated in one place, resolved before anything runs.

A scenario is a TOML file (see README, "Scenario reference"). :func:`load_scenario` parses
it, applies ``--set dotted.key=value`` overrides, validates every key (unknown keys, wrong
types, out-of-range values, edges naming missing robots, a disconnected graph...) and
returns a frozen :class:`Scenario` in which every default is filled in and every random
draw that belongs to the scenario itself (start positions) is made with the run seed.
All problems are collected and raised together as one :class:`ScenarioError`, each with
its dotted key path.

Units: metres, seconds, milliseconds where a key ends in ``_ms``, hertz for ``_hz``.
"""

from __future__ import annotations

import math
import re
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, Literal, cast

import numpy as np
import tomli_w

from delayfleet.errors import Issue, ScenarioError

__all__ = [
    "PASSIVITY_MODES",
    "SCHEMA_VERSION",
    "ControlConfig",
    "DelaySpec",
    "Edge",
    "FormationConfig",
    "JitterSpec",
    "LinkSpec",
    "NetemConfig",
    "RobotConfig",
    "RunConfig",
    "Scenario",
    "StartConfig",
    "WorldConfig",
    "bundled_scenario",
    "bundled_scenarios",
    "load_scenario",
    "parse_scenario",
]

SCHEMA_VERSION = 1
PASSIVITY_MODES = ("none", "qp1", "qp2", "dtcbf", "speed_clip")
JITTER_DISTS = ("none", "uniform", "normal", "exponential", "pareto")
Passivity = Literal["none", "qp1", "qp2", "dtcbf", "speed_clip"]
Hold = Literal["applied", "split"]
SolverName = Literal["piqp", "closed_form"]
Order = Literal["fifo", "any"]
Phase = Literal["spread", "aligned"]

# Independent random streams derived from the run seed (numpy SeedSequence spawn keys).
STREAM_START = 1
STREAM_LINK_BASE = 2
STREAM_LINK_MESSAGES = 3


# --------------------------------------------------------------------------- config types


@dataclass(frozen=True)
class RunConfig:
    name: str
    duration_s: float
    seed: int
    stop_radius_m: float


@dataclass(frozen=True)
class RobotConfig:
    damping: float  # a [1/s]


@dataclass(frozen=True)
class Edge:
    """Undirected formation edge between robots ``i`` and ``j`` with desired length ``d`` [m]."""

    i: int
    j: int
    d: float


@dataclass(frozen=True)
class FormationConfig:
    gain: float  # k_p
    points: tuple[tuple[float, float], ...]  # (N, 2) target shape [m]
    edges: tuple[Edge, ...]

    @property
    def robots(self) -> int:
        return len(self.points)

    def neighbours(self, i: int) -> list[tuple[int, float]]:
        """Neighbours ``j`` of robot ``i`` with the desired distance d_ij [m]."""
        out: list[tuple[int, float]] = []
        for e in self.edges:
            if e.i == i:
                out.append((e.j, e.d))
            elif e.j == i:
                out.append((e.i, e.d))
        return sorted(out)

    def directed_links(self) -> list[tuple[int, int]]:
        """Every directed link (sender, receiver) of the graph, sorted."""
        links = {(e.i, e.j) for e in self.edges} | {(e.j, e.i) for e in self.edges}
        return sorted(links)


@dataclass(frozen=True)
class StartConfig:
    positions: tuple[tuple[float, float], ...]  # resolved (N, 2) [m]
    velocities: tuple[tuple[float, float], ...]  # (N, 2) [m/s]
    # how the positions were drawn (informational; the draw itself is resolved above)
    random_box: tuple[tuple[float, float], tuple[float, float]] | None = field(compare=False)
    min_separation: float | None = field(compare=False)


@dataclass(frozen=True)
class ControlConfig:
    rate_hz: float
    passivity: Passivity
    alpha: float
    kappa: float
    h0: float
    hold: Hold
    solver: SolverName
    speed_limit: float
    phase: Phase
    neighbour_timeout_s: float
    predict_state: bool = False
    actuation_delay_s: float = 0.0

    @property
    def period_ns(self) -> int:
        return round(1e9 / self.rate_hz)


@dataclass(frozen=True)
class WorldConfig:
    rate_hz: float
    record_hz: float
    command_timeout_s: float
    odom_rate_hz: float = 0.0  # 0: every world step (fleet), at every tick exactly (simulator)
    odom_latency_s: float = 0.0  # odometry is delivered this long after it is sampled [s]


@dataclass(frozen=True)
class DelaySpec:
    """Base delay of a link [ms]: fixed, or a distribution drawn once per link with the seed."""

    kind: Literal["fixed", "uniform", "normal", "choice"]
    values: tuple[
        float, ...
    ]  # fixed: (v,); uniform: (lo, hi); normal: (mean, std); choice: options

    @property
    def mean_ms(self) -> float:
        if self.kind in ("fixed",):
            return self.values[0]
        if self.kind == "uniform":
            return 0.5 * (self.values[0] + self.values[1])
        if self.kind == "normal":
            return self.values[0]
        return float(np.mean(self.values))

    def to_toml(self) -> Any:
        if self.kind == "fixed":
            return self.values[0]
        if self.kind == "choice":
            return {"choice": list(self.values)}
        return {self.kind: list(self.values)}


@dataclass(frozen=True)
class JitterSpec:
    """Per-message extra delay [ms] added to the base delay (total clamped at >= 0)."""

    dist: Literal["none", "uniform", "normal", "exponential", "pareto"]
    scale_ms: float
    shape: float  # pareto tail index

    def to_toml(self) -> dict[str, Any]:
        # every field, even those the distribution ignores: the resolved scenario must
        # parse back to an equal one (a dropped ``shape`` or ``scale_ms`` would not)
        return {"dist": self.dist, "scale_ms": self.scale_ms, "shape": self.shape}


@dataclass(frozen=True)
class LinkSpec:
    delay: DelaySpec
    jitter: JitterSpec
    loss: float
    order: Order

    def to_toml(self) -> dict[str, Any]:
        return {
            "delay_ms": self.delay.to_toml(),
            "jitter": self.jitter.to_toml(),
            "loss": self.loss,
            "order": self.order,
        }


@dataclass(frozen=True)
class NetemConfig:
    default: LinkSpec
    overrides: tuple[tuple[int, int, Mapping[str, Any]], ...]  # (from, to, raw table)
    links: Mapping[tuple[int, int], LinkSpec]  # resolved spec of every directed link


@dataclass(frozen=True)
class Scenario:
    """A fully resolved, validated scenario (frozen)."""

    run: RunConfig
    robot: RobotConfig
    formation: FormationConfig
    start: StartConfig
    control: ControlConfig
    world: WorldConfig
    netem: NetemConfig
    source: str = field(default="<scenario>", compare=False)

    @property
    def robots(self) -> int:
        return self.formation.robots

    def to_dict(self) -> dict[str, Any]:
        """The resolved scenario as a TOML-shaped dict; parsing it gives the same scenario.

        Start positions are written out explicitly (the random draw is resolved).
        """
        start: dict[str, Any] = {
            "positions": [list(p) for p in self.start.positions],
            "velocities": [list(v) for v in self.start.velocities],
        }
        links = []
        for src, dst, table in self.netem.overrides:
            links.append({"from": src, "to": dst, **_plain(table)})
        netem: dict[str, Any] = {"default": self.netem.default.to_toml()}
        if links:
            netem["link"] = links
        c = self.control
        return {
            "schema": SCHEMA_VERSION,
            "run": {
                "name": self.run.name,
                "duration_s": self.run.duration_s,
                "seed": self.run.seed,
                "stop_radius_m": self.run.stop_radius_m,
            },
            "robot": {"damping": self.robot.damping},
            "formation": {
                "gain": self.formation.gain,
                "points": [list(p) for p in self.formation.points],
                "edges": [[e.i, e.j, e.d] for e in self.formation.edges],
            },
            "start": start,
            "control": {
                "rate_hz": c.rate_hz,
                "passivity": c.passivity,
                "alpha": c.alpha,
                "kappa": c.kappa,
                "h0": c.h0,
                "hold": c.hold,
                "solver": c.solver,
                "speed_limit": c.speed_limit,
                "phase": c.phase,
                "neighbour_timeout_s": c.neighbour_timeout_s,
                "predict_state": c.predict_state,
                "actuation_delay_s": c.actuation_delay_s,
            },
            "world": {
                "rate_hz": self.world.rate_hz,
                "record_hz": self.world.record_hz,
                "command_timeout_s": self.world.command_timeout_s,
                "odom_rate_hz": self.world.odom_rate_hz,
                "odom_latency_s": self.world.odom_latency_s,
            },
            "netem": netem,
        }

    def to_toml(self) -> str:
        return tomli_w.dumps(self.to_dict())


def _plain(obj: Any) -> Any:
    if isinstance(obj, Mapping):
        return {k: _plain(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_plain(v) for v in obj]
    return obj


# --------------------------------------------------------------------------- reading


class _Missing:
    pass


MISSING: Any = _Missing()


class _Table:
    """A view of one TOML table that records every key it reads and every issue it finds."""

    def __init__(self, data: Mapping[str, Any], path: str, issues: list[Issue]) -> None:
        self.data = data
        self.path = path
        self.issues = issues
        self.seen: set[str] = set()

    def key(self, name: str) -> str:
        return f"{self.path}.{name}" if self.path else name

    def error(self, name: str, message: str) -> None:
        self.issues.append(Issue(self.key(name), message))

    def raw(self, name: str) -> Any:
        self.seen.add(name)
        return self.data.get(name, MISSING)

    def number(
        self,
        name: str,
        default: float | _Missing = MISSING,
        *,
        lo: float | None = None,
        hi: float | None = None,
        lo_open: bool = False,
    ) -> float:
        value = self.raw(name)
        if value is MISSING:
            if default is MISSING:
                self.error(name, "is required")
                return math.nan
            return cast(float, default)
        if isinstance(value, bool) or not isinstance(value, int | float):
            self.error(name, f"must be a number, got {_typename(value)}")
            return math.nan
        v = float(value)
        if not math.isfinite(v):
            self.error(name, f"must be finite, got {v}")
            return math.nan
        if lo is not None and (v <= lo if lo_open else v < lo):
            self.error(name, f"must be {'>' if lo_open else '>='} {lo:g}, got {v:g}")
        if hi is not None and v > hi:
            self.error(name, f"must be <= {hi:g}, got {v:g}")
        return v

    def integer(
        self, name: str, default: int | _Missing = MISSING, *, lo: int | None = None
    ) -> int:
        value = self.raw(name)
        if value is MISSING:
            if default is MISSING:
                self.error(name, "is required")
                return 0
            return cast(int, default)
        if isinstance(value, bool) or not isinstance(value, int):
            self.error(name, f"must be an integer, got {_typename(value)}")
            return 0
        if lo is not None and value < lo:
            self.error(name, f"must be >= {lo}, got {value}")
        return value

    def boolean(self, name: str, default: bool | _Missing = MISSING) -> bool:
        value = self.raw(name)
        if value is MISSING:
            if default is MISSING:
                self.error(name, "is required")
                return False
            return cast(bool, default)
        if not isinstance(value, bool):
            self.error(name, f"must be true or false, got {_typename(value)}")
            return False
        return value

    def string(self, name: str, default: str | _Missing = MISSING) -> str:
        value = self.raw(name)
        if value is MISSING:
            if default is MISSING:
                self.error(name, "is required")
                return ""
            return cast(str, default)
        if not isinstance(value, str):
            self.error(name, f"must be a string, got {_typename(value)}")
            return ""
        return value

    def choice(self, name: str, options: Sequence[str], default: str | _Missing = MISSING) -> str:
        value = self.string(name, default)
        if value and value not in options:
            self.error(name, f"must be one of {', '.join(options)}; got {value!r}")
        return value

    def table(self, name: str, *, required: bool = False) -> _Table:
        value = self.raw(name)
        if value is MISSING:
            if required:
                self.error(name, "is required")
            value = {}
        elif not isinstance(value, Mapping):
            self.error(name, f"must be a table, got {_typename(value)}")
            value = {}
        return _Table(value, self.key(name), self.issues)

    def finish(self) -> None:
        """Report every key that was present but never read (unknown keys are errors)."""
        for name in self.data:
            if name not in self.seen:
                self.error(name, "unknown key")


def _typename(value: Any) -> str:
    if isinstance(value, bool):
        return "a boolean"
    if isinstance(value, int):
        return "an integer"
    if isinstance(value, float):
        return "a float"
    if isinstance(value, str):
        return "a string"
    if isinstance(value, Mapping):
        return "a table"
    if isinstance(value, list):
        return "an array"
    return type(value).__name__


def _points(
    value: Any, path: str, issues: list[Issue], what: str = "point"
) -> list[tuple[float, float]] | None:
    """An array of [x, y] pairs of finite numbers."""
    if not isinstance(value, list):
        issues.append(Issue(path, f"must be an array of [x, y] {what}s, got {_typename(value)}"))
        return None
    out: list[tuple[float, float]] = []
    ok = True
    for k, p in enumerate(value):
        if (
            not isinstance(p, list)
            or len(p) != 2
            or not all(isinstance(c, int | float) and not isinstance(c, bool) for c in p)
        ):
            issues.append(Issue(f"{path}[{k}]", f"must be a [x, y] pair of numbers, got {p!r}"))
            ok = False
            continue
        if not all(math.isfinite(float(c)) for c in p):
            issues.append(Issue(f"{path}[{k}]", f"must be finite, got {p!r}"))
            ok = False
            continue
        out.append((float(p[0]), float(p[1])))
    return out if ok else None


# --------------------------------------------------------------------------- sections


def _read_run(t: _Table) -> RunConfig:
    name = t.string("name", "scenario")
    if name and not re.fullmatch(r"[A-Za-z0-9_.-]+", name):
        t.error("name", f"must use only letters, digits, '_', '-' and '.', got {name!r}")
    duration = t.number("duration_s", lo=0.0, lo_open=True, hi=1e6)
    seed = t.integer("seed", 0, lo=0)
    radius = t.number("stop_radius_m", 100.0, lo=0.0, lo_open=True)
    t.finish()
    return RunConfig(name, duration, seed, radius)


def _read_robot(t: _Table) -> RobotConfig:
    damping = t.number("damping", 0.5, lo=0.0, hi=1e3)
    t.finish()
    return RobotConfig(damping)


def _read_formation(t: _Table) -> FormationConfig:
    gain = t.number("gain", 1.0, lo=0.0, lo_open=True)
    raw_points = t.raw("points")
    points: list[tuple[float, float]] = []
    if raw_points is MISSING:
        t.error("points", "is required (the target shape, an array of [x, y] in metres)")
    else:
        got = _points(raw_points, t.key("points"), t.issues)
        if got is not None:
            points = got
            if len(points) < 2:
                t.error("points", f"needs at least 2 robots, got {len(points)}")
    n = len(points)
    spec = t.raw("edges")
    if spec is MISSING:
        spec = "complete"
    edges: list[Edge] = []
    if isinstance(spec, str):
        if spec != "complete":
            t.error("edges", f'must be "complete" or an array of [i, j] or [i, j, d]; got {spec!r}')
        else:
            edges = [
                Edge(i, j, _dist(points[i], points[j])) for i in range(n) for j in range(i + 1, n)
            ]
    elif isinstance(spec, list):
        seen: set[tuple[int, int]] = set()
        for k, e in enumerate(spec):
            key = t.key(f"edges[{k}]")
            if (
                not isinstance(e, list)
                or len(e) not in (2, 3)
                or not all(isinstance(v, int) and not isinstance(v, bool) for v in e[:2])
            ):
                t.issues.append(
                    Issue(key, f"must be [i, j] or [i, j, d] with integer robot ids, got {e!r}")
                )
                continue
            i, j = int(e[0]), int(e[1])
            if not (0 <= i < n and 0 <= j < n):
                t.issues.append(
                    Issue(
                        key,
                        f"names robot {i if not 0 <= i < n else j}, but there are {n} robots (ids 0..{n - 1})",
                    )
                )
                continue
            if i == j:
                t.issues.append(Issue(key, f"is a self-loop on robot {i}"))
                continue
            pair = (min(i, j), max(i, j))
            if pair in seen:
                t.issues.append(Issue(key, f"duplicates the edge {pair[0]}-{pair[1]}"))
                continue
            seen.add(pair)
            if len(e) == 3:
                d = e[2]
                if (
                    isinstance(d, bool)
                    or not isinstance(d, int | float)
                    or not math.isfinite(float(d))
                    or float(d) <= 0
                ):
                    t.issues.append(
                        Issue(key, f"desired distance must be a finite number > 0, got {d!r}")
                    )
                    continue
                dist = float(d)
            else:
                dist = _dist(points[i], points[j])
                if dist <= 0:
                    t.issues.append(Issue(key, f"robots {i} and {j} have the same target point"))
                    continue
            edges.append(Edge(pair[0], pair[1], dist))
        if not spec:
            t.error("edges", "must not be empty")
    else:
        t.error("edges", f'must be "complete" or an array of edges, got {_typename(spec)}')
    if n >= 2 and edges and not _connected(n, edges):
        t.error("edges", "the formation graph is disconnected: every robot must be reachable")
    t.finish()
    return FormationConfig(gain, tuple(points), tuple(sorted(edges, key=lambda e: (e.i, e.j))))


def _dist(p: tuple[float, float], q: tuple[float, float]) -> float:
    return math.hypot(p[0] - q[0], p[1] - q[1])


def _connected(n: int, edges: Sequence[Edge]) -> bool:
    adj: dict[int, set[int]] = {k: set() for k in range(n)}
    for e in edges:
        adj[e.i].add(e.j)
        adj[e.j].add(e.i)
    seen = {0}
    stack = [0]
    while stack:
        for m in adj[stack.pop()]:
            if m not in seen:
                seen.add(m)
                stack.append(m)
    return len(seen) == n


def _read_start(t: _Table, n: int, seed: int) -> StartConfig:
    rnd = t.raw("random")
    pos = t.raw("positions")
    vel = t.raw("velocities")
    positions: list[tuple[float, float]] | None = None
    box = None
    min_sep = None
    if (rnd is MISSING) == (pos is MISSING):
        t.error(
            "random" if rnd is not MISSING else "positions",
            "give exactly one of start.random or start.positions",
        )
    elif pos is not MISSING:
        positions = _points(pos, t.key("positions"), t.issues, "position")
        if positions is not None and n and len(positions) != n:
            t.error("positions", f"has {len(positions)} entries, but there are {n} robots")
            positions = None
    else:
        r = t.table("random")
        raw_box = r.raw("box")
        corners = None
        if raw_box is MISSING:
            r.error("box", "is required ([[xmin, ymin], [xmax, ymax]] in metres)")
        else:
            corners = _points(raw_box, r.key("box"), t.issues, "corner")
            if corners is not None and len(corners) != 2:
                r.error("box", "must be [[xmin, ymin], [xmax, ymax]]")
                corners = None
            if corners is not None and not (
                corners[0][0] < corners[1][0] and corners[0][1] < corners[1][1]
            ):
                r.error("box", "needs xmin < xmax and ymin < ymax")
                corners = None
        min_sep = r.number("min_separation", 0.0, lo=0.0)
        r.finish()
        if corners is not None and n and math.isfinite(min_sep):
            box = (corners[0], corners[1])
            positions = _random_starts(n, box, min_sep, seed)
            if positions is None:
                r.error("min_separation", f"cannot place {n} robots {min_sep:g} m apart in the box")
    velocities: list[tuple[float, float]] = [(0.0, 0.0)] * n
    if vel is not MISSING:
        got = _points(vel, t.key("velocities"), t.issues, "velocity")
        if got is not None:
            if len(got) != n:
                t.error("velocities", f"has {len(got)} entries, but there are {n} robots")
            else:
                velocities = got
    t.finish()
    return StartConfig(tuple(positions or ()), tuple(velocities), box, min_sep)


def _random_starts(
    n: int, box: tuple[tuple[float, float], tuple[float, float]], min_sep: float, seed: int
) -> list[tuple[float, float]] | None:
    """Uniform starts in the box with pairwise distance >= min_sep (rejection sampling)."""
    rng = np.random.default_rng(np.random.SeedSequence([seed, STREAM_START]))
    lo = np.array(box[0])
    hi = np.array(box[1])
    for _attempt in range(200):
        pts: list[np.ndarray] = []
        tries = 0
        while len(pts) < n and tries < 20 * n + 100:
            tries += 1
            p = lo + (hi - lo) * rng.random(2)
            if all(float(np.hypot(*(p - q))) >= min_sep for q in pts):
                pts.append(p)
        if len(pts) == n:
            return [(float(p[0]), float(p[1])) for p in pts]
    return None


def _read_control(t: _Table) -> ControlConfig:
    rate = t.number("rate_hz", 50.0, lo=0.0, lo_open=True, hi=10_000.0)
    passivity = t.choice("passivity", PASSIVITY_MODES, "qp2")
    alpha = t.number("alpha", 2.0, lo=0.0, lo_open=True)
    kappa = t.number("kappa", 1.0, lo=0.0, lo_open=True)
    h0 = t.number("h0", 0.02, lo=0.0)
    hold = t.choice("hold", ("applied", "split"), "applied")
    solver = t.choice("solver", ("piqp", "closed_form"), "piqp")
    speed = t.number("speed_limit", 0.2, lo=0.0, lo_open=True)
    phase = t.choice("phase", ("spread", "aligned"), "spread")
    timeout = t.number("neighbour_timeout_s", 1.0, lo=0.0, lo_open=True)
    predict = t.boolean("predict_state", False)
    actuation = t.number("actuation_delay_s", 0.0, lo=0.0, hi=1.0)
    t.finish()
    return ControlConfig(
        rate,
        cast(Passivity, passivity),
        alpha,
        kappa,
        h0,
        cast(Hold, hold),
        cast(SolverName, solver),
        speed,
        cast(Phase, phase),
        timeout,
        predict,
        actuation,
    )


def _read_world(t: _Table) -> WorldConfig:
    rate = t.number("rate_hz", 1000.0, lo=0.0, lo_open=True, hi=100_000.0)
    record = t.number("record_hz", 100.0, lo=0.0, lo_open=True, hi=100_000.0)
    timeout = t.number("command_timeout_s", 0.25, lo=0.0, lo_open=True)
    odom_rate = t.number("odom_rate_hz", 0.0, lo=0.0, hi=100_000.0)
    odom_latency = t.number("odom_latency_s", 0.0, lo=0.0, hi=1.0)
    if math.isfinite(rate) and math.isfinite(record) and record > rate:
        t.error("record_hz", f"must be <= world.rate_hz ({rate:g}), got {record:g}")
    if math.isfinite(rate) and math.isfinite(odom_rate) and odom_rate > rate:
        t.error("odom_rate_hz", f"must be <= world.rate_hz ({rate:g}), got {odom_rate:g}")
    t.finish()
    return WorldConfig(rate, record, timeout, odom_rate, odom_latency)


def _read_delay(value: Any, path: str, issues: list[Issue]) -> DelaySpec | None:
    if isinstance(value, int | float) and not isinstance(value, bool):
        v = float(value)
        if not math.isfinite(v) or v < 0:
            issues.append(Issue(path, f"must be a finite number >= 0 [ms], got {value!r}"))
            return None
        return DelaySpec("fixed", (v,))
    if not isinstance(value, Mapping) or len(value) != 1:
        issues.append(
            Issue(
                path,
                "must be a number [ms] or one of {uniform = [lo, hi]}, {normal = [mean, std]}, {choice = [...]}",
            )
        )
        return None
    ((kind, arg),) = value.items()
    if kind not in ("uniform", "normal", "choice"):
        issues.append(Issue(f"{path}.{kind}", "unknown key (expected uniform, normal or choice)"))
        return None
    if not isinstance(arg, list) or not all(
        isinstance(v, int | float) and not isinstance(v, bool) for v in arg
    ):
        issues.append(Issue(f"{path}.{kind}", f"must be an array of numbers, got {arg!r}"))
        return None
    vals = tuple(float(v) for v in arg)
    if not all(math.isfinite(v) and v >= 0 for v in vals):
        issues.append(Issue(f"{path}.{kind}", f"values must be finite and >= 0 [ms], got {arg!r}"))
        return None
    if kind in ("uniform", "normal") and len(vals) != 2:
        issues.append(Issue(f"{path}.{kind}", f"must have exactly 2 values, got {len(vals)}"))
        return None
    if kind == "uniform" and vals[0] > vals[1]:
        issues.append(Issue(f"{path}.{kind}", f"needs lo <= hi, got {arg!r}"))
        return None
    if kind == "choice" and not vals:
        issues.append(Issue(f"{path}.{kind}", "must not be empty"))
        return None
    return DelaySpec(cast(Any, kind), vals)


def _read_jitter(t: _Table) -> JitterSpec:
    dist = t.choice("dist", JITTER_DISTS, "none")
    scale = t.number("scale_ms", 0.0, lo=0.0)
    shape = t.number("shape", 2.0, lo=0.0, lo_open=True)
    if dist not in ("none", "") and "scale_ms" not in t.data:
        t.error("scale_ms", f"is required for dist = {dist!r}")
    t.finish()
    return JitterSpec(cast(Any, dist), scale, shape)


def _read_link_fields(t: _Table, base: LinkSpec | None) -> LinkSpec:
    raw_delay = t.raw("delay_ms")
    delay: DelaySpec | None
    if raw_delay is MISSING:
        delay = base.delay if base else DelaySpec("fixed", (0.0,))
    else:
        delay = _read_delay(raw_delay, t.key("delay_ms"), t.issues)
    if "jitter" in t.data or base is None:
        jitter = _read_jitter(t.table("jitter"))
    else:
        t.seen.add("jitter")
        jitter = base.jitter
    loss = t.number("loss", base.loss if base else 0.0, lo=0.0, hi=1.0)
    order = t.choice("order", ("fifo", "any"), base.order if base else "fifo")
    return LinkSpec(delay or DelaySpec("fixed", (0.0,)), jitter, loss, cast(Order, order))


def _read_netem(t: _Table, formation: FormationConfig) -> NetemConfig:
    d = t.table("default")
    default = _read_link_fields(d, None)
    d.finish()
    graph_links = set(formation.directed_links())
    links: dict[tuple[int, int], LinkSpec] = dict.fromkeys(sorted(graph_links), default)
    overrides: list[tuple[int, int, Mapping[str, Any]]] = []
    raw_links = t.raw("link")
    if raw_links is not MISSING:
        if not isinstance(raw_links, list):
            t.error(
                "link", f"must be an array of tables ([[netem.link]]), got {_typename(raw_links)}"
            )
            raw_links = []
        seen: set[tuple[int, int]] = set()
        for k, entry in enumerate(raw_links):
            path = t.key(f"link[{k}]")
            if not isinstance(entry, Mapping):
                t.issues.append(Issue(path, f"must be a table, got {_typename(entry)}"))
                continue
            lt = _Table(entry, path, t.issues)
            src = lt.integer("from", lo=0)
            dst = lt.integer("to", lo=0)
            spec = _read_link_fields(lt, default)
            lt.finish()
            n = formation.robots
            if "from" in entry and "to" in entry and isinstance(src, int) and isinstance(dst, int):
                if src >= n or dst >= n:
                    t.issues.append(
                        Issue(path, f"names robot {max(src, dst)}, but there are {n} robots")
                    )
                    continue
                if (src, dst) not in graph_links:
                    t.issues.append(
                        Issue(
                            path,
                            f"robots {src} and {dst} are not neighbours in the formation graph",
                        )
                    )
                    continue
                if (src, dst) in seen:
                    t.issues.append(Issue(path, f"duplicates the override of link {src} -> {dst}"))
                    continue
                seen.add((src, dst))
                links[(src, dst)] = spec
                overrides.append(
                    (src, dst, {k2: v for k2, v in entry.items() if k2 not in ("from", "to")})
                )
    t.finish()
    return NetemConfig(default, tuple(overrides), links)


# --------------------------------------------------------------------------- entry points


def parse_scenario(data: Mapping[str, Any], source: str = "<scenario>") -> Scenario:
    """Validate a TOML-shaped dict and resolve it into a :class:`Scenario`.

    Raises
    ------
    ScenarioError
        With every problem found, each with its dotted key path.
    """
    issues: list[Issue] = []
    top = _Table(data, "", issues)
    schema = top.raw("schema")
    if schema is not MISSING and schema != SCHEMA_VERSION:
        top.error("schema", f"this delayfleet reads schema {SCHEMA_VERSION}, got {schema!r}")
    run = _read_run(top.table("run", required=True))
    robot = _read_robot(top.table("robot"))
    formation = _read_formation(top.table("formation", required=True))
    start = _read_start(
        top.table("start", required=True), formation.robots, run.seed if run.seed >= 0 else 0
    )
    control = _read_control(top.table("control"))
    world = _read_world(top.table("world"))
    netem = _read_netem(top.table("netem"), formation)
    top.finish()
    if issues:
        raise ScenarioError(issues, source)
    return Scenario(run, robot, formation, start, control, world, netem, source)


def apply_overrides(data: dict[str, Any], overrides: Sequence[str]) -> dict[str, Any]:
    """Apply ``dotted.key=value`` overrides to a raw scenario dict (a deep copy is returned).

    The value is read as a TOML value (``3``, ``2.5``, ``true``, ``[0, 1]``,
    ``{ uniform = [0, 100] }``, ``"text"``); anything that is not valid TOML is taken as a
    bare string (``control.passivity=dtcbf``). Types are then checked by the schema.
    """
    out: dict[str, Any] = _deepcopy(data)
    issues: list[Issue] = []
    for text in overrides:
        key, sep, value = text.partition("=")
        key = key.strip()
        if (
            not sep
            or not key
            or not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*(\.[A-Za-z_][A-Za-z0-9_]*)*", key)
        ):
            issues.append(Issue(key or text, f"--set needs dotted.key=value, got {text!r}"))
            continue
        parsed: Any
        try:
            parsed = tomllib.loads(f"v = {value.strip()}")["v"]
        except tomllib.TOMLDecodeError:
            parsed = value.strip()
        parts = key.split(".")
        node: Any = out
        for k, part in enumerate(parts[:-1]):
            nxt = node.get(part) if isinstance(node, dict) else None
            if nxt is None:
                nxt = {}
                node[part] = nxt
            if not isinstance(nxt, dict):
                issues.append(
                    Issue(".".join(parts[: k + 1]), "is not a table; cannot set a key inside it")
                )
                break
            node = nxt
        else:
            node[parts[-1]] = parsed
    if issues:
        raise ScenarioError(issues, "--set")
    return out


def _deepcopy(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {k: _deepcopy(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_deepcopy(v) for v in obj]
    return obj


def read_toml(text: str, source: str) -> dict[str, Any]:
    """Parse TOML text; a syntax error becomes a ScenarioError with the line number."""
    try:
        data: dict[str, Any] = tomllib.loads(text)
        return data
    except tomllib.TOMLDecodeError as exc:
        msg = str(exc)
        m = re.search(r"\(at line (\d+), column (\d+)\)", msg)
        line = int(m.group(1)) if m else None
        reason = re.sub(r"\s*\(at line \d+, column \d+\)", "", msg)
        if m:
            reason = f"{reason} (column {m.group(2)})"
        raise ScenarioError([Issue("", f"TOML syntax error: {reason}", line)], source) from None


def load_scenario(path: str | Path | None = None, overrides: Sequence[str] = ()) -> Scenario:
    """Read, override, validate and resolve a scenario file.

    Parameters
    ----------
    path:
        A TOML file, the name of a bundled scenario (``hexagon``, ``paper``), or None for
        the bundled default (``hexagon``).
    overrides:
        ``dotted.key=value`` strings, applied before validation.
    """
    text, source = _scenario_text(path)
    data = read_toml(text, source)
    data = apply_overrides(data, overrides)
    return parse_scenario(data, source)


def _scenario_text(path: str | Path | None) -> tuple[str, str]:
    if path is None:
        path = "hexagon"
    p = Path(path)
    if p.is_file():
        try:
            return p.read_text(encoding="utf-8"), str(p)
        except (OSError, UnicodeDecodeError) as exc:
            raise ScenarioError([Issue("", f"cannot read file: {exc}")], str(p)) from None
    name = str(path)
    if name in bundled_scenarios():
        return bundled_scenario(name), f"<bundled {name}>"
    raise ScenarioError(
        [Issue("", f"no such file, and not a bundled scenario ({', '.join(bundled_scenarios())})")],
        str(path),
    )


def bundled_scenarios() -> list[str]:
    """Names of the scenarios shipped with delayfleet."""
    files = resources.files("delayfleet.scenarios")
    return sorted(f.name[:-5] for f in files.iterdir() if f.name.endswith(".toml"))


def bundled_scenario(name: str) -> str:
    """The TOML text of a bundled scenario."""
    return (
        resources.files("delayfleet.scenarios").joinpath(f"{name}.toml").read_text(encoding="utf-8")
    )
