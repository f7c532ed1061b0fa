"""Innovation gate: the chi-square test of a new measurement against the graph's current estimate.

The EKF baseline (estimator.baselines.ekf_cl) refuses a measurement whose innovation y, with
covariance S = H P H^T + R, has d^2 = y^T S^-1 y above the chi-square quantile of its dimension. The
graph gets the same test before a measurement's factors go in, on the same terms:

    y  = measurement - prediction at the current estimate (the factor's error, whitened by R^-1/2)
    A  = R^-1/2 H, H the factor's Jacobian at the current estimate (gtsam's own linearisation)
    P  = joint covariance of the involved variables at the measurement stamp: their marginal
         blocks and, where given, the cross-covariance blocks between them (two robots tied by
         many measurements are strongly correlated: their relative pose is known far better than
         either pose, and leaving the cross blocks out would widen the gate many times)
    d^2 = b^T (I + A P A^T)^-1 b,  b = -whitened error

A variable without a known covariance (a pose not yet in iSAM2, a landmark) counts as exact.
The test also reports its spread, the largest eigenvalue of the whitened S: a gate of spread s only
refuses innovations beyond ~sqrt(s * quantile) measurement sigmas. The graph keeps the robust kernel
on what passed a wide gate (or was not tested) and takes what passed a tight one as Gaussian, as the
EKF does (GraphConfig.robust_verified).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import gtsam
import numpy as np

#: the EKF baseline's default gate (estimator.baselines.ekf_cl.DEFAULT_GATE_CHI2 imports it)
DEFAULT_GATE_CHI2 = 0.99999


Variable = tuple[gtsam.Pose2 | np.ndarray, np.ndarray | None]  # (current value, covariance or None)
#: (key_a, key_b) -> cross-covariance block E[d_a d_b^T] of two variables with a covariance
Cross = dict[tuple[int, int], np.ndarray]


@dataclass(frozen=True)
class GateTest:
    """One gate test: passed, d^2, its dimension, and the spread of S (Gate.test)."""

    passed: bool
    d2: float
    dim: int
    spread: float


class Gate:
    """d^2 test of factors at given values; `quantile` is a probability in (0, 1)."""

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

    def d2(self, factors: list[gtsam.NonlinearFactor], variables: dict[int, Variable],
           cross: Cross | None = None) -> tuple[float, int]:
        """(d^2, dimension) of the factors at the variables' values (see the module docstring)."""
        d2, dim, _ = self._innovation(factors, variables, cross)
        return d2, dim

    def passes(self, factors: list[gtsam.NonlinearFactor], variables: dict[int, Variable],
               cross: Cross | None = None) -> bool:
        return self.test(factors, variables, cross).passed

    def test(self, factors: list[gtsam.NonlinearFactor], variables: dict[int, Variable],
             cross: Cross | None = None) -> GateTest:
        """The test with its spread: the largest eigenvalue of the whitened S = I + A P A^T (1 when
        the poses are exact). A gate of spread s only refuses innovations beyond ~sqrt(s * limit)
        measurement sigmas, so a wide one lets misassociations through. `cross`: the cross-covariance
        blocks between variables (either order suffices); missing ones count as zero."""
        d2, dim, spread = self._innovation(factors, variables, cross)
        return GateTest(dim == 0 or d2 <= self.limit(dim), d2, dim, spread)

    def _innovation(self, factors: list[gtsam.NonlinearFactor], variables: dict[int, Variable],
                    cross: Cross | None = None) -> tuple[float, int, float]:
        values = gtsam.Values()
        for key, (v, _) in variables.items():
            if isinstance(v, gtsam.Pose2):
                values.insert(key, v)
            else:
                values.insert(key, np.asarray(v, dtype=float))
        total, dim, spread = 0.0, 0, 1.0
        for f in factors:
            a, b = f.linearize(values).jacobian()
            s = np.eye(len(b))
            col = 0
            blocks: list[tuple[int, np.ndarray]] = []  # (key, Jacobian block) of variables with a covariance
            for key in f.keys():
                v, p = variables[key]
                n = 3 if isinstance(v, gtsam.Pose2) else 2
                if p is not None:
                    block = a[:, col:col + n]
                    s += block @ p @ block.T
                    blocks.append((key, block))
                col += n
            if cross:
                for i, (ka, ba) in enumerate(blocks):
                    for kb, bb in blocks[i + 1:]:
                        c = cross.get((ka, kb))
                        if c is None and (c := cross.get((kb, ka))) is not None:
                            c = c.T
                        if c is not None:
                            t = ba @ c @ bb.T
                            s += t + t.T
            d2, top = _mahalanobis_and_top_eigenvalue(s, b)
            total += d2
            dim += len(b)
            spread = max(spread, top)
        return total, dim, spread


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


def _mahalanobis_and_top_eigenvalue(s: np.ndarray, b: np.ndarray) -> tuple[float, float]:
    """(b^T S^-1 b, largest eigenvalue of S) for a symmetric positive definite S; closed form for
    the 1x1 and 2x2 of a range, bearing or range-bearing (numpy's per-call cost dominates there)."""
    n = len(b)
    if n == 1:
        s00 = float(s[0, 0])
        return float(b[0]) ** 2 / s00, s00
    if n == 2:
        a, c, d = float(s[0, 0]), float(s[0, 1]), float(s[1, 1])
        x, y = float(b[0]), float(b[1])
        det = a * d - c * c
        half_tr = 0.5 * (a + d)
        top = half_tr + math.sqrt(max(half_tr * half_tr - det, 0.0))
        return (d * x * x - 2.0 * c * x * y + a * y * y) / det, top
    return float(b @ np.linalg.solve(s, b)), float(np.linalg.eigvalsh(s)[-1])
