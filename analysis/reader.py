"""Read a delayfleet MCAP log into numpy arrays, recovering what a killed writer left.

:func:`read_log` opens a file; :func:`read_stream` takes any binary stream (tests use
BytesIO). A finished log is read through its summary. A log whose writer was killed has
no summary: ``make_reader(...).get_summary()`` fails or returns None, and the reader then
streams the file with ``NonSeekingReader.iter_messages(log_time_order=False)``, keeping
every message of every complete chunk until the truncated tail raises; the result says
so (:attr:`LogData.recovered`, :attr:`LogData.recovery_note`).

Shapes: T truth records, N robots, K control ticks of one robot, M messages.
Units: seconds since the run's t0 for every ``t``, metres, m/s, J/kg, milliseconds where a
name ends in ``_ms``, nanoseconds of the host clock where it ends in ``_ns``.
Non-finite values are stored as JSON null in the log and come back as NaN.
"""

from __future__ import annotations

import io
import math
from collections import defaultdict
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import numpy as np
from mcap.exceptions import InvalidMagic, McapError
from mcap.reader import NonSeekingReader, make_reader
from numpy.typing import NDArray

from delayfleet import channels, records
from delayfleet.errors import LogError, WireError

__all__ = [
    "Deliveries",
    "Diagnostics",
    "LinkEvents",
    "LogData",
    "Truth",
    "read_log",
    "read_stream",
]

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]
Str = NDArray[np.str_]


def _f64(values: Any, shape_tail: tuple[int, ...] = ()) -> F64:
    """A float array from nested JSON lists (null -> NaN); empty input gets ``(0, *shape_tail)``."""
    arr = np.array(values, dtype=np.float64)
    if arr.size == 0:
        return np.zeros((0, *shape_tail), dtype=np.float64)
    return arr


@dataclass(frozen=True)
class Truth:
    """``/world/truth`` as arrays, sorted by time.

    Attributes
    ----------
    t: (T,) record times [s].
    z: (T, N, 2) positions [m].
    x: (T, N, 2) velocities [m/s].
    energy: (T, N) H_i = 1/2 |x_i|^2 at the record [J/kg].
    energy_peak: (T, N) max H_i since the previous record [J/kg] (exact).
    theta: (T, N) headings [rad] of unicycles (their z is the axle centre, x its
        velocity), or None (double integrator, or a log without headings).
    """

    t: F64
    z: F64
    x: F64
    energy: F64
    energy_peak: F64
    theta: F64 | None = None

    @property
    def robots(self) -> int:
        return int(self.z.shape[1])


@dataclass(frozen=True)
class Diagnostics:
    """``/robot/<i>/diag`` of one robot as arrays, sorted by time.

    Attributes
    ----------
    t: (K,) tick times [s].
    tick: (K,) tick index.
    u_hat, u_t, u: (K, 2) nominal, filtered and applied input [m/s^2].
    sigma: (K,) damping injection [1/s].
    h: (K,) passivity budget [J/kg].
    energy: (K,) H at the tick [J/kg].
    constraint: (K,) filter constraint value at the solution.
    status: (K,) filter status (inactive | active | fallback_closed_form | infeasible).
    solve_time_us: (K,) time in the filter [us].
    neighbours: (K,) neighbours whose data entered u_hat.
    stale: (K,) neighbours listed as stale at the tick.
    tick_late_ms: (K,) lateness of the tick [ms] (run logs; NaN in sim logs).
    missed_ticks: (K,) cumulative missed ticks (run logs; -1 in sim logs).
    odom_age_ms: (K,) age of the odometry the tick used [ms] (run logs; NaN in sim logs).
    v, omega: (K,) unicycles' commanded speed [m/s] and turn rate [rad/s] (NaN: absent).
    saturated: (K,) unicycles: 1 where v or omega was clipped, 0 where not, -1: absent.
    heading_error: (K,) unicycles: heading vs virtual velocity [rad] (NaN: absent/none).
    neighbour_z: (K, N, 2) where the robot believed each robot was at the tick [m] (its
        ``neighbour_z``: the newest state held per neighbour); NaN for itself, for robots
        that are not its neighbours or not heard from yet, and in logs without the field.
    """

    t: F64
    tick: I64
    u_hat: F64
    u_t: F64
    u: F64
    sigma: F64
    h: F64
    energy: F64
    constraint: F64
    status: Str
    solve_time_us: F64
    neighbours: I64
    stale: I64
    tick_late_ms: F64
    missed_ticks: I64
    odom_age_ms: F64
    v: F64
    omega: F64
    saturated: I64
    heading_error: F64
    neighbour_z: F64 = field(default_factory=lambda: np.zeros((0, 0, 2)))

    def __len__(self) -> int:
        return int(self.t.shape[0])


