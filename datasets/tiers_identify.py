"""Identification of the TIERS noise model (datasets.tiers_noise) against the mocap truth; the loader is
datasets.tiers, the CLI tools/identify_tiers_noise.py.

Noise identification (`identify_noise`; tools/identify_tiers_noise.py writes datasets/noise/tiers.json,
the loader's default), the same model for every method:
* range: residual = range - |p_a(t) - p_b(t)|, the truth linear in (x, y) at the range's stamp
  (skipped in truth gaps > TRUTH_MAX_GAP_S); bias = median, sigma = 1.4826 MAD, per pair and per
  kind (robot-robot / robot-anchor). Per pair is used when a pair's sigma is more than
  PAIR_SIGNIFICANCE standard errors (1.166 sigma / sqrt(n), the MAD's) off its kind's: on TIERS the
  pairs span 0.036-0.052 m (up to 5 standard errors off) while the two kinds agree (0.044, 0.045).
  Their time correlation per kind (`correlation_fit`: rho(dt) = c e^(-dt/tau)) gives each pair's
  sigma inflation at its rate (`correlation_inflation`, 2.75-4.15 on TIERS).
* odometry, per robot: windows of W s (starting every W/2 at step ends): the composed odometry o and
  the truth's relative pose t over the same span, in the window start's body frame.
  Calibration (`mount_fit`, over MOUNT_WINDOW_S windows; complex numbers for the displacements):
  t_xy = k o_xy + (e^{i dtheta} - 1) n, k = s e^{-i yaw}, n = e^{-i yaw} m: the distance scale s and
  the pose (m, yaw) of the mocap body in the odometry's frame; the turn scale from t_dtheta =
  s_t o_dtheta over TURN_WINDOW_S windows (`turn_fit`). A term is applied when it is more than
  SIGNIFICANCE standard errors and MIN_CALIBRATION from identity: on TIERS s = 1.021-1.032 (the
  odometry is 2-3 % short), lever arms 1.6-6.2 cm, yaw -0.016..+0.056 rad, turn scale 0.997-0.999
  on A, B and C. Calibrated, the 10 s window xy residual falls from 3.3-7.8 cm to 0.8-1.9 cm.
  Density (`density_fit`): on the calibrated odometry, per component the robust variance
  v(W) = (1.4826 MAD(t - o))^2 over WINDOWS_S is fitted as v(W) = q W + c (non-negative weighted
  least squares): q the random-walk density [m^2/s, rad^2/s], c what does not grow with
  W (mocap noise, odometry-mocap timing: 3-5e-6 rad^2 in heading, which dominates v(1 s)).
The file's own odometry covariance (sd 1 cm, 1 cm, 5 mrad per 50 ms step) is 170-3000x the
identified variance; its range variances equal the per-pair rms of the residuals (the CORA
conversion calibrated the ranges and trimmed their outliers: no residual beyond 0.1 m).
"""

from __future__ import annotations

import math
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
from scipy.optimize import curve_fit, nnls

from fleetloc.datasets.mrclam import NS, interpolate_truth
from fleetloc.datasets.pyfg import PyfgGraph, read_pyfg
from fleetloc.datasets.residuals import MAD_TO_SIGMA, relative_xyt, robust_stats, wrap
from fleetloc.datasets.tiers import TRUTH_MAX_GAP_S, Step, clean_truth, odometry_steps, range_ends, truth_of
from fleetloc.datasets.tiers_noise import CLOCKS, OdometryNoise, TiersNoise, pair_key
from fleetloc.estimator.types import Trajectory
from fleetloc.factors.odometry import compose_xyt

WINDOWS_S = (1.0, 2.0, 5.0, 10.0)
MOUNT_WINDOW_S, TURN_WINDOW_S = 2.0, 10.0
#: a calibration term is applied when this many standard errors and this large. At 3, D's mount
#: yaw (0.51 +- 0.25 deg) and the turn scales of A (0.99872 +- 0.00079) and C (0.99711 +- 0.00127)
#: would be left out, yet fitted on each half of the file apart they replicate (D +0.36 /
#: +0.61 deg, A 0.99873 / 0.99872, C 0.9961 / 0.9981) while D's turn scale does not (0.9984 / 1.0003,
#: under MIN_CALIBRATION anyway): an estimate larger than its own standard error is applied
SIGNIFICANCE = 1.0
MIN_CALIBRATION = {"scale_forward": 0.002, "scale_turn": 0.001, "mount_yaw_rad": 0.001, "mount_xy_m": 0.002}
MIN_DENSITY = 1e-9
PAIR_SIGNIFICANCE = 3.0
MAD_SIGMA_SE = 1.166  # standard error of a 1.4826 MAD sigma of n Gaussian samples: 1.166 sigma / sqrt(n)
#: range residual correlation (correlation_fit): lag bins [s] and the longest lag [s]
CORRELATION_BIN_S, CORRELATION_MAX_S = 0.25, 5.0


