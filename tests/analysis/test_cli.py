"""`delayfleet analyze` and `delayfleet compare` on short real simulations (CliRunner)."""

from __future__ import annotations

import io
import json
import re
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from mcap.exceptions import McapError
from mcap.reader import make_reader
from typer.testing import CliRunner

from delayfleet.launch.cli import app
from delayfleet.launch.sim import simulate
from delayfleet.scenario import load_scenario
from delayfleet.world.recorder import Recorder

from .conftest import T0_NS, to_bytes, write_triangle

runner = CliRunner()


def analyze_json(*args: str) -> dict[str, Any]:
    res = runner.invoke(app, ["analyze", *args, "--json"])
    assert res.exit_code == 0, res.output
    report = json.loads(res.stdout)  # exactly one JSON object, nothing else on stdout
    assert isinstance(report, dict)
    return report


@pytest.mark.parametrize("passivity", ["qp2", "dtcbf"])
def test_analyze_json_of_a_real_sim(sim_logs: dict[str, Path], passivity: str) -> None:
    r = analyze_json(str(sim_logs[passivity]))
    for key in ("run", "formation", "passivity", "qp", "filter", "timing", "links", "messages"):
        assert key in r
    run = r["run"]
    assert {k: run[k] for k in ("name", "mode", "passivity", "robots", "seed")} == {
        "name": "hexagon",
        "mode": "sim",
        "passivity": passivity,
        "robots": 6,
        "seed": 0,
    }
    assert run["duration_s"] == pytest.approx(5.0)
    form = r["formation"]
    assert set(form) >= {
        "final_rms_error_m",
        "tail_max_abs_error_m",
        "converged",
        "time_to_converge_s",
        "diverged",
    }
    # 5 s is far too short for the hexagon to form (it takes about 23 s), but it is bounded
    assert form["diverged"] is False
    assert form["converged"] is False
    assert 0.01 < form["tail_max_abs_error_m"] < 3.0
    qp = r["qp"]
    assert qp["solves"] == 6 * 250  # 50 Hz for 5 s, six robots
    assert qp["failures"] == 0
    assert 0 < qp["solve_time_us"]["p50"] <= qp["solve_time_us"]["p99"]
    # the thread's CPU time in the filter: measured on every tick, positive
    assert qp["solve_cpu_us"]["p50"] > 0 and qp["solve_cpu_us"]["mean"] > 0
    pas = r["passivity"]
    assert pas["h0"] == 0.02
    if passivity == "dtcbf":  # the sampled-data-exact filter keeps the bound ...
        assert pas["bound_held"] is True
        assert pas["energy_excess_max"] <= 0.0
        assert pas["h_min"] >= 0.0
    else:  # ... the paper's QP leaks energy in sampled data, and the report shows it
        assert pas["bound_held"] is False
        assert pas["energy_excess_max"] > 0.0
        assert pas["h_min"] < 0.0
    links = r["links"]
    assert len(links) == 30  # K6, both directions
    l01 = next(x for x in links if (x["from"], x["to"]) == (0, 1))
    assert l01["configured_mean_ms"] == 120.0  # the scenario's override of link 0 -> 1
    for link in links:  # no jitter: every message is delayed by exactly the base delay
        assert link["measured_mean_ms"] == pytest.approx(link["configured_mean_ms"], abs=1e-5)
        assert link["sent"] == 250
        assert link["lost"] == 0
        assert link["sent"] - 17 <= link["delivered"] <= link["sent"]  # <= 333 ms in flight
    # the simulator's ticks come exactly on time, with exact odometry (the defaults)
    zero = {"mean": 0.0, "p50": 0.0, "p99": 0.0, "max": 0.0}
    assert r["timing"] == {
        "tick_late_ms": zero,
        "missed_ticks": 0,
        "blind_ticks": None,
        "odom_age_ms": zero,
    }
    assert r["recovered"] is False


def test_analyze_prints_a_readable_summary(sim_logs: dict[str, Path]) -> None:
    res = runner.invoke(app, ["analyze", str(sim_logs["dtcbf"])])
    assert res.exit_code == 0, res.output
    out = res.stdout
    assert out.startswith("hexagon [sim, passivity=dtcbf]  6 robots, 15 edges, 5.00 s")
    assert "energy bound H_i <= H_i(t0) + h0 held" in out
    assert "9000" not in out and "1500 ticks, 0 failures" in out
    assert "30 directed (delivery)" in out  # measured at the receiving agents, as in a fleet
    # ticks on a virtual clock are on time by construction: no measured "0.00 ms"
    assert (
        "\n  timing     virtual clock (exact ticks: none late, none missed); odometry exact\n"
        in out
    )
    assert "tick lateness" not in out


