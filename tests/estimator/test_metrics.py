"""Metrics on hand-made trajectories with known answers."""

from __future__ import annotations

import math
import time

import gtsam
import numpy as np
import pytest

from fleetloc.estimator.metrics import (HEADING_BIAS_WINDOW_S, error_series, evaluate, se2_between, se2_compose,
                                        se2_exp, se2_log, truth_at, wrap_angle)
from fleetloc.estimator.types import Trajectory

DT_NS = 100_000_000  # 10 Hz


def _truth(n: int = 400, robots: tuple[str, ...] = ("a", "b", "c")) -> dict[str, Trajectory]:
    """Robots driving different circles at 10 Hz, starting at stamp 1 s."""
    stamps = 10**9 + DT_NS * np.arange(n, dtype=np.int64)
    t = (stamps - stamps[0]) / 1e9
    out = {}
    for k, robot in enumerate(robots):
        r, w, c = 2.0 + k, 0.1 * (k + 1), np.array([3.0 * k, -k])
        phase = w * t + k
        xyt = np.column_stack([c[0] + r * np.cos(phase), c[1] + r * np.sin(phase),
                               wrap_angle(phase + np.pi / 2)])
        out[robot] = Trajectory(stamps, xyt)
    return out


def _map(truth: dict[str, Trajectory], fn) -> dict[str, Trajectory]:
    return {r: Trajectory(t.stamps_ns, fn(r, t.xyt.copy())) for r, t in truth.items()}


def test_constant_offset_gives_that_ate_and_zero_pairwise() -> None:
    truth = _truth()
    est = _map(truth, lambda r, x: x + [0.06, 0.08, 0.0])
    m = evaluate(est, truth)
    assert m["ate_rmse_m"] == pytest.approx(0.1, abs=1e-12)
    assert m["heading_rmse_deg"] == pytest.approx(0.0, abs=1e-9)
    assert m["pairwise_rmse_m"] == pytest.approx(0.0, abs=1e-9)  # a common translation is invisible
    assert m["nees"] is None
    assert m["coverage"] == 1.0
    assert m["n_evaluated"] == 3 * 400
    assert set(m) == {"ate_rmse_m", "heading_rmse_deg", "heading_bias_deg", "heading_bias_range_deg",
                      "pairwise_rmse_m", "nees", "nees_band_95", "nees_effective_samples", "per_robot", "n_evaluated",
                      "coverage"}
    assert m["per_robot"]["b"] == {"ate_rmse_m": pytest.approx(0.1), "heading_rmse_deg": pytest.approx(0.0),
                                   "nees": None, "n": 400}


@pytest.mark.parametrize("turned", [("a", "b", "c"), ("b",)], ids=["all", "one"])
def test_heading_offset_gives_heading_rmse_and_rotated_relative_positions(turned) -> None:
    """+2 deg of heading on the robots `turned`, positions exact. A turned robot i sees every j rotated
    by -delta: |R(-delta) u - u| = 2 |p_j - p_i| sin(delta / 2); an unturned i sees every j exactly
    (positions are exact), error 0. The RMS is over the 6 ordered pairs: with one robot turned,
    (b, j) and (j, b) differ, so scoring unordered pairs would not give this value."""
    truth = _truth()
    delta = math.radians(2.0)
    share = len(turned) / len(truth)
    est = _map(truth, lambda r, x: np.column_stack([x[:, :2], wrap_angle(x[:, 2] + (delta if r in turned else 0.0))]))
    m = evaluate(est, truth)
    assert m["heading_rmse_deg"] == pytest.approx(2.0 * math.sqrt(share), rel=1e-9)
    assert m["heading_bias_deg"] == pytest.approx(2.0 * share, rel=1e-9)
    assert m["heading_bias_range_deg"] is None  # 40 s of truth: one window, no range to show
    assert m["ate_rmse_m"] == pytest.approx(0.0, abs=1e-12)
    err = [2 * np.hypot(*(truth[j].xyt[:, :2] - truth[i].xyt[:, :2]).T) * math.sin(delta / 2) * (i in turned)
           for i in truth for j in truth if i != j]
    expected = math.sqrt(np.mean(np.square(np.concatenate(err))))
    assert m["pairwise_rmse_m"] == pytest.approx(expected, rel=1e-9)
    assert m["pairwise_rmse_m"] > 0.05


