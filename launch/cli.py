"""The ``delayfleet`` command line (Typer). Parsing happens here and nowhere else."""

from __future__ import annotations

import contextlib
import datetime as _dt
import sys
import time
import traceback
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Annotated

import typer
import typer._click as click
from rich.console import Console
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn
from rich.text import Text
from typer.core import TyperGroup, TyperOption

from delayfleet.errors import DelayfleetError, LogError, StartError
from delayfleet.scenario import Scenario, bundled_scenarios, load_scenario

__all__ = ["app", "main"]


def reflow(text: str) -> str:
    """A docstring's paragraphs each on one line (rich help keeps a docstring's line
    breaks, so a paragraph wrapped at 88 columns in the source broke mid-sentence in a
    terminal of any other width); list items (``- ``) keep their own lines."""
    paragraphs = []
    for para in text.split("\n\n"):
        lines: list[str] = []
        for line in para.strip().splitlines():
            line = line.strip()
            if lines and not line.startswith("- "):
                lines[-1] += " " + line
            else:
                lines.append(line)
        paragraphs.append("\n".join(lines))
    return "\n\n".join(paragraphs)


class _Group(TyperGroup):
    """Help without a type on plain flags (``--quiet``, not ``--quiet <bool>``), and each
    paragraph of a command's help reflowed to the terminal (:func:`reflow`)."""

    def get_command(self, ctx: click.Context, cmd_name: str) -> click.Command | None:
        cmd = super().get_command(ctx, cmd_name)
        if cmd is not None:
            if cmd.help:
                cmd.help = reflow(cmd.help)
            _plain_flags(cmd.get_params(ctx))
        return cmd

    def get_params(self, ctx: click.Context) -> list[click.Parameter]:
        return _plain_flags(super().get_params(ctx))  # the group's own --help


def _plain_flags(params: list[click.Parameter]) -> list[click.Parameter]:
    """No metavar on boolean flags (the --help option too)."""
    for p in params:
        if isinstance(p, TyperOption) and p.is_bool_flag and p.metavar is None:
            p.metavar = ""
    return params


