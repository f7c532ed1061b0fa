"""GraphCovariances, the gate's covariance source, on real graphs: a carried pose is the solver's node
carried by the odometry with its covariance, and one reused between updates is bit for bit what a
fresh computation gives."""

from __future__ import annotations

import random

import numpy as np

from fleetloc.datasets.sim_team import SimNoise, simulate_team
from fleetloc.estimator.shared_graph import GraphConfig, SharedGraph
from fleetloc.estimator.track import pose_after_node


def test_a_carried_pose_is_the_latest_node_in_the_solver_carried_by_the_odometry():
    sc = simulate_team(2, 10.0, seed=2, noise=SimNoise())
    g = SharedGraph(GraphConfig(reference_robot="r0", reference_pose=sc.initial_poses["r0"]))
    g.apply(sc.observations, flush_every_ns=1_000_000_000)
    track = g.tracks["r0"]
    stamp = track.node_stamps[-1] + 300_000_000  # past the latest node: carried by odometry
    carried = g.covariances.carried_pose("r0", stamp)
    key = track.node_keys[-1]
    pose, cov = pose_after_node(track, len(track.node_keys) - 1, stamp, g.isam.calculateEstimatePose2(key),
                                g.isam.marginalCovariance(key))
    assert carried.key == key and carried.adjoint is not None  # nothing after the node is in iSAM2
    np.testing.assert_allclose(carried.pose, (pose.x(), pose.y(), pose.theta()), atol=1e-12)
    np.testing.assert_allclose(carried.cov, cov, rtol=1e-12, atol=1e-18)
    # between two nodes both in iSAM2: the marginal is carried, the adjoint (cross block) is not exact
    between = (track.node_stamps[-3] + track.node_stamps[-2]) // 2
    assert g.covariances.carried_pose("r0", between).adjoint is None
    # the marginal the source answers is the solver's
    np.testing.assert_array_equal(g.covariances.marginal(key), g.isam.marginalCovariance(key))


def test_reused_pose_covariances_are_the_ones_computed_afresh():
    """Through updates, odometry arriving late (a shuffled stream) and segment splits, every reused
    carried pose is bit for bit what a fresh computation gives."""
    sc = simulate_team(3, 30.0, seed=4, noise=SimNoise())
    obs = list(sc.observations)
    rng = random.Random(1)
    for i in range(len(obs) - 60, 0, -1):  # some odometry and measurements arrive 50 messages late
        if rng.random() < (0.03 if obs[i].KIND == "odometry" else 0.2):
            obs.insert(i + 50, obs.pop(i))
    g = SharedGraph(GraphConfig(reference_robot="r0", reference_pose=sc.initial_poses["r0"]))
    source, carried_pose = g.covariances, g.covariances.carried_pose
    last: dict = {}
    reused = 0

    def checked(robot: str, stamp: int, reuse: bool = True):
        nonlocal reused
        want = carried_pose(robot, stamp, reuse=False)
        got = carried_pose(robot, stamp)
        reused += got is not None and got is last.get((robot, stamp))
        last[(robot, stamp)] = got
        assert (got is None) == (want is None)
        if want is not None:
            assert got.key == want.key and got.pose == want.pose and np.array_equal(got.cov, want.cov)
            assert (got.adjoint is None) == (want.adjoint is None)
            assert got.adjoint is None or np.array_equal(got.adjoint, want.adjoint)
        return got

    source.carried_pose = checked  # the gate asks through this object
    g.apply(obs, flush_every_ns=1_000_000_000)
    assert reused > 50 and g.stats["segment_split"] > 0 and g.stats["segment_reintegrated"] > 0