def range_residuals(graph: PyfgGraph, truth: dict[str, Trajectory]) -> dict[str, dict[str, Any]]:
    """pair key -> {"kind", "t": stamps [ns], "res": range - truth distance [m], "var": the file's
    variances [m^2]}, in time order; ranges where a truth has a gap > TRUTH_MAX_GAP_S left out."""
    rows: dict[str, list[tuple[int, float, float]]] = {}
    kinds: dict[str, str] = {}
    gap = round(TRUTH_MAX_GAP_S * NS)
    for e in graph.range_edges:
        ends = range_ends(graph, e.a, e.b)
        if ends is None:
            continue
        observer, target, kind = ends
        pa, ok = interpolate_truth(truth[observer], np.array([e.stamp_ns]), gap)
        if kind == "robot":
            pb, okb = interpolate_truth(truth[target], np.array([e.stamp_ns]), gap)
            ok = ok & okb
        else:
            pb = np.array([graph.landmarks[target] + (0.0,)])
        if ok[0]:
            key = pair_key(observer, target)
            kinds[key] = kind
            rows.setdefault(key, []).append((e.stamp_ns, e.range_m - float(np.hypot(*(pa[0, :2] - pb[0, :2]))), e.variance_m2))
    out = {}
    for key, r in sorted(rows.items()):
        r.sort()
        out[key] = {"kind": kinds[key], "t": np.array([x[0] for x in r], dtype=np.int64),
                    "res": np.array([x[1] for x in r]), "var": np.array([x[2] for x in r])}
    return out


def lag1_correlation(t_ns: np.ndarray, e: np.ndarray, max_dt_s: float = 0.5) -> float:
    """Correlation of consecutive residuals of one pair (at most max_dt_s apart)."""
    k = np.flatnonzero(np.diff(t_ns) <= max_dt_s * NS)
    return float(np.corrcoef(e[k], e[k + 1])[0, 1]) if len(k) > 2 else math.nan


def correlation_fit(res: dict[str, dict[str, Any]], keys: list[str]) -> dict[str, Any]:
    """The time correlation of the range residuals of `keys` (pooled, each pair standardised about
    its median): rho(dt) averaged over every two residuals of one pair dt apart, in CORRELATION_BIN_S
    bins up to CORRELATION_MAX_S, fitted (weighted by the products per bin) as rho(dt) = c e^(-dt/tau):
    a share c of the error variance that fades with time constant tau [s] (the rest is white).
    On TIERS c 0.47 / 0.54 and tau 1.7 / 1.5 s (robot / anchor pairs): ranges 0.1-0.2 s apart are
    still correlated at ~0.45, and at 0.3 after 1 s, far slower than an AR(1) of the lag-1
    correlation (0.26-0.62 per sample) would fade."""
    edges = np.arange(0.0, CORRELATION_MAX_S + 1e-9, CORRELATION_BIN_S)
    num, cnt = np.zeros(len(edges) - 1), np.zeros(len(edges) - 1)
    for k in keys:
        t, e = res[k]["t"] / NS, res[k]["res"] - np.median(res[k]["res"])
        e = e / np.std(e)
        i, j = np.triu_indices(len(t), 1)
        b = np.digitize(t[j] - t[i], edges) - 1
        ok = (b >= 0) & (b < len(cnt))
        np.add.at(num, b[ok], (e[i] * e[j])[ok])
        np.add.at(cnt, b[ok], 1)
    keep = cnt > 0
    mid, rho = 0.5 * (edges[1:] + edges[:-1])[keep], num[keep] / cnt[keep]
    (c, tau), _ = curve_fit(lambda x, c, tau: c * np.exp(-x / tau), mid, rho, p0=(0.4, 1.0),
                            bounds=([0.0, 0.01], [1.0, 60.0]), sigma=1 / np.sqrt(cnt[keep]))
    return {"c": float(c), "tau_s": float(tau), "rho_by_bin": rho.round(3).tolist(), "bin_s": CORRELATION_BIN_S}


