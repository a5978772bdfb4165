"""The typed scenario model: frozen dataclasses whose fields are the key table.

Every scalar key of a scenario file is one dataclass field declared with :func:`key`: its
type is the annotation (``float``, ``int``, ``bool``, ``str`` or a ``Literal`` of the
allowed words), and its default, range, unit and documentation live in the field's
metadata. That one declaration is read by the reader (:mod:`.sections`), by the TOML
writer (:meth:`Scenario.to_dict`) and by the JSON Schema (:mod:`.json_schema`), so a
default or a bound is written exactly once. Keys with a structure of their own (points,
edges, delays, link overrides) are declared with :func:`structured`, which carries their
JSON Schema fragment and documentation; their reading is hand-written in
:mod:`.sections`.
"""

# key() and structured() are dataclass field specifiers (they return dataclasses.field)
# ruff: noqa: RUF009

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Literal, get_args, get_origin, get_type_hints

import numpy as np

from delayfleet.scenario.writer import dumps_toml

__all__ = [
    "COORD_MAX_M",
    "DELAY_MAX_MS",
    "JITTER_DISTS",
    "MAX_ROBOTS",
    "MISSING",
    "PASSIVITY_MODES",
    "SCHEMA_VERSION",
    "STREAM_HEADING",
    "STREAM_LINK_BASE",
    "STREAM_LINK_EVENTS",
    "STREAM_LINK_MESSAGES",
    "STREAM_START",
    "ControlConfig",
    "DelaySpec",
    "Edge",
    "FormationConfig",
    "JitterSpec",
    "Key",
    "LinkSpec",
    "NetemConfig",
    "NetemEvent",
    "RandomStart",
    "RobotConfig",
    "RunConfig",
    "Scenario",
    "StartConfig",
    "Structured",
    "WorldConfig",
    "choices",
    "key_fields",
    "key_of",
    "structured_of",
]

SCHEMA_VERSION = 1

Passivity = Literal["none", "qp1", "qp2", "dtcbf", "speed_clip"]
JitterDist = Literal["none", "uniform", "normal", "exponential", "pareto"]
DelayKind = Literal["fixed", "uniform", "normal", "choice"]
Hold = Literal["applied", "split"]
StartNeighbours = Literal["unheard", "start"]
SolverName = Literal["piqp", "closed_form"]
Order = Literal["fifo", "any"]
Phase = Literal["spread", "aligned"]
Delivery = Literal["tick", "message"]
RobotModel = Literal["double_integrator", "unicycle"]

# the word lists exist once, as the Literal types; these tuples are derived from them
PASSIVITY_MODES: tuple[str, ...] = get_args(Passivity)
JITTER_DISTS: tuple[str, ...] = get_args(JitterDist)

# Independent random streams derived from the run seed (numpy SeedSequence spawn keys).
STREAM_START = 1
STREAM_LINK_BASE = 2
STREAM_LINK_MESSAGES = 3
STREAM_LINK_EVENTS = 4  # the draws of scripted events (their loss and jitter)
STREAM_HEADING = 5  # the unicycles' random start headings
SEED_WIDE = 0x5EED  # the last entropy word of a seed >= 2^32 (see seed_entropy)


def seed_entropy(seed: int, stream: int, *rest: int) -> list[int]:
    """The SeedSequence entropy of one stream of a run seed: ``[seed, stream, *rest]``
    (``rest``: a link's src, dst). numpy splits an integer >= 2^32 into 32-bit words, low
    first, and a trailing zero word counts as none, so seed 7 + 3 * 2^32's stream 1 was
    seed 7's stream 3 of link 1 -> 0. A seed >= 2^32 is written as its two words and
    ends with SEED_WIDE (above every robot id): no two (seed, stream, link) share a list.
    Seeds below 2^32 keep their lists (and every draw they ever gave)."""
    if seed < 2**32:
        return [seed, stream, *rest]
    return [seed & 0xFFFFFFFF, seed >> 32, stream, *rest, SEED_WIDE]


