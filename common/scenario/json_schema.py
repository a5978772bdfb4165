"""The JSON Schema (draft 2020-12) of a scenario file, built from the key declarations.

``delayfleet schema`` prints it; an editor that knows TOML schemas (Taplo, Even Better
TOML) then completes keys, shows their documentation and flags unknown keys and
out-of-range values as you type. It checks each key on its own; what needs several keys
at once (an edge naming a missing robot, a disconnected graph, record_hz <= rate_hz)
only ``delayfleet validate`` reports.
"""

from __future__ import annotations

from typing import Any

from delayfleet.scenario.model import (
    MAX_ROBOTS,
    SCHEMA_VERSION,
    SECTIONS,
    JitterSpec,
    Key,
    LinkSpec,
    NetemConfig,
    NetemEvent,
    RandomStart,
    StartConfig,
    choices,
    key_fields,
    structured_of,
)

__all__ = ["scenario_json_schema"]


def _describe(doc: str, unit: str = "", range_text: str = "") -> str:
    extra = ", ".join(p for p in (unit, range_text) if p)
    return f"{doc} [{extra}]" if extra else doc


def _scalar(spec: Key, tp: Any) -> dict[str, Any]:
    out: dict[str, Any]
    words = choices(tp)
    if words is not None:
        out = {"enum": list(words)}
    elif tp is str:
        out = {"type": "string"}
        if spec.pattern:
            out["pattern"] = f"^{spec.pattern}$"
    elif tp is bool:
        out = {"type": "boolean"}
    else:
        out = {"type": "integer" if tp is int else "number"}
        bounds: dict[str, Any] = {}
        if spec.lo is not None:
            bounds["exclusiveMinimum" if spec.lo_open else "minimum"] = spec.lo
        if spec.hi is not None:
            bounds["maximum"] = spec.hi
        if spec.zero_ok:
            out["anyOf"] = [{"const": 0}, bounds]
        else:
            out.update(bounds)
    out["description"] = _describe(spec.doc, spec.unit, spec.range_text())
    if not spec.required:
        out["default"] = spec.default
    return out


def _object(cls: type, *, extra: dict[str, Any] | None = None) -> dict[str, Any]:
    """The schema of one table declared by ``cls``: its scalar and structured keys."""
    props: dict[str, Any] = {}
    required: list[str] = []
    for name, spec, tp in key_fields(cls):
        props[name] = _scalar(spec, tp)
        if spec.required:
            required.append(name)
    for name, st in structured_of(cls):
        props[name] = {**st.schema, "description": st.doc} if st.schema else {}
    props.update(extra or {})
    out: dict[str, Any] = {"type": "object", "additionalProperties": False, "properties": props}
    if required:
        out["required"] = required
    return out


def _link(*, override: bool) -> dict[str, Any]:
    jitter = _object(JitterSpec)
    jitter["description"] = next(s.doc for n, s in structured_of(LinkSpec) if n == "jitter")
    extra: dict[str, Any] = {"jitter": jitter}
    if override:
        rid = {"type": "integer", "minimum": 0, "maximum": MAX_ROBOTS - 1}
        extra["from"] = {**rid, "description": "the sending robot"}
        extra["to"] = {**rid, "description": "the receiving robot"}
    out = _object(LinkSpec, extra=extra)
    if override:
        out["required"] = ["from", "to"]
        out["description"] = "override for one directed link (messages from `from` to `to`)"
    else:
        out["description"] = "every directed edge of the formation graph"
    return out


def _event() -> dict[str, Any]:
    out = _object(NetemEvent)
    out["description"] = (NetemEvent.__doc__ or "").split("\n\n")[0].replace("\n", " ")
    out["not"] = {"required": ["links", "robot"]}
    return out


def scenario_json_schema() -> dict[str, Any]:
    """The JSON Schema of a scenario file (a plain dict, ready for ``json.dumps``)."""
    props: dict[str, Any] = {
        "schema": {"const": SCHEMA_VERSION, "description": "schema version (only 1)"}
    }
    for name, cls in SECTIONS.items():
        props[name] = _object(cls)
        if name == "formation":
            props[name]["required"] = ["points"]
    start = _object(StartConfig, extra={"random": _object(RandomStart)})
    start["properties"]["random"]["required"] = ["box"]
    start["properties"]["random"]["description"] = "uniform starts with the run seed"
    start["oneOf"] = [{"required": ["random"]}, {"required": ["positions"]}]
    props["start"] = start
    netem = _object(NetemConfig)
    props["netem"] = {
        "type": "object",
        "additionalProperties": False,
        "properties": {
            **netem["properties"],
            "default": _link(override=False),
            "link": {"type": "array", "items": _link(override=True)},
            "event": {"type": "array", "items": _event()},
        },
    }
    # the order of the file: run, robot, formation, start, control, world, netem
    order = ["schema", "run", "robot", "formation", "start", "control", "world", "netem"]
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": f"delayfleet scenario (schema {SCHEMA_VERSION})",
        "description": "A delayfleet scenario file (TOML). `delayfleet validate FILE` checks "
        "what a schema cannot (edges naming missing robots, a disconnected graph...).",
        "type": "object",
        "additionalProperties": False,
        "required": ["run", "formation", "start"],
        "properties": {k: props[k] for k in order},
    }
