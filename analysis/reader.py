"""Read a delayfleet MCAP log into numpy arrays, recovering what a file cut short holds.

:func:`read_log` opens a file; :func:`read_stream` takes any binary stream (tests use
BytesIO). A finished log is read through its summary, chunk after chunk. A file that
ends before its summary (a writer that was killed or is still writing, or a copy cut short) has none:
``make_reader(...).get_summary()`` fails or returns None, and the reader then streams the
file record by record (each read by its own fields, as mcap's ``StreamReader`` reads it,
so that a damaged chunk is left out and the read goes on), keeping every
message of every complete chunk until the truncated tail raises; the result says so
(:attr:`LogData.recovered`, :attr:`LogData.recovery_note`: how many complete chunks were
recovered, in words, without the exception's class).

The read streams, one chunk at a time: each message is decoded, and every 512 records
of a record type (:data:`_BATCH`: the diagnostics of every robot together, from the last
few chunks) are validated at once into typed columns
(:meth:`~delayfleet.records.Record.decode_columns`, or record by record when a batch has
a record that does not validate, with the same result); the messages are then dropped
and only the columns of the fields the analysis uses are kept. Robot ids are checked
against the fleet size, known from the first truth record (the log is read again in the
rare case that the earliest truth record by time tells another). Memory: the arrays of
:class:`LogData` plus a few MB (docs/facts.md, "MCAP" and "CPython and glibc", say why
chunks are taken apart here, the garbage collector is off, and the mmap threshold
pinned).

Shapes: T truth records, N robots, K control ticks of one robot, M messages.
Units: seconds since the run's t0 for every ``t``, metres, m/s, J/kg, milliseconds where a
name ends in ``_ms``, nanoseconds of the host clock where it ends in ``_ns``.
Non-finite values are stored as JSON null in the log and come back as NaN.
"""

from __future__ import annotations

import contextlib
import ctypes
import dataclasses
import gc
import io
import math
import struct
from collections import defaultdict
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import numpy as np
import orjson
from mcap.data_stream import ReadDataStream
from mcap.exceptions import EndOfFile, InvalidMagic, McapError
from mcap.opcode import Opcode
from mcap.reader import make_reader
from mcap.records import Channel, Chunk, Message, Schema
from mcap.stream_reader import CRCValidationError, get_chunk_data_stream
from mcap.summary import Summary
from mcap.writer import MCAP0_MAGIC
from numpy.typing import NDArray

