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
import json
from collections import defaultdict
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import numpy as np
from mcap.exceptions import InvalidMagic, McapError
from mcap.reader import NonSeekingReader, make_reader
from numpy.typing import NDArray

from delayfleet import channels
from delayfleet.errors import LogError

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
    """

    t: F64
    z: F64
    x: F64
    energy: F64
    energy_peak: F64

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

    def __len__(self) -> int:
        return int(self.t.shape[0])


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
    deliveries: per receiving robot, its deliveries (empty dict when absent).
    link_events: ``/netem/events`` rows, or None.
    stats: per role, the counters of its last ``/stats`` message (empty when absent).
    commands: per robot, the number of ``/robot/<i>/cmd`` records.
    topics: message count per topic (as read).
    recovered: True if the log had no readable summary and was read by streaming its
        complete chunks (the writer was killed); messages of the cut tail are lost.
    recovery_note: what the recovery found, or None.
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
    topics: dict[str, int] = field(default_factory=dict)
    recovered: bool = False
    recovery_note: str | None = None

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
            msg = json.loads(data)
        except (ValueError, UnicodeDecodeError):
            continue  # a record we cannot decode tells us nothing; the counts say how many
        if isinstance(msg, dict):
            raw.by_topic[topic].append(msg)
    return raw


# --------------------------------------------------------------------------- assembly


def _time_key(msg: dict[str, Any]) -> float:
    t = msg.get("t")
    return float(t) if isinstance(t, int | float) else 0.0


def _by_time(msgs: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Stable sort by ``t`` (a message without a numeric ``t`` sorts as t = 0)."""
    return sorted(msgs, key=_time_key)


def _truth(msgs: list[dict[str, Any]]) -> Truth:
    msgs = _by_time(msgs)
    n = len(msgs[0].get("z") or [])
    msgs = [m for m in msgs if len(m.get("z") or []) == n]
    t = _f64([m.get("t") for m in msgs])
    z = _f64([m["z"] for m in msgs], (n, 2)).reshape(len(msgs), n, 2)
    x = _f64([m.get("x") or [[None, None]] * n for m in msgs], (n, 2)).reshape(len(msgs), n, 2)
    energy = _f64([m.get("energy") or [None] * n for m in msgs], (n,)).reshape(len(msgs), n)
    peak = _f64([m.get("energy_peak") or [None] * n for m in msgs], (n,)).reshape(len(msgs), n)
    return Truth(t, z, x, energy, peak)


def _vec2(m: dict[str, Any], key: str) -> list[float | None]:
    v = m.get(key)
    return v if isinstance(v, list) and len(v) == 2 else [None, None]


def _diag(msgs: list[dict[str, Any]]) -> Diagnostics:
    msgs = _by_time(msgs)
    k = len(msgs)

    def col(key: str) -> F64:
        return _f64([m.get(key) for m in msgs])

    def vec(key: str) -> F64:
        return _f64([_vec2(m, key) for m in msgs], (2,)).reshape(k, 2)

    def ints(key: str, missing: int) -> I64:
        vals = [m.get(key) for m in msgs]
        return np.array([v if isinstance(v, int) else missing for v in vals], dtype=np.int64)

    return Diagnostics(
        t=col("t"),
        tick=ints("tick", -1),
        u_hat=vec("u_hat"),
        u_t=vec("u_t"),
        u=vec("u"),
        sigma=col("sigma"),
        h=col("h"),
        energy=col("energy"),
        constraint=col("constraint"),
        status=np.array([str(m.get("status", "")) for m in msgs], dtype=np.str_),
        solve_time_us=col("solve_time_us"),
        neighbours=ints("neighbours", -1),
        stale=np.array([len(m.get("stale_neighbours") or []) for m in msgs], dtype=np.int64),
        tick_late_ms=col("tick_late_ms"),
        missed_ticks=ints("missed_ticks", -1),
        odom_age_ms=col("odom_age_ms"),
    )


