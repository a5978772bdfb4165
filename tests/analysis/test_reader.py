"""MCAP round trip through the Recorder, crash recovery, and the reader's errors."""

from __future__ import annotations

import dataclasses
import errno
import io
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from mcap.reader import make_reader

from delayfleet import channels, records
from delayfleet.analysis import reader
from delayfleet.analysis.reader import LogData, read_log, read_stream
from delayfleet.analysis.report import analyze, format_summary
from delayfleet.errors import LogError, LogWriteError
from delayfleet.launch.sim import SimFailed, simulate
from delayfleet.scenario import load_scenario
from delayfleet.world.recorder import Recorder
from tests.conftest import NO_SCENE, FullDisk

from .conftest import T0_NS, TRIANGLE, diag_msg, run_info, to_bytes, truth_msg, write_triangle


def test_round_trip_through_the_recorder() -> None:
    data = to_bytes(write_triangle)
    log = read_stream(io.BytesIO(data), "mem")
    assert log.recovered is False
    assert log.recovery_note is None
    assert log.info["scenario"]["run"]["name"] == "tri"
    assert log.truth.z.shape == (11, 3, 2)
    np.testing.assert_allclose(log.truth.t, 0.1 * np.arange(11))
    np.testing.assert_array_equal(log.truth.z[5], TRIANGLE)
    assert sorted(log.diag) == [0, 1, 2]
    d = log.diag[1]
    assert len(d) == 10
    np.testing.assert_array_equal(d.tick, np.arange(10))
    np.testing.assert_allclose(d.h, 0.02 - 0.001 * np.arange(10))
    assert list(d.status[:2]) == ["active", "inactive"]
    assert np.isnan(d.tick_late_ms).all()  # a sim log has no lateness
    assert (d.missed_ticks == -1).all()
    assert [e["kind"] for e in log.events] == ["start"]
    assert log.link_stats is None
    assert log.topics[channels.TRUTH] == 11


def _write_forged(rec: Recorder) -> None:
    """The triangle, and records of every analysed topic that fail validation."""
    write_triangle(rec)
    forged = {
        channels.diag_topic(0): [
            diag_msg(0, 99, 0.95, stale_neighbours=3),
            diag_msg(0, 98, 0.96, neighbour_age_ms={"1": "old"}),
            diag_msg(0, 97, 0.97, h="high"),
            diag_msg(0, 96, 0.98, u_hat=[1.0]),
            {**diag_msg(0, 95, 0.99), "tick": -4},
            diag_msg(0, 94, 0.91, stale_neighbours=[3]),  # no robot 3 in a triangle
            diag_msg(0, 93, 0.92, neighbour_z={"7": [0.0, 0.0]}),
        ],
        channels.TRUTH: [{**truth_msg(0.55, TRIANGLE), "x": [[0.0, 0.0]]}],
        channels.EVENTS: [{"t": 0.5, "kind": ["fault"], "robot": 1, "detail": ""}],
        channels.DELIVERY.format(i=1): [{"t": 0.5, "robot": 1, "from": [0], "delay_ms": []}],
        channels.LINK_EVENTS: [{"t": 0.1, "from": "0", "to": 1, "seq": 0}],
        channels.STATS: [{"t": 1.0, "role": "world", "counters": {"invalid": "many"}}],
        channels.LINK_STATS: [{"t": 1.0, "links": [{"from": 0, "to": "1"}]}],
        channels.cmd_topic(2): [
            {"t": 0.5, "robot": 2, "tick": 1, "u": [0.0, 0.1], "damping": 0.0, "age_ms": 1.5},
            {"t": 0.6, "robot": 2, "tick": "x", "u": [0.0, 0.1], "damping": 0.0, "age_ms": 1.5},
        ],
    }
    for topic, msgs in forged.items():
        for m in msgs:
            rec.write(topic, m, T0_NS + 10**9)


