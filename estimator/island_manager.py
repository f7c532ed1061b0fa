"""Which measurements wait, which islands they feed, and when an island merges (docs/architecture.md
§5.2, §5.4).

A measurement waits until the odometry of every robot it involves covers its stamp (`wait`,
`release`). A covered measurement that touches an unlinked robot is held by that robot's island
(`hold`); one between an island and the reference frame is also link evidence (estimator.islands
.link_evidence at the current values): a relative pose gives ref_T_odom at once, a point
correspondence feeds the island's Aligner (estimator.bootstrap), a range its RangeAligner
(estimator.range_bootstrap). Once either determines the frame, `try_link` returns the merge as an
IslandMerge for the graph to queue: the island's node values moved into the reference frame,
T = ref_T_odom odom_T_k, its odometry factors (frame-free: between factors), in bounded mode a loose
prior at the alignment, and the held measurements to replay.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Iterable, Mapping
from dataclasses import dataclass

import gtsam
import numpy as np

from fleetloc.estimator.bootstrap import Aligner
from fleetloc.estimator.bounded import FleetClock
from fleetloc.estimator.graph_config import GraphConfig
from fleetloc.estimator.islands import Island, link_evidence
from fleetloc.estimator.landmarks import Landmarks
from fleetloc.estimator.pending import MessageId, Segment
from fleetloc.estimator.range_bootstrap import RangeAligner, RangeEvidence
from fleetloc.estimator.timeline import Timeline
from fleetloc.estimator.track import Xyt
from fleetloc.estimator.waiting import Waiting
from fleetloc.factors import Observation
from fleetloc.factors.odometry import xyt

#: a range-only alignment waits for this many ranges per point a point alignment needs
#: (GraphConfig.align_min_inliers): a range fixes one number where a point fixes two, and one more
#: per point because a few ranges can fit a wrong frame (estimator.range_bootstrap)
RANGES_PER_POINT = 3
#: bounded mode: the island-merge prior's sigmas over the alignment's thresholds (see `merge`)
MERGE_PRIOR_SCALE = 10.0


@dataclass(frozen=True)
class IslandMerge:
    """What merging an island adds to the next update, in the order it is queued.

    values:   (node key, pose in the reference frame, stamp [ns]) of each of the island's nodes
    segments: its odometry factors, each with the segment (key_a, key_b) it joins
    prior:    bounded mode: a loose prior on its oldest node at the alignment (see IslandManager.merge)
    held:     the measurements it held, to replay into the graph now that it is linked
    by:       how its frame was found ("relative pose", "point alignment", "range alignment")
    """

    robot: str
    ref_T_odom: Xyt
    values: tuple[tuple[int, gtsam.Pose2, int], ...]
    segments: tuple[tuple[gtsam.NonlinearFactor, Segment], ...]
    prior: gtsam.NonlinearFactor | None
    held: tuple[Observation, ...]
    by: str


class IslandManager:
    """The waiting measurements and the islands of unlinked robots (module docstring)."""

    def __init__(self, config: GraphConfig, timeline: Timeline, landmarks: Landmarks, bounded: bool,
                 stats: Counter) -> None:
        self.config, self.stats = config, stats
        self._timeline, self._landmarks, self._bounded = timeline, landmarks, bounded
        self._islands: dict[str, Island] = {}  # unlinked robot -> its island
        #: measurements waiting for odometry coverage, with the robots whose odometry they need
        self._waiting = Waiting()
        # held measurements already turned into factors -> their stamp (see `first_replay`)
        self._replayed: dict[MessageId, int] = {}

    # ------------------------------------------------------------------ reads
    def __contains__(self, robot: str) -> bool:
        return robot in self._islands

    @property
    def robots(self) -> frozenset[str]:
        """The robots still in their own odometry frame."""
        return frozenset(self._islands)

    @property
    def held_count(self) -> int:
        return sum(len(i.held) for i in self._islands.values())

    @property
    def waiting_count(self) -> int:
        return len(self._waiting)

    # ------------------------------------------------------------------ waiting for odometry
    def wait(self, obs: Observation) -> None:
        """A measurement waits until the odometry of every robot it involves covers its stamp."""
        self._waiting.add(obs)

    def release(self, clock: FleetClock, max_wait_ns: int | None = None,
                advanced: Iterable[str] | None = None) -> list[tuple[Observation, list[str]]]:
        """The waiting measurements the robots' odometry now covers, in arrival order, to apply now.
        `advanced`: the robots whose odometry moved since the last call (after one message, its
        robot or none: only measurements waiting for them can be released, estimator.waiting); None:
        any robot's may have.

        With `max_wait_ns`: one still uncovered when the newest stamp of the robots it involves is that
        far past it (a robot whose odometry stopped) is dropped and counted; their clock, not the
        fleet's, so a robot whose clock runs ahead does not time the others' measurements out."""
        if not len(self._waiting):
            return []
        tracks = self._timeline.tracks
        ready = self._waiting.release(tracks, advanced)
        if max_wait_ns is not None:
            def expired(entry: tuple[Observation, list[str]]) -> bool:
                newest = clock.latest(entry[1])
                return newest is not None and entry[0].stamp_ns < newest - max_wait_ns
            dropped = self._waiting.drop(expired)
            if dropped:
                self.stats["odometry_timeout"] += dropped
        return ready

    # ------------------------------------------------------------------ islands
    def open(self, robot: str) -> None:
        """`robot` starts in its own island (its first node the origin of its local frame)."""
        cfg = self.config
        self._islands[robot] = Island(
            Aligner(cfg.align_min_inliers, cfg.align_min_inlier_fraction, cfg.align_min_spread_m,
                    cfg.align_inlier_m),
            RangeAligner(min_ranges=RANGES_PER_POINT * cfg.align_min_inliers,
                         min_inlier_fraction=cfg.align_min_inlier_fraction, inlier_m=cfg.align_inlier_m))

    def hold(self, obs: Observation, robots: list[str]) -> None:
        """The islands of `robots` hold `obs` until they merge."""
        for r in robots:
            self._islands[r].held.append(obs)

    def first_replay(self, obs: Observation) -> bool:
        """Whether a replayed held measurement is replayed for the first time. One between two
        islands is held by both; merging one can merge the other inside the replay, so it may come up
        twice: its factors go in once."""
        if obs.message_id in self._replayed:
            return False
        self._replayed[obs.message_id] = obs.stamp_ns
        return True

    def try_link(self, robot: str, obs: Observation) -> IslandMerge | None:
        """Feed one measurement between `robot`'s island and the reference frame to the island; the
        merge once its frame is determined."""
        evidence = self._evidence(robot, obs)
        ref_T_odom, by = None, None
        if isinstance(evidence, gtsam.Pose2):
            ref_T_odom, by = xyt(evidence), "relative pose"
        elif isinstance(evidence, RangeEvidence):  # a new range: solve again when due, confirmed
            ranges = self._islands[robot].ranges
            ranges.add(evidence)
            ref_T_odom, by = ranges.try_solve(), "range alignment"
        elif evidence is not None:  # a new point: solve again
            aligner = self._islands[robot].aligner
            aligner.add(*evidence)
            ref_T_odom, by = aligner.solve(), "point alignment"
        return None if ref_T_odom is None else self.merge(robot, ref_T_odom, by)

    def _evidence(self, robot: str, obs: Observation):
        """estimator.islands.link_evidence of a measurement between `robot`'s island and the reference
        frame, at the current values (the nodes at its stamp made if needed)."""
        timeline = self._timeline
        observer = timeline.value(timeline.ensure_node(obs.robot, obs.stamp_ns))
        if obs.target_kind == "landmark":
            target = self._landmarks.point(self._landmarks.key(obs.target))
        else:
            target = timeline.value(timeline.ensure_node(obs.target, obs.stamp_ns))
        return link_evidence(obs, robot == obs.robot, observer, target)

    def realign(self, robot: str) -> None:
        """Rebuild an island's point correspondences and ranges from its held measurements at the
        current values (after its node values moved). Bounded mode: a held measurement of a robot
        whose nodes at its stamp were forgotten has no value to rebuild from (and its factors could
        not go in at a merge either): it is dropped."""
        island = self._islands[robot]
        island.aligner.clear()
        island.ranges.clear()
        island.held = [obs for obs in island.held if not self._timeline.too_old(obs)]
        linked = self._timeline.linked
        for obs in island.held:
            if all(r in linked for r in obs.robots() if r != robot):
                evidence = self._evidence(robot, obs)
                if isinstance(evidence, tuple):
                    island.aligner.add(*evidence)
                elif isinstance(evidence, RangeEvidence):
                    island.ranges.add(evidence)

    def merge(self, robot: str, ref_T_odom: Xyt, by: str) -> IslandMerge:
        """Close `robot`'s island: its local frame moved into the reference frame by ref_T_odom.

        Bounded mode: the measurements that aligned the island may have left the window, and only
        those still in it are replayed, which can leave the merged nodes without a gauge (one
        range-bearing fixes 2 of 3 DOF: the solver then finds the system indeterminate). A prior at
        the alignment keeps it determinate. The replayed measurements are the ones that made the
        alignment, so any information in the prior is counted twice: its sigmas are
        MERGE_PRIOR_SCALE times the alignment's inlier threshold (position) and that over half the
        required spread (heading); as tight as the threshold it makes the merged frame's sigma 2-3x
        too small where the frame is known to decimetres."""
        t = gtsam.Pose2(*ref_T_odom)
        island = self._islands.pop(robot)
        track = self._timeline.tracks[robot]
        stamps = dict(zip(track.node_keys, track.node_stamps))
        local, factors = self._timeline.local_frame(robot)
        moved = {key: t.compose(value) for key, value in local.items()}
        prior = None
        if self._bounded and local:
            cfg = self.config
            first = next(k for k in track.node_keys if k in local)
            sigmas = MERGE_PRIOR_SCALE * np.array([cfg.align_inlier_m, cfg.align_inlier_m,
                                                   cfg.align_inlier_m / max(0.5 * cfg.align_min_spread_m, 1e-3)])
            prior = gtsam.PriorFactorPose2(first, moved[first], gtsam.noiseModel.Diagonal.Sigmas(sigmas))
            self.stats["island_merge_priors"] += 1
        self.stats["islands_merged"] += 1
        return IslandMerge(robot, ref_T_odom, tuple((k, v, stamps[k]) for k, v in moved.items()),
                           tuple(factors), prior, tuple(island.held), by)

    # ------------------------------------------------------------------ bounded mode
    def forget(self, horizon_ns: int, shift: Mapping[str, int]) -> None:
        """After the window moved to `horizon_ns` (smoother time; `shift` each robot's offset to it,
        estimator.bounded.FleetClock): drop the held measurements older than their robot's oldest
        node kept, and the replay memory older than the window."""
        for robot, island in self._islands.items():
            pruned = self._timeline.tracks[robot].pruned_until_ns
            if pruned is not None:
                island.held[:] = [o for o in island.held if o.stamp_ns >= pruned]
        if self._replayed:
            for mid in [m for m, t in self._replayed.items() if t < horizon_ns + shift.get(m[0], 0)]:
                del self._replayed[mid]
