"""The simulator can show what the fleet shows: sensing and actuation latency, faults.

A fleet on this project's machine measures its odometry about 1 ms old at a tick (p50
1.0 ms: the world publishes every 1 ms step, plus ~0.5 ms of transport), and its commands
act about 1 ms after the tick. dtcbf's ball is exact only for the state it was computed
from, so in the fleet dtcbf leaked ~1e-6 J/kg on the hexagon from t ~ 5.5 s, and state
prediction removed the leak. The simulator, given those latencies through the scenario
keys both honour, shows the same leak and the same fix.
"""

from __future__ import annotations

import functools
from typing import Any

import numpy as np
import pytest

from delayfleet.agent.core import TickOutput
from delayfleet.launch.sim import simulate
from delayfleet.launch.sweep import TruthObserver, run_metrics
from delayfleet.scenario import load_scenario
from tests.conftest import NO_SCENE

# what a fleet measures on this machine (README, "What it tells you")
FLEET_LATENCIES = (
    "world.odom_rate_hz=1000",  # odometry sampled every world step
    "world.odom_latency_s=0.0005",  # transport to the agent
    "control.actuation_delay_s=0.001",  # a command acts 1 ms after its tick
)
T0_NS = 1_000_000_000


@functools.cache  # the exact run serves two tests
def _passivity(*overrides: str) -> dict[str, Any]:
    """The passivity fields of an 8 s dtcbf run on the hexagon, and the p50 of its
    odometry's age at the ticks [ms]. The run goes as a sweep runs it, without a log (a
    third of the cost): the sweep's metrics are the analysis's own functions, and
    tests/test_sweep.py pins them to the analysis of the full log; how the analysis reads
    odom_age_ms from a log is tested in tests/analysis/test_report.py."""
    sc = load_scenario(
        "hexagon", ["run.duration_s=8", "control.passivity=dtcbf", NO_SCENE, *overrides]
    )
    ages: list[float] = []

    def on_tick(tick: TickOutput) -> None:
        age = tick.diag.record.odom_age_ms
        assert age is not None
        ages.append(age)

    truth = TruthObserver()
    result = simulate(sc, None, t0_ns=T0_NS, observe=truth, on_tick=on_tick)
    assert result.diverged is None
    m = run_metrics(sc, T0_NS, truth, False, result.link_stats)
    return {
        "energy_excess_max": m["energy_excess_max"],
        "bound_held": m["bound_held"],
        "odom_age_ms": float(np.percentile(ages, 50)),
    }


def test_the_twin_shows_the_fleets_dtcbf_leak_and_its_fix() -> None:
    exact = _passivity()
    assert exact["energy_excess_max"] <= 1e-12  # the simulator's default: exact sensing

    late = _passivity(*FLEET_LATENCIES)
    assert late["odom_age_ms"] == pytest.approx(1.0, abs=0.01)
    assert late["bound_held"] is False
    assert 1e-8 < late["energy_excess_max"] < 1e-4  # small, as in the fleet (~1e-6 J/kg)

    predicted = _passivity(*FLEET_LATENCIES, "control.predict_state=true")
    assert predicted["bound_held"] is True
    assert predicted["energy_excess_max"] <= 1e-12


def test_with_zero_latencies_prediction_changes_nothing() -> None:
    """At the defaults the odometry is exact and commands act at their tick: the predicted
    state is the measured one, so the energy excess is the same to the last bit."""
    plain = _passivity()
    predicted = _passivity("control.predict_state=true")
    assert plain["energy_excess_max"] == predicted["energy_excess_max"]
