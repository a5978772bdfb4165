"""Scenario schema v1: every kind of error with its dotted path, overrides, round trips."""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Any

import pytest
from hypothesis import given
from hypothesis import strategies as st

from delayfleet.errors import DelayfleetError, ScenarioError
from delayfleet.scenario import (
    apply_overrides,
    bundled_scenario,
    bundled_scenarios,
    load_scenario,
    parse_scenario,
)
from tests.conftest import hexagon, issue_map, issues_of, triangle_data


def test_triangle_is_valid_and_resolved() -> None:
    sc = parse_scenario(triangle_data())
    assert sc.robots == 3
    assert len(sc.formation.edges) == 3  # "complete"
    assert sc.formation.edges[0].d == pytest.approx(((0.26) ** 2 + 0.45**2) ** 0.5)
    # defaults filled in
    assert sc.control.h0 == 0.02 and sc.control.hold == "applied" and sc.run.stop_radius_m == 100
    # every directed link of the graph has a resolved spec
    assert set(sc.netem.links) == {(i, j) for i in range(3) for j in range(3) if i != j}


# ----------------------------------------------------------------------------- unknown keys


@pytest.mark.parametrize(
    ("where", "path", "message"),
    [
        (
            ("colour",),
            "colour",
            "unknown key 'colour'; valid keys here: "
            "schema, run, robot, formation, start, control, world, netem",
        ),
        (
            ("run", "durations"),
            "run.durations",
            "unknown key 'durations'; did you mean 'duration_s'?",
        ),
        (("control", "rate"), "control.rate", "unknown key 'rate'; did you mean 'rate_hz'?"),
        (
            ("control", "pasivity"),
            "control.pasivity",
            "unknown key 'pasivity'; did you mean 'passivity'?",
        ),
        (
            ("world", "recordhz"),
            "world.recordhz",
            "unknown key 'recordhz'; did you mean 'record_hz'?",
        ),
        (
            ("netem", "default", "dealy_ms"),
            "netem.default.dealy_ms",
            "unknown key 'dealy_ms'; did you mean 'delay_ms'?",
        ),
    ],
)
def test_unknown_key_reports_dotted_path_and_the_closest_key(
    where: tuple[str, ...], path: str, message: str
) -> None:
    data = triangle_data()
    node: dict[str, Any] = data
    for part in where[:-1]:
        node = node[part]
    node[where[-1]] = 1
    assert issue_map(issues_of(data)) == {path: message}


def test_unknown_keys_deep_inside_tables_and_arrays() -> None:
    data = triangle_data()
    data["netem"]["default"]["jitter"] = {"dist": "uniform", "scale_ms": 2.0, "scael": 1}
    data["netem"]["link"] = [{"from": 0, "to": 1, "delay_ms": 5.0, "odrer": "fifo"}]
    data["start"] = {"random": {"box": [[-1, -1], [1, 1]], "min_sep": 0.1}}
    data["netem"]["default"]["delay_ms"] = {"uniformly": [0, 1]}
    issues = issue_map(issues_of(data))
    assert issues == {
        "netem.default.jitter.scael": "unknown key 'scael'; did you mean 'scale_ms'?",
        "netem.link[0].odrer": "unknown key 'odrer'; did you mean 'order'?",
        "start.random.min_sep": "unknown key 'min_sep'; did you mean 'min_separation'?",
        "netem.default.delay_ms.uniformly": "unknown key 'uniformly'; did you mean 'uniform'?",
    }


# ----------------------------------------------------------------------------- types, ranges


@pytest.mark.parametrize(
    ("section", "key", "value", "message"),
    [
        ("run", "duration_s", "10", "must be a number, got a string"),
        ("run", "duration_s", True, "must be a number, got a boolean"),
        ("run", "seed", 1.5, "must be an integer, got a float"),
        ("run", "name", 3, "must be a string, got an integer"),
        ("control", "passivity", ["qp2"], "must be a string, got an array"),
        ("control", "kappa", {"v": 1}, "must be a number, got a table"),
        ("robot", "damping", "high", "must be a number, got a string"),
    ],
)
def test_wrong_types(section: str, key: str, value: object, message: str) -> None:
    data = triangle_data()
    data.setdefault(section, {})[key] = value
    assert issue_map(issues_of(data)) == {f"{section}.{key}": message}


