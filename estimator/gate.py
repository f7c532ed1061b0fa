"""Innovation gate: the chi-square test of a new measurement against the graph's current estimate.

The EKF baseline (estimator.baselines.ekf_cl) refuses a measurement whose innovation y, with
covariance S = H P H^T + R, has d^2 = y^T S^-1 y above the chi-square quantile of its dimension. The
graph gets the same test before a measurement's factors go in, on the same terms and from the same
closed-form models (estimator.measurement_model.linearize, which the EKF's update uses too):

    y  = measurement - prediction at the current estimate
    J  = the Jacobian on the involved variables, stacked: observer pose (3 columns), then the target
         robot's pose (3) or the landmark's position (2)
    P  = joint covariance of those variables at the measurement stamp: their marginal blocks and,
         where given, the cross-covariance block between them (two robots tied by many measurements
         are strongly correlated: their relative pose is known far better than either pose, and
         leaving the cross block out would widen the gate many times)
    S  = R + J P J^T,   d^2 = y^T S^-1 y

A variable without a known covariance (a pose not yet in iSAM2, a surveyed landmark) counts as exact.
The test also reports its spread, the largest eigenvalue of the whitened S (R^-1/2 S R^-1/2, i.e. of
R^-1 S): a gate of spread s only refuses innovations beyond ~sqrt(s * quantile) measurement sigmas.
The graph keeps the robust kernel on what passed a wide gate (or was not tested) and takes what
passed a tight one as Gaussian, as the EKF does (GraphConfig.robust_verified).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from fleetloc.estimator.measurement_model import Linearized

#: the EKF baseline's default gate (estimator.baselines.ekf_cl.DEFAULT_GATE_CHI2 imports it)
DEFAULT_GATE_CHI2 = 0.99999


@dataclass(frozen=True)
class GateTest:
    """One gate test: passed, d^2, its dimension, and the spread of S (Gate.test)."""

    passed: bool
    d2: float
    dim: int
    spread: float


class Gate:
    """d^2 test of a linearised measurement; `quantile` is a probability in (0, 1)."""

    def __init__(self, quantile: float = DEFAULT_GATE_CHI2) -> None:
        if not 0.0 < quantile < 1.0:
            raise ValueError(f"gate quantile {quantile!r}: a probability in (0, 1)")
        self.quantile = quantile
        self._limit: dict[int, float] = {}

    def limit(self, dim: int) -> float:
        """The chi-square quantile for `dim` degrees of freedom."""
        v = self._limit.get(dim)
        if v is None:
            v = self._limit[dim] = chi2_quantile(self.quantile, dim)
        return v

    def test(self, lin: Linearized, covs: Sequence[np.ndarray | None],
             cross: np.ndarray | None = None) -> GateTest:
        """The test of `lin` (module docstring). covs: the observer pose's 3x3 covariance and the
        target's (3x3 robot pose or 2x2 landmark), None for an exact one; cross: E[d_obs d_target^T]
        (3x3 or 3x2), None for none. A non-finite d^2 fails."""
        d2, spread = innovation_distance(lin, covs, cross)
        dim = len(lin.y)
        return GateTest(d2 <= self.limit(dim), d2, dim, spread)


def innovation_distance(lin: Linearized, covs: Sequence[np.ndarray | None],
                        cross: np.ndarray | None = None) -> tuple[float, float]:
    """(d^2 = y^T S^-1 y, largest eigenvalue of R^-1 S) with S = R + J P J^T (module docstring)."""
    if len(covs) != 2:
        raise ValueError(f"covs: expected (observer, target) covariances, got {len(covs)}")
    h = lin.H
    blocks = (h[:, :3], lin.H_landmark if lin.H_landmark is not None else h[:, 3:])
    s = lin.R.copy()
    for block, p in zip(blocks, covs):
        if p is not None:
            s += block @ p @ block.T
    if cross is not None:
        t = blocks[0] @ cross @ blocks[1].T
        s += t + t.T
    return _mahalanobis_and_spread(s, lin.R, lin.y)


def chi2_cdf(x: float, dim: int) -> float:
    """P(chi^2_dim <= x) for an integer dim >= 1, by the closed forms of the regularised incomplete
    gamma function at integer and half-integer shape (Abramowitz & Stegun 26.4.4-26.4.5):
    even dim: 1 - e^{-x/2} sum_{i < dim/2} (x/2)^i / i!;
    odd dim:  erf(sqrt(x/2)) - e^{-x/2} sum_{i = 1}^{(dim-1)/2} (x/2)^{i-1/2} / Gamma(i + 1/2)."""
    if x <= 0.0:
        return 0.0
    h = 0.5 * x
    if dim % 2 == 0:
        term, total = 1.0, 1.0
        for i in range(1, dim // 2):
            term *= h / i
            total += term
        return max(0.0, 1.0 - math.exp(-h) * total)
    term = math.sqrt(h) / math.gamma(1.5)  # i = 1: h^{1/2} / Gamma(3/2)
    total = 0.0
    for i in range(1, (dim - 1) // 2 + 1):
        total += term
        term *= h / (i + 0.5)
    return min(1.0, max(0.0, math.erf(math.sqrt(h)) - math.exp(-h) * total))


def chi2_quantile(p: float, dim: int) -> float:
    """The x with P(chi^2_dim <= x) = p, by bisection on chi2_cdf (to ~1e-12 relative). Written here
    instead of scipy.stats.chi2.ppf: scipy.stats costs the live server ~60 MB of memory."""
    if not 0.0 < p < 1.0 or dim < 1:
        raise ValueError(f"chi2_quantile({p!r}, {dim!r}): p in (0, 1) and dim >= 1")
    lo, hi = 0.0, max(1.0, 2.0 * dim)
    while chi2_cdf(hi, dim) < p:
        hi *= 2.0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if chi2_cdf(mid, dim) < p:
            lo = mid
        else:
            hi = mid
        if hi - lo <= 1e-12 * hi:
            break
    return 0.5 * (lo + hi)


def _mahalanobis_and_spread(s: np.ndarray, r: np.ndarray, y: np.ndarray) -> tuple[float, float]:
    """(y^T S^-1 y, largest eigenvalue of R^-1 S) for symmetric positive definite S and R (S = R + a
    PSD term, R validated positive definite by the observation, so S is never singular); closed form
    for the 1x1 and 2x2 of a range, bearing or range-bearing (numpy's per-call cost dominates there):
    the eigenvalues of R^-1 S solve l^2 - tr(R^-1 S) l + det S / det R = 0."""
    n = len(y)
    if n == 1:
        s00 = float(s[0, 0])
        return float(y[0]) ** 2 / s00, s00 / float(r[0, 0])
    if n == 2:
        a, c, d = float(s[0, 0]), float(s[0, 1]), float(s[1, 1])
        ra, rc, rd = float(r[0, 0]), float(r[0, 1]), float(r[1, 1])
        x, z = float(y[0]), float(y[1])
        det, r_det = a * d - c * c, ra * rd - rc * rc
        half_tr = 0.5 * (rd * a - 2.0 * rc * c + ra * d) / r_det
        top = half_tr + math.sqrt(max(half_tr * half_tr - det / r_det, 0.0))
        return (d * x * x - 2.0 * c * x * z + a * z * z) / det, top
    return float(y @ np.linalg.solve(s, y)), float(np.linalg.eigvals(np.linalg.solve(r, s)).real.max())
