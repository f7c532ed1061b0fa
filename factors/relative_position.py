"""Position of a robot or landmark in the observer's body frame (what the stereo supervisor gives).

Measurement model: z = R_obs^T (t_target - t_obs) + n,  n ~ N(0, cov_2x2); h = q, dh/dq = I2,
innovation y = xy_m - q [m]. Places the target's position.

GTSAM's PoseToPointFactor is not wrapped for Python, so this is a CustomFactor (the only one in
fleetloc; its Jacobians are checked numerically in the tests). With q = R_obs^T (t_target - t_obs)
and GTSAM's right perturbations T <- T Exp([v, w]), t_target <- t_target + R_target v_target:
  de/d(obs)    = [[-1, 0,  q_y], [0, -1, -q_x]]
  de/d(target) = [R_obs^T R_target, 0]  (Pose2 target)   or   R_obs^T  (Point2 landmark)
"""

from __future__ import annotations

from dataclasses import dataclass

import gtsam
import numpy as np

from fleetloc.factors import bounds
from fleetloc.factors.base import Mat2, TargetedObservation, Vec2, check_covariance, check_vector, doc
from fleetloc.factors.context import FactorContext, gaussian, target_key
from fleetloc.factors.spec import KindSpec, MeasurementModel, PointTerms, TargetPoint


@dataclass(frozen=True, kw_only=True)
class RelativePosition(TargetedObservation):
    KIND = "relative_position"

    xy_m: Vec2 = doc("m, m", "The target's position in the observer's body frame (x forward, y left).")
    cov_2x2: Mat2 = doc("m^2", "Covariance of xy_m (2 rows of 2, symmetric positive definite).")

    def validate(self) -> None:
        check_vector("xy_m", self.xy_m, 2)
        check_covariance("cov_2x2", self.cov_2x2, 2)
        bounds.check_values("xy_m", self.xy_m, bounds.POSITION_UNITS)
        bounds.check_covariance_bands("cov_2x2", self.cov_2x2, bounds.POSITION_UNITS)


def _rot(theta: float) -> np.ndarray:
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s], [s, c]])


def point_error(measured: np.ndarray, target_is_pose: bool):
    """The CustomFactor error function e = R_obs^T (t_target - t_obs) - measured, with Jacobians."""

    def error(this: gtsam.CustomFactor, values: gtsam.Values, jacobians: list | None) -> np.ndarray:
        k_obs, k_tgt = this.keys()[0], this.keys()[1]
        obs = values.atPose2(k_obs)
        r_obs = _rot(obs.theta())
        if target_is_pose:
            tgt = values.atPose2(k_tgt)
            t_tgt = np.array([tgt.x(), tgt.y()])
        else:
            t_tgt = np.asarray(values.atPoint2(k_tgt), dtype=float)
        q = r_obs.T @ (t_tgt - np.array([obs.x(), obs.y()]))
        if jacobians is not None:
            jacobians[0] = np.array([[-1.0, 0.0, q[1]], [0.0, -1.0, -q[0]]])
            if target_is_pose:
                jt = np.zeros((2, 3))
                jt[:, :2] = r_obs.T @ _rot(tgt.theta())
                jacobians[1] = jt
            else:
                jacobians[1] = r_obs.T
        return q - measured

    return error


def to_factors(obs: RelativePosition, ctx: FactorContext) -> list[gtsam.NonlinearFactor]:
    noise = ctx.robust(gaussian(obs.cov_2x2))
    a = ctx.pose_key(obs.robot, obs.stamp_ns)
    b = target_key(ctx, obs.target, obs.target_kind, obs.stamp_ns)
    fn = point_error(np.asarray(obs.xy_m, dtype=float), obs.target_kind == "robot")
    return [gtsam.CustomFactor(noise, [a, b], fn)]


def innovation(obs: RelativePosition, qx: float, qy: float) -> PointTerms:
    """y = xy_m - q [m], dh/dq = I2, R = cov_2x2 [m^2]; defined at any q (no range or bearing taken)."""
    return [obs.xy_m[0] - qx, obs.xy_m[1] - qy], [(1.0, 0.0), (0.0, 1.0)], np.asarray(obs.cov_2x2, dtype=float)


def places(obs: RelativePosition) -> TargetPoint:
    """The measured position [m]."""
    return TargetPoint(np.asarray(obs.xy_m, dtype=float))


SPEC = KindSpec(cls=RelativePosition, to_factors=to_factors,
                model=MeasurementModel(dimension=2, of_point=innovation), places=places)