@pytest.mark.parametrize(
    ("section", "key", "value", "fragment"),
    [
        ("run", "duration_s", 0.0, "must be > 0"),
        ("run", "duration_s", -1.0, "must be > 0"),
        ("run", "seed", -1, "must be >= 0"),
        ("robot", "damping", -0.1, "must be >= 0"),
        ("control", "rate_hz", 0.0, "must be >= 0.1, got 0 (allowed: in [0.1, 10000])"),
        ("control", "rate_hz", 1e6, "must be <= 10000"),
        ("control", "kappa", 0.0, "must be >= 1e-12"),
        ("control", "h0", -0.01, "must be >= 0"),
        ("control", "passivity", "cbf", "must be one of none, qp1, qp2, dtcbf, speed_clip"),
        ("control", "hold", "zoh", "must be one of applied, split"),
        ("world", "record_hz", 2000.0, "must be <= world.rate_hz (1000)"),
        ("run", "name", "my run", "must use only letters"),
    ],
)
def test_out_of_range(section: str, key: str, value: object, fragment: str) -> None:
    data = triangle_data()
    data[section][key] = value
    issues = issue_map(issues_of(data))
    assert list(issues) == [f"{section}.{key}"]
    assert fragment in issues[f"{section}.{key}"]


@pytest.mark.parametrize(
    ("key", "value", "fragment"),
    [
        ("loss", 1.5, "must be <= 1"),
        ("loss", -0.5, "must be >= 0"),
        ("delay_ms", -3.0, "must be a finite number >= 0"),
        ("order", "lifo", "must be one of fifo, any"),
    ],
)
def test_link_fields_out_of_range(key: str, value: object, fragment: str) -> None:
    data = triangle_data()
    data["netem"]["default"][key] = value
    issues = issue_map(issues_of(data))
    assert list(issues) == [f"netem.default.{key}"]
    assert fragment in issues[f"netem.default.{key}"]


def test_delay_distribution_errors() -> None:
    data = triangle_data()
    data["netem"]["default"]["delay_ms"] = {"uniform": [5.0, 1.0]}
    assert "needs lo <= hi" in issue_map(issues_of(data))["netem.default.delay_ms.uniform"]
    data["netem"]["default"]["delay_ms"] = {"normal": [5.0]}
    assert "exactly 2 values" in issue_map(issues_of(data))["netem.default.delay_ms.normal"]
    data["netem"]["default"]["delay_ms"] = {"choice": []}
    assert "must not be empty" in issue_map(issues_of(data))["netem.default.delay_ms.choice"]


def test_jitter_needs_a_scale() -> None:
    data = triangle_data()
    data["netem"]["default"]["jitter"] = {"dist": "exponential"}
    assert issue_map(issues_of(data)) == {
        "netem.default.jitter.scale_ms": 'is required for dist = "exponential"'
    }


def test_missing_required_sections() -> None:
    issues = issue_map(issues_of({"schema": 1}))
    # each missing section once; nothing that only follows from it (run.duration_s)
    assert issues == {"run": "is required", "formation": "is required", "start": "is required"}


def test_wrong_schema_version() -> None:
    data = triangle_data()
    data["schema"] = 2
    assert "reads schema 1, got 2" in issue_map(issues_of(data))["schema"]


# ----------------------------------------------------------------------------- the graph


def test_edge_naming_a_missing_robot() -> None:
    data = triangle_data()
    data["formation"]["edges"] = [[0, 1], [1, 2], [2, 7]]
    issues = issue_map(issues_of(data))
    assert list(issues) == ["formation.edges[2]"]
    assert "names robot 7, but there are 3 robots" in issues["formation.edges[2]"]


def test_self_loop_and_duplicate_edges() -> None:
    data = triangle_data()
    data["formation"]["edges"] = [[0, 1], [1, 1], [1, 0], [1, 2]]
    issues = issue_map(issues_of(data))
    assert issues == {
        "formation.edges[1]": "is a self-loop on robot 1",
        "formation.edges[2]": "duplicates the edge 0-1",
    }


