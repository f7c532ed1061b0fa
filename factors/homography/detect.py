"""LED marker detection in a camera frame with MSER (seed 002 section III-A), optionally on the LED
on/off difference image (section VI-B: "a differential image between an image with an LED on and an
image with an LED off, to get rid of noise").

Pipeline: grey image (cv2.cvtColor RGB2GRAY), or the saturating difference on - off; cv2.MSER
regions of `min_area_px`..`max_area_px`; a region is a bright blob when its mean intensity exceeds
its surrounding ring's (box grown by `ring_px`) by `min_contrast`; its centroid is the
intensity-weighted mean of the region's pixels (weights: intensity minus the ring's mean, clipped at
0); nested MSERs of the same blob (centroids within `merge_px`) are merged, keeping the largest.
Blobs are returned brightest (by contrast) first, in pixel coordinates (u right, v down; pixel centres
at integers, as cv2 and the cameras here).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from fleetloc.factors.errors import ValidationError


@dataclass(frozen=True)
class Blob:
    """u, v: centroid [px];  area_px: region size;  contrast: mean intensity over the surrounding ring."""

    u: float
    v: float
    area_px: int
    contrast: float


@dataclass(frozen=True)
class DetectorConfig:
    delta: int = 1  # a saturated LED disc is a plateau: delta 5 (cv2 default) found no region, 2 missed some
    min_area_px: int = 4
    max_area_px: int = 600
    min_contrast: float = 40.0
    ring_px: int = 3
    merge_px: float = 3.0


def _grey(image: np.ndarray, field: str) -> np.ndarray:
    img = np.asarray(image)
    if img.dtype != np.uint8 or img.ndim not in (2, 3) or (img.ndim == 3 and img.shape[2] != 3):
        raise ValidationError(field, getattr(img, "shape", None), "must be an HxW or HxWx3 uint8 image")
    return img if img.ndim == 2 else cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)


def detect_markers(image_on: np.ndarray, image_off: np.ndarray | None = None,
                   config: DetectorConfig | None = None) -> list[Blob]:
    """Bright blobs (LED candidates) of a frame, brightest first (module doc)."""
    cfg = config or DetectorConfig()
    g = _grey(image_on, "image_on")
    if image_off is not None:
        off = _grey(image_off, "image_off")
        if off.shape != g.shape:
            raise ValidationError("image_off", off.shape, f"must match image_on's shape {g.shape}")
        g = cv2.subtract(g, off)
    mser = cv2.MSER_create(delta=cfg.delta, min_area=cfg.min_area_px, max_area=cfg.max_area_px)
    regions, boxes = mser.detectRegions(g)  # both polarities; the contrast test keeps the bright ones
    h, w = g.shape
    gf = g.astype(float)
    blobs: list[Blob] = []
    for pts, (x, y, bw, bh) in zip(regions, boxes):
        x0, y0 = max(0, x - cfg.ring_px), max(0, y - cfg.ring_px)
        x1, y1 = min(w, x + bw + cfg.ring_px), min(h, y + bh + cfg.ring_px)
        inside = np.zeros((y1 - y0, x1 - x0), dtype=bool)
        inside[pts[:, 1] - y0, pts[:, 0] - x0] = True
        ring = gf[y0:y1, x0:x1][~inside]
        if ring.size == 0:
            continue
        bg = float(np.median(ring))
        vals = gf[pts[:, 1], pts[:, 0]]
        contrast = float(vals.mean() - bg)
        if contrast < cfg.min_contrast:
            continue
        wts = np.clip(vals - bg, 0.0, None)
        if wts.sum() <= 0:
            continue
        u = float((pts[:, 0] * wts).sum() / wts.sum())
        v = float((pts[:, 1] * wts).sum() / wts.sum())
        blobs.append(Blob(u, v, int(len(pts)), contrast))
    merged: list[Blob] = []
    for b in sorted(blobs, key=lambda b: -b.area_px):
        if all(np.hypot(b.u - m.u, b.v - m.v) > cfg.merge_px for m in merged):
            merged.append(b)
    return sorted(merged, key=lambda b: -b.contrast)


def detect_marker(image_on: np.ndarray, image_off: np.ndarray | None = None,
                  config: DetectorConfig | None = None) -> Blob | None:
    """The brightest blob, or None (no marker in this frame)."""
    blobs = detect_markers(image_on, image_off, config)
    return blobs[0] if blobs else None
