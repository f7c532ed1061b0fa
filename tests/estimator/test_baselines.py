"""Dead reckoning and the cooperative EKF on a small simulated scene generated here.

Scene: 3 robots driving circles (constant true twist) for 40 s, odometry every 0.1 s reporting the
true twist plus white noise of density (0.02 m/s sqrt(s), 0.005 m/s sqrt(s) side slip, 0.02 rad/s
sqrt(s)); every 0.5 s (stamps off the odometry grid) each robot takes range-bearing measurements of
the other robots and of 4 known landmarks with sigma 0.05 m / 0.01 rad. Truth is the closed-form
circle T(t) = T0 Exp(twist (t - t0)).
"""

from __future__ import annotations

import dataclasses
import math

import gtsam
import numpy as np
import pytest

from fleetloc import factors as kinds

from fleetloc.estimator.baselines import CooperativeEKF, DeadReckoning
from fleetloc.estimator.baselines.ekf_cl import DEFAULT_GATE_CHI2, oplus
from fleetloc.estimator.measurement_model import linearize, wrap_angle
from fleetloc.factors import (Bearing, LandmarkPosition, Odometry, Range, RangeBearing, RelativePose,
                              RelativePosition)
from fleetloc.factors.base import diag

T0 = 1_000_000_000
DT_NS = 100_000_000
ROBOTS = {"r0": ((0.0, -3.0, 0.0), (0.6, 0.0, 0.2)),
          "r1": ((2.0, 0.0, math.pi / 2), (0.5, 0.0, -0.25)),
          "r2": ((-4.0, 1.0, -math.pi / 2), (0.4, 0.0, 0.1))}
LANDMARKS = {"L0": (6.0, 6.0), "L1": (-6.0, 6.0), "L2": (-6.0, -6.0), "L3": (6.0, -6.0)}
PSD_SIGMAS = (0.02, 0.005, 0.02)
RB_SIGMAS = (0.05, 0.01)  # range [m], bearing [rad]
INITIAL = {r: p for r, (p, _) in ROBOTS.items()}


def truth(robot: str, stamp_ns: int) -> tuple[float, float, float]:
    p0, twist = ROBOTS[robot]
    return oplus(p0, np.asarray(twist) * ((stamp_ns - T0) * 1e-9))


def rb_true(observer, target_xy) -> tuple[float, float]:
    q = gtsam.Pose2(*observer).transformTo(np.asarray(target_xy[:2], dtype=float))
    return float(np.hypot(q[0], q[1])), float(math.atan2(q[1], q[0]))


def other_kind(kind, robot, t, target, target_kind, r, b, rng, sig):
    """The same geometry as another measurement kind (noise n_b, n_r already in r, b; a relative pose
    also gets its heading from truth with noise sig[1])."""
    common = dict(robot=robot, stamp_ns=t, target=target, target_kind=target_kind)
    if kind is Range:
        return Range(**common, range_m=r, sigma_m=sig[0])
    if kind is Bearing:
        return Bearing(**common, bearing_rad=b, sigma_rad=sig[1])
    xy = (r * math.cos(b), r * math.sin(b))  # noise ~ N(0, sig_r^2) along, (r sig_b)^2 across the ray
    c, s = math.cos(b), math.sin(b)
    rot = np.array([[c, -s], [s, c]])
    cov = rot @ np.diag([sig[0] ** 2, (r * sig[1]) ** 2]) @ rot.T
    if kind is RelativePosition:
        return RelativePosition(**common, xy_m=xy, cov_2x2=tuple(map(tuple, cov)))
    th = wrap_angle(truth(target, t)[2] - truth(robot, t)[2] + rng.normal(0, sig[1]))
    cov3 = np.zeros((3, 3))
    cov3[:2, :2], cov3[2, 2] = cov, sig[1] ** 2  # approximately (the tangent differs to O(noise^2))
    return RelativePose(**common, pose_xyt=(xy[0], xy[1], th), cov_3x3=tuple(map(tuple, cov3)))


