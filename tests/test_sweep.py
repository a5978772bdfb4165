"""``delayfleet sweep``: the grid, local and Dask workers, resumption, the table, the report."""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import math
import subprocess
import sys
import time
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import pytest
import tomli_w
from typer.testing import CliRunner

from delayfleet.analysis.report import analyze_log
from delayfleet.analysis.sweep import (
    PointSummary,
    delay_margins,
    format_sweep_report,
    report_dict,
    summarize,
    wilson_interval,
)
from delayfleet.errors import ScenarioError
from delayfleet.launch.cli import app
from delayfleet.launch.sweep import (
    CSV_FILE,
    METRICS_VERSION,
    PARQUET_FILE,
    RUNS_FILE,
    RunTask,
    SweepError,
    SweepPlan,
    code_digest,
    parse_grid,
    plan_sweep,
    read_results,
    read_rows,
    run_dask,
    run_local,
    run_one,
    run_sweep,
    split_values,
    write_table,
)
from delayfleet.scenario import bundled_scenarios, load_scenario
from tests.conftest import triangle_data

runner = CliRunner()

PROXIMITY = (
    "min_distance_m",
    "min_distance_t_s",
    "min_distance_pair",
    "radius_m",
    "collisions",
    "collision_pairs",
    "first_collision_s",
)
"""The proximity fields of a row: those of the analysis JSON's ``proximity``."""


def in_process(tasks: Sequence[RunTask]) -> Iterator[dict[str, Any]]:
    """An executor that runs every task here, one after the other (no worker to start)."""
    return (run_one(t) for t in tasks)


@pytest.fixture
def tri(tmp_path: Path) -> str:
    """A three-robot scenario file, 1 s runs, delays U[0, 60] ms drawn per seed."""
    data = triangle_data()
    data["netem"] = {"default": {"delay_ms": {"uniform": [0.0, 60.0]}}}
    path = tmp_path / "tri.toml"
    path.write_text(tomli_w.dumps(data), encoding="utf-8")
    return str(path)


# ----------------------------------------------------------------------------- the grid


@pytest.mark.parametrize(
    ("text", "values"),
    [
        ("0.5,1,2", ["0.5", "1", "2"]),
        ("none, qp2", ["none", "qp2"]),
        ("[0, 1],[2, 3]", ["[0, 1]", "[2, 3]"]),
        ("{ uniform = [0, 10] },5", ["{ uniform = [0, 10] }", "5"]),
        ('"a,b",c', ['"a,b"', "c"]),
    ],
)
def test_grid_values_split_at_top_level_commas_only(text: str, values: list[str]) -> None:
    assert split_values(text) == values


@pytest.mark.parametrize(
    ("spec", "message"),
    [
        (["netem.scale"], "KEY=V1,V2"),
        (["control passivity=qp2"], "dotted.KEY"),
        (["netem.scale=1,,2"], "no empty value"),
        (["run.seed=1,2"], "--seeds"),
        (["netem.scale=1,1"], "repeats"),
        (["netem.scale=1", "netem.scale=2"], "twice"),
    ],
)
def test_bad_grids_are_refused(spec: list[str], message: str) -> None:
    with pytest.raises(SweepError, match=message):
        parse_grid(spec)


def test_every_point_and_seed_is_validated_before_anything_runs(tri: str) -> None:
    plan = plan_sweep(tri, ["control.passivity=none,dtcbf", "netem.scale=0,2"], 3)
    assert len(plan.tasks) == 12
    assert len({t.run_id for t in plan.tasks}) == 12
    assert [t.seed for t in plan.tasks[:3]] == [0, 1, 2]
    assert plan.tasks[3].grid == {"control.passivity": "none", "netem.scale": "2"}
    with pytest.raises(ScenarioError, match=r"control\.rate_hz"):
        plan_sweep(tri, ["control.rate_hz=50,abc"], 1)
    with pytest.raises(SweepError, match="no effect"):
        plan_sweep(tri, ["netem.scale=1,1.0"], 1)


def test_a_bad_grid_value_is_named_by_the_grid_option_that_gave_it(
    tri: str, tmp_path: Path
) -> None:
    with pytest.raises(ScenarioError) as bad:
        plan_sweep(tri, ["netem.scale=0.5", "control.pasivity=qp2,dtcbf"], 1)
    assert str(bad.value).startswith("invalid scenario --grid control.pasivity=qp2,dtcbf:\n")
    assert [i.message for i in bad.value.issues] == [
        "unknown key 'pasivity'; did you mean 'passivity'? [--grid control.pasivity=qp2,dtcbf]"
    ]
    with pytest.raises(ScenarioError) as bad:
        plan_sweep(tri, ["netem.scale=1,abc"], 1)
    assert [i.message for i in bad.value.issues] == [
        "must be a number, got a string [--grid netem.scale=1,abc]"
    ]
    # every axis' problems at once (one at a time took a trial three runs to see three),
    # the error naming both options (a review: it named the last point's alone), before
    # a value without effect (1 and 1.0) is refused
    with pytest.raises(ScenarioError) as bad:
        plan_sweep(tri, ["control.passivity=dtcbff,qp2", "netem.scale=-1,0.5"], 2)
    assert str(bad.value).startswith(
        "invalid scenario --grid control.passivity=dtcbff,qp2 and --grid netem.scale=-1,0.5:\n"
    )
    with pytest.raises(ScenarioError, match="got -1"):
        plan_sweep(tri, ["netem.scale=1,1.0,-1"], 1)
    with pytest.raises(ScenarioError) as bad:
        plan_sweep(tri, ["control.passivity=qp2,dtcbff", "netem.scale=0.5,-1"], 2)
    assert sorted(i.message for i in bad.value.issues) == [
        "must be >= 0, got -1 (allowed: in [0, 100]) [--grid netem.scale=0.5,-1]",
        'must be one of none, qp1, qp2, dtcbf, speed_clip; got "dtcbff" '
        "[--grid control.passivity=qp2,dtcbff]",
    ]
    with pytest.raises(ScenarioError, match=r"^invalid scenario --grid control\.passivity\.x=1:"):
        plan_sweep(tri, ["control.passivity.x=1"], 1)  # not a table
    # a bad --set is still --set's
    with pytest.raises(ScenarioError, match=r"(?s)^invalid scenario --set:.*\[--set control"):
        plan_sweep(tri, ["netem.scale=1"], 1, ["control.rate_hz=abc"])
    res = runner.invoke(
        app, ["sweep", tri, "--grid", "control.pasivity=qp2,dtcbf", "--out", str(tmp_path / "s")]
    )
    assert res.exit_code == 2
    assert "[--grid control.pasivity=qp2,dtcbf]" in res.output and "--set" not in res.output
    assert not (tmp_path / "s").exists()


def test_the_seeds_start_at_the_scenarios_own_run_seed(tri: str, tmp_path: Path) -> None:
    assert {load_scenario(name).run.seed for name in bundled_scenarios()} == {0}
    assert [t.seed for t in plan_sweep(tri, [], 2).tasks] == [0, 1]
    later = plan_sweep(tri, ["netem.scale=1"], 2, ["run.seed=3"])
    assert [t.seed for t in later.tasks] == [3, 4]
    # the same runs as seeds 3 and 4 of a five-seed sweep: a run is its resolved scenario
    five = plan_sweep(tri, ["netem.scale=1"], 5)
    assert [t.run_id for t in later.tasks] == [t.run_id for t in five.tasks[3:]]
    out = tmp_path / "s"
    stream = io.StringIO()
    assert run_sweep(later, out, stream=stream, executor=in_process)["ran"] == 2
    again = run_sweep(later, out, stream=stream, executor=in_process)
    assert again == {"total": 2, "skipped": 2, "ran": 0, "failed": 0}
    rows = read_results(out)[1]
    assert [r["seed"] for r in rows] == [3, 4]
    assert [json.loads(r["scenario"])["run"]["seed"] for r in rows] == [3, 4]
    with pytest.raises(ScenarioError, match=r"\[--seeds 2 \(run\.seed 9223372036854775808\)\]"):
        plan_sweep(tri, [], 2, [f"run.seed={2**63 - 1}"])  # the last seed is out of range