from delayfleet import channels, records
from delayfleet.errors import LogError, WireError
from delayfleet.records import Column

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
    status: (K,) filter status (inactive | active | fallback_closed_form | infeasible |
        numerical_failure).
    solve_time_us: (K,) time in the filter [us].
    solve_cpu_us: (K,) CPU time of the agent's thread in the filter [us] (NaN: logs of
        releases before it was recorded).
    neighbours: (K,) neighbours whose data entered u_hat.
    stale: (K,) neighbours listed as stale at the tick (never heard, or timed out).
    heard: (K,) neighbours heard from by the tick (held a state of: its ``neighbour_z``
        entries; 0 in every tick of a log without them).
    tick_late_ms: (K,) lateness of the tick [ms] (0 on the simulator's virtual clock; NaN:
        not recorded).
    missed_ticks: (K,) cumulative missed ticks (0 on the virtual clock; -1: not recorded).
    odom_age_ms: (K,) age of the odometry the tick used [ms] (0 in the simulator unless
        world.odom_latency_s or world.odom_rate_hz say otherwise; NaN: not recorded).
    v, omega: (K,) unicycles' commanded speed [m/s] and turn rate [rad/s] (NaN: absent).
    saturated: (K,) unicycles: 1 where v or omega was clipped, 0 where not, -1: absent.
    heading_error: (K,) unicycles: heading vs virtual velocity [rad] (NaN: absent/none).
    belief_ids: (J,) the robots this robot ever held a state of (its ``neighbour_z`` keys).
    belief_z: (K, J, 2) where it believed each of them was at the tick [m]; NaN where it
        held none (see :attr:`neighbour_z`).
    robots: N, the fleet size.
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
    solve_cpu_us: F64
    neighbours: I64
    stale: I64
    heard: I64
    tick_late_ms: F64
    missed_ticks: I64
    odom_age_ms: F64
    v: F64
    omega: F64
    saturated: I64
    heading_error: F64
    belief_ids: I64 = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    belief_z: F64 = field(default_factory=lambda: np.zeros((0, 0, 2)))
    robots: int = 0

    def __len__(self) -> int:
        return int(self.t.shape[0])

    @property
    def neighbour_z(self) -> F64:
        """(K, N, 2) where the robot believed each robot was at the tick [m] (its
        ``neighbour_z``: the newest state held per neighbour); NaN for itself, for robots
        that are not its neighbours or not heard from yet, and in logs without the field.
        Built on each call from :attr:`belief_z` (K x N x 2 floats: 1 GB for 48 robots over
        10 minutes, hence not kept)."""
        out = np.full((self.belief_z.shape[0], self.robots, 2), math.nan)
        out[:, self.belief_ids] = self.belief_z
        return out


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
    sent_ns: (M,) send stamps [ns] (integers, as the relay wrote them: a float64 of a
        host-clock stamp ~1.8e18 ns would be off by up to 128 ns, enough to put a message
        sent at a scripted event's boundary on the wrong side of it).
    scheduled_ns, released_ns: (M,) stamps [ns] (float; NaN when absent).
    lost: (M,) lost by the link model.
    """

    src: I64
    dst: I64
    seq: I64
    sent_ns: I64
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
    beliefs_recorded: whether any diagnostics record holds ``neighbour_z`` (the believed
        neighbour positions; empty where a robot has heard nobody yet): without it, a stale
        neighbour cannot be told as never heard or timed out.
    deliveries: per receiving robot, its deliveries (empty dict when absent).
    link_events: ``/netem/events`` rows, or None.
    stats: per role, the counters of its last ``/stats`` message (empty when absent).
    commands: per robot, the number of ``/robot/<i>/cmd`` records (the records themselves,
        as arrays, are ``command_series``).
    command_series: per robot, its commands as the world received them
        (:class:`Commands`: ``t``, ``tick``, ``u``, ``damping``, ``age_ms``).
    topics: message count per topic (as read).
    recovered: True if the log had no readable summary and was read by streaming its
        complete chunks (the file ends before its summary: a writer that was killed, or a
        copy cut short); messages of the cut tail are lost.
    recovery_note: what the recovery found, or None.
    damaged_chunks: chunks left out as damaged (a CRC that does not match, data that does
        not decompress, a header that does not parse; read by streaming, a record of a
        kind or size that has no place there): every record in them is
        missing, so counts that compare two streams (states offered and forwarded) do
        not hold.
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
    damaged_chunks: int = 0
    run_info: records.RunInfoRecord | None = None
    skipped: dict[str, int] = field(default_factory=dict)
    clocks: list[dict[str, Any]] | None = None
    beliefs_recorded: bool = True

    @property
    def scenario(self) -> dict[str, Any]:
        sc = self.info.get("scenario")
        return sc if isinstance(sc, dict) else {}

    @property
    def robots(self) -> int:
        return self.truth.robots


# --------------------------------------------------------------------------- raw messages

_U16 = struct.Struct("<H")
_U32 = struct.Struct("<I")
_HEAD = struct.Struct("<BQ")  # a record's opcode and length [bytes]
_MESSAGE, _CHANNEL, _SCHEMA = int(Opcode.MESSAGE), int(Opcode.CHANNEL), int(Opcode.SCHEMA)
_CHUNK, _FOOTER = int(Opcode.CHUNK), int(Opcode.FOOTER)
_MESSAGE_HEAD = 22
"""A message record's fields before its data: channel id (2 bytes), sequence (4), log
time (8), publish time (8) [bytes]."""


class _Messages:
    """Takes chunks apart into (topic, data) of their messages: what mcap's
    ``breakup_chunk`` reads, without a record object per message (that object is most of
    the cost of reading a log), and what ``NonSeekingReader`` checks (every message's
    channel, every channel's schema). ``topics``: channel id -> topic of a JSON channel,
    or None (the Foxglove scene channels: counted, not handed on)."""

    def __init__(self, summary: Summary | None = None) -> None:
        self.topics: dict[int, str | None] = {}
        self.schemas: set[int] = set()
        self.count = 0  # messages taken apart (of every channel)
        self.chunks = 0  # chunks read whole
        # set once a chunk was left out as damaged: it may have held the only record of a
        # channel (the writer puts each in one chunk), whose messages are then left out and
        # counted here instead of ending the read as an unknown channel would
        self.after_damage = False
        self.orphans = 0
        if summary is not None:
            self.schemas.update(summary.schemas)
            for ch in summary.channels.values():
                self.channel(ch)

    def channel(self, channel: Channel) -> McapError | None:
        """Register a channel; the error when its schema is unknown."""
        known = channel.schema_id == 0 or channel.schema_id in self.schemas
        if not known and not self.after_damage:  # (its schema may have been in it)
            return McapError(f"no schema record found with id {channel.schema_id}")
        self.topics[channel.id] = channel.topic if channel.message_encoding == "json" else None
        return None

    def message(self, channel_id: int, data: bytes) -> Iterator[tuple[str, bytes]]:
        """A message outside chunks."""
        topic = self.topics.get(channel_id, _UNKNOWN)
        if topic is _UNKNOWN:
            raise McapError(f"no channel record found with id {channel_id}")
        self.count += 1
        if topic is not None:
            yield topic, data

    def chunk(self, chunk: Chunk) -> Iterator[tuple[str, bytes]]:
        """The JSON messages of a chunk, in order, once the whole chunk is read. A bad
        record raises before any of them (as ``breakup_chunk``); a message of an unknown
        channel, or a channel of an unknown schema, after those before it. A channel id
        is read once (MCAP: a channel record repeated with its id is the same channel)."""
        try:  # the chunk's CRC checked: a flipped bit can decompress and parse, as lies
            stream, size = get_chunk_data_stream(chunk, validate_crc=True)
        except CRCValidationError as exc:
            raise DamagedChunk(f"its CRC does not match ({exc})") from exc
        except McapError:
            raise
        except Exception as exc:  # zstandard's or lz4's own error on corrupt data
            raise DamagedChunk(f"it does not decompress ({type(exc).__name__}: {exc})") from exc
        data = stream.read(size)
        out: list[tuple[str, bytes]] = []
        append = out.append
        topics = self.topics
        head, channel_of = _HEAD.unpack_from, _U16.unpack_from
        error: McapError | None = None
        count = pos = 0
        while pos < size:
            if pos + 9 > size:
                raise EndOfFile()
            opcode, length = head(data, pos)
            body = pos + 9
            pos = body + length
            if pos > size:
                raise EndOfFile()
            if opcode == _MESSAGE:
                if length < _MESSAGE_HEAD:
                    raise McapError(f"a message record of {length} bytes")
                topic = topics.get(channel_of(data, body)[0], _UNKNOWN)
                if topic is None:  # a scene message
                    count += 1
                elif topic is not _UNKNOWN:
                    count += 1
                    append((topic, data[body + _MESSAGE_HEAD : pos]))
                elif self.after_damage:
                    self.orphans += 1
                else:
                    error = McapError(
                        f"no channel record found with id {channel_of(data, body)[0]}"
                    )
                    break
            elif opcode == _CHANNEL:  # the writer repeats its channels in every chunk
                if channel_of(data, body)[0] not in topics:
                    error = self.channel(Channel.read(ReadDataStream(io.BytesIO(data[body:pos]))))
                    if error is not None:
                        break
            elif opcode == _SCHEMA:  # and the schemas: only their ids matter here
                self.schemas.add(channel_of(data, body)[0])
        self.count += count
        self.chunks += error is None
        yield from out
        if error is not None:
            raise error


_UNKNOWN: Any = object()


class DamagedChunk(McapError):
    """A chunk whose data is corrupt (its CRC does not match, or it does not decompress):
    none of its messages can be trusted."""


_Damage = tuple[int, int | None, int | None, str]
"""A damaged chunk: its number (from 1), its first and last message's log time [ns] (None:
not known, its header did not parse), why."""


def _summary_messages(
    stream: IO[bytes], summary: Summary, damaged: list[_Damage] | None = None
) -> Iterator[tuple[str, bytes]]:
    """(topic, data) of every JSON message of a finished log, chunk after chunk in the
    order of its chunk indexes (one chunk in memory at a time; mcap's ``iter_messages``
    reads every chunk before the first message, docs/facts.md). A damaged chunk
    (:class:`DamagedChunk`) is left out whole and said in ``damaged`` (one text per
    chunk); without that list it raises."""
    if not summary.chunk_indexes:  # messages outside chunks: as mcap's reader does
        stream.seek(0)
        yield from _streamed_messages(stream, _Messages())
        return
    messages = _Messages(summary)
    for k, index in enumerate(summary.chunk_indexes):
        stream.seek(index.chunk_start_offset + 1 + 8)  # past the opcode and the length
        try:
            yield from messages.chunk(_read_chunk(stream))
        except DamagedChunk as exc:  # raised before any of its messages is handed on
            if damaged is None:
                raise
            damaged.append((k + 1, index.message_start_time, index.message_end_time, str(exc)))


def _read_chunk(stream: IO[bytes]) -> Chunk:
    """The chunk record at the stream's position (past its opcode and length); DamagedChunk
    if it does not parse (a flipped bit in its compression name raised UnicodeDecodeError)."""
    try:
        chunk: Chunk = Chunk.read(ReadDataStream(stream))
    except Exception as exc:
        raise DamagedChunk(f"its record does not parse ({type(exc).__name__}: {exc})") from exc
    # not compared with the index: a flipped bit in the index would throw away a chunk
    # whose own data checks; a header field that is wrong but parses reads as the data it
    # frames (its CRC, checked when it is taken apart, says whether that is whole)
    return chunk


def _streamed_messages(
    stream: IO[bytes], messages: _Messages, damaged: list[_Damage] | None = None
) -> Iterator[tuple[str, bytes]]:
    """(topic, data) of every JSON message, streaming the file's records in order (as
    ``NonSeekingReader.iter_messages(log_time_order=False)`` does, with its checks); a
    chunk's messages come once the whole chunk has been read, so a cut chunk gives none.

    Records are read as mcap's ``StreamReader`` reads them: each by its own fields, then
    the padding its outer length gives. A damaged record is left out and said in
    ``damaged``, and the read goes on (without that list it raises): a chunk whose fields
    do not parse or whose data does not check (then the read resumes where its outer
    length ends), and a record of a kind that has no place there or whose size is not its
    kind's (a chunk's opcode flipped to a footer's read as the file's end, "nothing
    lost"). EndOfFile where the file ends; InvalidMagic for a file that is no MCAP."""
    magic = stream.read(len(MCAP0_MAGIC))
    if magic != MCAP0_MAGIC:
        if MCAP0_MAGIC.startswith(magic):
            raise EndOfFile()
        raise InvalidMagic(magic)
    here = stream.tell()
    size = stream.seek(0, io.SEEK_END)
    stream.seek(here)
    k = 0  # chunks (and records of a damaged kind) so far
    while True:
        prefix = stream.read(9)
        if len(prefix) < 9:
            raise EndOfFile()
        opcode, length = _HEAD.unpack(prefix)
        start = stream.tell()
        outer = start + length  # where its outer length says it ends
        if opcode == _CHUNK:
            k += 1
            first = last = None
            try:
                chunk = _read_chunk(stream)
                end = stream.tell()
                first, last = chunk.message_start_time, chunk.message_end_time
                if end > outer:  # its own records length says more than the outer one
                    chunk, end = _by_outer_length(chunk, start, length, end)
                yield from messages.chunk(chunk)  # its CRC checked first
                # the chunk checks by its own fields: where they end, if a record starts
                # there (its outer length may be the damaged one); else past the padding
                # the outer length gives, as StreamReader reads
                stream.seek(end if end == outer or _record_at(stream, end, size) else outer)
            except DamagedChunk as exc:
                if outer > size:  # it runs past the file's end: a cut, not damage
                    raise EndOfFile() from exc
                if damaged is None:
                    raise
                damaged.append((k, first, last, str(exc)))
                messages.after_damage = True
                stream.seek(outer)
            continue
        if outer > size:  # what the file holds ends inside it: cut
            raise EndOfFile()
        body = stream.read(length)
        problem = _record_problem(opcode, body)
        error: McapError | None = None
        if problem is None:
            try:
                if opcode == _MESSAGE:
                    record = Message.read(ReadDataStream(io.BytesIO(body)), len(body))
                    yield from messages.message(record.channel_id, record.data)
                elif opcode == _SCHEMA:
                    messages.schemas.add(Schema.read(ReadDataStream(io.BytesIO(body))).id)
                elif opcode == _CHANNEL:
                    error = messages.channel(Channel.read(ReadDataStream(io.BytesIO(body))))
            except McapError:
                raise  # (an unknown channel's message: as mcap's reader)
            except Exception as exc:  # a chunk's opcode flipped to a channel's, say
                problem = f"its record does not parse (opcode {opcode:#04x}: {type(exc).__name__})"
        if error is not None:
            raise error
        if problem is not None:
            if damaged is None:
                raise McapError(problem)
            k += 1
            damaged.append((k, None, None, problem))
            messages.after_damage = True
            continue
        if opcode == _FOOTER:
            if stream.read(len(MCAP0_MAGIC)) != MCAP0_MAGIC:
                raise EndOfFile()  # cut in its end magic
            return