def scene(odom_noise: bool = True, meas_noise: bool = True, duration_s: float = 40.0, seed: int = 1,
          psd_sigmas=PSD_SIGMAS, rb_sigmas=RB_SIGMAS, odom_first: bool = False, mixed: bool = False) -> list:
    """The stream in delivery order: odometry at its end stamp (or start stamp with odom_first),
    measurements at their stamp, landmark positions first. mixed: cycle the measurement kinds."""
    rng = np.random.default_rng(seed)
    psd = np.diag(np.square(psd_sigmas))
    items = [(T0, 0, LandmarkPosition(robot="map", stamp_ns=T0, landmark=name, xy_m=xy, cov_2x2=diag(1e-3, 1e-3)))
             for name, xy in LANDMARKS.items()]
    steps = int(round(duration_s / (DT_NS * 1e-9)))
    for i, (robot, (_, twist)) in enumerate(ROBOTS.items()):
        for k in range(steps):
            s, e = T0 + k * DT_NS, T0 + (k + 1) * DT_NS
            n = rng.multivariate_normal(np.zeros(3), psd / (DT_NS * 1e-9)) if odom_noise else np.zeros(3)
            odo = Odometry(robot=robot, stamp_ns=e, start_ns=s, seq=k, twist=tuple(np.asarray(twist) + n),
                           twist_psd_3x3=tuple(map(tuple, psd)))
            items.append((s if odom_first else e, 1, odo))
        for k in range(int(duration_s / 0.5)):
            t = T0 + k * 500_000_000 + 13_000_000 + 31_000_000 * i
            me = truth(robot, t)
            targets = [(o, "robot", truth(o, t)) for o in ROBOTS if o != robot]
            targets += [(name, "landmark", xy) for name, xy in LANDMARKS.items()]
            for target, kind, where in targets:
                r, b = rb_true(me, where)
                if meas_noise:
                    r, b = r + rng.normal(0, rb_sigmas[0]), b + rng.normal(0, rb_sigmas[1])
                cycle = (RangeBearing, Range, Bearing, RelativePosition) + ((RelativePose,) if kind == "robot" else ())
                mk = cycle[(k + len(items)) % len(cycle)] if mixed else RangeBearing
                if mk is RangeBearing:
                    m = RangeBearing(robot=robot, stamp_ns=t, target=target, target_kind=kind, range_m=r,
                                     bearing_rad=b, sigma_range_m=rb_sigmas[0], sigma_bearing_rad=rb_sigmas[1])
                else:
                    m = other_kind(mk, robot, t, target, kind, r, b, rng, rb_sigmas)
                items.append((t, 2, m))
    items.sort(key=lambda it: (it[0], it[1]))
    return [obs for _, _, obs in items]


EVAL_STAMPS = [T0 + k * 1_000_000_000 + off for k in range(1, 40) for off in (0, 50_000_000)]


def run(est, stream, eval_stamps=EVAL_STAMPS, finish: bool = True):
    """Process the stream; at each eval stamp (once every observation stamped up to it was delivered
    in natural order) ask each robot's estimate. Returns {(robot, stamp): PoseEstimate}."""
    out, pending = {}, list(eval_stamps)
    for obs in stream:
        while pending and obs.stamp_ns > pending[0]:
            for r in ROBOTS:
                out[(r, pending[0])] = est.estimate(r, pending[0])
            pending.pop(0)
        est.process(obs)
    if finish:
        est.finish()
    return out


def errors(out):
    """(position errors [m], NEES per estimate) against truth; e = Log(T_est^-1 T_true)."""
    pos, nees = [], []
    for (r, t), est in out.items():
        tr = truth(r, t)
        pos.append(math.hypot(est.xyt[0] - tr[0], est.xyt[1] - tr[1]))
        e = gtsam.Pose2.Logmap(gtsam.Pose2(*est.xyt).between(gtsam.Pose2(*tr)))
        nees.append(float(e @ np.linalg.solve(est.cov, e)) / 3.0)
    return np.array(pos), np.array(nees)


def rmse(out) -> float:
    return float(np.sqrt(np.mean(errors(out)[0] ** 2)))


# The EKF's mean NEES (e^T P^-1 e / 3, errors()) on these scenes, measured: 0.918 (body frame, seed 1),
# 0.921 (world frame), 0.941 (every measurement kind, seed 3); without the Joseph form's + K R K^T
# (40 % overconfident) 1.292, 1.294, 1.192. Over 8 seeds each the correct filter gives 0.90-1.07
# (landmarks) and 0.94-1.30 (every kind): a band for these fixed seeds, not a statement about any seed.
# The covariance algebra itself is pinned in closed form below (test_ekf_update_is_the_closed_form on).
NEES_BAND = (0.75, 1.15)


@pytest.fixture(scope="module")
def noisy():
    return scene()


