"""DMLS pipeline glue: bad input, Scenario 3.3, the QR baseline, clusters and footprint centres,
the relative-pose factor in the shared graph and feature sharing."""

from __future__ import annotations

import math

import numpy as np
import pytest

from fleetloc.datasets.scene import robots
from fleetloc.datasets.scene.world import World
from fleetloc.datasets.scenarios import dmls as S
from fleetloc.estimator.shared_graph import GraphConfig, SharedGraph
from fleetloc.factors import Odometry
from fleetloc.factors.base import diag
from fleetloc.factors.dmls.detector import Detection
from fleetloc.factors.dmls.features import share_feature
from fleetloc.factors.dmls.footprint import fit_centre, lethal_clusters
from fleetloc.factors.dmls.handshake import PawnHandshake
from fleetloc.factors.dmls.locate import Located, locate_at_distance, locate_in_ros
from fleetloc.factors.dmls.pipeline import DmlsParams, DmlsResult, single_shot, to_relative_pose
from fleetloc.factors.dmls.qr import qr_pose
from fleetloc.factors.errors import ValidationError

PARAMS = DmlsParams(S.PAWN_FOOTPRINT, image_size=(S.IMAGE_W, S.IMAGE_H))


def _never(req):
    raise AssertionError("no handshake expected")


def _sense(case, seed=3):
    rng = np.random.default_rng(seed)
    return S.sense(S.world_of(case), (0.0, 0.0, 0.0), case.pawn_xyt, S.Noise(), rng), rng


@pytest.fixture(scope="module")
def centre_case():
    case = S.Case("t", (1.0, -0.25, math.radians(180.0)))
    sensed, rng = _sense(case)
    return case, sensed, rng


def test_bad_input_gives_clear_errors(centre_case):
    case, sensed, rng = centre_case
    cm, ros = sensed.detector_costmap, S.wedge_ros()
    ok_det = S.OracleDetector(sensed.render, rng).detect(sensed.render.image)
    with pytest.raises(ValidationError, match="HxWx3 uint8"):
        single_shot(np.zeros((600, 800), np.uint8), ok_det, cm, ros, _never, PARAMS, detector_id="d", stamp_ns=1)
    with pytest.raises(ValidationError, match="800x600"):
        single_shot(np.zeros((480, 640, 3), np.uint8), ok_det, cm, ros, _never, PARAMS, detector_id="d", stamp_ns=1)
    outside = [Detection(900.0, 100.0, 950.0, 200.0, "pawn", 0.9)]
    with pytest.raises(ValidationError, match="outside the image"):
        single_shot(sensed.render.image, outside, cm, ros, _never, PARAMS, detector_id="d", stamp_ns=1)
    with pytest.raises(ValidationError, match="non-empty"):
        single_shot(sensed.render.image, ok_det, _EmptyCM(), ros, _never, PARAMS, detector_id="d", stamp_ns=1)
    with pytest.raises(ValidationError, match="only an 'ok'"):
        to_relative_pose(DmlsResult("not_detected"), robot="d", target="p", stamp_ns=1)
    # an empty (all-free) costmap: an explicit answer, no handshake, no pose
    blank = type(cm)(np.zeros_like(cm.cost), cm.resolution_m)
    res = single_shot(sensed.render.image, ok_det, blank, ros, _never, PARAMS, detector_id="d", stamp_ns=1)
    assert res.status == "empty_costmap" and res.pose_xyt is None


class _EmptyCM:
    cost = np.zeros((0, 0), np.uint8)
    resolution_m = 0.05


def test_scenario_3_3_is_not_found_by_both_methods():
    case = S.scenarios()["3.3"][0]
    sensed, rng = _sense(case, seed=5)
    dets = S.OracleDetector(sensed.render, rng).detect(sensed.render.image)
    res = single_shot(sensed.render.image, dets, sensed.detector_costmap, S.wedge_ros(), _never, PARAMS,
                      detector_id="d", stamp_ns=1)
    assert not res.ok and res.pose_xyt is None
    assert {d.label for d in dets} == {"adversary"}
    cam = S.camera_at()
    assert qr_pose(sensed.render.image, cam.K, cam.world_R_cam, cam.position, S.qr_target()).status == "not_detected"
    # even a box wrongly labelled "pawn" around the adversary ends in no pose, never a wrong one
    adv = [Detection(d.x_min, d.y_min, d.x_max, d.y_max, "pawn", 0.9) for d in dets]
    pawn = PawnHandshake("pawn", lambda s: sensed.pawn_costmap, S.DETECTOR_FOOTPRINT)
    res = single_shot(sensed.render.image, adv, sensed.detector_costmap, S.wedge_ros(), pawn.answer, PARAMS,
                      detector_id="d", stamp_ns=1)
    assert not res.ok, res


