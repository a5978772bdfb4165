"""Wire messages (msgpack), defined once, with strict decoding.

Every message is a msgpack map with ``"v": WIRE_VERSION``. Decoding checks the size,
the version, every field's type and shape, that numbers are finite and that robot ids
are known; anything else raises :class:`~delayfleet.errors.WireError`. Receivers drop
such messages and count them per topic (:class:`Counters`); nothing crashes.

Stamps are integer nanoseconds of the host clock (time.time_ns), shared by every
process on one host (across hosts: synchronize the clocks, e.g. with chrony/PTP).
"""

from __future__ import annotations

import math
import re
import threading
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import msgpack

from delayfleet.errors import WireError
from delayfleet.records import DiagRecord
from delayfleet.values import value

__all__ = [
    "MAX_MESSAGE_BYTES",
    "WIRE_VERSION",
    "ChildExitMsg",
    "ClockPing",
    "ClockPong",
    "ClockReport",
    "CmdMsg",
    "Counters",
    "DiagMsg",
    "InboxMsg",
    "LinkEventsMsg",
    "LiveBatchMsg",
    "OdomMsg",
    "ProgressMsg",
    "StartMsg",
    "StateMsg",
    "StatsMsg",
    "StopMsg",
    "bus_decoder",
    "child_exit_text",
    "stats_decoder",
]

WIRE_VERSION = 1
MAX_MESSAGE_BYTES = 1 << 20  # 1 MiB; the largest honest message (odom of 10k robots) is < 400 kB
_I64 = 1 << 63
MAX_COUNTERS = 32  # counters of each kind a StatsMsg may carry
_ROLE = re.compile(r"(world|launcher|agent|netem)(?:/(\d{1,6}))?")
_TOPIC = re.compile(r"[a-z_]{1,24}(?:/(?:[a-z_]{1,24}|\*\*?)){0,3}")  # a topic pattern
_COUNT = re.compile(r"[a-z_]{1,32}")


def pack(d: Mapping[str, Any]) -> bytes:
    return msgpack.packb({"v": WIRE_VERSION, **d}, use_bin_type=True)  # type: ignore[no-any-return]


def unpack(data: bytes, kind: str) -> dict[str, Any]:
    if len(data) > MAX_MESSAGE_BYTES:
        raise WireError(f"{kind}: {len(data)} bytes exceeds {MAX_MESSAGE_BYTES}")
    try:
        obj = msgpack.unpackb(data, raw=False, strict_map_key=True)
    except (ValueError, TypeError, msgpack.UnpackException) as exc:
        raise WireError(f"{kind}: not msgpack ({type(exc).__name__})") from None
    if not isinstance(obj, dict):
        raise WireError(f"{kind}: expected a map, got {type(obj).__name__}")
    if obj.get("v") != WIRE_VERSION:
        raise WireError(f"{kind}: wire version {obj.get('v')!r}, expected {WIRE_VERSION}")
    return obj


def _int(d: Mapping[str, Any], key: str, lo: int = -_I64, hi: int = _I64 - 1) -> int:
    v = d.get(key)
    if isinstance(v, bool) or not isinstance(v, int):
        raise WireError(f"{key}: expected an integer, got {type(v).__name__}")
    if not lo <= v <= hi:
        raise WireError(f"{key}: {v} out of range [{lo}, {hi}]")
    return v


_NUMBER = (int, float)  # exact types: bool (a subclass of int) is not a number here


def _robot(d: Mapping[str, Any], key: str, robots: int) -> int:
    v = _int(d, key, 0, _I64 - 1)
    if v >= robots:
        raise WireError(f"{key}: unknown robot {v} (there are {robots})")
    return v


def _float(d: Mapping[str, Any], key: str) -> float:
    v = d.get(key)
    if isinstance(v, bool) or not isinstance(v, int | float):
        raise WireError(f"{key}: expected a number, got {type(v).__name__}")
    f = float(v)
    if not math.isfinite(f):
        raise WireError(f"{key}: not finite")
    return f


def _floats(d: Mapping[str, Any], key: str, n: int) -> tuple[float, ...]:
    v = d.get(key)
    if not isinstance(v, list | tuple) or len(v) != n:
        raise WireError(f"{key}: expected {n} numbers")
    out = []
    for c in v:
        if isinstance(c, bool) or not isinstance(c, int | float) or not math.isfinite(float(c)):
            raise WireError(f"{key}: expected finite numbers")
        out.append(float(c))
    return tuple(out)


