"""SharedGraph on a simulated team with ground truth (datasets.sim_team, noise stated there)."""

from __future__ import annotations

import math
import random
from dataclasses import replace

import gtsam
import numpy as np
import pytest

from fleetloc.datasets.sim_team import SimNoise, simulate_team
from fleetloc.estimator.graph_methods import solve_batch_trajectories
from fleetloc.estimator.shared_graph import GraphConfig, SharedGraph
from fleetloc.estimator.metrics import evaluate, truth_at
from fleetloc.factors.odometry import xyt


@pytest.fixture(scope="module")
def scene():
    # 3 robots, 40 s, odometry 20 Hz (0.02 m/s sqrt(s), 0.02 rad/s sqrt(s)), range-bearing 2 Hz
    # (0.05 m, 0.01 rad) to the others within 8 m and a 180 deg field of view
    return simulate_team(3, 40.0, seed=3, noise=SimNoise())


@pytest.fixture(scope="module")
def landmark_scene():
    # 2 robots, 30 s, 6 landmarks published once at the start (LandmarkPosition, 1 mm: surveyed)
    return simulate_team(2, 30.0, seed=5, n_landmarks=6)


def _run(observations, cfg, flush_every_ns=500_000_000):
    g = SharedGraph(cfg)
    g.apply(observations, flush_every_ns)
    for _ in range(3):
        g.isam.update()
    return g


def _cfg(scene, tight: bool = False):
    """The default graph; `tight` relinearizes every update (iSAM2 then tracks the exact optimum)."""
    extra = dict(relinearize_threshold=0.001, relinearize_skip=1) if tight else {}
    return GraphConfig(reference_robot="r0", reference_pose=scene.initial_poses["r0"], **extra)


def _sigmas_apart(est, xyt) -> float:
    """Mahalanobis distance of a pose from an estimate (the cost is nearly flat along weak directions,
    so 'the same optimum' is judged in units of the estimate's own uncertainty)."""
    e = np.asarray(gtsam.Pose2(*est.xyt).localCoordinates(gtsam.Pose2(*xyt)))
    return float(np.sqrt(e @ np.linalg.solve(est.cov, e)))


def _ref_T_odom_nees(g, scene, robot: str) -> float:
    """err^T P^-1 err of the robot's ref_T_odom against its true start pose (chi-square, 3 dof)."""
    xyt, cov = g.ref_T_odom(robot)
    err = np.asarray(gtsam.Pose2(*xyt).localCoordinates(gtsam.Pose2(*scene.initial_poses[robot])))
    return float(err @ np.linalg.solve(cov, err))


#: seeds of the ref_T_odom NEES Monte Carlo (the `scene` fixture's seed 3 among them)
NEES_SEEDS = range(20)


def test_islands_merge_from_unknown_initial_poses(scene):
    g = _run(scene.observations, _cfg(scene))
    assert g.linked == {"r0", "r1", "r2"}
    assert g.stats["islands_merged"] == 2
    #: sqrt(diag P) of ref_T_odom, measured on this scene: r1 (0.135 m, 0.296 m, 0.099 rad), r2 (0.243 m,
    #: 0.173 m, 0.097 rad); the bound is 1.5x the largest: P inflated 4x (sigma 2x) exceeds it
    sigma_max = np.array([0.45, 0.45, 0.15])
    for r in ("r1", "r2"):
        # ref_T_odom is each robot's true start pose (odometry frame = its pose at start)
        # and its covariance is consistent with the actual error (chi-square, 3 dof, 99%: 11.34)
        xyt, cov = g.ref_T_odom(r)
        truth = scene.initial_poses[r]
        err = np.asarray(gtsam.Pose2(*xyt).localCoordinates(gtsam.Pose2(*truth)))
        assert np.hypot(err[0], err[1]) < 0.3 and abs(err[2]) < 0.2
        assert err @ np.linalg.solve(cov, err) < 11.34  # one sample: its mean over seeds is checked below
        assert np.all(np.sqrt(np.diag(cov)) < sigma_max), (r, np.sqrt(np.diag(cov)))
        est = g.estimate(r, scene.end_ns)
        true_end = truth_at(scene.truth[r], np.array([scene.end_ns]))[0][0]
        assert est.linked and np.hypot(*(np.array(est.xyt[:2]) - true_end[:2])) < 0.2


