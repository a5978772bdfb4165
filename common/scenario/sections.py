"""The section readers: one per TOML table, and the entry points that chain them.

Scalar keys are read from their declarations (:meth:`Table.fields`); what is left here is
what a declaration cannot say: points and edges, the start draw, delay distributions,
link overrides, and the checks across keys. When the number of robots is unknown
(``formation.points`` missing or malformed), every check that needs it is skipped, so one
bad key gives one issue, not a cascade.
"""

from __future__ import annotations

import math
import re
from collections.abc import Collection, Mapping, Sequence
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from delayfleet.errors import Issue, ScenarioError
from delayfleet.scenario.model import (
    COORD_MAX_M,
    DELAY_MAX_MS,
    DISTANCE_MAX_M,
    MAX_ROBOTS,
    MISSING,
    SCHEMA_VERSION,
    SECTIONS,
    SPEED_MAX_M_S,
    STREAM_HEADING,
    STREAM_START,
    ControlConfig,
    DelaySpec,
    Edge,
    FormationConfig,
    JitterSpec,
    LinkSpec,
    NetemConfig,
    NetemEvent,
    RandomStart,
    RobotConfig,
    RunConfig,
    Scenario,
    StartConfig,
    WorldConfig,
    fmt,
    is_finite_number,
    key_of,
    scalar_values,
    seed_entropy,
)
from delayfleet.scenario.reader import (
    Table,
    apply_overrides,
    key_lines,
    line_of,
    override_keys,
    override_source,
    read_toml,
    shown,
    typename,
    unknown_key_message,
)

__all__ = [
    "bundled_scenario",
    "bundled_scenarios",
    "load_scenario",
    "parse_scenario",
]

Point = tuple[float, float]


def _points(
    value: Any, path: str, issues: list[Issue], what: str, limit: float = COORD_MAX_M
) -> list[Point] | None:
    """An array of [x, y] pairs of finite numbers within +-limit; None (and issues) if not.

    ``what`` names the array in the messages ("[x, y] points", "[vx, vy] velocities").
    """
    if not isinstance(value, list):
        issues.append(Issue(path, f"must be an array of {what}, got {typename(value)}"))
        return None
    out: list[Point] = []
    ok = True
    for k, p in enumerate(value):
        if not isinstance(p, list) or len(p) != 2 or not all(is_finite_number(c) for c in p):
            issues.append(
                Issue(f"{path}[{k}]", f"must be a pair of finite numbers, got {shown(p)}")
            )
            ok = False
            continue
        if not all(abs(float(c)) <= limit for c in p):
            issues.append(
                Issue(f"{path}[{k}]", f"must have |coordinates| <= {fmt(limit)}, got {shown(p)}")
            )
            ok = False
            continue
        out.append((float(p[0]), float(p[1])))
    return out if ok else None


def _read_run(t: Table) -> RunConfig:
    v = t.fields(RunConfig)
    t.finish()
    return RunConfig(**_or_defaults(RunConfig, v, duration_s=math.nan))


def _or_defaults(cls: type, values: dict[str, Any], **placeholder: Any) -> dict[str, Any]:
    """Replace the None of a rejected value with a placeholder, so a (discarded) object
    can still be built and the remaining sections checked."""
    out = {}
    for name, value in values.items():
        if value is None:
            value = placeholder.get(name, key_of(cls, name).default)
        out[name] = value
    return out


def _read_robot(t: Table) -> RobotConfig:
    v = t.fields(RobotConfig)
    t.finish()
    return RobotConfig(**_or_defaults(RobotConfig, v))


