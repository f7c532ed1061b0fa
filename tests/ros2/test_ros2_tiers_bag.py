"""The real TIERS ROS 2 bag (sqlite3, Foxy, no embedded definitions) through the shipped topic map:
the counts the bag and the map imply, and that the map's UWB assignment is plausible: the ranges
agree with the motion-capture distances between what the map says carries each node."""

from __future__ import annotations

from importlib import resources
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest

from fleetloc.datasets.ros2_topic_map import load_topic_map
from fleetloc.datasets.rosbag2 import load_rosbag2
from fleetloc.estimator.metrics import truth_at

BAG = Path(__file__).resolve().parents[2] / ".." / "shared" / "data" / "tiers_ros2_shortbag"
MAP = resources.files("fleetloc.datasets") / "ros2_maps" / "tiers_shortbag.yaml"

pytestmark = pytest.mark.skipif(not BAG.is_dir(), reason="needs ../shared/data/tiers_ros2_shortbag")


@pytest.fixture(scope="module")
def data():
    return load_rosbag2(BAG, load_topic_map(MAP))


def test_counts(data):
    s = data.stats
    assert s["robots"] == ["turtle01", "turtle03", "turtle04", "turtle05"]
    # odometry: one increment per message after each topic's first (338 + 340 + 178 + 338 - 4)
    assert s["counts"]["odometry"] == 1190
    # 28 pairs: 6 between anchors (878 messages) skipped, 6 robot-robot, 16 robot-anchor
    assert s["skipped"]["uwb_anchor_to_anchor"] == 878
    assert s["counts"]["range_robot"] == 880 and s["counts"]["range_landmark"] == 2262
    assert s["counts"]["landmark_position"] == 4 and set(data.landmarks) == {"uwb1", "uwb2", "uwb6", "uwb8"}
    assert set(s["ignored_topics"]) >= {"/turtle02/odom", "/vrpn_client_node/chair2/pose"}
    assert "/turtle01/color/yolov4_Spatial_detections" in s["unmapped_topics"] and "/rosout" in s["unmapped_topics"]
    assert s["rejected"] == {}
    assert {r: len(t) for r, t in data.truth.items()} == {"turtle01": 1028, "turtle03": 1032, "turtle04": 1030,
                                                           "turtle05": 1032}
    assert set(data.initial_poses) == set(s["robots"]) and data.reference_robot is None  # the anchors' frame
    assert 17.0 < data.duration_s < 17.5


def test_ranges_follow_mocap_distances(data):
    """Per pair of things the map puts the UWB nodes on, range - mocap distance: the ranges follow
    the distances (residual sd < 0.15 m, node 3's < 0.25 m, while robots move metres) with the offsets the map's
    comments state (robot-anchor median within 0.3 m, tag-to-tag and node 3's within 0.5 m), and each range's
    sigma covers its pair's offset within 2 sigma."""
    res, sigma = defaultdict(list), {}
    for o in data.observations:
        if o.KIND != "range":
            continue
        a, ok = truth_at(data.truth[o.robot], np.array([o.stamp_ns]), max_gap_s=0.5)
        if o.target_kind == "robot":
            b, okb = truth_at(data.truth[o.target], np.array([o.stamp_ns]), max_gap_s=0.5)
            ok, b = ok & okb, b[0, :2]
        else:
            b = np.asarray(data.landmarks[o.target])
        if ok[0]:
            res[(o.robot, o.target, o.target_kind)].append(o.range_m - np.linalg.norm(a[0, :2] - b))
            sigma[(o.robot, o.target, o.target_kind)] = o.sigma_m
    assert len(res) == 22  # 6 robot-robot + 16 robot-anchor pairs
    for (robot, target, kind), r in res.items():
        median = float(np.median(r))
        node3 = "turtle03" in (robot, target)
        assert len(r) > 100 and np.std(r) < (0.25 if node3 else 0.15), (robot, target, np.std(r))
        node3_or_tags = node3 or kind == "robot"
        assert abs(median) < (0.5 if node3_or_tags else 0.3), (robot, target, median)
        assert abs(median) < 2 * sigma[(robot, target, kind)], (robot, target, median)


def test_heading_from_twist_follows_the_mocap_yaw(data):
    """The /cali odometry's orientation is frozen while the robots turn; the map reads its heading from
    twist.angular.z (`heading: twist`), and that heading, started at the mocap's, stays with the mocap
    yaw over the bag (turtle01 and turtle03 turn 141 and 123 degrees): within 1 degree (0.5 and 0.6), where the
    frozen orientation is up to 140 degrees off."""
    from fleetloc.factors.odometry import compose_xyt

    for robot in ("turtle01", "turtle03"):
        odo = [o for o in data.observations if o.KIND == "odometry" and o.robot == robot]
        assert all(o.delta_xyt is not None for o in odo)
        pose, worst, turned = data.initial_poses[robot], 0.0, 0.0
        for o in odo:
            pose = compose_xyt(pose, o.delta_xyt)
            turned += o.delta_xyt[2]
            yaw, ok = truth_at(data.truth[robot], np.array([o.stamp_ns]), max_gap_s=0.5)
            if ok[0]:
                worst = max(worst, abs(np.remainder(pose[2] - yaw[0, 2] + np.pi, 2 * np.pi) - np.pi))
        assert abs(turned) > np.radians(100) and worst < np.radians(1), (robot, np.degrees(turned), np.degrees(worst))


def test_turtle05_stamps_from_receive_time_line_up(data):
    odo = [o for o in data.observations if o.KIND == "odometry" and o.robot == "turtle05"]
    ref = [o for o in data.observations if o.KIND == "odometry" and o.robot == "turtle01"]
    assert abs(odo[0].start_ns - ref[0].start_ns) < 100_000_000  # the header clocks, not 1970 or 48 days off
