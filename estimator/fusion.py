"""FusionCore: the server's estimator side, identical for live serving, log replay and crash recovery.

A live server, `fleetloc replay LOG.mcap` and a restarted server all drive this class through the
same three calls, in the order the write-ahead log holds them:

    admit(obs, now_ns)  -> "accept" | "duplicate" | Refusal   (pure check, no state change)
    accept(obs)         -> into the bounded reorder buffer (after the log write)
    step(watermark_ns)  -> release every buffered observation with stamp <= watermark (stamp order),
                           apply them to the SharedGraph, one iSAM2 update; the watermark is logged,
                           so a replay releases and updates at exactly the same points as live did and
                           reproduces its estimates bit for bit.

Refused: stamps further than `max_future_s` ahead of the server clock (live only: a log replay was
already admitted; retryable while the clock gets there within one late window), stamps older than the
late window of the robots an observation involves, each robot's window ending at its own newest stamp
(`clock_of`; a landmark map is time-invariant: never; final), and a full reorder buffer (retryable).
Missing seqs are counted per robot (`seq_missing`). Duplicates (same robot, boot_id, seq, exactly as
SeqWindow records what was logged) are idempotent: not applied twice, not refused (robots resend
unacknowledged observations after a server restart).
"""

from __future__ import annotations

import heapq
import logging
import math
from bisect import bisect_right
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Literal

from fleetloc.estimator.boots import Boots
from fleetloc.estimator.containment import MessageId, Quarantine, StepFailed
from fleetloc.estimator.input_calibration import InputCalibration
from fleetloc.estimator.lives import Lives, robot_of
from fleetloc.estimator.shared_graph import GraphConfig, SharedGraph
from fleetloc.estimator.types import RobotEstimate
from fleetloc.factors import LandmarkPosition, Observation, Odometry

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Refusal:
    """Why an observation (or a payload that never became one) was refused.

    retryable: the same payload sent again later may be accepted (a full buffer, a robot over its
    budget, a step that could not be applied yet); False for a payload that will always be refused
    (malformed, out of physical range, outside the robot's late window). A client keeps a retryable
    refusal in its outbox and sends it again; it drops a final one."""

    robot: str
    reason: str
    kind: str | None = None
    boot_id: str | None = None
    seq: int | None = None
    retryable: bool = False

    def to_dict(self) -> dict:
        return {"robot": self.robot, "reason": self.reason, "kind": self.kind, "boot_id": self.boot_id,
                "seq": self.seq, "retryable": self.retryable}


Admission = Literal["accept", "duplicate"] | Refusal


class SeqWindow:
    """Which seqs of one (robot, boot_id) were logged, exactly, in bounded memory.

    `floor`: every seq 0..floor was logged (contiguous from the sender's first seq, 0). Above it the
    logged seqs are held as sorted disjoint runs [lo, hi] (memory per gap, not per seq: a sender that
    lost one message keeps two numbers). `seq in window` is never True for a seq that was not
    logged, because acknowledgements are built from it (transports.server): past `limit` runs the
    oldest run above the floor is forgotten, so those seqs count as not logged (a resend of one is
    logged again, and the graph's own duplicate memory ignores it: idempotent), never the reverse.

    Not estimator.bounded.Dedup: that one forgets a sender whose messages all left the window (the
    graph then refuses its repeats as too late); admission must still recognise a robot's resend of
    long-acknowledged data as a duplicate, so it keeps a per-sender floor for ever."""

    def __init__(self, limit: int = 4096) -> None:
        self.floor = -1
        self._lo: list[int] = []  # run starts, ascending, each > floor + 1
        self._hi: list[int] = []  # run ends, _lo[i] <= _hi[i] < _lo[i + 1] - 1
        self.limit = limit
        self.forgotten = 0  # seqs dropped from memory with their run (see the class docstring)

    def __contains__(self, seq: int) -> bool:
        if seq <= self.floor:
            return True
        i = bisect_right(self._lo, seq) - 1
        return i >= 0 and seq <= self._hi[i]

    @property
    def highest(self) -> int:
        """The highest logged seq (the floor when nothing above it is held)."""
        return self._hi[-1] if self._hi else self.floor

    @property
    def missing(self) -> int:
        """Seqs not logged between the floor and the highest logged (a gap in what the sender sent,
        until a resend fills it)."""
        held = sum(hi - lo + 1 for lo, hi in zip(self._lo, self._hi))
        return self.highest - self.floor - held

    def add(self, seq: int) -> None:
        if seq in self:
            return
        i = bisect_right(self._lo, seq)  # runs before i start at or below seq (and end below it)
        left = i > 0 and self._hi[i - 1] == seq - 1
        right = i < len(self._lo) and self._lo[i] == seq + 1
        if left and right:
            self._hi[i - 1] = self._hi[i]
            del self._lo[i], self._hi[i]
        elif left:
            self._hi[i - 1] = seq
        elif right:
            self._lo[i] = seq
        else:
            self._lo.insert(i, seq)
            self._hi.insert(i, seq)
        if self._lo and self._lo[0] == self.floor + 1:
            self.floor = self._hi[0]
            del self._lo[0], self._hi[0]
        if len(self._lo) > self.limit:
            self.forgotten += self._hi[0] - self._lo[0] + 1
            del self._lo[0], self._hi[0]


