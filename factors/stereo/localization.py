"""Localization of recognised robots from a rectified pair (seed 001, section 2.3).

1. Pair checks: same size and type; rectified (OpenCV phase correlation of the two grey images finds
   no vertical shift above `max_row_shift_px`); matched objects share their rows.
2. Left/right matching on the epipolar line: a left and a right detection correspond when their first
   and last rows agree within `row_tol_px`, the disparity of their centroids is positive and their
   areas are alike; one-to-one by the Hungarian method (scipy.optimize.linear_sum_assignment).
3. Disparity per object from its silhouette (the method used here, instead of area correlation): on
   each common row the leftmost and rightmost mask pixels of the left and right blobs give two edge
   disparities. A rendered robot is uniformly coloured, so block matching (StereoBM/SGBM) has no
   texture to correlate inside it; the silhouette is where its disparity is. The edge disparities
   are integers, so a robust (soft-L1) low-order surface d(u, v) = a + b v + c v^2 + e u is fitted
   to them (scipy.optimize.least_squares) and evaluated at each edge: on the top rim (a horizontal
   circle) d is exactly linear in v, on the side's occluding contours nearly so.
4. 3D points of the edges -> supervisor body frame -> plane of motion (drop `up`) ->
   cv2.minEnclosingCircle: its centre is the robot's position (the seed's assumption: a robot is a
   circle in the plane of motion); optionally its radius must be the robots' known radius.
   Covariance: StereoCalibration.plane_covariance at the centre.
A robot that cannot be placed is returned as NotLocalized with its reason, never as a position.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy.optimize import least_squares, linear_sum_assignment

from fleetloc.factors.errors import FleetlocError, ValidationError
from fleetloc.factors.stereo.geometry import StereoCalibration
from fleetloc.factors.stereo.recognition import Detection


class StereoPairError(FleetlocError):
    """The left/right images are not a rectified pair of the same moment."""


@dataclass(frozen=True)
class LocalizationConfig:
    row_tol_px: float = 3.0          # epipolar band: first/last rows must agree within this
    max_row_shift_px: float = 2.0    # global vertical shift of a rectified pair (phase correlation)
    min_rows: int = 8                # silhouette rows needed to place a robot
    max_radius_m: float = 0.15       # larger enclosing circles are not one small robot
    # the robots' known radius (an addition to the seed: a 3D size check that refuses same-colour
    # objects of another size); None switches it off. The minimum enclosing circle of scattered
    # points over-estimates a radius (it must enclose the outermost ones), so the band is skewed:
    # [radius - radius_below_m, radius + radius_above_m]
    robot_radius_m: float | None = None
    radius_below_m: float = 0.008
    radius_above_m: float = 0.02
    sigma_px: float = 0.5            # edge localisation noise [px] (for the covariance)
    sigma_d_px: float = 0.1          # per-object disparity noise after the fit [px]
    floor_sigma_m: float = 0.002     # model error of the circle assumption [m]


@dataclass(frozen=True)
class Localized:
    left: Detection
    right: Detection
    xy_m: tuple[float, float]        # supervisor body frame (forward, left) [m]
    cov_2x2: np.ndarray
    radius_m: float
    points_m: np.ndarray             # (N, 2) plane points used for the circle
    edges_uvd: np.ndarray            # (N, 3) silhouette edges: left u, v [px] and fitted disparity [px]


@dataclass(frozen=True)
class NotLocalized:
    left: Detection | None
    reason: str


def check_pair(left: np.ndarray, right: np.ndarray, config: LocalizationConfig = LocalizationConfig()) -> None:
    """Raise StereoPairError unless (left, right) look like one rectified pair."""
    for name, img in (("left", left), ("right", right)):
        if not isinstance(img, np.ndarray) or img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
            raise ValidationError(name, getattr(img, "shape", type(img)), "must be an HxWx3 uint8 RGB image")
    if left.shape != right.shape:
        raise StereoPairError(f"mismatched pair: left {left.shape} vs right {right.shape}")
    # smoothed first: the shift is the objects' (the floor is flat), not the pixel noise's
    gl = cv2.GaussianBlur(cv2.cvtColor(left, cv2.COLOR_RGB2GRAY).astype(np.float64), (0, 0), 2.0)
    gr = cv2.GaussianBlur(cv2.cvtColor(right, cv2.COLOR_RGB2GRAY).astype(np.float64), (0, 0), 2.0)
    win = cv2.createHanningWindow(gl.shape[::-1], cv2.CV_64F)
    (_, dy), response = cv2.phaseCorrelate(gl, gr, win)
    if abs(dy) > config.max_row_shift_px and response > 0.05:
        raise StereoPairError(f"pair not rectified: rows shifted by {dy:.1f} px between left and right")


def match(lefts: list[Detection], rights: list[Detection],
          config: LocalizationConfig = LocalizationConfig()) -> tuple[list[tuple[int, int]], list[int]]:
    """One-to-one left/right correspondences on the epipolar band; also the unmatched left indices.

    Raises StereoPairError when objects of the same size appear in both images only off their
    epipolar line (a pair that is not rectified)."""
    big = 1e6
    cost = np.full((len(lefts), len(rights)), big)
    off_row = []
    for i, a in enumerate(lefts):
        for j, b in enumerate(rights):
            dtop, dbot = abs(a.rows[0] - b.rows[0]), abs(a.rows[1] - b.rows[1])
            ratio = a.area_px / max(b.area_px, 1)
            disparity = a.centroid[0] - b.centroid[0]
            alike = 0.6 < ratio < 1.0 / 0.6 and disparity > 0
            if alike and dtop <= config.row_tol_px and dbot <= config.row_tol_px:
                cost[i, j] = dtop + dbot + 10.0 * abs(np.log(ratio))
            elif alike and abs(a.centroid[1] - b.centroid[1]) <= 40:
                off_row.append(abs(a.centroid[1] - b.centroid[1]))
    pairs = []
    if lefts and rights:
        rows, cols = linear_sum_assignment(cost)
        pairs = [(int(i), int(j)) for i, j in zip(rows, cols) if cost[i, j] < big]
    unmatched = sorted(set(range(len(lefts))) - {i for i, _ in pairs})
    if not pairs and unmatched and off_row:
        raise StereoPairError(f"pair not rectified or mismatched: alike objects only {min(off_row):.1f} px "
                              f"off their epipolar line (tolerance {config.row_tol_px} px)")
    return pairs, unmatched


def silhouette_edges(a: Detection, b: Detection) -> np.ndarray:
    """(N, 3) rows of (u_left_edge, v, integer edge disparity) for both sides of each common row."""
    top, bottom = max(a.rows[0], b.rows[0]) + 1, min(a.rows[1], b.rows[1]) - 1  # skip tangent end rows
    out = []
    for v in range(top, bottom + 1):
        ra, rb = np.flatnonzero(a.mask[v - a.y0]), np.flatnonzero(b.mask[v - b.y0])
        if len(ra) == 0 or len(rb) == 0:
            continue
        la, ha, lb, hb = ra[0] + a.x0, ra[-1] + a.x0, rb[0] + b.x0, rb[-1] + b.x0
        out.append((la - 0.5, v, la - lb))   # pixel edges sit half a pixel outside the extreme centres
        out.append((ha + 0.5, v, ha - hb))
    return np.array(out, dtype=float).reshape(-1, 3)


def fit_disparity(edges: np.ndarray) -> np.ndarray:
    """Robust fit of d = a + b v + c v^2 + e u to the edge disparities; the fitted d at each edge."""
    u, v, d = edges[:, 0], edges[:, 1], edges[:, 2]
    u0, v0, sv = u.mean(), v.mean(), max(np.ptp(v), 1.0)
    design = np.stack([np.ones_like(v), (v - v0) / sv, ((v - v0) / sv) ** 2, (u - u0) / sv], axis=1)
    x0 = np.array([np.median(d), 0.0, 0.0, 0.0])
    sol = least_squares(lambda p: design @ p - d, x0, loss="soft_l1", f_scale=0.5)
    return design @ sol.x


def localize(a: Detection, b: Detection, calib: StereoCalibration,
             config: LocalizationConfig = LocalizationConfig()) -> Localized | NotLocalized:
    """Place one matched robot (steps 3-4)."""
    if a.at_border or b.at_border:
        return NotLocalized(a, "at image border (silhouette cut off)")
    edges = silhouette_edges(a, b)
    if len(edges) < 2 * config.min_rows:
        return NotLocalized(a, f"too few silhouette rows ({len(edges) // 2} < {config.min_rows})")
    d = fit_disparity(edges)
    if np.any(d <= 0.5):
        return NotLocalized(a, "non-positive disparity (mismatched objects)")
    return place(a, b, np.column_stack([edges[:, :2], d]), calib, config)


def place(a: Detection, b: Detection, uvd: np.ndarray, calib: StereoCalibration,
          config: LocalizationConfig = LocalizationConfig()) -> Localized | NotLocalized:
    """Step 4 for left pixels with disparities `uvd` (N, 3): 3D -> plane -> minimum enclosing circle."""
    body = calib.cam_to_body(calib.triangulate(uvd[:, 0], uvd[:, 1], uvd[:, 2]))
    pts = body[:, :2]
    (cf, cl), radius = cv2.minEnclosingCircle(pts.astype(np.float32).reshape(-1, 1, 2))
    if radius > config.max_radius_m:
        return NotLocalized(a, f"enclosing circle radius {radius:.3f} m > {config.max_radius_m} m")
    r0 = config.robot_radius_m
    if r0 is not None and not r0 - config.radius_below_m <= radius <= r0 + config.radius_above_m:
        return NotLocalized(a, f"enclosing circle radius {radius:.3f} m is not the robot's {r0} m "
                               f"(-{config.radius_below_m}/+{config.radius_above_m})")
    uv, dc = calib.project(np.array([[cf, cl, 0.0]]))
    cov = calib.plane_covariance(uv[0, 0], uv[0, 1], dc[0], config.sigma_px, config.sigma_d_px, config.floor_sigma_m)
    return Localized(a, b, (float(cf), float(cl)), cov, float(radius), pts, np.asarray(uvd, dtype=float))


def localize_pair(lefts: list[Detection], rights: list[Detection], calib: StereoCalibration,
                  config: LocalizationConfig = LocalizationConfig()) -> list[Localized | NotLocalized]:
    """Match and place every left detection; unmatched ones are NotLocalized."""
    pairs, unmatched = match(lefts, rights, config)
    out: list[Localized | NotLocalized] = [localize(lefts[i], rights[j], calib, config) for i, j in pairs]
    out += [NotLocalized(lefts[i], "no partner on the epipolar line") for i in unmatched]
    return out
