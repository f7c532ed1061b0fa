"""First-order actuator lag between a commanded twist and the motion it produces.

MRCLAM's odometry is the *commanded* (v, w), not a measurement of the wheels. The robots follow a
command with a lag: a controller that toggles w between +0.19 and -0.32 rad/s every second (robot1,
DS6, t = 257-268 s) turns the robot by about 2 deg, where integrating the commands says 45 deg. The
model is the first-order low-pass of time constant tau [s] (the wheel-speed loop),

    dy/dt = (u(t) - y(t)) / tau,

with u the piecewise-constant command (row k holds over [t_k, t_{k+1}]) and y the twist the robot
actually has. The state at the first row, y(t_0) = y_0, is the `y0` argument: None takes y_0 = u_0 (the
log begins while the robot already follows its first command), zeros a robot at rest when its
command stream begins (three of MRCLAM DS6's five, mrclam_odometry_fit.identify_start_states: robot1's first turn
integrated from y_0 = u_0 runs 4.7-5.3 deg ahead of the truth over its first 1.5 s, from rest within
1.5 deg). Over a row, with s = t - t_k and y_k = y(t_k),

    y(t_k + s) = u_k + (y_k - u_k) e^(-s/tau),
    int_{t_k}^{t_k + s} y = u_k s + (y_k - u_k) tau (1 - e^(-s/tau)),

so the integral of y at any stamp is exact in closed form (`lag_integral`), and the average twist
over an interval is a difference of two integrals. tau = 0 is no lag (y = u).
"""

from __future__ import annotations

import math

import numpy as np


def _row_starts(stamps_ns: np.ndarray, u: np.ndarray, tau_s: float,
                y0: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(t [s from the first stamp], y at each row start (N, 2), integral of y up to each row start (N, 2))."""
    t = (np.asarray(stamps_ns, dtype=np.int64) - int(stamps_ns[0])) * 1e-9
    n = len(t)
    y = np.empty((n, 2))
    cum = np.zeros((n, 2))
    y[0] = u[0] if y0 is None else y0
    decay = np.exp(-np.diff(t) / tau_s)
    for k in range(n - 1):  # sequential by nature (the state carries over); ~60k rows per robot
        d = y[k] - u[k]
        y[k + 1] = u[k] + d * decay[k]
        cum[k + 1] = cum[k] + u[k] * (t[k + 1] - t[k]) + d * tau_s * (1.0 - decay[k])
    return t, y, cum


def lag_integral(stamps_ns: np.ndarray, vw: np.ndarray, tau_s: float, query_ns: np.ndarray,
                 y0: np.ndarray | None = None) -> np.ndarray:
    """int_{t_0}^{q} y dt for each query stamp q in [t_0, t_last]: (M, 2) rows [m, rad]; y0: the actual
    (v [m/s], w [rad/s]) at the first row (None: its command; see the module docstring)."""
    u = np.asarray(vw, dtype=float)[:, :2]
    q_rel = (np.asarray(query_ns, dtype=np.int64) - int(stamps_ns[0])) * 1e-9
    if tau_s <= 0.0:
        t = (np.asarray(stamps_ns, dtype=np.int64) - int(stamps_ns[0])) * 1e-9
        cum = np.vstack([[0.0, 0.0], np.cumsum(u[:-1] * np.diff(t)[:, None], axis=0)])
        i = np.clip(np.searchsorted(t, q_rel, side="right") - 1, 0, len(t) - 1)
        return cum[i] + u[i] * (q_rel - t[i])[:, None]
    t, y, cum = _row_starts(stamps_ns, u, tau_s, None if y0 is None else np.asarray(y0, dtype=float))
    i = np.clip(np.searchsorted(t, q_rel, side="right") - 1, 0, len(t) - 1)
    s = (q_rel - t[i])[:, None]
    return cum[i] + u[i] * s + (y[i] - u[i]) * tau_s * (1.0 - np.exp(-s / tau_s))


def lagged_rows(stamps_ns: np.ndarray, vw: np.ndarray, tau_s: float, y0: np.ndarray | None = None) -> np.ndarray:
    """Each row's command replaced by the average actual twist over [t_k, t_{k+1}] (the last row, which
    has no interval, keeps its command): integrating these piecewise-constant rows moves the robot by
    the lagged twist's exact integral at every row stamp."""
    u = np.asarray(vw, dtype=float)
    if tau_s <= 0.0 or len(u) < 2:
        return u.copy()
    cum = lag_integral(stamps_ns, u, tau_s, stamps_ns, y0)
    dt = np.diff((np.asarray(stamps_ns, dtype=np.int64) - int(stamps_ns[0])) * 1e-9)
    out = u.copy()
    ok = dt > 0
    out[:-1][ok] = np.diff(cum, axis=0)[ok] / dt[ok, None]
    return out


def interval_average(stamps_ns: np.ndarray, vw: np.ndarray, tau_s: float,
                     starts_ns: np.ndarray, ends_ns: np.ndarray, y0: np.ndarray | None = None) -> np.ndarray:
    """The average actual twist (v, w) over each [start, end] (stamps within the rows' span)."""
    both = np.concatenate([np.asarray(starts_ns, dtype=np.int64), np.asarray(ends_ns, dtype=np.int64)])
    cum = lag_integral(stamps_ns, vw, tau_s, both, y0)
    n = len(starts_ns)
    dt = (np.asarray(ends_ns, dtype=np.int64) - np.asarray(starts_ns, dtype=np.int64)) * 1e-9
    return (cum[n:] - cum[:n]) / np.maximum(dt, 1e-12)[:, None]


def check_tau(tau_s: float) -> float:
    """The time constant as a float, refused when negative or not finite."""
    tau = float(tau_s)
    if not math.isfinite(tau) or tau < 0:
        raise ValueError(f"actuator lag tau must be finite and >= 0 s, got {tau_s!r}")
    return tau
