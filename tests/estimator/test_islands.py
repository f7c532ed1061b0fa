"""link_evidence: the geometry of one linking measurement, against a known ref_T_odom."""

from __future__ import annotations

import math

import gtsam
import numpy as np
import pytest

from fleetloc.estimator.islands import link_evidence
from fleetloc.factors import Bearing, Range, RangeBearing, RelativePose

REF_T_ODOM = gtsam.Pose2(2.0, -1.0, 0.6)  # the island's odometry frame in the reference frame
A_REF = gtsam.Pose2(0.5, 0.3, -0.4)  # a linked robot, reference frame
B_ODOM = gtsam.Pose2(1.0, 2.0, 1.1)  # the island robot, its own odometry frame
B_REF = REF_T_ODOM.compose(B_ODOM)


def _rel(a: gtsam.Pose2, b: gtsam.Pose2) -> RelativePose:
    z = a.between(b)
    return RelativePose(robot="a", stamp_ns=1, target="b", pose_xyt=(z.x(), z.y(), z.theta()),
                        cov_3x3=((0.01, 0, 0), (0, 0.01, 0), (0, 0, 0.01)))


def _rb(a: gtsam.Pose2, b: gtsam.Pose2) -> RangeBearing:
    q = a.transformTo(np.array([b.x(), b.y()]))
    return RangeBearing(robot="a", stamp_ns=1, target="b", range_m=float(np.hypot(*q)),
                        bearing_rad=math.atan2(q[1], q[0]), sigma_range_m=0.1, sigma_bearing_rad=0.01)


@pytest.mark.parametrize("observer_in_island", [False, True])
def test_relative_pose_gives_ref_T_odom(observer_in_island):
    if observer_in_island:  # the island robot observes the linked one
        got = link_evidence(_rel(B_REF, A_REF), True, B_ODOM, A_REF)
    else:
        got = link_evidence(_rel(A_REF, B_REF), False, A_REF, B_ODOM)
    assert got.equals(REF_T_ODOM, 1e-9)


@pytest.mark.parametrize("observer_in_island", [False, True])
def test_range_bearing_gives_one_point_in_both_frames(observer_in_island):
    if observer_in_island:
        p_ref, p_odom = link_evidence(_rb(B_REF, A_REF), True, B_ODOM, A_REF)
    else:
        p_ref, p_odom = link_evidence(_rb(A_REF, B_REF), False, A_REF, B_ODOM)
    assert np.allclose(REF_T_ODOM.transformFrom(p_odom), p_ref, atol=1e-9)


@pytest.mark.parametrize("observer_in_island", [False, True])
def test_a_range_gives_the_island_side_in_its_frame_and_the_other_in_the_reference_frame(observer_in_island):
    d = float(np.hypot(*(A_REF.translation() - B_REF.translation())))
    if observer_in_island:
        got = link_evidence(Range(robot="b", stamp_ns=1, target="a", range_m=d, sigma_m=0.1), True, B_ODOM, A_REF)
    else:
        got = link_evidence(Range(robot="a", stamp_ns=1, target="b", range_m=d, sigma_m=0.1), False, A_REF, B_ODOM)
    assert np.allclose(got.q_ref, A_REF.translation()) and np.allclose(got.p_odom, B_ODOM.translation())
    # at the true frame the evidence is exact: |ref_T_odom p_odom - q_ref| = range
    assert np.hypot(*(REF_T_ODOM.transformFrom(got.p_odom) - got.q_ref)) == pytest.approx(got.range_m, abs=1e-12)


def test_bearing_only_places_no_point():
    obs = Bearing(robot="a", stamp_ns=1, target="b", bearing_rad=0.3, sigma_rad=0.01)
    assert link_evidence(obs, False, A_REF, B_ODOM) is None


def _loop_ransac(aligner, po, pr):
    """The plain double loop over point pairs with kabsch_2d per hypothesis (the reference)."""
    from fleetloc.estimator.bootstrap import apply, kabsch_2d

    best = None
    for i in range(len(po)):
        for j in range(i + 1, len(po)):
            if np.linalg.norm(po[i] - po[j]) < aligner.min_spread_m:
                continue
            inl = np.linalg.norm(apply(kabsch_2d(po[[i, j]], pr[[i, j]]), po) - pr, axis=1) < aligner.inlier_m
            if best is None or inl.sum() > best.sum():
                best = inl
    return best


def test_vectorised_ransac_equals_the_loop_and_rejects_misassociations():
    """Aligner's all-pairs-at-once RANSAC picks the same inliers as the per-pair kabsch_2d loop, and
    recovers ref_T_odom from 40 points of which 12 are misassociated."""
    from fleetloc.estimator.bootstrap import Aligner, apply

    rng = np.random.default_rng(4)
    truth = (2.0, -1.0, 0.7)
    for trial in range(5):
        po = rng.uniform(-4, 4, (40, 2))
        pr = apply(truth, po) + rng.normal(0, 0.03, (40, 2))
        bad = rng.choice(40, 12, replace=False)
        pr[bad] = rng.uniform(-6, 6, (12, 2))
        aligner = Aligner()
        for a, b in zip(pr, po):
            aligner.add(a, b)
        assert np.array_equal(aligner._best_inliers(po, pr), _loop_ransac(aligner, po, pr))
        got = aligner.solve()
        assert got is not None and np.allclose(got[:2], truth[:2], atol=0.05) and abs(got[2] - truth[2]) < 0.02


def test_kabsch_returns_the_best_proper_rotation_even_for_mirrored_points():
    """Mirrored correspondences (a misassociation; p_ref = diag(1, -1) p_odom + t) fit no rigid motion.
    For a fixed rotation R the best translation maps centroid onto centroid, so the best proper fit
    is min over theta of the RMS of R(theta) (p_o - c_o) - (p_r - c_r), found here by brute force over
    theta; kabsch_2d's result must reach it. (Dropping the det(V U^T) guard returns the reflection's
    angle and translation: RMS 4.29 m against the best rotation's 3.00 m.)"""
    from fleetloc.estimator.bootstrap import apply, kabsch_2d

    po = np.random.default_rng(0).uniform(-3, 3, (10, 2))
    pr = po * [1.0, -1.0] + [1.0, 2.0]
    rms = float(np.sqrt(np.mean(np.sum((apply(kabsch_2d(po, pr), po) - pr) ** 2, axis=1))))
    qo, qr = po - po.mean(axis=0), pr - pr.mean(axis=0)
    th = np.linspace(-math.pi, math.pi, 20001)[:, None]
    c, s = np.cos(th), np.sin(th)
    sq = (c * qo[:, 0] - s * qo[:, 1] - qr[:, 0]) ** 2 + (s * qo[:, 0] + c * qo[:, 1] - qr[:, 1]) ** 2
    best = float(np.sqrt(sq.mean(axis=1).min()))
    assert rms <= best + 1e-6, (rms, best)
