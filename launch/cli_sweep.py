"""Sweep commands of the CLI: ``sweep`` (every grid point x seed in the simulator) and
``sweep-report`` (read a sweep's table back: intervals, delay margins, figures).

Registered on the app of :mod:`delayfleet.launch.cli` (imported at its end).
"""

from __future__ import annotations

import contextlib
import json
from pathlib import Path
from typing import Annotated

import typer

from delayfleet.errors import DelayfleetError
from delayfleet.launch.cli import (
    ScenarioArg,
    SetOpt,
    app,
    err,
    errors_to_exit,
    out,
    styled,
)


def _remove_empty(folders: list[Path]) -> None:
    """Remove each of ``folders`` (innermost first) that is empty: the folders a sweep
    made, whose workers' logs of runs cut short were removed (a first run's log folder
    appears before any run finished)."""
    for d in folders:
        with contextlib.suppress(OSError):  # not empty (or never made): kept
            d.rmdir()


@app.command("sweep")
def sweep_cmd(
    scenario: ScenarioArg = None,
    grid: Annotated[
        list[str] | None,
        typer.Option(
            "--grid",
            help="A grid axis KEY=V1,V2,... (repeatable; values read as TOML like --set), "
            "e.g. control.passivity=qp2,dtcbf or netem.scale=0.5,1,2.",
        ),
    ] = None,
    seeds: Annotated[
        int,
        typer.Option(
            "--seeds",
            min=1,
            help="Seeds per grid point: run.seed = S..S+N-1, S the scenario's run.seed "
            "(0 in the bundled scenarios; --set run.seed=5 --seeds 5: seeds 5..9).",
        ),
    ] = 1,
    workers: Annotated[
        int | None,
        typer.Option("--workers", min=1, help="Local worker processes; default: one per core."),
    ] = None,
    scheduler: Annotated[
        str | None,
        typer.Option(
            "--scheduler",
            # rich markup: "\\[" is a literal bracket ("[sweep]" alone would be a style tag)
            help="Address of an existing Dask distributed scheduler (tcp://host:8786) to run "
            "on instead of local processes (pip install 'delayfleet\\[sweep]').",
        ),
    ] = None,
    out_dir: Annotated[
        Path,
        typer.Option("--out", "-o", help="Sweep folder (resumable: same arguments, same folder)."),
    ] = Path("logs/sweep"),
    set_: SetOpt = None,
    keep_logs: Annotated[
        bool, typer.Option("--keep-logs", help="Also write every run's MCAP log to OUT/logs/.")
    ] = False,
) -> None:
    """Run every grid point x seed in the simulator, in parallel; record one table of results.

    Resumable: started again with the same arguments and --out, it skips the runs already
    done. Writes OUT/results.csv (and results.parquet when pyarrow is installed), then
    prints the report (`delayfleet sweep-report OUT`).
    """
    from delayfleet.launch.signals import interrupt_name, sigterm_as_interrupt
    from delayfleet.launch.sweep import plan_sweep, run_sweep
    from delayfleet.outputs import check_dir

    with errors_to_exit():
        plan = plan_sweep(
            scenario, grid or [], seeds, set_ or [], out_dir / "logs" if keep_logs else None
        )
        check_dir(out_dir, what="--out")  # before the plan is announced (run_sweep checks too)
        for text in plan.warnings:  # every grid point's, each once
            err.print(styled("yellow", "warning: ", text))
        where = (
            f"Dask scheduler {scheduler}"
            if scheduler
            else _count(workers, "local worker")
            if workers
            else "all local workers"
        )
        points = len(plan.tasks) // seeds
        err.print(
            f"sweep: {_count(len(plan.tasks), 'run')} ({_count(points, 'point')} x "
            f"{_count(seeds, 'seed')}) on {where}"
        )
        # by this sweep: its folder and the ones above it that it makes, innermost first
        made = [d for d in (out_dir / "logs", out_dir, *out_dir.parents) if not d.exists()]
        try:
            with sigterm_as_interrupt():  # timeout(1), batch schedulers: as Ctrl-C
                counts = run_sweep(plan, out_dir, workers=workers, scheduler=scheduler)
        except KeyboardInterrupt as exc:
            _remove_empty(made)
            if not out_dir.exists() or not any(out_dir.iterdir()):  # no run finished, nor
                # one before (a resumed sweep's folder holds its rows), nor kept a log
                err.print(
                    f"sweep interrupted ({interrupt_name(exc)}) before any run finished: "
                    "nothing was kept"
                )
            else:
                err.print(
                    f"sweep interrupted ({interrupt_name(exc)}): what finished is in "
                    f"{out_dir} (run again to resume)"
                )
            raise typer.Exit(130) from None
        err.print(
            f"sweep: {counts['ran']} ran, {counts['skipped']} already done, "
            f"{counts['failed']} failed; table: {out_dir / 'results.csv'}"
        )
        _report(out_dir, out_dir, json_=False)
        if counts["failed"]:
            raise typer.Exit(1)


def _count(n: int, noun: str) -> str:
    """``1 seed``, ``2 seeds``."""
    return f"{n} {noun}" if n == 1 else f"{n} {noun}s"


def _report(folder: Path, plots: Path | None, *, json_: bool) -> None:
    from delayfleet.analysis.sweep import (
        format_sweep_report,
        no_figure_reason,
        report_dict,
        summarize,
        write_sweep_plots,
    )
    from delayfleet.launch.sweep import missing_runs, planned_points, read_results
    from delayfleet.outputs import check_dir

    if folder.exists() and not folder.is_dir():
        raise DelayfleetError(f"{folder} is a file: give the sweep's folder (sweep --out)")
    if plots is not None:  # before the table: one message, nothing half done
        check_dir(plots, what="--plots")
    axes, rows = read_results(folder)
    for text in missing_runs(folder, rows):
        err.print(styled("yellow", "warning: ", text))
    points = summarize(axes, rows, planned_points(folder, axes))
    if json_:
        typer.echo(json.dumps(report_dict(axes, points), indent=2, allow_nan=False))
    else:
        out.print(format_sweep_report(axes, points), markup=False, highlight=False)
    if plots is not None:
        written = write_sweep_plots(axes, points, plots)
        for path in written:
            err.print(f"figure: {path}")
        if not written:
            err.print(no_figure_reason(axes), highlight=False)


@app.command("sweep-report")
def sweep_report_cmd(
    folder: Annotated[Path, typer.Argument(help="A sweep folder (delayfleet sweep --out).")],
    plots: Annotated[
        Path | None,
        typer.Option("--plots", help="Folder for the PNG figures; default: the sweep folder."),
    ] = None,
    no_plots: Annotated[bool, typer.Option("--no-plots", help="Write no figures.")] = False,
    json_: Annotated[
        bool, typer.Option("--json", help="Print the report as one JSON object.")
    ] = False,
) -> None:
    """The report of a sweep: per grid point P(converge) and P(diverge) with Wilson 95 %
    intervals, median time to converge, energy excess, the share that kept the bound, the
    median min distance and (with robot.radius_m) P(collision); the delay margin of each
    filter; delay_margin.png and (two-axis grids) heatmap.png."""
    with errors_to_exit():
        if no_plots and plots is not None:
            raise DelayfleetError(f"--plots {plots} and --no-plots contradict each other: give one")
        _report(folder, None if no_plots else (plots or folder), json_=json_)