def test_forged_records_with_wrongly_typed_fields_are_skipped_and_counted() -> None:
    log = read_stream(io.BytesIO(to_bytes(_write_forged)), "forged")
    assert len(log.diag[0]) == 10  # the honest ticks only
    assert log.commands[2] == 1  # the valid command; the forged one counted once below
    assert log.skipped == {
        channels.cmd_topic(2): 1,
        channels.diag_topic(0): 7,
        channels.DELIVERY.format(i=1): 1,
        channels.EVENTS: 1,
        channels.LINK_EVENTS: 1,
        channels.LINK_STATS: 1,
        channels.STATS: 1,
        channels.TRUTH: 1,
    }
    r = analyze(log)
    assert r["skipped"] == log.skipped
    # and the summary says so (the figures leave them out)
    line = next(x for x in format_summary(r).splitlines() if x.startswith("  SKIPPED"))
    assert line == (
        "  SKIPPED    14 invalid records left out (/events 1, /netem/events 1, "
        "/netem/link_stats 1, /robot/0/diag 7, ...)"
    )
    assert r["filter"]["stale_tick_fraction"] == 0.0
    assert r["events"]["counts"] == {"start": 1}


def _assert_same_log(a: LogData, b: LogData) -> None:
    """Every field of two reads equal, arrays value for value (NaN equal to NaN)."""

    def same(x: Any, y: Any, where: str) -> None:
        if isinstance(x, np.ndarray):
            assert isinstance(y, np.ndarray) and x.dtype == y.dtype, where
            np.testing.assert_array_equal(x, y, err_msg=where)
        elif dataclasses.is_dataclass(x) and not isinstance(x, type):
            for f in dataclasses.fields(x):
                same(getattr(x, f.name), getattr(y, f.name), f"{where}.{f.name}")
        elif isinstance(x, dict):
            assert list(x) == list(y), where
            for k in x:
                same(x[k], y[k], f"{where}[{k!r}]")
        else:
            assert x == y, where

    same(a, b, "log")
    for r, d in a.diag.items():  # the beliefs as the movie takes them
        same(d.neighbour_z, b.diag[r].neighbour_z, f"diag[{r}].neighbour_z")


def _record_by_record(monkeypatch: pytest.MonkeyPatch) -> None:
    """Every batch validated one record at a time by Record.validate (the reader's path
    for a batch with a bad record, and how it read every record before it took columns)."""
    monkeypatch.setattr(records.Record, "decode_columns", classmethod(lambda *_, **__: None))


