"""Where a robot's track starts: the frame of its first node (docs/architecture.md §5.4, §5.8).

- A given start (the reference robot's `reference_pose`, or `known_starts`): the node enters the
  reference frame under a prior at it (sigmas `reference_sigma`).
- A rebooted robot's new track (estimator.lives) whose previous track is linked: the node is bridged
  to the previous life's last pose by a zero-motion between factor with the reboot gap's
  unknown-motion covariance (see TrackStarts.place).
- Otherwise the node is the origin of the robot's own island (estimator.island_manager).
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable

import gtsam
import numpy as np

from fleetloc.estimator.graph_config import GraphConfig
from fleetloc.estimator.island_manager import IslandManager
from fleetloc.estimator.timeline import Timeline

#: a reboot's gap is taken as at least this long [s] (see TrackStarts.place)
REBOOT_MIN_GAP_S = 1.0


class TrackStarts:
    """The frame of each track's first node (module docstring)."""

    def __init__(self, config: GraphConfig, timeline: Timeline, islands: IslandManager,
                 robust: Callable[[gtsam.noiseModel.Base], gtsam.noiseModel.Base], stats: Counter) -> None:
        self.config, self.stats = config, stats
        self._timeline, self._islands, self._robust = timeline, islands, robust
        self._late_ns = int(config.late_window_s * 1e9)
        self._continues: dict[str, str] = {}  # a later life's track id -> the robot's previous track

    def continues(self, track_id: str, previous: str) -> None:
        """Track `track_id` is a later life of the robot whose last track was `previous`."""
        self._continues[track_id] = previous

    def place(self, robot: str, key: int, stamp_ns: int) -> str | None:
        """Place `robot`'s first node `key` at `stamp_ns`; how it was linked ("start given", "reboot",
        graph_types.LINK_KINDS), or None: it starts an island."""
        cfg = self.config
        start = cfg.reference_pose if robot == cfg.reference_robot else dict(cfg.known_starts).get(robot)
        if start is None and self._bridge(robot, key, stamp_ns):
            return "reboot"
        if start is None:
            self._timeline.start_local(robot, key)
            self._islands.open(robot)
            return None
        noise = gtsam.noiseModel.Diagonal.Sigmas(np.array(cfg.reference_sigma))
        self._timeline.start_linked(robot, key, gtsam.Pose2(*start), stamp_ns,
                                    gtsam.PriorFactorPose2(key, gtsam.Pose2(*start), noise))
        return "start given"

    def _bridge(self, robot: str, key: int, stamp_ns: int) -> bool:
        """Whether `robot` is a rebooted robot's new track whose previous one is linked, and then its
        new first node bounded by its previous life's last pose: a zero-motion between factor whose
        covariance is unknown motion over the reboot gap dt,
        diag(gap_sigma_xy^2, gap_sigma_xy^2, gap_sigma_theta^2) * max(dt, REBOOT_MIN_GAP_S) [m^2, rad^2]
        (a reboot loses the odometry of its last moments even when it was quick), under the graph's
        robust kernel (a robot carried far while down is an outlier of it, not a pull on the fleet).
        The new track is linked at once, with that uncertainty; measurements tighten it. A gap longer
        than the late window is no bound at all: False, and the new track starts as an island."""
        timeline = self._timeline
        old = self._continues.get(robot)
        if old not in timeline.linked or not timeline.tracks[old].node_keys:
            return False
        old_track = timeline.tracks[old]
        end = old_track.covered_until_ns or old_track.node_stamps[-1]
        if stamp_ns - end > self._late_ns:
            return False
        ka = timeline.ensure_node(old, max(old_track.node_stamps[0], min(end, stamp_ns)))
        ta = old_track.node_stamps[old_track.node_keys.index(ka)]
        dt = max(abs(stamp_ns - ta) * 1e-9, REBOOT_MIN_GAP_S)
        cfg = self.config
        sigmas = np.sqrt(dt) * np.array([cfg.gap_sigma_xy, cfg.gap_sigma_xy, cfg.gap_sigma_theta])
        value = timeline.value(ka)
        noise = self._robust(gtsam.noiseModel.Diagonal.Sigmas(sigmas))
        timeline.start_linked(robot, key, value, stamp_ns, gtsam.BetweenFactorPose2(ka, key, gtsam.Pose2(), noise))
        self.stats["reboots_bridged"] += 1
        return True