def test_coincident_target_points_are_refused_on_either_kind_of_graph() -> None:
    """Two robots with one target point: an edge between them has d_ij = 0, which the
    law cannot hold (a trial's scenario validated, ran, and then its own log did not
    parse: "formation.edges[0]: desired distance must be ... > 0")."""
    data = triangle_data()
    data["formation"]["points"] = [[0.0, 0.0], [0.0, 0.0], [1.0, 0.0]]
    data["formation"]["edges"] = "complete"
    issues = issue_map(issues_of(data))
    assert list(issues) == ["formation.points"]
    assert "robots 0 and 1 have the same target point" in issues["formation.points"]
    data["formation"]["edges"] = [[0, 1], [1, 2]]
    issues = issue_map(issues_of(data))
    assert issues == {"formation.edges[0]": "robots 0 and 1 have the same target point"}
    data["formation"]["edges"] = [[0, 2], [1, 2]]  # not neighbours: allowed
    assert parse_scenario(data).formation.neighbours(0) == [(2, 1.0)]


def test_malformed_edges() -> None:
    data = triangle_data()
    data["formation"]["edges"] = [[0, 1, -0.3], [0, "b"], [1, 2]]
    issues = issue_map(issues_of(data))
    assert "desired distance must be a finite number > 0" in issues["formation.edges[0]"]
    assert "integer robot ids" in issues["formation.edges[1]"]


@pytest.mark.parametrize("bad", [[0, 1, -0.3], [0, 1, "0.3"], [0, 1, 0.3, 3], [1, 0, 0.0]])
def test_an_edge_with_a_bad_distance_is_its_only_issue(bad: list[Any]) -> None:
    """Its robots stay linked for the checks of the graph: a path 0-1-2 whose first edge
    has a bad distance is not also 'disconnected', and a link override on 0 -> 1 is not
    also 'not neighbours' (a trial got both, for one mistake)."""
    data = triangle_data()
    data["formation"]["edges"] = [bad, [1, 2]]
    data["netem"]["link"] = [{"from": 0, "to": 1, "delay_ms": 5.0}]
    issues = issue_map(issues_of(data))
    assert list(issues) == ["formation.edges[0]"], issues


def test_disconnected_graph() -> None:
    data = triangle_data()
    data["formation"]["points"] = [[0, 0], [1, 0], [0, 1], [1, 1]]
    data["start"]["positions"] = [[0, 0], [2, 0], [0, 2], [2, 2]]
    data["formation"]["edges"] = [[0, 1], [2, 3]]
    assert issue_map(issues_of(data)) == {
        "formation.edges": "the formation graph is disconnected: every robot must be reachable"
    }


def test_netem_link_on_a_non_edge_and_unknown_robot_and_duplicate() -> None:
    data = triangle_data()
    data["formation"]["edges"] = [[0, 1], [1, 2]]
    data["netem"]["link"] = [
        {"from": 0, "to": 2, "delay_ms": 5.0},  # 0-2 is not an edge
        {"from": 0, "to": 9, "delay_ms": 5.0},
        {"from": 1, "to": 2, "delay_ms": 5.0},
        {"from": 1, "to": 2, "delay_ms": 6.0},
    ]
    issues = issue_map(issues_of(data))
    assert issues == {
        "netem.link[0]": "robots 0 and 2 are not neighbours in the formation graph",
        "netem.link[1].to": "names robot 9, but there are 3 robots (ids 0..2)",
        "netem.link[3]": "duplicates the override of link 1 -> 2",
    }


def test_netem_link_override_applies_to_one_direction_only() -> None:
    data = triangle_data()
    data["netem"]["link"] = [{"from": 0, "to": 1, "delay_ms": 5.0, "loss": 0.5}]
    sc = parse_scenario(data)
    assert sc.netem.links[(0, 1)].delay.values == (5.0,)
    assert sc.netem.links[(0, 1)].loss == 0.5
    assert sc.netem.links[(1, 0)] == sc.netem.default


# ----------------------------------------------------------------------------- starts


def test_start_box_too_small_for_min_separation() -> None:
    data = triangle_data()
    data["start"] = {"random": {"box": [[0.0, 0.0], [0.1, 0.1]], "min_separation": 1.0}}
    assert issue_map(issues_of(data)) == {
        "start.random.min_separation": "cannot place 3 robots 1 m apart in the box"
    }


def test_random_starts_respect_box_and_separation_and_seed() -> None:
    data = triangle_data()
    data["start"] = {"random": {"box": [[-1.0, -0.5], [1.0, 0.5]], "min_separation": 0.4}}
    a = parse_scenario(data)
    b = parse_scenario(data)
    data["run"]["seed"] = 1
    c = parse_scenario(data)
    assert a.start.positions == b.start.positions != c.start.positions
    for p in a.start.positions:
        assert -1.0 <= p[0] <= 1.0 and -0.5 <= p[1] <= 0.5
    pts = a.start.positions
    for i in range(3):
        for j in range(i + 1, 3):
            assert ((pts[i][0] - pts[j][0]) ** 2 + (pts[i][1] - pts[j][1]) ** 2) ** 0.5 >= 0.4