def _by_outer_length(chunk: Chunk, start: int, length: int, end: int) -> tuple[Chunk, int]:
    """A chunk whose records length reaches past its outer length (``start + length``):
    one of the two is damaged. The chunk cut to the outer length, if its data checks so
    (a flipped high bit of the records length read the rest of the file as its data,
    which zstd ignores, and the read ended there); else as it is, to ``end``."""
    fixed = 8 + 8 + 8 + 4 + 4 + len(chunk.compression.encode()) + 8
    if 0 <= length - fixed <= len(chunk.data):
        cut = dataclasses.replace(chunk, data=chunk.data[: length - fixed])
        with contextlib.suppress(Exception):
            get_chunk_data_stream(cut, validate_crc=True)
            return cut, start + length
    return chunk, end


def _record_at(stream: IO[bytes], at: int, size: int) -> bool:
    """Whether a record of a kind MCAP has, whole in the file, starts at ``at``."""
    here = stream.tell()
    stream.seek(at)
    prefix = stream.read(9)
    stream.seek(here)
    if len(prefix) < 9:
        return at == size
    opcode, length = _HEAD.unpack(prefix)
    return opcode in _KINDS and at + 9 + length <= size


# a record's size by its kind, where it is fixed [bytes]: footer (summary start, summary
# offset start, CRC), summary offset (opcode, start, length), data end (CRC)
_FIXED_SIZE = {int(Opcode.FOOTER): 20, int(Opcode.SUMMARY_OFFSET): 17, int(Opcode.DATA_END): 4}
_KINDS = frozenset(int(o) for o in Opcode)


