"""Track.integrate against the plain sequential composition of factors.odometry.compose."""

from __future__ import annotations

import numpy as np
import pytest

from fleetloc.estimator.track import IDENTITY, Track
from fleetloc.factors import Odometry
from fleetloc.factors.base import diag
from fleetloc.factors.odometry import compose, exp_xyt


def _sequential(pieces):
    pose, cov = IDENTITY, np.zeros((3, 3))
    for dt, rate, cov_rate in pieces:
        pose, cov = compose(pose, cov, exp_xyt(np.asarray(rate) * dt), np.asarray(cov_rate) * dt)
    return pose, cov


@pytest.fixture
def track():
    rng = np.random.default_rng(0)
    tr = Track("r")
    t = 0
    for k in range(40):
        dt = int(rng.integers(20, 300)) * 1_000_000
        if k == 20:
            t += 150_000_000  # a gap
        psd = diag(*rng.uniform(0.005, 0.05, 3))
        assert tr.add(Odometry(robot="r", stamp_ns=t + dt, start_ns=t, twist=tuple(rng.uniform(-0.5, 0.5, 3)),
                               twist_psd_3x3=psd))
        t += dt
    return tr


def test_integrate_equals_sequential_composition(track):
    rng = np.random.default_rng(1)
    for _ in range(50):
        t0, t1 = sorted(int(x) for x in rng.integers(0, track.ends[-1] + 500_000_000, 2))
        pose, cov = track.integrate(t0, t1)
        # the same pieces, composed one by one
        pieces, t = [], t0
        for s, e, rate, cr in zip(track.starts, track.ends, track.rates, track.cov_rates):
            if e <= t0 or t >= t1:
                continue
            if t < s:
                stop = min(s, t1)
                pieces.append(((stop - t) * 1e-9, (0.0, 0.0, 0.0), cr))
                t = stop
                if t >= t1:
                    break
            stop = min(e, t1)
            pieces.append(((stop - t) * 1e-9, rate, cr))
            t = stop
        if t < t1:
            pieces.append(((t1 - t) * 1e-9, track.rates[-1], track.cov_rates[-1]))
        want_pose, want_cov = _sequential(pieces)
        assert np.allclose(pose, want_pose, atol=1e-12)
        assert np.allclose(cov, want_cov, atol=1e-14)


def test_integrate_splits_exactly_at_boundaries_and_to_first_order_inside(track):
    """[a, c] equals [a, b] then [b, c]: exactly when b is an interval boundary; inside an interval the
    pose is still exact and the covariance agrees to first order (a piece is not transported within
    itself). The graph's node set does not depend on arrival order, so either way in-order and
    out-of-order runs integrate the same pieces."""
    a, c = 10_000_000, track.ends[-1]
    for b, rtol in ((track.ends[17], 1e-12), (track.ends[17] + 7_000_000, 2e-3)):
        whole = track.integrate(a, c)
        first, second = track.integrate(a, b), track.integrate(b, c)
        pose, cov = compose(first[0], first[1], second[0], second[1])
        assert np.allclose(pose, whole[0], atol=1e-12)
        assert np.allclose(cov, whole[1], rtol=rtol, atol=1e-15)


def test_overlapping_interval_is_refused(track):
    s, e = track.starts[5], track.ends[5]
    assert not track.add(Odometry(robot="r", stamp_ns=e, start_ns=s, twist=(0.0, 0.0, 0.0),
                                  twist_psd_3x3=diag(0.1, 0.1, 0.1)))
    assert track.overlaps == 1 and track.gaps == 1


@pytest.mark.parametrize("delta", [(0.3, -0.2, 0.4), (1.0, 0.5, -2.9), (0.0, 0.0, 3.17), (0.2, 0.1, 3.3),
                                   (0.2, -0.4, -4.0), (0.5, 0.0, 0.0)])
def test_log_xyt_inverts_exp_with_the_turn_as_given(delta):
    import gtsam

    from fleetloc.factors.odometry import log_xyt

    xi = log_xyt(*delta)
    assert np.allclose(exp_xyt(np.asarray(xi)), delta) and xi[2] == delta[2]
    if abs(delta[2]) <= np.pi:
        assert np.allclose(xi, gtsam.Pose2.Logmap(gtsam.Pose2(*delta)))


