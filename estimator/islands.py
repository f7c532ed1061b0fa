"""Unlinked robots: each lives in its own island until a measurement ties it to the reference frame.

An island's nodes and odometry factors stay in the robot's own odometry frame, out of the solver
(estimator.timeline.LocalFrame: an island carries no information about the reference frame). The
Island holds the measurements that touch it (replayed into the graph once it is merged), the Aligner
that collects point correspondences for the closed-form alignment (estimator.bootstrap) and the
RangeAligner that collects ranges for the range-only one (estimator.range_bootstrap);
estimator.island_manager decides when its frame is determined.

`link_evidence` is the geometry of one linking measurement, between the observer's pose and its
target, one of them in the island's odometry frame and the other in the reference frame:
- a relative pose z = obs_T_tgt gives ref_T_odom directly: with the observer in the island,
  ref_T_obs = ref_T_tgt z^-1 and ref_T_odom = ref_T_obs (odom_T_obs)^-1; with the target in the
  island, ref_T_tgt = ref_T_obs z and ref_T_odom = ref_T_tgt (odom_T_tgt)^-1;
- a range-bearing or relative position q (the target in the observer's frame) gives one point in
  both frames: the target's position (observer in the island: p_odom = T_obs q, p_ref = target),
  or (target in the island) p_ref = T_obs q, p_odom = t_target;
- a range gives a RangeEvidence: the island side's position in its odometry frame, the other side's
  position in the reference frame, and the distance between them;
- bearing-only places no point: it is only held.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import gtsam
import numpy as np

from fleetloc.estimator.bootstrap import Aligner
from fleetloc.estimator.range_bootstrap import RangeAligner, RangeEvidence
from fleetloc.factors import Observation
from fleetloc.factors.registry import spec_of
from fleetloc.factors.spec import TargetPoint, TargetPose, TargetRange


@dataclass
class Island:
    """An unlinked robot's evidence about its frame (its node values and odometry factors are the
    Timeline's local frame): the measurements that touch it, held for the merge, and the point and
    range aligners they feed."""

    aligner: Aligner
    ranges: RangeAligner
    held: list[Observation] = field(default_factory=list)


def link_evidence(obs: Observation, observer_in_island: bool, observer: gtsam.Pose2,
                  target: gtsam.Pose2 | np.ndarray) -> gtsam.Pose2 | tuple[np.ndarray, np.ndarray] | RangeEvidence | None:
    """ref_T_odom (a relative pose), a (p_ref, p_odom) correspondence, a RangeEvidence or None
    (module docstring).

    `observer` and `target` are the current values: the island's side in its odometry frame, the
    other side in the reference frame (a landmark target is its position).
    """
    # what the kind places of its target (factors.spec): a whole pose, a point or a range each feeds one
    # of the island's alignments; a direction, or nothing, places no point and the measurement is held
    places = spec_of(obs).places
    placed = None if places is None else places(obs)
    t_target = np.asarray(target if isinstance(target, np.ndarray) else target.translation(), dtype=float)
    match placed:
        case TargetPose(xyt=z_xyt):
            z = gtsam.Pose2(*z_xyt)
            if observer_in_island:
                return target.compose(z.inverse()).compose(observer.inverse())
            return observer.compose(z).compose(target.inverse())
        case TargetRange(range_m=range_m, sigma_m=sigma_m):
            t_observer = np.asarray(observer.translation(), dtype=float)
            if observer_in_island:
                return RangeEvidence(t_target, t_observer, range_m, sigma_m)
            return RangeEvidence(t_observer, t_target, range_m, sigma_m)
        case TargetPoint(xy=q):
            seen = np.asarray(observer.transformFrom(q), dtype=float)
            return (t_target, seen) if observer_in_island else (seen, t_target)
        case _:
            return None
