"""Homography relative pose: exact recovery, the normal-based choice, covariance, degenerate input.

Scene: the seed-002 pair (datasets.scenarios.homography_geometry.PairSetup): PS3-Eye-like cameras
0.40 m high tilted 30 deg down, marker plane 0.15 m, B at baseline d to A's right turned by theta.
Points are exact projections of floor points inside the common field of view (plus stated noise).
"""

from __future__ import annotations

import math

import gtsam
import numpy as np
import pytest

from fleetloc.datasets.scenarios.homography_geometry import PairSetup, sample_points
from fleetloc.factors import RelativePose
from fleetloc.factors.homography.camera import planar_T
from fleetloc.factors.homography.estimate import (HomographyConfig, HomographyError, PlaneGeometry,
                                                  estimate_relative_pose, planar_homography)


def _points(setup: PairSetup, n: int, seed: int, kind: str = "random") -> np.ndarray:
    return setup.on_plane(sample_points(setup.common_fov(), kind, n, np.random.default_rng(seed)))


def _true_b_T_a(setup: PairSetup) -> np.ndarray:
    """Camera b's coordinates of camera a's: (world_T_cam_b)^-1 world_T_cam_a."""
    cam = setup.camera
    return np.linalg.inv(cam.world_T_cam(setup.pose_b)) @ cam.world_T_cam(setup.pose_a)


@pytest.mark.parametrize("d_m,angle_deg", [(0.6, 0.0), (0.8, 30.0), (1.2, 40.0)])
def test_decomposition_recovers_known_R_T_noise_free(d_m, angle_deg):
    setup = PairSetup(d_m, angle_deg)
    ua, ub = setup.project(_points(setup, 60, 1))
    cfg = HomographyConfig(refine=False, n_bootstrap=0)
    res = estimate_relative_pose(ua, ub, setup.camera, setup.camera, setup.marker_height_m, cfg)
    truth = _true_b_T_a(setup)
    np.testing.assert_allclose(res.R, truth[:3, :3], atol=1e-6)
    np.testing.assert_allclose(res.T, truth[:3, 3], atol=1e-6)  # metric: the scale is the marker height
    np.testing.assert_allclose(res.a_T_b_xyt, setup.pose_b, atol=1e-6)
    n_a, _ = setup.camera.plane(setup.marker_height_m)
    np.testing.assert_allclose(res.normal, n_a, atol=1e-6)
    assert res.n_inliers == 60


def test_normal_based_choice_picks_the_true_solution_among_valid_ones():
    setup = PairSetup(0.8, 30.0)
    cam = setup.camera
    geo = PlaneGeometry(cam, cam, setup.marker_height_m, HomographyConfig())
    hn = planar_homography(geo, setup.pose_b)
    cands = geo.candidates(hn)
    assert len(cands) == 4
    # cv2 returns two pairs (R, T, +-n); within each pair one normal faces the plane. The two facing
    # solutions are both exact factorisations of H: only the known normal says which is the pose
    n_a, _ = cam.plane(setup.marker_height_m)
    facing = [i for i, (_, _, n) in enumerate(cands) if n @ n_a > 0]
    assert len(facing) == 2
    chosen = geo.choose(cands)
    assert chosen in facing
    truth = _true_b_T_a(setup)
    r, t, _ = cands[chosen]
    np.testing.assert_allclose(r, truth[:3, :3], atol=1e-8)
    np.testing.assert_allclose(t * geo.d_a, truth[:3, 3], atol=1e-8)
    ua, _ = setup.project(_points(setup, 30, 8))
    rays = np.column_stack([ua, np.ones(len(ua))]) @ np.linalg.inv(cam.K).T
    assert np.all(rays @ cands[chosen][2] > 0)  # the chosen plane is in front of camera a
    other = next(i for i in facing if i != chosen)
    assert np.linalg.norm(cands[other][0] - truth[:3, :3]) > 0.1  # the other valid one is a wrong pose


