"""The core CLI (validate, sim, bench sim) through Typer's runner, and the python-control
habit: an unknown option is an error at every public entry point."""

from __future__ import annotations

import inspect
import io
import json
import tomllib
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import typer
from mcap.reader import make_reader
from rich.text import Text
from typer.testing import CliRunner

from delayfleet import api, dynamics
from delayfleet import scenario as scenario_module
from delayfleet.agent import controller, filters, law, neighbours, qp
from delayfleet.launch import bench, sim
from delayfleet.launch.cli import app
from delayfleet.netem import links
from delayfleet.scenario import load_scenario, parse_scenario
from delayfleet.world import recorder, truth
from tests.conftest import hexagon

runner = CliRunner()


def _invoke(*args: str) -> Any:
    return runner.invoke(app, list(args))


# ----------------------------------------------------------------------------- validate


def test_validate_bundled_prints_the_resolved_scenario() -> None:
    result = _invoke("validate", "paper")
    assert result.exit_code == 0, result.output
    assert parse_scenario(tomllib.loads(result.stdout)) == load_scenario("paper")
    assert "ok: <bundled paper> is a valid schema-1 scenario (6 robots, 10 edges)" in result.stderr


def test_validate_links_prints_every_drawn_link_delay_as_toml_comments() -> None:
    """What the seed gives each link (the delays a run will emulate), before any run; the
    output is still the resolved scenario (comments do not change the TOML)."""
    result = _invoke("validate", "hexagon", "--links", "--set", "netem.scale=2")
    assert result.exit_code == 0, result.output
    sc = load_scenario("hexagon", ["netem.scale=2"])
    assert parse_scenario(tomllib.loads(result.stdout)) == sc
    rows = [line for line in result.stdout.splitlines() if " -> " in line]
    models = links.build_links(sc)
    assert len(rows) == len(models) == 30
    for line, ((src, dst), m) in zip(rows, models.items(), strict=True):
        assert line.startswith(f"#   {src} -> {dst}: base {m.base_delay_ms:.2f} ms, no jitter")
        assert f"mean {m.mean_delay_ms:.2f} ms" in line
    assert "netem.scale = 2" in result.stdout
    # the scale doubles every drawn delay
    plain = links.build_links(load_scenario("hexagon"))
    assert all(m.base_delay_ms == 2 * plain[k].base_delay_ms for k, m in models.items())
    # and the jitter: shown as it acts
    sets = ["netem.scale=2", "netem.default.jitter.dist=normal", "netem.default.jitter.scale_ms=10"]
    jittery = _invoke("validate", "hexagon", "--links", *(a for s in sets for a in ("--set", s)))
    assert jittery.exit_code == 0, jittery.output
    assert "normal jitter, scale 20 ms (after netem.scale)" in jittery.stdout


def test_validate_a_file_with_overrides(tmp_path: Path) -> None:
    path = tmp_path / "mine.toml"
    path.write_text(hexagon().to_toml(), encoding="utf-8")
    result = _invoke("validate", str(path), "--set", "control.passivity=dtcbf")
    assert result.exit_code == 0, result.output
    resolved = parse_scenario(tomllib.loads(result.stdout))
    assert resolved.control.passivity == "dtcbf"
    assert f"ok: {path}" in result.stderr


def test_validate_a_bad_file_exits_2_with_the_key_paths(tmp_path: Path) -> None:
    text = hexagon().to_toml().replace("damping = 0.5", "damping = -1.0")
    text = text.replace('passivity = "qp2"', 'passivity = "qp3"\ncolour = "red"')
    path = tmp_path / "bad.toml"
    path.write_text(text, encoding="utf-8")
    result = _invoke("validate", str(path))
    assert result.exit_code == 2
    assert result.stdout == ""
    assert f"invalid scenario {path}" in result.stderr
    lines = text.splitlines()

    def line(start: str) -> int:  # the 1-based line of the file that starts so
        return 1 + next(n for n, t in enumerate(lines) if t.startswith(start))

    assert f"robot.damping (line {line('damping =')}): must be >= 0, got -1" in result.stderr
    qp3 = line('passivity = "qp3"')
    assert (
        f"control.passivity (line {qp3}): must be one of none, qp1, qp2, dtcbf, speed_clip; "
        'got "qp3"'
    ) in result.stderr
    assert f"control.colour (line {line('colour =')}): unknown key" in result.stderr


