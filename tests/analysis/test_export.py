"""`delayfleet export`: a log's time series as tables, units in the column names."""

from __future__ import annotations

import csv
import importlib.util
from pathlib import Path

import numpy as np
from typer.testing import CliRunner

from delayfleet.analysis.reader import read_log
from delayfleet.launch.cli import app
from delayfleet.world.recorder import Recorder

from .conftest import sim_log

runner = CliRunner()


def _read_csv(path: Path) -> dict[str, list[str]]:
    with open(path, newline="", encoding="utf-8") as f:
        rows = list(csv.reader(f))
    return {name: [r[k] for r in rows[1:]] for k, name in enumerate(rows[0])}


def _floats(cells: list[str]) -> np.ndarray:
    return np.array([float(c) if c else np.nan for c in cells])


def test_export_csv_holds_every_record_of_the_log(
    sim_logs: dict[str, Path], tmp_path: Path
) -> None:
    src = sim_logs["qp2"]
    res = runner.invoke(app, ["export", str(src), "--out", str(tmp_path / "tables")])
    assert res.exit_code == 0, res.output
    names = sorted(Path(p).name for p in res.stdout.split())
    assert names == [
        "commands.csv", "deliveries.csv", "diagnostics.csv", "link_events.csv", "truth.csv"
    ]  # fmt: skip
    log = read_log(src)
    truth = _read_csv(tmp_path / "tables" / "truth.csv")
    assert list(truth) == [
        "t_s", "robot", "z_x_m", "z_y_m", "x_x_m_per_s", "x_y_m_per_s",
        "energy_j_per_kg", "energy_peak_j_per_kg",
    ]  # fmt: skip
    n = log.truth.robots
    assert np.array_equal(_floats(truth["z_y_m"]).reshape(-1, n), log.truth.z[:, :, 1])
    assert np.array_equal(_floats(truth["t_s"])[::n], log.truth.t)
    diag = _read_csv(tmp_path / "tables" / "diagnostics.csv")
    assert len(diag["t_s"]) == sum(len(d) for d in log.diag.values())
    robot3 = np.array(diag["robot"]) == "3"
    assert np.array_equal(_floats(diag["u_t_x_m_per_s2"])[robot3], log.diag[3].u_t[:, 0])
    assert np.array_equal(_floats(diag["h_j_per_kg"])[robot3], log.diag[3].h)
    assert np.array_equal(_floats(diag["solve_cpu_us"])[robot3], log.diag[3].solve_cpu_us)
    assert set(diag["status"]) <= {"inactive", "active", "fallback_closed_form", "infeasible"}
    cmd = _read_csv(tmp_path / "tables" / "commands.csv")
    assert list(cmd) == [
        "t_s", "robot", "tick", "u_x_m_per_s2", "u_y_m_per_s2", "damping_1_per_s", "age_ms"
    ]  # fmt: skip
    assert len(cmd["t_s"]) == sum(log.commands.values()) > 0
    c2 = np.array(cmd["robot"]) == "2"
    assert np.array_equal(_floats(cmd["u_y_m_per_s2"])[c2], log.command_series[2].u[:, 1])
    assert [int(x) for x in np.array(cmd["tick"])[c2]] == list(log.command_series[2].tick)
    dl = _read_csv(tmp_path / "tables" / "deliveries.csv")
    assert list(dl) == ["t_s", "robot", "from", "delay_ms"]
    assert np.array_equal(
        _floats(dl["delay_ms"])[np.array(dl["robot"]) == "1"], log.deliveries[1].delay_ms
    )
    ev = _read_csv(tmp_path / "tables" / "link_events.csv")
    assert log.link_events is not None
    assert [int(x) for x in ev["sent_ns"]] == [int(x) for x in log.link_events.sent_ns]
    # seconds from t0, correctly rounded from the integer ns (a float t0 made them off by
    # up to 128 ns: 0.006666752000000001 for 0.006666667)
    t0 = int(log.info["t0_ns"])
    assert [float(x) for x in ev["sent_s"]] == [
        (ns - t0) / 1e9 for ns in log.link_events.sent_ns.tolist()
    ]
    assert set(ev["lost"]) <= {"true", "false"}
    # a lost message has no release: an empty cell, never "nan"
    assert all(c != "nan" for col in ev.values() for c in col)


def test_export_parquet_or_a_clear_message(sim_logs: dict[str, Path], tmp_path: Path) -> None:
    args = ["export", str(sim_logs["qp2"]), "--out", str(tmp_path / "pq"), "--format", "parquet"]
    res = runner.invoke(app, args)
    if importlib.util.find_spec("pyarrow") is None:
        assert res.exit_code == 2
        assert "--format parquet needs pyarrow" in res.stderr
        assert not (tmp_path / "pq").exists()  # checked before anything is written
        return
    import pyarrow.parquet as pq

    assert res.exit_code == 0, res.output
    table = pq.read_table(tmp_path / "pq" / "truth.parquet")
    assert table.column_names[:3] == ["t_s", "robot", "z_x_m"]


