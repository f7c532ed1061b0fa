"""Accuracy metrics of estimated trajectories against ground truth (numpy only, no gtsam).

Every metric is computed in the reference frame as estimated, with NO alignment: the reference
frame is the truth frame by construction, so a method that gets the frame wrong pays for it.
Truth is interpolated at the estimate stamps and a stamp is evaluated only where truth exists
(between two truth samples at most `max_gap_s` apart, or exactly on a truth sample).

Poses are (x [m], y [m], theta [rad]) rows. SE(2) helpers follow GTSAM's Pose2 conventions:
tangent vectors are (v_x, v_y, omega) in body coordinates, `T = T_0 * Exp(xi)`.
Undefined results (nothing evaluated, no covariance) are None, never NaN.
"""

from __future__ import annotations

import math

import numpy as np

from fleetloc.estimator.types import Trajectory

#: heading_bias_range_deg: the team's mean heading error over windows of this length [s]
HEADING_BIAS_WINDOW_S = 100.0

#: Below this |theta| [rad] the SE(2) Exp/Log use Taylor series for sin(t)/t and (1 - cos t)/t.
_SMALL_ANGLE = 1e-6


def wrap_angle(a: np.ndarray) -> np.ndarray:
    """Angles [rad] wrapped to [-pi, pi)."""
    return (np.asarray(a, dtype=float) + np.pi) % (2.0 * np.pi) - np.pi


