"""The world's side of the fleet's live view (``delayfleet run --live``): a sink that
writes every record to the MCAP recorder and keeps its encoded bytes for the launcher.

The world process calls :meth:`LiveBatcher.flush` at the scene rate: one Zenoh put of a
:class:`~delayfleet.wire.LiveBatchMsg` with the records written since the previous flush
(JSON encoded once, for the log and the batch alike; the scene's protobuf bytes as they
are). The Foxglove server itself runs in the launcher (:mod:`delayfleet.launch.live`), so
serving clients never costs the world's loop more than this put.
"""

from __future__ import annotations

from typing import Any

from delayfleet.channels import encode
from delayfleet.transport import Publisher
from delayfleet.wire import MAX_LIVE_BYTES, MAX_LIVE_RECORDS, LiveBatchMsg
from delayfleet.world.recorder import ForeignSchema, Recorder

__all__ = ["LiveBatcher"]


class LiveBatcher:
    """The world's sink with ``--live``: records to ``recorder``, batches to ``publisher``."""

    def __init__(self, recorder: Recorder, publisher: Publisher) -> None:
        self.recorder = recorder
        self.publisher = publisher
        self._rows: list[tuple[str, str, int, bytes]] = []
        self._bytes = 0
        self.batches = 0

    def write(
        self, topic: str, msg: dict[str, Any], log_time_ns: int, publish_time_ns: int | None = None
    ) -> None:
        data = encode(msg)
        self.recorder.write_bytes(topic, data, log_time_ns, publish_time_ns)
        self._keep(topic, "json", log_time_ns, data)

    def write_encoded(
        self, topic: str, schema: ForeignSchema, data: bytes, log_time_ns: int
    ) -> None:
        self.recorder.write_encoded(topic, schema, data, log_time_ns)
        self._keep(topic, schema.encoding, log_time_ns, data)

    def _keep(self, topic: str, kind: str, at: int, data: bytes) -> None:
        if self._bytes + len(data) > MAX_LIVE_BYTES or len(self._rows) >= MAX_LIVE_RECORDS:
            self.flush()
        self._rows.append((topic, kind, at, data))
        self._bytes += len(data) + len(topic) + 16

    def flush(self) -> None:
        """Publish what was recorded since the last flush (nothing if nothing was)."""
        if self._rows:
            self.publisher.put(LiveBatchMsg(tuple(self._rows)))
            self.batches += 1
        self._rows = []
        self._bytes = 0
