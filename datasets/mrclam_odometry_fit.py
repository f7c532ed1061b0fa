"""MRCLAM odometry identification against the Vicon truth (datasets.mrclam_identify explains the
method and gives DS6's numbers): the calibration of the commanded twist, the white and time-correlated
noise densities, the turn-dependent heading noise and each robot's start state."""

from __future__ import annotations

import math

import numpy as np

from fleetloc.datasets.actuator import lagged_rows
from fleetloc.datasets.mrclam import RawMrclam, truth_valid_between
from fleetloc.datasets.mrclam_noise import calibrate_twist, commanded_to_move, start_twist
from fleetloc.datasets.residuals import TRUTH_MAX_GAP_S, relative_xyt, robust_stats

ODOM_WINDOWS_S = (0.5, 2.0, 10.0)
WHITE_WINDOW_S = 2.0  # the per-sample ("white") odometry density
ACTUATOR_LAG_GRID_S = (0.0, 0.05, 0.1, 0.15, 0.2, 0.25, 0.3, 0.4)  # the time constants tried
START_WINDOW_S = 0.3  # the span after a robot's first command over which its start state is decided
START_TOL = (0.01, 0.01)  # (m, rad): the scale of the start-state test's residuals (identify_start_states)
START_MARGIN = 1.0  # ... and by how much (in those units squared) "at rest" must fit better than "moving"
CORRELATED_WINDOW_S = 10.0  # the density that holds over the seconds between a robot's corrections
HEADING_BINS = 10  # bins of the angle turned for the heading noise model's first fit (_heading_model)
HEADING_TRIM = 4.0  # ... and its maximum-likelihood fit leaves out windows beyond this many sigmas


def commanded_poses(odom_ns: np.ndarray, vw: np.ndarray, query_ns: np.ndarray,
                    direction_rad: float = 0.0) -> np.ndarray:
    """Exact integration of the piecewise-constant commanded twist (v cos d, v sin d, w) at query stamps.

    Row k's twist holds over [t_k, t_{k+1}]; the pose at the first stamp is the origin. The robot
    moves at speed v along the body direction d = direction_rad, so over a duration tau with heading
    th0 (phi = th + d): th1 = th0 + w tau, dx = v/w (sin phi1 - sin phi0), dy = -v/w (cos phi1 - cos phi0)
    (the straight-line limit when |w| < 1e-9). Query stamps must lie in [t_0, t_last].
    """
    t = (odom_ns - odom_ns[0]) * 1e-9
    v, w = vw[:-1, 0], vw[:-1, 1]

    def advance(th0: np.ndarray, vv: np.ndarray, ww: np.ndarray, tau: np.ndarray) -> np.ndarray:
        th1 = th0 + ww * tau
        p0, p1 = th0 + direction_rad, th1 + direction_rad
        small = np.abs(ww) < 1e-9
        wsafe = np.where(small, 1.0, ww)
        dx = np.where(small, vv * tau * np.cos(p0), vv / wsafe * (np.sin(p1) - np.sin(p0)))
        dy = np.where(small, vv * tau * np.sin(p0), -vv / wsafe * (np.cos(p1) - np.cos(p0)))
        return np.c_[dx, dy, th1]

    th = np.concatenate([[0.0], np.cumsum(w * np.diff(t))])
    step = advance(th[:-1], v, w, np.diff(t))
    xy = np.vstack([[0.0, 0.0], np.cumsum(step[:, :2], axis=0)])
    q = (np.asarray(query_ns) - odom_ns[0]) * 1e-9
    i = np.clip(np.searchsorted(t, q, side="right") - 1, 0, len(t) - 2)
    d = advance(th[i], v[i], w[i], q - t[i])
    return np.c_[xy[i] + d[:, :2], d[:, 2]]


def row_integral(odom_ns: np.ndarray, f: np.ndarray, ts: np.ndarray, te: np.ndarray) -> np.ndarray:
    """Integral over each [ts, te] of the per-row value f (row k holds from its stamp to row k+1's)."""
    t = (odom_ns - odom_ns[0]) * 1e-9
    f = np.asarray(f, dtype=float)[:-1]
    cum = np.concatenate([[0.0], np.cumsum(f * np.diff(t))])

    def at(q: np.ndarray) -> np.ndarray:
        q = (np.asarray(q) - odom_ns[0]) * 1e-9
        i = np.clip(np.searchsorted(t, q, side="right") - 1, 0, len(t) - 2)
        return cum[i] + f[i] * (q - t[i])

    return at(te) - at(ts)


def moving_time(odom_ns: np.ndarray, vw: np.ndarray, ts: np.ndarray, te: np.ndarray) -> np.ndarray:
    """Seconds within each [ts, te] during which the robot is commanded to move (row k holds to k+1)."""
    return row_integral(odom_ns, commanded_to_move(vw), ts, te)