# Bounds of the structured keys (the scalar keys carry theirs in their field).
MAX_ROBOTS = 1000
COORD_MAX_M = 1e4  # |x|, |y| of every point, start position and box corner [m]
SPEED_MAX_M_S = 1e3  # |vx|, |vy| of a start velocity [m/s]
DISTANCE_MAX_M = 1e5  # an explicit desired edge length [m]
DELAY_MAX_MS = 60_000.0  # every base-delay value (and a normal's std) [ms]
INT_MAX = 2**63 - 1  # TOML integers are signed 64-bit


class _Missing:
    def __repr__(self) -> str:
        return "MISSING"


MISSING: Any = _Missing()


# --------------------------------------------------------------------------- the key table


@dataclass(frozen=True)
class Key:
    """One scalar key: default (``MISSING``: required), range, unit, documentation.

    The type comes from the field annotation. Numbers must lie in [lo, hi] (``lo_open``:
    in (lo, hi]); ``zero_ok`` also admits exactly 0 below ``lo`` (0 meaning "off").
    """

    default: Any = MISSING
    lo: float | None = None
    hi: float | None = None
    lo_open: bool = False
    zero_ok: bool = False
    unit: str = ""
    doc: str = ""
    pattern: str | None = None  # strings: a regular expression the whole value must match

    @property
    def required(self) -> bool:
        return self.default is MISSING

    def range_text(self) -> str:
        """The range in words, as the README and the JSON Schema give it ("in (0, 3600]")."""
        if self.lo is None and self.hi is None:
            return ""
        if self.lo is None:
            text = f"<= {fmt(self.hi)}"
        elif self.hi is None:
            text = f"{'>' if self.lo_open else '>='} {fmt(self.lo)}"
        else:
            text = f"in {'(' if self.lo_open else '['}{fmt(self.lo)}, {fmt(self.hi)}]"
        return f"0 or {text}" if self.zero_ok else text


def fmt(v: float | None) -> str:
    """A bound for people: 100000 rather than 1e+05, 1e+12 rather than twelve zeros."""
    if v is None:
        return ""
    if float(v).is_integer() and abs(v) < 1e7:
        return str(int(v))
    if v == INT_MAX:
        return "2^63 - 1"
    return f"{v:g}"


@dataclass(frozen=True)
class Structured:
    """A key with a structure of its own, read by hand; its JSON Schema and documentation."""

    schema: Mapping[str, Any]
    doc: str = ""
    toml: str | None = None  # the TOML key, if it differs from the field name


def key(
    default: Any = MISSING,
    *,
    lo: float | None = None,
    hi: float | None = None,
    lo_open: bool = False,
    zero_ok: bool = False,
    unit: str = "",
    doc: str = "",
    pattern: str | None = None,
) -> Any:
    """Declare a scalar key as a dataclass field (see :class:`Key`)."""
    spec = Key(default, lo, hi, lo_open, zero_ok, unit, doc, pattern)
    if default is MISSING:
        return field(metadata={"key": spec})
    return field(default=default, metadata={"key": spec})


def structured(
    schema: Mapping[str, Any],
    *,
    doc: str = "",
    default: Any = MISSING,
    toml: str | None = None,
    compare: bool = True,
) -> Any:
    """Declare a structured key as a dataclass field (see :class:`Structured`)."""
    meta = {"structured": Structured(schema, doc, toml)}
    if default is MISSING:
        return field(metadata=meta, compare=compare)
    return field(default=default, metadata=meta, compare=compare)


@functools.cache
def _hints(cls: type) -> dict[str, Any]:
    return get_type_hints(cls)


def key_fields(cls: type) -> list[tuple[str, Key, Any]]:
    """(name, spec, type) of every scalar key of a section class, in declaration order."""
    out = []
    for f in dataclasses.fields(cls):
        spec = f.metadata.get("key")
        if spec is not None:
            out.append((f.name, spec, _hints(cls)[f.name]))
    return out


def key_of(cls: type, name: str) -> Key:
    """The :class:`Key` of one field."""
    spec: Key = next(f for f in dataclasses.fields(cls) if f.name == name).metadata["key"]
    return spec


