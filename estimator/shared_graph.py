"""SharedGraph: the one owner of gtsam.ISAM2 (DESIGN.md section 5).

What it does with each observation:
- Odometry goes to the robot's Track; keyframe nodes sit on a fixed grid every `keyframe_s`.
  Between consecutive nodes the odometry is integrated into one BetweenFactorPose2 with propagated
  covariance (factors.odometry.between_factor).
- A measurement at stamp t waits (bounded by the window) until the odometry of every robot it
  involves covers t; then each robot gets a node at exactly t. A t between two existing nodes splits
  that odometry segment: the old factor is removed (iSAM2 factor removal) and two are added.
- Frames: the reference robot (if any) is anchored by a prior at `reference_pose`; landmarks with a
  LandmarkPosition are in the reference frame. Every other robot starts in its own island (its own
  odometry frame, kept out of iSAM2: an island has no information about the reference frame). A
  measurement that ties an island to the reference frame feeds its Aligner (estimator.bootstrap), a
  range its RangeAligner (estimator.range_bootstrap); once either alignment is determined the
  island's nodes are transformed by ref_T_odom and merged, and its held measurements are replayed
  into the graph.
- Duplicates (same robot, boot_id, seq) are ignored; robust kernels wrap inter-robot factors.
- Gate (estimator.gating, GraphConfig.gate_chi2, on by default): a measurement between linked robots whose
  innovation fails the EKF baseline's chi-square test at the current estimate is refused ("gated"),
  unless its observer had `gate_lockout` refused in a row (then it is taken: no lock-out). One that
  passed a tight gate goes in Gaussian, as in the EKF; the rest keep the robust kernel.
- Odometry gaps: a short one continues the interval before it; one longer than `gap_still_s` is
  unknown motion (covariance growing with its length), so a robot that drove on while silent is
  taken back by the gate when it returns. Late odometry that fills a gap re-integrates the segments
  across it. Keyframes are skipped in gaps longer than the late window (a clock jump).
- `flush()` makes one isam.update for everything new and then reads only each robot's latest node.
- Bounded cost (GraphConfig.lag_s, estimator.bounded): iSAM2 becomes gtsam's fixed-lag smoother,
  nodes older than the lag are marginalised and forgotten here too; data older than the window
  is refused and counted ("too_late"). lag_s=None keeps every node (the results above, unchanged).
"""

from __future__ import annotations

from bisect import bisect_left, bisect_right
from collections import Counter
from collections.abc import Callable

import gtsam
import numpy as np

from fleetloc import factors as kinds
from fleetloc.estimator.bootstrap import Aligner
from fleetloc.estimator.backend import Backend, MarginalCache, RecordingBackend, isam2_params, make_backend
from fleetloc.estimator.bounded import Dedup, FixedLagMixin, FleetClock
from fleetloc.estimator.gate import Gate
from fleetloc.estimator.gating import GatingMixin
from fleetloc.estimator.graph_config import ROBUST_KERNELS, GraphConfig
from fleetloc.estimator.graph_types import GraphDiagnostics, LinkInfo
from fleetloc.estimator.islands import Island, link_evidence
from fleetloc.estimator.keys import KeyRegistry
from fleetloc.estimator.pending import PendingUpdate, insert
from fleetloc.estimator.range_bootstrap import RangeAligner, RangeEvidence
from fleetloc.estimator.track import Track, Xyt, pose_after_node
from fleetloc.estimator.types import PoseEstimate
from fleetloc.factors import LandmarkPosition, Observation, Odometry
from fleetloc.factors.base import TargetedObservation
from fleetloc.factors.context import gaussian
from fleetloc.factors.odometry import between_factor, xyt

#: a range-only alignment waits for this many ranges per point a point alignment needs
#: (GraphConfig.align_min_inliers): a range fixes one number where a point fixes two, and one more
#: per point because a few ranges can fit a wrong frame (estimator.range_bootstrap)
RANGES_PER_POINT = 3
#: a reboot's gap is taken as at least this long [s] (see SharedGraph._bridge)
REBOOT_MIN_GAP_S = 1.0
#: bounded mode: the island-merge prior's sigmas over the alignment's thresholds (see _merge)
MERGE_PRIOR_SCALE = 10.0


def _pose(xyt: Xyt) -> gtsam.Pose2:
    return gtsam.Pose2(*xyt)