def correlation_inflation(c: float, tau_s: float, rate_hz: float) -> float:
    """The sigma factor that gives independent range factors at rate_hz [1/s] the information of
    ranges whose errors correlate as c e^(-dt/tau): the variance of a long mean of them is
    sigma^2 (1 + 2 sum_k c q^k) / n = sigma^2 (1 + 2 c q / (1 - q)) / n, q = e^(-1 / (rate tau))."""
    q = math.exp(-1.0 / (rate_hz * tau_s))
    return math.sqrt(1.0 + 2.0 * c * q / (1.0 - q))


def identify_ranges(graph: PyfgGraph, truth: dict[str, Trajectory]) -> dict[str, Any]:
    """The range report: per pair and per kind n, bias_m (median), sigma_m (1.4826 MAD), the rms
    about the bias, the largest |residual|, the file's sd, the lag-1 correlation of consecutive
    residuals (reported), the pair's rate [Hz] and its correlation_inflation (correlation_fit of its
    kind, correlation_inflation at its rate; applied by TiersNoise.correlated); z of each pair's
    sigma against its kind's [standard errors] and which is used."""
    res = range_residuals(graph, truth)
    kinds = {kind: [k for k, d in res.items() if d["kind"] == kind] for kind in ("robot", "landmark")}
    fits = {kind: correlation_fit(res, ks) for kind, ks in kinds.items() if ks}

    def entry(e: np.ndarray, var: np.ndarray, rho: float, rate: float, kind: str) -> dict[str, Any]:
        s = robust_stats(e)
        fit = fits[kind]
        return {"n": s["n"], "bias_m": s["bias"], "sigma_m": s["sigma"],
                "rms_about_bias_m": float(np.sqrt(np.mean((e - s["bias"]) ** 2))),
                "max_abs_m": float(np.max(np.abs(e - s["bias"]))), "file_sigma_m": float(np.sqrt(np.median(var))),
                "lag1_rho": rho, "rate_hz": rate,
                "correlation_inflation": correlation_inflation(fit["c"], fit["tau_s"], rate)}

    def rate(d: dict[str, Any]) -> float:
        return (len(d["t"]) - 1) / ((d["t"][-1] - d["t"][0]) / NS)

    per_pair = {k: entry(d["res"], d["var"], lag1_correlation(d["t"], d["res"] - np.median(d["res"])), rate(d), d["kind"])
                for k, d in res.items()}
    per_kind = {}
    for kind, ks in kinds.items():
        if ks:  # the kind's lag-1 correlation and rate: its pairs' mean and median
            per_kind[kind] = entry(np.concatenate([res[k]["res"] for k in ks]), np.concatenate([res[k]["var"] for k in ks]),
                                   float(np.mean([per_pair[k]["lag1_rho"] for k in ks])),
                                   float(np.median([per_pair[k]["rate_hz"] for k in ks])), kind)
    z = {k: (e["sigma_m"] - per_kind[res[k]["kind"]]["sigma_m"]) / (MAD_SIGMA_SE * e["sigma_m"] / math.sqrt(e["n"]))
         for k, e in per_pair.items()}
    used = "per_pair" if any(abs(v) > PAIR_SIGNIFICANCE for v in z.values()) else "per_kind"
    return {"used": used, "per_pair": per_pair, "per_kind": per_kind, "z_pair_vs_kind": z, "correlation": fits}


def _window_residuals(steps: list[Step], truth: Trajectory, window_s: float) -> dict[str, np.ndarray]:
    """Over windows of >= window_s starting every window_s / 2 at step boundaries: the truth's
    relative pose (t) and the composed odometry's (o), in the window start's body frame, dtheta
    unwrapped along the odometry, and the windows' lengths W [s]; windows without truth skipped."""
    bounds = np.array([steps[0].start_ns] + [s.end_ns for s in steps], dtype=np.int64)
    pose, poses = (0.0, 0.0, 0.0), [(0.0, 0.0, 0.0)]
    for s in steps:
        pose = compose_xyt(pose, s.delta)
        poses.append(pose)
    g = np.array(poses)
    i0 = np.searchsorted(bounds, np.arange(bounds[0], bounds[-1], round(window_s * NS / 2)))
    i1 = np.searchsorted(bounds, bounds[i0] + round(window_s * NS))
    keep = i1 < len(bounds)
    i0, i1 = i0[keep], i1[keep]
    gap = round(TRUTH_MAX_GAP_S * NS)
    ta, oka = interpolate_truth(truth, bounds[i0], gap)
    tb, okb = interpolate_truth(truth, bounds[i1], gap)
    ok = oka & okb
    o = relative_xyt(g[i0[ok]], g[i1[ok]])
    o[:, 2] = g[i1[ok], 2] - g[i0[ok], 2]
    t = relative_xyt(ta[ok], tb[ok])
    t[:, 2] = o[:, 2] + wrap(t[:, 2] - o[:, 2])
    return {"t": t, "o": o, "W": (bounds[i1[ok]] - bounds[i0[ok]]) / NS}


