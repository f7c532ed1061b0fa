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
timestamp < current - lag, current = the largest timestamp held), so the graph can read what it
needs from a key before it goes (ref_T_odom's last value and marginal, estimator.frames) and forget
the key after (estimator.timeline, estimator.landmarks, estimator.island_manager).

Dedup remembers, per (robot, boot_id), the seqs of the last `window` of stamps plus a high-water
mark of the forgotten ones: memory bounded by rate x window instead of growing per message.

FleetClock keeps each robot's newest stamp (the late window is per robot) and the smoother's time
of each robot: its own stamps, shifted once it jumps ahead of every other robot (and of its own
stream) by more than the late window, or starts that far behind them, so that one robot's clock
cannot make the smoother marginalise the others' nodes (see FleetClock).
"""

from __future__ import annotations

import heapq
from collections import deque
from collections.abc import Callable, Iterable, Mapping

import gtsam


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
        self.isam = self.smoother.getISAM2()  # the smoother's own (a reference: updates reach it)
        self._untold: dict[int, float] = {}  # timestamps of keys added since the smoother's last update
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

    def update(self, graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, params: gtsam.ISAM2UpdateParams,
               ts: dict[int, float], gone: list[int]) -> list[int]:
        """One update; returns the new factors' indices. `ts`, `gone` from plan(); `params` the
        iSAM2 update's (removed factors, the keys kept in the root clique).

        An update that marginalises goes through the smoother (it orders the leaving keys first and
        marginalises them as leaves); any other goes to its iSAM2 directly, with `params`, and the
        new keys' timestamps wait (`_untold`) until the smoother's next update: a timestamp matters
        to the smoother only when it decides what to marginalise."""
        if self._due:  # the smoother marginalises in this update only: a call from outside (e.g. a
            # settling smoother.update()) must not take keys the Python side still holds
            untold, self._untold = {**self._untold, **ts}, {}
            self.smoother.setSmootherLag(self.lag_s)
            try:
                self.smoother.update(graph, values, untold, list(params.removeFactorIndices))
            finally:
                self.smoother.setSmootherLag(_NEVER)
            indices = list(self.smoother.getISAM2Result().getNewFactorsIndices())
        else:
            indices = list(self.isam.update(graph, values, params).getNewFactorsIndices())
            self._untold.update(ts)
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
        return indices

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

    def solver_stamps(self, stamps: Mapping[int, int], robot_of: Callable[[int], str | None]) -> Mapping[int, int]:
        """Variables' stamps (key -> stamp [ns]) on the smoother's time: a robot off the fleet's clock
        has its nodes shifted (`robot_of(key)`: the robot of a node, None for a landmark)."""
        if not self.shift:
            return stamps
        return {k: self.smoother_ns(robot_of(k), s) for k, s in stamps.items()}
