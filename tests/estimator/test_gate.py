"""The graph's innovation gate (estimator.gate): its d^2 against a hand-derived one, and in the graph."""

from __future__ import annotations

import math
import random
from dataclasses import replace

import gtsam
import numpy as np
import pytest
from scipy.stats import chi2

from fleetloc.datasets.sim_team import SimNoise, simulate_team
from fleetloc.estimator.gate import Gate
from fleetloc.estimator.measurement_model import linearize
from fleetloc.estimator.shared_graph import GraphConfig, SharedGraph
from fleetloc.factors.range import Range
from fleetloc.factors.odometry import adjoint_inverse, xyt
from fleetloc.factors.range_bearing import RangeBearing


def test_d2_is_the_innovation_mahalanobis_distance():
    """Range to a landmark from a pose with covariance P: S = h P h^T + sigma^2 with h the range
    Jacobian in the body tangent (d r / d(x, y, theta) = -(q_x, q_y, 0) / r, q in the body frame)."""
    pose, point, z, sigma = gtsam.Pose2(1.0, 2.0, 0.3), np.array([4.0, 6.0]), 5.3, 0.1
    p = np.diag([0.04, 0.09, 0.01])
    obs = Range(robot="r1", stamp_ns=1, target="L1", target_kind="landmark", range_m=z, sigma_m=sigma)
    q = pose.transformTo(point)
    r = float(np.linalg.norm(q))
    h = np.array([-q[0] / r, -q[1] / r, 0.0])
    expected = (z - r) ** 2 / (h @ p @ h + sigma ** 2)
    test = Gate().test(linearize(obs, xyt(pose), point), (p, None))
    assert test.dim == 1 and np.isclose(test.d2, expected, rtol=1e-9)
    assert np.isclose(test.spread, (h @ p @ h + sigma ** 2) / sigma ** 2, rtol=1e-9)
    assert Gate(0.99).test(linearize(obs, xyt(pose), point), (p, None)).passed == (expected <= chi2.ppf(0.99, 1))
    # an exact pose: S = sigma^2, spread 1
    exact = Gate().test(linearize(obs, xyt(pose), point), (None, None))
    assert np.isclose(exact.d2, (z - r) ** 2 / sigma ** 2, rtol=1e-9) and np.isclose(exact.spread, 1.0)


@pytest.mark.parametrize("q", [0.99, 0.99999])
def test_a_two_dimensional_innovation_is_gated_at_the_two_dof_quantile(q):
    """From an exact pose S = R, so a range-bearing whose range is k sigma off (bearing exact) has
    d^2 = k^2. Halfway between the 1- and 2-dof chi-square quantiles of q it passes (a 1-dof limit
    would refuse it); 1 % beyond the 2-dof quantile it is refused (a 3-dof limit would pass it)."""
    pose, point, sigma = gtsam.Pose2(1.0, 2.0, 0.3), np.array([4.0, 6.0]), 0.05
    q_body = pose.transformTo(point)
    lo, hi = chi2.ppf(q, 1), chi2.ppf(q, 2)
    for d2, passed in ((0.5 * (lo + hi), True), (1.01 * hi, False)):
        obs = RangeBearing(robot="r1", stamp_ns=1, target="L1", target_kind="landmark",
                           range_m=float(np.hypot(*q_body)) + math.sqrt(d2) * sigma,
                           bearing_rad=math.atan2(q_body[1], q_body[0]), sigma_range_m=sigma, sigma_bearing_rad=0.01)
        test = Gate(q).test(linearize(obs, xyt(pose), point), (None, None))
        assert test.dim == 2 and np.isclose(test.d2, d2, rtol=1e-9) and test.passed == passed, (d2, test)