def _record_problem(opcode: int, body: bytes) -> str | None:
    """Why a record (not a chunk) read by streaming is damaged, or None: a kind MCAP does
    not have, a size its kind cannot have, or a message index whose array does not fill
    it (a chunk's opcode flipped to another kind, most likely: it is counted as a chunk)."""
    what = f"its record's kind is damaged (opcode {opcode:#04x}, {len(body)} bytes)"
    if opcode not in _KINDS:
        return what
    fixed = _FIXED_SIZE.get(opcode)
    if fixed is not None and len(body) != fixed:
        return what
    if opcode == int(Opcode.MESSAGE_INDEX):  # channel id, then (time, offset) pairs
        pairs = len(body) - 6
        if pairs < 0 or _U32.unpack_from(body, 2)[0] != pairs or pairs % 16:
            return what
    return None


def _iter_raw(stream: IO[bytes], raw: _Collect) -> Iterator[tuple[str, bytes]]:
    """(topic, data) of every JSON message; falls back to streaming when there is no
    summary."""
    summary = None
    try:
        reader = make_reader(stream)
        summary = reader.get_summary()
    except Exception:  # any failure here means: read it the hard way (summary stays None)
        pass
    damaged = raw.damaged
    if summary is not None:
        stream.seek(0)
        try:
            yield from _summary_messages(stream, summary, damaged)
        except McapError as exc:
            raise LogError(f"corrupt MCAP data ({type(exc).__name__}: {exc})") from exc
        if damaged:  # read without them, and said (a recovered log)
            raw.recovered = True
            raw.note = _damaged_note(damaged, len(summary.chunk_indexes), raw)
        return
    stream.seek(0)
    head = stream.read(len(MCAP0_MAGIC))
    if not head:
        raise LogError("empty (0 bytes): nothing was written to it yet")
    if not MCAP0_MAGIC.startswith(head):  # shorter than the magic or not: junk
        raise LogError(f"not an MCAP file (it starts with {head[:8]!r}, not {MCAP0_MAGIC!r})")
    stream.seek(0)
    messages = _Messages()
    try:
        yield from _streamed_messages(stream, messages, damaged)
    except Exception as exc:  # the cut tail raises EndOfFile, or garbage in a partial record
        if isinstance(exc, InvalidMagic):
            raise LogError(f"not an MCAP file ({exc})") from exc
        raw.recovered = True
        cut = _cut_short(exc, stream)
        raw.note = _recovery_note(messages, cut)
        if damaged:
            raw.note += "; " + _damaged_note(damaged, None, raw, messages.orphans)
        if messages.count == 0:
            also = f"; {_damaged_note(damaged, None, raw, messages.orphans)}" if damaged else ""
            raise LogError(f"no complete MCAP chunk: {_nothing(cut)}{also}") from exc
        return
    if damaged:
        raw.recovered = True
        raw.note = _damaged_note(damaged, None, raw, messages.orphans)
        return
    # streamed to the end without error: a file written without a summary, nothing lost
    raw.note = "the log has no summary section; read by streaming, nothing lost"


def _damaged_note(
    damaged: list[_Damage], total: int | None, raw: _Collect, orphans: int = 0
) -> str:
    """What was left out of a log with damaged chunks (``total``: its chunks, if known):
    the first one by its run time [s] when the log's t0 was read (its ``/run/info``, in
    the first chunk), else by its log times [ns]; ``orphans``: messages of later chunks
    whose channel's only record was in a damaged one (a read by streaming)."""
    n = len(damaged)
    of = "" if total is None else f" of {total}"
    k, first_ns, last_ns, why = damaged[0]
    t0 = _t0_read(raw)
    when = (
        "its times unknown"
        if first_ns is None or last_ns is None
        else f"log times {first_ns} to {last_ns} ns"
        if t0 is None
        else f"run time {(first_ns - t0) / 1e9:.3f} to {(last_ns - t0) / 1e9:.3f} s"
    )
    return (
        f"{n}{of} chunk{'' if n == 1 and total is None else 's'} damaged and left out with every message in "
        f"{'it' if n == 1 else 'them'} (the analysis has a gap there): chunk {k} ({when}): {why}"
        + ("; ..." if n > 1 else "")
        + (
            f"; {orphans} later messages of channels recorded only in "
            f"{'it' if n == 1 else 'them'} were left out too"
            if orphans
            else ""
        )
    )


def _t0_read(raw: _Collect) -> int | None:
    """The log's t0 [ns] from the ``/run/info`` read so far, if one holds an integer."""
    for info in raw.small.get(channels.RUN_INFO, ()):
        t0 = info.get("t0_ns")
        if type(t0) is int:
            return t0
    return None


_CUT_SHORT = "a writer that was killed or is still writing, or a copy cut short"


def _cut_short(exc: Exception, stream: IO[bytes]) -> bool:
    """Whether a read without the summary stopped because the file ended: mcap raises
    EndOfFile, or, when the end falls inside a record's fixed-size field, struct.error
    ("unpack requires a buffer of 8 bytes"; about one cut position in eight of a
    simulator log's tail) with nothing left to read."""
    if isinstance(exc, EndOfFile):
        return True
    try:
        return isinstance(exc, struct.error) and stream.read(1) == b""
    except (OSError, ValueError):
        return False


def _ending(cut: bool) -> str:
    """Where a read without the summary stopped, in words: the file's end, or a bad record."""
    if cut:
        return f"the file ends before its summary ({_CUT_SHORT})"
    return f"the file has an unreadable record before its summary ({_CUT_SHORT}?)"


def _nothing(cut: bool) -> str:
    """Why a read without the summary found no complete chunk, in words."""
    if cut:
        return f"the file ends before its first chunk does ({_CUT_SHORT})"
    return "an unreadable record comes before the end of the first chunk"


def _recovery_note(messages: _Messages, cut: bool) -> str:
    """What a read without the summary recovered: the complete chunks, and what was lost."""
    n = messages.chunks
    got = f"{n} complete chunk{'' if n == 1 else 's'} recovered ({messages.count} messages)"
    if n == 0:  # messages outside chunks
        got = f"{messages.count} messages recovered"
    return f"{_ending(cut)}: {got}; the rest of the file was dropped"


# --------------------------------------------------------------------------- columns

_BATCH = 512
"""Records of one topic validated at once [records]: the messages held per topic while
its batch fills (a few MB for diagnostics), and a per-batch cost spread over enough
records."""


def _time_keys(t: F64) -> F64:
    """The sort key of records by their ``t`` (NaN, an absent ``t``: 0)."""
    return np.where(np.isfinite(t), t, 0.0)


