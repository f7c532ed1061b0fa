"""Training targets and augmentation of tools/train_detector.py (numpy only: torch is not needed here)."""

from __future__ import annotations

import numpy as np
import pytest

from fleetloc.tools.train_detector import IN_H, IN_W, OUT_H, OUT_W, STRIDE, augment, lr_factor, targets


def test_heatmap_peak_regression_box_and_ignore_region():
    boxes = np.array([[0, 0, 40.0, 20.0, 80.0, 60.0, 0.0],      # pawn, centre (60, 40) -> cell (10, 15)
                      [0, 2, 100.0, 80.0, 120.0, 100.0, 1.0]], np.float32)  # ignored dock
    heat, hw, reg, rw = targets(boxes)
    assert heat.shape == (3, OUT_H, OUT_W)
    i, j = np.unravel_index(np.argmax(heat[0]), heat[0].shape)
    assert (i, j) == (40 // STRIDE, 60 // STRIDE) and heat[0, i, j] == 1.0
    assert np.count_nonzero(heat[0] == 1.0) == 1 and heat[1].max() == 0.0 and heat[2].max() == 0.0
    np.testing.assert_array_equal(reg[:, i, j], [40, 20, 80, 60])
    assert rw[i, j] == 1.0 and rw[0, 0] == 0.0
    # the ignored dock: no heat demanded either way inside its box, full weight elsewhere
    assert hw[2, 80 // STRIDE:100 // STRIDE, 100 // STRIDE:120 // STRIDE].max() == 0.0
    assert hw[2, 0, 0] == 1.0 and hw[0].min() == 1.0


def test_augment_keeps_boxes_on_the_same_pixels():
    rng = np.random.default_rng(3)
    img = np.zeros((IN_H, IN_W, 3), np.uint8)
    img[30:70, 20:60] = 255  # a white square, box (20, 30, 60, 70)
    boxes = np.array([[0, 0, 20.0, 30.0, 60.0, 70.0, 0.0]], np.float32)
    for _ in range(20):
        out, b = augment(rng, img, boxes)
        assert out.shape == img.shape and out.dtype == np.uint8
        if len(b) == 0 or b[0, 6]:
            continue  # cropped out, or left too small to demand
        x0, y0, x1, y1 = b[0, 2:6]
        bright = out.max(axis=2) > 128
        inside = bright[int(y0) + 1:int(y1) - 1, int(x0) + 1:int(x1) - 1]
        assert inside.mean() > 0.9  # the box still covers the square after zoom / flip
        assert bright.sum() <= 1.2 * (x1 - x0 + 2) * (y1 - y0 + 2)


def test_lr_schedule_warms_up_then_decays():
    assert lr_factor(0.0) == pytest.approx(0.02)
    assert lr_factor(0.05) == pytest.approx(1.0)
    assert lr_factor(1.0) == pytest.approx(0.02)
    xs = np.linspace(0.05, 1.0, 50)
    assert np.all(np.diff([lr_factor(x) for x in xs]) <= 1e-12)