def _read_formation(t: Table) -> tuple[FormationConfig, int | None]:
    """The formation and the number of robots (None when the points are unusable)."""
    v = t.fields(FormationConfig)
    raw_points = t.raw("points")
    points: list[Point] | None = None
    if raw_points is MISSING:
        t.error("points", "is required (the target shape: an array of [x, y] points in metres)")
    else:
        points = _points(raw_points, t.key("points"), t.issues, "[x, y] points")
        if points is not None and not 2 <= len(points) <= MAX_ROBOTS:
            t.error(
                "points",
                f"needs between 2 and {MAX_ROBOTS} robots (one point each), got {len(points)}",
            )
            points = None
    n = len(points) if points is not None else None
    spec = t.raw("edges")
    if spec is MISSING:
        spec = "complete"
    edges: list[Edge] = []
    if isinstance(spec, str):
        if spec != "complete":
            t.error(
                "edges", f'must be "complete" or an array of [i, j] or [i, j, d]; got {shown(spec)}'
            )
        elif points is not None:
            edges = [
                Edge(i, j, _dist(points[i], points[j]))
                for i in range(len(points))
                for j in range(i + 1, len(points))
            ]
            same = [f"{e.i} and {e.j}" for e in edges if not e.d > 0]
            if same:  # their edge's desired distance would be 0 (the law's d_ij > 0)
                shown_pairs = ", ".join(same[:4]) + (", ..." if len(same) > 4 else "")
                t.error(
                    "points",
                    f"robots {shown_pairs} have the same target point: on the complete "
                    'graph (edges = "complete") each pair is an edge, whose desired '
                    "distance must be > 0",
                )
    elif isinstance(spec, list):
        edges = _read_edges(t, spec, points)
        if not spec:
            t.error("edges", "must not be empty")
    else:
        t.error("edges", f'must be "complete" or an array of edges, got {typename(spec)}')
    if n is not None and edges and not _connected(n, edges):
        t.error("edges", "the formation graph is disconnected: every robot must be reachable")
    t.finish()
    formation = FormationConfig(
        **_or_defaults(FormationConfig, v),
        points=tuple(points or ()),
        edges=tuple(sorted(edges, key=lambda e: (e.i, e.j))),
    )
    return formation, n


