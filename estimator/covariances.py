"""The gate's covariance source over the shared graph: each variable a measurement involves, at the
solver's current estimate with its covariance (docs/architecture.md §5.5).

A pose at stamp t stands for the latest node k at or before t that is in the solver, carried by the
odometry D between them: T_k D with covariance Ad(D^-1) P_k Ad(D^-1)^T + S_D. Its error maps from
the node's by Ad(D^-1), which the gate's cross block uses; that map is exact when the odometry after
k is not in the solver yet (k is its robot's latest there, or t is on k). A late stamp between two
nodes in the solver keeps its marginal but no adjoint: that odometry already shaped the smoothed
nodes, so the carried error is correlated with it and the carried cross block would not be exact.

With GraphConfig.newest_in_root only the root clique's nodes (each robot's newest) are read: a pose
at a stamp before its robot's newest node in the solver (a late measurement) is not given (None), so
the gate leaves that measurement untested, under the robust kernel, rather than pay a marginal
through the dense root.

A landmark is exact when surveyed (no covariance), else the solver's estimate with its marginal; one
not in the solver yet cannot be tested (None).

Marginals, joint marginals and carried poses are read through the graph's MarginalCache and kept
there until the solver changes: each measurement of one camera frame tests the same pose.
"""

from __future__ import annotations

import gtsam
import numpy as np

from fleetloc.estimator.backend import MarginalCache
from fleetloc.estimator.gating import CarriedPoint, CarriedPose
from fleetloc.estimator.landmarks import Landmarks
from fleetloc.estimator.pending import PendingUpdate
from fleetloc.estimator.timeline import Timeline
from fleetloc.estimator.track import carry_covariance
from fleetloc.factors.odometry import compose_xyt, xyt


class GraphCovariances:
    """estimator.gating.CovarianceSource over the Timeline's nodes and the Landmarks (module
    docstring)."""

    def __init__(self, timeline: Timeline, landmarks: Landmarks, pending: PendingUpdate,
                 reads: MarginalCache, root_only: bool = False) -> None:
        self._timeline, self._landmarks, self._pending, self._reads = timeline, landmarks, pending, reads
        self._root_only = root_only  # joints only of keys in the root clique (see joint)

    def marginal(self, key: int) -> np.ndarray:
        return self._reads.marginal(key)

    def joint(self, keys: tuple[int, ...]) -> gtsam.JointMarginal | None:
        """The solver's joint marginal of `keys`; None for keys outside the root clique when the graph
        keeps the newest nodes there (GraphConfig.newest_in_root): a joint through that dense root
        costs its whole 3N x 3N work again for each pair (0.3 s at 100 robots, against 0.1 ms for a
        block of the root's one joint), and a pair outside it is a late measurement's, the rare case.
        There carried_pose already answers None (the measurement goes in untested, under the robust
        kernel), so this None is for a caller asking directly."""
        if self._root_only and not self._reads.in_root(keys):
            return None
        return self._reads.joint(keys)

    def carried_pose(self, robot: str, stamp_ns: int, reuse: bool = True) -> CarriedPose | None:
        """`robot`'s pose at `stamp_ns` carried from its latest node in the solver at or before it
        (module docstring); None if there is no such node. reuse=False computes it afresh (and keeps
        nothing): what a reused one must equal bit for bit."""
        track = self._timeline.tracks[robot]
        i = track.latest_node_before(stamp_ns)
        while i is not None and i >= 0 and track.node_keys[i] in self._pending:
            i -= 1
        if i is None or i < 0:
            return None
        k = track.node_keys[i]
        if self._root_only and not self._reads.in_root((k,)):
            # a late stamp, before the robot's newest node: its marginal would cost the dense root's
            # work again (66 ms at 100 robots); the gate does not test it (see `joint`)
            return None
        node_cov = self._reads.marginal(k)
        # valid while the node, its marginal (the same object until the solver changes) and the
        # track's odometry are unchanged
        hit = self._reads.recall(("carried", robot, stamp_ns)) if reuse else None
        if hit is not None and hit[0] == k and hit[1] is node_cov and hit[2] == track.revision:
            return hit[3]
        delta, adj, cov = carry_covariance(track, i, stamp_ns, node_cov)
        pose = compose_xyt(xyt(self._timeline.node_estimate(robot, k)), delta)
        on_node = track.node_stamps[i] == stamp_ns
        later_in = any(key not in self._pending for key in track.node_keys[i + 1:])
        out = CarriedPose(k, adj if on_node or not later_in else None, pose, cov)
        if reuse:
            self._reads.remember(("carried", robot, stamp_ns), (k, node_cov, track.revision, out))
        return out

    def landmark(self, landmark: str) -> CarriedPoint | None:
        """A landmark's position [m] and covariance (module docstring); None if not testable."""
        key = self._landmarks.key(landmark)
        surveyed = self._landmarks.surveyed(key)
        if surveyed is not None:
            return CarriedPoint(None, surveyed, None)
        if self._landmarks.in_solver(key):
            return CarriedPoint(key, self._landmarks.point(key), self._reads.marginal(key))
        return None