def test_a_sweep_that_fails_before_any_run_leaves_nothing_behind(
    tri: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    plan = plan_sweep(tri, [], 1)
    out = tmp_path / "s"

    def unreachable(tasks: Sequence[RunTask]) -> Iterator[dict[str, Any]]:
        raise SweepError("cannot reach the Dask scheduler")
        yield {}  # a generator, like run_dask: it fails at the first row asked for

    with pytest.raises(SweepError, match="cannot reach"):
        run_sweep(plan, out, stream=io.StringIO(), executor=unreachable)
    assert not out.exists()
    monkeypatch.setitem(sys.modules, "dask.distributed", None)  # dask not installed
    res = runner.invoke(app, ["sweep", tri, "--scheduler", "tcp://127.0.0.1:1", "--out", str(out)])
    assert res.exit_code == 2, res.output
    assert "sweep: 1 run (1 point x 1 seed) on Dask scheduler tcp://127.0.0.1:1" in res.output
    assert res.output.count("error:") == 1
    assert (
        "error: --scheduler needs dask.distributed: pip install 'delayfleet[sweep]'" in res.output
    )
    assert not out.exists()
    # a folder that holds part of the sweep keeps what it had, and it resumes
    two = plan_sweep(tri, [], 2)
    assert run_sweep(two, out, stream=io.StringIO(), executor=in_process, limit=1)["ran"] == 1
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    assert set(before) >= {"sweep.json", RUNS_FILE, CSV_FILE}
    with pytest.raises(SweepError, match="cannot reach"):
        run_sweep(two, out, stream=io.StringIO(), executor=unreachable)
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    assert run_sweep(two, out, stream=io.StringIO(), executor=in_process)["skipped"] == 1


def test_sweep_help_names_the_extra_to_install() -> None:
    res = runner.invoke(app, ["sweep", "--help"], env={"COLUMNS": "300"})
    assert res.exit_code == 0, res.output
    assert "(pip install 'delayfleet[sweep]')" in res.stdout
    assert "run.seed = S..S+N-1" in res.stdout


# ----------------------------------------------------------------------------- Wilson


@pytest.mark.parametrize(
    ("k", "n", "lo", "hi"),
    [  # textbook values of the 95 % Wilson score interval
        (0, 10, 0.0, 0.2775),
        (1, 10, 0.0179, 0.4042),
        (5, 10, 0.2366, 0.7634),
        (10, 10, 0.7225, 1.0),
        (81, 263, 0.2553, 0.3662),
    ],
)
def test_wilson_interval_matches_known_values(k: int, n: int, lo: float, hi: float) -> None:
    got = wilson_interval(k, n)
    assert got == pytest.approx((lo, hi), abs=5e-5)


def test_wilson_interval_holds_its_estimate_and_is_exact_at_the_ends() -> None:
    """The formula's roundings gave 5.6e-17 for 0/3 and 1 - 1.1e-16 for 10/10: negative
    error bars that crashed the delay-margin figure."""
    for n in range(1, 121):
        for k in range(n + 1):
            lo, hi = wilson_interval(k, n)
            assert 0.0 <= lo <= k / n <= hi <= 1.0, (k, n)
        assert wilson_interval(0, n)[0] == 0.0 and wilson_interval(n, n)[1] == 1.0


def test_the_delay_margin_figure_of_all_or_none_converging(tmp_path: Path) -> None:
    from delayfleet.analysis.sweep import write_sweep_plots

    axes = ["control.passivity", "netem.scale"]
    rows = [_row("dtcbf", "0.5", True) for _ in range(10)]
    rows += [_row("qp2", "2", False) for _ in range(3)] + [_row("qp2", "0.5", True)]
    rows += [_row("dtcbf", "2", True)]
    paths = write_sweep_plots(axes, summarize(axes, rows), tmp_path)
    assert {p.name for p in paths} == {"delay_margin.png", "heatmap.png"}


def test_wilson_interval_without_runs_and_with_bad_counts() -> None:
    assert wilson_interval(0, 0) == (0.0, 1.0)
    with pytest.raises(ValueError):
        wilson_interval(3, 2)


# ----------------------------------------------------------------------------- the report


def _row(passivity: str, scale: str, converged: bool, **extra: Any) -> dict[str, Any]:
    return {
        "grid.control.passivity": passivity,
        "grid.netem.scale": scale,
        "status": extra.pop("status", "ok"),
        "converged": converged,
        "diverged": extra.pop("diverged", False),
        "bound_held": extra.pop("bound_held", True),
        "time_to_converge_s": extra.pop("ttc", 10.0 if converged else None),
        "energy_excess_max": extra.pop("excess", -1e-7),
        "min_distance_m": extra.pop("dist", None),
        "collisions": extra.pop("collisions", None),
    }


def test_summary_counts_intervals_medians_and_failures() -> None:
    axes = ["control.passivity", "netem.scale"]
    rows = [
        _row("qp2", "1", True, ttc=10.0, excess=0.3, bound_held=False),
        _row("qp2", "1", True, ttc=20.0, excess=0.1, bound_held=False),
        _row("qp2", "1", False, diverged=True, excess=5.0, bound_held=False),
        _row("qp2", "1", True, ttc=12.0, excess=-1.0),
        _row("qp2", "1", False, status="failed"),
    ]
    (p,) = summarize(axes, rows)
    assert (p.runs, p.failed, p.converged, p.diverged, p.kept_bound) == (4, 1, 3, 1, 1)
    assert p.p_converge == 0.75 and p.p_converge_ci == wilson_interval(3, 4)
    assert p.p_diverge_ci == wilson_interval(1, 4)
    assert p.median_time_to_converge_s == 12.0
    assert p.energy_excess_median == pytest.approx(0.2) and p.energy_excess_max == 5.0
    assert p.share_kept_bound == 0.25


def test_the_report_says_what_convergence_was_judged_on_and_when_runs_were_too_short() -> None:
    """A run that stayed within 5 % of d over its tail without converging (1 cm over the tail) is
    in the median time to converge, is counted, and the report says the verdict depends on
    the run's length (a new user's margins moved from 0.5 to 1 between 30 s and 40 s runs
    without a word); so is a run that neither diverged nor came near the shape."""
    axes = ["control.passivity", "netem.scale"]
    rows = [
        {**_row("qp2", "1", True, ttc=20.0), "end_s": 40.0},
        {**_row("qp2", "1", False, ttc=30.0), "end_s": 40.0},  # settling, not converged
        {**_row("qp2", "1", False, ttc=None), "end_s": 40.0},
        {**_row("qp2", "1", False, diverged=True, ttc=None), "end_s": 3.2},
    ]
    (p,) = summarize(axes, rows)
    assert p.median_time_to_converge_s == 25.0 and p.settled_not_converged == 1
    assert p.run_lengths_s == (40.0,)  # the diverged run's end is no run length
    text = format_sweep_report(axes, [p])
    assert "converged: every |e_ij| <= 1 cm over the last 20% of each run; runs of 40 s" in text
    assert "note: 1 run(s) stayed within 5 % of every d_ij over the last 20% without conv" in text
    # the third: bounded, never near the shape (a 20 s hexagon run with every filter: each
    # margin read "none", as for the nominal law, which diverged, without a word)
    assert "note: 1 run(s) neither diverged nor stayed within 5 % of every d_ij" in text
    (q,) = summarize(axes, rows[:1])
    assert "note:" not in format_sweep_report(axes, [q])


def test_summary_of_proximity_median_distance_and_collision_probability() -> None:
    axes = ["control.passivity", "netem.scale"]
    rows = [
        _row("qp2", "1", True, dist=0.5, collisions=0),
        _row("qp2", "1", True, dist=0.2, collisions=2),
        _row("qp2", "1", True, dist=0.9, collisions=0),
        _row("qp2", "1", False, status="failed", dist=0.01, collisions=1),
        _row("qp2", "2", True, dist=0.4),  # no robot.radius_m: collisions not counted
        {k: v for k, v in _row("qp2", "3", True).items() if k not in PROXIMITY},  # older table
    ]
    one, two, three = summarize(axes, rows)
    assert one.median_min_distance_m == 0.5  # the failed run is not in it
    assert (one.collision_runs, one.collided) == (3, 1)
    assert one.p_collision == pytest.approx(1 / 3)
    assert one.p_collision_ci == wilson_interval(1, 3)
    assert two.median_min_distance_m == 0.4 and two.collided is None and two.p_collision is None
    assert three.median_min_distance_m is None and three.collision_runs == 0
    text = format_sweep_report(axes, [one, two, three])
    assert "median min distance [m] | P(collision) [95 % CI] |" in text
    assert "| 0.5 | 0.33 [0.06, 0.79] |" in text and "| 0.4 | - |" in text
    assert "P(collision)" not in format_sweep_report(axes, [two, three])


def test_a_planned_point_is_one_value_however_it_is_spelled() -> None:
    """The plan says 1.0 where the table says 1 (a resumed sweep that spelled it so): one
    point, not a phantom "not run" beside the real one; a point of the plan with no row is
    summarized, in the plan's order."""
    axes = ["control.passivity", "netem.scale"]
    rows = [_row("qp2", "0.5", True), _row("qp2", "1", True)]
    planned = [("qp2", "0.5"), ("qp2", "1.0"), ("qp2", "2")]
    points = summarize(axes, rows, planned)
    assert [(p.values["netem.scale"], p.runs) for p in points] == [("0.5", 1), ("1", 1), ("2", 0)]
    assert summarize(axes, rows, [('"qp2"', "5e-1"), ("qp2", "1")]) == summarize(axes, rows)
    # values compared exactly: integers beyond 2**53 stay apart (through floats they were
    # one point), a string never matches a number
    from delayfleet.analysis.sweep import canonical_value

    assert canonical_value("9007199254740992") != canonical_value("9007199254740993")
    assert canonical_value("1") == canonical_value("1.0") == canonical_value("1e0")
    assert canonical_value('"1"') != canonical_value("1")
    assert canonical_value("qp2") == canonical_value('"qp2"')
    # rows that spell one value two ways (a sweep extended with 1.0 where it said 1, read
    # from runs.jsonl, which keeps each run's own text): one point, as first spelled
    (one,) = summarize(axes, [_row("qp2", "1", True), _row("qp2", "1.0", False)])
    assert (one.values["netem.scale"], one.runs, one.converged) == ("1", 2, 1)
    # a point not run yet is spelled as the table spells its values: it joins their series
    # (the plan's "qp2" against the table's '"qp2"' made a series of its own)
    quoted = [_row('"qp2"', "0.5", True)]
    got = summarize(axes, quoted, [("qp2", "0.5"), ("qp2", "1")])
    assert [tuple(p.values.values()) for p in got] == [('"qp2"', "0.5"), ('"qp2"', "1")]


def _points(curves: dict[str, list[float]], scales: list[str]) -> list[PointSummary]:
    rows = []
    for f, ps in curves.items():
        for s, p in zip(scales, ps, strict=True):
            k = round(10 * p)
            rows += [_row(f, s, True)] * k + [_row(f, s, False)] * (10 - k)
    return summarize(["control.passivity", "netem.scale"], rows)


def test_delay_margin_is_the_largest_scale_up_to_which_convergence_stays_high() -> None:
    scales = ["0.5", "1", "1.5", "2"]
    points = _points(
        {"a": [1.0, 0.9, 0.6, 0.9], "b": [0.8, 1.0, 1.0, 1.0], "c": [1.0, 1.0, 1.0, 1.0]},
        scales,
    )
    margins = {m.series: m for m in delay_margins(["control.passivity", "netem.scale"], points)}
    assert margins["a"].margin == 1.0 and margins["a"].first_below == (1.5, 0.6)
    assert margins["b"].margin is None  # below the level at the smallest scale already
    assert margins["c"].margin == 2.0 and not margins["c"].reached
    text = format_sweep_report(["control.passivity", "netem.scale"], points)
    assert "a: 1 (P(converge) = 0.60 at 1.5)" in text  # not 2, where it is 0.9 again
    assert "up to which P(converge) stays >= 0.9" in text
    assert "b: none (P(converge) = 0.80 at 0.5, the smallest scale)" in text
    assert "c: >= 2 (never below 0.9 in the grid)" in text
    # every run failed at the smallest scale: the figure is of the next one, said so
    rows = [_row("d", "0.5", False, status="failed")] * 3 + [_row("d", "1", False)] * 3
    text = format_sweep_report(
        ["control.passivity", "netem.scale"], summarize(["control.passivity", "netem.scale"], rows)
    )
    assert (
        "d: none (P(converge) = 0.00 at 1, the smallest scale with a completed run); "
        "every run failed at 0.5"
    ) in text
    assert delay_margins(["control.passivity"], points[:1]) == []


def test_a_scale_where_every_run_failed_neither_ends_nor_extends_the_margin() -> None:
    """A failed run is no evidence of non-convergence: a scale where all failed is skipped
    (and named), and the report stays JSON (no NaN)."""
    axes = ["control.passivity", "netem.scale"]
    rows = [_row("a", "0.5", True)] * 3 + [_row("a", "1", False, status="failed")] * 3
    rows += [_row("a", "2", True)] * 3 + [_row("b", "1", False, status="failed")] * 2
    points = summarize(axes, rows)
    margins = {m.series: m for m in delay_margins(axes, points)}
    assert (margins["a"].margin, margins["a"].reached, margins["a"].no_data) == (2.0, False, (1.0,))
    assert (margins["b"].margin, margins["b"].first_below, margins["b"].no_data) == (
        None,
        None,
        (1.0,),
    )
    text = format_sweep_report(axes, points)
    assert "a: >= 2 (never below 0.9 in the grid); every run failed at 1" in text
    assert "b: unknown (no completed run at any scale); every run failed at 1" in text
    json.dumps(report_dict(axes, points), allow_nan=False)  # as sweep-report --json does


# ----------------------------------------------------------------------------- end to end


def test_a_run_whose_log_fills_its_disk_leaves_no_log(
    tri: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A run whose log's own writes fail (a full disk, the real simulator and recorder on
    a file that takes 20 kB) is a failed row, and its cut-short log is removed, neither
    left as <log>.part nor renamed into place as if it were whole (a review found both)."""
    import delayfleet.world.recorder as recorder
    from tests.conftest import FullFile

    plan = plan_sweep(
        tri, ["control.passivity=qp2"], 1, ["run.duration_s=20"], logs_dir=tmp_path / "logs"
    )
    # the recorder's open() of its file: a 20 kB disk
    monkeypatch.setattr(
        recorder, "open", lambda path, mode: FullFile(str(path), mode, 20_000), raising=False
    )
    row = run_one(plan.tasks[0])
    assert row["status"] == "failed" and "No space left" in row["error"], row
    assert list((tmp_path / "logs").iterdir()) == []


def test_a_run_without_a_recorder_gives_the_analysis_of_its_full_log(
    tri: str, tmp_path: Path
) -> None:
    # a radius the robots come closer than twice: contacts, counted by both
    plan = plan_sweep(
        tri, ["control.passivity=qp2"], 1, ["robot.radius_m=0.8"], logs_dir=tmp_path / "logs"
    )
    row = run_one(plan.tasks[0])
    bare = run_one(dataclasses.replace(plan.tasks[0], log_path=None))
    assert row["status"] == "ok", row["error"]
    report = analyze_log(row["log"])
    for key in (
        "converged",
        "diverged",
        "time_to_converge_s",
        "final_rms_error_m",
        "tail_max_abs_error_m",
    ):
        assert row[key] == report["formation"][key] == bare[key], key
    for key in ("energy_excess_max", "bound_held", "robots_violating", "first_violation_s"):
        assert row[key] == report["passivity"][key] == bare[key], key
    for key in PROXIMITY:
        assert row[key] == report["proximity"][key] == bare[key], key
    assert row["collisions"] > 0 and row["min_distance_m"] < 1.6 and row["radius_m"] == 0.8
    # the table keeps them: the pairs as lists, the counts as ints
    run_sweep(plan, tmp_path / "s", stream=io.StringIO(), executor=lambda ts: iter([row]))
    (back,) = read_results(tmp_path / "s")[1]
    assert {k: back[k] for k in PROXIMITY} == {k: row[k] for k in PROXIMITY}
    pq = pytest.importorskip("pyarrow.parquet")
    (table,) = pq.read_table(tmp_path / "s" / PARQUET_FILE).to_pylist()
    assert {k: table[k] for k in PROXIMITY} == {k: row[k] for k in PROXIMITY}
    links = [r for r in report["links"] if r["delivered"]]
    weighted = sum(r["measured_mean_ms"] * r["delivered"] for r in links)
    mean = weighted / sum(r["delivered"] for r in links)
    assert row["mean_link_delay_ms"] == pytest.approx(mean, rel=1e-9)
    assert bare["log"] == "" and json.loads(bare["scenario"])["run"]["seed"] == 0


def test_a_row_of_an_older_release_is_run_again_on_resume(tri: str, tmp_path: Path) -> None:
    """A row whose metrics are of another version (no "metrics": before the proximity
    fields) is not done: resuming runs it again rather than mix two definitions."""
    plan = plan_sweep(tri, ["control.passivity=none,dtcbf"], 1)
    out = tmp_path / "s"

    def fake(ts: Sequence[RunTask]) -> Iterator[dict[str, Any]]:
        got.append([t.run_id for t in ts])
        for t in ts:
            yield {"run_id": t.run_id, "point": t.point, "seed": t.seed, "status": "ok",
                   "error": "", "metrics": METRICS_VERSION, "code": code_digest()}  # fmt: skip

    got: list[list[str]] = []
    run_sweep(plan, out, stream=io.StringIO(), executor=fake)
    lines = (out / RUNS_FILE).read_text().splitlines()
    old = json.loads(lines[0])
    del old["metrics"]
    (out / RUNS_FILE).write_text("\n".join([json.dumps(old), *lines[1:]]) + "\n")
    stream = io.StringIO()
    counts = run_sweep(plan, out, stream=stream, executor=fake)
    assert got[1] == [old["run_id"]] and counts["skipped"] == 1
    assert "1 run(s) done by an older release" in stream.getvalue()
    assert all(r["metrics"] == METRICS_VERSION for r in read_rows(out).values())


def test_a_row_made_by_other_code_is_run_again_and_said(tri: str, tmp_path: Path) -> None:
    """A filter edited since a run (its code digest differs) makes the run not done: a
    resumed sweep kept the old filter's numbers (a trial's P(diverge) 0 where the edited
    filter gives 1). sweep-report says so too; a worker with other code is warned of."""
    plan = plan_sweep(tri, ["control.passivity=none,dtcbf"], 1)
    out = tmp_path / "s"
    got: list[list[str]] = []

    def fake(code: str) -> Any:
        def run(ts: Sequence[RunTask]) -> Iterator[dict[str, Any]]:
            got.append([t.run_id for t in ts])
            for t in ts:
                yield {"run_id": t.run_id, "point": t.point, "seed": t.seed, "status": "ok",
                       "error": "", "metrics": METRICS_VERSION, "code": code,
                       "grid.control.passivity": t.grid["control.passivity"]}  # fmt: skip

        return run

    stream = io.StringIO()
    run_sweep(plan, out, stream=stream, executor=fake("0123456789abcdef"))  # other code
    assert "2 run(s) were made by workers running other code" in stream.getvalue()
    res = runner.invoke(app, ["sweep-report", str(out), "--no-plots"])
    assert "2 run(s) were made by other code than this install's" in res.output
    stream = io.StringIO()
    counts = run_sweep(plan, out, stream=stream, executor=fake(code_digest()))
    assert counts["skipped"] == 0 and len(got[1]) == 2
    assert "2 run(s) done by other code (a filter, the law or the simulator" in stream.getvalue()
    assert run_sweep(plan, out, stream=io.StringIO(), executor=fake(code_digest()))["skipped"] == 2
    res = runner.invoke(app, ["sweep-report", str(out), "--no-plots"])
    assert "other code" not in res.output


FILES_EDITED = {"delayfleet.agent/filters.py", "delayfleet.world/core.py", "delayfleet.launch.sim"}


def test_the_code_digest_follows_the_source_a_run_comes_from(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A change of code in the filters gives another source digest (what a sweep judges
    its rows by); a comment or a docstring does not, nor an editor's lock file beside them
    (.#filters.py, a dangling link that crashed the digest); a process's own code digest
    (its rows') stays that of the code it imported, whatever is edited after; the digest
    covers the cores and the simulator, not the command line or the fleet's shells."""
    import delayfleet.launch.sweep as sweep

    here = code_digest()
    assert sweep.source_digest() == here  # the files are those this process imported
    files = sweep._result_files()
    labels = {label for label, _ in files}
    assert {
        "delayfleet.agent/filters.py",
        "delayfleet.world/core.py",
        "delayfleet.launch.sim",
    } <= labels
    assert not any("cli" in label or label.endswith("/process.py") for label in labels)
    # the edits on copies of three of the files (each digest hashes all it covers: 0.3 s)
    some = [(label, path) for label, path in files if label in FILES_EDITED]
    assert len(some) == len(FILES_EDITED)
    monkeypatch.setattr(sweep, "_result_files", lambda: some)
    base = sweep.source_digest()
    folder = tmp_path / "src"
    folder.mkdir()
    copies = []
    for label, path in some:
        copy = folder / label.replace("/", "_")
        copy.write_bytes(path.read_bytes())
        copies.append((label, copy))
    monkeypatch.setattr(sweep, "_result_files", lambda: copies)
    assert sweep.source_digest() == base  # the same source, elsewhere
    filters = next(c for label, c in copies if label == "delayfleet.agent/filters.py")
    text = filters.read_text()
    filters.write_text(text.replace('"""', '"""Edited. ', 1) + "\n# a comment\n")
    assert sweep.source_digest() == base  # a docstring and a comment: the same code
    filters.write_text(text + "\nEDITED = 1\n")
    assert sweep.source_digest() != base
    assert sweep.code_digest() == here  # this process still runs the code it imported
    filters.write_text(text)
    assert sweep.source_digest() == base
    monkeypatch.undo()
    pkg = tmp_path / "lib" / "mypkg"  # a package with an editor's lock file in it
    pkg.mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "a.py").write_text("X = 1\n")
    (pkg / ".#a.py").symlink_to(tmp_path / "gone")  # dangling, as Emacs makes them
    monkeypatch.syspath_prepend(str(tmp_path / "lib"))
    monkeypatch.setattr(sweep, "_RESULT_MODULES", ("mypkg",))
    monkeypatch.setattr(sweep, "_RESULT_FILES", ())
    assert [label for label, _ in sweep._result_files()] == ["mypkg/__init__.py", "mypkg/a.py"]
    assert len(sweep.source_digest()) == 16