def test_qr_baseline_in_view_and_at_the_fov_edge(centre_case):
    case, sensed, _ = centre_case
    cam = S.camera_at()
    r = qr_pose(sensed.render.image, cam.K, cam.world_R_cam, cam.position, S.qr_target())
    assert r.ok and r.face == "front"
    assert abs(math.degrees(math.remainder(r.pose_xyt[2] - case.pawn_xyt[2], 2 * math.pi))) < 3.0
    assert math.hypot(r.pose_xyt[0] - case.pawn_xyt[0], r.pose_xyt[1] - case.pawn_xyt[1]) < 0.03
    edge = S.scenarios()["1"][0]  # (1.00, 0.65): the code is partly out of view
    img = cam.render(S.world_of(edge), rng=np.random.default_rng(1), pixel_noise_sigma=2.0).image
    assert qr_pose(img, cam.K, cam.world_R_cam, cam.position, S.qr_target()).status == "not_detected"


def test_footprint_centre_from_lidar_cells():
    rng = np.random.default_rng(2)
    errs = []
    for yaw in np.linspace(0, math.pi, 7):
        pose = (1.1, 0.2, float(yaw))
        cm = S.costmap_of(World().with_objects(robots.pawn("p", pose)), (0.0, 0.0, 0.0), "none", S.Noise(), rng)
        cl = lethal_clusters(cm)  # largest first (a grazing beam may leave a stray cell)
        fit = fit_centre(cl[0].points, S.PAWN_FOOTPRINT, cm.resolution_m)
        errs.append(math.dist(fit.centre_xy, pose[:2]))
    # within the quantization of 5 cm cells: sigma_c = sqrt(0.05^2 / 12 + 0.01^2) = 0.0175 m
    assert max(errs) < 0.05 and float(np.sqrt(np.mean(np.square(errs)))) < 0.03
    # the adversary seen on two faces is no Pawn (wider than the Pawn's diagonal plus a cell)
    cm = S.costmap_of(World().with_objects(robots.adversary("a", (1.2, 0.0, 0.6))), (0.0, 0.0, 0.0), "none", S.Noise(), rng)
    assert fit_centre(lethal_clusters(cm)[0].points, S.PAWN_FOOTPRINT, cm.resolution_m) is None


def test_nearest_cluster_along_the_ray_and_ambiguity():
    rng = np.random.default_rng(4)
    # two Pawn-sized robots in the same wedge: the nearer one is chosen (scenario 3.2's geometry)
    world = World().with_objects(robots.pawn("near", (1.0, -0.1, 0.0)), robots.pawn("far", (1.6, 0.12, 0.0)))
    cm = S.costmap_of(world, (0.0, 0.0, 0.0), "none", S.Noise(), rng)
    ros = S.wedge_ros()
    res = locate_in_ros(cm, ros, 330, 470, S.PAWN_FOOTPRINT, min_bearing_overlap=0.0)
    assert isinstance(res, Located) and res.n_candidates == 2 and abs(res.centre_xy[0] - 1.0) < 0.05
    # the Pawn's side: two robots with the Detector's footprint at the same distance -> "ambiguous"
    world = World().with_objects(robots.detector("a", (0.9, 0.5, 0.0)), robots.detector("b", (0.9, -0.5, 0.0)))
    cm = S.costmap_of(world, (0.0, 0.0, 0.0), "none", S.Noise(), rng)
    assert locate_at_distance(cm, 1.03, 0.15, S.DETECTOR_FOOTPRINT).status == "ambiguous"


def test_relative_pose_factor_links_the_pawn_in_the_shared_graph():
    # the Detector (reference) and the Pawn stand still for 2 s; one DMLS result at t = 1 s
    truth = (1.0, 0.25, math.radians(-90.0))
    res = DmlsResult("ok", pose_xyt=truth, cov_3x3=diag(0.02, 0.02, 0.02))
    g = SharedGraph(GraphConfig(reference_robot="detector"))
    for robot in ("detector", "pawn"):
        g.process(Odometry(robot=robot, stamp_ns=2_000_000_000, start_ns=0, delta_xyt=(0.0, 0.0, 0.0),
                           delta_cov_3x3=diag(1e-3, 1e-3, 1e-3)))
    g.process(to_relative_pose(res, robot="detector", target="pawn", stamp_ns=1_000_000_000, seq=1))
    g.flush()
    assert "pawn" in g.linked
    est = g.estimate("pawn", 1_000_000_000)
    assert np.allclose(est.xyt, truth, atol=1e-6)
    # the Pawn's odometry frame in the reference frame is its start pose
    xyt, _ = g.ref_T_odom("pawn")
    assert np.allclose(xyt, truth, atol=1e-6)


def test_feature_shared_into_the_pawn_frames():
    # hand-worked: the Detector at (1, 0, 90 deg) sees a feature 2 m ahead -> reference (1, 2);
    # the Pawn's odometry frame is at (0, 2, 0) -> (1, 0) there; the Pawn at (1, 1, 90 deg) -> (1, 0)
    sf = share_feature("docking_station", (2.0, 0.0), (1.0, 0.0, math.pi / 2), (0.0, 2.0, 0.0), (1.0, 1.0, math.pi / 2))
    assert np.allclose(sf.in_reference_xy, (1.0, 2.0))
    assert np.allclose(sf.in_pawn_odom_xy, (1.0, 0.0))
    assert np.allclose(sf.in_pawn_body_xy, (1.0, 0.0), atol=1e-12)
