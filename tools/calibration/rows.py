"""The raw residual rows of a solution, in the order solver.Evaluator.linearise has them, with what
the variance components (vce) and the correlation statistics (correlation) need beside them."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fleetloc.tools.calibration.solver import Evaluator, Solution


@dataclass(frozen=True)
class Rows:
    """The raw residual rows at a solution in the order Linearised has them (odometry, then
    bearing and range per measurement), their sigmas, and per odometry row its segment's duration
    [s] and angle turned [rad] (NaN for measurement rows); `meas`: the indices of the measurements
    in the problem."""

    raw: np.ndarray
    sigma: np.ndarray
    dt_s: np.ndarray
    turned_rad: np.ndarray
    meas: np.ndarray
    n_odometry_rows: int
    odometry_robot: np.ndarray  # per odometry segment: robot index
    odometry_t0_ns: np.ndarray  # per odometry segment: start stamp


def rows_at(ev: Evaluator, sol: Solution) -> Rows:
    drs = ev.dead_reckoning(sol.theta)
    counts = ev.active_nodes(sol)
    sel = ev.active_measurements(sol)
    odo = ev.odometry_residuals(sol, drs, counts)
    raw = ev.raw_residuals(sol, sol.theta, drs, counts, sel)
    sig = ev.row_sigmas(sol, drs, counts, sel)
    dt = np.concatenate([np.repeat(o[2], 3) for o in odo])
    tu = np.concatenate([np.repeat(o[3], 3) for o in odo])
    n_odo = len(dt)
    pad = np.full(len(raw) - n_odo, np.nan)
    robot = np.concatenate([np.full(len(o[1]), k) for k, o in enumerate(odo)])
    t0 = np.concatenate([ev.nodes[k][o[1]] for k, o in enumerate(odo)]) if len(robot) else np.zeros(0, dtype=np.int64)
    return Rows(raw, sig, np.concatenate([dt, pad]), np.concatenate([tu, pad]), np.flatnonzero(sel), n_odo, robot, t0)
