"""MCAP log channels: topic names, and which record type each topic carries.

The record types themselves (fields, units, JSON schemas, encoding, validation) are
defined once in :mod:`delayfleet.records`; ``SCHEMAS`` is derived from them. Every channel is ``message_encoding = "json"`` with a ``jsonschema`` schema, which
Foxglove decodes and plots directly. Every message carries ``t``: seconds since the run's
t0 (log_time is the recorder's receive time, publish_time the sender stamp, both integer
nanoseconds of the host clock). See README, "Log format", for the field tables.
"""

from __future__ import annotations

import json
import math
from typing import Any

import orjson

from delayfleet.records import CHANNEL_RECORDS, Record

__all__ = [
    "CLOCKS",
    "DIAG",
    "EDGE_ERRORS",
    "EVENTS",
    "LINK_STATS",
    "RUN_INFO",
    "SCHEMAS",
    "TRUTH",
    "decode",
    "diag_topic",
    "encode",
    "record_for_topic",
    "robot_of_topic",
    "schema_for_topic",
]

RUN_INFO = "/run/info"
TRUTH = "/world/truth"
EVENTS = "/events"
LINK_STATS = "/netem/link_stats"
DIAG = "/robot/{i}/diag"
CMD = "/robot/{i}/cmd"
LINK_EVENTS = "/netem/events"
DELIVERY = "/robot/{i}/delivery"
STATS = "/stats"
EDGE_ERRORS = "/formation/edge_errors"
CLOCKS = "/run/clocks"

SCHEMAS: dict[str, dict[str, Any]] = {name: r.schema() for name, r in CHANNEL_RECORDS.items()}
"""The JSON schema of every record type, by schema name (from :mod:`delayfleet.records`)."""

_TOPIC_SCHEMA = {
    RUN_INFO: "delayfleet.RunInfo",
    TRUTH: "delayfleet.Truth",
    EVENTS: "delayfleet.Event",
    LINK_STATS: "delayfleet.LinkStats",
    LINK_EVENTS: "delayfleet.LinkEvent",
    EDGE_ERRORS: "delayfleet.EdgeErrors",
    CLOCKS: "delayfleet.Clocks",
}


def diag_topic(robot: int) -> str:
    return DIAG.format(i=robot)


def cmd_topic(robot: int) -> str:
    return CMD.format(i=robot)


def robot_of_topic(topic: str) -> int | None:
    """The robot id of a ``/robot/<i>/...`` topic, else None."""
    parts = topic.split("/")
    if len(parts) >= 4 and parts[1] == "robot" and parts[2].isdigit():
        return int(parts[2])
    return None


def schema_for_topic(topic: str) -> str:
    if topic in _TOPIC_SCHEMA:
        return _TOPIC_SCHEMA[topic]
    if topic.startswith("/robot/") and topic.endswith("/diag"):
        return "delayfleet.Diagnostics"
    if topic.startswith("/robot/") and topic.endswith("/delivery"):
        return "delayfleet.Delivery"
    if topic.startswith("/robot/") and topic.endswith("/cmd"):
        return "delayfleet.Command"
    if topic.startswith("/stats"):
        return "delayfleet.Stats"
    raise KeyError(f"no schema for topic {topic!r}")


def record_for_topic(topic: str) -> type[Record]:
    """The record type of a topic (KeyError if none)."""
    return CHANNEL_RECORDS[schema_for_topic(topic)]


def _clean(obj: Any) -> Any:
    """Non-finite floats become null (JSON has no NaN); tuples become lists."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {str(k): _clean(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_clean(v) for v in obj]
    return obj


def encode(msg: dict[str, Any]) -> bytes:
    """Compact JSON of plain Python values; non-finite floats become null.

    orjson (about ten times faster than the standard library here, which matters: the
    world encodes every record it logs on its own loop) writes the same values (NaN and
    infinities as null, non-string keys as strings); what it refuses (an int beyond 64
    bits, a float subclass such as numpy's) goes through the standard library."""
    try:
        return orjson.dumps(msg, option=orjson.OPT_NON_STR_KEYS)
    except TypeError:
        return json.dumps(_clean(msg), separators=(",", ":"), allow_nan=False).encode()


def decode(data: bytes) -> Any:
    """The value of a JSON document (orjson; what it refuses, e.g. a NaN literal that
    another writer put there, through the standard library)."""
    try:
        return orjson.loads(data)
    except orjson.JSONDecodeError:
        return json.loads(data)
