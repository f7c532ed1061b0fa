"""Checks beyond the per-measurement chi-square gate, for faults that look like good data
(docs/faults.md): each refuses a measurement with a reason the graph lists (`Refusal`), before any
factor is built, so a refused measurement leaves the graph as it was. GraphConfig.fault_checks names
the ones on:

- `stale` (a dropout's burst of stale data): after an observer was silent for STALE_SILENCE_S, a
  measurement of its first STALE_BURST_S that repeats exactly (same target, same values) one it sent
  before the silence is stale: a real sensor's noise never gives the same floats twice; a driver
  re-sending its buffer with new stamps does.
- `pairwise` (a misassociation, the onset of a reflection), as pairwise consistency maximisation
  tests loop closures against each other: two ranges r_i, r_j of one robot pair are consistent when
  |r_i - r_j| <= m_a + m_b + PAIR_SIGMAS sqrt(s_i^2 + s_j^2) + PAIR_SLACK_M, m_a and m_b the
  distances each robot's odometry moved between their stamps (times 1 + PAIR_ODOMETRY_SLACK): the
  range between two robots cannot change more than they moved. A range is taken when it is
  consistent with a majority of the pair's last PAIR_N ranges taken within PAIR_WINDOW_S (an empty
  window takes it; one the gate or a later check refuses leaves the window again), so no estimate is
  needed: it works for robots still in islands too.
- `ambiguous` (a misassociation to the nearest other robot or landmark): the measurement is tested
  against every other target it could be of (the linked robots, the known landmarks) at the current
  estimate; if another one explains it better (smaller d^2 = y^T S^-1 y, S = R + J P J^T, block-
  diagonal P for every candidate alike) and within the gate, the association is ambiguous and the
  measurement is refused. Only for measurements with a direction (a range alone fits every target
  at that distance: `pairwise` is its test). The label is kept only where it is the best explanation, as nearest-neighbour
  association with ambiguity rejection does; a set of measurements' consistency is `bias`'s.
- `bias` (a range reflection: a longer path for a while): the set of one observer's recent ranges must
  be consistent with the estimate as a set, not only one by one: with z_k = y_k / sqrt(S_k) the
  normalised range innovations of its last BIAS_N ranges within BIAS_WINDOW_S (those the gate
  refused included), a median z above BIAS_Z with a median y above BIAS_MIN_M (more than half of
  them long; a median, so one outlier does not trip it) refuses its ranges until the window is
  consistent again. One-sided: a reflected path is only ever longer.
- `ambiguous` before a link: a linked observer's measurement of an island robot that places the
  target within ISLAND_AMBIGUOUS_M of another linked robot or a landmark is not used to align the
  island (nor held for it): a wrong island frame, once merged, is not undone by later measurements.
- `jump` (a kidnap or a wheel slip: a jump odometry does not see): JUMP_N of the last JUMP_WINDOW
  measurements that involve one robot (as observer or target), with at least JUMP_PARTIES other
  parties, fail the gate (a range across the jump's direction still passes), and one displacement of
  the robot explains them and those that passed since the first failure (the break is looked for
  from the window's oldest measurement, or the last pass before any failure, JUMP_LOOKBACK_S back) (a weighted least-squares fit of a world
  translation and a turn with chi^2 per degree of freedom at most JUMP_FIT, at least JUMP_MIN_M long;
  a reflection's ranges, long in every direction, are not one displacement; and the failures either
  in both roles, observer and target, or with the directions failing too, as a reflection's do not):
  the robot's odometry
  between its last measurement that passed and the first that failed is broken. Its odometry factors over that interval are replaced by loose ones (JUMP_SIGMA added, m, m,
  rad: the track is re-seeded), and the failed measurements go in under the robust kernel.

- `clock` (a robot's stamps off): the per-robot clock offsets estimated from the residuals'
  correlation with the target's velocity, and applied once significant (estimator.clock_offsets).

Each check needs only what the gate has (the estimate and its covariances at the measurement's
stamp) and the observer's recent measurements.
"""

from __future__ import annotations

import dataclasses
import math
from collections import Counter, deque
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass

import numpy as np

