"""Timestamp matching, the boundary controller, the robot model and the step chain."""

from __future__ import annotations

import math

import numpy as np
import pytest

from fleetloc.datasets.scenarios.homography_geometry import PairSetup, inside
from fleetloc.datasets.scenarios.homography_motion import DiffDrive, MotionNoise, RobotPath
from fleetloc.datasets.scenarios.homography_tracking import CameraView, TrackingConfig, drive_boundary, marker_tracks
from fleetloc.factors.errors import ValidationError
from fleetloc.factors.homography.chain import chain_steps
from fleetloc.factors.homography.estimate import estimate_relative_pose
from fleetloc.factors.homography.tracks import MarkerTrack, match_by_time


def test_match_by_time_interpolates_b_at_a_stamps_and_applies_offsets():
    ta = np.arange(0, 1_000_000_000, 25_000_000)
    tb = ta + 10_000_000  # b exposes 10 ms later
    a = MarkerTrack(ta, np.column_stack([ta * 1e-7, np.zeros(len(ta))]))
    b = MarkerTrack(tb, np.column_stack([tb * 2e-7, np.ones(len(tb))]))  # u_b = 2e-7 t
    c = match_by_time(a, b)
    assert len(c) == len(ta) - 1  # the first a has no b before it
    np.testing.assert_allclose(c.uv_b[:, 0], c.stamps_ns * 2e-7)
    shifted = MarkerTrack(tb + 50_000_000, b.uv)  # b's clock 50 ms ahead
    np.testing.assert_allclose(match_by_time(a, shifted, sync_offset_s=0.05).uv_b[:, 0], c.uv_b[:, 0])
    assert len(match_by_time(a, MarkerTrack(tb[::4], b.uv[::4]), max_gap_s=0.03)) == 0  # gaps too long
    assert len(c.subsample(10)) == 10
    with pytest.raises(ValidationError, match="increasing"):
        MarkerTrack(np.array([2, 1]), np.zeros((2, 2)))


def test_boundary_controller_keeps_the_marker_in_the_common_fov_and_estimates():
    setup = PairSetup(0.7, 30.0)
    rng = np.random.default_rng(0)
    views = [CameraView.of(setup, setup.pose_a), CameraView.of(setup, setup.pose_b)]
    poly = setup.common_fov()
    c0 = poly.mean(axis=0)
    c = RobotPath("C", (float(c0[0]), float(c0[1]), 0.5), 0)
    stats = drive_boundary(c, views, setup.marker_height_m, DiffDrive(), TrackingConfig(duration_s=25.0), rng)
    assert stats["turns"] >= 3
    xy = c.poses_at(np.arange(0, c.t_ns, 25_000_000))[:, :2]
    assert np.mean(inside(poly, xy)) > 0.9
    centre_dist = np.linalg.norm(xy - c0, axis=1)
    assert np.median(centre_dist) > 0.3  # it travels the edges, not the middle
    ta, tb = marker_tracks(c, views, setup.marker_height_m, 0, c.t_ns, TrackingConfig(), rng)
    corr = match_by_time(ta, tb).subsample(250)
    res = estimate_relative_pose(corr.uv_a, corr.uv_b, setup.camera, setup.camera, setup.marker_height_m, rng=rng)
    assert math.hypot(res.a_T_b_xyt[0] - setup.pose_b[0], res.a_T_b_xyt[1] - setup.pose_b[1]) < 0.01


def test_robot_model_forward_bias_and_slow_turn_noise():
    drive = DiffDrive()
    rng = np.random.default_rng(1)
    along = []
    for _ in range(400):
        p = RobotPath("R", (0.0, 0.0, 0.0), 0)
        drive.forward(p, 0.2, rng)
        along.append(p.pose[0] - 0.2)
    assert abs(np.mean(along) - 0.008) < 0.001  # the paper's 0.8 cm bias at 20 cm/s
    n = MotionNoise()
    assert n.turn_sigma(math.radians(1.0)) == pytest.approx(2 * n.turn_sigma(math.radians(5.0)))
    odo, _ = n.forward_odometry(0.2)
    assert odo[0] == pytest.approx(0.208)  # calibrated odometry includes the identified bias
    seg = drive.turn(RobotPath("R", (0.0, 0.0, 0.0), 0), math.radians(90), rng)
    assert seg.t1_ns - seg.t0_ns == pytest.approx(4.5e9, rel=1e-6)  # 90 deg at 20 deg/s


def test_chain_steps_composes_through_the_fixed_robot():
    a0 = (0.0, 0.3, -0.2)
    z = [(0.0, -0.6, 0.4), (0.2, -0.6, 0.4), (-0.2, -0.6, 0.4)]
    res = chain_steps([1, 2, 3], z, [None, "B", "A"], a0)
    import gtsam

    a, b1 = gtsam.Pose2(*a0), gtsam.Pose2(*a0).compose(gtsam.Pose2(*z[1]))
    np.testing.assert_allclose(res.b[1], (b1.x(), b1.y(), b1.theta()), atol=1e-12)
    a2 = b1.compose(gtsam.Pose2(*z[2]).inverse())
    np.testing.assert_allclose(res.a[2], (a2.x(), a2.y(), a2.theta()), atol=1e-12)
    with pytest.raises(ValueError, match="no odometry bridge"):
        chain_steps([1, 2], [z[0], None], [None, "A"], a0)
    bridged = chain_steps([1, 2], [z[0], None], [None, "A"], a0, lambda r, t0, t1: (0.4, 0.0, 0.0))
    assert bridged.bridged == 1 and bridged.a[1][0] == pytest.approx(0.4 * math.cos(-0.2))


def test_a_half_turn_odometry_interpolates_the_way_the_robot_turned():
    """A turn of pi (+1% calibrated bias) is sent as a twist: inside the interval the odometry's
    heading follows the true turn (a delta pose of 3.17 rad would be interpolated as -3.11 rad)."""
    from fleetloc.estimator.track import Track

    drive = DiffDrive(noise=MotionNoise(turn_sigma_rad=0.0, turn_pos_sigma_m=0.0))
    path = RobotPath("R", (0.0, 0.0, 0.0), 0)
    drive.turn(path, math.pi, np.random.default_rng(0))
    drive.turn(path, math.radians(30.0), np.random.default_rng(0))
    odo = path.odometry()
    assert odo[0].twist is not None and odo[0].delta_xyt is None  # |phi| = 1.01 pi >= pi
    assert odo[1].delta_xyt is not None  # small turns keep the delta form
    track = Track("R")
    for o in odo:
        assert track.add(o)
    seg = path.segments[0]
    for f in (0.25, 0.5, 0.75, 1.0):
        t = seg.t0_ns + int(f * (seg.t1_ns - seg.t0_ns))
        truth = path.poses_at(np.array([t]))[0, 2]
        est = track.integrate(0, t)[0][2]
        assert math.cos(est - truth) == pytest.approx(1.0, abs=1e-9)