def test_d2_with_cross_covariance_is_the_joint_innovation_distance():
    """Range between two poses with a joint covariance [[P11, P12], [P21, P22]]: S = H P H^T + sigma^2,
    H = (dr/dxi_1, dr/dxi_2) by central differences of pose.retract (independent of the model's own
    Jacobians). Leaving the cross block out changes d^2."""
    a, b, z, sigma = gtsam.Pose2(1.0, 2.0, 0.3), gtsam.Pose2(3.5, 4.0, -1.1), 3.4, 0.05
    rng = np.random.default_rng(2)
    m = rng.normal(size=(6, 6))
    p = 0.02 * (m @ m.T) + 0.01 * np.eye(6)
    obs = Range(robot="r1", stamp_ns=1, target="r2", target_kind="robot", range_m=z, sigma_m=sigma)
    rng_of = lambda pa, pb: float(np.linalg.norm(pa.translation() - pb.translation()))  # noqa: E731
    h = np.zeros(6)
    for k in range(3):
        e = np.zeros(3)
        e[k] = 1e-6
        h[k] = (rng_of(a.retract(e), b) - rng_of(a.retract(-e), b)) / 2e-6
        h[3 + k] = (rng_of(a, b.retract(e)) - rng_of(a, b.retract(-e))) / 2e-6
    expected = (z - rng_of(a, b)) ** 2 / (h @ p @ h + sigma ** 2)
    lin = linearize(obs, xyt(a), xyt(b))
    test = Gate().test(lin, (p[:3, :3], p[3:, 3:]), p[:3, 3:])
    assert test.dim == 1 and np.isclose(test.d2, expected, rtol=1e-6)
    diagonal = (z - rng_of(a, b)) ** 2 / (h[:3] @ p[:3, :3] @ h[:3] + h[3:] @ p[3:, 3:] @ h[3:] + sigma ** 2)
    assert np.isclose(Gate().test(lin, (p[:3, :3], p[3:, 3:])).d2, diagonal, rtol=1e-6)
    assert not np.isclose(diagonal, expected, rtol=1e-2)


def test_d2_with_cross_covariance_for_a_bearing_range_between_poses():
    """The 2-D case pins the cross block's orientation (P_ab against P_ba): bearing-range of pose b
    from pose a, S = H P H^T + R with H (2x6) by central differences of atan2 / hypot of
    a.transformTo(b), the innovation y = z - h wrapped in bearing; the spread is the largest
    eigenvalue of R^-1/2 S R^-1/2."""
    a, b = gtsam.Pose2(1.0, 2.0, 0.3), gtsam.Pose2(3.5, 4.0, -1.1)
    zb, zr, sb, sr = 0.35, 3.1, 0.02, 0.1
    rng = np.random.default_rng(5)
    m = rng.normal(size=(6, 6))
    p = 0.01 * (m @ m.T) + 0.005 * np.eye(6)
    obs = RangeBearing(robot="r1", stamp_ns=1, target="r2", target_kind="robot", range_m=zr, bearing_rad=zb,
                       sigma_range_m=sr, sigma_bearing_rad=sb)

    def h_of(pa, pb):
        q = pa.transformTo(pb.translation())
        return np.array([np.arctan2(q[1], q[0]), np.hypot(q[0], q[1])])

    hm = np.zeros((2, 6))
    for k in range(3):
        e = np.zeros(3)
        e[k] = 1e-6
        hm[:, k] = (h_of(a.retract(e), b) - h_of(a.retract(-e), b)) / 2e-6
        hm[:, 3 + k] = (h_of(a, b.retract(e)) - h_of(a, b.retract(-e))) / 2e-6
    y = np.array([zb, zr]) - h_of(a, b)
    y[0] = (y[0] + np.pi) % (2 * np.pi) - np.pi
    s = hm @ p @ hm.T + np.diag([sb ** 2, sr ** 2])
    expected = float(y @ np.linalg.solve(s, y))
    test = Gate().test(linearize(obs, xyt(a), xyt(b)), (p[:3, :3], p[3:, 3:]), p[:3, 3:])
    assert test.dim == 2 and np.isclose(test.d2, expected, rtol=1e-6)
    w = np.diag([1 / sb, 1 / sr])
    assert np.isclose(test.spread, np.linalg.eigvalsh(w @ s @ w)[-1], rtol=1e-6)
    swapped = hm @ np.block([[p[:3, :3], p[3:, :3]], [p[:3, 3:], p[3:, 3:]]]) @ hm.T + np.diag([sb ** 2, sr ** 2])
    assert not np.isclose(float(y @ np.linalg.solve(swapped, y)), expected, rtol=1e-3)