def _scale_fit(tr: np.ndarray, cmd: np.ndarray, moving_s: np.ndarray) -> dict:
    """Least-squares calibration of commanded against true motion over windows.

    forward = sum(cmd_dx * truth_dx) / sum(cmd_dx^2), the scale that makes the integrated distance
    unbiased (the ML scale under additive window noise); (turn, turn_bias_radps) solve
    truth_dtheta = turn * cmd_dtheta + bias * moving_s in least squares; direction_rad =
    atan2(s, forward) with s from truth_dy - cmd_dy = s cmd_dx + c cmd_dtheta in least squares: the robot's
    sideways drift per metre, the angle between the direction it moves in and the heading its Vicon
    markers define (what every pose in the evaluation is expressed in). Not median(truth / cmd) per
    window: on DS6 that leaves the calibrated odometry 2-5% long in distance and 2-7% short in turn,
    because slow windows (ratio near 1) weigh as much as fast ones.
    """
    fwd = float(cmd[:, 0] @ tr[:, 0] / (cmd[:, 0] @ cmd[:, 0])) if np.any(cmd[:, 0]) else float("nan")
    a = np.c_[cmd[:, 2], moving_s]
    ok = bool(np.any(cmd[:, 2])) and np.linalg.matrix_rank(a) == 2
    turn, bias = np.linalg.lstsq(a, tr[:, 2], rcond=None)[0] if ok else (float("nan"), float("nan"))
    # sideways residual = side * cmd_dx + c * cmd_dtheta: the dtheta term (arcs whose turn was off,
    # markers off the turning axis) is fitted so that it does not leak into `side`
    b = np.c_[cmd[:, 0], cmd[:, 2]]
    side = (float(np.linalg.lstsq(b, tr[:, 1] - cmd[:, 1], rcond=None)[0][0])
            if np.linalg.matrix_rank(b) == 2 else float("nan"))
    return {"forward": fwd, "turn": float(turn), "turn_bias_radps": float(bias), "direction_rad": math.atan2(side, fwd),
            "windows": int(len(tr))}


def odometry_report(raw, calib: dict[str, tuple[float, float, float, float]] | None = None,
                     lag_s: float = 0.0, windows_s: tuple[float, ...] = ODOM_WINDOWS_S,
                     at_rest: tuple[str, ...] = ()) -> tuple[dict, dict]:
    """Per window length: pooled robust residual stats and densities; per robot: scale and turn bias.

    With `calib` the commanded (v, w) of each robot are calibrated first (calibrate_twist), then passed
    through the actuator lag `lag_s` (datasets.actuator), from rest for the robots in `at_rest`.
    `windows_s` must hold WHITE_WINDOW_S; the densities (second return) need CORRELATED_WINDOW_S too.
    """
    out: dict = {"windows": {}, "scale_truth_over_cmd": {}}
    pooled: dict[float, list[np.ndarray]] = {T: [] for T in windows_s}
    turned: dict[float, list[np.ndarray]] = {T: [] for T in windows_s}  # |w| dt over each window [rad]
    for name, r in raw.robots.items():
        if len(r.odom_ns) < 3:
            continue
        cal = (calib or {}).get(name, (1.0, 1.0, 0.0, 0.0))
        commanded = calibrate_twist(r.odom_vw, cal)
        vw = lagged_rows(r.odom_ns, commanded, lag_s, start_twist(name, at_rest))
        for T in windows_s:
            step = int(round(T * 1e9))
            end = min(int(r.odom_ns[-1]), int(r.truth.stamps_ns[-1]))
            ts = np.arange(int(r.odom_ns[0]), end - step, step, dtype=np.int64)
            te = ts + step
            a, b, ok = truth_valid_between(r.truth, ts, te, int(TRUTH_MAX_GAP_S * 1e9))
            tr = relative_xyt(a[ok], b[ok])
            cmd = relative_xyt(commanded_poses(r.odom_ns, vw, ts[ok], cal[3]), commanded_poses(r.odom_ns, vw, te[ok], cal[3]))
            pooled[T].append(tr - cmd)
            turned[T].append(row_integral(r.odom_ns, np.abs(vw[:, 1]), ts[ok], te[ok]))
            if T == WHITE_WINDOW_S:
                moving = moving_time(r.odom_ns, commanded, ts[ok], te[ok])
                out["scale_truth_over_cmd"][name] = _scale_fit(tr, cmd, moving)
    dens: dict[float, np.ndarray] = {}
    for T, parts in pooled.items():
        e = np.vstack(parts)
        st = [robust_stats(e[:, j]) for j in range(3)]
        dens[T] = np.array([s["sigma"] for s in st]) / math.sqrt(T)
        out["windows"][f"{T:g}s"] = {"n": int(len(e)), "sigma_dx_m": st[0]["sigma"], "sigma_dy_m": st[1]["sigma"],
                                     "sigma_dtheta_rad": st[2]["sigma"], "bias_dx_m": st[0]["bias"],
                                     "bias_dtheta_rad": st[2]["bias"], "density_v": float(dens[T][0]),
                                     "density_vy": float(dens[T][1]), "density_w": float(dens[T][2])}
    if not set(ODOM_WINDOWS_S) <= set(dens):
        return out, {}
    t0, t1 = min(ODOM_WINDOWS_S), max(ODOM_WINDOWS_S)
    # residual sigma ~ T^p: p = 0.5 for white twist noise, 1.0 for a per-window constant bias
    p = 0.5 + np.log(dens[t1] / dens[t0]) / math.log(t1 / t0)
    out["sigma_growth_exponent"] = {"dx": float(p[0]), "dy": float(p[1]), "dtheta": float(p[2])}
    w, c = dens[WHITE_WINDOW_S], dens[CORRELATED_WINDOW_S]
    heading = {T: (np.vstack(pooled[T])[:, 2], np.concatenate(turned[T])) for T in (WHITE_WINDOW_S, CORRELATED_WINDOW_S)}
    sigma_w, turn_sigma, infl_w, out["heading_model"] = _heading_model(heading)
    return out, {"sigma_v": float(w[0]), "sigma_vy": float(w[1]), "sigma_w": sigma_w, "turn_sigma": turn_sigma,
                 "inflation": {"odometry_v": float(c[0] / w[0]), "odometry_vy": float(c[1] / w[1]), **infl_w}}


