"""DMLS region of search (RoS): which costmap cells a detection box's pixel columns can cover.

Costmap convention (binding, datasets/scene/costmap.py): an n x n grid, robot-centric and
robot-aligned, row 0 farthest forward, column 0 the robot's far left; cell (i, j) has its centre at
body coordinates x_fwd = (n/2 - i - 0.5) res, y_left = (n/2 - j - 0.5) res. Cost 100 is lethal.
Image pixel x and costmap column grow the same way (to the right).

Two maps from the box's horizontal extent [xpix_min, xpix_max] to cells:

1. `LinearRoS`, the paper's (seed 000 section 4.2, Eqs. 4-7 with Eq. 3 corrected): a calibration gives
   the columns j'_min, j'_max that the image's left and right edges fall on; RoSCR = j'_max - j'_min,
   NPC = PS_H / RoSCR pixels per cell, and the box covers columns
   j''_min = j'_min + xpix_min / NPC,  j''_max = j'_min + xpix_max / NPC,
   rows 0 .. n/2 (the half in front of the robot); span_d = RoSCR * res is the HFOV span in metres at
   the calibration distance. Column coordinates are continuous: cell j spans [j, j + 1); the RoS holds
   every cell a column range touches. The map is exact only at the calibration distance (the camera's
   view is a wedge, not a band): `calibrate_linear` measures j'_min, j'_max as the paper does, from a
   costmap with one object at the left and one at the right image edge.
2. `WedgeRoS`, the pinhole bearing wedge: the box's edge columns are bearings atan((cx - x) / fx)
   (left positive) from the camera's position on the robot; a cell is in the RoS when its centre's
   bearing from the camera, widened by the cell's own half angular size, overlaps the wedge and it
   lies in front of the camera.
Both give a boolean (n, n) mask and the box's central ray (origin and bearing in the body frame).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from fleetloc.factors.errors import ValidationError

LETHAL = 100


class CostmapLike(Protocol):
    cost: np.ndarray  # (n, n) uint8, 0 free .. 100 lethal
    resolution_m: float


def check_costmap(costmap: CostmapLike) -> np.ndarray:
    """The cost array of a well-formed costmap (square, non-empty, even n, uint8 0..100) or ValidationError."""
    cost = getattr(costmap, "cost", None)
    res = getattr(costmap, "resolution_m", None)
    if not isinstance(cost, np.ndarray) or cost.ndim != 2 or cost.size == 0:
        raise ValidationError("costmap.cost", getattr(cost, "shape", cost), "must be a non-empty 2D array")
    if cost.shape[0] != cost.shape[1] or cost.shape[0] % 2:
        raise ValidationError("costmap.cost", cost.shape, "must be square with an even size (the robot at the centre)")
    if not np.issubdtype(cost.dtype, np.integer) or cost.min() < 0 or cost.max() > LETHAL:
        raise ValidationError("costmap.cost", cost.dtype, "must hold integer costs 0..100")
    if not (isinstance(res, (int, float)) and math.isfinite(res) and res > 0):
        raise ValidationError("costmap.resolution_m", res, "must be finite and > 0")
    return cost


def cell_centres(n: int, resolution_m: float) -> tuple[np.ndarray, np.ndarray]:
    """(x_fwd, y_left) [m] of every cell centre, two (n, n) arrays (the convention above)."""
    k = (n / 2 - np.arange(n) - 0.5) * resolution_m
    return np.repeat(k[:, None], n, axis=1), np.repeat(k[None, :], n, axis=0)


def _check_box(xpix_min: float, xpix_max: float, width_px: int) -> None:
    if not (math.isfinite(xpix_min) and math.isfinite(xpix_max)):
        raise ValidationError("box", (xpix_min, xpix_max), "pixel columns must be finite")
    if not (0 <= xpix_min < xpix_max <= width_px):
        raise ValidationError("box", (xpix_min, xpix_max), f"must satisfy 0 <= xpix_min < xpix_max <= {width_px} "
                                                            "(the box lies outside the image)")


@dataclass(frozen=True)
class CentralRay:
    origin_xy: tuple[float, float]  # body frame [m]
    bearing_rad: float  # body frame, counter-clockwise from forward


@dataclass(frozen=True)
class LinearRoS:
    """The paper's calibrated linear pixel -> column map (module docstring, item 1)."""

    j_min: float  # j'_min, continuous column coordinate of the image's left edge
    j_max: float  # j'_max, of its right edge
    image_width_px: int  # PS_H
    calibration_distance_m: float | None = None  # where the map is exact (informative)

    def __post_init__(self) -> None:
        if not (math.isfinite(self.j_min) and math.isfinite(self.j_max) and self.j_max > self.j_min):
            raise ValidationError("j_max", (self.j_min, self.j_max), "calibration needs j'_max > j'_min")
        if self.image_width_px <= 0:
            raise ValidationError("image_width_px", self.image_width_px, "must be > 0")

    @property
    def roscr(self) -> float:
        """RoSCR = j'_max - j'_min, the RoS column range [cells] (Eq. 4)."""
        return self.j_max - self.j_min

    @property
    def npc(self) -> float:
        """NPC = PS_H / RoSCR, pixels per cell (Eq. 5)."""
        return self.image_width_px / self.roscr

    def span_m(self, resolution_m: float) -> float:
        """span_d = RoSCR * resol, the HFOV span in metres at the calibration distance (Eq. 3 corrected)."""
        return self.roscr * resolution_m

    def columns(self, xpix_min: float, xpix_max: float) -> tuple[float, float]:
        """(j''_min, j''_max) = j'_min + xpix / NPC (Eqs. 6-7)."""
        _check_box(xpix_min, xpix_max, self.image_width_px)
        return self.j_min + xpix_min / self.npc, self.j_min + xpix_max / self.npc

    def mask(self, n: int, resolution_m: float, xpix_min: float, xpix_max: float) -> np.ndarray:
        """Cells of rows 0 .. n/2 - 1 (in front of the robot) whose column [j, j+1) meets [j''_min, j''_max]."""
        lo, hi = self.columns(xpix_min, xpix_max)
        j = np.arange(n)
        cols = (j + 1 > lo) & (j < hi)
        m = np.zeros((n, n), dtype=bool)
        m[: n // 2, cols] = True
        return m

    def central_ray(self, n: int, resolution_m: float, xpix_min: float, xpix_max: float) -> CentralRay:
        """From the robot through the box's centre column at the calibration distance (or straight ahead)."""
        lo, hi = self.columns(xpix_min, xpix_max)
        y_left = (n / 2 - 0.5 * (lo + hi)) * resolution_m
        x_fwd = self.calibration_distance_m or 1.0
        return CentralRay((0.0, 0.0), math.atan2(y_left, x_fwd))


def calibrate_linear(left_edge: CostmapLike, right_edge: CostmapLike, image_width_px: int,
                     calibration_distance_m: float | None = None) -> LinearRoS:
    """The paper's calibration (section 4.2): j'_min from a costmap with one object at the left image
    edge, j'_max from one at the right edge, each the mean column coordinate (cell centre = j + 0.5) of
    the lethal cells in front of the robot. An empty or ambiguous costmap is refused."""
    cols = []
    for name, cm in (("left_edge", left_edge), ("right_edge", right_edge)):
        cost = check_costmap(cm)
        front = cost[: cost.shape[0] // 2] >= LETHAL
        if not front.any():
            raise ValidationError(name, "no lethal cell", "the calibration object is not in the costmap's front half")
        _, jj = np.nonzero(front)
        if jj.max() - jj.min() > 0.25 * cost.shape[1]:
            raise ValidationError(name, (int(jj.min()), int(jj.max())),
                                  "lethal cells spread too wide: use an empty area with one small object")
        cols.append(float(jj.mean()) + 0.5)
    return LinearRoS(cols[0], cols[1], image_width_px, calibration_distance_m)


@dataclass(frozen=True)
class WedgeRoS:
    """Pinhole bearing wedge (module docstring, item 2). Camera pose on the robot: position
    (cam_x_m, cam_y_m) in the body frame, optical axis along body yaw `cam_yaw_rad`."""

    fx: float
    cx: float
    image_width_px: int
    cam_x_m: float = 0.0
    cam_y_m: float = 0.0
    cam_yaw_rad: float = 0.0
    margin_rad: float = 0.0  # extra widening on each side (detector box jitter)

    def bearings(self, xpix_min: float, xpix_max: float) -> tuple[float, float]:
        """(left, right) edge bearings [rad] in the body frame, left > right."""
        _check_box(xpix_min, xpix_max, self.image_width_px)
        left = self.cam_yaw_rad + math.atan((self.cx - xpix_min) / self.fx)
        right = self.cam_yaw_rad + math.atan((self.cx - xpix_max) / self.fx)
        return left, right

    def mask(self, n: int, resolution_m: float, xpix_min: float, xpix_max: float) -> np.ndarray:
        left, right = self.bearings(xpix_min, xpix_max)
        x, y = cell_centres(n, resolution_m)
        dx, dy = x - self.cam_x_m, y - self.cam_y_m
        rng = np.hypot(dx, dy)
        bearing = np.arctan2(dy, dx)
        half = np.arctan2(0.5 * resolution_m * math.sqrt(2), np.maximum(rng, 1e-9)) + self.margin_rad
        rel = np.angle(np.exp(1j * (bearing - self.cam_yaw_rad)))
        ahead = np.abs(rel) < math.pi / 2
        lo, hi = right - self.cam_yaw_rad, left - self.cam_yaw_rad
        return ahead & (rel + half >= lo) & (rel - half <= hi)

    def central_ray(self, n: int, resolution_m: float, xpix_min: float, xpix_max: float) -> CentralRay:
        self.bearings(xpix_min, xpix_max)  # validates the box
        uc = 0.5 * (xpix_min + xpix_max)
        return CentralRay((self.cam_x_m, self.cam_y_m), self.cam_yaw_rad + math.atan((self.cx - uc) / self.fx))
