"""Camera projection and the ray-casting renderer against hand-worked geometry."""

import math

import numpy as np
import pytest

from fleetloc.datasets.scene import robots
from fleetloc.datasets.scene.camera import Camera
from fleetloc.datasets.scene.world import Box, Material, Sphere, World
from fleetloc.factors.errors import ValidationError

GREY = Material((0.6, 0.6, 0.6))


def test_projection_matches_pinhole_formula_level_camera():
    cam = Camera(320, 240, 300.0, 310.0, 160.5, 119.0, x=1.0, y=2.0, z=0.4, yaw=0.0)
    # 2 m ahead (+x), 0.3 m to the left (+y), 0.1 m above the camera
    uv, depth = cam.project(np.array([[3.0, 2.3, 0.5]]))
    assert depth[0] == pytest.approx(2.0)
    assert uv[0, 0] == pytest.approx(160.5 - 300.0 * 0.3 / 2.0)
    assert uv[0, 1] == pytest.approx(119.0 - 310.0 * 0.1 / 2.0)


def test_projection_yaw_pitch_and_ray_consistency():
    yaw, pitch = math.pi / 2, 0.3
    cam = Camera.from_hfov(640, 480, 70.0, x=0.5, y=-1.0, z=1.2, yaw=yaw, pitch=pitch)
    forward = np.array([math.cos(pitch) * math.cos(yaw), math.cos(pitch) * math.sin(yaw), -math.sin(pitch)])
    on_axis = cam.position + 2.5 * forward
    uv, depth = cam.project(on_axis[None])
    assert uv[0] == pytest.approx([cam.cx, cam.cy])
    assert depth[0] == pytest.approx(2.5)
    # a point to the camera's right (world +x when facing +y) projects right of centre
    uv_r, _ = cam.project((on_axis + np.array([0.2, 0.0, 0.0]))[None])
    assert uv_r[0, 0] == pytest.approx(cam.cx + cam.fx * 0.2 / 2.5)
    # the ray through a projected pixel passes through the point
    p = np.array([1.0, 1.5, 0.2])
    (u, v), d = cam.project(p[None])[0][0], cam.project(p[None])[1][0]
    o, ray = cam.ray(u, v)
    t = np.dot(p - o, ray)
    assert np.linalg.norm(o + t * ray - p) < 1e-9
    assert np.dot(ray, forward) * t == pytest.approx(d)
    uv_b, d_b = cam.project((cam.position - forward)[None])
    assert d_b[0] < 0 and np.all(np.isnan(uv_b))


def test_box_bbox_matches_projected_corners():
    cam = Camera.from_hfov(320, 240, 60.0, x=0.0, y=0.0, z=0.5, yaw=0.1, pitch=0.15)
    box = Box("box", 2.0, 0.3, 0.7, 0.4, 0.3, 0.35, GREY)
    r = cam.render(World((box,)))
    uv, _ = cam.project(box.corners())
    x0, y0, x1, y1 = r.bbox("box")
    assert abs(x0 - uv[:, 0].min()) <= 1 and abs(x1 - uv[:, 0].max()) <= 1
    assert abs(y0 - uv[:, 1].min()) <= 1 and abs(y1 - uv[:, 1].max()) <= 1
    assert r.bbox("nothing") is None


def test_depth_of_fronto_parallel_face():
    cam = Camera.from_hfov(320, 240, 60.0, x=0.0, y=0.0, z=0.15, yaw=0.0)
    box = Box("wall", 2.2, 0.0, 0.0, 0.4, 1.0, 0.5, GREY)   # face towards the camera at x = 2.0
    r = cam.render(World((box,)))
    m = r.mask("wall")
    assert m.sum() > 1000
    np.testing.assert_allclose(r.depth[m], 2.0, atol=1e-9)
    assert r.depth[int(cam.cy), int(cam.cx)] == pytest.approx(2.0)
    assert np.all(np.isinf(r.depth[0]))              # sky above the box at the top row