def test_start_needs_exactly_one_of_random_or_positions() -> None:
    data = triangle_data()
    data["start"]["random"] = {"box": [[0, 0], [1, 1]]}
    assert "give exactly one" in issue_map(issues_of(data))["start.random"]
    data["start"] = {"positions": [[0, 0], [1, 1]]}
    assert issue_map(issues_of(data)) == {
        "start.positions": "has 2 entries, but there are 3 robots"
    }


# ----------------------------------------------------------------------------- collecting


def test_every_error_is_collected_at_once() -> None:
    data = triangle_data()
    data["run"]["duration_s"] = -2.0
    data["run"]["bogus"] = 1
    data["control"]["passivity"] = "magic"
    data["robot"]["damping"] = "x"
    data["formation"]["edges"] = [[0, 1], [1, 1], [1, 2]]
    data["netem"]["default"]["loss"] = 2.0
    with pytest.raises(ScenarioError) as info:
        parse_scenario(data, source="demo.toml")
    paths = [i.path for i in info.value.issues]
    assert sorted(paths) == sorted(
        [
            "run.duration_s",
            "run.bogus",
            "control.passivity",
            "robot.damping",
            "formation.edges[1]",
            "netem.default.loss",
        ]
    )
    text = str(info.value)
    assert text.startswith("invalid scenario demo.toml:")
    assert all(f"  - {p}: " in text for p in paths)
    assert isinstance(info.value, DelayfleetError)


def test_toml_syntax_error_reports_the_line(tmp_path: Path) -> None:
    path = tmp_path / "bad.toml"
    path.write_text('schema = 1\n[run]\nname = "x"\nduration_s = = 3\n', encoding="utf-8")
    with pytest.raises(ScenarioError) as info:
        load_scenario(path)
    (issue,) = info.value.issues
    assert issue.line == 4
    assert issue.message.startswith("TOML syntax error")
    assert "  - line 4: TOML syntax error" in str(info.value)
    assert info.value.source == str(path)


def test_missing_file_and_unknown_bundled_name() -> None:
    with pytest.raises(ScenarioError) as info:
        load_scenario("no/such/file.toml")
    assert [i.message for i in info.value.issues] == ["no such file"]  # a path, not a name
    with pytest.raises(ScenarioError) as info:
        load_scenario("hexgon")
    assert "not a bundled scenario (hexagon, paper, partition, robotarium)" in str(info.value)


# ----------------------------------------------------------------------------- --set


def test_set_overrides_are_typed_by_the_schema() -> None:
    sc = load_scenario(
        "hexagon",
        [
            "run.seed=3",  # int
            "control.kappa=0.5",  # float
            "control.alpha=4",  # int where a float is wanted: accepted
            "control.passivity=dtcbf",  # bare string
            'run.name="quoted"',  # TOML string
            "netem.default.delay_ms={ uniform = [0, 100] }",  # inline table
            "netem.default.jitter={ dist = 'normal', scale_ms = 2.5 }",
        ],
    )
    assert sc.run.seed == 3
    assert sc.control.kappa == 0.5
    assert sc.control.alpha == 4.0 and isinstance(sc.control.alpha, float)
    assert sc.control.passivity == "dtcbf"
    assert sc.run.name == "quoted"
    assert sc.netem.default.delay.kind == "uniform"
    assert sc.netem.default.delay.values == (0.0, 100.0)
    assert sc.netem.default.jitter.dist == "normal" and sc.netem.default.jitter.scale_ms == 2.5
    # the 0 -> 1 override of the file keeps its own delay, the others take the new default
    assert sc.netem.links[(0, 1)].delay.values == (120.0,)
    assert sc.netem.links[(1, 0)].delay.kind == "uniform"


def test_set_values_still_go_through_validation() -> None:
    with pytest.raises(ScenarioError) as info:
        load_scenario("hexagon", ["run.seed=abc", "control.rate_hz=-5", "control.bogus=1"])
    assert issue_map(info.value.issues) == {
        "run.seed": "must be an integer, got a string [--set run.seed=abc]",
        "control.rate_hz": "must be >= 0.1, got -5 (allowed: in [0.1, 10000]) "
        "[--set control.rate_hz=-5]",
        "control.bogus": "unknown key 'bogus'; valid keys here: rate_hz, passivity, alpha, "
        "kappa, h0, hold, solver, speed_limit, phase, start_neighbours, neighbour_timeout_s, "
        "predict_state, actuation_delay_s [--set control.bogus=1]",
    }
    # every issue comes from an override: the error names --set, not the file
    assert info.value.source == "--set"


