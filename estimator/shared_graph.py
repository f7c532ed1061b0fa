"""SharedGraph: the one owner of the fleet's solver (docs/architecture.md §5, §7). It orchestrates
parts that each own their state, and keeps only admission and the routing between them:
- admission: duplicates (robot, boot_id, seq) ignored, data older than the late window of a robot it
  involves refused ("too_late");
- odometry to the Timeline (estimator.timeline: tracks, nodes, segments), a first node's frame from
  TrackStarts (estimator.starts: a given start, a reboot's bridge, or an island);
- measurements wait in the IslandManager (estimator.island_manager) for odometry coverage; between
  linked robots they pass the gate (estimator.gating over estimator.covariances) and become factors
  (KindSpec.to_factors, under the robust kernel; Gaussian after a tight gate); touching an island
  they are held and feed its alignment, whose merge is queued and its held measurements replayed;
- measurements between linked robots also pass the fault checks beyond the gate (estimator.fault_checks:
  stale bursts, pairwise range consistency, ambiguity, reflection bias, odometry jumps, clock offsets),
  which refuse with reasons the graph lists;
- landmark maps to Landmarks (estimator.landmarks);
- all of it queued in one PendingUpdate; `flush()` hands it to the Backend as one GraphUpdate
  (estimator.backend: iSAM2, or the fixed-lag smoother with GraphConfig.lag_s, whose marginalised
  keys every part then forgets) and reads back only each robot's latest node;
- reads: estimate(), smoothed(), solution_at(), ref_T_odom() (estimator.frames), links(), diagnostics().
"""

from __future__ import annotations

import dataclasses
from collections import Counter
from collections.abc import Callable, Iterable

import gtsam
import numpy as np

from fleetloc import factors as kinds
from fleetloc.estimator.backend import (Backend, GraphUpdate, MarginalCache, RecordingBackend, UpdateResult,
                                        isam2_params, make_backend)
from fleetloc.estimator.bounded import Dedup, FleetClock
from fleetloc.estimator.covariances import GraphCovariances
from fleetloc.estimator.fault_checks import JUMP_SIGMA, FaultChecks
from fleetloc.estimator.gate import Gate
from fleetloc.estimator.frames import FrameReads
from fleetloc.estimator.gating import GraphGate, KernelContext
from fleetloc.estimator.graph_config import ROBUST_KERNELS, GraphConfig
from fleetloc.estimator.graph_types import GraphDiagnostics, LinkInfo
from fleetloc.estimator.island_manager import IslandManager, IslandMerge
from fleetloc.estimator.keys import KeyRegistry
from fleetloc.estimator.landmarks import Landmarks
from fleetloc.estimator.pending import MessageId, PendingUpdate, insert
from fleetloc.estimator.starts import TrackStarts
from fleetloc.estimator.timeline import Timeline
from fleetloc.estimator.track import Track, Xyt
from fleetloc.estimator.types import PoseEstimate
from fleetloc.factors import LandmarkPosition, Observation, Odometry
from fleetloc.factors.base import TargetedObservation

