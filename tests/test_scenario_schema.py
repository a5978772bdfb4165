"""The key table behind the scenario: ranges that keep every run finite, messages without
cascades or empty placeholders, the JSON Schema, the compact TOML output, the README table."""

from __future__ import annotations

import json
import math
import re
import tomllib
from pathlib import Path
from typing import Any, get_args

import jsonschema
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from typer.testing import CliRunner

from delayfleet.errors import ScenarioError
from delayfleet.launch.cli import app
from delayfleet.launch.sim import simulate
from delayfleet.scenario import (
    PASSIVITY_MODES,
    bundled_scenario,
    bundled_scenarios,
    load_scenario,
    parse_scenario,
    read_toml,
    scenario_json_schema,
)
from delayfleet.scenario.model import (
    DELAY_MAX_MS,
    SECTIONS,
    JitterSpec,
    Key,
    LinkSpec,
    NetemConfig,
    NetemEvent,
    Passivity,
    RandomStart,
    choices,
    key_fields,
    structured_of,
)
from tests.conftest import issue_map, issues_of, triangle_data

ROOT = Path(__file__).resolve().parents[1]
runner = CliRunner()


def test_the_passivity_modes_are_the_literal_type() -> None:
    assert get_args(Passivity) == PASSIVITY_MODES
    assert PASSIVITY_MODES == ("none", "qp1", "qp2", "dtcbf", "speed_clip")


def _all_keys() -> list[tuple[str, Key, Any]]:
    """(dotted key, spec, type) of every scalar key of a scenario file."""
    out = []
    for section, cls in SECTIONS.items():
        out += [(f"{section}.{n}", s, t) for n, s, t in key_fields(cls)]
    out += [(f"start.random.{n}", s, t) for n, s, t in key_fields(RandomStart)]
    out += [(f"netem.{n}", s, t) for n, s, t in key_fields(NetemConfig)]
    out += [(f"netem.event.{n}", s, t) for n, s, t in key_fields(NetemEvent)]
    out += [(f"netem.default.{n}", s, t) for n, s, t in key_fields(LinkSpec)]
    out += [(f"netem.default.jitter.{n}", s, t) for n, s, t in key_fields(JitterSpec)]
    return out


@pytest.mark.parametrize(("path", "spec", "tp"), _all_keys(), ids=lambda v: str(v)[:40])
def test_every_numeric_key_has_a_finite_documented_range(path: str, spec: Key, tp: Any) -> None:
    if tp not in (int, float):
        return
    assert spec.lo is not None and spec.hi is not None, path
    assert spec.range_text() and spec.doc, path
    if not spec.required:
        assert (spec.zero_ok and spec.default == 0) or (
            (spec.lo < spec.default if spec.lo_open else spec.lo <= spec.default)
            and spec.default <= spec.hi
        ), path


@pytest.mark.parametrize(
    ("override", "path"),
    [
        ("control.rate_hz=1e-300", "control.rate_hz"),
        ("world.record_hz=1e-300", "world.record_hz"),
        ("control.neighbour_timeout_s=1e300", "control.neighbour_timeout_s"),
        ("world.command_timeout_s=1e300", "world.command_timeout_s"),
        ("netem.default.delay_ms=1e308", "netem.default.delay_ms"),
        ("netem.default.delay_ms={ choice = [1, 1e308] }", "netem.default.delay_ms.choice"),
        ("netem.default.jitter={ dist = 'pareto', scale_ms = 1, shape = 0.001 }", ""),
        ("control.alpha=1e308", "control.alpha"),
        ("control.kappa=1e-300", "control.kappa"),
        ("world.odom_rate_hz=1e-300", "world.odom_rate_hz"),
        ("formation.gain=1e308", "formation.gain"),
        ("robot.damping=1e308", "robot.damping"),
    ],
)
def test_values_that_overflowed_at_run_time_are_rejected(override: str, path: str) -> None:
    with pytest.raises(ScenarioError) as info:
        load_scenario("hexagon", [override])
    (issue,) = info.value.issues
    assert issue.path == (path or "netem.default.jitter.shape")
    assert f"[--set {override}]" in issue.message


def test_a_thousand_robots_at_most() -> None:
    data = triangle_data()
    data["formation"]["points"] = [[0.01 * k, 0.0] for k in range(1001)]
    data["start"] = {"random": {"box": [[-1, -1], [1, 1]]}}
    assert issue_map(issues_of(data)) == {
        "formation.points": "needs between 2 and 1000 robots (one point each), got 1001"
    }


