"""Range and bearing from the observer to a robot or landmark (what MRCLAM's cameras give).

Measurement model, q = R_obs^T (t_target - t_obs):
  b = atan2(q_y, q_x) + n_b,  r = |q| + n_r,  (n_b, n_r) independent, sigmas sigma_bearing_rad, sigma_range_m.
GTSAM: BearingRangeFactorPose2 (robot target) / BearingRangeFactor2D (landmark target); noise order
is (bearing, range) as in GTSAM, and so is the innovation y = (bearing_rad - atan2(q_y, q_x) wrapped,
range_m - |q|) [rad, m] with rows dh/dq = ([-q_y, q_x] / r^2, q^T / r). Places the target's position.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import gtsam
import numpy as np

from fleetloc.factors import bounds
from fleetloc.factors.base import TargetedObservation, check_finite, doc
from fleetloc.factors.context import FactorContext, diagonal_sigmas, target_key
from fleetloc.factors.errors import ValidationError
from fleetloc.factors.spec import KindSpec, MeasurementModel, PointTerms, TargetPoint, polar_rows, wrap_angle


@dataclass(frozen=True, kw_only=True)
class RangeBearing(TargetedObservation):
    KIND = "range_bearing"

    range_m: float = doc("m", "Measured distance from the observer to the target, >= 0.")
    bearing_rad: float = doc("rad", "Direction to the target in the observer's body frame: atan2(y, x) with x "
                                    "forward and y left, counter-clockwise positive.")
    sigma_range_m: float = doc("m", "Standard deviation of range_m's noise, > 0.")
    sigma_bearing_rad: float = doc("rad", "Standard deviation of bearing_rad's noise, > 0 (independent of the "
                                          "range's).")

    def validate(self) -> None:
        check_finite("range_m", self.range_m)
        if self.range_m < 0:
            raise ValidationError("range_m", self.range_m, "must be >= 0")
        check_finite("bearing_rad", self.bearing_rad)
        check_finite("sigma_range_m", self.sigma_range_m, positive=True)
        check_finite("sigma_bearing_rad", self.sigma_bearing_rad, positive=True)
        bounds.check_values("range_m", (self.range_m,), ("m",))
        bounds.check_values("bearing_rad", (self.bearing_rad,), ("rad",))
        bounds.check_sigma("sigma_range_m", self.sigma_range_m, "m")
        bounds.check_sigma("sigma_bearing_rad", self.sigma_bearing_rad, "rad")

    def point_in_observer(self) -> np.ndarray:
        """The target's position in the observer's body frame [m]."""
        return np.array([self.range_m * math.cos(self.bearing_rad), self.range_m * math.sin(self.bearing_rad)])


def to_factors(obs: RangeBearing, ctx: FactorContext) -> list[gtsam.NonlinearFactor]:
    noise = ctx.robust(diagonal_sigmas(obs.sigma_bearing_rad, obs.sigma_range_m))
    a = ctx.pose_key(obs.robot, obs.stamp_ns)
    b = target_key(ctx, obs.target, obs.target_kind, obs.stamp_ns)
    cls = gtsam.BearingRangeFactor2D if obs.target_kind == "landmark" else gtsam.BearingRangeFactorPose2
    return [cls(a, b, gtsam.Rot2(obs.bearing_rad), obs.range_m, noise)]


def innovation(obs: RangeBearing, qx: float, qy: float) -> PointTerms:
    """y = (bearing error wrapped [rad], range error [m]), R = diag(sigma_bearing_rad^2, sigma_range_m^2)."""
    r, d_range, d_bearing = polar_rows(qx, qy)
    y = [wrap_angle(obs.bearing_rad - math.atan2(qy, qx)), obs.range_m - r]
    return y, [d_bearing, d_range], np.diag([obs.sigma_bearing_rad**2, obs.sigma_range_m**2])


def places(obs: RangeBearing) -> TargetPoint:
    """The target's position in the observer's frame [m]."""
    return TargetPoint(obs.point_in_observer())


SPEC = KindSpec(cls=RangeBearing, to_factors=to_factors, model=MeasurementModel(dimension=2, of_point=innovation),
                places=places)
