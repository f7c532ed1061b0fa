"""Shared base of the time-ordered filters (dead reckoning, cooperative EKF, later the leap-frog EKF).

Time association (the same rule the graph uses, docs/architecture.md §5.2)
--------------------------------------------------------------------------
Odometry `Odometry(robot, start_ns, stamp_ns=end)` covers [start_ns, end] and is delivered at its end
stamp, so a measurement stamped t inside a robot's next interval arrives *before* the odometry that
covers t. The filter therefore keeps, per robot:

- the filter state at `state_ns` (the robot's pose/covariance, owned by the subclass),
- a queue of not yet integrated odometry segments (start, end, twist rate [m/s, m/s, rad/s],
  PSD [(m/s)^2 s, (rad/s)^2 s]) — a fraction of an interval is (f xi, f S), constant twist and white
  noise, exactly as `factors.odometry` defines it,
- `coverage_ns`: the end stamp of the newest odometry (the robot's motion is known up to there).

Measurements wait in a stamp-ordered pending queue. A measurement is applied once the odometry of
every robot it involves covers its stamp: each involved robot is predicted to exactly that stamp
(splitting a segment there) and the subclass's `_apply` runs. When a robot's odometry stops (dataset
end, dropped link) the measurement is released anyway when it is more than `max_wait_s` behind the
newest stamp seen, or at `finish()`; the robot is then extrapolated with its last twist held.
Per robot, measurements are applied in stamp order (a measurement is held back while an earlier
pending one shares a robot). Whole odometry segments are integrated lazily, once they end more than
`max_wait_s` behind the newest stamp (or a pending measurement needs them), so a measurement that
arrives up to `max_wait_s` late is still inserted at its exact stamp; a later one is applied at the
robot's current state and counted in `stats["late"]`.

`estimate(robot, t)` propagates the robot's marginal through its queued segments (and the held twist
beyond coverage) to t without touching the filter state. Before the state time it returns the
state itself (a filter cannot rewind).

Subclass contract
-----------------
`_predict(robot, xi, S)`: move one robot by the tangent increment xi (3,) with tangent covariance S (3x3,
GTSAM right-perturbation convention: T <- T Exp(xi), noise on the new body frame).
`_marginal(robot) -> (xyt, cov)`: the robot's current pose and 3x3 body-frame covariance.
`_involves(obs) -> tuple[str, ...] | None`: the filter robots a measurement involves, None to ignore it.
`_apply(obs)`: the update, with every involved robot already predicted to obs.stamp_ns.
`_on_landmark(obs)`: a LandmarkPosition (default: ignored).

`stats` counters: odometry (accepted intervals), odometry_stale (ending at or before coverage),
applied / gated / skipped (measurement updates; the subclass counts these), ignored_robot (a robot
not in the filter), ignored_kind (a kind the filter does not use), unknown_landmark, late (applied
at a state already past its stamp), forced (released by max_wait_s / finish without coverage).

The leap-frog bearing-only EKF (three robots, roles switching) slots in as a subclass of
`CooperativeEKF` (ekf_cl.py): its joint state, prediction and bearing model are exactly these; it
overrides `_involves` to accept only `Bearing` (and RangeBearing reduced to its bearing if wanted)
from the currently stationary observers, and the role schedule lives in its own `_involves`/`_apply`
(a stationary robot just has zero-twist odometry or none, which this base holds as zero motion).
"""

from __future__ import annotations

import bisect
import math
from collections import deque
from collections.abc import Iterator
from itertools import count

import numpy as np

from fleetloc.estimator.types import PoseEstimate
from fleetloc.factors.base import Observation, TargetedObservation
from fleetloc.factors.landmark_position import LandmarkPosition
from fleetloc.factors.odometry import Odometry, compose, exp_xyt

Xyt = tuple[float, float, float]
#: (start_ns, end_ns, twist rate (3,), psd (3x3)) of one odometry interval.
Segment = tuple[int, int, np.ndarray, np.ndarray]

_ZERO_RATE = (np.zeros(3), np.zeros((3, 3)))


