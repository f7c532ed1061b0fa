"""Variance-component estimation (Foerstner / Helmert) of the noise sigmas from the solution's
whitened residuals, and the residual operator's random probes it needs.

With whitened, weighted residuals r = W^1/2 (z - h(x)) and Jacobian J at the solution, the hat
matrix H = J (J^T J)^-1 J^T and the residuals' expected square under the model is
E[r_i^2] = 1 - H_ii (the redundancy number). For a variance component c whose rows G_c share one
sigma, the estimate is

    sigma_c^2 <- sigma_c^2 * sum_{i in G_c} z_i^2 / (n_c - tr(H_{G_c})),

iterated with the solution. tr(H_G) is estimated with Gaussian probes u (Hutchinson):
tr(H_G) = E[u_G^T (H u)_G], one solve of the normal equations per probe (the Schur factorisation the
step used). Robust: rows whose factor is beyond the kernel's gross threshold (weight 0) are left
out, and the others are taken unweighted (a Huber-downweighted row counts its whole residual).
The heading rows carry two components, s_w^2 T + s_t^2 A (noise_state): their update is the
weighted least squares of e_i^2 on (r_i T_i, r_i A_i), r_i = 1 - H_ii each row's own redundancy
(Probes.diagonal: noisy per row, unbiased, and averaged over thousands of rows), weights the
inverse squared model variance.

The same probes give the residuals the white model would leave, (I - H) u: the reference for the
time-correlation inflation (tools.calibration.correlation).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fleetloc.tools.calibration.noise_state import Sigmas
from fleetloc.tools.calibration.solver import Linearised

N_PROBES = 24
MIN_SIGMA = {"v": 3e-4, "vy": 3e-4, "w": 5e-4, "turn": 0.0, "bearing": 1e-4, "range": 1e-3}
#: fewer residuals than this leave a component at its previous value (said in the report)
MIN_ROWS = 20


@dataclass(frozen=True)
class Probes:
    """Gaussian probes u (rows x K) and H u, in the whitened, weighted rows of a Linearised."""

    u: np.ndarray
    hu: np.ndarray

    def diagonal(self, rows: np.ndarray) -> np.ndarray:
        """Per row an unbiased (noisy: sd ~ sqrt(2 / K)) estimate of its hat-matrix diagonal H_ii."""
        idx = np.flatnonzero(rows) if rows.dtype == bool else rows
        return np.mean(self.u[idx] * self.hu[idx], axis=1)

    def trace(self, rows: np.ndarray) -> float:
        """tr(H) over `rows` (a mask over the first rows, or indices)."""
        idx = np.flatnonzero(rows) if rows.dtype == bool else rows
        return float(np.mean(np.sum(self.u[idx] * self.hu[idx], axis=0)))

    @property
    def white_residuals(self) -> np.ndarray:
        return self.u - self.hu


def probe(lin: Linearised, factor, n: int = N_PROBES, seed: int = 0) -> Probes:
    """H u for n Gaussian probes, with the Schur factorisation (lu, B, S, A^-1 B) of gauss_newton.schur_solve."""
    lu, b, s, ainv_b = factor
    rng = np.random.default_rng(seed)
    u = rng.standard_normal((len(lin.r), n))
    u[lin.weight == 0] = 0.0
    yp, yt = lin.j_pose.T @ u, lin.j_theta.T @ u
    ainv_yp = lu.solve(np.asarray(yp))
    xt = np.linalg.solve(s, yt - b.T @ ainv_yp) if len(yt) else np.zeros((0, n))
    xp = ainv_yp - ainv_b @ xt
    return Probes(u, np.asarray(lin.j_pose @ xp) + lin.j_theta @ xt)


@dataclass(frozen=True)
class ComponentUpdate:
    name: str
    rows: int
    redundancy: float  # mean redundancy number of its rows
    factor: float  # sigma_new / sigma_old
    sigma: float


def update(sig: Sigmas, lin: Linearised, raw: np.ndarray, row_sigma: np.ndarray, probes: Probes,
           turn_term: bool, odometry_turned: np.ndarray, odometry_dt: np.ndarray,
           groups: tuple[str, ...], pools: int) -> tuple[Sigmas, list[ComponentUpdate]]:
    """One VCE update of every component (module docstring). `raw`, `row_sigma`: the raw residual
    rows and their sigmas (the Linearised's first len(raw) rows); `odometry_turned/dt`: per
    odometry row its segment's angle turned [rad] and duration [s] (NaN elsewhere)."""
    n = len(raw)
    kind, unit = lin.row_kind[:n], lin.row_unit[:n]
    good = lin.weight[:n] > 0
    z = raw / row_sigma
    out: list[ComponentUpdate] = []
    odo = [list(v) for v in sig.odometry]
    pool_of = np.array(sig.robot_pool)

    def scaled(rows: np.ndarray, name: str, old: float) -> float:
        if rows.sum() < MIN_ROWS or old <= 0:
            out.append(ComponentUpdate(name, int(rows.sum()), float("nan"), 1.0, old))
            return old
        red = rows.sum() - probes.trace(rows)
        f = float(np.sqrt(np.sum(z[rows] ** 2) / max(red, 1.0)))
        new = max(old * f, MIN_SIGMA[name.split(".")[-1]])
        out.append(ComponentUpdate(name, int(rows.sum()), float(red / rows.sum()), f, new))
        return new

    is_odo = kind <= 2
    pool_row = np.where(is_odo, pool_of[np.clip(unit, 0, len(pool_of) - 1)], -1)
    for pl in range(pools):
        for ch, name in ((0, "v"), (1, "vy")):
            odo[pl][ch] = scaled(good & (kind == ch) & (pool_row == pl), f"odometry{pl}.{name}", odo[pl][ch])
        rows = good & (kind == 2) & (pool_row == pl)
        if rows.sum() < MIN_ROWS:
            continue
        rho = 1.0 - probes.trace(rows) / rows.sum()
        # per row redundancy: a straight segment's heading is pinned by the nodes around it far more
        # than a turning one's, so one mean redundancy would bias the two terms apart
        red = np.clip(1.0 - probes.diagonal(rows), 0.02, 1.0)
        e2 = raw[rows] ** 2
        t, a = odometry_dt[rows] * red, odometry_turned[rows] * red
        sw2, st2 = odo[pl][2] ** 2, odo[pl][3] ** 2
        var = sw2 * t + st2 * a
        if turn_term:
            x = np.c_[t, a] / var[:, None]
            coef = np.linalg.lstsq(x, e2 / var, rcond=None)[0]
            if coef[1] < 0:
                coef = np.array([np.sum(e2 * t / var ** 2) / np.sum(t * t / var ** 2), 0.0])
            if coef[0] < 0:
                coef = np.array([MIN_SIGMA["w"] ** 2, max(np.sum(e2 * a / var ** 2) / np.sum(a * a / var ** 2), 0.0)])
        else:
            coef = np.array([np.sum(e2 * t / var ** 2) / np.sum(t * t / var ** 2), 0.0])
        new_w, new_t = max(float(np.sqrt(max(coef[0], 0))), MIN_SIGMA["w"]), float(np.sqrt(max(coef[1], 0)))
        out.append(ComponentUpdate(f"odometry{pl}.w", int(rows.sum()), float(rho), new_w / max(odo[pl][2], 1e-12), new_w))
        out.append(ComponentUpdate(f"odometry{pl}.turn", int(rows.sum()), float(rho),
                                   new_t / odo[pl][3] if odo[pl][3] > 0 else float("nan"), new_t))
        odo[pl][2], odo[pl][3] = new_w, new_t
    bearing, rng = list(sig.bearing), list(sig.range)
    for g, gname in enumerate(groups):
        bearing[g] = scaled(good & (kind == 3) & (unit == g) & np.isfinite(row_sigma), f"{gname}.bearing", bearing[g])
        rng[g] = scaled(good & (kind == 4) & (unit == g), f"{gname}.range", rng[g])
    return Sigmas(tuple(tuple(v) for v in odo), sig.robot_pool, tuple(bearing), tuple(rng), sig.range_inflation), out