@dataclass(frozen=True)
class Commands:
    """``/robot/<i>/cmd`` of one robot: what the world received.

    Attributes
    ----------
    t: (K,) run time of receipt [s]; tick: (K,) the agent's tick index.
    u: (K, 2) input [m/s^2]; damping: (K,) extra damping [1/s].
    age_ms: (K,) sender stamp to receipt by the world [ms].
    """

    t: F64
    tick: I64
    u: F64
    damping: F64
    age_ms: F64


@dataclass(frozen=True)
class Deliveries:
    """``/robot/<i>/delivery`` of one receiving robot, flattened per message.

    Attributes
    ----------
    t: (M,) agent tick at which the messages were taken [s].
    src: (M,) sending robot.
    delay_ms: (M,) sender stamp to delivery at this agent [ms].
    """

    t: F64
    src: I64
    delay_ms: F64


@dataclass(frozen=True)
class LinkEvents:
    """``/netem/events``: one row per message through the emulated network (the log holds
    them in batches, one MCAP message per relay batch).

    Attributes
    ----------
    src, dst, seq: (M,) link and per-link sequence number.
    sent_ns, scheduled_ns, released_ns: (M,) stamps [ns] (float; NaN when absent).
    lost: (M,) lost by the link model.
    """

    src: I64
    dst: I64
    seq: I64
    sent_ns: F64
    scheduled_ns: F64
    released_ns: F64
    lost: NDArray[np.bool_]


@dataclass
class LogData:
    """Everything the analysis uses from one log.

    Attributes
    ----------
    source: file name (or the name given to :func:`read_stream`).
    info: the ``/run/info`` message (mode, version, t0_ns, scenario dict, links).
    truth: ground truth arrays.
    diag: per robot id, its diagnostics (robots without diag records are absent).
    events: ``/events`` messages in time order.
    link_stats: the last ``/netem/link_stats`` message's ``links`` list, or None.
    clocks: the ``/run/clocks`` message's ``roles`` (role, offset_ms, rtt_ms), or None.
    deliveries: per receiving robot, its deliveries (empty dict when absent).
    link_events: ``/netem/events`` rows, or None.
    stats: per role, the counters of its last ``/stats`` message (empty when absent).
    commands: per robot, the number of ``/robot/<i>/cmd`` records.
    topics: message count per topic (as read).
    recovered: True if the log had no readable summary and was read by streaming its
        complete chunks (the writer was killed); messages of the cut tail are lost.
    recovery_note: what the recovery found, or None.
    run_info: the ``/run/info`` record, typed (:class:`~delayfleet.records.RunInfoRecord`).
    skipped: per topic, the records that failed validation against their record type
        (wrongly typed fields, inconsistent lengths) and were left out of the analysis.
    """

    source: str
    info: dict[str, Any]
    truth: Truth
    diag: dict[int, Diagnostics]
    events: list[dict[str, Any]]
    link_stats: list[dict[str, Any]] | None
    deliveries: dict[int, Deliveries] = field(default_factory=dict)
    link_events: LinkEvents | None = None
    stats: dict[str, dict[str, Any]] = field(default_factory=dict)
    commands: dict[int, int] = field(default_factory=dict)
    command_series: dict[int, Commands] = field(default_factory=dict)
    topics: dict[str, int] = field(default_factory=dict)
    recovered: bool = False
    recovery_note: str | None = None
    run_info: records.RunInfoRecord | None = None
    skipped: dict[str, int] = field(default_factory=dict)
    clocks: list[dict[str, Any]] | None = None

    @property
    def scenario(self) -> dict[str, Any]:
        sc = self.info.get("scenario")
        return sc if isinstance(sc, dict) else {}

    @property
    def robots(self) -> int:
        return self.truth.robots


# --------------------------------------------------------------------------- raw messages


