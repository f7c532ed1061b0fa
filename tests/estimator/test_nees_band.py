"""The NEES band for a run's length (estimator.nees): the effective sample count from the NEES
series' autocorrelation, and the chi-square band it gives."""

from __future__ import annotations

import numpy as np

from fleetloc.estimator.metrics import evaluate
from fleetloc.estimator.nees import autocorrelation_time, chi2_band, effective_samples
from fleetloc.estimator.types import Trajectory


def test_the_autocorrelation_time_of_white_and_ar1_series() -> None:
    rng = np.random.default_rng(0)
    assert autocorrelation_time(rng.chisquare(3, 5000)) < 1.2
    x, e = np.zeros(40_000), rng.normal(size=40_000)
    for i in range(1, len(x)):
        x[i] = 0.9 * x[i - 1] + e[i]
    assert 16 < autocorrelation_time(x) < 23  # (1 + rho) / (1 - rho) = 19 for an AR(1)
    assert effective_samples([x, x[:20_000]]) < 60_000 / 15


def test_a_consistent_estimator_with_correlated_errors_falls_in_its_band() -> None:
    """200 runs of a consistent estimator whose errors are an AR(1) (rho 0.95) with the stated
    covariance: the band from the effective count holds most of the runs' mean NEES (85% here: with
    only ~10 effective samples in 400 the autocorrelation time read from one run is a little low),
    the band of independent samples a third of them."""
    rng = np.random.default_rng(1)
    n, rho, sigma = 400, 0.95, 0.1
    inside = naive = 0
    runs = 200
    for _ in range(runs):
        e = np.zeros((n, 3))
        w = rng.normal(size=(n, 3)) * sigma * np.sqrt(1 - rho ** 2)
        e[0] = rng.normal(size=3) * sigma
        for i in range(1, n):
            e[i] = rho * e[i - 1] + w[i]
        stamps = np.arange(n, dtype=np.int64) * 1_000_000_000
        truth = {"r": Trajectory(stamps, np.zeros((n, 3)))}
        est = {"r": Trajectory(stamps, e, np.tile(np.eye(3) * sigma ** 2, (n, 1, 1)))}
        m = evaluate(est, truth)
        lo, hi = m["nees_band_95"]
        inside += lo <= m["nees"] <= hi
        lo, hi = chi2_band(n)
        naive += lo <= m["nees"] <= hi
    assert inside / runs >= 0.8 and naive / runs < 0.5, (inside, naive)
