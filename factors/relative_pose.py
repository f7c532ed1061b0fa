"""SE(2) pose of another robot in the observer's body frame (what DMLS and homography produce).

Measurement model: obs_T_target = T_obs^-1 T_target (+) n,  n ~ N(0, cov_3x3) in GTSAM's Pose2 tangent
order (x [m], y [m], theta [rad]).  GTSAM: BetweenFactorPose2.
"""

from __future__ import annotations

from dataclasses import dataclass

import gtsam

from fleetloc.factors import bounds
from fleetloc.factors.base import Mat3, TargetedObservation, Vec3, check_covariance, check_vector
from fleetloc.factors.context import FactorContext, gaussian
from fleetloc.factors.errors import ValidationError


@dataclass(frozen=True, kw_only=True)
class RelativePose(TargetedObservation):
    KIND = "relative_pose"

    pose_xyt: Vec3
    cov_3x3: Mat3

    def validate(self) -> None:
        if self.target_kind != "robot":
            raise ValidationError("target_kind", self.target_kind, "a relative pose targets a robot")
        check_vector("pose_xyt", self.pose_xyt, 3)
        check_covariance("cov_3x3", self.cov_3x3, 3)
        bounds.check_values("pose_xyt", self.pose_xyt, bounds.POSE_UNITS)
        bounds.check_covariance_bands("cov_3x3", self.cov_3x3, bounds.POSE_UNITS)


def to_factors(obs: RelativePose, ctx: FactorContext) -> list[gtsam.NonlinearFactor]:
    noise = ctx.robust(gaussian(obs.cov_3x3))
    a = ctx.pose_key(obs.robot, obs.stamp_ns)
    b = ctx.pose_key(obs.target, obs.stamp_ns)
    return [gtsam.BetweenFactorPose2(a, b, gtsam.Pose2(*obs.pose_xyt), noise)]
