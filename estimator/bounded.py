"""Bounded cost and memory for long missions: fixed-lag smoothing and bounded duplicate memory.

FixedLag wraps gtsam.IncrementalFixedLagSmoother (iSAM2 with marginalisation). Every variable
carries a timestamp (seconds since the first stamp the graph saw); at most every
`marginalize_every_s` of data, an update marginalises every variable older than `newest - lag_s`:
iSAM2 is re-ordered so those variables are leaves of the Bayes tree and `marginalizeLeaves`
replaces them and their factors by the Gaussian marginal on their neighbours (a
LinearContainerFactor, linearised at the neighbours' estimate at that moment, which stays their
fixed linearisation point). That re-elimination costs about the whole window whatever the number
of keys, hence the batching (measured, 20 robots, 10 s lag: 36 ms an update marginalising every
update, 8 ms on average marginalising every 2 s). The window then spans lag_s to lag_s +
marginalize_every_s. The approximation: information older than
the lag enters only through that linear Gaussian marginal, so its robust-kernel weights and
linearisation are frozen when it leaves the window; everything inside the window is exact iSAM2.
Variables are re-stamped to keep them: each robot's newest node (a robot that stops publishing
keeps its last pose, so it resumes where it stopped) and the landmarks (a map is small and static).

The Python side predicts exactly which keys the smoother marginalises (same rule, same doubles:
timestamp < current - lag, current = the largest timestamp held), so SharedGraph can read what it
needs from a key before it goes (ref_T_odom's last value and marginal) and forget the key after.

Dedup remembers, per (robot, boot_id), the seqs of the last `window` of stamps plus a high-water
mark of the forgotten ones: memory bounded by rate x window instead of growing per message.

FleetClock keeps each robot's newest stamp (the late window is per robot) and the smoother's time
of each robot: its own stamps, shifted once it jumps ahead of every other robot (and of its own
stream) by more than the late window, or starts that far behind them, so that one robot's clock
cannot make the smoother marginalise the others' nodes (see FleetClock).
"""

from __future__ import annotations

import heapq
from bisect import bisect_left
from collections import deque
from collections.abc import Callable, Iterable, Mapping
from typing import TYPE_CHECKING

import gtsam
import numpy as np

from fleetloc.estimator.track import IDENTITY
from fleetloc.factors.odometry import compose

if TYPE_CHECKING:
    from fleetloc.estimator.backend import UpdateResult


#: a lag no mission reaches [s]: the smoother marginalises nothing
_NEVER = 1e12


class FixedLag:
    """An IncrementalFixedLagSmoother with the key timestamps mirrored on the Python side."""

    def __init__(self, lag_s: float, params: gtsam.ISAM2Params, every_s: float = 0.0) -> None:
        if not lag_s > 0:
            raise ValueError(f"lag_s must be > 0, got {lag_s!r}")
        if not every_s >= 0:
            raise ValueError(f"marginalize_every_s must be >= 0, got {every_s!r}")
        self.lag_s = float(lag_s)
        self.every_s = float(every_s)
        # the smoother's own lag is _NEVER between marginalisations, lag_s in the updates that do them
        self.smoother = gtsam.IncrementalFixedLagSmoother(_NEVER, params)
        self._last_marginalized = float("-inf")
        self._due = False
        self._t0_ns: int | None = None
        self._ts: dict[int, float] = {}  # key -> timestamp [s since t0] as held by the smoother
        self._heap: list[tuple[float, int]] = []  # (timestamp, key); stale entries skipped
        self._current = float("-inf")  # largest timestamp held

    def seconds(self, stamp_ns: int) -> float:
        if self._t0_ns is None:
            self._t0_ns = stamp_ns
        return (stamp_ns - self._t0_ns) * 1e-9

    @property
    def horizon_ns(self) -> int | None:
        """Stamps before this are (or are about to be) marginalised; None before the first update."""
        if self._t0_ns is None or self._current == float("-inf"):
            return None
        return self._t0_ns + int((self._current - self.lag_s) * 1e9)

    def is_due(self) -> bool:
        """Whether marginalize_every_s of data passed since the last marginalisation and a key is
        older than the lag (a re-stamped one may still be kept)."""
        return (self._current - self._last_marginalized >= self.every_s and bool(self._heap)
                and self._heap[0][0] < self._current - self.lag_s)

    def plan(self, stamps_ns: dict[int, int], keep: Iterable[int],
             marginalize: bool = True) -> tuple[dict[int, float], list[int]]:
        """The timestamps the next update passes and the keys it will marginalise, in time order.

        `stamps_ns`: new keys and their stamps; `keep`: keys (held or new) re-stamped to the current
        time if they would otherwise go now; `marginalize`: False holds every key this time. Must be
        followed by update() with the result.
        """
        ts = {k: self.seconds(s) for k, s in stamps_ns.items()}
        current = max(self._current, max(ts.values(), default=self._current))
        self._due = marginalize and current - self._last_marginalized >= self.every_s
        if not self._due:
            return ts, []
        cutoff = current - self.lag_s
        for k in keep:
            t = ts.get(k, self._ts.get(k))
            if t is not None and t < cutoff:
                ts[k] = current
        gone: list[int] = []
        heap = self._heap
        while heap and heap[0][0] < cutoff:
            t, k = heapq.heappop(heap)
            if self._ts.get(k) == t and k not in ts:  # else stale, or re-stamped now (pushed again)
                gone.append(k)
        for k, t in ts.items():  # new but already too old (a merged island): kept until the next time
            if t < cutoff and k not in self._ts:
                ts[k] = cutoff
        return ts, gone

    def update(self, graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, remove: list[int],
               ts: dict[int, float], gone: list[int]) -> list[int]:
        """One smoother update; returns the new factors' indices. `ts`, `gone` from plan()."""
        if self._due:  # the smoother marginalises in this update only: a call from outside (e.g. a
            # settling smoother.update()) must not take keys the Python side still holds
            self.smoother.setSmootherLag(self.lag_s)
        try:
            self.smoother.update(graph, values, ts, remove)
        finally:
            if self._due:
                self.smoother.setSmootherLag(_NEVER)
        for k, t in ts.items():
            self._ts[k] = t
            heapq.heappush(self._heap, (t, k))
            if t > self._current:
                self._current = t
        for k in gone:
            del self._ts[k]
        if self._due:
            self._last_marginalized = self._current
        if len(self._heap) > 4 * len(self._ts) + 64:  # drop stale entries of re-stamped keys
            self._heap = [(t, k) for k, t in self._ts.items()]
            heapq.heapify(self._heap)
        return list(self.smoother.getISAM2Result().getNewFactorsIndices())

    def goes_within(self, key: int, seconds: float) -> bool:
        """Whether a held key falls out of the window within `seconds` of data."""
        t = self._ts.get(key)
        return t is not None and t < self._current - self.lag_s + seconds