def test_dead_reckoning_without_noise_reproduces_truth():
    out = run(DeadReckoning(INITIAL), scene(odom_noise=False, meas_noise=False))
    assert len(out) == 3 * len(EVAL_STAMPS)
    for (r, t), est in out.items():
        assert np.allclose(est.xyt, truth(r, t), atol=1e-9), (r, t, est.xyt, truth(r, t))
        assert est.cov[0, 0] > 1e-4  # the initial covariance plus propagated odometry noise


def test_ekf_noise_free_stays_at_truth():
    # the smallest sigmas an observation may state (factors.bounds): noise-free data stays at truth
    stream = scene(odom_noise=False, meas_noise=False, psd_sigmas=(1e-6, 1e-6, 1e-6), rb_sigmas=(1e-4, 1e-5))
    ekf = CooperativeEKF(INITIAL, initial_sigma=(1e-6,) * 3)
    out = run(ekf, stream)
    assert ekf.stats["applied"] > 1000 and ekf.stats["gated"] == ekf.stats["skipped"] == 0
    assert max(errors(out)[0]) < 1e-7


def test_ekf_beats_dead_reckoning_and_is_consistent(noisy):
    dr, ekf = run(DeadReckoning(INITIAL), noisy), run(CooperativeEKF(INITIAL), noisy)
    pos_dr, pos_ekf = rmse(dr), rmse(ekf)
    nees = errors(ekf)[1].mean()
    print(f"RMSE dead reckoning {pos_dr:.3f} m, EKF {pos_ekf:.3f} m, EKF NEES {nees:.2f}")
    assert pos_ekf < 0.5 * pos_dr
    assert NEES_BAND[0] < nees < NEES_BAND[1]
    # dead reckoning's propagated covariance is honest too: 0.64 here (over seeds 1-8: 0.64-2.07, one
    # random walk per robot), 1.84 with the odometry covariance understated 4x (which a 0.3-3 band passes)
    assert 0.4 < errors(dr)[1].mean() < 1.6


def test_ekf_with_every_measurement_kind():
    stream = scene(mixed=True, seed=3)
    kinds = {type(o).__name__ for o in stream}
    assert {"Range", "Bearing", "RangeBearing", "RelativePosition", "RelativePose"} <= kinds
    ekf = CooperativeEKF(INITIAL)
    dr, out = run(DeadReckoning(INITIAL), stream), run(ekf, stream)
    assert ekf.stats["skipped"] == 0 and ekf.stats["gated"] <= 2
    assert rmse(out) < 0.5 * rmse(dr)
    assert NEES_BAND[0] < errors(out)[1].mean() < NEES_BAND[1]


def test_gating_default_costs_nothing_on_clean_data(noisy):
    gated, ungated = CooperativeEKF(INITIAL), CooperativeEKF(INITIAL, gate_chi2=None)
    a, b = rmse(run(gated, noisy)), rmse(run(ungated, noisy))
    assert gated.stats["gated"] <= 2 and abs(a - b) < 0.1 * b


# ---- measurement Jacobians ------------------------------------------------------------------------

OBSERVER, TARGET, LANDMARK = (0.3, -0.7, 0.9), (2.1, 1.4, -2.5), np.array([-1.5, 2.5])


def measurement(kind, target):
    """A noise-free measurement of `kind` from OBSERVER to `target` (pose or landmark xy)."""
    tk = "robot" if len(target) == 3 else "landmark"
    r, b = rb_true(OBSERVER, target)
    q = gtsam.Pose2(*OBSERVER).transformTo(np.asarray(target[:2], dtype=float))
    common = dict(robot="a", stamp_ns=1, target="b", target_kind=tk)
    if kind is RangeBearing:
        return RangeBearing(**common, range_m=r, bearing_rad=b, sigma_range_m=0.1, sigma_bearing_rad=0.01)
    if kind is Range:
        return Range(**common, range_m=r, sigma_m=0.1)
    if kind is Bearing:
        return Bearing(**common, bearing_rad=b, sigma_rad=0.01)
    if kind is RelativePosition:
        # correlated, anisotropic: a full covariance must reach gtsam's noise model and R alike
        return RelativePosition(**common, xy_m=(float(q[0]), float(q[1])), cov_2x2=((0.01, 0.004), (0.004, 0.03)))
    rel = gtsam.Pose2(*OBSERVER).between(gtsam.Pose2(*target))
    return RelativePose(**common, pose_xyt=(rel.x(), rel.y(), rel.theta()),
                        cov_3x3=((0.01, 0.003, 0.001), (0.003, 0.04, -0.002), (0.001, -0.002, 0.0025)))


