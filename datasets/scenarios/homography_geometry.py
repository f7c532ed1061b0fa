"""Single-step geometry of seed 002: two stationary camera robots and the marker plane between them.

Configuration (the paper's Fig. 8(c)): robot A at the origin facing +x; robot B at baseline d to A's
right, at (0, -d), turned toward A by the angle theta: B = (0, -d, theta). Each robot carries the same
camera (default: the paper's PS3 Eye, 320 x 240, 75 deg horizontal FOV) at a known height and tilt; the
moving robot's LED marker moves on the plane z = marker_height_m.

The common field of view on the marker plane is the intersection of the two cameras' footprints:
a camera's image rectangle shrunk by `margin_px` (the boundary the controller keeps inside, Fig. 4(a))
and cut at the row whose centre-column ray meets the plane at `max_range_m`, mapped onto the plane
(a homography maps the rectangle to a convex quadrilateral), intersected with cv2.intersectConvexConvex.

Points for the trajectory study (Figs. 2-3): `boundary` (uniform in arclength along the common-FOV
boundary), `uniform` (a regular grid inside it, random offset), `random` (uniform inside it).
Pixels: the exact projections plus N(0, pixel_sigma_px^2) per coordinate (the paper's 1 px).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np

from fleetloc.factors.homography.camera import MountedCamera

Xyt = tuple[float, float, float]

#: Default camera of the stationary robots: PS3 Eye (320 x 240, 75 deg HFOV), 0.40 m high, tilted 30 deg down.
DEFAULT_CAMERA = MountedCamera.from_hfov(320, 240, 75.0, height_m=0.40, pitch_rad=math.radians(30.0))
#: Height of the moving robot's LED marker [m] (above the scene led_robot base of 0.10 m + LED radius).
MARKER_HEIGHT_M = 0.15


@dataclass(frozen=True)
class PairSetup:
    """Two stationary robots at baseline d_m [m] and angle angle_deg [deg] (see module doc)."""

    d_m: float = 0.7
    angle_deg: float = 30.0
    camera: MountedCamera = field(default=DEFAULT_CAMERA)
    marker_height_m: float = MARKER_HEIGHT_M
    margin_px: float = 15.0
    max_range_m: float = 2.0

    @property
    def pose_a(self) -> Xyt:
        return (0.0, 0.0, 0.0)

    @property
    def pose_b(self) -> Xyt:
        return (0.0, -self.d_m, math.radians(self.angle_deg))

    def footprint(self, xyt: Xyt) -> np.ndarray:
        """(4, 2) world polygon of the camera's usable image region on the marker plane."""
        return camera_footprint(self.camera, xyt, self.marker_height_m, self.margin_px, self.max_range_m)

    def common_fov(self) -> np.ndarray:
        """(M, 2) convex polygon (counter-clockwise) seen by both cameras; empty (0, 2) if none."""
        return intersect_convex(self.footprint(self.pose_a), self.footprint(self.pose_b))

    def project(self, points_w: np.ndarray, rng: np.random.Generator | None = None,
                pixel_sigma_px: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        """Pixels of world points in cameras A and B, with optional Gaussian pixel noise."""
        ua, _ = self.camera.project(self.pose_a, points_w)
        ub, _ = self.camera.project(self.pose_b, points_w)
        if pixel_sigma_px > 0:
            ua = ua + rng.normal(0.0, pixel_sigma_px, ua.shape)
            ub = ub + rng.normal(0.0, pixel_sigma_px, ub.shape)
        return ua, ub

    def on_plane(self, xy: np.ndarray) -> np.ndarray:
        xy = np.atleast_2d(xy)
        return np.column_stack([xy, np.full(len(xy), self.marker_height_m)])


def camera_footprint(cam: MountedCamera, xyt: Xyt, plane_z_m: float, margin_px: float,
                     max_range_m: float) -> np.ndarray:
    """The camera's image rectangle (shrunk by margin_px, cut at max_range_m) on the plane z = plane_z_m."""
    d = cam.height_m - plane_z_m
    # row where the optical-axis column meets the plane at max_range_m (horizontal distance)
    depression = math.atan2(d, max(max_range_m - cam.forward_m, 1e-3))
    v_far = cam.cy + cam.fy * math.tan(depression - cam.pitch_rad)
    v_top = max(margin_px, v_far)
    v_bot = cam.height - 1 - margin_px
    if v_top >= v_bot:
        raise ValueError(f"the camera does not see the plane z={plane_z_m} within {max_range_m} m")
    u0, u1 = margin_px, cam.width - 1 - margin_px
    corners = np.array([[u0, v_bot], [u1, v_bot], [u1, v_top], [u0, v_top]], dtype=float)
    pts = cam.ray_on_plane(xyt, corners, plane_z_m)[:, :2]
    if not np.all(np.isfinite(pts)):
        raise ValueError("the footprint reaches the horizon: lower max_range_m or tilt the camera down")
    return pts


def intersect_convex(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Intersection of two convex polygons (cv2.intersectConvexConvex), counter-clockwise."""
    area, inter = cv2.intersectConvexConvex(_ccw(p).astype(np.float32), _ccw(q).astype(np.float32))
    if inter is None or area <= 0:
        return np.zeros((0, 2))
    return _ccw(inter.reshape(-1, 2).astype(float))


def _ccw(poly: np.ndarray) -> np.ndarray:
    poly = np.asarray(poly, dtype=float)
    x, y = poly[:, 0], poly[:, 1]
    signed = 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))
    return poly if signed >= 0 else poly[::-1].copy()


def polygon_area(poly: np.ndarray) -> float:
    x, y = poly[:, 0], poly[:, 1]
    return abs(0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))))


def inside(poly: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Mask of points strictly inside a counter-clockwise convex polygon."""
    xy = np.atleast_2d(xy)
    a, b = poly, np.roll(poly, -1, axis=0)
    cross = ((b[:, 0] - a[:, 0])[None] * (xy[:, 1:2] - a[:, 1][None])
             - (b[:, 1] - a[:, 1])[None] * (xy[:, 0:1] - a[:, 0][None]))
    return np.all(cross > 0, axis=1)


def sample_points(poly: np.ndarray, kind: str, n: int, rng: np.random.Generator, inset_m: float = 0.02) -> np.ndarray:
    """n floor points (x, y) of the trajectory-study kind "boundary" | "uniform" | "random" in poly."""
    if len(poly) < 3:
        raise ValueError("empty common field of view")
    centre = poly.mean(axis=0)
    shrunk = centre + (poly - centre) * (1.0 - inset_m / max(1e-9, np.min(np.linalg.norm(poly - centre, axis=1))))
    if kind == "boundary":
        seg = np.roll(shrunk, -1, axis=0) - shrunk
        length = np.linalg.norm(seg, axis=1)
        s = np.sort(rng.uniform(0.0, length.sum(), n))
        idx = np.searchsorted(np.cumsum(length), s, side="right")
        frac = (s - np.concatenate([[0.0], np.cumsum(length)])[idx]) / length[idx]
        return shrunk[idx] + frac[:, None] * seg[idx]
    lo, hi = shrunk.min(axis=0), shrunk.max(axis=0)
    if kind == "random":
        out = np.zeros((0, 2))
        while len(out) < n:
            cand = rng.uniform(lo, hi, (4 * n, 2))
            out = np.vstack([out, cand[inside(shrunk, cand)]])
        return out[:n]
    if kind == "uniform":
        area = polygon_area(shrunk)
        step = math.sqrt(area / n)
        for _ in range(60):  # shrink the grid until it holds n points, then keep n of them evenly
            off = rng.uniform(0.0, step, 2)
            gx, gy = np.meshgrid(np.arange(lo[0] + off[0], hi[0], step), np.arange(lo[1] + off[1], hi[1], step))
            grid = np.column_stack([gx.ravel(), gy.ravel()])
            grid = grid[inside(shrunk, grid)]
            if len(grid) >= n:
                return grid[np.round(np.linspace(0, len(grid) - 1, n)).astype(int)]
            step *= 0.95
        raise ValueError("could not place a uniform grid in the common field of view")
    raise ValueError(f"kind={kind!r}: one of boundary, uniform, random")