@dataclass
class _Raw:
    """Decoded messages per topic, and how the read ended."""

    by_topic: dict[str, list[dict[str, Any]]] = field(default_factory=lambda: defaultdict(list))
    recovered: bool = False
    note: str | None = None


def _iter_raw(stream: IO[bytes], raw: _Raw) -> Iterator[tuple[str, bytes]]:
    """(topic, data) of every message; falls back to streaming when there is no summary."""
    summary = None
    why = "no summary section"
    try:
        reader = make_reader(stream)
        summary = reader.get_summary()
    except Exception as exc:  # any failure here means: read it the hard way
        why = f"summary unreadable: {type(exc).__name__}"
    if summary is not None:
        stream.seek(0)
        try:
            for _schema, channel, message in make_reader(stream).iter_messages(
                log_time_order=False
            ):
                if channel.message_encoding == "json":  # not the Foxglove scene channels
                    yield channel.topic, message.data
        except McapError as exc:
            raise LogError(f"corrupt MCAP data ({type(exc).__name__}: {exc})") from exc
        return
    stream.seek(0)
    got = 0
    try:
        for _schema, channel, message in NonSeekingReader(stream).iter_messages(
            log_time_order=False
        ):
            got += 1
            if channel.message_encoding == "json":  # not the Foxglove scene channels
                yield channel.topic, message.data
    except Exception as exc:  # the cut tail raises EndOfFile, or garbage in a partial record
        kind = type(exc).__name__
        raw.recovered = True
        raw.note = (
            f"no summary ({why}), the writer was killed: recovered {got} messages from "
            f"the complete chunks, the truncated tail was dropped ({kind})"
        )
        if isinstance(exc, InvalidMagic):
            raise LogError(f"not an MCAP file ({exc})") from exc
        if got == 0:
            raise LogError(
                f"no complete MCAP chunk: the writer stopped before its first chunk ({kind})"
            ) from exc
        return
    # streamed to the end without error: a file written without a summary, nothing lost
    raw.note = f"log has no summary ({why}); read by streaming, nothing lost"


def _decode_all(stream: IO[bytes]) -> _Raw:
    raw = _Raw()
    for topic, data in _iter_raw(stream, raw):
        try:
            msg = channels.decode(data)
        except (ValueError, UnicodeDecodeError):
            continue  # a record we cannot decode tells us nothing; the counts say how many
        if isinstance(msg, dict):
            raw.by_topic[topic].append(msg)
    return raw


# --------------------------------------------------------------------------- assembly


def _time_key(rec: Any) -> float:
    t = rec.t
    return t if isinstance(t, float) and math.isfinite(t) else 0.0


class _Valid:
    """The records of the log that pass their record type's validation (partial: absent
    fields are allowed, wrongly typed ones are not); the others are skipped and counted."""

    def __init__(self, raw: _Raw) -> None:
        self.topics = raw.by_topic
        self.skipped: dict[str, int] = {}

    def skip(self, topic: str, k: int = 1) -> None:
        self.skipped[topic] = self.skipped.get(topic, 0) + k

    def of(
        self, topic: str, robots: int | None, msgs: list[dict[str, Any]] | None = None
    ) -> list[tuple[dict[str, Any], Any]]:
        """(raw message, record) of every valid message of ``topic``, stable by ``t``."""
        cls = channels.record_for_topic(topic)
        out: list[tuple[dict[str, Any], Any]] = []
        for m in self.topics.get(topic, []) if msgs is None else msgs:
            try:
                out.append((m, cls.validate(m, robots, partial=True)))
            except WireError:
                self.skip(topic)
        return sorted(out, key=lambda p: _time_key(p[1]))


def _truth(valid: _Valid) -> Truth:
    recs: list[records.TruthRecord] = [r for _, r in valid.of(channels.TRUTH, None)]
    if not recs:
        raise LogError(f"no valid {channels.TRUTH} records")
    n = len(recs[0].z)
    keep = []
    for r in recs:
        if len(r.z) == n and all(
            len(v) in (0, n) for v in (r.x, r.energy, r.energy_peak, r.theta or ())
        ):
            keep.append(r)
        else:
            valid.skip(channels.TRUTH)
    k = len(keep)
    nan2 = ((math.nan, math.nan),) * n
    t = _f64([r.t for r in keep])
    z = _f64([r.z for r in keep], (n, 2)).reshape(k, n, 2)
    x = _f64([r.x or nan2 for r in keep], (n, 2)).reshape(k, n, 2)
    energy = _f64([r.energy or (math.nan,) * n for r in keep], (n,)).reshape(k, n)
    peak = _f64([r.energy_peak or (math.nan,) * n for r in keep], (n,)).reshape(k, n)
    theta = None
    if keep and all(r.theta for r in keep):
        theta = _f64([r.theta for r in keep], (n,)).reshape(k, n)
    return Truth(t, z, x, energy, peak, theta)