def structured_of(cls: type) -> list[tuple[str, Structured]]:
    """(TOML key, spec) of every structured key of a section class."""
    out = []
    for f in dataclasses.fields(cls):
        spec = f.metadata.get("structured")
        if spec is not None:
            out.append((spec.toml or f.name, spec))
    return out


def choices(tp: Any) -> tuple[str, ...] | None:
    """The allowed words of a ``Literal`` type (None for any other type)."""
    return tuple(get_args(tp)) if get_origin(tp) is Literal else None


def scalar_values(obj: Any) -> dict[str, Any]:
    """Every scalar key of a section instance, by name (the TOML writer's view)."""
    return {name: getattr(obj, name) for name, _, _ in key_fields(type(obj))}


# --------------------------------------------------------------------------- schema pieces

_NUMBER = {"type": "number"}
_POINT = {
    "type": "array",
    "items": {"type": "number", "minimum": -COORD_MAX_M, "maximum": COORD_MAX_M},
    "minItems": 2,
    "maxItems": 2,
}
_VELOCITY = {
    "type": "array",
    "items": {"type": "number", "minimum": -SPEED_MAX_M_S, "maximum": SPEED_MAX_M_S},
    "minItems": 2,
    "maxItems": 2,
}
_ROBOT_ID = {"type": "integer", "minimum": 0, "maximum": MAX_ROBOTS - 1}
_DELAY_VALUE = {"type": "number", "minimum": 0, "maximum": DELAY_MAX_MS}
_PAIR = {"type": "array", "items": _DELAY_VALUE, "minItems": 2, "maxItems": 2}
DELAY_SCHEMA: dict[str, Any] = {
    "oneOf": [
        _DELAY_VALUE,
        {
            "type": "object",
            "additionalProperties": False,
            "minProperties": 1,
            "maxProperties": 1,
            "properties": {
                "uniform": _PAIR,
                "normal": _PAIR,
                "choice": {"type": "array", "items": _DELAY_VALUE, "minItems": 1},
            },
        },
    ]
}


# --------------------------------------------------------------------------- config types


@dataclass(frozen=True, kw_only=True)
class RunConfig:
    name: str = key(
        "scenario",
        pattern=r"[A-Za-z0-9_.-]+",
        doc="used in log names; letters, digits, `_-.`",
    )
    duration_s: float = key(lo=0.0, lo_open=True, hi=1e6, unit="s", doc="run length")
    seed: int = key(
        0,
        lo=0,
        hi=INT_MAX,
        doc="seeds every random draw: starts, link base delays, jitter, loss",
    )
    stop_radius_m: float = key(
        100.0,
        lo=0.0,
        lo_open=True,
        hi=1e6,
        unit="m",
        doc='a robot beyond this, or a non-finite value, stops the run as "diverged"; every '
        "start must lie within it",
    )


@dataclass(frozen=True, kw_only=True)
class RobotConfig:
    damping: float = key(0.5, lo=0.0, hi=1e3, unit="1/s", doc="a")
    radius_m: float = key(
        0.0,
        lo=0.0,
        hi=100.0,
        unit="m",
        doc="radius of every robot (a disc), for the analysis only: two robots closer than "
        "2 r are in contact (collisions are counted); 0: not given, no collisions counted",
    )
    model: RobotModel = key(
        "double_integrator",
        doc="the robot: the damped double integrator itself, or a differential-drive "
        "(unicycle) robot driven by a virtual damped double integrator (its keys: "
        "projection_distance_m, max_speed_m_s, max_turn_rate_rad_s)",
    )
    projection_distance_m: float = key(
        0.05,
        lo=0.0,
        lo_open=True,
        hi=10.0,
        unit="m",
        doc="unicycle: the controlled point lies this far ahead of the wheel axle "
        "(Robotarium `create_si_to_uni_mapping`: 0.05)",
    )
    max_speed_m_s: float = key(
        0.2,
        lo=0.0,
        lo_open=True,
        hi=SPEED_MAX_M_S,
        unit="m/s",
        doc="unicycle: |v| is clipped to this (Robotarium `max_linear_velocity`: 0.2)",
    )
    max_turn_rate_rad_s: float = key(
        math.pi,
        lo=0.0,
        lo_open=True,
        hi=1000.0,
        unit="rad/s",
        doc="unicycle: |omega| is clipped to this (Robotarium `create_si_to_uni_mapping` "
        "`angular_velocity_limit`: pi; the robot's own limit, 3.64, is above it)",
    )

    @property
    def unicycle(self) -> bool:
        return self.model == "unicycle"


