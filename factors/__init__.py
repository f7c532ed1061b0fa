"""Observation kinds: one module per kind (dataclass, validation, pure observation -> factors).

`to_factors(obs, ctx)` dispatches to the kind's own function. Odometry is not dispatched here: the
graph integrates it between nodes (see factors.odometry.between_factor).
"""

from fleetloc.factors import bearing, landmark_position, range, range_bearing, relative_pose, relative_position
from fleetloc.factors.base import Observation
from fleetloc.factors.bearing import Bearing
from fleetloc.factors.context import FactorContext
from fleetloc.factors.errors import DecodeError, FleetlocError, ValidationError
from fleetloc.factors.landmark_position import LandmarkPosition
from fleetloc.factors.odometry import Odometry
from fleetloc.factors.range import Range
from fleetloc.factors.range_bearing import RangeBearing
from fleetloc.factors.relative_pose import RelativePose
from fleetloc.factors.relative_position import RelativePosition

_TO_FACTORS = {
    Range: range.to_factors,
    Bearing: bearing.to_factors,
    RangeBearing: range_bearing.to_factors,
    RelativePose: relative_pose.to_factors,
    RelativePosition: relative_position.to_factors,
    LandmarkPosition: landmark_position.to_factors,
}


def to_factors(obs: Observation, ctx: FactorContext) -> list:
    """GTSAM factors for one (non-odometry) observation."""
    return _TO_FACTORS[type(obs)](obs, ctx)


__all__ = [
    "Bearing", "DecodeError", "FactorContext", "FleetlocError", "LandmarkPosition", "Observation",
    "Odometry", "Range", "RangeBearing", "RelativePose", "RelativePosition", "ValidationError", "to_factors",
]
