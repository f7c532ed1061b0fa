"""Closed-form frame alignment for merging an unlinked robot's island into the reference frame.

An unlinked robot's nodes live in its own odometry frame. Each measurement that ties it to something
already in the reference frame gives a point correspondence (p_ref, p_odom): the same physical point
expressed in both frames (e.g. robot j seen by a linked robot i: p_ref = T_i (+) z, p_odom = t_j in
j's odometry frame). The rigid transform ref_T_odom = (R, t) minimising sum |R p_odom + t - p_ref|^2
is the 2D Kabsch/Umeyama solution (scipy's `Rotation.align_vectors` is 3D-only and weightless for
this use, so the 2x2 SVD is written here): with centroids c_r, c_o and H = sum (p_o - c_o)(p_r - c_r)^T,
R = V diag(1, det(V U^T)) U^T from H = U S V^T, t = c_r - R c_o.
Misassociated measurements are kept out by RANSAC over point pairs (a two-point hypothesis, inliers
within `inlier_m`), and an alignment is accepted only with enough inliers (`min_inliers` and at
least `min_inlier_fraction` of the correspondences) spread over enough distance that the rotation
is determined. A full relative pose gives the alignment directly.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

Xyt = tuple[float, float, float]


def kabsch_2d(p_odom: np.ndarray, p_ref: np.ndarray) -> Xyt:
    """ref_T_odom (x, y, theta) that best maps the (N, 2) points p_odom onto p_ref (N >= 2)."""
    co, cr = p_odom.mean(axis=0), p_ref.mean(axis=0)
    h = (p_odom - co).T @ (p_ref - cr)
    u, _, vt = np.linalg.svd(h)
    d = np.sign(np.linalg.det(vt.T @ u.T)) or 1.0
    r = vt.T @ np.diag([1.0, d]) @ u.T
    t = cr - r @ co
    return float(t[0]), float(t[1]), math.atan2(r[1, 0], r[0, 0])


def apply(xyt: Xyt, p: np.ndarray) -> np.ndarray:
    """Map (N, 2) points through the pose (x, y, theta)."""
    c, s = math.cos(xyt[2]), math.sin(xyt[2])
    return p @ np.array([[c, s], [-s, c]]) + np.array(xyt[:2])


@dataclass
class Aligner:
    min_inliers: int = 5
    min_inlier_fraction: float = 0.6
    min_spread_m: float = 0.5
    inlier_m: float = 0.25
    max_points: int = 60
    p_ref: list[np.ndarray] = field(default_factory=list)
    p_odom: list[np.ndarray] = field(default_factory=list)

    def add(self, p_ref: np.ndarray, p_odom: np.ndarray) -> None:
        self.p_ref.append(np.asarray(p_ref, dtype=float))
        self.p_odom.append(np.asarray(p_odom, dtype=float))
        if len(self.p_ref) > self.max_points:
            del self.p_ref[0], self.p_odom[0]

    def solve(self) -> Xyt | None:
        """ref_T_odom from the correspondences so far, or None while it is not yet determined."""
        n = len(self.p_ref)
        if n < self.min_inliers:
            return None
        pr, po = np.array(self.p_ref), np.array(self.p_odom)
        best = self._best_inliers(po, pr)
        if best is None or best.sum() < max(self.min_inliers, self.min_inlier_fraction * n):
            return None
        sel = po[best]
        if np.max(np.linalg.norm(sel - sel.mean(axis=0), axis=1)) * 2 < self.min_spread_m:
            return None
        return kabsch_2d(sel, pr[best])

    def clear(self) -> None:
        self.p_ref.clear()
        self.p_odom.clear()

    def _best_inliers(self, po: np.ndarray, pr: np.ndarray) -> np.ndarray | None:
        """RANSAC over every pair of correspondences at least min_spread_m apart in the odometry
        frame, all hypotheses at once: a pair's rigid transform (kabsch_2d of two points) turns the
        pair's difference vector d_o onto d_r and maps its midpoint onto the other's. The inlier mask
        of the first hypothesis with the most inliers (within inlier_m), or None without a pair."""
        i, j = np.triu_indices(len(po), 1)
        do, dr = po[j] - po[i], pr[j] - pr[i]
        ok = np.hypot(do[:, 0], do[:, 1]) >= self.min_spread_m
        if not ok.any():
            return None
        i, j, do, dr = i[ok], j[ok], do[ok], dr[ok]
        ang = np.arctan2(do[:, 0] * dr[:, 1] - do[:, 1] * dr[:, 0], np.einsum("ij,ij->i", do, dr))
        c, s = np.cos(ang)[:, None], np.sin(ang)[:, None]
        mo, mr = 0.5 * (po[i] + po[j]), 0.5 * (pr[i] + pr[j])
        tx = mr[:, :1] - (c * mo[:, :1] - s * mo[:, 1:])
        ty = mr[:, 1:] - (s * mo[:, :1] + c * mo[:, 1:])
        ex = c * po[:, 0] - s * po[:, 1] + tx - pr[:, 0]  # (hypotheses, points)
        ey = s * po[:, 0] + c * po[:, 1] + ty - pr[:, 1]
        inliers = ex * ex + ey * ey < self.inlier_m ** 2
        return inliers[int(np.argmax(inliers.sum(axis=1)))]
