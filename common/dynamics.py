"""Exact integration of the damped double integrator, vectorized over robots. Pure.

    dz/dt = x,   dx/dt = -a x + u

with u held constant over the step and a = damping + extra damping (hold = split adds
the filter's sigma here: -sigma x(t) acts continuously). For a held input the solution is

    x(t) = e^{-a t} x0 + phi1(t) u,          phi1(t) = (1 - e^{-a t}) / a
    z(t) = z0 + phi1(t) x0 + phi2(t) u,       phi2(t) = (t - phi1(t)) / a

(phi1 -> t, phi2 -> t^2/2 as a -> 0; series are used for small a t).
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

__all__ = ["energy", "step"]

Arr = NDArray[np.float64]


# 1 / (k + 2)! for k = 0..11: phi2 = t^2 sum_k (-a t)^k / (k + 2)!
_PHI2_SERIES = tuple(1.0 / math.factorial(k + 2) for k in range(12))


def _phis(a: Arr, t: float) -> tuple[Arr, Arr, Arr]:
    """e^{-a t}, phi1, phi2 for each entry of a (N,).

    phi2 = (t - phi1) / a cancels digits as a t -> 0 (relative error ~ 1e-16 / (a t)), so
    it is summed as a series below a t = 0.1 (12 terms: truncation < 1e-21).
    """
    at = a * t
    small = at < 1e-6
    safe = np.where(small, 1.0, a)
    em1 = np.expm1(-at)  # e^{-at} - 1
    phi1 = np.where(small, t * (1.0 - at / 2.0 + at * at / 6.0), -em1 / safe)
    series = np.zeros_like(at)
    for coef in reversed(_PHI2_SERIES):
        series = series * -at + coef
    far = np.where(at < 0.1, 1.0, a)
    phi2 = np.where(at < 0.1, t * t * series, (t - (-em1 / far)) / far)
    return em1 + 1.0, phi1, phi2


def _phis_scalar(a: float, t: float) -> tuple[float, float, float]:
    """:func:`_phis` for one damping shared by every robot: the same operations on floats
    (so the same results, bit for bit), without a dozen numpy calls on tiny arrays."""
    at = a * t
    em1 = math.expm1(-at)
    phi1 = t * (1.0 - at / 2.0 + at * at / 6.0) if at < 1e-6 else -em1 / a
    if at < 0.1:
        series = 0.0
        for coef in reversed(_PHI2_SERIES):
            series = series * -at + coef
        phi2 = t * t * series
    else:
        phi2 = (t - (-em1 / a)) / a
    return em1 + 1.0, phi1, phi2


def step(z: Arr, x: Arr, u: Arr, damping: Arr | float, dt: float) -> tuple[Arr, Arr]:
    """Advance every robot by dt [s] with its input held.

    Parameters
    ----------
    z, x, u: (N, 2) positions [m], velocities [m/s], held inputs [m/s^2].
    damping: (N,) total damping a_i [1/s] (>= 0), or one float for every robot.
    dt: step [s] (>= 0).

    Returns
    -------
    (z(dt), x(dt)), each (N, 2).
    """
    if isinstance(damping, float):
        d, p1, p2 = _phis_scalar(damping, dt)
        return z + p1 * x + p2 * u, d * x + p1 * u
    decay, phi1, phi2 = _phis(damping, dt)
    x_new = decay[:, None] * x + phi1[:, None] * u
    z_new = z + phi1[:, None] * x + phi2[:, None] * u
    return z_new, x_new


def energy(x: Arr) -> Arr:
    """Kinetic energy per unit mass H_i = 1/2 |x_i|^2 [J/kg]; x (N, 2) -> (N,)."""
    xx = x * x
    return np.asarray(0.5 * np.add.reduce(xx, 1), dtype=np.float64)  # not einsum: 1 us faster
