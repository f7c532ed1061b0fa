"""datasets.actuator: the first-order lag between commanded and actual twist, against a fine numerical
integration of dy/dt = (u - y) / tau and the closed form of a step response."""

from __future__ import annotations

import math

import numpy as np
import pytest

from fleetloc.datasets.actuator import check_tau, interval_average, lag_integral, lagged_rows

NS = 10**9


def _euler(stamps_s: np.ndarray, u: np.ndarray, tau: float, query_s: np.ndarray, dt: float = 1e-5,
           y0: np.ndarray | None = None) -> np.ndarray:
    """Reference: y and its integral by explicit Euler with a tiny step (y(t_0) = y0, default u_0)."""
    t = np.arange(stamps_s[0], query_s.max() + dt, dt)
    k = np.clip(np.searchsorted(stamps_s, t, side="right") - 1, 0, len(stamps_s) - 1)
    y = np.empty((len(t), u.shape[1]))
    y[0] = u[0] if y0 is None else y0
    for i in range(1, len(t)):
        y[i] = y[i - 1] + dt * (u[k[i - 1]] - y[i - 1]) / tau
    cum = np.vstack([np.zeros(u.shape[1]), np.cumsum(y[:-1] * dt, axis=0)])
    return np.array([np.interp(q, t, cum[:, j]) for q in query_s for j in range(u.shape[1])]).reshape(len(query_s), -1)


def test_step_response_closed_form():
    # at rest, then v = 1 m/s from t = 1 s: y = 1 - exp(-(t-1)/tau), integral s - tau (1 - exp(-s/tau))
    stamps = np.array([0, 1, 3], dtype=np.int64) * NS
    vw = np.array([[0.0, 0.0], [1.0, 0.5], [1.0, 0.5]])
    tau = 0.2
    q = np.array([1.0, 1.1, 1.5, 2.9])
    got = lag_integral(stamps, vw, tau, (q * NS).astype(np.int64))
    s = q - 1.0
    want = s - tau * (1 - np.exp(-s / tau))
    np.testing.assert_allclose(got[:, 0], want, atol=1e-12)
    np.testing.assert_allclose(got[:, 1], 0.5 * want, atol=1e-12)


def test_matches_numerical_integration_of_irregular_commands():
    rng = np.random.default_rng(0)
    stamps_s = np.cumsum(np.r_[0.0, rng.uniform(0.01, 0.4, 30)])
    u = rng.normal(0, 0.3, (31, 2))
    q = np.sort(rng.uniform(0, stamps_s[-1], 12))
    got = lag_integral((stamps_s * NS).astype(np.int64), u, 0.15, (q * NS).astype(np.int64))
    np.testing.assert_allclose(got, _euler(stamps_s, u, 0.15, q), atol=2e-5)


def test_start_state_at_rest_or_moving():
    # a stream whose first row is already v = 1 m/s: from rest (y0 = 0) it is the step response of
    # test_step_response_closed_form; with y0 = None the robot already moves as commanded
    stamps = np.array([0, 2], dtype=np.int64) * NS
    vw = np.array([[1.0, 0.5], [1.0, 0.5]])
    q = np.array([0.1, 0.5, 1.9])
    qn = (q * NS).astype(np.int64)
    step = q - 0.2 * (1 - np.exp(-q / 0.2))
    rest = lag_integral(stamps, vw, 0.2, qn, np.zeros(2))
    np.testing.assert_allclose(rest, np.c_[step, 0.5 * step], atol=1e-12)
    np.testing.assert_allclose(lag_integral(stamps, vw, 0.2, qn), np.c_[q, 0.5 * q], atol=1e-12)
    # any start state, irregular commands: the numerical integration from that state
    rng = np.random.default_rng(1)
    stamps_s = np.cumsum(np.r_[0.0, rng.uniform(0.01, 0.4, 20)])
    u = rng.normal(0, 0.3, (21, 2))
    y0 = np.array([-0.2, 0.4])
    qs = np.sort(rng.uniform(0, stamps_s[-1], 8))
    got = lag_integral((stamps_s * NS).astype(np.int64), u, 0.15, (qs * NS).astype(np.int64), y0)
    np.testing.assert_allclose(got, _euler(stamps_s, u, 0.15, qs, y0=y0), atol=2e-5)
    # the averages and rows take the state too
    rows = lagged_rows(stamps, vw, 0.2, np.zeros(2))
    np.testing.assert_allclose(rows[0] * 2.0, lag_integral(stamps, vw, 0.2, stamps[1:], np.zeros(2))[0], atol=1e-12)
    avg = interval_average(stamps, vw, 0.2, np.array([0]), np.array([NS // 2]), np.zeros(2))
    np.testing.assert_allclose(avg[0] * 0.5, rest[1], atol=1e-12)


def test_no_lag_is_the_commands_and_averages_compose():
    stamps = np.array([0, 10, 25, 70, 100], dtype=np.int64) * NS // 100
    vw = np.array([[0.1, 0.0], [0.3, -0.2], [0.0, 0.4], [0.2, 0.1], [0.2, 0.1]])
    np.testing.assert_array_equal(lagged_rows(stamps, vw, 0.0), vw)
    avg0 = interval_average(stamps, vw, 0.0, stamps[:-1], stamps[1:])
    np.testing.assert_allclose(avg0, vw[:-1], atol=1e-12)
    # with lag: the rows' averages reproduce the lagged integral at every row stamp, and the average
    # over [a, c] is the duration-weighted mean of those over [a, b] and [b, c]
    rows = lagged_rows(stamps, vw, 0.2)
    dt = np.diff(stamps) * 1e-9
    np.testing.assert_allclose(np.cumsum(rows[:-1] * dt[:, None], axis=0),
                               lag_integral(stamps, vw, 0.2, stamps[1:]), atol=1e-12)
    a, b, c = stamps[0], stamps[2] + 37 * NS // 1000, stamps[4]
    whole, left, right = interval_average(stamps, vw, 0.2, np.array([a, a, b]), np.array([c, b, c]))
    np.testing.assert_allclose(whole, (left * (b - a) + right * (c - b)) / (c - a), atol=1e-12)
    assert not np.allclose(rows[:-1], vw[:-1])  # the lag does change the commands


def test_bad_tau_is_refused():
    assert check_tau(0.2) == 0.2
    for bad in (-0.1, math.nan, math.inf):
        with pytest.raises(ValueError, match="actuator lag tau"):
            check_tau(bad)