from fleetloc.estimator.clock_offsets import ClockContext, ClockOffsets
from fleetloc.estimator.gate import Gate
from fleetloc.estimator.measurement_model import DegenerateMeasurement, linearize
from fleetloc.estimator.track import Track
from fleetloc.factors import Observation
from fleetloc.factors.base import TargetedObservation
from fleetloc.factors.relative_pose import RelativePose

FAULT_CHECKS = ("stale", "pairwise", "ambiguous", "bias", "jump", "clock")
#: the checks GraphConfig.fault_checks runs by default: all but `pairwise`, which on TIERS (landmarks
#: mode, 10 % random misassociations, `fleetloc report tiers`) took isam2's outlier growth from +9.9 %
#: to +58 %, and on nearest misassociations (relative mode) its ATE growth from -1 % to +57 % (docs/faults.md)
DEFAULT_FAULT_CHECKS = ("stale", "ambiguous", "bias", "jump", "clock")
STALE_SILENCE_S, STALE_BURST_S, STALE_MEMORY = 10.0, 2.0, 512
BIAS_WINDOW_S, BIAS_N, BIAS_Z, BIAS_MIN_M = 20.0, 8, 2.0, 0.15
ISLAND_AMBIGUOUS_M, AMBIGUOUS_RATIO = 0.5, 4.0
PAIR_N, PAIR_WINDOW_S, PAIR_SIGMAS, PAIR_SLACK_M, PAIR_ODOMETRY_SLACK = 5, 5.0, 3.0, 0.05, 0.1
TWIST_S = 0.1
JUMP_N, JUMP_WINDOW, JUMP_PARTIES, JUMP_SIGMA, JUMP_FIT, JUMP_MIN_M = 6, 12, 2, (1.5, 1.5, 0.3), 9.0, 0.3
JUMP_LOOKBACK_S = 1.0
#: refusals kept in the list (every one is counted in the graph's stats)
MAX_LISTED = 500
_BASE_FIELDS = frozenset(f.name for f in dataclasses.fields(Observation))


@dataclass(frozen=True)
class Refusal:
    """One measurement a check refused: which (`robot` its observer, `target`, `stamp_ns`, `kind`),
    by which `check`, and why (`reason`, one line)."""

    stamp_ns: int
    robot: str
    target: str
    kind: str
    check: str
    reason: str

    def line(self) -> str:
        return f"{self.kind} {self.robot}->{self.target} at {self.stamp_ns}: {self.check}: {self.reason}"