CASES = [(k, TARGET) for k in (RangeBearing, Range, Bearing, RelativePosition, RelativePose)]
CASES += [(k, LANDMARK) for k in (RangeBearing, Range, Bearing, RelativePosition)]


@pytest.mark.parametrize("kind,target", CASES, ids=[f"{k.__name__}-{len(t)}" for k, t in CASES])
def test_measurement_jacobians_match_central_differences(kind, target):
    obs = measurement(kind, target)
    lin = linearize(obs, OBSERVER, target)
    assert np.allclose(lin.y, 0.0, atol=1e-12)  # h agrees with gtsam's own geometry
    eps = 1e-6

    def y_at(observer, tgt):
        return linearize(obs, observer, tgt).y

    cols = []
    for j in range(3):
        d = np.eye(3)[j] * eps
        cols.append(-(y_at(oplus(OBSERVER, d), target) - y_at(oplus(OBSERVER, -d), target)) / (2 * eps))
    if len(target) == 3:
        for j in range(3):
            d = np.eye(3)[j] * eps
            cols.append(-(y_at(OBSERVER, oplus(target, d)) - y_at(OBSERVER, oplus(target, -d))) / (2 * eps))
    numeric = np.column_stack(cols)
    assert lin.H.shape == numeric.shape
    assert np.allclose(lin.H, numeric, atol=1e-6), (lin.H, numeric)
    if len(target) == 2:
        hl = np.column_stack([-(y_at(OBSERVER, target + np.eye(2)[j] * eps) - y_at(OBSERVER, target - np.eye(2)[j] * eps))
                              / (2 * eps) for j in range(2)])
        assert np.allclose(lin.H_landmark, hl, atol=1e-6)


class _Keys:
    """FactorContext of a single measurement: the observer is key 1, its target (robot or landmark) 2."""

    def pose_key(self, robot: str, stamp_ns: int) -> int:
        return 1 if robot == "a" else 2

    def landmark_key(self, landmark: str) -> int:
        return 2

    observed_landmark_key = lambda self, landmark, stamp_ns: 2  # noqa: E731

    @staticmethod
    def robust(noise):
        return noise


@pytest.mark.parametrize("kind,target", CASES, ids=[f"{k.__name__}-{len(t)}" for k, t in CASES])
def test_measurement_model_is_the_graph_factor(kind, target):
    """The closed-form model (the EKF's update and the graph's gate) and the kind's GTSAM factor (the
    graph) are one model: at poses away from the measurement, gtsam's whitened linearisation (A, b)
    carries the same information H^T R^-1 H, H^T R^-1 y and y^T R^-1 y."""
    obs = measurement(kind, target)
    observer = oplus(OBSERVER, np.array([0.05, -0.08, 0.03]))
    tgt = oplus(target, np.array([-0.04, 0.06, -0.02])) if len(target) == 3 else target + np.array([0.07, -0.05])
    (factor,) = kinds.to_factors(obs, _Keys())
    values = gtsam.Values()
    values.insert(1, gtsam.Pose2(*observer))
    if len(target) == 3:
        values.insert(2, gtsam.Pose2(*tgt))
    else:
        values.insert(2, np.asarray(tgt, dtype=float))
    a, b = factor.linearize(values).jacobian()
    lin = linearize(obs, observer, tgt)
    h = lin.H if lin.H_landmark is None else np.hstack([lin.H, lin.H_landmark])
    r_inv = np.linalg.inv(lin.R)
    assert not np.allclose(lin.y, 0.0, atol=1e-3)  # a real innovation, not the noise-free point
    info, grad = h.T @ r_inv @ h, h.T @ r_inv @ lin.y
    assert np.allclose(a.T @ a, info, rtol=1e-9, atol=1e-9 * np.abs(info).max())
    assert np.allclose(a.T @ b, grad, rtol=1e-9, atol=1e-9 * np.abs(grad).max())
    assert np.isclose(b @ b, lin.y @ r_inv @ lin.y, rtol=1e-9)


# ---- the filter's algebra, one step in closed form ---------------------------------------------

def _correlated_prior(n: int, seed: int = 0) -> np.ndarray:
    """A dense SPD 3n x 3n covariance: every cross block nonzero."""
    m = np.random.default_rng(seed).normal(size=(3 * n, 3 * n))
    return 0.01 * (m @ m.T) + 0.01 * np.eye(3 * n)