def _str(d: Mapping[str, Any], key: str, max_len: int = 256) -> str:
    v = d.get(key)
    if not isinstance(v, str) or len(v) > max_len:
        raise WireError(f"{key}: expected a string of at most {max_len} characters")
    return v


@value
class StateMsg:
    """A robot's state as it publishes it (and as the relay forwards it, unchanged).

    stamp_ns: sender stamp [ns]; z: position [m]; x: velocity [m/s].
    """

    robot: int
    tick: int
    stamp_ns: int
    z: tuple[float, float]
    x: tuple[float, float]

    def encode(self) -> bytes:
        return pack(
            {
                "robot": self.robot,
                "tick": self.tick,
                "stamp_ns": self.stamp_ns,
                "z": list(self.z),
                "x": list(self.x),
            }
        )

    @classmethod
    def decode(cls, data: bytes, robots: int) -> StateMsg:
        d = unpack(data, "state")
        z = _floats(d, "z", 2)
        x = _floats(d, "x", 2)
        return cls(
            _robot(d, "robot", robots),
            _int(d, "tick", 0),
            _int(d, "stamp_ns", 0),
            (z[0], z[1]),
            (x[0], x[1]),
        )


MAX_INBOX = 1024  # states in one inbox message (a robot's neighbours' states of one tick)


@value
class InboxMsg:
    """The relay's batch for one receiver tick (``netem.delivery = "tick"``): the states
    of its neighbours, each with its emulated delivery instant ``scheduled_ns`` [ns], in
    release order. On the wire a state is [robot, tick, stamp_ns, zx, zy, xx, xy,
    scheduled_ns]."""

    dst: int
    states: tuple[tuple[StateMsg, int], ...]

    @property
    def robot(self) -> int:
        """The receiver (the robot of the key ``inbox/<dst>``)."""
        return self.dst

    def encode(self) -> bytes:
        rows = [
            [m.robot, m.tick, m.stamp_ns, m.z[0], m.z[1], m.x[0], m.x[1], sched]
            for m, sched in self.states
        ]
        return pack({"dst": self.dst, "states": rows})

    @classmethod
    def decode(cls, data: bytes, robots: int) -> InboxMsg:
        d = unpack(data, "inbox")
        dst = _robot(d, "dst", robots)
        raw = d.get("states")
        if not isinstance(raw, list) or len(raw) > MAX_INBOX:
            raise WireError(f"states: expected a list of at most {MAX_INBOX}")
        # checked field by field like StateMsg.decode, in one tight loop (the agent's hot
        # path: one inbox per tick)
        out: list[tuple[StateMsg, int]] = []
        isfinite = math.isfinite
        for row in raw:
            if type(row) is not list or len(row) != 8:
                raise WireError("states: expected 8-element entries")
            robot, tick, stamp, zx, zy, xx, xy, sched = row
            if type(robot) is not int or not 0 <= robot < robots:
                raise WireError(f"states: unknown robot {robot!r} (there are {robots})")
            for v in (tick, stamp, sched):
                if type(v) is not int or not 0 <= v < _I64:
                    raise WireError("states: tick and stamps must be non-negative integers")
            for f in (zx, zy, xx, xy):
                if type(f) not in _NUMBER or not isfinite(f):
                    raise WireError("states: z and x must be finite numbers")
            if sched < stamp:
                raise WireError("states: delivered before it was sent")
            st = StateMsg(robot, tick, stamp, (float(zx), float(zy)), (float(xx), float(xy)))
            out.append((st, sched))
        return cls(dst, tuple(out))