@pytest.mark.parametrize(
    ("overrides", "path", "merged"),
    [
        (["netem.default.delay_ms.normal=[50.0, 10.0]"], "netem.default.delay_ms", "netem.default.delay_ms"),
        (["netem.default.jitter.dist=pareto"], "netem.default.jitter.scale_ms", "netem.default.jitter"),
        (["formation.points=[[0, 0], [1, 0]]", "start.positions=[[0, 0], [2, 0]]"], "start.random", "start"),
    ],
)  # fmt: skip
def test_a_set_merged_into_the_files_table_is_named_with_how_to_replace_it(
    overrides: list[str], path: str, merged: str
) -> None:
    """A --set of a key merges into the file's table: the issue is at a key of the file's
    (its line), caused by the override, which it did not name (a new user's trial)."""
    with pytest.raises(ScenarioError) as info:
        load_scenario("hexagon", overrides)
    message = issue_map(info.value.issues)[path]
    named = next(o for o in reversed(overrides) if o.split("=")[0].startswith(merged))
    assert message.endswith(
        f"[--set {named} merged into the file's {merged}: to replace it whole, "
        f"--set '{merged}={{ ... }}']"
    ), message


def test_a_set_of_a_name_that_reads_as_a_number_says_how_to_quote_it() -> None:
    with pytest.raises(ScenarioError) as info:
        load_scenario("hexagon", ["run.name=2024"])
    assert issue_map(info.value.issues) == {
        "run.name": "must be a string, got an integer (as a string: --set 'run.name=\"2024\"')"
        " [--set run.name=2024]"
    }
    assert load_scenario("hexagon", ['run.name="2024"']).run.name == "2024"  # as it says
    # a --set of the table holding it: no such hint (quoting the table is no fix)
    with pytest.raises(ScenarioError) as info:
        load_scenario("hexagon", ["run={ name = 2024, duration_s = 3 }"])
    assert "as a string" not in issue_map(info.value.issues)["run.name"]


def test_every_set_merged_into_the_table_is_named() -> None:
    """Which of two --set of one table caused its problem is not known: both are named
    (the last one was, shape = 2, where dist = pareto wanted scale_ms)."""
    with pytest.raises(ScenarioError) as info:
        load_scenario(
            "hexagon", ["netem.default.jitter.dist=pareto", "netem.default.jitter.shape=2"]
        )
    message = issue_map(info.value.issues)["netem.default.jitter.scale_ms"]
    assert (
        "[--set netem.default.jitter.dist=pareto, --set netem.default.jitter.shape=2 merged"
        in message
    )


def test_a_files_own_issue_is_not_blamed_on_a_set_beside_it(tmp_path: Path) -> None:
    hexagon = Path(__file__).parent.parent / "scenarios" / "hexagon.toml"
    bad = tmp_path / "bad.toml"
    bad.write_text(hexagon.read_text(encoding="utf-8").replace('name = "hexagon"', "name = 5"))
    with pytest.raises(ScenarioError) as info:
        load_scenario(str(bad), ["run.duration_s=4"])
    assert issue_map(info.value.issues) == {"run.name": "must be a string, got an integer"}


@pytest.mark.parametrize(
    ("text", "path", "fragment"),
    [
        ("run.seed", "run.seed", "needs dotted.key=value"),
        ("=3", "=3", "needs dotted.key=value"),
        ("run..seed=3", "run..seed", "needs dotted.key=value"),
        ("run.name.first=3", "run.name", "is not a table"),
    ],
)
def test_malformed_set(text: str, path: str, fragment: str) -> None:
    with pytest.raises(ScenarioError) as info:
        apply_overrides({"run": {"name": "x"}}, [text])
    (issue,) = info.value.issues
    assert issue.path == path and fragment in issue.message
    assert info.value.source == "--set"


def test_set_does_not_modify_the_input() -> None:
    data = triangle_data()
    out = apply_overrides(data, ["run.seed=5", "new.table.key=1"])
    assert data == triangle_data()
    assert out["run"]["seed"] == 5 and out["new"] == {"table": {"key": 1}}


