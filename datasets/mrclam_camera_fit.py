"""MRCLAM camera identification against the Vicon truth (datasets.mrclam_identify explains the method
and gives DS6's numbers): range-bearing residuals per observer and target kind, the camera latency,
each camera's range-bearing model (bias, bearing scale and bend, depth range) and the lag-1
correlation its residuals keep."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from fleetloc.datasets.mrclam import RawMrclam, interpolate_truth, subject_name
from fleetloc.datasets.mrclam_noise import RangeBearingNoise
from fleetloc.datasets.residuals import MAD_TO_SIGMA, TRUTH_MAX_GAP_S, huber_lstsq, relative_xyt, robust_stats, wrap

GROSS_RANGE_M = 0.5
GROSS_BEARING_RAD = 0.1
LATENCY_RATE_SPAN_S = 0.1  # the truth's bearing rate for the latency fit: a central difference over this span
LAG1_MAX_S = 2.0  # consecutive residuals of one (observer, target) closer than this form a lag-1 pair
BEARING_LINE_GAIN = 0.9  # a bearing scale is modelled only where it cuts the bearing sigma by 10% or more
BEARING_CURVE_GAIN = 0.9  # ... and a bent response (cubic) only where it cuts that sigma by 10% more
RANGE_DEPTH_GAIN = 0.9  # the depth range model is used only where it cuts the range sigma by 10% or more


def _subjects_seen(raw: RawMrclam, name: str) -> list[int | None]:
    """The MRCLAM subject number observer `name` measured in each of its measurement rows; None for an
    unknown barcode, the observer itself or a subject without truth."""
    subjects: list[int | None] = []
    for barcode in raw.robots[name].meas[:, 0]:
        subject = raw.barcode_to_subject.get(int(barcode))
        target = subject_name(subject) if subject is not None else None
        known = target is not None and target != name and (target in raw.robots or target in raw.landmarks)
        subjects.append(subject if known else None)
    return subjects


def _targets_seen(raw: RawMrclam, name: str, stamps_ns: np.ndarray,
                  subjects: list[int | None] | None = None) -> tuple[np.ndarray, np.ndarray, list[int | None]]:
    """The truth of what observer `name` measured in each of its measurement rows, at `stamps_ns` (one
    per row): (q (N, 2): the target's position in the observer's body frame [m] from both Vicon
    trajectories (a landmark's surveyed position), ok (N,), subject (N,): _subjects_seen, computed here
    unless given). ok is False where the subject is None or either truth has a gap > TRUTH_MAX_GAP_S
    at the stamp."""
    gap = int(TRUTH_MAX_GAP_S * 1e9)
    r = raw.robots[name]
    p, ok = interpolate_truth(r.truth, stamps_ns, gap)
    if subjects is None:
        subjects = _subjects_seen(raw, name)
    n = len(subjects)
    txy = np.zeros((n, 2))
    ok = ok & np.array([s is not None for s in subjects], dtype=bool)
    for subject in set(subjects) - {None}:
        sel = np.array([s == subject for s in subjects])
        target = subject_name(subject)
        if target in raw.robots:
            q, okq = interpolate_truth(raw.robots[target].truth, stamps_ns[sel], gap)
            txy[sel], ok[sel] = q[:, :2], ok[sel] & okq
        else:
            txy[sel] = raw.landmarks[target][:2]
    return relative_xyt(p, np.c_[txy, np.zeros(n)])[:, :2], ok, subjects


def range_bearing_residuals(raw: RawMrclam, latency_s: float = 0.0) -> dict[tuple[str, str], np.ndarray]:
    """(observer, target_kind) -> (N, 6) rows of (measured range [m], range residual [m], bearing
    residual [rad], stamp [s from the first measurement], target subject number, measured bearing
    [rad]), in stamp order per observer; the truth is taken at each stamp less `latency_s` [s] (when
    the image was taken)."""
    out: dict[tuple[str, str], list] = {}
    t_first = min(int(r.meas_ns[0]) for r in raw.robots.values() if len(r.meas_ns))
    shift = round(latency_s * 1e9)
    for name, r in raw.robots.items():
        if not len(r.meas_ns):
            continue
        rel, ok, subjects = _targets_seen(raw, name, r.meas_ns - shift)
        for i, (_, rng, brg) in enumerate(r.meas):
            if not ok[i]:
                continue
            kind = "robot" if subject_name(subjects[i]) in raw.robots else "landmark"
            res = (rng, rng - math.hypot(rel[i, 0], rel[i, 1]), float(wrap(brg - math.atan2(rel[i, 1], rel[i, 0]))),
                   (int(r.meas_ns[i]) - t_first) * 1e-9, float(subjects[i]), brg)
            out.setdefault((name, kind), []).append(res)
    return {k: np.array(v) for k, v in out.items()}


def measurement_latency(raw: RawMrclam) -> tuple[float, dict]:
    """(latency [s], report): how long before its stamp a camera's image is taken. A target's true
    bearing changes at rate bdot [rad/s] (the observer turning, either robot moving), so an image
    taken `latency` before its stamp reads b(t - latency) = b(t) - latency * bdot: the bearing
    residual against the truth at the stamp is c_observer - latency * bdot. Fitted by Huber IRLS
    (huber_lstsq) with one intercept per observer (its bearing bias) and a common latency, over every
    measurement of a known subject whose truth is there within LATENCY_RATE_SPAN_S / 2 of the stamp
    (bdot by central difference of the truth), gross residuals (> GROSS_BEARING_RAD) left out. Per
    observer too, as a check (report["per_observer_s"]): on DS6 31-37 ms each, 33 ms pooled (on its
    first half alone 22-40 ms, 32 ms pooled)."""
    half = round(LATENCY_RATE_SPAN_S * 1e9 / 2)
    names = sorted(raw.robots)
    obs_col, y, rate = [], [], []
    for j, name in enumerate(names):
        r = raw.robots[name]
        if not len(r.meas_ns):
            continue
        subjects = _subjects_seen(raw, name)
        seen = [_targets_seen(raw, name, r.meas_ns + dt, subjects) for dt in (-half, 0, half)]
        ok = seen[0][1] & seen[1][1] & seen[2][1]
        before, at, after = (np.arctan2(q[:, 1], q[:, 0]) for q, _, _ in seen)
        res = wrap(r.meas[:, 2] - at)
        keep = ok & (np.abs(res) < GROSS_BEARING_RAD)
        obs_col.append(np.full(int(keep.sum()), j))
        y.append(res[keep])
        rate.append(wrap(after - before)[keep] / LATENCY_RATE_SPAN_S)
    col, y_all, rate_all = np.concatenate(obs_col), np.concatenate(y), np.concatenate(rate)
    onehot = (col[:, None] == np.arange(len(names))[None, :]).astype(float)
    used = onehot.any(axis=0)
    coef, sigma = huber_lstsq(np.c_[onehot[:, used], -rate_all], y_all)
    per = {}
    for j, name in enumerate(names):
        sel = col == j
        if sel.sum() > 50:
            per[name] = float(huber_lstsq(np.c_[np.ones(sel.sum()), -rate_all[sel]], y_all[sel])[0][1])
    biases = dict(zip([n for n, u in zip(names, used) if u], (float(c) for c in coef[:-1])))
    return float(coef[-1]), {"latency_s": float(coef[-1]), "per_observer_s": per, "bearing_bias_rad": biases,
                             "n": int(len(y_all)), "bearing_sigma_rad": sigma}


def bearing_poly(rows: np.ndarray, degree: int) -> tuple[tuple[float, ...], float]:
    """(c_0 .. c_degree, sigma) of bearing residual = sum_k c_k b^k in the measured bearing b [rad]:
    Huber IRLS over the residuals that are not gross; sigma = 1.4826 MAD of what it leaves.
    Degree 1 is a bias and a field-of-view scale, 3 adds a lens's bend."""
    keep = np.abs(rows[:, 2]) < GROSS_BEARING_RAD
    x, y = rows[keep, 5], rows[keep, 2]
    coef, sigma = huber_lstsq(np.vander(x, degree + 1, increasing=True), y)
    return tuple(float(c) for c in coef), sigma


def range_depth_fit(rows: np.ndarray, bearing_rad: np.ndarray) -> tuple[float, float, float]:
    """(bias, scale, axis) of a camera that reports depth along an optical axis at `axis` [rad]:
    measured = bias + scale * range * cos(bearing - axis), with range = measured - residual (the
    truth) and bearing the corrected measured bearing. As scale cos(b - axis) = A cos b + B sin b
    with (A, B) = scale (cos axis, sin axis), the fit is linear in (bias, A, B): Huber IRLS over
    the rows that the pure depth model (range cos b) does not call gross."""
    measured = rows[:, 0]
    truth = measured - rows[:, 1]
    keep = np.abs(measured - truth * np.cos(bearing_rad)) < GROSS_RANGE_M
    a = np.c_[np.ones(int(keep.sum())), truth[keep] * np.cos(bearing_rad[keep]),
              truth[keep] * np.sin(bearing_rad[keep])]
    (bias, ca, sa), _ = huber_lstsq(a, measured[keep])
    return float(bias), float(math.hypot(ca, sa)), float(math.atan2(sa, ca))


def camera_model(rows: np.ndarray) -> tuple[RangeBearingNoise, dict, np.ndarray]:
    """The camera model of (N, 6) residual rows (see range_bearing_residuals) and the rows with
    the residuals it leaves (column 0: the corrected range, 1 and 2: its range and bearing residuals).

    Bearing: bias = median, sigma = 1.4826 MAD; or a bias line in the measured bearing (bearing_poly,
    degree 1) where it cuts the robust sigma below BEARING_LINE_GAIN times that; or a cubic (degree
    3) where it cuts the sigma of the model chosen so far below BEARING_CURVE_GAIN times that.
    Range: bias = median, sigma = 1.4826 MAD, or the depth model (range_depth_fit) where it cuts
    the robust sigma of the corrected range below RANGE_DEPTH_GAIN times that."""
    r, b = robust_stats(rows[:, 1]), robust_stats(rows[:, 2])
    (bias, scale), sigma = bearing_poly(rows, 1)
    (c0, c1, c2, c3), sigma3 = bearing_poly(rows, 3)
    rep_line = {"bearing_line_bias_rad": bias, "bearing_line_scale": scale, "bearing_line_sigma_rad": sigma,
                "bearing_cubic_rad": [c0, c1, c2, c3], "bearing_cubic_sigma_rad": sigma3}
    if sigma < BEARING_LINE_GAIN * b["sigma"]:
        b = {**b, "bias": bias, "sigma": sigma}
    else:
        scale = 0.0
    curve = (0.0, 0.0)
    if sigma3 < BEARING_CURVE_GAIN * b["sigma"]:
        b, scale, curve = {**b, "bias": c0, "sigma": sigma3}, c1, (c2, c3)
    probe = RangeBearingNoise(1.0, r["bias"], 1.0, b["bias"], bearing_scale=scale, bearing_curve=curve)
    bearing = np.array([probe.true_bearing(x) for x in rows[:, 5]])
    truth = rows[:, 0] - rows[:, 1]
    d_bias, d_scale, d_axis = range_depth_fit(rows, bearing)
    depth = replace(probe, range_bias_m=d_bias, range_is_depth=True, range_scale=d_scale, range_axis_rad=d_axis)
    d_range = np.array([depth.true_range(m, x) for m, x in zip(rows[:, 0], bearing)])
    d_stats = robust_stats(d_range[np.isfinite(d_range)] - truth[np.isfinite(d_range)])
    rep_depth = {"depth_bias_m": d_bias, "depth_scale": d_scale, "depth_axis_rad": d_axis,
                 "depth_sigma_range_m": d_stats["sigma"], "constant_bias_sigma_range_m": r["sigma"]}
    model = replace(probe, sigma_range_m=max(r["sigma"], 1e-3), sigma_bearing_rad=max(b["sigma"], 1e-4), n=r["n"])
    if d_stats["sigma"] < RANGE_DEPTH_GAIN * r["sigma"]:
        model = replace(depth, sigma_range_m=max(d_stats["sigma"], 1e-3), sigma_bearing_rad=model.sigma_bearing_rad,
                        n=r["n"])
    left = rows.copy()
    left[:, 0] = [model.true_range(m, x) for m, x in zip(rows[:, 0], bearing)]
    left[:, 1] = left[:, 0] - truth
    left[:, 2] = rows[:, 2] - (rows[:, 5] - bearing) + b["bias"]  # what the model leaves, bias kept
    left = left[np.isfinite(left[:, 0])]
    rep = {"n": r["n"], "range_bias_m": model.range_bias_m, "sigma_range_m": model.sigma_range_m,
           "range_is_depth": model.range_is_depth, "range_scale": model.range_scale,
           "range_axis_rad": model.range_axis_rad,
           "bearing_bias_rad": b["bias"], "sigma_bearing_rad": b["sigma"],
           "gross_range_fraction": float(np.mean(np.abs(left[:, 1]) > GROSS_RANGE_M)),
           "gross_bearing_fraction": float(np.mean(np.abs(rows[:, 2]) > GROSS_BEARING_RAD)),
           "sigma_range_by_range_m": {f"{lo}-{hi}": robust_stats(left[(left[:, 0] >= lo) & (left[:, 0] < hi), 1])["sigma"]
                                      for lo, hi in ((0, 2), (2, 4), (4, 10))}}
    rep.update(rep_line, bearing_scale=scale, bearing_curve=list(curve), **rep_depth)
    return model, rep, left


def lag1_correlation(rows: np.ndarray) -> tuple[float, float]:
    """Lag-1 correlation of (range, bearing) residuals between consecutive measurements of the same
    target by the same observer less than LAG1_MAX_S apart (residuals robustly standardised and
    clipped at 3 sigma so gross outliers do not dominate)."""
    out = []
    for col in (1, 2):
        z = (rows[:, col] - np.median(rows[:, col])) / max(MAD_TO_SIGMA * np.median(np.abs(rows[:, col] - np.median(rows[:, col]))), 1e-12)
        z = np.clip(z, -3, 3)
        pairs = []
        for tgt in np.unique(rows[:, 4]):
            sel = np.flatnonzero(rows[:, 4] == tgt)
            ok = np.diff(rows[sel, 3]) < LAG1_MAX_S
            pairs.append(np.c_[z[sel[:-1][ok]], z[sel[1:][ok]]])
        v = np.vstack(pairs)
        out.append(float(np.corrcoef(v[:, 0], v[:, 1])[0, 1]) if len(v) > 10 else 0.0)
    return out[0], out[1]


def ar1_factor(rho: float) -> float:
    """Sigma inflation that gives independent factors the information of AR(1)-correlated ones:
    the variance of a mean of many AR(1) samples is (1 + rho) / (1 - rho) times the white one."""
    rho = min(max(rho, 0.0), 0.99)
    return math.sqrt((1 + rho) / (1 - rho))