def test_a_local_worker_takes_its_sweeps_digest_for_files_with_the_same_stamps(
    tri: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A spawned worker does not hash the files again (0.3 to 0.5 s of CPU each): it takes
    the digest its sweep passed with the files' stamps (here a made-up one, which only the
    passing can put in its rows); a file whose stamp differs is hashed again."""
    import delayfleet.launch.sweep as sweep

    stamp, digest = sweep.known_digest()
    assert digest == sweep.source_digest()
    made_up = "feedfacefeedface"
    monkeypatch.setattr(sweep, "known_digest", lambda: (stamp, made_up))
    plan = plan_sweep(tri, ["netem.scale=1"], 1)
    (row,) = run_local(plan.tasks, 1)
    assert (row["status"], row["code"]) == ("ok", made_up)
    assert stamp[0][0] == "versions" and "numpy " in stamp[0][1]
    label, path = stamp[1][:2]
    changed = (stamp[0], (label, path, -1, 0), *stamp[2:])  # another size and time for a file
    # passed with stamps that are not its files' (a file edited since): the worker hashes
    monkeypatch.setattr(sweep, "known_digest", lambda: (changed, made_up))
    (row,) = run_local(plan.tasks, 1)
    assert (row["status"], row["code"]) == ("ok", digest)
    monkeypatch.setattr(sweep, "_DIGESTS", {stamp: made_up})
    assert sweep.source_digest() == made_up  # this process's cache, by the same stamps
    monkeypatch.setattr(sweep, "_stamp", lambda: changed)
    assert sweep.source_digest() == digest  # hashed again: the real one


def test_a_process_code_digest_is_taken_with_every_module_it_covers_imported() -> None:
    """A worker's digest is of the code it runs: every covered module is imported before it
    is taken (the analysis' report was imported lazily, at a run's end: an edit during a
    worker's first run was tagged with the old digest). In a fresh interpreter."""
    probe = (
        "import sys\n"
        "from delayfleet.launch.sweep import code_digest, source_digest\n"
        "assert 'delayfleet.analysis.report' not in sys.modules\n"
        "d = code_digest()\n"
        "print(d == source_digest(), 'delayfleet.analysis.report' in sys.modules,\n"
        "      'delayfleet.agent.filters' in sys.modules)\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", probe], capture_output=True, text=True, timeout=120, check=True
    )
    assert out.stdout.split() == ["True", "True", "True"], out.stderr