def test_validate_a_toml_syntax_error_names_the_line(tmp_path: Path) -> None:
    path = tmp_path / "broken.toml"
    path.write_text("schema = 1\n\n[run\nname = 'x'\n", encoding="utf-8")
    result = _invoke("validate", str(path))
    assert result.exit_code == 2
    assert "  - line 3: TOML syntax error" in result.stderr


def test_a_bare_word_value_is_told_to_take_quotes(tmp_path: Path) -> None:
    path = tmp_path / "bare.toml"
    path.write_text("schema = 1\n[control]\npassivity = dtcbf  # mine\n", encoding="utf-8")
    result = _invoke("validate", str(path))
    assert result.exit_code == 2
    assert "line 3: TOML syntax error: Invalid value (column 13); strings need quotes: " in (
        result.stderr
    )
    assert 'passivity = "dtcbf"' in result.stderr
    path.write_text("schema = 1\n[control]\npredict_state = True\n", encoding="utf-8")
    assert (
        "TOML booleans are lower case: predict_state = true"
        in _invoke("validate", str(path)).stderr
    )
    path.write_text("schema = 1\n[control]\nalpha = 2.0.0\n", encoding="utf-8")
    assert "strings need quotes" not in _invoke("validate", str(path)).stderr


def test_compare_refuses_json_with_another_format() -> None:
    result = _invoke("compare", "a.mcap", "b.mcap", "--json", "--format", "csv")
    assert result.exit_code == 2
    assert "--json and --format csv contradict each other" in result.stderr


def test_validate_unknown_set_key_and_missing_file() -> None:
    result = _invoke("validate", "hexagon", "--set", "control.bogus=1", "--set", "run.seed=x")
    assert result.exit_code == 2
    assert "control.bogus: unknown key" in result.stderr
    assert "run.seed: must be an integer, got a string" in result.stderr
    result = _invoke("validate", "does/not/exist.toml")
    assert result.exit_code == 2
    assert "  - no such file\n" in result.stderr  # a path: no list of bundled names
    result = _invoke("validate", "hexgon")
    assert result.exit_code == 2
    assert "no such file, and not a bundled scenario (hexagon, paper" in result.stderr
    result = _invoke("validate", "hexagon.toml")  # the bundled name written as a file
    assert result.exit_code == 2
    assert "the bundled scenario is named 'hexagon' (without .toml)" in result.stderr


def test_validate_a_folder_names_the_scenario_files_in_it(tmp_path: Path) -> None:
    result = _invoke("validate", str(tmp_path))
    assert result.exit_code == 2
    assert "  - a folder, not a scenario file\n" in result.stderr
    (tmp_path / "mine.toml").write_text("schema = 1\n", encoding="utf-8")
    result = _invoke("validate", str(tmp_path))
    assert "a folder, not a scenario file (scenario files in it: mine.toml)" in result.stderr


