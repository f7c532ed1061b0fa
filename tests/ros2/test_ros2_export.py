"""The rosbag2 writer: a bag of every kind plus truth reads back with rosbags' AnyReader and with
mcap-ros2-support's decoder (readers that are not fleetloc's), has exactly the convention's topics,
and the rosbag2 source gives back the observations written: measurements equal (stamps, seq and
floats exact), odometry the same intervals with the same twists (each interval's mean twist is in
the message's twist; a twist form's bit for bit) and PSDs to one rounding, truth exact up to the yaw's wrap."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from fleetloc.datasets.recorded import sequenced
from fleetloc.datasets.rosbag2 import load_rosbag2
from fleetloc.estimator.types import Trajectory
from fleetloc.factors import Bearing, LandmarkPosition, Odometry, Range, RangeBearing, RelativePose, RelativePosition
from fleetloc.factors.base import diag
from fleetloc.transports.ros2.export import write_rosbag2

T0 = 1_700_000_000_000_000_000
DT = 50_000_000


def _source():
    """Two robots 4 s long, one message of every kind, numbered as the datasets number them."""
    recs = []
    for r, w in (("r1", 0.3), ("r2", -0.2)):
        for k in range(80):
            kw = dict(start_ns=T0 + k * DT, twist=(0.4, 0.001 * k, w),
                      twist_psd_3x3=diag(0.02, 0.005, 0.02 + 0.001 * k))
            if k % 2:  # both odometry forms
                kw = dict(start_ns=T0 + k * DT, delta_xyt=(0.02, -0.001, w * 0.05), delta_cov_3x3=diag(0.004, 0.002, 0.003))
            recs.append((T0 + (k + 1) * DT, 1, r, k, Odometry, kw))
    meas = [
        (LandmarkPosition, "map", 0, dict(landmark="L1", xy_m=(3.0, -1.0), cov_2x2=diag(0.01, 0.01))),
        (Range, "r1", 7, dict(target="r2", range_m=2.0 + 1e-12, sigma_m=0.05)),
        (Range, "r2", 9, dict(target="L1", target_kind="landmark", range_m=3.5, sigma_m=0.1)),
        (Bearing, "r1", 11, dict(target="r2", bearing_rad=0.1234567890123, sigma_rad=0.01)),
        (RangeBearing, "r2", 13, dict(target="L1", target_kind="landmark", range_m=3.3, bearing_rad=-0.7,
                                      sigma_range_m=0.03, sigma_bearing_rad=0.01)),
        (RelativePose, "r1", 15, dict(target="r2", pose_xyt=(1.5, 0.2, -0.3),
                                      cov_3x3=((0.01, 0.002, 0.0), (0.002, 0.01, 0.0), (0.0, 0.0, 0.004)))),
        (RelativePosition, "r2", 17, dict(target="r1", xy_m=(-1.5, 0.1), cov_2x2=((0.01, 0.001), (0.001, 0.02)))),
    ]
    for cls, robot, k, kw in meas:
        recs.append((T0 + k * DT + (0 if cls is LandmarkPosition else 123), 0 if cls is LandmarkPosition else 2,
                     robot, 1000 + k, cls, kw))
    obs = sequenced(recs, __import__("collections").Counter())
    stamps = T0 + np.arange(0, 81) * DT
    truth = {r: Trajectory(stamps, np.column_stack([0.4 * (stamps - T0) * 1e-9, np.zeros(81),
                                                    np.linspace(0, s * 4.0, 81)])) for r, s in (("r1", 1.0), ("r2", -1.0))}
    return obs, truth


@pytest.fixture(scope="module")
def bag(tmp_path_factory):
    obs, truth = _source()
    out = tmp_path_factory.mktemp("export") / "bag"
    counts = write_rosbag2(out, obs, truth, reference_robot="r1")
    return out, obs, truth, counts


def test_exactly_the_convention_topics(bag):
    out, obs, truth, counts = bag
    assert set(counts) == {"/r1/odom", "/r2/odom", "/r1/ground_truth", "/r2/ground_truth",
                           "/map/fleetloc/landmark_position", "/r1/fleetloc/range", "/r2/fleetloc/range",
                           "/r1/fleetloc/bearing", "/r2/fleetloc/range_bearing", "/r1/fleetloc/relative_pose",
                           "/r2/fleetloc/relative_position"}
    assert counts["/r1/odom"] == 81 and counts["/r1/ground_truth"] == 81  # 80 intervals + the anchor
    assert list(Path(out).glob("*.mcap"))


def test_reads_with_rosbags_anyreader(bag):
    from rosbags.highlevel import AnyReader

    out, *_ , counts = bag
    seen = {}
    with AnyReader([Path(out)]) as reader:  # the bag embeds its definitions: no typestore given
        for conn, t, raw in reader.messages():
            msg = reader.deserialize(raw, conn.msgtype)
            seen[conn.topic] = seen.get(conn.topic, 0) + 1
            assert t == msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec
    assert seen == counts


def test_reads_with_mcap_ros2_decoder(bag):
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    out, obs, *_ = bag
    (path,) = Path(out).glob("*.mcap")
    got = {}
    with open(path, "rb") as f:
        for schema, channel, message, decoded in make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages():
            got.setdefault(channel.topic, []).append(decoded)
    rp = got["/r1/fleetloc/relative_pose"][0]
    want = next(o for o in obs if isinstance(o, RelativePose))
    assert (rp.target, rp.x_m, rp.y_m, rp.theta_rad) == ("r2", 1.5, 0.2, -0.3)
    assert list(rp.covariance) == [v for row in want.cov_3x3 for v in row]
    assert got["/r1/odom"][1].child_frame_id == "r1/base_link"
    assert got["/r2/fleetloc/range"][0].target_kind == 1  # TARGET_LANDMARK


def test_rosbag2_source_gives_back_what_was_written(bag):
    out, obs, truth, _ = bag
    data = load_rosbag2(out)
    assert data.reference_robot == "r1" and data.landmarks == {"L1": (3.0, -1.0)}
    assert [(o.robot, o.seq, o.stamp_ns, o.KIND) for o in data.observations] == \
        [(o.robot, o.seq, o.stamp_ns, o.KIND) for o in obs]
    for a, b in zip(obs, data.observations):
        if isinstance(a, Odometry):
            # read back in the twist form (the bag's twist is each interval's mean twist): a twist
            # form's twist bit for bit, a pose form's as log(delta) / dt; the PSD to one rounding
            xi, S = a.increment()
            assert b.start_ns == a.start_ns and b.twist is not None
            if a.twist is not None:
                assert b.twist == a.twist
            got_xi, got_S = b.increment()
            assert np.allclose(got_xi, xi, atol=1e-15, rtol=1e-15)
            assert np.allclose(got_S, S, rtol=1e-15, atol=0)
        else:
            assert a == b  # floats exact
    for r, traj in truth.items():
        back = data.truth[r]
        assert np.array_equal(back.stamps_ns, traj.stamps_ns)
        assert np.allclose(back.xyt[:, :2], traj.xyt[:, :2], atol=1e-15, rtol=0)
        d = np.remainder(back.xyt[:, 2] - traj.xyt[:, 2] + math.pi, 2 * math.pi) - math.pi
        assert np.allclose(d, 0.0, atol=1e-12)
    assert data.initial_poses["r1"] == pytest.approx(tuple(truth["r1"].xyt[0]))
    assert data.stats["unmapped_topics"] == {} and data.stats["rejected"] == {}
