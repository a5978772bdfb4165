"""Warnings about valid scenarios whose formation no placement of the robots has."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
from typer.testing import CliRunner

from delayfleet.launch.cli import app
from delayfleet.scenario import bundled_scenarios, load_scenario, parse_scenario, read_toml
from delayfleet.scenario.advice import formation_warnings, warnings_of
from delayfleet.scenario.model import JitterSpec

runner = CliRunner()


def _formation(points: list[list[float]], edges: Any) -> Any:
    data = {
        "run": {"name": "f", "duration_s": 1.0},
        "formation": {"points": points, "edges": edges},
        "start": {"positions": points},
    }
    return parse_scenario(data).formation


SQUARE = [[0.0, 0.0], [1.0, 0.0], [0.0, 1.0], [1.0, 1.0]]


@pytest.mark.parametrize("name", bundled_scenarios())
def test_the_bundled_formations_are_reachable(name: str) -> None:
    assert formation_warnings(load_scenario(name).formation) == []


def test_distances_that_break_the_triangle_inequality_are_named() -> None:
    (text,) = formation_warnings(
        _formation([[0, 0], [1, 0], [2, 0]], [[0, 1, 1.0], [1, 2, 1.0], [0, 2, 3.0]])
    )
    assert text.startswith("formation.edges: the distances 0-2 = 3 m, 0-1 = 1 m, 1-2 = 1 m break")
    # a degenerate triangle (collinear) is reachable, and so are distances rounded to 0.1 mm
    assert (
        formation_warnings(_formation([[0, 0], [1, 0], [0, 1]], [[0, 1], [1, 2, 2.0], [0, 2, 1.0]]))
        == []
    )
    assert formation_warnings(_formation([[0, 0], [1, 0], [2, 0]], [[0, 1], [1, 2], [0, 2]])) == []
    assert (
        formation_warnings(
            _formation([[0, 0], [1, 0], [2, 0]], [[0, 1, 1.0], [1, 2, 1.0], [0, 2, 2.0001]])
        )
        == []
    )


def test_four_robots_all_one_metre_apart_need_three_dimensions() -> None:
    edges = [[a, b, 1.0] for a in range(4) for b in range(a + 1, 4)]
    (text,) = formation_warnings(_formation(SQUARE, edges))
    assert "no placement of the robots in the plane has these distances" in text
    # every triangle of it is equilateral: only classical scaling sees it
    assert "triangle" not in text


def test_given_distances_of_a_planar_shape_pass() -> None:
    diagonal = float(np.sqrt(2.0))
    edges = [[0, 1, 1.0], [1, 3, 1.0], [3, 2, 1.0], [2, 0, 1.0], [0, 3, 1.4142], [1, 2, diagonal]]
    assert formation_warnings(_formation(SQUARE, edges)) == []
    # points of another shape with the square's distances given: reachable (a square)
    assert formation_warnings(_formation([[0, 0], [3, 0], [0, 2], [5, 5]], edges)) == []


def test_validate_and_sim_print_the_warning_and_still_run(tmp_path: Any) -> None:
    path = tmp_path / "tet.toml"
    path.write_text(
        "schema = 1\n[run]\nname = 'tet'\nduration_s = 0.2\n[formation]\n"
        "points = [[0, 0], [1, 0], [0, 1], [1, 1]]\n"
        "edges = [[0, 1, 1.0], [0, 2, 1.0], [0, 3, 1.0], [1, 2, 1.0], [1, 3, 1.0], [2, 3, 1.0]]\n"
        "[start]\npositions = [[0, 0], [1, 0], [0, 1], [1, 1]]\n",
        encoding="utf-8",
    )
    result = runner.invoke(app, ["validate", str(path)])
    assert result.exit_code == 0
    assert "warning: formation.edges: no placement of the robots in the plane" in result.stderr
    result = runner.invoke(app, ["sim", str(path), "--out", str(tmp_path / "t.mcap")])
    assert result.exit_code == 0 and "warning: formation.edges" in result.stderr


def test_links_whose_normal_base_delay_was_clamped_to_zero_are_warned_about() -> None:
    from delayfleet.netem.links import build_links, clamped_base_links

    sc = load_scenario("hexagon", ["netem.default.delay_ms={ normal = [10.0, 100.0] }"])
    models = build_links(sc)
    clamped = clamped_base_links(models)
    assert clamped and all(models[k].base_delay_ms == 0.0 for k in clamped)
    assert len(clamped) < len(models)  # the others drew above zero
    result = runner.invoke(
        app, ["validate", "hexagon", "--set", "netem.default.delay_ms={ normal = [10.0, 100.0] }"]
    )
    assert f"warning: netem: {len(clamped)} of {len(models)} links drew a normal base" in (
        result.stderr
    )
    assert clamped_base_links(build_links(load_scenario("hexagon"))) == []


def test_a_zero_scale_is_no_clamped_draw() -> None:
    """netem.scale = 0 removes every delay: the normal draws were not clamped."""
    from delayfleet.netem.links import build_links, clamped_base_links

    sets = ["netem.default.delay_ms={ normal = [50.0, 10.0] }", "netem.scale=0"]
    assert clamped_base_links(build_links(load_scenario("hexagon", sets))) == []


def test_a_sweep_warns_once_of_every_point_whose_event_never_happens(tmp_path: Any) -> None:
    from delayfleet.launch.sweep import plan_sweep

    plan = plan_sweep("partition", ["run.duration_s=10,60"], 2)
    assert plan.warnings == (
        "netem.event[0] starts at 30 s, at or after the run's end (run.duration_s = 10 s): "
        "it never happens",
    )  # the 10 s point only, once for its two seeds
    result = runner.invoke(
        app,
        ["sweep", "partition", "--grid", "run.duration_s=0.5", "--seeds", "1",
         "--out", str(tmp_path / "s")],
    )  # fmt: skip
    assert result.exit_code == 0, result.output
    assert result.stderr.count("warning: netem.event[0] starts at 30 s") == 1


def test_a_links_jitter_table_widens_the_defaults_law_instead_of_turning_it_off() -> None:
    """[[netem.link]] jitter = { scale_ms = 20 } over a normal default: a normal law of
    20 ms on that link (it read as dist = "none": the override removed the jitter it was
    meant to widen). A table that names its dist is a law of its own, as before."""
    sc = load_scenario(
        "hexagon",
        [
            'netem.default.jitter={ dist = "normal", scale_ms = 5.0 }',
            "netem.link=[{ from = 0, to = 1, jitter = { scale_ms = 20.0 } }, "
            '{ from = 1, to = 0, jitter = { dist = "pareto", scale_ms = 4.0, shape = 3.0 } }, '
            '{ from = 2, to = 0, jitter = { dist = "none" } }]',
        ],
    )
    links = sc.netem.links
    assert (links[(0, 1)].jitter.dist, links[(0, 1)].jitter.scale_ms) == ("normal", 20.0)
    assert (links[(1, 0)].jitter.dist, links[(1, 0)].jitter.scale_ms) == ("pareto", 4.0)
    assert links[(2, 0)].jitter == JitterSpec()  # turned off on that link: no warning
    assert links[(2, 1)].jitter.scale_ms == 5.0
    assert parse_scenario(read_toml(sc.to_toml(), "x")) == sc  # as a log holds it
    # api.override re-reads a link's table against a changed default, as load does
    from delayfleet import api

    changed = ['netem.default.jitter.dist="uniform"']
    assert (
        api.override(sc, changed).netem.links
        == load_scenario(
            "hexagon",
            [
                'netem.default.jitter={ dist = "normal", scale_ms = 5.0 }',
                "netem.link=[{ from = 0, to = 1, jitter = { scale_ms = 20.0 } }, "
                '{ from = 1, to = 0, jitter = { dist = "pareto", scale_ms = 4.0, shape = 3.0 } }, '
                '{ from = 2, to = 0, jitter = { dist = "none" } }]',
                *changed,
            ],
        ).netem.links
    )
    assert warnings_of(sc) == []
    own = load_scenario(  # a pareto default's shape is not carried into a uniform link
        "hexagon",
        [
            'netem.default.jitter={ dist = "pareto", scale_ms = 5.0, shape = 1.5 }',
            'netem.link=[{ from = 0, to = 1, jitter = { dist = "uniform", scale_ms = 5.0 } }]',
        ],
    )
    assert own.netem.links[(0, 1)].jitter.shape == 2.0 and warnings_of(own) == []


def test_jitter_settings_that_do_nothing_are_warned_about() -> None:
    sc = load_scenario("hexagon", ["netem.default.jitter.scale_ms=20"])
    assert warnings_of(sc) == [
        'netem.default.jitter: scale_ms = 20 ms with dist = "none" draws no jitter '
        "(give dist: uniform, normal, exponential or pareto)"
    ]
    shaped = load_scenario(
        "hexagon",
        ['netem.link=[{ from = 0, to = 1, jitter = { dist = "uniform", scale_ms = 5.0, '
         "shape = 3.0 } }]"],
    )  # fmt: skip
    assert warnings_of(shaped) == [
        'netem.link 0->1 jitter: shape = 3 is pareto\'s tail index; dist = "uniform" ignores it'
    ]


def test_events_that_outlast_the_run_or_round_to_nothing_are_warned_about() -> None:
    base = ["run.duration_s=60"]
    late = load_scenario(
        "hexagon", [*base, "netem.event=[{ at_s = 55.0, duration_s = 10.0, partition = true }]"]
    )
    assert warnings_of(late) == [
        "netem.event[0] ends at 65 s, after the run's end (run.duration_s = 60 s): still on "
        "when the run ends, no recovery to measure"
    ]
    at_end = load_scenario(  # 0.1 + 0.2 ends at the run's 0.3 s on the ns grid: no warning
        "hexagon",
        ["run.duration_s=0.3", "netem.event=[{ at_s = 0.1, duration_s = 0.2, loss = 1.0 }]"],
    )
    assert warnings_of(at_end) == []
    tiny = load_scenario(
        "hexagon", [*base, "netem.event=[{ at_s = 1.5, duration_s = 1e-10, loss = 1.0 }]"]
    )
    assert warnings_of(tiny) == [
        "netem.event[0] lasts 1e-10 s, less than the relay's 1 ns: it hits no message"
    ]


def test_a_unicycles_key_on_a_double_integrator_is_warned_about() -> None:
    quiet = load_scenario("hexagon")
    assert not [w for w in warnings_of(quiet) if w.startswith("robot.")]
    capped = load_scenario("hexagon", ["robot.max_speed_m_s=0.1", "robot.max_turn_rate_rad_s=2"])
    said = [w for w in warnings_of(capped) if w.startswith("robot.")]
    assert said == [
        'robot.max_speed_m_s = 0.1 does nothing with robot.model = "double_integrator" (it '
        'is for robot.model = "unicycle" only)',
        'robot.max_turn_rate_rad_s = 2 does nothing with robot.model = "double_integrator" '
        '(it is for robot.model = "unicycle" only)',
    ]
    unicycles = load_scenario("robotarium", ["robot.max_speed_m_s=0.1"])
    assert not [w for w in warnings_of(unicycles) if w.startswith("robot.")]
    res = runner.invoke(app, ["validate", "hexagon", "--set", "robot.projection_distance_m=0.1"])
    assert res.exit_code == 0 and "warning: robot.projection_distance_m = 0.1 does nothing" in (
        res.output
    )


def test_settings_that_defeat_the_run_are_warned_about() -> None:
    """A period past the command timeout, dtcbf without a budget for robots at rest, a
    target shape in contact: each is warned about, on its boundary exactly, and none of
    the bundled scenarios is."""
    for name in bundled_scenarios():
        assert warnings_of(load_scenario(name)) == [], name

    def said(*sets: str) -> list[str]:
        return warnings_of(load_scenario("hexagon", list(sets)))

    # 4 Hz: 250 ms, the default timeout exactly (in time); 3.9 Hz: 256 ms, past it
    assert said("control.rate_hz=4") == []
    (slow,) = said("control.rate_hz=3.9")
    assert slow.startswith("control.rate_hz = 3.9 gives a period of 256 ms, longer than ")
    assert said("control.rate_hz=3.9", "world.command_timeout_s=0.3") == []
    (still,) = said("control.h0=0", "control.passivity=dtcbf")
    assert "none of them will ever move" in still
    assert said("control.h0=0", "control.passivity=qp2") == []
    moving = [f"start.velocities=[{', '.join(['[0.1, 0.0]'] * 6)}]"]
    assert said("control.h0=0", "control.passivity=dtcbf", *moving) == []
    # the hexagon's nearest target points are 0.3 m apart (0.29999 as written): contact
    # from r = 0.15 m
    assert said("robot.radius_m=0.149") == []
    (contact,) = said("robot.radius_m=0.151")
    assert "puts robots 0 and 1 in contact (0.3 m apart, under 2 r = 0.302 m)" in contact


def test_two_robots_starting_at_one_point_are_warned_about_not_refused() -> None:
    """They part when their links' delays, start velocities or headings differ (a review
    ran such hexagons to the shape), so it is a warning, not an error."""
    sc = load_scenario(
        "hexagon",
        ["start={ positions = [[0, 0], [0, 0], [1, 0], [1, 1], [0, 1], [0.5, 0.5]] }"],
    )
    assert [w for w in warnings_of(sc) if w.startswith("start:")] == [
        "start: robots 0 and 1 start at the same point (in contact; the formation law's pull "
        "between them is zero there, so only unequal delays, start velocities or headings "
        "part them)"
    ]