@dataclass(frozen=True)
class Edge:
    """Undirected formation edge between robots ``i`` and ``j`` with desired length ``d`` [m]."""

    i: int
    j: int
    d: float


@dataclass(frozen=True, kw_only=True)
class FormationConfig:
    gain: float = key(1.0, lo=0.0, lo_open=True, hi=1e4, doc="k_p")
    points: tuple[tuple[float, float], ...] = structured(
        {"type": "array", "items": _POINT, "minItems": 2, "maxItems": MAX_ROBOTS},
        doc=f"target shape [[x, y], ...] in m (|x|, |y| <= {COORD_MAX_M:g}); required; "
        f"its length is the number of robots N, 2 <= N <= {MAX_ROBOTS}",
    )  # (N, 2) target shape [m]
    edges: tuple[Edge, ...] = structured(
        {
            "oneOf": [
                {"const": "complete"},
                {
                    "type": "array",
                    "minItems": 1,
                    "items": {
                        "type": "array",
                        "prefixItems": [
                            _ROBOT_ID,
                            _ROBOT_ID,
                            {
                                "type": "number",
                                "exclusiveMinimum": 0,
                                "maximum": DISTANCE_MAX_M,
                            },
                        ],
                        # for validators without draft 2020-12's prefixItems (Taplo): every
                        # entry a number >= 0 (2020-12 applies it past the prefix: none)
                        "items": {"type": "number", "minimum": 0},
                        "minItems": 2,
                        "maxItems": 3,
                    },
                },
            ],
            "default": "complete",
        },
        doc='"complete", [[i, j], ...] or [[i, j, d], ...]; undirected edges (0-based ids); '
        "d_ij = |xi_i - xi_j| unless given",
    )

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


@dataclass(frozen=True, kw_only=True)
class RandomStart:
    """The ``start.random`` table (read and documented; the draw lands in StartConfig)."""

    box: tuple[tuple[float, float], tuple[float, float]] = structured(
        {"type": "array", "items": _POINT, "minItems": 2, "maxItems": 2},
        doc="[[xmin, ymin], [xmax, ymax]] in m; required",
    )
    min_separation: float = key(
        0.0, lo=0.0, hi=COORD_MAX_M, unit="m", doc="least pairwise distance of the starts"
    )


@dataclass(frozen=True, kw_only=True)
class StartConfig:
    positions: tuple[tuple[float, float], ...] = structured(
        {"type": "array", "items": _POINT, "minItems": 2, "maxItems": MAX_ROBOTS},
        doc="explicit starts [[x, y], ...] in m (exactly one of random / positions)",
    )  # resolved (N, 2) [m]
    velocities: tuple[tuple[float, float], ...] = structured(
        {"type": "array", "items": _VELOCITY, "minItems": 2, "maxItems": MAX_ROBOTS},
        doc=f"[[vx, vy], ...] in m/s (|v| <= {SPEED_MAX_M_S:g}); default: at rest",
    )  # (N, 2) [m/s]
    headings: tuple[float, ...] = structured(
        {
            "type": "array",
            "items": {"type": "number", "minimum": -100.0, "maximum": 100.0},
            "minItems": 2,
            "maxItems": MAX_ROBOTS,
        },
        doc="unicycle only: start headings [rad], |theta| <= 100; default: drawn uniformly "
        "in [0, 2 pi) with the run seed",
        default=(),
    )  # (N,) [rad] resolved for unicycles, () for the double integrator
    # how the positions were drawn (informational; the draw itself is resolved above)
    random_box: tuple[tuple[float, float], tuple[float, float]] | None = field(
        default=None, compare=False
    )
    min_separation: float | None = field(default=None, compare=False)
    headings_drawn: bool = field(default=False, compare=False)  # not given: drawn with the seed