# ----------------------------------------------------------------------------- messages


@pytest.mark.parametrize(
    ("points", "path", "message"),
    [
        (None, "formation.points", "is required"),
        ("abc", "formation.points", "must be an array of [x, y] points, got a string"),
        ([[0, 0], [1, "x"], [1, 1]], "formation.points[1]", "must be a pair of finite numbers"),
        ([[0, 0]], "formation.points", "needs between 2 and 1000 robots"),
        ([[0, 0], [1e9, 0], [1, 1]], "formation.points[1]", "must have |coordinates| <= 10000"),
    ],
)
def test_one_bad_points_key_gives_one_issue(points: Any, path: str, message: str) -> None:
    """No cascade: edges, starts, velocities and link overrides that need the robot count
    are not checked against a count of 0 (or 1)."""
    data = triangle_data()
    if points is None:
        del data["formation"]["points"]
    else:
        data["formation"]["points"] = points
    data["formation"]["edges"] = [[0, 1], [1, 2]]
    data["start"]["velocities"] = [[0, 0], [0, 0], [0, 0]]
    data["netem"]["link"] = [{"from": 0, "to": 1, "delay_ms": 3.0}]
    issues = issues_of(data)
    assert [i.path for i in issues] == [path]
    assert message in issues[0].message


@pytest.mark.parametrize("section", ["run", "formation", "start"])
@pytest.mark.parametrize(("value", "message"), [(None, "is required"), (3, "must be a table")])
def test_a_missing_section_gives_one_issue(section: str, value: Any, message: str) -> None:
    """A trial's scenario without [start] read "start: is required" and then "start.
    positions: give exactly one of start.random or start.positions" (what an empty one
    gets), for one cause; without [run], "run.duration_s: is required" too."""
    data = triangle_data()
    if value is None:
        del data[section]
    else:
        data[section] = value
    issues = issues_of(data)
    assert [i.path for i in issues] == [section] and message in issues[0].message
    data["start"] = {}  # there, but empty: what it needs is said
    assert [i.path for i in issues_of(data)][-1:] == ["start.positions"]


def _bad_scenarios() -> list[dict[str, Any]]:
    """Many malformed scenarios, one problem each, to look at the messages."""
    out = []
    for key, value in [
        (("formation", "points"), 3),
        (("formation", "points"), [[0, 0], 3]),
        (("formation", "edges"), 3),
        (("formation", "edges"), [[0]]),
        (("start", "positions"), "x"),
        (("start", "positions"), [[0, 0]]),
        (("start", "velocities"), 5),
        (("start", "velocities"), [[0, "a"]]),
        (("start", "random"), {"box": 1}),
        (("start", "random"), {"box": [[0, 0]]}),
        (("start", "random"), {}),
        (("netem", "link"), 1),
        (("netem", "link"), [1]),
        (("netem", "link"), [{}]),
        (("netem", "default"), {"delay_ms": "x"}),
        (("netem", "default"), {"delay_ms": {"uniform": "x"}}),
        (("netem", "default"), {"jitter": {"dist": "cauchy"}}),
        (("control", "passivity"), "qp9"),
        (("control", "predict_state"), 1),
        (("world", "odom_rate_hz"), 0.01),
        (("run",), 3),
    ]:
        data = triangle_data()
        node: Any = data
        for part in key[:-1]:
            node = node[part]
        if key == ("start", "random"):
            node = data["start"] = {}
        node[key[-1]] = value
        out.append(data)
    return out


@pytest.mark.parametrize("data", _bad_scenarios())
def test_no_message_has_an_empty_placeholder(data: dict[str, Any]) -> None:
    for issue in issues_of(data):
        text = str(issue)
        assert "  " not in text and " s," not in text and " s " not in text, text
        assert not re.search(r"\bof\s+(s|,|$)|\[\]|\(\)|''|\.\.-1", text), text
        assert not text.rstrip().endswith((":", "of", "s]")), text


def test_unknown_keys_without_a_close_match_list_the_valid_keys() -> None:
    data = triangle_data()
    data["netem"]["default"]["zzz"] = 1
    assert issue_map(issues_of(data)) == {
        "netem.default.zzz": "unknown key 'zzz'; valid keys here: delay_ms, jitter, loss, order"
    }


