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
    if z_neighbours.shape[0] == 0:
        return np.zeros(2)
    diff = z_neighbours - z_i  # (M, 2)
    err = np.einsum("ij,ij->i", diff, diff) - d * d  # (M,)
    return np.asarray(gain * (err @ diff), dtype=np.float64)