def _offsets(lengths: I64) -> I64:
    """(K,) where each record's entries start in a list column's values."""
    return np.cumsum(lengths) - lengths


def _entries(lengths: I64, rows: I64) -> I64:
    """The entries (positions in a list column's values) of ``rows``, in their order."""
    sel = lengths[rows]
    return np.repeat(_offsets(lengths)[rows] - _offsets(sel), sel) + np.arange(int(sel.sum()))


def _take(cols: dict[str, Column], rows: I64) -> dict[str, Column]:
    """The records ``rows`` (K',) of columns, in that order (in place: each column is
    replaced as soon as its copy is made, so at most one is held twice)."""
    for name, c in cols.items():
        if c.lengths is None:
            cols[name] = Column(c.values[rows])
            continue
        at = _entries(c.lengths, rows)
        keys = None if c.keys is None else c.keys[at]
        values = c.values[at] if len(c.values) else c.values  # empty: lengths only
        cols[name] = Column(values, c.lengths[rows], keys)
    return cols


_BLOCK_BYTES = 1 << 20
"""The blocks a growing column is written into [bytes]: above malloc's mmap threshold (128
KiB), so each comes from the OS and goes back to it whole. (Columns kept as many small
batch arrays on the heap held on to that memory after being joined: the peak RSS was
twice the data.)"""


