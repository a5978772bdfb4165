"""The MCAP recorder: JSON + jsonschema channels (see delayfleet.channels), any stream.

The writer takes a path or any binary stream (tests use BytesIO). Channels and schemas
are registered on first use. ``flush_every_s`` bounds what a crash can lose: the open
chunk is closed and written at least that often (a killed recorder leaves a file whose
complete chunks the reader recovers).
"""

from __future__ import annotations

import contextlib
import json
import time
from importlib.metadata import version
from pathlib import Path
from types import TracebackType
from typing import IO, Any, Protocol

from mcap.writer import CompressionType, Writer

from delayfleet.channels import RUN_INFO, SCHEMAS, encode, schema_for_topic
from delayfleet.errors import LogWriteError
from delayfleet.netem.links import build_links
from delayfleet.records import LinkInfo, RunInfoRecord
from delayfleet.scenario import Scenario

__all__ = ["Recorder", "link_info", "run_info"]  # and the ForeignSchema protocol


class ForeignSchema(Protocol):
    """A schema defined outside delayfleet (``foxglove.Schema``): name, encoding, data."""

    @property
    def name(self) -> str: ...
    @property
    def encoding(self) -> str: ...
    @property
    def data(self) -> bytes: ...


class Recorder:
    """Write delayfleet channels to one MCAP file."""

    def __init__(
        self,
        output: str | Path | IO[bytes],
        *,
        chunk_size: int = 1 << 20,
        flush_every_s: float | None = None,
        profile: str = "delayfleet",
    ) -> None:
        if isinstance(output, str | Path):
            path = Path(output)
            path.parent.mkdir(parents=True, exist_ok=True)
            self._stream: IO[bytes] = open(path, "wb")  # noqa: SIM115 - closed in close()
            self._owns = True
        else:
            self._stream = output
            self._owns = False
        self._writer = Writer(self._stream, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        self._writer.start(profile=profile, library="delayfleet")
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._seq: dict[str, int] = {}
        self._flush_every_ns = None if flush_every_s is None else int(flush_every_s * 1e9)
        self._last_flush = time.monotonic_ns()
        self.messages = 0
        self._closed = False
        self.failed: OSError | None = None  # the write that failed; nothing is written after
        self._name = str(output) if isinstance(output, str | Path) else "(a stream)"

    def _fail(self, exc: OSError) -> LogWriteError:
        self.failed = exc
        return LogWriteError(f"cannot write the log {self._name}: {exc.strerror or exc}")

    def _channel(self, topic: str) -> int:
        cid = self._channels.get(topic)
        if cid is None:
            name = schema_for_topic(topic)
            sid = self._schemas.get(name)
            if sid is None:
                sid = self._writer.register_schema(
                    name=name, encoding="jsonschema", data=json.dumps(SCHEMAS[name]).encode()
                )
                self._schemas[name] = sid
            cid = self._writer.register_channel(topic=topic, message_encoding="json", schema_id=sid)
            self._channels[topic] = cid
            self._seq[topic] = 0
        return cid

    def write(
        self, topic: str, msg: dict[str, Any], log_time_ns: int, publish_time_ns: int | None = None
    ) -> None:
        """Record one message (``msg`` holds plain Python values)."""
        self.write_bytes(topic, encode(msg), log_time_ns, publish_time_ns)

    def write_bytes(
        self, topic: str, data: bytes, log_time_ns: int, publish_time_ns: int | None = None
    ) -> None:
        """Record one delayfleet message already JSON-encoded (by ``channels.encode``)."""
        if self.failed is not None:
            raise LogWriteError(f"the log {self._name} failed earlier: {self.failed}")
        try:
            self._add(self._channel(topic), topic, data, log_time_ns, publish_time_ns)
        except OSError as exc:  # a chunk reached a full disk: say so once, write no more
            raise self._fail(exc) from None

    def write_encoded(
        self, topic: str, schema: ForeignSchema, data: bytes, log_time_ns: int
    ) -> None:
        """Record one already encoded message of a schema from outside delayfleet (the
        Foxglove scene channels: ``schema.encoding`` "protobuf", message encoding the same)."""
        if self.failed is not None:
            raise LogWriteError(f"the log {self._name} failed earlier: {self.failed}")
        try:
            cid = self._channels.get(topic)
            if cid is None:
                sid = self._schemas.get(schema.name)
                if sid is None:
                    sid = self._writer.register_schema(
                        name=schema.name, encoding=schema.encoding, data=schema.data
                    )
                    self._schemas[schema.name] = sid
                cid = self._writer.register_channel(
                    topic=topic, message_encoding=schema.encoding, schema_id=sid
                )
                self._channels[topic] = cid
                self._seq[topic] = 0
            self._add(cid, topic, data, log_time_ns, None)
        except OSError as exc:
            raise self._fail(exc) from None

    def _add(
        self, cid: int, topic: str, data: bytes, log_time_ns: int, publish_time_ns: int | None
    ) -> None:
        seq = self._seq[topic]
        self._seq[topic] = seq + 1
        self._writer.add_message(
            channel_id=cid,
            log_time=log_time_ns,
            data=data,
            publish_time=log_time_ns if publish_time_ns is None else publish_time_ns,
            sequence=seq,
        )
        self.messages += 1
        if self._flush_every_ns is not None:
            now = time.monotonic_ns()
            if now - self._last_flush >= self._flush_every_ns:
                self.flush()

    def flush(self) -> None:
        """Close the open chunk and push it to the OS (bounded loss on a crash)."""
        if self.failed is not None:
            return
        try:
            self._writer.flush()  # type: ignore[no-untyped-call]
            self._stream.flush()
        except OSError as exc:
            raise self._fail(exc) from None
        self._last_flush = time.monotonic_ns()

    def metadata(self, name: str, data: dict[str, str]) -> None:
        self._writer.add_metadata(name=name, data=data)

    def attachment(self, name: str, data: bytes, media_type: str, log_time_ns: int) -> None:
        self._writer.add_attachment(
            create_time=log_time_ns,
            log_time=log_time_ns,
            name=name,
            data=data,
            media_type=media_type,
        )

    def write_run_info(
        self, scenario: Scenario, mode: str, t0_ns: int, access: str | None = None
    ) -> None:
        """How the log was made, three ways: the ``/run/info`` message (what the analysis
        reads, also after a crash), an MCAP metadata record and a ``scenario.toml``
        attachment with the resolved scenario (what Foxglove and ``mcap`` tools show)."""
        info = run_info(scenario, mode, t0_ns, access)
        self.write(RUN_INFO, info, t0_ns)
        self.metadata(
            "delayfleet",
            {
                "mode": mode,
                "version": str(info["version"]),
                "t0_ns": str(t0_ns),
                "name": scenario.run.name,
            },
        )
        self.attachment("scenario.toml", scenario.to_toml().encode(), "application/toml", t0_ns)

    def close(self) -> None:
        """Finish the file (summary, indexes) and close a stream we opened."""
        if self._closed:
            return
        self._closed = True
        try:
            if self.failed is None:
                self._writer.finish()  # type: ignore[no-untyped-call]
        except OSError as exc:
            raise self._fail(exc) from None
        finally:
            if self._owns:
                # the buffered tail of a failed log: what is on disk stays
                with contextlib.suppress(OSError):
                    self._stream.close()

    def __enter__(self) -> Recorder:
        return self

    def __exit__(
        self, et: type[BaseException] | None, ev: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()


def link_info(scenario: Scenario) -> list[dict[str, object]]:
    """The drawn base delay and configured mean of every directed link (for /run/info)."""
    return [
        {
            "from": src,
            "to": dst,
            "base_delay_ms": m.base_delay_ms,
            "configured_mean_ms": m.mean_delay_ms,
            "jitter": m.spec.jitter.dist,
            "loss": m.spec.loss,
            "order": m.spec.order,
        }
        for (src, dst), m in build_links(scenario).items()
    ]


def run_info(
    scenario: Scenario, mode: str, t0_ns: int, access: str | None = None
) -> dict[str, object]:
    """The ``/run/info`` record (:class:`~delayfleet.records.RunInfoRecord`) as JSON;
    ``access``: a fleet run's (``authenticated``, ``authenticated with tls``,
    ``insecure``)."""
    rec = RunInfoRecord(
        0.0,
        mode,
        version("delayfleet"),
        t0_ns,
        scenario.to_dict(),
        tuple(LinkInfo.validate(d, scenario.robots) for d in link_info(scenario)),
        access,
    )
    return rec.to_json()
