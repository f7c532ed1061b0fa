"""What the server puts on Zenoh: its robots' estimates (computed from the FusionCore, then published,
logged at most log_estimates_hz per robot, handed to ROS 2 and rerun), acks and refusals.

The publisher holds the latest estimate of every robot (`latest`, swapped whole so the snapshot
queryable reads it from a Zenoh thread without a lock) and the per-key Zenoh publishers. Only the
server's worker thread calls it once the server runs.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable

import zenoh

from fleetloc.estimator.fusion import FusionCore, Refusal
from fleetloc.estimator.types import RobotEstimate
from fleetloc.factors.base import ROBOT_ID_RE
from fleetloc.transports import refusals
from fleetloc.transports.mcap_log import estimate_json
from fleetloc.transports.zenoh_keys import FleetKeys


class Publisher:
    """The server's outbound side (see the module docstring). `attach` gives it the session, the log
    (None: no log) and the ROS 2 outbound (None: no ROS 2) once the server has them; before that it
    only computes estimates (publish=False: recovery)."""

    def __init__(self, keys: FleetKeys, *, frame_every_s: float, log_estimates_hz: float, counts, rerun=None) -> None:
        self.keys = keys
        self.frame_every_s = frame_every_s
        self.log_estimates_hz = log_estimates_hz
        self._counts = counts  # ServerStats.counts: estimates, publish_errors, ros2_published
        self._rerun = rerun
        #: robot -> the latest estimate published (swapped whole, read by the snapshot queryable)
        self.latest: dict[str, RobotEstimate] = {}
        self._session: zenoh.Session | None = None
        self._wal = None
        self._ros2_out = None
        self._pubs: dict[str, zenoh.Publisher] = {}
        self._frame_at: dict[str, float] = {}
        self._logged_at: dict[str, float] = {}

    def attach(self, session: zenoh.Session, wal=None, ros2_out=None) -> None:
        self._session, self._wal, self._ros2_out = session, wal, ros2_out

    def detach(self) -> None:
        """Close the ROS 2 outbound and forget the session (the server closes it)."""
        out, self._ros2_out = self._ros2_out, None
        if out is not None:
            out.close()
        self._session = None

    def forget(self) -> None:
        """Forget every estimate (a server stepping down to standby follows another graph)."""
        self.latest, self._frame_at, self._logged_at = {}, {}, {}

    def publish_all(self, core: FusionCore, stale: set[str], robots=None, refresh_frames: bool = False,
                    publish: bool = True, after_puts: Callable[[], None] | None = None) -> None:
        """Compute the estimates of `robots` (default all of `core`), store them as the latest, then
        publish them (unless not `publish`; `after_puts` as in emit_all). `stale`: robots whose
        liveliness token is gone."""
        now = time.monotonic()
        latest = dict(self.latest)
        fresh = []
        for robot in sorted(core.robots if robots is None else robots):
            est = self._estimate(core, robot, latest.get(robot), now, refresh_frames, robot in stale)
            if est is not None:
                latest[robot] = est
                fresh.append(est)
        self.latest = latest
        if publish:
            self.emit_all(fresh, after_puts)

    def _estimate(self, core: FusionCore, robot: str, old: RobotEstimate | None, now: float, refresh_frame: bool,
                  stale: bool) -> RobotEstimate | None:
        """The robot's estimate now; ref_T_odom recomputed at most every frame_every_s [s] of `now`
        (monotonic clock), else the one of `old` kept."""
        frame_due = refresh_frame or now - self._frame_at.get(robot, -1e9) >= self.frame_every_s
        est = core.estimate(robot, with_frame=frame_due, stale=stale, frame_of=old)
        if est is not None and frame_due:
            self._frame_at[robot] = now
        return est

    def emit(self, est: RobotEstimate) -> None:
        """Store one estimate as the robot's latest and publish it."""
        self.latest = {**self.latest, est.robot: est}
        self.emit_all([est])

    def emit_all(self, estimates: list[RobotEstimate], after_puts: Callable[[], None] | None = None) -> None:
        """Publish the estimates back to back, then `after_puts()` (the primary's log stream: its step
        record goes out in the same burst), then log them (when due) and hand them to rerun.

        All puts first, nothing in between: Zenoh's transmit task is woken by the first put and finds
        the others already queued (a put that has to wake a parked transmit task costs ~3x the CPU of
        one that does not), and the estimates go out before the log writes."""
        payloads = [estimate_json(est) for est in estimates]
        for est, payload in zip(estimates, payloads):
            self.put(self.keys.estimate(est.robot), payload, latest_wins=True)
        if after_puts is not None:
            after_puts()
        self._counts["estimates"] += len(estimates)
        if self._ros2_out is not None:
            try:
                self._counts["ros2_published"] += self._ros2_out.publish(estimates)
            except Exception:  # noqa: BLE001 - session closing
                self._counts["publish_errors"] += 1
        for est, payload in zip(estimates, payloads):
            self._record(est, payload)

    def _record(self, est: RobotEstimate, payload: bytes) -> None:
        """Log a published estimate (at most log_estimates_hz per robot) and pass it to rerun."""
        now = time.monotonic()
        if self._wal is not None and now - self._logged_at.get(est.robot, -1e9) >= 1.0 / self.log_estimates_hz:
            self._logged_at[est.robot] = now
            self._wal.write_estimate(est, payload=payload)
        if self._rerun is not None:
            self._rerun.log_estimate(est)

    def put_refusal(self, refusal: Refusal) -> None:
        """Send a (bounded) refusal on the rejected key of its robot (`_unknown` for no valid id)."""
        robot = refusal.robot if ROBOT_ID_RE.match(refusal.robot or "") else "_unknown"
        try:
            self._session.put(self.keys.rejected(robot), json.dumps(refusals.bound_refusal(refusal).to_dict()))
        except Exception:  # noqa: BLE001 - the session may be closing
            self._counts["publish_errors"] += 1

    def put(self, key: str, payload: str | bytes, *, latest_wins: bool = False) -> None:
        """Publish on `key`. `latest_wins` (estimates): congestion control DROP, so a slow subscriber
        never stalls the server (the next estimate supersedes a dropped one); otherwise BLOCK."""
        pub = self._pubs.get(key)
        if pub is None:
            cc = zenoh.CongestionControl.DROP if latest_wins else zenoh.CongestionControl.BLOCK
            pub = self._pubs[key] = self._session.declare_publisher(key, congestion_control=cc,
                                                                    reliability=zenoh.Reliability.RELIABLE)
        try:
            pub.put(payload)
        except Exception:  # noqa: BLE001 - session closing
            self._counts["publish_errors"] += 1
