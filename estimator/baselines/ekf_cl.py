"""Centralized cooperative-localization EKF over the joint state of all robots.

State: the poses T_i = (x_i [m], y_i [m], theta_i [rad]) of the N robots of `initial_poses`, in the
reference frame; the joint 3N x 3N covariance P is on the right perturbations (GTSAM Pose2 tangent,
body frame): T_i,true = T_i Exp(e_i), e = (e_1 .. e_N), P = E[e e^T].

Prediction of robot i with an odometry piece (xi, S) (xi = twist dt, S = psd dt, factors.odometry):
  T_i <- T_i Exp(xi);   F = Ad(Exp(xi)^-1) (3x3);   G = I (S is already the covariance of the
  increment's right perturbation, the convention of factors.odometry.compose and of the graph's
  BetweenFactorPose2);   P_ii <- F P_ii F^T + G S G^T,   P_ij <- F P_ij (j != i).  Only robot i's
  rows and columns are touched.

Measurements (observer o, target t a robot or a known landmark l): innovation y, Jacobian H on the
involved robots' right perturbations and noise R of each kind in closed form, shared with the graph's
gate (estimator.measurement_model). Landmarks are known fixed points (LandmarkPosition); their
covariance C enters as R + H_l C H_l^T. A landmark measurement before its LandmarkPosition is
ignored (stats["unknown_landmark"]).

Update on the involved robots' columns a (joint, with all cross-correlations):
  S = H P_aa H^T + R,  K = P_:a H^T S^-1,  T_j <- T_j Exp((K y)_j) for every robot j,
  P <- (I - K H) P (I - K H)^T + K R K^T (Joseph form), then symmetrised.
Gating: d^2 = y^T S^-1 y > the chi-square quantile of gate_chi2 at dim y (estimator.gate.chi2_quantile)
rejects the measurement (stats["gated"]).
A non-finite or non-positive-definite S, a degenerate geometry (r ~ 0) or a non-finite result is
skipped (stats["skipped"]); the filter goes on.

World-frame errors (error_frame="world", the invariant EKF of Barrau & Bonnabel). The same filter
on left perturbations T_i,true = Exp(w_i) T_i, w_i = Ad(T_i) e_i (P_w = Ad P Ad^T blockwise):
  prediction  T_i <- T_i Exp(xi),  F = I,  P_ii += Ad(T_i) S Ad(T_i)^T  (T_i after the step), since
              Exp(w) T Exp(xi) Exp(n) = Exp(w) Exp(Ad(T Exp(xi)) n) T Exp(xi);
  update      H_w = H blockdiag(Ad(T_j)^-1),  T_j <- Exp((K y)_j) T_j.
Why: a rigid motion G = Exp(w) of the whole team changes no robot-to-robot measurement, and in world-
frame errors it is the direction (w, w, ..., w) whatever the estimate, so H_w (w, .., w) = 0 and F = I
at every linearisation point and the filter never gains information along it. In body-frame errors
that direction depends on the poses, H is evaluated at changing estimates, and the classic EKF
gains spurious information about the team's global pose (Huang, Mourikis & Roumeliotis, Auton.
Robots 2011): in MRCLAM DS6 relative mode its NEES is 43 and its ATE 0.81 m (world frame: 0.76, 0.26 m). `_marginal` reports
the body-frame covariance either way: Ad(T)^-1 P_w,ii Ad(T)^-T.
"""

from __future__ import annotations

import numpy as np

from fleetloc.estimator.baselines.base import TimeOrderedFilter, Xyt
from fleetloc.estimator.types import START_SIGMA
# the default gate (the 1 - 1e-5 chi-square quantile, see CooperativeEKF for why) is the graph's too
from fleetloc.estimator.gate import DEFAULT_GATE_CHI2, chi2_quantile
from fleetloc.estimator.measurement_model import SUPPORTED, DegenerateMeasurement, linearize
from fleetloc.factors.base import Observation
from fleetloc.factors.landmark_position import LandmarkPosition
from fleetloc.factors.odometry import adjoint, adjoint_inverse, compose_xyt, exp_xyt

__all__ = ["DEFAULT_GATE_CHI2", "ERROR_FRAMES", "CooperativeEKF", "oplus"]