def test_ref_T_odom_covariance_matches_its_error_over_seeds():
    """One scene's NEES is one sample (a one-sided < 11.34 passes any inflated covariance): over 20
    seeds (2 robots each) the mean NEES of ref_T_odom is 3 for a consistent graph. Measured: 3.92
    (over seeds 0-59: 3.42, every 20-seed block 2.21-4.22). Required 1.5 < mean < 8: a covariance
    inflated 4x gives 0.98 and fails, as does one understated 4x (15.7)."""
    nees = []
    for seed in NEES_SEEDS:
        sc = simulate_team(3, 40.0, seed=seed, noise=SimNoise())
        g = _run(sc.observations, _cfg(sc))
        assert g.linked == {"r0", "r1", "r2"}, seed
        nees += [_ref_T_odom_nees(g, sc, r) for r in ("r1", "r2")]
    assert 1.5 < np.mean(nees) < 8.0, np.mean(nees)


def test_unlinked_robot_is_reported_in_its_own_frame(scene):
    """With odometry only r1 never links: its estimate is its dead reckoning in its own odometry frame,
    the identity at its first node composed with the odometry since, Track.integrate(first node, t)."""
    only_odometry = [o for o in scene.observations if o.KIND == "odometry"]
    g = _run(only_odometry, _cfg(scene))
    assert g.linked == {"r0"}
    e, track = g.estimate("r1", scene.end_ns), g.tracks["r1"]
    assert e is not None and not e.linked
    want, _ = track.integrate(track.node_stamps[0], scene.end_ns, with_cov=False)
    assert np.hypot(want[0], want[1]) > 1.0  # it did drive: the identity would not pass
    assert np.allclose(e.xyt[:2], want[:2], atol=1e-9) and abs(math.remainder(e.xyt[2] - want[2], 2 * math.pi)) < 1e-9
    assert g.ref_T_odom("r1") is None


def _late_stream(scene) -> list:
    """The scene's stream with 30% of the measurements delayed by up to 3 s (inside the 30 s window):
    they arrive late and land between existing nodes, splitting odometry segments."""
    rng = random.Random(7)
    late = []
    for o in scene.observations:
        if o.KIND != "odometry" and rng.random() < 0.3:
            late.append((o.stamp_ns + rng.randint(1, 3_000_000_000), o))
    late_ids = {id(o) for _, o in late}
    stream = [(o.stamp_ns, o) for o in scene.observations if id(o) not in late_ids] + late
    stream.sort(key=lambda p: p[0])
    return [o for _, o in stream]


def test_out_of_order_insertion_equals_in_order(scene):
    """Insertion itself: without the gate (whose verdict on a late measurement depends on what the
    graph knows when it arrives, see the next test) the same factors and the same optimum."""
    cfg = replace(_cfg(scene, tight=True), gate_chi2=None)
    in_order = _run(scene.observations, cfg)
    out_of_order = _run(_late_stream(scene), cfg)
    assert out_of_order.stats["segment_split"] > 0
    for r in ("r0", "r1", "r2"):
        a = in_order.estimate(r, scene.end_ns, with_cov=True)
        b = out_of_order.estimate(r, scene.end_ns)
        assert _sigmas_apart(a, b.xyt) < 0.5, (r, a.xyt, b.xyt)
    # the same factors either way (node keys differ: compare the optima, LM started from each iSAM2
    # estimate so that both descend into the same minimum of the robust cost)
    stamps = np.array([scene.end_ns])
    ta, ia = solve_batch_trajectories(in_order, stamps, ["r0", "r1", "r2"], start=in_order.isam.calculateEstimate())
    tb, ib = solve_batch_trajectories(out_of_order, stamps, ["r0", "r1", "r2"],
                                      start=out_of_order.isam.calculateEstimate())
    assert ib["final_error"] == pytest.approx(ia["final_error"], rel=1e-6)
    assert ib["factors"] == ia["factors"]
    for r in ("r0", "r1", "r2"):
        assert np.allclose(ta[r].xyt, tb[r].xyt, atol=1e-6)