def test_gate_cross_covariance_switch():
    """GraphConfig.gate_cross_covariance=False gives the block-diagonal gate: wider, so fewer of the
    same scene's measurements pass it tightly (verified)."""
    sc = simulate_team(3, 40.0, seed=3, noise=SimNoise())
    verified = {}
    for joint in (True, False):
        g = SharedGraph(GraphConfig(reference_robot="r0", reference_pose=sc.initial_poses["r0"],
                                    gate_cross_covariance=joint))
        g.apply(sc.observations, flush_every_ns=500_000_000)
        verified[joint] = g.stats["gate_verified"]
    assert verified[True] > 2 * verified[False] > 0


def test_verified_measurements_are_gaussian_the_rest_robust():
    """With the gate on (the default), a measurement that passed a tight gate (spread <=
    gate_verified_spread) goes in with the Gaussian model; the others (untested at an island's merge,
    wide gate) keep the robust kernel. A spread limit below 1 verifies nothing."""
    sc = simulate_team(3, 30.0, seed=3, noise=SimNoise())

    def kernels(**config):
        g = SharedGraph(GraphConfig(reference_robot="r0", reference_pose=sc.initial_poses["r0"], **config))
        for o in sc.observations:
            g.process(o)
            if o.KIND != "odometry":
                g.flush()
        g.flush()
        fs = g.factor_graph()
        # the range-bearing factors: the only 2-dimensional ones here (odometry and priors are 3)
        models = [fs.at(i).noiseModel() for i in range(fs.size()) if fs.at(i) is not None and fs.at(i).dim() == 2]
        robust = sum(isinstance(m, gtsam.noiseModel.Robust) for m in models)
        return g, robust, len(models) - robust

    g, robust, gaussian = kernels()
    assert GraphConfig().gate_chi2 is not None and g.stats["gate_verified"] > 0
    assert gaussian == g.stats["gate_verified"] and robust > 0
    _, robust, gaussian = kernels(gate_verified_spread=0.5)
    assert gaussian == 0 and robust > 0


def test_graph_gates_misassociations_and_keeps_inliers():
    sc = simulate_team(3, 40.0, seed=3, noise=SimNoise())
    rng = random.Random(2)
    obs, wrong = [], 0
    for o in sc.observations:
        if o.KIND == "range_bearing" and o.stamp_ns > sc.observations[0].stamp_ns + 10e9 and rng.random() < 0.1:
            o = replace(o, target=next(r for r in ("r0", "r1", "r2") if r not in (o.robot, o.target)))
            wrong += 1
        obs.append(o)
    n_rb = sum(o.KIND == "range_bearing" for o in obs)

    def run(gate):  # reads `obs` at call time
        g = SharedGraph(GraphConfig(reference_robot="r0", reference_pose=sc.initial_poses["r0"],
                                    gate_chi2=gate))
        g.apply(obs, flush_every_ns=500_000_000)
        return g

    gated, open_ = run(0.99999), run(None)
    assert open_.stats["gated"] == 0
    # most misassociations are refused, hardly any good measurement is
    assert 0.5 * wrong <= gated.stats["gated"] <= wrong + 0.02 * n_rb
    assert gated.stats["factor_range_bearing"] + gated.stats["gated"] == open_.stats["factor_range_bearing"]
    obs = sc.observations  # the same run without misassociations: (almost) nothing is refused
    assert run(0.99999).stats["gated"] <= 0.01 * n_rb


def _silent_r1_run(**config):
    """r1 is silent 15-25 s while it keeps driving; the gate on; returns (graph, scene)."""
    sc = simulate_team(3, 40.0, seed=3, noise=SimNoise())
    t0 = sc.observations[0].stamp_ns
    obs = [o for o in sc.observations
           if not ("r1" in (o.robot, getattr(o, "target", None)) and t0 + 15e9 < o.stamp_ns <= t0 + 25e9)]
    g = SharedGraph(GraphConfig(reference_robot="r0", reference_pose=sc.initial_poses["r0"], gate_chi2=0.99999,
                                **config))
    for o in obs:
        g.process(o)
        if o.KIND != "odometry":
            g.flush()
    g.flush()
    return g, sc


def _end_error_m(g: SharedGraph, sc, robot: str) -> float:
    est = g.estimate(robot, sc.end_ns)
    truth = sc.truth[robot]
    i = int(np.argmin(np.abs(truth.stamps_ns - sc.end_ns)))
    return float(np.hypot(*(np.asarray(est.xyt[:2]) - truth.xyt[i, :2])))


