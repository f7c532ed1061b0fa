"""Colour and shape descriptors of a binary object mask (seed 001, section 2.1).

Shape vector SV = (area ratio [%], Heywood circularity, aspect ratio):
- area ratio   = 100 * (object pixels) / (image pixels)   (the paper's "percentage ratio of the
                 object area to the total image area");
- Heywood circularity = P / (2 sqrt(pi A)) with P and A the perimeter and area of the object's
                 outer contour polygon (cv2.findContours + cv2.arcLength / cv2.contourArea): 1 for a
                 disc, 2/sqrt(pi) = 1.128 for a square, larger for elongated or ragged shapes;
- aspect ratio = bounding-box width / height (pixels).

Hue is an angle: OpenCV 8-bit HSV stores it in [0, 180) for 360 degrees, so means and spreads are
circular. `hue_offset` rotates hue so that the model's mean hue sits at 90 and red (which wraps at
0/180) is not cut in two by the thresholds or the eigenspace images.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from fleetloc.factors.errors import ValidationError

HUE_RANGE = 180.0  # OpenCV 8-bit hue units for a full turn


def to_hsv(image_rgb: np.ndarray) -> np.ndarray:
    """HxWx3 uint8 RGB -> HxWx3 uint8 HSV (OpenCV: H in [0, 180), S and V in [0, 255])."""
    if image_rgb.ndim != 3 or image_rgb.shape[2] != 3 or image_rgb.dtype != np.uint8:
        raise ValidationError("image", f"{image_rgb.dtype} {image_rgb.shape}", "must be an HxWx3 uint8 RGB image")
    return cv2.cvtColor(image_rgb, cv2.COLOR_RGB2HSV)


def circular_hue_stats(hue: np.ndarray) -> tuple[float, float]:
    """Circular mean and standard deviation of OpenCV hues (units of `HUE_RANGE`)."""
    ang = np.asarray(hue, dtype=float) * (2.0 * math.pi / HUE_RANGE)
    c, s = float(np.mean(np.cos(ang))), float(np.mean(np.sin(ang)))
    mean = math.atan2(s, c) % (2.0 * math.pi)
    r = min(max(math.hypot(c, s), 1e-12), 1.0)
    std = math.sqrt(-2.0 * math.log(r))  # circular standard deviation [rad]
    k = HUE_RANGE / (2.0 * math.pi)
    return mean * k, std * k


def hue_offset(hue: np.ndarray, mean_hue: float) -> np.ndarray:
    """Hue rotated so that `mean_hue` maps to HUE_RANGE/2 (float, in [0, HUE_RANGE))."""
    return np.mod(np.asarray(hue, dtype=float) - mean_hue + HUE_RANGE / 2.0, HUE_RANGE)


def outer_contour(mask: np.ndarray) -> np.ndarray:
    """The largest outer contour of a non-empty mask (OpenCV point array)."""
    m = np.ascontiguousarray(mask, dtype=np.uint8)
    contours, _ = cv2.findContours(m, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    if not contours:
        raise ValidationError("mask", int(m.sum()), "has no object pixels")
    return max(contours, key=cv2.contourArea)


def shape_vector(mask: np.ndarray) -> np.ndarray:
    """SV = (area ratio [%], Heywood circularity, aspect ratio) of the object in a bool HxW mask."""
    mask = np.asarray(mask, dtype=bool)
    n = int(mask.sum())
    if n == 0:
        raise ValidationError("mask", 0, "has no object pixels")
    contour = outer_contour(mask)
    perimeter = cv2.arcLength(contour, True)
    area = cv2.contourArea(contour)
    # a one- or two-pixel-thick object has a zero-area contour polygon: use its pixel count
    circularity = perimeter / (2.0 * math.sqrt(math.pi * (area if area > 0 else float(n))))
    x, y, w, h = cv2.boundingRect(contour)
    return np.array([100.0 * n / mask.size, circularity, w / h], dtype=float)
