"""What a picture of a formation shows, as pure numpy: edge errors, their colours, and the
target shape placed where the robots are.

Shared by the Foxglove scene channels (:mod:`delayfleet.world.scene`) and the movie
(:mod:`delayfleet.analysis.movie`), so both colour an edge the same way.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

__all__ = ["ERROR_SCALE", "edge_colors", "edge_errors", "fit_target", "robot_colors"]

Arr = NDArray[np.float64]

ERROR_SCALE = 0.25
"""An edge whose length is off by this fraction of d_ij (or more) gets the full colour."""


def edge_errors(z: Arr, edges: Arr) -> Arr:
    """Length error of every edge, |z_i - z_j| - d_ij [m], (E,).

    Parameters
    ----------
    z: (N, 2) positions [m].
    edges: (E, 3) rows (i, j, d_ij [m]).
    """
    i = edges[:, 0].astype(np.int64)
    j = edges[:, 1].astype(np.int64)
    diff = z[i] - z[j]
    return np.asarray(np.hypot(diff[:, 0], diff[:, 1]) - edges[:, 2], dtype=np.float64)


def edge_colors(err: Arr, d: Arr) -> Arr:
    """RGB in [0, 1] per edge, (E, 3): green at the right length, red when too long, blue
    when too short, saturating at :data:`ERROR_SCALE` x d_ij; grey where not finite."""
    r = np.clip(np.nan_to_num(err / (ERROR_SCALE * d), nan=0.0), -1.0, 1.0)
    long = np.maximum(r, 0.0)
    short = np.maximum(-r, 0.0)
    green = 1.0 - np.abs(r)
    out = np.stack([0.15 + 0.85 * long, 0.2 + 0.6 * green, 0.15 + 0.85 * short], axis=1)
    out[~np.isfinite(err)] = 0.5
    return np.asarray(out, dtype=np.float64)


def robot_colors(n: int) -> Arr:
    """A distinct RGB in [0, 1] per robot, (N, 3) (matplotlib's tab10 cycle)."""
    tab10 = np.array(
        [
            [0.122, 0.467, 0.706],
            [1.000, 0.498, 0.055],
            [0.173, 0.627, 0.173],
            [0.839, 0.153, 0.157],
            [0.580, 0.404, 0.741],
            [0.549, 0.337, 0.294],
            [0.890, 0.467, 0.761],
            [0.498, 0.498, 0.498],
            [0.737, 0.741, 0.133],
            [0.090, 0.745, 0.812],
        ]
    )
    return np.asarray(tab10[np.arange(n) % len(tab10)], dtype=np.float64)


def fit_target(points: Arr, z: Arr) -> Arr:
    """The target shape moved onto the robots: the rotation (or reflection, since a
    formation given by distances cannot tell them apart) and translation of ``points``
    that best match ``z`` in least squares, (N, 2) [m]. In the plane the best rotation has
    a closed form, angle atan2(sum p x q, sum p . q) of the centred shapes; the best
    reflection is the best rotation of the mirrored shape. Non-finite ``z``: the shape is
    returned centred at the origin."""
    p = points - points.mean(axis=0)
    if not np.all(np.isfinite(z)):
        return np.asarray(p, dtype=np.float64)
    c = z.mean(axis=0)
    q = z - c
    best: Arr = p
    cost = np.inf
    for mirror in (1.0, -1.0):
        m = p * np.array([1.0, mirror])
        dot = float(np.sum(m * q))
        cross = float(np.sum(m[:, 0] * q[:, 1] - m[:, 1] * q[:, 0]))
        th = np.arctan2(cross, dot)
        ct, st = np.cos(th), np.sin(th)
        fitted = m @ np.array([[ct, st], [-st, ct]]) + c
        e = float(np.sum((fitted - z) ** 2))
        if e < cost:
            best, cost = fitted, e
    return np.asarray(best, dtype=np.float64)