def test_more_seeds_or_grid_values_extend_a_sweep_in_its_folder(tri: str, tmp_path: Path) -> None:
    """--seeds 2 then --seeds 3 (and a third grid value) in the same folder: only the new
    runs run, the plan grows; the smaller plan is then refused with the reason."""
    out = tmp_path / "s"
    ran: list[str] = []

    def fake(ts: Sequence[RunTask]) -> Iterator[dict[str, Any]]:
        for t in ts:
            ran.append(t.run_id)
            yield {"run_id": t.run_id, "point": t.point, "seed": t.seed, "status": "ok",
                   "error": "", "metrics": METRICS_VERSION, "code": code_digest()}  # fmt: skip

    small = plan_sweep(tri, ["control.passivity=none,dtcbf"], 2)
    run_sweep(small, out, stream=io.StringIO(), executor=fake)
    big = plan_sweep(tri, ["control.passivity=none,dtcbf,qp2"], 3)
    ran.clear()
    counts = run_sweep(big, out, stream=io.StringIO(), executor=fake)
    assert counts == {"total": 9, "skipped": 4, "ran": 5, "failed": 0}
    assert set(ran) == {t.run_id for t in big.tasks} - {t.run_id for t in small.tasks}
    assert json.loads((out / "sweep.json").read_text())["runs"] == [t.run_id for t in big.tasks]
    assert [r["run_id"] for r in read_results(out)[1]] == [t.run_id for t in big.tasks]
    # an axis at its default value leaves every scenario as it was: the same runs, which the
    # table then names with that axis too
    wide = plan_sweep(tri, ["control.passivity=none,dtcbf,qp2", "netem.scale=1"], 3)
    ran.clear()
    assert run_sweep(wide, out, stream=io.StringIO(), executor=fake)["ran"] == 0
    axes, rows = read_results(out)
    assert axes == ["control.passivity", "netem.scale"]
    # the plan too, though nothing ran: a later sweep-report reads the same two axes
    plan_axes = json.loads((out / "sweep.json").read_text())["axes"]
    assert [a["key"] for a in plan_axes] == ["control.passivity", "netem.scale"]
    assert {r["grid.netem.scale"] for r in rows} == {"1"}
    assert [r["point"] for r in rows] == [t.point for t in wide.tasks]
    with pytest.raises(SweepError, match=r"holds a larger sweep \(9 runs, this one 4\)"):
        run_sweep(small, out, stream=io.StringIO(), executor=fake)