LANDMARK_COV = np.array([[0.5, 0.1], [0.1, 0.3]])  # loose (not surveyed): it must reach S


@pytest.mark.parametrize("kind,target", CASES, ids=[f"{k.__name__}-{len(t)}" for k, t in CASES])
def test_ekf_update_is_the_closed_form(kind, target):
    """One update of two robots, the observer a and a second one (the target b, or a bystander c when
    the target is landmark b), with a correlated joint prior P (6 x 6), body frame, the observer off
    the measurement so that y != 0. H_f is H on a's (and for a robot target b's) columns, zero
    elsewhere; a landmark of covariance C adds it to the noise:
        S = H_f P H_f^T + R (+ H_l C H_l^T),  K = P H_f^T S^-1,
        P+ = P - K S K^T  (the Joseph form's value at this gain),  T_j+ = T_j Exp((K y)_j)
    for both robots, the bystander too (through the cross-covariance)."""
    obs = measurement(kind, target)
    observer = oplus(OBSERVER, np.array([0.05, -0.08, 0.03]))
    other = target if len(target) == 3 else TARGET
    ekf = CooperativeEKF({"a": observer, "b" if len(target) == 3 else "c": other}, gate_chi2=None)
    p0 = _correlated_prior(2)
    ekf._P = p0.copy()
    lin = linearize(obs, observer, target)
    h, r = np.zeros((len(lin.y), 6)), lin.R
    h[:, :lin.H.shape[1]] = lin.H
    if len(target) == 2:
        ekf.process(LandmarkPosition(robot="map", stamp_ns=0, landmark="b", xy_m=tuple(target),
                                     cov_2x2=tuple(map(tuple, LANDMARK_COV))))
        r = r + lin.H_landmark @ LANDMARK_COV @ lin.H_landmark.T
    s = h @ p0 @ h.T + r
    k = p0 @ h.T @ np.linalg.inv(s)
    ekf._apply(obs)
    assert ekf.stats["applied"] == 1
    np.testing.assert_allclose(ekf._P, p0 - k @ s @ k.T, rtol=1e-9, atol=1e-12)
    dx = k @ lin.y
    np.testing.assert_allclose(ekf._x[0], oplus(observer, dx[:3]), atol=1e-12)
    np.testing.assert_allclose(ekf._x[1], oplus(other, dx[3:]), atol=1e-12)