app = typer.Typer(
    cls=_Group,
    name="delayfleet",
    help="Does this decentralized controller survive real communication latency? "
    "Simulate or run a robot fleet over an emulated network, record MCAP, analyse it.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)
# markup off: user text and values (paths, stop reasons, scenario values) are printed
# literally; styles are given as Text spans (styled())
err = Console(stderr=True, soft_wrap=True, markup=False, highlight=False)
out = Console(soft_wrap=True, markup=False, highlight=False)


def table_console() -> Console:
    """stdout for tables: a terminal's width, or when stdout is not a terminal (a file, a
    pipe, CI) no limit at all, so that no cell is ever cut to 80 columns."""
    if out.is_terminal:
        return out
    return Console(soft_wrap=True, markup=False, highlight=False, width=1 << 16)


def styled(style: str, head: str, rest: str = "") -> Text:
    """``head`` in ``style`` followed by ``rest``, both literal (never markup)."""
    return Text.assemble((head, style), rest)


ScenarioArg = Annotated[
    str | None,
    typer.Argument(
        help=f"Scenario TOML file, or a bundled name ({', '.join(bundled_scenarios())}); default: hexagon.",
        show_default=False,
    ),
]
SetOpt = Annotated[
    list[str] | None,
    typer.Option(
        "--set",
        help="Override a scenario key: dotted.key=value (repeatable), e.g. control.passivity=dtcbf.",
    ),
]
OutOpt = Annotated[
    Path | None,
    typer.Option(
        "--out",
        "-o",
        help="MCAP log to write (refused if it exists, unless --force); default "
        "logs/<name>-<mode>-<passivity>-<UTC time>.mcap, never an existing name.",
    ),
]
ForceOpt = Annotated[
    bool,
    typer.Option("--force", help="Overwrite the --out file if it exists."),
]


@contextlib.contextmanager
def errors_to_exit() -> Iterator[None]:
    """Turn delayfleet's own errors into a message on stderr and exit code 2."""
    try:
        yield
    except StartError as exc:  # a fleet that could not start: its own exit code
        err.print(styled("bold red", "error: ", str(exc)))
        raise typer.Exit(4) from None
    except DelayfleetError as exc:
        err.print(styled("bold red", "error: ", str(exc)))
        raise typer.Exit(2) from None


def reserve_log(scenario: Scenario, mode: str, out: Path | None, force: bool) -> Path:
    """Create the log file before anything starts: ``out`` (refused if it exists unless
    ``force``), or logs/<name>-<mode>-<passivity>-<UTC timestamp>[-k].mcap, created
    exclusively (two runs started in the same second get two names)."""
    from delayfleet.outputs import reserve_default_log, reserve_file

    if out is not None:
        return reserve_file(out, force=force)
    stamp = _dt.datetime.now(_dt.UTC).strftime("%Y%m%d-%H%M%S")
    return reserve_default_log(
        f"{scenario.run.name}-{mode}-{scenario.control.passivity}-{stamp}", "logs"
    )


@contextlib.contextmanager
def released_on_error(path: Path, recorded: Callable[[], int] | None = None) -> Iterator[None]:
    """Remove the reserved log again if the command fails before writing to it: while it
    is empty, or (``recorded``: how many messages its recorder took) while no message was
    recorded, although the recorder's closing wrote the MCAP header and footer."""
    from delayfleet.outputs import release, release_if_empty

    try:
        yield
    except BaseException:
        if recorded is not None and recorded() == 0:
            release(path)
        release_if_empty(path)
        raise


@app.command()
def validate(
    scenario: ScenarioArg = None,
    set_: SetOpt = None,
    links: Annotated[
        bool,
        typer.Option(
            "--links",
            help="Also print every directed link's drawn delay (as TOML comments): what the "
            "run's seed gives each link, before any message is sent.",
        ),
    ] = False,
) -> None:
    """Check a scenario file and print it fully resolved (every default filled in), or the errors."""
    with errors_to_exit():
        sc = load_scenario(scenario, set_ or [])
        out.print(sc.to_toml(), markup=False, highlight=False, end="")
        if links:
            out.print(link_table(sc), markup=False, highlight=False)
        err.print(
            f"ok: {sc.source} is a valid schema-1 scenario ({sc.robots} robots, {len(sc.formation.edges)} edges)"
        )
        warn_about(sc)


def warn_about(sc: Scenario) -> None:
    """Print what makes a valid scenario unable to do what it seems to ask
    (:mod:`delayfleet.scenario.advice`), one ``warning:`` line each on stderr."""
    from delayfleet.api import scenario_warnings

    for text in scenario_warnings(sc):
        err.print(styled("yellow", "warning: ", text))


def link_table(sc: Scenario) -> str:
    """Every directed link's model as drawn for the run's seed, one TOML comment line each:
    the base delay and the jitter scale (both after ``netem.scale``), the loss, and the
    model's mean delay [ms] (before any FIFO push-back behind an earlier message)."""
    from delayfleet.netem.links import build_links

    lines = [f"# links drawn with run.seed = {sc.run.seed}, netem.scale = {sc.netem.scale:g}:"]
    for (src, dst), m in build_links(sc).items():
        j = m.spec.jitter
        jitter = (
            "no jitter"
            if j.dist == "none"
            else f"{j.dist} jitter, scale {m.scale * j.scale_ms:g} ms (after netem.scale)"
        )
        lines.append(
            f"#   {src} -> {dst}: base {m.base_delay_ms:.2f} ms, {jitter}, loss {m.spec.loss:g}, "
            f"mean {m.mean_delay_ms:.2f} ms, order {m.spec.order}"
        )
    if sc.netem.events:
        lines.append(f"# and {len(sc.netem.events)} scripted network event(s) ([[netem.event]])")
    return "\n".join(lines)


@app.command()
def schema() -> None:
    """Print the JSON Schema (draft 2020-12) of a scenario file, for editors (Taplo, Even Better TOML)."""
    import json

    from delayfleet.scenario import scenario_json_schema

    out.print(json.dumps(scenario_json_schema(), indent=2), markup=False, highlight=False)


@app.command()
def layout(
    scenario: ScenarioArg = None,
    set_: SetOpt = None,
    out_file: Annotated[
        Path | None,
        typer.Option(
            "--out",
            help="Where to write the layout of SCENARIO (default: <run.name>-layout.json in "
            "this folder; refused if it exists).",
        ),
    ] = None,
    force: ForceOpt = False,
) -> None:
    """Print the path of the Foxglove layout shipped for the hexagon; with a SCENARIO (or
    --set), write its layout: 3D scene, edge errors, h, |u_t - u_hat|, link delays."""
    from delayfleet.launch.layout import layout_text, shipped_layout

    with errors_to_exit():
        if out_file is None and scenario is None and not set_:
            out.print(str(shipped_layout()), markup=False, highlight=False)
            return
        from delayfleet.outputs import reserve_file

        sc = load_scenario(scenario, set_ or [])
        target = reserve_file(
            out_file or Path(f"{sc.run.name}-layout.json"),
            force=force,
            what="--out" if out_file is not None else "the layout file (default --out)",
        )
        target.write_text(layout_text(sc), encoding="utf-8")
        err.print(f"layout: {target} (Foxglove: Layouts -> Import from file)")


LiveOpt = Annotated[
    bool,
    typer.Option("--live", help="Serve the run live to Foxglove (WebSocket on 127.0.0.1)."),
]
LivePortOpt = Annotated[
    int,
    typer.Option("--live-port", min=0, max=65535, help="Port of the live view (0: any free one)."),
]


@app.command()
def sim(
    scenario: ScenarioArg = None,
    set_: SetOpt = None,
    out_path: OutOpt = None,
    force: ForceOpt = False,
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="No progress display.")] = False,
    live: LiveOpt = False,
    live_port: LivePortOpt = 8765,
    speed: Annotated[
        float,
        typer.Option("--speed", help="With --live: simulated seconds per second (1 = real time)."),
    ] = 1.0,
) -> None:
    """Run a scenario in the deterministic in-process simulator and write an MCAP log."""
    from delayfleet.launch.signals import (
        DeferredInterrupt,
        interrupt_name,
        sigterm_as_interrupt,
    )
    from delayfleet.launch.sim import SimFailed, SimInterrupted, simulate
    from delayfleet.world.recorder import Recorder

    try:
        with errors_to_exit(), sigterm_as_interrupt():
            if not live and (speed != 1.0 or live_port != 8765):
                raise DelayfleetError("--speed and --live-port need --live")
            sc = load_scenario(scenario, set_ or [])
            warn_about(sc)
            path = reserve_log(sc, "sim", out_path, force)
            interrupted: str | None = None  # the signal's name
            failed: SimFailed | None = None  # a role's code raised (e.g. one's own filter)
            # small chunks flushed every second: even a killed sim leaves a readable log; a
            # Ctrl-C finishes it as an end of run does, with a stop event that says so
            with released_on_error(path):
                rec = Recorder(path, chunk_size=256 << 10, flush_every_s=1.0)
            with (
                DeferredInterrupt() as closing,  # the log's footer is written whole too
                released_on_error(path, lambda: rec.messages),
                rec,
                _progress(sc, quiet) as progress,
            ):
                try:
                    if live:
                        from delayfleet.launch.live import simulate_live

                        result = simulate_live(
                            sc,
                            rec,
                            port=live_port,
                            speed=speed,
                            progress=progress,
                            announce=err.print,
                        )
                    else:
                        result = simulate(sc, rec, progress=progress)
                except SimInterrupted as stop:
                    result, interrupted = stop.result, stop.signal
                except SimFailed as exc:  # the log was finished; its code's traceback first
                    result, failed = exc.result, exc
                    err.print("".join(traceback.format_exception(exc.__cause__)), end="")
            interrupted = interrupted or closing.signal  # one while the log was closed
            verdict = (
                f"interrupted ({interrupted})"
                if interrupted
                else f"FAILED: {failed.detail} at t = {failed.at_s:.3f} s"
                if failed is not None
                else f"diverged: {result.diverged}"
                if result.diverged
                else "completed"
            )
            err.print(
                f"sim {sc.run.name} ({sc.control.passivity}): {verdict}; {result.end_s:.2f} s simulated "
                f"in {result.wall_s:.2f} s ({result.realtime_factor:.1f}x real time), {result.ticks} ticks"
            )
            err.print(f"log: {path}")
            _print_summary(path)
            if interrupted:  # README, "Exit codes"
                raise typer.Exit(130)
            if failed is not None:
                raise typer.Exit(1)
    except KeyboardInterrupt as exc:  # outside the simulation itself (which finishes its
        # log and reports on its own): while loading, or printing the summary
        err.print(f"sim interrupted ({interrupt_name(exc)})")
        raise typer.Exit(130) from None


