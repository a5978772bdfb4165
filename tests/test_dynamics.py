"""Exact integration of the damped double integrator (common/dynamics.py) and the truth."""

from __future__ import annotations

import decimal
import math
from decimal import Decimal

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from numpy.typing import NDArray

from delayfleet.dynamics import energy, step
from delayfleet.world.truth import EnergyPeak, divergence, truth_message

Arr = NDArray[np.float64]

coords = st.floats(-10.0, 10.0)
states = st.lists(st.tuples(coords, coords), min_size=2, max_size=2).map(
    lambda v: np.array(v, dtype=np.float64)
)
dampings = st.one_of(st.just(0.0), st.floats(1e-12, 1e-5), st.floats(1e-5, 20.0))


def flow(z: Arr, x: Arr, u: Arr, a: Arr, dt: float) -> tuple[Arr, Arr]:
    """An independent reference for step: the matrix exponential of dz = x, dx = -a x + u
    (u held) per robot, with the state augmented by u, A_i = [[0, 1, 0], [0, -a_i, 1],
    [0, 0, 0]]: exp(A_i dt) by a degree-18 Taylor series of A_i dt / 2^s (norm <= 1/4, where
    the truncation error is ~ 4^-19 / 19! ~ 1e-29) squared s times. It shares nothing with
    the phi functions of common/dynamics.py (no exponential of -a dt, no series in a dt);
    a classical RK4 with 200 steps agreed with it within 1e-9 (RK4's own error) on 300
    random cases, at 1/67 of RK4's cost."""
    n = len(a)
    m = np.zeros((n, 3, 3))
    m[:, 0, 1] = 1.0
    m[:, 1, 1] = -a
    m[:, 1, 2] = 1.0
    b = m * dt
    norm = float(np.abs(b).sum(axis=2).max())  # the infinity norm
    s = max(0, math.ceil(math.log2(norm / 0.25))) if norm > 0.25 else 0
    b = b / 2.0**s
    e = np.broadcast_to(np.eye(3), b.shape).copy()
    term = e.copy()
    for k in range(1, 19):
        term = term @ b / k
        e = e + term
    for _ in range(s):
        e = e @ e
    out = e @ np.stack([z, x, u], axis=1)  # (N, 3, 3) @ (N, 3, 2): both axes at once
    return out[:, 0], out[:, 1]


@given(
    z=states,
    x=states,
    u=states,
    a=st.tuples(dampings, dampings).map(np.array),
    dt=st.floats(1e-4, 0.5),
)
def test_exact_step_matches_the_matrix_exponential(
    z: Arr, x: Arr, u: Arr, a: Arr, dt: float
) -> None:
    # both are exact up to rounding: 2.3e-15 x size was the widest gap over 300 random
    # cases; 1e-12 leaves room for the s <= 6 squarings' rounding at a dt = 10
    ze, xe = step(z, x, u, a, dt)
    zr, xr = flow(z, x, u, a, dt)
    size = 1.0 + np.abs(z).max() + np.abs(x).max() + np.abs(u).max()
    np.testing.assert_allclose(ze, zr, rtol=0, atol=1e-12 * size)
    np.testing.assert_allclose(xe, xr, rtol=0, atol=1e-12 * size)


@given(a=dampings, dt=st.floats(1e-6, 0.5))
def test_step_coefficients_match_the_matrix_exponential(a: float, dt: float) -> None:
    """Each coefficient of the step (e^{-a dt}, phi1, phi2), read off step with unit
    states and inputs, equals the reference's to 1e-12 relative: the size-scaled test
    above could not see a relative error in phi2 where dt is small (phi2 ~ dt^2 / 2)."""
    zero, unit = np.zeros((1, 2)), np.array([[1.0, 0.0]])
    damping = np.array([a])
    phi2, phi1 = step(zero, zero, unit, damping, dt)  # z = phi2 u, x = phi1 u
    phi1_z, decay = step(zero, unit, zero, damping, dt)  # z = phi1 x, x = e^{-a dt} x
    ref_phi2, ref_phi1 = flow(zero, zero, unit, damping, dt)
    ref_phi1_z, ref_decay = flow(zero, unit, zero, damping, dt)
    for got, want in ((phi2, ref_phi2), (phi1, ref_phi1), (phi1_z, ref_phi1_z), (decay, ref_decay)):
        np.testing.assert_allclose(got[0, 0], want[0, 0], rtol=1e-12, atol=0)