def propagate(pose: Xyt, cov: np.ndarray, xi: np.ndarray, s: np.ndarray) -> tuple[Xyt, np.ndarray]:
    """T Exp(xi) with covariance Ad(Exp(xi)^-1) P Ad(Exp(xi)^-1)^T + S (factors.odometry.compose)."""
    return compose(pose, cov, exp_xyt(xi), s)


class TimeOrderedFilter:
    """Odometry coverage bookkeeping, pending measurements and the release rule (see module doc).

    robots:     the robots this filter estimates (others are ignored and counted)
    max_wait_s: a pending measurement older than this behind the newest stamp is released
                even if a robot's odometry does not cover it; also the late-data window [s]
    """

    name = "filter"

    def __init__(self, robots: list[str], max_wait_s: float = 1.0) -> None:
        if max_wait_s < 0 or not math.isfinite(max_wait_s):
            raise ValueError(f"max_wait_s={max_wait_s!r}: must be finite and >= 0")
        self.robots: list[str] = list(robots)
        self._robot_set = frozenset(self.robots)
        self._max_wait_ns = int(round(max_wait_s * 1e9))
        self._state_ns: dict[str, int | None] = {r: None for r in self.robots}
        self._coverage_ns: dict[str, int | None] = {r: None for r in self.robots}
        self._segments: dict[str, deque[Segment]] = {r: deque() for r in self.robots}
        self._held: dict[str, tuple[np.ndarray, np.ndarray]] = {r: _ZERO_RATE for r in self.robots}
        self._moved: set[str] = set()
        self._pending: list[tuple[int, int, tuple[str, ...], Observation]] = []
        self._pending_min: dict[str, int] = {}
        self._arrival = count()
        self._newest_ns = -1
        self.stats: dict[str, int] = dict.fromkeys(
            ("odometry", "odometry_stale", "applied", "gated", "skipped", "ignored_robot", "ignored_kind",
             "unknown_landmark", "late", "forced"), 0)

    # ---- subclass hooks -------------------------------------------------------------------------
    def _predict(self, robot: str, xi: np.ndarray, s: np.ndarray) -> None:
        raise NotImplementedError

    def _marginal(self, robot: str) -> tuple[Xyt, np.ndarray]:
        raise NotImplementedError

    def _apply(self, obs: Observation) -> None:
        raise NotImplementedError

    def _on_landmark(self, obs: LandmarkPosition) -> None:
        """A known landmark position; the default filter has no use for it."""

    def _involves(self, obs: Observation) -> tuple[str, ...] | None:
        """Observer and (robot) target, when all are filter robots; None (ignored) otherwise."""
        if not isinstance(obs, TargetedObservation):
            self.stats["ignored_kind"] += 1
            return None
        robots = (obs.robot, obs.target) if obs.target_kind == "robot" else (obs.robot,)
        if not self._robot_set.issuperset(robots):
            self.stats["ignored_robot"] += 1
            return None
        return robots

    # ---- Estimator protocol ---------------------------------------------------------------------
    def process(self, obs: Observation) -> None:
        """Take one observation; odometry extends coverage, measurements queue until covered."""
        if obs.stamp_ns > self._newest_ns:
            self._newest_ns = obs.stamp_ns
        if isinstance(obs, Odometry):
            self._on_odometry(obs)
        elif isinstance(obs, LandmarkPosition):
            self._on_landmark(obs)
        else:
            robots = self._involves(obs)
            if robots is not None:
                item = (obs.stamp_ns, next(self._arrival), robots, obs)
                bisect.insort(self._pending, item, key=lambda it: (it[0], it[1]))
        if self._pending:
            self._flush(force=False)
        self._commit(self._newest_ns - self._max_wait_ns)

    def finish(self) -> None:
        """Apply whatever is still pending (held twist where odometry stopped), integrate everything."""
        self._flush(force=True)
        self._commit(None)

    def estimate(self, robot: str, stamp_ns: int) -> PoseEstimate | None:
        """The robot's pose at stamp_ns: state propagated through queued odometry, then the held twist."""
        if robot not in self._robot_set:
            return None
        pose, cov = self._marginal(robot)
        if self._state_ns[robot] is not None:
            for a, b, (rate, psd) in self._pieces(robot, stamp_ns):
                dt = (b - a) * 1e-9
                pose, cov = propagate(pose, cov, rate * dt, psd * dt)
        return PoseEstimate(stamp_ns, (float(pose[0]), float(pose[1]), float(pose[2])), np.array(cov), True)

    # ---- internals --------------------------------------------------------------------------------
    def _on_odometry(self, obs: Odometry) -> None:
        robot = obs.robot
        if robot not in self._robot_set:
            self.stats["ignored_robot"] += 1
            return
        start, end = obs.start_ns, obs.stamp_ns
        covered = self._coverage_ns[robot]
        if covered is not None and end <= covered:
            self.stats["odometry_stale"] += 1
            return
        xi, s = obs.increment()
        dur = obs.duration_s
        if covered is not None and start < covered:
            start = covered  # overlapping interval: keep only the new part (same rates)
        self._segments[robot].append((start, end, xi / dur, s / dur))
        self._coverage_ns[robot] = end
        if self._state_ns[robot] is None:
            self._state_ns[robot] = start
        self.stats["odometry"] += 1

    def _pieces(self, robot: str, stamp_ns: int) -> Iterator[tuple[int, int, tuple[np.ndarray, np.ndarray]]]:
        """(a, b, (rate, psd)) pieces from the state time to stamp_ns: queued segments, split at
        stamp_ns, gaps and the time past coverage filled with the held (last) twist."""
        cur = self._state_ns[robot]
        held = self._held[robot]
        for s, e, rate, psd in self._segments[robot]:
            if cur >= stamp_ns:
                return
            if e <= cur:
                continue
            if s > cur:
                b = min(s, stamp_ns)
                yield cur, b, held
                cur = b
                if cur >= stamp_ns:
                    return
            held = (rate, psd)
            b = min(e, stamp_ns)
            yield cur, b, held
            cur = b
        if cur < stamp_ns:
            yield cur, stamp_ns, held

    def _advance(self, robot: str, stamp_ns: int) -> None:
        """Predict the filter state of `robot` to exactly stamp_ns (mutates)."""
        cur = self._state_ns[robot]
        if cur is None:
            self._state_ns[robot] = stamp_ns
            return
        if stamp_ns < cur:  # before its first odometry a robot sits at its initial pose: not late
            if robot in self._moved:
                self.stats["late"] += 1
            return
        for a, b, held in list(self._pieces(robot, stamp_ns)):
            dt = (b - a) * 1e-9
            self._predict(robot, held[0] * dt, held[1] * dt)
            self._held[robot] = held
        self._moved.add(robot)
        self._state_ns[robot] = stamp_ns
        segs = self._segments[robot]
        while segs and segs[0][1] <= stamp_ns:
            segs.popleft()

    def _commit(self, horizon_ns: int | None) -> None:
        """Integrate whole segments ending at or before the horizon (and before any pending need)."""
        for robot in self.robots:
            segs = self._segments[robot]
            if not segs:
                continue
            limit = self._pending_min.get(robot, math.inf)
            if horizon_ns is not None:
                limit = min(limit, horizon_ns)
            end = None
            for _, e, _, _ in segs:
                if e > limit:
                    break
                end = e
            if end is not None:
                self._advance(robot, end)

    def _flush(self, force: bool) -> None:
        """Apply every pending measurement whose robots are covered (or that waited too long)."""
        blocked: set[str] = set()
        keep = []
        for item in self._pending:
            t, _, robots, obs = item
            ready = all((c := self._coverage_ns[r]) is not None and c >= t for r in robots)
            overdue = force or self._newest_ns - t > self._max_wait_ns
            if (ready or overdue) and blocked.isdisjoint(robots):
                if not ready:
                    self.stats["forced"] += 1
                for r in robots:
                    self._advance(r, t)
                self._apply(obs)
            else:
                blocked.update(robots)
                keep.append(item)
        self._pending = keep
        self._pending_min = {}
        for t, _, robots, _ in keep:
            for r in robots:
                self._pending_min.setdefault(r, t)
