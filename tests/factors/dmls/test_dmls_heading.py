"""DMLS closed-form heading (factors.dmls.heading) against hand-worked cases and Monte Carlo."""

from __future__ import annotations

import math

import gtsam
import numpy as np
import pytest

from fleetloc.factors.dmls.heading import pawn_pose, relative_heading, solve_handshake
from fleetloc.factors.errors import ValidationError

# Worked by hand: the Pawn at r_P in the Detector's frame with heading phi. Seen from the Pawn, the
# Detector lies in world direction atan2(-r_P) and so at angle atan2(-r_P) - phi in the Pawn's axes,
# at the same distance |r_P|.  E.g. r_P = (1, 0), phi = 30 deg: the Detector is at 180 - 30 = 150 deg
# in the Pawn's frame, r_D = (cos 150, sin 150) = (-0.866, 0.5).
S3 = math.sqrt(3) / 2
CASES = [
    # r_P, r_D, phi [deg]                       quadrant of phi
    ((1.0, 0.0), (-S3, 0.5), 30.0),             # I
    ((1.0, 0.0), (0.5, S3), 120.0),             # II
    ((1.0, 0.0), (S3, -0.5), -150.0),           # III
    ((1.0, 0.0), (-0.5, -S3), -60.0),           # IV
    ((1.0, 0.0), (0.0, 1.0), 90.0),             # the Pawn facing +y: the Detector on its left
    ((1.0, 1.0), (1.0, 1.0), 180.0),            # facing back: the Detector ahead-left at 45 deg
    ((1.0, -0.65), (-1.0, 0.65), 0.0),          # same orientation: r_D = -r_P
]


@pytest.mark.parametrize("r_p, r_d, phi_deg", CASES)
def test_heading_hand_worked(r_p, r_d, phi_deg):
    phi = relative_heading(r_p, r_d)
    assert math.isclose(math.cos(phi), math.cos(math.radians(phi_deg)), abs_tol=1e-9)
    assert math.isclose(math.sin(phi), math.sin(math.radians(phi_deg)), abs_tol=1e-9)


def test_heading_every_quadrant_round_trip():
    rng = np.random.default_rng(0)
    for _ in range(200):
        r_p = rng.uniform(-2, 2, 2)
        if np.hypot(*r_p) < 0.2:
            continue
        phi = rng.uniform(-math.pi, math.pi)
        c, s = math.cos(phi), math.sin(phi)
        r_d = np.array([[c, s], [-s, c]]) @ (-r_p)  # R(phi)^T r_D0
        est = relative_heading(tuple(r_p), tuple(r_d))
        assert abs(math.remainder(est - phi, 2 * math.pi)) < 1e-9
        # the pose maps the Pawn's view of the Detector back onto the Detector's origin
        x, y, th = pawn_pose(tuple(r_p), tuple(r_d))
        back = gtsam.Pose2(x, y, th).transformFrom(r_d)
        assert np.allclose(back, 0.0, atol=1e-9)


def test_heading_insensitive_to_range_scale():
    # atan2 of the two numerators: scaling r_D (a range error) leaves phi unchanged
    assert math.isclose(relative_heading((1.0, 0.0), (-S3 * 1.1, 0.55)), math.radians(30.0), abs_tol=1e-12)


def test_covariance_matches_monte_carlo():
    rng = np.random.default_rng(1)
    r_p, phi, sp, sd = np.array([1.0, 0.25]), math.radians(-90.0), 0.015, 0.02
    c, s = math.cos(phi), math.sin(phi)
    r_d = np.array([[c, s], [-s, c]]) @ (-r_p)
    hp = solve_handshake(tuple(r_p), tuple(r_d), sp, sd)
    truth = gtsam.Pose2(r_p[0], r_p[1], phi)
    errs = []
    for _ in range(3000):
        p = solve_handshake(tuple(r_p + rng.normal(0, sp, 2)), tuple(r_d + rng.normal(0, sd, 2)), sp, sd,
                            max_range_mismatch_m=1.0)
        errs.append(truth.localCoordinates(gtsam.Pose2(*p.pose_xyt)))
    sample = np.cov(np.asarray(errs).T)
    pred = np.asarray(hp.cov_3x3)
    assert np.allclose(np.sqrt(np.diag(sample)), np.sqrt(np.diag(pred)), rtol=0.1)
    # the heading sigma is the two bearing sigmas combined
    assert math.isclose(math.sqrt(pred[2, 2]), math.hypot(sp, sd) / np.hypot(*r_p), rel_tol=0.02)


def test_inconsistent_ranges_and_bad_points_are_refused():
    with pytest.raises(ValidationError, match="differ"):
        solve_handshake((1.0, 0.0), (0.0, 1.5), 0.01, 0.01)
    with pytest.raises(ValidationError, match="r_p"):
        relative_heading((0.0, 0.0), (1.0, 0.0))
    with pytest.raises(ValidationError, match="r_d"):
        relative_heading((1.0, 0.0), (float("nan"), 0.0))
    with pytest.raises(ValidationError, match="sigma_p_m"):
        solve_handshake((1.0, 0.0), (-1.0, 0.0), 0.0, 0.01)
