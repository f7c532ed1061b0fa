"""Recall/precision matching (factors.dmls.detector_eval) on hand-made boxes, and the detector scenes."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from fleetloc.datasets.scenarios.dmls_detector_scenes import (CLASS_PREFIXES, EVAL_SEEDS, TRAIN_SEEDS,
                                                              GroundTruthBox, make_scene)
from fleetloc.factors.dmls.detector import LABELS, Detection
from fleetloc.factors.dmls.detector_eval import ClassTally, match_image


def gt(label, x0, y0, x1, y1, ignore=False):
    return GroundTruthBox(label, x0, y0, x1, y1, visible_px=100, ignore=ignore)


def test_tp_fp_fn_duplicate_and_ignore():
    truth = [gt("pawn", 10, 10, 50, 50), gt("pawn", 100, 10, 140, 50), gt("pawn", 200, 10, 204, 14, ignore=True),
             gt("adversary", 10, 100, 60, 160)]
    dets = [Detection(12, 10, 52, 50, "pawn", 0.9),      # TP on box 0 (IoU 0.905)
            Detection(11, 11, 51, 51, "pawn", 0.8),      # duplicate of box 0: FP
            Detection(200, 10, 205, 14, "pawn", 0.7),    # on the ignore box: neither
            Detection(300, 10, 340, 50, "pawn", 0.6),    # nothing there: FP
            Detection(10, 100, 60, 160, "docking_station", 0.9)]  # wrong class: FP of its class
    tallies: dict[str, ClassTally] = {}
    match_image(dets, truth, LABELS, tallies)
    pawn, adv, dock = tallies["pawn"], tallies["adversary"], tallies["docking_station"]
    assert (pawn.tp, pawn.fp, pawn.fn, pawn.ignored) == (1, 2, 1, 1)   # box 1 missed
    assert pawn.recall == 0.5 and pawn.precision == pytest.approx(1 / 3)
    assert pawn.dx_min_px == [2] and pawn.dx_max_px == [2]
    assert (adv.tp, adv.fn, adv.fp) == (0, 1, 0) and adv.precision is None
    assert (dock.tp, dock.fp) == (0, 1) and dock.recall is None


def test_iou_threshold_is_inclusive_and_strict_below():
    truth = [gt("pawn", 0, 0, 100, 100)]
    # IoU of [0,50]x[0,100] with [0,100]^2 is exactly 0.5 -> a TP; a hair less -> FP + FN
    for x1, tp in ((50.0, 1), (49.9, 0)):
        tallies: dict[str, ClassTally] = {}
        match_image([Detection(0, 0, x1, 100, "pawn", 0.9)], truth, ["pawn"], tallies)
        assert (tallies["pawn"].tp, tallies["pawn"].fp, tallies["pawn"].fn) == (tp, 1 - tp, 1 - tp)


def test_seed_ranges_are_disjoint():
    assert set(TRAIN_SEEDS).isdisjoint(EVAL_SEEDS)
    assert tuple(CLASS_PREFIXES) == LABELS


def test_scene_is_deterministic_and_boxes_come_from_the_render():
    a, b = make_scene(EVAL_SEEDS.start + 7), make_scene(EVAL_SEEDS.start + 7)
    np.testing.assert_array_equal(a.image, b.image)
    assert a.boxes == b.boxes
    h, w = a.image.shape[:2]
    for seed in range(EVAL_SEEDS.start, EVAL_SEEDS.start + 6):
        scene = make_scene(seed)
        for box in scene.boxes:
            assert box.label in LABELS
            assert 0 <= box.x_min < box.x_max <= w and 0 <= box.y_min < box.y_max <= h
            mask = scene.render.mask(CLASS_PREFIXES[box.label])
            assert mask.sum() == box.visible_px > 0
            # the box is the tight hull of the visible pixels (edges in pixel-edge coordinates)
            cols, rows = np.nonzero(mask.any(axis=0))[0], np.nonzero(mask.any(axis=1))[0]
            assert (box.x_min, box.x_max, box.y_min, box.y_max) == (cols[0], cols[-1] + 1, rows[0], rows[-1] + 1)


def test_runtime_and_eval_do_not_import_torch():
    code = ("import sys, fleetloc.factors.dmls.detector, fleetloc.factors.dmls.detector_eval, "
            "fleetloc.tools.eval_detector; assert 'torch' not in sys.modules, 'torch imported'")
    subprocess.run([sys.executable, "-c", code], check=True)
