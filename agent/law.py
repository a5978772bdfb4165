"""The nominal formation law (paper eq. 2). Pure: arrays in, arrays out."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

__all__ = ["nominal_input"]

Vec = NDArray[np.float64]


def nominal_input(z_i: Vec, z_neighbours: Vec, d: Vec, gain: float) -> Vec:
    """Formation input u_hat_i [m/s^2] from the (delayed) neighbour positions.

    u_hat_i = k_p * sum_j (|z_i - z_j|^2 - d_ij^2) (z_j - z_i)

    Parameters
    ----------
    z_i:
        (2,) own position [m].
    z_neighbours:
        (M, 2) latest known positions of the neighbours [m] (M may be 0).
    d:
        (M,) desired distances d_ij [m].
    gain:
        k_p [1/(m^2 s^2)].

    Returns
    -------
    (2,) nominal input.
    """
    # on floats: with a handful of neighbours, a dozen numpy calls on tiny arrays cost 6 us
    # and this 2 us (the sum runs in neighbour order; numpy's matmul may add in another
    # order, so the two differ in the last bits)
    zx, zy = float(z_i[0]), float(z_i[1])
    sx = sy = 0.0
    for (jx, jy), dj in zip(z_neighbours.tolist(), d.tolist(), strict=True):
        dx, dy = jx - zx, jy - zy
        err = (dx * dx + dy * dy) - dj * dj
        sx += err * dx
        sy += err * dy
    return np.array((gain * sx, gain * sy), dtype=np.float64)