class Dedup:
    """Seen (robot, boot_id, seq): exact for every message of the last window, a floor below it.

    `seen(...)`: the seq is remembered. `forgotten(...)`: it is at or below the floor of forgotten
    seqs (a sender's seqs rise with its stamps, so a seq that low belongs to a message older than
    the window: the caller counts it as a duplicate). `forget_before(stamp_ns)` drops what is older.
    """

    def __init__(self) -> None:
        self._recent: dict[tuple[str, str], set[int]] = {}
        self._order: dict[tuple[str, str], deque[tuple[int, int]]] = {}  # arrival order: (stamp_ns, seq)
        self._floor: dict[tuple[str, str], int] = {}

    def seen(self, robot: str, boot_id: str, seq: int) -> bool:
        recent = self._recent.get((robot, boot_id))
        return recent is not None and seq in recent

    def forgotten(self, robot: str, boot_id: str, seq: int) -> bool:
        floor = self._floor.get((robot, boot_id))
        return floor is not None and seq <= floor

    def add(self, robot: str, boot_id: str, seq: int, stamp_ns: int) -> None:
        sender = (robot, boot_id)
        recent = self._recent.get(sender)
        if recent is None:
            recent = self._recent[sender] = set()
            self._order[sender] = deque()
        recent.add(seq)
        self._order[sender].append((stamp_ns, seq))

    def forget_before(self, stamp_ns: int, cutoff_of: Mapping[str, int] | None = None) -> None:
        """Forget the seqs of messages stamped before `stamp_ns`, or before `cutoff_of[robot]` for a
        robot in it (its own late window: the caller refuses those as too late).

        A sender with nothing left (e.g. a boot that ended) is forgotten whole: any message of it
        still to come is a repeat with an old stamp, refused as too late before dedup is asked."""
        empty = []
        for sender, order in self._order.items():
            recent = self._recent[sender]
            floor = self._floor.get(sender, -1)
            cutoff = stamp_ns if cutoff_of is None else cutoff_of.get(sender[0], stamp_ns)
            while order and order[0][0] < cutoff:
                _, seq = order.popleft()
                recent.discard(seq)
                floor = max(floor, seq)
            if floor >= 0:
                self._floor[sender] = floor
            if not order:
                empty.append(sender)
        for sender in empty:
            del self._order[sender], self._recent[sender]
            self._floor.pop(sender, None)

    def __len__(self) -> int:
        """Seqs remembered exactly."""
        return sum(len(s) for s in self._recent.values())


