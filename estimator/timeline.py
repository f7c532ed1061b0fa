"""Tracks, nodes and segments: every pose variable's life, from the odometry that places it to the
window that forgets it (docs/architecture.md §5.1, §5.2, §5.9).

Nodes sit on a keyframe grid every `keyframe_s` from a robot's first odometry stamp plus one at each
measurement stamp (`ensure_node`); one odometry factor, a *segment*, joins consecutive nodes: the
odometry integrated between their stamps. A node between two others splits their segment; late
odometry that fills a gap re-integrates the segments across it. Each segment is tagged with where
its factor is: ("new", pending slot), ("isam", solver index) or ("island", local-frame index).

A linked robot's new values and segments are queued in the PendingUpdate; once in the solver a
node's value is its insertion guess, refreshed for each robot's latest node after every update
(`read_latest`), so nothing is read back from the solver but the latest nodes (~1 ms a read). An
unlinked robot's live in its LocalFrame, its own odometry frame, until its island merges
(estimator.island_manager) and `link_frame` queues them in the reference frame.

Bounded mode: `forget` drops the state of the nodes the smoother marginalised, `prune_local` cuts the
local frames to the window; an unlinked robot's frame is then reached through its oldest node kept
(`anchor_of`, read by estimator.frames).
"""

from __future__ import annotations

from bisect import bisect_left, bisect_right
from collections import Counter
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field

import gtsam
import numpy as np

from fleetloc.estimator.backend import MarginalCache
from fleetloc.estimator.graph_config import GraphConfig
from fleetloc.estimator.keys import KeyRegistry
from fleetloc.estimator.pending import PendingUpdate, Segment
from fleetloc.estimator.track import IDENTITY, Track, Xyt, pose_after_node
from fleetloc.factors import Observation, Odometry
from fleetloc.factors.odometry import between_factor, compose


@dataclass
class LocalFrame:
    """An unlinked robot's nodes in its own odometry frame: their values and its odometry factors
    (None where a segment was split or forgotten)."""

    values: dict[int, gtsam.Pose2] = field(default_factory=dict)
    factors: list[gtsam.NonlinearFactor | None] = field(default_factory=list)


@dataclass(frozen=True)
class OdometryTaken:
    """What taking one odometry message did: `first_key` the first node of the track it started (the
    caller decides its frame), `rechained` late odometry moved an unlinked robot's values."""

    first_key: int | None = None
    rechained: bool = False