def test_lockout_release_after_a_silent_robot_returns():
    """With the gap taken as standing still (gap_still_s=None: a model error the gate cannot see),
    r1's measurements after its silence fail the gate; after `gate_lockout` in a row one is taken."""
    locked, _ = _silent_r1_run(gate_lockout=10**9, gap_still_s=None)
    released, _ = _silent_r1_run(gate_lockout=5, gap_still_s=None)
    assert locked.stats["gate_lockout_release"] == 0 and released.stats["gate_lockout_release"] > 0
    assert released.stats["gated"] < locked.stats["gated"]


def test_a_long_gap_is_unknown_motion_so_the_gate_takes_the_robot_back():
    """The default gap model (GraphConfig.gap_still_s): the 10 s silence is unknown motion, r1's
    covariance grows over it, and its first measurements afterwards pass the gate and pull it back."""
    still, sc = _silent_r1_run(gap_still_s=None)
    moved, _ = _silent_r1_run()
    assert moved.tracks["r1"].gaps == 1
    assert moved.stats["gate_lockout_release"] == 0 and moved.stats["gated"] < still.stats["gated"]
    assert _end_error_m(moved, sc, "r1") < 0.2 < _end_error_m(still, sc, "r1")


def test_closed_form_small_cases_equal_numpy():
    """The gate's 1x1 / 2x2 closed forms against numpy's solve and the whitened S's eigvalsh (3x3 goes
    to numpy), with a full (correlated) R."""
    from fleetloc.estimator.gate import _mahalanobis_and_spread

    rng = np.random.default_rng(0)
    for n in (1, 2, 3):
        for _ in range(50):
            m, k = rng.normal(size=(n, n)), rng.normal(size=(n, n))
            r = 0.1 * np.eye(n) + k @ k.T
            s, y = r + m @ m.T, rng.normal(size=n)
            d2, top = _mahalanobis_and_spread(s, r, y)
            w = np.linalg.inv(np.linalg.cholesky(r))
            assert np.isclose(d2, y @ np.linalg.solve(s, y), rtol=1e-10)
            assert np.isclose(top, np.linalg.eigvalsh(w @ s @ w.T)[-1], rtol=1e-9)


def test_chi2_quantile_matches_scipy_without_importing_it():
    """The gate's own chi-square quantile (the server must not import scipy.stats) against scipy."""
    from fleetloc.estimator.gate import chi2_cdf, chi2_quantile

    for dim in (1, 2, 3, 4, 5, 6):
        for p in (0.5, 0.9, 0.99, 0.99999):
            assert np.isclose(chi2_quantile(p, dim), chi2.ppf(p, dim), rtol=1e-9), (p, dim)
        for x in (0.1, 1.0, 7.5, 30.0):
            assert np.isclose(chi2_cdf(x, dim), chi2.cdf(x, dim), rtol=1e-12, atol=1e-15), (x, dim)


def _driving_robot_sees_loose_landmark() -> tuple[SharedGraph, callable]:
    """Robot "a" (known start) drives an arc with noisy-model odometry and sees landmark L (prior sigma
    0.5 m: not surveyed, so iSAM2 holds it, correlated with the poses) every second; returns the graph
    and a factory of a biased sighting at a stamp."""
    import math

    from fleetloc.factors import LandmarkPosition, Odometry

    s, psd = 1_000_000_000, ((1e-3, 0.0, 0.0), (0.0, 1e-3, 0.0), (0.0, 0.0, 1e-3))
    twist, lm = (0.3, 0.0, 0.15), np.array([3.0, 2.0])
    g = SharedGraph(GraphConfig(reference_robot="a"))
    g.process(LandmarkPosition(robot="map", seq=0, stamp_ns=s, landmark="L", xy_m=(3.2, 1.8),
                               cov_2x2=((0.25, 0.0), (0.0, 0.25))))

    def pose_at(t_ns: int) -> gtsam.Pose2:
        return gtsam.Pose2.Expmap(np.array(twist) * (t_ns - s) * 1e-9)

    def sighting(t_ns: int, seq: int, bias=(0.0, 0.0)) -> RangeBearing:
        q = pose_at(t_ns).transformTo(lm)
        return RangeBearing(robot="a", seq=seq, stamp_ns=t_ns, target="L", target_kind="landmark",
                            range_m=float(np.hypot(*q)) + bias[1], bearing_rad=math.atan2(q[1], q[0]) + bias[0],
                            sigma_range_m=0.05, sigma_bearing_rad=0.02)

    for k in range(1, 12):
        g.process(Odometry(robot="a", seq=2 * k, start_ns=k * s, stamp_ns=(k + 1) * s, twist=twist, twist_psd_3x3=psd))
        if k >= 2:
            g.process(sighting(int((k + 0.5) * s), 2 * k + 1))
        g.flush()
    return g, sighting