@value
class OdomMsg:
    """True state at one sample instant: of every robot (``robot`` None, on ``odom``) or of
    one (on ``odom/<robot>``). z, x: flattened (2N,) or (2,) [m], [m/s]; theta: (N,) or
    (1,) headings [rad] of unicycles (None, and absent on the wire, for the double
    integrator). A unicycle's z is its axle centre and x its velocity v (cos, sin) theta.
    ``step``: the sample's number (all robots) or the index of the tick it is for (one)."""

    stamp_ns: int
    step: int
    z: tuple[float, ...]
    x: tuple[float, ...]
    theta: tuple[float, ...] | None = None
    robot: int | None = None

    def encode(self) -> bytes:
        d: dict[str, Any] = {
            "stamp_ns": self.stamp_ns,
            "step": self.step,
            "z": list(self.z),
            "x": list(self.x),
        }
        if self.theta is not None:
            d["theta"] = list(self.theta)
        if self.robot is not None:
            d["robot"] = self.robot
        return pack(d)

    @classmethod
    def decode(cls, data: bytes, robots: int) -> OdomMsg:
        d = unpack(data, "odom")
        robot = _robot(d, "robot", robots) if "robot" in d else None
        k = robots if robot is None else 1
        return cls(
            _int(d, "stamp_ns", 0),
            _int(d, "step", 0),
            _floats(d, "z", 2 * k),
            _floats(d, "x", 2 * k),
            _floats(d, "theta", k) if "theta" in d else None,
            robot,
        )


@value
class CmdMsg:
    """A command: input u [m/s^2] held by the world, extra damping [1/s] applied continuously."""

    robot: int
    tick: int
    stamp_ns: int
    u: tuple[float, float]
    damping: float

    def encode(self) -> bytes:
        return pack(
            {
                "robot": self.robot,
                "tick": self.tick,
                "stamp_ns": self.stamp_ns,
                "u": list(self.u),
                "damping": self.damping,
            }
        )

    @classmethod
    def decode(cls, data: bytes, robots: int) -> CmdMsg:
        d = unpack(data, "cmd")
        u = _floats(d, "u", 2)
        damping = _float(d, "damping")
        if damping < 0:
            raise WireError("damping: must be >= 0")
        return cls(
            _robot(d, "robot", robots),
            _int(d, "tick", 0),
            _int(d, "stamp_ns", 0),
            (u[0], u[1]),
            damping,
        )


@value
class DiagMsg:
    """One tick's diagnostics (the /robot/<i>/diag record, a
    :class:`~delayfleet.records.DiagRecord`) plus the neighbour deliveries since the
    previous tick: ``deliveries`` = [(from, delay_ms), ...], delay from sender stamp to
    arrival at this agent. On the wire the record travels as its JSON form
    (:meth:`DiagRecord.to_json`); decoding validates every field of it
    (:meth:`DiagRecord.validate`, robot ids against the fleet size)."""

    robot: int
    stamp_ns: int
    record: DiagRecord
    deliveries: tuple[tuple[int, float], ...] = field(default=())
    # the JSON form as it crossed the wire, once every field of it was validated: the
    # recorder writes it as it is instead of encoding the record again (the world's
    # hot path: one diagnostics message per robot and tick)
    wire_json: dict[str, Any] | None = field(default=None, compare=False, repr=False)

    @property
    def fields(self) -> dict[str, Any]:
        """The record as it is written to the log."""
        return self.wire_json if self.wire_json is not None else self.record.to_json()

    def encode(self) -> bytes:
        return pack(
            {
                "robot": self.robot,
                "stamp_ns": self.stamp_ns,
                "fields": self.fields,
                "deliveries": [list(p) for p in self.deliveries],
            }
        )

    @classmethod
    def decode(cls, data: bytes, robots: int) -> DiagMsg:
        d = unpack(data, "diag")
        robot = _robot(d, "robot", robots)
        fields = d.get("fields")
        if not isinstance(fields, dict):
            raise WireError("fields: expected a map")
        if fields.get("robot", robot) != robot:
            raise WireError("fields.robot disagrees with robot")
        record = DiagRecord.validate(fields, robots)
        raw = d.get("deliveries", [])
        if not isinstance(raw, list):
            raise WireError("deliveries: expected a list")
        deliveries = []
        for p in raw:
            if not isinstance(p, list) or len(p) != 2:
                raise WireError("deliveries: expected [from, delay_ms] pairs")
            pair = {"from": p[0], "delay_ms": p[1]}
            deliveries.append((_robot(pair, "from", robots), _float(pair, "delay_ms")))
        return cls(robot, _int(d, "stamp_ns", 0), record, tuple(deliveries), fields)