def test_set_errors_name_the_override_and_not_the_file(tmp_path: Path) -> None:
    path = tmp_path / "mine.toml"
    path.write_text(bundled_scenario("hexagon").replace("damping = 0.5", "damping = -1"))
    with pytest.raises(ScenarioError) as info:
        load_scenario(path, ["control.rate_hz=abc", "control.pasivity=qp1"])
    issues = issue_map(info.value.issues)
    assert issues == {
        "robot.damping": "must be >= 0, got -1 (allowed: in [0, 1000])",
        "control.rate_hz": "must be a number, got a string [--set control.rate_hz=abc]",
        "control.pasivity": "unknown key 'pasivity'; did you mean 'passivity'? "
        "[--set control.pasivity=qp1]",
    }
    assert info.value.source == str(path)  # the file has a problem of its own
    result = runner.invoke(app, ["validate", "hexagon", "--set", "control.rate_hz=abc"])
    assert result.exit_code == 2
    assert "invalid scenario --set:" in result.stderr
    assert "control.rate_hz: must be a number, got a string [--set control.rate_hz=abc]" in (
        result.stderr
    )


def test_an_integer_out_of_range_is_shown_as_written() -> None:
    with pytest.raises(ScenarioError) as info:
        load_scenario("hexagon", ["run.seed=99999999999999999999"])
    (issue,) = info.value.issues
    assert "got 99999999999999999999 (allowed:" in issue.message
    with pytest.raises(ScenarioError) as info:
        load_scenario("hexagon", ["run.duration_s=1000000.4"])
    assert "got 1000000.4 (allowed:" in info.value.issues[0].message  # not 1e+06


def test_an_override_of_one_entry_of_an_array_says_to_give_the_whole_array() -> None:
    with pytest.raises(ScenarioError) as info:
        load_scenario("hexagon", ["netem.link.0.delay_ms=5"])
    (issue,) = info.value.issues
    assert issue.message.startswith("--set cannot pick entry 0 of the array of tables netem.link")
    assert "--set 'netem.link=[{ ... }, { ... }]'" in issue.message
    for bracketed in ("netem.link[0].delay_ms=5", "netem.event[0].at_s=3"):  # as TOML paths
        with pytest.raises(ScenarioError) as info:
            load_scenario("partition", [bracketed])
        assert info.value.issues[0].message.startswith("--set cannot pick entry 0 of the array")
    with pytest.raises(ScenarioError) as info:  # a scenario without [[netem.link]]
        load_scenario("paper", ["netem.link.0.delay_ms=5"])
    assert info.value.issues[0].message.startswith(
        "--set cannot pick entry 0 of the array of tables netem.link"
    )
    with pytest.raises(ScenarioError) as info:  # an array of numbers
        load_scenario("hexagon", ["netem.default.delay_ms.uniform.1=200"])
    assert info.value.issues[0].message.startswith(
        "--set cannot pick entry 1 of the array netem.default.delay_ms.uniform: give the whole "
        "array, e.g. --set 'netem.default.delay_ms.uniform=[...]'"
    )
    with pytest.raises(ScenarioError) as info:  # no array there at all
        load_scenario("hexagon", ["control.1=3"])
    assert info.value.issues[0].message == "--set needs dotted.key=value, got 'control.1=3'"
    sc = load_scenario("hexagon", ["netem.link=[{ from = 0, to = 1, delay_ms = 5.0 }]"])
    assert sc.netem.links[(0, 1)].delay.values == (5.0,)  # the bundled 120 ms replaced


def test_an_unknown_section_made_by_an_override_names_the_override() -> None:
    with pytest.raises(ScenarioError) as info:
        load_scenario("hexagon", ["bogus.key=1"])
    (issue,) = info.value.issues
    assert issue.path == "bogus" and issue.message.endswith("[--set bogus.key=1]")
    assert info.value.source == "--set"


def test_the_last_override_of_a_key_is_the_one_named() -> None:
    with pytest.raises(ScenarioError) as info:
        load_scenario("hexagon", ["control.rate_hz=5", "control.rate_hz=abc"])
    (issue,) = info.value.issues
    assert issue.message.endswith("[--set control.rate_hz=abc]")


# ----------------------------------------------------------------------------- any valid run