@dataclass(frozen=True, kw_only=True)
class ControlConfig:
    rate_hz: float = key(
        50.0, lo=0.1, hi=10_000.0, unit="Hz", doc="any rate, not only divisors of the world rate"
    )
    passivity: Passivity = key("qp2", doc="the filter")
    alpha: float = key(2.0, lo=0.0, lo_open=True, hi=1e6, unit="1/s", doc="gamma(h) = alpha h")
    kappa: float = key(1.0, lo=1e-12, hi=1e12, doc="weight of sigma^2 in qp2")
    h0: float = key(0.02, lo=0.0, hi=1e6, unit="J/kg", doc="initial energy budget")
    hold: Hold = key(
        "applied",
        doc="how qp2's damping sigma acts: folded into the held input (applied: -sigma "
        "x(t_k), held over the period) or by the world on the velocity (split: -sigma x(t), "
        "continuously, as the paper's integral has it)",
    )
    solver: SolverName = key("piqp", doc="for qp1/qp2")
    speed_limit: float = key(
        0.2, lo=0.0, lo_open=True, hi=SPEED_MAX_M_S, unit="m/s", doc="for speed_clip"
    )
    phase: Phase = key(
        "spread",
        doc="robot i ticks i/N of a period after robot 0 (spread) or all together",
    )
    start_neighbours: StartNeighbours = key(
        "unheard",
        doc="a neighbour not heard from yet: left out of u_hat (unheard), or taken at its "
        "start position until its first state arrives (start: as the authors' script fills "
        "its queues)",
    )
    neighbour_timeout_s: float = key(
        1.0,
        lo=0.0,
        lo_open=True,
        hi=3600.0,
        unit="s",
        doc="neighbour data older than this is not used (listed as stale in diagnostics)",
    )
    predict_state: bool = key(
        False,
        doc="each tick, predict the own state at the instant the command will act "
        "(odometry age + `actuation_delay_s`) under the last command, exactly, and control "
        "from that (simulator and fleet)",
    )
    actuation_delay_s: float = key(
        0.0,
        lo=0.0,
        hi=1.0,
        unit="s",
        doc="a command acts this long after its tick: the world holds it until tick + delay "
        "(or applies it on arrival if that is later); `predict_state` integrates over it. "
        "In a fleet, set it above the transport latency (about 1 ms on one host) to make "
        "actuation deterministic",
    )

    @property
    def period_ns(self) -> int:
        return round(1e9 / self.rate_hz)


@dataclass(frozen=True, kw_only=True)
class WorldConfig:
    rate_hz: float = key(
        1000.0,
        lo=1.0,
        hi=100_000.0,
        unit="Hz",
        doc="step of the fleet's world process (it integrates exactly over each step, split "
        "at every instant a command acts or goes stale; the simulator has no step)",
    )
    record_hz: float = key(
        100.0, lo=0.1, hi=100_000.0, unit="Hz", doc="ground-truth records; <= world.rate_hz"
    )
    command_timeout_s: float = key(
        0.25,
        lo=0.0,
        lo_open=True,
        hi=3600.0,
        unit="s",
        doc="a robot whose newest command is older gets zero input from exactly then on, "
        "and a fault event (simulator and fleet)",
    )
    odom_rate_hz: float = key(
        0.0,
        lo=0.1,
        hi=100_000.0,
        zero_ok=True,
        unit="Hz",
        doc="odometry rate: every robot's state on one message at this rate; 0: each robot's "
        "own state at each of its ticks, sent `odom_lead_s` before it; <= world.rate_hz",
    )
    odom_latency_s: float = key(
        0.0,
        lo=0.0,
        hi=1.0,
        unit="s",
        doc="odometry is delivered this long after it is sampled",
    )
    odom_lead_s: float = key(
        0.0,
        lo=0.0,
        hi=1.0,
        unit="s",
        doc="with odom_rate_hz = 0: each robot's odometry, its state at each of its ticks, is "
        "computed this long before the tick (exactly, under the inputs the world holds; sent "
        "again if a command comes in between) and sent then (the fleet's world at least 5 "
        "ms before, to cross Zenoh in time); below the control period",
    )
    scene_hz: float = key(
        25.0,
        lo=0.1,
        hi=100_000.0,
        zero_ok=True,
        unit="Hz",
        doc="Foxglove scene channels (`/scene/...`: robots, edges, target, ghosts), taken "
        "from the ground-truth records (so at most world.record_hz); 0: none",
    )
    arena: tuple[tuple[float, float], tuple[float, float]] | None = structured(
        {"type": "array", "items": _POINT, "minItems": 2, "maxItems": 2},
        doc="[[xmin, ymin], [xmax, ymax]] in m: the arena, for the analysis and the figures "
        "only (robots are not stopped at its edge); default: none",
        default=None,
    )


