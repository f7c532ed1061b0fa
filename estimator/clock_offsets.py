"""Per-robot clock offsets estimated from the measurements' residuals (GraphConfig.fault_checks
"clock", docs/faults.md): a robot whose stamps are delta_r off the fleet's (a bad NTP sync) keeps
its own odometry consistent, but every measurement between it and another robot pairs poses of two
different instants.

The model. Robot r's stamps are fleet time + delta_r. A measurement stamped t by observer o was made
at fleet time t - delta_o, when the target robot g's own clock read t + (delta_g - delta_o); the graph
takes g's pose at t. With xi_g g's body twist (rad/s, m/s, from its odometry) the pose it should have
used is T_g(t) Exp(xi_g tau), tau = delta_g - delta_o, so the innovation is, to first order,

    y = z - h(T_o, T_g(t)) ~= a tau,   a = H_g xi_g   (H_g: dh / d(right perturbation of T_g)).

Every measurement between linked robots that passed the gate adds to the normal equation of each
robot's offset alone (the fault is one robot's clock: the others are the fleet's time): with
W = R^-1, aa_r += a^T W a and ay_r += a^T W y as target, ay_r -= a^T W y as observer, so that
delta_r = ay_r / aa_r with sigma 1 / sqrt(aa_r) (taking the residuals as white: the identified
correlated noise makes that optimistic, hence the floors). The robot whose offset explains most
(the drop ay_r^2 / aa_r of sum y^T W y) is the one off. Its offset is applied once it is at least
CLOCK_MIN_S and CLOCK_SIGMAS sigma, at most CLOCK_MAX_S (a sync that bad is not what this is for),
with at least CLOCK_MIN_N measurements, and explains at least CLOCK_EXPLAINED of the weighted
residuals (slow robots' noise and heading errors correlate with velocity a little, a clock a lot):
then a measurement's target node is taken at t + tau, and the robot's estimates are read at its
own clock (fleet time + delta_r). On clean data no offset passes these, and nothing changes.
"""

from __future__ import annotations

from collections import Counter

import numpy as np

CLOCK_MIN_S, CLOCK_SIGMAS, CLOCK_MIN_N, CLOCK_SOLVE_EVERY, CLOCK_EXPLAINED = 0.05, 3.0, 200, 50, 0.1
CLOCK_MAX_S = 1.0


class ClockOffsets:
    """The offsets of the module docstring; `stats` counts fault_clock when an offset is applied."""

    def __init__(self, stats: Counter) -> None:
        self.stats = stats
        # robot -> (sum a^T W a, sum +-a^T W y) over the measurements it is in, as target (+) or
        # observer (-): the normal equation of its offset alone
        self._aa: Counter = Counter()
        self._ay: Counter = Counter()
        self._yy = 0.0  # sum of y^T W y: what an offset must explain a share of
        self._count = 0
        self._offsets: dict[str, float] = {}  # robot -> the applied offset [s]
        self.found: dict[str, float] = {}  # robot -> the offset applied [s], for the report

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
        if not np.isfinite(aa) or aa <= 0 or not np.isfinite(ay):
            return
        self._yy += float(yt @ w @ yt)
        # tau = delta_target - delta_observer: the target's offset enters +, the observer's -
        self._aa[target] += aa
        self._ay[target] += ay
        self._aa[observer] += aa
        self._ay[observer] -= ay
        self._count += 1
        if self._count >= CLOCK_MIN_N and self._count % CLOCK_SOLVE_EVERY == 0:
            self._solve()

    def _solve(self) -> None:
        """The one robot whose offset alone explains most of the residuals (the drop ay^2 / aa of
        sum y^T W y), applied when significant (module docstring); the others keep none."""
        if len(self._aa) < 2:
            return
        best = max(self._aa, key=lambda r: self._ay[r] ** 2 / self._aa[r])
        aa, ay = self._aa[best], self._ay[best]
        delta, sigma = ay / aa, 1.0 / np.sqrt(aa)
        if (abs(delta) >= CLOCK_MIN_S and abs(delta) >= CLOCK_SIGMAS * sigma and abs(delta) <= CLOCK_MAX_S
                and ay * ay / aa >= CLOCK_EXPLAINED * self._yy):
            if best not in self._offsets:
                self.stats["fault_clock"] += 1
            self._offsets = {best: float(delta)}
            self.found[best] = float(delta)
        elif best in self._offsets and abs(delta) < 0.5 * CLOCK_MIN_S:
            del self._offsets[best]  # the evidence went away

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