def mount_fit(w: dict[str, np.ndarray]) -> dict[str, Any]:
    """Least squares over windows of the mocap body's motion from the odometry's (OdometryNoise):
    in complex numbers t = k p + (e^{i dtheta} - 1) n, with t, p the truth's and the odometry's
    displacement, k = scale_forward e^{-i yaw}, n = e^{-i yaw} m; standard errors x sqrt(2) (the
    windows overlap by half)."""
    t, o = w["t"], w["o"]
    p, e = o[:, 0] + 1j * o[:, 1], np.exp(1j * o[:, 2]) - 1
    a = np.r_[np.c_[p.real, -p.imag, e.real, -e.imag], np.c_[p.imag, p.real, e.imag, e.real]]
    y = np.r_[t[:, 0], t[:, 1]]
    coef, *_ = np.linalg.lstsq(a, y, rcond=None)
    cov = 2 * np.linalg.inv(a.T @ a) * float(np.sum((y - a @ coef) ** 2)) / max(len(y) - 4, 1)
    k, n = complex(coef[0], coef[1]), complex(coef[2], coef[3])
    yaw = -float(np.angle(k))
    m = np.exp(1j * yaw) * n
    se_k, se_n = math.sqrt(max(cov[0, 0], cov[1, 1])), math.sqrt(max(cov[2, 2], cov[3, 3]))
    return {"n": len(t), "scale_forward": abs(k), "scale_forward_se": se_k, "mount_yaw_rad": yaw,
            "mount_yaw_rad_se": se_k / abs(k), "mount_xy_m": [m.real, m.imag], "mount_xy_m_se": se_n}


def turn_fit(w: dict[str, np.ndarray]) -> dict[str, float]:
    """Least squares over windows of t_dtheta = scale_turn o_dtheta, standard error x sqrt(2); and the
    mean of what it leaves per second (a turn-rate bias would show there; on robots that mostly turn
    one way the two are nearly the same regressor, so the bias is only reported)."""
    o, t = w["o"][:, 2], w["t"][:, 2]
    s = float(np.sum(o * t) / np.sum(o * o))
    r = t - s * o
    return {"n": len(o), "scale_turn": s, "scale_turn_se": math.sqrt(2 * np.sum(r**2) / max(len(o) - 1, 1) / np.sum(o * o)),
            "residual_turn_rate_radps": float(np.sum(r) / np.sum(w["W"]))}


def calibration(fit: dict[str, Any]) -> tuple[OdometryNoise, dict[str, bool]]:
    """The fitted calibration terms that are significant (> SIGNIFICANCE standard errors and larger
    than MIN_CALIBRATION), the others left at identity; and which were applied."""
    dev = {"scale_forward": fit["scale_forward"] - 1, "scale_turn": fit["scale_turn"] - 1,
           "mount_yaw_rad": fit["mount_yaw_rad"], "mount_xy_m": math.hypot(*fit["mount_xy_m"])}
    on = {k: abs(v) > max(SIGNIFICANCE * fit[k + "_se"], MIN_CALIBRATION[k]) for k, v in dev.items()}
    return OdometryNoise((1.0, 1.0, 1.0), fit["scale_forward"] if on["scale_forward"] else 1.0,
                         fit["scale_turn"] if on["scale_turn"] else 1.0,
                         fit["mount_yaw_rad"] if on["mount_yaw_rad"] else 0.0,
                         tuple(fit["mount_xy_m"]) if on["mount_xy_m"] else (0.0, 0.0)), on


def density_fit(table: list[tuple[float, np.ndarray, int]]) -> tuple[np.ndarray, np.ndarray]:
    """(q, c) per component of v(W) = q W + c, q, c >= 0, from rows (W [s], v (3,), n windows): least
    squares in relative error, each row weighted by sqrt(n) (a variance of n samples is good to
    ~sqrt(2 / n) of itself)."""
    ws, v, n = (np.array([row[i] for row in table], dtype=float) for i in range(3))
    q, c = np.zeros(3), np.zeros(3)
    for j in range(3):
        w = np.sqrt(n) / v[:, j]
        (q[j], c[j]), _ = nnls(np.c_[ws, np.ones_like(ws)] * w[:, None], w * v[:, j])
    return q, c


