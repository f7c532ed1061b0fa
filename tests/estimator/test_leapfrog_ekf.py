"""Leap-frog bearing-only EKF, the six-camera bearing rig and the hallway methods.

Noise-free run: a short simulated hallway (tools.experiments.homography_hallway) with every motion
noise term zero and no pixel noise; its rig bearings are replaced by the exact bearings from truth
(sigma 0.002 rad) so both estimators see the same, exact data.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from fleetloc.tools.experiments import homography_methods as methods
from fleetloc.tools.experiments.homography_hallway import HallwayConfig, simulate_hallway
from fleetloc.datasets.scenarios.homography_motion import MotionNoise
from fleetloc.estimator.baselines.bearing_rig import BearingRig, wrap
from fleetloc.estimator.baselines.leapfrog_ekf import LeapfrogEKF
from fleetloc.estimator.shared_graph import GraphConfig, SharedGraph
from fleetloc.factors import Bearing, Odometry, RelativePose

ZERO = MotionNoise(forward_bias_m=0.0, forward_sigma_m=0.0, forward_sigma_frac=0.0, lateral_sigma_m=0.0,
                   heading_sigma_rad=0.0, turn_pos_sigma_m=0.0, turn_bias_frac=0.0, turn_sigma_rad=0.0)


@pytest.fixture(scope="module")
def noise_free_run():
    cfg = HallwayConfig(length_m=0.8, noise=ZERO, pixel_sigma_px=0.0, false_blob_rate=0.0, track_s=12.0,
                        bearing_hz=2.0)
    run = simulate_hallway(cfg, np.random.default_rng(0))

    def exact(o):
        if not isinstance(o, Bearing):
            return o
        p, q = run.truth(o.robot, [o.stamp_ns])[0], run.truth(o.target, [o.stamp_ns])[0]
        return dataclasses.replace(o, bearing_rad=wrap(math.atan2(q[1] - p[1], q[0] - p[0]) - p[2]), sigma_rad=0.002)

    return dataclasses.replace(run, observations=[exact(o) for o in run.observations])


def test_ekf_and_graph_agree_on_a_noise_free_run(noise_free_run):
    run = noise_free_run
    ekf = LeapfrogEKF(dict(run.start_poses), run.schedule, max_wait_s=120.0)
    cfg = GraphConfig(reference_robot="A", reference_pose=run.start_poses["A"],
                      known_starts=(("B", run.start_poses["B"]), ("C", run.start_poses["C"])), keyframe_s=10.0,
                      window_s=600.0, max_wait_s=120.0, relinearize_threshold=1e-4, relinearize_skip=1)
    graph = SharedGraph(cfg)
    for o in run.observations:
        if isinstance(o, RelativePose):
            continue
        ekf.process(o)
        graph.process(o)
    ekf.finish()
    graph.flush()
    assert ekf.stats["applied"] > 50 and ekf.stats["moving_observer"] > 0 and ekf.stats["gated"] == 0
    assert graph.stats["factor_bearing"] > ekf.stats["applied"]  # the graph also takes moving observers
    for r in ("A", "B", "C"):
        truth = run.truth(r, [run.end_ns])[0]
        e, g = ekf.estimate(r, run.end_ns).xyt, graph.estimate(r, run.end_ns).xyt
        assert math.hypot(e[0] - g[0], e[1] - g[1]) < 1e-3
        assert abs(wrap(e[2] - g[2])) < 1e-3
        assert math.hypot(e[0] - truth[0], e[1] - truth[1]) < 1e-3


def test_noise_free_homography_chain_and_fused_graph_are_exact(noise_free_run):
    run = noise_free_run
    assert all(s.relative_pose is not None for s in run.steps)
    for outcome in (methods.homography_chaining(run), methods.fused_graph(run)):
        assert max(outcome.err_m.values()) < 2e-3, outcome.err_m


def test_leapfrog_refuses_moving_observers_and_other_kinds():
    t = 1_000_000_000
    ekf = LeapfrogEKF({"A": (0.0, 0.0, 0.0), "B": (1.0, 0.0, 0.0)}, [(t, 3 * t, "A")])
    assert ekf.mover_at(2 * t) == "A" and ekf.mover_at(4 * t) is None
    ekf.process(Bearing(robot="A", target="B", stamp_ns=2 * t, bearing_rad=0.0, sigma_rad=0.01))
    ekf.process(RelativePose(robot="B", target="A", stamp_ns=2 * t, pose_xyt=(-1.0, 0.0, 0.0),
                             cov_3x3=((1e-4, 0, 0), (0, 1e-4, 0), (0, 0, 1e-4))))
    assert ekf.stats["moving_observer"] == 1 and ekf.stats["ignored_kind"] == 1
    with pytest.raises(ValueError, match="bearing_sigma_scale"):
        LeapfrogEKF({"A": (0.0, 0.0, 0.0)}, [], bearing_sigma_scale=0.0)


def test_leapfrog_localizes_the_mover_from_two_stationary_robots():
    """B moves 1 m with biased odometry; A and C (known, stationary) take bearings: the EKF corrects B."""
    t0, dt = 1_000_000_000, 100_000_000
    start = {"A": (0.0, 0.0, 0.0), "B": (1.0, -1.0, math.pi / 2), "C": (2.0, 0.0, math.pi)}
    ekf = LeapfrogEKF(start, [(t0, t0 + 20 * dt, "B")], bearing_sigma_scale=1.0)
    psd = ((1e-4, 0, 0), (0, 1e-6, 0), (0, 0, 1e-4))
    for k in range(20):
        a, b = t0 + k * dt, t0 + (k + 1) * dt
        ekf.process(Odometry(robot="B", start_ns=a, stamp_ns=b, seq=k, twist=(0.6, 0.0, 0.0), twist_psd_3x3=psd))
        for o in ("A", "C"):
            ekf.process(Odometry(robot=o, start_ns=a, stamp_ns=b, seq=k, twist=(0.0, 0.0, 0.0),
                                 twist_psd_3x3=((1e-10, 0, 0), (0, 1e-10, 0), (0, 0, 1e-10))))
        yb = -1.0 + 0.5 * (k + 1) * dt * 1e-9  # truth: 0.5 m/s, the odometry says 0.6
        for o in ("A", "C"):
            p = start[o]
            bearing = wrap(math.atan2(yb - p[1], 1.0 - p[0]) - p[2])
            ekf.process(Bearing(robot=o, target="B", stamp_ns=b, seq=100 + k, bearing_rad=bearing, sigma_rad=0.005))
    ekf.finish()
    est = ekf.estimate("B", t0 + 20 * dt).xyt
    assert math.hypot(est[0] - 1.0, est[1] - 0.0) < 0.02  # dead reckoning would be 0.2 m off


def test_bearing_rig_calibration_and_blind_spots():
    rig = BearingRig.calibrated(np.random.default_rng(1))
    assert math.radians(0.1) < rig.sigma_rad < math.radians(0.6)  # paper: 0.38 deg mean, 0.29 deg std
    rng = np.random.default_rng(2)
    errs = []
    for ang in np.linspace(-math.pi, math.pi, 361):
        b = rig.measure((0.0, 0.0, 0.0), (1.5 * math.cos(ang), 1.5 * math.sin(ang)), rng, 1.0)
        if b is not None:
            errs.append(abs(wrap(b - ang)))
    assert np.mean(errs) < math.radians(0.6) and max(errs) < math.radians(3.0)
    assert rig.measure((0.0, 0.0, 0.0), (0.0, 1.5), None, 0.0) is None  # blind spot at +90 deg
    assert rig.measure((0.0, 0.0, 0.0), (0.0, -1.5), None, 0.0) is None  # and at -90 deg
    assert rig.measure((0.0, 0.0, 0.0), (1.5, 0.0), None, 0.0) is not None
    assert rig.measure((0.0, 0.0, 0.0), (9.0, 0.0), None, 0.0) is None  # beyond max range


def test_odometry_of_the_run_is_consistent_with_its_covariance():
    """Each motion's error e = Log(Exp(xi)^-1 D_true) against its stated covariance C: e^T C^-1 e is
    chi2(3), mean 3. Over the 48 motions of a 3 m hallway the mean is 3.17 (measured; seeds 1-8:
    2.35-3.56), the mean's spread sqrt(6 / 48) = 0.35: 1.5-5 is over 4 spreads from 3 either way, and
    it refuses C overstated 3x (1.06) or understated 2x (6.33), which a one-sided `< 9` would pass."""
    run = simulate_hallway(HallwayConfig(length_m=3.0, track_s=10.0), np.random.default_rng(3))
    import gtsam

    nees = []
    for o in run.observations:
        if isinstance(o, Odometry) and o.robot != "C" and o.twist != (0.0, 0.0, 0.0):  # motions (not standing)
            p0, p1 = run.truth(o.robot, [o.start_ns])[0], run.truth(o.robot, [o.stamp_ns])[0]
            d = gtsam.Pose2(*p0).between(gtsam.Pose2(*p1))
            xi, cov = o.increment()  # delta or twist form (a half turn is sent as a twist)
            e = np.asarray(gtsam.Pose2.Logmap(gtsam.Pose2.Expmap(xi).between(d)))
            nees.append(float(e @ np.linalg.solve(cov, e)))
    assert len(nees) >= 40 and 1.5 < np.mean(nees) < 5.0


def _with_stated_noise(o, rng):
    """`o` with noise drawn from its own stated covariance, as the graph's factors model it: a bearing
    + N(0, sigma^2); a relative pose or an odometry increment Exp(xi) right-multiplied by Exp(d),
    d ~ N(0, its covariance) (GTSAM's between-factor error Log(z^-1 T_i^-1 T_j))."""
    import gtsam

    from fleetloc.factors.odometry import log_xyt

    if isinstance(o, Bearing):
        return dataclasses.replace(o, bearing_rad=o.bearing_rad + rng.normal(0.0, o.sigma_rad))
    if isinstance(o, RelativePose):
        p = gtsam.Pose2(*o.pose_xyt).compose(gtsam.Pose2.Expmap(rng.multivariate_normal(np.zeros(3), o.cov_3x3)))
        return dataclasses.replace(o, pose_xyt=(p.x(), p.y(), p.theta()))
    if isinstance(o, Odometry):
        xi, cov = o.increment()
        p = gtsam.Pose2.Expmap(xi).compose(gtsam.Pose2.Expmap(rng.multivariate_normal(np.zeros(3), cov)))
        if o.delta_xyt is not None:
            return dataclasses.replace(o, delta_xyt=(p.x(), p.y(), p.theta()))
        xi2 = log_xyt(p.x(), p.y(), xi[2] + wrap(p.theta() - xi[2]))  # the turn's angle kept unwrapped
        return dataclasses.replace(o, twist=tuple(v / o.duration_s for v in xi2))
    return o


def test_fused_graph_reports_its_own_final_uncertainty(noise_free_run):
    """The graph's final sigma (sqrt trace P_xy: its expected RMS position error) is what its own noise
    models give. On the noise-free run it is 0.50 mm (A) / 0.53 mm (B) and the error ~5 um; with noise
    drawn from every observation's stated covariance (16 draws) the error is err ~ sigma:
    q = mean (err / sigma)^2 is 0.85 measured (1 if consistent; over 40 draws 0.91, every 16-draw
    block 0.80-1.10). Required 0.45 < q < 2.2 (RMS error / sigma between 0.67 and 1.48): a
    covariance inflated 4x gives q = 0.21 and fails (0 < sigma < 5 mm alone would pass it), as does
    one understated 4x (q = 3.4)."""
    sigma = methods.fused_graph(noise_free_run).info["final_sigma_m"]
    assert set(sigma) == {"A", "B"} and all(0.0 < s < 5e-3 for s in sigma.values()), sigma
    q = []
    for seed in range(16):
        rng = np.random.default_rng(100 + seed)
        noisy = dataclasses.replace(noise_free_run,
                                    observations=[_with_stated_noise(o, rng) for o in noise_free_run.observations])
        out = methods.fused_graph(noisy)
        for r in ("A", "B"):
            s = out.info["final_sigma_m"][r]
            assert abs(s - sigma[r]) < 0.01 * sigma[r], (seed, r, s, sigma)  # sub-mm noise: the same linearisation
            q.append((out.err_m[r] / s) ** 2)
    assert 0.45 < np.mean(q) < 2.2, np.mean(q)


def test_bearings_taken_during_a_half_turn_fit_the_graph():
    """C turns in place by pi (+1% bias: 3.17 rad) and takes exact rig-style bearings to a standing A
    every 0.5 s. The odometry of that turn must be interpolated the way C turned (the twist form,
    homography_motion.RobotPath.odometry): every bearing then fits, with no robust kernel."""
    from fleetloc.tools.experiments.homography_hallway import T0_NS, number_observations
    from fleetloc.datasets.scenarios.homography_motion import DiffDrive, RobotPath

    drive = DiffDrive(noise=MotionNoise(turn_sigma_rad=0.0, turn_pos_sigma_m=0.0))
    rng = np.random.default_rng(0)
    a, c = RobotPath("A", (1.0, 0.0, 0.0), T0_NS), RobotPath("C", (0.0, 0.0, 0.3), T0_NS)
    drive.turn(c, math.pi, rng)
    drive.wait_until(a, c.t_ns)
    obs = [o for p in (a, c) for o in p.odometry()]
    for t in range(T0_NS + 250_000_000, c.t_ns, 500_000_000):
        p, q = c.poses_at(np.array([t]))[0], a.poses_at(np.array([t]))[0]
        obs.append(Bearing(robot="C", target="A", stamp_ns=t, sigma_rad=0.002,
                           bearing_rad=wrap(math.atan2(q[1] - p[1], q[0] - p[0]) - p[2])))
    graph = SharedGraph(GraphConfig(reference_robot="A", reference_pose=a.pose, known_starts=(("C", (0.0, 0.0, 0.3)),),
                                    robust="none", window_s=600.0, max_wait_s=120.0))
    for o in number_observations(obs):
        graph.process(o)
    graph.flush()
    assert graph.stats["factor_bearing"] >= 15
    fg, est = graph.factor_graph(), graph.isam.calculateEstimate()
    assert fg.error(est) < 1.0  # a bearing off by the wrong-way interpolation costs ~1e5


def test_bearing_rig_sigma_covers_its_working_range():
    """The stated sigma is the calibration RMS over the rig's working range (0.3-3 m): held-out bearings
    at uniform ranges there (parallax of the off-centre cameras included) match it. Calibrated at
    0.8-3 m only, the sigma was 5 mrad against ~8 mrad held out (25 mrad at 0.3-0.5 m)."""
    for seed in (1, 2, 3):
        rig = BearingRig.calibrated(np.random.default_rng(seed))
        rng = np.random.default_rng(10 + seed)
        errs = []
        while len(errs) < 2000:
            ang, r = rng.uniform(-math.pi, math.pi), rng.uniform(0.3, 3.0)
            b = rig.measure((0.0, 0.0, 0.0), (r * math.cos(ang), r * math.sin(ang)), rng, 1.0)
            if b is not None:
                errs.append(wrap(b - ang))
        rms = float(np.sqrt(np.mean(np.square(errs))))
        assert 0.7 < rms / rig.sigma_rad < 1.35, (seed, rms, rig.sigma_rad)


# ---------------------------------------------------------------- the leap-frog protocol (native formation)

def _sequence_ends(run) -> list[int]:
    sch = run.schedule
    return [b for i, (_, b, m) in enumerate(sch) if i == len(sch) - 1 or sch[i + 1][2] != m]


@pytest.fixture(scope="module")
def native_run():
    from fleetloc.tools.experiments.homography_leapfrog import LeapfrogConfig, simulate_leapfrog

    return simulate_leapfrog(LeapfrogConfig(length_m=4.0), np.random.default_rng(3))


def test_leapfrog_formation_keeps_its_160_cm_triangle(native_run):
    """The mover leaps through the gap to its mirror image: after every role change the three robots
    are again 160 cm apart (a slot one triangle height ahead of the midpoint shrinks it until robots meet)."""
    run = native_run
    ends = _sequence_ends(run)
    assert len(ends) >= 5 and len({m for _, _, m in run.schedule}) == 3  # every robot takes its turn
    for t in ends:
        p = {n: run.truth(n, [t])[0][:2] for n in run.paths}
        for a, b in (("R1", "R2"), ("R2", "R3"), ("R1", "R3")):
            assert abs(math.hypot(*(p[a] - p[b])) - 1.6) < 0.08, (t, a, b)
    assert min(run.paths[n].pose[0] for n in run.paths) >= 4.0


def test_leapfrog_bearings_are_taken_after_each_movement_with_everybody_standing(native_run):
    run = native_run
    bearings = [o for o in run.observations if isinstance(o, Bearing)]
    stamps = sorted({o.stamp_ns for o in bearings})
    assert all(not (a <= t <= b) for t in stamps for a, b, _ in run.schedule)  # nobody moves at a bearing
    # one bearing set after every movement interval (pairs, blind-spot steps, final turns)
    assert len(stamps) == run.stats["bearing_sets"] == len(run.schedule)
    assert run.stats["blind_steps"] > 0  # the rig's blind spots do trigger the extra go-straight motions
    for a, b, _ in run.schedule:
        assert any(b < t <= b + 1_000_000_000 for t in stamps)
    ekf = LeapfrogEKF(dict(run.start_poses), run.schedule, max_wait_s=120.0)
    for o in run.observations:
        ekf.process(o)
    ekf.finish()
    assert ekf.stats["moving_observer"] == 0 and ekf.stats["applied"] >= len(bearings) - 2


def test_mirror_and_literal_targets():
    from fleetloc.tools.experiments.homography_leapfrog import mirror

    m = mirror(np.array([-1.0, 0.3]), np.array([0.0, 1.0]), np.array([0.0, -1.0]))
    assert np.allclose(m, [1.0, 0.3])
    t = 1_000_000_000
    ekf = LeapfrogEKF({"A": (0.0, 0.0, 0.0), "B": (1.0, 0.0, math.pi), "C": (0.5, 1.0, 0.0)}, [(t, 2 * t, "B")],
                      targets="mover")
    assert ekf.current_mover(3 * t) == "B" and ekf.current_mover(t // 2) is None
    ekf.process(Bearing(robot="A", target="C", stamp_ns=3 * t, bearing_rad=1.1, sigma_rad=0.01))  # not the mover
    ekf.process(Bearing(robot="B", target="A", stamp_ns=3 * t, bearing_rad=0.0, sigma_rad=0.01))  # the mover's own
    assert ekf.stats["not_of_mover"] == 2
    with pytest.raises(ValueError, match="targets"):
        LeapfrogEKF({"A": (0.0, 0.0, 0.0)}, [], targets="all")


def test_paper_sim_gaussian_bearings_have_the_stated_noise():
    """bearing_noise="gaussian": the exact bearing + N(0, 1 deg^2) where the rig sees the target,
    sigma_rad stated as 1 deg (the paper's simulated bearings)."""
    from fleetloc.tools.experiments.homography_leapfrog import LeapfrogConfig, simulate_leapfrog

    run = simulate_leapfrog(LeapfrogConfig(length_m=6.0, bearing_noise="gaussian"), np.random.default_rng(4))
    errs = []
    for o in run.observations:
        if isinstance(o, Bearing):
            p, q = run.truth(o.robot, [o.stamp_ns])[0], run.truth(o.target, [o.stamp_ns])[0]
            errs.append(wrap(o.bearing_rad - (math.atan2(q[1] - p[1], q[0] - p[0]) - p[2])))
            assert o.sigma_rad == pytest.approx(math.radians(1.0))
    assert len(errs) > 200
    assert abs(np.mean(errs)) < 0.2 * math.radians(1.0)
    assert 0.85 < np.std(errs) / math.radians(1.0) < 1.15
    with pytest.raises(ValueError, match="bearing_noise"):
        LeapfrogConfig(bearing_noise="uniform")
