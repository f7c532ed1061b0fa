"""The front-end on rendered pairs (datasets.scene): accuracy noise-free, learning, and bad input."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from fleetloc.datasets.scene.world import World
from fleetloc.datasets.scenarios import stereo as sc
from fleetloc.factors.stereo.frontend import StereoFrontend
from fleetloc.factors.stereo.localization import LocalizationConfig, Localized, StereoPairError
from fleetloc.factors.stereo.model import LearningConfig, ModelFileError, learn_model, load_model, save_model
from fleetloc.factors.stereo.recognition import recognise
from fleetloc.factors.stereo.sgbm import localize_sgbm

import fleetloc.factors.stereo as stereo_pkg

DEFAULT_MODEL = Path(stereo_pkg.__file__).parent / "models" / "small_robot_red"
HEAD = sc.StereoHead()


@pytest.fixture(scope="module")
def model():
    return load_model(DEFAULT_MODEL)


def _frontend(model, head=HEAD):
    return StereoFrontend(model, head.calibration(), config=LocalizationConfig(robot_radius_m=0.05))


@pytest.mark.parametrize("xyt", [(0.9, 0.15, 0.3), (1.7, -0.3, -2.0)])
def test_noise_free_rendered_pair_localizes_within_a_centimetre(model, xyt):
    left, right = sc.render_pair(HEAD, World(objects=sc.robot("r0", xyt)), None, 0.0)
    res = _frontend(model).process(0, left.image, right.image)
    assert [name for name, _ in res.named] == ["R0"]
    assert math.dist(res.named[0][1].xy_m, xyt[:2]) < 0.01
    (obs,) = res.observations
    assert obs.target == "R0" and obs.robot == "supervisor" and obs.xy_m == res.named[0][1].xy_m
    alt = localize_sgbm(left.image, right.image, res.named[0][1].left, HEAD.calibration())  # the ablation
    assert isinstance(alt, Localized) and math.dist(alt.xy_m, xyt[:2]) < 0.02


def test_three_robots_are_named_once_and_keep_their_names(model):
    fe = _frontend(model)
    start = {"a": (0.9, 0.2), "b": (1.3, -0.05), "c": (1.6, -0.3)}
    names = {}
    rng = np.random.default_rng(0)
    for k in range(3):
        pos = {r: (x + 0.04 * k, y) for r, (x, y) in start.items()}
        world = World(objects=sum((sc.robot(r, (*p, 0.0)) for r, p in pos.items()), ()))
        left, right = sc.render_pair(HEAD, world, rng, 2.0)
        res = fe.process(k, left.image, right.image)
        assert len(res.named) == 3
        for name, loc in res.named:
            near = min(pos, key=lambda r: math.dist(pos[r], loc.xy_m))
            assert math.dist(pos[near], loc.xy_m) < 0.02
            assert names.setdefault(near, name) == name
    assert sorted(names.values()) == ["R0", "R1", "R2"]


def test_learning_recognises_the_robot_and_not_a_same_colour_post(tmp_path):
    head = replace(HEAD, width=320, height=240)
    rng = np.random.default_rng(4)
    images, backgrounds = sc.learning_set(head, rng, n=10, pixel_sigma=2.0, n_background=4)
    m = learn_model(images, backgrounds, LearningConfig(k=5))
    assert 0 <= m.hue_mean < 8 or m.hue_mean > 172  # red
    assert m.t_sdf > 0 and m.t_hue > 0 and m.t_satur > 0 and m.hue_space.k == 5
    save_model(m, tmp_path / "m")
    m2 = load_model(tmp_path / "m.npz")
    assert np.allclose(m2.hue_coords, m.hue_coords) and m2.t_sdf == m.t_sdf
    post = sc.same_colour_distractors(rng, (1.0, 0.2, 1.0001, 0.2001))[2]
    world = World(objects=sc.robot("r0", (1.2, -0.15, 0.0)) + (post,))
    left = head.rig().left.render(world, rng=rng, pixel_noise_sigma=2.0)
    dets = recognise(left.image, m2)
    assert len(dets) == 1
    assert (dets[0].full_mask(left.image.shape[:2]) & left.mask("r0")).sum() > 0.8 * left.mask("r0").sum()


def test_empty_or_missing_model_files_are_refused(tmp_path, model):
    with pytest.raises(ModelFileError, match="missing or empty"):
        load_model(tmp_path / "nothing")
    (tmp_path / "e.npz").write_bytes(b"")
    (tmp_path / "e.json").write_text("{}")
    with pytest.raises(ModelFileError, match="missing or empty"):
        load_model(tmp_path / "e")
    save_model(model, tmp_path / "m")
    np.savez(tmp_path / "m.npz", shape_vectors=np.zeros((0, 3)))
    with pytest.raises(ModelFileError, match="lacks"):
        load_model(tmp_path / "m")


def test_unrectified_or_mismatched_pairs_raise(model):
    rng = np.random.default_rng(2)
    left, right = sc.render_pair(HEAD, World(objects=sc.robot("r0", (1.1, 0.0, 0.0))), rng, 2.0)
    fe = _frontend(model)
    shifted = np.roll(right.image, 6, axis=0)  # right camera 6 rows off: not rectified
    with pytest.raises(StereoPairError, match="not rectified"):
        fe.process(0, left.image, shifted)
    with pytest.raises(StereoPairError, match="mismatched"):
        fe.process(0, left.image, right.image[:-2])
    small = replace(HEAD, width=320, height=240)
    l2, r2 = sc.render_pair(small, World(objects=sc.robot("r0", (1.1, 0.0, 0.0))), rng, 2.0)
    with pytest.raises(StereoPairError, match="calibration"):
        fe.process(0, l2.image, r2.image)
    # the left image paired with a right image of another moment (robot elsewhere): no wrong position
    _, other = sc.render_pair(HEAD, World(objects=sc.robot("r0", (1.5, 0.2, 0.0))), rng, 2.0)
    try:
        res = fe.process(0, left.image, other.image)
    except StereoPairError:
        return
    assert res.named == () and res.not_localized


def test_robot_at_the_image_border_is_not_localized(model):
    # forward 0.8 m, 0.43 m to the left: the right camera sees the robot cut by its left edge
    left, right = sc.render_pair(HEAD, World(objects=sc.robot("r0", (0.8, 0.43, 0.0))), None, 0.0)
    assert right.bbox("r0")[0] == 0
    res = _frontend(model).process(0, left.image, right.image)
    assert res.named == () and res.observations == ()
