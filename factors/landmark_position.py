"""Known position of a landmark in the reference frame (a surveyed map, MRCLAM's landmark truth).

Measurement model: p_landmark = xy_m + n, n ~ N(0, cov_2x2).  GTSAM: PriorFactorPoint2.
The sender (`robot`) is whoever publishes the map, e.g. "map". A prior, not a measurement between an
observer and a target: no measurement model, nothing placed in an observer's frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import gtsam
import numpy as np

from fleetloc.factors import bounds
from fleetloc.factors.base import Mat2, Observation, Vec2, check_covariance, check_id, check_vector, doc
from fleetloc.factors.context import FactorContext, gaussian
from fleetloc.factors.spec import KindSpec


@dataclass(frozen=True, kw_only=True)
class LandmarkPosition(Observation):
    KIND = "landmark_position"

    landmark: str = doc("-", "Id of the landmark (1-64 characters of [A-Za-z0-9_-]), as measurements name it "
                             "in their target.")
    xy_m: Vec2 = doc("m, m", "The landmark's surveyed position in the reference frame.")
    cov_2x2: Mat2 = doc("m^2", "Covariance of xy_m (2 rows of 2, symmetric positive definite): how well the "
                               "survey knows it.")

    def validate(self) -> None:
        check_id("landmark", self.landmark)
        check_vector("xy_m", self.xy_m, 2)
        check_covariance("cov_2x2", self.cov_2x2, 2)
        bounds.check_values("xy_m", self.xy_m, bounds.POSITION_UNITS)
        bounds.check_covariance_bands("cov_2x2", self.cov_2x2, bounds.POSITION_UNITS)


def to_factors(obs: LandmarkPosition, ctx: FactorContext) -> list[gtsam.NonlinearFactor]:
    return [gtsam.PriorFactorPoint2(ctx.landmark_key(obs.landmark), np.asarray(obs.xy_m), gaussian(obs.cov_2x2))]


SPEC = KindSpec(cls=LandmarkPosition, to_factors=to_factors, model=None, places=None)