LinkEvent = tuple[
    int, int, int, int, int | None, int | None
]  # src, dst, seq, sent, scheduled, released


@dataclass(frozen=True)
class LinkEventsMsg:
    """A batch of per-message link events from one relay shard (ns stamps; None = lost)."""

    shard: int
    events: tuple[LinkEvent, ...]

    def encode(self) -> bytes:
        return pack({"shard": self.shard, "events": [list(e) for e in self.events]})

    @classmethod
    def decode(cls, data: bytes, robots: int) -> LinkEventsMsg:
        d = unpack(data, "netem events")
        raw = d.get("events")
        if not isinstance(raw, list):
            raise WireError("events: expected a list")
        out: list[LinkEvent] = []
        for e in raw:
            if not isinstance(e, list) or len(e) != 6:
                raise WireError("events: expected 6-element entries")
            m = {"src": e[0], "dst": e[1], "seq": e[2], "sent": e[3]}
            src, dst = _robot(m, "src", robots), _robot(m, "dst", robots)
            seq, sent = _int(m, "seq", 0), _int(m, "sent", 0)
            sched = None if e[4] is None else _int({"s": e[4]}, "s", 0)
            rel = None if e[5] is None else _int({"r": e[5]}, "r", 0)
            out.append((src, dst, seq, sent, sched, rel))
        return cls(_int(d, "shard", 0), tuple(out))


@dataclass(frozen=True)
class StatsMsg:
    """Cumulative counters of one role: ``invalid`` per topic, plus named counts."""

    role: str
    invalid: dict[str, int]
    counts: dict[str, int]

    def encode(self) -> bytes:
        return pack({"role": self.role, "invalid": self.invalid, "counts": self.counts})

    @classmethod
    def decode(cls, data: bytes, robots: int) -> StatsMsg:
        """Counter names are not the sender's to choose freely: a role is ``world``,
        ``launcher``, ``agent/<i>`` (a known robot) or ``netem/<k>``; ``invalid`` is keyed
        by topic patterns (``cmd/*``, ``link/*/*``, ``ctl/start``: lower-case words and
        ``*``), ``counts`` by lower-case names; at most :data:`MAX_COUNTERS` of each."""
        d = unpack(data, "stats")
        role = _str(d, "role", 64)
        m = _ROLE.fullmatch(role)
        if m is None or (m.group(1) == "agent" and int(m.group(2)) >= robots):
            raise WireError(f"role: {role[:64]!r} is not a role of this run")
        out: list[dict[str, int]] = []
        for key, pattern in (("invalid", _TOPIC), ("counts", _COUNT)):
            raw = d.get(key)
            if not isinstance(raw, dict) or len(raw) > MAX_COUNTERS:
                raise WireError(f"{key}: expected a map of at most {MAX_COUNTERS} counters")
            for k in raw:
                if not isinstance(k, str) or pattern.fullmatch(k) is None:
                    raise WireError(f"{key}: counter name {str(k)[:64]!r} is not allowed")
            out.append({k: _int(raw, k, 0) for k in raw})
        return cls(role, out[0], out[1])


@dataclass(frozen=True)
class StartMsg:
    """The run's t0 and end [ns]; the launcher repeats it until the run ends."""

    t0_ns: int
    end_ns: int

    def encode(self) -> bytes:
        return pack({"t0_ns": self.t0_ns, "end_ns": self.end_ns})

    @classmethod
    def decode(cls, data: bytes, robots: int) -> StartMsg:
        del robots
        d = unpack(data, "start")
        t0, end = _int(d, "t0_ns", 0), _int(d, "end_ns", 0)
        if end < t0:
            raise WireError("end_ns before t0_ns")
        return cls(t0, end)


def child_exit_text(exit_code: int | None, lost_s: float | None) -> str:
    """How a child ended: ``exited with code N``, or (exit code None: a remote role) ``was
    lost (no liveliness for S s)``; the launcher's message and the log's event say it so."""
    if exit_code is not None:
        return f"exited with code {exit_code}"
    return f"was lost (no liveliness for {lost_s:g} s)"


