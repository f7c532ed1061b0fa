"""Shape descriptors, hue statistics and eigenspaces against hand-computed values."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from fleetloc.factors.errors import ValidationError
from fleetloc.factors.stereo.descriptors import circular_hue_stats, hue_offset, shape_vector
from fleetloc.factors.stereo.eigenspace import Eigenspace, leave_one_out_distances, nearest_distances, normalised_vector

H, W = 200, 300


def _square(side: int) -> np.ndarray:
    m = np.zeros((H, W), bool)
    m[50:50 + side, 100:100 + side] = True
    return m


def test_square_descriptors_are_the_hand_values():
    sv = shape_vector(_square(40))
    # area ratio: 1600 px of 60000; contour polygon through the boundary pixel centres is a
    # 39 x 39 square: P = 4 * 39, A = 39^2, Heywood = P / (2 sqrt(pi A)) = 2 / sqrt(pi)
    assert sv[0] == pytest.approx(100 * 1600 / 60000)
    assert sv[1] == pytest.approx(2 / math.sqrt(math.pi), rel=1e-9)
    assert sv[2] == pytest.approx(1.0)


def test_rectangle_circularity_and_aspect():
    m = np.zeros((H, W), bool)
    m[20:40, 10:50] = True  # 40 wide, 20 high
    sv = shape_vector(m)
    assert sv[2] == pytest.approx(2.0)
    assert sv[1] == pytest.approx(2 * (39 + 19) / (2 * math.sqrt(math.pi * 39 * 19)), rel=1e-9)


def test_disc_descriptors_are_near_the_ideal_ones():
    m = np.zeros((H, W), np.uint8)
    cv2.circle(m, (150, 100), 50, 1, -1)
    sv = shape_vector(m.astype(bool))
    assert sv[0] == pytest.approx(100 * math.pi * 50**2 / (H * W), rel=0.01)
    # ideal 1; the 8-connected boundary polygon of a digital disc is a little longer than the circle
    assert 1.0 <= sv[1] < 1.07
    assert sv[1] < shape_vector(_square(80))[1]
    assert sv[2] == pytest.approx(1.0)


def test_empty_mask_is_refused():
    with pytest.raises(ValidationError):
        shape_vector(np.zeros((10, 10), bool))


def test_hue_statistics_are_circular():
    mean, std = circular_hue_stats(np.array([178, 179, 1, 2]))  # red on both sides of 0/180
    assert min(mean, 180 - mean) < 0.01
    assert 1.0 < std < 2.0
    assert np.allclose(hue_offset(np.array([178, 2]), mean), [88, 92], atol=0.01)


def test_pca_round_trip():
    rng = np.random.default_rng(3)
    basis = np.linalg.qr(rng.normal(size=(64, 4)))[0].T           # 4 orthonormal directions in R^64
    data = rng.normal(size=(12, 4)) @ basis + rng.normal(size=64)  # 12 vectors in a 4-D affine span
    es = Eigenspace.fit(data, 4)
    assert np.allclose(es.basis @ es.basis.T, np.eye(4), atol=1e-10)
    coords = es.project(data)
    assert np.allclose(es.reconstruct(coords), data, atol=1e-10)
    assert np.allclose(es.project(es.mean), 0.0)
    # a vector off the span loses exactly its orthogonal part
    off = data[0] + 0.5 * np.linalg.qr(np.column_stack([basis.T, rng.normal(size=64)]))[0][:, 4]
    assert np.linalg.norm(es.reconstruct(es.project(off)) - data[0]) == pytest.approx(0.0, abs=1e-10)
    assert np.all(np.diff(es.eigenvalues) <= 0)
    with pytest.raises(ValidationError):
        Eigenspace.fit(data, 12)


def test_normalised_vector_cancels_brightness_and_keeps_aspect():
    chan = np.random.default_rng(0).uniform(50, 200, (H, W))
    m = _square(40)
    v = normalised_vector(chan, m, 16)
    assert np.linalg.norm(v) == pytest.approx(1.0)
    assert np.allclose(normalised_vector(2.5 * chan, m, 16), v)
    wide, tall = np.zeros((H, W), bool), np.zeros((H, W), bool)
    wide[10:30, 10:50], tall[10:50, 10:30] = True, True
    ones = np.ones((H, W))
    assert np.linalg.norm(normalised_vector(ones, wide, 16) - normalised_vector(ones, tall, 16)) > 0.5


def test_nearest_and_leave_one_out_distances():
    db = np.array([[0.0, 0.0], [3.0, 4.0], [0.0, 1.0]])
    assert nearest_distances(np.array([3.0, 0.0]), db)[0] == pytest.approx(3.0)
    assert np.allclose(leave_one_out_distances(db), [1.0, math.sqrt(9 + 9), 1.0])
