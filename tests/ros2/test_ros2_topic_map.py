"""Topic maps: patterns, templates, first match wins, bad maps refused naming the field, and a bag
whose topics the map names with a type that has no definition is counted, never fatal."""

from __future__ import annotations

import pytest

from fleetloc.datasets.ros2_topic_map import CONVENTION, load_topic_map, parse_topic_map

DOC = {
    "distro": "foxy",
    "uwb_nodes": {"7": {"robot": "turtle01"}, 1: {"position": [4.0, 9.0], "sigma_m": 0.1}},
    "topics": [
        {"topic": "/uwb/tof/n_3/n_{b}/distance", "kind": "uwb_range", "nodes": ["3", "{b}"], "sigma_m": 0.3},
        {"topic": "/uwb/tof/n_{a}/n_{b}/distance", "kind": "uwb_range", "sigma_m": 0.15},
        {"topic": "/vrpn_client_node/turtlebot{n}_cap/pose", "kind": "truth", "robot": "turtle0{n}"},
        {"topic": "/cali/turtle{n}/odom", "kind": "odometry", "robot": "turtle{n}", "clock_offset_s": -1.5},
    ],
}


def test_patterns_and_templates():
    m = parse_topic_map(DOC)
    rule, g = m.rule_for("/vrpn_client_node/turtlebot1_cap/pose")
    assert rule.kind == "truth" and rule.robot_of(g) == "turtle01"
    rule, g = m.rule_for("/uwb/tof/n_3/n_8/distance")
    assert rule.sigma_m == 0.3 and rule.nodes_of(g) == ("3", "8")  # the first match wins
    rule, g = m.rule_for("/uwb/tof/n_1/n_8/distance")
    assert rule.sigma_m == 0.15 and rule.nodes_of(g) == ("1", "8")
    rule, g = m.rule_for("/cali/turtle04/odom")
    assert rule.robot_of(g) == "turtle04" and rule.clock_offset_ns == -1_500_000_000
    assert m.rule_for("/cali/turtle04/odom/extra") is None and m.rule_for("/rosout") is None
    assert m.uwb_nodes["1"].position == (4.0, 9.0) and m.uwb_nodes["7"].robot == "turtle01"
    rule, g = CONVENTION.rule_for("/r1/fleetloc/range")
    assert rule.kind == "measurement" and rule.robot_of(g) == "r1"
    assert CONVENTION.rule_for("/r1/odom")[0].kind == "odometry"


@pytest.mark.parametrize("change, field", [
    ({"distro": "kinetic"}, "distro"),
    ({"topics": []}, "topics"),
    ({"topics": [{"topic": "/a/odom", "kind": "odom"}]}, "kind"),
    ({"topics": [{"topic": "/a/odom", "kind": "odometry"}]}, "robot"),
    ({"topics": [{"topic": "/{x}/odom", "kind": "odometry", "robot": "{y}"}]}, "robot"),
    ({"topics": [{"topic": "/uwb/{a}/{b}", "kind": "uwb_range"}]}, "sigma_m"),
    ({"topics": [{"topic": "/a/odom", "kind": "odometry", "robot": "a", "density": [1, 2]}]}, "density"),
    ({"uwb_nodes": {"1": {"robot": "a", "position": [0, 0]}}}, "uwb_nodes[1]"),
    ({"topics": [{"topic": "/a/odom", "kind": "odometry", "robot": "a", "heading": "imu"}]}, "heading"),
    ({"topics": [{"topic": "/a/gt", "kind": "truth", "robot": "a", "heading": "twist"}]}, "heading"),
    ({"extra": 1}, "unknown top-level"),
])
def test_bad_maps_name_the_field(change, field):
    with pytest.raises(ValueError, match=field.replace("[", r"\[").replace("]", r"\]")):
        parse_topic_map({**DOC, **change})


def test_load_names_the_file(tmp_path):
    p = tmp_path / "m.yaml"
    p.write_text("topics: [ {topic: /a/odom, kind: odometry, robot: a} ]\n")
    assert load_topic_map(p).rules[0].robot == "a"
    p.write_text("topics: [unclosed\n")
    with pytest.raises(ValueError, match="m.yaml"):
        load_topic_map(p)


def test_a_type_without_definition_is_counted(tmp_path):
    """A bag topic the map names whose type no store defines (TIERS' depthai detections)."""
    from pathlib import Path

    from fleetloc.datasets.rosbag2 import load_rosbag2

    bag = Path(__file__).resolve().parents[2] / ".." / "shared" / "data" / "tiers_ros2_shortbag"
    if not bag.is_dir():
        pytest.skip("needs ../shared/data/tiers_ros2_shortbag")
    m = parse_topic_map({"distro": "foxy", "topics": [
        {"topic": "/turtle0{n}/color/yolov4_Spatial_detections", "kind": "measurement", "robot": "turtle0{n}"},
        {"topic": "/cali/turtle{n}/odom", "kind": "odometry", "robot": "turtle{n}"}]})
    data = load_rosbag2(bag, m)
    assert data.stats["undefined_types"]["/turtle01/color/yolov4_Spatial_detections"] == (
        "depthai_ros_msgs/msg/SpatialDetectionArray")
    assert data.stats["counts"]["odometry"] > 0
