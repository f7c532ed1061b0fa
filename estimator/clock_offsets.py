"""Per-robot clock offsets estimated from the measurements' residuals (GraphConfig.fault_checks
"clock", docs/faults.md): a robot whose stamps are delta_r off the fleet's (a bad NTP sync) keeps
its own odometry consistent, but every measurement between it and another robot pairs poses of two
different instants.

The model. Robot r's stamps are fleet time + delta_r. A measurement stamped t by observer o was made
at fleet time t - delta_o, when the target robot g's own clock read t + (delta_g - delta_o); the graph
takes g's pose at t. With xi_g g's body twist (rad/s, m/s, from its odometry) the pose it should have
used is T_g(t) Exp(xi_g tau), tau = delta_g - delta_o, so the innovation is, to first order,

    y = z - h(T_o, T_g(t)) ~= a tau,   a = H_g xi_g   (H_g: dh / d(right perturbation of T_g)).

Every measurement between linked robots that passed the gate adds a (a^T W y, a^T W a) (W = R^-1) to
the normal equations of the offsets: N += a^T W a (e_g - e_o)(e_g - e_o)^T, b += a^T W y (e_g - e_o).
They fix only differences; the gauge is the median robot's (most clocks are right). An offset is
applied once it is at least CLOCK_MIN_S, CLOCK_SIGMAS of its standard deviation (from N, taking the
residuals as white: the identified correlated noise makes that optimistic, hence the floor), with
at least CLOCK_MIN_N measurements, when they explain at least CLOCK_EXPLAINED of the weighted
residuals (the drop b^T delta of sum y^T W y; slow robots' noise and heading errors also correlate
with velocity a little, a clock a lot) and at most one robot in three (besides one) is off (offsets on
many robots at once are another error's, e.g. a jump's, not bad clocks), and none beyond CLOCK_MAX_S
(a sync that bad is not what the model is for): then a measurement's target node is taken at t + tau, and the
robot's estimates are read at its own clock (fleet time + delta_r). Clean data estimates offsets of a
few milliseconds, below the floor, and nothing changes.
"""

from __future__ import annotations

from collections import Counter

import numpy as np

CLOCK_MIN_S, CLOCK_SIGMAS, CLOCK_MIN_N, CLOCK_SOLVE_EVERY, CLOCK_EXPLAINED = 0.05, 5.0, 200, 50, 0.1
CLOCK_MAX_S = 1.0


class ClockOffsets:
    """The offsets of the module docstring; `stats` counts fault_clock when an offset is applied."""

    def __init__(self, stats: Counter) -> None:
        self.stats = stats
        self._index: dict[str, int] = {}
        self._n = np.zeros((0, 0))
        self._b = np.zeros(0)
        self._count = 0
        self._yy = 0.0  # sum of y^T W y: what the offsets must explain a share of
        self._offsets: dict[str, float] = {}  # robot -> the applied offset [s]
        self.found: dict[str, float] = {}  # robot -> the offset applied [s], for the report

    def _idx(self, robot: str) -> int:
        i = self._index.get(robot)
        if i is None:
            i = self._index[robot] = len(self._index)
            n = len(self._index)
            grown = np.zeros((n, n))
            grown[: n - 1, : n - 1] = self._n
            self._n, self._b = grown, np.append(self._b, 0.0)
        return i

    def note(self, observer: str, target: str, y: np.ndarray, h_target: np.ndarray, r: np.ndarray,
             twist: np.ndarray | None, applied_s: float = 0.0) -> None:
        """One measurement's innovation `y` with its target taken at tau = `applied_s` [s] (the shift
        applied when it was tested), its Jacobian on the target pose `h_target` (m x 3), its noise `r`
        (m x m) and the target's body twist (vx, vy, w) [m/s, m/s, rad/s] (None: unknown). What it
        says of tau is y ~= a (tau - applied_s), i.e. a tau ~= y + a applied_s."""
        if twist is None:
            return
        a = h_target @ np.asarray(twist, dtype=float)
        w = np.linalg.inv(r)
        yt = np.asarray(y, dtype=float) + a * applied_s
        aa, ay = float(a @ w @ a), float(a @ w @ yt)
        self._yy += float(yt @ w @ yt)
        if not np.isfinite(aa) or aa <= 0 or not np.isfinite(ay):
            return
        i, j = self._idx(target), self._idx(observer)
        e = np.zeros(len(self._index))
        e[i], e[j] = 1.0, -1.0
        self._n += aa * np.outer(e, e)
        self._b += ay * e
        self._count += 1
        if self._count >= CLOCK_MIN_N and self._count % CLOCK_SOLVE_EVERY == 0:
            self._solve()

    def _solve(self) -> None:
        n = len(self._index)
        if n < 2:
            return
        # pin robot 0, solve the rest, then move the gauge to the median robot
        sub = self._n[1:, 1:]
        try:
            cov = np.linalg.inv(sub)
        except np.linalg.LinAlgError:
            return
        delta = np.concatenate([[0.0], cov @ self._b[1:]])
        if float(self._b[1:] @ delta[1:]) < CLOCK_EXPLAINED * self._yy:
            return  # offsets that explain little of the residuals are the noise's, not a clock's
        sigma = np.sqrt(np.concatenate([[0.0], np.clip(np.diag(cov), 0, None)]))
        median = float(np.median(delta))
        names = sorted(self._index, key=self._index.get)
        off = [abs(d) >= CLOCK_MIN_S and abs(d) >= CLOCK_SIGMAS * s for d, s in zip(delta - median, sigma)]
        if sum(off) > max(1, (n - 1) // 3) or np.max(np.abs(delta - median)) > CLOCK_MAX_S:
            return  # most clocks are right: offsets on many robots are another error's (e.g. a jump's)
        for robot, d, s in zip(names, delta - median, sigma):
            if abs(d) >= CLOCK_MIN_S and abs(d) >= CLOCK_SIGMAS * s:
                if robot not in self._offsets:
                    self.stats["fault_clock"] += 1
                self._offsets[robot] = self.found[robot] = float(d)
            elif robot in self._offsets and abs(d) < 0.5 * CLOCK_MIN_S:
                del self._offsets[robot]  # the evidence went away

    def offset_ns(self, robot: str) -> int:
        """The robot's applied offset [ns] (its stamps minus fleet time); 0 when none is applied."""
        d = self._offsets.get(robot)
        return 0 if d is None else int(round(d * 1e9))

    def shift_ns(self, observer: str, target: str) -> int:
        """tau [ns] of the module docstring: where the target's node of a measurement stamped by
        `observer` is, relative to its stamp."""
        return self.offset_ns(target) - self.offset_ns(observer)


class ClockContext:
    """A FactorContext (factors.context) over `ctx` whose target poses are taken at the observer's
    stamp + tau (ClockOffsets.shift_ns), clamped to what `covered(robot)` says its odometry covers."""

    def __init__(self, ctx, observer: str, offsets: ClockOffsets, covered) -> None:
        self._ctx, self._observer, self._offsets, self._covered = ctx, observer, offsets, covered
        self.landmark_key, self.observed_landmark_key = ctx.landmark_key, ctx.observed_landmark_key
        self.robust = ctx.robust

    def pose_key(self, robot: str, stamp_ns: int) -> int:
        if robot != self._observer:
            lo, hi = self._covered(robot)
            stamp_ns = min(max(stamp_ns + self._offsets.shift_ns(self._observer, robot), lo), hi)
        return self._ctx.pose_key(robot, stamp_ns)