class SharedGraph(FixedLagMixin, GatingMixin):
    """Incremental multi-robot pose graph. Not thread-safe: one caller at a time. Observations may come
    in any order within the late window (GraphConfig.late_window_s); see the module docstring."""

    def __init__(self, config: GraphConfig | None = None) -> None:
        self.config = cfg = config or GraphConfig()
        params = isam2_params(cfg.relinearize_threshold, cfg.relinearize_skip, cfg.partial_relinearization_check,
                              reuse_slots=cfg.lag_s is not None)
        # bounded mode (estimator.bounded): the fixed-lag backend; every solver call goes through
        # self._backend (estimator.backend), the marginals read between updates through self._marginals
        self._solver = make_backend(cfg.lag_s, params, cfg.marginalize_every_s)
        self._backend: Backend = self._solver
        self._marginals = MarginalCache(self._backend)
        self._recorder: list | None = None
        self._late_ns = int(cfg.late_window_s * 1e9)
        self.keys = KeyRegistry()
        self.tracks: dict[str, Track] = {}
        self.linked: set[str] = set()
        #: robot -> the stamp of its first node (its start: where a given start pose is), kept when
        #: bounded mode forgets the node
        self.first_node_ns: dict[str, int] = {}
        #: robot -> (when it linked: the newest stamp [ns] seen then, or its first node's when its start
        #: was given; how: "start given", "relative pose", "point alignment" or "range alignment");
        #: estimator.links reports it
        self.linked_by: dict[str, tuple[int, str]] = {}
        self.stats: Counter = Counter()
        self._robust = {name: getattr(gtsam.noiseModel.mEstimator, cls) for name, cls in ROBUST_KERNELS.items()}
        self._gate = Gate(cfg.gate_chi2) if cfg.gate_chi2 is not None else None
        self._verified = (None if cfg.robust_verified is None
                          else _Weighted(self, cfg.robust_verified, cfg.robust_verified_k))
        self._gated_in_a_row: Counter = Counter()  # observer -> consecutive gated measurements
        self._next_node: Counter = Counter()
        self._next_keyframe: dict[str, int] = {}
        self._seen = Dedup()
        self._newest_ns = 0  # the fleet's newest stamp (reports when a robot linked)
        self._clock = FleetClock(self._late_ns)  # each robot's newest stamp: its late window (estimator.bounded)
        #: measurements waiting for odometry coverage, with the robots whose odometry they need
        self._waiting: list[tuple[Observation, list[str]]] = []
        self._islands: dict[str, Island] = {}  # unlinked robot -> its island (estimator.islands)
        # held measurements already turned into factors -> their stamp
        self._replayed: dict[tuple[str, str, int], int] = {}
        self._landmarks: dict[str, int] = {}
        self._landmarks_in: set[int] = set()  # landmark keys in iSAM2 (not their copies)
        # surveyed landmark key -> (position, prior noise) its copies get (GraphConfig.surveyed_landmark_sigma_m)
        self._surveyed: dict[int, tuple[np.ndarray, gtsam.noiseModel.Base]] = {}
        self._n_copies = 0
        # the next iSAM2 update: its factors, and the values not yet in iSAM2 (new linked nodes and
        # landmarks, reference frame) with their stamps; the message ids of the measurements and
        # landmarks whose factors it carries: when iSAM2 fails the update, these are the suspects
        # (FusionCore quarantines them, estimator.containment)
        self._pending = PendingUpdate()
        # bounded mode: robot -> (key, odom_T_key, its dead-reckoning covariance) ref_T_odom is read
        # through once its first node is gone (an island cut to the window), and robot -> ref_T_odom
        # frozen when that key left the window
        self._anchor: dict[str, tuple[int, gtsam.Pose2, np.ndarray]] = {}
        self._frozen_ref: dict[str, tuple[Xyt, np.ndarray | None]] = {}
        # odometry segment (key_a, key_b) -> ("new", i) | ("isam", index) | ("island", i)
        self._segments: dict[tuple[int, int], tuple[str, int]] = {}
        #: message id of the measurement being applied (set while _measurement runs): when processing
        #: raises, the measurement that raised, which is not always the observation being processed
        #: (odometry releases waiting measurements)
        self.applying: tuple[str, str, int] | None = None
        # a later life's track id -> the robot's previous track (estimator.lives, _bridge)
        self._continues: dict[str, str] = {}
        self._latest: dict[str, tuple[int, int, gtsam.Pose2]] = {}  # robot -> (stamp, key, pose)
        # last value known on the Python side of every pose in iSAM2 (its insertion guess, refreshed
        # for each robot's latest node after every update): new nodes are initialised from it, so
        # nothing is read back from iSAM2 but the latest nodes (calculateEstimate costs ~1 ms a call)
        self._guess: dict[int, gtsam.Pose2] = {}
        # the gate's propagated pose covariances: (robot, stamp) -> (node key, its marginal, track
        # revision, GatingMixin._carried_pose's result), valid while those are unchanged (estimator.gating)
        self._gate_covs: dict[tuple[str, int], tuple[int, np.ndarray, int, tuple]] = {}
        # the initial guess of every variable as it entered iSAM2 (see `initial`)
        self._initial: dict[int, object] = {}
        self._n_variables = 0

    @property
    def recorder(self) -> list | None:
        """The list every solver call is appended to, for the raw-gtsam benchmark
        (estimator.backend.RecordingBackend), or None."""
        return self._recorder

    @recorder.setter
    def recorder(self, calls: list | None) -> None:
        self._recorder = calls
        self._backend = self._solver if calls is None else RecordingBackend(self._solver, calls)
        self._marginals = MarginalCache(self._backend)

    @property
    def isam(self):
        """The solver itself (gtsam.ISAM2, or the IncrementalFixedLagSmoother in bounded mode), for
        callers that drive gtsam directly; the graph's own calls go through its Backend."""
        return self._solver.solver

    # ------------------------------------------------------------------ public API
    def apply(self, observations, flush_every_ns: int | None = None) -> None:
        """Process observations (in the order given) and make one iSAM2 update at the end; with
        `flush_every_ns`, also one before the first observation past each period of stamps (as a live
        server updating at 1/period would)."""
        nxt = None
        for obs in observations:
            if flush_every_ns is not None:
                if nxt is None:
                    nxt = obs.stamp_ns + flush_every_ns
                elif obs.stamp_ns > nxt:
                    self.flush()
                    nxt += flush_every_ns
            self.process(obs)
        self.flush()

    def process(self, obs: Observation) -> None:
        """Take one observation (no iSAM2 update until flush())."""
        if self._seen.seen(obs.robot, obs.boot_id, obs.seq):
            self.stats["duplicate"] += 1
            return
        is_map = isinstance(obs, LandmarkPosition)  # time-invariant: never too late, moves no clock
        # the late window is per robot: older than the newest stamp of a robot it involves (its sender,
        # a robot it measures) by more than late_window_s; one robot's clock does not age the others' data
        newest = None if is_map else self._clock.latest(obs.robots())
        if newest is not None and obs.stamp_ns < newest - self._late_ns:
            self.stats["too_late"] += 1
            return
        if self._seen.forgotten(obs.robot, obs.boot_id, obs.seq):  # older than a bounded window
            self.stats["duplicate"] += 1
            return
        self._seen.add(obs.robot, obs.boot_id, obs.seq, obs.stamp_ns)
        if is_map:
            self._add_landmark(obs)
        elif isinstance(obs, Odometry):
            self._newest_ns = max(self._newest_ns, obs.stamp_ns)
            self._clock.note(obs.robot, obs.stamp_ns)
            self._add_odometry(obs)
        else:
            self._newest_ns = max(self._newest_ns, obs.stamp_ns)
            self._clock.note(obs.robot, obs.stamp_ns)
            self._waiting.append((obs, obs.robots()))
        if self._waiting:
            self._release_waiting()

    def flush(self, marginalize: bool = True) -> None:
        """One isam.update with every factor and value added since the last flush.

        Bounded mode: the update also marginalises what left the window when that is due, unless
        `marginalize` is False (then call marginalize() when latency matters less, see there)."""
        self._release_waiting(max_wait_ns=int(self.config.max_wait_s * 1e9))
        pending = self._pending
        if not pending.has_work():
            return
        self._n_variables += pending.value_count
        for key, v in pending.items():
            self._initial[key] = v
            if isinstance(v, gtsam.Pose2):
                self._guess[key] = v
            elif not self.keys.is_landmark_copy(key):
                self._landmarks_in.add(key)
        update = pending.build(self._solver_stamps(pending.stamps()), self._window_keep(), marginalize)
        result = self._backend.update(update, self._freeze_leaving)
        self._marginalized(result)
        for seg, index in pending.segments(result.indices):
            self._segments[seg] = ("isam", index)
        pending.clear()
        self._solver_changed()
        self.stats["updates"] += 1
        self._read_latest()
        self._forget_window(result)

    @property
    def pending_sources(self) -> frozenset[tuple[str, str, int]]:
        """(robot, boot_id, seq) of the measurements and landmarks whose factors wait for the next
        update (after a failed update: the ones it could not apply)."""
        return self._pending.sources

    def refine(self, iterations: int = 3) -> None:
        """More iSAM2 updates without new factors (it relinearizes what is still beyond the
        threshold, as a batch solve would converge), then the reads flush() makes."""
        for _ in range(iterations):
            self._backend.relinearize()
        self._solver_changed()
        self._read_latest()

    def _solver_changed(self) -> None:
        """The solver's estimate moved: drop what was read from it before (marginals, the gate's
        carried covariances)."""
        self._marginals.changed()
        self._gate_covs.clear()

    def _read_latest(self) -> None:
        """Read each linked robot's latest node from iSAM2 (the only read an update needs)."""
        for robot in self.linked:
            track = self.tracks.get(robot)
            if track and track.node_keys:
                key = track.node_keys[-1]
                pose = self._backend.pose(key)
                self._latest[robot] = (track.node_stamps[-1], key, pose)
                self._guess[key] = pose

    @property
    def initial(self) -> gtsam.Values:
        """The initial guess of every variable as it entered iSAM2 (the batch solve starts here)."""
        values = gtsam.Values()
        for key, v in self._initial.items():
            insert(values, key, v)
        return values

    def estimate(self, robot: str, stamp_ns: int, with_cov: bool = False) -> PoseEstimate | None:
        """`robot`'s pose at stamp_ns: latest node at or before it, composed with odometry after it.

        For an unlinked robot the pose is in its own odometry frame (linked=False).
        """
        track = self.tracks.get(robot)
        if track is None or not track.node_keys:
            return None
        i = track.latest_node_before(stamp_ns)
        if i is None:
            return None
        key = track.node_keys[i]
        linked = robot in self.linked
        if linked and key not in self._pending and key in self._guess:
            node = self._node_estimate(robot, key)  # a past node: its smoothed value, not its guess
        else:
            node = self._value(key)
        node_cov = self._node_cov(key) if with_cov and linked and key not in self._pending else None
        pose, cov = pose_after_node(track, i, stamp_ns, node, node_cov)
        return PoseEstimate(stamp_ns, xyt(pose), cov, linked)

    def smoothed(self, robot: str, stamp_ns: int, with_cov: bool = False, exact: bool = False) -> PoseEstimate | None:
        """iSAM2's current smoothed estimate of `robot` at stamp_ns, read from the solver now (not the
        node's insertion guess, which estimate() uses for past nodes between updates).

        exact=True: the node at exactly stamp_ns, its value T_k and marginal P_k as iSAM2 holds them
        (None without such a node). exact=False: the latest node k at or before stamp_ns composed with
        the odometry D after it, T_k D with covariance Ad(D^-1) P_k Ad(D^-1)^T + S_D
        (estimator.track.pose_after_node). None for an unlinked robot or a node not in iSAM2 (pending
        until the next flush, or marginalised in bounded mode). The result's `pose` is the gtsam.Pose2
        itself, for callers that compose it bit for bit."""
        def in_isam(key: int) -> bool:
            return key not in self._pending and key in self._guess

        return self._read_pose(robot, stamp_ns, exact, in_isam, self._backend.pose,
                               self._node_cov if with_cov else None)

    def solution_at(self, robot: str, stamp_ns: int, values: gtsam.Values,
                    node_cov: Callable[[int], np.ndarray | None] | None = None) -> PoseEstimate | None:
        """The read smoothed(exact=False) makes, over another solution of this graph's nodes (`values`,
        e.g. the batch solve of factor_graph()) with `node_cov(key)` its marginal (None: no
        covariance). None for an unlinked robot or a node `values` does not hold."""
        return self._read_pose(robot, stamp_ns, False, values.exists, values.atPose2, node_cov)

    def _read_pose(self, robot: str, stamp_ns: int, exact: bool, has: Callable[[int], bool],
                   value: Callable[[int], gtsam.Pose2],
                   node_cov: Callable[[int], np.ndarray | None] | None) -> PoseEstimate | None:
        """A linked robot's node at (exact) or before stamp_ns read through `value` and `node_cov`,
        carried to stamp_ns by the odometry after it unless exact (see smoothed)."""
        track = self.tracks.get(robot)
        if track is None or robot not in self.linked or not track.node_keys:
            return None
        i = None if exact else track.latest_node_before(stamp_ns)
        key = track.node_at(stamp_ns) if exact else None if i is None else track.node_keys[i]
        if key is None or not has(key):
            return None
        node = value(key)
        cov = None if node_cov is None else node_cov(key)
        if not exact:
            node, cov = pose_after_node(track, i, stamp_ns, node, cov)
        return PoseEstimate(stamp_ns, xyt(node), cov, True, pose=node)

    def links(self) -> dict[str, LinkInfo]:
        """robot -> how and when it joined the reference frame, in the order robots joined (a copy:
        the caller keeps it while the graph goes on)."""
        firsts = self.first_node_ns
        return {robot: LinkInfo(robot, int(stamp), by, int(firsts[robot]))
                for robot, (stamp, by) in dict(self.linked_by).items()}

    def diagnostics(self) -> GraphDiagnostics:
        """The graph's bookkeeping now, as an immutable value (GraphDiagnostics)."""
        return GraphDiagnostics(
            stats=GraphDiagnostics.frozen_counts(self.stats), variables=self._n_variables,
            robots=tuple(sorted(self.tracks)), linked=frozenset(self.linked), islands=frozenset(self._islands),
            held=sum(len(i.held) for i in self._islands.values()), waiting=len(self._waiting),
            pending_factors=self._pending.factor_count, pending_values=self._pending.value_count,
            bounded=self._backend.marginalizes)

    def ref_T_odom(self, robot: str) -> tuple[Xyt, np.ndarray | None] | None:
        """The robot's odometry frame in the reference frame (its first node) and its covariance.

        Bounded mode: a robot whose island was cut to the window before it linked is read through
        the oldest node kept, T_k odom_T_k^-1 with odom_T_k its dead-reckoned pose in the odometry
        frame (covariance S_k): Ad(odom_T_k) (P_k + S_k) Ad(odom_T_k)^T (the two taken independent).
        Once that node (or the first node) leaves the window: the last such value and marginal, frozen.
        """
        track = self.tracks.get(robot)
        if robot not in self.linked or track is None or not track.node_keys:
            return None
        frozen = self._frozen_ref.get(robot)
        if frozen is not None:
            return frozen
        key, odom_T_key, odom_cov = self._anchor.get(robot, (track.node_keys[0], None, None))
        pose, cov = self._pending.get(key), None
        if pose is None:
            pose, cov = self._backend.pose(key), self._backend.marginal(key)
        if odom_T_key is not None:
            pose = pose.compose(odom_T_key.inverse())
            if cov is not None:
                adj = odom_T_key.AdjointMap()
                cov = adj @ (cov + odom_cov) @ adj.T
        return xyt(pose), cov

    def factor_graph(self) -> gtsam.NonlinearFactorGraph:
        """Every factor currently in iSAM2 (removed ones left out): what the batch solve uses.

        Bounded mode: the smoother's factors, the marginals of what left the window included."""
        return self._backend.factors()

    def variable_count(self) -> int:
        """Number of variables in iSAM2 (poses and landmarks inserted, minus those marginalised)."""
        return self._n_variables

    # ------------------------------------------------------------------ FactorContext
    def pose_key(self, robot: str, stamp_ns: int) -> int:
        return self._ensure_node(robot, stamp_ns)

    def landmark_key(self, landmark: str) -> int:
        return self._landmarks[landmark]

    def observed_landmark_key(self, landmark: str, stamp_ns: int) -> int:
        """The landmark's key, or for a surveyed one a new leaf copy under its prior (see GraphConfig)."""
        key = self._landmarks[landmark]
        surveyed = self._surveyed.get(key)
        if surveyed is None:
            return key
        self._n_copies += 1
        copy = self.keys.landmark_copy(landmark, self._n_copies)
        xy, noise = surveyed
        self._pending.put(copy, xy, stamp_ns)
        self._pending.add_factor(gtsam.PriorFactorPoint2(copy, xy, noise))
        self.stats["landmark_copies"] += 1
        return copy

    def robust(self, noise: gtsam.noiseModel.Base) -> gtsam.noiseModel.Base:
        return self.kernel(noise, self.config.robust, self.config.robust_k)

    def kernel(self, noise: gtsam.noiseModel.Base, name: str, k: float) -> gtsam.noiseModel.Base:
        """`noise` wrapped in the robust kernel `name` with threshold k (whitened units); "none": as is."""
        kernel = self._robust.get(name)  # names checked in __init__: None here is "none"
        if kernel is None:
            return noise
        return gtsam.noiseModel.Robust.Create(kernel.Create(k), noise)

    # ------------------------------------------------------------------ odometry and nodes
    def _add_odometry(self, odo: Odometry) -> None:
        track = self.tracks.get(odo.robot)
        if track is None:
            track = self.tracks[odo.robot] = self._new_track(odo.robot)
        if track.pruned_until_ns is not None and odo.start_ns < track.pruned_until_ns:
            self.stats["too_late"] += 1
            return
        if track.node_keys and odo.stamp_ns <= track.node_stamps[0]:
            # before the robot's first node (its start or island origin): nothing in the graph reads it
            self.stats["odometry_before_first_node"] += 1
            return
        if not track.add(odo):
            self.stats["odometry_overlap"] += 1
            return
        if not track.node_keys:
            self._first_node(track, odo.start_ns)
            self._next_keyframe[odo.robot] = odo.start_ns
        elif odo.start_ns < track.node_stamps[-1]:
            self._reintegrate(track, odo.start_ns, odo.stamp_ns)
        # keyframes on a fixed grid from the first odometry stamp: the node set does not depend on the
        # order measurements arrive in, so late data gives exactly the in-order graph. Grid points in
        # a gap longer than the late window that the new interval ends are skipped (counted): such a
        # silence, or a jump of the robot's clock, is one unknown-motion segment, not a node per
        # keyframe_s through it (shorter gaps keep theirs: late odometry may still fill them)
        step = int(self.config.keyframe_s * 1e9)
        if (odo.stamp_ns == track.ends[-1] and len(track.ends) > 1
                and odo.start_ns - track.ends[-2] > self._late_ns):
            skip = (odo.start_ns - self._next_keyframe[odo.robot]) // step
            if skip > 0:
                self._next_keyframe[odo.robot] += skip * step
                self.stats["keyframes_skipped_in_gaps"] += skip
        while self._next_keyframe[odo.robot] + step <= track.covered_until_ns:
            self._next_keyframe[odo.robot] += step
            self._ensure_node(odo.robot, self._next_keyframe[odo.robot])

    def _new_track(self, robot: str) -> Track:
        cfg = self.config
        if cfg.gap_still_s is None:
            return Track(robot)
        rate = np.diag([cfg.gap_sigma_xy ** 2, cfg.gap_sigma_xy ** 2, cfg.gap_sigma_theta ** 2])
        return Track(robot, gap_still_ns=int(cfg.gap_still_s * 1e9), gap_cov_rate=rate)

    def _first_node(self, track: Track, stamp_ns: int) -> None:
        robot = track.robot
        key = self._new_key(robot)
        track.insert_node(stamp_ns, key)
        self.first_node_ns[robot] = stamp_ns
        start = dict(self.config.known_starts).get(robot)
        if robot == self.config.reference_robot:
            start = self.config.reference_pose
        if start is None and self._bridge(robot, key, stamp_ns):
            return
        if start is not None:
            self.linked.add(robot)
            self.linked_by[robot] = (stamp_ns, "start given")
            self._pending.put(key, _pose(start), stamp_ns)
            noise = gtsam.noiseModel.Diagonal.Sigmas(np.array(self.config.reference_sigma))
            self._pending.add_factor(gtsam.PriorFactorPose2(key, _pose(start), noise))
        else:
            cfg = self.config
            island = self._islands[robot] = Island(
                Aligner(cfg.align_min_inliers, cfg.align_min_inlier_fraction, cfg.align_min_spread_m,
                        cfg.align_inlier_m),
                RangeAligner(min_ranges=RANGES_PER_POINT * cfg.align_min_inliers,
                             min_inlier_fraction=cfg.align_min_inlier_fraction, inlier_m=cfg.align_inlier_m))
            island.values[key] = gtsam.Pose2()

    def continues(self, track_id: str, previous: str) -> None:
        """Track `track_id` is a later life of the robot whose last track was `previous` (estimator.lives):
        when its first node comes and `previous` is linked, it is bridged to it (see _bridge)."""
        self._continues[track_id] = previous

    def _bridge(self, robot: str, key: int, stamp_ns: int) -> bool:
        """Whether `robot` is a rebooted robot's new track whose previous one is linked, and then its
        new first node `key` at `stamp_ns`, bounded by its previous life's last
        pose: a zero-motion between factor whose covariance is unknown motion over the reboot gap dt,
        diag(gap_sigma_xy^2, gap_sigma_xy^2, gap_sigma_theta^2) * max(dt, REBOOT_MIN_GAP_S) [m^2, rad^2]
        (a reboot loses the odometry of its last moments even when it was quick), under the graph's
        robust kernel (a robot carried far while down is an outlier of it, not a pull on the fleet).
        The new track is linked at once, with that uncertainty; measurements tighten it. A gap longer
        than the late window is no bound at all: False, and the new track starts as an island."""
        old = self._continues.get(robot)
        if old not in self.linked or not self.tracks[old].node_keys:
            return False
        old_track = self.tracks[old]
        end = old_track.covered_until_ns or old_track.node_stamps[-1]
        if stamp_ns - end > self._late_ns:
            return False
        ka = self._ensure_node(old, max(old_track.node_stamps[0], min(end, stamp_ns)))
        ta = old_track.node_stamps[old_track.node_keys.index(ka)]
        dt = max(abs(stamp_ns - ta) * 1e-9, REBOOT_MIN_GAP_S)
        cfg = self.config
        sigmas = np.sqrt(dt) * np.array([cfg.gap_sigma_xy, cfg.gap_sigma_xy, cfg.gap_sigma_theta])
        value = self._value(ka)
        self.linked.add(robot)
        self.linked_by[robot] = (stamp_ns, "reboot")
        self._pending.put(key, value, stamp_ns)
        noise = self.robust(gtsam.noiseModel.Diagonal.Sigmas(sigmas))
        self._pending.add_factor(gtsam.BetweenFactorPose2(ka, key, gtsam.Pose2(), noise))
        self.stats["reboots_bridged"] += 1
        return True

    def _new_key(self, robot: str) -> int:
        n = self._next_node[robot]
        self._next_node[robot] = n + 1
        return self.keys.pose(robot, n)

    def _ensure_node(self, robot: str, stamp_ns: int) -> int:
        """The key of robot's node at exactly stamp_ns, creating it (and splitting a segment)."""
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
        value = self._value(ka).compose(_pose(delta))
        if robot in self.linked:
            self._pending.put(key, value, stamp_ns)
        else:
            self._islands[robot].values[key] = value
        if after is not None:
            kb, tb = track.node_keys[after], track.node_stamps[after]
            self._drop_segment(robot, ka, kb)
            self.stats["segment_split"] += 1
            d2, c2 = track.integrate(stamp_ns, tb)
            self._add_segment(robot, key, kb, d2, c2)
        self._add_segment(robot, ka, key, delta, cov)
        track.insert_node(stamp_ns, key)
        return key

    def _reintegrate(self, track: Track, start_ns: int, end_ns: int) -> None:
        """Late odometry filled [start_ns, end_ns] after nodes were placed around it: re-integrate
        every segment between consecutive nodes that overlaps it (they had taken it as a gap), and
        the dead-reckoned values after it."""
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
        # guesses of ours (an island's; a linked robot's not yet in iSAM2, which owns the rest)
        island = self._islands.get(track.robot)
        for a in range(first, len(keys) - 1):
            kb = keys[a + 1]
            if island is None and kb not in self._pending:
                continue
            value = pose_after_node(track, a, stamps[a + 1], self._value(keys[a]), None)[0]
            if island is not None:
                island.values[kb] = value
            else:
                self._pending.put(kb, value)
        if island is not None:
            self._realign(track.robot, island)

    def _add_segment(self, robot: str, ka: int, kb: int, delta: Xyt, cov: np.ndarray) -> None:
        factor = between_factor(ka, kb, delta, cov)
        if robot in self.linked:
            self._segments[(ka, kb)] = ("new", self._pending.add_factor(factor, (ka, kb)))
        else:
            self._segments[(ka, kb)] = ("island", self._islands[robot].add_factor(factor))

    def _drop_segment(self, robot: str, ka: int, kb: int) -> None:
        where, i = self._segments.pop((ka, kb))
        if where == "new":
            self._pending.cancel(i)
        elif where == "isam":
            self._pending.remove(i)
        else:
            self._islands[robot].factors[i] = None

    def _node_estimate(self, robot: str, key: int) -> gtsam.Pose2:
        """iSAM2's current estimate of a node in it: the robot's latest as read after the update, an
        older one read now (_value has only its guess from when it was the latest)."""
        latest = self._latest.get(robot)
        if latest is not None and latest[1] == key:
            return latest[2]
        return self._backend.pose(key)

    def _value(self, key: int) -> gtsam.Pose2:
        """Current pose of a node: new (not yet in iSAM2), island, or iSAM2's estimate."""
        v = self._pending.get(key)
        if v is None and self._islands:
            island = self._islands.get(self.keys.robot_of(key))
            v = island.values.get(key) if island is not None else None
        if v is None:
            v = self._guess.get(key)
        return v if v is not None else self._backend.pose(key)

    # ------------------------------------------------------------------ landmarks and measurements
    def _add_landmark(self, obs: LandmarkPosition) -> None:
        repeated = obs.landmark in self._landmarks
        if repeated:
            self.stats["landmark_repeated"] += 1
        key = self._landmarks.setdefault(obs.landmark, self.keys.landmark(obs.landmark))
        limit = self.config.surveyed_landmark_sigma_m
        cov = np.asarray(obs.cov_2x2, dtype=float)
        if repeated:  # two priors: only the shared variable combines them
            self._surveyed.pop(key, None)
        elif limit is not None and np.linalg.eigvalsh(cov)[-1] <= limit ** 2:
            self._surveyed[key] = (np.asarray(obs.xy_m, dtype=float), gaussian(cov))
        if key not in self._landmarks_in and key not in self._pending:
            self._pending.put(key, np.asarray(obs.xy_m, dtype=float), obs.stamp_ns)
        self._pending.add_factors(kinds.to_factors(obs, self), obs.message_id)

    def _release_waiting(self, max_wait_ns: int | None = None) -> None:
        """Apply the waiting measurements whose robots' odometry now covers their stamp.

        With `max_wait_ns`: one still uncovered when the newest stamp of the robots it involves is that
        far past it (a robot whose odometry stopped) is dropped and counted; their clock, not the
        fleet's, so a robot whose clock runs ahead does not time the others' measurements out.
        """
        if not self._waiting:
            return
        still, tracks = [], self.tracks
        for entry in self._waiting:
            obs, robots = entry
            for r in robots:
                track = tracks.get(r)
                if track is None or track.ends[-1] < obs.stamp_ns:
                    break
            else:
                self._measurement(obs, robots)
                continue
            newest = None if max_wait_ns is None else self._clock.latest(robots)
            if newest is not None and obs.stamp_ns < newest - max_wait_ns:
                self.stats["odometry_timeout"] += 1
            else:
                still.append(entry)
        self._waiting = still

    def _measurement(self, obs: Observation, robots: list[str], replayed: bool = False) -> None:
        """Add a covered measurement's factors, or hold it for the island(s) it touches.

        `replayed` marks a held measurement being replayed after a merge: it is already held by any
        island it still touches, so it is not held twice.
        """
        outer, self.applying = self.applying, obs.message_id
        self._apply_measurement(obs, robots, replayed)
        self.applying = outer

    def _apply_measurement(self, obs: Observation, robots: list[str], replayed: bool) -> None:
        if self._too_old(obs, robots):
            self.stats["too_late"] += 1
            return
        for r in robots:
            track = self.tracks.get(r)
            if track is None or track.node_stamps[0] > obs.stamp_ns:
                self.stats["no_odometry_at_stamp"] += 1
                return
        if isinstance(obs, TargetedObservation) and obs.target_kind == "landmark" and obs.target not in self._landmarks:
            self.stats["unknown_landmark"] += 1
            return
        unlinked = [r for r in robots if r not in self.linked]
        if not unlinked:
            if replayed:
                # a measurement between two islands is held by both; merging one can merge the
                # other inside the replay, so it may come up twice: add its factors once
                if obs.message_id in self._replayed:
                    return
                self._replayed[obs.message_id] = obs.stamp_ns
            ctx: object = self
            if self._gate is not None:
                verdict = self._gated(obs)
                if verdict == "gated":
                    return
                if verdict == "verified" and self._verified is not None:
                    ctx = self._verified
            self._pending.add_factors(kinds.to_factors(obs, ctx), obs.message_id)
            self.stats[f"factor_{obs.KIND}"] += 1
            return
        if not replayed:
            for r in unlinked:
                self._islands[r].held.append(obs)
        if len(unlinked) == 1:
            self._try_link(unlinked[0], obs)

    def _too_old(self, obs: Observation, robots: list[str] | None = None) -> bool:
        """Bounded mode: a robot the measurement involves (`robots`, default all of them) has forgotten
        its nodes at the stamp."""
        for r in obs.robots() if robots is None else robots:
            track = self.tracks.get(r)
            if track is not None and track.pruned_until_ns is not None and obs.stamp_ns < track.pruned_until_ns:
                return True
        return False

    def _node_cov(self, key: int) -> np.ndarray:
        """iSAM2's marginal covariance of a node in it, cached until the next update (a marginal costs
        ~0.1 ms, and several readers ask for the same latest nodes between updates)."""
        return self._marginals.marginal(key)

    def _joint_cov(self, keys: tuple[int, ...]) -> gtsam.JointMarginal:
        """iSAM2's joint marginal covariance of `keys` (cached until the next update, like
        _node_cov)."""
        return self._marginals.joint(keys)

    def _try_link(self, robot: str, obs: Observation) -> None:
        """Feed one linking measurement to the island; merge the island once its frame is determined."""
        evidence = self._link_evidence(robot, obs)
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
        if ref_T_odom is not None:
            self._merge(robot, ref_T_odom, by)

    def _link_evidence(self, robot: str, obs: Observation):
        """estimator.islands.link_evidence of a measurement between `robot`'s island and the reference
        frame, at the current values."""
        observer = self._value(self._ensure_node(obs.robot, obs.stamp_ns))
        if obs.target_kind == "landmark":
            target = self._point(self._landmarks[obs.target])
        else:
            target = self._value(self._ensure_node(obs.target, obs.stamp_ns))
        return link_evidence(obs, robot == obs.robot, observer, target)

    def _realign(self, robot: str, island: Island) -> None:
        """Rebuild the island's point correspondences and ranges from its held measurements at the current
        values (after its node values changed). Bounded mode: a held measurement of a robot whose
        nodes at its stamp were forgotten has no value to rebuild from (and its factors could not go
        in at a merge either): it is dropped."""
        island.aligner.clear()
        island.ranges.clear()
        island.held = [obs for obs in island.held if not self._too_old(obs)]
        for obs in island.held:
            others = [r for r in obs.robots() if r != robot]
            if all(r in self.linked for r in others):
                evidence = self._link_evidence(robot, obs)
                if isinstance(evidence, tuple):
                    island.aligner.add(*evidence)
                elif isinstance(evidence, RangeEvidence):
                    island.ranges.add(evidence)

    def _point(self, key: int) -> np.ndarray:
        if self.keys.is_landmark(key):
            v = self._pending.get(key)
            return np.asarray(v) if v is not None else self._backend.point(key)
        return np.asarray(self._value(key).translation())

    def _merge(self, robot: str, ref_T_odom: Xyt, by: str) -> None:
        """Move an island into the reference frame: transform its values, queue its factors, replay
        the measurements it held; `by` says how its frame was found (linked_by)."""
        t = _pose(ref_T_odom)
        island = self._islands.pop(robot)
        track = self.tracks[robot]
        stamps = dict(zip(track.node_keys, track.node_stamps))
        for key, value in island.values.items():
            self._pending.put(key, t.compose(value), stamps[key])
        self.linked.add(robot)
        # the data time of the link (a held measurement replayed at another island's merge is older)
        self.linked_by[robot] = (self._newest_ns, by)
        for factor in island.factors:
            if factor is not None:
                ka, kb = factor.keys()[0], factor.keys()[1]
                self._segments[(ka, kb)] = ("new", self._pending.add_factor(factor, (ka, kb)))
        if self._backend.marginalizes and island.values:
            # bounded mode: the measurements that aligned the island may have left the window, and only
            # those still in it are replayed below, which can leave the merged nodes without a gauge
            # (one range-bearing fixes 2 of 3 DOF: iSAM2 then finds the system indeterminate). A prior
            # at the alignment keeps it determinate. The measurements replayed below are the ones that
            # made the alignment, so any information in the prior is counted twice: it is
            # MERGE_PRIOR_SCALE times looser than the alignment's inlier threshold (position) and that
            # over half the required spread (heading). At 1x it made the merged frame's sigma 2-3x
            # too small where the frame is known to decimetres (review of session 13).
            cfg = self.config
            first = next(k for k in track.node_keys if k in island.values)
            sigmas = MERGE_PRIOR_SCALE * np.array([cfg.align_inlier_m, cfg.align_inlier_m,
                                                   cfg.align_inlier_m / max(0.5 * cfg.align_min_spread_m, 1e-3)])
            self._pending.add_factor(gtsam.PriorFactorPose2(first, self._pending.get(first),
                                                            gtsam.noiseModel.Diagonal.Sigmas(sigmas)))
            self.stats["island_merge_priors"] += 1
        self.stats["islands_merged"] += 1
        for obs in island.held:
            self._measurement(obs, obs.robots(), replayed=True)


class _Weighted:
    """The graph as a FactorContext with its own robust kernel: "none" keeps the noise models
    Gaussian; another name wraps them as SharedGraph.kernel does."""

    def __init__(self, graph: SharedGraph, name: str, k: float = 1.0) -> None:
        self.pose_key, self.landmark_key = graph.pose_key, graph.landmark_key
        self.observed_landmark_key = graph.observed_landmark_key
        self._graph, self._name, self._k = graph, name, k

    def robust(self, noise: gtsam.noiseModel.Base) -> gtsam.noiseModel.Base:
        return self._graph.kernel(noise, self._name, self._k)

