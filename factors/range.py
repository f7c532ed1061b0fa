"""Range between the observer and a robot or landmark.

Measurement model: r = |t_target - t_observer| + n,  n ~ N(0, sigma_m^2).
GTSAM: RangeFactorPose2 (robot target) / RangeFactor2D (landmark target, Point2).
"""

from __future__ import annotations

from dataclasses import dataclass

import gtsam

from fleetloc.factors import bounds
from fleetloc.factors.base import TargetedObservation, check_finite
from fleetloc.factors.context import FactorContext, target_key
from fleetloc.factors.errors import ValidationError


@dataclass(frozen=True, kw_only=True)
class Range(TargetedObservation):
    KIND = "range"

    range_m: float
    sigma_m: float

    def validate(self) -> None:
        check_finite("range_m", self.range_m)
        if self.range_m < 0:
            raise ValidationError("range_m", self.range_m, "must be >= 0")
        check_finite("sigma_m", self.sigma_m, positive=True)
        bounds.check_values("range_m", (self.range_m,), ("m",))
        bounds.check_sigma("sigma_m", self.sigma_m, "m")


def to_factors(obs: Range, ctx: FactorContext) -> list[gtsam.NonlinearFactor]:
    noise = ctx.robust(gtsam.noiseModel.Isotropic.Sigma(1, obs.sigma_m))
    a = ctx.pose_key(obs.robot, obs.stamp_ns)
    b = target_key(ctx, obs.target, obs.target_kind, obs.stamp_ns)
    cls = gtsam.RangeFactor2D if obs.target_kind == "landmark" else gtsam.RangeFactorPose2
    return [cls(a, b, obs.range_m, noise)]
