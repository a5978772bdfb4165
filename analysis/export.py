"""A log's time series as flat tables (``delayfleet export``), for pandas, polars, R...

:func:`log_tables` is pure (a read log in, columns out); :func:`write_tables` writes them
as CSV (always available) or Parquet (when pyarrow is installed; it is not a dependency
of delayfleet). Every table is "long": one row per record and robot (or message), and
every column name carries its unit: ``_s`` seconds since t0, ``_m``, ``_m_per_s``,
``_m_per_s2``, ``_j_per_kg``, ``_1_per_s``, ``_rad``, ``_rad_per_s``, ``_ms``, ``_us``,
``_ns`` (host clock). Unicycle logs add their heading and point ahead to ``truth``, what
each robot was sent (v, omega, saturated, heading error) to ``diagnostics``, and name the
commands' columns for what they hold (v [m/s], omega [rad/s]).
Missing values (non-finite in the log, or a field a log lacks) are empty CSV cells and
Parquet nulls. Host-clock stamps (``_ns``) are read as float64, so they are exact to
about 0.25 us at today's epoch (the delays derived from them as well).

Tables: ``truth`` (``/world/truth``), ``diagnostics`` (``/robot/<i>/diag``),
``commands`` (``/robot/<i>/cmd``, as the world received them), ``deliveries``
(``/robot/<i>/delivery``), ``link_events`` (``/netem/events``).
"""

from __future__ import annotations

import csv
import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from delayfleet.analysis.reader import LogData
from delayfleet.analysis.report import formation_points, scenario_of
from delayfleet.errors import OutputError
from delayfleet.outputs import prepare_dir

__all__ = ["EXPORT_FORMATS", "TABLES", "check_format", "log_tables", "write_tables"]

EXPORT_FORMATS = ("csv", "parquet")
TABLES = ("truth", "diagnostics", "commands", "deliveries", "link_events")

Columns = dict[str, NDArray[Any]]


def _unicycles(log: LogData) -> bool:
    """Whether the log's robots are unicycles (its scenario's ``robot.model``)."""
    return (log.scenario.get("robot") or {}).get("model") == "unicycle"


def _truth(log: LogData) -> Columns:
    tr = log.truth
    steps, n = tr.z.shape[0], tr.robots
    cols: Columns = {
        "t_s": np.repeat(tr.t, n),
        "robot": np.tile(np.arange(n), steps),
        "z_x_m": tr.z[:, :, 0].ravel(),
        "z_y_m": tr.z[:, :, 1].ravel(),
        "x_x_m_per_s": tr.x[:, :, 0].ravel(),
        "x_y_m_per_s": tr.x[:, :, 1].ravel(),
        "energy_j_per_kg": tr.energy.ravel(),
        "energy_peak_j_per_kg": tr.energy_peak.ravel(),
    }
    if _unicycles(log):  # the heading, and the point ahead the formation is judged on
        theta = tr.theta if tr.theta is not None else np.full((steps, n), np.nan)
        pts = formation_points(scenario_of(log), tr.z, theta)
        cols |= {
            "theta_rad": theta.ravel(),
            "p_x_m": pts[:, :, 0].ravel(),
            "p_y_m": pts[:, :, 1].ravel(),
        }
    return cols


def _concat(parts: list[Columns], names: list[str]) -> Columns:
    if not parts:
        return {k: np.zeros(0) for k in names}
    return {k: np.concatenate([p[k] for p in parts]) for k in names}


def _absent_as_none(v: NDArray[np.int64]) -> NDArray[Any]:
    """An integer column whose -1 marks a record without the field: as is without any, else
    objects with None there (an empty cell, a Parquet null)."""
    if not np.any(v < 0):
        return v
    return np.array([None if k < 0 else k for k in v.tolist()], dtype=object)


def _diagnostics(log: LogData) -> Columns:
    parts: list[Columns] = []
    for r, dg in sorted(log.diag.items()):
        cols: Columns = {"t_s": dg.t, "robot": np.full(len(dg), r), "tick": dg.tick}
        for name, v in (("u_hat", dg.u_hat), ("u_t", dg.u_t), ("u", dg.u)):
            cols[f"{name}_x_m_per_s2"] = v[:, 0]
            cols[f"{name}_y_m_per_s2"] = v[:, 1]
        cols |= {
            "sigma_1_per_s": dg.sigma,
            "h_j_per_kg": dg.h,
            "energy_j_per_kg": dg.energy,
            "constraint": dg.constraint,
            "status": dg.status,
            "solve_time_us": dg.solve_time_us,
            "solve_cpu_us": dg.solve_cpu_us,
            "neighbours": dg.neighbours,
            "stale_neighbours": dg.stale,
            "tick_late_ms": dg.tick_late_ms,
            "missed_ticks": _absent_as_none(dg.missed_ticks),
            "odom_age_ms": dg.odom_age_ms,
        }
        if _unicycles(log):  # what the robot was sent, beside the virtual system's input
            cols |= {
                "v_m_per_s": dg.v,
                "omega_rad_per_s": dg.omega,
                # true / false, or missing (-1: a record without the field)
                "saturated": np.array(
                    [None if k < 0 else bool(k) for k in dg.saturated.tolist()], dtype=object
                ),
                "heading_error_rad": dg.heading_error,
            }
        parts.append(cols)
    names = list(parts[0]) if parts else ["t_s", "robot", "tick"]
    return _concat(parts, names)


