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
already admitted), stamps older than the graph's window (a landmark map is time-invariant: never), and a
full reorder buffer. Missing seqs are counted per robot (`seq_missing`). Duplicates (same
robot, boot_id, seq) are idempotent: not applied twice, not refused (robots resend unacknowledged
observations after a server restart).
"""

from __future__ import annotations

import heapq
import logging
import math
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Literal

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
    """Which seqs of one (robot, boot_id) were seen, in bounded memory.

    Everything at or below `floor` counts as seen; above it an explicit set, folded into the floor
    once it holds more than `limit` entries (a seq older than the fold is then treated as seen,
    which only matters for a resend older than `limit` messages: still idempotent).

    Not estimator.bounded.Dedup: that one forgets a sender whose messages all left the window (the
    graph then refuses its repeats as too late); admission must still recognise a robot's resend of
    long-acknowledged data as a duplicate, so it keeps a per-sender floor for ever."""

    def __init__(self, limit: int = 4096) -> None:
        self.floor = -1
        self.above: set[int] = set()
        self.limit = limit

    def __contains__(self, seq: int) -> bool:
        return seq <= self.floor or seq in self.above

    @property
    def missing(self) -> int:
        """Seqs not seen between the floor and the highest seen (a gap in what the sender sent, until
        a resend fills it; those folded into the floor are no longer counted)."""
        return max(self.above) - self.floor - len(self.above) if self.above else 0

    def add(self, seq: int) -> None:
        self.above.add(seq)
        while self.floor + 1 in self.above:
            self.floor += 1
            self.above.discard(self.floor)
        if len(self.above) > self.limit:
            cut = sorted(self.above)[len(self.above) - self.limit // 2]
            self.above = {s for s in self.above if s > cut}
            self.floor = cut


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
                 max_buffered: int = 200_000, auto_reference: bool = False, common_stamp_s: float = 0.25) -> None:
        self.config = config
        self.graph: SharedGraph | None = None if auto_reference else SharedGraph(config)
        self.reorder_ns = int(reorder_s * 1e9)
        self.max_future_ns = math.inf if math.isinf(max_future_s) else int(max_future_s * 1e9)
        self.max_buffered = max_buffered
        self.window_ns = int(config.late_window_s * 1e9)  # what the graph would still apply
        self._heap: list[tuple[int, int, Observation]] = []
        self._order = 0
        self._seen: dict[tuple[str, str], SeqWindow] = {}
        self.newest_ns: int | None = None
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
        if now_ns is not None and obs.stamp_ns > now_ns + self.max_future_ns:
            return self._refusal(obs, f"stamp_ns {obs.stamp_ns} is {(obs.stamp_ns - now_ns) / 1e9:.1f} s ahead of "
                                      f"the server clock (limit {self.max_future_ns / 1e9:g} s)")
        is_map = isinstance(obs, LandmarkPosition)  # time-invariant: never outside the window
        if self.newest_ns is not None and not is_map and obs.stamp_ns < self.newest_ns - self.window_ns:
            return self._refusal(obs, f"stamp_ns {obs.stamp_ns} is {(self.newest_ns - obs.stamp_ns) / 1e9:.1f} s "
                                      f"before the newest data: outside the {self.window_ns / 1e9:g} s window")
        if len(self._heap) >= self.max_buffered:
            return self._refusal(obs, f"reorder buffer full ({self.max_buffered} observations)")
        return "accept"

    def accept(self, obs: Observation) -> None:
        """Take an admitted observation into the reorder buffer (call after it is logged)."""
        self._seen.setdefault((obs.robot, obs.boot_id), SeqWindow()).add(obs.seq)
        if self.graph is None and isinstance(obs, Odometry):
            self.config = replace(self.config, reference_robot=obs.robot)
            self.graph = SharedGraph(self.config)
        heapq.heappush(self._heap, (obs.stamp_ns, self._order, obs))
        self._order += 1
        if not isinstance(obs, LandmarkPosition):
            self.newest_ns = obs.stamp_ns if self.newest_ns is None else max(self.newest_ns, obs.stamp_ns)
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
        while self._heap and self._heap[0][0] <= watermark_ns:
            _, _, obs = heapq.heappop(self._heap)
            try:
                self.graph.process(obs)
            except Exception:  # noqa: BLE001 - a bug on one observation must not stop the service
                # (nor its recovery: a replay of the log meets the same error here and skips it too)
                self.counts["internal_errors"] += 1
                log.exception("internal error applying %s seq %s of %s; skipped", obs.KIND, obs.seq, obs.robot)
            self.n_obs[obs.robot] += 1
            if not isinstance(obs, LandmarkPosition):
                self.applied_ns = obs.stamp_ns if self.applied_ns is None else max(self.applied_ns, obs.stamp_ns)
        self.graph.flush(marginalize=False)
        self.counts["steps"] += 1
        # one update moves every correlated pose, not only those of the robots that sent data
        self.robots = set(self.graph.tracks)
        if publish is not None:
            publish(set(self.robots))
        self.graph.marginalize()
        return set(self.robots)

    # ------------------------------------------------------------------ reading
    @property
    def buffered(self) -> int:
        return len(self._heap)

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
        track = None if self.graph is None else self.graph.tracks.get(robot)
        if track is None or not track.node_keys:
            return None
        stamp = track.covered_until_ns or track.node_stamps[-1]
        if self.applied_ns is not None and 0 < self.applied_ns - stamp <= self.common_stamp_ns:
            stamp = self.applied_ns  # the fleet's instant (see the class docstring)
        est = self.graph.estimate(robot, stamp, with_cov=with_cov)
        if est is None:
            return None
        frame, frame_cov = (None, None)
        if with_frame and est.linked:
            got = self.graph.ref_T_odom(robot)
            if got is not None:
                frame, frame_cov = got
        elif not with_frame and frame_of is not None:
            frame, frame_cov = frame_of.ref_T_odom_xyt, frame_of.ref_T_odom_cov_3x3
        return RobotEstimate.build(robot, est.stamp_ns, est.xyt, est.cov, frame, frame_cov, est.linked, stale,
                                   self.n_obs[robot])

    def _refusal(self, obs: Observation, reason: str) -> Refusal:
        return Refusal(obs.robot, reason, obs.KIND, obs.boot_id, obs.seq)