def se2_compose(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a * b for (N, 3) poses: (R_a t_b + t_a, theta_a + theta_b), heading wrapped."""
    a, b = np.atleast_2d(a), np.atleast_2d(b)
    c, s = np.cos(a[:, 2]), np.sin(a[:, 2])
    x = a[:, 0] + c * b[:, 0] - s * b[:, 1]
    y = a[:, 1] + s * b[:, 0] + c * b[:, 1]
    return np.column_stack([x, y, wrap_angle(a[:, 2] + b[:, 2])])


def se2_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a^-1 * b for (N, 3) poses: (R_a^T (t_b - t_a), theta_b - theta_a), heading wrapped."""
    a, b = np.atleast_2d(a), np.atleast_2d(b)
    c, s = np.cos(a[:, 2]), np.sin(a[:, 2])
    dx, dy = b[:, 0] - a[:, 0], b[:, 1] - a[:, 1]
    return np.column_stack([c * dx + s * dy, -s * dx + c * dy, wrap_angle(b[:, 2] - a[:, 2])])


def _v_coeffs(theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A = sin(t)/t, B = (1 - cos t)/t of the SE(2) left Jacobian V = [[A, -B], [B, A]]."""
    small = np.abs(theta) < _SMALL_ANGLE
    t = np.where(small, 1.0, theta)
    a = np.where(small, 1.0 - theta**2 / 6.0, np.sin(t) / t)
    b = np.where(small, theta / 2.0 - theta**3 / 24.0, (1.0 - np.cos(t)) / t)
    return a, b


def se2_exp(xi: np.ndarray) -> np.ndarray:
    """Pose2 Exp of (N, 3) tangent vectors (v_x, v_y, omega): t = V(omega) v, theta = omega."""
    xi = np.atleast_2d(np.asarray(xi, dtype=float))
    a, b = _v_coeffs(xi[:, 2])
    x = a * xi[:, 0] - b * xi[:, 1]
    y = b * xi[:, 0] + a * xi[:, 1]
    return np.column_stack([x, y, wrap_angle(xi[:, 2])])


def se2_log(p: np.ndarray) -> np.ndarray:
    """Pose2 Log of (N, 3) poses: omega = wrap(theta), v = V(omega)^-1 t, V^-1 = [[A, B], [-B, A]] / (A^2 + B^2)."""
    p = np.atleast_2d(np.asarray(p, dtype=float))
    w = wrap_angle(p[:, 2])
    a, b = _v_coeffs(w)
    det = a * a + b * b
    vx = (a * p[:, 0] + b * p[:, 1]) / det
    vy = (-b * p[:, 0] + a * p[:, 1]) / det
    return np.column_stack([vx, vy, w])


def truth_at(truth: Trajectory, stamps_ns: np.ndarray,
             max_gap_s: float = 0.1) -> tuple[np.ndarray, np.ndarray]:
    """Truth interpolated at `stamps_ns` [ns] -> (xyt (M, 3), valid (M,) bool).

    With truth samples t0 <= s < t1 around the stamp s and w = (s - t0) / (t1 - t0):
    x, y = (1 - w) p0 + w p1 and theta = wrap(theta0 + w * wrap(theta1 - theta0)) (the short way
    round the circle). Valid where s equals a truth stamp, or t1 - t0 <= max_gap_s [s]; invalid
    rows (before, after or inside a gap of the truth) are NaN.
    """
    stamps = np.asarray(stamps_ns, dtype=np.int64).reshape(-1)
    out = np.full((len(stamps), 3), np.nan)
    valid = np.zeros(len(stamps), dtype=bool)
    if len(truth) == 0 or len(stamps) == 0:
        return out, valid
    order = np.argsort(truth.stamps_ns, kind="stable")
    ts, xyt = truth.stamps_ns[order], truth.xyt[order]
    n = len(ts)
    i1 = np.searchsorted(ts, stamps, side="right")
    i0 = i1 - 1
    i0c, i1c = np.clip(i0, 0, n - 1), np.clip(i1, 0, n - 1)
    exact = (i0 >= 0) & (ts[i0c] == stamps)
    inside = (i0 >= 0) & (i1 < n)
    gap_ns = (ts[i1c] - ts[i0c]).astype(float)
    valid = exact | (inside & (gap_ns <= max_gap_s * 1e9))
    w = np.where(exact | ~inside, 0.0, (stamps - ts[i0c]).astype(float) / np.where(gap_ns > 0, gap_ns, 1.0))
    p0, p1 = xyt[i0c], xyt[i1c]
    out[:, :2] = p0[:, :2] + w[:, None] * (p1[:, :2] - p0[:, :2])
    out[:, 2] = wrap_angle(p0[:, 2] + w * wrap_angle(p1[:, 2] - p0[:, 2]))
    out[~valid] = np.nan
    return out, valid


def error_series(est: Trajectory, truth: Trajectory,
                 max_gap_s: float = 0.1) -> tuple[np.ndarray, np.ndarray]:
    """(stamps_ns (K,), position error [m] (K,)) = |p_est - p_true| at the stamps with truth."""
    true_xyt, valid = truth_at(truth, est.stamps_ns, max_gap_s)
    err = np.hypot(*(est.xyt[valid, :2] - true_xyt[valid, :2]).T)
    return est.stamps_ns[valid], err


def _rms(x: np.ndarray) -> float | None:
    """sqrt(mean(x^2)), None for an empty input."""
    return float(math.sqrt(np.mean(np.square(x)))) if len(x) else None


def _window_mean_range(stamps_ns: np.ndarray, x: np.ndarray, window_s: float) -> list[float] | None:
    """[min, max] over windows of `window_s` seconds from the first stamp of the mean of x in each
    (windows without a sample skipped); None with fewer than two such windows (a run shorter than a
    window has no range to show)."""
    if not len(x):
        return None
    k = (stamps_ns - stamps_ns.min()) // int(window_s * 1e9)
    counts = np.bincount(k)
    filled = counts > 0
    if filled.sum() < 2:
        return None
    means = np.bincount(k, weights=x)[filled] / counts[filled]
    return [float(means.min()), float(means.max())]


def _nees_band_fields(series: list[np.ndarray]) -> dict:
    """nees_band_95 [lo, hi] and nees_effective_samples of the robots' NEES series (estimator.nees)."""
    from fleetloc.estimator.nees import nees_band

    band = nees_band(series)
    if band is None:
        return {"nees_band_95": None, "nees_effective_samples": None}
    (lo, hi), k = band
    return {"nees_band_95": [lo, hi], "nees_effective_samples": k}


def nees_per_dof(est: Trajectory, true_xyt: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """e^T P^-1 e / 3 per valid stamp with a finite covariance, e = Log(T_est^-1 T_true)."""
    if est.cov is None:
        return np.empty(0)
    cov = est.cov[valid]
    e = se2_log(se2_between(est.xyt[valid], true_xyt[valid]))
    ok = np.isfinite(cov).all(axis=(1, 2)) if len(cov) else np.zeros(0, bool)
    ok[ok] = np.linalg.det(cov[ok]) > 0
    if not ok.any():
        return np.empty(0)
    sol = np.linalg.solve(cov[ok], e[ok][:, :, None])[:, :, 0]
    return np.einsum("ij,ij->i", e[ok], sol) / 3.0


def _pairwise_errors(evaluated: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]]) -> np.ndarray:
    """|R_i^T (p_j - p_i)|_est - R_i^T (p_j - p_i)|_true| [m] for every ordered pair and shared stamp.

    `evaluated[robot]` = (stamps_ns, est_xyt, true_xyt) restricted to stamps with truth; stamps are
    matched exactly. Each side rotates by its own heading theta_i (estimated, resp. true).
    """
    errs: list[np.ndarray] = []
    robots = sorted(evaluated)
    for ri in robots:
        si, ei, ti = evaluated[ri]
        for rj in robots:
            if rj == ri:
                continue
            sj, ej, tj = evaluated[rj]
            _, ii, jj = np.intersect1d(si, sj, assume_unique=False, return_indices=True)
            if not len(ii):
                continue
            rel_est = se2_between(ei[ii], ej[jj])[:, :2]
            rel_true = se2_between(ti[ii], tj[jj])[:, :2]
            errs.append(np.hypot(*(rel_est - rel_true).T))
    return np.concatenate(errs) if errs else np.empty(0)


def evaluate(estimates: dict[str, Trajectory], truth: dict[str, Trajectory], *,
             eval_stamps_ns: np.ndarray | dict[str, np.ndarray] | None = None,
             max_gap_s: float = 0.1) -> dict:
    """Accuracy of one method's per-robot trajectories against truth, in the reference frame.

    Over all robots and evaluated stamps (estimate present and truth valid at the stamp):
      ate_rmse_m        sqrt(mean |p_est - p_true|^2) [m], no alignment
      heading_rmse_deg  sqrt(mean wrap(theta_est - theta_true)^2) [deg]
      heading_bias_deg  mean wrap(theta_est - theta_true) [deg]: the team's common heading error, a
                        rotation of the whole estimate in the reference frame (which robot-to-robot
                        measurements cannot observe; pairwise_rmse_m does not see it)
      heading_bias_range_deg  [min, max] of that mean over HEADING_BIAS_WINDOW_S windows from the
                        first evaluated stamp [deg]
      pairwise_rmse_m   RMS over ordered pairs (i, j) and shared stamps of
                        |R_i^T (p_j - p_i)_est - R_i^T (p_j - p_i)_true| [m], each side with its own R_i
      nees              mean of e^T P^-1 e / 3 with e = Log(T_est^-1 T_true) (Pose2 body tangent,
                        consistent estimator -> 1), over stamps with a covariance; None if none
      nees_band_95      [lo, hi]: where a consistent estimator's nees falls with 95% probability over
                        this run, for nees_effective_samples independent samples (estimator.nees:
                        each robot's samples divided by their NEES series' autocorrelation time)
      per_robot         {robot: {ate_rmse_m, heading_rmse_deg, nees, n}}
      n_evaluated       number of (robot, stamp) points evaluated
      coverage          evaluated points / evaluation points with truth (None if there is no such point)

    Evaluation points are (robot, stamp) for every truth robot and every stamp in `eval_stamps_ns`
    (one array for all robots, or one per robot) where truth is valid; by default the stamps are the
    union of all robots' estimate stamps (estimators are queried at the same stamps for every robot),
    so a robot the method never linked lowers coverage instead of silently improving the RMSE.
    """
    if eval_stamps_ns is None:
        all_stamps = [t.stamps_ns for t in estimates.values()]
        eval_stamps_ns = np.unique(np.concatenate(all_stamps)) if all_stamps else np.empty(0, np.int64)
    evaluated: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
    per_robot: dict[str, dict] = {}
    pos_err, head_err, head_stamps, nees_terms = [], [], [], []
    n_points = n_covered = 0
    for robot in sorted(truth):
        stamps = eval_stamps_ns[robot] if isinstance(eval_stamps_ns, dict) else eval_stamps_ns
        n_points += int(truth_at(truth[robot], np.asarray(stamps, np.int64), max_gap_s)[1].sum())
        est = estimates.get(robot)
        if est is None or len(est) == 0:
            per_robot[robot] = {"ate_rmse_m": None, "heading_rmse_deg": None, "nees": None, "n": 0}
            continue
        true_xyt, valid = truth_at(truth[robot], est.stamps_ns, max_gap_s)
        evaluated[robot] = (est.stamps_ns[valid], est.xyt[valid], true_xyt[valid])
        n_covered += int(np.isin(est.stamps_ns[valid], stamps).sum())
        pe = np.hypot(*(est.xyt[valid, :2] - true_xyt[valid, :2]).T)
        he = np.degrees(wrap_angle(est.xyt[valid, 2] - true_xyt[valid, 2]))
        ne = nees_per_dof(est, true_xyt, valid)
        pos_err.append(pe)
        head_err.append(he)
        head_stamps.append(est.stamps_ns[valid])
        nees_terms.append(ne)
        per_robot[robot] = {"ate_rmse_m": _rms(pe), "heading_rmse_deg": _rms(he),
                            "nees": float(ne.mean()) if len(ne) else None, "n": int(valid.sum())}
    pe_all = np.concatenate(pos_err) if pos_err else np.empty(0)
    he_all = np.concatenate(head_err) if head_err else np.empty(0)
    ne_all = np.concatenate(nees_terms) if nees_terms else np.empty(0)
    return {
        "ate_rmse_m": _rms(pe_all),
        "heading_rmse_deg": _rms(he_all),
        "heading_bias_deg": float(he_all.mean()) if len(he_all) else None,
        "heading_bias_range_deg": _window_mean_range(np.concatenate(head_stamps) if head_stamps else np.empty(0, np.int64),
                                                     he_all, HEADING_BIAS_WINDOW_S),
        "pairwise_rmse_m": _rms(_pairwise_errors(evaluated)),
        "nees": float(ne_all.mean()) if len(ne_all) else None,
        **_nees_band_fields(nees_terms),
        "per_robot": per_robot,
        "n_evaluated": int(len(pe_all)),
        "coverage": n_covered / n_points if n_points else None,
    }