@dataclass(frozen=True)
class ChildExitMsg:
    """The launcher saw a child process end badly: its role, exit code, when [ns]; or (exit
    code None) lost a remote role: its liveliness token gone for ``lost_s`` [s] (its
    process is not the launcher's to see: its host, process or network is gone)."""

    role: str
    exit_code: int | None
    at_ns: int
    lost_s: float | None = None

    def __post_init__(self) -> None:
        if (self.exit_code is None) == (self.lost_s is None):
            raise ValueError("a child exit has an exit code, or (a remote role lost) lost_s")

    @property
    def what(self) -> str:
        return child_exit_text(self.exit_code, self.lost_s)

    def encode(self) -> bytes:
        d: dict[str, Any] = {"role": self.role, "at_ns": self.at_ns}
        if self.exit_code is not None:
            d["exit_code"] = self.exit_code
        else:
            d["lost_s"] = self.lost_s
        return pack(d)

    @classmethod
    def decode(cls, data: bytes, robots: int) -> ChildExitMsg:
        del robots
        d = unpack(data, "child exit")
        role, at_ns = _str(d, "role", 64), _int(d, "at_ns", 0)
        if "lost_s" in d and "exit_code" not in d:
            lost = _float(d, "lost_s")
            if not 0.0 <= lost <= 1e6:
                raise WireError(f"lost_s: {lost} out of range [0, 1e6]")
            return cls(role, None, at_ns, lost)
        return cls(role, _int(d, "exit_code", -255, 255), at_ns)


@dataclass(frozen=True)
class ClockPing:
    """The launcher's clock probe number ``seq``."""

    seq: int

    def encode(self) -> bytes:
        return pack({"seq": self.seq})

    @classmethod
    def decode(cls, data: bytes, robots: int) -> ClockPing:
        del robots
        return cls(_int(unpack(data, "clock ping"), "seq", 0, 1 << 20))


@dataclass(frozen=True)
class ClockPong:
    """A role's answer to probe ``seq``: its own clock when it answered [ns]."""

    role: str
    seq: int
    t_ns: int

    def encode(self) -> bytes:
        return pack({"role": self.role, "seq": self.seq, "t_ns": self.t_ns})

    @classmethod
    def decode(cls, data: bytes, robots: int) -> ClockPong:
        del robots
        d = unpack(data, "clock pong")
        return cls(_str(d, "role", 64), _int(d, "seq", 0, 1 << 20), _int(d, "t_ns", 0))


@dataclass(frozen=True)
class ClockReport:
    """Each role's clock offset from the launcher's [ns] (role clock - launcher clock, at
    the probe with the shortest round trip) and that round trip [ns]."""

    roles: tuple[tuple[str, int, int], ...]  # (role, offset_ns, rtt_ns)

    def encode(self) -> bytes:
        return pack({"roles": [list(r) for r in self.roles]})

    @classmethod
    def decode(cls, data: bytes, robots: int) -> ClockReport:
        d = unpack(data, "clock report")
        rows = d.get("roles")
        if not isinstance(rows, list) or len(rows) > robots + 64:
            raise WireError("clock report: roles must be a list of at most robots + 64")
        out: list[tuple[str, int, int]] = []
        for row in rows:
            if not (isinstance(row, list) and len(row) == 3):
                raise WireError("clock report: each role is [role, offset_ns, rtt_ns]")
            r = {"role": row[0], "offset_ns": row[1], "rtt_ns": row[2]}
            out.append((_str(r, "role", 64), _int(r, "offset_ns"), _int(r, "rtt_ns", 0)))
        return cls(tuple(out))


@dataclass(frozen=True)
class StopMsg:
    reason: str

    def encode(self) -> bytes:
        return pack({"reason": self.reason})

    @classmethod
    def decode(cls, data: bytes, robots: int) -> StopMsg:
        del robots
        return cls(_str(unpack(data, "stop"), "reason", 1024))


@dataclass(frozen=True)
class ProgressMsg:
    """What the world tells the launcher's live display."""

    t: float
    ticks: int
    worst_edge_error_m: float
    faults: int
    # why the fleet is not the configured one, in the window just judged ("" if it is)
    unfaithful: str = ""

    def encode(self) -> bytes:
        d: dict[str, Any] = {
            "t": self.t,
            "ticks": self.ticks,
            "worst": self.worst_edge_error_m,
            "faults": self.faults,
        }
        if self.unfaithful:
            d["unfaithful"] = self.unfaithful
        return pack(d)

    @classmethod
    def decode(cls, data: bytes, robots: int) -> ProgressMsg:
        del robots
        d = unpack(data, "progress")
        why = _str(d, "unfaithful", 1024) if "unfaithful" in d else ""
        return cls(
            _float(d, "t"), _int(d, "ticks", 0), _float(d, "worst"), _int(d, "faults", 0), why
        )