ERROR_FRAMES = ("body", "world")  # the covariance's perturbations: right (T Exp(e)) or left (Exp(w) T)


def oplus(pose: Xyt, delta: np.ndarray) -> Xyt:
    """T Exp(delta): right perturbation of an (x, y, theta) pose by a tangent (vx, vy, w)."""
    return compose_xyt(pose, exp_xyt(delta))


def _left_oplus(pose: Xyt, delta: np.ndarray) -> Xyt:
    """Exp(delta) T: left (world-frame) perturbation of an (x, y, theta) pose."""
    return compose_xyt(exp_xyt(delta), pose)


class CooperativeEKF(TimeOrderedFilter):
    """Centralized cooperative-localization EKF (see module doc). name = "ekf".

    initial_poses: robot -> true initial (x, y, theta); other robots' data are ignored (counted)
    initial_sigma: initial standard deviations (x [m], y [m], theta [rad]) of every robot
    gate_chi2:     chi-square gate as a probability (an innovation beyond its quantile for the
                   measurement's dimension is rejected), or None for no gating. Default 0.99999:
                   on clean simulated data it rejects nothing and the RMSE equals the ungated
                   filter's (6 seeds: 0.0225 m both; 0.99 already costs accuracy), so it is the best
                   clean-data setting while still stopping a mislabelled or gross-outlier measurement
                   from corrupting the joint state, as the graph's robust kernel does. On MRCLAM DS6
                   (landmarks mode) it gives 0.18 m position RMSE vs 0.50 m ungated and 1.40 m at
                   0.999 (a gate too tight locks the filter out); the median NIS there is 1.46
                   (chi2(2): 1.39) with a heavy tail, i.e. real outliers.
    max_wait_s:    release / late-data window of TimeOrderedFilter [s]
    error_frame:   "body" (right perturbations, the classic EKF; the default of this class and of
                   the leap-frog baseline) or "world" (left perturbations, the invariant EKF: see the
                   module doc). The replay's "ekf" is "world": on MRCLAM DS6 it is as accurate in
                   pairwise terms, consistent (relative mode NEES 0.76, not 43) and 3x more accurate in
                   ATE in relative mode; "ekf_body" runs the classic one
    """

    name = "ekf"

    def __init__(self, initial_poses: dict[str, Xyt], initial_sigma: Xyt = START_SIGMA,
                 gate_chi2: float | None = DEFAULT_GATE_CHI2, max_wait_s: float = 1.0,
                 error_frame: str = "body") -> None:
        super().__init__(list(initial_poses), max_wait_s)
        if gate_chi2 is not None and not 0.0 < gate_chi2 < 1.0:
            raise ValueError(f"gate_chi2={gate_chi2!r}: a probability in (0, 1) or None")
        if error_frame not in ERROR_FRAMES:
            raise ValueError(f"error_frame={error_frame!r}: one of {', '.join(ERROR_FRAMES)}")
        self._world = error_frame == "world"
        n = len(self.robots)
        self._index = {r: i for i, r in enumerate(self.robots)}
        self._x: list[Xyt] = [tuple(float(v) for v in initial_poses[r]) for r in self.robots]
        p0 = np.diag(np.square(np.asarray(initial_sigma, dtype=float)))
        self._P = np.zeros((3 * n, 3 * n))
        for i, x in enumerate(self._x):
            ad = adjoint(*x) if self._world else np.eye(3)
            self._P[3 * i:3 * i + 3, 3 * i:3 * i + 3] = ad @ p0 @ ad.T
        self._eye = np.eye(3 * n)
        self._gate = None if gate_chi2 is None else {m: chi2_quantile(gate_chi2, m) for m in (1, 2, 3)}
        self._landmarks: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        self._columns: dict[tuple[str, ...], np.ndarray] = {}

    # ---- hooks ----------------------------------------------------------------------------------
    def _involves(self, obs: Observation) -> tuple[str, ...] | None:
        if not isinstance(obs, SUPPORTED):
            self.stats["ignored_kind"] += 1
            return None
        return super()._involves(obs)

    def _on_landmark(self, obs: LandmarkPosition) -> None:
        self._landmarks[obs.landmark] = (np.asarray(obs.xy_m, dtype=float), np.asarray(obs.cov_2x2, dtype=float))

    def _marginal(self, robot: str) -> tuple[Xyt, np.ndarray]:
        k = 3 * self._index[robot]
        x, p = self._x[self._index[robot]], self._P[k:k + 3, k:k + 3]
        if self._world:
            ad_inv = adjoint_inverse(*x)
            p = ad_inv @ p @ ad_inv.T
        return x, p

    def _predict(self, robot: str, xi: np.ndarray, s: np.ndarray) -> None:
        """T_i <- T_i Exp(xi); P_i: <- F P_i:, P_:i <- P_:i F^T, P_ii += S (world frame: F = I,
        P_ii += Ad(T_i) S Ad(T_i)^T)."""
        i = self._index[robot]
        k = 3 * i
        P = self._P
        if self._world:
            self._x[i] = oplus(self._x[i], xi)
            ad = adjoint(*self._x[i])
            P[k:k + 3, k:k + 3] += ad @ s @ ad.T
            return
        f = adjoint_inverse(*exp_xyt(xi))
        rows = f @ P[k:k + 3, :]
        P[k:k + 3, :] = rows
        P[:, k:k + 3] = rows.T
        P[k:k + 3, k:k + 3] = rows[:, k:k + 3] @ f.T + s
        self._x[i] = oplus(self._x[i], xi)

    def _apply(self, obs: Observation) -> None:
        observer = self._x[self._index[obs.robot]]
        if obs.target_kind == "landmark":
            landmark = self._landmarks.get(obs.target)
            if landmark is None:
                self.stats["unknown_landmark"] += 1
                return
            target, robots = landmark[0], (obs.robot,)
        else:
            target, robots = self._x[self._index[obs.target]], (obs.robot, obs.target)
        try:
            lin = linearize(obs, observer, target)
        except DegenerateMeasurement:
            self.stats["skipped"] += 1
            return
        R = lin.R if lin.H_landmark is None else lin.R + lin.H_landmark @ landmark[1] @ lin.H_landmark.T
        H = lin.H
        if self._world:  # e_j = Ad(T_j)^-1 w_j
            H = np.hstack([H[:, 3 * j:3 * j + 3] @ adjoint_inverse(*self._x[self._index[r]])
                           for j, r in enumerate(robots)])
        self._update(robots, lin.y, H, R)

    # ---- the joint update -----------------------------------------------------------------------
    def _cols(self, robots: tuple[str, ...]) -> np.ndarray:
        cols = self._columns.get(robots)
        if cols is None:
            cols = np.concatenate([np.arange(3 * self._index[r], 3 * self._index[r] + 3) for r in robots])
            self._columns[robots] = cols
        return cols

    def _update(self, robots: tuple[str, ...], y: np.ndarray, H: np.ndarray, R: np.ndarray) -> bool:
        """EKF update of the joint state with a measurement on `robots`' columns; False if not applied."""
        cols = self._cols(robots)
        P = self._P
        pht = P[:, cols] @ H.T  # 3N x m
        s = H @ pht[cols] + R
        if not (np.all(np.isfinite(s)) and np.all(np.isfinite(y))):
            self.stats["skipped"] += 1
            return False
        try:
            np.linalg.cholesky(s)
            s_inv = np.linalg.inv(s)
        except np.linalg.LinAlgError:
            self.stats["skipped"] += 1
            return False
        if self._gate is not None and float(y @ s_inv @ y) > self._gate[len(y)]:
            self.stats["gated"] += 1
            return False
        K = pht @ s_inv
        a = self._eye.copy()
        a[:, cols] -= K @ H
        p_new = a @ P @ a.T + K @ R @ K.T
        p_new = 0.5 * (p_new + p_new.T)
        dx = K @ y
        if not (np.all(np.isfinite(p_new)) and np.all(np.isfinite(dx))):
            self.stats["skipped"] += 1
            return False
        self._P = p_new
        if self._world:
            self._x = [_left_oplus(x, dx[3 * j:3 * j + 3]) for j, x in enumerate(self._x)]
        else:
            self._x = [oplus(x, dx[3 * j:3 * j + 3]) for j, x in enumerate(self._x)]
        self.stats["applied"] += 1
        return True
