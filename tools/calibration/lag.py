"""datasets.actuator's first-order lag, vectorised: the calibration re-evaluates it at every change
of the lag's time constant (a parameter of the solve), where the row-by-row loop costs ~0.4 s a robot.

Over row k (duration dt_k, command u_k) the actual twist y follows y_{k+1} = a_k y_k + (1 - a_k) u_k
with a_k = e^(-dt_k / tau) (datasets.actuator's closed form). The recurrence is solved in chunks:
with L_k = sum_{j<k} log a_j from the chunk's first row s, y_k = e^(L_k) (y_s + sum_{j=s}^{k-1}
(1 - a_j) u_j e^(-L_{j+1})), exact while e^(-L) stays finite, so a chunk ends before -L reaches
CHUNK_DECAY. The row averages are then datasets.actuator.lagged_rows': (int over the row) / dt_k with
int = u_k dt_k + (y_k - u_k) tau (1 - a_k). A test holds both equal.
"""

from __future__ import annotations

import numpy as np

CHUNK_DECAY = 600.0


def lagged_rows_fast(stamps_ns: np.ndarray, vw: np.ndarray, tau_s: float, y0: np.ndarray | None = None) -> np.ndarray:
    """datasets.actuator.lagged_rows, vectorised (module docstring)."""
    u = np.asarray(vw, dtype=float)
    if tau_s <= 0.0 or len(u) < 2:
        return u.copy()
    dt = np.diff((np.asarray(stamps_ns, dtype=np.int64) - int(stamps_ns[0])) * 1e-9)
    la = np.maximum(-dt / tau_s, -0.5 * CHUNK_DECAY)  # log a_k; a row of many tau forgets y (a ~ 0) either way
    a = np.exp(la)
    b = (1.0 - a)[:, None] * u[:-1]
    n = len(dt)
    y = np.empty((n + 1, u.shape[1]))
    y[0] = u[0] if y0 is None else y0
    cum = np.concatenate([[0.0], np.cumsum(-la)])
    s = 0
    while s < n:
        e = int(np.searchsorted(cum, cum[s] + CHUNK_DECAY, side="right")) - 1
        e = min(max(e, s + 1), n)
        big_l = -(cum[s:e + 1] - cum[s])  # L_k for k = s..e
        inc = b[s:e] * np.exp(-big_l[1:])[:, None]
        acc = np.vstack([np.zeros((1, u.shape[1])), np.cumsum(inc, axis=0)])
        y[s:e + 1] = np.exp(big_l)[:, None] * (y[s] + acc)
        s = e
    integral = u[:-1] * dt[:, None] + (y[:-1] - u[:-1]) * tau_s * (1.0 - a)[:, None]
    out = u.copy()
    ok = dt > 0
    out[:-1][ok] = integral[ok] / dt[ok, None]
    return out
