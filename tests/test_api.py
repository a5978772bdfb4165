"""The Python API, used as a script would: nothing but ``delayfleet.api`` (and the errors
it documents)."""

from __future__ import annotations

import csv
import io
import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from delayfleet import api
from delayfleet.errors import FleetError, LogError, OutputError, ScenarioError, ScenarioWarning


def test_load_override_simulate_read_analyze_compare(tmp_path: Path) -> None:
    sc = api.load("hexagon", ["run.duration_s=2", "control.passivity=dtcbf"])
    assert (sc.robots, sc.control.passivity, sc.run.duration_s) == (6, "dtcbf", 2.0)
    qp2 = api.override(sc, ["control.passivity=qp2", "robot.radius_m=0.05"])
    assert qp2.control.passivity == "qp2" and qp2.robot.radius_m == 0.05
    assert qp2.start == sc.start  # the drawn starts are kept
    assert sc.control.passivity == "dtcbf"  # the original is untouched (frozen)

    a = api.simulate(sc, tmp_path / "dtcbf.mcap")
    b = api.simulate(qp2, tmp_path / "qp2.mcap")
    assert a["end_s"] == pytest.approx(2.0) and a["diverged"] is None and a["ticks"] == 600
    assert a["log"] == str(tmp_path / "dtcbf.mcap")
    with pytest.raises(OutputError, match=r"exists; pass force=True"):
        api.simulate(sc, tmp_path / "dtcbf.mcap")
    assert api.simulate(sc)["log"] is None  # no log at all

    log = api.read_log(a["log"])
    assert log.truth.z.shape == (201, 6, 2) and log.truth.t[-1] == pytest.approx(2.0)
    report = api.analyze(log)
    assert report == api.analyze(a["log"])
    assert report["run"]["passivity"] == "dtcbf" and report["passivity"]["bound_held"] is True
    d = np.linalg.norm(log.truth.z[:, :, None] - log.truth.z[:, None], axis=3)
    d[:, range(6), range(6)] = np.inf
    assert report["proximity"]["min_distance_m"] == pytest.approx(float(d.min()))

    rows = api.compare([a["log"], b["log"]])
    assert isinstance(rows, list)
    assert rows[0] == ("metric", ["hexagon/sim/dtcbf", "hexagon/sim/qp2"])
    table = dict(rows[1:])
    assert table["energy bound held"] == ["yes", "no"]
    text = api.compare([report, api.analyze(b["log"])], "csv")
    assert isinstance(text, str)
    assert list(csv.reader(io.StringIO(text))) == [[k, *v] for k, v in rows]
    js = api.compare([a["log"], b["log"]], "json")
    assert isinstance(js, str)
    assert [r["run"]["passivity"] for r in json.loads(js)] == ["dtcbf", "qp2"]
    md = api.compare([a["log"], b["log"]], "markdown")
    assert isinstance(md, str) and md.startswith("| metric | hexagon/sim/dtcbf | hexagon/sim/qp2 |")
    # logs of one scenario: how far the second's robots went from the first's, as the
    # command says (a report alone holds no trajectory)
    again = api.simulate(sc, tmp_path / "again.mcap")
    same = dict(api.compare([a["log"], again["log"]])[1:])  # type: ignore[arg-type]
    gap = next(k for k in same if k.startswith("max |z - z of the first log|"))
    assert same[gap] == ["-", "0 at 0.00 s"]
    assert dict(api.compare([report, again["log"]])[1:])[gap] == ["-", "-"]  # type: ignore[arg-type]


def test_api_errors_are_the_documented_ones(tmp_path: Path) -> None:
    with pytest.raises(ScenarioError, match="did you mean 'passivity'"):
        api.load(None, ["control.pasivity=qp2"])
    with pytest.raises(ScenarioError, match=r"robot\.radius_m: must be >= 0"):
        api.override(api.load(), ["robot.radius_m=-1"])
    # named by the override that gave it, as load and the CLI name it (a trial's override
    # error did not say which of its overrides was wrong)
    sets = ["run.duration_s=abc", "run.seed=1"]
    with pytest.raises(ScenarioError) as by_load:
        api.load(None, sets)
    with pytest.raises(ScenarioError) as by_override:
        api.override(api.load(), sets)
    assert [str(i) for i in by_override.value.issues] == [str(i) for i in by_load.value.issues]
    assert [str(i) for i in by_load.value.issues] == [
        "run.duration_s: must be a number, got a string [--set run.duration_s=abc]"
    ]
    with pytest.raises(OutputError, match="is a folder"):
        api.run_fleet(api.load(), tmp_path)  # refused before any process starts
    with pytest.raises(LogError, match="no such file"):
        api.analyze(tmp_path / "missing.mcap")
    with pytest.raises(LogError, match="two or more"):
        api.compare([tmp_path / "one.mcap"])


def test_every_public_function_is_typed_and_documented() -> None:
    import inspect

    for name in api.__all__:
        fn = getattr(api, name)
        sig = inspect.signature(fn)
        assert fn.__doc__ and len(fn.__doc__.strip()) > 40, name
        assert sig.return_annotation is not inspect.Signature.empty, name
        for p in sig.parameters.values():
            assert p.annotation is not inspect.Parameter.empty, (name, p.name)
            assert p.kind is not inspect.Parameter.VAR_KEYWORD, (name, p.name)