@pytest.mark.parametrize(
    ("endpoint", "problem"),
    [
        ("bogus", "'bogus' is not <protocol>/<address>"),
        ("tcp/127.0.0.1", "the address must be HOST:PORT"),
        ("tcp/127.0.0.1:65536", "the address must be HOST:PORT with a port 1-65535"),
        ("tcp/127.0.0.1:0", "with a port 1-65535"),  # agents could not connect to it
        ("tcp/::1:7447", "an IPv6 host goes in brackets (e.g. tcp/[::1]:7447)"),
        ("tpc/127.0.0.1:7447", "unknown protocol 'tpc' (one of tcp, udp, tls"),
        ("tcp/127.0.0.1:7447", None),
        ("tls/[::1]:7447#iface=lo", None),
        ("unixsock-stream//tmp/zenoh.sock", None),
    ],
)
def test_endpoints_are_checked_before_anything_starts(endpoint: str, problem: str | None) -> None:
    from delayfleet.transport import endpoint_problem

    found = endpoint_problem(endpoint)
    assert (found is None) if problem is None else (found is not None and problem in found)
    if problem is None:
        return
    for args in (["run", "--listen", endpoint], ["agent", "--connect", endpoint]):
        result = runner.invoke(app, args, env={"COLUMNS": "200"})
        assert result.exit_code == 2, result.output
        assert problem in result.output and "starting" not in result.output
        assert "zenoh" not in result.output.lower()  # not Zenoh's own message


@pytest.mark.parametrize("run_id", ["lab 1", "a/b*c", "", "x" * 65])
def test_a_bad_run_id_is_one_message_before_anything_starts(run_id: str) -> None:
    for args in (["run", "--run-id", run_id], ["agent", "--run-id", run_id]):
        result = runner.invoke(app, args, env={"COLUMNS": "200"})
        assert result.exit_code == 2, result.output
        assert "letters, digits, '_' and '-' only" in result.output
        assert "starting" not in result.output and "Traceback" not in result.output


@pytest.mark.parametrize("port", ["99999", "-1", "65536"])
def test_a_live_port_out_of_range_is_one_message_and_leaves_no_log(
    port: str, tmp_path: Path
) -> None:
    log = tmp_path / "lp.mcap"
    for cmd in (["sim", "--out", str(log)], ["run", "--out", str(log)]):
        result = runner.invoke(app, [*cmd, "--live", "--live-port", port])
        assert result.exit_code == 2, result.output
        assert "--live-port" in result.output and not log.exists()


def test_a_live_port_in_use_leaves_no_log(tmp_path: Path) -> None:
    import socket

    log = tmp_path / "lp.mcap"
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = str(taken.getsockname()[1])
        result = _invoke("sim", "--live", "--live-port", port, "--out", str(log))
        fleet = _invoke("run", "--live", "--live-port", port, "--out", str(log))
    assert result.exit_code == 2, result.output
    assert f"--live-port {port}: cannot serve on 127.0.0.1:{port}" in result.stderr
    assert not log.exists()  # was a 306-byte log without a message
    # a fleet refused before anything starts: no "starting 8 processes" before the error
    assert fleet.exit_code == 2, fleet.output
    assert f"--live-port {port}: cannot serve on" in fleet.stderr
    assert "starting" not in fleet.stderr and not log.exists()


# ----------------------------------------------------------------------------- sim