# The figures' sizes in analysis/plots.py [inches]: a PNG is that times the dpi asked.
FIGURE_INCHES = {
    "budget": (8, 4),
    "edges": (8, 6.5),
    "energy": (8, 4),
    "intervention": (8, 4),
    "trajectories": (8, 6),
}


def test_analyze_plots_writes_non_empty_pngs_at_the_dpi_asked(
    sim_logs: dict[str, Path], tmp_path: Path
) -> None:
    import matplotlib.image

    out = tmp_path / "figs"
    r = analyze_json(str(sim_logs["qp2"]), "--plots", str(out), "--dpi", "50")
    names = sorted(p.name for p in out.iterdir())
    assert names == [f"{n}.png" for n in sorted(FIGURE_INCHES)]
    assert sorted(Path(p).name for p in r["plots"]) == names
    for name, (w, h) in FIGURE_INCHES.items():
        data = (out / f"{name}.png").read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n"
        img = matplotlib.image.imread(out / f"{name}.png")
        assert img.shape[:2] == (round(h * 50), round(w * 50)), name
        assert img[..., :3].std() > 0.05  # not a blank canvas


def test_analyze_plots_in_vector_formats(sim_logs: dict[str, Path], tmp_path: Path) -> None:
    import xml.etree.ElementTree as ET

    svg = tmp_path / "svg"
    r = analyze_json(str(sim_logs["qp2"]), "--plots", str(svg), "--plots-format", "svg")
    assert sorted(Path(p).name for p in r["plots"]) == [f"{n}.svg" for n in sorted(FIGURE_INCHES)]
    for p in svg.iterdir():
        assert ET.parse(p).getroot().tag.endswith("svg")
    pdf = tmp_path / "pdf"
    analyze_json(str(sim_logs["qp2"]), "--plots", str(pdf), "--plots-format", "pdf")
    pdfs = list(pdf.iterdir())
    assert len(pdfs) == len(FIGURE_INCHES) and all(p.read_bytes()[:5] == b"%PDF-" for p in pdfs)
    bad = runner.invoke(app, ["analyze", str(sim_logs["qp2"]), "--plots-format", "gif"])
    assert bad.exit_code == 2 and "one of png, pdf, svg" in bad.output


def test_many_edges_get_colours_that_never_repeat() -> None:
    from delayfleet.analysis.plots import _colours

    for n in (6, 15, 20, 66):
        cols = _colours(n)
        assert len({tuple(round(c, 3) for c in col) for col in cols}) == n


def test_compare_json_and_table(sim_logs: dict[str, Path]) -> None:
    logs = [str(sim_logs["qp2"]), str(sim_logs["dtcbf"])]
    res = runner.invoke(app, ["compare", *logs, "--json"])
    assert res.exit_code == 0, res.output
    reports = json.loads(res.stdout)
    assert [x["run"]["passivity"] for x in reports] == ["qp2", "dtcbf"]
    assert [x["passivity"]["bound_held"] for x in reports] == [False, True]
    res = runner.invoke(app, ["compare", *logs], env={"COLUMNS": "160"})
    assert res.exit_code == 0, res.output
    assert "hexagon/sim/qp2" in res.stdout and "hexagon/sim/dtcbf" in res.stdout
    bound = next(line for line in res.stdout.splitlines() if "energy bound held" in line)
    cells = [c.strip() for c in re.split(r"[│|]", bound) if c.strip()]
    assert cells == ["energy bound held", "no", "yes"]
    assert "duration [s]" in res.stdout  # units are text, not rich markup


def test_analyze_recovers_a_killed_log(tmp_path: Path) -> None:
    # small chunks, as the fleet's recorder flushes often: a cut loses only the open chunk
    sc = load_scenario(None, ["run.duration_s=5", "control.passivity=dtcbf"])
    with Recorder(tmp_path / "full.mcap", chunk_size=1 << 15) as rec:
        simulate(sc, rec, t0_ns=T0_NS)
    data = (tmp_path / "full.mcap").read_bytes()
    cut = tmp_path / "killed.mcap"
    cut.write_bytes(data[: int(len(data) * 0.7)])
    r = analyze_json(str(cut))
    assert r["recovered"] is True
    assert 0.0 < r["run"]["duration_s"] < 5.0
    res = runner.invoke(app, ["analyze", str(cut)])
    assert res.exit_code == 0
    # the summary at the end of the cut file reads as garbage: mcap's reader raises
    # RecordLengthLimitExceeded, which is no news to the user
    with pytest.raises(McapError):
        make_reader(io.BytesIO(cut.read_bytes())).get_summary()
    chunks = len(make_reader(io.BytesIO(data)).get_summary().chunk_indexes)  # type: ignore[union-attr]
    note = r["recovery_note"]
    ends = "the file ends before its summary (a writer that was killed or is still writing, or a copy cut short): "
    assert note.startswith(ends)
    got = int(note[len(ends) :].split()[0])
    assert 0 < got < chunks
    assert f"{got} complete chunks recovered" in note
    assert f"\n  RECOVERED  {note}\n" in res.stdout
    assert res.stderr == f"warning: {note}\n"
    assert "Exceeded" not in res.output and "EndOfFile" not in res.output
    # export says so too: its tables hold what was recovered
    res = runner.invoke(app, ["export", str(cut), "--out", str(tmp_path / "tables")])
    assert res.exit_code == 0 and res.stderr == f"warning: {note}\n"