def test_out_of_order_with_the_gate_agrees_within_the_uncertainty(scene):
    """With the default gate a late measurement meets a graph that already holds later data, so it
    may get the other kernel (its pose is better known): the estimates still agree to well within
    their uncertainty, and no inlier (the scene has no outliers) is refused either way. The gate
    tests a late pose at iSAM2's current estimate of the node it is carried from (estimator.gating):
    at that node's guess from when it was the latest instead, an inlier 2.5 s late is refused at d^2 = 44."""
    in_order = _run(scene.observations, _cfg(scene, tight=True))
    out_of_order = _run(_late_stream(scene), _cfg(scene, tight=True))
    assert out_of_order.stats["segment_split"] > 0
    assert in_order.stats["gate_verified"] > 100 and out_of_order.stats["gate_verified"] > 100
    assert in_order.stats["gated"] == 0 and out_of_order.stats["gated"] == 0
    for r in ("r0", "r1", "r2"):
        a = in_order.estimate(r, scene.end_ns, with_cov=True)
        b = out_of_order.estimate(r, scene.end_ns)
        assert _sigmas_apart(a, b.xyt) < 0.5, (r, a.xyt, b.xyt)


def test_late_odometry_is_integrated_into_the_segments_it_fills(scene):
    """r0's odometry over [10 s, 12 s) arrives 3 s late, after keyframes and measurement nodes were
    placed over the gap: the segments across it are re-integrated, so the graph ends with the same
    factors and the same optimum as in order (the segments left as gaps end r0 0.5 m off)."""
    t10, t12 = scene.start_ns + 10_000_000_000, scene.start_ns + 12_000_000_000
    delayed = [o for o in scene.observations if o.KIND == "odometry" and o.robot == "r0" and t10 <= o.start_ns < t12]
    ids = {id(o) for o in delayed}
    stream = [(o.stamp_ns, o) for o in scene.observations if id(o) not in ids]
    stream += [(o.stamp_ns + 3_000_000_000, o) for o in delayed]
    stream.sort(key=lambda p: p[0])
    in_order = _run(scene.observations, _cfg(scene, tight=True))
    late = _run([o for _, o in stream], _cfg(scene, tight=True))
    assert late.stats["segment_reintegrated"] >= 2 and late.tracks["r0"].gaps == 0  # filled
    stamps = np.array([scene.end_ns])
    robots = ["r0", "r1", "r2"]
    ta, ia = solve_batch_trajectories(in_order, stamps, robots, start=in_order.isam.calculateEstimate())
    tb, ib = solve_batch_trajectories(late, stamps, robots, start=late.isam.calculateEstimate())
    assert ib["factors"] == ia["factors"]
    assert ib["final_error"] == pytest.approx(ia["final_error"], rel=1e-6)
    for r in robots:
        assert np.allclose(ta[r].xyt, tb[r].xyt, atol=1e-6)
        assert _sigmas_apart(in_order.estimate(r, scene.end_ns, with_cov=True), late.estimate(r, scene.end_ns).xyt) < 0.5


def test_late_odometry_also_moves_an_islands_dead_reckoned_nodes(scene):
    """An unlinked robot (odometry only) whose odometry over [10 s, 12 s) arrives 3 s late ends where
    the in-order run ends (its node values are chained again; left as dead-reckoned through the gap they
    end 2 m off)."""
    odo = [o for o in scene.observations if o.KIND == "odometry"]
    t10, t12 = scene.start_ns + 10_000_000_000, scene.start_ns + 12_000_000_000
    late = {id(o) for o in odo if o.robot == "r1" and t10 <= o.start_ns < t12}
    stream = sorted(((o.stamp_ns + (3_000_000_000 if id(o) in late else 0), i, o) for i, o in enumerate(odo)),
                    key=lambda p: p[:2])
    a, b = _run(odo, _cfg(scene)), _run([o for _, _, o in stream], _cfg(scene))
    assert "r1" not in b.linked and b.stats["segment_reintegrated"] > 0
    ea, eb = a.estimate("r1", scene.end_ns), b.estimate("r1", scene.end_ns)
    assert not eb.linked and np.allclose(ea.xyt, eb.xyt, atol=1e-9)


def test_a_short_odometry_dropout_of_a_driving_robot_costs_nothing(scene):
    """r1 loses 0.95 s of odometry while driving. A short gap continues the interval before it;
    standing still with the odometry's own noise instead is a confident wrong factor: 80 measurements
    gated and the fleet 2 m off."""
    t0 = scene.start_ns + 15_000_000_000
    kept = [o for o in scene.observations
            if not (o.KIND == "odometry" and o.robot == "r1" and t0 <= o.start_ns < t0 + 950_000_000)]
    assert len(kept) < len(scene.observations)
    full, dropped = _run(scene.observations, _cfg(scene)), _run(kept, _cfg(scene))
    assert dropped.tracks["r1"].gaps == 1 and dropped.stats["gated"] == full.stats["gated"]
    for r in ("r0", "r1", "r2"):
        a, b = full.estimate(r, scene.end_ns), dropped.estimate(r, scene.end_ns)
        assert np.hypot(a.xyt[0] - b.xyt[0], a.xyt[1] - b.xyt[1]) < 0.1, r


