"""PIQP against the closed forms, input validation before PIQP, explicit fallbacks.

Tolerance. PiqpSolver runs PIQP with eps_abs = 1e-9 and eps_rel = 1e-10 on the primal and
dual residuals; its duality-gap test keeps PIQP's defaults (1e-8 absolute, 1e-9 relative).
The error that leaves in the solution is ~ gap / multiplier: passivity_qp therefore gives
the constraint a unit-norm row and balances qp2's cost (see its docstring), after which
the largest error over 12 000 random problems (|x| from 1e-9 to 10, kappa from 1e-9 to
1e3) was 7e-7 relative to the size of the problem, 1 + |u_hat| + |u|. Before that
balancing it was 3e-3 at kappa = 1e-9 (the paper's value), and PIQP reported
PIQP_SOLVED for inputs that ignored the constraint at |x| ~ 1e-7. We compare what reaches
the robot, the applied input u = u_t - sigma x, with a tolerance of 1e-5 times that size:
a margin of ten over the worst case seen, < 2e-7 m/s of velocity over a 20 ms period for
|u_hat| ~ 1 m/s^2, far below anything the analysis measures, and four orders of
magnitude below the corrections the filter makes when active. sigma itself is compared
through sigma |x| (its effect on u): with kappa = 1e-9 sigma alone is large and
ill-determined.
"""

from __future__ import annotations

import math

import numpy as np
import piqp
import pytest
from hypothesis import event, given
from hypothesis import strategies as st
from numpy.typing import NDArray

from delayfleet.agent.filters import FilterOutput, passivity_qp, qp_closed_form, solve_passivity
from delayfleet.agent.qp import PiqpSolver, QpProblem
from delayfleet.errors import DelayfleetError, SolverInputError
from tests.test_filters import ZERO, log_floats, vectors

Arr = NDArray[np.float64]
TOL = 1e-5


def _both(
    u_hat: Arr, x: Arr, a: float, alpha: float, h: float, kappa: float, mode: str
) -> tuple[FilterOutput, FilterOutput]:
    """(PIQP, closed form) outputs of qp1 or qp2 on the same problem."""
    outs = [
        solve_passivity(
            "qp2" if mode == "qp2" else "qp1",
            u_hat,
            x,
            h,
            damping=a,
            alpha=alpha,
            kappa=kappa,
            period_s=0.02,
            energy_max=1.0,
            speed_limit=0.2,
            solver=solver,
        )
        for solver in (PiqpSolver(), None)
    ]
    return outs[0], outs[1]


@given(
    u_hat=vectors(-3.0, 2.0),
    x=st.one_of(st.just(ZERO), vectors(-9.0, -6.0), vectors(-3.0, 1.0)),
    a=st.one_of(st.just(0.0), st.floats(1e-6, 5.0)),
    alpha=st.floats(0.01, 10.0),
    h=st.one_of(st.just(0.0), st.floats(-0.5, 0.5)),
    kappa=log_floats(-9.0, 3.0),
    mode=st.sampled_from(["qp1", "qp2"]),
)
def test_piqp_agrees_with_the_closed_form(
    u_hat: Arr, x: Arr, a: float, alpha: float, h: float, kappa: float, mode: str
) -> None:
    p, c = _both(u_hat, x, a, alpha, h, kappa, mode)
    event(f"{mode} closed form {c.status}, piqp {p.status}")
    norm_x = math.hypot(float(x[0]), float(x[1]))
    if p.status in ("fallback_closed_form", "infeasible"):
        # PIQP failed: the closed form's answer, with PIQP's status kept for the log
        assert p.solver_status.startswith("PIQP_") and p.solver_status != "PIQP_SOLVED"
        assert np.array_equal(p.u_t, c.u_t) and p.sigma == c.sigma
        assert (p.status == "infeasible") == (c.status == "infeasible")
        # it only happens where the problem is degenerate: near rest
        assert norm_x < 1e-3 or c.status == "infeasible"
        return
    assert p.solver_status == "PIQP_SOLVED"
    if c.status == "infeasible":
        # x = 0, h < 0, but alpha h within PIQP's absolute tolerance of satisfying 0 <= alpha h
        assert norm_x == 0.0 and alpha * -h <= 1e-9
        return
    u_piqp = p.u_t - p.sigma * x
    u_cf = c.u_t - c.sigma * x
    # relative to the problem's own size: with h < 0 and small x the exact input is large
    scale = TOL * (1.0 + float(np.abs(u_hat).max()) + float(np.abs(u_cf).max()))
    assert np.abs(u_piqp - u_cf).max() <= scale
    assert np.abs(p.u_t - c.u_t).max() <= scale + abs(p.sigma - c.sigma) * norm_x
    assert abs(p.sigma - c.sigma) * norm_x <= scale
    assert p.constraint >= -scale * (1.0 + norm_x)
    # the status is judged on what the robot receives, not on solver noise in sigma
    if p.status != c.status:
        assert np.abs(u_cf - u_hat).max() <= 2e-6 * (1.0 + float(np.abs(u_hat).max()))