def step_residual_sd(steps: list[Step], truth: Trajectory) -> list[float]:
    """sd of truth-minus-odometry over single steps (x, y [m], wrapped theta [rad]), truth interpolated
    at each step's ends (at the vertex stamps themselves with the vertex clock)."""
    gap = round(TRUTH_MAX_GAP_S * NS)
    a, oka = interpolate_truth(truth, np.array([s.start_ns for s in steps]), gap)
    b, okb = interpolate_truth(truth, np.array([s.end_ns for s in steps]), gap)
    e = relative_xyt(a, b) - np.array([s.delta for s in steps])
    e[:, 2] = wrap(e[:, 2])
    return np.std(e[oka & okb], axis=0).tolist()


def identify_odometry(graph: PyfgGraph, truth: dict[str, Trajectory], robot: str, clock: str
                      ) -> tuple[OdometryNoise, dict]:
    """One robot's calibration and densities (module docstring) with the report of how."""
    raw, _ = odometry_steps(graph, robot, clock)
    fit = {**mount_fit(_window_residuals(raw, truth[robot], MOUNT_WINDOW_S)),
           **turn_fit(_window_residuals(raw, truth[robot], TURN_WINDOW_S))}
    calib, applied = calibration(fit)
    steps = [Step(s.start_ns, s.end_ns, calib.calibrate(s.delta), s.cov, s.odom_dt_s) for s in raw]
    table, windows = [], {}
    for W in WINDOWS_S:
        w = _window_residuals(steps, truth[robot], W)
        e = w["t"] - w["o"]
        var = (MAD_TO_SIGMA * np.median(np.abs(e - np.median(e, axis=0)), axis=0)) ** 2
        table.append((float(np.mean(w["W"])), var, len(e)))  # the windows' mean length (>= W: they end at a step)
        w0 = _window_residuals(raw, truth[robot], W)
        windows[f"{W:g}s"] = {"n": len(e), "var_over_W": (var / np.mean(w["W"])).tolist(),
                              "rms_xy_m": float(np.sqrt(np.mean(e[:, :2] ** 2))),
                              "rms_xy_uncalibrated_m": float(np.sqrt(np.mean((w0["t"][:, :2] - w0["o"][:, :2]) ** 2)))}
    q, c = density_fit(table)
    noise = OdometryNoise(tuple(np.maximum(q, MIN_DENSITY).tolist()), calib.scale_forward, calib.scale_turn,
                          calib.mount_yaw_rad, calib.mount_xy_m)
    return noise, {**asdict(noise), "fit": fit, "applied": applied, "endpoint_var": c.tolist(), "windows": windows,
                   "step_residual_sd_calibrated": step_residual_sd(steps, truth[robot])}


def step_diagnostics(graph: PyfgGraph, robot: str, truth: Trajectory) -> dict[str, list[float]]:
    """Per-step residual sd (x, y, theta) of the raw odometry on each clock, against the truth with
    and without its glitches (what makes robot D's per-step heading residual 6x the others')."""
    raw_truth = clean_truth(graph.robots[robot], drop_glitches=False)[0]
    vertex, edge = (odometry_steps(graph, robot, c)[0] for c in CLOCKS[::-1])
    return {"vertex_clock_raw_truth": step_residual_sd(vertex, raw_truth),
            "vertex_clock": step_residual_sd(vertex, truth), "edge_clock": step_residual_sd(edge, truth)}


def identify_noise(path: str | Path, clock: str = "edge") -> tuple[TiersNoise, dict]:
    """The TIERS noise model from the file against its truth, and the JSON-able report (the loader
    reads the report's "range" / "odometry" / "clock" entries back with TiersNoise.from_dict)."""
    graph = read_pyfg(path)
    truth = {r: truth_of(graph, r)[0] for r in graph.robots}
    odo = {r: identify_odometry(graph, truth, r, clock) for r in graph.robots}
    for r, (_, rep_r) in odo.items():
        rep_r["step_residual_sd"] = step_diagnostics(graph, r, truth[r])
    report = {"data_file": Path(path).name, "clock": clock,
              "range": identify_ranges(graph, truth),
              "odometry": {"per_robot": {r: v[1] for r, v in odo.items()}},
              "malformed_rows": [str(i) for i in graph.issues]}
    return TiersNoise.from_dict(report), report