def test_shading_scales_with_light_and_emissive_does_not():
    cam = Camera.from_hfov(320, 240, 60.0, x=0.0, y=0.0, z=0.5, yaw=0.0, pitch=0.2)
    scene = World((Box("box", 2.0, 0.0, 0.5, 0.4, 0.4, 0.4, GREY),)).with_objects(robots.led_robot("led", (2.0, -0.6, 0.0)))
    bright, dim = cam.render(scene), cam.render(scene.with_light(0.4))
    m = bright.mask("box")
    ratio = dim.image[m].astype(float).mean() / bright.image[m].astype(float).mean()
    assert ratio == pytest.approx(0.4, abs=0.02)
    assert dim.image[bright.floor_mask].mean() < bright.image[bright.floor_mask].mean()
    led = bright.mask("led/led")
    assert led.sum() > 5
    np.testing.assert_array_equal(dim.image[led], bright.image[led])


def test_hard_shadow_under_a_sphere():
    cam = Camera.from_hfov(320, 240, 60.0, x=0.0, y=0.0, z=1.0, yaw=0.0, pitch=0.45)
    scene = World((Sphere("ball", 2.0, 0.0, 0.3, 0.1, GREY),), light_dir=(0.0, 0.0, -1.0))
    (u_in, v_in), (u_out, v_out) = cam.project(np.array([[2.0, 0.0, 0.0], [2.0, 0.5, 0.0]]))[0]
    with_s, without = cam.render(scene), cam.render(scene.__class__(scene.objects, light_dir=(0, 0, -1), shadows=False))
    under = with_s.image[int(round(v_in)), int(round(u_in))].astype(int)
    away = with_s.image[int(round(v_out)), int(round(u_out))].astype(int)
    assert with_s.object_index[int(round(v_in)), int(round(u_in))] == -1
    assert np.all(under < away - 40)
    assert np.all(np.abs(without.image[int(round(v_in)), int(round(u_in))].astype(int) - away) <= 1)


def test_face_texture_orientation():
    tex = np.zeros((10, 20, 3), np.uint8)
    tex[:, :10] = (255, 0, 0)      # left half red, right half green, seen facing the face
    tex[:, 10:] = (0, 255, 0)
    cam = Camera.from_hfov(320, 240, 60.0, x=0.0, y=0.0, z=0.2, yaw=0.0)
    box = Box("b", 1.5, 0.0, math.pi, 0.3, 0.6, 0.4, GREY, face_textures={"front": tex})  # front faces the camera
    r = cam.render(World((box,), shadows=False))
    x0, y0, x1, y1 = r.bbox("b")
    row = (y0 + y1) // 2
    left, right = r.image[row, x0 + 3], r.image[row, x1 - 3]
    assert left[0] > 100 and left[1] == 0 and right[1] > 100 and right[0] == 0


def test_render_is_deterministic_for_a_seed():
    cam = Camera.from_hfov(160, 120, 60.0, x=0.0, y=0.0, z=0.5, yaw=0.0, pitch=0.2)
    world = World(robots.clutter(np.random.default_rng(5), 6, (1.0, -1.0, 3.0, 1.0)))
    a = cam.render(world, rng=np.random.default_rng(7), pixel_noise_sigma=3.0)
    b = cam.render(world, rng=np.random.default_rng(7), pixel_noise_sigma=3.0)
    c = cam.render(world, rng=np.random.default_rng(8), pixel_noise_sigma=3.0)
    np.testing.assert_array_equal(a.image, b.image)
    np.testing.assert_array_equal(a.object_index, b.object_index)
    assert np.any(a.image != c.image)


def test_bad_input_is_named():
    cam = Camera.from_hfov(64, 48, 60.0, x=0.0, y=0.0, z=0.5, yaw=0.0)
    with pytest.raises(ValidationError, match="rng"):
        cam.render(World(), pixel_noise_sigma=1.0)
    with pytest.raises(ValidationError, match="height"):
        Box("b", 0, 0, 0, 1, 1, -1, GREY)
    with pytest.raises(ValidationError, match="unique"):
        World((Box("b", 0, 0, 0, 1, 1, 1, GREY), Box("b", 1, 0, 0, 1, 1, 1, GREY)))
    with pytest.raises(ValidationError, match="texture"):
        Material((0.5, 0.5, 0.5), texture=np.zeros((4, 4), np.uint8))