def _standing_robot_sees_landmark(prior_var: float, true_xy, n: int = 20) -> SharedGraph:
    """Robot "a" stands at the origin (known start) and sees landmark L, noise-free, every second."""
    import math

    from fleetloc.factors import LandmarkPosition, Odometry, RangeBearing

    s, psd = 1_000_000_000, ((1e-6, 0.0, 0.0), (0.0, 1e-6, 0.0), (0.0, 0.0, 1e-6))
    g = SharedGraph(GraphConfig(reference_robot="a"))
    g.process(LandmarkPosition(robot="map", seq=0, stamp_ns=s, landmark="L", xy_m=(5.0, 0.0),
                               cov_2x2=((prior_var, 0.0), (0.0, prior_var))))
    for k in range(1, n):
        g.process(Odometry(robot="a", seq=2 * k, start_ns=k * s, stamp_ns=(k + 1) * s, twist=(0.0, 0.0, 0.0),
                           twist_psd_3x3=psd))
        if k >= 3:
            g.process(RangeBearing(robot="a", seq=2 * k + 1, stamp_ns=int((k + 0.5) * s), target="L",
                                   target_kind="landmark", range_m=math.hypot(*true_xy),
                                   bearing_rad=math.atan2(true_xy[1], true_xy[0]), sigma_range_m=0.05,
                                   sigma_bearing_rad=0.01))
        g.flush()
    return g


def test_the_gate_uses_a_loose_landmark_prior_and_a_refusal_leaves_no_node():
    """A landmark known to 1 m and truly 1 sigma off: the gate tests with iSAM2's marginal of it, so
    the correct sightings pass (with the landmark counted exact, 10 of the 12 are refused). A landmark mapped 1 m wrong
    with a 1 mm prior (surveyed, exact): every sighting is refused, and a refused measurement leaves
    no node behind (the gate linearises the closed-form model at the carried poses and builds no node)."""
    loose = _standing_robot_sees_landmark(1.0, (5.0, 1.0))
    assert loose.stats["gated"] == 0 and loose.stats["factor_range_bearing"] == 17
    assert np.allclose(loose.isam.calculateEstimatePoint2(loose.landmark_key("L")), (5.0, 1.0), atol=0.01)
    wrong = _standing_robot_sees_landmark(1e-6, (5.0, 1.0))
    assert wrong.stats["gated"] + wrong.stats["gate_lockout_release"] == 17 and wrong.stats["gated"] > 10
    nodes_at_sightings = [t for t in wrong.tracks["a"].node_stamps if t % 1_000_000_000]
    assert len(nodes_at_sightings) == wrong.stats["factor_range_bearing"] == wrong.stats["gate_lockout_release"] < 17


def test_a_clock_jump_is_one_segment_and_a_late_map_still_counts():
    """A robot's stamps jump 10,000 s ahead (a restart, an NTP fix): the gap is one unknown-motion
    segment, not 10,000 keyframes. A landmark map published after 60 s of data is not 'too late' (it
    is time-invariant), and sightings of it go in."""
    from fleetloc.factors import LandmarkPosition, Odometry, RangeBearing

    s, psd = 1_000_000_000, ((1e-4, 0.0, 0.0), (0.0, 1e-4, 0.0), (0.0, 0.0, 1e-4))
    odo = lambda seq, t0: Odometry(robot="a", seq=seq, start_ns=t0, stamp_ns=t0 + s, twist=(0.0, 0.0, 0.0),  # noqa: E731
                                   twist_psd_3x3=psd)
    g = SharedGraph(GraphConfig(reference_robot="a"))
    g.process(odo(0, 0))
    g.process(odo(1, 10_000 * s))
    g.flush()
    assert len(g.tracks["a"].node_keys) == 3 and g.stats["keyframes_skipped_in_gaps"] == 9_999
    for k in range(60):
        g.process(odo(2 + k, (10_001 + k) * s))
    g.process(LandmarkPosition(robot="map", seq=0, stamp_ns=s, landmark="L", xy_m=(3.0, 0.0),
                               cov_2x2=((1e-6, 0.0), (0.0, 1e-6))))
    g.process(RangeBearing(robot="a", seq=100, stamp_ns=int(10_060.5 * s), target="L", target_kind="landmark",
                           range_m=3.0, bearing_rad=0.0, sigma_range_m=0.05, sigma_bearing_rad=0.01))
    g.flush()
    assert g.stats["too_late"] == 0 and g.stats["unknown_landmark"] == 0 and g.stats["factor_range_bearing"] == 1


