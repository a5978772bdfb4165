"""Scenario files, schema v1: typed, validated in one place, resolved before anything runs.

A scenario is a TOML file (see README, "Scenario reference"). :func:`load_scenario` parses
it, applies ``--set dotted.key=value`` overrides, validates every key (unknown keys, wrong
types, out-of-range values, edges naming missing robots, a disconnected graph...) and
returns a frozen :class:`Scenario` in which every default is filled in and every random
draw that belongs to the scenario itself (start positions) is made with the run seed.
All problems are collected and raised together as one :class:`ScenarioError`, each with
its dotted key path.

Units: metres, seconds, milliseconds where a key ends in ``_ms``, hertz for ``_hz``.

The package:

- :mod:`.model`: the frozen dataclasses. Each scalar key is one field declared with its
  type, default, range, unit and documentation; the reader, the TOML writer and the JSON
  Schema all read that one declaration.
- :mod:`.reader`: TOML text (syntax errors with their line), ``--set`` overrides, and the
  table view that records issues with dotted paths and reports unknown keys with the
  closest valid one.
- :mod:`.sections`: one reader per table, the checks across keys, and the entry points.
- :mod:`.json_schema`: the JSON Schema of a scenario file (``delayfleet schema``).
- :mod:`.writer`: the compact TOML writer behind :meth:`Scenario.to_toml`.

Why not pydantic (v2 is installed, as a dependency of typer): it would give ``extra=
"forbid"``, key paths and a JSON Schema for free, but its messages are worse where it
matters here. A ``delay_ms`` that is a number or one of three tables reports every
branch of the union it failed; strict mode is needed to stop ``"10"`` becoming 10.0,
and then the message names Python types rather than TOML ones; the checks across keys
(edges naming robots that do not exist, starts versus robot count, link overrides on
non-edges) run as model validators only once the fields validated, so the errors of one
file arrive in rounds rather than all at once; and it would make a transitive
dependency a direct one. A hand-written reader driven by a declarative field table keeps
the messages (tested in tests/test_scenario*.py) and still writes every default, range
and description once, for the reader, the writer and the schema.
"""

from __future__ import annotations

from delayfleet.scenario.json_schema import scenario_json_schema
from delayfleet.scenario.model import (
    JITTER_DISTS,
    MAX_ROBOTS,
    MISSING,
    PASSIVITY_MODES,
    SCHEMA_VERSION,
    STREAM_LINK_BASE,
    STREAM_LINK_EVENTS,
    STREAM_LINK_MESSAGES,
    STREAM_START,
    ControlConfig,
    DelayKind,
    DelaySpec,
    Edge,
    FormationConfig,
    Hold,
    JitterDist,
    JitterSpec,
    LinkSpec,
    NetemConfig,
    NetemEvent,
    Order,
    Passivity,
    Phase,
    RobotConfig,
    RunConfig,
    Scenario,
    SolverName,
    StartConfig,
    WorldConfig,
    seed_entropy,
)
from delayfleet.scenario.reader import apply_overrides, override_value, read_toml
from delayfleet.scenario.sections import (
    bundled_scenario,
    bundled_scenarios,
    load_scenario,
    parse_scenario,
)

__all__ = [
    "JITTER_DISTS",
    "MAX_ROBOTS",
    "MISSING",
    "PASSIVITY_MODES",
    "SCHEMA_VERSION",
    "STREAM_LINK_BASE",
    "STREAM_LINK_EVENTS",
    "STREAM_LINK_MESSAGES",
    "STREAM_START",
    "ControlConfig",
    "DelayKind",
    "DelaySpec",
    "Edge",
    "FormationConfig",
    "Hold",
    "JitterDist",
    "JitterSpec",
    "LinkSpec",
    "NetemConfig",
    "NetemEvent",
    "Order",
    "Passivity",
    "Phase",
    "RobotConfig",
    "RunConfig",
    "Scenario",
    "SolverName",
    "StartConfig",
    "WorldConfig",
    "apply_overrides",
    "bundled_scenario",
    "bundled_scenarios",
    "load_scenario",
    "override_value",
    "parse_scenario",
    "read_toml",
    "scenario_json_schema",
    "seed_entropy",
]
