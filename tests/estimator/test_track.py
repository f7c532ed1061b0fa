"""Track.integrate against the plain sequential composition of factors.odometry.compose."""

from __future__ import annotations

import numpy as np
import pytest

from fleetloc.estimator.track import BLOCK, IDENTITY, Track
from fleetloc.factors import Odometry
from fleetloc.factors.base import diag
from fleetloc.factors.odometry import compose, exp_xyt


def _mat(c):
    """A Track covariance rate (Sym3) as a 3x3 matrix."""
    a, b, d, e, f, g = c
    return np.array([[a, b, d], [b, e, f], [d, f, g]])


def _sequential(pieces):
    pose, cov = IDENTITY, np.zeros((3, 3))
    for dt, rate, cov_rate in pieces:
        pose, cov = compose(pose, cov, exp_xyt(np.asarray(rate) * dt), _mat(cov_rate) * dt)
    return pose, cov


def _pieces(track, t0, t1):
    """The pieces of [t0, t1] one by one: the partial or whole intervals, the gaps (the interval before
    held, or unknown motion at track.gap_cov_rate when longer than track.gap_still_ns), the
    extrapolation with the last twist."""
    pieces, t, prev = [], t0, None
    for s, e, rate, cr in zip(track.starts, track.ends, track.rates, track.cov_rates):
        long_gap = prev is not None and s - prev[0] > track.gap_still_ns and track.gap_cov_rate is not None
        gap = ((0.0, 0.0, 0.0), track.gap_cov_rate) if long_gap else (prev[1], prev[2]) if prev else None
        prev = (e, rate, cr)
        if e <= t0 or t >= t1:
            continue
        if t < s:
            stop = min(s, t1)
            pieces.append(((stop - t) * 1e-9, *gap))
            t = stop
            if t >= t1:
                break
        stop = min(e, t1)
        pieces.append(((stop - t) * 1e-9, rate, cr))
        t = stop
    if t < t1:
        pieces.append(((t1 - t) * 1e-9, track.rates[-1], track.cov_rates[-1]))
    return pieces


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
        want_pose, want_cov = _sequential(_pieces(track, t0, t1))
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


def test_a_long_gap_is_unknown_motion_a_short_one_continues_the_interval_before():
    """Gap model (GraphConfig.gap_still_s): a gap longer than gap_still_ns adds gap_cov_rate * duration
    and no motion (split anywhere, the pieces add up to the same); a shorter one holds the twist and
    covariance rate of the interval before it; without a gap_cov_rate every gap does. The two gaps
    sit either side of gap_still_ns = 1 s (1.5 s and 0.8 s), so the threshold is pinned to (0.8, 1.5) s."""
    rate = np.diag([0.09, 0.09, 0.04])
    model = dict(gap_still_ns=1_000_000_000, gap_cov_rate=rate)
    long_gap, held = _two_intervals(1_500_000_000, **model), _two_intervals(4_000_000_000)
    _, cov_long = long_gap.integrate(1_000_000_000, 2_500_000_000)
    assert np.allclose(cov_long, rate * 1.5)
    (_, c1), (_, c2) = long_gap.integrate(1_000_000_000, 1_750_000_000), long_gap.integrate(1_750_000_000, 2_500_000_000)
    assert np.allclose(c1 + c2, cov_long)  # no motion in the gap: no adjoint rotation between the halves
    pose, _ = long_gap.integrate(0, 3_500_000_000)
    assert np.allclose(pose, (1.0, 0.0, 0.0))  # the gap adds no motion, only uncertainty
    # held: 0.5 m/s on through the gap, with the odometry's own noise, as one interval would be
    pose, cov = held.integrate(1_000_000_000, 5_000_000_000)
    want = _sequential([(4.0, (0.5, 0.0, 0.0), (1e-4, 0.0, 0.0, 1e-4, 0.0, 1e-4))])
    assert np.allclose(pose, (2.0, 0.0, 0.0)) and np.allclose(cov, want[1], rtol=1e-12, atol=0)
    assert np.allclose(held.integrate(0, 6_000_000_000)[0], (3.0, 0.0, 0.0))
    short = _two_intervals(800_000_000, **model)
    pose, cov = short.integrate(1_200_000_000, 1_500_000_000)
    assert np.allclose(pose, (0.15, 0.0, 0.0)) and np.allclose(cov, _sequential([(0.3, (0.5, 0.0, 0.0), (1e-4, 0.0, 0.0, 1e-4, 0.0, 1e-4))])[1])
    assert np.allclose(short.integrate(0, 2_800_000_000)[0], (1.4, 0.0, 0.0))


def test_results_do_not_depend_on_history_or_arrival_order(track):
    """Track.integrate reads prefix sums computed once per interval: whatever was integrated before,
    and in whatever order the intervals arrived, the result is bit for bit a fresh in-order track's."""
    rng = np.random.default_rng(5)
    fresh = lambda tr: Track("r", starts=list(tr.starts), ends=list(tr.ends), rates=list(tr.rates),  # noqa: E731
                             cov_rates=list(tr.cov_rates))
    for _ in range(200):
        t0 = int(rng.integers(0, track.ends[-1]))
        t1 = t0 + int(rng.integers(0, 3_000_000_000))
        pose, cov = track.integrate(t0, t1)
        pose_f, cov_f = fresh(track).integrate(t0, t1)
        assert pose == pose_f and np.array_equal(cov, cov_f)
    # odometry filling a gap before what was already integrated: the same as the in-order track
    psd = diag(0.01, 0.01, 0.01)
    odo = [Odometry(robot="r", stamp_ns=b * 10**9, start_ns=a * 10**9, twist=(0.2 * b, 0.0, 0.1), twist_psd_3x3=psd)
           for a, b in ((0, 1), (1, 2), (3, 4))]
    late, in_order = Track("r"), Track("r")
    for o in (odo[0], odo[2]):
        late.add(o)
    before = late.integrate(0, 3_500_000_000)
    late.add(odo[1])
    for o in odo:
        in_order.add(o)
    pose, cov = late.integrate(0, 3_600_000_000)
    pose_o, cov_o = in_order.integrate(0, 3_600_000_000)
    assert pose == pose_o and np.array_equal(cov, cov_o) and pose[0] > before[0][0] + 0.3


