"""Edge-Pawn training scenes (datasets.scenarios.dmls_detector_scenes, edge_pawn=True). The shipped
model on the paper's poses, the FOV-edge ones included, is checked once, in test_dmls_detector_model.py.

The edge recipe must put the Pawn across the left or right image border with its box the visible
part (as the renderer gives), use seeds no other block uses, and leave the default recipe (what the
held-out EVAL_SEEDS render) alone.
"""

from __future__ import annotations

import sys

import numpy as np
import pytest

from fleetloc.datasets.scenarios.dmls_detector_scenes import (EDGE_TRAIN_SEEDS, EVAL_SEEDS, TRAIN_SEEDS,
                                                              make_scene)

N_SCENES = 24


def _pawn(scene):
    return next((b for b in scene.boxes if b.label == "pawn"), None)


def test_edge_seeds_inside_training_seeds_and_away_from_held_out_ones():
    assert EDGE_TRAIN_SEEDS.start >= TRAIN_SEEDS.start and EDGE_TRAIN_SEEDS.stop <= TRAIN_SEEDS.stop
    assert EDGE_TRAIN_SEEDS.stop <= EVAL_SEEDS.start or EDGE_TRAIN_SEEDS.start >= EVAL_SEEDS.stop
    # the shipped model's ordinary training + validation block (10000..13200) stays below them
    assert EDGE_TRAIN_SEEDS.start > TRAIN_SEEDS.start + 3000 + 200


def test_edge_scenes_cut_the_pawn_at_an_image_border_with_its_visible_box():
    width, height = 320, 240
    touching, present = 0, 0
    for seed in EDGE_TRAIN_SEEDS[:N_SCENES]:
        scene = make_scene(seed, width=width, height=height, edge_pawn=True)
        box = _pawn(scene)
        if box is None:
            continue  # a Pawn entirely outside the view (or no free spot): no box, nothing demanded
        present += 1
        mask = scene.render.mask("pawn/")
        ys, xs = np.nonzero(mask)
        # the box is exactly the visible pixels' extent (continuous edges), inside the image
        assert (box.x_min, box.x_max) == (xs.min(), xs.max() + 1.0)
        assert (box.y_min, box.y_max) == (ys.min(), ys.max() + 1.0)
        assert 0.0 <= box.x_min < box.x_max <= width
        touching += box.x_min == 0.0 or box.x_max == width
    assert present >= 0.8 * N_SCENES
    # most straddle the border (u ~ U(-0.05, ...) rad keeps a few just inside it)
    assert touching >= 0.6 * present, (touching, present)


def test_default_recipe_is_not_the_edge_one():
    """edge_pawn=False is the default recipe; the same seed with edge_pawn=True differs."""
    seed = EVAL_SEEDS.start + 7
    a, b = make_scene(seed), make_scene(seed, edge_pawn=False)
    np.testing.assert_array_equal(a.image, b.image)
    assert a.boxes == b.boxes
    c = make_scene(seed, edge_pawn=True)
    assert not np.array_equal(a.image, c.image)


def test_render_set_caches_edge_scenes_apart_at_model_scale(tmp_path):
    from fleetloc.tools.train_detector import IN_H, IN_W, render_set

    seeds = range(EDGE_TRAIN_SEEDS.start, EDGE_TRAIN_SEEDS.start + 3)
    images, boxes = render_set(seeds, (320, 240), tmp_path, progress=False, edge_pawn=True)
    assert images.shape == (3, IN_H, IN_W, 3)
    names = [p.name for p in tmp_path.iterdir()]
    assert len(names) == 1 and "_edge_" in names[0]
    # boxes at model scale (half the 320x240 render), the same as the scenes' own boxes halved
    truth = [b for s in seeds for b in make_scene(s, edge_pawn=True).boxes]
    assert len(boxes) == len(truth)
    np.testing.assert_allclose(boxes[:, 2:6], [[b.x_min / 2, b.y_min / 2, b.x_max / 2, b.y_max / 2] for b in truth])
    again, _ = render_set(seeds, (320, 240), tmp_path, progress=False, edge_pawn=True)  # from the cache
    np.testing.assert_array_equal(again, images)


def test_training_refuses_ordinary_seeds_reaching_the_edge_block(monkeypatch):
    """Checked before torch is imported (torch is only in the `train` extra): blocked here."""
    import argparse

    from fleetloc.tools.train_detector import register, train

    monkeypatch.setitem(sys.modules, "torch", None)  # `import torch` raises ImportError

    parser = argparse.ArgumentParser()
    register(parser.add_subparsers())
    args = parser.parse_args(["train-detector", "--scenes", str(EDGE_TRAIN_SEEDS.start - TRAIN_SEEDS.start),
                              "--edge-scenes", "10", "--cache", ""])
    with pytest.raises(SystemExit, match="EDGE_TRAIN_SEEDS"):
        train(args)


def test_threshold_validation_pools_ordinary_and_edge_scenes():
    from fleetloc.factors.dmls.detector import DEFAULT_MODEL
    from fleetloc.tools.train_detector import validate

    ordinary, edge = range(TRAIN_SEEDS.start + 3000, TRAIN_SEEDS.start + 3003), EDGE_TRAIN_SEEDS[3000:3003]
    res = validate(DEFAULT_MODEL, [(ordinary, False), (edge, True)], [0.3, 0.9], (320, 240))
    demanded = sum(1 for s in ordinary for b in make_scene(s).boxes if b.label == "pawn" and not b.ignore)
    demanded += sum(1 for s in edge for b in make_scene(s, edge_pawn=True).boxes if b.label == "pawn" and not b.ignore)
    for t in (0.3, 0.9):
        assert res[t]["pawn"]["tp"] + res[t]["pawn"]["fn"] == demanded
    assert res[0.9]["pawn"]["tp"] <= res[0.3]["pawn"]["tp"]
