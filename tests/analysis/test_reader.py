"""MCAP round trip through the Recorder, crash recovery, and the reader's errors."""

from __future__ import annotations

import errno
import io
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from mcap.reader import make_reader

from delayfleet import channels
from delayfleet.analysis.reader import read_log, read_stream
from delayfleet.analysis.report import analyze
from delayfleet.errors import LogError, LogWriteError
from delayfleet.launch.sim import simulate
from delayfleet.scenario import load_scenario
from delayfleet.world.recorder import Recorder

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


def test_forged_records_with_wrongly_typed_fields_are_skipped_and_counted() -> None:
    def write(rec: Recorder) -> None:
        write_triangle(rec)
        forged = {
            channels.diag_topic(0): [
                diag_msg(0, 99, 0.95, stale_neighbours=3),
                diag_msg(0, 98, 0.96, neighbour_age_ms={"1": "old"}),
                diag_msg(0, 97, 0.97, h="high"),
                diag_msg(0, 96, 0.98, u_hat=[1.0]),
                {**diag_msg(0, 95, 0.99), "tick": -4},
            ],
            channels.TRUTH: [{**truth_msg(0.55, TRIANGLE), "x": [[0.0, 0.0]]}],
            channels.EVENTS: [{"t": 0.5, "kind": ["fault"], "robot": 1, "detail": ""}],
            channels.DELIVERY.format(i=1): [{"t": 0.5, "robot": 1, "from": [0], "delay_ms": []}],
            channels.LINK_EVENTS: [{"t": 0.1, "from": "0", "to": 1, "seq": 0}],
            channels.STATS: [{"t": 1.0, "role": "world", "counters": {"invalid": "many"}}],
            channels.LINK_STATS: [{"t": 1.0, "links": [{"from": 0, "to": "1"}]}],
        }
        for topic, msgs in forged.items():
            for m in msgs:
                rec.write(topic, m, T0_NS + 10**9)

    log = read_stream(io.BytesIO(to_bytes(write)), "forged")
    assert len(log.diag[0]) == 10  # the honest ticks only
    assert log.skipped == {
        channels.diag_topic(0): 5,
        channels.DELIVERY.format(i=1): 1,
        channels.EVENTS: 1,
        channels.LINK_EVENTS: 1,
        channels.LINK_STATS: 1,
        channels.STATS: 1,
        channels.TRUTH: 1,
    }
    r = analyze(log)
    assert r["skipped"] == log.skipped
    assert r["filter"]["stale_tick_fraction"] == 0.0
    assert r["events"]["counts"] == {"start": 1}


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
    assert log.recovery_note is not None and "recovered" in log.recovery_note
    assert 0 < log.truth.t.size == expected < 400
    np.testing.assert_array_equal(log.truth.z, whole.truth.z[:expected])
    assert len(log.diag[0]) in (expected - 1, expected, expected + 1)

    report = analyze(log)
    assert report["recovered"] is True
    assert report["recovery_note"] == log.recovery_note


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


class _FullDisk(io.BytesIO):
    """A stream that takes ``room`` bytes, then fails every write with ENOSPC."""

    def __init__(self, room: int) -> None:
        super().__init__()
        self.room = room

    def write(self, b: Any) -> int:
        if self.tell() + len(bytes(b)) > self.room:
            raise OSError(errno.ENOSPC, "No space left on device")
        return super().write(b)


def test_a_full_disk_is_one_log_write_error_and_the_written_chunks_stay_readable() -> None:
    sc = load_scenario("hexagon", ["run.duration_s=20"])
    stream = _FullDisk(60_000)
    rec = Recorder(stream, chunk_size=4096)
    with pytest.raises(LogWriteError, match="No space left on device"):
        simulate(sc, rec, t0_ns=1_000_000_000)
    assert rec.failed is not None and rec.failed.errno == errno.ENOSPC
    with pytest.raises(LogWriteError, match="failed earlier"):  # nothing more is written
        rec.write("/events", {"t": 0.0}, 0)
    rec.close()  # no second error: the file keeps what was written
    data = read_stream(io.BytesIO(stream.getvalue()))
    assert data.recovered
    assert 0.0 < data.truth.t[-1] < 20.0