def _print_summary(path: Path) -> None:
    """Print the analysis summary of a log (after sim and run)."""
    from delayfleet.analysis.report import analyze_log, format_summary

    out.print(format_summary(analyze_log(path)), markup=False, highlight=False)


LINE_EVERY_S = 10.0  # progress when stderr is not a terminal: one plain line this often


@contextlib.contextmanager
def _progress(sc: Scenario, quiet: bool) -> Iterator[Callable[[float], None] | None]:
    """The simulation's progress on stderr: a bar on a terminal; elsewhere (a batch job's
    log, ``2> file``) a plain line every :data:`LINE_EVERY_S` of wall time (a long sim
    with a log printed nothing until its end, and looked hung); none with ``quiet``."""
    if quiet:
        yield None
        return
    if not sys.stderr.isatty():
        start = time.monotonic()
        next_line = [start + LINE_EVERY_S]

        def line(t_s: float) -> None:
            now = time.monotonic()
            if now >= next_line[0]:
                err.print(
                    f"{sc.run.name}: {t_s:.1f}/{sc.run.duration_s:g} s simulated, "
                    f"{now - start:.0f} s wall",
                    highlight=False,
                    markup=False,
                )
                next_line[0] = now + LINE_EVERY_S

        yield line
        return
    with Progress(
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        TextColumn("{task.completed:.1f}/{task.total:.1f} s simulated"),
        TimeElapsedColumn(),
        console=err,
        transient=True,
    ) as bar:
        task = bar.add_task(sc.run.name, total=sc.run.duration_s)

        def update(t_s: float) -> None:
            bar.update(task, completed=t_s)

        yield update