def test_export_bad_format_or_out_is_one_message(sim_logs: dict[str, Path], tmp_path: Path) -> None:
    res = runner.invoke(app, ["export", str(sim_logs["qp2"]), "--out", str(tmp_path), "-f", "xls"])
    assert res.exit_code == 2 and "--format must be one of csv, parquet; got 'xls'" in res.stderr
    f = tmp_path / "file"
    f.write_text("x")
    res = runner.invoke(app, ["export", str(sim_logs["qp2"]), "--out", str(f)])
    assert res.exit_code == 2 and "is a file; give a folder" in res.stderr


def test_export_of_a_missing_log_makes_no_folder(tmp_path: Path) -> None:
    res = runner.invoke(app, ["export", str(tmp_path / "nope.mcap"), "--out", str(tmp_path / "t")])
    assert res.exit_code == 2 and "no such file" in res.stderr
    assert not (tmp_path / "t").exists()


def test_the_readme_lists_every_exported_column(sim_logs: dict[str, Path], tmp_path: Path) -> None:
    from delayfleet.analysis.export import log_tables

    readme = (Path(__file__).parents[2] / "README.md").read_text(encoding="utf-8")
    section = readme[readme.index("### Tables (`delayfleet export") :]
    uni = sim_log(tmp_path / "uni.mcap", "run.duration_s=0.5", scenario="robotarium")
    for log in (read_log(sim_logs["qp2"]), read_log(uni)):
        for name, cols in log_tables(log).items():
            row = next(ln for ln in section.splitlines() if ln.startswith(f"| `{name}.csv` |"))
            assert [c for c in row.split("`") if c in cols] == list(cols), name


def test_a_unicycle_export_holds_its_headings_points_and_what_the_robots_were_sent(
    tmp_path: Path,
) -> None:
    """truth has the heading and the point ahead (the analysis' formation points),
    diagnostics v, omega, saturated and heading error, and the commands' columns are named
    for what they hold, each with its unit (they were u_x_m_per_s2 holding v [m/s])."""
    from delayfleet.analysis.export import log_tables
    from delayfleet.analysis.report import formation_points, scenario_of

    log = read_log(sim_log(tmp_path / "uni.mcap", "run.duration_s=1", scenario="robotarium"))
    tables = log_tables(log)
    truth, diag, cmds = tables["truth"], tables["diagnostics"], tables["commands"]
    assert log.truth.theta is not None
    np.testing.assert_array_equal(truth["theta_rad"], log.truth.theta.ravel())
    pts = formation_points(scenario_of(log), log.truth.z, log.truth.theta)
    np.testing.assert_array_equal(truth["p_x_m"], pts[:, :, 0].ravel())
    d0 = log.diag[0]
    rows = diag["robot"] == 0
    np.testing.assert_array_equal(diag["v_m_per_s"][rows], d0.v)
    np.testing.assert_array_equal(diag["omega_rad_per_s"][rows], d0.omega)
    assert set(diag["saturated"].tolist()) <= {True, False}
    assert diag["saturated"][rows].tolist() == [bool(k) for k in d0.saturated]
    assert "u_x_m_per_s2" not in cmds and "v_m_per_s" in cmds and "omega_rad_per_s" in cmds
    assert float(np.max(np.abs(cmds["v_m_per_s"]))) <= 0.2 + 1e-12  # speeds, clipped


def test_a_missing_count_is_an_empty_cell_not_minus_one(tmp_path: Path) -> None:
    """The reader marks a record without ``missed_ticks`` by -1: the table leaves the cell
    empty, as every missing value (robot 1's records have it, robot 0's do not)."""
    from delayfleet import channels

    from .conftest import T0_NS, diag_msg, to_bytes, write_triangle

    def write(rec: Recorder) -> None:
        write_triangle(rec, ticks=0)
        for k in range(3):
            rec.write(channels.diag_topic(0), diag_msg(0, k, 0.1 * k), T0_NS + k * 10**8)
            msg = diag_msg(1, k, 0.1 * k, missed_ticks=k)
            rec.write(channels.diag_topic(1), msg, T0_NS + k * 10**8)

    src = tmp_path / "log.mcap"
    src.write_bytes(to_bytes(write))
    res = runner.invoke(app, ["export", str(src), "--out", str(tmp_path / "tables")])
    assert res.exit_code == 0, res.output
    diag = _read_csv(tmp_path / "tables" / "diagnostics.csv")
    assert list(zip(diag["robot"], diag["missed_ticks"], strict=True)) == [
        ("0", ""), ("0", ""), ("0", ""), ("1", "0"), ("1", "1"), ("1", "2")
    ]  # fmt: skip
    if importlib.util.find_spec("pyarrow") is not None:  # a Parquet null, the column int64
        import pyarrow.parquet as pq

        out = tmp_path / "parquet"
        res = runner.invoke(app, ["export", str(src), "--out", str(out), "--format", "parquet"])
        assert res.exit_code == 0, res.output
        col = pq.read_table(out / "diagnostics.parquet").column("missed_ticks")
        assert str(col.type) == "int64" and col.to_pylist() == [None, None, None, 0, 1, 2]