# ----------------------------------------------------------------------------- round trips


@pytest.mark.parametrize("name", bundled_scenarios())
def test_bundled_scenarios_round_trip(name: str) -> None:
    sc = load_scenario(name)
    again = parse_scenario(tomllib.loads(sc.to_toml()))
    assert again == sc
    # and the resolved form is itself a fixed point
    assert again.to_toml() == sc.to_toml()


def test_bundled_names() -> None:
    assert bundled_scenarios() == ["hexagon", "paper", "partition", "robotarium"]
    assert load_scenario(None) == load_scenario("hexagon")


_delay = st.one_of(
    st.floats(0, 500).map(lambda v: v),
    st.tuples(st.floats(0, 100), st.floats(0, 100)).map(lambda p: {"uniform": [min(p), max(p)]}),
    st.tuples(st.floats(0, 100), st.floats(0, 50)).map(lambda p: {"normal": list(p)}),
    st.lists(st.floats(0, 300), min_size=1, max_size=4).map(lambda v: {"choice": v}),
)
_jitter = st.fixed_dictionaries(
    {"dist": st.sampled_from(["none", "uniform", "normal", "exponential", "pareto"])},
    optional={"scale_ms": st.floats(0, 50), "shape": st.floats(1.01, 5)},
).filter(lambda j: j["dist"] == "none" or "scale_ms" in j)


@given(
    seed=st.integers(0, 2**32),
    passivity=st.sampled_from(["none", "qp1", "qp2", "dtcbf", "speed_clip"]),
    hold=st.sampled_from(["applied", "split"]),
    rate=st.floats(1, 1000),
    kappa=st.floats(1e-9, 1e3),
    delay=_delay,
    jitter=_jitter,
    loss=st.floats(0, 1),
    override=st.booleans(),
)
def test_any_resolved_scenario_round_trips(
    seed: int,
    passivity: str,
    hold: str,
    rate: float,
    kappa: float,
    delay: Any,
    jitter: dict[str, Any],
    loss: float,
    override: bool,
) -> None:
    data = triangle_data()
    data["run"]["seed"] = seed
    data["start"] = {"random": {"box": [[-1, -1], [1, 1]], "min_separation": 0.1}}
    data["control"].update(passivity=passivity, hold=hold, rate_hz=rate, kappa=kappa)
    data["netem"]["default"] = {"delay_ms": delay, "jitter": jitter, "loss": loss}
    if override:
        data["netem"]["link"] = [{"from": 2, "to": 0, "jitter": jitter, "order": "any"}]
    sc = parse_scenario(data)
    assert parse_scenario(tomllib.loads(sc.to_toml())) == sc


def test_an_identity_names_the_keys_in_which_two_scenarios_differ() -> None:
    a = load_scenario("hexagon")
    b = load_scenario("hexagon", ["control.passivity=dtcbf", "world.rate_hz=500"])
    assert a.identity().startswith(a.digest() + ".")
    assert len(a.fingerprint()) == 2 * len(a.key_paths())
    assert a.differing_keys(a.identity()) == []
    assert a.differing_keys(b.identity()) == ["control.passivity", "world.rate_hz"]
    c = load_scenario("hexagon", ["formation.points=[[0, 1], [1, 0], [0, -1], [-1, 0]]"])
    named = a.differing_keys(c.identity())
    assert named is not None and "formation.points" in named
    assert a.differing_keys(b.digest()) is None  # no fingerprint to compare
    assert a.differing_keys(b.digest() + ".00") is None  # another set of keys


def test_a_start_beyond_the_stop_radius_is_refused() -> None:
    data = triangle_data()
    data["run"]["stop_radius_m"] = 1.0
    data["start"] = {"positions": [[0.0, 1.0], [-0.6, -0.8], [0.9, 0.5]]}  # |z_2| = 1.03 m
    with pytest.raises(ScenarioError) as err:
        parse_scenario(data)
    assert (
        "robot 2 starts beyond run.stop_radius_m = 1 m"
        in issue_map(err.value.issues)["start.positions"]
    )
    data["start"] = {"positions": [[0.0, 1.0], [-0.6, -0.8], [0.8, 0.6]]}  # exactly on it
    parse_scenario(data)


def _triangle_file(tmp_path: Path) -> Path:
    import tomli_w

    path = tmp_path / "tri.toml"
    path.write_text(tomli_w.dumps(triangle_data()))
    return path


