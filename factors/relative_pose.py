"""SE(2) pose of another robot in the observer's body frame (what DMLS and homography produce).

Measurement model: obs_T_target = T_obs^-1 T_target (+) n,  n ~ N(0, cov_3x3) in GTSAM's Pose2 tangent
order (x [m], y [m], theta [rad]).  GTSAM: BetweenFactorPose2.
Linearised on both poses (`innovation`), as BetweenFactorPose2 does. Places the target's whole pose,
which gives an island's ref_T_odom directly.
"""

from __future__ import annotations

from dataclasses import dataclass

import gtsam
import numpy as np

from fleetloc.factors import bounds
from fleetloc.factors.base import Mat3, TargetedObservation, Vec3, check_covariance, check_vector, doc
from fleetloc.factors.context import FactorContext, gaussian
from fleetloc.factors.errors import ValidationError
from fleetloc.factors.odometry import adjoint_inverse, xyt
from fleetloc.factors.spec import KindSpec, MeasurementModel, PoseTerms, TargetPose, Xyt


@dataclass(frozen=True, kw_only=True)
class RelativePose(TargetedObservation):
    KIND = "relative_pose"

    pose_xyt: Vec3 = doc("m, m, rad", "The target robot's pose in the observer's body frame (x forward, y left, "
                                      "theta its heading relative to the observer's).")
    cov_3x3: Mat3 = doc("m^2, m^2, rad^2", "Covariance of pose_xyt (3 rows of 3, symmetric positive definite) in "
                                           "GTSAM's Pose2 tangent order (x, y, theta): m^2 in the x-y block, "
                                           "m rad across, rad^2 for theta.")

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


def innovation(obs: RelativePose, observer: Xyt, target: Xyt) -> PoseTerms:
    """h = T_o^-1 T_t; y = Log(h^-1 z) = -Log(z^-1 h) [m, m, rad]; H = J [-Ad(h^-1), I3], J the Jacobian
    of Log at z^-1 h (the identity at zero innovation), as GTSAM's BetweenFactorPose2 linearises;
    R = cov_3x3."""
    ho = gtsam.Pose2(*observer).between(gtsam.Pose2(*target))
    h = xyt(ho)
    off = gtsam.Pose2(*obs.pose_xyt).between(ho)  # z^-1 h
    y = -np.asarray(gtsam.Pose2.Logmap(off), dtype=float)
    H = gtsam.Pose2.LogmapDerivative(off) @ np.hstack([-adjoint_inverse(*h), np.eye(3)])
    return y, H, np.asarray(obs.cov_3x3, dtype=float)


def places(obs: RelativePose) -> TargetPose:
    """The target's pose in the observer's frame, obs_T_target."""
    return TargetPose(obs.pose_xyt)


SPEC = KindSpec(cls=RelativePose, to_factors=to_factors, model=MeasurementModel(dimension=3, of_poses=innovation),
                places=places)