def test_heading_bias_is_signed_and_per_window() -> None:
    """+3 deg on one robot and -3 deg on another: RMSE 3 deg (as for +3 on both), bias 0 (+3 on both:
    3); a heading error growing linearly in time gives the window means' range."""
    truth = _truth()
    names = sorted(truth)
    sign = {names[0]: 1.0, names[1]: -1.0}
    opposite = _map(truth, lambda r, x: np.column_stack([x[:, :2], x[:, 2] + math.radians(3.0) * sign.get(r, 0.0)]))
    m = evaluate({r: opposite[r] for r in names[:2]}, {r: truth[r] for r in names[:2]})
    assert m["heading_rmse_deg"] == pytest.approx(3.0) and m["heading_bias_deg"] == pytest.approx(0.0, abs=1e-9)
    long = _truth(2500)  # 250 s: windows [0, 100), [100, 200), [200, 250) s
    t = long["a"].stamps_ns
    span_s = (t[-1] - t[0]) * 1e-9
    drift = _map(long, lambda r, x: np.column_stack([x[:, :2], x[:, 2] + math.radians(1.0) * (t - t[0]) * 1e-9 / span_s]))
    lo, hi = evaluate(drift, long)["heading_bias_range_deg"]
    w = HEADING_BIAS_WINDOW_S
    assert lo == pytest.approx((w - 0.1) / 2 / span_s, rel=1e-6)  # mean over the stamps 0, 0.1, ..., 99.9 s
    assert hi == pytest.approx((2 * w + span_s) / 2 / span_s, rel=1e-6)
    assert evaluate(_map(long, lambda r, x: x), long)["heading_bias_range_deg"] == pytest.approx([0.0, 0.0], abs=1e-12)


def test_common_rigid_motion_about_any_point_leaves_pairwise_zero() -> None:
    """R_i^T (p_j - p_i) is invariant under one rigid transform of every pose (heading included)."""
    truth = _truth()
    g = np.array([[7.0, -3.0, math.radians(30.0)]])  # rotation about a point far from the origin
    est = _map(truth, lambda r, x: se2_compose(np.repeat(g, len(x), 0), x))
    m = evaluate(est, truth)
    assert m["ate_rmse_m"] > 1.0
    assert m["heading_rmse_deg"] == pytest.approx(30.0)
    assert m["pairwise_rmse_m"] == pytest.approx(0.0, abs=1e-9)


def test_one_robot_shifted_gives_known_pairwise() -> None:
    """Shift robot b by 0.1 m: the 4 of 6 ordered pairs that involve b are off by exactly 0.1 m."""
    truth = _truth()
    est = _map(truth, lambda r, x: x + ([0.0, 0.1, 0.0] if r == "b" else 0.0))
    m = evaluate(est, truth)
    assert m["pairwise_rmse_m"] == pytest.approx(0.1 * math.sqrt(4 / 6), rel=1e-9)
    assert m["ate_rmse_m"] == pytest.approx(0.1 * math.sqrt(1 / 3), rel=1e-9)
    assert m["per_robot"]["a"]["ate_rmse_m"] == pytest.approx(0.0, abs=1e-12)


def test_nees_of_errors_drawn_from_the_covariance_is_one() -> None:
    rng = np.random.default_rng(7)
    n = 20000
    stamps = np.arange(n, dtype=np.int64) * DT_NS
    est_xyt = np.column_stack([rng.uniform(-5, 5, (n, 2)), rng.uniform(-np.pi, np.pi, n)])
    cov = np.array([[0.04, 0.01, 0.002], [0.01, 0.02, -0.001], [0.002, -0.001, 0.01]])
    xi = rng.multivariate_normal(np.zeros(3), cov, n)
    true_xyt = se2_compose(est_xyt, se2_exp(xi))  # T_true = T_est Exp(xi), xi in body tangent space
    truth = {"a": Trajectory(stamps, true_xyt)}
    m = evaluate({"a": Trajectory(stamps, est_xyt, np.repeat(cov[None], n, 0))}, truth)
    assert m["nees"] == pytest.approx(1.0, abs=0.03)
    overconfident = evaluate({"a": Trajectory(stamps, est_xyt, np.repeat(cov[None] / 4, n, 0))}, truth)
    assert overconfident["nees"] == pytest.approx(4.0, rel=0.03)
    assert overconfident["per_robot"]["a"]["nees"] == pytest.approx(overconfident["nees"])


def test_se2_helpers_match_gtsam_conventions() -> None:
    rng = np.random.default_rng(1)
    a = np.column_stack([rng.normal(size=(50, 2)), rng.uniform(-3, 3, 50)])
    b = np.column_stack([rng.normal(size=(50, 2)), rng.uniform(-3, 3, 50)])
    xi = np.column_stack([rng.normal(size=(50, 2)), rng.uniform(-3, 3, 50)])
    np.testing.assert_allclose(se2_log(se2_exp(xi)), xi, atol=1e-12)
    np.testing.assert_allclose(se2_log(se2_exp(xi * 1e-9)), xi * 1e-9, rtol=0, atol=1e-15)
    np.testing.assert_allclose(se2_compose(a, se2_between(a, b)), b, atol=1e-12)
    for k in range(5):
        pa, pb = gtsam.Pose2(*a[k]), gtsam.Pose2(*b[k])
        np.testing.assert_allclose(se2_log(se2_between(a[k], b[k]))[0],
                                   gtsam.Pose2.Logmap(pa.between(pb)), atol=1e-9)
        np.testing.assert_allclose(se2_exp(xi[k])[0], gtsam.Pose2.Expmap(xi[k]).matrix()[[0, 1], 2].tolist()
                                   + [gtsam.Pose2.Expmap(xi[k]).theta()], atol=1e-9)


