"""The innovation gate's side of the shared graph (GraphConfig.gate_chi2; the test itself is
estimator.gate): which measurements go in, and with which kernel.

A measurement between linked robots is tested at the current estimate before anything is added: its
factors are built against probe keys (KeyRegistry.probe) standing for the poses at its stamp, with
the value the node would get and the marginal of the last node in iSAM2 carried forward by odometry
(with the cross blocks of iSAM2's joint marginal between the poses, GraphConfig.gate_cross_covariance);
a landmark is exact when surveyed, else its marginal. A refused measurement leaves the graph as it
was. GatingMixin is part of SharedGraph and uses its state (tracks, values, marginal cache).
"""

from __future__ import annotations

import gtsam
import numpy as np

from fleetloc import factors as kinds
from fleetloc.estimator.gate import GateTest, Variable
from fleetloc.estimator.keys import KeyRegistry
from fleetloc.estimator.track import carry_covariance
from fleetloc.factors import Observation


class GatingMixin:
    """SharedGraph's gate (module docstring): `_gated(obs)` is the verdict _measurement acts on."""

    def _gated(self, obs: Observation) -> str:
        """The gate's verdict on `obs`: "verified" (passed a tight gate, see GraphConfig.robust_verified),
        "passed" (a wide one), "untested" (a pose's covariance is not known yet), "gated" (refused,
        counted) or "released": after `gate_lockout` refusals in a row of one observer its next
        measurement is taken anyway (counted)."""
        test = self._gate_test(obs)
        if test is None:
            return "untested"
        if test.passed:
            self._gated_in_a_row[obs.robot] = 0
            if test.spread <= self.config.gate_verified_spread:
                self.stats["gate_verified"] += 1
                return "verified"
            return "passed"
        n = self._gated_in_a_row[obs.robot] = self._gated_in_a_row[obs.robot] + 1
        if n <= self.config.gate_lockout:
            self.stats["gated"] += 1
            return "gated"
        self.stats["gate_lockout_release"] += 1
        self._gated_in_a_row[obs.robot] = 0
        return "released"

    def _gate_test(self, obs: Observation) -> GateTest | None:
        """The chi-square innovation test (estimator.gate) of a measurement between linked robots;
        None when a pose's covariance is not known yet (not in iSAM2): it cannot be tested.

        Each variable stands for an iSAM2 variable carried forward: a pose for the latest node in
        iSAM2 at or before its stamp, through the odometry D to the stamp (its error maps by
        Ad(D^-1)), a landmark for itself. With GraphConfig.gate_cross_covariance the cross blocks
        come from iSAM2's joint marginal of those variables: Ad_a P_ab Ad_b^T, exact when the
        odometry after each node is not in iSAM2 yet (the node is its robot's latest there, or the
        pose is on it). A late measurement's pose between two nodes in iSAM2 keeps its marginal but
        no cross blocks: that odometry already shaped the smoothed nodes, so the carried error is
        correlated with it and the carried cross blocks are not exact (the wider block-diagonal
        gate is the safe side)."""
        probe = _GateProbe(self)
        plain = kinds.to_factors(obs, probe)
        variables: dict[int, Variable] = {}
        # probe key -> (the iSAM2 variable it is carried from, Ad(D^-1) or None for the identity)
        sources: dict[int, tuple[int, np.ndarray | None]] = {}
        for f in plain:
            for key in f.keys():
                if key in variables:
                    continue
                if self.keys.is_landmark(key):  # surveyed: exact; else iSAM2's marginal
                    if key in self._surveyed:
                        cov = None
                    elif key in self._landmarks_in:
                        cov = self._node_cov(key)
                        sources[key] = (key, None)
                    else:
                        return None
                    variables[key] = (self._point(key), cov)
                    continue
                robot, stamp = probe.poses[key]
                carried = self._carried_pose(robot, stamp)
                if carried is None:
                    return None
                node, adj, value, cov = carried
                if adj is not None:
                    sources[key] = (node, adj)
                variables[key] = (value, cov)
        cross = self._cross_covariances(sources) if self.config.gate_cross_covariance else None
        return self._gate.test(plain, variables, cross)

    def _cross_covariances(self, sources: dict[int, tuple[int, np.ndarray | None]]) -> dict | None:
        """Cross-covariance blocks between the gate's variables (see _gate_test), None for fewer
        than two distinct iSAM2 variables."""
        nodes = tuple(sorted({node for node, _ in sources.values()}))
        if len(nodes) < 2:
            return None
        joint = self._joint_cov(nodes)
        probes = list(sources.items())
        cross = {}
        for i, (pa, (na, adj_a)) in enumerate(probes):
            for pb, (nb, adj_b) in probes[i + 1:]:
                if na == nb:
                    # unreachable today (every kind has one stamp and no robot observes itself); two
                    # stamps of one robot would need the shared odometry's covariance here, not zero
                    continue
                c = joint.at(na, nb)
                if adj_a is not None:
                    c = adj_a @ c
                if adj_b is not None:
                    c = c @ adj_b.T
                cross[(pa, pb)] = c
        return cross

    def _carried_pose(self, robot: str, stamp: int) -> tuple[int, np.ndarray | None, gtsam.Pose2, np.ndarray] | None:
        """(node, Ad(D^-1), pose, covariance) of `robot`'s pose at `stamp` carried from `node`, the
        latest node at or before it that is in iSAM2, by the odometry D between them: the pose is
        T_node D at iSAM2's current estimate of the node, the covariance Ad(D^-1) P_node Ad(D^-1)^T
        + S_D. Ad(D^-1) is None when a later node is in iSAM2 too (see _gate_test). None if there is
        no such node."""
        track = self.tracks[robot]
        i = track.latest_node_before(stamp)
        while i is not None and i >= 0 and track.node_keys[i] in self._fresh:
            i -= 1
        if i is None or i < 0:
            return None
        k = track.node_keys[i]
        node_cov = self._node_cov(k)
        # each measurement of one camera frame tests the same pose: reuse the propagation while its
        # inputs are the same (the marginal object is cached until the next update)
        hit = self._gate_covs.get((robot, stamp))
        if hit is not None and hit[0] == k and hit[1] is node_cov and hit[2] == track.revision:
            return hit[3]
        delta, adj, cov = carry_covariance(track, i, stamp, node_cov)
        pose = self._node_estimate(robot, k).compose(gtsam.Pose2(*delta))
        # exact unless odometry after the node is in iSAM2 already (a later node is there too); a pose
        # on the node itself (D the identity) is exact either way
        on_node = track.node_stamps[i] == stamp
        later_in = any(key not in self._fresh for key in track.node_keys[i + 1:])
        out = (k, adj if on_node or not later_in else None, pose, cov)
        self._gate_covs[(robot, stamp)] = (k, node_cov, track.revision, out)
        return out


class _GateProbe:
    """The FactorContext of the gate's throwaway factors: Gaussian, the landmarks' own keys, and for
    each pose a probe key (KeyRegistry.probe) instead of a node, so that testing a measurement
    changes nothing in the graph (a refused one leaves no node behind). `poses`: probe key ->
    (robot, stamp_ns)."""

    def __init__(self, graph) -> None:
        self.landmark_key = self.observed_landmark_key = lambda landmark, *_: graph.landmark_key(landmark)
        self.poses: dict[int, tuple[str, int]] = {}

    def pose_key(self, robot: str, stamp_ns: int) -> int:
        key = KeyRegistry.probe(len(self.poses))
        self.poses[key] = (robot, stamp_ns)
        return key

    @staticmethod
    def robust(noise: gtsam.noiseModel.Base) -> gtsam.noiseModel.Base:
        return noise