LogArg = Annotated[
    Path,
    typer.Argument(help="MCAP log written by delayfleet (sim or run).", show_default=False),
]
JsonOpt = Annotated[
    bool,
    typer.Option("--json", help="Print JSON only (nothing else on stdout)."),
]


@app.command("analyze")
def analyze_cmd(
    log: LogArg,
    json_: JsonOpt = False,
    plots: Annotated[
        Path | None,
        typer.Option(
            "--plots",
            help="Write the figures (edges, budget, intervention, ...) into this folder, as PNG or --plots-format.",
        ),
    ] = None,
    plots_format: Annotated[
        str,
        typer.Option(
            "--plots-format", help="Figure file format: png, pdf or svg (vector, for papers)."
        ),
    ] = "png",
    dpi: Annotated[
        int, typer.Option("--dpi", min=30, max=1200, help="Resolution of PNG figures.")
    ] = 110,
    movie: Annotated[
        Path | None,
        typer.Option("--movie", help="Render a movie (.gif, or .mp4 with ffmpeg) of the run."),
    ] = None,
    movie_speed: Annotated[
        float, typer.Option("--movie-speed", help="Seconds of run per second of movie.")
    ] = 4.0,
) -> None:
    """Analyse one log: formation error, energy bound, filter and QP, links, timing.

    A log that ends before its summary (a writer killed or still writing, or a copy cut short)
    is read up to its last complete chunk, and the report says so ("recovered").
    """
    from delayfleet.analysis.reader import read_log
    from delayfleet.analysis.report import analyze, format_summary, report_json

    with errors_to_exit():
        from delayfleet.analysis.plots import PLOT_FORMATS
        from delayfleet.errors import OutputError

        if plots_format not in PLOT_FORMATS:
            raise OutputError(f"--plots-format {plots_format!r}: one of {', '.join(PLOT_FORMATS)}")
        if plots is not None:  # a bad folder is said before the work, not after it
            from delayfleet.outputs import prepare_dir

            prepare_dir(plots, what="--plots")
        if movie is not None:  # an impossible movie fails before the log is read
            from delayfleet.analysis.movie import check_movie_path, check_movie_speed

            check_movie_path(movie)
            check_movie_speed(movie_speed)
        data = read_log(log)
        report = analyze(data)
        if data.recovered:
            err.print(styled("yellow", "warning: ", str(data.recovery_note)))
        if plots is not None:
            from delayfleet.analysis.plots import write_plots

            paths = write_plots(data, plots, fmt=plots_format, dpi=dpi)
            report["plots"] = [str(p) for p in paths]
            err.print(
                f"plots: {len(paths)} {plots_format.upper()} files in {plots}", highlight=False
            )
        if movie is not None:
            from delayfleet.analysis.movie import write_movie

            m = write_movie(data, movie, err, speed=movie_speed)
            report["movie"] = str(m.path)
            err.print(f"movie: {m.path}, {m.frames} frames at {m.fps:g} fps", highlight=False)
        if json_:
            typer.echo(report_json(report))
        else:
            out.print(format_summary(report), markup=False, highlight=False)


