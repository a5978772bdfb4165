"""One robot's controller (agent/controller.py): the budget from the energy identity with a
robot that does not start at rest, the dtcbf energy cap H(t0) + h0, the two holds, the
diagnostics record and the tick phases."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from numpy.typing import NDArray

from delayfleet.agent.controller import Controller, diag_message
from delayfleet.agent.filters import solve_passivity
from delayfleet.agent.law import nominal_input
from delayfleet.dynamics import step
from delayfleet.launch.sim import simulate
from delayfleet.scenario import ControlConfig
from delayfleet.schedule import phase_offset_ns, ticks_due
from tests.conftest import hexagon

Arr = NDArray[np.float64]

A = 0.5  # robot damping [1/s]
GAIN = 1.0
H0 = 0.02  # [J/kg]
X0 = np.array([0.15, -0.08])  # start velocity: |x0| = 0.17 m/s, H(t0) = 0.01445 J/kg
H_T0 = 0.5 * (0.15**2 + 0.08**2)
# a neighbour far beyond its desired distance: u_hat is large and the filters act
Z = np.array([0.0, 0.0])
ZN = np.array([[3.0, 1.0]])
D = np.array([0.5])


def config(**changes: object) -> ControlConfig:
    base = ControlConfig(
        rate_hz=50.0,
        passivity="dtcbf",
        alpha=2.0,
        kappa=1.0,
        h0=H0,
        hold="applied",
        solver="closed_form",
        speed_limit=0.2,
        phase="spread",
        neighbour_timeout_s=1.0,
    )
    return dataclasses.replace(base, **changes)  # type: ignore[arg-type]


def energy(x: Arr) -> float:
    return 0.5 * float(x @ x)


def x_after(x0: Arr, u: Arr, damping: float, t: float) -> Arr:
    """The exact held-input velocity after t [s] (the world's integrator)."""
    _, x = step(np.zeros((1, 2)), x0[None, :], u[None, :], np.array([damping]), t)
    return np.asarray(x[0], dtype=np.float64)


def test_h_is_h0_at_the_first_tick_whatever_the_start_velocity() -> None:
    """h = h0 + H(t0) - H(t): at t0 it is h0, not h0 - H(t0) (robots need not start at rest)."""
    ctl = Controller(config(passivity="none"), A, GAIN)
    out = ctl.step(Z, X0, ZN, D)
    assert out.energy == pytest.approx(H_T0, rel=1e-15)
    assert out.h == pytest.approx(H0, rel=1e-14)
    assert ctl.energy0 == pytest.approx(H_T0, rel=1e-15)


def test_h_follows_the_energy_identity_from_the_first_ticks_energy() -> None:
    ctl = Controller(config(passivity="none"), A, GAIN)
    ctl.step(Z, X0, ZN, D)
    x1 = np.array([0.05, 0.02])  # slower: energy went into the budget
    out = ctl.step(Z, x1, ZN, D)
    assert out.h == pytest.approx(H0 + H_T0 - energy(x1), rel=1e-14)
    x2 = np.array([0.2, 0.1])  # faster: energy came out of it; H(t0) is not re-read
    out = ctl.step(Z, x2, ZN, D)
    assert out.energy == pytest.approx(energy(x2), rel=1e-15)
    assert out.h == pytest.approx(H0 + H_T0 - energy(x2), rel=1e-14)
    assert ctl.energy0 == pytest.approx(H_T0, rel=1e-15)


def test_dtcbf_caps_the_energy_at_h_t0_plus_h0_over_the_period() -> None:
    """With a large u_hat the dtcbf ball is active: the held input drives |x(Ts)|^2 / 2
    exactly onto H_max - e^{-alpha Ts} h with H_max = H(t0) + h0 (and never above H_max
    during the period). With H_max = h0 alone the robot, already at 0.72 h0, would brake."""
    cfg = config(passivity="dtcbf")
    ctl = Controller(cfg, A, GAIN)
    ts = 0.02
    h_max = H_T0 + H0
    x = X0
    for tick in range(3):
        out = ctl.step(Z, x, ZN, D)
        assert out.filter.status == "active"
        h = H0 + H_T0 - energy(x)
        target = h_max - math.exp(-cfg.alpha * ts) * h
        x_end = x_after(x, out.u, A, ts)
        assert energy(x_end) == pytest.approx(target, rel=1e-12), tick
        for t in np.linspace(0.0, ts, 21):
            assert energy(x_after(x, out.u, A, float(t))) <= h_max * (1 + 1e-12)
        x = x_end
    assert energy(x) > H_T0  # the cap let it speed up, towards H(t0) + h0


def test_the_filter_gets_the_controllers_own_inputs() -> None:
    """u_hat from the formation law, the budget, damping, alpha, kappa, period and cap."""
    for mode in ("qp1", "qp2", "dtcbf", "speed_clip"):
        cfg = config(passivity=mode, alpha=1.5, kappa=0.3, speed_limit=0.25, rate_hz=40.0)
        ctl = Controller(cfg, A, 2.0)
        x1 = np.array([0.1, 0.12])
        ctl.step(Z, X0, ZN, D)
        out = ctl.step(Z, x1, ZN, D)
        u_hat = nominal_input(Z, ZN, D, 2.0)
        np.testing.assert_array_equal(out.u_hat, u_hat)
        ref = solve_passivity(
            mode,
            u_hat,
            x1,
            H0 + H_T0 - energy(x1),
            damping=A,
            alpha=1.5,
            kappa=0.3,
            period_s=0.025,
            energy_max=H_T0 + H0,
            speed_limit=0.25,
            solver=None,
        )
        assert out.filter.status == ref.status == "active", mode
        np.testing.assert_allclose(out.filter.u_t, ref.u_t, rtol=1e-13, atol=0)
        assert out.filter.sigma == pytest.approx(ref.sigma, rel=1e-13)
        assert out.neighbours == 1


def test_hold_applied_sends_u_t_minus_sigma_x_and_split_sends_sigma_as_damping() -> None:
    x = np.array([0.1, 0.05])
    applied = Controller(config(passivity="qp2", hold="applied", h0=0.0), A, GAIN)
    split = Controller(config(passivity="qp2", hold="split", h0=0.0), A, GAIN)
    a = applied.step(Z, x, ZN, D)
    s = split.step(Z, x, ZN, D)
    assert a.filter.sigma > 0.1  # qp2 injected damping
    np.testing.assert_allclose(a.u, a.filter.u_t - a.filter.sigma * x, rtol=1e-15)
    assert a.damping == 0.0
    np.testing.assert_array_equal(s.u, s.filter.u_t)
    assert s.damping == s.filter.sigma == a.filter.sigma
    # either way the input the robot feels at the tick is the same
    np.testing.assert_allclose(s.u - s.damping * x, a.u, rtol=1e-14)


def test_no_neighbour_no_input_and_the_piqp_solver_is_used_when_asked() -> None:
    ctl = Controller(config(passivity="qp2", solver="piqp"), A, GAIN)
    assert ctl.solver is not None
    assert Controller(config(solver="closed_form"), A, GAIN).solver is None
    out = ctl.step(Z, X0, np.zeros((0, 2)), np.zeros(0))
    assert out.neighbours == 0 and np.array_equal(out.u_hat, np.zeros(2))
    out = ctl.step(Z, X0, ZN, D)
    assert out.filter.solver_status.startswith("PIQP")
    assert out.neighbours == 1


def test_for_scenario_and_period() -> None:
    sc = hexagon("control.rate_hz=40", "robot.damping=0.7", "formation.gain=1.5")
    ctl = Controller.for_scenario(sc)
    assert (ctl.damping, ctl.gain, ctl.cfg) == (0.7, 1.5, sc.control)
    assert ctl.period_s == pytest.approx(0.025, rel=1e-15)
    assert ctl.energy0 is None


def test_diag_message_carries_every_field_of_the_tick() -> None:
    ctl = Controller(config(passivity="qp2", hold="split", h0=0.0), A, GAIN)
    out = ctl.step(Z, np.array([0.1, 0.05]), ZN, D)
    f = out.filter
    msg = diag_message(3, 17, 1.25, out)
    assert msg == {
        "t": 1.25,
        "robot": 3,
        "tick": 17,
        "u_hat": [out.u_hat[0], out.u_hat[1]],
        "u_t": [f.u_t[0], f.u_t[1]],
        "sigma": f.sigma,
        "u": [out.u[0], out.u[1]],
        "damping": out.damping,
        "h": out.h,
        "energy": out.energy,
        "constraint": f.constraint,
        "status": "active",
        "solver_status": "closed_form",
        "iterations": 0,
        "solve_time_us": f.solve_time_ns * 1e-3,
        "solve_cpu_us": f.solve_cpu_ns * 1e-3,
        "neighbours": 1,
        "intervention": pytest.approx(float(np.hypot(*(f.u_t - out.u_hat)))),
    }
    assert msg["damping"] == f.sigma > 0.0


def test_phase_offsets_spread_over_the_period_or_aligned() -> None:
    sc = hexagon()  # 6 robots at 50 Hz: 20 ms period
    period = sc.control.period_ns
    assert period == 20_000_000
    assert [phase_offset_ns(sc, i) for i in range(6)] == [(i * period) // 6 for i in range(6)]
    assert phase_offset_ns(sc, 5) == 16_666_666  # floor, not round
    aligned = hexagon("control.phase=aligned")
    assert [phase_offset_ns(aligned, i) for i in range(6)] == [0] * 6


def test_ticks_due_counts_every_robots_ticks_through_an_instant() -> None:
    sc = hexagon()  # robot i's tick k at i * 20 ms / 6 + k * 20 ms
    assert ticks_due(sc, -1) == 0
    assert ticks_due(sc, 0) == 1  # robot 0's tick 0 only
    assert ticks_due(sc, 3_333_332) == 1
    assert ticks_due(sc, 3_333_333) == 2  # robot 1's phase
    assert ticks_due(sc, 19_999_999) == 6
    assert ticks_due(sc, 20_000_000) == 7  # robot 0's tick 1
    assert ticks_due(hexagon("control.phase=aligned"), 20_000_000) == 12
    # what the simulator ticks over a run (its ticks are those before the end)
    short = hexagon("run.duration_s=0.5", "control.solver=closed_form")
    ticks = simulate(short).ticks
    assert ticks == ticks_due(short, 500_000_000 - 1) == 150


def test_nominal_input_is_the_formation_law_of_the_paper() -> None:
    """u_hat_i = k_p sum_j (|z_i - z_j|^2 - d_ij^2) (z_j - z_i), worked by hand.

    z_i = (1, 0); j = a at (1, 2), d = 0.5: z_j - z_i = (0, 2), 4 - 0.25 = 3.75 -> (0, 7.5);
    j = b at (4, 0), d = 2: (3, 0), 9 - 4 = 5 -> (15, 0); times k_p = 2: (30, 15).
    """
    z_i = np.array([1.0, 0.0])
    zn = np.array([[1.0, 2.0], [4.0, 0.0]])
    u = nominal_input(z_i, zn, np.array([0.5, 2.0]), 2.0)
    np.testing.assert_allclose(u, [30.0, 15.0], rtol=1e-15)
    assert u.shape == (2,) and u.dtype == np.float64
    # a neighbour closer than d pushes away: |z_i - z_j|^2 - d^2 = 0.25 - 1 < 0
    np.testing.assert_allclose(
        nominal_input(z_i, np.array([[1.5, 0.0]]), np.array([1.0]), 1.0), [-0.375, 0.0]
    )
    assert np.array_equal(nominal_input(z_i, np.zeros((0, 2)), np.zeros(0), 2.0), np.zeros(2))


def test_the_nominal_law_refuses_neighbours_and_lengths_that_do_not_pair() -> None:
    from delayfleet.agent.law import nominal_input

    with pytest.raises(ValueError, match="zip"):
        nominal_input(np.zeros(2), np.array([[1.0, 0.0], [0.0, 1.0]]), np.ones(3), 1.0)