def test_a_delta_pose_beyond_half_a_turn_is_interpolated_the_way_the_robot_turned():
    """A 3.17 rad turn in place sent as a delta pose: halfway through, the heading is +1.585 rad, not
    the -1.556 rad of the wrapped (short way round) increment."""
    tr = Track("r")
    assert tr.add(Odometry(robot="r", stamp_ns=2_000_000_000, start_ns=0, delta_xyt=(0.0, 0.0, 3.17),
                           delta_cov_3x3=diag(1e-4, 1e-4, 1e-4)))
    (_, _, th), _ = tr.integrate(0, 1_000_000_000)
    assert np.isclose(th, 1.585)


def _two_intervals(gap_ns: int, **gap_model) -> Track:
    """1 s at 0.5 m/s, a gap of gap_ns standing still or unknown, 1 s more."""
    tr = Track("r", **gap_model)
    psd = diag(1e-2, 1e-2, 1e-2)  # sigmas [per sqrt(s)]: variance rate 1e-4
    tr.add(Odometry(robot="r", stamp_ns=1_000_000_000, start_ns=0, twist=(0.5, 0.0, 0.0), twist_psd_3x3=psd))
    start = 1_000_000_000 + gap_ns
    tr.add(Odometry(robot="r", stamp_ns=start + 1_000_000_000, start_ns=start, twist=(0.5, 0.0, 0.0),
                    twist_psd_3x3=psd))
    return tr


def test_a_long_gap_is_unknown_motion_a_short_one_standing_still():
    """Gap model (GraphConfig.gap_still_s): a gap longer than gap_still_ns adds gap_cov_rate * duration
    (split anywhere, the pieces add up to the same); a shorter one is standing still at the next
    interval's rate; without a gap_cov_rate every gap stands still."""
    rate = np.diag([0.09, 0.09, 0.04])
    model = dict(gap_still_ns=1_000_000_000, gap_cov_rate=rate)
    long_gap, still = _two_intervals(4_000_000_000, **model), _two_intervals(4_000_000_000)
    _, cov_long = long_gap.integrate(1_000_000_000, 5_000_000_000)
    _, cov_still = still.integrate(1_000_000_000, 5_000_000_000)
    assert np.allclose(cov_long, rate * 4.0) and np.allclose(cov_still, np.eye(3) * 1e-4 * 4.0)
    (_, c1), (_, c2) = long_gap.integrate(1_000_000_000, 2_500_000_000), long_gap.integrate(2_500_000_000, 5_000_000_000)
    assert np.allclose(c1 + c2, cov_long)  # no motion in the gap: no adjoint rotation between the halves
    short = _two_intervals(500_000_000, **model)
    assert np.allclose(short.integrate(1_000_000_000, 1_500_000_000)[1], np.eye(3) * 1e-4 * 0.5)
    pose, _ = long_gap.integrate(0, 6_000_000_000)
    assert np.allclose(pose, (1.0, 0.0, 0.0))  # the gap adds no motion, only uncertainty


def test_resumed_integrations_equal_fresh_ones_exactly(track):
    """Track.integrate resumes from the last integration with the same start: the result must be
    bit for bit a fresh integration's, also after odometry arrives before the resumed part."""
    rng = np.random.default_rng(5)
    starts = [int(x) for x in rng.integers(0, track.ends[-1], 3)]
    for _ in range(200):
        t0 = starts[int(rng.integers(0, 3))]
        t1 = t0 + int(rng.integers(0, 3_000_000_000))
        pose, cov = track.integrate(t0, t1)
        fresh = Track("r", starts=list(track.starts), ends=list(track.ends), rates=list(track.rates),
                      cov_rates=list(track.cov_rates))
        pose_f, cov_f = fresh.integrate(t0, t1)
        assert pose == pose_f and np.array_equal(cov, cov_f)
    assert track._memo
    # odometry filling a gap before a remembered boundary drops it: the next result is fresh again
    psd = diag(0.01, 0.01, 0.01)
    gappy = Track("r")
    for a, b in ((0, 1), (3, 4)):
        gappy.add(Odometry(robot="r", stamp_ns=b * 10**9, start_ns=a * 10**9, twist=(0.2, 0.0, 0.1), twist_psd_3x3=psd))
    before = gappy.integrate(0, 3_500_000_000)
    gappy.add(Odometry(robot="r", stamp_ns=2 * 10**9, start_ns=10**9, twist=(0.5, 0.0, 0.0), twist_psd_3x3=psd))
    fresh = Track("r", starts=list(gappy.starts), ends=list(gappy.ends), rates=list(gappy.rates),
                  cov_rates=list(gappy.cov_rates))
    pose, cov = gappy.integrate(0, 3_600_000_000)
    pose_f, cov_f = fresh.integrate(0, 3_600_000_000)
    assert pose == pose_f and np.array_equal(cov, cov_f) and pose[0] > before[0][0] + 0.4