def test_odometry_before_the_first_node_is_counted_not_a_crash():
    """Odometry that arrives after a later interval already started the robot's track ends before its
    first node: it is counted and dropped, and a measurement stamped there is counted as having no
    odometry, not an exception out of process() (which would fail the server's step)."""
    from fleetloc.factors import Odometry, RangeBearing

    s, psd = 1_000_000_000, ((1e-4, 0.0, 0.0), (0.0, 1e-4, 0.0), (0.0, 0.0, 1e-4))
    odo = lambda robot, seq, t0: Odometry(robot=robot, seq=seq, start_ns=t0, stamp_ns=t0 + s, twist=(0.5, 0.0, 0.0),  # noqa: E731
                                          twist_psd_3x3=psd)
    g = SharedGraph(GraphConfig(reference_robot="a"))
    for k in range(10):
        g.process(odo("a", k, 10 * s + k * s))
    g.process(odo("b", 1, 11 * s))
    g.process(odo("b", 0, 10 * s))
    g.process(RangeBearing(robot="a", seq=100, stamp_ns=int(10.5 * s), target="b", range_m=1.0, bearing_rad=0.1,
                           sigma_range_m=0.05, sigma_bearing_rad=0.01))
    g.flush()
    assert g.stats["odometry_before_first_node"] == 1 and g.stats["no_odometry_at_stamp"] == 1
    assert g.tracks["b"].starts[0] == 11 * s and g.estimate("b", int(10.5 * s)) is None


def test_refine_leaves_no_stale_estimate(scene):
    """After refine() (more iSAM2 iterations, e.g. at the end of a replay) estimate() reads the
    refined latest nodes and marginals, not those of the last flush."""
    g = SharedGraph(_cfg(scene))
    for o in scene.observations:  # one update for everything: far from converged
        g.process(o)
    g.flush()
    before = {r: g.estimate(r, g.tracks[r].node_stamps[-1]).xyt for r in ("r0", "r1", "r2")}
    g.refine(10)
    assert max(np.hypot(before[r][0] - g.estimate(r, g.tracks[r].node_stamps[-1]).xyt[0],
                        before[r][1] - g.estimate(r, g.tracks[r].node_stamps[-1]).xyt[1]) for r in before) > 1e-3
    for r in ("r0", "r1", "r2"):
        track = g.tracks[r]
        key, t = track.node_keys[-1], track.node_stamps[-1]
        est = g.estimate(r, t, with_cov=True)
        assert np.allclose(est.xyt, xyt(g.isam.calculateEstimatePose2(key)), atol=1e-12)
        assert np.allclose(est.cov, g.isam.marginalCovariance(key), atol=1e-12)


def test_duplicates_are_ignored(landmark_scene):
    """Every message sent twice, of every kind (odometry, the landmark map, measurements): each second
    copy is counted as a duplicate and changes nothing else, the same counters (a resent map puts no
    second prior on a landmark, resent odometry is no overlap), the same factor graph and bit for bit
    the same estimates."""
    sc = landmark_scene
    assert {o.KIND for o in sc.observations} == {"odometry", "landmark_position", "range_bearing"}
    cfg = GraphConfig(reference_robot=None)
    once, twice = _run(sc.observations, cfg), _run([x for o in sc.observations for x in (o, o)], cfg)
    assert twice.stats["duplicate"] == len(sc.observations)
    counters = lambda g: {k: v for k, v in g.stats.items() if k != "duplicate"}  # noqa: E731
    assert counters(twice) == counters(once)
    assert once.factor_graph().size() == twice.factor_graph().size()
    for r in ("r0", "r1"):
        a, b = once.estimate(r, sc.end_ns, with_cov=True), twice.estimate(r, sc.end_ns, with_cov=True)
        assert a.xyt == b.xyt and np.array_equal(a.cov, b.cov), r