def test_refined_estimate_accuracy_and_covariance_consistency():
    setup = PairSetup(0.7, 30.0)
    pts = _points(setup, 250, 2, "boundary")
    rng = np.random.default_rng(3)
    nees, err = [], []
    for _ in range(30):
        ua, ub = setup.project(pts, rng, pixel_sigma_px=1.0)
        res = estimate_relative_pose(ua, ub, setup.camera, setup.camera, setup.marker_height_m,
                                     HomographyConfig(cov_floor_sigma=(1e-6,) * 3), rng=rng)
        e = np.asarray(gtsam.Pose2.Logmap(gtsam.Pose2(*setup.pose_b).between(gtsam.Pose2(*res.a_T_b_xyt))))
        nees.append(float(e @ np.linalg.solve(res.cov_3x3, e)))
        err.append(math.hypot(e[0], e[1]))
    assert np.mean(err) < 0.01  # under 1 cm at 70 cm / 30 deg with 1 px noise
    assert 1.5 < np.mean(nees) < 5.0  # chi2(3): mean 3


def test_outliers_are_rejected_and_observation_is_built():
    setup = PairSetup(0.8, 20.0)
    rng = np.random.default_rng(4)
    ua, ub = setup.project(_points(setup, 200, 5), rng, pixel_sigma_px=1.0)
    bad = rng.choice(200, 40, replace=False)  # 20% false blobs in camera b
    ub[bad] = rng.uniform([0, 0], [320, 240], (40, 2))
    res = estimate_relative_pose(ua, ub, setup.camera, setup.camera, setup.marker_height_m, rng=rng)
    assert not res.inliers[bad].any() or res.inliers[bad].sum() <= 2
    assert math.hypot(res.a_T_b_xyt[0] - setup.pose_b[0], res.a_T_b_xyt[1] - setup.pose_b[1]) < 0.02
    obs = res.observation("A", "B", 5_000_000_000)
    assert isinstance(obs, RelativePose) and obs.target == "B" and obs.pose_xyt == res.a_T_b_xyt


def test_degenerate_inputs_give_a_clear_cannot_estimate():
    setup = PairSetup(0.8, 30.0)
    cam, h = setup.camera, setup.marker_height_m
    ua, ub = setup.project(_points(setup, 100, 6))
    with pytest.raises(HomographyError, match="too few correspondences: 5 < 8"):
        estimate_relative_pose(ua[:5], ub[:5], cam, cam, h)
    line = setup.on_plane(np.column_stack([np.linspace(0.9, 1.6, 40), np.linspace(-0.5, -0.2, 40)]))
    la, lb = setup.project(line)
    with pytest.raises(HomographyError, match="collinear"):
        estimate_relative_pose(la, lb, cam, cam, h)
    rng = np.random.default_rng(7)
    ra, rb = rng.uniform([0, 0], [320, 240], (100, 2)), rng.uniform([0, 0], [320, 240], (100, 2))
    with pytest.raises(HomographyError, match="cannot estimate") as info:
        estimate_relative_pose(ra, rb, cam, cam, h)
    assert "outliers" in info.value.reason or "normal" in info.value.reason or "floor motion" in info.value.reason
    with pytest.raises(HomographyError, match="no metric scale"):
        estimate_relative_pose(ua, ub, cam, cam, cam.height_m)
    with pytest.raises(HomographyError, match="points in camera a"):
        estimate_relative_pose(ua[:10], ub[:9], cam, cam, h)


def test_all_outliers_never_return_a_transform():
    """Random unrelated pixel pairs, many seeds: always refused, never a transform."""
    setup = PairSetup(0.8, 30.0)
    cam = setup.camera
    for seed in range(10):
        rng = np.random.default_rng(100 + seed)
        ra, rb = rng.uniform([0, 0], [320, 240], (80, 2)), rng.uniform([0, 0], [320, 240], (80, 2))
        with pytest.raises(HomographyError):
            estimate_relative_pose(ra, rb, cam, cam, setup.marker_height_m, rng=rng)


def test_planar_T_round_trip():
    t = planar_T((0.3, -0.2, 0.5))
    assert t[2, 3] == 0.0 and math.isclose(math.atan2(t[1, 0], t[0, 0]), 0.5)
