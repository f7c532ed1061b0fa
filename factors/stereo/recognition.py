"""Recognition of the learnt robot in one image (seed 001, section 2.2, steps 1-5).

1. RGB -> HSV;
2. thresholds: circular |hue - mean| <= k std_h + 1, |sat - mean| <= k std_s, value >= min_value
   (k = LearningConfig.colour_k; the +1 hue unit is the 8-bit quantisation step);
3. morphology (open 3x3, close 5x5) and labelling (cv2.connectedComponentsWithStats);
4. shape selection: min_i |SV_l - SV_i| <= T_SDF (eq. (3), descriptors scaled by their spread);
5. eigenspace selection: min_i |h_l - h_i| <= T_hue and min_i |s_l - s_i| <= T_satur (eqs. (4), (5)).
Each accepted blob is a Detection; `at_border` marks one touching the image edge (cut off: the
localization refuses it rather than place a partial silhouette).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from fleetloc.factors.stereo.descriptors import HUE_RANGE, shape_vector, to_hsv
from fleetloc.factors.stereo.eigenspace import nearest_distances
from fleetloc.factors.stereo.model import RobotModel


@dataclass(frozen=True)
class Detection:
    """One recognised blob: its mask inside its bounding box and where that box is."""

    x0: int
    y0: int
    mask: np.ndarray          # bool (h, w) crop
    sdf: float
    hue_dist: float
    sat_dist: float
    at_border: bool

    @property
    def area_px(self) -> int:
        return int(self.mask.sum())

    @property
    def rows(self) -> tuple[int, int]:
        """First and last image row of the blob."""
        return self.y0, self.y0 + self.mask.shape[0] - 1

    @property
    def centroid(self) -> tuple[float, float]:
        ys, xs = np.nonzero(self.mask)
        return float(xs.mean() + self.x0), float(ys.mean() + self.y0)

    def full_mask(self, shape: tuple[int, int]) -> np.ndarray:
        out = np.zeros(shape, dtype=bool)
        out[self.y0:self.y0 + self.mask.shape[0], self.x0:self.x0 + self.mask.shape[1]] = self.mask
        return out


@dataclass(frozen=True)
class Candidate:
    """A labelled blob and the test it failed ('' when it is a Detection)."""

    detection: Detection
    rejected_by: str


def colour_mask(hsv: np.ndarray, model: RobotModel) -> np.ndarray:
    """Step 2: the pixels whose hue and saturation fit the model's colour statistics."""
    k = model.config.colour_k
    dh = np.abs(hsv[..., 0].astype(np.float32) - model.hue_mean)
    dh = np.minimum(dh, HUE_RANGE - dh)
    ds = np.abs(hsv[..., 1].astype(np.float32) - model.sat_mean)
    return (dh <= k * model.hue_std + 1.0) & (ds <= k * model.sat_std) & (hsv[..., 2] >= model.config.min_value)


def candidates(image_rgb: np.ndarray, model: RobotModel) -> list[Candidate]:
    """Every labelled blob of the robot's colour with the outcome of the shape and eigenspace tests."""
    hsv = to_hsv(image_rgb)
    m = colour_mask(hsv, model).astype(np.uint8)
    m = cv2.morphologyEx(m, cv2.MORPH_OPEN, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (3, 3)))
    m = cv2.morphologyEx(m, cv2.MORPH_CLOSE, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (5, 5)))
    n, labels, stats, _ = cv2.connectedComponentsWithStats(m, connectivity=8)
    h_img, w_img = m.shape
    out = []
    for lab in range(1, n):
        x, y, w, h, area = (int(v) for v in stats[lab])
        if area < model.config.min_area_px:
            continue
        crop = labels[y:y + h, x:x + w] == lab
        full = np.zeros(m.shape, dtype=bool)
        full[y:y + h, x:x + w] = crop
        sdf = model.shape_distance(shape_vector(full))
        hd = sd = float("nan")
        if sdf <= model.t_sdf:
            hd = float(nearest_distances(model.hue_space.project(model.hue_vector(hsv, full)), model.hue_coords)[0])
            sd = float(nearest_distances(model.sat_space.project(model.sat_vector(hsv, full)), model.sat_coords)[0])
        border = x == 0 or y == 0 or x + w == w_img or y + h == h_img
        det = Detection(x, y, crop, sdf, hd, sd, border)
        why = ("shape" if sdf > model.t_sdf else "hue" if hd > model.t_hue else "saturation" if sd > model.t_satur
               else "")
        out.append(Candidate(det, why))
    return out


def recognise(image_rgb: np.ndarray, model: RobotModel) -> list[Detection]:
    """The blobs accepted as instances of the robot (steps 1-5)."""
    return [c.detection for c in candidates(image_rgb, model) if not c.rejected_by]