def _commands(log: LogData) -> Columns:
    # a unicycle's command is (v [m/s], omega [rad/s]), a double integrator's u [m/s^2]
    first, second = (
        ("v_m_per_s", "omega_rad_per_s") if _unicycles(log) else ("u_x_m_per_s2", "u_y_m_per_s2")
    )
    parts = [
        {
            "t_s": c.t,
            "robot": np.full(c.t.shape[0], r),
            "tick": c.tick,
            first: c.u[:, 0],
            second: c.u[:, 1],
            "damping_1_per_s": c.damping,
            "age_ms": c.age_ms,
        }
        for r, c in sorted(log.command_series.items())
    ]
    names = ["t_s", "robot", "tick", first, second, "damping_1_per_s"]
    return _concat(parts, [*names, "age_ms"])


def _deliveries(log: LogData) -> Columns:
    parts = [
        {"t_s": d.t, "robot": np.full(d.t.shape[0], r), "from": d.src, "delay_ms": d.delay_ms}
        for r, d in sorted(log.deliveries.items())
    ]
    return _concat(parts, ["t_s", "robot", "from", "delay_ms"])


def _link_events(log: LogData) -> Columns:
    ev = log.link_events
    t0 = int(log.info.get("t0_ns") or 0)  # int: sent_ns - t0 exact, then ns / 1e9 rounded
    if ev is None:
        names = ["sent_s", "from", "to", "seq", "sent_ns", "scheduled_ns", "released_ns"]
        names += ["delay_scheduled_ms", "delay_released_ms", "lost"]
        return {k: np.zeros(0) for k in names}
    return {
        "sent_s": (ev.sent_ns - t0) / 1e9,  # 0.006666667, not 0.006666752000000001
        "from": ev.src,
        "to": ev.dst,
        "seq": ev.seq,
        "sent_ns": ev.sent_ns,
        "scheduled_ns": ev.scheduled_ns,
        "released_ns": ev.released_ns,
        "delay_scheduled_ms": (ev.scheduled_ns - ev.sent_ns) * 1e-6,
        "delay_released_ms": (ev.released_ns - ev.sent_ns) * 1e-6,
        "lost": ev.lost,
    }


def log_tables(log: LogData) -> dict[str, Columns]:
    """Every table of :data:`TABLES` as {column: (rows,) array}, all columns of a table
    of one length (pure)."""
    return {
        "truth": _truth(log),
        "diagnostics": _diagnostics(log),
        "commands": _commands(log),
        "deliveries": _deliveries(log),
        "link_events": _link_events(log),
    }


def _cell(v: Any) -> Any:
    if isinstance(v, float | np.floating):
        f = float(v)
        return repr(f) if math.isfinite(f) else ""
    if isinstance(v, np.bool_ | bool):
        return "true" if v else "false"
    if isinstance(v, np.integer):
        return int(v)
    return v


def _write_csv(path: Path, cols: Mapping[str, NDArray[Any]]) -> None:
    with open(path, "w", newline="", encoding="utf-8") as f:
        w = csv.writer(f, lineterminator="\n")
        w.writerow(list(cols))
        ns = [k.endswith("_ns") for k in cols]  # whole nanoseconds, not 1.797e+18
        for row in zip(*cols.values(), strict=True):
            w.writerow(
                [
                    (int(v) if math.isfinite(v) else "") if is_ns else _cell(v)
                    for v, is_ns in zip(row, ns, strict=True)
                ]
            )


def _write_parquet(path: Path, cols: Mapping[str, NDArray[Any]]) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    arrays = {}
    for k, v in cols.items():
        if v.dtype.kind == "f":
            arrays[k] = pa.array(v, mask=~np.isfinite(v))
        elif v.dtype.kind in "US":
            arrays[k] = pa.array(v.tolist(), type=pa.string())
        else:
            arrays[k] = pa.array(v)
    pq.write_table(pa.table(arrays), path)


def write_tables(log: LogData, out_dir: str | Path, fmt: str = "csv") -> list[Path]:
    """Write every table of ``log`` into ``out_dir`` as ``<table>.csv`` or
    ``<table>.parquet``; returns the paths.

    Raises
    ------
    OutputError: an unknown format, Parquet without pyarrow, or a folder that cannot be
        made or written (all checked before anything is written).
    """
    check_format(fmt)
    out = prepare_dir(out_dir, what="--out")
    paths = []
    for name, cols in log_tables(log).items():
        path = out / f"{name}.{fmt}"
        (_write_parquet if fmt == "parquet" else _write_csv)(path, cols)
        paths.append(path)
    return paths


def check_format(fmt: str) -> None:
    """Raise :class:`OutputError` unless ``fmt`` can be written here."""
    if fmt not in EXPORT_FORMATS:
        raise OutputError(f"--format must be one of {', '.join(EXPORT_FORMATS)}; got {fmt!r}")
    if fmt == "parquet":
        try:
            import pyarrow.parquet  # noqa: F401
        except ImportError:
            raise OutputError(
                "--format parquet needs pyarrow, which delayfleet does not install: "
                "`pip install pyarrow`, or use --format csv"
            ) from None