LIVE_KINDS = ("json", "protobuf")
MAX_LIVE_RECORDS = 4096
MAX_LIVE_BYTES = 200_000  # a batch is flushed before it grows past this (sessions refuse 256 KiB)
_LIVE_TOPIC = re.compile(r"/[a-z0-9_/]{1,127}")


@dataclass(frozen=True)
class LiveBatchMsg:
    """What the world recorded since its previous batch, for the launcher's live view:
    (topic, message encoding "json" | "protobuf", log_time [ns], the encoded bytes) per
    record, exactly as written to the log."""

    records: tuple[tuple[str, str, int, bytes], ...]

    def encode(self) -> bytes:
        return pack({"r": [list(r) for r in self.records]})

    @classmethod
    def decode(cls, data: bytes, robots: int) -> LiveBatchMsg:
        del robots
        d = unpack(data, "live")
        rows = d.get("r")
        if not isinstance(rows, list) or len(rows) > MAX_LIVE_RECORDS:
            raise WireError(f"r: expected a list of at most {MAX_LIVE_RECORDS} records")
        out = []
        for row in rows:
            if not isinstance(row, list) or len(row) != 4:
                raise WireError("r: expected [topic, encoding, log_time, data] records")
            topic, kind, at, payload = row
            if not isinstance(topic, str) or not _LIVE_TOPIC.fullmatch(topic):
                raise WireError(f"r: bad topic {str(topic)[:64]!r}")
            if kind not in LIVE_KINDS:
                raise WireError(f"r: encoding must be one of {LIVE_KINDS}")
            if isinstance(at, bool) or not isinstance(at, int) or not 0 <= at < _I64:
                raise WireError("r: log_time must be an integer >= 0 [ns]")
            if not isinstance(payload, bytes):
                raise WireError("r: data must be bytes")
            out.append((topic, str(kind), at, payload))
        return cls(tuple(out))


class Counters:
    """Thread-safe counters: invalid messages per topic and named counts."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.invalid: dict[str, int] = {}
        self.counts: dict[str, int] = {}

    def drop(self, topic: str) -> None:
        with self._lock:
            self.invalid[topic] = self.invalid.get(topic, 0) + 1

    def add(self, name: str, k: int = 1) -> None:
        with self._lock:
            self.counts[name] = self.counts.get(name, 0) + k

    def message(self, role: str) -> StatsMsg:
        with self._lock:
            return StatsMsg(role, dict(self.invalid), dict(self.counts))


def bus_decoder(
    decode: Any, robots: int, keys: Any = None, check: Callable[[Any], None] | None = None
) -> Any:
    """A bus decoder ``(key, payload) -> message`` from a ``Msg.decode(data, robots)``.

    With ``keys`` (a :class:`~delayfleet.keys.Keys`), the message must name the robot of
    its key (``cmd/3`` carries robot 3): a peer cannot speak for another robot's key.
    With ``check``, the decoded message must pass it (``check(msg)`` raises WireError,
    e.g. :class:`~delayfleet.plausibility.Implausible`, else it is dropped): the
    plausibility bounds of :mod:`delayfleet.plausibility`. Only the fleet's bus decodes,
    so the simulator never pays for either.
    """

    def dec(key: str, data: bytes) -> Any:
        msg = decode(data, robots)
        if keys is not None and msg.robot != keys.index(key, 1):
            raise WireError(f"robot {msg.robot} on key {key}")
        if check is not None:
            check(msg)
        return msg

    return dec


def stats_decoder(robots: int, keys: Any) -> Any:
    """The decoder of ``stats/<role>``: the message's role must be its key's."""

    def dec(key: str, data: bytes) -> StatsMsg:
        msg = StatsMsg.decode(data, robots)
        if key != keys.stats(msg.role):
            raise WireError(f"role {msg.role} on key {key}")
        return msg

    return dec