@dataclass(frozen=True)
class DelaySpec:
    """Base delay of a link [ms]: fixed, or a distribution drawn once per link with the seed."""

    kind: DelayKind
    values: tuple[float, ...]  # fixed: (v,); uniform: (lo, hi); normal: (mean, std); choice

    @property
    def mean_ms(self) -> float:
        if self.kind in ("fixed", "normal"):
            return self.values[0]
        if self.kind == "uniform":
            return 0.5 * (self.values[0] + self.values[1])
        return float(np.mean(self.values))

    def to_toml(self) -> Any:
        if self.kind == "fixed":
            return self.values[0]
        return {self.kind: list(self.values)}


@dataclass(frozen=True)
class JitterSpec:
    """Per-message extra delay [ms] added to the base delay (total clamped at >= 0)."""

    dist: JitterDist = key(
        "none",
        doc="uniform: U[0, scale]; normal: N(0, scale); exponential: mean scale; "
        "pareto: scale x Lomax(shape)",
    )
    scale_ms: float = key(
        0.0, lo=0.0, hi=DELAY_MAX_MS, unit="ms", doc="required unless dist = none"
    )
    shape: float = key(
        2.0,
        lo=1.01,
        hi=100.0,
        doc="pareto tail index (> 1: a finite mean; the sampled tail stays finite)",
    )

    def to_toml(self) -> dict[str, Any]:
        # every field, even those the distribution ignores: the resolved scenario must
        # parse back to an equal one (a dropped ``shape`` or ``scale_ms`` would not)
        return scalar_values(self)


@dataclass(frozen=True)
class LinkSpec:
    delay: DelaySpec = structured(
        DELAY_SCHEMA,
        default=DelaySpec("fixed", (0.0,)),
        toml="delay_ms",
        doc=f"number, {{ uniform = [lo, hi] }}, {{ normal = [mean, std] }}, {{ choice = [...] }}, "
        f"ms, every value in [0, {DELAY_MAX_MS:g}]; a distribution is drawn once per link with "
        "the seed",
    )
    jitter: JitterSpec = structured(
        {},  # filled in from JitterSpec by the JSON Schema builder
        default=JitterSpec(),
        doc="per-message extra delay; total clamped at >= 0",
    )
    loss: float = key(0.0, lo=0.0, hi=1.0, doc="Bernoulli loss per message")
    order: Order = key(
        "fifo", doc="fifo: a message never overtakes an earlier one on the same link"
    )

    def to_toml(self) -> dict[str, Any]:
        return {
            "delay_ms": self.delay.to_toml(),
            "jitter": self.jitter.to_toml(),
            **scalar_values(self),
        }


SCALE_MAX = 100.0  # the largest netem.scale

_LINK_PAIR = {
    "type": "array",
    "prefixItems": [_ROBOT_ID, _ROBOT_ID],
    "items": _ROBOT_ID,  # the same for validators without prefixItems (Taplo)
    "minItems": 2,
    "maxItems": 2,
}