def test_sim_writes_a_readable_mcap(tmp_path: Path) -> None:
    out = tmp_path / "logs" / "run.mcap"
    result = _invoke(
        "sim",
        "hexagon",
        "--set",
        "run.duration_s=2",
        "--set",
        "control.passivity=dtcbf",
        "--out",
        str(out),
        "--quiet",
    )
    assert result.exit_code == 0, result.output
    assert "sim hexagon (dtcbf): completed; 2.00 s simulated" in result.stderr
    assert f"log: {out}" in result.stderr
    with out.open("rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None
        topics = {c.topic for c in summary.channels.values()}
        assert {"/run/info", "/world/truth", "/events", "/netem/link_stats"} <= topics
        assert {f"/robot/{i}/diag" for i in range(6)} <= topics
        truth = [json.loads(m.data) for _, _, m in reader.iter_messages(topics=["/world/truth"])]
    assert len(truth) == 201 and truth[-1]["t"] == pytest.approx(2.0)
    assert np.array(truth[-1]["z"]).shape == (6, 2)


def test_sim_with_a_bad_scenario_writes_nothing(tmp_path: Path) -> None:
    out = tmp_path / "never.mcap"
    result = _invoke("sim", "--set", "run.duration_s=0", "--out", str(out), "-q")
    assert result.exit_code == 2
    assert "run.duration_s: must be > 0, got 0" in result.stderr
    assert not out.exists()


def test_sim_reports_divergence(tmp_path: Path) -> None:
    out = tmp_path / "none.mcap"
    result = _invoke(
        "sim",
        "--set",
        "control.passivity=none",
        "--set",
        "run.stop_radius_m=5",
        "-o",
        str(out),
        "-q",
    )
    assert result.exit_code == 0, result.output
    assert "sim hexagon (none): diverged: robot" in result.stderr
    assert out.exists()


# ----------------------------------------------------------------------------- bench


def test_ctrl_c_finishes_the_sims_log_as_interrupted_and_exits_130(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A KeyboardInterrupt inside the simulation (here: from its pace hook at 1 s, where a
    Ctrl-C lands) finishes the log with a stop event that says so; the command prints how
    far it got and the summary, and exits 130 (it once exited 130 silently, and the log
    read as truncated)."""
    real = sim.simulate

    def stopped_at_1s(*args: Any, **kwargs: Any) -> Any:
        def pace(t_s: float) -> None:
            if t_s >= 1.0:
                raise KeyboardInterrupt

        return real(*args, **kwargs, pace=pace)

    monkeypatch.setattr(sim, "simulate", stopped_at_1s)
    out = tmp_path / "int.mcap"
    result = _invoke("sim", "-o", str(out), "-q")
    assert result.exit_code == 130, result.output
    assert "sim hexagon (qp2): interrupted (SIGINT); 1.00 s simulated" in result.stderr
    assert "OUTCOME    INTERRUPTED (SIGINT)" in result.stdout  # the outcome said once
    from delayfleet.analysis.report import analyze_log

    run = analyze_log(out)["run"]
    assert (run["outcome"], run["completed"]) == ("interrupted", False)


def test_bench_sim_json() -> None:
    result = _invoke(
        "bench", "sim", "--set", "run.duration_s=0.5", "--problems", "30",
        "--sweep-runs", "2", "--workers", "2", "--json",
    )  # fmt: skip
    assert result.exit_code == 0, result.output
    report = json.loads(result.stdout)
    # the machine's speed, before and after: CPU seconds of a fixed loop, never 0
    cal = report["calibration_s"]
    assert len(cal) == 2 and all(0.01 < c["cpu"] <= c["wall"] + 0.01 for c in cal), cal
    # the sweep's throughput: 2 runs of 0.5 s with 1 and with 2 worker processes, as the
    # sweep runs them (each run's row names the process that ran it)
    sweep = report["sweep"]
    assert (sweep["passivity"], sweep["solver"]) == bench.THROUGHPUT_VARIANT
    one = next(
        s for s in report["sim"] if (s["passivity"], s["solver"]) == bench.THROUGHPUT_VARIANT
    )
    assert sweep["single_run_realtime_factor"] == one["realtime_factor"]
    by = sweep["by_workers"]
    assert [t["workers"] for t in by] == [1, 2] and all(t["runs"] == 2 for t in by)
    assert by[0]["processes"] == 1 and 1 <= by[1]["processes"] <= 2
    for t in by:
        assert t["simulated_s"] == pytest.approx(1.0)
        assert t["throughput"] == pytest.approx(t["simulated_s"] / t["wall_s"])
    assert [(s["passivity"], s["solver"]) for s in report["sim"]] == [
        (m, s) for m, s in bench.SIM_VARIANTS
    ]
    for s in report["sim"]:
        assert s["simulated_s"] == pytest.approx(0.5) and s["realtime_factor"] > 0
        assert s["diverged"] is None and s["ticks"] == 6 * 25
    times = report["solve_time_us"]
    assert set(times) == {label for label, _, _ in bench.SOLVERS} | {
        "qp1 piqp call",
        "qp2 piqp call",
    }
    for t in times.values():
        assert 0 < t["p50"] <= t["p90"] <= t["p99"] <= t["max"]
        assert sum(t["statuses"].values()) == 30
    assert report["piqp_over_closed_form_p50"]["qp2"] > 0


def test_bench_sim_text() -> None:
    result = _invoke(
        "bench", "sim", "paper", "--set", "run.duration_s=0.3", "--problems", "10",
        "--sweep-runs", "0",
    )  # fmt: skip
    assert result.exit_code == 0, result.output
    assert "simulator speed: <bundled paper>" in result.stdout
    assert "sweep throughput" not in result.stdout  # --sweep-runs 0: not measured
    assert "qp2: PIQP / closed form = " in result.stdout


def test_bench_analyze_reports_the_cost_of_analysing_a_tiny_log(tmp_path: Path) -> None:
    kept = tmp_path / "ring3.mcap"
    result = _invoke(
        "bench", "analyze", "-n", "3", "--duration", "0.5", "--keep", str(kept), "--json"
    )
    assert result.exit_code == 0, result.output
    cost = json.loads(result.stdout)
    assert cost["log"] == str(kept) and cost["log_bytes"] == kept.stat().st_size > 0
    assert cost["robots"] == 3 and cost["duration_s"] == pytest.approx(0.5)
    assert cost["ticks"] > 0 and cost["link_messages"] > 0
    assert cost["build_wall_s"] > 0
    assert cost["wall_s"] > 0 and cost["cpu_s"] > 0 and cost["peak_rss_mb"] > 0
    again = _invoke("bench", "analyze", "--log", str(kept))  # an existing log, as text
    assert again.exit_code == 0, again.output
    assert "delayfleet analyze --json: " in again.stdout and "peak RSS" in again.stdout
    assert _invoke("bench", "analyze", "--log", str(kept), "--keep", str(kept)).exit_code == 2
    assert _invoke("bench", "analyze", "--log", str(tmp_path / "none.mcap")).exit_code == 2


def test_bench_rejects_bad_counts() -> None:
    assert _invoke("bench", "sim", "--repeat", "0").exit_code == 2
    with pytest.raises(ValueError, match="problems must be >= 1"):
        bench.bench_sim(problems=0)


# ----------------------------------------------------------------------------- unknown options


def _commands(group: Any, prefix: tuple[str, ...] = ()) -> Iterator[tuple[str, ...]]:
    """Every leaf command path of a (Typer's own, vendored) click group."""
    for name, cmd in sorted(group.commands.items()):
        if hasattr(cmd, "commands"):
            yield from _commands(cmd, (*prefix, name))
        else:
            yield (*prefix, name)


ALL_COMMANDS = sorted(_commands(typer.main.get_group(app)))


def test_the_core_commands_are_there() -> None:
    assert {("validate",), ("sim",), ("bench", "sim")} <= set(ALL_COMMANDS)


@pytest.mark.parametrize("command", ALL_COMMANDS, ids=" ".join)
def test_every_command_rejects_an_unknown_option(command: tuple[str, ...]) -> None:
    result = _invoke(*command, "--no-such-option", "1")
    assert result.exit_code == 2
    assert "No such option: --no-such-option" in result.output


@pytest.mark.parametrize("command", ALL_COMMANDS, ids=" ".join)
def test_help_shows_no_type_on_plain_flags(command: tuple[str, ...]) -> None:
    result = runner.invoke(app, [*command, "--help"], env={"COLUMNS": "200"})
    assert result.exit_code == 0, result.output
    assert "--help" in result.stdout
    assert "<bool>" not in result.stdout


def test_the_root_help_shows_no_type_on_its_flag() -> None:
    result = runner.invoke(app, ["--help"], env={"COLUMNS": "200"})
    assert result.exit_code == 0 and "--help" in result.stdout
    assert "<bool>" not in result.stdout


@pytest.mark.parametrize("command", ALL_COMMANDS, ids=" ".join)
def test_each_paragraph_of_a_commands_help_is_one_line_in_a_wide_terminal(
    command: tuple[str, ...],
) -> None:
    """Rich keeps a docstring's line breaks: a paragraph wrapped in the source would break
    mid-sentence at any other width. Here every paragraph must come out whole."""
    cmd: Any = typer.main.get_group(app)
    for name in command:
        cmd = cmd.commands[name]
    paragraphs = [" ".join(p.split()) for p in (cmd.help or "").split("\n\n") if p.strip()]
    assert paragraphs, command
    result = runner.invoke(app, [*command, "--help"], env={"COLUMNS": "2000"})
    assert result.exit_code == 0, result.output
    lines = {line.strip() for line in result.stdout.splitlines()}
    for para in paragraphs:
        assert para in lines, (command, para)


def test_reflow_joins_the_lines_of_a_paragraph_and_keeps_list_items() -> None:
    from delayfleet.launch.cli import reflow

    text = "First line\n  goes on.\n\nItems:\n- one\n  more\n- two"
    assert reflow(text) == "First line goes on.\n\nItems:\n- one more\n- two"


def _help_texts(cmd: Any, path: tuple[str, ...] = ()) -> Iterator[tuple[str, str]]:
    """(where, text) of the help of a command, of each of its parameters, and so on down."""
    yield " ".join(path) or "delayfleet", cmd.help or ""
    for param in cmd.params:
        yield f"{' '.join(path)} {param.name}", getattr(param, "help", None) or ""
    for name, sub in sorted(getattr(cmd, "commands", {}).items()):
        yield from _help_texts(sub, (*path, name))


def test_no_help_text_loses_a_bracket_to_rich_markup() -> None:
    """Help is rich markup: ``[sweep]`` or ``[days]`` is a style tag, and vanishes unless
    written ``\\[sweep]``."""
    texts = dict(_help_texts(typer.main.get_group(app)))
    assert "delayfleet\\[sweep]" in texts["sweep scheduler"]  # the walk reaches options
    for where, text in texts.items():
        assert Text.from_markup(text).plain == text.replace("\\[", "["), where


PUBLIC_MODULES = [
    api,
    scenario_module,
    controller,
    filters,
    law,
    neighbours,
    qp,
    dynamics,
    recorder,
    truth,
    links,
    sim,
    bench,
]


def _public_callables() -> Iterator[tuple[str, Callable[..., Any]]]:
    for module in PUBLIC_MODULES:
        for name in getattr(module, "__all__", []):
            obj = getattr(module, name)
            if inspect.isclass(obj) or inspect.isfunction(obj):
                yield f"{module.__name__}.{name}", obj


def test_no_public_entry_point_swallows_unknown_options() -> None:
    """No public function or class of the core takes **kwargs: a misspelled option can
    only raise, never be ignored."""
    checked = 0
    for name, obj in _public_callables():
        target = obj.__init__ if inspect.isclass(obj) else obj
        if target is object.__init__:
            continue
        params = inspect.signature(target).parameters.values()
        assert all(p.kind is not inspect.Parameter.VAR_KEYWORD for p in params), name
        checked += 1
    assert checked >= 30


def _entry_points() -> list[tuple[str, Callable[[], object]]]:
    sc = hexagon("run.duration_s=0.1")
    z = np.zeros((1, 2))
    bogus: dict[str, Any] = {"colour": 1}
    return [
        ("load_scenario", lambda: scenario_module.load_scenario("hexagon", **bogus)),
        ("parse_scenario", lambda: scenario_module.parse_scenario({}, **bogus)),
        ("apply_overrides", lambda: scenario_module.apply_overrides({}, [], **bogus)),
        ("simulate", lambda: sim.simulate(sc, **bogus)),
        ("Recorder", lambda: recorder.Recorder(io.BytesIO(), **bogus)),
        ("PiqpSolver", lambda: qp.PiqpSolver(**bogus)),
        ("Controller.for_scenario", lambda: controller.Controller.for_scenario(sc, **bogus)),
        (
            "solve_passivity",
            lambda: filters.solve_passivity(
                "qp2",
                np.zeros(2),
                np.zeros(2),
                0.0,
                damping=0.5,
                alpha=1.0,
                kappa=1.0,
                period_s=0.02,
                energy_max=0.02,
                speed_limit=0.2,
                solver=None,
                **bogus,
            ),
        ),
        ("qp_closed_form", lambda: filters.qp_closed_form(z[0], z[0], 0, 1, 0, 1, True, **bogus)),
        ("step", lambda: dynamics.step(z, z, z, np.zeros(1), 0.1, **bogus)),
        ("nominal_input", lambda: law.nominal_input(z[0], z, np.ones(1), 1.0, **bogus)),
        ("build_links", lambda: links.build_links(sc, **bogus)),
        ("LinkModel", lambda: links.LinkModel(sc.netem.default, 0, 0, 1, **bogus)),
        ("bench_sim", lambda: bench.bench_sim(**bogus)),
    ]


@pytest.mark.parametrize(("name", "call"), _entry_points(), ids=[n for n, _ in _entry_points()])
def test_public_entry_points_raise_on_an_unknown_option(
    name: str, call: Callable[[], object]
) -> None:
    with pytest.raises(TypeError, match="colour"):
        call()


def test_user_text_is_printed_literally_never_as_markup() -> None:
    """A value with rich markup in it ("[/", "[ms]") must neither crash the CLI nor vanish."""
    res = _invoke("validate", "--set", "run.name=[/bold]x[ms]")
    assert res.exit_code == 2, res.output
    assert "[/bold]x[ms]" in res.output
    assert "MarkupError" not in res.output and "Traceback" not in res.output


def test_the_sweep_throughput_table_gives_per_worker_and_the_ratio_to_one_run() -> None:
    speeds = [bench.SimSpeed("dtcbf", "closed_form", 60.0, (2.0,), 18000, None)]
    sweep = [
        bench.SweepThroughput(1, 1, 4, 240.0, 10.0),
        bench.SweepThroughput(2, 2, 4, 240.0, 5.0),
    ]
    times = [
        bench.SolveTimes(f"{m} {b}", np.array([1.0, 2.0]))
        for m in ("qp1", "qp2")
        for b in ("piqp", "closed form")
    ]
    text = bench.format_bench(bench.BenchReport("<x>", 1, speeds, times, 2, sweep))
    assert "4 runs (seeds 0-3)" in text and "one run in this process: 30.0 sim s / wall s" in text
    rows = [line.split() for line in text.splitlines()[-2:]]
    # workers, processes, wall, sim s / wall s, per worker, / one run
    assert rows == [
        ["1", "1", "10.00s", "24.0", "24.0", "0.80"],
        ["2", "2", "5.00s", "48.0", "24.0", "1.60"],
    ]


def test_the_command_for_a_remote_robot_names_an_address_it_can_reach() -> None:
    """With the router on every address (0.0.0.0, [::]) the command printed for a remote
    robot says HOST (a trial ran it as printed, with 127.0.0.1, from another host: 'cannot
    connect'); an address given is kept; without --listen, local roles' endpoint."""
    from delayfleet.launch.fleet import _remote_endpoint

    local = "tls/127.0.0.1:7447"
    assert _remote_endpoint("tls/0.0.0.0:7447", local) == "tls/HOST:7447"
    assert _remote_endpoint("tcp/[::]:7447", "tcp/[::1]:7447") == "tcp/HOST:7447"
    assert _remote_endpoint("tls/198.51.100.1:7447", "tls/198.51.100.1:7447") == (
        "tls/198.51.100.1:7447"
    )
    assert _remote_endpoint(None, "tcp/127.0.0.1:40001") == "tcp/127.0.0.1:40001"
    # the whole host, not a substring of it; every spelling of the IPv6 wildcard
    assert _remote_endpoint("tcp/10.0.0.0:7447", "tcp/10.0.0.0:7447") == "tcp/10.0.0.0:7447"
    assert _remote_endpoint("tcp/[::0]:7447", "x") == "tcp/HOST:7447"
    from delayfleet.bus import with_host

    loopback = {"0.0.0.0": "127.0.0.1", "[::]": "[::1]"}
    assert with_host("tcp/10.0.0.0:7447", loopback) == "tcp/10.0.0.0:7447"  # was 1127.0.0.1
    assert with_host("tls/0.0.0.0:7447", loopback) == "tls/127.0.0.1:7447"
    assert with_host("tcp/[0:0:0:0:0:0:0:0]:7447", loopback) == "tcp/[::1]:7447"


def test_a_remote_role_is_lost_when_its_last_token_of_the_run_is_gone_long_enough() -> None:
    """Per token, not per role: a stray second token under agent/5 that goes leaves the
    real one alive (a review got robot 5 declared lost that way); a token back within the
    grace is a stall survived; one gone in the run's last grace and not back by its end is
    lost too (it could never be counted before the end); each loss once."""
    from delayfleet.launch.fleet import Tokens

    s = 1_000_000_000
    t = Tokens({"agent/5", "agent/4"})
    t.put("agent/5", "alive/agent/5/good")
    t.put("agent/4", "alive/agent/4/good")
    assert t.delete("agent/5", "alive/agent/5/stray", 1 * s)  # not one it holds: still alive
    assert t.lost(30 * s, 2.0) == []
    assert not t.delete("agent/5", "alive/agent/5/good", 10 * s)  # its last: gone from 10 s
    assert t.lost(11 * s, 2.0) == []  # within the grace
    t.put("agent/5", "alive/agent/5/good")  # back: a stall
    assert t.lost(20 * s, 2.0) == []
    t.delete("agent/5", "alive/agent/5/good", 20 * s)
    assert t.lost(22 * s + 100_000_000, 2.0) == [("agent/5", 20 * s, 2.1)]
    assert t.lost(40 * s, 2.0) == []  # once
    t.delete("agent/4", "alive/agent/4/good", 29 * s)  # in the last grace of a 30 s run
    assert t.lost(30 * s, 2.0) == []
    assert t.lost(30 * s, 2.0, before_ns=28 * s) == []  # at the end, as its agent leaves
    assert t.lost(30 * s, 2.0, before_ns=29_500_000_000) == [("agent/4", 29 * s, 1.0)]


def test_sim_shows_progress_as_plain_lines_when_stderr_is_not_a_terminal(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A batch job's log (``2> file``) got nothing from a long sim until its end; it now
    gets a line every LINE_EVERY_S of wall time (here 0: every progress call, about every
    0.2 s), and none with --quiet."""
    import delayfleet.launch.cli as cli

    monkeypatch.setattr(cli, "LINE_EVERY_S", 0.0)
    args = ["sim", "--set", "run.duration_s=6", "--set", "control.solver=closed_form"]
    res = runner.invoke(app, [*args, "--out", str(tmp_path / "a.mcap")])
    assert res.exit_code == 0, res.output
    lines = [x for x in res.stderr.splitlines() if " s simulated, " in x]
    assert lines and all(x.startswith("hexagon: ") for x in lines)
    done = [float(x.split(": ")[1].split("/")[0]) for x in lines]
    assert done == sorted(done) and done[-1] == 6.0  # the end, from simulate's last call
    quiet = runner.invoke(app, [*args, "--out", str(tmp_path / "b.mcap"), "-q"])
    assert quiet.exit_code == 0 and " s simulated, " not in quiet.stderr
