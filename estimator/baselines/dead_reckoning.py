"""Dead reckoning: each robot integrates its own odometry from its true initial pose.

State per robot: T = (x [m], y [m], theta [rad]) in the reference frame and its 3x3 covariance P in
GTSAM Pose2 tangent coordinates (body frame, right perturbation T_true = T Exp(e)).
Prediction with an odometry piece (xi, S) (factors.odometry: xi = twist * dt, S = psd * dt):
  T <- T Exp(xi),  P <- F P F^T + S,  F = Ad(Exp(xi)^-1)     (factors.odometry.compose)
All measurements are ignored (counted in stats["ignored_kind"]). The lower bound every method must beat.
"""

from __future__ import annotations

import numpy as np

from fleetloc.estimator.baselines.base import TimeOrderedFilter, Xyt, propagate
from fleetloc.estimator.types import START_SIGMA
from fleetloc.factors.base import Observation


class DeadReckoning(TimeOrderedFilter):
    """Odometry-only baseline. name = "deadreckoning".

    initial_poses: robot -> true initial (x, y, theta); robots not listed are ignored (counted)
    initial_sigma: standard deviations (x [m], y [m], theta [rad]) of the initial covariance
    """

    name = "deadreckoning"

    def __init__(self, initial_poses: dict[str, Xyt], initial_sigma: Xyt = START_SIGMA,
                 max_wait_s: float = 1.0) -> None:
        super().__init__(list(initial_poses), max_wait_s)
        p0 = np.diag(np.square(np.asarray(initial_sigma, dtype=float)))
        self._pose: dict[str, Xyt] = {r: tuple(float(v) for v in p) for r, p in initial_poses.items()}
        self._cov: dict[str, np.ndarray] = {r: p0.copy() for r in initial_poses}

    def _involves(self, obs: Observation) -> tuple[str, ...] | None:
        self.stats["ignored_kind"] += 1
        return None

    def _predict(self, robot: str, xi: np.ndarray, s: np.ndarray) -> None:
        self._pose[robot], self._cov[robot] = propagate(self._pose[robot], self._cov[robot], xi, s)

    def _marginal(self, robot: str) -> tuple[Xyt, np.ndarray]:
        return self._pose[robot], self._cov[robot]

    def _apply(self, obs: Observation) -> None:  # never called: nothing is queued
        raise AssertionError("dead reckoning applies no measurements")