def test_a_line_cut_by_a_kill_costs_only_its_own_run(tri: str, tmp_path: Path) -> None:
    """A kill mid-write leaves runs.jsonl without its last newline: the next row starts a
    line of its own (it was glued onto the cut one and lost with it, so the next resume ran
    that run again)."""
    plan = plan_sweep(tri, ["control.passivity=none,dtcbf,qp2"], 1)
    out = tmp_path / "s"

    def fake(ts: Sequence[RunTask]) -> Iterator[dict[str, Any]]:
        for t in ts:
            yield {"run_id": t.run_id, "point": t.point, "seed": t.seed, "status": "ok",
                   "error": "", "metrics": METRICS_VERSION, "code": code_digest()}  # fmt: skip

    run_sweep(plan, out, stream=io.StringIO(), executor=fake, limit=2)
    text = (out / RUNS_FILE).read_text()
    (out / RUNS_FILE).write_text(text[:-20])  # the second row cut, newline and all
    counts = run_sweep(plan, out, stream=io.StringIO(), executor=fake)
    assert counts["skipped"] == 1 and counts["ran"] == 2  # the cut one and the third
    assert set(read_rows(out)) == {t.run_id for t in plan.tasks}
    again = run_sweep(plan, out, stream=io.StringIO(), executor=fake)
    assert (again["skipped"], again["ran"]) == (3, 0)


def test_a_set_the_grid_overrides_at_every_point_is_refused() -> None:
    with pytest.raises(SweepError, match=r"--set netem.scale=3 and --grid netem.scale=1,2"):
        plan_sweep("hexagon", ["netem.scale=1,2"], 1, ["netem.scale=3"])
    with pytest.raises(SweepError, match=r"the grid sets netem.default at every point"):
        plan_sweep("hexagon", ["netem.default={ delay_ms = 5.0 }"], 1, ["netem.default.delay_ms=9"])
    # a --set table whose one field the grid varies is a base for the grid: planned
    plan = plan_sweep(
        "hexagon", ["netem.default.delay_ms=0,10"], 1, ["netem.default={ delay_ms = 5.0 }"]
    )
    assert len(plan.tasks) == 2


def test_a_set_valid_only_with_the_grid_values_applied_plans() -> None:
    """--set world.record_hz=1500 is valid only with world.rate_hz >= 1500, which every grid
    point sets: the sweep plans (the base scenario alone is never judged)."""
    plan = plan_sweep(
        "hexagon", ["world.rate_hz=2000,4000"], 2, ["world.record_hz=1500", "run.seed=7"]
    )
    assert [(t.point, t.seed) for t in plan.tasks] == [(0, 7), (0, 8), (1, 7), (1, 8)]
    with pytest.raises(ScenarioError, match=r"must be <= world.rate_hz"):
        plan_sweep("hexagon", ["world.rate_hz=1000,4000"], 1, ["world.record_hz=1500"])


def test_a_unicycle_run_without_a_recorder_gives_the_analysis_of_its_full_log(
    tmp_path: Path,
) -> None:
    """The paper's robots as the analysis judges them: the formation of the points ahead of
    the axles, and the bound on the virtual double integrators (from every tick's virtual
    energy), not the raw positions and the robots' own kinetic energy."""
    plan = plan_sweep(
        "robotarium", ["control.passivity=qp2,dtcbf"], 1, ["run.duration_s=4"],
        logs_dir=tmp_path / "logs",
    )  # fmt: skip
    keys = ("converged", "time_to_converge_s", "final_rms_error_m", "tail_max_abs_error_m")
    energy = ("energy_excess_max", "bound_held", "robots_violating", "first_violation_s")
    held = set()
    for task in plan.tasks:
        row = run_one(task)
        bare = run_one(dataclasses.replace(task, log_path=None))
        assert row["status"] == bare["status"] == "ok", (row["error"], bare["error"])
        report = analyze_log(row["log"])
        assert report["passivity"]["source"] == "virtual"
        for key in keys:
            assert row[key] == report["formation"][key] == bare[key], key
        for key in energy:
            assert row[key] == report["passivity"][key] == bare[key], key
        held.add(row["bound_held"])
    assert held == {True, False}  # qp2 leaks on the virtual integrators: not trivially equal