def _read_edges(t: Table, spec: list[Any], points: list[Point] | None) -> list[Edge]:
    """The edges. One whose robots are valid but whose rest is not (its distance, its
    length) is reported and kept with a NaN distance, in a formation that is then never
    used (the scenario fails): the checks of the graph (connected, links between
    neighbours) still see its robots linked, and report no error of their own for it."""
    n = len(points) if points is not None else None
    edges: list[Edge] = []
    seen: set[tuple[int, int]] = set()
    for k, e in enumerate(spec):
        key = t.key(f"edges[{k}]")
        form = f"must be [i, j] or [i, j, d] with integer robot ids, got {shown(e)}"
        if not (
            isinstance(e, list)
            and len(e) >= 2
            and all(isinstance(v, int) and not isinstance(v, bool) for v in e[:2])
        ):
            t.issues.append(Issue(key, form))
            continue
        i, j = int(e[0]), int(e[1])
        if min(i, j) < 0:
            t.issues.append(Issue(key, f"robot ids must be >= 0, got {shown(e)}"))
            continue
        if n is not None and not (i < n and j < n):
            t.issues.append(
                Issue(
                    key,
                    f"names robot {i if i >= n else j}, but there are {n} robots (ids 0..{n - 1})",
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
        dist = _edge_distance(t, key, e, points)
        if dist is not None or points is not None:
            edges.append(Edge(pair[0], pair[1], math.nan if dist is None else dist))
    return edges


def _edge_distance(t: Table, key: str, e: list[Any], points: list[Point] | None) -> float | None:
    """An edge's desired distance d_ij [m]: its third entry, else its target points'
    distance; None after reporting why there is none (none either without points)."""
    if len(e) > 3:
        t.issues.append(
            Issue(key, f"must be [i, j] or [i, j, d] with integer robot ids, got {shown(e)}")
        )
        return None
    i, j = int(e[0]), int(e[1])
    if len(e) == 3:
        d = e[2]
        if not is_finite_number(d) or not 0 < float(d) <= DISTANCE_MAX_M:
            t.issues.append(
                Issue(
                    key,
                    f"desired distance must be a finite number > 0 and <= "
                    f"{fmt(DISTANCE_MAX_M)} m, got {shown(d)}",
                )
            )
            return None
        return float(d)
    if points is None:
        return None  # no points to measure d_ij from (already reported)
    dist = _dist(points[i], points[j])
    if dist <= 0:
        t.issues.append(Issue(key, f"robots {i} and {j} have the same target point"))
        return None
    return dist


def _entries(k: int) -> str:
    return f"{k} entry" if k == 1 else f"{k} entries"


def _dist(p: Point, q: Point) -> float:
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


def _read_start(t: Table, n: int | None, seed: int, robot: RobotConfig) -> StartConfig:
    rnd = t.raw("random")
    pos = t.raw("positions")
    vel = t.raw("velocities")
    headings = _read_headings(t, n, seed, robot)
    positions: list[Point] | None = None
    box = None
    min_sep = None
    if (rnd is MISSING) == (pos is MISSING):
        t.error(
            "random" if rnd is not MISSING else "positions",
            "give exactly one of start.random or start.positions",
        )
    elif pos is not MISSING:
        positions = _points(pos, t.key("positions"), t.issues, "[x, y] positions")
        if positions is not None and n is not None and len(positions) != n:
            t.error("positions", f"has {_entries(len(positions))}, but there are {n} robots")
            positions = None
    else:
        r = t.table("random")
        raw_box = r.raw("box")
        corners = None
        if raw_box is MISSING:
            r.error("box", "is required ([[xmin, ymin], [xmax, ymax]] in metres)")
        else:
            corners = _points(raw_box, r.key("box"), t.issues, "[x, y] corners")
            if corners is not None and len(corners) != 2:
                r.error("box", "must be [[xmin, ymin], [xmax, ymax]]")
                corners = None
            if corners is not None and not (
                corners[0][0] < corners[1][0] and corners[0][1] < corners[1][1]
            ):
                r.error("box", "needs xmin < xmax and ymin < ymax")
                corners = None
        min_sep = r.fields(RandomStart)["min_separation"]
        r.finish()
        if corners is not None and n is not None and min_sep is not None:
            box = (corners[0], corners[1])
            positions = _random_starts(n, box, min_sep, seed)
            if positions is None:
                r.error("min_separation", f"cannot place {n} robots {min_sep:g} m apart in the box")
    velocities: list[Point] = [(0.0, 0.0)] * (n or 0)
    if vel is not MISSING:
        got = _points(vel, t.key("velocities"), t.issues, "[vx, vy] velocities", SPEED_MAX_M_S)
        if got is not None and n is not None:
            if len(got) != n:
                t.error("velocities", f"has {_entries(len(got))}, but there are {n} robots")
            else:
                velocities = got
    t.finish()
    return StartConfig(
        positions=tuple(positions or ()),
        velocities=tuple(velocities),
        headings=headings,
        headings_drawn=bool(headings) and t.raw("headings") is MISSING,
        random_box=box,
        min_separation=min_sep,
    )


def _read_headings(t: Table, n: int | None, seed: int, robot: RobotConfig) -> tuple[float, ...]:
    """The unicycles' start headings [rad]: given, or uniform in [0, 2 pi) with the seed
    (its own stream, so the position draw is the same for either model); () otherwise."""
    raw = t.raw("headings")
    if not robot.unicycle:
        # (a bad robot.model is its own error: no follow-on one here)
        model_bad = any(i.path == "robot.model" for i in t.issues)
        if raw is not MISSING and not model_bad:
            t.error("headings", 'only for robot.model = "unicycle"')
        return ()
    if n is None:
        return ()
    if raw is MISSING:
        rng = np.random.default_rng(np.random.SeedSequence(seed_entropy(seed, STREAM_HEADING)))
        return tuple(float(v) for v in rng.uniform(0.0, 2.0 * math.pi, n))
    if not isinstance(raw, list) or not all(is_finite_number(v) for v in raw):
        t.error("headings", f"must be an array of finite numbers (rad), got {shown(raw)}")
        return ()
    if len(raw) != n:
        t.error("headings", f"has {_entries(len(raw))}, but there are {n} robots")
        return ()
    far = [(k, float(v)) for k, v in enumerate(raw) if not abs(float(v)) <= HEADING_MAX_RAD]
    for k, v in far:
        t.issues.append(
            Issue(
                f"{t.key('headings')}[{k}]",
                f"must have |theta| <= {fmt(HEADING_MAX_RAD)} rad, got {fmt(v)}" + _degrees_hint(v),
            )
        )
    if far:
        return ()
    return tuple(float(v) for v in raw)


HEADING_MAX_RAD = 100.0
"""Start headings beyond this [rad] (16 turns) are refused: surely not radians."""


def _degrees_hint(value: float) -> str:
    """' (headings are in radians: 180 degrees is 3.14159 rad)' for a value beyond a turn."""
    if abs(value) <= 2.0 * math.pi:
        return ""
    return f" (headings are in radians: {fmt(value)} degrees is {math.radians(value):.6g} rad)"


def _random_starts(
    n: int, box: tuple[Point, Point], min_sep: float, seed: int
) -> list[Point] | None:
    """Uniform starts in the box with pairwise distance >= min_sep (rejection sampling)."""
    rng = np.random.default_rng(np.random.SeedSequence(seed_entropy(seed, STREAM_START)))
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


def _read_control(t: Table) -> ControlConfig:
    v = t.fields(ControlConfig)
    t.finish()
    return ControlConfig(**_or_defaults(ControlConfig, v))


def _read_world(t: Table) -> WorldConfig:
    v = t.fields(WorldConfig)
    rate = v["rate_hz"]
    for name in ("record_hz", "odom_rate_hz"):
        if rate is not None and v[name] is not None and v[name] > rate:
            t.error(name, f"must be <= world.rate_hz ({rate:g}), got {v[name]:g}")
    arena = None
    raw = t.raw("arena")
    if raw is not MISSING:
        corners = _points(raw, t.key("arena"), t.issues, "[x, y] corners")
        if corners is not None and len(corners) != 2:
            t.error("arena", "must be [[xmin, ymin], [xmax, ymax]]")
        elif corners is not None and not (
            corners[0][0] < corners[1][0] and corners[0][1] < corners[1][1]
        ):
            t.error("arena", "needs xmin < xmax and ymin < ymax")
        elif corners is not None:
            arena = (corners[0], corners[1])
    t.finish()
    return WorldConfig(**_or_defaults(WorldConfig, v), arena=arena)


_DELAY_KINDS = ("uniform", "normal", "choice")


def _read_delay(value: Any, path: str, issues: list[Issue]) -> DelaySpec | None:
    top = f"[0, {fmt(DELAY_MAX_MS)}]"
    if isinstance(value, int | float) and not isinstance(value, bool):
        v = float(value)
        if not math.isfinite(v) or not 0 <= v <= DELAY_MAX_MS:
            issues.append(
                Issue(path, f"must be a finite number >= 0 [ms] in {top}, got {shown(value)}")
            )
            return None
        return DelaySpec("fixed", (v,))
    if not isinstance(value, Mapping) or len(value) != 1:
        issues.append(
            Issue(
                path,
                "must be a number [ms] or one of {uniform = [lo, hi]}, {normal = [mean, std]}, "
                f"{{choice = [...]}}, got {shown(value)}",
            )
        )
        return None
    ((kind, arg),) = value.items()
    if kind not in _DELAY_KINDS:
        issues.append(Issue(f"{path}.{kind}", unknown_key_message(kind, _DELAY_KINDS)))
        return None
    where = f"{path}.{kind}"
    if not isinstance(arg, list) or not all(
        isinstance(v, int | float) and not isinstance(v, bool) for v in arg
    ):
        issues.append(Issue(where, f"must be an array of numbers, got {shown(arg)}"))
        return None
    vals = tuple(float(v) for v in arg)
    if not all(math.isfinite(v) and 0 <= v <= DELAY_MAX_MS for v in vals):
        issues.append(Issue(where, f"values must be finite and in {top} [ms], got {shown(arg)}"))
        return None
    if kind in ("uniform", "normal") and len(vals) != 2:
        issues.append(Issue(where, f"must have exactly 2 values, got {len(vals)}"))
        return None
    if kind == "uniform" and vals[0] > vals[1]:
        issues.append(Issue(where, f"needs lo <= hi, got {shown(arg)}"))
        return None
    if kind == "choice" and not vals:
        issues.append(Issue(where, "must not be empty"))
        return None
    return DelaySpec(kind, vals)


def _read_jitter(t: Table, base: JitterSpec | None = None) -> JitterSpec:
    """A jitter table. One that names its ``dist`` is a law of its own (what it leaves out
    takes the defaults); one that does not adjusts ``base``'s, a [[netem.link]] override's
    netem.default jitter (``jitter = { scale_ms = 20.0 }`` widens the default's law on that
    link; it used to read as dist = "none" and turn the link's jitter off)."""
    if t.has("dist"):
        base = None
    v = t.fields(JitterSpec, scalar_values(base) if base is not None else None)
    inherited = base is not None and base.dist != "none"  # its scale_ms is a real one
    if v["dist"] not in ("none", None) and not t.has("scale_ms") and not inherited:
        t.error("scale_ms", f"is required for dist = {shown(v['dist'])}")
    t.finish()
    return JitterSpec(**_or_defaults(JitterSpec, v))


def _read_link_fields(t: Table, base: LinkSpec | None) -> LinkSpec:
    """The link keys of ``t``; what it leaves out comes from ``base`` (or the defaults)."""
    start = base or LinkSpec()
    raw_delay = t.raw("delay_ms")
    delay = start.delay
    if raw_delay is not MISSING:
        delay = _read_delay(raw_delay, t.key("delay_ms"), t.issues) or delay
    if t.has("jitter") or base is None:
        jitter = _read_jitter(t.table("jitter"), None if base is None else base.jitter)
    else:
        t.raw("jitter")
        jitter = base.jitter
    v = t.fields(LinkSpec, scalar_values(start))
    v = {k: (x if x is not None else getattr(start, k)) for k, x in v.items()}
    return LinkSpec(delay=delay, jitter=jitter, **v)


def _read_netem(t: Table, formation: FormationConfig, n: int | None) -> NetemConfig:
    v = t.fields(NetemConfig)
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
                "link", f"must be an array of tables ([[netem.link]]), got {typename(raw_links)}"
            )
            raw_links = []
        seen: set[tuple[int, int]] = set()
        for k, entry in enumerate(raw_links):
            path = t.key(f"link[{k}]")
            if not isinstance(entry, Mapping):
                t.issues.append(Issue(path, f"must be a table, got {typename(entry)}"))
                continue
            lt = Table(entry, path, t.issues)
            src = _robot_id(lt, "from")
            dst = _robot_id(lt, "to")
            spec = _read_link_fields(lt, default)
            lt.finish()
            if src is None or dst is None or n is None:
                continue
            if src >= n or dst >= n:
                t.issues.append(
                    Issue(
                        lt.key("to" if dst >= n else "from"),
                        f"names robot {dst if dst >= n else src}, but there are {n} "
                        f"robots (ids 0..{n - 1})",
                    )
                )
                continue
            if (src, dst) not in graph_links:
                t.issues.append(
                    Issue(path, f"robots {src} and {dst} are not neighbours in the formation graph")
                )
                continue
            if (src, dst) in seen:
                t.issues.append(Issue(path, f"duplicates the override of link {src} -> {dst}"))
                continue
            seen.add((src, dst))
            links[(src, dst)] = spec
            # the table as written: api.override re-reads it against a changed default
            overrides.append(
                (src, dst, {k2: v for k2, v in entry.items() if k2 not in ("from", "to")})
            )
    events = _read_events(t, graph_links, n)
    t.finish()
    return NetemConfig(
        **_or_defaults(NetemConfig, v),
        default=default,
        overrides=tuple(overrides),
        links=links,
        events=tuple(events),
    )


def _read_events(t: Table, graph_links: set[tuple[int, int]], n: int | None) -> list[NetemEvent]:
    """The ``[[netem.event]]`` tables (see :class:`NetemEvent`)."""
    raw = t.raw("event")
    if raw is MISSING:
        return []
    if not isinstance(raw, list):
        t.error("event", f"must be an array of tables ([[netem.event]]), got {typename(raw)}")
        return []
    out: list[NetemEvent] = []
    for k, entry in enumerate(raw):
        path = t.key(f"event[{k}]")
        if not isinstance(entry, Mapping):
            t.issues.append(Issue(path, f"must be a table, got {typename(entry)}"))
            continue
        et = Table(entry, path, t.issues)
        before = len(t.issues)
        v = et.fields(NetemEvent)
        robot = _event_robot(et, n)
        links = _event_links(et, graph_links, n)
        if et.has("robot") and et.has("links"):
            et.error("links", "give either links or robot, not both")
        et.finish()
        if len(t.issues) > before:
            continue
        ev = NetemEvent(**v, links=links, robot=robot)
        if not (ev.partition or ev.delay_ms or ev.jitter_ms or ev.loss):
            t.issues.append(
                Issue(path, "does nothing: give delay_ms, jitter_ms, loss or partition = true")
            )
            continue
        out.append(ev)
    return out


def _event_robot(t: Table, n: int | None) -> int | None:
    if not t.has("robot"):
        return None
    rid = _robot_id(t, "robot")
    if rid is not None and n is not None and rid >= n:
        t.error("robot", f"names robot {rid}, but there are {n} robots (ids 0..{n - 1})")
        return None
    return rid


def _event_links(
    t: Table, graph_links: set[tuple[int, int]], n: int | None
) -> tuple[tuple[int, int], ...] | None:
    raw = t.raw("links")
    if raw is MISSING or raw == "all":
        return None
    if not isinstance(raw, list) or not raw:
        t.error("links", f'must be "all" or a non-empty array of [from, to], got {shown(raw)}')
        return None
    out: list[tuple[int, int]] = []
    for k, pair in enumerate(raw):
        where = t.key(f"links[{k}]")
        if (
            not isinstance(pair, list)
            or len(pair) != 2
            or not all(isinstance(v, int) and not isinstance(v, bool) for v in pair)
        ):
            t.issues.append(Issue(where, f"must be [from, to] robot ids, got {shown(pair)}"))
            continue
        link = (int(pair[0]), int(pair[1]))
        if n is not None and link not in graph_links:
            t.issues.append(
                Issue(
                    where, f"{link[0]} -> {link[1]} is not a directed link of the formation graph"
                )
            )
            continue
        if link in out:
            t.issues.append(Issue(where, f"repeats the link {link[0]} -> {link[1]}"))
            continue
        out.append(link)
    return tuple(out)


def _robot_id(t: Table, name: str) -> int | None:
    value = t.raw(name)
    if value is MISSING:
        t.error(name, "is required")
        return None
    if isinstance(value, bool) or not isinstance(value, int):
        t.error(name, f"must be an integer robot id, got {typename(value)}")
        return None
    if not 0 <= value < MAX_ROBOTS:
        t.error(name, f"must be a robot id in [0, {MAX_ROBOTS - 1}], got {value}")
        return None
    return value


# --------------------------------------------------------------------------- entry points


def parse_scenario(data: Mapping[str, Any], source: str = "<scenario>") -> Scenario:
    """Validate a TOML-shaped dict and resolve it into a :class:`Scenario`.

    Raises
    ------
    ScenarioError
        With every problem found, each with its dotted key path.
    """
    issues: list[Issue] = []
    top = Table(data, "", issues)
    schema = top.raw("schema")
    if schema is not MISSING and schema != SCHEMA_VERSION:
        top.error("schema", f"this delayfleet reads schema {SCHEMA_VERSION}, got {shown(schema)}")
    run = _read_run(top.table("run", required=True))
    robot = _read_robot(top.table("robot"))
    formation, n = _read_formation(top.table("formation", required=True))
    start = _read_start(top.table("start", required=True), n, run.seed, robot)
    far = [
        i
        for i, (px, py) in enumerate(start.positions)
        if not math.hypot(px, py) <= run.stop_radius_m
    ]
    if far:  # the world would stop such a run at its first step, as diverged
        start_t = top.table("start")
        start_t.error(
            "positions" if start_t.raw("positions") is not MISSING else "random",
            f"robot {far[0]} starts beyond run.stop_radius_m = {run.stop_radius_m:g} m "
            "from the origin (the run would stop at once as diverged)",
        )
    control = _read_control(top.table("control"))
    if robot.unicycle and control.predict_state:
        top.table("control").error(
            "predict_state", 'is not available with robot.model = "unicycle" (yet)'
        )
    world = _read_world(top.table("world"))
    if world.odom_lead_s * 1e9 >= control.period_ns:
        top.table("world").error(
            "odom_lead_s",
            f"must be below the control period ({control.period_ns * 1e-9:g} s), "
            f"got {world.odom_lead_s:g}",
        )
    netem = _read_netem(top.table("netem"), formation, n)
    top.finish(also_valid=[*SECTIONS, "start", "netem"])
    if issues:
        raise ScenarioError(issues, source)
    return Scenario(
        run=run,
        robot=robot,
        formation=formation,
        start=start,
        control=control,
        world=world,
        netem=netem,
        source=source,
    )


def load_scenario(
    path: str | Path | None = None,
    overrides: Sequence[str] = (),
    *,
    labels: Mapping[str, str] | None = None,
) -> Scenario:
    """Read, override, validate and resolve a scenario file.

    Parameters
    ----------
    path:
        A TOML file, the name of a bundled scenario (``hexagon``, ``paper``), or None for
        the bundled default (``hexagon``).
    overrides:
        ``dotted.key=value`` strings, applied before validation. An issue with a key an
        override set names that override (``--set control.rate_hz=abc``); if every issue
        does, the error's source is ``--set`` rather than the file.
    labels:
        How to name an override in those messages, by its text, when it did not come
        from ``--set``: ``{"netem.scale=abc": "--grid netem.scale=1,abc"}`` (the error's
        source is then that label). Default for every override: ``--set <text>``.
    """
    named = {t: (labels or {}).get(t, f"--set {t}") for t in overrides}
    text, source = _scenario_text(path)
    data = read_toml(text, source)
    data = apply_overrides(data, overrides, named)
    try:
        return parse_scenario(data, source)
    except ScenarioError as exc:
        own = _own_issues(text, source) if overrides else None
        raise blame_overrides(
            _with_lines(exc, text, overrides), overrides, named, own=own
        ) from None


def _own_issues(text: str, source: str) -> set[tuple[str, str]]:
    """(path, message) of the issues the file has without any override."""
    try:
        parse_scenario(read_toml(text, source), source)
    except ScenarioError as exc:
        return {(i.path, i.message) for i in exc.issues}
    return set()


def _with_lines(exc: ScenarioError, text: str, overrides: Sequence[str]) -> ScenarioError:
    """Each issue with the line of the file its key is written on (none for a key that is
    missing, or that an override sets: its value is not the file's)."""
    lines = key_lines(text)
    set_keys = [k for k, _ in override_keys(overrides)]
    issues = []
    for issue in exc.issues:
        line = issue.line
        overridden = any(
            issue.path == k or issue.path.startswith((f"{k}.", f"{k}[")) for k in set_keys
        )
        # an unknown key with a dot in its (quoted) name is no dotted path: its path may
        # read as another key's ("control.passivity" = 1 at the top), so it gets no line
        quoted = re.match(r"unknown key '[^']*[.\[]", issue.message) is not None
        if line is None and issue.path and not overridden and not quoted:
            line = line_of(lines, issue.path)
        issues.append(Issue(issue.path, issue.message, line))
    return ScenarioError(issues, exc.source)


def blame_overrides(
    exc: ScenarioError,
    overrides: Sequence[str],
    named: Mapping[str, str],
    *,
    own: Collection[tuple[str, str]] | None = None,
) -> ScenarioError:
    """``exc`` with each issue of a key an override set tagged with that override's name
    (``named``, by its text: ``[--set run.duration_s=abc]``), and the source the overrides
    when they caused every issue (:func:`load_scenario`, :func:`delayfleet.api.override`).
    An issue of the file's that an override merged into is told so (:func:`_merged_hint`),
    unless it is one of ``own``, (path, message) of the file's issues without overrides."""
    keys = override_keys(overrides)
    if not keys:
        return exc
    issues = []
    blamed: list[str] = []
    for issue in exc.issues:
        # the last override of a key wins, so it is the one to name
        text = next(
            (
                t
                for k, t in reversed(keys)
                if issue.path == k
                or issue.path.startswith((f"{k}.", f"{k}["))
                # --set bogus.key=1 makes the section: its "unknown key" is the override's
                or (issue.message.startswith("unknown key") and k.startswith(f"{issue.path}."))
            ),
            None,
        )
        if text is None:
            mine = own is not None and (issue.path, issue.message) in own
            issues.append(issue if mine else _merged_hint(issue, keys, named))
            continue
        blamed.append(named[text])
        message = issue.message
        key, _, given = text.partition("=")
        if key.strip() == issue.path and re.match(
            r"must be a string, got (an integer|a float|a boolean)", message
        ):  # the value read as TOML: 2024 is a number, "2024" the name
            message += f" (as a string: --set '{key.strip()}=\"{given.strip()}\"')"
        issues.append(Issue(issue.path, f"{message} [{named[text]}]", issue.line))
    return ScenarioError(
        issues, override_source(blamed) if len(blamed) == len(issues) else exc.source
    )


def _parent(path: str) -> str:
    """The table a dotted key is in ("" at the top): netem.default for netem.default.loss."""
    return re.sub(r"(\.[^.\[]+|\[\d+\])$", "", path) if "." in path or "[" in path else ""


def _merged_hint(issue: Issue, keys: Sequence[tuple[str, str]], named: Mapping[str, str]) -> Issue:
    """An issue of the file's that an override merged into: one inside the issue's value,
    or beside it in its table (``--set start.positions=...`` beside the file's
    ``start.random``). A ``--set`` of a key merges into the file's table, so the two
    meet: the issue names the override and how to replace the table whole."""
    table = _parent(issue.path)
    inside = [
        t for k, t in keys if issue.path and k.startswith((f"{issue.path}.", f"{issue.path}["))
    ]
    beside = [t for k, t in keys if table and _parent(k) == table]
    found, where = (inside, issue.path) if inside else (beside, table)
    if not found:
        return issue
    which = ", ".join(dict.fromkeys(named[t] for t in found))  # every one: which it was
    hint = (  # is not known (dist = pareto wants scale_ms, shape = 2 came last)
        f" [{which} merged into the file's {where}: to replace it whole, --set '{where}={{ ... }}']"
    )
    return Issue(issue.path, issue.message + hint, issue.line)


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
    if p.is_dir():
        tomls = sorted(f.name for f in p.glob("*.toml"))
        inside = f" (scenario files in it: {', '.join(tomls)})" if tomls else ""
        raise ScenarioError([Issue("", f"a folder, not a scenario file{inside}")], str(path))
    if p.suffix == ".toml" and len(p.parts) == 1 and p.stem in bundled_scenarios():
        what = f"no such file here; the bundled scenario is named {p.stem!r} (without .toml)"
    elif p.suffix == ".toml" or len(p.parts) > 1:  # meant as a file
        what = "no such file"
    else:
        what = f"no such file, and not a bundled scenario ({', '.join(bundled_scenarios())})"
    raise ScenarioError([Issue("", what)], str(path))


def bundled_scenarios() -> list[str]:
    """Names of the scenarios shipped with delayfleet."""
    files = resources.files("delayfleet.scenarios")
    return sorted(f.name[:-5] for f in files.iterdir() if f.name.endswith(".toml"))


def bundled_scenario(name: str) -> str:
    """The TOML text of a bundled scenario."""
    return (
        resources.files("delayfleet.scenarios").joinpath(f"{name}.toml").read_text(encoding="utf-8")
    )