class FusionCore:
    """Admission, reorder buffer and the SharedGraph behind the server (see the module docstring).

    reorder_s:    the watermark trails the newest stamp by this much (data time)
    max_future_s: live admission refuses stamps further ahead of the server clock than this
    max_buffered: reorder-buffer bound (observations); beyond it new observations are refused
    auto_reference: the reference robot is the first robot whose odometry is accepted (its start pose
                  is `config.reference_pose`); the graph is created then. Deterministic on replay: the
                  log holds the accepted observations in order.
    common_stamp_s: after a step every robot's estimate is at one stamp, the newest data time the step
                  applied (`applied_ns`), when its odometry ends at most this long before it [s]: the
                  fleet's poses at one instant, which is what relative positions need (robots whose
                  odometry ticks at different times, as TIERS's, were otherwise published up to a
                  period apart: 1.5 cm at 0.3 m/s and 20 Hz). The odometry's last twist carries a robot
                  there, with its covariance (estimator.track). A robot further behind keeps its own
                  newest stamp.
    """

    def __init__(self, config: GraphConfig, *, reorder_s: float = 0.05, max_future_s: float = 5.0,
                 max_buffered: int = 200_000, auto_reference: bool = False, common_stamp_s: float = 0.25,
                 quarantine: Quarantine | None = None) -> None:
        self.config = config
        #: the --noise-params model applied to each observation on acceptance (estimator.input_calibration)
        self._input = InputCalibration.from_json(config.input_noise) if config.input_noise else None
        #: which graph track each robot's boot is on (a reboot is a new track, estimator.lives)
        self.lives = Lives()
        #: the robots and boots admitted, bounded (estimator.boots)
        self.boots = Boots()
        #: observations never applied (estimator.containment): refused at admission, skipped on replay
        self.quarantine = quarantine if quarantine is not None else Quarantine()
        self.graph: SharedGraph | None = None if auto_reference else SharedGraph(config)
        self.reorder_ns = int(reorder_s * 1e9)
        self.max_future_ns = math.inf if math.isinf(max_future_s) else int(max_future_s * 1e9)
        self.max_buffered = max_buffered
        self.window_ns = int(config.late_window_s * 1e9)  # what the graph would still apply
        self._heap: list[tuple[int, int, Observation]] = []
        self._order = 0
        self._seen: dict[tuple[str, str], SeqWindow] = {}
        self.newest_ns: int | None = None  # the fleet's newest stamp (the watermark follows it)
        self._newest_of: dict[str, int] = {}  # robot -> its newest accepted stamp (its late window)
        self.applied_ns: int | None = None  # the newest stamp a step applied (not a map's)
        self.common_stamp_ns = int(common_stamp_s * 1e9)
        self.counts: Counter[str] = Counter()
        self.n_obs: Counter[str] = Counter()
        self.robots: set[str] = set()

    # ------------------------------------------------------------------ the three calls
    def admit(self, obs: Observation, now_ns: int | None = None) -> Admission:
        """Check an observation without changing any state. `now_ns` None: no future check (replay)."""
        window = self._seen.get((obs.robot, obs.boot_id))
        if window is not None and obs.seq in window:
            return "duplicate"
        if obs.message_id in self.quarantine:
            return self._refusal(obs, self.quarantine.reasons[obs.message_id])
        why = self.boots.check(obs)
        if why is not None:
            return self._refusal(obs, why)
        if now_ns is not None and obs.stamp_ns > now_ns + self.max_future_ns:
            # retryable when the server clock gets there within one late window (a robot whose clock runs
            # ahead by a few seconds more than max_future_s gets its data in late, not lost); further
            # ahead it is final: the client would hold it, and everything after it, that long
            ahead = obs.stamp_ns - now_ns
            return self._refusal(obs, f"stamp_ns {obs.stamp_ns} is {ahead / 1e9:.1f} s ahead of the server clock "
                                      f"(limit {self.max_future_ns / 1e9:g} s)",
                                 retryable=ahead <= self.max_future_ns + self.window_ns)
        is_map = isinstance(obs, LandmarkPosition)  # time-invariant: never outside the window
        clock = None if is_map else self.clock_of(obs)
        if clock is not None and obs.stamp_ns < clock - self.window_ns:
            # final: the robots' newest stamps only grow, so a resend is as late
            return self._refusal(obs, f"stamp_ns {obs.stamp_ns} is {(clock - obs.stamp_ns) / 1e9:.1f} s before the "
                                      f"newest data of {'/'.join(obs.robots())}: outside the "
                                      f"{self.window_ns / 1e9:g} s window")
        if len(self._heap) >= self.max_buffered:
            return self._refusal(obs, f"reorder buffer full ({self.max_buffered} observations)", retryable=True)
        return "accept"

    def clock_of(self, obs: Observation) -> int | None:
        """The newest stamp [ns] accepted from the robots `obs` involves (its sender, and a robot it
        measures), None before any: the late window is per robot, so a robot whose clock runs far
        ahead of the others (or one stamp near now among data hours old) makes only its own data, and
        measurements of it, late. A measurement is judged by every robot in it because the graph
        needs each one's odometry at its stamp (estimator.shared_graph)."""
        stamps = [self._newest_of[r] for r in obs.robots() if r in self._newest_of]
        return max(stamps) if stamps else None

    def accept(self, obs: Observation) -> None:
        """Take an admitted observation into the reorder buffer (call after it is logged)."""
        self._seen.setdefault((obs.robot, obs.boot_id), SeqWindow()).add(obs.seq)
        for forgotten in self.boots.add(obs):
            del self._seen[forgotten]
        if obs.message_id in self.quarantine:  # logged before a step failed on it: answered, never applied
            self.counts["quarantined"] += 1
            return
        if self._input is not None:
            obs = self._input.apply(obs)
            if obs is None:  # meaningless under the model (a depth reading far off the camera's axis)
                self.counts["dropped_by_noise_model"] += 1
                return
        if self.graph is None and isinstance(obs, Odometry):
            self.config = replace(self.config, reference_robot=obs.robot)
            self.graph = SharedGraph(self.config)
        heapq.heappush(self._heap, (obs.stamp_ns, self._order, obs))
        self._order += 1
        if not isinstance(obs, LandmarkPosition):
            self.newest_ns = obs.stamp_ns if self.newest_ns is None else max(self.newest_ns, obs.stamp_ns)
            self._newest_of[obs.robot] = max(self._newest_of.get(obs.robot, obs.stamp_ns), obs.stamp_ns)
        self.counts["accepted"] += 1

    def proposed_watermark(self, now_ns: int | None = None, *, drain: bool = False) -> int | None:
        """The watermark a live server would step to now (everything when `drain`), None if nothing new.

        W = max(newest stamp, now_ns) - reorder: an observation waits at most `reorder_s` after its
        stamp, whether or not newer data arrived (a fleet whose odometry ticks together would otherwise
        wait a whole odometry period for the newest stamp to move on); stamps in the past of the
        clock (a dataset, a lagging robot) are applied at once and the graph places late ones."""
        if not self._heap or self.newest_ns is None:
            return None
        w = self.newest_ns if drain else max(self.newest_ns, now_ns or self.newest_ns) - self.reorder_ns
        if self._heap[0][0] > w:
            return None
        return w

    def step(self, watermark_ns: int, publish: Callable[[set[str]], None] | None = None) -> set[str]:
        """Apply every buffered observation with stamp <= watermark, one iSAM2 update, then
        `publish(robots)` (the server sends the estimates), then, in bounded mode and when due, the
        marginalisation of what left the window: its re-elimination (tens of ms) comes after the
        estimates went out, not before. Replays call step the same way (publish or not: reading
        estimates changes no state), so live and replay stay identical.

        Returns the robots whose estimate may have changed (every robot with a track: the update
        moves all correlated poses)."""
        if self.graph is None:  # auto reference: no odometry yet, keep everything buffered
            if publish is not None:
                publish(set())
            return set()
        applied: list[Observation] = []  # the step's observations: suspects when it fails (containment)
        while self._heap and self._heap[0][0] <= watermark_ns:
            _, _, obs = heapq.heappop(self._heap)
            applied.append(obs)
            routed = self.lives.route(obs)
            if routed.robot not in self.graph.tracks and routed.robot in self.lives.previous:  # a reboot's first
                self.graph.continues(routed.robot, self.lives.previous[routed.robot])
            try:
                self.graph.process(routed)
            except Exception as exc:  # noqa: BLE001 - the graph's state is unknown after it: contain it
                # (estimator.containment); the suspect is the measurement that raised, or this observation
                self.counts["internal_errors"] += 1
                log.warning("error applying %s seq %s of %s", obs.KIND, obs.seq, obs.robot, exc_info=exc)
                raise StepFailed(_robots_named(frozenset({self.graph.applying or routed.message_id})), exc,
                                 watermark_ns) from exc
            self.n_obs[obs.robot] += 1
            if not isinstance(obs, LandmarkPosition):
                self.applied_ns = obs.stamp_ns if self.applied_ns is None else max(self.applied_ns, obs.stamp_ns)
        try:
            self.graph.flush(marginalize=False)
        except Exception as exc:  # noqa: BLE001 - iSAM2 failed the update: contain it (estimator.containment)
            # a measurement released inside flush that raised, else the update's measurements (containment
            # bisects them), else (an update of odometry alone) the step's observations
            suspects = {self.graph.applying} if self.graph.applying else self.graph.pending_sources
            raise StepFailed(_robots_named(frozenset(suspects)) or _ids(applied), exc, watermark_ns) from exc
        self.counts["steps"] += 1
        # one update moves every correlated pose, not only those of the robots that sent data
        self.robots = {robot_of(track_id) for track_id in self.graph.tracks}
        if publish is not None:
            publish(set(self.robots))
        try:
            self.graph.marginalize()
        except Exception as exc:  # noqa: BLE001 - as above; a marginalisation has no sources of its own
            raise StepFailed(_ids(applied), exc, watermark_ns) from exc
        return set(self.robots)

    # ------------------------------------------------------------------ reading
    def linked_robots(self) -> set[str]:
        """The robots whose newest life is in the reference frame (estimator.lives). Safe to call from
        another thread than the one stepping: it reads copies (list() and set() of a dict or set are
        single steps under the GIL)."""
        graph = self.graph
        if graph is None:
            return set()
        tracks, linked = list(graph.tracks), set(graph.linked)
        return {robot_of(t) for t in tracks if t in linked and self.lives.current(robot_of(t)) == t}

    @property
    def senders(self) -> int:
        """(robot, boot_id) pairs whose seqs admission remembers (bounded, estimator.boots)."""
        return len(self._seen)

    @property
    def buffered(self) -> int:
        return len(self._heap)

    def logged_floor(self, robot: str, boot_id: str) -> int:
        """The highest seq of (robot, boot_id) up to which every seq was accepted (so logged first, on
        a server), -1 for none: what an ack may cover without listing (transports.acks)."""
        window = self._seen.get((robot, boot_id))
        return -1 if window is None else window.floor

    def seq_missing(self) -> dict[str, int]:
        """Per robot, the seqs not (yet) received between those that were (all boots): messages
        lost on the way, or still to be resent."""
        out: Counter[str] = Counter()
        for (robot, _), window in self._seen.items():
            out[robot] += window.missing
        return dict(out)

    def estimate(self, robot: str, *, with_cov: bool = True, with_frame: bool = False,
                 stale: bool = False, frame_of: RobotEstimate | None = None) -> RobotEstimate | None:
        """The robot's newest pose as a RobotEstimate message: at the fleet's newest applied stamp when
        its odometry ends at most common_stamp_s before it, else at the end of its odometry.

        with_frame: compute ref_T_odom and its covariance now; else `frame_of`'s are carried over
        (a live server refreshes the frame less often than the pose), or none."""
        life = self.lives.current(robot)  # a rebooted robot's newest life (estimator.lives)
        track = None if self.graph is None else self.graph.tracks.get(life)
        if track is None or not track.node_keys:
            return None
        stamp = track.covered_until_ns or track.node_stamps[-1]
        if self.applied_ns is not None and 0 < self.applied_ns - stamp <= self.common_stamp_ns:
            stamp = self.applied_ns  # the fleet's instant (see the class docstring)
        est = self.graph.estimate(life, stamp, with_cov=with_cov)
        if est is None:
            return None
        frame, frame_cov = (None, None)
        if with_frame and est.linked:
            got = self.graph.ref_T_odom(life)
            if got is not None:
                frame, frame_cov = got
        elif not with_frame and frame_of is not None:
            frame, frame_cov = frame_of.ref_T_odom_xyt, frame_of.ref_T_odom_cov_3x3
        return RobotEstimate.build(robot, est.stamp_ns, est.xyt, est.cov, frame, frame_cov, est.linked, stale,
                                   self.n_obs[robot])

    def _refusal(self, obs: Observation, reason: str, *, retryable: bool = False) -> Refusal:
        return Refusal(obs.robot, reason, obs.KIND, obs.boot_id, obs.seq, retryable)


def _robots_named(ids: frozenset[MessageId]) -> frozenset[MessageId]:
    """Message ids with graph track ids (estimator.lives) back to the robots' names."""
    return frozenset((robot_of(robot), boot_id, seq) for robot, boot_id, seq in ids)


def _ids(observations: list[Observation]) -> frozenset[MessageId]:
    return frozenset(o.message_id for o in observations)