def _deliveries(msgs: list[dict[str, Any]]) -> Deliveries:
    t: list[float] = []
    src: list[int] = []
    delay: list[float | None] = []
    for m in _by_time(msgs):
        froms, delays = m.get("from") or [], m.get("delay_ms") or []
        if len(froms) != len(delays):
            continue
        for j, d in zip(froms, delays, strict=True):
            if isinstance(j, int):
                t.append(float(m.get("t") or 0.0))
                src.append(j)
                delay.append(d if isinstance(d, int | float) else None)
    return Deliveries(_f64(t), np.array(src, dtype=np.int64), _f64(delay))


def _link_events(msgs: list[dict[str, Any]]) -> LinkEvents:
    """Rows from ``/netem/events``: batch messages (one list per field, as the world
    records them) or one message per row."""
    keys = ("from", "to", "seq", "sent_ns", "scheduled_ns", "released_ns", "lost")
    cols: dict[str, list[Any]] = {k: [] for k in keys}
    for m in msgs:
        if isinstance(m.get("from"), list):
            n = len(m["from"])
            if all(isinstance(m.get(k), list) and len(m[k]) == n for k in keys):
                for k in keys:
                    cols[k].extend(m[k])
        else:
            for k in keys:
                cols[k].append(m.get(k))

    def ints(key: str) -> I64:
        return np.array([int(v or 0) for v in cols[key]], dtype=np.int64)

    return LinkEvents(
        src=ints("from"),
        dst=ints("to"),
        seq=ints("seq"),
        sent_ns=_f64(cols["sent_ns"]),
        scheduled_ns=_f64(cols["scheduled_ns"]),
        released_ns=_f64(cols["released_ns"]),
        lost=np.array([bool(v) for v in cols["lost"]], dtype=np.bool_),
    )


def _assemble(raw: _Raw, source: str) -> LogData:
    topics = raw.by_topic
    infos = topics.get(channels.RUN_INFO)
    lost = " (the log was recovered from a killed writer; it may have been lost)"
    extra = lost if raw.recovered else ""
    if not infos:
        raise LogError(f"{source}: no {channels.RUN_INFO} message{extra}: not a delayfleet log?")
    truth_msgs = topics.get(channels.TRUTH)
    if not truth_msgs:
        raise LogError(f"{source}: no {channels.TRUTH} records{extra}")
    truth = _truth(truth_msgs)
    diag: dict[int, Diagnostics] = {}
    deliveries: dict[int, Deliveries] = {}
    commands: dict[int, int] = {}
    for topic, msgs in topics.items():
        robot = channels.robot_of_topic(topic)
        if robot is None:
            continue
        if topic == channels.diag_topic(robot):
            diag[robot] = _diag(msgs)
        elif topic == channels.DELIVERY.format(i=robot):
            deliveries[robot] = _deliveries(msgs)
        elif topic == channels.cmd_topic(robot):
            commands[robot] = len(msgs)
    stats_msgs = topics.get(channels.STATS, [])
    stats: dict[str, dict[str, Any]] = {}
    for m in _by_time(stats_msgs):
        counters = m.get("counters")
        if isinstance(counters, dict):
            stats[str(m.get("role", "?"))] = counters
    link_stats_msgs = topics.get(channels.LINK_STATS)
    link_stats = None
    if link_stats_msgs:
        last = _by_time(link_stats_msgs)[-1].get("links")
        link_stats = [x for x in last if isinstance(x, dict)] if isinstance(last, list) else None
    link_event_msgs = topics.get(channels.LINK_EVENTS)
    return LogData(
        source=source,
        info=infos[0],
        truth=truth,
        diag=dict(sorted(diag.items())),
        events=_by_time(topics.get(channels.EVENTS, [])),
        link_stats=link_stats,
        deliveries=dict(sorted(deliveries.items())),
        link_events=_link_events(link_event_msgs) if link_event_msgs else None,
        stats=stats,
        commands=dict(sorted(commands.items())),
        topics={k: len(v) for k, v in sorted(topics.items())},
        recovered=raw.recovered,
        recovery_note=raw.note,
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
    try:
        with open(p, "rb") as f:
            return read_stream(f, str(p))
    except OSError as exc:
        raise LogError(f"{p}: cannot read: {exc.strerror or exc}") from None
