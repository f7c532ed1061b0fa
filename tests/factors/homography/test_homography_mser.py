"""MSER marker detection on frames rendered by the scene simulator (datasets.scene)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from fleetloc.datasets.scene.camera import Camera
from fleetloc.datasets.scene.robots import led_robot
from fleetloc.datasets.scene.world import Box, Material, World
from fleetloc.datasets.scenarios.homography_geometry import DEFAULT_CAMERA, MARKER_HEIGHT_M
from fleetloc.factors.errors import ValidationError
from fleetloc.factors.homography.detect import detect_marker, detect_markers

CAM = DEFAULT_CAMERA
POSE = (0.0, 0.0, 0.0)


def _scene_camera() -> Camera:
    return Camera.on_robot(CAM.width, CAM.height, 75.0, POSE, height_m=CAM.height_m, forward_m=CAM.forward_m,
                           pitch=CAM.pitch_rad)


@pytest.mark.parametrize("xy", [(1.0, 0.1), (0.7, 0.2), (1.2, -0.35)])
def test_mser_finds_the_rendered_led_within_half_a_pixel(xy):
    rng = np.random.default_rng(0)
    cam = _scene_camera()
    on = cam.render(World(objects=led_robot("C", (*xy, 0.3), led_height_m=MARKER_HEIGHT_M)), rng=rng,
                    pixel_noise_sigma=2.0)
    truth, _ = CAM.project(POSE, np.array([[xy[0], xy[1], MARKER_HEIGHT_M]]))
    blob = detect_marker(on.image)
    assert blob is not None
    assert math.hypot(blob.u - truth[0, 0], blob.v - truth[0, 1]) < 0.5


def test_led_on_off_difference_removes_a_bright_distractor():
    rng = np.random.default_rng(1)
    cam = _scene_camera()
    xy = (1.4, -0.2)
    # a white box on the floor is as bright as the LED in a single frame
    debris = Box("debris", 1.0, 0.35, 0.0, 0.04, 0.04, 0.02, Material((1.0, 1.0, 1.0)))
    world_on = World(objects=(*led_robot("C", (*xy, 0.3), led_height_m=MARKER_HEIGHT_M), debris))
    world_off = World(objects=(*led_robot("C", (*xy, 0.3), led_height_m=MARKER_HEIGHT_M, led_on=False), debris))
    on, off = cam.render(world_on, rng=rng, pixel_noise_sigma=2.0), cam.render(world_off, rng=rng, pixel_noise_sigma=2.0)
    truth, _ = CAM.project(POSE, np.array([[xy[0], xy[1], MARKER_HEIGHT_M]]))
    blob = detect_marker(on.image, off.image)
    assert blob is not None and math.hypot(blob.u - truth[0, 0], blob.v - truth[0, 1]) < 0.5
    debris_uv, _ = CAM.project(POSE, np.array([[1.0, 0.35, 0.02]]))
    assert all(math.hypot(b.u - debris_uv[0, 0], b.v - debris_uv[0, 1]) > 3 for b in detect_markers(on.image, off.image))


def test_detector_refuses_bad_images():
    with pytest.raises(ValidationError, match="uint8"):
        detect_markers(np.zeros((10, 10, 3), dtype=float))
    with pytest.raises(ValidationError, match="shape"):
        detect_markers(np.zeros((10, 10, 3), np.uint8), np.zeros((12, 10, 3), np.uint8))
    assert detect_marker(np.full((40, 40, 3), 120, np.uint8)) is None
