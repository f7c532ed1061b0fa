"""Reads of the reference frame: a linked robot's pose at a stamp and its odometry frame ref_T_odom
(docs/architecture.md §5.6, §5.9).

A pose at stamp t is read from the robot's latest node k at or before t, carried by the odometry D
after it: T_k D with covariance Ad(D^-1) P_k Ad(D^-1)^T + S_D (estimator.track.pose_after_node).

ref_T_odom is the pose of the robot's first node (its odometry frame's origin). Bounded mode: once a
local frame was cut to the window before it linked, it is read through the oldest node kept (the
Timeline's anchor), and once that node leaves the window its last value and marginal are frozen.
"""

from __future__ import annotations

from collections.abc import Callable

import gtsam
import numpy as np

from fleetloc.estimator.backend import MarginalCache
from fleetloc.estimator.pending import PendingUpdate
from fleetloc.estimator.timeline import Timeline
from fleetloc.estimator.track import Xyt, pose_after_node
from fleetloc.estimator.types import PoseEstimate
from fleetloc.factors.odometry import xyt


class FrameReads:
    """ref_T_odom and pose reads over the Timeline's nodes (module docstring)."""

    def __init__(self, timeline: Timeline, pending: PendingUpdate, reads: MarginalCache) -> None:
        self._timeline, self._pending, self._reads = timeline, pending, reads
        # robot -> ref_T_odom frozen when its anchor node left the window (bounded mode)
        self._frozen: dict[str, tuple[Xyt, np.ndarray | None]] = {}

    def estimate(self, robot: str, stamp_ns: int, with_cov: bool = False) -> PoseEstimate | None:
        """SharedGraph.estimate: the latest node at or before stamp_ns carried to it, the node a past
        one in the solver at its smoothed value, a newer one at its guess; an unlinked robot's in its
        own odometry frame (linked=False), without covariance."""
        timeline = self._timeline
        track = timeline.tracks.get(robot)
        if track is None or not track.node_keys:
            return None
        i = track.latest_node_before(stamp_ns)
        if i is None:
            return None
        key = track.node_keys[i]
        linked = robot in timeline.linked
        node = timeline.node_estimate(robot, key) if linked and timeline.in_solver(key) else timeline.value(key)
        node_cov = self._reads.marginal(key) if with_cov and linked and key not in self._pending else None
        pose, cov = pose_after_node(track, i, stamp_ns, node, node_cov)
        return PoseEstimate(stamp_ns, xyt(pose), cov, linked)

    def read_pose(self, robot: str, stamp_ns: int, exact: bool, has: Callable[[int], bool],
                  value: Callable[[int], gtsam.Pose2],
                  node_cov: Callable[[int], np.ndarray | None] | None) -> PoseEstimate | None:
        """A linked robot's node at (exact) or before stamp_ns read through `value` and `node_cov`
        (None: no covariance), carried to stamp_ns unless exact (module docstring); None without
        such a node or when `has(key)` is False."""
        track = self._timeline.tracks.get(robot)
        if track is None or robot not in self._timeline.linked or not track.node_keys:
            return None
        i = None if exact else track.latest_node_before(stamp_ns)
        key = track.node_at(stamp_ns) if exact else None if i is None else track.node_keys[i]
        if key is None or not has(key):
            return None
        node = value(key)
        cov = None if node_cov is None else node_cov(key)
        if not exact:
            node, cov = pose_after_node(track, i, stamp_ns, node, cov)
        return PoseEstimate(stamp_ns, xyt(node), cov, True, pose=node)

    def ref_T_odom(self, robot: str) -> tuple[Xyt, np.ndarray | None] | None:
        """The robot's odometry frame in the reference frame and its covariance (None unlinked).

        Read through the anchor k (the first node, or the oldest kept, Timeline.anchor_of) at
        odom_T_k with dead-reckoning covariance S_k: T_k odom_T_k^-1 with covariance
        Ad(odom_T_k) (P_k + S_k) Ad(odom_T_k)^T (the two taken independent); the first node's own
        pose and marginal when it is the anchor; no covariance while the node is pending."""
        timeline = self._timeline
        track = timeline.tracks.get(robot)
        if robot not in timeline.linked or track is None or not track.node_keys:
            return None
        frozen = self._frozen.get(robot)
        if frozen is not None:
            return frozen
        key, odom_T_key, odom_cov = timeline.anchor_of(robot)
        pose, cov = self._pending.get(key), None
        if pose is None:
            pose, cov = self._reads.pose(key), self._reads.fresh_marginal(key)
        if odom_T_key is not None:
            pose = pose.compose(odom_T_key.inverse())
            if cov is not None:
                adj = odom_T_key.AdjointMap()
                cov = adj @ (cov + odom_cov) @ adj.T
        return xyt(pose), cov

    def freeze_leaving(self, leaving: Callable[[int], bool]) -> None:
        """Before a fixed-lag update marginalises: ref_T_odom's last value and marginal for each
        linked robot whose anchor key is `leaving`, read while the smoother still has it."""
        timeline = self._timeline
        for robot in timeline.linked:
            track = timeline.tracks.get(robot)
            if robot in self._frozen or not track or not track.node_keys:
                continue
            if leaving(timeline.anchor_of(robot)[0]):
                self._frozen[robot] = self.ref_T_odom(robot)
