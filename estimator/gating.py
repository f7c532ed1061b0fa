"""The innovation gate's side of the shared graph (GraphConfig.gate_chi2; the test itself is
estimator.gate): which measurements go in, and with which kernel.

A measurement between linked robots is tested at the current estimate before anything is added: its
closed-form model (estimator.measurement_model, the EKF's) is linearised at the poses at its stamp,
each the latest node in iSAM2 carried forward by odometry with its marginal (and the cross block of
iSAM2's joint marginal between the two, GraphConfig.gate_cross_covariance); a landmark is exact when
surveyed, else its marginal. Testing builds no factor and no node, so a refused measurement leaves
the graph as it was. GatingMixin is part of SharedGraph and uses its state (tracks, values, marginal
cache).
"""

from __future__ import annotations

import math

import numpy as np

from fleetloc.estimator.gate import GateTest
from fleetloc.estimator.measurement_model import DIMENSION, DegenerateMeasurement, linearize
from fleetloc.estimator.track import Xyt, carry_covariance
from fleetloc.factors import Observation
from fleetloc.factors.odometry import compose_xyt, xyt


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
        None when a variable's covariance is not known yet (a pose or landmark not in iSAM2): it
        cannot be tested.

        Each variable stands for an iSAM2 variable carried forward: a pose for the latest node in
        iSAM2 at or before its stamp, through the odometry D to the stamp (its error maps by
        Ad(D^-1)), a landmark for itself (exact when surveyed). With
        GraphConfig.gate_cross_covariance the cross block comes from iSAM2's joint marginal of the
        two: Ad_a P_ab Ad_b^T, exact when the odometry after each node is not in iSAM2 yet (the node
        is its robot's latest there, or the pose is on it). A late measurement's pose between two
        nodes in iSAM2 keeps its marginal but no cross block: that odometry already shaped the
        smoothed nodes, so the carried error is correlated with it and the carried cross block is
        not exact (the wider block-diagonal gate is the safe side). A measurement whose model is
        degenerate at the estimate (the target within 1 nm of its observer: its bearing is undefined)
        fails, as the EKF skips it."""
        observer = self._carried_pose(obs.robot, obs.stamp_ns)
        if observer is None:
            return None
        # the iSAM2 variable each side is carried from, (key, Ad(D^-1) or None for the identity), for
        # the cross block; None: no exact cross block (see above) or an exact variable
        sources: list[tuple[int, np.ndarray | None] | None] = [observer[:2] if observer[1] is not None else None]
        if obs.target_kind == "landmark":
            key = self.landmark_key(obs.target)
            surveyed = self._surveyed.get(key)
            if surveyed is not None:
                target_value, target_cov = surveyed[0], None
                sources.append(None)
            elif key in self._landmarks_in:
                target_value, target_cov = self._point(key), self._node_cov(key)
                sources.append((key, None))
            else:
                return None
        else:
            target = self._carried_pose(obs.target, obs.stamp_ns)
            if target is None:
                return None
            target_value, target_cov = target[2], target[3]
            sources.append(target[:2] if target[1] is not None else None)
        try:
            lin = linearize(obs, observer[2], target_value)
        except DegenerateMeasurement:
            return GateTest(False, math.inf, DIMENSION[type(obs)], math.inf)
        cross = None
        if self.config.gate_cross_covariance and sources[0] is not None and sources[1] is not None:
            cross = self._cross_block(sources[0], sources[1])
        return self._gate.test(lin, (observer[3], target_cov), cross)

    def _cross_block(self, a: tuple[int, np.ndarray | None], b: tuple[int, np.ndarray | None]) -> np.ndarray | None:
        """E[d_a d_b^T] of two carried variables, each (iSAM2 key, Ad(D^-1) of the carrying odometry,
        None for the identity), from iSAM2's joint marginal: Ad_a P_ab Ad_b^T; None for one variable
        (unreachable today: no robot observes itself; two stamps of one robot would need the shared
        odometry's covariance here, not zero)."""
        (ka, adj_a), (kb, adj_b) = a, b
        if ka == kb:
            return None
        c = self._joint_cov(tuple(sorted((ka, kb)))).at(ka, kb)
        if adj_a is not None:
            c = adj_a @ c
        return c @ adj_b.T if adj_b is not None else c

    def _carried_pose(self, robot: str, stamp: int) -> tuple[int, np.ndarray | None, Xyt, np.ndarray] | None:
        """(node, Ad(D^-1), pose, covariance) of `robot`'s pose at `stamp` carried from `node`, the
        latest node at or before it that is in iSAM2, by the odometry D between them: the pose is
        T_node D at iSAM2's current estimate of the node, the covariance Ad(D^-1) P_node Ad(D^-1)^T
        + S_D. Ad(D^-1) is None when a later node is in iSAM2 too (see _gate_test). None if there is
        no such node."""
        track = self.tracks[robot]
        i = track.latest_node_before(stamp)
        while i is not None and i >= 0 and track.node_keys[i] in self._pending:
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
        pose = compose_xyt(xyt(self._node_estimate(robot, k)), delta)
        # exact unless odometry after the node is in iSAM2 already (a later node is there too); a pose
        # on the node itself (D the identity) is exact either way
        on_node = track.node_stamps[i] == stamp
        later_in = any(key not in self._pending for key in track.node_keys[i + 1:])
        out = (k, adj if on_node or not later_in else None, pose, cov)
        self._gate_covs[(robot, stamp)] = (k, node_cov, track.revision, out)
        return out