@app.command("compare")
def compare_cmd(
    logs: Annotated[
        list[Path],
        typer.Argument(help="Two or more MCAP logs (one column each).", show_default=False),
    ],
    json_: Annotated[bool, typer.Option("--json", help="Same as --format json.")] = False,
    fmt: Annotated[
        str,
        typer.Option(
            "--format",
            "-f",
            help="table (rich; full width when stdout is not a terminal), markdown, csv, "
            "or json (the analysis of every log).",
        ),
    ] = "table",
) -> None:
    """Compare logs side by side (e.g. passivity none / qp2 / dtcbf / speed_clip, or sim vs run)."""
    from delayfleet.analysis.compare import (
        FORMATS,
        add_trajectory_gaps,
        compare_csv,
        compare_markdown,
        compare_table,
    )
    from delayfleet.analysis.reader import read_log
    from delayfleet.analysis.report import analyze, report_json

    with errors_to_exit():
        if fmt not in FORMATS:
            raise LogError(f"--format must be one of {', '.join(FORMATS)}; got {fmt!r}")
        if json_ and fmt not in ("table", "json"):
            raise LogError(f"--json and --format {fmt} contradict each other: give one")
        if len(logs) < 2:
            raise LogError(f"compare needs two or more logs, got {len(logs)} (use analyze for one)")
        datas = [read_log(p) for p in logs]
        reports = [analyze(d) for d in datas]
        # logs of the first one's scenario: how far their robots went from its robots
        add_trajectory_gaps([d.truth for d in datas], reports)
        if json_ or fmt == "json":
            typer.echo(report_json(reports))
        elif fmt == "markdown":
            typer.echo(compare_markdown(reports), nl=False)
        elif fmt == "csv":
            typer.echo(compare_csv(reports), nl=False)
        else:
            table_console().print(compare_table(reports))