@dataclass(frozen=True, kw_only=True)
class NetemEvent:
    """A scripted network event: for every message *sent* in [at_s, at_s + duration_s)
    on the links it hits, added delay, extra jitter, loss, or a partition.

    Overlapping events combine: added delays and jitters add up (one draw per event),
    losses are independent (a message survives only if it survives every event), and a
    partition loses everything. Scripted amounts are not multiplied by ``netem.scale``.
    """

    at_s: float = key(lo=0.0, hi=1e6, unit="s", doc="start, seconds after t0 (by sender stamp)")
    duration_s: float = key(lo=0.0, lo_open=True, hi=1e6, unit="s", doc="how long it lasts")
    delay_ms: float = key(
        0.0, lo=0.0, hi=DELAY_MAX_MS, unit="ms", doc="added to the delay of every message"
    )
    jitter_ms: float = key(
        0.0, lo=0.0, hi=DELAY_MAX_MS, unit="ms", doc="extra delay U[0, jitter_ms] per message"
    )
    loss: float = key(0.0, lo=0.0, hi=1.0, doc="Bernoulli loss per message, on top of the link's")
    partition: bool = key(False, doc="every message is lost")
    links: tuple[tuple[int, int], ...] | None = structured(
        {"oneOf": [{"const": "all"}, {"type": "array", "items": _LINK_PAIR, "minItems": 1}]},
        default=None,
        doc='"all" (the default) or [[from, to], ...]: directed links of the graph',
    )  # None: every link
    robot: int | None = structured(
        _ROBOT_ID, default=None, doc="every link to or from this robot (instead of `links`)"
    )

    @property
    def empty(self) -> bool:
        """Whether it is shorter than the relay's 1 ns (its span in integer ns is empty):
        it hits no message."""
        return round((self.at_s + self.duration_s) * 1e9) <= round(self.at_s * 1e9)

    def hits(self, src: int, dst: int) -> bool:
        """Whether the event acts on the directed link src -> dst."""
        if self.robot is not None:
            return self.robot in (src, dst)
        return self.links is None or (src, dst) in self.links

    def describe(self) -> str:
        """What it does, in words ("partition", "+200 ms delay, loss 0.5")."""
        parts = ["partition"] if self.partition else []
        if self.delay_ms:
            parts.append(f"+{self.delay_ms:g} ms delay")
        if self.jitter_ms:
            parts.append(f"+U[0, {self.jitter_ms:g}] ms jitter")
        if self.loss:
            parts.append(f"loss {self.loss:g}")
        what = ", ".join(parts)
        if self.robot is not None:
            return f"{what} of robot {self.robot}"
        if self.links is None:
            return f"{what} on every link"
        return f"{what} on {', '.join(f'{a}->{b}' for a, b in self.links)}"

    def to_toml(self) -> dict[str, Any]:
        out = scalar_values(self)
        if self.robot is not None:
            out["robot"] = self.robot
        elif self.links is not None:
            out["links"] = [list(p) for p in self.links]
        return out


@dataclass(frozen=True, kw_only=True)
class NetemConfig:
    scale: float = key(
        1.0,
        lo=0.0,
        hi=SCALE_MAX,
        doc="multiplies every link's base delay and jitter (netem.default and every "
        "[[netem.link]] override alike), after the draws: one knob for a sweep over the "
        "delay magnitude; 0 removes every delay",
    )
    delivery: Delivery = key(
        "tick",
        doc="how the fleet's relay hands states to a robot: tick, one message per tick of "
        "the receiver, sent 5 ms before it, with every state whose emulated delivery falls "
        "by that tick; message, each state on its own at its instant on link/<from>/<to>. "
        "The controller sees the same either way; the simulator delivers each at its instant",
    )
    default: LinkSpec = field(default=LinkSpec())
    overrides: tuple[tuple[int, int, Mapping[str, Any]], ...] = ()  # (from, to, raw table)
    links: Mapping[tuple[int, int], LinkSpec] = field(
        default_factory=dict
    )  # resolved spec of every directed link
    events: tuple[NetemEvent, ...] = ()  # the [[netem.event]] tables, in file order


