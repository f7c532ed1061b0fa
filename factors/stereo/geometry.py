"""Rectified stereo geometry of the supervisor's head: disparity -> 3D -> plane of motion.

Frames (docs/architecture.md §4):
- left camera `cam`: x right, y down, z along the optical axis; the right camera is the left one
  shifted by `baseline_m` along +x (a rectified pair: same K, same rows);
- supervisor body `sup`: origin on the floor straight below the left camera's optical centre, x
  forward (the optical axis' horizontal direction), y left, z up. The camera is `height_m` above the
  floor and tilted down by `tilt_rad` (alpha, the seed's known orientation w.r.t. the plane of motion).

Triangulation of a left pixel (u, v) with disparity d = u_left - u_right > 0 [px]:
    Z = fx B / d,   X = (u - cx) Z / fx,   Y = (v - cy) Z / fy
and the camera-to-body map (a rotation by alpha about the camera x axis plus the height):
    forward = Z cos(alpha) - Y sin(alpha),   left = -X,   up = h - Y cos(alpha) - Z sin(alpha)
The projection on the plane of motion drops `up` (the plane's normal is the body z axis).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from fleetloc.factors.base import check_finite
from fleetloc.factors.errors import ValidationError


@dataclass(frozen=True)
class StereoCalibration:
    """What the supervisor believes about its head (may differ from the truth by a calibration error)."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    baseline_m: float
    height_m: float
    tilt_rad: float

    def __post_init__(self) -> None:
        for name in ("fx", "fy", "baseline_m", "height_m"):
            check_finite(name, getattr(self, name), positive=True)
        for name in ("cx", "cy", "tilt_rad"):
            check_finite(name, getattr(self, name))
        if not (0 <= self.tilt_rad < math.pi / 2):
            raise ValidationError("tilt_rad", self.tilt_rad, "must be in [0, pi/2): the head looks forward and down")
        if self.width <= 0 or self.height <= 0:
            raise ValidationError("width/height", (self.width, self.height), "must be positive")

    # ------------------------------------------------------------------ image <-> camera <-> body
    def triangulate(self, u: np.ndarray, v: np.ndarray, d: np.ndarray) -> np.ndarray:
        """(N, 3) camera-frame points [m] from left pixels (u, v) and disparities d > 0 [px]."""
        u, v, d = (np.asarray(a, dtype=float) for a in (u, v, d))
        if np.any(~(d > 0)):
            raise ValidationError("disparity", float(np.min(d)) if d.size else d, "must be > 0 (point in front)")
        z = self.fx * self.baseline_m / d
        return np.stack([(u - self.cx) * z / self.fx, (v - self.cy) * z / self.fy, z], axis=-1)

    def cam_to_body(self, p_cam: np.ndarray) -> np.ndarray:
        """(N, 3) body points (forward, left, up) [m] from camera points."""
        p = np.atleast_2d(np.asarray(p_cam, dtype=float))
        ca, sa = math.cos(self.tilt_rad), math.sin(self.tilt_rad)
        x, y, z = p[:, 0], p[:, 1], p[:, 2]
        return np.stack([z * ca - y * sa, -x, self.height_m - y * ca - z * sa], axis=-1)

    def body_to_cam(self, p_body: np.ndarray) -> np.ndarray:
        """Inverse of cam_to_body."""
        p = np.atleast_2d(np.asarray(p_body, dtype=float))
        ca, sa = math.cos(self.tilt_rad), math.sin(self.tilt_rad)
        f, left, up = p[:, 0], p[:, 1], self.height_m - p[:, 2]
        return np.stack([-left, -f * sa + up * ca, f * ca + up * sa], axis=-1)

    def project(self, p_body: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Left-image pixels (N, 2) and disparities (N,) of body points (for drawing and tests)."""
        pc = self.body_to_cam(p_body)
        z = pc[:, 2]
        uv = np.stack([self.fx * pc[:, 0] / z + self.cx, self.fy * pc[:, 1] / z + self.cy], axis=-1)
        return uv, self.fx * self.baseline_m / z

    # ------------------------------------------------------------------ uncertainty
    def plane_jacobian(self, u: float, v: float, d: float) -> np.ndarray:
        """2x3 Jacobian of (forward, left) w.r.t. (u, v, d) at one pixel (analytic)."""
        ca, sa = math.cos(self.tilt_rad), math.sin(self.tilt_rad)
        z = self.fx * self.baseline_m / d
        dz_dd = -z / d
        # forward = Z ca - Y sa with Y = (v - cy) Z / fy;  left = -(u - cx) Z / fx
        y_over_z = (v - self.cy) / self.fy
        d_fwd = np.array([0.0, -z * sa / self.fy, dz_dd * (ca - y_over_z * sa)])
        d_left = np.array([-z / self.fx, 0.0, -(u - self.cx) / self.fx * dz_dd])
        return np.vstack([d_fwd, d_left])

    def plane_covariance(self, u: float, v: float, d: float, sigma_px: float, sigma_d_px: float,
                         floor_sigma_m: float = 0.0) -> np.ndarray:
        """2x2 covariance of a plane position measured at (u, v, d): J diag(s_u^2, s_v^2, s_d^2) J^T
        + floor^2 I. Its range part grows as Z^2 sigma_d / (fx B) (range^2, the stereo law)."""
        j = self.plane_jacobian(u, v, d)
        cov = j @ np.diag([sigma_px**2, sigma_px**2, sigma_d_px**2]) @ j.T + np.eye(2) * floor_sigma_m**2
        return 0.5 * (cov + cov.T)