@pytest.mark.parametrize("name", ["hexagon", "robotarium"])
def test_override_draws_the_starts_again_as_load_would(name: str) -> None:
    """A seed study loads once and overrides run.seed: each seed must get its own starts
    (and unicycle headings), those `sim --set run.seed=N` gives, not the first seed's."""
    base = api.load(name, ["run.duration_s=10"])
    for seed in (1, 3):
        got = api.override(base, [f"run.seed={seed}"])
        want = api.load(name, ["run.duration_s=10", f"run.seed={seed}"])
        assert got.start == want.start and got.start.positions != base.start.positions
        if name == "robotarium":
            assert got.start.headings == want.start.headings != base.start.headings
    same = api.override(base, ["control.passivity=dtcbf"])  # the same seed: the same draw
    assert same.start == base.start
    line = "start.positions=" + str([[k, 0.0] for k in range(6)])
    if name == "robotarium":  # robots 2..5 start beyond its arena's x = 1.6 m: said
        with pytest.warns(ScenarioWarning, match=r"robot\(s\) 2, 3, 4, 5 start outside"):
            fixed = api.override(base, [line])
    else:
        fixed = api.override(base, [line])
    assert fixed.start.positions[5] == (5.0, 0.0) and fixed.start.random_box is None


def test_the_fleet_options_refuse_tls_with_insecure(tmp_path: Path) -> None:
    from delayfleet.launch.fleet import FleetOptions

    with pytest.raises(FleetError, match="--tls and --insecure contradict each other"):
        FleetOptions(tmp_path / "r.mcap", tls=tmp_path, insecure=True)


@pytest.mark.parametrize(
    ("kwargs", "text"),
    [({"shards": 0}, "shards must be >= 1"), ({"on_failure": "explode"}, "on_failure must be")],
)
def test_the_fleet_options_refuse_what_the_cli_refuses(kwargs: Any, text: str) -> None:
    from delayfleet.launch.fleet import FleetOptions

    with pytest.raises(FleetError, match=text):
        FleetOptions(Path("r.mcap"), **kwargs)


def test_the_api_says_what_it_expects(tmp_path: Path) -> None:
    sc = api.load("hexagon", "run.duration_s=5")  # one string is one override
    assert sc.run.duration_s == 5.0
    assert api.override(sc, "control.passivity=dtcbf").control.passivity == "dtcbf"
    with pytest.raises(TypeError, match="expected a Scenario"):
        api.simulate({"a": 1})  # type: ignore[arg-type]
    with pytest.raises(TypeError, match="expected a log path"):
        api.analyze({"x": 1})  # type: ignore[arg-type]
    with pytest.raises(TypeError, match="a list of two or more logs"):
        api.compare("x.mcap")
    with pytest.raises(TypeError, match="a report of analyze"):
        api.compare([{"a": 1}, {"b": 2}])
    with pytest.raises(FleetError, match="shards must be >= 1"):
        api.run_fleet(sc, tmp_path / "f.mcap", shards=0)
    assert not (tmp_path / "f.mcap").exists()  # refused before the log was reserved


def test_overrides_may_come_from_a_generator() -> None:
    sc = api.load("hexagon", (f"run.{k}={v}" for k, v in (("seed", 4), ("duration_s", 2.0))))
    assert (sc.run.seed, sc.run.duration_s) == (4, 2.0)


def test_override_rebuilds_what_load_would_for_starts_and_points() -> None:
    base = api.load("hexagon")
    sep = "start.random.min_separation=0.3"
    assert api.override(base, [sep]).start == api.load("hexagon", [sep]).start
    square = "formation.points=[[0.0, 0.0], [1.0, 0.0], [0.0, 1.0], [1.0, 1.0]]"
    got, want = api.override(base, [square]), api.load("hexagon", [square])
    assert got.formation == want.formation and got.start == want.start
    assert {e.d for e in got.formation.edges} == {1.0, 2.0**0.5}  # the new shape's


def test_load_and_override_warn_of_what_validate_warns_of() -> None:
    """A scenario that is valid but probably not meant warns as ``validate`` does (the API
    dropped the warnings: a trial's partition after the run's end went unnoticed)."""

    late = ["netem.event=[{at_s = 25.0, duration_s = 2.0, partition = true}]", "run.duration_s=20"]
    with pytest.warns(ScenarioWarning, match=r"netem\.event\[0\] starts at 25 s") as got:
        sc = api.load("hexagon", late)
    assert [str(w.message) for w in got] == api.scenario_warnings(sc)
    assert api.scenario_warnings(api.load("hexagon")) == []
    with pytest.warns(ScenarioWarning, match="never happens"):
        api.override(sc, ["run.seed=2"])


def test_scenario_warnings_are_validates_including_the_drawn_links() -> None:
    """The clamped-base-delay warning is drawn from the links, and was printed by the CLI
    alone: the API and the sweep did not give it."""
    from delayfleet.errors import ScenarioWarning

    with pytest.warns(ScenarioWarning, match=r"links drew a normal base delay below 0"):
        sc = api.load("hexagon", ["netem.default.delay_ms={normal=[5.0, 50.0]}"])
    (text,) = api.scenario_warnings(sc)
    assert text.startswith("netem: ") and "clamped to 0 ms" in text