@given(
    z=states,
    x=states,
    u=states,
    a=st.tuples(dampings, dampings).map(np.array),
    dt1=st.floats(0.0, 0.3),
    dt2=st.floats(0.0, 0.3),
)
def test_composition(z: Arr, x: Arr, u: Arr, a: Arr, dt1: float, dt2: float) -> None:
    """step(dt1 + dt2) == step(dt2) after step(dt1): the flow of a held input is a semigroup."""
    z12, x12 = step(z, x, u, a, dt1 + dt2)
    z1, x1 = step(z, x, u, a, dt1)
    z2, x2 = step(z1, x1, u, a, dt2)
    size = 1.0 + np.abs(z).max() + np.abs(x).max() + np.abs(u).max()
    np.testing.assert_allclose(z2, z12, rtol=0, atol=1e-13 * size)
    np.testing.assert_allclose(x2, x12, rtol=0, atol=1e-13 * size)


def test_zero_step_is_the_identity() -> None:
    z = np.array([[1.0, 2.0]])
    x = np.array([[0.3, -0.1]])
    z1, x1 = step(z, x, np.array([[5.0, 5.0]]), np.array([0.5]), 0.0)
    assert np.array_equal(z1, z) and np.array_equal(x1, x)


@given(z=states, x=states, u=states, dt=st.floats(1e-4, 2.0))
def test_no_damping_is_the_double_integrator(z: Arr, x: Arr, u: Arr, dt: float) -> None:
    z1, x1 = step(z, x, u, np.zeros(2), dt)
    np.testing.assert_allclose(x1, x + dt * u, rtol=1e-14, atol=1e-14)
    np.testing.assert_allclose(z1, z + dt * x + 0.5 * dt * dt * u, rtol=1e-14, atol=1e-13)


def _reference(z0: float, x0: float, u: float, a: float, t: float) -> tuple[float, float]:
    """The exact solution in 60-digit decimal arithmetic."""
    with decimal.localcontext() as ctx:
        ctx.prec = 60  # 60 digits: the cancellations below cost at most ~20 of them
        am, tm = Decimal(a), Decimal(t)
        e = (-am * tm).exp()
        if a == 0.0:
            p1, p2 = tm, tm * tm / 2
        else:
            p1 = (1 - e) / am
            p2 = (tm - p1) / am
        x = e * Decimal(x0) + p1 * Decimal(u)
        z = Decimal(z0) + p1 * Decimal(x0) + p2 * Decimal(u)
        return float(z), float(x)


@pytest.mark.parametrize(
    "a", [0.0, 1e-15, 1e-9, 9.99e-7, 1e-6, 1.01e-6, 5e-6, 1e-4, 1e-2, 0.099, 0.1, 0.101, 1.0, 30.0]
)
@pytest.mark.parametrize("t", [1e-3, 0.02, 1.0])
def test_small_damping_limits_against_high_precision(a: float, t: float) -> None:
    """Across the series / closed-form switches (a t = 1e-6, 0.1) the step stays exact to
    rounding: no jump, no cancellation in phi2 = (t - phi1) / a (regression: it lost up to
    ~5e-11 relative just above a t = 1e-6)."""
    z0, x0, u = 0.7, -0.3, 2.0
    z_ref, x_ref = _reference(z0, x0, u, a, t)
    z1, x1 = step(
        np.array([[z0, 0.0]]), np.array([[x0, 0.0]]), np.array([[u, 0.0]]), np.array([a]), t
    )
    assert x1[0, 0] == pytest.approx(x_ref, rel=1e-14, abs=1e-15)
    assert z1[0, 0] == pytest.approx(z_ref, rel=1e-14, abs=1e-15)


def test_vectorized_over_robots() -> None:
    rng = np.random.default_rng(0)
    z, x, u = (rng.normal(size=(5, 2)) for _ in range(3))
    a = np.array([0.0, 1e-9, 0.5, 2.0, 10.0])
    zs, xs = step(z, x, u, a, 0.05)
    for i in range(5):
        zi, xi = step(z[i : i + 1], x[i : i + 1], u[i : i + 1], a[i : i + 1], 0.05)
        assert np.array_equal(zi[0], zs[i]) and np.array_equal(xi[0], xs[i])