class FleetClock:
    """Each robot's newest stamp, and the time the fixed-lag smoother gives its nodes [ns].

    `newest[robot]`: the newest stamp of the robot's own data (odometry and measurements it sent);
    the late window ends there for its data (estimator.shared_graph.SharedGraph.process).

    The smoother marginalises every key older than its newest timestamp minus the lag, so a node
    stamped by one robot whose clock runs far ahead (or one observation stamped near now among data
    hours old) would take every other robot's window with it. A robot's nodes are timestamped
    `stamp - shift[robot]` instead: the shift is 0 (its own stamps) until the robot's newest stamp
    jumps more than `jump_ns` (the late window) ahead of both its own previous newest and every
    other robot's newest on the smoother's time, or its first stamp is that far ahead of or behind
    them; then it is set so that this stamp maps onto the others' newest, and it stays until the next
    such jump. A robot that runs on alone advances continuously (no jump: its own stamps, the
    smoother keeps marginalising); a fleet whose clocks agree to within the late window never shifts,
    so its smoother sees exactly the stamps (MRCLAM, TIERS: identical results). A shift changes only
    which nodes the smoother holds; every factor is placed by the robots' own stamps.
    """

    def __init__(self, jump_ns: int) -> None:
        self.jump_ns = jump_ns
        self.newest: dict[str, int] = {}
        self.shift: dict[str, int] = {}

    def note(self, robot: str, stamp_ns: int) -> None:
        """A robot sent data stamped `stamp_ns` (not a landmark map: time-invariant, no clock)."""
        prev = self.newest.get(robot)
        if prev is not None and stamp_ns <= prev:
            return
        self.newest[robot] = stamp_ns
        if prev is not None and stamp_ns - prev <= self.jump_ns:
            return  # continuous: no jump (the common case, O(1))
        shift = self.shift.get(robot, 0)
        others = max((t - self.shift.get(q, 0) for q, t in self.newest.items() if q != robot), default=None)
        if others is None:
            return
        mapped = stamp_ns - shift
        if mapped > others + self.jump_ns or (prev is None and mapped < others - self.jump_ns):
            self.shift[robot] = stamp_ns - others

    def latest(self, robots: Iterable[str]) -> int | None:
        """The newest stamp of any of `robots` [ns], None if none sent data."""
        return max((self.newest[r] for r in robots if r in self.newest), default=None)

    def smoother_ns(self, robot: str | None, stamp_ns: int) -> int:
        """The smoother's timestamp [ns] of a node of `robot` at `stamp_ns` (None: a landmark)."""
        return stamp_ns - self.shift.get(robot, 0) if robot is not None else stamp_ns