def test_start_messages_name_the_entry_its_value_and_say_radians(tmp_path: Path) -> None:
    """A heading in degrees: each bad entry with its value and the radians it meant; one
    below 100 but beyond a turn is a warning; a bad robot.model makes no follow-on error
    about headings; values appear as TOML writes them."""
    from delayfleet.scenario.advice import start_warnings

    base = ["robot.model=unicycle", "start.positions=[[0, 0], [1, 0], [0, 1]]"]
    with pytest.raises(ScenarioError) as info:
        load_scenario(_triangle_file(tmp_path), [*base, "start.headings=[0, 90, 180]"])
    assert [str(i) for i in info.value.issues] == [
        "start.headings[2]: must have |theta| <= 100 rad, got 180 (headings are in radians: "
        "180 degrees is 3.14159 rad) [--set start.headings=[0, 90, 180]]"
    ]
    sc = load_scenario(_triangle_file(tmp_path), [*base, "start.headings=[0, 90, 1.5]"])
    assert start_warnings(sc) == [
        "start.headings[1] = 90 is more than a full turn (headings are read in radians); "
        "if it is in degrees, 90 degrees is 1.5708 rad"
    ]
    with pytest.raises(ScenarioError) as info:
        load_scenario(
            _triangle_file(tmp_path), ["robot.model=diffdrive", "start.headings=[0, 1, 2]"]
        )
    assert [i.path for i in info.value.issues] == ["robot.model"]
    assert 'got "diffdrive"' in info.value.issues[0].message
    with pytest.raises(ScenarioError) as info:
        load_scenario(_triangle_file(tmp_path), ['start.positions=[[0, 0], [1, "x"], [0, 1]]'])
    assert 'got [1, "x"]' in info.value.issues[0].message


def test_starts_outside_the_arena_are_a_warning(tmp_path: Path) -> None:
    from delayfleet.scenario.advice import start_warnings

    inside = load_scenario(_triangle_file(tmp_path), ["world.arena=[[-1, -1], [2, 2]]"])
    assert start_warnings(inside) == []
    sc = load_scenario(_triangle_file(tmp_path), ["world.arena=[[-0.5, -0.5], [0.5, 0.5]]"])
    (w,) = start_warnings(sc)
    assert (
        w.startswith("start: robot(s) ") and "outside world.arena [[-0.5, -0.5], [0.5, 0.5]]" in w
    )


_TOML_VALUES = st.recursive(
    st.booleans()
    | st.integers(-(2**63), 2**63 - 1)
    | st.floats(allow_nan=False)
    | st.text(max_size=8)
    | st.dates(),
    lambda inner: (
        st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=4), inner, max_size=3)
    ),
    max_leaves=8,
)


@given(_TOML_VALUES)
def test_messages_show_values_as_toml_that_reads_them_back(value: Any) -> None:
    """shown() writes what TOML reads back as the same value (strings with quotes,
    backslashes and control characters, keys that need quotes, dates, infinities)."""
    from delayfleet.scenario.reader import shown

    assert tomllib.loads(f"v = {shown(value)}")["v"] == value


KEYED = """# c
[run]
name = "x"  # = not a key

[control]
rate_hz = "fifty"
desc = \"\"\"
a = b
[not.a.table]
\"\"\"
[netem.default]
loss = 1.5
jitter = { scale_ms = 20 }

[[netem.link]]
from = 0
delay_ms = 5

[[netem.link]]
from = 1
dealy_ms = 5
[netem.link.jitter]
dist = "normal"

[start]
positions = [
  [0, 0],
  [1, 1]
]
"quoted key" = 1
after = 1
"""


def test_key_lines_places_keys_tables_and_array_entries() -> None:
    """Issues name a key path; the file's line is found by a line scanner: tables by their
    header, arrays of tables by their 0-based entry, a value in an inline table or array on
    its key's line, nothing in a string or an array spanning lines; a missing key or one
    only a table above it is written for has no line."""
    from delayfleet.scenario.reader import key_lines, line_of

    lines = key_lines(KEYED)
    at = lines.at
    assert at["run"] == 2 and at["run.name"] == 3 and at["control.desc"] == 7
    assert "a" not in at and "not.a.table" not in at and "control.a" not in at
    assert at["netem.link[1].dealy_ms"] == 21 and at["netem.link[1].jitter.dist"] == 23
    assert at["start.quoted key"] == 30 and at["start.after"] == 31
    assert line_of(lines, "netem.default.jitter.scale_ms") == 13
    assert line_of(lines, "start.positions") == 26
    assert line_of(lines, "start.positions[1]") is None  # inside an array over lines
    assert line_of(lines, "run.duration_s") is None  # missing
    assert line_of(lines, "formation.points") is None
    # a quoted key with a dot is no path: the real key keeps its own line
    dotted = key_lines('"control.passivity" = "x"\n[control]\npassivity = "qp3"\n')
    assert line_of(dotted, "control.passivity") == 3


