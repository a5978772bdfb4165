"""Small dense QPs on PIQP, treated as data (after qpsolvers).

A :class:`QpProblem` goes in; a :class:`QpSolution` comes out with ``found``, the PIQP
status, iterations and the solve time. Shapes and finiteness are validated before PIQP
sees the arrays: PIQP does not raise on bad input, it prints to stderr and the next solve
segfaults (docs/facts.md). A failed solve is reported as ``found = False``, never swallowed;
the caller decides the fallback and logs it.

Problem form::

    minimize    1/2 w' P w + c' w
    subject to  G w <= h_u,   x_l <= w
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
import piqp
from numpy.typing import NDArray

from delayfleet.errors import SolverInputError
from delayfleet.values import value

__all__ = ["PiqpSolver", "QpProblem", "QpSolution"]

Arr = NDArray[np.float64]


@dataclass(frozen=True)
class QpProblem:
    """Dense QP with one-sided inequalities and lower bounds.

    Attributes
    ----------
    P: (n, n) symmetric positive semi-definite cost.
    c: (n,) linear cost.
    G: (m, n) inequality matrix.
    h_u: (m,) inequality upper bounds.
    x_l: (n,) lower bounds (-inf for none).
    """

    P: Arr
    c: Arr
    G: Arr
    h_u: Arr
    x_l: Arr

    def validate(self) -> None:
        """Raise :class:`SolverInputError` unless every array has the right shape and is finite."""
        n = self.c.shape[0] if self.c.ndim == 1 else -1
        if n < 1:
            raise SolverInputError(f"c must be a non-empty vector, got shape {self.c.shape}")
        if self.P.shape != (n, n):
            raise SolverInputError(f"P must be ({n}, {n}), got {self.P.shape}")
        if self.G.ndim != 2 or self.G.shape[1] != n:
            raise SolverInputError(f"G must be (m, {n}), got {self.G.shape}")
        if self.h_u.shape != (self.G.shape[0],):
            raise SolverInputError(f"h_u must be ({self.G.shape[0]},), got {self.h_u.shape}")
        if self.x_l.shape != (n,):
            raise SolverInputError(f"x_l must be ({n},), got {self.x_l.shape}")
        # one sum per array, on floats (tiny arrays: cheaper than numpy reductions): a sum
        # is finite iff every entry is (an overflow to inf is rejected too, which is what
        # we want for a QP this small)
        total = (
            sum(self.P.ravel().tolist())
            + sum(self.c.tolist())
            + sum(self.G.ravel().tolist())
            + sum(self.h_u.tolist())
        )
        if not math.isfinite(total):
            bad = [n for n in ("P", "c", "G", "h_u") if not np.isfinite(getattr(self, n)).all()]
            raise SolverInputError(f"{', '.join(bad) or 'the arrays'} have non-finite entries")
        if any(v != v or v == math.inf for v in self.x_l.tolist()):
            raise SolverInputError("x_l must be finite or -inf")


@value
class QpSolution:
    """Result of one solve.

    Attributes
    ----------
    x: (n,) solution, or NaN where no solution was found.
    found: True when PIQP reports PIQP_SOLVED.
    status: PIQP status name (e.g. ``PIQP_SOLVED``, ``PIQP_PRIMAL_INFEASIBLE``).
    iterations: interior-point iterations.
    solve_time_ns: wall time of setup + solve, measured around the PIQP calls [ns].
    """

    x: Arr
    found: bool
    status: str
    iterations: int
    solve_time_ns: int


class PiqpSolver:
    """A PIQP dense solver with tight tolerances, one per controller (not thread-safe).

    The PIQP workspace is kept from one solve to the next and given the new data with
    ``update`` (its dimensions are the same every tick): 13 us per solve against 19 us for
    a new solver and ``setup`` (measured on this project's machine). PIQP does not warm
    start from the previous solution: the iterations are those of a fresh solve (checked
    on 4000 random filter problems), the solution equal to its last few bits. After a
    solve that did not end in PIQP_SOLVED, or on a change of dimensions, the next solve
    starts from a new workspace.
    """

    def __init__(self, eps_abs: float = 1e-9, eps_rel: float = 1e-10, max_iter: int = 100) -> None:
        self.eps_abs = eps_abs
        self.eps_rel = eps_rel
        self.max_iter = max_iter
        self._solver: piqp.DenseSolver | None = None
        self._dims: tuple[int, int] = (0, 0)

    def _workspace(self, problem: QpProblem) -> piqp.DenseSolver:
        dims = problem.G.shape
        solver = self._solver
        if solver is not None and dims == self._dims:
            solver.update(P=problem.P, c=problem.c, G=problem.G, h_u=problem.h_u, x_l=problem.x_l)
            return solver
        solver = piqp.DenseSolver()
        solver.settings.eps_abs = self.eps_abs
        solver.settings.eps_rel = self.eps_rel
        solver.settings.max_iter = self.max_iter
        solver.settings.verbose = False
        solver.setup(P=problem.P, c=problem.c, G=problem.G, h_u=problem.h_u, x_l=problem.x_l)
        self._solver, self._dims = solver, (int(dims[0]), int(dims[1]))
        return solver

    def solve(self, problem: QpProblem) -> QpSolution:
        problem.validate()
        start = time.perf_counter_ns()
        solver = self._workspace(problem)
        status = solver.solve()
        elapsed = time.perf_counter_ns() - start
        found = status == piqp.PIQP_SOLVED
        if not found:
            self._solver = None  # start the next solve afresh
        x = (
            np.array(solver.result.x, dtype=np.float64)
            if found
            else np.full(problem.c.shape, np.nan)
        )
        name = getattr(status, "name", str(status))
        return QpSolution(x, bool(found), name, int(solver.result.info.iter), elapsed)
