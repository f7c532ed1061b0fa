"""What a kind's pure `to_factors` function needs from the graph: keys and the robust wrapper.

The estimator implements this protocol; factors never allocate keys themselves (DESIGN.md section 5).
"""

from __future__ import annotations

from typing import Protocol

import gtsam
import numpy as np


class FactorContext(Protocol):
    def pose_key(self, robot: str, stamp_ns: int) -> int:
        """Key of `robot`'s pose node at exactly `stamp_ns` (the graph creates it if needed)."""

    def landmark_key(self, landmark: str) -> int:
        """Key of a landmark's Point2 variable."""

    def observed_landmark_key(self, landmark: str, stamp_ns: int) -> int:
        """Key of the landmark as one measurement at `stamp_ns` sees it: its own key, or a leaf
        copy of it that the graph makes for this measurement (a surveyed landmark, DESIGN.md s. 5)."""

    def robust(self, noise: gtsam.noiseModel.Base) -> gtsam.noiseModel.Base:
        """Wrap an inter-robot / landmark noise model in the configured robust kernel."""


def gaussian(cov: np.ndarray | tuple) -> gtsam.noiseModel.Base:
    """A Gaussian noise model from a covariance (SPD already checked by the observation)."""
    m = np.asarray(cov, dtype=float)
    if np.count_nonzero(m - np.diag(np.diagonal(m))) == 0:
        return gtsam.noiseModel.Diagonal.Variances(np.diagonal(m).copy())
    return gtsam.noiseModel.Gaussian.Covariance(m)


def target_key(ctx: FactorContext, target: str, target_kind: str, stamp_ns: int) -> int:
    """Key of the observed thing: a robot's pose at `stamp_ns` or a landmark."""
    if target_kind == "landmark":
        return ctx.observed_landmark_key(target, stamp_ns)
    return ctx.pose_key(target, stamp_ns)
