"""The innovation gate's side of the shared graph (GraphConfig.gate_chi2; the test itself is
estimator.gate): which measurements go in, and with which kernel (docs/architecture.md §5.5).

A measurement between linked robots is tested at the current estimate before anything is added: its
closed-form model (estimator.measurement_model, the EKF's) is linearised at the variables it
involves as a CovarianceSource gives them: each pose carried to the stamp with its covariance and the
adjoint Ad(D^-1) of the carrying odometry (estimator.covariances), a landmark exact or with its
marginal. With GraphConfig.gate_cross_covariance the cross block of two carried variables comes from
the solver's joint marginal of their nodes: Ad_a P_ab Ad_b^T. Testing builds no factor and no node, so
a refused measurement leaves the graph as it was.
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass
from typing import Protocol

import gtsam
import numpy as np

from fleetloc.estimator.gate import Gate, GateTest
from fleetloc.estimator.graph_config import GraphConfig
from fleetloc.estimator.measurement_model import DIMENSION, DegenerateMeasurement, linearize
from fleetloc.estimator.track import Xyt
from fleetloc.factors import Observation


@dataclass(frozen=True)
class CarriedPose:
    """A pose at a stamp carried from node `key`: `pose` [m, m, rad], covariance `cov` (tangent
    space), `adjoint` Ad(D^-1) mapping the node's error to it (None: no exact cross block)."""

    key: int
    adjoint: np.ndarray | None
    pose: Xyt
    cov: np.ndarray


@dataclass(frozen=True)
class CarriedPoint:
    """A landmark's position `xy` [m] with covariance `cov` [m^2] (None: exact, surveyed), the solver
    variable it is (`key`, None when exact: no cross block)."""

    key: int | None
    xy: np.ndarray
    cov: np.ndarray | None


class CovarianceSource(Protocol):
    """The gate's view of the graph: variables at the current estimate with their covariances."""

    def marginal(self, key: int) -> np.ndarray:
        """A solver variable's marginal covariance."""

    def joint(self, keys: tuple[int, ...]) -> gtsam.JointMarginal | None:
        """The joint marginal covariance of solver variables (sorted keys); None when the source does
        not compute it (the gate then takes them as independent)."""

    def carried_pose(self, robot: str, stamp_ns: int) -> CarriedPose | None:
        """A linked robot's pose at a stamp; None if no node of it is in the solver at or before it."""

    def landmark(self, landmark: str) -> CarriedPoint | None:
        """A landmark's position; None if it cannot be tested yet (not in the solver)."""


class GraphGate:
    """The gate's verdicts on the graph's measurements (module docstring), over `source`."""

    def __init__(self, config: GraphConfig, source: CovarianceSource, stats: Counter) -> None:
        if config.gate_chi2 is None:
            raise ValueError("GraphGate needs GraphConfig.gate_chi2")
        self.config, self.stats = config, stats
        self._source = source
        self._gate = Gate(config.gate_chi2)
        self._gated_in_a_row: Counter = Counter()  # observer -> consecutive gated measurements

    def verdict(self, obs: Observation) -> str:
        """"verified" (passed a tight gate, see GraphConfig.robust_verified), "passed" (a wide one),
        "untested" (a variable's covariance is not known yet), "gated" (refused, counted) or
        "released": after `gate_lockout` refusals in a row of one observer its next measurement is
        taken anyway (counted), so a robot the graph lost is not locked out for good."""
        test = self.test(obs)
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

    def test(self, obs: Observation) -> GateTest | None:
        """The chi-square innovation test (estimator.gate) of a measurement between linked robots at
        the source's estimate; None when a variable cannot be tested yet. A measurement whose model
        is degenerate there (the target within 1 nm of its observer: its bearing is undefined)
        fails, as the EKF skips it."""
        source = self._source
        observer = source.carried_pose(obs.robot, obs.stamp_ns)
        if observer is None:
            return None
        # the solver variable each side is carried from, (key, Ad(D^-1) or None for the identity), for
        # the cross block; None: no exact cross block or an exact variable
        sources: list[tuple[int, np.ndarray | None] | None] = [
            (observer.key, observer.adjoint) if observer.adjoint is not None else None]
        if obs.target_kind == "landmark":
            point = source.landmark(obs.target)
            if point is None:
                return None
            target_value, target_cov = point.xy, point.cov
            sources.append((point.key, None) if point.key is not None else None)
        else:
            target = source.carried_pose(obs.target, obs.stamp_ns)
            if target is None:
                return None
            target_value, target_cov = target.pose, target.cov
            sources.append((target.key, target.adjoint) if target.adjoint is not None else None)
        try:
            lin = linearize(obs, observer.pose, target_value)
        except DegenerateMeasurement:
            return GateTest(False, math.inf, DIMENSION[type(obs)], math.inf)
        cross = None
        if self.config.gate_cross_covariance and sources[0] is not None and sources[1] is not None:
            cross = self._cross_block(sources[0], sources[1])
        return self._gate.test(lin, (observer.cov, target_cov), cross)

    def _cross_block(self, a: tuple[int, np.ndarray | None], b: tuple[int, np.ndarray | None]) -> np.ndarray | None:
        """E[d_a d_b^T] of two carried variables, each (solver key, Ad(D^-1) of the carrying odometry,
        None for the identity), from the joint marginal: Ad_a P_ab Ad_b^T; None for one variable
        (unreachable today: no robot observes itself; two stamps of one robot would need the shared
        odometry's covariance here, not zero, or the source not computing it)."""
        (ka, adj_a), (kb, adj_b) = a, b
        if ka == kb:
            return None
        joint = self._source.joint(tuple(sorted((ka, kb))))
        if joint is None:
            return None
        c = joint.at(ka, kb)
        if adj_a is not None:
            c = adj_a @ c
        return c @ adj_b.T if adj_b is not None else c


class KernelContext:
    """The graph as a FactorContext (factors.context) with a robust kernel of its own: the one a
    measurement the gate verified goes in with (GraphConfig.robust_verified: "none" keeps its noise
    model Gaussian, as in the EKF; another name wraps it as `graph.kernel` does)."""

    def __init__(self, graph, name: str, k: float = 1.0) -> None:
        self.pose_key, self.landmark_key = graph.pose_key, graph.landmark_key
        self.observed_landmark_key = graph.observed_landmark_key
        self._kernel, self._name, self._k = graph.kernel, name, k

    def robust(self, noise: gtsam.noiseModel.Base) -> gtsam.noiseModel.Base:
        return self._kernel(noise, self._name, self._k)