def _brute_force_d2(g: SharedGraph, obs: RangeBearing, node: int, joint: bool) -> float:
    """d^2 of a landmark sighting from iSAM2's (joint) marginal of the node before it and the landmark,
    carried by the odometry to the stamp, with the Jacobian by central differences (no model code)."""
    track, lkey = g.tracks["a"], g.landmark_key("L")
    i = track.node_keys.index(node)
    delta, s_d = track.integrate(track.node_stamps[i], obs.stamp_ns)
    ad = adjoint_inverse(*delta)
    jm = g.isam.jointMarginalCovariance([node, lkey])
    p = np.zeros((5, 5))
    p[:3, :3] = ad @ jm.at(node, node) @ ad.T + s_d
    p[3:, 3:] = jm.at(lkey, lkey)
    if joint:
        p[:3, 3:] = ad @ jm.at(node, lkey)
        p[3:, :3] = p[:3, 3:].T
    pose = g.isam.calculateEstimatePose2(node).compose(gtsam.Pose2(*delta))
    point = np.asarray(g.isam.calculateEstimatePoint2(lkey))

    def h(pz, pt):
        q = pz.transformTo(pt)
        return np.array([np.arctan2(q[1], q[0]), np.hypot(q[0], q[1])])

    jac = np.zeros((2, 5))
    for k in range(3):
        e = np.eye(3)[k] * 1e-6
        jac[:, k] = (h(pose.retract(e), point) - h(pose.retract(-e), point)) / 2e-6
    for k in range(2):
        e = np.eye(2)[k] * 1e-6
        jac[:, 3 + k] = (h(pose, point + e) - h(pose, point - e)) / 2e-6
    y = np.array([obs.bearing_rad, obs.range_m]) - h(pose, point)
    y[0] = (y[0] + np.pi) % (2 * np.pi) - np.pi
    s = jac @ p @ jac.T + np.diag([obs.sigma_bearing_rad ** 2, obs.sigma_range_m ** 2])
    return float(y @ np.linalg.solve(s, y))


def test_gate_in_the_graph_is_the_joint_innovation_distance_with_a_loose_landmark():
    """In the graph: a sighting after the latest node is tested on the joint covariance of the carried
    pose and the landmark (iSAM2's joint marginal, Ad(D^-1) P_pose,landmark as the cross block); a late
    one between two nodes in iSAM2 on the block-diagonal one (the carried cross block is not exact
    there). Both against a brute-force d^2 from gtsam's marginals and central differences."""
    g, sighting = _driving_robot_sees_loose_landmark()
    track = g.tracks["a"]
    latest = track.node_keys[-1]
    ahead = sighting(track.node_stamps[-1] + 300_000_000, 100, bias=(0.04, 0.1))
    test = g.gate.test(ahead)
    want_joint, want_diag = (_brute_force_d2(g, ahead, latest, joint) for joint in (True, False))
    assert abs(want_joint - want_diag) > 0.1 * want_joint  # the cross block matters here
    assert np.isclose(test.d2, want_joint, rtol=1e-5), (test.d2, want_joint, want_diag)
    i = len(track.node_stamps) - 3  # between two nodes that are both in iSAM2
    late = sighting((track.node_stamps[i] + track.node_stamps[i + 1]) // 2, 101, bias=(0.04, 0.1))
    test = g.gate.test(late)
    want_joint, want_diag = (_brute_force_d2(g, late, track.node_keys[i], joint) for joint in (True, False))
    assert abs(want_joint - want_diag) > 0.1 * want_joint
    assert np.isclose(test.d2, want_diag, rtol=1e-5), (test.d2, want_joint, want_diag)
