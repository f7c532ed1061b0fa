"""On simulated teams with known calibration errors (calibration.sim_errors) the recovered
parameters lie within 2 standard errors of the truth (the 20-seed study is
calibration.sim_errors.recovery over range(20); here three short seeds)."""

from __future__ import annotations

import numpy as np

from fleetloc.tools.calibration.lag import lagged_rows_fast
from fleetloc.tools.calibration.sim_errors import recovery, within
from fleetloc.datasets.actuator import lagged_rows


def test_sim_recovery_within_two_standard_errors() -> None:
    rec = recovery([0, 1, 2], robots=3, duration_s=45.0, mode="landmarks")
    assert len(rec) >= 3 * 15
    assert within(rec, 2.0) >= 0.85
    forward = [r for r in rec if r.name.endswith(".forward")]
    assert max(abs(r.estimate - r.truth) for r in forward) < 0.03  # errors drawn up to 8 %


def test_vectorised_actuator_lag_equals_the_loop() -> None:
    rng = np.random.default_rng(0)
    stamps = np.cumsum(rng.integers(5_000_000, 40_000_000, 3000)).astype(np.int64)
    vw = np.repeat(rng.normal(0, 0.3, (300, 2)), 10, axis=0)
    for tau in (1e-4, 0.05, 0.2, 2.0):
        for y0 in (None, np.zeros(2)):
            assert np.allclose(lagged_rows_fast(stamps, vw, tau, y0), lagged_rows(stamps, vw, tau, y0), atol=1e-10)
