"""A camera rigidly mounted on a ground robot: intrinsics, mounting (height, tilt) and projection.

Frames (docs/architecture.md §4 and the scene API): body x forward, y left, z up [m]; camera x right,
y down, z forward (optical axis). The camera sits at body (forward_m, 0, height_m) looking along the
body x axis, its optical axis tilted DOWN by pitch_rad (> 0 looks at the floor):

    body_R_cam = [x_c y_c z_c],  x_c = (0, -1, 0),  y_c = (-sin p, 0, -cos p),  z_c = (cos p, 0, -sin p)

A point of a horizontal plane z = h (world = robot base plane, z up) satisfies, in camera coordinates,
n^T X = d with the unit normal n pointing from the camera toward the plane and d > 0 the distance of
the optical centre from the plane (the convention of H = K (R + T n^T / d) K^-1, seed 002 eq. (1)):
for a plane below the camera n = body_R_cam^T (0, 0, -1) = (0, cos p, sin p), d = z_cam - h.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from fleetloc.factors.errors import ValidationError

#: The paper's camera (PS3 Eye): 320 x 240 at 40 fps, 75 degree horizontal field of view.
PS3_EYE = dict(width=320, height=240, hfov_deg=75.0)


@dataclass(frozen=True)
class MountedCamera:
    """Pinhole camera (no distortion) on a robot. Pixels: u right, v down, origin at the top-left
    pixel's centre convention of OpenCV (cx, cy = (width - 1) / 2, (height - 1) / 2 by default)."""

    width: int = 320
    height: int = 240
    fx: float = 208.5
    fy: float = 208.5
    cx: float = 159.5
    cy: float = 119.5
    height_m: float = 0.40
    pitch_rad: float = math.radians(20.0)
    forward_m: float = 0.0

    def __post_init__(self) -> None:
        for name in ("fx", "fy", "height_m"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValidationError(name, v, "must be finite and > 0")
        if not -math.pi / 2 < self.pitch_rad < math.pi / 2:
            raise ValidationError("pitch_rad", self.pitch_rad, "must be in (-pi/2, pi/2)")

    @classmethod
    def from_hfov(cls, width: int = 320, height: int = 240, hfov_deg: float = 75.0, **mount) -> "MountedCamera":
        """Square pixels with the focal length of a horizontal field of view hfov_deg."""
        f = (width / 2.0) / math.tan(math.radians(hfov_deg) / 2.0)
        return cls(width=width, height=height, fx=f, fy=f, cx=(width - 1) / 2.0, cy=(height - 1) / 2.0, **mount)

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def body_R_cam(self) -> np.ndarray:
        s, c = math.sin(self.pitch_rad), math.cos(self.pitch_rad)
        return np.array([[0.0, -s, c], [-1.0, 0.0, 0.0], [0.0, -c, -s]])

    @property
    def body_T_cam(self) -> np.ndarray:
        """4x4 pose of the camera in the robot body frame."""
        t = np.eye(4)
        t[:3, :3] = self.body_R_cam
        t[:3, 3] = (self.forward_m, 0.0, self.height_m)
        return t

    def plane(self, plane_z_m: float) -> tuple[np.ndarray, float]:
        """(n, d) of the horizontal plane z = plane_z_m in camera coordinates (n^T X = d, d > 0)."""
        down = self.body_R_cam.T @ np.array([0.0, 0.0, -1.0])
        d = self.height_m - plane_z_m
        return (down, d) if d >= 0 else (-down, -d)

    def world_T_cam(self, xyt: tuple[float, float, float]) -> np.ndarray:
        """4x4 camera pose in the world for a robot at xyt = (x, y, theta) on the floor."""
        return planar_T(xyt) @ self.body_T_cam

    def project(self, xyt: tuple[float, float, float], points_w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """((N, 2) pixels, (N,) depth along the optical axis) of world points seen from a robot at xyt.
        Depth <= 0 means behind the camera (pixels are then meaningless)."""
        cam_T_w = np.linalg.inv(self.world_T_cam(xyt))
        p = np.asarray(points_w, dtype=float).reshape(-1, 3) @ cam_T_w[:3, :3].T + cam_T_w[:3, 3]
        z = p[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = np.column_stack([self.fx * p[:, 0] / z + self.cx, self.fy * p[:, 1] / z + self.cy])
        return uv, z

    def in_image(self, uv: np.ndarray, depth: np.ndarray, margin_px: float = 0.0) -> np.ndarray:
        """Mask of projections in front of the camera and inside the image (shrunk by margin_px)."""
        u, v = uv[:, 0], uv[:, 1]
        return ((depth > 1e-6) & (u >= -0.5 + margin_px) & (u <= self.width - 0.5 - margin_px)
                & (v >= -0.5 + margin_px) & (v <= self.height - 0.5 - margin_px))

    def ray_on_plane(self, xyt: tuple[float, float, float], uv: np.ndarray, plane_z_m: float) -> np.ndarray:
        """World points (N, 3) where the pixel rays hit the plane z = plane_z_m (nan where they miss)."""
        w_T_c = self.world_T_cam(xyt)
        uv = np.atleast_2d(np.asarray(uv, dtype=float))
        rays_c = np.column_stack([(uv[:, 0] - self.cx) / self.fx, (uv[:, 1] - self.cy) / self.fy, np.ones(len(uv))])
        rays_w = rays_c @ w_T_c[:3, :3].T
        o = w_T_c[:3, 3]
        with np.errstate(divide="ignore", invalid="ignore"):
            s = (plane_z_m - o[2]) / rays_w[:, 2]
        s = np.where(s > 0, s, np.nan)
        return o + s[:, None] * rays_w


def planar_T(xyt: tuple[float, float, float]) -> np.ndarray:
    """4x4 transform of a planar pose (x, y, theta): rotation about z, no height."""
    c, s = math.cos(xyt[2]), math.sin(xyt[2])
    t = np.eye(4)
    t[:2, :2] = [[c, -s], [s, c]]
    t[:2, 3] = xyt[:2]
    return t


def planar_xyt(T: np.ndarray) -> tuple[float, float, float]:
    """(x, y, yaw) of a 4x4 transform (yaw of the rotation's x axis projected on the floor)."""
    return float(T[0, 3]), float(T[1, 3]), math.atan2(T[1, 0], T[0, 0])
