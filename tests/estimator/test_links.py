"""estimator.links: when and how each robot joined the reference frame, and its ref_T_odom's error."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from fleetloc.datasets.sim_team import SimNoise, simulate_team
from fleetloc.estimator.links import graph_links, score_links
from fleetloc.estimator.shared_graph import GraphConfig, SharedGraph
from fleetloc.estimator.types import Trajectory
from fleetloc.factors import LandmarkPosition


@pytest.fixture(scope="module")
def scene():
    # 3 robots, 40 s, range-bearing between them: r1 and r2 join r0's frame by point alignment
    return simulate_team(3, 40.0, seed=3, noise=SimNoise())


def _feed(observations, cfg: GraphConfig) -> tuple[SharedGraph, dict[str, int]]:
    """Feed one observation at a time, flushing every 0.5 s of data; returns the graph and, per robot,
    the newest stamp fed when it was first seen linked (what linked_by must say)."""
    g = SharedGraph(cfg)
    seen: dict[str, int] = {}
    newest, next_flush = 0, None
    for obs in observations:
        if not isinstance(obs, LandmarkPosition):
            newest = max(newest, obs.stamp_ns)
        g.process(obs)
        for r in g.linked - set(seen):
            seen[r] = newest
        if next_flush is None or obs.stamp_ns >= next_flush:
            g.flush()
            next_flush = obs.stamp_ns + 500_000_000
    g.flush()
    return g, seen


def test_links_say_when_how_and_where_each_robot_joined(scene):
    g, seen = _feed(scene.observations, GraphConfig(reference_robot="r0", reference_pose=scene.initial_poses["r0"]))
    links = graph_links(g)
    assert set(links) == {"r0", "r1", "r2"}
    assert links["r0"]["by"] == "start given" and links["r0"]["linked_at_ns"] == g.links()["r0"].origin_ns
    for r in ("r1", "r2"):
        link = links[r]
        assert link["by"] == "point alignment"
        assert link["linked_at_ns"] == seen[r] > g.links()[r].origin_ns
        assert link["origin_ns"] == g.links()[r].origin_ns
        xyt, cov = g.ref_T_odom(r)
        assert link["ref_T_odom"] == list(xyt)
        assert np.allclose(link["sigma"], np.sqrt(np.diag(cov)))


def test_score_links_against_truth(scene):
    g, _ = _feed(scene.observations, GraphConfig(reference_robot="r0", reference_pose=scene.initial_poses["r0"]))
    scored = score_links(graph_links(g), scene.truth, scene.start_ns)
    for r in ("r1", "r2"):
        est_xyt, cov = g.ref_T_odom(r)
        true = scene.initial_poses[r]  # the odometry frame is the robot's pose at its start
        err = np.asarray(gtsam.Pose2(*est_xyt).localCoordinates(gtsam.Pose2(*true)))
        s = scored[r]
        assert s["error_m"] == pytest.approx(np.hypot(est_xyt[0] - true[0], est_xyt[1] - true[1]), abs=1e-9)
        assert s["error_deg"] == pytest.approx(np.degrees(est_xyt[2] - true[2]), abs=1e-7)
        assert s["nees"] == pytest.approx(err @ np.linalg.solve(cov, err) / 3.0, rel=1e-6)
        assert s["linked_at_s"] == pytest.approx((s["linked_at_ns"] - scene.start_ns) * 1e-9)
        assert "cov" not in s
    assert scored["r0"]["error_m"] == pytest.approx(0.0, abs=1e-6)


def test_score_links_without_truth_at_the_origin_leaves_the_errors_empty():
    link = {"linked_at_ns": 3_000_000_000, "by": "range alignment", "origin_ns": 1_000_000_000,
            "ref_T_odom": [1.0, 2.0, 0.3], "sigma": [0.1, 0.1, 0.01], "cov": np.diag([0.01, 0.01, 1e-4]).tolist()}
    late_truth = Trajectory(np.array([5_000_000_000, 6_000_000_000]), np.zeros((2, 3)))
    for truth in ({}, {"b": late_truth}):
        s = score_links({"b": link}, truth, 0)["b"]
        assert s["error_m"] is None and s["error_deg"] is None and s["nees"] is None
        assert s["linked_at_s"] == pytest.approx(3.0)


def test_a_robot_linked_by_a_replayed_held_range_is_stamped_when_it_linked():
    """In a range-only team a robot whose ranges went only to other islands is linked when the first of
    them merges and replays what it held: its link time is then, not the held range's older stamp."""
    from fleetloc.datasets.sim_team import ranges_only

    sc = simulate_team(4, 60.0, seed=2, noise=SimNoise())
    obs = ranges_only(sc.observations, SimNoise().sigma_range_m)
    g, seen = _feed(obs, GraphConfig(reference_robot="r0", reference_pose=sc.initial_poses["r0"]))
    links = graph_links(g)
    assert set(links) == {"r0", "r1", "r2", "r3"}
    for r in ("r1", "r2", "r3"):
        assert links[r]["by"] == "range alignment" and links[r]["linked_at_ns"] == seen[r], r


def _late_r2_bounded(seed: int) -> tuple[SharedGraph, object]:
    """Bounded mode (lag 20 s), 3 robots over 90 s, r2's measurements only from 30 s on: r2's island is
    cut to the window before it links, so its ref_T_odom is read through an anchor node."""
    from fleetloc.factors import Odometry

    sc = simulate_team(3, 90.0, seed=seed, noise=SimNoise())
    t30 = sc.start_ns + 30_000_000_000
    obs = [o for o in sc.observations if isinstance(o, (Odometry, LandmarkPosition))
           or not ("r2" in (o.robot, getattr(o, "target", None)) and o.stamp_ns < t30)]
    g, _ = _feed(obs, GraphConfig(reference_robot="r0", reference_pose=sc.initial_poses["r0"], lag_s=20.0))
    return g, sc


def test_a_bounded_graphs_link_covariance_is_consistent_over_seeds():
    """The island-merge prior of bounded mode (IslandManager.merge) restates what the replayed
    measurements say; as tight as the alignment's inlier threshold it made r2's merged frame 2-3x
    overconfident. Over 20 seeds the mean NEES per DOF of r2's ref_T_odom is 1 for a consistent graph;
    measured 1.13 (1.97 with the tight prior). Required < 1.6."""
    nees = []
    for seed in range(20):
        g, sc = _late_r2_bounded(seed)
        assert g.timeline.anchor_of("r2")[1] is not None, seed  # read through the anchor: the case this is about
        link = score_links(graph_links(g), sc.truth, sc.start_ns)["r2"]
        assert link["by"] == "point alignment" and link["linked_at_s"] > 30.0, (seed, link)
        nees.append(link["nees"])
    assert 0.5 < np.mean(nees) < 1.6, np.round(nees, 2)
