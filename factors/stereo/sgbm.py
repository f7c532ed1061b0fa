"""Area-correlation disparity for one recognised robot (the seed's SRI-engine step), as an ablation.

cv2.StereoSGBM over the horizontal band of the object's rows (rectified pair, so the band holds the
match), with a left/right consistency check (disp12MaxDiff = 1) and uniqueness filtering, like the
SRI engine's confidence filter and left/right check. Every left-mask pixel with a valid disparity
becomes a 3D point -> plane of motion -> cv2.minEnclosingCircle, as in localization.localize.
On the rendered, uniformly coloured robots the inside of the blob has no texture to correlate:
the valid pixels are mostly near its outline (which is why the default uses the silhouette).
"""

from __future__ import annotations

import cv2
import numpy as np

from fleetloc.factors.stereo.geometry import StereoCalibration
from fleetloc.factors.stereo.localization import LocalizationConfig, Localized, NotLocalized, place
from fleetloc.factors.stereo.recognition import Detection

BLOCK_PX = 5


def sgbm_band(left_rgb: np.ndarray, right_rgb: np.ndarray, y0: int, y1: int, max_disparity_px: int) -> np.ndarray:
    """Float disparities [px] of rows y0..y1 (NaN where SGBM gives none)."""
    n_disp = int(np.ceil(max_disparity_px / 16.0)) * 16
    m = BLOCK_PX // 2 + 2
    a, b = max(0, y0 - m), min(left_rgb.shape[0], y1 + 1 + m)
    gl = cv2.cvtColor(left_rgb[a:b], cv2.COLOR_RGB2GRAY)
    gr = cv2.cvtColor(right_rgb[a:b], cv2.COLOR_RGB2GRAY)
    sgbm = cv2.StereoSGBM_create(minDisparity=0, numDisparities=n_disp, blockSize=BLOCK_PX,
                                 P1=8 * BLOCK_PX**2, P2=32 * BLOCK_PX**2, disp12MaxDiff=1, uniquenessRatio=10,
                                 speckleWindowSize=50, speckleRange=2)
    disp = sgbm.compute(gl, gr).astype(np.float32) / 16.0
    disp[disp <= 0] = np.nan
    return disp[y0 - a:y0 - a + (y1 - y0 + 1)]


def localize_sgbm(left_rgb: np.ndarray, right_rgb: np.ndarray, det: Detection, calib: StereoCalibration,
                  config: LocalizationConfig = LocalizationConfig(), max_disparity_px: int = 96) -> Localized | NotLocalized:
    """Place one left detection from SGBM disparities over its mask."""
    if det.at_border:
        return NotLocalized(det, "at image border (silhouette cut off)")
    y0, y1 = det.rows
    band = sgbm_band(left_rgb, right_rgb, y0, y1, max_disparity_px)
    d = band[:, det.x0:det.x0 + det.mask.shape[1]]
    ok = det.mask & np.isfinite(d)
    if ok.sum() < 2 * config.min_rows:
        return NotLocalized(det, f"too few valid SGBM disparities ({int(ok.sum())})")
    vs, us = np.nonzero(ok)
    return place(det, det, np.column_stack([us + det.x0, vs + y0, d[ok]]), calib, config)
