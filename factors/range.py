"""Range between the observer and a robot or landmark (a UWB radio).

Measurement model: r = |t_target - t_observer| + n,  n ~ N(0, sigma_m^2); with q the target in the
observer's frame, h = |q|, dh/dq = q^T / r, innovation y = range_m - |q| [m].
GTSAM: RangeFactorPose2 (robot target) / RangeFactor2D (landmark target, Point2).
Places only the target's distance: an island is linked by ranges alone (estimator.range_bootstrap), and
the line drawn follows the direction to where the target is believed to be.
"""

from __future__ import annotations

from dataclasses import dataclass

import gtsam
import numpy as np

from fleetloc.factors import bounds
from fleetloc.factors.base import TargetedObservation, check_finite, doc
from fleetloc.factors.context import FactorContext, target_key
from fleetloc.factors.errors import ValidationError
from fleetloc.factors.spec import KindSpec, MeasurementModel, PointTerms, TargetRange, polar_rows


@dataclass(frozen=True, kw_only=True)
class Range(TargetedObservation):
    KIND = "range"

    range_m: float = doc("m", "Measured distance from the observer to the target, >= 0 (e.g. a UWB radio's).")
    sigma_m: float = doc("m", "Standard deviation of range_m's noise, > 0.")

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


def innovation(obs: Range, qx: float, qy: float) -> PointTerms:
    """y = range_m - |q| [m], dh/dq = q^T / |q|, R = sigma_m^2 [m^2]."""
    r, d_range, _ = polar_rows(qx, qy)
    return [obs.range_m - r], [d_range], np.array([[obs.sigma_m**2]])


def places(obs: Range) -> TargetRange:
    """The target's distance alone, range_m +- sigma_m [m]."""
    return TargetRange(obs.range_m, obs.sigma_m)


SPEC = KindSpec(cls=Range, to_factors=to_factors, model=MeasurementModel(dimension=1, of_point=innovation),
                places=places)
