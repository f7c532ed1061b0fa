"""g2o loading, batch LM, iSAM2 replay and the SE-Sync objective (fleetloc.datasets.g2o, estimator.batch/g2o_replay)."""

from __future__ import annotations

import logging
import math
import time
from pathlib import Path

import gtsam
import numpy as np
import pytest

from fleetloc.datasets.g2o import (
    load_g2o,
    load_g2o_with_groundtruth,
    load_isam_groundtruth,
    sesync_objective,
    sesync_weights,
)
from fleetloc.estimator.batch import chordal_initial, solve_batch
from fleetloc.estimator.g2o_replay import replay_g2o

DATA = Path(__file__).resolve().parents[2].parent / "shared" / "data"
needs_data = pytest.mark.skipif(not DATA.is_dir(), reason=f"shared data not found at {DATA}")

INFO2 = "100 0 0 100 0 400"  # sigma 0.1 m, 0.05 rad


def _square_loop(n_side: int = 4, noise: float = 0.0, vertices: bool = True, seed: int = 0) -> tuple[str, list[gtsam.Pose2]]:
    """A g2o text for a closed square walk of 4*n_side 1 m steps (90 deg turns at corners) + one loop closure."""
    rng = np.random.default_rng(seed)
    steps = [gtsam.Pose2(1.0, 0.0, math.pi / 2 if (k + 1) % n_side == 0 else 0.0) for k in range(4 * n_side)]
    truth = [gtsam.Pose2()]
    for z in steps[:-1]:
        truth.append(truth[-1].compose(z))
    lines = []
    if vertices:
        lines += [f"VERTEX_SE2 {k} {p.x():.9f} {p.y():.9f} {p.theta():.9f}" for k, p in enumerate(truth)]
    for k in range(len(truth) - 1):
        z = truth[k].between(truth[k + 1])
        dx, dy, dth = z.x() + noise * rng.normal(), z.y() + noise * rng.normal(), z.theta() + noise * rng.normal()
        lines.append(f"EDGE_SE2 {k} {k + 1} {dx:.9f} {dy:.9f} {dth:.9f} {INFO2}")
    z = truth[-1].between(truth[0])
    lines.append(f"EDGE_SE2 {len(truth) - 1} 0 {z.x():.9f} {z.y():.9f} {z.theta():.9f} {INFO2}")
    return "\n".join(lines) + "\n", truth


def test_tiny_file_round_trips_and_lm_recovers_perturbed_loop(tmp_path: Path) -> None:
    text, truth = _square_loop()
    path = tmp_path / "loop.g2o"
    path.write_text(text)
    problem = load_g2o(path)
    assert (problem.n_poses, problem.n_edges, problem.is3d, problem.issues) == (16, 16, False, [])
    assert problem.init_kind == "vertices"
    for k, p in enumerate(truth):
        assert problem.initial.atPose2(k).equals(p, 1e-8)
    assert problem.graph.error(problem.initial) < 1e-10  # noise-free: truth is a zero-error solution
    # same factors as gtsam.readG2o (plus our gauge prior, which is zero at any value with x0 fixed)
    g_ref, _ = gtsam.readG2o(str(path), False)
    rng = np.random.default_rng(1)
    perturbed = gtsam.Values()
    for k, p in enumerate(truth):
        d = rng.normal(scale=[0.3, 0.3, 0.2]) if k else np.zeros(3)
        perturbed.insert(k, p.compose(gtsam.Pose2(*d)))
    assert problem.graph.error(perturbed) == pytest.approx(g_ref.error(perturbed), rel=1e-12)
    assert problem.graph.error(perturbed) > 100.0
    res = solve_batch(problem.graph, perturbed)
    assert res.initial_error == pytest.approx(problem.graph.error(perturbed))
    assert res.final_error < 1e-8 and res.iterations >= 1 and res.wall_s >= 0.0
    for k, p in enumerate(truth):
        assert res.values.atPose2(k).equals(p, 1e-5)


