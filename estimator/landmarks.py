"""The landmarks of the shared graph: a Point2 per landmark in the reference frame, and per sighting
of a surveyed one a leaf copy under its survey prior (docs/architecture.md §5.7).

A landmark map (factors.LandmarkPosition) gives a landmark its value and prior. A landmark surveyed
tighter than GraphConfig.surveyed_landmark_sigma_m is, for each measurement of it, a new copy with
the survey's prior: the measurements stay independent of each other through it, and the gate tests
against the exact survey (estimator.covariances). A second map entry of the same landmark makes it
an ordinary shared variable (two priors: only the shared variable combines them).
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Iterable

import gtsam
import numpy as np

from fleetloc import factors as kinds
from fleetloc.estimator.backend import MarginalCache
from fleetloc.estimator.keys import KeyRegistry
from fleetloc.estimator.pending import PendingUpdate
from fleetloc.factors import LandmarkPosition
from fleetloc.factors.context import FactorContext, gaussian


class Landmarks:
    """The landmark variables (module docstring), queued through the graph's PendingUpdate."""

    def __init__(self, keys: KeyRegistry, pending: PendingUpdate, reads: MarginalCache,
                 surveyed_sigma_m: float | None, stats: Counter) -> None:
        self._keys, self._pending, self._reads, self.stats = keys, pending, reads, stats
        self._surveyed_sigma_m = surveyed_sigma_m
        self._key: dict[str, int] = {}  # landmark name -> its key
        self._in_solver: set[int] = set()  # landmark keys in the solver (not their copies)
        # surveyed landmark key -> (position [m], prior noise) its copies get
        self._surveyed: dict[int, tuple[np.ndarray, gtsam.noiseModel.Base]] = {}
        self._n_copies = 0

    def __contains__(self, landmark: str) -> bool:
        return landmark in self._key

    def ids(self) -> tuple[str, ...]:
        """The landmarks' names, in the order they were first given."""
        return tuple(self._key)

    def add(self, obs: LandmarkPosition, ctx: FactorContext) -> None:
        """A landmark map entry: its variable (once) and its prior factor (each entry)."""
        repeated = obs.landmark in self._key
        if repeated:
            self.stats["landmark_repeated"] += 1
        key = self._key.setdefault(obs.landmark, self._keys.landmark(obs.landmark))
        limit = self._surveyed_sigma_m
        cov = np.asarray(obs.cov_2x2, dtype=float)
        if repeated:
            self._surveyed.pop(key, None)
        elif limit is not None and np.linalg.eigvalsh(cov)[-1] <= limit ** 2:
            self._surveyed[key] = (np.asarray(obs.xy_m, dtype=float), gaussian(cov))
        if key not in self._in_solver and key not in self._pending:
            self._pending.put(key, np.asarray(obs.xy_m, dtype=float), obs.stamp_ns)
        self._pending.add_factors(kinds.to_factors(obs, ctx), obs.message_id)

    def key(self, landmark: str) -> int:
        return self._key[landmark]

    def observed_key(self, landmark: str, stamp_ns: int) -> int:
        """The key a measurement of the landmark at `stamp_ns` uses: its own, or for a surveyed one a
        new leaf copy under its prior."""
        key = self._key[landmark]
        surveyed = self._surveyed.get(key)
        if surveyed is None:
            return key
        self._n_copies += 1
        copy = self._keys.landmark_copy(landmark, self._n_copies)
        xy, noise = surveyed
        self._pending.put(copy, xy, stamp_ns)
        self._pending.add_factor(gtsam.PriorFactorPoint2(copy, xy, noise))
        self.stats["landmark_copies"] += 1
        return copy

    def surveyed(self, key: int) -> np.ndarray | None:
        """A surveyed landmark's exact position [m] (None: not surveyed)."""
        entry = self._surveyed.get(key)
        return None if entry is None else entry[0]

    def in_solver(self, key: int) -> bool:
        return key in self._in_solver

    def point(self, key: int) -> np.ndarray:
        """A landmark's current position [m]: its pending value, else the solver's estimate."""
        v = self._pending.get(key)
        return np.asarray(v) if v is not None else self._reads.point(key)

    def entered(self, keys: Iterable[int]) -> None:
        """These pending variables went into the solver (the landmarks among them are now there)."""
        for key in keys:
            if self._keys.is_landmark(key) and not self._keys.is_landmark_copy(key):
                self._in_solver.add(key)

    def window_keep(self) -> list[int]:
        """The landmarks a fixed-lag update holds (a map is small and static): those in the solver,
        then those pending."""
        return list(self._in_solver) + [k for k in self._pending
                                        if self._keys.is_landmark(k) and not self._keys.is_landmark_copy(k)]

    def forget(self, gone: Iterable[int]) -> None:
        for k in gone:
            self._in_solver.discard(k)
