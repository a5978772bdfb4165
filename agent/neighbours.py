"""What one agent knows of its neighbours: the newest delayed state of each, by sender stamp.

Shared by the simulator and the agent process. A message older (by sender stamp) than the
one already held is ignored, so reordering links never move a neighbour back in time.
Data older than the timeout is not used, and the agent says so in its diagnostics.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from delayfleet.values import value

__all__ = ["NeighbourTable", "NeighbourView"]

Arr = NDArray[np.float64]


@value
class NeighbourView:
    """The neighbour data usable at one tick.

    Attributes
    ----------
    z: (M, 2) positions [m] of the usable neighbours.
    d: (M,) their desired distances [m].
    ids: the M usable neighbour ids.
    age_ms: age (now - sender stamp) of every neighbour heard from so far [ms].
    stale: neighbours not used: never heard from, or older than the timeout.
    held_z: position [m] of every neighbour heard from so far (its newest state), also of
        the stale ones: where this robot believes each neighbour is.
    """

    z: Arr
    d: Arr
    ids: list[int]
    age_ms: dict[int, float]
    stale: list[int]
    held_z: dict[int, tuple[float, float]]


class NeighbourTable:
    def __init__(self, neighbours: list[tuple[int, float]], timeout_ns: int) -> None:
        self.neighbours = neighbours
        self.timeout_ns = timeout_ns
        self._latest: dict[int, tuple[int, float, float]] = {}

    def offer(self, j: int, stamp_ns: int, zx: float, zy: float) -> bool:
        """Keep (stamp, z) if it is newer than what is held; returns True if kept."""
        held = self._latest.get(j)
        if held is not None and held[0] >= stamp_ns:
            return False
        self._latest[j] = (stamp_ns, zx, zy)
        return True

    def view(self, now_ns: int, *, detail: bool = True) -> NeighbourView:
        """The usable neighbours at ``now_ns``; ``detail``: also the ages and believed
        positions of all (what only the diagnostics record; empty without)."""
        zs: list[tuple[float, float]] = []
        ds: list[float] = []
        ids: list[int] = []
        ages: dict[int, float] = {}
        stale: list[int] = []
        held_z: dict[int, tuple[float, float]] = {}
        latest = self._latest
        timeout = self.timeout_ns
        for j, d in self.neighbours:
            held = latest.get(j)
            if held is None:
                stale.append(j)
                continue
            age = now_ns - held[0]
            if detail:
                ages[j] = age * 1e-6
                held_z[j] = (held[1], held[2])
            if age > timeout:
                stale.append(j)
                continue
            zs.append((held[1], held[2]))
            ds.append(d)
            ids.append(j)
        z = np.array(zs, dtype=np.float64).reshape(-1, 2)
        return NeighbourView(z, np.array(ds, dtype=np.float64), ids, ages, stale, held_z)
