"""One robot's odometry samples and the graph nodes placed on its timeline.

Odometry arrives as intervals [start_ns, end_ns] with a tangent increment xi and covariance S
(factors.odometry.Odometry.increment). `integrate(t0, t1)` composes the exact fractions of every
interval overlapping [t0, t1] (a fraction f of an interval is (f xi, f S): constant twist, white
noise), so a node can sit at any exact stamp. A gap between intervals counts as standing still with
the covariance rate of the interval after it (counted in `gaps`).
"""

from __future__ import annotations

import bisect
from dataclasses import dataclass, field

import numpy as np

from fleetloc.factors.odometry import Odometry, compose, exp_xyt

Xyt = tuple[float, float, float]
IDENTITY: Xyt = (0.0, 0.0, 0.0)


@dataclass
class Track:
    robot: str
    starts: list[int] = field(default_factory=list)
    ends: list[int] = field(default_factory=list)
    xis: list[np.ndarray] = field(default_factory=list)
    cov_rates: list[np.ndarray] = field(default_factory=list)  # S / duration [unit^2 / s]
    node_stamps: list[int] = field(default_factory=list)
    node_keys: list[int] = field(default_factory=list)
    gaps: int = 0
    overlaps: int = 0

    # -- odometry -------------------------------------------------------------------------------
    @property
    def first_ns(self) -> int | None:
        return self.starts[0] if self.starts else None

    @property
    def covered_until_ns(self) -> int | None:
        """End of the latest odometry interval (the robot's motion is known up to here)."""
        return self.ends[-1] if self.ends else None

    def add(self, odo: Odometry) -> bool:
        """Insert an interval in time order; refuse one that overlaps a known interval."""
        xi, cov = odo.increment()
        i = bisect.bisect_left(self.starts, odo.start_ns)
        if (i > 0 and self.ends[i - 1] > odo.start_ns) or (i < len(self.starts) and self.starts[i] < odo.stamp_ns):
            self.overlaps += 1
            return False
        if i > 0 and self.ends[i - 1] < odo.start_ns:
            self.gaps += 1
        self.starts.insert(i, odo.start_ns)
        self.ends.insert(i, odo.stamp_ns)
        self.xis.insert(i, xi)
        self.cov_rates.insert(i, cov / odo.duration_s)
        return True

    def integrate(self, t0: int, t1: int) -> tuple[Xyt, np.ndarray]:
        """Relative pose T_{t0}^{-1} T_{t1} from odometry and its tangent covariance (t0 <= t1).

        Beyond the last interval the last twist is held (extrapolation, for online queries).
        """
        delta, cov = IDENTITY, np.zeros((3, 3))
        if t1 <= t0 or not self.starts:
            return delta, cov
        i = max(bisect.bisect_right(self.ends, t0), 0)
        t = t0
        n = len(self.starts)
        while t < t1:
            if i >= n:  # extrapolate with the last twist
                seg_xi_rate = self.xis[-1] / ((self.ends[-1] - self.starts[-1]) * 1e-9)
                dt = (t1 - t) * 1e-9
                delta, cov = compose(delta, cov, exp_xyt(seg_xi_rate * dt), self.cov_rates[-1] * dt)
                break
            s, e = self.starts[i], self.ends[i]
            if t < s:  # gap: standing still
                stop = min(s, t1)
                delta, cov = compose(delta, cov, IDENTITY, self.cov_rates[i] * ((stop - t) * 1e-9))
                t = stop
                continue
            stop = min(e, t1)
            frac = (stop - t) / (e - s)
            delta, cov = compose(delta, cov, exp_xyt(self.xis[i] * frac), self.cov_rates[i] * ((stop - t) * 1e-9))
            t = stop
            i += 1
        return delta, cov

    def prune_before(self, t_ns: int) -> None:
        """Forget intervals that end before t_ns (bounded memory for long missions)."""
        k = bisect.bisect_left(self.ends, t_ns)
        if k > 0:
            del self.starts[:k], self.ends[:k], self.xis[:k], self.cov_rates[:k]

    # -- nodes ----------------------------------------------------------------------------------
    def node_at(self, t_ns: int) -> int | None:
        i = bisect.bisect_left(self.node_stamps, t_ns)
        if i < len(self.node_stamps) and self.node_stamps[i] == t_ns:
            return self.node_keys[i]
        return None

    def neighbours(self, t_ns: int) -> tuple[int | None, int | None]:
        """Indices of the nodes just before and just after t_ns (no node at t_ns)."""
        i = bisect.bisect_left(self.node_stamps, t_ns)
        return (i - 1 if i > 0 else None), (i if i < len(self.node_stamps) else None)

    def insert_node(self, t_ns: int, key: int) -> None:
        i = bisect.bisect_left(self.node_stamps, t_ns)
        self.node_stamps.insert(i, t_ns)
        self.node_keys.insert(i, key)

    def latest_node_before(self, t_ns: int) -> int | None:
        """Index of the last node at or before t_ns."""
        i = bisect.bisect_right(self.node_stamps, t_ns) - 1
        return i if i >= 0 else None
