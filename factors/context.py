"""What a kind's pure `to_factors` function needs from the graph: keys and the robust wrapper.

The estimator implements this protocol; factors never allocate keys themselves (docs/architecture.md §5).
"""

from __future__ import annotations

import functools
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
        copy of it that the graph makes for this measurement (a surveyed landmark, docs/architecture.md §5.7)."""

    def robust(self, noise: gtsam.noiseModel.Base) -> gtsam.noiseModel.Base:
        """Wrap an inter-robot / landmark noise model in the configured robust kernel."""


def gaussian(cov: np.ndarray | tuple) -> gtsam.noiseModel.Base:
    """A Gaussian noise model from a covariance (SPD already checked by the observation)."""
    m = np.asarray(cov, dtype=float)
    diagonal = np.diagonal(m)
    # no nonzero entry off the diagonal (counted as all nonzeros less the diagonal's: two C calls)
    if np.count_nonzero(m) == np.count_nonzero(diagonal):
        return gtsam.noiseModel.Diagonal.Variances(diagonal.copy())
    return gtsam.noiseModel.Gaussian.Covariance(m)


@functools.lru_cache(maxsize=1024)
def diagonal_sigmas(*sigmas: float) -> gtsam.noiseModel.Base:
    """Diagonal.Sigmas of the given standard deviations, one shared model per distinct tuple (noise
    models are immutable; a sensor sends the same few sigmas with every measurement)."""
    return gtsam.noiseModel.Diagonal.Sigmas(np.array(sigmas, dtype=float))


def target_key(ctx: FactorContext, target: str, target_kind: str, stamp_ns: int) -> int:
    """Key of the observed thing: a robot's pose at `stamp_ns` or a landmark."""
    if target_kind == "landmark":
        return ctx.observed_landmark_key(target, stamp_ns)
    return ctx.pose_key(target, stamp_ns)