def _strategy(spec: Key, tp: Any, cap: float | None = None) -> st.SearchStrategy[Any]:
    words = choices(tp)
    if words is not None:
        return st.sampled_from(words)
    if tp is bool:
        return st.booleans()
    assert spec.lo is not None and spec.hi is not None
    if tp is int:
        return st.integers(int(spec.lo), int(spec.hi))
    lo = float(spec.lo)
    hi = min(float(spec.hi), cap) if cap is not None else float(spec.hi)
    if lo > 0 and hi / lo > 1e3:
        # log-uniform over wide ranges, both ends included
        lo_exp, hi_exp = math.log10(lo), math.log10(hi)
        values = st.floats(lo_exp, hi_exp).map(lambda e: min(max(10.0**e, lo), hi))
        values = values.filter(lambda v: v > lo) if spec.lo_open else values
    else:
        values = st.floats(lo, hi, exclude_min=spec.lo_open)
    return st.one_of(st.just(0.0), values) if spec.zero_ok else values


# cheap to simulate: a 10 kHz controller (or 100 kHz records) for 0.2 s takes seconds, so
# those run once, in the test after this one, rather than in every example
_CAPS = {("control", "rate_hz"): 1000.0, ("world", "record_hz"): 1000.0}


def _section(name: str, cls: type, skip: tuple[str, ...] = ()) -> st.SearchStrategy[Any]:
    return st.fixed_dictionaries(
        {},
        optional={
            n: _strategy(s, t, _CAPS.get((name, n)))
            for n, s, t in key_fields(cls)
            if n not in skip and t is not str
        },
    )


_delay_value = st.floats(0, DELAY_MAX_MS)
_delay = st.one_of(
    _delay_value,
    st.tuples(_delay_value, _delay_value).map(lambda p: {"uniform": [min(p), max(p)]}),
    st.tuples(_delay_value, _delay_value).map(lambda p: {"normal": list(p)}),
    st.lists(_delay_value, min_size=1, max_size=4).map(lambda v: {"choice": v}),
)
_link = st.fixed_dictionaries(
    {"delay_ms": _delay, "jitter": _section("jitter", JitterSpec)},
    optional={n: _strategy(s, t) for n, s, t in key_fields(LinkSpec)},
)


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    run=_section("run", SECTIONS["run"], skip=("duration_s",)),
    robot=_section("robot", SECTIONS["robot"]),
    formation=_section("formation", SECTIONS["formation"]),
    control=_section("control", SECTIONS["control"]),
    world=_section("world", SECTIONS["world"]),
    default=_link,
)
def test_any_scenario_inside_the_documented_ranges_runs(
    run: dict[str, Any],
    robot: dict[str, Any],
    formation: dict[str, Any],
    control: dict[str, Any],
    world: dict[str, Any],
    default: dict[str, Any],
) -> None:
    data = read_toml(bundled_scenario("hexagon"), "hexagon")
    data["run"].update(run, duration_s=0.2)
    data["robot"].update(robot)
    data["formation"].update(formation)
    data["control"].update(control)
    data["world"].update(world)
    if data["robot"].get("model") == "unicycle":  # the one model-dependent rule
        data["control"]["predict_state"] = False
    rate = data["world"]["rate_hz"]
    for k in ("record_hz", "odom_rate_hz"):  # the cross-key rules of the ranges
        if k in data["world"]:
            data["world"][k] = min(data["world"][k], rate)
    period_s = 1.0 / data["control"].get("rate_hz", 50.0)
    if data["world"].get("odom_lead_s", 0.0) >= period_s:
        data["world"]["odom_lead_s"] = period_s / 2
    if default["jitter"].get("dist", "none") != "none":
        default["jitter"].setdefault("scale_ms", 1.0)
    data["netem"]["default"] = default
    # the start rule of run.stop_radius_m: the hexagon starts within 1.75 m of the origin
    data["run"]["stop_radius_m"] = max(data["run"].get("stop_radius_m", 100.0), 3.0)
    sc = parse_scenario(data)
    assert parse_scenario(tomllib.loads(sc.to_toml())) == sc
    result = simulate(sc)
    assert result.end_s <= 0.2 + 1e-9


def test_the_fastest_rates_run() -> None:
    sc = load_scenario(
        "hexagon",
        [
            "run.duration_s=0.02",
            "control.rate_hz=10000",
            "world.rate_hz=100000",
            "world.record_hz=100000",
            "world.odom_rate_hz=100000",
        ],
    )
    simulate(sc)


