"""estimator.backend and estimator.pending on their own: a small pose chain through the iSAM2 and the
fixed-lag backends, the recording decorator, the marginal cache and the pending queue."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from fleetloc.estimator.backend import (FixedLagBackend, GraphUpdate, Isam2Backend, MarginalCache, RecordingBackend,
                                        isam2_params, make_backend)
from fleetloc.estimator.pending import PendingUpdate

PRIOR = gtsam.noiseModel.Diagonal.Sigmas(np.array([0.01, 0.01, 0.01]))
ODO = gtsam.noiseModel.Diagonal.Sigmas(np.array([0.1, 0.1, 0.05]))
STEP = gtsam.Pose2(1.0, 0.0, 0.1)


def _params(reuse: bool = False) -> gtsam.ISAM2Params:
    return isam2_params(0.1, 1, True, reuse_slots=reuse)


def _chain(pending: PendingUpdate, first: int, n: int, start: gtsam.Pose2, stamp0_s: float) -> gtsam.Pose2:
    """Queue n odometry steps from node `first` (already valued at `start`), one per second."""
    pose = start
    for k in range(first, first + n):
        pose = pose.compose(STEP)
        pending.put(k + 1, pose, int((stamp0_s + k - first + 1) * 1e9))
        pending.add_factor(gtsam.BetweenFactorPose2(k, k + 1, STEP, ODO), (k, k + 1))
    return pose


def test_pending_queue_builds_one_update_and_reports_segment_indices():
    p = PendingUpdate()
    assert not p.has_work()
    p.put(0, gtsam.Pose2(), 0)
    assert not p.has_work()  # a value alone waits for a factor
    p.add_factor(gtsam.PriorFactorPose2(0, gtsam.Pose2(), PRIOR))
    _chain(p, 0, 3, gtsam.Pose2(), 0.0)
    split = p.add_factor(gtsam.BetweenFactorPose2(0, 3, STEP, ODO), (0, 3))
    p.cancel(split)  # split again before the flush: never reaches the solver
    p.add_factors([gtsam.PriorFactorPose2(3, gtsam.Pose2(3, 0, 0.3), PRIOR)], ("r1", "b", 7))
    assert p.factor_count == 5 and p.value_count == 4 and p.sources == {("r1", "b", 7)}
    u = p.build(p.stamps(), (), True)
    assert u.factors.size() == 5 and u.values.size() == 4 and u.remove == () and dict(u.stamps_ns)[3] == 3_000_000_000
    backend = Isam2Backend(_params())
    result = backend.update(u)
    assert list(p.segments(result.indices)) == [((0, 1), 1), ((1, 2), 2), ((2, 3), 3)]
    p.clear()
    assert p.value_count == 0 and not p.has_work() and p.sources == frozenset()


def test_isam2_backend_answers_reads_and_removes_factors():
    p = PendingUpdate()
    p.put(0, gtsam.Pose2(), 0)
    p.add_factor(gtsam.PriorFactorPose2(0, gtsam.Pose2(), PRIOR))
    _chain(p, 0, 4, gtsam.Pose2(), 0.0)
    backend = Isam2Backend(_params())
    result = backend.update(p.build(p.stamps(), (), True))
    assert result.gone == frozenset() and result.horizon_ns is None and not backend.due()
    np.testing.assert_allclose(backend.pose(4).translation(), gtsam.Pose2().compose(STEP).compose(STEP)
                               .compose(STEP).compose(STEP).translation(), atol=1e-9)
    cov1, cov4 = backend.marginal(1), backend.marginal(4)
    assert np.trace(cov4) > np.trace(cov1) > 0  # dead reckoning grows
    joint = backend.joint((1, 4))
    np.testing.assert_allclose(joint.at(1, 1), cov1, rtol=1e-9)
    assert backend.factors().size() == 5
    backend.update(GraphUpdate(remove=(result.indices[-1],)))
    assert backend.factors().size() == 4


def test_fixed_lag_backend_marginalises_old_keys_and_tells_before():
    backend = make_backend(3.0, _params(reuse=True), 0.0)
    assert isinstance(backend, FixedLagBackend) and backend.marginalizes
    p = PendingUpdate()
    p.put(0, gtsam.Pose2(), 0)
    p.add_factor(gtsam.PriorFactorPose2(0, gtsam.Pose2(), PRIOR))
    pose = _chain(p, 0, 2, gtsam.Pose2(), 0.0)
    backend.update(p.build(p.stamps(), (), True))
    p.clear()
    told: list[int] = []
    p.put(2, pose, 2_000_000_000)  # re-queued only to carry the next nodes' chain start
    p.clear()
    _chain(p, 2, 6, pose, 2.0)
    result = backend.update(p.build(p.stamps(), (8,), True),
                            leaving=lambda goes: told.extend(k for k in range(9) if goes(k)))
    # held keys older than 8 s - 3 s go; 3 and 4 are new in this update, so they are kept until the next one
    assert result.gone == {0, 1, 2}
    assert set(result.gone) <= set(told)  # told first, while the smoother still had them
    assert result.horizon_ns == 5_000_000_000
    assert backend.pose(8) is not None and backend.factors().size() >= 4


def test_recording_backend_records_calls_and_the_cache_reads_once():
    calls: list = []
    backend = RecordingBackend(Isam2Backend(_params()), calls)
    p = PendingUpdate()
    p.put(0, gtsam.Pose2(), 0)
    p.add_factor(gtsam.PriorFactorPose2(0, gtsam.Pose2(), PRIOR))
    _chain(p, 0, 2, gtsam.Pose2(), 0.0)
    backend.update(p.build(p.stamps(), (), True))
    cache = MarginalCache(backend)
    first = cache.marginal(2)
    assert cache.marginal(2) is first  # the same object until the solver changes
    cache.joint((1, 2))
    cache.joint((1, 2))
    backend.pose(2)
    backend.relinearize()
    cache.changed()
    assert cache.marginal(2) is not first
    assert [c[0] for c in calls] == ["update", "cov", "joint", "read", "update", "cov"]
    assert calls[0][1].size() == 3 and calls[0][2].size() == 3 and calls[0][3] == []


@pytest.mark.parametrize("lag_s", [None, 10.0])
def test_both_backends_agree_while_nothing_leaves_the_window(lag_s):
    ref, other = Isam2Backend(_params()), make_backend(lag_s, _params(reuse=lag_s is not None), 0.0)
    for backend in (ref, other):
        p = PendingUpdate()
        p.put(0, gtsam.Pose2(), 0)
        p.add_factor(gtsam.PriorFactorPose2(0, gtsam.Pose2(), PRIOR))
        _chain(p, 0, 5, gtsam.Pose2(), 0.0)
        backend.update(p.build(p.stamps(), (), True))
    for k in range(6):
        assert ref.pose(k).equals(other.pose(k), 1e-9)
        np.testing.assert_allclose(ref.marginal(k), other.marginal(k), rtol=1e-9, atol=1e-15)
