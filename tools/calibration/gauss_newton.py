"""Gauss-Newton on the calibration problem (solver.Evaluator): the banded Schur step and the line search.

The pose block of the normal equations is a band once Evaluator.columns numbers the nodes in time
order (a measurement joins two nodes near in time, an odometry factor two adjacent ones): it is
factored by banded Cholesky, the parameters are eliminated through its Schur complement
S = C - B^T A^-1 B, and S^-1 is the parameters' covariance (significance).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from fleetloc.tools.calibration.odometry_model import compose
from fleetloc.tools.calibration.solver import Evaluator, Linearised, Solution
from fleetloc.estimator.metrics import se2_exp

BACKTRACK = 6


class BandFactor:
    """Cholesky factor of a symmetric positive definite sparse matrix stored as a band (the pose
    block in Evaluator.columns' time-major order): `solve(rhs)` for one or many right-hand sides."""

    def __init__(self, a: sp.spmatrix) -> None:
        from scipy.linalg import cholesky_banded

        coo = sp.triu(a).tocoo()
        self.u = int(np.max(coo.col - coo.row)) if coo.nnz else 0
        ab = np.zeros((self.u + 1, a.shape[0]))
        ab[self.u + coo.row - coo.col, coo.col] = coo.data
        self.c = cholesky_banded(ab, lower=False, check_finite=False)

    def solve(self, rhs: np.ndarray) -> np.ndarray:
        from scipy.linalg import cho_solve_banded

        return cho_solve_banded((self.c, False), rhs, check_finite=False)


@dataclass(frozen=True)
class StepResult:
    iterations: int
    cost: float
    converged: bool


def schur_solve(lin: Linearised, damping: float = 0.0):
    """Gauss-Newton step (d_pose, d_theta) of min |r + J d|^2 (+ damping |d|^2 scaled by the
    diagonal), by the Schur complement on the parameters; also the factor of the pose block, B and
    the reduced matrix S for covariances and probes."""
    jp, jt, r = lin.j_pose, lin.j_theta, lin.r
    a = (jp.T @ jp).tocsc()
    b = np.asarray(jp.T @ jt)
    c = jt.T @ jt
    ga, gt = jp.T @ r, jt.T @ r
    damping = max(damping, 1e-10)  # numerically singular pose blocks (a node seen by nothing) stay solvable
    if damping:
        a = a + sp.diags(damping * np.maximum(a.diagonal(), 1e-9))
        c = c + np.diag(damping * np.maximum(np.diag(c), 1e-9))
    lu = BandFactor(a)
    ainv_b = lu.solve(b) if b.shape[1] else np.zeros((a.shape[0], 0))
    s = c - b.T @ ainv_b
    ainv_ga = lu.solve(ga)
    dt = np.linalg.solve(s, -(gt - b.T @ ainv_ga)) if len(gt) else np.zeros(0)
    dp = -ainv_ga - ainv_b @ dt
    return dp, dt, (lu, b, s, ainv_b)


def apply_step(ev: Evaluator, sol: Solution, dp: np.ndarray, dt: np.ndarray) -> Solution:
    new = sol.copy()
    counts = ev.active_nodes(sol)
    colmap = ev.columns(counts)
    for k, n in enumerate(counts):
        if n:
            d = dp[colmap[k][:, None] + np.arange(3)]
            new.poses[k][:n] = compose(sol.poses[k][:n], se2_exp(d) * [1, 1, 0] + np.c_[np.zeros((n, 2)), d[:, 2]])
    new.theta[ev.free_idx] += dt
    return new


def optimise(ev: Evaluator, sol: Solution, max_iterations: int = 20, tol: float = 1e-6) -> tuple[Solution, StepResult]:
    """Gauss-Newton with IRLS weights re-taken at each linearisation and a backtracking line search
    on the robust cost (one factorisation per iteration; a step that does not lower the cost is
    halved up to BACKTRACK times)."""
    cost = ev.linearise_cost(sol)
    it = 0
    converged = False
    for it in range(1, max_iterations + 1):
        lin = ev.linearise(sol)
        dp, dt, _ = schur_solve(lin, 1e-8)
        step, improved = 1.0, False
        for _ in range(BACKTRACK):
            cand = apply_step(ev, sol, step * dp, step * dt)
            c_new = ev.linearise_cost(cand)
            if c_new <= cost:
                improved = True
                break
            step *= 0.5
        if not improved:
            converged = True
            break
        rel = (cost - c_new) / max(cost, 1e-12)
        sol, cost = cand, c_new
        if rel < tol:
            converged = True
            break
    return sol, StepResult(it, cost, converged)