# ----------------------------------------------------------------------------- JSON Schema


@pytest.fixture(scope="module")
def validator() -> jsonschema.Draft202012Validator:
    schema = scenario_json_schema()
    jsonschema.Draft202012Validator.check_schema(schema)
    return jsonschema.Draft202012Validator(schema)


@pytest.mark.parametrize("path", sorted((ROOT / "scenarios").glob("*.toml")), ids=lambda p: p.name)
def test_bundled_files_and_their_resolved_form_satisfy_the_schema(
    validator: jsonschema.Draft202012Validator, path: Path
) -> None:
    validator.validate(tomllib.loads(path.read_text(encoding="utf-8")))
    validator.validate(load_scenario(path).to_dict())


@pytest.mark.parametrize(
    ("where", "value"),
    [
        (("control", "pasivity"), "qp2"),
        (("colour",), 1),
        (("netem", "default", "jitter", "scael"), 1),
        (("control", "rate_hz"), 1e-300),
        (("control", "passivity"), "qp3"),
        (("netem", "default", "delay_ms"), 1e308),
    ],
)
def test_the_schema_rejects_unknown_keys_and_bad_values(
    validator: jsonschema.Draft202012Validator, where: tuple[str, ...], value: Any
) -> None:
    data = tomllib.loads(bundled_scenario("hexagon"))
    node = data
    for part in where[:-1]:
        node = node[part]
    node[where[-1]] = value
    assert not validator.is_valid(data)


def test_schema_command_prints_the_schema() -> None:
    result = runner.invoke(app, ["schema"])
    assert result.exit_code == 0, result.output
    assert json.loads(result.stdout) == scenario_json_schema()
    assert json.loads(result.stdout)["$schema"] == "https://json-schema.org/draft/2020-12/schema"


def test_schema_defaults_come_from_the_key_table() -> None:
    props = scenario_json_schema()["properties"]
    assert props["control"]["properties"]["actuation_delay_s"]["default"] == 0.0
    assert props["control"]["properties"]["passivity"]["enum"] == list(PASSIVITY_MODES)
    assert props["world"]["properties"]["odom_rate_hz"]["default"] == 0.0
    assert props["run"]["required"] == ["duration_s"]


# ----------------------------------------------------------------------------- TOML output


@pytest.mark.parametrize("name", bundled_scenarios())
def test_validate_prints_small_arrays_inline(name: str) -> None:
    result = runner.invoke(app, ["validate", name])
    assert result.exit_code == 0, result.output
    lines = result.stdout.splitlines()
    # never a lone number on a line; a formation point is a line at most
    assert not [ln for ln in lines if re.fullmatch(r"\s*-?[\d.e+-]+,?", ln)]
    assert "velocities = [[0.0, 0.0]," in result.stdout
    events = result.stdout.count("[[netem.event]]")  # eight keys a table
    assert len(lines) < 100 + 9 * events  # ~45 keys, headers and blank lines: not ~250
    assert parse_scenario(tomllib.loads(result.stdout)) == load_scenario(name)


# ----------------------------------------------------------------------------- README


def test_the_readme_key_table_lists_every_key_with_its_default() -> None:
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    section = text[text.index("## Scenario reference") :]
    section = section[: section.index("\n## ", 1)]
    rows = {}
    for line in section.splitlines():
        m = re.match(r"\| `([a-z0-9_.]+)` \| (.*?) \| (.*?) \|", line)
        if m:
            rows[m.group(1)] = (m.group(2), m.group(3))
    expected = {p: (s, t) for p, s, t in _all_keys()}
    structured = {
        f"{section}.{n}" for section, cls in SECTIONS.items() for n, _ in structured_of(cls)
    }
    scalar_readme = {k for k in rows if k in expected}
    assert scalar_readme == set(expected), set(expected) ^ scalar_readme
    assert structured <= set(rows)
    for path, (spec, tp) in expected.items():
        kind, default = rows[path]
        if tp in (int, float):
            assert spec.range_text() in kind, (path, kind)
        if spec.required:
            assert default == "required", path
        elif tp is float:
            assert float(default) == spec.default, path
        elif tp is bool:
            assert default == str(spec.default).lower(), path
        else:
            assert default.strip('"') == str(spec.default), path