def test_a_sweep_over_a_scripted_event_gives_its_window_as_the_analysis_does(
    tmp_path: Path,
) -> None:
    """Each scripted event's during / after / time to recover is a column of the row
    (``event<k>.<field>``), equal to the analysis of the run's full log, typed when the
    table is read back: a partition can be compared across filters and seeds."""
    ev = "netem.event=[{ at_s = 2.0, duration_s = 1.0, robot = 2, partition = true }]"
    plan = plan_sweep(
        "hexagon", ["control.passivity=qp2,dtcbf"], 1,
        ["run.duration_s=5", "control.solver=closed_form", ev], logs_dir=tmp_path / "logs",
    )  # fmt: skip
    rows = {}
    for task in plan.tasks:
        row = run_one(task)
        assert row["status"] == "ok", row["error"]
        (net,) = analyze_log(row["log"])["network_events"]
        for f in ("ended", "settled_at_start", "during_max_m", "after_max_m", "time_to_recover_s"):
            assert row[f"event0.{f}"] == net[f], f
        rows[task.run_id] = row
    assert any(r["event0.time_to_recover_s"] is not None for r in rows.values())
    out = tmp_path / "s"
    out.mkdir()
    write_table(out, plan, rows)
    _, back = read_results(out)
    for r in back:
        assert r["event0.during_max_m"] == rows[r["run_id"]]["event0.during_max_m"]
        assert isinstance(r["event0.during_max_m"], float)
    points = summarize(["control.passivity"], back)
    for pt, r in zip(points, back, strict=True):  # one seed: the median is the run's
        assert pt.median_time_to_recover_s == (r["event0.time_to_recover_s"],)
        assert pt.recovered == (0 if r["event0.time_to_recover_s"] is None else 1,)
        assert pt.event_ended == (1,) and r["event0.ended"] is True
        assert pt.event_no_envelope == (0,) and r["event0.settled_at_start"] is not None
    head = "event 0: median time to recover [s] (back / ended with a formation before it) |"
    assert head in format_sweep_report(["control.passivity"], points)


def test_an_event_with_nothing_to_recover_to_is_said_apart_from_one_never_recovered() -> None:
    """An event whose run had no formation before it (one from the run's start: its
    ``settled_at_start`` is null) has no recovery to measure; the report said "- (0/2)",
    as for runs that never got back. They are now counted apart, also when mixed."""
    axes = ["control.passivity", "netem.scale"]

    def ev(settled: bool | None, ttr: float | None) -> dict[str, Any]:
        return {
            "event0.ended": True,
            "event0.settled_at_start": settled,
            "event0.time_to_recover_s": ttr,
        }

    cases = {
        "none": [ev(None, None), ev(None, None)],
        "mixed": [ev(None, None), ev(True, 1.5), ev(False, None)],
        "never": [ev(True, None), ev(False, None)],
        "old": [{"event0.ended": True, "event0.time_to_recover_s": 2.0}],  # before the column
    }
    rows = [{**_row(k, "1", True), **e} for k, es in cases.items() for e in es]
    points = summarize(axes, rows)
    got = {p.values["control.passivity"]: p for p in points}
    assert got["none"].event_no_envelope == (2,) and got["none"].recovered == (0,)
    assert got["mixed"].event_no_envelope == (1,) and got["mixed"].recovered == (1,)
    assert got["never"].event_no_envelope == (0,) and got["never"].event_ended == (2,)
    assert got["old"].event_no_envelope == (0,) and got["old"].recovered == (1,)
    table = format_sweep_report(axes, points)
    rows_of = [line.strip("| ").split(" | ") for line in table.splitlines()[2:] if line[:2] == "| "]
    cells = {r[0]: r[-1] for r in rows_of}
    assert cells["none"] == "nothing to recover to (all 2 ended)"
    assert cells["mixed"] == "1.50 (1/2), 1 with nothing to recover to"
    assert cells["never"] == "- (0/2)"
    assert cells["old"] == "2.00 (1/1)"


def test_local_sweep_end_to_end_then_resumed_after_an_interruption(
    tri: str, tmp_path: Path
) -> None:
    out = tmp_path / "sweep"
    plan = plan_sweep(tri, ["control.passivity=none,dtcbf", "netem.scale=0.5,2"], 2)
    log = tmp_path / "progress.txt"
    with open(log, "w") as stream:
        first = run_sweep(plan, out, workers=2, stream=stream, limit=3)  # interrupted after 3
    assert first == {"total": 8, "skipped": 0, "ran": 3, "failed": 0}
    assert "sweep: 3/8 done, 0 failed" in log.read_text()
    with open(out / RUNS_FILE, "a") as f:
        f.write('{"run_id": "cut sho')  # the line an interrupt cut
    done_before = {r["run_id"] for r in read_results(out)[1]}
    calls: list[str] = []

    def counting(tasks: Any) -> Any:
        calls.extend(t.run_id for t in tasks)
        return run_local(tasks, 2)

    with open(log, "w") as stream:
        second = run_sweep(plan, out, stream=stream, executor=counting)
    assert second == {"total": 8, "skipped": 3, "ran": 5, "failed": 0}
    assert not done_before & set(calls) and len(calls) == 5
    axes, rows = read_results(out)
    assert axes == ["control.passivity", "netem.scale"]
    assert [r["run_id"] for r in rows] == [t.run_id for t in plan.tasks]
    assert all(r["status"] == "ok" for r in rows)
    # every row carries its resolved scenario: the grid values and the seed are in it
    for r in rows:
        sc = json.loads(r["scenario"])
        assert sc["control"]["passivity"] == r["grid.control.passivity"]
        assert sc["netem"]["scale"] == float(r["grid.netem.scale"])
        assert sc["run"]["seed"] == r["seed"]
    pq = pytest.importorskip("pyarrow.parquet")
    table = pq.read_table(out / PARQUET_FILE).to_pylist()
    assert [r["run_id"] for r in table] == [r["run_id"] for r in rows]
    assert [r["converged"] for r in table] == [r["converged"] for r in rows]
    # another sweep in the same folder is refused, naming what differs
    with pytest.raises(SweepError) as info:
        run_sweep(plan_sweep(tri, ["control.passivity=none"], 2), out)
    assert (
        "holds another sweep (--grid control.passivity=none,dtcbf --grid netem.scale=0.5,2 "
        "there, --grid control.passivity=none here): " in str(info.value)
    )
    other = plan_sweep(tri, plan_grid := [a.spec for a in plan.axes], 2, ["run.duration_s=0.5"])
    assert plan_grid == ["control.passivity=none,dtcbf", "netem.scale=0.5,2"]
    with pytest.raises(SweepError) as info:
        run_sweep(other, out)
    assert "(no --set there, --set run.duration_s=0.5 here)" in str(info.value)


def test_a_failed_run_is_a_row_and_is_retried_on_resume(tri: str, tmp_path: Path) -> None:
    plan = plan_sweep(tri, ["netem.scale=1"], 2)
    broken = [dataclasses.replace(t, scenario_toml="not toml [") for t in plan.tasks[:1]]
    row = run_one(broken[0])
    assert row["status"] == "failed" and "ScenarioError" in row["error"]
    out = tmp_path / "s"

    def once(tasks: Any) -> Any:
        return iter([row, *run_local(tasks[1:], 1)])

    with open(tmp_path / "p.txt", "w") as stream:
        assert run_sweep(plan, out, stream=stream, executor=once)["failed"] == 1
    # said as it happened, and by the report: left out of every figure, with its error
    said = (tmp_path / "p.txt").read_text()
    assert f"sweep: run {row['run_id']} (point 0, seed 0) failed: ScenarioError" in said
    axes, rows = read_results(out)
    text = format_sweep_report(axes, summarize(axes, rows))
    assert "note: 1 run(s) failed and are left out of the probabilities" in text
    assert "first: ScenarioError: invalid scenario" in text
    assert "1 failed run(s) left out" in text  # beside the margin it rests on
    with open(tmp_path / "p.txt", "w") as stream:
        assert run_sweep(plan, out, stream=stream, workers=1) == {
            "total": 2,
            "skipped": 1,
            "ran": 1,
            "failed": 0,
        }


