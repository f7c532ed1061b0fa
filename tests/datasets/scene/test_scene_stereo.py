"""Rectified stereo pair: disparity fx * B / Z, same rows, triangulation round trip."""

import numpy as np
import pytest

from fleetloc.datasets.scene import robots
from fleetloc.datasets.scene.camera import Camera
from fleetloc.datasets.scene.stereo import StereoRig
from fleetloc.datasets.scene.world import Material, Sphere, World


def _rig():
    return StereoRig(Camera.from_hfov(320, 240, 60.0, x=0.0, y=0.0, z=0.6, yaw=0.4, pitch=0.5), baseline_m=0.12)


def test_point_disparity_equals_fx_b_over_z():
    rig = _rig()
    p = np.array([[1.0, 0.6, 0.03], [0.7, 0.1, 0.0]])
    uv_l, z_l = rig.left.project(p)
    uv_r, z_r = rig.right.project(p)
    np.testing.assert_allclose(z_l, z_r, atol=1e-12)
    np.testing.assert_allclose(uv_l[:, 1], uv_r[:, 1], atol=1e-9)
    np.testing.assert_allclose(uv_l[:, 0] - uv_r[:, 0], rig.left.fx * 0.12 / z_l, rtol=1e-12)
    back = rig.triangulate(uv_l[:, 0], uv_l[:, 1], uv_l[:, 0] - uv_r[:, 0])
    np.testing.assert_allclose(back, p, atol=1e-9)


def test_rendered_pair_disparity_of_a_ball():
    rig = _rig()
    world = World((Sphere("ball", 1.0, 0.45, 0.05, 0.05, Material((0.9, 0.1, 0.1))),)).with_objects(
        robots.small_robot("r0", (0.9, 0.2, 0.0), "green"))
    left, right = rig.render_pair(world)
    ml, mr = left.mask("ball"), right.mask("ball")
    cl = np.argwhere(ml).mean(axis=0)
    cr = np.argwhere(mr).mean(axis=0)
    z = rig.left.project(np.array([[1.0, 0.45, 0.05]]))[1][0]
    assert cl[0] == pytest.approx(cr[0], abs=0.5)                      # same row
    assert cl[1] - cr[1] == pytest.approx(rig.left.fx * 0.12 / z, abs=1.0)
    assert left.mask("r0/").any() and right.mask("r0/").any()


def test_pair_deterministic_for_a_seed():
    rig = _rig()
    world = World(robots.small_robot("r0", (0.9, 0.2, 0.0), "blue"))
    a = rig.render_pair(world, rng=np.random.default_rng(3), pixel_noise_sigma=2.0)
    b = rig.render_pair(world, rng=np.random.default_rng(3), pixel_noise_sigma=2.0)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x.image, y.image)
    assert np.any(a[0].image != a[1].image)
