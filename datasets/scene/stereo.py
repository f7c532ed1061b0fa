"""Rectified stereo pair: the right camera is the left one shifted by baseline_m along the left
camera's x axis (to its right), same intrinsics and orientation, so a point at depth Z has the same
row in both images and disparity u_left - u_right = fx * baseline_m / Z."""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from fleetloc.datasets.scene.camera import Camera, Render
from fleetloc.datasets.scene.world import World
from fleetloc.factors.errors import ValidationError


@dataclass(frozen=True)
class StereoRig:
    left: Camera
    baseline_m: float

    def __post_init__(self) -> None:
        if not (math.isfinite(self.baseline_m) and self.baseline_m > 0):
            raise ValidationError("StereoRig.baseline_m", self.baseline_m, "must be finite and > 0")

    @property
    def right(self) -> Camera:
        p = self.left.position + self.baseline_m * self.left.world_R_cam[:, 0]
        return replace(self.left, x=float(p[0]), y=float(p[1]), z=float(p[2]))

    def render_pair(self, world: World, *, rng: np.random.Generator | None = None,
                    pixel_noise_sigma: float = 0.0) -> tuple[Render, Render]:
        """(left, right) renders; with noise, the left image draws from rng first."""
        left = self.left.render(world, rng=rng, pixel_noise_sigma=pixel_noise_sigma)
        right = self.right.render(world, rng=rng, pixel_noise_sigma=pixel_noise_sigma)
        return left, right

    def depth_from_disparity(self, disparity_px: np.ndarray) -> np.ndarray:
        """Z = fx * B / d (metres along the left optical axis); inf for d <= 0."""
        d = np.asarray(disparity_px, float)
        return np.where(d > 0, self.left.fx * self.baseline_m / np.where(d > 0, d, 1.0), np.inf)

    def triangulate(self, u_left: np.ndarray, v: np.ndarray, disparity_px: np.ndarray) -> np.ndarray:
        """(N, 3) world points of left pixels (u, v) with disparities d (d > 0)."""
        z = self.depth_from_disparity(disparity_px)
        cam = self.left
        pc = np.stack([(np.asarray(u_left, float) - cam.cx) * z / cam.fx,
                       (np.asarray(v, float) - cam.cy) * z / cam.fy, z], axis=-1).reshape(-1, 3)
        return pc @ cam.world_R_cam.T + cam.position
