"""The 95% band of a run's mean NEES: what a consistent estimator's mean NEES per DOF falls in over a
run of this length, given that its errors at consecutive stamps are correlated.

A consistent estimator's NEES at one stamp, e^T P^-1 e, is chi-square with d = 3 DOF, so the mean
per DOF of K *independent* samples lies in [chi2.ppf(0.025, K d) / (K d), chi2.ppf(0.975, K d) / (K d)].
A pose error persists between corrections, so consecutive samples of one robot are far from
independent; K is therefore the *effective* sample count

    K = sum over robots of n_r / tau_r,    tau_r = 1 + 2 sum_{k=1..M} rho_r(k)

with rho_r(k) the sample autocorrelation at lag k of robot r's NEES series (in stamp order) and M
Sokal's automatic window (the smallest M >= WINDOW_C * tau_r(M)), the integrated autocorrelation
time of Markov-chain error analysis: the variance of a mean of n correlated samples is tau / n
times that of one. Robots are taken as independent of each other (their errors are correlated
through shared measurements too, so the band is, if anything, still narrower than the truth).
"""

from __future__ import annotations

import numpy as np

#: Sokal's window constant: sum the autocorrelation up to lag M >= WINDOW_C * tau (5 is his choice)
WINDOW_C = 5.0
DOF = 3


def autocorrelation_time(x: np.ndarray) -> float:
    """tau = 1 + 2 sum_{k=1..M} rho(k) of the series `x` (module docstring); 1 for fewer than 3 samples
    or a constant series."""
    x = np.asarray(x, dtype=float)
    n = len(x)
    if n < 3:
        return 1.0
    d = x - x.mean()
    var = float(d @ d)
    if var <= 0:
        return 1.0
    f = np.fft.rfft(d, 2 * n)  # zero-padded: the linear (not circular) autocorrelation
    acf = np.fft.irfft(f * np.conj(f))[:n] / var
    tau = 1.0
    for m in range(1, n):
        tau += 2.0 * acf[m]
        if m >= WINDOW_C * tau:
            break
    return float(min(max(tau, 1.0), n))


def effective_samples(series: list[np.ndarray]) -> float:
    """K = sum of n_r / tau_r over the robots' NEES series (module docstring)."""
    return float(sum(len(s) / autocorrelation_time(s) for s in series if len(s)))


def chi2_band(k: float, dof: int = DOF, level: float = 0.95) -> tuple[float, float]:
    """The central `level` interval of the mean NEES per DOF of k independent samples of `dof` DOF:
    chi-square with k dof degrees of freedom over k dof (k may be fractional: an effective count)."""
    from scipy.stats import chi2

    kd = max(k, 1.0) * dof
    tail = (1.0 - level) / 2.0
    return float(chi2.ppf(tail, kd) / kd), float(chi2.ppf(1.0 - tail, kd) / kd)


def nees_band(series: list[np.ndarray]) -> tuple[tuple[float, float], float] | None:
    """(the 95% band of the mean NEES per DOF, the effective sample count) of the robots' NEES
    series; None without any sample."""
    if not any(len(s) for s in series):
        return None
    k = effective_samples(series)
    return chi2_band(k), k