def _beliefs(recs: list[records.DiagRecord], n: int) -> F64:
    out = np.full((len(recs), n, 2), math.nan)
    for k, r in enumerate(recs):
        for j, p in (r.neighbour_z or {}).items():
            out[k, j] = p
    return out


def _diag(recs: list[records.DiagRecord], n: int) -> Diagnostics:
    c = records.columns(records.DiagRecord, recs)
    return Diagnostics(
        t=c["t"],
        tick=c["tick"],
        u_hat=c["u_hat"],
        u_t=c["u_t"],
        u=c["u"],
        sigma=c["sigma"],
        h=c["h"],
        energy=c["energy"],
        constraint=c["constraint"],
        status=c["status"],
        solve_time_us=c["solve_time_us"],
        neighbours=c["neighbours"],
        stale=np.array([len(r.stale_neighbours or ()) for r in recs], dtype=np.int64),
        tick_late_ms=c["tick_late_ms"],
        missed_ticks=c["missed_ticks"],
        odom_age_ms=c["odom_age_ms"],
        v=c["v"],
        omega=c["omega"],
        saturated=np.array(
            [-1 if r.saturated is None else int(r.saturated) for r in recs], dtype=np.int64
        ),
        heading_error=c["heading_error"],
        neighbour_z=_beliefs(recs, n),
    )


def _commands(valid: _Valid, topic: str, robots: int) -> Commands:
    recs = [r for _, r in valid.of(topic, robots)]
    return Commands(
        _f64([_time_key(r) for r in recs]),
        np.array([r.tick for r in recs], dtype=np.int64),
        np.array([r.u for r in recs], dtype=np.float64).reshape(len(recs), 2),
        _f64([r.damping for r in recs]),
        _f64([r.age_ms for r in recs]),
    )


def _deliveries(valid: _Valid, topic: str, robots: int) -> Deliveries:
    t: list[float] = []
    src: list[int] = []
    delay: list[float] = []
    for _, r in valid.of(topic, robots):
        if len(r.src) != len(r.delay_ms):
            valid.skip(topic)
            continue
        t.extend([_time_key(r)] * len(r.src))
        src.extend(r.src)
        delay.extend(r.delay_ms)
    return Deliveries(_f64(t), np.array(src, dtype=np.int64), _f64(delay))


_LINK_EVENT_KEYS = ("from", "to", "seq", "sent_ns", "scheduled_ns", "released_ns", "lost")


def _link_events(valid: _Valid, robots: int) -> LinkEvents:
    """Rows from ``/netem/events``: batch messages (one list per field, as the world
    records them) or one message per row."""
    topic = channels.LINK_EVENTS
    msgs = []
    for m in valid.topics.get(topic, []):
        if not isinstance(m.get("from"), list):  # one row per message: a batch of one
            m = {k: [m[k]] if k in _LINK_EVENT_KEYS and k in m else v for k, v in m.items()}
        msgs.append(m)
    rows: list[records.LinkEventsRecord] = []
    for _, r in valid.of(topic, robots, msgs):
        cols = (r.src, r.dst, r.seq, r.sent_ns, r.scheduled_ns, r.released_ns, r.lost)
        if len({len(c) for c in cols}) == 1:
            rows.append(r)
        else:
            valid.skip(topic)

    def ints(attr: str) -> I64:
        return np.array([v for r in rows for v in getattr(r, attr)], dtype=np.int64)

    def stamps(attr: str) -> F64:
        return _f64([v for r in rows for v in getattr(r, attr)])

    return LinkEvents(
        src=ints("src"),
        dst=ints("dst"),
        seq=ints("seq"),
        sent_ns=stamps("sent_ns"),
        scheduled_ns=stamps("scheduled_ns"),
        released_ns=stamps("released_ns"),
        lost=np.array([v for r in rows for v in r.lost], dtype=np.bool_),
    )


