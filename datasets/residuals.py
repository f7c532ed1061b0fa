"""Residual statistics of the noise identification (datasets.mrclam_identify): robust bias and
sigma, a Huber fit, and the pose arithmetic the residuals are taken in. Angles in rad, lengths in m."""

from __future__ import annotations

import math

import numpy as np

MAD_TO_SIGMA = 1.4826
TRUTH_MAX_GAP_S = 0.1


def robust_stats(e: np.ndarray) -> dict:
    """median (bias) and 1.4826*MAD (sigma) of residuals e, with the count."""
    e = np.asarray(e, dtype=float)
    if e.size == 0:
        return {"n": 0, "bias": float("nan"), "sigma": float("nan")}
    med = float(np.median(e))
    return {"n": int(e.size), "bias": med, "sigma": float(MAD_TO_SIGMA * np.median(np.abs(e - med)))}


def huber_lstsq(a: np.ndarray, y: np.ndarray, k: float = 1.345, iterations: int = 20) -> tuple[np.ndarray, float]:
    """Huber IRLS fit of y ~ a @ coef: (coef, sigma = 1.4826 MAD of the residual it leaves)."""
    w = np.ones_like(y)
    for _ in range(iterations):
        sw = np.sqrt(w)
        coef = np.linalg.lstsq(a * sw[:, None], y * sw, rcond=None)[0]
        res = y - a @ coef
        sigma = MAD_TO_SIGMA * float(np.median(np.abs(res - np.median(res))))
        u = np.abs(res) / max(k * sigma, 1e-12)
        w = np.where(u <= 1.0, 1.0, 1.0 / np.maximum(u, 1e-12))
    return coef, sigma


def wrap(a: np.ndarray) -> np.ndarray:
    """Angles wrapped to [-pi, pi)."""
    return (np.asarray(a) + math.pi) % (2 * math.pi) - math.pi


def relative_xyt(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a^-1 b for rows of poses (x, y, theta): b expressed in a's body frame."""
    c, s = np.cos(a[:, 2]), np.sin(a[:, 2])
    d = b[:, :2] - a[:, :2]
    return np.c_[c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], wrap(b[:, 2] - a[:, 2])]