def test_missing_or_foreign_logs_exit_with_code_2(tmp_path: Path) -> None:
    res = runner.invoke(app, ["analyze", str(tmp_path / "nope.mcap")])
    assert res.exit_code == 2
    assert "no such file" in res.stderr
    assert res.stdout == ""
    foreign = tmp_path / "foreign.mcap"
    data = to_bytes(write_triangle)
    foreign.write_bytes(b"not mcap" + data)
    res = runner.invoke(app, ["compare", str(foreign), str(foreign), "--json"])
    assert res.exit_code == 2
    assert "not an MCAP file" in res.stderr
    assert res.stdout == ""


def test_compare_needs_two_logs(sim_logs: dict[str, Path]) -> None:
    res = runner.invoke(app, ["compare", str(sim_logs["qp2"])])
    assert res.exit_code == 2
    assert "two or more logs" in res.stderr


# ------------------------------------------------------------ output that is never cut


def _reports(sim_logs: dict[str, Path]) -> list[dict[str, Any]]:
    from delayfleet.analysis.report import analyze_log

    return [analyze_log(sim_logs["qp2"]), analyze_log(sim_logs["dtcbf"])]


def test_compare_table_is_whole_when_stdout_is_not_a_terminal(sim_logs: dict[str, Path]) -> None:
    from delayfleet.analysis.compare import column_labels, compare_rows

    logs = [str(sim_logs["qp2"]), str(sim_logs["dtcbf"])]
    # a pipe or a file: no terminal width applies, COLUMNS=40 included
    res = runner.invoke(app, ["compare", *logs], env={"COLUMNS": "40"})
    assert res.exit_code == 0, res.output
    assert "…" not in res.stdout
    rows = {}
    for line in res.stdout.splitlines():
        cells = [c.strip() for c in re.split(r"[│┃]", line)[1:-1]]
        if len(cells) == 3:
            rows[cells[0]] = cells[1:]
    assert rows["metric"] == column_labels(_reports(sim_logs))
    for label, cells in compare_rows(_reports(sim_logs)):
        assert rows[label] == cells, label


def test_compare_table_in_a_narrow_terminal_folds_and_loses_no_character(
    sim_logs: dict[str, Path],
) -> None:
    from rich.console import Console

    from delayfleet.analysis.compare import column_labels, compare_rows, compare_table

    reports = _reports(sim_logs)
    con = Console(width=44, record=True, force_terminal=True, color_system=None, file=io.StringIO())
    con.print(compare_table(reports))
    text = con.export_text()
    assert max(len(line) for line in text.splitlines()) <= 44
    want = "metric" + "".join(column_labels(reports))
    want += "".join(label + "".join(cells) for label, cells in compare_rows(reports))
    keep = re.compile(r"[^\s│┃┏┓┗┛━─┡┩└┘┼╇╈╋┳┻┣┫├┤┬┴┌┐]")
    assert sorted(keep.findall(text)) == sorted(keep.findall(want))


def test_compare_markdown_and_csv_hold_every_cell(sim_logs: dict[str, Path]) -> None:
    import csv

    from delayfleet.analysis.compare import column_labels, compare_rows

    logs = [str(sim_logs["qp2"]), str(sim_logs["dtcbf"])]
    reports = _reports(sim_logs)
    want = [["metric", *column_labels(reports)], *([k, *v] for k, v in compare_rows(reports))]
    res = runner.invoke(app, ["compare", *logs, "--format", "csv"])
    assert res.exit_code == 0, res.output
    assert list(csv.reader(io.StringIO(res.stdout))) == want
    res = runner.invoke(app, ["compare", *logs, "--format", "markdown"])
    assert res.exit_code == 0, res.output
    lines = res.stdout.splitlines()
    assert lines[1] == "| --- | --- | --- |"
    parsed = [
        [c.strip().replace("\\|", "|") for c in re.split(r"(?<!\\)\|", line)[1:-1]]
        for line in lines
        if line != lines[1]
    ]
    assert parsed == want
    assert "| final RMS \\|e\\| [mm] |" in res.stdout  # a pipe in a label is escaped
    res = runner.invoke(app, ["compare", *logs, "--format", "json"])
    assert [r["run"]["passivity"] for r in json.loads(res.stdout)] == ["qp2", "dtcbf"]
    res = runner.invoke(app, ["compare", *logs, "--format", "html"])
    assert res.exit_code == 2
    assert "--format must be one of table, markdown, csv, json; got 'html'" in res.stderr