def _assemble(raw: _Raw, source: str) -> LogData:
    topics = raw.by_topic
    valid = _Valid(raw)
    lost = " (the log was recovered from a killed writer; it may have been lost)"
    extra = lost if raw.recovered else ""
    if not topics.get(channels.RUN_INFO):
        raise LogError(f"{source}: no {channels.RUN_INFO} message{extra}: not a delayfleet log?")
    infos = valid.of(channels.RUN_INFO, None)
    if not infos:
        raise LogError(f"{source}: the {channels.RUN_INFO} message is not valid")
    if not topics.get(channels.TRUTH):
        raise LogError(f"{source}: no {channels.TRUTH} records{extra}")
    try:
        truth = _truth(valid)
    except LogError as exc:
        raise LogError(f"{source}: {exc}") from None
    n = truth.robots
    diag: dict[int, Diagnostics] = {}
    deliveries: dict[int, Deliveries] = {}
    commands: dict[int, int] = {}
    command_series: dict[int, Commands] = {}
    for topic in list(topics):
        robot = channels.robot_of_topic(topic)
        if robot is None:
            continue
        if topic == channels.diag_topic(robot):
            recs = [r for _, r in valid.of(topic, n)]
            if recs:
                diag[robot] = _diag(recs, n)
        elif topic == channels.DELIVERY.format(i=robot):
            deliveries[robot] = _deliveries(valid, topic, n)
        elif topic == channels.cmd_topic(robot):
            commands[robot] = len(valid.of(topic, n))
            command_series[robot] = _commands(valid, topic, n)
    stats: dict[str, dict[str, Any]] = {}
    for m, r in valid.of(channels.STATS, None):
        if isinstance(m.get("counters"), dict):
            stats[r.role or "?"] = m["counters"]
    link_stats = None
    ls = valid.of(channels.LINK_STATS, n)
    if ls and isinstance(ls[-1][0].get("links"), list):
        link_stats = list(ls[-1][0]["links"])
    link_events = _link_events(valid, n) if topics.get(channels.LINK_EVENTS) else None
    clk = valid.of(channels.CLOCKS, n)
    clocks = (
        list(clk[-1][0]["roles"]) if clk and isinstance(clk[-1][0].get("roles"), list) else None
    )
    return LogData(
        source=source,
        info=infos[0][0],
        truth=truth,
        diag=dict(sorted(diag.items())),
        events=[m for m, _ in valid.of(channels.EVENTS, n)],
        link_stats=link_stats,
        deliveries=dict(sorted(deliveries.items())),
        link_events=link_events,
        stats=stats,
        commands=dict(sorted(commands.items())),
        command_series=dict(sorted(command_series.items())),
        topics={k: len(v) for k, v in sorted(topics.items())},
        recovered=raw.recovered,
        recovery_note=raw.note,
        run_info=infos[0][1],
        skipped=dict(sorted(valid.skipped.items())),
        clocks=clocks,
    )


def read_stream(stream: IO[bytes], source: str = "<stream>") -> LogData:
    """Read a delayfleet log from a binary stream (seekable; see :func:`read_log`).

    Raises
    ------
    LogError: the stream is not MCAP, or lacks ``/run/info`` or ``/world/truth``.
    """
    if not stream.seekable():
        stream = io.BytesIO(stream.read())
    try:
        raw = _decode_all(stream)
    except LogError as exc:
        raise LogError(f"{source}: {exc}") from None
    return _assemble(raw, source)


def read_log(path: str | Path) -> LogData:
    """Read a delayfleet MCAP log file.

    Parameters
    ----------
    path: the ``.mcap`` file (finished, or left by a killed writer).

    Raises
    ------
    LogError: the file is missing or unreadable, is not MCAP, or lacks ``/run/info`` or
        ``/world/truth``.
    """
    p = Path(path)
    if not p.exists():
        raise LogError(f"{p}: no such file")
    if not p.is_file():
        raise LogError(f"{p}: not a file")
    if p.stat().st_size == 0:
        raise LogError(
            f"{p}: empty file (0 bytes): nothing was written to it yet "
            "(a run that is still starting, or one that failed before its first record)"
        )
    try:
        with open(p, "rb") as f:
            return read_stream(f, str(p))
    except OSError as exc:
        raise LogError(f"{p}: cannot read: {exc.strerror or exc}") from None
