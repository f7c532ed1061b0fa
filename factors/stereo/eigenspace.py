"""PCA eigenspaces of scale- and brightness-normalised object images (seed 001, eqs. (1), (2)).

An object's channel image (hue or saturation) inside its bounding box, centred in a square (so the
aspect ratio is kept), is resized to `size x size` (scale normalisation), its background pixels are set to 0, and the vector is divided by its
Euclidean norm (brightness normalisation: a uniform gain on the channel cancels). With the mean
vector A and the K x N matrix E of the K leading eigenvectors of the learning set,
    h = E (H - A)                       (projection, eq. (1)/(2))
    H ~ A + E^T h                       (reconstruction; exact for vectors in the span)
Eigenvectors come from the SVD of the centred data matrix (numpy.linalg.svd), which gives the
eigenvectors of the covariance without forming the N x N matrix.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy.spatial.distance import cdist

from fleetloc.factors.errors import ValidationError


def normalised_vector(channel: np.ndarray, mask: np.ndarray, size: int) -> np.ndarray:
    """The unit-norm N = size^2 vector of `channel` over `mask`'s bounding box (0 off the mask)."""
    mask = np.asarray(mask, dtype=bool)
    ys, xs = np.nonzero(mask)
    if len(ys) == 0:
        raise ValidationError("mask", 0, "has no object pixels")
    y0, y1, x0, x1 = ys.min(), ys.max() + 1, xs.min(), xs.max() + 1
    crop = np.where(mask[y0:y1, x0:x1], np.asarray(channel, dtype=np.float32)[y0:y1, x0:x1], 0.0)
    h, w = crop.shape
    side = max(h, w)  # centre the box in a square first: scale normalisation keeps the aspect ratio
    square = np.zeros((side, side), dtype=np.float32)
    square[(side - h) // 2:(side - h) // 2 + h, (side - w) // 2:(side - w) // 2 + w] = crop
    patch = cv2.resize(square, (size, size), interpolation=cv2.INTER_AREA).ravel()
    norm = float(np.linalg.norm(patch))
    if norm <= 0.0:
        raise ValidationError("channel", 0.0, "is zero over the whole object: nothing to normalise")
    return (patch / norm).astype(float)


@dataclass(frozen=True)
class Eigenspace:
    """mean (N,), basis (K, N) with orthonormal rows, eigenvalues (K,) of the learning covariance."""

    mean: np.ndarray
    basis: np.ndarray
    eigenvalues: np.ndarray

    @classmethod
    def fit(cls, vectors: np.ndarray, k: int) -> "Eigenspace":
        """The K-dimensional eigenspace of P learning vectors (P x N); K <= P - 1."""
        x = np.asarray(vectors, dtype=float)
        if x.ndim != 2 or x.shape[0] < 2:
            raise ValidationError("vectors", x.shape, "need at least two learning vectors (P x N)")
        if not 1 <= k <= x.shape[0] - 1:
            raise ValidationError("k", k, f"must be in [1, P-1] = [1, {x.shape[0] - 1}]")
        mean = x.mean(axis=0)
        _, sv, vt = np.linalg.svd(x - mean, full_matrices=False)
        return cls(mean, vt[:k].copy(), sv[:k] ** 2 / (x.shape[0] - 1))

    @property
    def k(self) -> int:
        return int(self.basis.shape[0])

    def project(self, vectors: np.ndarray) -> np.ndarray:
        """h = E (H - A) for one (N,) or many (M, N) vectors."""
        v = np.asarray(vectors, dtype=float)
        if v.shape[-1] != self.mean.shape[0]:
            raise ValidationError("vectors", v.shape, f"must have N = {self.mean.shape[0]} entries")
        return (v - self.mean) @ self.basis.T

    def reconstruct(self, coords: np.ndarray) -> np.ndarray:
        """A + E^T h."""
        return self.mean + np.asarray(coords, dtype=float) @ self.basis


def nearest_distances(queries: np.ndarray, database: np.ndarray) -> np.ndarray:
    """min_i |q - d_i| for each query row against the database rows (the tests of eqs. (3)-(5))."""
    return cdist(np.atleast_2d(queries), np.atleast_2d(database)).min(axis=1)


def leave_one_out_distances(database: np.ndarray) -> np.ndarray:
    """For each row, the distance to its nearest *other* row: how far a new view of the learnt object
    can be from the database while still being one of the learnt views."""
    dist = cdist(np.atleast_2d(database), np.atleast_2d(database))
    np.fill_diagonal(dist, np.inf)
    return dist.min(axis=1)
