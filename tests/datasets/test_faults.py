"""Fault injection (datasets.faults): each kind on a real excerpt, deterministic given the seed, and
changing exactly what its documented rate and size say."""

from __future__ import annotations

import math

import numpy as np
import pytest

from fleetloc.datasets import faults as F
from fleetloc.factors import Odometry
from fleetloc.factors.base import TargetedObservation
from fleetloc.factors.errors import FleetlocError
from fleetloc.tools.sources import load_source


@pytest.fixture(scope="module")
def mrclam():
    return load_source("sample:mrclam6", "landmarks", 120.0, warn=False)


@pytest.fixture(scope="module")
def tiers():
    return load_source("sample:tiers", "relative", warn=False)


def _inject(data, kind, seed=3, landmarks=True):
    return F.inject_faults(data.observations, (kind,), seed, truth=data.truth,
                           landmarks=data.landmarks if landmarks else None)


@pytest.mark.parametrize("kind", F.FAULT_KINDS)
def test_each_kind_is_deterministic_and_changes_something(mrclam, kind):
    a, ev_a = _inject(mrclam, kind)
    b, ev_b = _inject(mrclam, kind)
    c, _ = _inject(mrclam, kind, seed=4)
    assert a == b and ev_a == ev_b
    assert a != list(mrclam.observations) and ev_a and all(e.kind == kind and e.count > 0 for e in ev_a)
    assert c != a  # another seed, another fault
    assert [o.stamp_ns for o in a] == sorted(o.stamp_ns for o in a)
    ids = [o.message_id for o in a]
    assert len(ids) == len(set(ids))  # the burst of stale data reuses dropped seqs only


def test_kinds_combine_independently(mrclam):
    both, events = F.inject_faults(mrclam.observations, ("kidnap", "reflection"), 3, truth=mrclam.truth)
    alone, _ = _inject(mrclam, "reflection", landmarks=False)
    refl = [e for e in events if e.kind == "reflection"]
    assert refl == [e for e in _inject(mrclam, "reflection", landmarks=False)[1]]
    assert len(both) == len(alone)


def test_nearest_relabels_to_the_nearest_other_target(mrclam):
    out, (event,) = _inject(mrclam, "nearest")
    before = list(mrclam.observations)
    changed = [(o, n) for o, n in zip(before, out) if o != n]
    targeted = sum(isinstance(o, TargetedObservation) for o in before)
    assert event.count == len(changed) and abs(len(changed) - F.NEAREST_FRACTION * targeted) <= 0.02 * targeted
    for o, n in changed[:50]:
        assert n.target != o.target and n.target != o.robot
        assert (n.range_m, n.bearing_rad) == (o.range_m, o.bearing_rad)  # the values untouched
        here = F._position(mrclam.truth, o.target, o.stamp_ns) if o.target_kind == "robot" else \
            np.asarray(mrclam.landmarks[o.target][:2])
        chosen = F._position(mrclam.truth, n.target, o.stamp_ns) if n.target_kind == "robot" else \
            np.asarray(mrclam.landmarks[n.target][:2])
        others = [F._position(mrclam.truth, r, o.stamp_ns) for r in mrclam.truth if r not in (o.robot, o.target)]
        others += [np.asarray(v[:2]) for k, v in mrclam.landmarks.items() if k != o.target]
        d = np.hypot(*(chosen - here))
        assert all(d <= np.hypot(*(p - here)) + 1e-9 for p in others if p is not None)


def test_reflection_biases_one_observer_for_20_s(tiers):
    out, events = _inject(tiers, "reflection", landmarks=False)
    assert len(events) == 1
    e = events[0]
    assert F.REFLECTION_M[0] <= e.size <= F.REFLECTION_M[1] and e.end_s - e.start_s == pytest.approx(F.REFLECTION_S)
    diffs = [(n.range_m - o.range_m, n.robot) for o, n in zip(tiers.observations, out) if o != n]
    assert len(diffs) == e.count > 0
    assert all(r == e.robot and d == pytest.approx(e.size, abs=1e-4) for d, r in diffs)


def test_clock_shifts_every_stamp_of_one_robot(tiers):
    out, (e,) = _inject(tiers, "clock", landmarks=False)
    assert abs(e.size) == F.CLOCK_OFFSET_S
    shift = int(round(e.size * 1e9))
    mine_before = sorted(o.stamp_ns for o in tiers.observations if o.robot == e.robot)
    mine_after = sorted(o.stamp_ns for o in out if o.robot == e.robot)
    assert [a + shift for a in mine_before] == mine_after
    others = lambda obs: sorted(o.stamp_ns for o in obs if o.robot != e.robot)  # noqa: E731
    assert others(tiers.observations) == others(out)


def test_kidnap_is_a_one_metre_jump_in_one_odometry_message(tiers):
    out, (e,) = _inject(tiers, "kidnap", landmarks=False)
    changed = [(o, n) for o, n in zip(tiers.observations, out) if o != n]
    assert len(changed) == 1
    o, n = changed[0]
    assert isinstance(n, Odometry) and n.robot == e.robot and n.delta_xyt is not None
    xi, _ = o.increment()
    x, y, th = F.exp_xyt(xi)
    assert math.hypot(n.delta_xyt[0] - x, n.delta_xyt[1] - y) == pytest.approx(F.KIDNAP_M)
    assert n.delta_xyt[2] == pytest.approx(th)


def test_dropout_drops_60_s_then_resends_stale_data(tiers):
    out, (e,) = _inject(tiers, "dropout", landmarks=False)
    t0 = min(o.stamp_ns for o in tiers.observations)
    a, b = t0 + int(e.start_s * 1e9), t0 + int(e.end_s * 1e9)
    mine = [o for o in out if o.robot == e.robot and isinstance(o, TargetedObservation)]
    inside = [o for o in mine if a + 1e6 <= o.stamp_ns < b - 1e6]
    assert not inside
    burst = [o for o in mine if b <= o.stamp_ns < b + F.BURST_S * 1e9]
    stale = {(o.target, o.range_m) for o in tiers.observations
             if o.robot == e.robot and isinstance(o, TargetedObservation) and a - F.STALE_S * 1e9 <= o.stamp_ns < a}
    assert burst and {(o.target, o.range_m) for o in burst} <= stale


def test_unknown_kind_is_a_one_line_error():
    with pytest.raises(FleetlocError, match="unknown kind bogus"):
        F.parse_faults("nearest,bogus")
    assert F.parse_faults("kidnap,nearest") == ("nearest", "kidnap")
