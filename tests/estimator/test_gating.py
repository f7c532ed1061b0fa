"""GraphGate on its own, over a CovarianceSource given by hand (and one cross block from a real iSAM2
joint marginal): the innovation distance it tests, and its verdicts."""

from __future__ import annotations

from collections import Counter

import gtsam
import numpy as np
import pytest

from fleetloc.estimator.gating import CarriedPoint, CarriedPose, GraphGate
from fleetloc.estimator.graph_config import GraphConfig
from fleetloc.factors.range import Range

P_OBS = np.diag([0.01, 0.01, 0.001])
P_TGT = np.diag([0.04, 0.04, 0.001])


class _Source:
    """Observer "a" at the origin, target "b" at (3, 4): 5 m apart; `joint` an optional cross block."""

    def __init__(self, cross: np.ndarray | None = None, adjoint: np.ndarray | None = None) -> None:
        self.cross, self.adjoint = cross, adjoint

    def marginal(self, key: int) -> np.ndarray:
        return {1: P_OBS, 2: P_TGT}[key]

    def joint(self, keys: tuple[int, ...]):
        cross = self.cross

        class _Joint:
            def at(self, ka: int, kb: int) -> np.ndarray:
                return cross if (ka, kb) == (1, 2) else cross.T
        return _Joint()

    def carried_pose(self, robot: str, stamp_ns: int) -> CarriedPose | None:
        if robot == "a":
            return CarriedPose(1, self.adjoint, (0.0, 0.0, 0.0), P_OBS)
        if robot == "b":
            return CarriedPose(2, self.adjoint, (3.0, 4.0, 0.0), P_TGT)
        return None

    def landmark(self, landmark: str) -> CarriedPoint | None:
        return CarriedPoint(None, np.array([3.0, 4.0]), None) if landmark == "L" else None


def _range(z: float, seq: int = 0, target: str = "b", kind: str = "robot") -> Range:
    return Range(robot="a", boot_id="x", seq=seq, stamp_ns=1, target=target, target_kind=kind, range_m=z, sigma_m=0.1)


def test_the_tested_distance_is_the_innovation_over_its_covariance():
    # h = |p_b - p_a| = 5; H_a = (-0.6, -0.8, 0), H_b = (0.6, 0.8, 0):
    # S = 0.6^2 0.01 + 0.8^2 0.01 + 0.6^2 0.04 + 0.8^2 0.04 + 0.1^2 = 0.06
    gate = GraphGate(GraphConfig(), _Source(), Counter())
    test = gate.test(_range(5.5))
    assert test.passed and test.d2 == pytest.approx(0.25 / 0.06, rel=1e-12) and test.dim == 1
    assert test.spread == pytest.approx(6.0, rel=1e-12)  # S / R
    # a surveyed landmark at the same place is exact: only the observer's covariance counts
    assert gate.test(_range(5.5, target="L", kind="landmark")).d2 == pytest.approx(0.25 / 0.02, rel=1e-12)
    assert gate.test(_range(5.5, target="c")) is None  # no carried pose: untestable


def test_the_cross_block_comes_from_the_sources_joint_marginal():
    # positively correlated positions: the range between them is known better than either position
    c = np.diag([0.015, 0.015, 0.0])
    with_cross = GraphGate(GraphConfig(), _Source(cross=c, adjoint=np.eye(3)), Counter()).test(_range(5.5))
    # S = 0.06 - 2 H_a C H_b^T = 0.06 - 2 * 0.015 = 0.03
    assert with_cross.d2 == pytest.approx(0.25 / 0.03, rel=1e-12)
    off = GraphGate(GraphConfig(gate_cross_covariance=False), _Source(cross=c, adjoint=np.eye(3)), Counter())
    assert off.test(_range(5.5)).d2 == pytest.approx(0.25 / 0.06, rel=1e-12)


def test_a_real_joint_marginal_feeds_the_cross_block():
    """Two poses tied by a between factor in iSAM2: the source's joint marginal block P_ab is what the
    gate subtracts, Ad_a P_ab Ad_b^T with identity adjoints."""
    isam = gtsam.ISAM2()
    g, v = gtsam.NonlinearFactorGraph(), gtsam.Values()
    g.add(gtsam.PriorFactorPose2(1, gtsam.Pose2(), gtsam.noiseModel.Diagonal.Sigmas(np.array([0.1, 0.1, 0.01]))))
    g.add(gtsam.BetweenFactorPose2(1, 2, gtsam.Pose2(3, 4, 0), gtsam.noiseModel.Diagonal.Sigmas(np.array([0.05, 0.05, 0.01]))))
    v.insert(1, gtsam.Pose2())
    v.insert(2, gtsam.Pose2(3, 4, 0))
    isam.update(g, v)
    cross = isam.jointMarginalCovariance([1, 2]).at(1, 2)
    source = _Source(cross=cross, adjoint=np.eye(3))
    source.marginal = lambda key: isam.marginalCovariance(key)  # noqa: E731 - the real marginals
    p_a, p_b = isam.marginalCovariance(1), isam.marginalCovariance(2)
    source.carried_pose = lambda robot, stamp: CarriedPose(1 if robot == "a" else 2, np.eye(3),  # noqa: E731
                                                           (0.0, 0.0, 0.0) if robot == "a" else (3.0, 4.0, 0.0),
                                                           p_a if robot == "a" else p_b)
    test = GraphGate(GraphConfig(), source, Counter()).test(_range(5.2))
    h_a, h_b = np.array([-0.6, -0.8, 0.0]), np.array([0.6, 0.8, 0.0])
    s = h_a @ p_a @ h_a + h_b @ p_b @ h_b + 2 * h_a @ cross @ h_b + 0.01
    assert test.d2 == pytest.approx(0.04 / s, rel=1e-9)


def test_verdicts_gate_then_release_an_observer_locked_out():
    stats = Counter()
    gate = GraphGate(GraphConfig(gate_lockout=2), _Source(), stats)
    assert gate.verdict(_range(5.05)) == "verified"  # spread 6 <= gate_verified_spread
    assert GraphGate(GraphConfig(gate_verified_spread=5.0), _Source(), Counter()).verdict(_range(5.05)) == "passed"
    assert [gate.verdict(_range(7.0, seq=i)) for i in range(4)] == ["gated", "gated", "released", "gated"]
    assert stats["gated"] == 3 and stats["gate_lockout_release"] == 1 and stats["gate_verified"] == 1
    assert gate.verdict(_range(5.0, target="c")) == "untested"