def test_a_sweep_on_a_dask_local_cluster(tri: str, tmp_path: Path) -> None:
    distributed = pytest.importorskip("dask.distributed")
    plan = plan_sweep(tri, ["control.passivity=none,dtcbf"], 2)
    with distributed.LocalCluster(
        n_workers=1,
        threads_per_worker=2,
        processes=True,
        host="127.0.0.1",
        dashboard_address=":0",
    ) as cluster:
        assert cluster.scheduler_address.startswith("tcp://127.0.0.1:")
        with open(tmp_path / "p.txt", "w") as stream:
            counts = run_sweep(
                plan, tmp_path / "s", scheduler=cluster.scheduler_address, stream=stream
            )
    assert counts == {"total": 4, "skipped": 0, "ran": 4, "failed": 0}
    _, rows = read_results(tmp_path / "s")
    local = [run_one(t) for t in plan.tasks]
    for r, expect in zip(rows, local, strict=True):  # deterministic wherever it ran
        assert r["run_id"] == expect["run_id"]
        assert r["final_rms_error_m"] == pytest.approx(expect["final_rms_error_m"], rel=1e-12)


def test_an_interrupted_dask_sweep_stops_the_runs_its_workers_are_running(
    tri: str, tmp_path: Path
) -> None:
    """Dask cannot stop a running task: the sweep sets an Event that its runs check about
    every 0.2 s of their progress, so a run of an hour of simulated time stops when the
    sweep is interrupted (it ran on after the client had exited and wrote its whole log),
    and leaves no log. Judged by its log: written from the run's start, removed when it
    stops, and kept if it ran to its end (which takes minutes here)."""
    distributed = pytest.importorskip("dask.distributed")
    short = plan_sweep(tri, ["control.passivity=none"], 1, logs_dir=tmp_path / "logs")
    long = plan_sweep(
        tri, ["control.passivity=dtcbf"], 1, ["run.duration_s=3600"], logs_dir=tmp_path / "logs"
    )
    tasks = [*short.tasks, *long.tasks]
    log = Path(f"{long.tasks[0].log_path}.part")  # while it runs
    with distributed.LocalCluster(
        n_workers=1, threads_per_worker=2, processes=True, host="127.0.0.1",
        dashboard_address=":0",
    ) as cluster:  # fmt: skip
        rows = run_dask(tasks, cluster.scheduler_address)
        first = next(rows)  # the short run; the long one is running beside it
        assert first["run_id"] == short.tasks[0].run_id
        deadline = time.monotonic() + 60
        while not log.exists() and time.monotonic() < deadline:
            time.sleep(0.05)  # polling for the long run's start (its log), bounded
        assert log.exists(), "the long run never started"
        rows.close()  # what an interrupt does to the generator: its finally runs
        deadline = time.monotonic() + 30
        while log.exists() and time.monotonic() < deadline:
            time.sleep(0.05)  # polling for the run to stop, bounded
        assert not log.exists(), "the long run went on after the sweep was interrupted"
        assert not Path(str(long.tasks[0].log_path)).exists()  # and left no log


def test_sweep_and_sweep_report_commands(tri: str, tmp_path: Path) -> None:
    out = tmp_path / "cli"
    res = runner.invoke(
        app,
        [
            "sweep",
            tri,
            "--grid",
            "control.passivity=none,dtcbf",
            "--grid",
            "netem.scale=0.5,1",
            "--seeds",
            "1",
            "--workers",
            "2",
            "--out",
            str(out),
        ],
    )
    assert res.exit_code == 0, res.output
    assert "sweep: 4 runs (4 points x 1 seed) on 2 local workers" in res.output
    assert "delay margin" in res.output and (out / CSV_FILE).exists()
    for name in ("delay_margin.png", "heatmap.png"):
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    res = runner.invoke(app, ["sweep-report", str(out), "--json", "--no-plots"])
    assert res.exit_code == 0, res.output
    report = json.loads(res.output)
    assert report["points"][0]["values"] == {  # typed as the scenario reads them
        "control.passivity": "none",
        "netem.scale": 0.5,
    }
    assert all(p["runs"] == 1 for p in report["points"])
    assert not math.isnan(report["points"][0]["p_converge_ci"][1])
    bad = runner.invoke(app, ["sweep-report", str(tmp_path / "nothing")])
    assert bad.exit_code == 2 and "no sweep results" in bad.output
    # a planned point with no row (a table cut short): summarized as not run, and no
    # evidence for the margin (the margin read as if the grid began at the next scale)
    table = out / CSV_FILE
    lines = table.read_text(encoding="utf-8").splitlines(keepends=True)
    head = next(csv.reader(lines[:1]))
    col = [head.index(f"grid.{k}") for k in ("control.passivity", "netem.scale")]
    keep = [x for x in lines[1:] if [next(csv.reader([x]))[c] for c in col] != ["dtcbf", "0.5"]]
    assert len(keep) == len(lines) - 2
    table.write_text("".join([lines[0], *keep]), encoding="utf-8")
    cut = runner.invoke(app, ["sweep-report", str(out), "--no-plots"])
    assert cut.exit_code == 0, cut.output
    assert "| dtcbf | 0.5 | 0 | 0 | - |" in cut.stdout
    margin = next(x for x in cut.stdout.splitlines() if x.startswith("  dtcbf: "))
    assert "at 1, the smallest scale with a completed run)" in margin, margin
    assert margin.endswith("; not run yet at 0.5"), margin
    both = runner.invoke(
        app, ["sweep-report", str(out), "--plots", str(tmp_path / "p"), "--no-plots"]
    )
    assert both.exit_code == 2 and "contradict each other" in both.output
    assert not (tmp_path / "p").exists()
    # a sweep killed outright writes no table (it is written as the sweep ends): the
    # report comes from its runs' rows, and says so (it said "no sweep results here")
    table.unlink()
    (out / "results.parquet").unlink(missing_ok=True)
    killed = runner.invoke(app, ["sweep-report", str(out), "--json", "--no-plots"])
    assert killed.exit_code == 0, killed.output
    assert "no results.csv: the sweep was stopped before it wrote its table" in killed.stderr
    assert json.loads(killed.stdout) == report  # the same as from the whole table


def test_resuming_with_or_without_keep_logs_unlike_before_is_said(tri: str, tmp_path: Path) -> None:
    """A sweep whose runs so far kept their logs, extended without --keep-logs (or the
    other way round), mixes runs with and without one: it is said (it was silent); not
    when nothing is left to run, nor of runs that will be made again."""
    out = tmp_path / "s"

    def fake(ts: Sequence[RunTask]) -> Iterator[dict[str, Any]]:
        for t in ts:
            yield {"run_id": t.run_id, "point": t.point, "seed": t.seed, "status": "ok",
                   "error": "", "metrics": METRICS_VERSION, "code": code_digest(),
                   "log": t.log_path or ""}  # fmt: skip

    def said(plan: SweepPlan) -> list[str]:
        stream = io.StringIO()
        run_sweep(plan, out, stream=stream, executor=fake)
        return [x for x in stream.getvalue().splitlines() if x.startswith("warning: ")]

    logs = tmp_path / "logs"
    assert said(plan_sweep(tri, ["control.passivity=none,dtcbf"], 1, logs_dir=logs)) == []
    assert said(plan_sweep(tri, ["control.passivity=none,dtcbf"], 1)) == []  # nothing to run
    (text,) = said(plan_sweep(tri, ["control.passivity=none,dtcbf"], 2))
    assert text == (
        "warning: 2 of the 2 runs already done kept their logs (--keep-logs); the 2 made "
        "now keep none: give --keep-logs to keep theirs too"
    )
    (text,) = said(plan_sweep(tri, ["control.passivity=none,dtcbf"], 3, logs_dir=logs))
    assert text.startswith("warning: 2 of the 4 runs already done kept no log; only the 2")