# the TOML tables of a scenario whose scalar keys are declared by one class
SECTIONS: dict[str, type] = {
    "run": RunConfig,
    "robot": RobotConfig,
    "formation": FormationConfig,
    "control": ControlConfig,
    "world": WorldConfig,
}


@dataclass(frozen=True, kw_only=True)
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
        links = [
            {"from": src, "to": dst, **_plain(table)} for src, dst, table in self.netem.overrides
        ]
        netem: dict[str, Any] = {
            **scalar_values(self.netem),
            "default": self.netem.default.to_toml(),
        }
        if links:
            netem["link"] = links
        if self.netem.events:
            netem["event"] = [e.to_toml() for e in self.netem.events]
        return {
            "schema": SCHEMA_VERSION,
            "run": scalar_values(self.run),
            "robot": scalar_values(self.robot),
            "formation": {
                **scalar_values(self.formation),
                "points": [list(p) for p in self.formation.points],
                "edges": [[e.i, e.j, e.d] for e in self.formation.edges],
            },
            "start": {
                "positions": [list(p) for p in self.start.positions],
                "velocities": [list(v) for v in self.start.velocities],
                **({"headings": list(self.start.headings)} if self.start.headings else {}),
            },
            "control": scalar_values(self.control),
            "world": {
                **scalar_values(self.world),
                **({"arena": [list(c) for c in self.world.arena]} if self.world.arena else {}),
            },
            "netem": netem,
        }

    def to_toml(self) -> str:
        """The resolved scenario as TOML text (small arrays inline, long ones one item a line)."""
        return dumps_toml(self.to_dict())

    def digest(self) -> str:
        """A short hash of the resolved scenario (16 hex digits): two processes of a run
        that report the same digest run the same scenario, defaults and draws included."""
        return hashlib.sha256(self.to_toml().encode()).hexdigest()[:16]

    def _keyed_values(self) -> list[tuple[str, Any]]:
        """(path, value) of every key of the resolved scenario two levels deep
        (``control.passivity``, ``netem.default``, ``formation.points``), sorted by path."""
        pairs: list[tuple[str, Any]] = []
        for section, body in self.to_dict().items():
            if isinstance(body, dict):
                pairs.extend((f"{section}.{key}", value) for key, value in body.items())
            else:
                pairs.append((section, body))
        return sorted(pairs, key=lambda pv: pv[0])

    def key_paths(self) -> list[str]:
        """The keys :meth:`fingerprint` hashes, in its order."""
        return [path for path, _ in self._keyed_values()]

    def fingerprint(self) -> str:
        """Two hex digits per key of :meth:`key_paths` (of a hash of its value): compared
        with another process's, it names the keys whose values differ (a false "same" has
        a chance of 1 in 256 per key; the full :meth:`digest` decides)."""
        return "".join(
            hashlib.sha256(json.dumps(v, sort_keys=True).encode()).hexdigest()[:2]
            for _, v in self._keyed_values()
        )

    def identity(self) -> str:
        """``<digest>.<fingerprint>``: what every fleet role announces in its liveliness
        token, so that the launcher can refuse another scenario and name what differs."""
        return f"{self.digest()}.{self.fingerprint()}"

    def differing_keys(self, identity: str) -> list[str] | None:
        """The keys whose values differ from another process's :meth:`identity` ([] when
        the digests agree), or None when the two cannot be compared key by key (another
        set of keys: another delayfleet version, or an identity without a fingerprint)."""
        digest, _, other = identity.partition(".")
        if digest == self.digest():
            return []
        mine, paths = self.fingerprint(), self.key_paths()
        if len(other) != len(mine):
            return None
        return [
            p for k, p in enumerate(paths) if other[2 * k : 2 * k + 2] != mine[2 * k : 2 * k + 2]
        ]


def _plain(obj: Any) -> Any:
    if isinstance(obj, Mapping):
        return {k: _plain(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_plain(v) for v in obj]
    return obj


def is_finite_number(value: Any) -> bool:
    """A TOML number (int or float, not a boolean) that is finite."""
    return (
        isinstance(value, int | float)
        and not isinstance(value, bool)
        and math.isfinite(float(value))
    )
