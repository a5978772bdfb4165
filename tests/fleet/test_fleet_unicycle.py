"""Unicycles in a real fleet: the world process integrates the poses with the same core as
the simulator, the agents drive them through their virtual double integrators, and the
log says so (headings in the truth, (v, omega) in the diagnostics, the virtual bound)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from delayfleet.analysis.reader import read_log
from delayfleet.analysis.report import analyze
from tests.fleet.conftest import Fleet, short

pytestmark = pytest.mark.timeout(180)


def test_a_fleet_of_unicycles_runs_with_the_robotarium_limits(
    tmp_path: Path, no_orphans: list[str]
) -> None:
    sc = short("robotarium", "run.duration_s=5", "control.passivity=dtcbf")
    fleet = Fleet(sc, tmp_path / "robotarium.mcap")
    no_orphans.append(fleet.run_id)
    res = fleet.start().join(120)
    assert res.failures == []
    log = read_log(res.out)
    assert log.truth.theta is not None and log.truth.theta.shape == log.truth.z.shape[:2]
    assert log.truth.theta[0].tolist() == pytest.approx(list(sc.start.headings))
    # the robots moved, along their headings, never faster than the limit
    moved = np.hypot(*(log.truth.z[-1] - log.truth.z[0]).T)
    assert moved.max() > 0.05
    speed = np.hypot(log.truth.x[..., 0], log.truth.x[..., 1])
    assert speed.max() <= 0.2 * (1 + 1e-12)
    for d in log.diag.values():
        assert np.all(np.abs(d.v) <= 0.2) and np.all(np.abs(d.omega) <= math.pi)
        assert set(np.unique(d.saturated)) <= {0, 1}
    report = analyze(log)
    assert report["run"]["mode"] == "run" and report["run"]["completed"]
    assert report["passivity"]["source"] == "virtual"
    assert report["unicycle"]["speed_max_m_s"] <= 0.2 * (1 + 1e-12)
    assert not report["formation"]["diverged"]