def test_energy() -> None:
    x = np.array([[3.0, 4.0], [0.0, 0.0], [-0.2, 0.0]])
    np.testing.assert_allclose(energy(x), [12.5, 0.0, 0.02])


def test_energy_peak_and_truth_message() -> None:
    x0 = np.array([[0.1, 0.0], [0.0, 0.0]])
    peak = EnergyPeak(x0)
    peak.update(np.array([[0.3, 0.0], [0.0, 0.1]]))
    last = np.array([[0.2, 0.0], [0.0, 0.05]])
    e = peak.update(last)
    np.testing.assert_allclose(e, [0.02, 0.00125])
    got = peak.take(last)
    assert got == pytest.approx([0.045, 0.005])
    assert peak.take(last) == pytest.approx([0.02, 0.00125])  # restarted at the current energy
    msg = truth_message(1.5, np.zeros((2, 2)), last, got)
    assert msg["t"] == 1.5 and msg["energy_peak"] == got
    assert msg["x"] == last.tolist() and msg["energy"] == pytest.approx([0.02, 0.00125])


def test_divergence_reasons() -> None:
    z = np.array([[0.0, 0.0], [60.0, 80.0]])
    x = np.zeros((2, 2))
    assert divergence(z, x, 200.0) is None
    assert divergence(z, x, 99.0) == "robot 1 is 100.0 m from the origin (> 99 m)"
    x[0, 1] = math.nan
    assert divergence(z, x, 200.0) == "robot 0 has a non-finite state"


@pytest.mark.parametrize("a", [0.0, 1e-9, 0.5, 3.0, 250.0])
@pytest.mark.parametrize("dt", [0.0, 1e-7, 0.001, 0.0333, 2.0])
def test_one_shared_damping_gives_the_array_result_bit_for_bit(a: float, dt: float) -> None:
    """The float fast path (every robot with the same damping) does the same float
    operations as the array path: the results are identical, not merely close."""
    rng = np.random.default_rng(7)
    z, x, u = (rng.normal(size=(5, 2)) for _ in range(3))
    fast = step(z, x, u, a, dt)
    slow = step(z, x, u, np.full(5, a), dt)
    assert np.array_equal(fast[0], slow[0]) and np.array_equal(fast[1], slow[1])


@pytest.mark.parametrize("dt", [2e-7, 1e-6, 1.6e-6, 2e-6, 2.4e-6, 0.15, 0.2, 0.25])
def test_one_shared_damping_is_bit_identical_at_the_series_switches(dt: float) -> None:
    """Around a t = 1e-6 (phi1's series) and a t = 0.1 (phi2's), a = 0.5: exactly at, just
    below and just above each switch. From rest at the origin the result is phi1 u, phi2 u
    themselves (not absorbed into z + ..., x + ...), so every bit of the phis is compared."""
    rng = np.random.default_rng(11)
    u = rng.normal(size=(4, 2))
    for z, x in ((np.zeros((4, 2)), np.zeros((4, 2))), (rng.normal(size=(4, 2)), u[::-1])):
        fast = step(z, x, u, 0.5, dt)
        slow = step(z, x, u, np.full(4, 0.5), dt)
        assert np.array_equal(fast[0], slow[0]) and np.array_equal(fast[1], slow[1])


@pytest.mark.parametrize(("a", "t"), [(5.0, 2e-7), (50.0, 2e-8), (0.5, 2e-6)])
def test_one_damping_and_an_array_of_it_agree_bit_for_bit_at_the_series_boundary(
    a: float, t: float
) -> None:
    # a t = 1e-6 exactly: both paths must take the same branch (the closed form there)
    assert a * t == 1e-6
    z = np.array([[0.3, -0.2], [1.0, 2.0]])
    x = np.array([[0.1, 0.4], [-0.7, 0.0]])
    u = np.array([[1.0, -1.0], [0.25, 0.5]])
    zs, xs = step(z, x, u, a, t)
    za, xa = step(z, x, u, np.full(2, a), t)
    assert zs.tolist() == za.tolist() and xs.tolist() == xa.tolist()
    em1 = math.expm1(-a * t)
    assert xs.tolist() == (x * (em1 + 1.0) + u * (-em1 / a)).tolist()
