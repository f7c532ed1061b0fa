"""DMLS region of search (factors.dmls.ros): the paper's Fig. 3 example, calibration, the wedge, bad input."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pytest

from fleetloc.factors.dmls.locate import NotLocated, locate_in_ros
from fleetloc.factors.dmls.footprint import Footprint
from fleetloc.factors.dmls.ros import LinearRoS, WedgeRoS, calibrate_linear, cell_centres
from fleetloc.factors.errors import ValidationError


@dataclass(frozen=True)
class CM:
    cost: np.ndarray
    resolution_m: float = 0.05


def test_fig3_example_linear_mapping():
    # Fig. 3: 2 m x 2 m costmap of 40 x 40 cells at 0.05 m, an 800 px wide image, box xpix 50..250.
    # The figure gives no numbers for the calibration, so take j'_min = 10, j'_max = 30 (the HFOV
    # spans the middle 20 columns). Worked by hand: RoSCR = 20 cells, NPC = 800 / 20 = 40 px/cell,
    # j''_min = 10 + 50 / 40 = 11.25, j''_max = 10 + 250 / 40 = 16.25, span_d = 20 * 0.05 = 1.0 m.
    ros = LinearRoS(10, 30, 800)
    assert ros.roscr == 20 and ros.npc == 40
    assert ros.span_m(0.05) == pytest.approx(1.0)
    assert ros.columns(50, 250) == pytest.approx((11.25, 16.25))
    m = ros.mask(40, 0.05, 50, 250)
    rows, cols = np.nonzero(m)
    # rows 0 .. max/2 (the half in front of the robot), columns 11..16 (the cells [11.25, 16.25] touches)
    assert set(rows) == set(range(20)) and set(cols) == set(range(11, 17))
    # the whole image maps onto the calibrated columns
    assert ros.columns(0, 800) == pytest.approx((10, 30))


def test_calibration_from_edge_objects():
    n = 40
    left, right = np.zeros((n, n), np.uint8), np.zeros((n, n), np.uint8)
    left[5, 10] = left[6, 10] = 100  # an object at the left image edge, 0.7 m ahead
    right[5, 29] = 100
    ros = calibrate_linear(CM(left), CM(right), 800)
    assert (ros.j_min, ros.j_max) == (10.5, 29.5)
    with pytest.raises(ValidationError, match="front half"):
        calibrate_linear(CM(np.zeros((n, n), np.uint8)), CM(right), 800)
    clutter = right.copy()
    clutter[5, 2] = clutter[5, 37] = 100
    with pytest.raises(ValidationError, match="too wide"):
        calibrate_linear(CM(left), CM(clutter), 800)


def test_simulated_calibration_is_symmetric():
    from fleetloc.datasets.scenarios.dmls import COSTMAP_SIZE_M, RESOLUTION_M, calibrate_linear_ros

    ros = calibrate_linear_ros(1.0)
    n = int(round(COSTMAP_SIZE_M / RESOLUTION_M))
    # the camera looks straight ahead: the edges fall symmetrically about the centre column
    assert ros.j_min + ros.j_max == pytest.approx(n, abs=1.0)
    # HFOV 62.2 deg at 1.0 m ahead of the camera: span 2 tan(31.1 deg) = 1.21 m, +-1 cell
    assert ros.span_m(RESOLUTION_M) == pytest.approx(2 * math.tan(math.radians(31.1)), abs=0.06)


def test_wedge_mask_holds_the_box_bearings():
    ros = WedgeRoS(fx=400.0, cx=399.5, image_width_px=800, cam_x_m=0.1)
    left, right = ros.bearings(300, 500)
    assert left == pytest.approx(math.atan(99.5 / 400)) and right == pytest.approx(-math.atan(100.5 / 400))
    m = ros.mask(40, 0.05, 300, 500)
    x, y = cell_centres(40, 0.05)
    b = np.arctan2(y - 0.0, x - 0.1)
    assert np.all(x[m] > 0.1)  # only in front of the camera
    inner = (b < left - 0.1) & (b > right + 0.1) & (x > 0.3)
    assert np.all(m[inner])  # every cell well inside the wedge
    far = np.hypot(x - 0.1, y) > 0.3  # a near cell's own half-width widens it by atan(0.035 / r)
    assert not np.any(m[far & ((b > left + 0.15) | (b < right - 0.15))])  # none well outside
    ray = ros.central_ray(40, 0.05, 300, 500)
    assert ray.origin_xy == (0.1, 0.0) and ray.bearing_rad == pytest.approx(-math.atan(0.5 / 400))


def test_cell_centres_follow_the_costmap_convention():
    x, y = cell_centres(4, 0.5)
    # row 0 is the farthest forward, column 0 the far left
    assert (x[0, 0], y[0, 0]) == (0.75, 0.75) and (x[3, 3], y[3, 3]) == (-0.75, -0.75)


def test_bad_input_is_named():
    ros = LinearRoS(10, 30, 800)
    with pytest.raises(ValidationError, match="outside the image"):
        ros.columns(700, 900)
    with pytest.raises(ValidationError, match="outside the image"):
        WedgeRoS(400.0, 399.5, 800).mask(40, 0.05, -20, 100)
    with pytest.raises(ValidationError, match="j_max"):
        LinearRoS(30, 10, 800)
    fp = Footprint(0.3, 0.25)
    with pytest.raises(ValidationError, match="non-empty"):
        locate_in_ros(CM(np.zeros((0, 0), np.uint8)), ros, 50, 250, fp)
    with pytest.raises(ValidationError, match="square"):
        locate_in_ros(CM(np.zeros((40, 30), np.uint8)), ros, 50, 250, fp)
    # an empty (all free) costmap is an explicit answer, not an exception and not a guess
    res = locate_in_ros(CM(np.zeros((40, 40), np.uint8)), ros, 50, 250, fp)
    assert isinstance(res, NotLocated) and res.status == "empty_costmap"