def test_long_tracks_keep_their_precision():
    """Prefix sums over 20,000 intervals (over an hour at 5 Hz, ending 6 km from the origin): an integration
    late in the track, or across prefix blocks, equals the sequential composition to 1e-9 of its largest
    entry; after forgetting most of the track too, and the forgotten gap keeps its unknown-motion model."""
    rng = np.random.default_rng(3)
    tr = Track("r", gap_still_ns=1_000_000_000, gap_cov_rate=np.diag([0.09, 0.09, 0.04]))
    t, psd = 0, diag(0.02, 0.01, 0.003)
    for k in range(20_000):
        if k in (2 * BLOCK, 19_990):
            t += 3_000_000_000  # a long gap at a block's start, and one near the end
        tr.add(Odometry(robot="r", stamp_ns=t + 200_000_000, start_ns=t, twist=(1.5, 0.0, float(rng.uniform(-0.02, 0.02))),
                        twist_psd_3x3=psd))
        t += 200_000_000
    assert np.linalg.norm(tr.integrate(0, tr.ends[-1])[0][:2]) > 5000.0
    # late in the track; and across prefix blocks (BLOCK intervals each), from inside one to inside another
    for t0, t1 in ((tr.ends[BLOCK - 3] + 70_000_000, tr.ends[3 * BLOCK + 5] - 20_000_000),
                   (tr.ends[BLOCK - 1], tr.ends[2 * BLOCK - 1]),
                   (tr.ends[2 * BLOCK - 5], tr.ends[2 * BLOCK - 1] + 1_500_000_000),  # into that gap
                   (tr.ends[2 * BLOCK - 1] + 500_000_000, tr.ends[2 * BLOCK + 3]),
                   (tr.ends[19_950] - 30_000_000, tr.ends[19_950] + 30_000_000),  # 60 ms, 6 km out
                   (tr.ends[19_980] + 50_000_000, tr.ends[-1] - 30_000_000)):
        pose, cov = tr.integrate(t0, t1)
        want_pose, want_cov = _sequential(_pieces(tr, t0, t1))
        assert np.allclose(pose, want_pose, atol=1e-9)
        assert np.abs(cov - want_cov).max() <= 1e-9 * np.abs(want_cov).max()
    # forget all but the last nodes: the gap before the first interval kept stays unknown motion
    tr.insert_node(0, 0)
    tr.insert_node(tr.ends[19_989] + 1_000_000_000, 1)  # inside the gap
    tr.forget_nodes(1)
    assert len(tr.starts) == 10
    p2, c2 = tr.integrate(tr.node_stamps[0], t1)
    gap_s = (tr.starts[0] - tr.node_stamps[0]) * 1e-9
    rest = _sequential(_pieces(tr, tr.starts[0], t1))
    assert np.allclose(p2, rest[0], atol=1e-9)
    assert np.allclose(c2, compose(IDENTITY, np.diag([0.09, 0.09, 0.04]) * gap_s, rest[0], rest[1])[1], rtol=1e-9)


def test_memoised_integrations_are_the_computed_ones_until_the_odometry_changes(track):
    """integrate() memoises its results until add()/forget_nodes(): a repeated span, and one asked for
    without covariance after with it, return the first result (its covariance read-only, shared); an
    interval added (in order or filling a gap) drops them, so results stay a fresh track's."""
    fresh = lambda tr: Track("r", starts=list(tr.starts), ends=list(tr.ends), rates=list(tr.rates),  # noqa: E731
                             cov_rates=list(tr.cov_rates))
    t0, t1 = track.starts[3] + 5_000_000, track.ends[-1] + 40_000_000  # extrapolates past the last interval
    pose, cov = track.integrate(t0, t1)
    assert track.integrate(t0, t1)[1] is cov and track.integrate(t0, t1, with_cov=False) == (pose, None)
    with pytest.raises(ValueError):
        cov[0, 0] = 1.0  # shared by every caller of the span: read-only
    revision = track.revision
    end = track.ends[-1]
    assert track.add(Odometry(robot="r", stamp_ns=end + 80_000_000, start_ns=end, twist=(0.3, 0.0, 0.2),
                              twist_psd_3x3=diag(0.02, 0.02, 0.02)))
    assert track.revision == revision + 1
    pose2, cov2 = track.integrate(t0, t1)
    pose_f, cov_f = fresh(track).integrate(t0, t1)
    assert pose2 == pose_f and np.array_equal(cov2, cov_f) and pose2 != pose  # the new twist, not the held one
    # without covariance first, then with it: the covariance is computed, not taken from the memo's None
    t2 = track.starts[7]
    assert track.integrate(t0, t2, with_cov=False)[1] is None
    assert np.array_equal(track.integrate(t0, t2)[1], fresh(track).integrate(t0, t2)[1])
    # forgetting the odometry before a node also drops the memo
    track.insert_node(track.ends[10], 1)
    track.insert_node(track.ends[30], 2)
    revision = track.revision
    track.forget_nodes(1)
    assert track.revision == revision + 1 and not track._memo
