"""The batch calibration problem: node poses and calibration parameters solved together by
Levenberg-Marquardt with a robust (truncated Huber) kernel.

Variables: each robot's pose X_n at nodes every NODE_S seconds of its odometry (and its last stamp),
and the free calibration parameters theta (problem.Param). Residuals, each whitened by its sigma
(noise_state.Sigmas):

* odometry between consecutive nodes a, b of a robot: e = Log(D_ab^-1 X_a^-1 X_b), D_ab the
  calibrated dead reckoning between their stamps (odometry_model.DeadReckoning); Jacobians
  de/dX_a = -Ad(X_b^-1 X_a), de/dX_b = I (right perturbations, small residuals);
* a measurement at stamp t (taken at t - latency) by observer o of target t: the observer's pose is
  carried from its nearest node n by the odometry, P_o = X_n D(t_n, t - latency), so that
  dP_o = Ad(D^-1) dX_n, and likewise a robot target's; with q = R_o^T (p_t - p_o), r = |q| and the
  measured bearing b_m,
      bearing: wrap(b_m - (c0 + c1 b_m + c2 b_m^2 + c3 b_m^3) - atan2(q)),
      range:   r_m - (range_bias + r (range_a cos b' + range_b sin b'))   (depth camera, b' the
               corrected bearing; Euclidean: cos -> 1, sin -> 0);
  dq/de_o = [[-1, 0, q_y], [0, -1, -q_x]], dq/de_t = [R_o^T R_t, 0] (docs/architecture.md §5.3);
* priors: each free parameter at its nominal value with its Param.prior_sigma (an unobserved one
  stays nominal, and its posterior sd then equals that sigma: how `significance` tells it was not
  identified); the reference robot's first node at the given pose; the scale gauge.

The calibration columns of odometry terms and the latency are forward differences through the
dead reckoning (a full, vectorised re-evaluation); the measurement-model columns are analytic.
The solve itself (banded Schur step, line search) is calibration.gauss_newton.

Robust kernel on each factor's whitened norm z: quadratic to HUBER_K, linear to GROSS_Z, constant
beyond (a misassociated measurement, a wheel slip: weight 0). IRLS weights rho'(z)/z.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp

from fleetloc.tools.calibration.noise_state import Sigmas
from fleetloc.tools.calibration.odometry_model import DeadReckoning, compose, relative
from fleetloc.tools.calibration.problem import GROUP_TERMS, ODOMETRY_TERMS, Problem
from fleetloc.estimator.metrics import se2_log, wrap_angle

NODE_S = 1.0
HUBER_K = 2.0
GROSS_Z = 6.0
FD_STEP = {"forward": 1e-5, "turn": 1e-5, "turn_bias_radps": 1e-6, "scale_forward": 1e-5, "scale_turn": 1e-5,
           "mount_x_m": 1e-5, "mount_y_m": 1e-5, "latency_s": 1e-4,
           "actuator_lag_s": 1e-3}
REFERENCE_SIGMA = 1e-4  # the given start pose: held, up to numerics
GAUGE_SIGMA = 1e-5
#: a depth camera cannot range a target this far off its axis (datasets.mrclam_noise.MIN_DEPTH_COS)
MIN_DEPTH_COS = 0.1


def node_stamps(problem: Problem, node_s: float = NODE_S) -> list[np.ndarray]:
    """Each robot's node stamps [ns]: every node_s from its first odometry stamp, and its last."""
    step = round(node_s * 1e9)
    out = []
    for o in problem.odometry:
        t0, t1 = int(o.stamps_ns[0]), int(o.stamps_ns[-1])
        grid = np.arange(t0, t1, step, dtype=np.int64)
        out.append(np.append(grid, t1) if t1 - grid[-1] > step // 10 else np.append(grid[:-1], t1))
    return out


@dataclass
class Solution:
    """Node poses per robot (n_k, 3) (heading unwrapped), the full parameter vector, which robots are
    placed (initialised) and the horizon [ns] up to which nodes and measurements are in the problem."""

    poses: list[np.ndarray]
    theta: np.ndarray
    placed: np.ndarray
    horizon_ns: int

    def copy(self) -> "Solution":
        return Solution([p.copy() for p in self.poses], self.theta.copy(), self.placed.copy(), self.horizon_ns)


@dataclass(frozen=True)
class Linearised:
    """Whitened residuals r (robust weights included) and Jacobians: J_pose (sparse), J_theta (dense,
    free parameters only), plus the per-row bookkeeping the variance components need."""

    r: np.ndarray
    j_pose: sp.csr_matrix
    j_theta: np.ndarray
    cost: float
    row_kind: np.ndarray  # 0..2 odometry channel (v, vy, w), 3 bearing, 4 range, 5 prior
    row_unit: np.ndarray  # odometry: robot index; measurements: group index; priors: -1
    z_factor: np.ndarray  # each row's factor's whitened norm (robust weight input)
    weight: np.ndarray  # robust weight of each row's factor
    scale: np.ndarray  # raw residual row -> its row of r: sqrt(weight) / sigma


@dataclass
class Evaluator:
    """Residuals and Jacobians of a Problem at a Solution (module docstring)."""

    problem: Problem
    sigmas: Sigmas
    node_s: float = NODE_S
    nodes: list[np.ndarray] = field(init=False)

    def __post_init__(self) -> None:
        p = self.problem
        self.nodes = node_stamps(p, self.node_s)
        self.pindex = p.index()
        self.free = np.array([q.free for q in p.params])
        self.free_idx = np.flatnonzero(self.free)
        m = p.measurements
        self.obs_node = np.array([self._nearest(o, t) for o, t in zip(m.observer, m.stamp_ns)], dtype=np.int64)
        self.tgt_node = np.array([self._nearest(t, s) if t >= 0 else -1 for t, s in zip(m.target, m.stamp_ns)],
                                 dtype=np.int64)
        spans = [(int(o.stamps_ns[0]), int(o.stamps_ns[-1])) for o in p.odometry]
        inside = np.array([spans[o][0] <= t <= spans[o][1] for o, t in zip(m.observer, m.stamp_ns)], dtype=bool)
        inside &= np.array([tg < 0 or spans[tg][0] <= t <= spans[tg][1] for tg, t in zip(m.target, m.stamp_ns)], dtype=bool)
        self.in_span = inside
        g = m.group
        self.gcols = {term: np.array([self.pindex[f"{p.groups[k]}.{term}"] for k in range(len(p.groups))])
                      for term in GROUP_TERMS}
        self.meas_group = g
        self.depth = np.array(p.depth_range, dtype=bool)[g]
        self.has_b = np.isfinite(m.bearing_rad)
        self.odo_cols = [[self.pindex[f"{r}.{t}"] for t in ODOMETRY_TERMS[p.odometry_model]] for r in p.robots]
        self.latency_col = self.pindex.get("latency_s")
        self.lag_col = self.pindex.get("actuator_lag_s")
        self.ref = p.robots.index(p.reference_robot) if p.reference_robot in p.robots else -1

    def _nearest(self, robot: int, t: int) -> int:
        grid = self.nodes[robot]
        i = int(np.clip(np.searchsorted(grid, t), 1, len(grid) - 1))
        return i if abs(int(grid[i]) - t) < abs(t - int(grid[i - 1])) else i - 1

    # -- what is in the problem at a solution ---------------------------------------------------
    def active_nodes(self, sol: Solution) -> list[int]:
        """Per robot the number of nodes in the problem (a prefix up to the horizon; 0 if unplaced)."""
        return [int(np.searchsorted(n, sol.horizon_ns, side="right")) if sol.placed[k] else 0
                for k, n in enumerate(self.nodes)]

    def active_measurements(self, sol: Solution) -> np.ndarray:
        m = self.problem.measurements
        ok = self.in_span & (m.stamp_ns <= sol.horizon_ns) & sol.placed[m.observer]
        ok &= (m.target < 0) | sol.placed[np.maximum(m.target, 0)]
        counts = np.array(self.active_nodes(sol))
        ok &= self.obs_node < counts[m.observer]
        ok &= (m.target < 0) | (self.tgt_node < counts[np.maximum(m.target, 0)])
        return ok

    def lag(self, theta: np.ndarray) -> float:
        return max(float(theta[self.lag_col]), 0.0) if self.lag_col is not None else 0.0

    def dead_reckoning(self, theta: np.ndarray) -> list[DeadReckoning]:
        lag = self.lag(theta)
        return [DeadReckoning(o, self.problem.odometry_model, theta[cols], lag)
                for o, cols in zip(self.problem.odometry, self.odo_cols)]

    # -- residuals ------------------------------------------------------------------------------
    def odometry_residuals(self, sol: Solution, drs: list[DeadReckoning], counts: list[int]):
        """Per robot (e (n-1, 3), a-node index, segment dt [s], turned [rad])."""
        out = []
        for k, n in enumerate(counts):
            if n < 2:
                out.append((np.zeros((0, 3)), np.zeros(0, dtype=np.int64), np.zeros(0), np.zeros(0)))
                continue
            t = self.nodes[k][:n]
            d = drs[k].at(t)
            delta = relative(d[:-1], d[1:])
            x = sol.poses[k][:n]
            z = relative(x[:-1], x[1:])
            e = se2_log(relative(delta, z))
            out.append((e, np.arange(n - 1), np.diff(t) * 1e-9, drs[k].turned(t[:-1], t[1:])))
        return out

    def odometry_residuals_of(self, sol: Solution, drs: list[DeadReckoning], counts: list[int], k: int) -> np.ndarray:
        """Robot k's odometry residuals (n_k - 1, 3) alone."""
        n = counts[k]
        if n < 2:
            return np.zeros((0, 3))
        t = self.nodes[k][:n]
        d = drs[k].at(t)
        x = sol.poses[k][:n]
        return se2_log(relative(relative(d[:-1], d[1:]), relative(x[:-1], x[1:])))

    def measurement_geometry(self, sol: Solution, theta: np.ndarray, drs: list[DeadReckoning], sel: np.ndarray):
        """For the selected measurements: observer pose, target pose (a landmark: heading 0), the
        carried increments D_o, D_t, and q = R_o^T (p_t - p_o)."""
        m = self.problem.measurements
        lat = theta[self.latency_col] if self.latency_col is not None else 0.0
        taken = m.stamp_ns[sel] - round(lat * 1e9)
        obs, tgt = m.observer[sel], m.target[sel]
        on, tn = self.obs_node[sel], self.tgt_node[sel]
        po, do = np.zeros((sel.sum(), 3)), np.zeros((sel.sum(), 3))
        pt, dtg = np.zeros((sel.sum(), 3)), np.zeros((sel.sum(), 3))
        pt[:, :2] = m.landmark_xy[sel]
        for k in range(len(self.problem.robots)):
            a = obs == k
            if a.any():
                dk = drs[k]
                do[a] = relative(dk.at(self.nodes[k][on[a]]), dk.at(taken[a]))
                po[a] = compose(sol.poses[k][on[a]], do[a])
            b = tgt == k
            if b.any():
                dk = drs[k]
                dtg[b] = relative(dk.at(self.nodes[k][tn[b]]), dk.at(taken[b]))
                pt[b] = compose(sol.poses[k][tn[b]], dtg[b])
        c, s = np.cos(po[:, 2]), np.sin(po[:, 2])
        dx, dy = pt[:, 0] - po[:, 0], pt[:, 1] - po[:, 1]
        q = np.c_[c * dx + s * dy, -s * dx + c * dy]
        return po, pt, do, dtg, q

    def measurement_residuals(self, theta: np.ndarray, q: np.ndarray, sel: np.ndarray):
        """(bearing residual, range residual, corrected bearing, model range factor k) of the selected."""
        m = self.problem.measurements
        g = self.meas_group[sel]
        bm = np.where(self.has_b[sel], m.bearing_rad[sel], 0.0)
        c = [theta[self.gcols[f"bearing_c{i}"][g]] for i in range(4)]
        corr = c[0] + bm * (c[1] + bm * (c[2] + bm * c[3]))
        bc = bm - corr
        btrue = np.arctan2(q[:, 1], q[:, 0])
        rb = np.where(self.has_b[sel], wrap_angle(bm - corr - btrue), 0.0)
        depth = self.depth[sel]
        cs, sn = np.where(depth, np.cos(bc), 1.0), np.where(depth, np.sin(bc), 0.0)
        k = theta[self.gcols["range_a"][g]] * cs + theta[self.gcols["range_b"][g]] * sn
        r = np.hypot(q[:, 0], q[:, 1])
        rr = m.range_m[sel] - (theta[self.gcols["range_bias"][g]] + r * k)
        return rb, rr, bc, k, cs, sn, bm, r

    def raw_residuals(self, sol: Solution, theta: np.ndarray, drs: list[DeadReckoning], counts: list[int],
                      sel: np.ndarray) -> np.ndarray:
        """Odometry rows (3 per segment) then measurement rows (bearing, range) per measurement."""
        odo = self.odometry_residuals(sol, drs, counts)
        _, _, _, _, q = self.measurement_geometry(sol, theta, drs, sel)
        rb, rr, *_ = self.measurement_residuals(theta, q, sel)
        return np.concatenate([np.concatenate([o[0].ravel() for o in odo]), np.c_[rb, rr].ravel()])

    def row_sigmas(self, sol: Solution, drs: list[DeadReckoning], counts: list[int], sel: np.ndarray) -> np.ndarray:
        """The sigma of each raw residual row (odometry: noise_state.Sigmas.odometry_var)."""
        odo = self.odometry_residuals(sol, drs, counts)
        parts = [np.sqrt(np.maximum(self.sigmas.odometry_var(k, o[2], o[3]), 1e-18)).ravel() for k, o in enumerate(odo)]
        g = self.meas_group[sel]
        sb, sr = np.array(self.sigmas.bearing)[g], np.array(self.sigmas.range)[g]
        if self.sigmas.range_inflation:
            sr = sr * np.array(self.sigmas.range_inflation)[g]
        sb = np.where(self.has_b[sel], sb, np.inf)  # a range-only sensor's bearing row weighs nothing
        return np.concatenate(parts + [np.c_[sb, sr].ravel()])

    # -- linearisation --------------------------------------------------------------------------
    def linearise(self, sol: Solution, sigma_scale: np.ndarray | None = None) -> Linearised:
        """Whitened, robustly weighted residuals and Jacobians at `sol` (module docstring).
        `sigma_scale`: per raw row, a factor on its sigma (the time-correlation inflation)."""
        p = self.problem
        theta = sol.theta
        drs = self.dead_reckoning(theta)
        counts = self.active_nodes(sol)
        sel = self.active_measurements(sol)
        colmap = self.columns(counts)
        n_pose = 3 * sum(counts)
        odo = self.odometry_residuals(sol, drs, counts)
        po, pt, do, dtg, q = self.measurement_geometry(sol, theta, drs, sel)
        rb, rr, bc, kf, cs, sn, bm, rng = self.measurement_residuals(theta, q, sel)
        raw = np.concatenate([np.concatenate([o[0].ravel() for o in odo]), np.c_[rb, rr].ravel()])
        sig = self.row_sigmas(sol, drs, counts, sel)
        if sigma_scale is not None:
            sig = sig * sigma_scale
        n_odo_rows = sum(3 * len(o[1]) for o in odo)
        rows, cols, vals = [], [], []
        row = 0
        kind_parts, unit_parts = [], []
        for k, (e, a, _, _) in enumerate(odo):
            if not len(a):
                continue
            x = sol.poses[k][:counts[k]]
            zinv = relative(x[1:], x[:-1])  # X_b^-1 X_a
            ad = _adjoint(zinv)  # (n, 3, 3)
            base = row + 3 * np.arange(len(a))
            ca, cb = colmap[k][a], colmap[k][a + 1]
            for i in range(3):
                for j in range(3):
                    rows.append(base + i), cols.append(ca + j), vals.append(-ad[:, i, j])
                rows.append(base + i), cols.append(cb + i), vals.append(np.ones(len(a)))
            row += 3 * len(a)
            kind_parts.append(np.tile([0, 1, 2], len(a)))
            unit_parts.append(np.full(3 * len(a), k))
        # measurements: 2 rows each
        m = p.measurements
        obs, tgt = m.observer[sel], m.target[sel]
        on, tn = self.obs_node[sel], self.tgt_node[sel]
        nm = len(q)
        r2 = np.maximum(rng ** 2, 1e-12)
        db_dq = np.c_[-q[:, 1], q[:, 0]] / r2[:, None]
        dr_dq = q / np.maximum(rng, 1e-9)[:, None]
        dq_do = np.zeros((nm, 2, 3))
        dq_do[:, 0, 0] = -1
        dq_do[:, 1, 1] = -1
        dq_do[:, 0, 2] = q[:, 1]
        dq_do[:, 1, 2] = -q[:, 0]
        dq_dn = dq_do @ _adjoint(_inverse(do))
        rel = pt[:, 2] - po[:, 2]
        dq_dt = np.zeros((nm, 2, 3))
        dq_dt[:, 0, 0], dq_dt[:, 0, 1] = np.cos(rel), -np.sin(rel)
        dq_dt[:, 1, 0], dq_dt[:, 1, 1] = np.sin(rel), np.cos(rel)
        dq_dtn = dq_dt @ _adjoint(_inverse(dtg))
        mrows = n_odo_rows + 2 * np.arange(nm)
        hb_o = -np.einsum("ni,nij->nj", db_dq, dq_dn)
        hr_o = -kf[:, None] * np.einsum("ni,nij->nj", dr_dq, dq_dn)
        hb_t = -np.einsum("ni,nij->nj", db_dq, dq_dtn)
        hr_t = -kf[:, None] * np.einsum("ni,nij->nj", dr_dq, dq_dtn)
        oc = np.zeros(nm, dtype=np.int64)
        tc = np.zeros(nm, dtype=np.int64)
        isrobot = tgt >= 0
        for k in range(len(p.robots)):
            a, b = obs == k, tgt == k
            oc[a] = colmap[k][on[a]]
            tc[b] = colmap[k][tn[b]]
        for j in range(3):
            rows += [mrows, mrows + 1]
            cols += [oc + j, oc + j]
            vals += [hb_o[:, j], hr_o[:, j]]
            rows += [mrows[isrobot], mrows[isrobot] + 1]
            cols += [tc[isrobot] + j, tc[isrobot] + j]
            vals += [hb_t[isrobot, j], hr_t[isrobot, j]]
        kind_parts.append(np.tile([3, 4], nm))
        unit_parts.append(np.repeat(self.meas_group[sel], 2))
        n_rows = n_odo_rows + 2 * nm
        # parameter columns
        free = self.free_idx
        colpos = {int(c): i for i, c in enumerate(free)}
        jt = np.zeros((n_rows, len(free)))
        g = self.meas_group[sel]
        mb, mr = n_odo_rows + 2 * np.arange(nm), n_odo_rows + 2 * np.arange(nm) + 1
        for i in range(4):
            _set_group_col(jt, colpos, self.gcols[f"bearing_c{i}"][g], mb, -(bm ** i) * self.has_b[sel])
        _set_group_col(jt, colpos, self.gcols["range_bias"][g], mr, -np.ones(nm))
        _set_group_col(jt, colpos, self.gcols["range_a"][g], mr, -rng * cs)
        _set_group_col(jt, colpos, self.gcols["range_b"][g], mr, -rng * sn)
        fd_cols = [c for cols_k in self.odo_cols for c in cols_k] + [c for c in (self.latency_col, self.lag_col) if c is not None]
        odo_start = np.concatenate([[0], np.cumsum([3 * len(o[1]) for o in odo])])
        sel_idx = np.flatnonzero(sel)
        for c in fd_cols:
            if c not in colpos:
                continue
            h = FD_STEP[p.params[c].name.split(".")[-1]]
            th = theta.copy()
            th[c] += h
            if c in (self.lag_col, self.latency_col):
                drs_h = self.dead_reckoning(th) if c == self.lag_col else drs
                raw_h = self.raw_residuals(sol, th, drs_h, counts, sel)
                d = raw_h - raw
                if nm:
                    d[n_odo_rows::2] = wrap_angle(d[n_odo_rows::2])
                jt[:, colpos[c]] = d / h
                continue
            # an odometry term of robot k changes only k's odometry rows and the measurements involving k
            k = next(i for i, cc in enumerate(self.odo_cols) if c in cc)
            drs_h = list(drs)
            drs_h[k] = DeadReckoning(p.odometry[k], p.odometry_model, th[self.odo_cols[k]], self.lag(theta))
            e_k = self.odometry_residuals_of(sol, drs_h, counts, k)
            col = np.zeros(n_rows)
            col[odo_start[k]:odo_start[k + 1]] = (e_k.ravel() - raw[odo_start[k]:odo_start[k + 1]]) / h
            mine = (m.observer[sel_idx] == k) | (m.target[sel_idx] == k)
            if mine.any():
                sub = np.zeros(len(sel), dtype=bool)
                sub[sel_idx[mine]] = True
                _, _, _, _, q_h = self.measurement_geometry(sol, th, drs_h, sub)
                rb_h, rr_h, *_ = self.measurement_residuals(th, q_h, sub)
                pos = np.flatnonzero(mine)
                col[n_odo_rows + 2 * pos] = wrap_angle(rb_h - rb[mine]) / h
                col[n_odo_rows + 2 * pos + 1] = (rr_h - rr[mine]) / h
            jt[:, colpos[c]] = col
        # the odometry rows' heading differences may wrap too
        j_pose = sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                               shape=(n_rows, n_pose))
        # whitening and robust weights per factor
        zrow = raw / sig
        fac = np.concatenate([np.repeat(np.arange(n_odo_rows // 3), 3), n_odo_rows // 3 + np.repeat(np.arange(nm), 2)])
        znorm = np.sqrt(np.bincount(fac, zrow ** 2))
        dof = np.bincount(fac, np.isfinite(sig) & (sig < np.inf)).clip(1)
        zf = znorm / np.sqrt(dof)  # per-dof norm
        n_seg = n_odo_rows // 3
        w = _weights(zf, n_seg)
        sw = np.sqrt(w[fac]) / sig
        r = raw * sw
        jw = sp.diags(sw) @ j_pose
        jtw = jt * sw[:, None]
        cost = float(np.sum(_rho(zf, n_seg) * dof))
        # priors
        prior_r, prior_jp, prior_jt = self._priors(sol, counts, colmap, n_pose)
        r = np.concatenate([r, prior_r])
        j_pose = sp.vstack([jw, prior_jp]).tocsr()
        jtw = np.vstack([jtw, prior_jt])
        cost += 0.5 * float(prior_r @ prior_r)
        npr = len(prior_r)
        return Linearised(r, j_pose, jtw, cost, np.concatenate(kind_parts + [np.full(npr, 5)]),
                          np.concatenate(unit_parts + [np.full(npr, -1)]),
                          np.concatenate([zf[fac], np.zeros(npr)]), np.concatenate([w[fac], np.ones(npr)]), sw)

    def columns(self, counts: list[int]) -> list[np.ndarray]:
        """Per robot, the first pose column of each active node. Nodes are numbered in time order
        across robots, so that a measurement's two nodes (near in time) and an odometry segment's
        (adjacent) are near in column: the pose block of the normal equations is then banded, with
        a bandwidth of a few nodes per robot (schur_solve factors it as a band)."""
        stamps = np.concatenate([self.nodes[k][:n] for k, n in enumerate(counts)])
        robot = np.concatenate([np.full(n, k) for k, n in enumerate(counts)])
        order = np.lexsort((robot, stamps))
        rank = np.empty(len(order), dtype=np.int64)
        rank[order] = np.arange(len(order))
        starts = np.concatenate([[0], np.cumsum(counts)])
        return [3 * rank[starts[k]:starts[k + 1]] for k in range(len(counts))]

    def _priors(self, sol: Solution, counts: list[int], colmap: list[np.ndarray], n_pose: int):
        p = self.problem
        free = self.free_idx
        rs, jp_rows, jt_rows = [], [], []
        for i, c in enumerate(free):
            prm = p.params[c]
            rs.append((sol.theta[c] - prm.nominal) / prm.prior_sigma)
            row = np.zeros(len(free))
            row[i] = 1.0 / prm.prior_sigma
            jt_rows.append(row)
            jp_rows.append(None)
        if p.scale_gauge:
            idx = [self.pindex[n] for n in p.scale_gauge]
            rs.append(float(np.mean([sol.theta[i] - p.params[i].nominal for i in idx])) / GAUGE_SIGMA)
            row = np.zeros(len(free))
            for i in idx:
                if i in free:
                    row[int(np.flatnonzero(free == i)[0])] = 1.0 / (len(idx) * GAUGE_SIGMA)
            jt_rows.append(row)
            jp_rows.append(None)
        n_theta_rows = len(rs)
        ref_rows = 0
        ref_r = []
        if self.ref >= 0 and p.reference_pose is not None and counts[self.ref] > 0:
            x0 = sol.poses[self.ref][0]
            e = se2_log(relative(np.array([p.reference_pose]), x0[None]))[0]
            ref_r = list(e / REFERENCE_SIGMA)
            ref_rows = 3
        r = np.array(rs + ref_r, dtype=float)
        jp = sp.lil_matrix((len(r), n_pose))
        if ref_rows:
            c0 = int(colmap[self.ref][0])
            for i in range(3):
                jp[n_theta_rows + i, c0 + i] = 1.0 / REFERENCE_SIGMA
        jt = np.vstack(jt_rows + [np.zeros((ref_rows, len(free)))]) if (jt_rows or ref_rows) else np.zeros((0, len(free)))
        return r, jp.tocsr(), jt

    def robust_cost(self, sol: Solution) -> float:
        return self.linearise_cost(sol)

    def linearise_cost(self, sol: Solution) -> float:
        """The robust cost at `sol` without Jacobians."""
        theta = sol.theta
        drs = self.dead_reckoning(theta)
        counts = self.active_nodes(sol)
        sel = self.active_measurements(sol)
        raw = self.raw_residuals(sol, theta, drs, counts, sel)
        sig = self.row_sigmas(sol, drs, counts, sel)
        n_odo = sum(3 * max(n - 1, 0) for n in counts)
        nm = int(sel.sum())
        fac = np.concatenate([np.repeat(np.arange(n_odo // 3), 3), n_odo // 3 + np.repeat(np.arange(nm), 2)])
        zf2 = np.bincount(fac, (raw / sig) ** 2)
        dof = np.bincount(fac, np.isfinite(sig) & (sig < np.inf)).clip(1)
        zf = np.sqrt(zf2 / dof)
        pr, _, _ = self._priors(sol, counts, self.columns(counts), 3 * sum(counts))
        return float(np.sum(_rho(zf, n_odo // 3) * dof) + 0.5 * pr @ pr)


def _set_group_col(jt: np.ndarray, colpos: dict[int, int], pcol: np.ndarray, rows: np.ndarray, vals: np.ndarray) -> None:
    for c in np.unique(pcol):
        if int(c) in colpos:
            s = pcol == c
            jt[rows[s], colpos[int(c)]] = vals[s]


def _adjoint(t: np.ndarray) -> np.ndarray:
    """(n, 3, 3) Pose2 adjoints [[c, -s, y], [s, c, -x], [0, 0, 1]]."""
    c, s = np.cos(t[:, 2]), np.sin(t[:, 2])
    a = np.zeros((len(t), 3, 3))
    a[:, 0, 0], a[:, 0, 1], a[:, 0, 2] = c, -s, t[:, 1]
    a[:, 1, 0], a[:, 1, 1], a[:, 1, 2] = s, c, -t[:, 0]
    a[:, 2, 2] = 1.0
    return a


def _inverse(t: np.ndarray) -> np.ndarray:
    c, s = np.cos(t[:, 2]), np.sin(t[:, 2])
    return np.c_[-(c * t[:, 0] + s * t[:, 1]), s * t[:, 0] - c * t[:, 1], -t[:, 2]]


def _rho(z: np.ndarray, n_odometry: int = 0) -> np.ndarray:
    """Truncated Huber on the per-dof whitened norm z (module docstring), per dof; the first
    n_odometry factors (odometry, the chain that holds each robot's nodes together) untruncated."""
    z = np.abs(z)
    zc = np.minimum(z, GROSS_Z)
    zc[:n_odometry] = z[:n_odometry]
    return np.where(zc <= HUBER_K, 0.5 * zc ** 2, HUBER_K * zc - 0.5 * HUBER_K ** 2)


def _weights(z: np.ndarray, n_odometry: int = 0) -> np.ndarray:
    z = np.abs(z)
    w = np.where(z <= HUBER_K, 1.0, np.where(z <= GROSS_Z, HUBER_K / np.maximum(z, 1e-12), 0.0))
    w[:n_odometry] = np.where(z[:n_odometry] <= HUBER_K, 1.0, HUBER_K / np.maximum(z[:n_odometry], 1e-12))
    return w
