"""Bearing from the observer to a robot or landmark, in the observer's body frame.

Measurement model: b = atan2(q_y, q_x) + n with q = R_obs^T (t_target - t_obs), n ~ N(0, sigma_rad^2).
GTSAM: BearingFactorPose2 (robot target) / BearingFactor2D (landmark target).
"""

from __future__ import annotations

from dataclasses import dataclass

import gtsam

from fleetloc.factors import bounds
from fleetloc.factors.base import TargetedObservation, check_finite
from fleetloc.factors.context import FactorContext, target_key


@dataclass(frozen=True, kw_only=True)
class Bearing(TargetedObservation):
    KIND = "bearing"

    bearing_rad: float
    sigma_rad: float

    def validate(self) -> None:
        check_finite("bearing_rad", self.bearing_rad)
        check_finite("sigma_rad", self.sigma_rad, positive=True)
        bounds.check_values("bearing_rad", (self.bearing_rad,), ("rad",))
        bounds.check_sigma("sigma_rad", self.sigma_rad, "rad")


def to_factors(obs: Bearing, ctx: FactorContext) -> list[gtsam.NonlinearFactor]:
    noise = ctx.robust(gtsam.noiseModel.Isotropic.Sigma(1, obs.sigma_rad))
    a = ctx.pose_key(obs.robot, obs.stamp_ns)
    b = target_key(ctx, obs.target, obs.target_kind, obs.stamp_ns)
    cls = gtsam.BearingFactor2D if obs.target_kind == "landmark" else gtsam.BearingFactorPose2
    return [cls(a, b, gtsam.Rot2(obs.bearing_rad), noise)]