def test_truth_at_interpolates_and_excludes_gaps_and_ends() -> None:
    stamps = np.array([0, 100, 200, 1200, 1300], dtype=np.int64) * 1_000_000  # gap 200 ms -> 1200 ms
    xyt = np.array([[0, 0, 3.1], [1, 0, -3.1], [2, 0, 0], [3, 0, 0], [4, 0, 0]], dtype=float)
    truth = Trajectory(stamps, xyt)
    query = np.array([-50, 0, 50, 150, 700, 1200, 1250, 1300, 1400], dtype=np.int64) * 1_000_000
    out, valid = truth_at(truth, query, max_gap_s=0.1)
    assert valid.tolist() == [False, True, True, True, False, True, True, True, False]
    assert out[2, 0] == pytest.approx(0.5)
    assert abs(out[2, 2]) == pytest.approx(math.pi)  # short way round, not through 0
    assert out[3, 0] == pytest.approx(1.5)
    assert np.isnan(out[~valid]).all()
    assert truth_at(truth, query, max_gap_s=2.0)[1][4]  # the gap is accepted with a larger limit


def test_truth_gaps_exclude_stamps_from_every_metric() -> None:
    full = _truth(n=100)["a"]
    keep = (np.arange(100) < 30) | ((np.arange(100) >= 50) & (np.arange(100) < 80))  # gap and early end
    truth = {"a": Trajectory(full.stamps_ns[keep], full.xyt[keep])}
    bad = full.xyt.copy()
    bad[~keep] += [100.0, 0, 0]  # huge error only where truth is missing
    m = evaluate({"a": Trajectory(full.stamps_ns, bad)}, truth)
    assert m["ate_rmse_m"] == pytest.approx(0.0, abs=1e-12)
    assert m["n_evaluated"] == keep.sum() == 60
    assert m["coverage"] == 1.0
    stamps, err = error_series(Trajectory(full.stamps_ns, bad), truth["a"])
    assert len(stamps) == 60 and np.allclose(err, 0.0)


def test_coverage_counts_missing_estimates() -> None:
    truth = _truth(n=100)
    est = {"a": truth["a"], "b": Trajectory(truth["b"].stamps_ns[::2], truth["b"].xyt[::2])}
    m = evaluate(est, truth)  # c never estimated, b half the time
    assert m["coverage"] == pytest.approx((100 + 50) / 300)
    assert m["n_evaluated"] == 150
    assert m["per_robot"]["c"] == {"ate_rmse_m": None, "heading_rmse_deg": None, "nees": None, "n": 0}
    explicit = evaluate(est, truth, eval_stamps_ns=np.concatenate([truth["a"].stamps_ns,
                                                                  truth["a"].stamps_ns[-1:] + DT_NS]))
    assert explicit["coverage"] == pytest.approx(150 / 300)  # the extra stamp has no truth
    assert evaluate({}, truth)["coverage"] is None and evaluate({}, truth)["ate_rmse_m"] is None


def test_evaluate_is_fast_on_a_fleet() -> None:
    truth = _truth(n=2000, robots=("r1", "r2", "r3", "r4", "r5"))
    rng = np.random.default_rng(0)
    est = {r: Trajectory(t.stamps_ns, t.xyt + rng.normal(0, 0.05, t.xyt.shape),
                         np.repeat(np.diag([0.0025, 0.0025, 0.0025])[None], len(t), 0))
           for r, t in truth.items()}
    start = time.perf_counter()
    m = evaluate(est, truth)
    assert time.perf_counter() - start < 0.5
    assert m["n_evaluated"] == 10000
    assert 0.8 < m["nees"] < 1.2


def test_trajectory_after_keeps_the_later_rows():
    from fleetloc.estimator.types import Trajectory

    t = Trajectory(np.array([1, 2, 3]), np.arange(9.0).reshape(3, 3), np.stack([np.eye(3) * k for k in (1, 2, 3)]))
    later = t.after(1)
    assert list(later.stamps_ns) == [2, 3] and later.xyt[0, 0] == 3.0 and later.cov[1, 0, 0] == 3.0
    assert len(Trajectory(np.array([5]), np.zeros((1, 3))).after(5)) == 0