def identify_start_states(raw: RawMrclam, calib: dict[str, tuple[float, float, float, float]],
                          lag_s: float) -> tuple[tuple[str, ...], dict]:
    """(robots at rest when their command stream begins, per-robot report). A log can begin while a
    robot already follows its first command, or before it has started to: over the START_WINDOW_S
    after the first row, the truth's distance and turn are compared with the calibrated, lagged
    commands integrated from each start state (actuator state = the first command, or zero); the
    one with the smaller squared residual, in units of START_TOL, wins; "at rest" needs a margin of
    START_MARGIN (a robot that hardly moves either way keeps the first command, the lag's default).
    On DS6 robots 1, 3 and 4 start at rest (robot1 turns 0.031 rad in its first 0.3 s; cost 6 from
    rest, 72 from its command), robot2's log begins while it turns (17 vs 5), robot5 hardly moves
    (0.5 vs 0.3: a tie, kept moving)."""
    rest, rep = [], {}
    for name, r in sorted(raw.robots.items()):
        if len(r.odom_ns) < 3 or lag_s <= 0:
            continue
        t0 = int(r.odom_ns[0])
        ts, te = np.array([t0]), np.array([t0 + round(START_WINDOW_S * 1e9)])
        if te[0] > r.odom_ns[-1]:
            continue
        a, b, ok = truth_valid_between(r.truth, ts, te, int(TRUTH_MAX_GAP_S * 1e9))
        if not ok[0]:
            continue
        cal = calib.get(name, (1.0, 1.0, 0.0, 0.0))
        # the lag is causal: the rows up to the first one at or after te decide the motion before te
        k = int(np.searchsorted(r.odom_ns, te[0], side="left")) + 1
        stamps, commanded = r.odom_ns[:k], calibrate_twist(r.odom_vw[:k], cal)
        tr = relative_xyt(a, b)[0]
        cost = {}
        for label, y0 in (("moving", None), ("rest", np.zeros(2))):
            vw = lagged_rows(stamps, commanded, lag_s, y0)
            cmd = relative_xyt(commanded_poses(stamps, vw, ts, cal[3]), commanded_poses(stamps, vw, te, cal[3]))[0]
            cost[label] = float(((math.hypot(tr[0], tr[1]) - math.hypot(cmd[0], cmd[1])) / START_TOL[0]) ** 2
                                + ((tr[2] - cmd[2]) / START_TOL[1]) ** 2)
        at_rest = cost["rest"] + START_MARGIN < cost["moving"]
        rep[name] = {"truth_turn_rad": float(tr[2]), "truth_distance_m": float(math.hypot(tr[0], tr[1])),
                     "cost_rest": cost["rest"], "cost_moving": cost["moving"], "at_rest": at_rest}
        if at_rest:
            rest.append(name)
    return tuple(rest), rep


