"""MCAP log channels: topic names, JSON schemas and the JSON encoding, defined once.

Every channel is ``message_encoding = "json"`` with a ``jsonschema`` schema, which
Foxglove decodes and plots directly. Every message carries ``t``: seconds since the run's
t0 (log_time is the recorder's receive time, publish_time the sender stamp, both integer
nanoseconds of the host clock). See README, "Log format", for the field tables.
"""

from __future__ import annotations

import json
import math
from typing import Any

__all__ = [
    "DIAG",
    "EVENTS",
    "LINK_STATS",
    "RUN_INFO",
    "SCHEMAS",
    "TRUTH",
    "decode",
    "diag_topic",
    "encode",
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

_num = {"type": ["number", "null"]}
_vec2 = {"type": "array", "items": _num, "minItems": 2, "maxItems": 2}
_vecs = {"type": "array", "items": _vec2}
_nums = {"type": "array", "items": _num}

SCHEMAS: dict[str, dict[str, Any]] = {
    "delayfleet.RunInfo": {
        "type": "object",
        "title": "delayfleet.RunInfo",
        "description": "How the log was made: mode (sim | run), the resolved scenario, the drawn link delays.",
        "properties": {
            "t": _num,
            "mode": {"type": "string"},
            "version": {"type": "string"},
            "t0_ns": {"type": "integer"},
            "scenario": {"type": "object"},
            "links": {"type": "array", "items": {"type": "object"}},
        },
    },
    "delayfleet.Truth": {
        "type": "object",
        "title": "delayfleet.Truth",
        "description": "Ground truth of every robot at record_hz: positions z [m], velocities x [m/s], energy H = |x|^2/2 [J/kg], energy_peak = max H since the previous record [J/kg].",
        "properties": {"t": _num, "z": _vecs, "x": _vecs, "energy": _nums, "energy_peak": _nums},
    },
    "delayfleet.Diagnostics": {
        "type": "object",
        "title": "delayfleet.Diagnostics",
        "description": "One control tick of one robot.",
        "properties": {
            "t": _num,
            "robot": {"type": "integer"},
            "tick": {"type": "integer"},
            "u_hat": _vec2,
            "u_t": _vec2,
            "sigma": _num,
            "u": _vec2,
            "damping": _num,
            "h": _num,
            "energy": _num,
            "constraint": _num,
            "status": {"type": "string"},
            "solver_status": {"type": "string"},
            "iterations": {"type": "integer"},
            "solve_time_us": _num,
            "neighbours": {"type": "integer"},
            "tick_late_ms": _num,
            "odom_age_ms": _num,
            "prediction_ms": _num,
            "missed_ticks": {"type": "integer"},
            "neighbour_age_ms": {"type": "object"},
            "stale_neighbours": {"type": "array", "items": {"type": "integer"}},
        },
    },
    "delayfleet.Event": {
        "type": "object",
        "title": "delayfleet.Event",
        "description": "start, stop, diverged, fault, ... with the robot concerned (or null) and a detail text.",
        "properties": {
            "t": _num,
            "kind": {"type": "string"},
            "robot": {"type": ["integer", "null"]},
            "detail": {"type": "string"},
        },
    },
    "delayfleet.LinkStats": {
        "type": "object",
        "title": "delayfleet.LinkStats",
        "description": "Per directed link: configured and realized delay [ms], sent, delivered and lost counts.",
        "properties": {"t": _num, "links": {"type": "array", "items": {"type": "object"}}},
    },
    "delayfleet.Command": {
        "type": "object",
        "title": "delayfleet.Command",
        "description": "A command as the world received it: held input u [m/s^2], continuous extra damping [1/s].",
        "properties": {
            "t": _num,
            "robot": {"type": "integer"},
            "tick": {"type": "integer"},
            "u": _vec2,
            "damping": _num,
            "age_ms": _num,
        },
    },
    "delayfleet.LinkEvent": {
        "type": "object",
        "title": "delayfleet.LinkEvent",
        "description": "A batch of messages through the emulated network, one list entry per message: sender, receiver, per-link sequence number, sent/scheduled/released stamps [ns] (null when lost).",
        "properties": {
            "t": _num,
            "shard": {"type": "integer"},
            "from": {"type": "array", "items": {"type": "integer"}},
            "to": {"type": "array", "items": {"type": "integer"}},
            "seq": {"type": "array", "items": {"type": "integer"}},
            "sent_ns": {"type": "array", "items": {"type": "integer"}},
            "scheduled_ns": {"type": "array", "items": {"type": ["integer", "null"]}},
            "released_ns": {"type": "array", "items": {"type": ["integer", "null"]}},
            "lost": {"type": "array", "items": {"type": "boolean"}},
        },
    },
    "delayfleet.Delivery": {
        "type": "object",
        "title": "delayfleet.Delivery",
        "description": "Neighbour messages an agent received since its previous tick: sender ids and delay from sender stamp to arrival [ms].",
        "properties": {
            "t": _num,
            "robot": {"type": "integer"},
            "from": {"type": "array", "items": {"type": "integer"}},
            "delay_ms": _nums,
        },
    },
    "delayfleet.Stats": {
        "type": "object",
        "title": "delayfleet.Stats",
        "description": "Counters of a process: invalid messages per topic, missed ticks, lateness.",
        "properties": {"t": _num, "role": {"type": "string"}, "counters": {"type": "object"}},
    },
}

_TOPIC_SCHEMA = {
    RUN_INFO: "delayfleet.RunInfo",
    TRUTH: "delayfleet.Truth",
    EVENTS: "delayfleet.Event",
    LINK_STATS: "delayfleet.LinkStats",
    LINK_EVENTS: "delayfleet.LinkEvent",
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
    """Compact JSON; only plain Python values (convert numpy first)."""
    try:
        return json.dumps(msg, separators=(",", ":"), allow_nan=False).encode()
    except ValueError:
        return json.dumps(_clean(msg), separators=(",", ":"), allow_nan=False).encode()


def decode(data: bytes) -> Any:
    return json.loads(data)