class FixedLagMixin:
    """SharedGraph's bounded mode: what a fixed-lag update (estimator.backend.FixedLagBackend) is
    given (solver stamps, the keys to keep) and told (the keys leaving), then forgetting what left.

    Uses SharedGraph's state (estimator.shared_graph); kept here so that module holds the graph
    logic and this one the bookkeeping of forgetting. Everything that grows per observation is cut
    to the window: track nodes and odometry, node guesses, segments, initial values, islands
    (values, factors, held measurements), replayed ids, duplicate memory.
    """

    def marginalize(self) -> int:
        """Bounded mode: marginalise what left the window now if it is due, in an update with no new
        data (pending observations wait for the next flush). Returns the number of keys marginalised
        (0 in the default mode or when not due).

        For a live server: flush(marginalize=False) before publishing, then marginalize() in the idle
        time before the next flush, so that no observation waits for the re-elimination it costs.
        Estimates read before the next flush keep the last flush's latest poses."""
        from fleetloc.estimator.backend import GraphUpdate  # the backend wraps FixedLag: imported late

        if not self._backend.due():
            return 0
        result = self._backend.update(GraphUpdate(keep=self._window_keep()), self._freeze_leaving)
        self._marginalized(result)
        self._solver_changed()
        self._forget_window(result)
        return len(result.gone)

    def _solver_stamps(self, stamps: Mapping[int, int]) -> Mapping[int, int]:
        """The pending variables' stamps on the smoother's time: a robot off the fleet's clock has its
        nodes shifted (FleetClock)."""
        if not self._clock.shift:
            return stamps
        return {k: self._clock.smoother_ns(self.keys.robot_of(k), s) for k, s in stamps.items()}

    def _window_keep(self) -> list[int]:
        """The keys a fixed-lag update holds even when older than the lag: each linked robot's newest
        node, pending or held, and its newest one held (a robot that stops publishing keeps its last
        pose), and the landmarks (a map is small and static). Empty without a window."""
        if not self._backend.marginalizes:
            return []
        keep = []
        for robot, track in self.tracks.items():
            if robot in self.linked and track.node_keys:
                keep.append(track.node_keys[-1])
                held = next((k for k in reversed(track.node_keys) if k not in self._pending), None)
                if held is not None:
                    keep.append(held)
        keep += self._landmarks_in
        keep += [k for k in self._pending if self.keys.is_landmark(k) and not self.keys.is_landmark_copy(k)]
        return keep

    def _freeze_leaving(self, leaving: Callable[[int], bool]) -> None:
        """Before a fixed-lag update marginalises: ref_T_odom's last value and marginal for each
        linked robot whose anchor key (its first node, or the oldest kept, see ref_T_odom) is
        `leaving`, read while the smoother still has it."""
        for robot in self.linked:
            track = self.tracks.get(robot)
            if robot in self._frozen_ref or not track or not track.node_keys:
                continue
            key = self._anchor.get(robot, (track.node_keys[0],))[0]
            if leaving(key):
                self._frozen_ref[robot] = self.ref_T_odom(robot)

    def _marginalized(self, result: UpdateResult) -> None:
        self._n_variables -= len(result.gone)
        if self._backend.marginalizes:
            self.stats["marginalized"] += len(result.gone)

    def _forget_window(self, result: UpdateResult) -> None:
        """After an update (its new segments recorded): forget the marginalised keys and, outside the
        smoother, whatever is older than the window."""
        self._forget(result.gone)
        horizon = result.horizon_ns
        if horizon is None:
            return
        self._prune_islands(horizon)
        # each robot's seqs older than its own late window (process refuses those before asking)
        self._seen.forget_before(self._newest_ns - self._late_ns,
                                 {r: t - self._late_ns for r, t in self._clock.newest.items()})
        if self._replayed:
            shift = self._clock.shift
            for mid in [m for m, t in self._replayed.items() if t < horizon + shift.get(m[0], 0)]:
                del self._replayed[mid]

    def _forget(self, gone: set[int]) -> None:
        """Drop the Python state of marginalised keys (each robot's oldest nodes)."""
        if not gone:
            return
        robots = {self.keys.robot_of(k) for k in gone}
        for robot in robots:
            track = self.tracks.get(robot)
            if robot is None or track is None:
                continue
            keys = track.node_keys
            last = max((i for i, k in enumerate(keys) if k in gone), default=-1)
            if last < 0:
                continue
            self._drop_nodes(robot, track, last + 1)
        for k in gone:
            self._landmarks_in.discard(k)
            if self.keys.is_landmark_copy(k):
                self._initial.pop(k, None)

    def _drop_nodes(self, robot: str, track, m: int) -> None:
        """Forget the m oldest nodes of a track (never its newest): guesses, segments, initial values."""
        m = min(m, len(track.node_keys) - 1)
        if m <= 0:
            return
        keys = track.node_keys
        island = self._islands.get(robot)
        for j in range(m):
            k = keys[j]
            self._guess.pop(k, None)
            self._initial.pop(k, None)
            seg = self._segments.pop((k, keys[j + 1]), None)
            if island is not None:
                island.values.pop(k, None)
                if seg is not None and seg[0] == "island":
                    island.factors[seg[1]] = None
        if island is not None:
            # the island's odometry frame is now reached through the oldest node kept: its value in that
            # frame and the covariance of the dead reckoning to it (factors.odometry.compose)
            _, _, cov = self._anchor.get(robot, (keys[0], None, np.zeros((3, 3))))
            delta, dcov = track.integrate(track.node_stamps[0], track.node_stamps[m])
            self._anchor[robot] = (keys[m], island.values[keys[m]], compose(IDENTITY, cov, delta, dcov)[1])
        track.forget_nodes(m)
        if island is not None:
            island.held[:] = [o for o in island.held if o.stamp_ns >= track.pruned_until_ns]
            self._compact_island(track, island)

    def _prune_islands(self, horizon_ns: int) -> None:
        """Unlinked robots are outside the smoother: forget their nodes older than the horizon (on the
        smoother's time, FleetClock)."""
        for robot, island in self._islands.items():
            track = self.tracks[robot]
            m = bisect_left(track.node_stamps, horizon_ns + self._clock.shift.get(robot, 0))
            if m > 0:
                self._drop_nodes(robot, track, m)

    def _compact_island(self, track, island) -> None:
        """Rewrite an island's factor list without the forgotten entries once they are most of it."""
        live = sum(f is not None for f in island.factors)
        if len(island.factors) < 2 * live + 16:
            return
        remap: dict[int, int] = {}
        new: list = []
        for i, f in enumerate(island.factors):
            if f is not None:
                remap[i] = len(new)
                new.append(f)
        island.factors[:] = new
        keys = track.node_keys
        for a, b in zip(keys, keys[1:]):  # a robot's segments join consecutive nodes
            seg = self._segments.get((a, b))
            if seg is not None and seg[0] == "island":
                self._segments[(a, b)] = ("island", remap[seg[1]])