def _heading_model(heading: dict[float, tuple[np.ndarray, np.ndarray]]) -> tuple[float, float, dict, dict]:
    """(sigma_w [rad/s sqrt(s)], turn_sigma [rad/sqrt(rad)], inflation, report) of the heading noise
    var(dtheta) = sigma_w^2 T + turn_sigma^2 A over a window of T seconds turning A = int |w| dt.

    heading: T -> (heading residuals, A) of the windows of WHITE_WINDOW_S and CORRELATED_WINDOW_S.
    Fit on the white windows: the robust variance (1.4826 MAD)^2 in HEADING_BINS bins of equal counts
    in A, least squares in relative terms (each bin's variance weighted by its inverse); from there
    maximum likelihood over the windows within HEADING_TRIM sigmas; then scaled so the whitened
    residuals e / sqrt(var) have a robust sd of 1 (as every other sigma here is robust). A white
    density alone (turn_sigma 0) is overconfident where the robot turns and underconfident where it
    drives straight (MRCLAM DS6, 2 s windows: whitened sd 2.6 and 0.4). Inflation: the same fit over
    the correlated windows gives each term its own factor, odometry_w = sqrt(sigma_w^2 at 10 s / at
    2 s) and odometry_turn likewise: on DS6 the straight-line heading error is strongly correlated in
    time (a slowly varying bias: 5.0) and the turning error is not (0.96), so one factor for both
    would be overconfident on long straight stretches or overcautious in turns."""

    def robust_sd(z: np.ndarray) -> float:
        return robust_stats(z)["sigma"]

    def fit(T: float) -> tuple[float, float, list, list]:
        e, a = heading[T]
        edges = np.quantile(a, np.linspace(0.0, 1.0, HEADING_BINS + 1))
        rows, var = [], []
        for lo, hi in zip(edges[:-1], edges[1:]):
            sel = (a >= lo) & (a <= hi)
            rows.append([T, float(a[sel].mean())])
            var.append(robust_sd(e[sel]) ** 2)
        rows_, var_ = np.array(rows), np.array(var)
        q0, qa = np.linalg.lstsq(rows_ / var_[:, None], np.ones(len(var_)), rcond=None)[0]
        q0, qa = max(q0, 1e-12), max(qa, 0.0)
        # then maximum likelihood by Fisher scoring (e^2 regressed on (T, A) with weights 1/v^2),
        # over the windows within HEADING_TRIM sigmas of the current model
        x = np.c_[np.full(a.size, T), a]
        for _ in range(30):
            v = x @ np.array([q0, qa])
            keep = np.abs(e) < HEADING_TRIM * np.sqrt(v)
            w = 1.0 / v[keep]
            q0, qa = np.linalg.lstsq(x[keep] * w[:, None], e[keep] ** 2 * w, rcond=None)[0]
            q0, qa = max(q0, 1e-12), max(qa, 0.0)
        scale = robust_sd(e / np.sqrt(q0 * T + qa * a)) ** 2
        return q0 * scale, qa * scale, rows, var

    q0, qa, rows, var = fit(WHITE_WINDOW_S)
    q0c, qac, _, _ = fit(CORRELATED_WINDOW_S)
    e, a = heading[WHITE_WINDOW_S]

    straight, turning = a <= np.quantile(a, 0.3), a >= np.quantile(a, 0.7)
    z, z_white = e / np.sqrt(q0 * WHITE_WINDOW_S + qa * a), e / robust_sd(e)  # this model; a white density
    ec, ac = heading[CORRELATED_WINDOW_S]
    zc = ec / np.sqrt(q0c * CORRELATED_WINDOW_S + qac * ac)
    sc, tc = ac <= np.quantile(ac, 0.3), ac >= np.quantile(ac, 0.7)
    inflation = {"odometry_w": math.sqrt(q0c / q0), "odometry_turn": math.sqrt(qac / qa) if qa > 0 else 1.0}
    rep = {"bins": [{"turned_rad": r[1], "sigma_dtheta_rad": math.sqrt(v)} for r, v in zip(rows, var)],
           "sigma_w": math.sqrt(q0), "turn_sigma": math.sqrt(qa), "correlated_sigma_w": math.sqrt(q0c),
           "correlated_turn_sigma": math.sqrt(qac), "inflation": inflation,
           "whitened_sd_straight": robust_sd(z[straight]), "whitened_sd_turning": robust_sd(z[turning]),
           "white_only_sd_straight": robust_sd(z_white[straight]), "white_only_sd_turning": robust_sd(z_white[turning]),
           "correlated_whitened_sd_straight": robust_sd(zc[sc]), "correlated_whitened_sd_turning": robust_sd(zc[tc])}
    return math.sqrt(q0), math.sqrt(qa), inflation, rep
