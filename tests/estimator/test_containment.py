"""A step that fails on one observation is contained: quarantined, rebuilt without it, the same every replay.

The poison is a relative pose with a NaN pose and diag(1e-300) covariance built around the codec's
checks (factors.bounds refuses it on the wire): it stands for an observation a bug would let
through, or one in a log written by a server with looser checks. It makes the gate's linear algebra
raise while other robots' odometry releases it: the suspect is the measurement that raised
(SharedGraph.applying), not the odometry being applied, so no odometry is skipped.
"""

from __future__ import annotations

import numpy as np

from fleetloc.datasets.sim_team import simulate_team
from fleetloc.estimator.containment import Quarantine, StepFailed, apply_events, replay_contained
from fleetloc.estimator.fusion import FusionCore
from fleetloc.estimator.shared_graph import GraphConfig
from fleetloc.factors import RelativePose

import pytest


def poison(stamp_ns: int) -> RelativePose:
    p = object.__new__(RelativePose)
    p.__dict__.update(robot="r0", stamp_ns=stamp_ns, boot_id="x", seq=0, target="r1", target_kind="robot",
                      pose_xyt=(float("nan"), 0.0, 0.0), cov_3x3=((1e-300, 0.0, 0.0), (0.0, 1e-300, 0.0),
                                                                  (0.0, 0.0, 1e-300)))
    return p


def events_of(sc, with_poison: bool) -> list:
    """The apply sequence a server would log: observations in arrival order, a step every 50 ms."""
    obs = sorted(sc.observations, key=lambda o: o.stamp_ns)
    t15 = obs[0].stamp_ns + 15 * 10**9
    out, last_step, injected = [], None, not with_poison
    for o in obs:
        out.append(o)
        if not injected and o.stamp_ns >= t15:
            out.append(poison(t15))
            injected = True
        if last_step is None or o.stamp_ns > last_step + 50 * 10**6:
            last_step = o.stamp_ns
            out.append(o.stamp_ns)
    out.append(obs[-1].stamp_ns)
    return out


@pytest.fixture(scope="module")
def scene():
    return simulate_team(3, 25.0, seed=3)


@pytest.mark.parametrize("lag_s", [None, 10.0])
def test_a_failing_step_is_quarantined_and_the_rebuilt_core_equals_a_clean_run(scene, lag_s) -> None:
    cfg = GraphConfig(reference_robot="r0", reference_pose=scene.initial_poses["r0"], lag_s=lag_s)
    make = lambda q: FusionCore(cfg, quarantine=q)  # noqa: E731
    poisoned = events_of(scene, True)
    with pytest.raises(StepFailed) as failed:  # a core without containment cannot get past it
        apply_events(poisoned, make(Quarantine()))
    assert failed.value.suspects == {("r0", "x", 0)}, failed.value.suspects
    quarantine = Quarantine()
    told = []
    core, n = replay_contained(lambda: poisoned, make, quarantine, on_quarantine=lambda f, new: told.append(new))
    assert told == [{("r0", "x", 0)}], told  # exactly the poison, found in one rebuild
    assert "quarantined" in quarantine.reasons[("r0", "x", 0)]
    clean, _ = replay_contained(lambda: events_of(scene, False), make, Quarantine())
    for r in ("r0", "r1", "r2"):
        np.testing.assert_array_equal(core.estimate(r).xyt, clean.estimate(r).xyt)
        np.testing.assert_array_equal(core.estimate(r).cov_3x3, clean.estimate(r).cov_3x3)
    assert core.counts["quarantined"] == 1 and core.counts["accepted"] == clean.counts["accepted"]
    # a core that knows the quarantine refuses a resend of it, finally, with the reason
    fresh = make(quarantine)
    refusal = fresh.admit(poison(10**9))
    assert not isinstance(refusal, str) and "quarantined" in refusal.reason and not refusal.retryable