@pytest.mark.parametrize("frame", ["body", "world"])
def test_ekf_prediction_carries_the_joint_covariance(frame):
    """Robot i = r1 (the middle one of three) moves by xi with increment covariance Q, from a dense
    prior P. Body frame: F = blockdiag(I, Ad(Exp(xi)^-1), I), P+ = F P F^T + blockdiag(0, Q, 0), so r1's
    rows and columns against r0 and r2 are transported too. World frame: F = I and
    P+_ii = P_ii + Ad(T_i+) Q Ad(T_i+)^T with T_i+ = T_i Exp(xi), nothing else moves."""
    from fleetloc.factors.odometry import adjoint, adjoint_inverse, exp_xyt

    ekf = CooperativeEKF(INITIAL, error_frame=frame)
    p0 = _correlated_prior(3, seed=1)
    ekf._P = p0.copy()
    xi, q = np.array([0.4, 0.05, 0.3]), np.diag([1e-3, 2e-3, 3e-3])
    moved = oplus(INITIAL["r1"], xi)
    ekf._predict("r1", xi, q)
    if frame == "body":
        f = np.eye(9)
        f[3:6, 3:6] = adjoint_inverse(*exp_xyt(xi))
        want = f @ p0 @ f.T
        want[3:6, 3:6] += q
    else:
        want = p0.copy()
        want[3:6, 3:6] += adjoint(*moved) @ q @ adjoint(*moved).T
    np.testing.assert_allclose(ekf._P, want, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(ekf._x[1], moved, atol=1e-12)
    assert ekf._x[0] == INITIAL["r0"] and ekf._x[2] == INITIAL["r2"]


@pytest.mark.parametrize("q", [0.99, DEFAULT_GATE_CHI2])
def test_ekf_gates_at_the_chi_square_quantile_of_the_measurements_dimension(q):
    """With H = 0, S = R: a 2-D innovation k sigma off in its first component has d^2 = k^2. Halfway
    between the 1- and 2-dof quantiles of q it is applied; 1 % beyond the 2-dof quantile it is gated."""
    from scipy.stats import chi2

    ekf = CooperativeEKF(INITIAL, gate_chi2=q)
    r, lo, hi = np.diag([0.05 ** 2, 0.01 ** 2]), chi2.ppf(q, 1), chi2.ppf(q, 2)
    for d2, applied in ((0.5 * (lo + hi), True), (1.01 * hi, False)):
        assert ekf._update(("r0",), np.array([math.sqrt(d2) * 0.05, 0.0]), np.zeros((2, 3)), r) is applied
    assert ekf.stats["applied"] == 1 and ekf.stats["gated"] == 1


@pytest.mark.parametrize("kind", [Bearing, RangeBearing])
def test_bearing_innovation_wraps_across_pi_like_the_graph_factor(kind):
    """A target measured just inside +pi and predicted just past it (-pi + 0.025): the innovation is
    -0.03 rad, as gtsam's Rot2 error has it, not 2 pi - 0.03."""
    behind = OBSERVER[2] + math.pi - 0.005
    target = np.array([OBSERVER[0] + 2.0 * math.cos(behind), OBSERVER[1] + 2.0 * math.sin(behind)])
    obs = measurement(kind, target)
    assert obs.bearing_rad == pytest.approx(math.pi - 0.005)
    observer = (OBSERVER[0], OBSERVER[1], OBSERVER[2] - 0.03)  # turned: the target now reads -pi + 0.025
    lin = linearize(obs, observer, target)
    assert lin.y[0] == pytest.approx(-0.03, abs=1e-9)
    (factor,) = kinds.to_factors(obs, _Keys())
    values = gtsam.Values()
    values.insert(1, gtsam.Pose2(*observer))
    values.insert(2, target)
    _, b = factor.linearize(values).jacobian()
    sigma = obs.sigma_rad if kind is Bearing else obs.sigma_bearing_rad
    assert b[0] * sigma == pytest.approx(lin.y[0], abs=1e-9)


def test_wrap_angle_range():
    assert wrap_angle(math.pi) == pytest.approx(math.pi) and wrap_angle(-math.pi) == pytest.approx(math.pi)
    assert wrap_angle(3 * math.pi / 2) == pytest.approx(-math.pi / 2)
    assert wrap_angle(-0.25) == pytest.approx(-0.25)


# ---- time association, gating, robustness ---------------------------------------------------------

def final(est, stamp=T0 + 40 * 1_000_000_000):
    return np.array([est.estimate(r, stamp).xyt for r in ROBOTS])


def test_out_of_time_measurement_applied_at_its_exact_stamp():
    natural, odom_first = CooperativeEKF(INITIAL), CooperativeEKF(INITIAL)
    a = run(natural, scene(duration_s=10.0), EVAL_STAMPS[:10])
    b = run(odom_first, scene(duration_s=10.0, odom_first=True), EVAL_STAMPS[:10])
    assert natural.stats["applied"] == odom_first.stats["applied"] > 300
    assert natural.stats["late"] == odom_first.stats["late"] == 0
    end = T0 + 10 * 1_000_000_000
    assert np.allclose(final(natural, end), final(odom_first, end), atol=1e-9)
    # the check has teeth: the same measurements applied at the odometry grid instead differ
    snapped = [dataclasses.replace(o, stamp_ns=-(-o.stamp_ns // DT_NS) * DT_NS)
               if isinstance(o, RangeBearing) else o for o in scene(duration_s=10.0)]
    wrong = CooperativeEKF(INITIAL)
    run(wrong, sorted(snapped, key=lambda o: o.stamp_ns), [])
    assert np.abs(final(wrong, end) - final(natural, end)).max() > 1e-4
    assert a.keys() == b.keys()


def test_gated_gross_outlier_does_not_move_the_estimate(noisy):
    # r0 sees r1 at this stamp, but the message names r2 (a wrong association)
    k = next(i for i, o in enumerate(noisy) if isinstance(o, RangeBearing) and o.robot == "r0"
             and o.target == "r1" and o.stamp_ns > T0 + 20 * 10**9
             and math.dist(truth("r1", o.stamp_ns)[:2], truth("r2", o.stamp_ns)[:2]) > 2.0)
    bad = dataclasses.replace(noisy[k], target="r2", seq=99)
    dirty = noisy[:k + 1] + [bad] + noisy[k + 1:]
    soon = [bad.stamp_ns + 200_000_000]  # compare right after the outlier, before later data wash it out

    def after(stream, gate):
        ekf = CooperativeEKF(INITIAL, gate_chi2=gate)
        out = run(ekf, stream, soon)
        return ekf, np.array([out[(r, soon[0])].xyt for r in ROBOTS])

    (clean, x_clean), (dirty_ekf, x_dirty) = after(noisy, DEFAULT_GATE_CHI2), after(dirty, DEFAULT_GATE_CHI2)
    assert dirty_ekf.stats["gated"] == clean.stats["gated"] + 1
    assert np.allclose(x_dirty, x_clean, atol=1e-9)
    (_, x_clean_ungated), (_, x_dirty_ungated) = after(noisy, None), after(dirty, None)
    assert np.abs(x_dirty_ungated - x_clean_ungated).max() > 0.05  # without the gate it does harm


def test_estimate_never_mutates_state(noisy):
    probed, plain = CooperativeEKF(INITIAL), CooperativeEKF(INITIAL)
    half = len(noisy) // 2
    for obs in noisy[:half]:
        probed.process(obs)
        plain.process(obs)
    now = noisy[half].stamp_ns
    for t in (now - 500_000_000, now, now + 2_000_000_000):  # inside coverage, at the edge, extrapolated
        e1, e2 = probed.estimate("r1", t), probed.estimate("r1", t)
        assert e1.xyt == e2.xyt and np.array_equal(e1.cov, e2.cov)
    e1.cov[:] = 0.0  # a returned covariance is a copy
    assert probed.estimate("r1", now + 2_000_000_000).cov[0, 0] > 0.0
    for obs in noisy[half:]:
        probed.process(obs)
        plain.process(obs)
    probed.finish(), plain.finish()
    assert np.array_equal(final(probed), final(plain))
    assert probed.stats == plain.stats


def test_unknown_robots_landmarks_and_degenerate_geometry_are_counted():
    ekf = CooperativeEKF({"r0": (0.0, 0.0, 0.0), "r1": (0.0, 0.0, 0.0)})
    rb = dict(range_m=1.0, bearing_rad=0.0, sigma_range_m=0.1, sigma_bearing_rad=0.01)
    ekf.process(RangeBearing(robot="r0", stamp_ns=10, target="L9", target_kind="landmark", **rb))
    ekf.process(RangeBearing(robot="r0", stamp_ns=11, target="zz", **rb))
    ekf.process(RangeBearing(robot="r0", stamp_ns=12, target="r1", **rb))  # r1 on top of r0: r = 0
    ekf.finish()
    assert ekf.stats["unknown_landmark"] == 1 and ekf.stats["ignored_robot"] == 1
    assert ekf.stats["skipped"] == 1 and ekf.stats["applied"] == 0
    assert ekf.estimate("zz", 12) is None
    assert ekf.estimate("r0", 12).xyt == (0.0, 0.0, 0.0)


def test_measurement_waits_for_odometry_then_released_with_held_twist():
    psd = diag(0.01, 0.01, 0.01)
    ekf = CooperativeEKF({"r0": (0.0, 0.0, 0.0), "r1": (5.0, 0.0, 0.0)}, max_wait_s=1.0)
    for k in range(30):  # r0 drives 3 s at 1 m/s; r1's odometry stops after 1 s (at 0.5 m/s)
        ekf.process(Odometry(robot="r0", start_ns=k * DT_NS, stamp_ns=(k + 1) * DT_NS, twist=(1.0, 0.0, 0.0),
                             twist_psd_3x3=psd))
        if k < 10:
            ekf.process(Odometry(robot="r1", start_ns=k * DT_NS, stamp_ns=(k + 1) * DT_NS,
                                 twist=(0.5, 0.0, 0.0), twist_psd_3x3=psd))
        if k == 14:  # r1 at x = 5 + 0.5 * 1.45 with the held twist; r0 at 1.45
            ekf.process(Range(robot="r0", stamp_ns=1_450_000_000, target="r1", range_m=4.275, sigma_m=0.01))
    assert ekf.stats["forced"] == 1 and ekf.stats["applied"] == 1  # released 1 s behind the newest stamp
    assert ekf.stats["late"] == 0
    r1 = ekf.estimate("r1", 1_450_000_000)
    assert r1.xyt[0] == pytest.approx(5.725, abs=1e-3)


def test_measurement_before_first_odometry_uses_initial_pose_and_is_not_late():
    psd = diag(0.01, 0.01, 0.01)
    ekf = CooperativeEKF({"r0": (0.0, 0.0, 0.0), "r1": (3.0, 0.0, 0.0)})
    ekf.process(Odometry(robot="r0", start_ns=0, stamp_ns=DT_NS, twist=(0.0, 0.0, 0.0), twist_psd_3x3=psd))
    ekf.process(Range(robot="r0", stamp_ns=DT_NS // 2, target="r1", range_m=3.0, sigma_m=0.01))
    ekf.process(Odometry(robot="r1", start_ns=DT_NS, stamp_ns=2 * DT_NS, twist=(1.0, 0.0, 0.0), twist_psd_3x3=psd))
    ekf.finish()
    assert ekf.stats["applied"] == 1 and ekf.stats["late"] == 0 and ekf.stats["forced"] == 0
    assert ekf.estimate("r1", 2 * DT_NS).xyt[0] == pytest.approx(3.1, abs=1e-6)


def test_dead_reckoning_ignores_measurements(noisy):
    dr = DeadReckoning(INITIAL)
    run(dr, noisy, [])
    n_meas = sum(isinstance(o, RangeBearing) for o in noisy)
    assert dr.stats["ignored_kind"] == n_meas and dr.stats["applied"] == 0
    assert dr.stats["odometry"] == 3 * 400


# ---- world-frame (invariant) errors -------------------------------------------------------------

def _rigid_motion_information(ekf: CooperativeEKF) -> np.ndarray:
    """V^T P_w^-1 V: the filter's information about a rigid motion Exp(w) of the whole team, V the
    world-frame direction (w, w, .., w); P_w the joint covariance on world-frame errors."""
    from fleetloc.factors.odometry import adjoint

    n = len(ekf.robots)
    p = ekf._P
    if not ekf._world:  # w_i = Ad(T_i) e_i
        a = np.zeros((3 * n, 3 * n))
        for i, x in enumerate(ekf._x):
            a[3 * i:3 * i + 3, 3 * i:3 * i + 3] = adjoint(*x)
        p = a @ p @ a.T
    v = np.tile(np.eye(3), (n, 1))
    return v.T @ np.linalg.solve(p, v)


def test_world_frame_errors_keep_the_teams_rigid_motion_unobservable():
    """Robot-to-robot measurements say nothing about where the whole team is. In world-frame errors
    no update changes the filter's information about that rigid motion (H_w V = 0 at any estimate,
    so V^T P^-1 V is unchanged); in body-frame errors the updates change it, evaluated at estimates
    that move (the classic EKF's inconsistency, Huang et al. 2011)."""

    class Probe(CooperativeEKF):
        def _update(self, robots, y, H, R):
            before = _rigid_motion_information(self)
            applied = super()._update(robots, y, H, R)
            if applied:
                self.changes.append(np.abs(_rigid_motion_information(self) - before).max() / np.abs(before).max())
            return applied

    stream = [o for o in scene(seed=2) if not isinstance(o, LandmarkPosition)
              and getattr(o, "target_kind", "robot") == "robot"]
    worst = {}
    for frame in ("world", "body"):
        ekf = Probe(INITIAL, error_frame=frame)
        ekf.changes = []
        run(ekf, stream)
        assert len(ekf.changes) == 480  # 80 frames x 3 observers x 2 targets
        worst[frame] = max(ekf.changes)
    print(f"largest relative change of the rigid-motion information in one update: {worst}")
    assert worst["world"] < 1e-8
    assert worst["body"] > 1e-4


def test_world_and_body_frame_predictions_agree_exactly():
    """Without measurements the two parametrisations are the same linear model: equal marginals."""
    stream = [o for o in scene(seed=4) if isinstance(o, Odometry)]
    world, body = CooperativeEKF(INITIAL, error_frame="world"), CooperativeEKF(INITIAL, error_frame="body")
    a, b = run(world, stream), run(body, stream)
    for k in a:
        np.testing.assert_allclose(a[k].xyt, b[k].xyt, atol=1e-12)
        np.testing.assert_allclose(a[k].cov, b[k].cov, rtol=1e-9, atol=1e-15)
    with pytest.raises(ValueError, match="error_frame"):
        CooperativeEKF(INITIAL, error_frame="left")


@pytest.mark.parametrize("frame", ["world", "body"])
def test_ekf_error_frames_are_consistent_with_landmarks(noisy, frame):
    out = run(CooperativeEKF(INITIAL, error_frame=frame), noisy)
    assert rmse(out) < 0.5 * rmse(run(DeadReckoning(INITIAL), noisy))
    assert NEES_BAND[0] < errors(out)[1].mean() < NEES_BAND[1]
