"""Sigma inflation for time-correlated errors, from the solution's residuals.

Factors treat errors as independent; where they are correlated in time the graph is overconfident.
The truth-based identification measures that against the truth (datasets.mrclam_identify: the
odometry density over 10 s windows against 2 s ones; the lag-1 correlation of a camera's residuals
of one target; TIERS: rho(dt) = c e^(-dt/tau) of the range residuals). Here the residuals are the
solution's, and a least-squares fit shapes its residuals itself (it absorbs part of any slow error
into the trajectory), so each statistic is compared with what the same statistic gives on the
residuals the *white* model would leave, (I - H) u for Gaussian probes u (vce.Probes):

* odometry (MRCLAM): per channel the mean square of the residual summed over windows of L
  consecutive segments, real over simulated, F(L); the density at the white window (2 s) is
  sigma sqrt(F(2)), its inflation sqrt(F(10) / F(2)). The heading's two terms (s_w^2 T and
  s_t^2 A) are separated by regressing each window's squared sum on its expected parts;
* range and bearing (MRCLAM): the lag-1 correlation of consecutive residuals of one observer's one
  target less than 2 s apart (datasets.mrclam_camera_fit.lag1_correlation), real minus simulated,
  pooled per target kind, then its AR(1) factor (ar1_factor), as the identification does;
* UWB ranges (TIERS): datasets.tiers_identify.correlation_fit per kind on the residuals and each
  pair's correlation_inflation at its own rate.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from fleetloc.datasets.mrclam_camera_fit import ar1_factor, lag1_correlation
from fleetloc.tools.calibration.rows import Rows
from fleetloc.tools.calibration.solver import Evaluator, Linearised
from fleetloc.tools.calibration.vce import Probes

WHITE_WINDOW_S = 2.0
CORRELATED_WINDOW_S = 10.0
#: a window variance factor is taken within [MIN, MAX] of the white model's (the heading's straight-line
#: term can sit at the VCE's floor, 1/20 of what a window shows)
MIN_VARIANCE_FACTOR, MAX_VARIANCE_FACTOR = 0.25, 1e4


@dataclass(frozen=True)
class Inflation:
    """factors: the NoiseParams inflation entries (odometry_v/vy/w/turn, {robot,landmark}_{range,bearing})
    or, TIERS, per pair; window_density: per odometry component the density factor at the white
    window (sqrt F(2)); report: how each was found."""

    factors: dict[str, float]
    window_density: dict[str, float]
    report: dict = field(default_factory=dict)


def _window_sums(values: np.ndarray, robot: np.ndarray, length: int) -> np.ndarray:
    """Sums over non-overlapping runs of `length` consecutive segments of one robot (rows of values)."""
    out = []
    for k in np.unique(robot):
        v = values[robot == k]
        n = (len(v) // length) * length
        if n:
            out.append(v[:n].reshape(-1, length, *v.shape[1:]).sum(axis=1))
    return np.concatenate(out) if out else np.zeros((0,) + values.shape[1:])


def odometry_factors(ev: Evaluator, rows: Rows, lin: Linearised, probes: Probes) -> tuple[dict, dict, dict]:
    """(inflation, white-window density factor, report) of the odometry (module docstring)."""
    n_odo = rows.n_odometry_rows
    seg_robot = rows.odometry_robot
    real = rows.raw[:n_odo].reshape(-1, 3)
    good = (lin.weight[:n_odo] > 0).reshape(-1, 3)
    real = np.where(good, real, 0.0)
    sim = (probes.white_residuals[:n_odo] / np.maximum(lin.scale[:n_odo], 1e-300)[:, None]).reshape(-1, 3, probes.u.shape[1])
    dt = rows.dt_s[:n_odo:3]
    turned = rows.turned_rad[:n_odo:3]
    sv, svy, sw, st = ev.sigmas.odometry[0]
    steps = max(float(np.median(dt)), 1e-3) if len(dt) else 1.0
    out, dens, rep = {}, {}, {}
    f = {}
    for label, window in (("white", WHITE_WINDOW_S), ("correlated", CORRELATED_WINDOW_S)):
        length = max(int(round(window / steps)), 1)
        rs, ss = _window_sums(real, seg_robot, length), _window_sums(sim, seg_robot, length)
        if len(rs) < 10:
            return {}, {}, {"why": f"fewer than 10 windows of {window:g} s"}
        fx = {ch: float(np.mean(rs[:, j] ** 2) / np.mean(ss[:, j] ** 2)) for j, ch in ((0, "v"), (1, "vy"))}
        # heading: the squared window sum ~ kappa (q_w sum T + q_t sum A), kappa the fit's shrinkage
        # of a white window sum (simulated over expected); q_w, q_t are this window length's
        # variances themselves, not factors on the VCE's (which may sit at its floor)
        et, ea = _window_sums(dt, seg_robot, length), _window_sums(turned, seg_robot, length)
        kappa = float(np.mean(ss[:, 2] ** 2) / np.mean(sw ** 2 * et + st ** 2 * ea))
        x = np.c_[et, ea] * kappa
        wgt = 1.0 / np.maximum(sw ** 2 * et + st ** 2 * ea, 1e-18) ** 2
        q = np.linalg.lstsq(x * np.sqrt(wgt)[:, None], rs[:, 2] ** 2 * np.sqrt(wgt), rcond=None)[0]
        if st == 0 or q[1] <= 0:
            q = np.array([float(np.sum(rs[:, 2] ** 2 * x[:, 0] * wgt) / np.sum(x[:, 0] ** 2 * wgt)), 0.0])
        fx["w"] = max(float(q[0]), 0.0) / sw ** 2
        fx["turn"] = max(float(q[1]), 0.0) / st ** 2 if st > 0 else 1.0
        f[label] = fx
        rep[f"{window:g}s"] = {"windows": int(len(rs)), "variance_factor": fx, "fit_shrinkage": kappa}
    for ch in ("v", "vy", "w", "turn"):
        # a term the regression cannot see (its sigma at the VCE floor, its factor at the clip) keeps
        # the VCE's sigma rather than collapsing to nothing
        white = min(max(f["white"][ch], MIN_VARIANCE_FACTOR), MAX_VARIANCE_FACTOR)
        corr = min(max(f["correlated"][ch], MIN_VARIANCE_FACTOR), MAX_VARIANCE_FACTOR)
        dens[ch] = math.sqrt(white)
        out[f"odometry_{ch}"] = max(math.sqrt(corr / white), 1.0)
    return out, dens, rep


def measurement_factors(ev: Evaluator, rows: Rows, lin: Linearised, probes: Probes) -> tuple[dict, dict]:
    """({robot,landmark}_{range,bearing} AR(1) factors, report) (module docstring)."""
    m = ev.problem.measurements
    n_odo = rows.n_odometry_rows
    idx = rows.meas
    raw = rows.raw[n_odo:].reshape(-1, 2)
    good = lin.weight[n_odo:n_odo + 2 * len(idx):2] > 0
    sim = (probes.white_residuals[n_odo:n_odo + 2 * len(idx), 0] / np.maximum(lin.scale[n_odo:], 1e-300)).reshape(-1, 2)
    t = (m.stamp_ns[idx] - ev.problem.start_ns) * 1e-9
    out, rep = {}, {}
    for kind in ("robot", "landmark"):
        rho = {"range": [], "bearing": []}
        for g, gname in enumerate(ev.problem.groups):
            if ev.problem.group_kind[g] != kind:
                continue
            sel = good & (m.group[idx] == g)
            if sel.sum() < 30:
                continue
            code = m.target_code[idx][sel].astype(float)
            real_rows = np.c_[np.zeros(sel.sum()), raw[sel, 1], raw[sel, 0], t[sel], code]
            sim_rows = np.c_[np.zeros(sel.sum()), sim[sel, 1], sim[sel, 0], t[sel], code]
            rr, rb = lag1_correlation(real_rows)
            qr, qb = lag1_correlation(sim_rows)
            rep[gname] = {"lag1_rho_range": rr, "lag1_rho_bearing": rb, "white_model_rho_range": qr,
                          "white_model_rho_bearing": qb}
            rho["range"].append(rr - qr)
            rho["bearing"].append(rb - qb)
        for ch in ("range", "bearing"):
            if rho[ch]:
                r = float(np.mean(rho[ch]))
                out[f"{kind}_{ch}"] = ar1_factor(r)
                rep[f"all/{kind}/{ch}"] = {"rho": r, "factor": out[f"{kind}_{ch}"]}
    return out, rep


def uwb_factors(ev: Evaluator, rows: Rows, lin: Linearised) -> tuple[dict, dict]:
    """Per pair key: correlation_inflation of its kind's correlation_fit at its rate (TIERS)."""
    from fleetloc.datasets.tiers_identify import correlation_fit, correlation_inflation

    m = ev.problem.measurements
    n_odo = rows.n_odometry_rows
    idx = rows.meas
    rr = rows.raw[n_odo + 1::2]
    good = lin.weight[n_odo + 1:n_odo + 2 * len(idx):2] > 0
    res = {}
    for g, key in enumerate(ev.problem.groups):
        sel = good & (m.group[idx] == g)
        if sel.sum() > 10:
            res[key] = {"kind": ev.problem.group_kind[g], "t": m.stamp_ns[idx][sel], "res": rr[sel]}
    out, rep = {}, {}
    for kind in ("robot", "landmark"):
        keys = [k for k, d in res.items() if d["kind"] == kind]
        if not keys:
            continue
        fitd = correlation_fit(res, keys)
        rep[kind] = fitd
        for k in keys:
            t = res[k]["t"]
            rate = (len(t) - 1) / ((t[-1] - t[0]) * 1e-9)
            out[k] = correlation_inflation(fitd["c"], fitd["tau_s"], rate)
    return out, rep


def row_factors(ev: Evaluator, rows: Rows, factors: dict[str, float]) -> np.ndarray:
    """Per raw row the sigma factor of its time correlation (for the standard errors): odometry by
    channel (heading: the larger of its two terms' factors), measurements by kind and channel
    (TIERS: by pair)."""
    n_odo = rows.n_odometry_rows
    m = ev.problem.measurements
    idx = rows.meas
    out = np.ones(len(rows.raw))
    if ev.problem.odometry_model == "twist":
        ch = np.array([factors.get("odometry_v", 1.0), factors.get("odometry_vy", 1.0),
                       max(factors.get("odometry_w", 1.0), factors.get("odometry_turn", 1.0))])
        out[:n_odo] = np.tile(ch, n_odo // 3)
        kinds = np.array(ev.problem.group_kind)[m.group[idx]]
        out[n_odo::2] = [factors.get(f"{k}_bearing", 1.0) for k in kinds]
        out[n_odo + 1::2] = [factors.get(f"{k}_range", 1.0) for k in kinds]
    else:
        keys = np.array(ev.problem.groups)[m.group[idx]]
        out[n_odo + 1::2] = [factors.get(k, 1.0) for k in keys]
    return out
