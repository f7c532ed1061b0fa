"""Centralized cooperative-localization EKF over the joint state of all robots.

State: the poses T_i = (x_i [m], y_i [m], theta_i [rad]) of the N robots of `initial_poses`, in the
reference frame; the joint 3N x 3N covariance P is on the right perturbations (GTSAM Pose2 tangent,
body frame): T_i,true = T_i Exp(e_i), e = (e_1 .. e_N), P = E[e e^T].

Prediction of robot i with an odometry piece (xi, S) (xi = twist dt, S = psd dt, factors.odometry):
  T_i <- T_i Exp(xi);   F = Ad(Exp(xi)^-1) (3x3);   G = I (S is already the covariance of the
  increment's right perturbation, the convention of factors.odometry.compose and of the graph's
  BetweenFactorPose2);   P_ii <- F P_ii F^T + G S G^T,   P_ij <- F P_ij (j != i).  Only robot i's
  rows and columns are touched.

Measurements (observer o, target t a robot or a known landmark l, q = R_o^T (p_t - p_o), r = |q|):
  dq/de_o = [[-1, 0, q_y], [0, -1, -q_x]],  dq/de_t = [R_o^T R_t, 0],  dq/dp_l = R_o^T
  RelativePosition  h = q                      dh/dq = I2              R = cov_2x2
  Range             h = r                      dh/dq = q^T / r         R = sigma_m^2
  Bearing           h = atan2(q_y, q_x)        dh/dq = [-q_y, q_x] / r^2,   R = sigma_rad^2
  RangeBearing      h = (bearing, range)       rows above stacked      R = diag(sigma_b^2, sigma_r^2)
  RelativePose      h = T_o^-1 T_t,  y = Log(h^-1 z),  H_o = -Ad(h^-1),  H_t = I3,  R = cov_3x3
Innovation y = z - h(x) (bearing components wrapped to (-pi, pi]). Landmarks are known fixed points
(LandmarkPosition); their covariance C enters as R + H_l C H_l^T. A landmark measurement before its
LandmarkPosition is ignored (stats["unknown_landmark"]).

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

import math
from dataclasses import dataclass

import gtsam
import numpy as np

from fleetloc.estimator.baselines.base import TimeOrderedFilter, Xyt
# the default gate (the 1 - 1e-5 chi-square quantile, see CooperativeEKF for why) is the graph's too
from fleetloc.estimator.gate import DEFAULT_GATE_CHI2, chi2_quantile
from fleetloc.factors.base import Observation
from fleetloc.factors.bearing import Bearing
from fleetloc.factors.landmark_position import LandmarkPosition
from fleetloc.factors.odometry import adjoint, adjoint_inverse, compose_xyt, exp_xyt
from fleetloc.factors.range import Range
from fleetloc.factors.range_bearing import RangeBearing
from fleetloc.factors.relative_pose import RelativePose
from fleetloc.factors.relative_position import RelativePosition

SUPPORTED = (RangeBearing, Range, Bearing, RelativePose, RelativePosition)
ERROR_FRAMES = ("body", "world")  # the covariance's perturbations: right (T Exp(e)) or left (Exp(w) T)

_MIN_RANGE_M = 1e-9


class DegenerateMeasurement(ValueError):
    """The measurement function is not differentiable here (target on top of the observer)."""


def wrap_angle(a: float) -> float:
    """a wrapped to (-pi, pi]."""
    return math.pi - (math.pi - a) % (2.0 * math.pi)


def oplus(pose: Xyt, delta: np.ndarray) -> Xyt:
    """T Exp(delta): right perturbation of an (x, y, theta) pose by a tangent (vx, vy, w)."""
    return compose_xyt(pose, exp_xyt(delta))


def _left_oplus(pose: Xyt, delta: np.ndarray) -> Xyt:
    """Exp(delta) T: left (world-frame) perturbation of an (x, y, theta) pose."""
    return compose_xyt(exp_xyt(delta), pose)


@dataclass(frozen=True)
class Linearized:
    """One measurement linearised at the current estimate.

    y: innovation (m,);  H: m x 3k Jacobian on the right perturbations of the involved robots (observer
    first, then the target robot);  R: m x m noise;  H_landmark: m x 2 on the landmark position, or None.
    """

    y: np.ndarray
    H: np.ndarray
    R: np.ndarray
    H_landmark: np.ndarray | None = None


def _point_model(obs: Observation, q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(y, dh/dq, R) of the kinds that are functions of the target's position q in the observer."""
    if isinstance(obs, RelativePosition):
        return np.asarray(obs.xy_m, dtype=float) - q, np.eye(2), np.asarray(obs.cov_2x2, dtype=float)
    r2 = float(q @ q)
    r = math.sqrt(r2)
    if not r > _MIN_RANGE_M:
        raise DegenerateMeasurement(f"target at {r} m from the observer")
    d_range = q / r
    d_bearing = np.array([-q[1], q[0]]) / r2
    bearing = math.atan2(q[1], q[0])
    if isinstance(obs, Range):
        return np.array([obs.range_m - r]), d_range[None, :], np.array([[obs.sigma_m**2]])
    if isinstance(obs, Bearing):
        return np.array([wrap_angle(obs.bearing_rad - bearing)]), d_bearing[None, :], np.array([[obs.sigma_rad**2]])
    if isinstance(obs, RangeBearing):
        y = np.array([wrap_angle(obs.bearing_rad - bearing), obs.range_m - r])
        return y, np.vstack([d_bearing, d_range]), np.diag([obs.sigma_bearing_rad**2, obs.sigma_range_m**2])
    raise TypeError(f"no point model for {type(obs).__name__}")


def _relative_pose(obs: RelativePose, observer: Xyt, target: Xyt) -> Linearized:
    """h = T_o^-1 T_t; y = Log(h^-1 z); H = [-Ad(h^-1), I]."""
    ho = gtsam.Pose2(*observer).between(gtsam.Pose2(*target))
    h = (ho.x(), ho.y(), ho.theta())
    y = np.asarray(gtsam.Pose2.Logmap(ho.between(gtsam.Pose2(*obs.pose_xyt))), dtype=float)
    H = np.hstack([-adjoint_inverse(*h), np.eye(3)])
    return Linearized(y, H, np.asarray(obs.cov_3x3, dtype=float))


def linearize(obs: Observation, observer: Xyt, target: Xyt | np.ndarray) -> Linearized:
    """Innovation and Jacobians of a measurement at the observer's pose and the target's pose (robot
    target, (x, y, theta)) or position (landmark target, (x, y))."""
    if isinstance(obs, RelativePose):
        return _relative_pose(obs, observer, target)
    c, s = math.cos(observer[2]), math.sin(observer[2])
    rot_t = np.array([[c, s], [-s, c]])  # R_o^T
    q = rot_t @ np.array([target[0] - observer[0], target[1] - observer[1]])
    dq_obs = np.array([[-1.0, 0.0, q[1]], [0.0, -1.0, -q[0]]])
    y, dh_dq, R = _point_model(obs, q)
    if len(target) == 2:  # a known landmark
        return Linearized(y, dh_dq @ dq_obs, R, dh_dq @ rot_t)
    ct, st = math.cos(target[2]), math.sin(target[2])
    dq_tgt = np.zeros((2, 3))
    dq_tgt[:, :2] = rot_t @ np.array([[ct, -st], [st, ct]])
    return Linearized(y, np.hstack([dh_dq @ dq_obs, dh_dq @ dq_tgt]), R)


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

    def __init__(self, initial_poses: dict[str, Xyt], initial_sigma: Xyt = (0.01, 0.01, 0.01),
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
