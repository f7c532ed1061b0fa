"""2D lidar ranges and the robot-centric costmap against known geometry."""

import math

import numpy as np
import pytest

from fleetloc.datasets.scene import robots
from fleetloc.datasets.scene.costmap import LETHAL, Costmap, costmap_at, local_costmap
from fleetloc.datasets.scene.lidar import lidar_scan
from fleetloc.datasets.scene.world import Box, Cylinder, Material, World
from fleetloc.factors.errors import ValidationError

GREY = Material((0.5, 0.5, 0.5))
SIGMA = 0.01


def test_range_to_a_wall_within_noise():
    # wall centre line x = 2.0, 0.05 thick: its near face at 1.975 m from a scanner at the origin
    world = World((robots.wall("wall", 2.0, -5.0, 2.0, 5.0),)).with_objects(robots.detector("det", (0.0, 0.0, 0.0)))
    angles, ranges = lidar_scan(world, (0.0, 0.0, 0.0), sigma_m=SIGMA, exclude_prefix="det/",
                                rng=np.random.default_rng(3))
    ahead = np.abs(angles) < math.radians(60)
    expected = 1.975 / np.cos(angles[ahead])
    err = ranges[ahead] - expected
    assert np.all(np.abs(err) < 5 * SIGMA)
    assert abs(err.std() - SIGMA) < 0.3 * SIGMA
    assert np.all(np.isinf(ranges[np.abs(angles) > math.radians(100)]))   # nothing behind
    # without exclusion the scanner sees its own body (0.15 m half width) first
    _, own = lidar_scan(world, (0.0, 0.0, 0.0))
    assert own.min() == pytest.approx(0.15)


def test_lidar_height_and_rotated_sensor_frame():
    low = Box("low", 0.0, 1.0, 0.0, 0.2, 0.2, 0.05, GREY)          # below the 0.15 m scan plane
    post = Cylinder("post", 0.0, 1.0, 0.1, 0.5, GREY, z0=0.0)
    a_low, r_low = lidar_scan(World((low,)), (0.0, 0.0, math.pi / 2))
    assert np.all(np.isinf(r_low))
    angles, r = lidar_scan(World((post,)), (0.0, 0.0, math.pi / 2))   # facing +y: the post is straight ahead
    k = int(np.argmin(np.abs(angles)))
    assert r[k] == pytest.approx(0.9)


def test_cell_body_round_trip_and_centre_formula():
    cm = Costmap(np.zeros((40, 40), np.uint8), 0.05)
    ii, jj = np.meshgrid(np.arange(40), np.arange(40), indexing="ij")
    x, y = cm.cell_to_body(ii, jj)
    i2, j2 = cm.body_to_cell(x, y)
    np.testing.assert_array_equal(i2, ii)
    np.testing.assert_array_equal(j2, jj)
    assert cm.cell_to_body(0, 0) == pytest.approx((0.975, 0.975))       # far forward, far left
    assert cm.body_to_cell(-0.99, -0.99) == (39, 39)
    with pytest.raises(ValidationError, match="outside"):
        cm.body_to_cell(1.2, 0.0)
    with pytest.raises(ValidationError, match="multiple"):
        local_costmap(np.array([1.0]), np.array([0.0]), size_m=2.0, resolution_m=0.03)


@pytest.mark.parametrize("robot_xyt", [(0.0, 0.0, 0.0), (3.0, -1.0, 2.2)])
def test_lethal_cells_where_the_box_is_and_orientation(robot_xyt):
    # a Pawn 0.6 m ahead and 0.45 m to the left of the robot, in the robot's own frame
    body_xy = np.array([[0.6, 0.45, 0.0]])
    px, py = robots.body_to_world(robot_xyt, body_xy)[0, :2]
    world = World(robots.pawn("pawn", (px, py, robot_xyt[2] + 0.4))).with_objects(robots.detector("det", robot_xyt))
    cm = costmap_at(world, robot_xyt, exclude_prefix="det/", rng=np.random.default_rng(0),
                    lidar_kwargs={"n_beams": 720, "sigma_m": SIGMA})
    cells = cm.lethal_cells()
    assert len(cells) >= 5
    n = cm.n
    assert np.all(cells[:, 0] < n // 2) and np.all(cells[:, 1] < n // 2)   # top-left quadrant
    assert np.all(cm.cost[cm.cost != LETHAL] == 0)
    # every lethal cell centre lies within a cell diagonal + noise of the Pawn's outline (body frame)
    pawn = robots.pawn("p", (0.6, 0.45, 0.4))[0]
    poly = World((pawn,)).footprints(0.15)[0].polygon
    pts = cm.lethal_points_body()
    d = np.min([_point_segment_dist(pts, poly[k], poly[(k + 1) % 4]) for k in range(4)], axis=0)
    assert np.all(d < cm.resolution_m / math.sqrt(2) + 4 * SIGMA)


def test_behind_right_lands_bottom_right():
    world = World((Box("b", -0.5, -0.5, 0.0, 0.2, 0.2, 0.3, GREY),))
    cells = costmap_at(world, (0.0, 0.0, 0.0)).lethal_cells()
    assert len(cells) and np.all(cells >= 20)


def _point_segment_dist(p, a, b):
    ab = b - a
    t = np.clip(((p - a) @ ab) / (ab @ ab), 0.0, 1.0)
    return np.linalg.norm(p - (a + t[:, None] * ab), axis=1)


def test_lidar_and_costmap_deterministic_for_a_seed():
    world = World(robots.clutter(np.random.default_rng(2), 10, (-1.0, -1.0, 1.0, 1.0))).with_objects(
        robots.wall("w0", 0.8, -1.0, 0.8, 1.0), robots.wall("w1", -1.0, 0.7, 1.0, 0.7))
    a = costmap_at(world, (0.0, 0.0, 0.3), rng=np.random.default_rng(9))
    b = costmap_at(world, (0.0, 0.0, 0.3), rng=np.random.default_rng(9))
    np.testing.assert_array_equal(a.cost, b.cost)
    assert a.lethal_cells().shape[0] > 20
    r1 = lidar_scan(world, (0.1, 0.0, 0.0), rng=np.random.default_rng(4))[1]
    r2 = lidar_scan(world, (0.1, 0.0, 0.0), rng=np.random.default_rng(5))[1]
    fin = np.isfinite(r1) & np.isfinite(r2)
    assert fin.any() and np.any(r1[fin] != r2[fin])
