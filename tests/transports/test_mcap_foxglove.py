"""Estimates in the log: fleetloc JSON plus Foxglove PoseInFrame / FrameTransform that validate and mean the pose."""

from __future__ import annotations

import json
import math
from pathlib import Path

import gtsam
import jsonschema
import numpy as np
import pytest
from mcap.reader import make_reader

from fleetloc.estimator.types import RobotEstimate
from fleetloc.transports import foxglove
from fleetloc.transports.mcap_log import ESTIMATE_SCHEMA, McapLog, read_estimates, read_log, read_observations

LINKED = RobotEstimate.build("r2", 1_700_000_000_123_456_789, (1.5, -0.5, 2.9), np.diag([0.04, 0.01, 0.002]),
                             (3.0, 1.0, -0.7), np.diag([0.1, 0.1, 0.01]), linked=True, n_obs=12)
UNLINKED = RobotEstimate.build("r3", 1_700_000_000_200_000_000, (0.2, 0.1, -3.0), np.eye(3) * 0.01, linked=False)


def _yaw(q: dict) -> float:
    assert q["x"] == 0.0 and q["y"] == 0.0
    assert q["z"] ** 2 + q["w"] ** 2 == pytest.approx(1.0)
    return 2.0 * math.atan2(q["z"], q["w"])


def _wrap(a: float) -> float:
    return math.atan2(math.sin(a), math.cos(a))


def test_estimate_channels_have_foxglove_schemas_and_messages_validate(tmp_path: Path) -> None:
    with McapLog(tmp_path, "fx") as log:
        log.write_estimate(LINKED, log_time_ns=5)
        log.write_estimate(UNLINKED, frame_ref="map", log_time_ns=6)
    with open(log.path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        names = {ch.topic: summary.schemas[ch.schema_id].name for ch in summary.channels.values()}
        assert names == {"fleetloc/fx/r2/estimate": "fleetloc.estimate", "fleetloc/fx/r2/pose": "foxglove.PoseInFrame",
                         "fleetloc/fx/r2/ref_T_odom": "foxglove.FrameTransform",
                         "fleetloc/fx/r3/estimate": "fleetloc.estimate", "fleetloc/fx/r3/pose": "foxglove.PoseInFrame"}
        for schema in summary.schemas.values():
            assert schema.encoding == "jsonschema"
            jsonschema.Draft202012Validator.check_schema(json.loads(schema.data))
        n = 0
        for schema, channel, message in reader.iter_messages():
            assert channel.message_encoding == "json"
            jsonschema.validate(json.loads(message.data), json.loads(schema.data))
            n += 1
        assert n == 5
    assert json.loads(json.dumps(ESTIMATE_SCHEMA)) == ESTIMATE_SCHEMA
    # estimates read back whole; observations' reader skips them
    assert list(read_estimates(tmp_path)) == [(5, LINKED), (6, UNLINKED)]
    assert list(read_observations(tmp_path)) == []


def test_foxglove_messages_mean_the_pose_and_the_frame(tmp_path: Path) -> None:
    with McapLog(tmp_path, "fx") as log:
        log.write_estimate(LINKED)
        log.write_estimate(UNLINKED)
    recs = {r.topic: r.data for r in read_log(tmp_path)}
    pose = recs["fleetloc/fx/r2/pose"]
    assert pose["frame_id"] == "ref"
    assert pose["timestamp"] == {"sec": 1_700_000_000, "nsec": 123_456_789}
    p = pose["pose"]
    assert (p["position"]["x"], p["position"]["y"], p["position"]["z"]) == (1.5, -0.5, 0.0)
    assert _wrap(_yaw(p["orientation"]) - 2.9) == pytest.approx(0.0, abs=1e-12)
    tf = recs["fleetloc/fx/r2/ref_T_odom"]
    assert (tf["parent_frame_id"], tf["child_frame_id"]) == ("ref", "r2/odom")
    # Foxglove: p_parent = R p_child + t; that is ref_T_odom.transformFrom(p_odom)
    ref_T_odom = gtsam.Pose2(*LINKED.ref_T_odom_xyt)
    p_odom = np.array([0.7, -1.3])
    yaw = _yaw(tf["rotation"])
    r = np.array([[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]])
    mapped = r @ p_odom + np.array([tf["translation"]["x"], tf["translation"]["y"]])
    np.testing.assert_allclose(mapped, ref_T_odom.transformFrom(p_odom), atol=1e-12)
    # an unlinked robot's pose is in its own odometry frame, and it has no ref -> odom transform yet
    assert recs["fleetloc/fx/r3/pose"]["frame_id"] == "r3/odom"
    assert "fleetloc/fx/r3/ref_T_odom" not in recs


def test_time_and_quaternion_conversions() -> None:
    assert foxglove.time_msg(0) == {"sec": 0, "nsec": 0}
    assert foxglove.time_msg(2_999_999_999) == {"sec": 2, "nsec": 999_999_999}
    with pytest.raises(ValueError):
        foxglove.time_msg(-1)
    for theta in np.linspace(-math.pi, math.pi, 13):
        q = foxglove.yaw_quaternion(theta)
        rot = gtsam.Rot3.Quaternion(q["w"], q["x"], q["y"], q["z"])  # w first in GTSAM
        np.testing.assert_allclose(rot.matrix(), gtsam.Rot3.Rz(theta).matrix(), atol=1e-12)
