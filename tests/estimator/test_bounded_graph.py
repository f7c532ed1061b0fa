"""SharedGraph's bounded mode (GraphConfig.lag_s, estimator.bounded) on simulated teams with truth."""

from __future__ import annotations

from dataclasses import replace

import gtsam
import numpy as np
import pytest

from fleetloc.datasets.sim_team import SimNoise, simulate_team
from fleetloc.estimator.bounded import Dedup
from fleetloc.estimator.metrics import evaluate, truth_at
from fleetloc.estimator.shared_graph import GraphConfig, SharedGraph
from fleetloc.estimator.types import Trajectory
from fleetloc.factors import Odometry, RangeBearing


def _feed(graph, observations, flush_every_ns=200_000_000, on_flush=None):
    """Stream in stamp order, flushing every 0.2 s of data; online estimates at each whole second."""
    online: dict[str, list] = {}
    nxt = (observations[0].stamp_ns // flush_every_ns + 1) * flush_every_ns
    for o in observations:
        while o.stamp_ns > nxt:
            graph.flush()
            if nxt % 1_000_000_000 == 0:
                for r in graph.tracks:
                    e = graph.estimate(r, nxt)
                    if e is not None and e.linked:
                        online.setdefault(r, []).append(e)
            if on_flush is not None:
                on_flush(graph, nxt)
            nxt += flush_every_ns
        graph.process(o)
    graph.flush()
    return {r: Trajectory.from_estimates(v) for r, v in online.items()}


def _cfg(scene, **kw):
    return GraphConfig(reference_robot="r0", reference_pose=scene.initial_poses["r0"], **kw)


@pytest.fixture(scope="module")
def long_scene():
    # 4 robots, 90 s, odometry 20 Hz, range-bearing 2 Hz (noise: datasets.sim_team.SimNoise defaults)
    return simulate_team(4, 90.0, seed=11, noise=SimNoise())


def _python_state(g: SharedGraph) -> dict[str, int]:
    d = g.diagnostics()
    return {**d.footprint, "isam2": d.variables}


def test_variables_and_python_state_stay_bounded(long_scene):
    lag_s = 6.0
    g = SharedGraph(_cfg(long_scene, lag_s=lag_s, marginalize_every_s=1.0))
    samples = []
    _feed(g, long_scene.observations,
          on_flush=lambda graph, t: samples.append((t, _python_state(graph))) if t % 5_000_000_000 == 0 else None)
    assert g.linked == {"r0", "r1", "r2", "r3"}
    assert g.stats["marginalized"] > 0
    # nodes per robot per second: keyframes (1 Hz) + measurement stamps (2 Hz, shared by both ends)
    per_s = 4 * 3.0
    later = [s for t, s in samples if t - long_scene.start_ns > 30e9]
    for s in later:
        assert s["isam2"] <= (lag_s + 1.0 + 1.0) * per_s + 4, s
        # the Python side is cut to the same window (odometry at 20 Hz, dedup also holds measurements)
        assert s["nodes"] <= s["isam2"] + 4 and s["guesses"] <= s["isam2"] + 4 and s["initial"] <= s["isam2"]
        assert s["segments"] <= s["nodes"]
        assert s["odometry"] <= 4 * 20 * (lag_s + 3.0)
        assert s["dedup"] <= 4 * (20 + 2 * 3) * (lag_s + 1.0)
    # flat: the last sample holds no more than the first one after the window filled, plus slack
    assert later[-1]["isam2"] <= later[0]["isam2"] * 1.3
    # the unbounded graph holds every node: many times more
    total_nodes = g.diagnostics().footprint["nodes_created"]
    assert total_nodes > 5 * g.variable_count()


def test_bounded_estimates_agree_with_unbounded():
    scene = simulate_team(3, 40.0, seed=3, noise=SimNoise())
    full = SharedGraph(_cfg(scene))
    online_full = _feed(full, scene.observations)
    bounded = SharedGraph(_cfg(scene, lag_s=8.0))
    online_bounded = _feed(bounded, scene.observations)
    assert bounded.stats["marginalized"] > 0 and bounded.linked == full.linked == {"r0", "r1", "r2"}
    # settling updates from outside (as Isam2Method.finish does) marginalise nothing behind its back
    n = bounded.variable_count()
    for _ in range(2):
        bounded.isam.update()
    assert bounded.isam.calculateEstimate().size() == n
    a, b = evaluate(online_full, scene.truth), evaluate(online_bounded, scene.truth)
    # information older than 8 s enters only as a linear Gaussian marginal: the online estimates at
    # each second differ by under 4 cm RMS (8 cm at most), and the ATE by under 2 cm
    for r in ("r0", "r1", "r2"):
        fa, fb = online_full[r], online_bounded[r]
        assert np.array_equal(fa.stamps_ns, fb.stamps_ns)
        d = np.hypot(*(fa.xyt[:, :2] - fb.xyt[:, :2]).T)
        assert np.sqrt(np.mean(d**2)) < 0.04 and d.max() < 0.08, r
    assert abs(b["ate_rmse_m"] - a["ate_rmse_m"]) < 0.02
    assert b["coverage"] == a["coverage"]
    for r in ("r0", "r1", "r2"):
        ea = full.estimate(r, scene.end_ns, with_cov=True)
        eb = bounded.estimate(r, scene.end_ns, with_cov=True)
        # latest poses within 5 cm / 0.01 rad of each other and within 2 sigma (the unbounded estimate's)
        assert np.hypot(ea.xyt[0] - eb.xyt[0], ea.xyt[1] - eb.xyt[1]) < 0.05, r
        assert abs(ea.xyt[2] - eb.xyt[2]) < 0.01, r
        e = np.asarray(gtsam.Pose2(*ea.xyt).localCoordinates(gtsam.Pose2(*eb.xyt)))
        assert e @ np.linalg.solve(ea.cov, e) < 4.0, r
        # ref_T_odom stays available after the first node left the window: frozen with its last marginal
        first = bounded.keys.pose(r, 0)
        assert first not in bounded.tracks[r].node_keys
        xyt, cov = bounded.ref_T_odom(r)
        truth = scene.initial_poses[r]
        err = np.asarray(gtsam.Pose2(*xyt).localCoordinates(gtsam.Pose2(*truth)))
        assert np.hypot(err[0], err[1]) < 0.3 and abs(err[2]) < 0.2
        # chi-square 3 dof, 99%; one sample: its mean over seeds is checked in the next test
        assert cov is not None and err @ np.linalg.solve(cov, err) < 11.34


def test_frozen_ref_T_odom_covariance_matches_its_error_over_seeds():
    """The frozen ref_T_odom (value and marginal when its key left the 8 s window) against the true
    start pose: one scene's NEES is one sample, so over 20 seeds (r1 and r2 each) its mean, 3 for a
    consistent marginal. Measured: 3.42 (over seeds 0-59: 3.35, every 20-seed block 2.54-4.28).
    Required 1.5 < mean < 8: a frozen covariance inflated 4x gives 0.86 and fails, as does one
    understated 4x (13.7)."""
    nees = []
    for seed in range(20):
        scene = simulate_team(3, 40.0, seed=seed, noise=SimNoise())
        g = SharedGraph(_cfg(scene, lag_s=8.0))
        _feed(g, scene.observations)
        assert g.linked == {"r0", "r1", "r2"}, seed
        for r in ("r1", "r2"):
            assert g.keys.pose(r, 0) not in g.tracks[r].node_keys, (seed, r)  # frozen, not read live
            xyt, cov = g.ref_T_odom(r)
            err = np.asarray(gtsam.Pose2(*xyt).localCoordinates(gtsam.Pose2(*scene.initial_poses[r])))
            nees.append(float(err @ np.linalg.solve(cov, err)))
    assert 1.5 < np.mean(nees) < 8.0, np.mean(nees)


def test_late_data_older_than_the_lag_is_counted_not_applied():
    scene = simulate_team(3, 30.0, seed=4, noise=SimNoise())
    cut = scene.start_ns + 25_000_000_000
    head = [o for o in scene.observations if o.stamp_ns <= cut]
    g = SharedGraph(_cfg(scene, lag_s=5.0, marginalize_every_s=0.0))
    _feed(g, head)
    before = g.estimate("r1", cut)
    size = g.variable_count()
    factors = g.factor_graph().size()
    # a measurement and an odometry interval 10 s old (older than the 5 s lag), new seqs
    old_t = cut - 10_000_000_000
    late = [RangeBearing(robot="r1", stamp_ns=old_t, seq=10**6, target="r2", range_m=1.0, bearing_rad=0.1,
                         sigma_range_m=0.05, sigma_bearing_rad=0.01),
            Odometry(robot="r2", stamp_ns=old_t, start_ns=old_t - 50_000_000, seq=10**6 + 1, twist=(0.1, 0.0, 0.0),
                     twist_psd_3x3=((1e-4, 0, 0), (0, 1e-4, 0), (0, 0, 1e-4)))]
    # and one just inside the late window but before r1's oldest node kept is impossible by construction:
    # the window is lag_s - keyframe_s, so a node before it always exists
    n0 = g.stats["too_late"]
    for o in late:
        g.process(o)
    g.flush()
    assert g.stats["too_late"] == n0 + 2
    assert g.variable_count() == size and g.factor_graph().size() == factors
    after = g.estimate("r1", cut)
    assert np.allclose(before.xyt, after.xyt)
    # estimates inside the lag still answer (from a node kept); before the oldest node kept: None
    inside = g.estimate("r1", cut - 3_000_000_000)
    true_inside = truth_at(scene.truth["r1"], np.array([cut - 3_000_000_000]))[0][0]
    assert inside is not None and np.hypot(*(np.array(inside.xyt[:2]) - true_inside[:2])) < 0.3
    assert g.estimate("r1", cut - 20_000_000_000) is None
    # a late measurement inside the window still lands where it belongs (segment split); it agrees with
    # the estimate, so the gate lets it in (a refused one would leave the graph as it was)
    splits = g.stats["segment_split"]
    mid = scene.start_ns + 23_010_000_000
    a, b = gtsam.Pose2(*g.estimate("r1", mid).xyt), gtsam.Pose2(*g.estimate("r2", mid).xyt)
    q = a.transformTo(b.translation())
    g.process(RangeBearing(robot="r1", stamp_ns=mid, seq=10**6 + 2, target="r2", range_m=float(np.hypot(*q)),
                           bearing_rad=float(np.arctan2(q[1], q[0])), sigma_range_m=0.05, sigma_bearing_rad=0.01))
    g.flush()
    assert g.stats["segment_split"] == splits + 2


def test_dedup_memory_is_bounded_and_exact_inside_the_window():
    d = Dedup()
    step = 50_000_000
    for seq in range(20_000):
        t = seq * step
        assert not d.seen("r1", "b", seq)
        d.add("r1", "b", seq, t)
        if seq % 20 == 0:
            d.forget_before(t - 5_000_000_000)
        if seq > 200:
            assert d.seen("r1", "b", seq - 80)  # 4 s old, inside the 5 s window: remembered exactly
            assert not d.seen("r1", "b", seq - 150) and d.forgotten("r1", "b", seq - 150)  # 7.5 s old
    assert len(d) <= 5_000_000_000 // step + 21
    assert not d.seen("r1", "b", 3) and d.forgotten("r1", "b", 3)  # below the high-water mark
    assert not d.forgotten("r1", "b", 19_999) and not d.seen("r1", "other-boot", 3)


def test_graph_dedup_stays_bounded_and_duplicates_are_ignored(long_scene):
    """Every message (odometry and measurements) sent twice in bounded mode: each second copy is a
    duplicate, none is taken as an odometry overlap, and the dedup memory holds only the window."""
    obs = long_scene.observations
    g = SharedGraph(_cfg(long_scene, lag_s=5.0))
    _feed(g, [x for o in obs for x in (o, o)])
    assert g.stats["duplicate"] == len(obs) and g.stats.get("odometry_overlap", 0) == 0
    assert g.diagnostics().footprint["dedup"] < len(obs) / 5


def test_island_that_links_late_keeps_a_bounded_island_and_a_right_frame(long_scene):
    """r3's measurements are withheld for 40 s: its island (odometry only) is cut to the window, then
    it links and its ref_T_odom is read through the oldest node it kept."""
    t_link = long_scene.start_ns + 40_000_000_000
    obs = [o for o in long_scene.observations
           if not (o.KIND == "range_bearing" and "r3" in (o.robot, o.target) and o.stamp_ns < t_link)]
    g = SharedGraph(_cfg(long_scene, lag_s=6.0))
    sizes = []
    _feed(g, obs, on_flush=lambda graph, t: sizes.append(graph.timeline.local_size("r3"))
          if "r3" in graph.islands and t > long_scene.start_ns + 20e9 else None)
    # keyframes only while unlinked: ~lag_s of them; the factor list is compacted (40 s of segments)
    assert sizes and max(v for v, _ in sizes) <= 6 * 1 + 4 and max(f for _, f in sizes) <= 2 * 10 + 16
    assert g.stats["islands_merged"] == 3 and g.stats["segment_split"] > 0
    assert "r3" in g.linked
    xyt, cov = g.ref_T_odom("r3")
    truth = long_scene.initial_poses["r3"]
    err = np.asarray(gtsam.Pose2(*xyt).localCoordinates(gtsam.Pose2(*truth)))
    # ~34 s of dead reckoning lie between the start and the oldest node kept: its drift is in the error
    # and in the covariance (chi-square, 3 dof, 99%)
    assert np.hypot(err[0], err[1]) < 1.5 and abs(err[2]) < 0.5
    assert err @ np.linalg.solve(cov, err) < 11.34
    end = g.estimate("r3", long_scene.end_ns)
    true_end = truth_at(long_scene.truth["r3"], np.array([long_scene.end_ns]))[0][0]
    assert end.linked and np.hypot(*(np.array(end.xyt[:2]) - true_end[:2])) < 0.3


def test_an_island_aligned_by_measurements_that_left_the_window_still_merges():
    """MRCLAM sample, relative mode, 20 s with a 3 s lag: robot2's island is aligned by range-bearings
    whose robot1 nodes have been marginalised, so only the in-window one is replayed at the merge; a
    range-bearing fixes 2 of 3 DOF, and without the merge's gauge prior iSAM2 found the system
    indeterminate (RuntimeError). With it every robot the unbounded graph links is linked here too,
    with finite estimates close to the unbounded ones."""
    from fleetloc.estimator.graph_methods import Isam2Method
    from fleetloc.estimator.replay import eval_stamps, graph_config_for, run_online
    from fleetloc.tools.sources import load_source

    data = load_source("sample:mrclam6", "relative", 20.0, warn=False)
    robots, stamps = sorted(data.initial_poses), eval_stamps(data.start_ns, data.end_ns, 1.0)
    runs = {}
    for lag in (None, 3.0):
        method = Isam2Method(graph_config_for(data, GraphConfig(lag_s=lag)))
        runs[lag] = (method.graph, evaluate(run_online(method, data, stamps, robots)[0], data.truth))
    (full, m_full), (bounded, m_bounded) = runs[None], runs[3.0]
    assert bounded.stats["island_merge_priors"] == bounded.stats["islands_merged"] >= 2
    assert bounded.linked == full.linked and len(full.linked) >= 3
    assert m_bounded["ate_rmse_m"] < 1.5 * m_full["ate_rmse_m"] and np.isfinite(m_bounded["nees"])


def test_config_checks():
    with pytest.raises(ValueError, match="lag_s"):
        SharedGraph(GraphConfig(lag_s=1.5))
    with pytest.raises(ValueError, match="lag_s"):
        SharedGraph(GraphConfig(lag_s=-1.0))
    cfg = replace(GraphConfig(), lag_s=None)
    assert not SharedGraph(cfg).diagnostics().bounded


def test_robot_silent_longer_than_the_lag_resumes_linked(long_scene):
    """r1 publishes nothing from 15 s to 30 s (lag 5 s): its last node is kept, not marginalised, so
    it resumes in the reference frame where it stopped instead of starting a new island. (The
    simulated r1 keeps driving while silent; the graph takes the 15 s gap as unknown motion
    (GraphConfig.gap_still_s) and both graphs end ~0.4-0.5 m off, 5.9 m if the gap were taken as
    standing still: the bounded one is compared with the unbounded one on the same stream, and the
    two must agree well within the bounded one's uncertainty; measured 0.10 m apart at sigma 0.13-0.18 m.)"""
    gap = (long_scene.start_ns + 15_000_000_000, long_scene.start_ns + 30_000_000_000)
    obs = [o for o in long_scene.observations
           if not ("r1" in (o.robot, getattr(o, "target", None)) and gap[0] < o.stamp_ns <= gap[1])]
    g = SharedGraph(_cfg(long_scene, lag_s=5.0))
    during = []
    _feed(g, obs, on_flush=lambda graph, t: during.append(len(graph.tracks["r1"].node_keys))
          if gap[0] + 10e9 < t <= gap[1] else None)
    assert during and min(during) >= 1  # r1 kept its last node through the silence
    assert "r1" in g.linked and g.stats["islands_merged"] == 3 and g.stats["marginalized"] > 0
    full = SharedGraph(_cfg(long_scene))
    _feed(full, obs)
    end, end_full = g.estimate("r1", long_scene.end_ns, with_cov=True), full.estimate("r1", long_scene.end_ns)
    c, s_ = np.cos(end.xyt[2]), np.sin(end.xyt[2])
    d = np.array([[c, s_], [-s_, c]]) @ (np.array(end_full.xyt[:2]) - np.array(end.xyt[:2]))  # in r1's body frame
    assert end.linked and float(d @ np.linalg.solve(end.cov[:2, :2], d)) < 1.0
    assert g.ref_T_odom("r1") is not None


def test_deferred_marginalisation_matches_marginalising_in_flush(long_scene):
    """A server's order: flush(marginalize=False), read, then marginalize() in the idle time."""
    inline = SharedGraph(_cfg(long_scene, lag_s=6.0))
    deferred = SharedGraph(_cfg(long_scene, lag_s=6.0))
    calls = []
    flush = deferred.flush
    deferred.flush = lambda marginalize=True: flush(marginalize=False)
    a = _feed(inline, long_scene.observations)
    b = _feed(deferred, long_scene.observations, on_flush=lambda graph, t: calls.append(graph.marginalize()))
    assert sum(calls) == deferred.stats["marginalized"] > 0 and 0 < sum(c > 0 for c in calls) < len(calls) / 5
    assert SharedGraph(_cfg(long_scene)).marginalize() == 0  # default mode: nothing to do
    assert abs(deferred.variable_count() - inline.variable_count()) <= 4 * 3 * 2
    # the marginalisation lands in its own update instead of the next data update: the online
    # estimates move by a few cm at most (measured 2.4 cm), as any change of iSAM2's update schedule does
    for r in a:
        d = np.hypot(*(a[r].xyt[:, :2] - b[r].xyt[:, :2]).T)
        assert d.max() < 0.05, r