def test_a_sweep_with_nothing_to_plot_says_so_and_makes_no_folder(tmp_path: Path) -> None:
    """One axis, not numeric: neither figure can be drawn; --plots made an empty folder and
    said nothing (a new user's trial)."""
    from delayfleet.analysis.sweep import no_figure_reason, write_sweep_plots

    points = summarize(["control.passivity"], [{**_row("qp2", "1", True)}])
    assert write_sweep_plots(["control.passivity"], points, tmp_path / "figs") == []
    assert not (tmp_path / "figs").exists()
    why = no_figure_reason(["control.passivity"])
    assert "needs a numeric grid axis (e.g. netem.scale)" in why and "control.passivity" in why


def test_sweep_report_says_what_the_table_lacks_against_the_plan(tri: str, tmp_path: Path) -> None:
    """A table cut short (or a sweep stopped half way) is reported as such, not as the
    whole sweep: the planned runs without a row and the unreadable lines are counted; a
    file given for the folder is one message that names the folder."""
    plan = plan_sweep(tri, ["control.passivity=none,dtcbf,qp2"], 2)
    out = tmp_path / "s"

    def fake(ts: Sequence[RunTask]) -> Iterator[dict[str, Any]]:
        for t in ts:
            yield {"run_id": t.run_id, "point": t.point, "seed": t.seed, "status": "ok",
                   "error": "", "metrics": METRICS_VERSION, "code": code_digest(), "converged": True,
                   "diverged": False, "bound_held": True, "end_s": 1.0,
                   **{f"grid.{k}": v for k, v in t.grid.items()}}  # fmt: skip

    run_sweep(plan, out, stream=io.StringIO(), executor=fake, limit=4)
    res = runner.invoke(app, ["sweep-report", str(out), "--no-plots"])
    assert res.exit_code == 0, res.output
    assert "warning: 2 of 6 planned runs have no row in the table" in res.output
    text = (out / CSV_FILE).read_text()
    (out / CSV_FILE).write_text(text[: len(text) - 40])  # the last line cut
    res = runner.invoke(app, ["sweep-report", str(out), "--no-plots"])
    assert "1 line(s) of results.csv could not be read" in res.output
    assert "warning: 3 of 6 planned runs have no row" in res.output
    res = runner.invoke(app, ["sweep-report", str(out / CSV_FILE)])
    assert res.exit_code == 2 and "is a file: give the sweep's folder" in res.output
    assert "older release's metrics" not in runner.invoke(app, ["sweep-report", str(out)]).output
    # rows measured by an older release (the table's metrics column says which; runs.jsonl
    # for a table older than that column): the report says so
    with open(out / CSV_FILE, newline="") as f:
        table = list(csv.reader(f))
    col = table[0].index("metrics")
    for line in table[1:3]:
        line[col] = str(METRICS_VERSION - 1)
    with open(out / CSV_FILE, "w", newline="") as f:
        csv.writer(f).writerows(table)
    res = runner.invoke(app, ["sweep-report", str(out), "--no-plots"])
    assert "warning: 2 run(s) were measured by an older release's metrics" in res.output
    for line in table:  # a table without the column: runs.jsonl (current) decides
        if len(line) > col:  # (not the line cut above)
            del line[col]
    with open(out / CSV_FILE, "w", newline="") as f:
        csv.writer(f).writerows(table)
    res = runner.invoke(app, ["sweep-report", str(out), "--no-plots"])
    assert "older release" not in res.output


def test_a_runs_filter_failures_are_in_its_row_as_the_analysis_counts_them(
    tri: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A filter whose output is non-finite at some ticks (the agent sends zero input then)
    made a run that looked healthy in the table: its row now counts those ticks, as the
    analysis' qp.failures does."""
    import numpy as np

    import delayfleet.agent.filters as filters

    real = filters._decide
    calls = {"n": 0}

    def sometimes_nan(*args: Any) -> Any:
        calls["n"] += 1
        out = real(*args)
        return (np.full(2, np.nan), *out[1:]) if calls["n"] % 7 == 0 else out

    monkeypatch.setattr(filters, "_decide", sometimes_nan)
    plan = plan_sweep(tri, ["control.passivity=dtcbf"], 1, logs_dir=tmp_path / "logs")
    (task,) = plan.tasks
    row = run_one(task)
    bare = run_one(dataclasses.replace(task, log_path=None))
    failures = analyze_log(row["log"])["qp"]["failures"]
    assert failures > 0 and row["filter_failures"] == bare["filter_failures"] == failures


def test_a_run_whose_code_raises_keeps_its_whole_log_and_a_real_interrupt_is_raised(
    tri: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A failed run's log (finished, with its failure) is kept under its name and its row
    says the error's kind without robot and time; a real Ctrl-C inside run_one is raised,
    not turned into a row (only its sweep's stop Event is); nothing half written stays."""
    import delayfleet.agent.filters as filters
    from delayfleet.analysis.sweep import error_kind

    plan = plan_sweep(tri, ["control.passivity=dtcbf"], 1, logs_dir=tmp_path / "logs")
    (task,) = plan.tasks
    real = filters._decide
    calls = {"n": 0}

    def raises(exc: BaseException) -> Any:
        def decide(*args: Any) -> Any:
            calls["n"] += 1
            if calls["n"] > 20:
                raise exc
            return real(*args)

        return decide

    monkeypatch.setattr(filters, "_decide", raises(RuntimeError("boom")))
    row = run_one(task)
    assert row["status"] == "failed" and row["error_kind"] == "RuntimeError: boom"
    assert error_kind(row["error"]) == "RuntimeError: boom"
    assert analyze_log(row["log"])["run"]["outcome"] == "failed"
    assert not Path(f"{task.log_path}.part").exists()
    calls["n"] = 0
    monkeypatch.setattr(filters, "_decide", raises(KeyboardInterrupt()))
    with pytest.raises(KeyboardInterrupt):
        run_one(task)
    assert not Path(f"{task.log_path}.part").exists()
    assert analyze_log(row["log"])["run"]["outcome"] == "failed"  # the earlier log stays


def test_an_interrupted_sweep_says_what_it_kept(
    tri: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Ctrl-C after a run finished: what finished is kept, to resume; before any finished:
    nothing is kept, and the folders the sweep made (its log folder appeared with the
    first run's log) are gone, where it once pointed at a folder holding an empty logs/;
    a folder the user made stays."""
    import delayfleet.launch.sweep as sweep

    def interrupted_after(n: int) -> Any:
        def local(tasks: Sequence[RunTask], workers: int) -> Iterator[dict[str, Any]]:
            del workers
            Path(tasks[0].log_path or tmp_path).parent.mkdir(parents=True, exist_ok=True)
            yield from (run_one(t) for t in tasks[:n])
            raise KeyboardInterrupt

        return local

    args = ["sweep", tri, "--grid", "netem.scale=0.5,1", "--seeds", "1", "--keep-logs"]
    monkeypatch.setattr(sweep, "run_local", interrupted_after(1))
    kept = tmp_path / "kept"
    res = runner.invoke(app, [*args, "--out", str(kept)])
    assert res.exit_code == 130
    assert f"sweep interrupted (SIGINT): what finished is in {kept} (run again to resume)" in (
        " ".join(res.output.split())
    )
    assert len(read_results(kept)[1]) == 1 and len(list((kept / "logs").iterdir())) == 1
    monkeypatch.setattr(sweep, "run_local", interrupted_after(0))
    none = tmp_path / "none"
    res = runner.invoke(app, [*args, "--out", str(none)])
    assert res.exit_code == 130
    assert "sweep interrupted (SIGINT) before any run finished: nothing was kept" in res.output
    assert not none.exists()
    mine = tmp_path / "mine"
    mine.mkdir()
    res = runner.invoke(app, [*args, "--out", str(mine)])
    assert res.exit_code == 130 and "nothing was kept" in res.output
    assert mine.is_dir() and list(mine.iterdir()) == []