@app.command("export")
def export_cmd(
    log: LogArg,
    out_dir: Annotated[
        Path,
        typer.Option("--out", "-o", help="Folder for the tables (created; same names replaced)."),
    ],
    fmt: Annotated[
        str, typer.Option("--format", "-f", help="csv, or parquet (needs pyarrow).")
    ] = "csv",
) -> None:
    """Write a log's time series as tables: truth, diagnostics, commands, deliveries, link_events.

    One row per record and robot (or message), units in the column names (t_s, z_x_m,
    u_t_x_m_per_s2, delay_ms, ...), ready for pandas or polars.
    """
    from delayfleet.analysis.export import check_format, write_tables
    from delayfleet.analysis.reader import read_log

    with errors_to_exit():
        check_format(fmt)
        data = read_log(log)
        if data.recovered:  # a log cut short: the tables hold what was recovered, say so
            err.print(styled("yellow", "warning: ", str(data.recovery_note)))
        paths = write_tables(data, out_dir, fmt)  # the folder checked first
        for p in paths:
            typer.echo(str(p))


# the fleet commands (run, agent, world, netem) register themselves on `app`
from delayfleet.launch import cli_fleet as _cli_fleet  # noqa: E402

del _cli_fleet

# sweep and sweep-report register themselves on `app`
from delayfleet.launch import cli_sweep as _cli_sweep  # noqa: E402

del _cli_sweep


bench = typer.Typer(
    cls=_Group,
    help="Measure this machine: simulator speed and filter solve times (bench sim), real "
    "fleets (bench fleet), the analysis of a large log (bench analyze).",
    no_args_is_help=True,
)
app.add_typer(bench, name="bench")


@bench.command("sim")
def bench_sim_cmd(
    scenario: ScenarioArg = None,
    set_: SetOpt = None,
    repeat: Annotated[
        int, typer.Option("--repeat", "-n", min=1, help="Simulator runs per variant (median).")
    ] = 1,
    problems: Annotated[
        int, typer.Option("--problems", min=1, help="Random filter problems to time.")
    ] = 2000,
    seed: Annotated[int, typer.Option("--seed", min=0, help="Seed of the problem set.")] = 0,
    sweep_runs: Annotated[
        int,
        typer.Option(
            "--sweep-runs",
            min=0,
            help="Runs of the sweep throughput (dtcbf, closed form) with 1 and with --workers "
            "local worker processes; 0: not measured.",
        ),
    ] = 4,
    workers: Annotated[
        int | None,
        typer.Option(
            "--workers", min=1, help="Worker processes of the sweep throughput \\[all cores]."
        ),
    ] = None,
    json_: JsonOpt = False,
) -> None:
    """Simulator speed per passivity mode, filter solve times (PIQP vs closed forms), and
    the sweep's throughput.

    Prints simulated seconds per wall-clock second of the scenario (default: hexagon) for
    every passivity mode, p50/p90/p99/max solve times in microseconds of qp1/qp2 on PIQP and
    in closed form, and of dtcbf, on one random problem set, with the ratio; and the
    simulated seconds per wall second of --sweep-runs runs over 1 and K worker processes
    (as `delayfleet sweep` runs them), next to the one-run figure.
    """
    import os

    from delayfleet.launch.bench import bench_sim, format_bench

    k = workers or len(os.sched_getaffinity(0))
    with errors_to_exit():
        report = bench_sim(
            scenario,
            set_ or [],
            repeat=repeat,
            problems=problems,
            seed=seed,
            sweep_runs=sweep_runs,
            workers=sorted({1, k}),
        )
        if json_:
            import json

            typer.echo(json.dumps(report.to_dict(), indent=2))
        else:
            out.print(format_bench(report), markup=False, highlight=False)


