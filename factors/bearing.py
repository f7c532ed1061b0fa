"""Bearing from the observer to a robot or landmark, in the observer's body frame.

Measurement model: b = atan2(q_y, q_x) + n with q = R_obs^T (t_target - t_obs), n ~ N(0, sigma_rad^2).
GTSAM: BearingFactorPose2 (robot target) / BearingFactor2D (landmark target).
Linearised as a function of q: dh/dq = [-q_y, q_x] / r^2, y = bearing_rad - atan2(q_y, q_x) wrapped to
(-pi, pi]. Places only a direction: no point to link an island by (the measurement is held).
"""

from __future__ import annotations

from dataclasses import dataclass

import math

import gtsam
import numpy as np

from fleetloc.factors import bounds
from fleetloc.factors.base import TargetedObservation, check_finite, doc
from fleetloc.factors.context import FactorContext, target_key
from fleetloc.factors.spec import KindSpec, MeasurementModel, PointTerms, TargetDirection, polar_rows, wrap_angle


@dataclass(frozen=True, kw_only=True)
class Bearing(TargetedObservation):
    KIND = "bearing"

    bearing_rad: float = doc("rad", "Direction to the target in the observer's body frame: atan2(y, x) with x "
                                    "forward and y left, counter-clockwise positive.")
    sigma_rad: float = doc("rad", "Standard deviation of bearing_rad's noise, > 0.")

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


def innovation(obs: Bearing, qx: float, qy: float) -> PointTerms:
    """y = bearing_rad - atan2(q_y, q_x) wrapped [rad], dh/dq = [-q_y, q_x] / r^2, R = sigma_rad^2 [rad^2]."""
    _, _, d_bearing = polar_rows(qx, qy)
    return [wrap_angle(obs.bearing_rad - math.atan2(qy, qx))], [d_bearing], np.array([[obs.sigma_rad**2]])


def places(obs: Bearing) -> TargetDirection:
    """The direction to the target alone [rad]."""
    return TargetDirection(obs.bearing_rad)


SPEC = KindSpec(cls=Bearing, to_factors=to_factors, model=MeasurementModel(dimension=1, of_point=innovation),
                places=places)
