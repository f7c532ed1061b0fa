"""2D lidar: beams in the plane z = z_m intersected with the objects' cross-sections at that height.

Beam k leaves the sensor at the robot's position xyt = (x, y, theta) along world angle theta + a_k,
a_k in the sensor (= body) frame, counter-clockwise from the robot's +x. The range is the smallest
t > 0 with the beam point on a footprint edge (boxes: polygon edges; cylinders and spheres: circles),
plus Gaussian noise N(0, sigma_m^2) per beam when a seeded rng is given; returns beyond max_range_m
(after noise) and beams that hit nothing are inf.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from fleetloc.datasets.scene.world import Footprint, World
from fleetloc.factors.errors import ValidationError


def beam_angles(n_beams: int, fov_rad: float) -> np.ndarray:
    """Sensor-frame beam angles: a full circle as -pi + 2 pi k / n; a smaller fov as n angles
    evenly from -fov/2 to +fov/2 inclusive."""
    if n_beams < 1:
        raise ValidationError("n_beams", n_beams, "must be >= 1")
    if not (0.0 < fov_rad <= 2 * math.pi + 1e-12):
        raise ValidationError("fov_rad", fov_rad, "must be in (0, 2 pi]")
    if fov_rad >= 2 * math.pi - 1e-12:
        return -math.pi + 2 * math.pi * np.arange(n_beams) / n_beams
    if n_beams == 1:
        return np.zeros(1)
    return np.linspace(-fov_rad / 2, fov_rad / 2, n_beams)


def _cross(ax: np.ndarray, ay: np.ndarray, bx: np.ndarray, by: np.ndarray) -> np.ndarray:
    return ax * by - ay * bx


def ray_footprint_ranges(origin_xy: np.ndarray, dirs_xy: np.ndarray, fp: Footprint) -> np.ndarray:
    """(B,) distance along unit 2D directions from origin_xy to the footprint's outline, inf if missed."""
    px, py = float(origin_xy[0]), float(origin_xy[1])
    dx, dy = dirs_xy[:, 0:1], dirs_xy[:, 1:2]                  # (B, 1)
    if fp.polygon is not None:
        a = fp.polygon
        e = np.roll(a, -1, axis=0) - a                         # edges a_k -> a_{k+1}
        apx, apy = a[:, 0] - px, a[:, 1] - py                  # (K,)
        denom = _cross(dx, dy, e[:, 0], e[:, 1])               # (B, K)
        safe = np.where(np.abs(denom) < 1e-15, 1.0, denom)
        t = _cross(apx, apy, e[:, 0], e[:, 1]) / safe          # along the beam
        s = _cross(apx, apy, dx, dy) / safe                    # along the edge
        ok = (np.abs(denom) >= 1e-15) & (t > 1e-9) & (s >= 0.0) & (s <= 1.0)
        return np.where(ok, t, np.inf).min(axis=1)
    cx, cy, r = fp.circle
    ox, oy = px - cx, py - cy
    b = ox * dx[:, 0] + oy * dy[:, 0]
    c = ox * ox + oy * oy - r * r
    disc = b * b - c
    sq = np.sqrt(np.where(disc >= 0, disc, 0.0))
    t0, t1 = -b - sq, -b + sq
    t = np.where(t0 > 1e-9, t0, t1)
    return np.where((disc >= 0) & (t > 1e-9), t, np.inf)


def lidar_scan(world: World, xyt: Sequence[float], *, z_m: float = 0.15, n_beams: int = 360,
               fov_rad: float = 2 * math.pi, max_range_m: float = 8.0, sigma_m: float = 0.01,
               exclude_prefix: str | None = None,
               rng: np.random.Generator | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(angles_rad in the sensor/body frame, ranges_m; inf = no return). Hits objects whose vertical
    extent contains z_m; `exclude_prefix` removes the scanning robot's own body. Without `rng` the
    scan is noise-free (sigma_m is then not applied)."""
    if len(xyt) != 3 or not all(math.isfinite(float(v)) for v in xyt):
        raise ValidationError("xyt", xyt, "must be three finite numbers (x_m, y_m, theta_rad)")
    if not (math.isfinite(max_range_m) and max_range_m > 0):
        raise ValidationError("max_range_m", max_range_m, "must be finite and > 0")
    if not (math.isfinite(sigma_m) and sigma_m >= 0):
        raise ValidationError("sigma_m", sigma_m, "must be finite and >= 0")
    angles = beam_angles(n_beams, fov_rad)
    world_a = float(xyt[2]) + angles
    dirs = np.stack([np.cos(world_a), np.sin(world_a)], axis=1)
    origin = np.array([float(xyt[0]), float(xyt[1])])
    ranges = np.full(n_beams, np.inf)
    for fp in world.footprints(z_m, exclude_prefix=exclude_prefix):
        ranges = np.minimum(ranges, ray_footprint_ranges(origin, dirs, fp))
    if rng is not None and sigma_m > 0:
        ranges = np.maximum(ranges + rng.normal(0.0, sigma_m, n_beams), 0.0)
    ranges[ranges > max_range_m] = np.inf
    return angles, ranges