@pytest.mark.parametrize(
    "case",
    ["qp2", "unicycles", "lossy", "forged", "cut"],
)
def test_columns_and_record_by_record_validation_read_the_same(
    case: str, sim_logs: dict[str, Path], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The fast path (whole columns checked at once) reads exactly what validating every
    record gives: every array, every count, every skipped record, every report value."""
    if case == "qp2":
        data = sim_logs["qp2"].read_bytes()
    elif case == "forged":
        data = to_bytes(_write_forged)
    else:
        overrides = {
            "unicycles": ("robotarium", ["run.duration_s=3", NO_SCENE]),
            "lossy": ("hexagon", ["run.duration_s=3", "netem.default.loss=0.2", NO_SCENE]),
            "cut": ("hexagon", ["run.duration_s=4", NO_SCENE]),
        }[case]
        buf = io.BytesIO()
        with Recorder(buf, chunk_size=16 << 10) as rec:
            simulate(load_scenario(*overrides), rec, t0_ns=T0_NS)
        data = buf.getvalue()
        if case == "cut":  # a killed writer: the recovered path
            data = data[: len(data) * 2 // 3]
    taken: list[bool] = []
    columns = records.Record.decode_columns.__func__  # type: ignore[attr-defined]

    def spy(cls: type[records.Record], *args: Any, **kwargs: Any) -> Any:
        out = columns(cls, *args, **kwargs)
        taken.append(out is not None)
        return out

    with monkeypatch.context() as m:
        m.setattr(records.Record, "decode_columns", classmethod(spy))
        fast = read_stream(io.BytesIO(data), "log")
    assert any(taken)  # the fast path was taken, and compared below
    with monkeypatch.context() as m:
        _record_by_record(m)
        slow = read_stream(io.BytesIO(data), "log")
    _assert_same_log(fast, slow)
    assert analyze(fast) == analyze(slow)
    assert fast.recovered is (case == "cut")


def test_the_messages_read_are_those_mcap_reads(sim_logs: dict[str, Path]) -> None:
    """Chunks taken apart by the reader give the messages of mcap's own reader, in order."""
    data = sim_logs["dtcbf"].read_bytes()
    got = list(reader._iter_raw(io.BytesIO(data), reader._Collect()))
    want = [
        (channel.topic, message.data)
        for _, channel, message in make_reader(io.BytesIO(data)).iter_messages(log_time_order=False)
        if channel.message_encoding == "json"
    ]
    assert got == want and len(got) > 1000
    summary = make_reader(io.BytesIO(data)).get_summary()
    assert summary is not None and summary.statistics is not None
    counts = read_stream(io.BytesIO(data)).topics
    by_id = summary.statistics.channel_message_counts
    for cid, channel in summary.channels.items():
        if channel.message_encoding == "json":
            assert counts[channel.topic] == by_id[cid], channel.topic


def test_a_fleet_size_told_late_is_read_again_with_the_right_one() -> None:
    """Robot ids are checked against the size of the first valid truth record in the file;
    the log's is that of the earliest by t: when that comes later, the log is read again."""
    square = np.vstack([TRIANGLE, [[1.0, 1.0]]])

    def write(rec: Recorder) -> None:
        rec.write(channels.RUN_INFO, run_info(), T0_NS)
        rec.write(channels.TRUTH, truth_msg(0.5, TRIANGLE), T0_NS)  # 3 robots, later in t
        rec.write(channels.TRUTH, truth_msg(0.0, square), T0_NS)  # 4 robots, the first in t
        for k in range(600):  # more than a batch, validated while the size was 3
            rec.write(channels.diag_topic(3), diag_msg(3, k, 0.001 * k), T0_NS)

    log = read_stream(io.BytesIO(to_bytes(write)))
    assert log.robots == 4
    assert len(log.diag[3]) == 600  # robot 3 exists: none of its ticks skipped
    assert log.skipped == {channels.TRUTH: 1}  # the 3-robot record


def test_a_batch_of_records_with_different_fields_is_read_record_by_record() -> None:
    def write(rec: Recorder) -> None:
        write_triangle(rec, ticks=0)
        for k in range(20):
            late = {"tick_late_ms": 0.5 * k} if k % 3 == 0 else {}
            rec.write(channels.diag_topic(1), diag_msg(1, k, 0.1 * k, **late), T0_NS)

    d = read_stream(io.BytesIO(to_bytes(write))).diag[1]
    np.testing.assert_array_equal(
        d.tick_late_ms, [0.5 * k if k % 3 == 0 else np.nan for k in range(20)]
    )


def test_null_values_come_back_as_nan() -> None:
    def write(rec: Recorder) -> None:
        rec.write(channels.RUN_INFO, run_info(), T0_NS)
        rec.write(channels.TRUTH, truth_msg(0.0, TRIANGLE), T0_NS)
        bad = truth_msg(0.1, TRIANGLE)
        bad["z"][2] = [float("inf"), 1.0]  # the encoder writes null
        rec.write(channels.TRUTH, bad, T0_NS + 1)

    log = read_stream(io.BytesIO(to_bytes(write)))
    assert np.isnan(log.truth.z[1, 2, 0])
    assert log.truth.z[1, 2, 1] == 1.0


def _chunk_ends(data: bytes) -> list[tuple[int, int]]:
    """(end offset, message_end_time) of every chunk of a finished log."""
    summary = make_reader(io.BytesIO(data)).get_summary()
    assert summary is not None
    return sorted(
        (c.chunk_start_offset + c.chunk_length, c.message_end_time) for c in summary.chunk_indexes
    )


def _long_log(rec: Recorder) -> None:
    rec.write(channels.RUN_INFO, run_info(), T0_NS)
    rng = np.random.default_rng(3)
    for k in range(400):
        rec.write(
            channels.TRUTH,
            truth_msg(0.01 * k, TRIANGLE + rng.normal(0, 0.01, (3, 2))),
            T0_NS + k * 10_000_000,
        )
        rec.write(channels.diag_topic(0), diag_msg(0, k, 0.01 * k), T0_NS + k * 10_000_000)


def test_a_log_cut_in_the_middle_recovers_exactly_its_complete_chunks(tmp_path: Path) -> None:
    full = to_bytes(_long_log, chunk_size=4096)
    ends = _chunk_ends(full)
    assert len(ends) > 10
    cut = len(full) // 2
    # the cut falls inside a chunk (not on a boundary), as when a writer is killed mid-write
    assert all(end != cut for end, _ in ends)
    complete_until = max(t for end, t in ends if end <= cut)
    path = tmp_path / "killed.mcap"
    path.write_bytes(full[:cut])

    log = read_log(path)
    whole = read_stream(io.BytesIO(full))
    expected = int(np.count_nonzero(whole.truth.t * 1e9 + T0_NS <= complete_until + 1))
    assert log.recovered is True
    complete = sum(1 for end, _ in ends if end <= cut)
    messages = sum(log.topics.values())
    assert log.recovery_note == (
        "the file ends before its summary (a writer that was killed or is still writing, or a copy cut short): "
        f"{complete} complete chunks recovered ({messages} messages); "
        "the rest of the file was dropped"
    )
    assert 0 < log.truth.t.size == expected < 400
    np.testing.assert_array_equal(log.truth.z, whole.truth.z[:expected])
    assert len(log.diag[0]) in (expected - 1, expected, expected + 1)

    report = analyze(log)
    assert report["recovered"] is True
    assert report["recovery_note"] == log.recovery_note


def test_a_cut_anywhere_in_the_record_after_a_chunk_reads_as_the_files_end() -> None:
    """Cut inside the opcode or the 8-byte length of the record after a chunk (its message
    index), mcap's stream reader raises struct.error instead of EndOfFile; the file still
    just ends there (one cut in eight of a simulator log's tail fell so, and was reported
    as an unreadable record)."""
    full = to_bytes(_long_log, chunk_size=4096)
    end, _ = _chunk_ends(full)[3]
    notes = set()
    for cut in range(end, end + 10):  # the next record's opcode (1 byte) and length (8)
        log = read_stream(io.BytesIO(full[:cut]))
        assert log.recovered is True and log.recovery_note is not None
        notes.add(log.recovery_note.split(":")[0])
    assert notes == {
        "the file ends before its summary (a writer that was killed or is still writing, or a copy cut short)"
    }


def test_a_writer_that_never_finished_loses_only_its_open_chunk() -> None:
    buf = io.BytesIO()
    rec = Recorder(buf, chunk_size=4096)
    _long_log(rec)  # no close(): no summary, no footer, the open chunk never written
    log = read_stream(io.BytesIO(buf.getvalue()))
    assert log.recovered is True
    got = sum(log.topics.values())
    # 801 written; the open chunk (< 4096 bytes of messages of a few hundred bytes) is all that is lost
    assert 801 - 20 <= got < 801
    np.testing.assert_allclose(log.truth.t, 0.01 * np.arange(log.truth.t.size))


def test_a_missing_file_is_a_log_error(tmp_path: Path) -> None:
    with pytest.raises(LogError, match="no such file"):
        read_log(tmp_path / "nope.mcap")
    with pytest.raises(LogError, match="not a file"):
        read_log(tmp_path)


def test_a_file_that_is_not_mcap_is_a_log_error(tmp_path: Path) -> None:
    p = tmp_path / "junk.mcap"
    p.write_bytes(b"this is not an mcap file at all")
    with pytest.raises(LogError, match="not an MCAP file"):
        read_log(p)
    for short in (b"hello\n", b"x"):  # shorter than the magic: junk too, not "cut short"
        p.write_bytes(short)
        with pytest.raises(LogError, match="not an MCAP file"):
            read_log(p)
    p.write_bytes(b"\x89MCAP")  # the start of an MCAP file: cut short
    with pytest.raises(LogError, match="no complete MCAP chunk"):
        read_log(p)


def test_a_log_cut_before_its_first_chunk_is_a_log_error() -> None:
    data = to_bytes(write_triangle)
    with pytest.raises(LogError, match="no complete MCAP chunk"):
        read_stream(io.BytesIO(data[:40]))


def test_a_log_without_run_info_or_truth_is_a_log_error() -> None:
    def no_info(rec: Recorder) -> None:
        rec.write(channels.TRUTH, truth_msg(0.0, TRIANGLE), T0_NS)

    def no_truth(rec: Recorder) -> None:
        rec.write(channels.RUN_INFO, run_info(), T0_NS)
        rec.write(channels.diag_topic(0), diag_msg(0, 0, 0.0), T0_NS)

    with pytest.raises(LogError, match="/run/info"):
        read_stream(io.BytesIO(to_bytes(no_info)))
    with pytest.raises(LogError, match="/world/truth"):
        read_stream(io.BytesIO(to_bytes(no_truth)))


def test_a_full_disk_is_one_log_write_error_and_the_written_chunks_stay_readable() -> None:
    sc = load_scenario("hexagon", ["run.duration_s=20"])
    stream = FullDisk(60_000)
    rec = Recorder(stream, chunk_size=4096)
    with pytest.raises(SimFailed, match="No space left on device") as info:
        simulate(sc, rec, t0_ns=1_000_000_000)
    assert info.value.who == "the world" and isinstance(info.value.__cause__, LogWriteError)
    assert rec.failed is not None and rec.failed.errno == errno.ENOSPC
    with pytest.raises(LogWriteError, match="failed earlier"):  # nothing more is written
        rec.write("/events", {"t": 0.0}, 0)
    rec.close()  # no second error: the file keeps what was written
    data = read_stream(io.BytesIO(stream.getvalue()))
    assert data.recovered
    assert 0.0 < data.truth.t[-1] < 20.0


def _damage(data: bytes, chunk: int, how: str) -> bytes:
    """``data`` with chunk ``chunk`` damaged: one bit flipped in the middle of its data
    ("bit", which zstd may still decompress), or its compressed data's start zeroed
    ("zero", which it cannot)."""
    idx = make_reader(io.BytesIO(data)).get_summary().chunk_indexes  # type: ignore[union-attr]
    ci = idx[chunk]
    out = bytearray(data)
    if how == "bit":
        out[ci.chunk_start_offset + ci.chunk_length // 2] ^= 0x10
    else:  # past the record's opcode, length and the chunk's fixed fields
        start = ci.chunk_start_offset + 1 + 8 + 8 + 8 + 8 + 4 + 4 + len("zstd") + 8
        out[start : start + 32] = bytes(32)
    return bytes(out)


def test_a_damaged_chunk_is_left_out_and_said_never_read_as_data(tmp_path: Path) -> None:
    """A flipped bit can still decompress and parse into different numbers (a trial's
    turned a kept energy bound into "VIOLATED by 4.4e21 J/kg", silently); corrupt data
    raised zstandard's own error. The chunk's CRC is checked: a damaged chunk is left out
    whole, and the log reads as recovered, saying which, by its run time (from t0)."""
    full = to_bytes(_long_log, chunk_size=4096)
    whole = read_stream(io.BytesIO(full))
    chunks = len(_chunk_ends(full))
    idx = make_reader(io.BytesIO(full)).get_summary().chunk_indexes  # type: ignore[union-attr]
    for k, how in [(chunks // 2, "bit"), (chunks // 3, "bit"), (chunks // 2, "zero")]:
        path = tmp_path / f"damaged-{k}-{how}.mcap"
        path.write_bytes(_damage(full, k, how))
        log = read_log(path)
        assert log.recovered is True
        assert log.recovery_note is not None
        assert log.recovery_note.startswith(f"1 of {chunks} chunks damaged and left out")
        why = "does not decompress" if how == "zero" else "CRC does not match"
        first, last = (
            (t - T0_NS) / 1e9 for t in (idx[k].message_start_time, idx[k].message_end_time)
        )
        span = f"chunk {k + 1} (run time {first:.3f} to {last:.3f} s): "
        assert span in log.recovery_note and why in log.recovery_note
        assert 0 < first < last
        assert 0 < log.truth.t.size < whole.truth.t.size  # that chunk's records, and no more
        kept = np.isin(whole.truth.t, log.truth.t)
        np.testing.assert_array_equal(log.truth.z, whole.truth.z[kept])
        assert "RECOVERED  1 of" in format_summary(analyze(log))
    # without the summary (read by streaming), the same
    cut = _damage(full, chunks // 2, "bit")[: len(full) - 10]
    log = read_stream(io.BytesIO(cut))
    assert log.recovered is True and log.recovery_note is not None
    assert "chunk damaged and left out" in log.recovery_note


def test_a_flipped_bit_in_a_chunks_header_is_damage_never_a_traceback() -> None:
    """A bit flipped in each byte of a middle chunk's header (its times,
    sizes, CRC, compression name, records length), read with the summary and, cut short,
    by streaming: the log reads whole (a field that parses and frames the same data,
    whose CRC then checks), or with that chunk said damaged and the rest of the log read;
    never another error (a flip in the compression name raised UnicodeDecodeError, 23 times
    in 200 flips of a cold review's fuzzing; streamed, it stopped the read there, losing
    half the log). Its opcode and outer length too: streamed, the chunk is read by its own
    fields (a flipped length lost the rest of the log, a flipped opcode read it as a footer:
    "nothing lost"), and a record of a kind or size that has no place there is damage."""
    full = to_bytes(_long_log, chunk_size=4096)
    idx = make_reader(io.BytesIO(full)).get_summary().chunk_indexes  # type: ignore[union-attr]
    end = idx[-1].chunk_start_offset + idx[-1].chunk_length  # cut there: no summary
    k = len(idx) // 2
    name = 9 + 8 + 8 + 8 + 4  # the compression name's length and text ("zstd")
    head = name + 4 + len("zstd") + 8  # up to the compressed records
    said = f"damaged and left out with every message in it (the analysis has a gap there): chunk {k + 1} "
    for cut in (len(full), end):
        whole = read_stream(io.BytesIO(full[:cut]))
        for offset in range(head):  # the lowest bit or the highest, in turn
            out = bytearray(full[:cut])
            out[idx[k].chunk_start_offset + offset] ^= 0x80 if offset % 2 else 0x01
            log = read_stream(io.BytesIO(bytes(out)))  # raises nothing
            if name <= offset < name + 8 or (offset == 0 and cut == end):  # damage, always
                assert log.recovery_note is not None and said in log.recovery_note, offset
            if log.recovery_note is not None and said in log.recovery_note:
                kept = np.isin(whole.truth.t, log.truth.t)
                assert 0 < np.count_nonzero(~kept) < 20, offset  # that chunk's records only
                np.testing.assert_array_equal(log.truth.z, whole.truth.z[kept])
            else:
                np.testing.assert_array_equal(log.truth.z, whole.truth.z)


def test_a_chunk_read_as_a_footer_or_a_cut_end_magic_is_never_nothing_lost() -> None:
    """Streamed: a middle chunk's opcode flipped to a footer's read as the file's end, and
    the read said "no summary section; nothing lost" of half the log; a file cut in its
    last 8 bytes (its end magic) said the same of a log that had a summary. The first is a
    damaged chunk, the second a file cut short (every chunk read)."""
    full = to_bytes(_long_log, chunk_size=4096)
    idx = make_reader(io.BytesIO(full)).get_summary().chunk_indexes  # type: ignore[union-attr]
    end = idx[-1].chunk_start_offset + idx[-1].chunk_length
    out = bytearray(full[:end])
    out[idx[len(idx) // 2].chunk_start_offset] = 0x02  # a chunk's opcode: a footer's
    log = read_stream(io.BytesIO(bytes(out)))
    assert log.recovered and log.recovery_note is not None
    assert "damaged and left out" in log.recovery_note and log.truth.t.size > 390
    magic = read_stream(io.BytesIO(full[:-3]))
    assert magic.recovered and magic.truth.t.size == 400
    assert magic.recovery_note is not None and "nothing lost" not in magic.recovery_note


def test_a_flipped_bit_in_the_files_chunk_index_loses_no_chunk() -> None:
    """The summary's index of a chunk with a flipped bit (its start time): the chunk's own
    record and CRC are whole, so it is read (a check of the chunk against its index threw
    it away as damaged)."""
    import struct

    full = to_bytes(_long_log, chunk_size=4096)
    idx = make_reader(io.BytesIO(full)).get_summary().chunk_indexes  # type: ignore[union-attr]
    ci = idx[len(idx) // 2]
    at = full.rfind(
        struct.pack("<QQQ", ci.message_start_time, ci.message_end_time, ci.chunk_start_offset)
    )
    assert at > ci.chunk_start_offset  # in the summary
    out = bytearray(full)
    out[at] ^= 0x01
    log = read_stream(io.BytesIO(bytes(out)))
    assert not log.recovered and log.recovery_note is None
    np.testing.assert_array_equal(log.truth.z, read_stream(io.BytesIO(full)).truth.z)


def test_a_damaged_chunk_is_not_blamed_on_the_relay_or_the_world() -> None:
    """A simulator's log cut short, with a damaged chunk in it: the link events of that
    chunk are missing, not the relay's forwarding (it read "263 of 8460 offered never
    forwarded (the relay stopped taking messages)", of the exact simulator's relay, where
    the same cut without the damage says nothing of it)."""
    from tests.conftest import hexagon

    buf = io.BytesIO()
    with Recorder(buf, chunk_size=1 << 18) as rec:  # ~0.3 s of the run per chunk
        simulate(hexagon("run.duration_s=4", "control.solver=closed_form"), rec, t0_ns=T0_NS)
    full = buf.getvalue()
    ends = _chunk_ends(full)
    assert len(ends) > 6
    cut_at = ends[-2][0]  # a log cut short (no stop event, no final link events)
    clean = analyze(read_stream(io.BytesIO(full[:cut_at])))
    assert clean["damaged_chunks"] == 0 and clean["link_summary"]["unforwarded"] == 0
    damaged = _damage(full, len(ends) // 3, "bit")[:cut_at]
    report = analyze(read_stream(io.BytesIO(damaged)))
    assert report["damaged_chunks"] == 1
    assert report["link_summary"]["unforwarded"] is None  # nothing to say: not 0, not a count
    text = format_summary(report)
    assert "never forwarded" not in text and "the world did not record" not in text
    assert "damaged and left out" in text


def test_a_damaged_chunk_that_held_a_channels_record_does_not_end_a_streamed_read() -> None:
    """The writer records each channel once, in the chunk of its first message: damaged
    there, the channel's later messages have no channel record. Read by streaming (no
    summary), they are left out and counted, and the read goes on (it stopped there, as
    at an unreadable record, losing the rest of the log)."""

    def late_channel(rec: Recorder) -> None:
        rec.write(channels.RUN_INFO, run_info(), T0_NS)
        for k in range(400):
            at = T0_NS + k * 10_000_000
            rec.write(channels.TRUTH, truth_msg(0.01 * k, TRIANGLE), at)
            if k >= 200:  # a channel first recorded in the middle of the log
                rec.write(channels.diag_topic(1), diag_msg(1, k, 0.01 * k), at)

    from mcap.data_stream import ReadDataStream
    from mcap.records import Channel, Chunk, Schema
    from mcap.stream_reader import breakup_chunk

    full = to_bytes(late_channel, chunk_size=4096)
    whole = read_stream(io.BytesIO(full))
    idx = make_reader(io.BytesIO(full)).get_summary().chunk_indexes  # type: ignore[union-attr]
    end = idx[-1].chunk_start_offset + idx[-1].chunk_length  # cut there: no summary, streamed

    def holding(kind: type) -> int:  # the chunk with the diag channel's record of kind
        for k, c in enumerate(idx):
            stream = io.BytesIO(full)
            stream.seek(c.chunk_start_offset + 1 + 8)  # past the opcode and the length
            for r in breakup_chunk(Chunk.read(ReadDataStream(stream))):
                if (
                    kind is Schema and isinstance(r, Schema) and r.name == "delayfleet.Diagnostics"
                ) or (
                    kind is Channel and isinstance(r, Channel) and r.topic == channels.diag_topic(1)
                ):
                    return k
        raise AssertionError(kind)

    assert holding(Schema) != holding(Channel)  # both cases (the boundary falls between)
    for k in sorted({holding(Schema), holding(Channel)}):
        log = read_stream(io.BytesIO(_damage(full, k, "bit")[:end]))
        assert log.recovered and log.recovery_note is not None
        assert f"chunk {k + 1} (" in log.recovery_note
        # the truth records after the damaged chunk are all there (the read went on)
        assert log.truth.t[-1] == whole.truth.t[-1]
        assert 0 < whole.truth.t.size - log.truth.t.size < 40
        if k == holding(Channel):  # its messages after it are left out, and said
            said = "later messages of channels recorded only in it were left out too"
            assert said in log.recovery_note
            assert 1 not in log.diag


def test_a_damaged_first_chunk_is_named_in_the_error() -> None:
    """The first chunk holds /run/info (and every channel record): damaged, nothing can be
    read, and the error names the damaged chunk (it said the file was cut short)."""
    full = to_bytes(_long_log, chunk_size=4096)
    with pytest.raises(LogError, match=r"it may have been in a damaged chunk: 1 of \d+ chunks"):
        read_stream(io.BytesIO(_damage(full, 0, "bit")))
    with pytest.raises(LogError, match="empty"):
        read_stream(io.BytesIO(b""))