class Timeline:
    """Tracks, nodes and segments of every robot (module docstring)."""

    def __init__(self, config: GraphConfig, keys: KeyRegistry, pending: PendingUpdate,
                 reads: MarginalCache, stats: Counter) -> None:
        self.config = config
        self.keys, self.stats = keys, stats
        self._pending, self._reads = pending, reads
        self._late_ns = int(config.late_window_s * 1e9)
        self._step_ns = int(config.keyframe_s * 1e9)
        cfg = config  # a gap longer than gap_still_s is unknown motion (estimator.track)
        self._gap = {} if cfg.gap_still_s is None else {"gap_still_ns": int(cfg.gap_still_s * 1e9), "gap_cov_rate":
                                                         np.diag([cfg.gap_sigma_xy ** 2] * 2 + [cfg.gap_sigma_theta ** 2])}
        self.tracks: dict[str, Track] = {}
        #: robots whose nodes are in the reference frame (the solver's); the others have a LocalFrame
        self.linked: set[str] = set()
        #: robot -> the stamp of its first node (its start), kept when bounded mode forgets the node
        self.first_node_ns: dict[str, int] = {}
        self._local: dict[str, LocalFrame] = {}
        self._next_node: Counter = Counter()
        self._next_keyframe: dict[str, int] = {}
        self._segments: dict[Segment, tuple[str, int]] = {}
        self._latest: dict[str, tuple[int, int, gtsam.Pose2]] = {}  # robot -> (stamp, key, pose)
        # the last value known of every pose in the solver (module docstring)
        self._guess: dict[int, gtsam.Pose2] = {}
        # the initial guess of every variable as it entered the solver (the batch solve starts there)
        self._initial: dict[int, gtsam.Pose2 | np.ndarray] = {}
        self._anchor: dict[str, tuple[int, gtsam.Pose2, np.ndarray]] = {}  # bounded mode: anchor_of

    # ------------------------------------------------------------------ odometry
    def take_odometry(self, odo: Odometry) -> OdometryTaken | None:
        """Add an odometry message to its track; None if refused (counted): too late for a forgotten
        window, before the first node, or overlapping the track."""
        track = self.tracks.get(odo.robot)
        if track is None:
            track = self.tracks[odo.robot] = Track(odo.robot, **self._gap)
        if track.pruned_until_ns is not None and odo.start_ns < track.pruned_until_ns:
            self.stats["too_late"] += 1
            return None
        if track.node_keys and odo.stamp_ns <= track.node_stamps[0]:
            # before the robot's first node (its start or island origin): nothing in the graph reads it
            self.stats["odometry_before_first_node"] += 1
            return None
        if not track.add(odo):
            self.stats["odometry_overlap"] += 1
            return None
        if not track.node_keys:
            key = self._new_key(odo.robot)
            track.insert_node(odo.start_ns, key)
            self.first_node_ns[odo.robot] = odo.start_ns
            self._next_keyframe[odo.robot] = odo.start_ns
            return OdometryTaken(first_key=key)
        if odo.start_ns < track.node_stamps[-1]:
            return OdometryTaken(rechained=self._reintegrate(track, odo.start_ns, odo.stamp_ns))
        return OdometryTaken()

    def place_keyframes(self, odo: Odometry) -> None:
        """The keyframe nodes the odometry now covers (module docstring: the grid makes late data give
        the in-order graph). Grid points in a gap longer than the late window that this interval ends
        are skipped (counted): a silence or a clock jump is one unknown-motion segment, not a node per
        keyframe_s (shorter gaps keep theirs: late odometry may still fill them)."""
        track, step, robot = self.tracks[odo.robot], self._step_ns, odo.robot
        if (odo.stamp_ns == track.ends[-1] and len(track.ends) > 1
                and odo.start_ns - track.ends[-2] > self._late_ns):
            skip = (odo.start_ns - self._next_keyframe[robot]) // step
            if skip > 0:
                self._next_keyframe[robot] += skip * step
                self.stats["keyframes_skipped_in_gaps"] += skip
        while self._next_keyframe[robot] + step <= track.covered_until_ns:
            self._next_keyframe[robot] += step
            self.ensure_node(robot, self._next_keyframe[robot])

    def too_old(self, obs: Observation, robots: Iterable[str] | None = None) -> bool:
        """Bounded mode: a robot the measurement involves (`robots`, default all of them) has forgotten
        its nodes at the stamp."""
        for r in obs.robots() if robots is None else robots:
            track = self.tracks.get(r)
            if track is not None and track.pruned_until_ns is not None and obs.stamp_ns < track.pruned_until_ns:
                return True
        return False

    # ------------------------------------------------------------------ frames of a track's first node
    def start_linked(self, robot: str, key: int, value: gtsam.Pose2, stamp_ns: int,
                     factor: gtsam.NonlinearFactor) -> None:
        """`robot`'s first node enters the reference frame at `value`, tied by `factor` (the prior of a
        given start, or a reboot's bridge to its previous life)."""
        self.linked.add(robot)
        self._pending.put(key, value, stamp_ns)
        self._pending.add_factor(factor)

    def start_local(self, robot: str, key: int) -> None:
        """`robot`'s first node is the origin of its own odometry frame (an island)."""
        self._local[robot] = LocalFrame({key: gtsam.Pose2()})

    def local_frame(self, robot: str) -> tuple[Mapping[int, gtsam.Pose2], list[tuple[gtsam.NonlinearFactor, Segment]]]:
        """An unlinked robot's node values in its odometry frame (in the order placed) and its odometry
        factors still standing, each with the segment it joins."""
        frame = self._local[robot]
        return frame.values, [(f, (f.keys()[0], f.keys()[1])) for f in frame.factors if f is not None]

    def local_size(self, robot: str) -> tuple[int, int]:
        """(node values, factor slots) an unlinked robot's local frame holds (bounded memory)."""
        frame = self._local[robot]
        return len(frame.values), len(frame.factors)

    def link_frame(self, robot: str, values: Iterable[tuple[int, gtsam.Pose2, int]],
                   segments: Iterable[tuple[gtsam.NonlinearFactor, Segment]]) -> None:
        """An unlinked robot enters the reference frame: its local frame is replaced by `values`
        (key, pose in the reference frame, stamp) and `segments` queued for the solver."""
        del self._local[robot]
        for key, value, stamp in values:
            self._pending.put(key, value, stamp)
        self.linked.add(robot)
        for factor, seg in segments:
            self._segments[seg] = ("new", self._pending.add_factor(factor, seg))

    # ------------------------------------------------------------------ nodes
    def _new_key(self, robot: str) -> int:
        n = self._next_node[robot]
        self._next_node[robot] = n + 1
        return self.keys.pose(robot, n)

    def ensure_node(self, robot: str, stamp_ns: int) -> int:
        """The key of robot's node at exactly stamp_ns, creating it (and splitting a segment): its value
        dead-reckoned from the node before, T_a D(a, t)."""
        track = self.tracks[robot]
        key = track.node_at(stamp_ns)
        if key is not None:
            return key
        before, after = track.neighbours(stamp_ns)
        if before is None:
            raise ValueError(f"{robot}: stamp {stamp_ns} before its first odometry")
        key = self._new_key(robot)
        ka, ta = track.node_keys[before], track.node_stamps[before]
        delta, cov = track.integrate(ta, stamp_ns)
        value = self.value(ka).compose(gtsam.Pose2(*delta))
        if robot in self.linked:
            self._pending.put(key, value, stamp_ns)
        else:
            self._local[robot].values[key] = value
        if after is not None:
            kb, tb = track.node_keys[after], track.node_stamps[after]
            self._drop_segment(robot, ka, kb)
            self.stats["segment_split"] += 1
            d2, c2 = track.integrate(stamp_ns, tb)
            self._add_segment(robot, key, kb, d2, c2)
        self._add_segment(robot, ka, key, delta, cov)
        track.insert_node(stamp_ns, key)
        return key

    def _reintegrate(self, track: Track, start_ns: int, end_ns: int) -> bool:
        """Late odometry filled [start_ns, end_ns] after nodes were placed around it: re-integrate
        every segment between consecutive nodes that overlaps it (they had taken it as a gap), and
        the dead-reckoned values after it. Returns whether the robot is unlinked (its values moved)."""
        stamps, keys = track.node_stamps, track.node_keys
        first = max(bisect_right(stamps, start_ns) - 1, 0)
        last = min(bisect_left(stamps, end_ns), len(stamps) - 1)
        for a in range(first, last):
            ka, kb = keys[a], keys[a + 1]
            self._drop_segment(track.robot, ka, kb)
            delta, cov = track.integrate(stamps[a], stamps[a + 1])
            self._add_segment(track.robot, ka, kb, delta, cov)
            self.stats["segment_reintegrated"] += 1
        # the values after `first` were dead-reckoned through the gap: chain them again where they are
        # guesses of ours (a local frame's; a linked robot's not yet in the solver, which owns the rest)
        frame = self._local.get(track.robot)
        for a in range(first, len(keys) - 1):
            kb = keys[a + 1]
            if frame is None and kb not in self._pending:
                continue
            value = pose_after_node(track, a, stamps[a + 1], self.value(keys[a]), None)[0]
            if frame is not None:
                frame.values[kb] = value
            else:
                self._pending.put(kb, value)
        return frame is not None

    def loosen(self, robot: str, start_ns: int, end_ns: int, sigma: Xyt) -> int:
        """A linked robot's odometry over [start_ns, end_ns] is broken (estimator.fault_checks `jump`):
        each segment between consecutive nodes that overlaps it is replaced by one with `sigma`
        (m, m, rad) added to its covariance. Returns the number of segments loosened."""
        track = self.tracks.get(robot)
        if track is None or robot not in self.linked:
            return 0
        stamps, keys = track.node_stamps, track.node_keys
        first = max(bisect_right(stamps, start_ns) - 1, 0)
        last = min(bisect_left(stamps, end_ns), len(stamps) - 1)
        extra = np.diag(np.square(np.asarray(sigma, dtype=float)))
        n = 0
        for a in range(first, max(last, first + 1)):
            ka, kb = keys[a], keys[a + 1] if a + 1 < len(keys) else None
            if kb is None or (ka, kb) not in self._segments:
                continue
            self._drop_segment(robot, ka, kb)
            delta, cov = track.integrate(stamps[a], stamps[a + 1])
            self._add_segment(robot, ka, kb, delta, cov + extra)
            n += 1
        self.stats["segment_loosened"] += n
        return n

    def _add_segment(self, robot: str, ka: int, kb: int, delta: Xyt, cov: np.ndarray) -> None:
        factor = between_factor(ka, kb, delta, cov)
        if robot in self.linked:
            self._segments[(ka, kb)] = ("new", self._pending.add_factor(factor, (ka, kb)))
        else:
            frame = self._local[robot]
            frame.factors.append(factor)
            self._segments[(ka, kb)] = ("island", len(frame.factors) - 1)

    def _drop_segment(self, robot: str, ka: int, kb: int) -> None:
        where, i = self._segments.pop((ka, kb))
        if where == "new":
            self._pending.cancel(i)
        elif where == "isam":
            self._pending.remove(i)
        else:
            self._local[robot].factors[i] = None

    def value(self, key: int) -> gtsam.Pose2:
        """Current pose of a node: pending (not yet in the solver), in a local frame, or the solver's."""
        v = self._pending.get(key)
        if v is None and self._local:
            frame = self._local.get(self.keys.robot_of(key))
            v = frame.values.get(key) if frame is not None else None
        if v is None:
            v = self._guess.get(key)
        return v if v is not None else self._reads.pose(key)

    def node_estimate(self, robot: str, key: int) -> gtsam.Pose2:
        """The solver's current estimate of a node in it: the robot's latest as read after the update,
        an older one read now (`value` has only its guess from when it was the latest)."""
        latest = self._latest.get(robot)
        if latest is not None and latest[1] == key:
            return latest[2]
        return self._reads.pose(key)

    def in_solver(self, key: int) -> bool:
        """Whether a linked robot's node is in the solver (not pending, not forgotten)."""
        return key not in self._pending and key in self._guess

    # ------------------------------------------------------------------ updates
    def entered(self, values: Iterable[tuple[int, gtsam.Pose2 | np.ndarray]]) -> None:
        """The pending variables are going into the solver: keep each one's initial value."""
        for key, v in values:
            self._initial[key] = v
            if isinstance(v, gtsam.Pose2):
                self._guess[key] = v

    def placed(self, segments: Iterable[tuple[Segment, int]]) -> None:
        """The update placed the pending segments at these solver indices."""
        for seg, index in segments:
            self._segments[seg] = ("isam", index)

    def read_latest(self) -> None:
        """Read each linked robot's latest node from the solver (the only read an update needs)."""
        for robot in self.linked:
            track = self.tracks.get(robot)
            if track and track.node_keys:
                key = track.node_keys[-1]
                p = self._reads.pose(key)
                self._latest[robot] = (track.node_stamps[-1], key, p)
                self._guess[key] = p

    def newest_nodes(self) -> tuple[int, ...]:
        """Each linked robot's newest node (pending or in the solver): after the next update, the
        robots' present poses, which every estimate and most gate tests read."""
        return tuple(track.node_keys[-1] for robot, track in self.tracks.items()
                     if robot in self.linked and track.node_keys)

    @property
    def initial(self) -> Mapping[int, gtsam.Pose2 | np.ndarray]:
        """Every variable's initial value as it entered the solver (kept while it is there)."""
        return self._initial

    def window_keep(self) -> list[int]:
        """The nodes a fixed-lag update holds even when older than the lag: each linked robot's newest
        node, pending or held, and its newest one held (a robot that stops publishing keeps its last
        pose)."""
        keep = []
        for robot, track in self.tracks.items():
            if robot in self.linked and track.node_keys:
                keep.append(track.node_keys[-1])
                held = next((k for k in reversed(track.node_keys) if k not in self._pending), None)
                if held is not None:
                    keep.append(held)
        return keep

    def footprint(self) -> dict[str, int]:
        """What the Python side holds (bounded mode cuts each to the window): nodes, odometry
        intervals, node guesses, segments, and the nodes ever created."""
        return {"nodes": sum(len(t.node_keys) for t in self.tracks.values()),
                "odometry": sum(len(t.starts) for t in self.tracks.values()),
                "guesses": len(self._guess), "segments": len(self._segments),
                "nodes_created": sum(self._next_node.values())}

    # ------------------------------------------------------------------ forgetting (bounded mode)
    def anchor_of(self, robot: str) -> tuple[int, gtsam.Pose2 | None, np.ndarray | None]:
        """(key, odom_T_key, S) the robot's odometry frame is reached through: its first node (None,
        None) until bounded mode cut its local frame, then the oldest node kept, at odom_T_key in
        that frame with dead-reckoning covariance S [m^2, rad^2]."""
        track = self.tracks[robot]
        return self._anchor.get(robot, (track.node_keys[0], None, None))

    def forget(self, gone: frozenset[int]) -> None:
        """Drop the Python state of marginalised keys (each robot's oldest nodes, landmark copies)."""
        if not gone:
            return
        for robot in {self.keys.robot_of(k) for k in gone}:
            track = self.tracks.get(robot)
            if robot is None or track is None:
                continue
            last = max((i for i, k in enumerate(track.node_keys) if k in gone), default=-1)
            if last >= 0:
                self._drop_nodes(robot, track, last + 1)
        for k in gone:
            if self.keys.is_landmark_copy(k):
                self._initial.pop(k, None)

    def prune_local(self, horizon_ns: int, shift: Mapping[str, int]) -> None:
        """Unlinked robots are outside the smoother: forget their nodes older than the horizon (on the
        smoother's time, estimator.bounded.FleetClock: a robot's stamps minus its shift)."""
        for robot in self._local:
            track = self.tracks[robot]
            m = bisect_left(track.node_stamps, horizon_ns + shift.get(robot, 0))
            if m > 0:
                self._drop_nodes(robot, track, m)

    def _drop_nodes(self, robot: str, track: Track, m: int) -> None:
        """Forget the m oldest nodes of a track (never its newest): guesses, segments, initial values."""
        m = min(m, len(track.node_keys) - 1)
        if m <= 0:
            return
        keys = track.node_keys
        frame = self._local.get(robot)
        for j in range(m):
            k = keys[j]
            self._guess.pop(k, None)
            self._initial.pop(k, None)
            seg = self._segments.pop((k, keys[j + 1]), None)
            if frame is not None:
                frame.values.pop(k, None)
                if seg is not None and seg[0] == "island":
                    frame.factors[seg[1]] = None
        if frame is not None:
            # the odometry frame is now reached through the oldest node kept: its value in that frame and
            # the covariance of the dead reckoning to it (factors.odometry.compose)
            _, _, cov = self._anchor.get(robot, (keys[0], None, np.zeros((3, 3))))
            delta, dcov = track.integrate(track.node_stamps[0], track.node_stamps[m])
            self._anchor[robot] = (keys[m], frame.values[keys[m]], compose(IDENTITY, cov, delta, dcov)[1])
        track.forget_nodes(m)
        if frame is not None:
            self._compact(track, frame)

    def _compact(self, track: Track, frame: LocalFrame) -> None:
        """Rewrite a local frame's factor list without the forgotten entries once they are most of it."""
        live = sum(f is not None for f in frame.factors)
        if len(frame.factors) < 2 * live + 16:
            return
        remap: dict[int, int] = {}
        new: list = []
        for i, f in enumerate(frame.factors):
            if f is not None:
                remap[i] = len(new)
                new.append(f)
        frame.factors[:] = new
        keys = track.node_keys
        for a, b in zip(keys, keys[1:]):  # a robot's segments join consecutive nodes
            seg = self._segments.get((a, b))
            if seg is not None and seg[0] == "island":
                self._segments[(a, b)] = ("island", remap[seg[1]])