@pytest.mark.parametrize("kappa", [1e-9, 1e-3, 1.0, 1e3])
@pytest.mark.parametrize("mode", ["qp1", "qp2"])
def test_piqp_active_and_inactive(kappa: float, mode: str) -> None:
    x = np.array([0.15, -0.05])
    a, alpha, h = 0.5, 2.0, 0.01
    inactive = np.array([-1.0, 0.5])  # pushes against x: g0 > 0
    active = 5.0 * x / float(np.hypot(*x))  # pushes along x, beyond the budget
    for u_hat, expected in ((inactive, "inactive"), (active, "active")):
        p, c = _both(u_hat, x, a, alpha, h, kappa, mode)
        assert c.status == expected
        assert p.status == expected
        assert p.iterations > 0
        np.testing.assert_allclose(p.u_t - p.sigma * x, c.u_t - c.sigma * x, atol=TOL * 6)


def test_x_exactly_zero() -> None:
    u_hat = np.array([1.0, 2.0])
    for mode in ("qp1", "qp2"):
        p, c = _both(u_hat, ZERO, 0.5, 2.0, 0.0, 1.0, mode)
        assert c.status == "inactive"
        np.testing.assert_allclose(p.u_t, u_hat, atol=1e-6)


def test_failed_solve_is_explicit_infeasible() -> None:
    """x = 0 and h < 0: no input satisfies alpha h >= 0; PIQP must say so, and the filter
    reports 'infeasible' with PIQP's own status and zero input (never a silent NaN)."""
    solver = PiqpSolver()
    sol = solver.solve(passivity_qp(np.array([1.0, 0.0]), ZERO, 0.5, 2.0, -0.1, 1.0, True))
    assert not sol.found
    assert sol.status == "PIQP_PRIMAL_INFEASIBLE"
    assert np.all(np.isnan(sol.x))
    out = solve_passivity(
        "qp2",
        np.array([1.0, 0.0]),
        ZERO,
        -0.1,
        damping=0.5,
        alpha=2.0,
        kappa=1.0,
        period_s=0.02,
        energy_max=0.02,
        speed_limit=0.2,
        solver=solver,
    )
    assert out.status == "infeasible"
    assert out.solver_status == "PIQP_PRIMAL_INFEASIBLE"
    assert np.array_equal(out.u_t, ZERO) and out.sigma == 0.0


def test_failed_solve_falls_back_to_the_closed_form() -> None:
    """A PIQP failure on a feasible problem (here: one iteration allowed) gives the exact
    closed-form answer with status 'fallback_closed_form', and PIQP's status kept."""
    x = np.array([0.2, 0.1])
    u_hat = np.array([3.0, 1.0])
    out = solve_passivity(
        "qp2",
        u_hat,
        x,
        0.0,
        damping=0.5,
        alpha=2.0,
        kappa=1.0,
        period_s=0.02,
        energy_max=0.02,
        speed_limit=0.2,
        solver=PiqpSolver(max_iter=1),
    )
    assert out.status == "fallback_closed_form"
    assert out.solver_status == "PIQP_MAX_ITER_REACHED"
    u_t, sigma, status = qp_closed_form(u_hat, x, 0.5, 2.0, 0.0, 1.0, True)
    assert status == "active"
    assert np.array_equal(out.u_t, u_t) and out.sigma == sigma


# ------------------------------------------------------------------------- validation


def _good() -> QpProblem:
    return passivity_qp(np.array([1.0, 0.0]), np.array([0.1, 0.2]), 0.5, 2.0, 0.01, 1.0, True)


def _with(**changes: Arr) -> QpProblem:
    g = _good()
    fields = {"P": g.P, "c": g.c, "G": g.G, "h_u": g.h_u, "x_l": g.x_l, **changes}
    return QpProblem(**fields)


BAD = {
    "P not square": _with(P=np.eye(2)),
    "P 1-D": _with(P=np.ones(3)),
    "c 2-D": _with(c=np.zeros((3, 1))),
    "c empty": _with(c=np.zeros(0)),
    "G columns": _with(G=np.ones((1, 2))),
    "G 1-D": _with(G=np.ones(3)),
    "h_u length": _with(h_u=np.ones(2)),
    "x_l length": _with(x_l=np.zeros(2)),
    "P nan": _with(P=np.diag([2.0, np.nan, 2.0])),
    "c inf": _with(c=np.array([0.0, np.inf, 0.0])),
    "G nan": _with(G=np.array([[np.nan, 0.0, 0.0]])),
    "h_u inf": _with(h_u=np.array([np.inf])),
    "x_l nan": _with(x_l=np.array([0.0, np.nan, 0.0])),
    "x_l +inf": _with(x_l=np.array([0.0, np.inf, 0.0])),
}


