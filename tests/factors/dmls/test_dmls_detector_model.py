"""The shipped DMLS detector model on freshly rendered held-out scenes (seeds never trained on).

Stated targets (IoU >= 0.5, the model json's score threshold): pawn recall >= 0.9 and precision
>= 0.8 over a block of 30 held-out scenes (measured there: 23/23 found, 2 false boxes); the full measurement (300 scenes, every class) is
`python -m fleetloc.tools.eval_detector --scenes 300 --report DIR`.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from fleetloc.datasets.scenarios.dmls_detector_scenes import EVAL_SEEDS, TRAIN_SEEDS, make_scene
from fleetloc.factors.dmls.detector import DEFAULT_MODEL, LABELS, OnnxDetector, default_detector
from fleetloc.factors.dmls.detector_eval import ClassTally, match_image
from fleetloc.tools.eval_detector import eval_seeds

PAWN_RECALL_MIN = 0.9
PAWN_PRECISION_MIN = 0.8
#: of 16 poses each, at the model json's threshold (measured: see the model json's evaluation.paper_poses)
PAPER_MIN_DETECTED = {"1": 16, "2": 16, "4": 16}
#: a block of held-out seeds other than the report's first 300 (block 0 of 300)
TEST_SEEDS = eval_seeds(30, seed=50)


@pytest.fixture(scope="module")
def detector() -> OnnxDetector:
    return default_detector()


@pytest.fixture(scope="module")
def scenes() -> list:
    return [make_scene(seed) for seed in TEST_SEEDS]


def test_shipped_model_metadata_matches_the_interface(detector):
    meta = json.loads(DEFAULT_MODEL.with_suffix(".json").read_text())
    assert tuple(meta["labels"]) == LABELS
    assert sorted(detector.labels.values()) == sorted(LABELS)
    assert detector.layout.kind == meta["layout"] == "ssd"
    assert tuple(detector.input_size) == tuple(meta["input_size"])
    assert DEFAULT_MODEL.stat().st_size < 5_000_000
    start, stop = meta["training"]["seeds"]
    assert set(range(start, stop)) <= set(TRAIN_SEEDS) and set(TEST_SEEDS) <= set(EVAL_SEEDS)
    assert 0.0 < detector.score_threshold < 1.0


def test_pawn_recall_and_precision_on_held_out_renders(detector, scenes):
    tallies: dict[str, ClassTally] = {}
    n_pawns = 0
    for scene in scenes:
        n_pawns += sum(1 for b in scene.boxes if b.label == "pawn" and not b.ignore)
        match_image(detector.detect(scene.image), scene.boxes, LABELS, tallies)
    pawn = tallies["pawn"]
    assert n_pawns >= 15, "the block should hold enough visible Pawns to measure recall"
    assert pawn.recall >= PAWN_RECALL_MIN, pawn.summary()
    assert pawn.precision >= PAWN_PRECISION_MIN, pawn.summary()
    # the box edges that feed the costmap region of search: a few pixels of a 320 px image
    assert np.mean(np.abs(pawn.dx_min_px)) < 6.0 and np.mean(np.abs(pawn.dx_max_px)) < 6.0


def test_larger_image_gives_the_same_boxes_scaled(detector, scenes):
    """Any image size works: the model sees it shrunk to its input, boxes come back in image pixels."""
    small = next(s for s in scenes if any(b.label == "pawn" and b.visible_px > 2000 for b in s.boxes))
    seed = small.seed
    big = make_scene(seed, width=640, height=480)
    a = [d for d in detector.detect(small.image) if d.label == "pawn"]
    b = [d for d in detector.detect(big.image) if d.label == "pawn"]
    assert len(a) == len(b) == 1
    assert b[0].iou((2 * a[0].x_min, 2 * a[0].y_min, 2 * a[0].x_max, 2 * a[0].y_max)) > 0.8


def test_paper_scenario_poses_edges_included_and_hidden_pawn_not_found(detector):
    """The paper's Scenario 1/2 poses (the DMLS found all 16 of each, the FOV-edge ones included, with
    no wrong box), Scenario 4's, 3.1/3.2, and 3.3 (Pawn hidden behind the adversary: a pawn box there
    could only be wrong, so none at all). The one place these poses are rendered (about 4 s)."""
    from fleetloc.tools.eval_detector import paper_poses

    poses = paper_poses(DEFAULT_MODEL, detector.score_threshold)
    assert poses["3.3"]["pawn_visible"] == 0 and poses["3.3"]["wrong"] == 0 and poses["3.3"]["detected"] == 0
    assert poses["3.1"]["detected"] == poses["3.2"]["detected"] == 1
    for scenario in ("1", "2", "4"):
        assert poses[scenario]["poses"] == 16, (scenario, poses[scenario])
        assert poses[scenario]["detected"] >= PAPER_MIN_DETECTED[scenario], (scenario, poses[scenario])
    assert poses["1"]["wrong"] == 0 and poses["2"]["wrong"] == 0, poses
