"""Observation kinds: one module per kind (dataclass, validation, its `SPEC`: factors, linearisation,
placement), found by factors.registry (docs/adding_a_kind.md).

`to_factors(obs, ctx)` calls the kind's own function from its spec. Odometry has none: the graph
integrates it between nodes (see factors.odometry.between_factor).
"""

from fleetloc.factors.base import Observation
from fleetloc.factors.bearing import Bearing
from fleetloc.factors.context import FactorContext
from fleetloc.factors.errors import DecodeError, FleetlocError, ValidationError
from fleetloc.factors.landmark_position import LandmarkPosition
from fleetloc.factors.odometry import Odometry
from fleetloc.factors.range import Range
from fleetloc.factors.range_bearing import RangeBearing
from fleetloc.factors.registry import spec_of
from fleetloc.factors.relative_pose import RelativePose
from fleetloc.factors.relative_position import RelativePosition


def to_factors(obs: Observation, ctx: FactorContext) -> list:
    """GTSAM factors for one observation of a kind that has factors of its own (not odometry)."""
    build = spec_of(obs).to_factors
    if build is None:
        raise TypeError(f"{obs.KIND} has no factors of its own (the graph integrates odometry between nodes)")
    return build(obs, ctx)


__all__ = [
    "Bearing", "DecodeError", "FactorContext", "FleetlocError", "LandmarkPosition", "Observation",
    "Odometry", "Range", "RangeBearing", "RelativePose", "RelativePosition", "ValidationError", "to_factors",
]