def _assert_every_line_is_right(text: str) -> None:
    """Every leaf key of a TOML text that key_lines places is on a line that writes it:
    ``key =`` at the line's start, or inside an inline table on it (``{ key =`` or
    ``, key =``); a key it cannot place is fine, a wrong line is not."""
    import re

    from delayfleet.scenario.reader import key_lines, line_of

    lines = key_lines(text)
    rows = text.split("\n")

    def walk(data: dict[str, Any], prefix: str) -> None:
        for k, v in data.items():
            if "." in k or "[" in k:  # a quoted key no dotted path can name
                continue
            path = f"{prefix}{k}"
            if isinstance(v, dict):
                walk(v, f"{path}.")
            elif isinstance(v, list) and v and all(isinstance(e, dict) for e in v):
                for i, e in enumerate(v):
                    walk(e, f"{path}[{i}].")
            else:
                at = line_of(lines, path)
                if at is None:
                    continue
                key = re.escape(k)
                part = r"(?:[A-Za-z0-9_-]+|\"[^\"]*\"|'[^']*')"
                written = rf"(^\s*|[{{,]\s*)(?:{part}\s*\.\s*)*(\"{key}\"|'{key}'|{key})\s*="
                assert re.search(written, rows[at - 1]), (path, at, rows[at - 1])

    walk(tomllib.loads(text), "")


TOML_LINES = Path(__file__).parent / "data" / "toml_lines"


@pytest.mark.parametrize("name", sorted(p.name for p in TOML_LINES.glob("*.toml")))
def test_no_tricky_scenario_file_gets_a_wrong_line(name: str) -> None:
    """A review's adversarial but valid TOML files: line separators (U+2028, NEL) in
    comments and strings, quote marks in comments before a multi-line string, a quoted
    dotted key, CRLF, arrays of inline tables and points over lines, dotted keys, a BOM,
    literal strings: none gets a wrong line (three did)."""
    text = (TOML_LINES / name).read_bytes().decode("utf-8-sig")
    _assert_every_line_is_right(text)


@pytest.mark.parametrize("name", sorted(bundled_scenarios()))
def test_every_key_of_a_bundled_scenario_is_on_the_line_that_names_it(name: str) -> None:
    _assert_every_line_is_right(bundled_scenario(name))


def test_an_issue_says_its_line_unless_an_override_set_its_key(tmp_path: Path) -> None:
    text = hexagon().to_toml().replace("damping = 0.5", "damping = -1.0")
    path = tmp_path / "s.toml"
    path.write_text(text, encoding="utf-8")
    at = 1 + next(n for n, t in enumerate(text.splitlines()) if t.startswith("damping ="))
    with pytest.raises(ScenarioError) as info:
        load_scenario(path)
    assert [(i.path, i.line) for i in info.value.issues] == [("robot.damping", at)]
    with pytest.raises(ScenarioError) as info:
        load_scenario(path, ["robot.damping=-2"])
    assert [(i.path, i.line) for i in info.value.issues] == [("robot.damping", None)]


def test_an_unknown_quoted_key_with_a_dot_gets_no_line(tmp_path: Path) -> None:
    """'"control.passivity" = 1' at the top is an unknown key whose path reads as the real
    control.passivity's: it gets no line, the real key's issue keeps its own."""
    text = hexagon().to_toml().replace('passivity = "qp2"', 'passivity = "qp3"')
    path = tmp_path / "q.toml"
    path.write_text('"control.passivity" = "x"\n' + text, encoding="utf-8")
    at = 2 + next(n for n, t in enumerate(text.splitlines()) if t.startswith("passivity ="))
    with pytest.raises(ScenarioError) as info:
        load_scenario(path)
    got = {(i.message.split(";")[0][:40], i.line) for i in info.value.issues}
    assert ("unknown key 'control.passivity'", None) in got
    assert any(line == at for _, line in got), got