def test_isam2_agrees_with_batch(scene):
    g = _run(scene.observations, _cfg(scene, tight=True))
    stamps = np.arange(scene.start_ns + 10**9, scene.end_ns, 10**9)
    batch, info = solve_batch_trajectories(g, stamps, ["r0", "r1", "r2"])
    assert info["final_error"] <= info["initial_error"]
    isam_final = g.factor_graph().error(g.isam.calculateEstimate())
    # LM from the insertion-time guesses and iSAM2 may settle in slightly different minima of the
    # robust cost: equal within 2%
    assert isam_final == pytest.approx(info["final_error"], rel=0.02)
    for r in ("r0", "r1", "r2"):
        a = g.estimate(r, int(stamps[-1]), with_cov=True)
        # iSAM2's partial (wildfire) back-substitution stops short of the exact optimum: its total
        # error is close (above) and each pose within one sigma of the LM solution
        assert _sigmas_apart(a, batch[r].xyt[-1]) < 1.0
    m = evaluate(batch, scene.truth)
    assert m["ate_rmse_m"] < 0.15


def test_landmarks_frame_without_any_known_start(landmark_scene):
    sc = landmark_scene
    g = _run(sc.observations, GraphConfig(reference_robot=None))
    assert g.linked == {"r0", "r1"}
    for r in ("r0", "r1"):
        xyt, _ = g.ref_T_odom(r)
        assert np.hypot(xyt[0] - sc.initial_poses[r][0], xyt[1] - sc.initial_poses[r][1]) < 0.15


def test_misassociated_link_does_not_corrupt_the_alignment(scene):
    """20% wrong-target measurements: RANSAC keeps them out of the alignment, Cauchy out of the solution."""
    from dataclasses import replace

    rng = random.Random(1)
    obs = []
    for o in scene.observations:
        if o.KIND == "range_bearing" and rng.random() < 0.2:
            wrong = next(r for r in ("r0", "r1", "r2") if r not in (o.robot, o.target))
            o = replace(o, target=wrong)
        obs.append(o)
    g = _run(obs, GraphConfig(reference_robot="r0", reference_pose=scene.initial_poses["r0"], robust="cauchy",
                              robust_k=1.0))
    xyt, _ = g.ref_T_odom("r1")
    assert np.hypot(xyt[0] - scene.initial_poses["r1"][0], xyt[1] - scene.initial_poses["r1"][1]) < 0.3


def test_known_starts_anchor_every_robot_without_islands(scene):
    cfg = GraphConfig(reference_robot="r0", reference_pose=scene.initial_poses["r0"],
                      known_starts=tuple((r, p) for r, p in scene.initial_poses.items() if r != "r0"))
    g = _run(scene.observations, cfg)
    assert g.linked == {"r0", "r1", "r2"} and g.stats["islands_merged"] == 0
    for r in ("r1", "r2"):
        xyt, _ = g.ref_T_odom(r)
        assert np.allclose(xyt, scene.initial_poses[r], atol=5e-3)


def test_surveyed_landmarks_get_leaf_copies_with_the_same_estimate(landmark_scene):
    """Landmarks with mm priors (sim_team: 1 mm) are surveyed (GraphConfig.surveyed_landmark_sigma_m):
    each measurement gets its own copy under the prior. The estimate is the shared-variable one's to
    well within its uncertainty, the shared variables see no measurement, and in bounded mode the
    copies leave with their poses instead of piling up."""
    sc = landmark_scene
    shared = _run(sc.observations, GraphConfig(reference_robot=None, surveyed_landmark_sigma_m=None))
    copied = _run(sc.observations, GraphConfig(reference_robot=None))
    n_landmark_meas = sum(o.KIND == "range_bearing" and o.target_kind == "landmark" for o in sc.observations)
    assert shared.stats["landmark_copies"] == 0 < copied.stats["landmark_copies"] <= n_landmark_meas
    keys = [k for k in copied.initial.keys() if copied.keys.is_landmark_copy(k)]
    assert len(keys) == copied.stats["landmark_copies"]
    for r in ("r0", "r1"):
        a, b = shared.estimate(r, sc.end_ns, with_cov=True), copied.estimate(r, sc.end_ns, with_cov=True)
        assert _sigmas_apart(a, b.xyt) < 0.05
    bounded = _run(sc.observations, GraphConfig(reference_robot=None, lag_s=5.0))
    assert bounded.stats["landmark_copies"] == copied.stats["landmark_copies"]
    in_smoother = bounded.isam.calculateEstimate()
    alive = [k for k in in_smoother.keys() if bounded.keys.is_landmark_copy(k)]
    assert 0 < len(alive) < copied.stats["landmark_copies"] / 3
    assert sum(bounded.keys.is_landmark_copy(k) for k in bounded.initial.keys()) == len(alive)