class FaultChecks:
    """The checks of the module docstring over the gate's CovarianceSource (estimator.gating), with
    `gate` its chi-square limits and `candidates()` the targets a measurement could be of ((id, "robot"
    | "landmark") pairs). Refusals counted in `stats` as fault_<check>."""

    def __init__(self, checks: Iterable[str], source, gate: Gate, stats: Counter,
                 candidates: Callable[[], Iterable[tuple[str, str]]], tracks: Mapping[str, Track]) -> None:
        self.checks = frozenset(checks)
        self._tracks = tracks
        #: the per-robot clock offsets (estimator.clock_offsets), None without the "clock" check
        self.clocks = ClockOffsets(stats) if "clock" in self.checks else None
        self._source, self._gate, self.stats, self._candidates = source, gate, stats, candidates
        self._listed: list[Refusal] = []
        # observer -> its last measurement stamp [ns], the stamp its burst after a silence began, and
        # the values it sent (a bounded memory, oldest first)
        self._last_ns: dict[str, int] = {}
        self._burst_from: dict[str, int] = {}
        self._values: dict[str, deque] = {}
        self._seen_values: dict[str, Counter] = {}
        self._ranges: dict[str, deque] = {}  # observer -> (stamp_ns, y [m], z) of its recent ranges
        # robot -> the measurements involving it that failed the gate since its last one that passed,
        # and that one's stamp [ns]
        self._failed: dict[str, deque] = {}  # robot -> its last (measurement, failed, taken anyway)
        self._pairs: dict[tuple[str, str], deque] = {}  # robot pair -> (stamp_ns, range_m, sigma_m) taken
        self._last_ok_ns: dict[str, int] = {}

    @property
    def refusals(self) -> tuple[Refusal, ...]:
        """The first MAX_LISTED refusals, in the order they were made."""
        return tuple(self._listed)

    # ------------------------------------------------------------------ checks
    def stale(self, obs: TargetedObservation) -> Refusal | None:
        """The `stale` check (module docstring); every measurement's values are remembered."""
        if "stale" not in self.checks:
            return None
        robot, t = obs.robot, obs.stamp_ns
        last = self._last_ns.get(robot)
        if last is not None and t - last >= STALE_SILENCE_S * 1e9:
            self._burst_from[robot] = t
        self._last_ns[robot] = max(t, last or t)
        key = (obs.KIND, obs.target) + tuple(getattr(obs, f.name) for f in dataclasses.fields(obs)
                                            if f.name not in _BASE_FIELDS and f.name not in ("target", "target_kind"))
        seen = self._seen_values.setdefault(robot, Counter())
        start = self._burst_from.get(robot)
        if start is not None and t - start <= STALE_BURST_S * 1e9 and seen[key]:
            return self._refuse(obs, "stale", f"repeats exactly a value sent before its {STALE_SILENCE_S:g}+ s "
                                              "silence (a buffer re-sent with new stamps)")
        memory = self._values.setdefault(robot, deque())
        memory.append(key)
        seen[key] += 1
        if len(memory) > STALE_MEMORY:
            old = memory.popleft()
            seen[old] -= 1
            if not seen[old]:
                del seen[old]
        return None

    def screen(self, obs: TargetedObservation) -> Refusal | None:
        """`stale` then `pairwise`: the checks that need no estimate, run on every measurement."""
        return self.stale(obs) or self.pairwise(obs)

    def pairwise(self, obs: TargetedObservation) -> Refusal | None:
        """`pairwise` (module docstring) of a range between two robots."""
        moved = self._moved
        if "pairwise" not in self.checks or obs.target_kind != "robot" or not hasattr(obs, "range_m"):
            return None
        sigma = float(getattr(obs, "sigma_m", None) or getattr(obs, "sigma_range_m"))
        pair = tuple(sorted((obs.robot, obs.target)))
        window = self._pairs.setdefault(pair, deque())
        while window and (window[0][0] < obs.stamp_ns - PAIR_WINDOW_S * 1e9 or len(window) > PAIR_N):
            window.popleft()
        agree, worst = 0, 0.0
        for t, r, s, _ in window:
            a, b = sorted((t, obs.stamp_ns))
            ma, mb = moved(pair[0], a, b), moved(pair[1], a, b)
            if ma is None or mb is None:
                agree += 1
                continue
            bound = (ma + mb) * (1 + PAIR_ODOMETRY_SLACK) + PAIR_SIGMAS * math.hypot(sigma, s) + PAIR_SLACK_M
            excess = abs(obs.range_m - r) - bound
            if excess <= 0:
                agree += 1
            worst = max(worst, excess)
        if window and 2 * agree <= len(window):
            return self._refuse(obs, "pairwise", f"inconsistent with {len(window) - agree} of the pair's last "
                                                 f"{len(window)} ranges (by up to {worst:.2f} m beyond what "
                                                 "their odometry moved)")
        window.append((obs.stamp_ns, float(obs.range_m), sigma, obs.message_id))
        return None

    def _unpair(self, obs: TargetedObservation) -> None:
        """A range the gate or a later check refused leaves its pair's window: only what went in is
        what new ranges are tested against (a misassociation the gate caught must not vote)."""
        window = self._pairs.get(tuple(sorted((obs.robot, obs.target))))
        if window and window[-1][3] == obs.message_id:
            window.pop()
        elif window:
            kept = [w for w in window if w[3] != obs.message_id]
            window.clear()
            window.extend(kept)

    def after_gate(self, obs: TargetedObservation, gated: bool = False) -> Refusal | None:
        """`ambiguous` then `bias` on a measurement that passed the gate or was released by its
        lockout (module docstring); a `gated` one (already refused) only joins its observer's `bias`
        window, so a reflection the gate refuses is seen when its lockout would let one in."""
        if not self.checks & {"ambiguous", "bias"}:
            if gated:
                self._unpair(obs)
            return None
        observer = self._source.carried_pose(obs.robot, obs.stamp_ns)
        if observer is None:
            if gated:
                self._unpair(obs)
            return None
        shift = self.clocks.shift_ns(obs.robot, obs.target) if self.clocks and obs.target_kind == "robot" else 0
        own = self._test(obs, observer, obs.target, obs.target_kind, obs.stamp_ns + shift)
        if own is None:
            if gated:
                self._unpair(obs)
            return None
        d2, lin, s_target = own
        if gated:
            self._unpair(obs)
            if "bias" in self.checks:
                self._bias(obs, observer, lin, s_target)
            return None
        if "ambiguous" in self.checks:
            refusal = self._ambiguous(obs, observer, d2)
            if refusal is not None:
                self._unpair(obs)
                return refusal
        if self.clocks is not None and obs.target_kind == "robot" and not (self._failing(obs.robot)
                                                                            or self._failing(obs.target)):
            self.clocks.note(obs.robot, obs.target, lin.y, lin.H[:, 3:6], lin.R,
                             self._twist(obs.target, obs.stamp_ns + shift), shift * 1e-9)
        if "bias" in self.checks:
            refusal = self._bias(obs, observer, lin, s_target)
            if refusal is not None:
                self._unpair(obs)
            return refusal
        return None

    def context(self, ctx, obs: TargetedObservation):
        """The FactorContext a measurement's factors are built in: `ctx`, or with a clock offset
        applied to its target robot (estimator.clock_offsets.ClockContext)."""
        if self.clocks is None or obs.target_kind != "robot" or not self.clocks.shift_ns(obs.robot, obs.target):
            return ctx
        return ClockContext(ctx, obs.robot, self.clocks, self._covered)

    def own_clock_ns(self, robot: str) -> int:
        """The robot's estimated clock offset [ns] once applied (its estimates are read at fleet time
        plus it), else 0."""
        return 0 if self.clocks is None else self.clocks.offset_ns(robot)

    def _ambiguous(self, obs, observer, d2: float) -> Refusal | None:
        if type(obs).__name__ == "Range" or obs.target_kind != "robot":
            return None
        limit = None
        for cand, kind in self._candidates():
            if cand in (obs.robot, obs.target) or kind != "robot":
                continue
            other = self._test(obs, observer, cand, kind)
            if other is None:
                continue
            if limit is None:
                limit = self._gate.limit(len(other[1].y))
            if other[0] * AMBIGUOUS_RATIO < d2 and other[0] <= limit:
                return self._refuse(obs, "ambiguous", f"{cand} explains it better (d2 {other[0]:.2f} vs "
                                                      f"{d2:.2f} for {obs.target})")
        return None

    def _bias(self, obs, observer, lin, s_target) -> Refusal | None:
        row = _RANGE_ROW.get(type(obs).__name__)
        if row is None:
            return None
        h = lin.H
        s = float(lin.R[row, row]) + float(h[row, :3] @ observer.cov @ h[row, :3])
        if s_target is not None:
            ht = lin.H_landmark[row] if lin.H_landmark is not None else h[row, 3:]
            s += float(ht @ s_target @ ht)
        y = float(lin.y[row])
        window = self._ranges.setdefault(obs.robot, deque())
        window.append((obs.stamp_ns, y, y / math.sqrt(s)))
        while window and (window[0][0] < obs.stamp_ns - BIAS_WINDOW_S * 1e9 or len(window) > BIAS_N):
            window.popleft()
        if len(window) < BIAS_N:
            return None
        median_y = float(np.median([w[1] for w in window]))
        median_z = float(np.median([w[2] for w in window]))
        if median_z > BIAS_Z and median_y > BIAS_MIN_M:
            return self._refuse(obs, "bias", f"its last {len(window)} ranges are {median_y:+.2f} m long (median; "
                                             f"median z {median_z:.1f} > {BIAS_Z:g}): a reflection")
        return None

    def island_ambiguous(self, obs: TargetedObservation, island: str, position) -> Refusal | None:
        """`ambiguous` before a link (module docstring): `island` the unlinked robot, `position(robot,
        stamp_ns)` a linked robot's estimated (x, y) [m] or None."""
        if "ambiguous" not in self.checks or island != obs.target or obs.target_kind != "robot":
            return None
        point = getattr(obs, "point_in_observer", None)
        observer = position(obs.robot, obs.stamp_ns, with_heading=True)
        if point is None or observer is None:
            return None
        q = np.asarray(point(), dtype=float)[:2]
        c, s = math.cos(observer[2]), math.sin(observer[2])
        p = np.array([observer[0] + c * q[0] - s * q[1], observer[1] + s * q[0] + c * q[1]])
        for cand, kind in self._candidates():
            if cand in (obs.robot, obs.target):
                continue
            if kind == "landmark":
                lm = self._source.landmark(cand)
                xy = None if lm is None else lm.xy
            else:
                xy = position(cand, obs.stamp_ns)
            if xy is not None and (d := float(np.hypot(*(np.asarray(xy)[:2] - p)))) < ISLAND_AMBIGUOUS_M:
                return self._refuse(obs, "ambiguous", f"places {obs.target} {d:.2f} m from {cand}, already in the "
                                                      "reference frame: not used to link its island")
        return None

    def verdict(self, obs: TargetedObservation, passed: bool, taken: bool = False):
        """`jump` (module docstring) after the gate's verdict (`taken`: failed but taken anyway, the
        gate's lockout release): (robot, from_ns, to_ns, the failed measurements not taken) when a
        robot's odometry is found broken between from_ns and to_ns, else None."""
        if "jump" not in self.checks:
            return None
        for r in obs.robots():
            window = self._failed.setdefault(r, deque(maxlen=JUMP_WINDOW))
            window.append((obs, not passed, taken))
            failures = [i for i, (_, failed, _) in enumerate(window) if failed]
            if passed and not failures:
                self._last_ok_ns[r] = obs.stamp_ns
            if len(failures) < JUMP_N or r not in self._last_ok_ns:
                continue
            seg = list(window)[failures[0]:]
            failed = [o for o, f, _ in seg if f]
            parties = {o.target if o.robot == r else o.robot for o in failed}
            if len(parties) < JUMP_PARTIES:
                continue
            both_roles = len({o.robot == r for o in failed}) == 2
            jump = self._one_jump(r, [o for o, _, _ in seg], both_roles)
            if jump is None:
                continue
            for o in obs.robots():
                self._failed.pop(o, None)
            # a range across the jump's direction may pass after it: the break is looked for back to
            # the window's oldest measurement too, and JUMP_LOOKBACK_S before
            end = failed[0].stamp_ns
            start = min(self._last_ok_ns[r], window[0][0].stamp_ns) - int(JUMP_LOOKBACK_S * 1e9)
            self._refuse(obs, "jump", f"{len(failed)} of {r}'s last {len(seg)} measurements with {len(parties)} others "
                                      f"failed the gate, as one jump of {jump:.2f} m explains: its odometry over "
                                      f"{(end - start) * 1e-9:.1f} s before {end} loosened by {JUMP_SIGMA[0]:g} m")
            return r, start, end, [o for o, f, t in seg if f and not t]
        return None

    def _one_jump(self, robot: str, failed: list[Observation], both_roles: bool) -> float | None:
        """The size [m] of the one displacement (d_x, d_y world, d_theta) of `robot` that explains
        the measurements `failed` (those since the first failure) (weighted least squares on y_k ~= H_k [R_k^T d_xy; d_theta], the other
        side's covariance in the weight), if it does (chi^2 per degree of freedom at most JUMP_FIT and
        |d_xy| at least JUMP_MIN_M); None otherwise, e.g. a reflection's ranges, long in every direction."""
        rows, ys, ws = [], [], []
        directions = off = 0  # measurements with a direction, and those whose direction fails alone
        for o in failed:
            observer = self._source.carried_pose(o.robot, o.stamp_ns)
            if observer is None:
                return None
            test = self._test(o, observer, o.target, o.target_kind)
            if test is None:
                continue
            _, lin, other_cov = test
            mine = robot == o.robot
            h_mine = lin.H[:, :3] if mine else lin.H[:, 3:6]
            h_other = (lin.H_landmark if lin.H_landmark is not None else lin.H[:, 3:]) if mine else lin.H[:, :3]
            cov_other = other_cov if mine else observer.cov
            pose = observer.pose if mine else self._source.carried_pose(o.target, o.stamp_ns).pose
            c, s_ = math.cos(pose[2]), math.sin(pose[2])
            to_body = np.array([[c, s_, 0.0], [-s_, c, 0.0], [0.0, 0.0, 1.0]])
            s_mat = lin.R + (h_other @ cov_other @ h_other.T if cov_other is not None else 0.0)
            if type(o).__name__ == "RangeBearing":  # (bearing, range): a reflection leaves the bearing
                s_all = s_mat + h_mine @ self._source.carried_pose(robot, o.stamp_ns).cov @ h_mine.T
                directions += 1
                off += abs(float(lin.y[0])) > 3.0 * math.sqrt(float(s_all[0, 0]))
            rows.append(h_mine @ to_body)
            ys.append(np.asarray(lin.y, dtype=float))
            ws.append(np.linalg.inv(s_mat))
        dof = sum(len(y) for y in ys) - 3
        if dof < 1 or not (both_roles or 2 * off > directions > 0):
            return None  # the robot's own ranges alone failing, directions right: a reflection, not a jump
        n = sum(j.T @ w @ j for j, w in zip(rows, ws))
        b = sum(j.T @ w @ y for j, w, y in zip(rows, ws, ys))
        try:
            d = np.linalg.solve(n + 1e-9 * np.eye(3), b)
        except np.linalg.LinAlgError:
            return None
        chi2 = sum(float((y - j @ d) @ w @ (y - j @ d)) for j, w, y in zip(rows, ws, ys))
        size = float(math.hypot(d[0], d[1]))
        return size if chi2 / dof <= JUMP_FIT and size >= JUMP_MIN_M else None

    # ------------------------------------------------------------------ helpers
    def _failing(self, robot: str) -> bool:
        """Some of the robot's recent measurements failed the gate (its residuals say nothing of clocks)."""
        return any(failed for _, failed, _ in self._failed.get(robot, ()))

    def _covered(self, robot: str) -> tuple[int, int]:
        track = self._tracks[robot]
        return track.node_stamps[0], track.covered_until_ns

    def _moved(self, robot: str, start_ns: int, end_ns: int) -> float | None:
        """How far [m] a robot's odometry moved between two stamps it covers (None: not covered)."""
        track = self._tracks.get(robot)
        covered = track.covered_until_ns if track is not None else None
        if covered is None or end_ns > covered or not track.node_stamps or start_ns < track.node_stamps[0]:
            return None
        delta, _ = track.integrate(start_ns, end_ns, with_cov=False)
        return math.hypot(delta[0], delta[1])

    def _twist(self, robot: str, stamp_ns: int) -> np.ndarray | None:
        """The robot's body twist (vx, vy, w) at a stamp, from its odometry over TWIST_S before it."""
        start = stamp_ns - int(TWIST_S * 1e9)
        if self._moved(robot, start, stamp_ns) is None:
            return None
        delta, _ = self._tracks[robot].integrate(start, stamp_ns, with_cov=False)
        return np.asarray(delta, dtype=float) / TWIST_S

    def _test(self, obs, observer, target: str, kind: str, stamp_ns: int | None = None):
        """(d^2 with a block-diagonal S, the linearisation, the target's covariance) of `obs` as a
        measurement of `target`; None when that target cannot be tested."""
        if kind == "landmark":
            point = self._source.landmark(target)
            if point is None:
                return None
            value, cov = point.xy, point.cov
        else:
            pose = self._source.carried_pose(target, obs.stamp_ns if stamp_ns is None else stamp_ns)
            if pose is None:
                return None
            value, cov = pose.pose, pose.cov
        try:
            lin = linearize(obs, observer.pose, value)
        except DegenerateMeasurement:
            return None
        if not np.all(np.isfinite(lin.y)):
            return None
        return self._gate.test(lin, (observer.cov, cov)).d2, lin, cov

    def _refuse(self, obs, check: str, reason: str) -> Refusal:
        refusal = Refusal(obs.stamp_ns, obs.robot, obs.target, obs.KIND, check, reason)
        self.stats[f"fault_{check}"] += 1
        if len(self._listed) < MAX_LISTED:
            self._listed.append(refusal)
        return refusal


#: the row of the innovation that is a range, per kind (range_bearing's order is (bearing, range))
_RANGE_ROW = {"Range": 0, "RangeBearing": 1}
