"""Ground-truth bookkeeping shared by the simulator and the world process."""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from delayfleet.dynamics import energy
from delayfleet.records import TruthRecord
from delayfleet.scenario import Scenario

__all__ = ["EnergyPeak", "divergence", "initial_state", "truth_message"]

Arr = NDArray[np.float64]
_INNER = (1.0 - 1e-12) / math.sqrt(2.0)  # a square inside the stop circle, by a margin


class EnergyPeak:
    """Running max of each robot's energy between two records.

    With a held input the velocity moves along a straight segment, so |x| peaks at an
    end of each integration interval: sampling every interval end is exact.
    """

    def __init__(self, x: Arr) -> None:
        self.peak = energy(x)

    def update(self, x: Arr) -> Arr:
        e = energy(x)
        np.maximum(self.peak, e, out=self.peak)
        return e

    def take(self, x: Arr) -> list[float]:
        """The peaks since the last take (then restart from the current energy)."""
        out = [float(v) for v in self.peak]
        self.peak = energy(x)
        return out


def truth_message(
    t_s: float, z: Arr, x: Arr, peak: list[float], theta: Arr | None = None
) -> dict[str, object]:
    """The ``/world/truth`` record (:class:`~delayfleet.records.TruthRecord`) as JSON:
    z (N, 2) [m], x (N, 2) [m/s], energies [J/kg], headings (N,) [rad] of unicycles
    (None: left out); non-finite values become null."""
    rec = TruthRecord(
        t_s,
        tuple(map(tuple, z.tolist())),
        tuple(map(tuple, x.tolist())),
        tuple(energy(x).tolist()),
        tuple(peak),
        None if theta is None else tuple(theta.tolist()),
    )
    return rec.to_json()


def divergence(z: Arr, x: Arr, radius_m: float) -> str | None:
    """Why the run must stop (a robot beyond ``radius_m`` or a non-finite value), else None."""
    # the common case in two numpy calls: every coordinate within radius / sqrt(2) (so
    # every |z_i| inside the radius; NaN compares false) and the sum of x finite (so is
    # every x); anything else is looked at in detail below
    if float(np.abs(z).max()) < radius_m * _INNER and math.isfinite(float(x.sum())):
        return None
    if not (np.isfinite(z).all() and np.isfinite(x).all()):
        bad = int(np.flatnonzero(~(np.isfinite(z).all(1) & np.isfinite(x).all(1)))[0])
        return f"robot {bad} has a non-finite state"
    dist = np.hypot(z[:, 0], z[:, 1])
    k = int(np.argmax(dist))
    if dist[k] > radius_m:
        return f"robot {k} is {dist[k]:.1f} m from the origin (> {radius_m:g} m)"
    return None


def initial_state(scenario: Scenario) -> tuple[Arr, Arr, Arr, Arr]:
    """(z, x, u, extra damping) at t0: (N, 2) [m], (N, 2) [m/s], zero input, zero damping."""
    n = scenario.robots
    z = np.array(scenario.start.positions, dtype=np.float64).reshape(n, 2)
    x = np.array(scenario.start.velocities, dtype=np.float64).reshape(n, 2)
    return z, x, np.zeros((n, 2)), np.zeros(n)
