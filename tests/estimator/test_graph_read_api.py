"""SharedGraph's read API: smoothed() reads iSAM2's current estimate (not the insertion guess),
links() and diagnostics() are immutable copies the graph does not change afterwards."""

from __future__ import annotations

import dataclasses

import gtsam
import numpy as np
import pytest

from fleetloc.datasets.sim_team import simulate_team
from fleetloc.estimator.graph_types import GraphDiagnostics, LinkInfo
from fleetloc.estimator.shared_graph import GraphConfig, SharedGraph
from fleetloc.estimator.track import pose_after_node
from fleetloc.factors import Odometry


@pytest.fixture(scope="module")
def scene():
    return simulate_team(3, 20.0, seed=3)


@pytest.fixture(scope="module")
def graph(scene):
    g = SharedGraph(GraphConfig(reference_robot="r0", reference_pose=scene.initial_poses["r0"]))
    g.apply(scene.observations, flush_every_ns=500_000_000)
    g.refine(2)
    return g


def _mid_node(graph, robot: str) -> tuple[int, int, int]:
    track = graph.tracks[robot]
    i = len(track.node_keys) // 2
    return i, track.node_stamps[i], track.node_keys[i]


def test_smoothed_exact_is_isam2s_current_value_and_marginal(graph):
    i, stamp, key = _mid_node(graph, "r1")
    est = graph.smoothed("r1", stamp, with_cov=True, exact=True)
    node = graph.isam.calculateEstimatePose2(key)
    assert est.pose.equals(node, 0.0) and est.xyt == (node.x(), node.y(), node.theta())
    np.testing.assert_array_equal(est.cov, graph.isam.marginalCovariance(key))
    assert est.linked and est.stamp_ns == stamp
    assert graph.smoothed("r1", stamp + 1, exact=True) is None  # no node at exactly that stamp


def test_smoothed_between_nodes_carries_the_node_by_odometry(graph):
    i, stamp, key = _mid_node(graph, "r2")
    track = graph.tracks["r2"]
    t = (stamp + track.node_stamps[i + 1]) // 2
    est = graph.smoothed("r2", t, with_cov=True)
    pose, cov = pose_after_node(track, i, t, graph.isam.calculateEstimatePose2(key), graph.isam.marginalCovariance(key))
    assert est.xyt == (pose.x(), pose.y(), pose.theta())
    np.testing.assert_array_equal(est.cov, cov)
    assert np.all(np.linalg.eigvalsh(est.cov) > np.linalg.eigvalsh(graph.isam.marginalCovariance(key))[0])


def test_smoothed_reads_the_solver_now_not_the_last_flush(scene):
    """estimate() reads a robot's latest node as the last flush left it; smoothed() asks iSAM2, so it
    follows updates made since (here: relinearising updates outside flush)."""
    g = SharedGraph(GraphConfig(reference_robot="r0", reference_pose=scene.initial_poses["r0"]))
    g.apply(scene.observations, flush_every_ns=500_000_000)
    track = g.tracks["r1"]
    stamp, key = track.node_stamps[-1], track.node_keys[-1]
    assert g.smoothed("r1", stamp, exact=True).xyt == g.estimate("r1", stamp).xyt
    for _ in range(3):
        g.isam.update()
    now = g.isam.calculateEstimatePose2(key)
    assert g.smoothed("r1", stamp, exact=True).xyt == (now.x(), now.y(), now.theta())


def test_smoothed_is_none_for_unlinked_unknown_and_pending(scene):
    g = SharedGraph(GraphConfig(reference_robot="r0", reference_pose=scene.initial_poses["r0"]))
    odo = [o for o in scene.observations if isinstance(o, Odometry)]
    for o in odo[:200]:
        g.process(o)
    stamp = g.tracks["r0"].node_stamps[-1]
    assert g.smoothed("r0", stamp, exact=True) is None  # not flushed: the node is not in iSAM2 yet
    g.flush()
    assert g.smoothed("r0", stamp, exact=True) is not None
    assert g.smoothed("r1", stamp) is None  # an island: no reference-frame estimate
    assert g.smoothed("nobody", stamp) is None
    assert g.smoothed("r0", g.tracks["r0"].node_stamps[0] - 1) is None  # before its first node


def test_solution_at_reads_another_solution_of_the_same_nodes(graph):
    i, stamp, key = _mid_node(graph, "r1")
    values = gtsam.Values()
    values.insert(key, gtsam.Pose2(1.0, 2.0, 0.5))
    est = graph.solution_at("r1", stamp, values)
    assert est.xyt == (1.0, 2.0, 0.5) and est.cov is None
    assert graph.solution_at("r1", graph.tracks["r1"].node_stamps[i + 1], values) is None  # not in `values`


def test_links_are_immutable_copies(graph, scene):
    links = graph.links()
    assert set(links) == {"r0", "r1", "r2"}
    assert links["r0"] == LinkInfo("r0", graph.tracks["r0"].node_stamps[0], "start given", graph.tracks["r0"].node_stamps[0])
    assert {links[r].by for r in ("r1", "r2")} <= {"point alignment", "relative pose"}
    assert all(link.linked_at_ns >= link.origin_ns for link in links.values())
    with pytest.raises(dataclasses.FrozenInstanceError):
        links["r1"].by = "x"
    links.pop("r1")
    assert "r1" in graph.links()


def test_diagnostics_is_a_snapshot(scene):
    g = SharedGraph(GraphConfig(reference_robot="r0", reference_pose=scene.initial_poses["r0"]))
    half = len(scene.observations) // 4
    for o in scene.observations[:half]:
        g.process(o)
    before = g.diagnostics()
    assert isinstance(before, GraphDiagnostics)
    assert before.variables == 0 and before.pending_values > 0 and before.pending_factors > 0
    assert before.robots == ("r0", "r1", "r2") and "r0" in before.linked and not before.bounded
    assert before.islands == frozenset(before.robots) - before.linked
    g.flush()
    after = g.diagnostics()
    assert after.variables == before.pending_values and after.pending_values == 0
    assert before.stats.get("updates", 0) == 0 and after.stats["updates"] == 1  # the old one did not move
    with pytest.raises(TypeError):
        after.stats["updates"] = 5