def test_floor_texture_tiles_and_looking_at():
    tex = np.zeros((2, 2, 3), np.uint8)
    tex[0, 0] = tex[1, 1] = 200          # checker: u along world +x, v along world -y, 1 m per repeat
    world = World(floor_texture=tex, floor_tile_m=1.0, shadows=False)
    cam = Camera.looking_at(320, 240, 80.0, eye=(0.0, 0.0, 2.0), target=(2.0, 0.0, 0.0))
    assert cam.project(np.array([[2.0, 0.0, 0.0]]))[0][0] == pytest.approx([cam.cx, cam.cy])
    r = cam.render(world)
    pts = np.array([[1.25, -0.25, 0.0], [2.25, -0.25, 0.0], [1.75, -0.25, 0.0], [1.25, 0.75, 0.0]])
    (a, b, c, d), _ = cam.project(pts)
    px = [r.image[int(round(p[1])), int(round(p[0]))].astype(int) for p in (a, b, c, d)]
    np.testing.assert_array_equal(px[0], px[1])            # one tile apart along x: same texel
    np.testing.assert_array_equal(px[0], px[3])            # one tile apart along y: same texel
    assert px[0][0] > px[2][0] + 50                         # neighbouring texel differs


def test_material_texture_replaces_albedo_on_cylinder_and_sphere():
    from fleetloc.datasets.scene.world import Cylinder
    green = np.zeros((4, 8, 3), np.uint8)
    green[..., 1] = 220
    mat = Material((0.9, 0.0, 0.0), texture=green)
    world = World((Cylinder("cyl", 1.5, 0.3, 0.1, 0.3, mat), Sphere("ball", 1.5, -0.3, 0.2, 0.1, mat)))
    r = Camera.from_hfov(160, 120, 60.0, x=0.0, y=0.0, z=0.2, yaw=0.0).render(world)
    for name in ("cyl", "ball"):
        px = r.image[r.mask(name)].astype(int)
        assert len(px) > 20 and np.all(px[:, 0] == 0) and np.all(px[:, 1] > 0)


def test_camera_on_robot_and_near_objects():
    cam = Camera.on_robot(160, 120, 60.0, (1.0, 2.0, math.pi / 2), height_m=0.3, forward_m=0.2, pitch=0.1)
    assert (cam.x, cam.y, cam.z, cam.yaw, cam.pitch) == pytest.approx((1.0, 2.2, 0.3, math.pi / 2, 0.1))
    # a wall passing beside and behind the camera (corners behind it) still renders where visible,
    # and a box enclosing the camera is not seen from inside
    wall = robots.wall("wall", 0.8, 0.0, 0.8, 5.0)
    around = Box("around", 1.0, 2.2, 0.0, 0.1, 0.1, 0.5, GREY)
    r = cam.render(World((wall, around)))
    assert r.mask("wall").any() and not r.mask("around").any()
    assert r.mask("wall")[:, : cam.width // 3].any() and not r.mask("wall")[:, -cam.width // 3:].any()


def test_supersampling_keeps_centre_rays_and_blends_edges():
    cam = Camera.from_hfov(160, 120, 60.0, x=0.0, y=0.0, z=0.3, yaw=0.0, pitch=0.1)
    world = World((Box("box", 2.0, 0.0, 0.4, 0.5, 0.4, 0.4, Material((1.0, 0.0, 0.0))),), shadows=False)
    one, three = cam.render(world), cam.render(world, supersample=3)
    assert np.mean(one.object_index == three.object_index) > 0.999
    both = np.isfinite(one.depth) & (one.object_index == three.object_index)
    np.testing.assert_allclose(three.depth[both], one.depth[both], rtol=1e-9)
    assert len(np.unique(three.image[..., 1])) > len(np.unique(one.image[..., 1]))   # mixed edge pixels
    with pytest.raises(ValidationError, match="supersample"):
        cam.render(world, supersample=2)