@pytest.mark.parametrize("name", sorted(BAD))
def test_validate_rejects_bad_problems_before_piqp(
    name: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    problem = BAD[name]
    with pytest.raises(SolverInputError):
        problem.validate()

    def forbidden(*args: object, **kwargs: object) -> None:
        raise AssertionError("PIQP was handed an invalid problem")

    monkeypatch.setattr(piqp, "DenseSolver", forbidden)  # what agent/qp.py calls
    with pytest.raises(SolverInputError) as info:
        PiqpSolver().solve(problem)
    assert isinstance(info.value, DelayfleetError)


def test_validate_accepts_minus_infinity_bounds() -> None:
    _good().validate()  # x_l = (-inf, -inf, 0)


def test_non_finite_measurement_never_reaches_piqp(monkeypatch: pytest.MonkeyPatch) -> None:
    def forbidden(*args: object, **kwargs: object) -> None:
        raise AssertionError("PIQP was handed a non-finite problem")

    monkeypatch.setattr(piqp, "DenseSolver", forbidden)  # what agent/qp.py calls
    with pytest.raises(SolverInputError):
        solve_passivity(
            "qp2",
            np.array([1.0, 0.0]),
            np.array([np.nan, 0.0]),
            0.0,
            damping=0.5,
            alpha=2.0,
            kappa=1.0,
            period_s=0.02,
            energy_max=0.02,
            speed_limit=0.2,
            solver=PiqpSolver(),
        )


def test_solution_reports_time_and_iterations() -> None:
    sol = PiqpSolver().solve(_good())
    assert sol.found and sol.status == "PIQP_SOLVED"
    assert sol.iterations > 0 and sol.solve_time_ns > 0
    assert sol.x.shape == (3,)


@pytest.mark.parametrize("axis", [0, 1])
def test_qp2_is_active_when_its_sigma_and_its_input_change_balance(axis: int) -> None:
    """With kappa = |x|^2 the QP's u_t - u_hat and sigma x are equal and opposite halves of
    what the robot receives: u_t - sigma x - u_hat = -lambda x. The status is judged on that,
    not on u_t + sigma x - u_hat, which is zero here (x along one axis: in that component)."""
    x = np.zeros(2)
    x[axis] = 0.5
    u_hat = np.array([0.7, 0.7])
    u_hat[axis] = 3.0  # along x: pumps energy, the filter must act
    p, c = _both(u_hat, x, 0.5, 1.0, 0.0, 0.25, "qp2")
    assert c.status == "active" and p.status == "active"
    assert p.sigma > 0.1  # the damping injection carries half of the change
    np.testing.assert_allclose(p.u_t - u_hat, -p.sigma * x, atol=1e-6)


def test_qp1_reports_a_small_but_real_move_as_active() -> None:
    # u_hat breaks the passivity constraint by 2.5e-6: the move is 2.5e-6 (PIQP's error
    # ~1e-8), above the "moved" tolerance 1e-6 (1 + max|u_hat|) = 2e-6
    p, c = _both(np.array([2.5e-6, 1.0]), np.array([1.0, 0.0]), 0.0, 1.0, 0.0, 1.0, "qp1")
    assert c.status == "active" and p.status == "active"
    assert abs(float(p.u_t[0])) < 1e-7


def test_piqp_solves_a_badly_scaled_qp2_thanks_to_the_row_scaling() -> None:
    # |x| spans 1e-10 and 0.1: without the passivity row scaled by 1/|x|, PIQP runs out of
    # iterations here (measured) and the closed form's answer is used instead
    for x in (np.array([1e-10, 0.1]), np.array([0.0, 1e-7])):
        p, c = _both(np.array([0.2, 1.0]), x, 0.5, 1.0, 0.0, 1e-9, "qp2")
        assert (p.status, p.solver_status) == ("active", "PIQP_SOLVED"), x
        assert c.status == "active"


def test_piqp_at_rest_with_a_budget_below_zero_by_less_than_its_tolerance_is_solved() -> None:
    # x = 0: the row is left unscaled (scale 1), so it reads 0 <= alpha h, and alpha h =
    # -6e-10 is within PIQP's absolute tolerance 1e-9 (any other scale at rest would move
    # that boundary: scaled by 2, PIQP reports this problem infeasible)
    p, _c = _both(np.array([0.3, -0.2]), np.zeros(2), 0.5, 1.0, -6e-10, 1.0, "qp1")
    assert (p.status, p.solver_status) == ("inactive", "PIQP_SOLVED")
    assert p.u_t.tolist() == pytest.approx([0.3, -0.2], abs=1e-9)