@bench.command("fleet")
def bench_fleet_cmd(
    sizes: Annotated[
        list[int] | None,
        typer.Option(
            "--size", "-n", min=2, help="Fleet sizes to run (repeatable); default 6 12 24 48."
        ),
    ] = None,
    duration: Annotated[float, typer.Option("--duration", min=1.0, help="Seconds per run.")] = 15.0,
    agent_nice: Annotated[
        int, typer.Option("--agent-nice", min=0, max=19, help="Niceness added to agent processes.")
    ] = 0,
    no_floor: Annotated[
        bool, typer.Option("--no-floor", help="Skip the zero-delay hexagon run.")
    ] = False,
    live: Annotated[
        bool,
        typer.Option("--live", help="Serve the live view during each run (as `run --live`)."),
    ] = False,
    repeat: Annotated[
        int,
        typer.Option(
            "--repeat", min=1, help="Rounds of every fleet; the summary gives median and range."
        ),
    ] = 1,
    rate: Annotated[
        float, typer.Option("--rate", min=1.0, max=1000.0, help="Control rate of every robot [Hz].")
    ] = 50.0,
    json_: JsonOpt = False,
) -> None:
    """Real fleets on this machine: tick lateness, solve time, relay error, latency floor, CPU and memory.

    First a zero-delay run of the hexagon (the latency floor from an agent's publish to
    the delivery at its neighbour), then rings of growing size (each robot linked to its 3
    nearest on each side, delays U[0, 100] ms, qp2 on PIQP). Every figure is a
    distribution from one run; with --repeat, a closing table gives the median and the
    range over the rounds. Nothing is compared with a fixed threshold.
    """
    from delayfleet.launch.bench_fleet import (
        bench_fleet,
        format_fleet_row,
        format_summary,
        summarize,
    )

    with errors_to_exit():

        def show(r: dict[str, object]) -> None:
            if not json_:
                out.print(format_fleet_row(r), markup=False, highlight=False)

        results = bench_fleet(
            sizes or [6, 12, 24, 48],
            duration,
            report=show,
            agent_nice=agent_nice,
            floor=not no_floor,
            live=live,
            repeat=repeat,
            rate_hz=rate,
        )
        summary = summarize(results)
        if json_:
            import json

            typer.echo(json.dumps({"runs": results, "summary": summary}, indent=2))
        else:
            out.print(format_summary(summary), markup=False, highlight=False)


@bench.command("analyze")
def bench_analyze_cmd(
    robots: Annotated[
        int, typer.Option("--robots", "-n", min=2, help="Robots of the simulated ring.")
    ] = 6,
    duration: Annotated[
        float, typer.Option("--duration", min=0.1, help="Simulated seconds of the log.")
    ] = 60.0,
    log: Annotated[
        Path | None,
        typer.Option("--log", help="Analyse this log instead of simulating one."),
    ] = None,
    keep: Annotated[
        Path | None,
        typer.Option("--keep", help="Write the simulated log here and keep it (not with --log)."),
    ] = None,
    force: Annotated[
        bool, typer.Option("--force", help="Overwrite the --keep file if it exists.")
    ] = False,
    json_: JsonOpt = False,
) -> None:
    """What `delayfleet analyze LOG --json` costs: wall time, CPU time and peak memory.

    Simulates a ring of ROBOTS (the scenario of `bench fleet`: 6 links per robot, delays
    U[0, 100] ms, qp2 on PIQP) for DURATION seconds into a temporary log (or --keep FILE),
    or takes --log FILE, then runs the analysis in a child process and reports its wall
    seconds, CPU seconds and peak resident memory. One run: figures, not thresholds.
    """
    from delayfleet.launch.bench import bench_analyze, format_analyze_cost

    with errors_to_exit():
        if log is not None and keep is not None:
            raise DelayfleetError("--keep writes a simulated log: not with --log")
        if log is not None and not log.is_file():
            raise LogError(f"{log}: no such file")
        if keep is not None:
            from delayfleet.outputs import reserve_file

            reserve_file(keep, force=force, what="--keep")
        cost = bench_analyze(robots, duration, log=log, keep=keep)
        if json_:
            import json

            typer.echo(json.dumps(cost.to_dict(), indent=2))
        else:
            out.print(format_analyze_cost(cost), markup=False, highlight=False)


def main() -> None:
    """Console-script entry point."""
    app()


if __name__ == "__main__":
    main()
