"""Disparity -> 3D -> plane maths, on exact points and on synthetic silhouettes of a cylinder."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from fleetloc.factors.errors import ValidationError
from fleetloc.factors.stereo.geometry import StereoCalibration
from fleetloc.factors.stereo.localization import Localized, NotLocalized, localize, match
from fleetloc.factors.stereo.recognition import Detection

CAL = StereoCalibration(640, 480, 554.0, 554.0, 319.5, 239.5, 0.09, 0.5, math.radians(30))


def test_triangulation_round_trip_and_plane():
    pts = np.array([[1.0, 0.2, 0.03], [0.8, -0.3, 0.0], [1.7, 0.1, 0.06]])
    uv, d = CAL.project(pts)
    back = CAL.cam_to_body(CAL.triangulate(uv[:, 0], uv[:, 1], d))
    assert np.allclose(back, pts, atol=1e-12)
    # a point on the optical axis at depth Z: forward = Z cos(alpha), up = h - Z sin(alpha)
    p = CAL.cam_to_body(CAL.triangulate([CAL.cx], [CAL.cy], [CAL.fx * CAL.baseline_m / 1.0]))[0]
    assert p == pytest.approx([math.cos(CAL.tilt_rad), 0.0, 0.5 - math.sin(CAL.tilt_rad)])
    with pytest.raises(ValidationError):
        CAL.triangulate([1.0], [1.0], [0.0])


def test_plane_jacobian_is_the_numeric_one_and_range_sigma_grows_with_range_squared():
    uv, d = CAL.project(np.array([[1.2, 0.1, 0.0]]))
    x = np.array([uv[0, 0], uv[0, 1], d[0]])
    f = lambda y: CAL.cam_to_body(CAL.triangulate([y[0]], [y[1]], [y[2]]))[0, :2]  # noqa: E731
    num = np.column_stack([(f(x + 1e-6 * e) - f(x - 1e-6 * e)) / 2e-6 for e in np.eye(3)])
    assert np.allclose(CAL.plane_jacobian(*x), num, atol=1e-6)
    # along the optical axis (v = cy) the forward sigma is Z^2 cos(alpha) sigma_d / (fx B): range^2
    sig = []
    for z in (1.0, 2.0):
        cov = CAL.plane_covariance(CAL.cx, CAL.cy, CAL.fx * CAL.baseline_m / z, sigma_px=0.0, sigma_d_px=0.2)
        sig.append(math.sqrt(cov[0, 0]))
    assert sig[0] == pytest.approx(math.cos(CAL.tilt_rad) * 0.2 / (CAL.fx * CAL.baseline_m))
    assert sig[1] / sig[0] == pytest.approx(4.0)


def _silhouette(centre: tuple[float, float], radius=0.05, height=0.06, right=False) -> Detection:
    """The exact convex silhouette of a cylinder standing at `centre` (body frame) in one camera."""
    a = np.linspace(0, 2 * math.pi, 720, endpoint=False)
    ring = np.column_stack([centre[0] + radius * np.cos(a), centre[1] + radius * np.sin(a)])
    pts = np.vstack([np.column_stack([ring, np.full(len(a), z)]) for z in (0.0, height)])
    uv, d = CAL.project(pts)
    if right:
        uv[:, 0] -= d
    mask = np.zeros((CAL.height, CAL.width), np.uint8)
    hull = cv2.convexHull(np.round(uv * 16).astype(np.int32))
    cv2.fillConvexPoly(mask, hull, 1, lineType=cv2.LINE_8, shift=4)
    ys, xs = np.nonzero(mask)
    y0, x0 = ys.min(), xs.min()
    crop = mask[y0:ys.max() + 1, x0:xs.max() + 1].astype(bool)
    border = x0 == 0 or y0 == 0 or xs.max() == CAL.width - 1 or ys.max() == CAL.height - 1
    return Detection(int(x0), int(y0), crop, 0.0, 0.0, 0.0, bool(border))


@pytest.mark.parametrize("centre", [(0.8, -0.3), (1.0, 0.0), (1.3, 0.2), (1.8, -0.1)])
def test_synthetic_cylinder_silhouettes_localize_within_a_centimetre(centre):
    res = localize(_silhouette(centre), _silhouette(centre, right=True), CAL)
    assert isinstance(res, Localized)
    assert math.dist(res.xy_m, centre) < 0.01
    assert 0.045 < res.radius_m < 0.06
    assert np.all(np.linalg.eigvalsh(res.cov_2x2) > 0)


def test_mismatched_objects_and_border_are_not_localized():
    a, b = _silhouette((1.0, 0.0)), _silhouette((1.0, 0.0), right=True)
    border = Detection(0, a.y0, a.mask, 0.0, 0.0, 0.0, True)
    assert isinstance(localize(border, b, CAL), NotLocalized)
    assert "border" in localize(border, b, CAL).reason
    # two robots at different ranges: each left silhouette pairs with its own right one
    c, d = _silhouette((1.6, 0.2)), _silhouette((1.6, 0.2), right=True)
    pairs, unmatched = match([a, c], [d, b])
    assert sorted(pairs) == [(0, 1), (1, 0)] and unmatched == []