class _Array:
    """A growing array (a field's values, lengths or keys), written batch after batch
    into blocks of :data:`_BLOCK_BYTES` (pages not written yet cost no memory), joined by
    :meth:`join`."""

    def __init__(self, store: type[np.integer] | None = None) -> None:
        self._blocks: list[NDArray[Any]] = []
        self._used = 0  # entries written into the last block
        self._size = 0  # entries in all
        self._like: NDArray[Any] | None = None  # dtype and trailing shape of the array
        self._store = store  # the blocks' dtype, when narrower (counts, robot ids)

    def add(self, a: NDArray[Any]) -> None:
        if self._like is None:
            self._like = a[:0]
        at = 0
        while at < len(a):
            if not self._blocks or self._used == len(self._blocks[-1]):
                dtype = np.dtype(self._store or a.dtype)
                per = max(1, dtype.itemsize * int(np.prod(a.shape[1:])))
                self._blocks.append(np.empty((_BLOCK_BYTES // per + 1, *a.shape[1:]), dtype))
                self._used = 0
            block = self._blocks[-1]
            n = min(len(a) - at, len(block) - self._used)
            block[self._used : self._used + n] = a[at : at + n]
            self._used += n
            at += n
        self._size += len(a)

    def join(self) -> NDArray[Any]:
        """The whole array; the blocks are freed one by one as they are copied."""
        assert self._like is not None
        out = np.empty((self._size, *self._like.shape[1:]), self._like.dtype)
        at = 0
        blocks, self._blocks = self._blocks, []
        while blocks:
            block = blocks.pop(0)
            n = self._used if not blocks else len(block)
            out[at : at + n] = block[:n]
            at += n
            del block
        return out


class _Strings:
    """A growing array of strings, kept as codes into the distinct ones (a filter status
    per tick: a few distinct words)."""

    def __init__(self) -> None:
        self._words: dict[str, int] = {}
        self._codes = _Array()

    def add(self, a: NDArray[np.str_]) -> None:
        distinct, inverse = np.unique(a, return_inverse=True)
        code = [self._words.setdefault(str(w), len(self._words)) for w in distinct]
        self._codes.add(np.array(code, dtype=np.int32)[inverse.reshape(-1)])

    def join(self) -> Str:
        words: Str = np.array(list(self._words), dtype=np.str_)
        out: Str = words[self._codes.join()]
        return out


class _Growing:
    """A growing :class:`~delayfleet.records.Column`: its values, lengths and keys
    (``lengths_only``: the values of a list are checked and dropped). Lengths (at most
    2^20), map keys and ``ids`` (robot ids: below the fleet size) are held as int32 until
    joined."""

    def __init__(self, lengths_only: bool = False, ids: bool = False) -> None:
        self.lengths_only = lengths_only
        self.ids = ids
        self.values: _Array | _Strings | None = None
        self.lengths: _Array | None = None
        self.keys: _Array | None = None

    def add(self, c: Column) -> None:
        if self.values is None:
            strings = c.values.dtype.kind == "U"
            self.values = _Strings() if strings else _Array(np.int32 if self.ids else None)
            self.lengths = None if c.lengths is None else _Array(np.int32)
            self.keys = None if c.keys is None else _Array(np.int32)
        if not self.lengths_only:
            self.values.add(c.values)
        if self.lengths is not None and c.lengths is not None:
            self.lengths.add(c.lengths)
        if self.keys is not None and c.keys is not None:
            self.keys.add(c.keys)

    def join(self) -> Column:
        assert self.values is not None
        values = np.zeros(0) if self.lengths_only else self.values.join()
        lengths = None if self.lengths is None else self.lengths.join()
        return Column(values, lengths, None if self.keys is None else self.keys.join())


class _Table:
    """The valid records of one record type as columns of the fields in ``keep``, with
    the topic of each (the diagnostics of every robot in one table), filled batch by
    batch as the messages stream by: a batch holds the messages of the last few chunks,
    still in the CPU's caches when they are validated. Robot ids are checked against
    the fleet size (``raw.robots``): a batch waits until it is known (``waits``)."""

    def __init__(
        self,
        record: type[records.Record],
        keep: tuple[str, ...],
        raw: _Collect,
        prepare: Callable[[dict[str, Any]], dict[str, Any]] | None = None,
        waits: bool = True,
        seen: str | None = None,
    ) -> None:
        """``seen``: a key whose presence in any record :attr:`seen_any` says (a field
        that is present but empty in every record is not the same as one never written)."""
        self.cls = record
        self.seen = seen
        self.seen_any = False
        self.keep = ("t", *keep)
        self.raw = raw
        self.prepare = prepare
        self.waits = waits
        self.topics: list[str] = []  # by index
        self.pending: list[dict[str, Any]] = []
        self.owners: list[int] = []  # the topic index of each pending message
        ids = record.robot_id_fields()
        self._columns = {name: _Growing(name in _LENGTHS_ONLY, name in ids) for name in self.keep}
        self._owner = _Array()
        self._flushed = False

    def route(self, topic: str) -> tuple[list[dict[str, Any]], list[int], int, _Table]:
        """Where a message of ``topic`` goes: (batch, its topics, the topic's index, the
        table)."""
        self.topics.append(topic)
        return self.pending, self.owners, len(self.topics) - 1, self

    def flush(self) -> None:
        """Validate the pending batch into columns, once the fleet size is known."""
        robots = self.raw.robots
        if robots is None and self.waits:
            return
        batch, owners = list(self.pending), list(self.owners)
        self.pending.clear()
        self.owners.clear()
        if self.seen is not None and not self.seen_any:  # stops at the first that has it
            key = self.seen
            self.seen_any = any(key in m for m in batch)
        if self.prepare is not None:
            batch = [self.prepare(m) for m in batch]
        cols = self.cls.decode_columns(batch, robots, self.keep)
        if cols is None:  # some record does not validate: one by one
            recs, valid = [], []
            for m, owner in zip(batch, owners, strict=True):
                try:
                    recs.append(self.cls.validate(m, robots, partial=True))
                    valid.append(owner)
                except WireError:
                    self.raw.skip(self.topics[owner])
            cols, owners = self.cls.record_columns(recs, self.keep), valid
        for name, column in self._columns.items():
            column.add(cols[name])
        self._owner.add(np.array(owners, dtype=np.int32))
        self._flushed = True

    def rows(self) -> dict[str, dict[str, Column]]:
        """Per topic, its valid records, stable by ``t``; the table is emptied."""
        if self.pending or not self._flushed:
            self.flush()
        cols: dict[str, Column] = {}
        columns, self._columns = self._columns, {}
        for name in list(columns):
            cols[name] = columns.pop(name).join()
        owner = self._owner.join()
        keys = _time_keys(cols["t"].values)
        order = (
            np.lexsort((keys, owner)) if len(self.topics) > 1 else np.argsort(keys, kind="stable")
        )
        if np.any(order != np.arange(order.size)):
            cols = _take(cols, order)
            owner = owner[order]
        ends = {n: np.cumsum(c.lengths) for n, c in cols.items() if c.lengths is not None}
        bounds = np.searchsorted(owner, np.arange(len(self.topics) + 1))
        return {
            topic: _rows(cols, ends, int(bounds[i]), int(bounds[i + 1]))
            for i, topic in enumerate(self.topics)
        }


def _rows(cols: dict[str, Column], ends: dict[str, I64], a: int, b: int) -> dict[str, Column]:
    """The records [a, b) of columns (views); ``ends``: per list column, where each
    record's entries end."""
    out: dict[str, Column] = {}
    for name, c in cols.items():
        if c.lengths is None:
            out[name] = Column(c.values[a:b])
            continue
        lo = int(ends[name][a - 1]) if a else 0
        hi = int(ends[name][b - 1]) if b else 0
        keys = None if c.keys is None else c.keys[lo:hi]
        out[name] = Column(c.values[lo:hi], c.lengths[a:b], keys)
    return out


_LINK_EVENT_KEYS = ("from", "to", "seq", "sent_ns", "scheduled_ns", "released_ns", "lost")
_LINK_EVENT_FIELDS = ("src", "dst", "seq", "sent_ns", "scheduled_ns", "released_ns", "lost")
_TRUTH_FIELDS = ("z", "x", "energy", "energy_peak", "theta")


def _link_event_batch(m: dict[str, Any]) -> dict[str, Any]:
    """``/netem/events`` as batches: a message of one row becomes a batch of one."""
    if isinstance(m.get("from"), list):
        return m
    return {k: [m[k]] if k in _LINK_EVENT_KEYS and k in m else v for k, v in m.items()}


_DIAG_FIELDS = (
    *("tick", "u_hat", "u_t", "u", "sigma", "h", "energy", "constraint", "status"),
    *("solve_time_us", "solve_cpu_us", "neighbours", "stale_neighbours", "tick_late_ms"),
    "missed_ticks",
    *("odom_age_ms", "v", "omega", "saturated", "heading_error", "neighbour_z"),
)
_LENGTHS_ONLY = ("stale_neighbours",)
"""List fields of which the analysis uses only the length."""
_SMALL = (channels.RUN_INFO, channels.EVENTS, channels.STATS, channels.LINK_STATS, channels.CLOCKS)
"""Topics of a few messages, kept whole and validated at the end."""


class _WrongSize(Exception):
    """The fleet size the batches were checked against was not the log's: read again."""

    def __init__(self, robots: int) -> None:
        super().__init__(robots)
        self.robots = robots


_Route = tuple[list[dict[str, Any]], list[int], int, _Table] | list[dict[str, Any]] | None


class _Collect:
    """What the read keeps of the messages as they stream by: the count per topic, the
    messages of the small topics, columns of the others; and how the read ended.

    ``robots``: the fleet size robot ids are checked against: given, or that of the first
    valid truth record in the file (the log's is that of the earliest by ``t``: when the
    two differ, the log is read again with the right one, :class:`_WrongSize`)."""

    def __init__(self, robots: int | None = None) -> None:
        self.counts: dict[str, int] = {}
        self.small: dict[str, list[dict[str, Any]]] = defaultdict(list)
        self.skipped: dict[str, int] = {}
        self.recovered = False
        self.note: str | None = None
        self.damaged: list[_Damage] = []  # chunks left out as damaged
        self.robots = robots
        self.routes: dict[str, _Route] = {}
        self.truth = _Table(records.TruthRecord, _TRUTH_FIELDS, self, waits=False)
        self.link_events = _Table(
            records.LinkEventsRecord, _LINK_EVENT_FIELDS, self, _link_event_batch
        )
        self.diag = _Table(records.DiagRecord, _DIAG_FIELDS, self, seen="neighbour_z")
        self.deliveries = _Table(records.DeliveryRecord, ("src", "delay_ms"), self)
        self.commands = _Table(records.CommandRecord, ("tick", "u", "damping", "age_ms"), self)
        self.tables = (self.truth, self.link_events, self.diag, self.deliveries, self.commands)

    def skip(self, topic: str, k: int = 1) -> None:
        if k:
            self.skipped[topic] = self.skipped.get(topic, 0) + k

    def size_from(self, msg: dict[str, Any]) -> None:
        """The fleet size from a truth record, if it is valid; the batches that waited
        for it are validated."""
        try:
            self.robots = len(records.TruthRecord.validate(msg, None, partial=True).z)
        except WireError:
            return
        for table in self.tables:
            if len(table.pending) >= _BATCH:
                table.flush()

    def route(self, topic: str) -> _Route:
        """Where the messages of ``topic`` go (a small topic's list, a table's batch, or
        None: counted only), decided at its first message."""
        route: _Route = None
        robot = channels.robot_of_topic(topic)
        if topic in _SMALL:
            route = self.small[topic]
        elif topic == channels.TRUTH:
            route = self.truth.route(topic)
        elif topic == channels.LINK_EVENTS:
            route = self.link_events.route(topic)
        elif robot is not None and topic == channels.diag_topic(robot):
            route = self.diag.route(topic)
        elif robot is not None and topic == channels.DELIVERY.format(i=robot):
            route = self.deliveries.route(topic)
        elif robot is not None and topic == channels.cmd_topic(robot):
            route = self.commands.route(topic)
        self.routes[topic] = route  # None: counted only (edge errors, unknown topics)
        return route


@contextlib.contextmanager
def _no_gc() -> Iterator[None]:
    """The cyclic garbage collector off: decoded messages hold no cycles, and with it on,
    collections triggered by their allocations took half of the time of a read."""
    was = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if was:
            gc.enable()


def _decode(data: bytes) -> Any:
    """channels.decode, or _UNKNOWN for what does not decode (it tells nothing: the counts
    say how many records were read)."""
    try:
        return channels.decode(data)
    except (ValueError, UnicodeDecodeError):
        return _UNKNOWN


def _decode_all(stream: IO[bytes], robots: int | None = None) -> _Collect:
    """Every JSON message decoded and handed to its record type's batch (the loop of a
    read: kept lean, a few hundred ns per message beside the JSON decoding)."""
    raw = _Collect(robots)
    counts, routes = raw.counts, raw.routes
    loads, loads_error = orjson.loads, orjson.JSONDecodeError
    waiting = robots is None  # for the fleet size, from the first valid truth record
    with _no_gc():
        for topic, data in _iter_raw(stream, raw):
            try:
                msg = loads(data)
            except loads_error:  # e.g. a NaN literal: through channels.decode
                msg = _decode(data)
            if type(msg) is not dict:
                continue
            counts[topic] = counts.get(topic, 0) + 1
            route = routes[topic] if topic in routes else raw.route(topic)
            if route is None:
                continue
            if isinstance(route, list):  # a small topic
                route.append(msg)
                continue
            pending, owners, index, table = route
            pending.append(msg)
            owners.append(index)
            if waiting and topic == channels.TRUTH:
                raw.size_from(msg)
                waiting = raw.robots is None
            if len(pending) >= _BATCH:
                table.flush()
    return raw


# --------------------------------------------------------------------------- assembly


def _time_key(rec: Any) -> float:
    t = rec.t
    return t if isinstance(t, float) and math.isfinite(t) else 0.0


class _Valid:
    """The records of the small topics that pass their record type's validation (partial:
    absent fields are allowed, wrongly typed ones are not); the others are skipped and
    counted."""

    def __init__(self, raw: _Collect) -> None:
        self.topics = raw.small
        self.skip = raw.skip

    def of(self, topic: str, robots: int | None) -> list[tuple[dict[str, Any], Any]]:
        """(raw message, record) of every valid message of ``topic``, stable by ``t``."""
        cls = channels.record_for_topic(topic)
        out: list[tuple[dict[str, Any], Any]] = []
        for m in self.topics.get(topic, []):
            try:
                out.append((m, cls.validate(m, robots, partial=True)))
            except WireError:
                self.skip(topic)
        return sorted(out, key=lambda p: _time_key(p[1]))


def _per_record(c: Column, k: int, tail: tuple[int, ...]) -> F64:
    """(k, *tail) of a list column whose records have all or none of their entries; NaN
    for those with none."""
    if c.lengths is not None and np.all(c.lengths > 0):
        return c.values.reshape(k, *tail)
    out = np.full((k, *tail), math.nan)
    if c.lengths is not None:
        out[c.lengths > 0] = c.values.reshape(-1, *tail)
    return out


def _truth(table: _Table, skip: Callable[[str, int], None]) -> Truth:
    c = table.rows()[channels.TRUTH]
    if not c["t"].values.size:
        raise LogError(f"no valid {channels.TRUTH} records")
    lengths = {name: col.lengths for name, col in c.items() if col.lengths is not None}
    n = int(lengths["z"][0])
    keep = lengths["z"] == n
    for name in ("x", "energy", "energy_peak", "theta"):
        keep &= (lengths[name] == 0) | (lengths[name] == n)
    if not keep.all():
        skip(channels.TRUTH, int(np.count_nonzero(~keep)))
        c = _take(c, np.flatnonzero(keep))
    k = int(c["t"].values.size)
    theta = None
    if k and np.all(lengths["theta"][keep] > 0):
        theta = c["theta"].values.reshape(k, n)
    return Truth(
        c["t"].values,
        c["z"].values.reshape(k, n, 2),
        _per_record(c["x"], k, (n, 2)),
        _per_record(c["energy"], k, (n,)),
        _per_record(c["energy_peak"], k, (n,)),
        theta,
    )


def _beliefs(c: Column, k: int) -> tuple[I64, F64]:
    """The robots a robot held states of (J,), and its beliefs (k, J, 2) [m] (NaN: none)."""
    assert c.keys is not None and c.lengths is not None
    ids = np.unique(c.keys)
    out = np.full((k, ids.size, 2), math.nan)
    out[np.repeat(np.arange(k), c.lengths), np.searchsorted(ids, c.keys)] = c.values
    return ids, out


def _diag(c: dict[str, Column], n: int) -> Diagnostics:
    v = {name: col.values for name, col in c.items()}
    stale = c["stale_neighbours"].lengths
    heard = c["neighbour_z"].lengths
    assert heard is not None
    assert stale is not None
    ids, beliefs = _beliefs(c["neighbour_z"], int(v["t"].size))
    return Diagnostics(
        t=v["t"],
        tick=v["tick"],
        u_hat=v["u_hat"],
        u_t=v["u_t"],
        u=v["u"],
        sigma=v["sigma"],
        h=v["h"],
        energy=v["energy"],
        constraint=v["constraint"],
        status=v["status"],
        solve_time_us=v["solve_time_us"],
        solve_cpu_us=v["solve_cpu_us"],
        neighbours=v["neighbours"],
        stale=stale,
        heard=heard,
        tick_late_ms=v["tick_late_ms"],
        missed_ticks=v["missed_ticks"],
        odom_age_ms=v["odom_age_ms"],
        v=v["v"],
        omega=v["omega"],
        saturated=v["saturated"].astype(np.int64),
        heading_error=v["heading_error"],
        belief_ids=ids,
        belief_z=beliefs,
        robots=n,
    )


def _commands(c: dict[str, Column]) -> Commands:
    return Commands(
        _time_keys(c["t"].values),
        c["tick"].values,
        c["u"].values,
        c["damping"].values,
        c["age_ms"].values,
    )


def _consistent(
    c: dict[str, Column], names: tuple[str, ...], topic: str, skip: Callable[[str, int], None]
) -> dict[str, Column]:
    """The records whose lists ``names`` are all of one length; the others are skipped."""
    lengths = [c[name].lengths for name in names]
    same = np.ones(c["t"].values.size, dtype=bool)
    for ln in lengths[1:]:
        same &= ln == lengths[0]
    if same.all():
        return c
    skip(topic, int(np.count_nonzero(~same)))
    return _take(c, np.flatnonzero(same))


def _deliveries(c: dict[str, Column], topic: str, skip: Callable[[str, int], None]) -> Deliveries:
    c = _consistent(c, ("src", "delay_ms"), topic, skip)
    lengths = c["src"].lengths
    assert lengths is not None
    return Deliveries(
        np.repeat(_time_keys(c["t"].values), lengths), c["src"].values, c["delay_ms"].values
    )


def _link_events(c: dict[str, Column], skip: Callable[[str, int], None]) -> LinkEvents:
    """Rows from ``/netem/events``: batch messages (one list per field, as the world
    records them) or one message per row."""
    names = ("src", "dst", "seq", "sent_ns", "scheduled_ns", "released_ns", "lost")
    c = _consistent(c, names, channels.LINK_EVENTS, skip)
    return LinkEvents(
        src=c["src"].values,
        dst=c["dst"].values,
        seq=c["seq"].values,
        sent_ns=c["sent_ns"].values.astype(np.int64),
        scheduled_ns=c["scheduled_ns"].values,
        released_ns=c["released_ns"].values,
        lost=c["lost"].values.astype(np.bool_),
    )


def _robot_tables(
    raw: _Collect, n: int
) -> tuple[dict[int, Diagnostics], dict[int, Deliveries], dict[int, Commands]]:
    """Diagnostics, deliveries and commands per robot (each table emptied as it is used)."""
    diag: dict[int, Diagnostics] = {}
    for topic, c in raw.diag.rows().items():
        if c["t"].values.size:
            diag[_robot(topic)] = _diag(c, n)
    deliveries = {
        _robot(topic): _deliveries(c, topic, raw.skip) for topic, c in raw.deliveries.rows().items()
    }
    command_series = {_robot(topic): _commands(c) for topic, c in raw.commands.rows().items()}
    return diag, deliveries, command_series


def _robot(topic: str) -> int:
    robot = channels.robot_of_topic(topic)
    assert robot is not None
    return robot


def _assemble(raw: _Collect, source: str) -> LogData:
    counts = raw.counts
    valid = _Valid(raw)
    lost = " (the file was cut short: it may have been in the part that was lost)"
    if raw.damaged:  # not cut: damaged
        lost = f" (it may have been in a damaged chunk: {raw.note})"
    extra = lost if raw.recovered else ""
    if not counts.get(channels.RUN_INFO):
        raise LogError(f"{source}: no {channels.RUN_INFO} message{extra}: not a delayfleet log?")
    infos = valid.of(channels.RUN_INFO, None)
    if not infos:
        raise LogError(f"{source}: the {channels.RUN_INFO} message is not valid")
    if not counts.get(channels.TRUTH):
        raise LogError(f"{source}: no {channels.TRUTH} records{extra}")
    try:
        truth = _truth(raw.truth, raw.skip)
    except LogError as exc:
        raise LogError(f"{source}: {exc}") from None
    n = truth.robots
    if raw.robots != n:
        raise _WrongSize(n)
    diag, deliveries, command_series = _robot_tables(raw, n)
    stats: dict[str, dict[str, Any]] = {}
    for m, r in valid.of(channels.STATS, None):
        if isinstance(m.get("counters"), dict):
            stats[r.role or "?"] = m["counters"]
    link_stats = None
    ls = valid.of(channels.LINK_STATS, n)
    if ls and isinstance(ls[-1][0].get("links"), list):
        link_stats = list(ls[-1][0]["links"])
    link_events = None
    if counts.get(channels.LINK_EVENTS):
        link_events = _link_events(raw.link_events.rows()[channels.LINK_EVENTS], raw.skip)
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
        commands={r: len(c.t) for r, c in sorted(command_series.items())},
        command_series=dict(sorted(command_series.items())),
        topics=dict(sorted(counts.items())),
        recovered=raw.recovered,
        recovery_note=raw.note,
        damaged_chunks=len(raw.damaged),
        run_info=infos[0][1],
        skipped=dict(sorted(raw.skipped.items())),
        clocks=clocks,
        beliefs_recorded=raw.diag.seen_any,
    )


_M_MMAP_THRESHOLD = -3  # glibc's mallopt parameter
_MMAP_THRESHOLD_BYTES = 128 << 10  # glibc's default


def _pin_mmap_threshold() -> None:
    """Keep glibc's mmap threshold at its default (docs/facts.md, "CPython and glibc"): freeing a large
    temporary array raises it, the column blocks then come from the heap, and the heap
    kept their memory after they were joined (peak RSS twice the data). Where there is no
    glibc, nothing is done."""
    with contextlib.suppress(OSError, AttributeError):
        ctypes.CDLL(None).mallopt(_M_MMAP_THRESHOLD, _MMAP_THRESHOLD_BYTES)


def read_stream(stream: IO[bytes], source: str = "<stream>") -> LogData:
    """Read a delayfleet log from a binary stream (seekable; see :func:`read_log`).

    Raises
    ------
    LogError: the stream is not MCAP, or lacks ``/run/info`` or ``/world/truth``.
    """
    if not stream.seekable():
        stream = io.BytesIO(stream.read())
    _pin_mmap_threshold()
    robots = None
    while True:
        stream.seek(0)
        try:
            raw = _decode_all(stream, robots)
        except LogError as exc:
            raise LogError(f"{source}: {exc}") from None
        try:
            return _assemble(raw, source)
        except _WrongSize as exc:  # at most once: the second read is given the size
            assert robots is None
            robots = exc.robots


def read_log(path: str | Path) -> LogData:
    """Read a delayfleet MCAP log file.

    Parameters
    ----------
    path: the ``.mcap`` file (finished, or cut short: a killed writer, a partial copy).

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