class SharedGraph:
    """Incremental multi-robot pose graph. Not thread-safe: one caller at a time. Observations may come
    in any order within the late window (GraphConfig.late_window_s); see the module docstring."""

    def __init__(self, config: GraphConfig | None = None) -> None:
        self.config = cfg = config or GraphConfig()
        params = isam2_params(cfg.relinearize_threshold, cfg.relinearize_skip, cfg.partial_relinearization_check,
                              reuse_slots=cfg.lag_s is not None)
        self._solver = make_backend(cfg.lag_s, params, cfg.marginalize_every_s)
        # every solver call goes through self._backend, every read between updates through self._reads
        self._backend: Backend = self._solver
        self._reads = MarginalCache(self._backend)
        self._recorder: list | None = None
        self._late_ns = int(cfg.late_window_s * 1e9)
        self.keys = KeyRegistry()
        self.stats: Counter = Counter()
        self._robust = {name: getattr(gtsam.noiseModel.mEstimator, cls) for name, cls in ROBUST_KERNELS.items()}
        self._verified = (None if cfg.robust_verified is None
                          else KernelContext(self, cfg.robust_verified, cfg.robust_verified_k))
        self._seen = Dedup()
        self._newest_ns = 0  # the fleet's newest stamp (reports when a robot linked)
        self._clock = FleetClock(self._late_ns)  # each robot's newest stamp: its late window (estimator.bounded)
        # the next update; its sources (the measurements and landmarks whose factors it carries) are the
        # suspects when the solver fails it (FusionCore quarantines them, estimator.containment)
        self._pending = PendingUpdate()
        self.timeline = Timeline(cfg, self.keys, self._pending, self._reads, self.stats)
        self.landmarks = Landmarks(self.keys, self._pending, self._reads, cfg.surveyed_landmark_sigma_m, self.stats)
        self.islands = IslandManager(cfg, self.timeline, self.landmarks, self._backend.marginalizes, self.stats)
        self.frames = FrameReads(self.timeline, self._pending, self._reads)
        self.starts = TrackStarts(cfg, self.timeline, self.islands, self.robust, self.stats)
        self.covariances = GraphCovariances(self.timeline, self.landmarks, self._pending, self._reads,
                                            root_only=cfg.newest_in_root)
        self.gate = None if cfg.gate_chi2 is None else GraphGate(cfg, self.covariances, self.stats)
        self.faults = (None if self.gate is None or not cfg.fault_checks else
                       FaultChecks(cfg.fault_checks, self.covariances, Gate(cfg.gate_chi2), self.stats, self._candidates,
                                   self.timeline.tracks))
        #: robot -> (when it linked: the newest stamp [ns] seen then, or its first node's when its start
        #: was given or bridged; how: one of graph_types.LINK_KINDS); estimator.links reports it
        self.linked_by: dict[str, tuple[int, str]] = {}
        #: message id of the measurement being applied (set while _measurement runs): when processing
        #: raises, the measurement that raised, which is not always the observation being processed
        #: (odometry releases waiting measurements)
        self.applying: MessageId | None = None
        self._n_variables = 0

    @property
    def tracks(self) -> dict[str, Track]:
        """robot -> its Track (odometry and nodes); read-only for callers."""
        return self.timeline.tracks

    @property
    def linked(self) -> set[str]:
        """The robots in the reference frame; read-only for callers."""
        return self.timeline.linked

    @property
    def recorder(self) -> list | None:
        """The list every solver call is appended to, for the raw-gtsam benchmark
        (estimator.backend.RecordingBackend), or None."""
        return self._recorder

    @recorder.setter
    def recorder(self, calls: list | None) -> None:
        self._recorder = calls
        self._backend = self._solver if calls is None else RecordingBackend(self._solver, calls)
        self._reads.rebind(self._backend)

    @property
    def isam(self):
        """The solver itself (gtsam.ISAM2, or the IncrementalFixedLagSmoother in bounded mode), for
        callers that drive gtsam directly; the graph's own calls go through its Backend."""
        return self._solver.solver

    # ------------------------------------------------------------------ input
    def apply(self, observations: Iterable[Observation], flush_every_ns: int | None = None) -> None:
        """Process observations (in the order given) and make one update at the end; with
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
        """Take one observation (no solver update until flush())."""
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
            self.landmarks.add(obs, self)
        else:
            self._newest_ns = max(self._newest_ns, obs.stamp_ns)
            self._clock.note(obs.robot, obs.stamp_ns)
            if isinstance(obs, Odometry):
                self._add_odometry(obs)
            else:
                self.islands.wait(obs)
        # only this robot's odometry moved: only measurements waiting for it can be covered now
        advanced = (obs.robot,) if isinstance(obs, Odometry) else ()
        self._measurements(self.islands.release(self._clock, advanced=advanced))

    def continues(self, track_id: str, previous: str) -> None:
        """Track `track_id` is a later life of the robot whose last track was `previous` (estimator.lives):
        when its first node comes and `previous` is linked, it is bridged to it (estimator.starts)."""
        self.starts.continues(track_id, previous)

    # ------------------------------------------------------------------ updates
    def flush(self, marginalize: bool = True) -> None:
        """One solver update with every factor and value added since the last flush.

        Bounded mode: the update also marginalises what left the window when that is due, unless
        `marginalize` is False (then call marginalize() when latency matters less, see there)."""
        self._measurements(self.islands.release(self._clock, max_wait_ns=int(self.config.max_wait_s * 1e9)))
        pending = self._pending
        if not pending.has_work():
            return
        self._n_variables += pending.value_count
        self.timeline.entered(pending.items())
        self.landmarks.entered(pending)
        update = pending.build(self._clock.solver_stamps(pending.stamps(), self.keys.robot_of),
                               self._window_keep(), marginalize, self._root())
        result = self._backend.update(update, self.frames.freeze_leaving)
        self._marginalized(result)
        self.timeline.placed(pending.segments(result.indices))
        pending.clear()
        self._reads.changed(tuple(k for k in update.root if k not in result.gone))
        self.stats["updates"] += 1
        self.timeline.read_latest()
        self._forget_window(result)

    def _root(self) -> tuple[int, ...]:
        """The keys the next update keeps in the root clique (GraphConfig.newest_in_root)."""
        return self.timeline.newest_nodes() if self.config.newest_in_root else ()

    def marginalize(self) -> int:
        """Bounded mode: marginalise what left the window now if it is due, in an update with no new
        data (pending observations wait for the next flush). Returns the number of keys marginalised
        (0 in the default mode or when not due).

        For a live server: flush(marginalize=False) before publishing, then marginalize() in the idle
        time before the next flush, so that no observation waits for the re-elimination it costs.
        Estimates read before the next flush keep the last flush's latest poses."""
        if not self._backend.due():
            return 0
        result = self._backend.update(GraphUpdate(keep=tuple(self._window_keep())), self.frames.freeze_leaving)
        self._marginalized(result)
        self._forget_window(result)
        root = tuple(k for k in self._root() if k not in self._pending)
        if root:  # the marginalisation ordered by time: bring the newest nodes back to the root now,
            # off the publish path, rather than in the next step's update (and its reads)
            self._backend.update(GraphUpdate(marginalize=False, root=root))
        self._reads.changed(root)
        return len(result.gone)

    def refine(self, iterations: int = 3) -> None:
        """More solver updates without new factors (it relinearizes what is still beyond the
        threshold, as a batch solve would converge), then the reads flush() makes."""
        for _ in range(iterations):
            self._backend.relinearize()
        self._reads.changed()
        self.timeline.read_latest()

    @property
    def pending_sources(self) -> frozenset[MessageId]:
        """(robot, boot_id, seq) of the measurements and landmarks whose factors wait for the next
        update (after a failed update: the ones it could not apply)."""
        return self._pending.sources

    def _window_keep(self) -> list[int]:
        """The keys a fixed-lag update holds even when older than the lag (Timeline.window_keep, then
        Landmarks.window_keep); none without a window."""
        if not self._backend.marginalizes:
            return []
        return self.timeline.window_keep() + self.landmarks.window_keep()

    def _marginalized(self, result: UpdateResult) -> None:
        self._n_variables -= len(result.gone)
        if self._backend.marginalizes:
            self.stats["marginalized"] += len(result.gone)

    def _forget_window(self, result: UpdateResult) -> None:
        """After an update: every part forgets the marginalised keys and, outside the smoother, what is
        older than the window (bounded mode; nothing otherwise)."""
        self.timeline.forget(result.gone)
        self.landmarks.forget(result.gone)
        horizon = result.horizon_ns
        if horizon is None:
            return
        self.timeline.prune_local(horizon, self._clock.shift)
        self.islands.forget(horizon, self._clock.shift)
        # each robot's seqs older than its own late window (process refuses those before asking)
        self._seen.forget_before(self._newest_ns - self._late_ns,
                                 {r: t - self._late_ns for r, t in self._clock.newest.items()})

    # ------------------------------------------------------------------ reads
    @property
    def initial(self) -> gtsam.Values:
        """The initial guess of every variable as it entered the solver (the batch solve starts here)."""
        values = gtsam.Values()
        for key, v in self.timeline.initial.items():
            insert(values, key, v)
        return values

    def estimate(self, robot: str, stamp_ns: int, with_cov: bool = False) -> PoseEstimate | None:
        """`robot`'s pose at stamp_ns: latest node at or before it, composed with odometry after it (a
        past node in the solver at its smoothed value, a newer one at its guess).

        For an unlinked robot the pose is in its own odometry frame (linked=False)."""
        shift = 0 if self.faults is None else self.faults.own_clock_ns(robot)
        e = self.frames.estimate(robot, stamp_ns + shift, with_cov)
        return e if not shift or e is None else dataclasses.replace(e, stamp_ns=stamp_ns)

    def smoothed(self, robot: str, stamp_ns: int, with_cov: bool = False, exact: bool = False) -> PoseEstimate | None:
        """The solver's current smoothed estimate of `robot` at stamp_ns, read from it now (estimate()
        serves a robot's latest node from the value read after the last update, and a node still
        pending from its guess; this one reads the solver, e.g. after refine()).

        exact=True: the node at exactly stamp_ns, its value T_k and marginal P_k as the solver holds
        them (None without such a node). exact=False: the latest node k at or before stamp_ns carried
        by the odometry after it (estimator.frames). None for an unlinked robot or a node not in the
        solver (pending until the next flush, or marginalised in bounded mode). The result's `pose` is
        the gtsam.Pose2 itself, for callers that compose it bit for bit."""
        return self.frames.read_pose(robot, stamp_ns, exact, self.timeline.in_solver, self._reads.pose,
                                     self._reads.marginal if with_cov else None)

    def solution_at(self, robot: str, stamp_ns: int, values: gtsam.Values,
                    node_cov: Callable[[int], np.ndarray | None] | None = None) -> PoseEstimate | None:
        """The read smoothed(exact=False) makes, over another solution of this graph's nodes (`values`,
        e.g. the batch solve of factor_graph()) with `node_cov(key)` its marginal (None: no
        covariance). None for an unlinked robot or a node `values` does not hold."""
        shift = 0 if self.faults is None else self.faults.own_clock_ns(robot)
        e = self.frames.read_pose(robot, stamp_ns + shift, False, values.exists, values.atPose2, node_cov)
        return e if not shift or e is None else dataclasses.replace(e, stamp_ns=stamp_ns)

    def ref_T_odom(self, robot: str) -> tuple[Xyt, np.ndarray | None] | None:
        """The robot's odometry frame in the reference frame and its covariance (estimator.frames)."""
        return self.frames.ref_T_odom(robot)

    def links(self) -> dict[str, LinkInfo]:
        """robot -> how and when it joined the reference frame, in the order robots joined (a copy:
        the caller keeps it while the graph goes on)."""
        firsts = self.timeline.first_node_ns
        return {robot: LinkInfo(robot, int(stamp), by, int(firsts[robot]))
                for robot, (stamp, by) in dict(self.linked_by).items()}

    def diagnostics(self) -> GraphDiagnostics:
        """The graph's bookkeeping now, as an immutable value (GraphDiagnostics)."""
        footprint = dict(self.timeline.footprint(), initial=len(self.timeline.initial), dedup=len(self._seen))
        return GraphDiagnostics(
            stats=GraphDiagnostics.frozen_counts(self.stats), variables=self._n_variables,
            robots=tuple(sorted(self.tracks)), linked=frozenset(self.linked), islands=self.islands.robots,
            held=self.islands.held_count, waiting=self.islands.waiting_count,
            pending_factors=self._pending.factor_count, pending_values=self._pending.value_count,
            bounded=self._backend.marginalizes, footprint=GraphDiagnostics.frozen_counts(footprint))

    def factor_graph(self) -> gtsam.NonlinearFactorGraph:
        """Every factor currently in the solver (removed ones left out): what the batch solve uses.

        Bounded mode: the smoother's factors, the marginals of what left the window included."""
        return self._backend.factors()

    def variable_count(self) -> int:
        """Number of variables in the solver (poses and landmarks inserted, minus those marginalised)."""
        return self._n_variables

    # ------------------------------------------------------------------ FactorContext
    def pose_key(self, robot: str, stamp_ns: int) -> int:
        return self.timeline.ensure_node(robot, stamp_ns)

    def landmark_key(self, landmark: str) -> int:
        return self.landmarks.key(landmark)

    def observed_landmark_key(self, landmark: str, stamp_ns: int) -> int:
        """The landmark's key, or for a surveyed one a new leaf copy under its prior (see GraphConfig)."""
        return self.landmarks.observed_key(landmark, stamp_ns)

    def robust(self, noise: gtsam.noiseModel.Base) -> gtsam.noiseModel.Base:
        return self.kernel(noise, self.config.robust, self.config.robust_k)

    def kernel(self, noise: gtsam.noiseModel.Base, name: str, k: float) -> gtsam.noiseModel.Base:
        """`noise` wrapped in the robust kernel `name` with threshold k (whitened units); "none": as is."""
        kernel = self._robust.get(name)  # names checked in GraphConfig: None here is "none"
        if kernel is None:
            return noise
        return gtsam.noiseModel.Robust.Create(kernel.Create(k), noise)

    # ------------------------------------------------------------------ routing
    def _add_odometry(self, odo: Odometry) -> None:
        taken = self.timeline.take_odometry(odo)
        if taken is None:
            return
        if taken.first_key is not None:
            by = self.starts.place(odo.robot, taken.first_key, odo.start_ns)
            if by is not None:
                self.linked_by[odo.robot] = (odo.start_ns, by)
        elif taken.rechained:  # the island's values moved: its evidence is rebuilt before new nodes come
            self.islands.realign(odo.robot)
        self.timeline.place_keyframes(odo)

    def _measurements(self, ready: list[tuple[Observation, list[str]]]) -> None:
        for obs, robots in ready:
            self._measurement(obs, robots)

    def _measurement(self, obs: Observation, robots: list[str], replayed: bool = False) -> None:
        """Add a covered measurement's factors, or hold it for the island(s) it touches.

        `replayed` marks a held measurement being replayed after a merge: it is already held by any
        island it still touches, so it is not held twice."""
        outer, self.applying = self.applying, obs.message_id
        self._apply_measurement(obs, robots, replayed)
        self.applying = outer

    def _apply_measurement(self, obs: Observation, robots: list[str], replayed: bool) -> None:
        if self.timeline.too_old(obs, robots):
            self.stats["too_late"] += 1
            return
        for r in robots:
            track = self.tracks.get(r)
            if track is None or track.node_stamps[0] > obs.stamp_ns:
                self.stats["no_odometry_at_stamp"] += 1
                return
        if isinstance(obs, TargetedObservation) and obs.target_kind == "landmark" and obs.target not in self.landmarks:
            self.stats["unknown_landmark"] += 1
            return
        unlinked = [r for r in robots if r not in self.linked]
        if not unlinked:
            if replayed and not self.islands.first_replay(obs):
                return
            ctx: object = self
            if self.gate is not None:
                if self.faults is not None and self.faults.screen(obs) is not None:
                    return
                verdict = self.gate.verdict(obs)
                if self.faults is not None and verdict != "untested" and self._fault_verdict(obs, verdict):
                    return
                if verdict == "gated":
                    return
                if verdict == "verified" and self._verified is not None:
                    ctx = self._verified
                if self.faults is not None:
                    ctx = self.faults.context(ctx, obs)
            self._pending.add_factors(kinds.to_factors(obs, ctx), obs.message_id)
            self.stats[f"factor_{obs.KIND}"] += 1
            return
        if not replayed:
            if (self.faults is not None and len(unlinked) == 1
                    and self.faults.island_ambiguous(obs, unlinked[0], self._position) is not None):
                return
            self.islands.hold(obs, unlinked)
        if len(unlinked) == 1:
            merge = self.islands.try_link(unlinked[0], obs)
            if merge is not None:
                self._merge(merge)

    def _fault_verdict(self, obs: Observation, verdict: str) -> bool:
        """The fault checks after the gate's verdict (estimator.fault_checks); True: the measurement is
        refused, or was taken with the others of a robot whose odometry was found broken (its track is
        then re-seeded: the odometry over the break loosened, the failed measurements taken robustly)."""
        if self.faults.after_gate(obs, gated=verdict == "gated") is not None:
            return True
        jump = self.faults.verdict(obs, verdict in ("verified", "passed"), taken=verdict == "released")
        if jump is None:
            return False
        robot, start_ns, end_ns, failed = jump
        for o in failed:
            self._pending.add_factors(kinds.to_factors(o, self), o.message_id)
            self.stats[f"factor_{o.KIND}"] += 1
        self.timeline.loosen(robot, start_ns, end_ns, JUMP_SIGMA)
        return verdict == "gated" or obs in failed

    def _position(self, robot: str, stamp_ns: int, with_heading: bool = False):
        """A linked robot's estimated (x, y) [m] (or (x, y, theta)) at a stamp; None if unlinked."""
        if robot not in self.linked:
            return None
        e = self.frames.estimate(robot, stamp_ns, False)
        if e is None or not e.linked:
            return None
        return e.xyt if with_heading else e.xyt[:2]

    def _candidates(self) -> list[tuple[str, str]]:
        """The targets a measurement could be of (estimator.fault_checks): linked robots, known landmarks."""
        return [(r, "robot") for r in sorted(self.linked)] + [(lm, "landmark") for lm in self.landmarks.ids()]

    def _merge(self, merge: IslandMerge) -> None:
        """Queue an island's merge and replay the measurements it held; linked_by gets the data time
        of the link (a held measurement replayed at another island's merge is older)."""
        self.timeline.link_frame(merge.robot, merge.values, merge.segments)
        self.linked_by[merge.robot] = (self._newest_ns, merge.by)
        if merge.prior is not None:
            self._pending.add_factor(merge.prior)
        for obs in merge.held:
            self._measurement(obs, obs.robots(), replayed=True)

