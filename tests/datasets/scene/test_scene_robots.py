"""Robot and feature models: geometry, naming, clutter rules, bad input."""

import math

import numpy as np
import pytest

from fleetloc.datasets.scene import robots
from fleetloc.datasets.scene.world import Box, World
from fleetloc.factors.errors import ValidationError


def test_models_are_named_by_robot_and_sized():
    pose = (1.0, -0.5, 0.7)
    parts = {
        "pawn": robots.pawn("pawn", pose, qr_payload="x", qr_face="both"),
        "det": robots.detector("det", pose),
        "adv": robots.adversary("adv", pose),
        "dock": robots.docking_station("dock", pose),
        "stairs": robots.stairs("stairs", pose),
        "led": robots.led_robot("led", pose, led_height_m=0.4),
        "r0": robots.small_robot("r0", pose, "yellow"),
    }
    world = World().with_objects(*parts.values())          # names are unique across models
    for name, prims in parts.items():
        assert all(p.name.startswith(name + "/") for p in prims)
    body = parts["pawn"][0]
    assert (body.length, body.width, body.height) == robots.PAWN_SIZE_M
    assert set(body.face_textures) == {"front", "back"}
    adv = parts["adv"][0]
    assert adv.length * adv.width > body.length * body.width and adv.height > body.height
    led = [p for p in parts["led"] if p.name == "led/led"][0]
    assert led.z == pytest.approx(0.4) and led.material.emissive
    assert not robots.led_robot("off", pose, led_on=False)[2].material.emissive
    assert [s.height for s in parts["stairs"]] == pytest.approx([0.1, 0.2, 0.3])
    assert len(world.footprints(z_m=0.15)) < len(world.objects)   # low parts are not in the scan plane


def test_wall_and_qr_corners_geometry():
    w = robots.wall("w", 1.0, 1.0, 1.0, 3.0, height=0.4)
    assert (w.x, w.y, w.yaw, w.length, w.height) == pytest.approx((1.0, 2.0, math.pi / 2, 2.0, 0.4))
    c = robots.pawn_qr_corners_body("code", "front")
    side = np.linalg.norm(c[1] - c[0])
    assert side == pytest.approx(robots.PAWN_QR_SIDE_M)
    assert np.allclose(c[:, 0], robots.PAWN_SIZE_M[0] / 2)
    assert c[1, 1] > c[0, 1] and c[0, 2] > c[3, 2]           # front face: right = body +y, top higher
    back = robots.pawn_qr_corners_body("code", "back")
    assert back[1, 1] < back[0, 1] and np.allclose(back[:, 0], -robots.PAWN_SIZE_M[0] / 2)


def test_clutter_rules():
    area = (0.5, -1.0, 2.5, 1.0)
    c = robots.clutter(np.random.default_rng(4), 30, area, exclude_colours=("red", "orange"))
    assert len({o.name for o in c}) == 30
    assert all(area[0] <= o.x <= area[2] and area[1] <= o.y <= area[3] for o in c)
    banned = {robots.COLOURS["red"], robots.COLOURS["orange"]}
    assert not any(o.material.rgb in banned for o in c)
    plain = robots.clutter(np.random.default_rng(4), 30, area, exclude_colours=("red", "orange"), textured_fraction=0.0)
    assert all(a == b for a, b in zip(c, plain))
    tex = robots.clutter(np.random.default_rng(4), 30, area, textured_fraction=1.0)
    assert all(o.material.texture is not None for o in tex)


def test_bad_model_input():
    with pytest.raises(ValidationError, match="colour"):
        robots.small_robot("r", (0, 0, 0), "mauve")
    with pytest.raises(ValidationError, match="xyt"):
        robots.pawn("p", (0, 0))
    with pytest.raises(ValidationError, match="qr_face"):
        robots.pawn("p", (0, 0, 0), qr_payload="a", qr_face="top")
    with pytest.raises(ValidationError, match="end points"):
        robots.wall("w", 1, 1, 1, 1)
    with pytest.raises(ValidationError, match="area"):
        robots.clutter(np.random.default_rng(0), 3, (1, 0, 0, 1))
    with pytest.raises(ValidationError, match="face"):
        Box("b", 0, 0, 0, 1, 1, 1, robots.pawn("p", (0, 0, 0))[0].material, face_textures={"side": np.zeros((2, 2, 3), np.uint8)})


@pytest.mark.parametrize("face, yaw", [("front", math.pi), ("back", 0.0), ("left", math.pi / 2), ("right", -math.pi / 2)])
def test_face_specific_qr_codes_decode_where_predicted(face, yaw):
    """`face` (of four, each with its own code) looks at the camera, a little off axis, through sensor
    noise: its code decodes, with corners where pawn_qr_corners_body projects (measured: 0.8-0.9 px)."""
    import cv2
    from fleetloc.datasets.scene.camera import Camera
    payloads = {f: f"pawn:{f}" for f in robots.SIDE_FACES}
    pose = (0.9, 0.05, yaw)                                  # `face` looks at the camera
    cam = Camera.from_hfov(480, 360, 60.0, x=0.0, y=0.0, z=0.10, yaw=0.0)
    img = cam.render(World(robots.pawn("pawn", pose, qr_payload=payloads)), rng=np.random.default_rng(1),
                     pixel_noise_sigma=2.0).image
    text, pts, _ = cv2.QRCodeDetector().detectAndDecode(cv2.cvtColor(img, cv2.COLOR_RGB2GRAY))
    assert text == payloads[face]
    uv, _ = cam.project(robots.body_to_world(pose, robots.pawn_qr_corners_body(payloads[face], face)))
    assert np.max(np.abs(pts.reshape(4, 2) - uv)) < 3.0
    if face == "front":  # a plain string payload (qr_face defaults to "front") is that same front code
        plain = robots.pawn("pawn", pose, qr_payload=payloads["front"])[0].face_textures
        assert set(plain) == {"front"}
        np.testing.assert_array_equal(plain["front"], robots.pawn("pawn", pose, qr_payload=payloads)[0].face_textures["front"])
