"""fleetloc.estimator.baselines: the classic methods fleetloc's graph is compared with.

- `DeadReckoning` (name "deadreckoning"): each robot's own odometry from its true initial pose.
- `CooperativeEKF` (names "ekf", world-frame errors, and "ekf_body", the classic body-frame ones):
  centralized cooperative-localization EKF over all robots.
Both implement `fleetloc.estimator.types.Estimator` on top of `TimeOrderedFilter` (base.py), which
owns the time association shared with the graph (measurements applied at their exact stamps).
"""

from fleetloc.estimator.baselines.base import TimeOrderedFilter
from fleetloc.estimator.baselines.dead_reckoning import DeadReckoning
from fleetloc.estimator.baselines.ekf_cl import CooperativeEKF

__all__ = ["CooperativeEKF", "DeadReckoning", "TimeOrderedFilter"]
