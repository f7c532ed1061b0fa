"""The server's inbound side: what robots send, drained from Zenoh FIFO channels, admitted or refused.

For each observation payload, in this order:

    budget (on the key, nothing decoded) -> decode + validate (codec) -> key/payload consistency
    -> FusionCore.admit
    refused:   put the reason on fleetloc/<fleet>/<robot>/rejected, count it
    accepted:  write to the MCAP log (flushed) -> FusionCore.accept -> pending ack (transports.acks)

Truth (simulators) is checked and logged, never fused; robots' liveliness tokens (a JSON client's,
a ROS robot's publishers': transports.ros2.inbound) mark them stale or present again; ROS 2
samples (options.ros2) are decoded by transports.ros2.inbound and then admitted like JSON ones,
without acks. The intake runs on the server's worker thread only; the
FusionCore is passed in on every call (the server rebuilds it when a step fails).
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time

import orjson
import zenoh

from fleetloc.estimator.fusion import FusionCore, Refusal
from fleetloc.factors import codec
from fleetloc.factors.errors import FleetlocError
from fleetloc.transports import refusals
from fleetloc.transports.acks import PendingAcks
from fleetloc.transports.budget import RobotBudget
from fleetloc.transports.publisher import Publisher
from fleetloc.transports.refusals import ServerStats
from fleetloc.transports.server_options import ServerOptions, robot_budgets
from fleetloc.transports.wal import truth_of
from fleetloc.transports.zenoh_keys import RESERVED_IDS, FleetKeys

log = logging.getLogger(__name__)
#: observation keys whose parsed (robot, kind) the intake keeps (a fleet has a few per robot)
KEY_CACHE_MAX = 4096


class Intake:
    """Observations, truth and presence in (see the module docstring). `subscribe` declares the
    channels; `attach_log` gives it the write-ahead log (None: no log, truth is dropped)."""

    def __init__(self, options: ServerOptions, keys: FleetKeys, stats: ServerStats, publisher: Publisher, *,
                 rerun=None) -> None:
        self.options = options
        self.keys = keys
        self.stats = stats
        self._publisher = publisher
        self._rerun = rerun
        self._budgets = robot_budgets(options)
        self._acks = PendingAcks(options.ack_every_s)
        self._key_cache: dict[str, tuple[str, str | None]] = {}
        self._channels: list = []
        self._wal = None
        self._stream = None
        self._ros2_in = None  # transports.ros2.inbound.Ros2Inbound with options.ros2
        #: robots whose liveliness token is gone (their estimates are published stale)
        self.stale: set[str] = set()
        self._last_data_wall = time.monotonic()

    def attach_log(self, wal) -> None:
        self._wal = wal

    def attach_stream(self, stream) -> None:
        """The primary's log stream (transports.log_stream.StreamOut; None: none): each accepted
        observation goes on it right after the log."""
        self._stream = stream

    def subscribe(self, s: zenoh.Session, ros2_in=None, ros2_keys=()) -> list:
        """Declare the channels the worker drains; returns the subscribers (to undeclare).

        Observations, truth and presence are pulled by the worker from bounded FIFO channels filled
        by Zenoh itself: no Python callback per sample (each would take the GIL on a Zenoh thread),
        and a full channel blocks Zenoh's receive path, which BLOCK publishers feel as backpressure."""
        k, o = self.keys, self.options
        fifo = zenoh.handlers.FifoChannel
        self._channels = [
            ("obs", s.declare_subscriber(k.all_obs, fifo(o.queue_size))),
            ("truth", s.declare_subscriber(k.all_truth, fifo(o.queue_size))),
            ("alive", s.liveliness().declare_subscriber(k.all_alive, fifo(1024), history=True)),
        ]
        self._ros2_in = ros2_in
        self._channels += [("ros2", s.declare_subscriber(key, fifo(o.queue_size))) for key in ros2_keys]
        if ros2_in is not None:  # ROS robots' presence: their publishers' rmw_zenoh liveliness tokens
            self._channels.append(("ros2_alive", s.liveliness().declare_subscriber(ros2_in.liveliness_key, fifo(1024),
                                                                                   history=True)))
        return [sub for _, sub in self._channels]

    def unsubscribe(self) -> None:
        """Forget the channels (the server undeclares them with the session)."""
        self._channels = []

    def idle(self, now: float) -> bool:
        """No observation accepted for idle_drain_s [s] of wall time (`now`, monotonic)."""
        return now - self._last_data_wall > self.options.idle_drain_s

    def drain(self, core: FusionCore, limit: int = 5000, hold=None) -> int:
        """Handle what the channels hold (at most `limit` samples); returns how many were handled.
        `hold(robot, key, payload)` (a standby, transports.standby): JSON observations go there
        instead, undecoded and unbudgeted (they are admitted, or not, at takeover).

        A sample past its robot's budget (robot_budgets: checked on the key's robot and the payload's
        length, nothing decoded or copied) is dropped and counted (`over_budget`, `truth_over_budget`):
        the channel drains at that cost, so one flooding robot neither fills it for the others nor gets
        more than its budget of estimator work; the robot is told in _refuse_over_budget."""
        n = 0
        budgets = self._budgets
        for what, sub in self._channels:
            budget = budgets.get("obs" if what == "ros2" else what)  # a robot's one budget, whichever wire
            while n < limit:
                sample = sub.try_recv()
                if sample is None:
                    break
                n += 1
                try:
                    if what == "obs":
                        key = str(sample.key_expr)
                        if hold is not None:
                            hold(self.key_parts(key)[0], key, sample.payload.to_bytes())
                        elif budget is None or budget.take(self.key_parts(key)[0], len(sample.payload),
                                                           time.monotonic()):
                            self.handle_obs(core, key, sample.payload.to_bytes())
                        else:
                            self.stats.counts["over_budget"] += 1
                    elif what == "ros2":
                        self._drain_ros2(core, str(sub.key_expr), sample, budget)
                    elif what == "alive":
                        self._handle_alive(str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT)
                    elif what == "ros2_alive":
                        changed = self._ros2_in.liveliness(str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT)
                        if changed is not None:
                            self._mark_present(*changed)
                    elif self._wal is not None:
                        key = str(sample.key_expr)
                        if budget is None or budget.take(self.keys.robot_of(key) or "_unknown", len(sample.payload),
                                                         time.monotonic()):
                            self._handle_truth(key, sample.payload.to_bytes())
                        else:
                            self.stats.counts["truth_over_budget"] += 1
                except FleetlocError as exc:
                    self.stats.counts["errors"] += 1
                    log.error("%s", exc)
                except Exception:  # noqa: BLE001 - the server keeps running; the count shows it
                    self.stats.counts["internal_errors"] += 1
                    log.exception("internal error handling a %s sample", what)
        if budgets:
            self._refuse_over_budget(time.monotonic())
        return n

    def flush_acks(self, core: FusionCore, now: float, force: bool = False) -> None:
        """Send the pending acks (at most every ack_every_s [s]; all now with `force`)."""
        for robot, msg in self._acks.take_due(now, core.logged_floor, force):
            self._publisher.put(self.keys.ack(robot), orjson.dumps(msg))  # orjson: ~10x cheaper than json

    def _drain_ros2(self, core: FusionCore, owner: str, sample: zenoh.Sample, budget: RobotBudget | None) -> None:
        """One sample of a ROS 2 channel: handled on the one subscription that owns its key (Route.owner:
        subscriptions may overlap), within its robot's budget (checked on the key, before decoding)."""
        route = self._ros2_in.route(str(sample.key_expr))
        if route.owner != owner:
            return
        payload = sample.payload
        if budget is not None and not budget.take(route.robot, len(payload), time.monotonic()):
            self.stats.counts["over_budget"] += 1
            return
        att = sample.attachment
        self._handle_ros2(core, route, payload.to_bytes(), None if att is None else att.to_bytes())

    def _handle_ros2(self, core: FusionCore, route, payload: bytes, attachment: bytes | None) -> None:
        """Decode (transports.ros2.inbound), then the JSON observations' admission and log; ROS robots
        get no acks (they do not listen for them), their refusals go on the same rejected keys."""
        from fleetloc.transports.ros2.inbound import Rejection, TruthSample

        counts = self.stats.counts
        counts["received"] += 1
        counts["ros2_received"] += 1
        got = self._ros2_in.receive(route, payload, attachment)
        if got is None:
            counts["ros2_odometry_first"] += 1  # a chain's first message: the next gives the increment
        elif isinstance(got, Rejection):
            if not got.ignored:
                return self.refuse(got.refusal, got.reason_class)
            counts["ros2_ignored"] += 1
            self.stats.reasons[got.reason_class] += 1
            if got.tell:
                self._publisher.put_refusal(got.refusal)
        elif isinstance(got, TruthSample):
            if self._wal is not None:
                self._wal.write_truth(self.keys.truth(got.robot),
                                      {"robot": got.robot, "stamp_ns": got.stamp_ns, "xyt": list(got.xyt)})
        else:
            self.admit(core, got, None, ack=False)

    def _handle_truth(self, key: str, payload: bytes) -> None:
        """Log a simulator's truth message once it checks out (wal.truth_of); anything else is counted
        (`truth_refused`), not logged line by line: a flood of bad truth must not flood the log."""
        try:
            record = truth_of(payload, self.keys.robot_of(key))
        except FleetlocError as exc:
            self.stats.counts["truth_refused"] += 1
            log.debug("truth on %s refused: %s", key, exc)
            return
        self._wal.write_truth(key, record)

    def _refuse_over_budget(self, now: float) -> None:
        """One retryable refusal per robot over its observation budget, at most once per notice period
        (the ack period), saying how many were refused since the last one: a refusal per dropped
        sample would answer a flood with a flood. It names no seq (nothing was decoded): the robot
        keeps its unacknowledged observations and sends them again later. Truth is dropped silently."""
        budget = self._budgets["obs"]
        for robot, count, since in budget.notices(now):
            during = f" in the last {since:.1f} s" if math.isfinite(since) else ""
            self.refuse(Refusal(robot, f"over budget: {count} observations refused{during}, past this robot's "
                                       f"{budget.level:.4g} obs/s now (at most {budget.rate_hz:g} per robot, "
                                       f"{budget.fleet_rate_hz:g} shared by the fleet) or {budget.bytes_per_s:g} "
                                       "B/s; send them again later", retryable=True), reason_class="over budget")
        self._budgets["truth"].notices(now)

    def key_parts(self, key: str) -> tuple[str, str | None]:
        """(robot or "_unknown", kind or None) of an observation key, parsed once per key (a fleet has a
        few keys per robot); the cache is bounded (cleared past KEY_CACHE_MAX keys)."""
        parts = self._key_cache.get(key)
        if parts is None:
            if len(self._key_cache) >= KEY_CACHE_MAX:
                self._key_cache.clear()
            parts = self._key_cache[key] = (self.keys.robot_of(key) or "_unknown", self.keys.kind_of(key))
        return parts

    @property
    def cached_keys(self) -> int:
        """How many observation keys' parts are cached (at most KEY_CACHE_MAX)."""
        return len(self._key_cache)

    def handle_obs(self, core: FusionCore, key: str, payload: bytes) -> None:
        """One JSON observation from `key`: decoded, checked against its key, admitted or refused."""
        key_robot, key_kind = self.key_parts(key)
        self.stats.counts["received"] += 1
        try:
            obs = codec.decode(payload)
        except FleetlocError as exc:
            return self.refuse(Refusal(key_robot, str(exc), key_kind, *refusals.sender_ids(payload)),
                               refusals.reason_class(exc))
        except Exception as exc:  # noqa: BLE001 - a decoder bug must not stop the server
            return self.refuse(Refusal(key_robot, f"undecodable payload ({type(exc).__name__}: {exc})",
                                       None, *refusals.sender_ids(payload)),
                               f"undecodable payload ({type(exc).__name__})")
        if obs.robot != key_robot:
            return self.refuse(Refusal(key_robot, f"robot {obs.robot!r} in the payload does not match the key's "
                                                  f"{key_robot!r}", obs.KIND, obs.boot_id, obs.seq))
        if obs.KIND != key_kind:
            return self.refuse(Refusal(key_robot, f"kind {obs.KIND!r} does not match the key {key!r}", obs.KIND,
                                       obs.boot_id, obs.seq))
        if obs.robot in RESERVED_IDS:
            return self.refuse(Refusal(key_robot, f"robot id {obs.robot!r} is reserved", obs.KIND, obs.boot_id,
                                       obs.seq))
        self.admit(core, obs, payload)

    def admit(self, core: FusionCore, obs, payload: bytes | None, *, ack: bool = True) -> None:
        """FusionCore.admit, then (accepted) log -> accept, or refuse; `payload`: the JSON it was decoded
        from (None: encoded for the log); `ack`: acknowledge it (JSON robots wait for acks)."""
        verdict = core.admit(obs, time.time_ns())
        if isinstance(verdict, Refusal):
            return self.refuse(verdict)
        if verdict == "accept":
            if self._wal is not None:
                self._wal.write_observation(obs, payload=payload)
            if self._stream is not None:
                self._stream.observation(obs, payload)
            core.accept(obs)
            self._last_data_wall = time.monotonic()
            latest = self._publisher.latest
            if self._rerun is not None and obs.robot in latest and hasattr(obs, "target"):
                target = latest.get(obs.target)
                self._rerun.log_observation(obs, latest[obs.robot].xyt, target.xyt[:2] if target else None)
        else:
            self.stats.counts["duplicate"] += 1
        if ack:  # acked exactly: this seq is in the log (accepted and written, or a duplicate of a logged one)
            self._acks.add(obs.robot, obs.boot_id, obs.seq)

    def refuse(self, refusal: Refusal, reason_class: str | None = None) -> None:
        """Count a refusal by its reason class (`reason_class`, else derived from its reason: the
        counter's keys never grow with the values senders send) and send it, its reason bounded, to the
        robot of the key."""
        refusal = refusals.bound_refusal(refusal)
        self.stats.counts["rejected"] += 1
        self.stats.reasons[reason_class or refusals.reason_class(refusal.reason)] += 1
        self._publisher.put_refusal(refusal)

    def _handle_alive(self, key: str, present: bool) -> None:
        robot = self.keys.robot_of(key)
        if robot is None or robot in RESERVED_IDS:
            return
        self._mark_present(robot, present)

    def _mark_present(self, robot: str, present: bool) -> None:
        """A robot's liveliness (a JSON client's token, or a ROS robot's publishers' tokens) came or
        went: it is stale while gone, and its latest estimate goes out again saying so."""
        if present:
            self.stale.discard(robot)
        else:
            self.stale.add(robot)
        latest = self._publisher.latest
        if robot in latest:
            self._publisher.emit(dataclasses.replace(latest[robot], stale=not present))
