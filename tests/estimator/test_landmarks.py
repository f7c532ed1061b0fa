"""Landmarks on their own: a map entry's variable and prior, surveyed copies per sighting, and what a
fixed-lag window keeps of them."""

from __future__ import annotations

from collections import Counter

import numpy as np

from fleetloc.estimator.backend import MarginalCache, isam2_params, make_backend
from fleetloc.estimator.keys import KeyRegistry
from fleetloc.estimator.landmarks import Landmarks
from fleetloc.estimator.pending import PendingUpdate
from fleetloc.factors import LandmarkPosition

TIGHT = ((1e-6, 0.0), (0.0, 1e-6))
LOOSE = ((0.25, 0.0), (0.0, 0.25))


def _entry(name: str, xy, cov, seq: int = 0) -> LandmarkPosition:
    return LandmarkPosition(robot="map", boot_id="m", seq=seq, stamp_ns=0, landmark=name, xy_m=xy, cov_2x2=cov)


def _landmarks():
    backend = make_backend(None, isam2_params(0.1, 1, False, False), 0.0)
    pending, keys = PendingUpdate(), KeyRegistry()
    lm = Landmarks(keys, pending, MarginalCache(backend), 0.01, Counter())
    return lm, pending, keys, backend


class _Ctx:
    def __init__(self, lm: Landmarks) -> None:
        self.landmark_key = lm.key


def test_a_surveyed_landmark_is_a_new_copy_under_its_prior_per_sighting():
    lm, pending, keys, _ = _landmarks()
    lm.add(_entry("S", (1.0, 2.0), TIGHT), _Ctx(lm))
    lm.add(_entry("L", (3.0, 4.0), LOOSE), _Ctx(lm))
    s, l_key = lm.key("S"), lm.key("L")
    assert "S" in lm and "X" not in lm and pending.factor_count == 2
    c1, c2 = lm.observed_key("S", 5), lm.observed_key("S", 6)
    assert len({s, c1, c2}) == 3 and keys.is_landmark_copy(c1) and keys.is_landmark_copy(c2)
    np.testing.assert_array_equal(pending.get(c1), [1.0, 2.0])
    np.testing.assert_array_equal(lm.surveyed(s), [1.0, 2.0])
    assert lm.observed_key("L", 5) == l_key and lm.surveyed(l_key) is None  # loose: the shared variable
    assert pending.factor_count == 4 and lm.stats["landmark_copies"] == 2


def test_a_repeated_map_entry_makes_the_landmark_one_shared_variable():
    lm, pending, _, _ = _landmarks()
    lm.add(_entry("S", (1.0, 2.0), TIGHT), _Ctx(lm))
    lm.add(_entry("S", (1.0, 2.1), TIGHT, seq=1), _Ctx(lm))
    assert lm.surveyed(lm.key("S")) is None and lm.observed_key("S", 1) == lm.key("S")
    assert lm.stats["landmark_repeated"] == 1 and pending.value_count == 1 and pending.factor_count == 2


def test_in_the_solver_a_landmark_is_read_back_and_kept_by_a_window():
    lm, pending, _, backend = _landmarks()
    lm.add(_entry("L", (3.0, 4.0), LOOSE), _Ctx(lm))
    key = lm.key("L")
    assert lm.window_keep() == [key] and not lm.in_solver(key)  # pending
    lm.entered(pending)
    backend.update(pending.build(pending.stamps(), (), True))
    pending.clear()
    assert lm.in_solver(key) and lm.window_keep() == [key]
    np.testing.assert_allclose(lm.point(key), [3.0, 4.0], atol=1e-9)
    lm.forget(frozenset({key}))
    assert not lm.in_solver(key) and lm.window_keep() == []