def test_the_status_line_fits_the_width_and_keeps_the_first_parts() -> None:
    from delayfleet.launch.cli_fleet import status_line

    parts = ["hexagon run:   12.0/60 s", "worst edge error   1.20 cm", "faults 0", "ticks 3600"]
    assert status_line(parts, 200) == "  ".join(parts)
    assert (
        status_line(parts, 62) == "hexagon run:   12.0/60 s  worst edge error   1.20 cm  faults 0"
    )
    assert status_line(parts, 61) == "hexagon run:   12.0/60 s  worst edge error   1.20 cm"
    assert status_line(parts, 30) == "hexagon run:   12.0/60 s"
    assert status_line(parts, 10) == "hexagon ru"
    assert all(len(status_line(parts, w)) <= w for w in range(1, 120))


def test_the_status_line_shows_the_ticks_heard_against_those_due() -> None:
    from delayfleet.launch.cli_fleet import progress_parts
    from delayfleet.wire import ProgressMsg

    sc = load_scenario("hexagon")  # 6 robots at 50 Hz: 300 ticks due per second
    assert progress_parts(sc, ProgressMsg(0.0, 0, 0.0, 0), 0, 1.0)[4] == "ticks 0 of 0 due"
    parts = progress_parts(sc, ProgressMsg(12.0, 3590, 0.012, 1), 0, 13.04)
    assert parts == [
        "hexagon run:   12.0/60 s",
        "worst edge error   1.20 cm",
        "faults 1",
        "dead children 0",
        "ticks 3590 of 3600 due",  # those before 12.0 s
        "wall  13.0 s",
    ]


def test_the_summary_is_whole_when_stdout_is_not_a_terminal(sim_logs: dict[str, Path]) -> None:
    from delayfleet.analysis.report import analyze_log, format_summary

    res = runner.invoke(app, ["analyze", str(sim_logs["qp2"])], env={"COLUMNS": "40"})
    assert res.exit_code == 0, res.output
    want = format_summary(analyze_log(sim_logs["qp2"]))
    assert max(len(line) for line in want.splitlines()) > 40
    assert res.stdout == want + "\n"


def test_compare_has_each_scripted_events_time_to_recover() -> None:
    from delayfleet.analysis.compare import ROWS

    cell = dict(ROWS)["scripted events: time to recover [s]"]
    events = [
        {"happened": True, "ended": True, "time_to_recover_s": 0.61, "settled_at_start": True},
        {"happened": True, "ended": True, "time_to_recover_s": 0.0, "settled_at_start": False},
        {"happened": True, "ended": True, "time_to_recover_s": None},
        {"happened": True, "ended": False, "time_to_recover_s": None},
        {"happened": False, "ended": False, "time_to_recover_s": None},
    ]
    assert cell({"network_events": events}) == (
        "0.61; 0.00 (not settled); not back; still on at the end; did not happen"
    )
    assert cell({"network_events": []}) == "-"


def test_compare_says_how_far_the_robots_went_from_the_first_logs(
    sim_logs: dict[str, Path],
) -> None:
    """Logs of the first one's scenario get the largest distance of their robots from its
    robots over the record times both have (a fleet run against the simulator); logs of
    another scenario get none."""
    from types import SimpleNamespace

    from delayfleet.analysis.compare import trajectory_gap

    t = np.array([0.0, 0.1, 0.2, 0.3])
    z = np.zeros((4, 2, 2))
    moved = z.copy()
    moved[2, 1] = (0.003, 0.004)  # robot 1, 5 mm off at 0.2 s
    ref, other = SimpleNamespace(t=t, z=z), SimpleNamespace(t=t[1:], z=moved[1:])
    assert trajectory_gap(ref, other) == {"max_m": 0.005, "at_s": 0.2, "records": 3}
    assert trajectory_gap(ref, SimpleNamespace(t=t + 0.05, z=z)) is None  # no common time
    qp2, dtcbf = str(sim_logs["qp2"]), str(sim_logs["dtcbf"])
    res = runner.invoke(app, ["compare", qp2, qp2, dtcbf, "-f", "markdown"])
    assert res.exit_code == 0, res.output
    row = next(line for line in res.stdout.splitlines() if "of the first log" in line)
    assert row.endswith("| - | 0 at 0.00 s | - |")  # itself: 0; another scenario: none