def test_malformed_lines_are_reported_with_line_numbers_and_skipped(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    text, _ = _square_loop(vertices=True)
    good = text.splitlines()
    bad = [
        "EDGE_SE2 0 1 1.0 0.0",  # too few tokens
        "EDGE_SE2 0 1 one 0 0 " + INFO2,  # not a number
        "EDGE_SE2 0 1 nan 0 0 " + INFO2,  # NaN
        "EDGE_SE2 0 1 1 0 0 100 0 0 -100 0 400",  # information not positive definite
        "EDGE_SE2 3 3 1 0 0 " + INFO2,  # self loop
        "VERTEX_SE2 2 0 0 0",  # duplicate vertex
        "VERTEX_SE3:QUAT 99 0 0 0 0 0 0 1",  # 3D in a 2D file
        "FOO 1 2 3",  # unknown tag
    ]
    lines = good[:3] + bad + good[3:]
    path = tmp_path / "bad.g2o"
    path.write_text("\n".join(lines) + "\n")
    with caplog.at_level(logging.WARNING):
        problem = load_g2o(path)
    assert problem.n_poses == 16 and problem.n_edges == 16  # every bad line skipped, every good one kept
    assert len(problem.issues) == len(bad)
    for n, issue in enumerate(problem.issues):
        assert issue.startswith(f"{path}:{4 + n}:"), issue
    assert "positive definite" in problem.issues[3] and "duplicate" in problem.issues[5]
    assert sum("g2o:" in r.getMessage() for r in caplog.records) == len(bad)
    assert problem.initial.atPose2(2).equals(gtsam.Pose2(2.0, 0.0, 0.0), 1e-8)  # the first vertex 2 was kept


def test_no_vertex_file_is_initialised_by_chaining_edges(tmp_path: Path) -> None:
    text, _ = _square_loop(noise=0.05, vertices=False, seed=3)
    path = tmp_path / "novertex.g2o"
    path.write_text(text)
    problem = load_g2o(path)
    assert problem.init_kind == "chained" and problem.issues == []
    expected = gtsam.Pose2()
    assert problem.initial.atPose2(0).equals(expected, 0.0)
    odo = {(e.i, e.j): e.measured for e in problem.edges}
    for k in range(1, problem.n_poses):
        expected = expected.compose(odo[(k - 1, k)])
        assert problem.initial.atPose2(k).equals(expected, 1e-12)
    # noisy odometry: the chained guess violates the loop closure, LM fixes it
    assert problem.graph.error(problem.initial) > 1.0
    assert solve_batch(problem.graph, problem.initial).final_error < 0.5 * problem.graph.error(problem.initial)


def test_isam2_and_batch_agree_on_small_2d_problem(tmp_path: Path) -> None:
    text, _ = _square_loop(n_side=6, noise=0.03, vertices=False, seed=5)
    lines = text.splitlines()
    lines.append(f"EDGE_SE2 0 5 5.0 0.0 0.0 {INFO2}")  # a second loop closure (pose 5 is 5 m ahead of 0)
    path = tmp_path / "small.g2o"
    path.write_text("\n".join(lines) + "\n")
    out = replay_g2o(path)
    batch, isam = out["batch"]["final_error"], out["isam2"]["final_error"]
    assert out["n_poses"] == 24 and out["n_edges"] == 25
    assert batch < out["initial_error"]
    assert isam == pytest.approx(batch, rel=0.01)
    assert out["isam2"]["updates"] == 24 + 3 and out["batch"]["iterations"] >= 1


def test_sesync_weights_follow_sesync_read_g2o() -> None:
    info2 = np.array([[100.0, 10.0, 0.0], [10.0, 50.0, 0.0], [0.0, 0.0, 400.0]])
    kappa, tau = sesync_weights(info2, False)
    assert kappa == 400.0 and tau == pytest.approx(2.0 / np.trace(np.linalg.inv(info2[:2, :2])))
    info3 = np.diag([4.0, 4.0, 4.0, 9.0, 9.0, 9.0])  # GTSAM order: rotation first
    kappa3, tau3 = sesync_weights(info3, True)
    assert kappa3 == pytest.approx(3.0 / (2.0 * 0.75)) and tau3 == pytest.approx(9.0)


@needs_data
def test_manhattan_groundtruth_3500_poses_and_much_lower_error() -> None:
    problem, gt = load_g2o_with_groundtruth(DATA / "posegraph_isam_groundtruth" / "manhattanOlson3500.g2o")
    direct = load_isam_groundtruth(DATA / "posegraph_isam_groundtruth" / "manhattanOlson3500_groundtruth.txt")
    assert gt.size() == direct.size() == 3500 == problem.n_poses
    assert problem.n_edges == 5598 and problem.init_kind == "vertices"
    assert gt.atPose2(0).equals(gtsam.Pose2(), 0.0)
    e_gt, e_init = problem.graph.error(gt), problem.graph.error(problem.initial)
    assert e_gt < 0.01 * e_init, (e_gt, e_init)


@needs_data
def test_sesync_no_vertex_files_get_chained_init_and_match_readg2o_factors() -> None:
    problem = load_g2o(DATA / "posegraph_sesync" / "CSAIL.g2o")
    assert (problem.n_poses, problem.n_edges, problem.init_kind) == (1045, 1172, "chained")
    g_ref, _ = gtsam.readG2o(str(DATA / "posegraph_sesync" / "CSAIL.g2o"), False)
    assert problem.graph.error(problem.initial) == pytest.approx(g_ref.error(problem.initial), rel=1e-12)


@needs_data
def test_intel_batch_reaches_optimum_from_file_and_chordal_init() -> None:
    path = DATA / "posegraph_sesync" / "intel.g2o"
    t0 = time.perf_counter()
    problem = load_g2o(path)
    assert (problem.n_poses, problem.n_edges, problem.issues) == (1728, 2512, [])
    own = solve_batch(problem.graph, problem.initial)
    chordal = solve_batch(problem.graph, chordal_initial(problem.graph, False))
    again = solve_batch(problem.graph, own.values, max_iterations=500, relative_tol=1e-15, absolute_tol=1e-15)
    assert time.perf_counter() - t0 < 20.0
    assert own.final_error < 0.2 * own.initial_error
    assert own.final_error == pytest.approx(again.final_error, rel=1e-3)
    assert chordal.final_error == pytest.approx(again.final_error, rel=1e-3)
    # SE-Sync's objective at our (GTSAM-optimal) solution is within a few % of the certified f* = 52.35
    f = sesync_objective(problem.edges, own.values, False)
    assert 52.35 * (1 - 1e-3) < f < 52.35 * 1.10


@needs_data
def test_3d_loader_matches_readg2o() -> None:
    path = DATA / "posegraph_sesync" / "sphere2500.g2o"
    problem = load_g2o(path)
    assert problem.is3d and (problem.n_poses, problem.n_edges) == (2500, 4949)
    g_ref, v_ref = gtsam.readG2o(str(path), True)
    assert problem.graph.error(v_ref) == pytest.approx(g_ref.error(v_ref), rel=1e-9)


@needs_data
def test_m3500_batch_from_file_init_equals_solve_from_groundtruth() -> None:
    problem, gt = load_g2o_with_groundtruth(DATA / "posegraph_isam_groundtruth" / "manhattanOlson3500.g2o")
    own = solve_batch(problem.graph, problem.initial)
    ref = solve_batch(problem.graph, gt)
    assert own.final_error < 0.01 * own.initial_error
    assert own.final_error == pytest.approx(ref.final_error, rel=1e-3)


@needs_data
def test_intel_isam2_agrees_with_batch() -> None:
    out = replay_g2o(DATA / "posegraph_sesync" / "intel.g2o")
    assert out["isam2"]["final_error"] == pytest.approx(out["batch"]["final_error"], rel=0.01)
    assert out["isam2"]["factorization"] == "CHOLESKY"


@needs_data
def test_sesync_objective_refined_from_our_intel_solution_reaches_published_fstar() -> None:
    from fleetloc.tools.bench_batch import refine_sesync_2d

    problem = load_g2o(DATA / "posegraph_sesync" / "intel.g2o")
    sol = solve_batch(problem.graph, problem.initial).values
    f_ours = sesync_objective(problem.edges, sol, False)
    f_min = refine_sesync_2d(problem.edges, sol, problem.gauge_key)
    assert f_min < f_ours  # refinement does minimise f
    assert f_min == pytest.approx(52.35, rel=1e-3)  # SE-Sync IJRR 2019 Table 1: f* = 5.235e1
