"""Dead reckoning of one robot's odometry under calibration parameters, at any stamps.

Each row k of an OdometryStream is a constant raw body twist u_k over dt_k. The calibration maps a
row to its calibrated increment D_k:

* "twist" (MRCLAM's commanded twist, a simulated team): the calibrated twist is
  (f u_x, f u_y, g u_w + b m_k) with f the distance scale `forward`, g the `turn` scale, b the
  turn-rate bias [rad/s] while commanded to move (m_k the share of the row it was) and
  D_k = Exp(dt_k * twist): an exact arc, as datasets.mrclam_odometry_fit.commanded_poses integrates.
* "mount" (TIERS): the raw increment Exp(dt_k u_k) = (p, dtheta) becomes the motion of the mocap
  body, theta' = s_t dtheta, p' = s p + (R(theta') - I) m (datasets.tiers_noise.OdometryNoise with
  zero mount yaw: that yaw turns every displacement by one body-fixed angle, which a free start
  heading absorbs exactly, so only the given start of the reference robot could see it).

The poses at row boundaries are the running composition P_{k+1} = P_k D_k from the identity (the
heading is kept unwrapped); a stamp inside row k is P_k Exp(s/dt_k Log D_k). Units: m, rad, s.
"""

from __future__ import annotations

import numpy as np

from fleetloc.tools.calibration.problem import OdometryStream
from fleetloc.estimator.metrics import se2_exp, se2_log


def calibrated_increments(odo: OdometryStream, model: str, terms: np.ndarray, lag_s: float = 0.0) -> np.ndarray:
    """(N, 3) tangent vectors Log D_k of the calibrated rows (module docstring); `terms` in the order
    of problem.ODOMETRY_TERMS[model]; `lag_s` the actuator lag of a commanded twist (OdometryStream.rows)."""
    dt = odo.dt_s
    u, moving = odo.rows(lag_s)
    if model == "twist":
        f, g, b = terms
        return np.c_[f * u[:, 0] * dt, f * u[:, 1] * dt, (g * u[:, 2] + b * moving) * dt]
    s, st, mx, my = terms
    raw = se2_exp(u * dt[:, None])
    th = st * u[:, 2] * dt
    c, sn = np.cos(th), np.sin(th)
    px = s * raw[:, 0] + (c - 1) * mx - sn * my
    py = s * raw[:, 1] + sn * mx + (c - 1) * my
    return se2_log(np.c_[px, py, th])


def boundary_poses(xi: np.ndarray) -> np.ndarray:
    """(N+1, 3) poses at the row boundaries, P_0 = identity, P_{k+1} = P_k Exp(xi_k); heading unwrapped."""
    d = se2_exp(xi)
    th = np.concatenate([[0.0], np.cumsum(xi[:, 2])])
    c, s = np.cos(th[:-1]), np.sin(th[:-1])
    xy = np.vstack([[0.0, 0.0], np.cumsum(np.c_[c * d[:, 0] - s * d[:, 1], s * d[:, 0] + c * d[:, 1]], axis=0)])
    return np.c_[xy, th]


class DeadReckoning:
    """A robot's calibrated dead reckoning: `at(stamps_ns)` -> (M, 3) poses in its odometry frame
    (stamps clipped to the odometry's span)."""

    def __init__(self, odo: OdometryStream, model: str, terms: np.ndarray, lag_s: float = 0.0) -> None:
        self.stamps_ns = odo.stamps_ns
        self.xi = calibrated_increments(odo, model, np.asarray(terms, dtype=float), lag_s)
        self.poses = boundary_poses(self.xi)
        self._dt = odo.dt_s

    def at(self, stamps_ns: np.ndarray) -> np.ndarray:
        q = np.clip(np.asarray(stamps_ns, dtype=np.int64), self.stamps_ns[0], self.stamps_ns[-1])
        i = np.clip(np.searchsorted(self.stamps_ns, q, side="right") - 1, 0, len(self.xi) - 1)
        frac = (q - self.stamps_ns[i]).astype(float) * 1e-9 / np.maximum(self._dt[i], 1e-12)
        d = se2_exp(self.xi[i] * frac[:, None])
        p = self.poses[i]
        c, s = np.cos(p[:, 2]), np.sin(p[:, 2])
        return np.c_[p[:, 0] + c * d[:, 0] - s * d[:, 1], p[:, 1] + s * d[:, 0] + c * d[:, 1], p[:, 2] + d[:, 2]]

    def turned(self, a_ns: np.ndarray, b_ns: np.ndarray) -> np.ndarray:
        """The angle turned in absolute value, int |omega| dt [rad], over each [a, b]."""
        cum = np.concatenate([[0.0], np.cumsum(np.abs(self.xi[:, 2]))])

        def at(q: np.ndarray) -> np.ndarray:
            q = np.clip(np.asarray(q, dtype=np.int64), self.stamps_ns[0], self.stamps_ns[-1])
            i = np.clip(np.searchsorted(self.stamps_ns, q, side="right") - 1, 0, len(self.xi) - 1)
            frac = (q - self.stamps_ns[i]).astype(float) * 1e-9 / np.maximum(self._dt[i], 1e-12)
            return cum[i] + np.abs(self.xi[i, 2]) * frac

        return at(b_ns) - at(a_ns)


def relative(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a^-1 b for rows of poses, heading difference not wrapped (a turn of 3.3 rad stays 3.3)."""
    c, s = np.cos(a[:, 2]), np.sin(a[:, 2])
    d = b[:, :2] - a[:, :2]
    return np.c_[c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], b[:, 2] - a[:, 2]]


def compose(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a b for rows of poses, headings added unwrapped."""
    c, s = np.cos(a[:, 2]), np.sin(a[:, 2])
    return np.c_[a[:, 0] + c * b[:, 0] - s * b[:, 1], a[:, 1] + s * b[:, 0] + c * b[:, 1], a[:, 2] + b[:, 2]]