def test_an_unknown_robust_kernel_is_refused_at_construction():
    with pytest.raises(ValueError, match="unknown robust kernel 'cauhcy'"):
        SharedGraph(GraphConfig(robust="cauhcy"))
    with pytest.raises(ValueError, match="unknown robust kernel"):
        SharedGraph(GraphConfig(robust_verified="gauss"))


def test_batch_survives_a_failed_marginal(scene, monkeypatch):
    """LM with down-weighted outliers can leave a clique Cholesky calls indeterminate (seen on MRCLAM
    relative with 10% outliers): that key's covariance becomes NaN (NEES skips it), the rest stand."""
    import fleetloc.estimator.graph_methods as gm

    g = _run(scene.observations, _cfg(scene))
    stamps = np.arange(scene.start_ns + 10**9, scene.end_ns, 10**9)
    bad = g.tracks["r1"].node_keys[g.tracks["r1"].latest_node_before(int(stamps[5]))]

    class FailingMarginals(gtsam.Marginals):  # gtsam's own Marginals, failing at one key as it did there
        def marginalCovariance(self, key):
            if key == bad:
                raise RuntimeError("Indeterminant linear system detected while working near variable")
            return super().marginalCovariance(key)

    monkeypatch.setattr(gm.gtsam, "Marginals", FailingMarginals)
    batch, info = solve_batch_trajectories(g, stamps, ["r0", "r1", "r2"])
    assert info["marginal_failures"] == 1
    nan = ~np.isfinite(batch["r1"].cov).all(axis=(1, 2))
    assert 1 <= nan.sum() < len(nan) and np.isfinite(batch["r0"].cov).all()
    m = evaluate(batch, scene.truth)
    assert m["nees"] is not None and np.isfinite(m["nees"]) and m["ate_rmse_m"] < 0.15


def test_marginals_leave_out_a_bearing_at_zero_range(monkeypatch):
    """On MRCLAM relative with 10% outliers the LM optimum put robot5 12 um from robot3 under a
    misassociated bearing-range, and Cholesky refused the whole system. Here gtsam's Marginals is made
    to refuse the same way (any bearing-range with ends < 1 mm apart): the degenerate factor is left
    out, the rest gives the marginals."""
    import fleetloc.estimator.graph_methods as gm

    n3 = gtsam.noiseModel.Diagonal.Sigmas(np.array([0.01, 0.01, 0.01]))
    graph = gtsam.NonlinearFactorGraph()
    graph.add(gtsam.PriorFactorPose2(0, gtsam.Pose2(0, 0, 0), n3))
    graph.add(gtsam.BetweenFactorPose2(0, 1, gtsam.Pose2(1e-5, 0, 0), n3))
    graph.add(gtsam.BearingRangeFactorPose2(0, 1, gtsam.Rot2(0.3), 2.0,
                                            gtsam.noiseModel.Diagonal.Sigmas(np.array([0.011, 0.5]))))
    values = gtsam.Values()
    values.insert(0, gtsam.Pose2(0, 0, 0))
    values.insert(1, gtsam.Pose2(1e-5, 0, 0))

    class RefusingMarginals(gtsam.Marginals):
        def __init__(self, factors, solution):
            for i in range(factors.size()):
                f = factors.at(i)
                if isinstance(f, gtsam.BearingRangeFactorPose2):
                    d = solution.atPose2(f.keys()[0]).transformTo(solution.atPose2(f.keys()[1]).translation())
                    if np.linalg.norm(d) < 1e-3:
                        raise RuntimeError("Indeterminant linear system detected while working near variable 1")
            super().__init__(factors, solution)

    monkeypatch.setattr(gm.gtsam, "Marginals", RefusingMarginals)
    marginals, left_out = gm._marginals(graph, values)
    assert left_out == 1
    # what is left is the prior and the odometry: the second pose's covariance is their sum
    np.testing.assert_allclose(np.diag(marginals.marginalCovariance(1)), [2e-4, 2e-4, 2e-4], rtol=1e-3)
