"""FleetServer: Zenoh in, write-ahead log, FusionCore, estimates out (docs/architecture.md §3-§4).

Threads: one worker thread owns the FusionCore (and so gtsam); it pulls observations from Zenoh FIFO
channels (no per-sample Python callback; Zenoh swallows callback exceptions anyway) and does, in this
order for each payload:

    decode + validate (codec)  -> key/payload consistency -> FusionCore.admit
    refused:   put the reason on fleetloc/<fleet>/<robot>/rejected, count it
    accepted:  write to the MCAP log (flushed) -> FusionCore.accept -> acknowledge (ack topic)

Every `1/rate_hz` seconds it steps the core to the watermark (logged first, so a replay of the log
steps at the same points), publishes the estimates that changed (computed and encoded first, then
put back to back, then logged: a burst of puts wakes Zenoh's transmit task once, not once per put)
and answers snapshot queries from the latest published ones. On start it rebuilds its state from the
log directory (recovery after a crash: what was acknowledged was logged before the ack): it continues
the log's last session or opens a new one (transports.sessions, `session_mode`), and says which in
`session_line`.

A step the estimator fails (iSAM2 failing an update, or an error inside the graph) is contained
(estimator.containment): the observations that caused it are quarantined, refused to their robots
(final) and recorded in the log, and the core is rebuilt from the session's log without them, the
same way a replay or a recovery of the log contains it; the server goes on.

If the worker cannot go on (an exception outside the per-sample and per-step guards, e.g. the log's
disk is full, or `max_failed_steps` estimator steps failing in a row), it records why in `error`
(one line; the traceback is logged at WARNING), withdraws the server from the fleet (liveliness
token, subscriptions, session: robots keep their unacknowledged observations for the next server
instead of waiting on this one) and sets `failed`; `fleetloc serve` then stops with that line and a
non-zero exit.
"""

from __future__ import annotations

import dataclasses
import errno
import json
import logging
import math
import os
import tempfile
import threading
import time
from dataclasses import dataclass

import orjson
import zenoh

from fleetloc.estimator.containment import Quarantine, StepFailed
from fleetloc.estimator.fusion import FusionCore, Refusal
from fleetloc.estimator.shared_graph import GraphConfig
from fleetloc.estimator.types import RobotEstimate
from fleetloc.factors import codec
from fleetloc.factors.base import ROBOT_ID_RE
from fleetloc.factors.errors import FleetlocError, ValidationError, one_line
from fleetloc.transports import refusals
from fleetloc.transports.acks import ack_message
from fleetloc.transports.budget import DEFAULT_BYTES_PER_S, DEFAULT_FLEET_RATE_HZ, DEFAULT_RATE_HZ, RobotBudget
from fleetloc.transports.mcap_log import estimate_json
from fleetloc.transports.refusals import ServerStats
from fleetloc.transports.recovery import rebuild, recover
from fleetloc.transports.control_records import QUARANTINE, SESSION, STEP
from fleetloc.transports.server_status import ServerStatus, snapshot
from fleetloc.transports.sessions import SESSION_GAP_S, SESSION_MODES, read_sessions
from fleetloc.transports.wal import ignore_damage, open_wal, truth_of
from fleetloc.transports.zenoh_keys import RESERVED_IDS, FleetKeys
from fleetloc.transports.zenoh_session import DEFAULT_ENDPOINT, SessionOptions, open_session

log = logging.getLogger(__name__)
#: observation keys whose parsed (robot, kind) the server keeps (a fleet has a few per robot)
KEY_CACHE_MAX = 4096
#: how often the worker swaps in a new status snapshot while samples keep arriving [s]; an idle
#: worker swaps one in before each sleep, so the snapshot is exact whenever the server is idle
STATUS_EVERY_S = 0.05


class ServerError(FleetlocError):
    """The server cannot start (e.g. its log directory is not writable) or could not go on."""


@dataclass(frozen=True)
class ServerOptions:
    """Everything `fleetloc serve` configures. Times in seconds.

    rate_hz:       step + publish cadence of the estimates
    reorder_s:     the reorder buffer holds observations this long (data time) before applying them
    idle_drain_s:  with no new data for this long (wall time) the buffer is applied completely
    max_future_s:  observations stamped further ahead of the server clock are refused
    frame_every_s: ref_T_odom (and its marginal) is recomputed at most this often per robot
    ack_every_s:   acknowledgements (what is logged: a contiguous floor and runs above it, transports.acks)
                   are sent at most this often per robot
    log_estimates_hz: estimates (and their Foxglove twins) written to the log per robot and second
    log_dir:       write-ahead log directory (None: no log, no recovery)
    auto_reference: with graph.reference_robot None, the first robot whose odometry arrives is the
                   reference (False: the landmarks' frame is the reference)
    max_failed_steps: this many estimator steps failing in a row, and not contained (a failure no
                   observation can be blamed for), stop the server; a single one is counted and the next
                   step retries
    session_mode:  on a log: "continue" its last session, "new", or "auto" (continue when the log was
                   last written at most session_gap_s [s] ago), transports.sessions
    accept_damaged_log: start on the intact part of a log that lost acknowledged observations
    robot_rate_hz, robot_bytes_per_s: each robot's budget in observations [1/s] and payload bytes
                   [B/s] (truth has its own, the same), token buckets checked on the key before any
                   decoding (transports/budget.py: the maths and why the defaults admit MRCLAM replayed
                   at 10x); past it a sample is dropped and the robot told, retryable, at most once per
                   ack period. math.inf: no limit
    fleet_rate_hz: observations per second admitted for the whole fleet while robots ask for more:
                   shared max-min (a robot below its share is never limited, the heavier ones get an
                   equal share of the rest; math.inf: none)
    ros2:          also read ROS 2 robots over rmw_zenoh and publish estimates as ROS 2 topics
                   (transports.ros2.inbound / outbound, docs/ros2.md), beside the JSON keys
    ros2_domain:   the ROS_DOMAIN_ID whose data keys are read and written (0-232)
    ros2_map:      a topic map (datasets.ros2_topic_map) naming what the topics carry; None: the
                   fleetloc convention (the namespace is the robot)
    ros2_frame:    the ROS frame id of the fleet's reference frame (poses' header, /tf's parent)
    ros2_distro:   the definitions estimates are written with and hashed keys are checked against
                   (foxy and humble: keys without type hashes)
    queue_size:    samples each Zenoh FIFO channel holds before it pushes back. Small on purpose: a
                   robot sending at full speed (congestion control BLOCK) keeps whatever it is full,
                   and everyone's samples wait behind it (queue_size x the ~2 us a refused sample
                   costs) and pin its memory (up to 64 KB each); 2,000 is ~5 ms and <= 128 MB
                   (100,000 holds 800 MB and seconds of samples under a flood)

    Values out of range raise ValidationError naming the field (a rate of 0 would stop the worker).
    """

    fleet: str = "default"
    session: SessionOptions = SessionOptions(listen=(DEFAULT_ENDPOINT,))
    graph: GraphConfig = GraphConfig()
    rate_hz: float = 25.0
    reorder_s: float = 0.02
    idle_drain_s: float = 0.5
    max_future_s: float = 5.0
    frame_every_s: float = 1.0
    log_dir: str | None = "fleetloc-log"
    log_max_bytes: int = 64 * 1024 * 1024
    log_max_age_s: float = 3600.0
    log_estimates_hz: float = 1.0
    ack_every_s: float = 0.2
    queue_size: int = 2_000
    auto_reference: bool = True
    max_failed_steps: int = 10
    session_mode: str = "auto"  # on a log: continue its last session, open a new one, or decide (transports.sessions)
    session_gap_s: float = SESSION_GAP_S
    accept_damaged_log: bool = False
    robot_rate_hz: float = DEFAULT_RATE_HZ
    robot_bytes_per_s: float = DEFAULT_BYTES_PER_S
    fleet_rate_hz: float = DEFAULT_FLEET_RATE_HZ
    ros2: bool = False
    ros2_domain: int = 0
    ros2_map: str | None = None
    ros2_frame: str = "map"
    ros2_distro: str = "jazzy"

    def __post_init__(self) -> None:
        def number(name: str, *, positive: bool, allow_inf: bool = False) -> None:
            v = getattr(self, name)
            ok = (not isinstance(v, bool) and isinstance(v, (int, float)) and not math.isnan(v)
                  and (allow_inf or math.isfinite(v)) and (v > 0 if positive else v >= 0))
            if not ok:
                raise ValidationError(name, v, f"must be a {'' if allow_inf else 'finite '}number "
                                               f"{'> 0' if positive else '>= 0'}")

        if self.session_mode not in SESSION_MODES:
            raise ValidationError("session_mode", self.session_mode, f"must be one of {', '.join(SESSION_MODES)}")
        number("session_gap_s", positive=True)
        for name in ("rate_hz", "log_estimates_hz", "log_max_age_s"):
            number(name, positive=True)
        for name in ("max_future_s", "robot_rate_hz", "robot_bytes_per_s", "fleet_rate_hz"):
            number(name, positive=True, allow_inf=True)
        for name in ("reorder_s", "idle_drain_s", "frame_every_s", "ack_every_s"):
            number(name, positive=False)
        for name in ("log_max_bytes", "queue_size", "max_failed_steps"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValidationError(name, v, "must be a whole number >= 1")
        d = self.ros2_domain
        if isinstance(d, bool) or not isinstance(d, int) or not 0 <= d <= 232:
            raise ValidationError("ros2_domain", d, "must be a whole number in [0, 232] (ROS_DOMAIN_ID)")
        if self.ros2_distro not in ("foxy", "humble", "jazzy"):
            raise ValidationError("ros2_distro", self.ros2_distro, "must be one of foxy, humble, jazzy")
        if not isinstance(self.ros2_frame, str) or not self.ros2_frame.strip():
            raise ValidationError("ros2_frame", self.ros2_frame, "must be a non-empty frame id")


class FleetServer:
    """The live service. `start()`, then `stop()` (or use as a context manager)."""

    def __init__(self, options: ServerOptions, *, rerun=None) -> None:
        self.options = options
        self.keys = FleetKeys(options.fleet)
        self.core = self._make_core(Quarantine())
        #: the log's session this server runs (transports.sessions) and the line that said so at start
        self.session_index = 1
        self.session_line = ""
        self.stats = ServerStats()
        self.latest: dict[str, RobotEstimate] = {}  # swapped whole by the worker, read by the queryable
        self.stale: set[str] = set()
        self._rerun = rerun
        self._channels: list = []
        self._stop = threading.Event()
        self._worker: threading.Thread | None = None
        self._session: zenoh.Session | None = None
        self._entities: list = []
        self._pubs: dict[str, zenoh.Publisher] = {}
        # (robot, boot_id) -> seqs logged (or found already logged) since its last ack (transports.acks)
        self._acks: dict[tuple[str, str], list[int]] = {}
        self._key_cache: dict[str, tuple[str, str | None]] = {}
        self._acked_at = -1e9
        self._frame_at: dict[str, float] = {}
        self._logged_at: dict[str, float] = {}
        self._last_data_wall = time.monotonic()
        self._failed_steps = 0
        self._budgets = robot_budgets(options)
        self._zenoh_lock = threading.Lock()
        self._ros2_in = None  # transports.ros2.inbound.Ros2Inbound with options.ros2
        self._ros2_out = None  # transports.ros2.outbound.Ros2Outbound with options.ros2
        self.wal = None
        self.recovered = 0
        #: why the worker stopped on its own (one line), None while it runs or after a clean stop
        self.error: str | None = None
        #: set when the worker stopped on its own (see `error`)
        self.failed = threading.Event()
        self._status = snapshot(self.stats.counts, self.core, self.stale)
        self._status_at = -math.inf

    def status(self) -> ServerStatus:
        """The server at the end of the worker's latest loop turn (transports.server_status): safe
        from any thread, and it never changes under the caller. At most STATUS_EVERY_S old while the
        worker runs; exact once `wait_idle` returned or after `stop`."""
        return self._status

    def _publish_status(self, force: bool = False) -> None:
        """Worker thread only: swap in a new snapshot (one reference assignment, atomic for readers)."""
        now = time.monotonic()
        if force or now - self._status_at >= STATUS_EVERY_S:
            self._status_at = now
            self._status = snapshot(self.stats.counts, self.core, self.stale)

    def _make_core(self, quarantine: Quarantine) -> FusionCore:
        o = self.options
        return FusionCore(o.graph, reorder_s=o.reorder_s, max_future_s=o.max_future_s, quarantine=quarantine,
                          auto_reference=o.auto_reference and o.graph.reference_robot is None)

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> "FleetServer":
        """Recover from the log, open the session and the log, start the worker. Raises ServerError /
        TransportError (one line each) with nothing left open when it cannot."""
        try:
            return self._start()
        except BaseException:
            self._close_zenoh()
            if self.wal is not None:
                self.wal.close()
                self.wal = None
            raise

    def _start(self) -> "FleetServer":
        o = self.options
        if o.log_dir:
            check_log_dir(o.log_dir)  # before anything else: a log that cannot be written is no service
            got = recover(o.log_dir, self._make_core, mode=o.session_mode, gap_s=o.session_gap_s,
                          accept_damaged=o.accept_damaged_log, now_ns=time.time_ns(),
                          config=(self.core.config, self.core.graph is None))
            self.core, self.recovered, self.session_index = got.core, got.observations, got.session
            self.session_line = f"{o.log_dir}: {got.line}"
            log.warning("%s", self.session_line)
            if self.recovered:
                self._publish_all(refresh_frames=True, publish=False)
        self._session = s = open_session(o.session)
        if o.log_dir:
            try:
                self.wal = open_wal(o.log_dir, o.fleet, max_bytes=o.log_max_bytes, max_age_s=o.log_max_age_s)
                # the session record first: a reader attaches the config record after it to that session
                self.wal.write_control(SESSION, session=self.session_index,
                                       mode="continue" if got.continued else "new")
                self.wal.write_config(self.core.config, self.core.graph is None)
                if got.quarantined:  # found by this recovery (a log from a server that could not contain it)
                    self._log_quarantine(-1, "found on recovery", got.quarantined)
            except OSError as exc:
                raise ServerError(f"cannot write the log in {o.log_dir}: {exc}") from exc
        k = self.keys
        # observations, truth and presence are pulled by the worker from bounded FIFO channels filled
        # by Zenoh itself: no Python callback per sample (each would take the GIL on a Zenoh thread),
        # and a full channel blocks Zenoh's receive path, which BLOCK publishers feel as backpressure
        fifo = zenoh.handlers.FifoChannel
        self._channels = [
            ("obs", s.declare_subscriber(k.all_obs, fifo(o.queue_size))),
            ("truth", s.declare_subscriber(k.all_truth, fifo(o.queue_size))),
            ("alive", s.liveliness().declare_subscriber(k.all_alive, fifo(1024), history=True)),
        ]
        if o.ros2:
            self._channels += self._start_ros2(s)
        self._entities = [sub for _, sub in self._channels] + [
            s.declare_queryable(k.snapshot, self._on_query),
            s.liveliness().declare_token(k.server_alive),
        ]
        if self._ros2_in is not None:  # the map's anchors, before the worker owns the core
            for obs in self._ros2_in.anchors(time.time_ns()):
                self._admit(obs, None, ack=False)
        self._publish_status(force=True)  # what recovery rebuilt, before the worker owns the core
        self._worker = threading.Thread(target=self._run, name="fleetloc-server", daemon=True)
        self._worker.start()
        return self

    def _start_ros2(self, s: zenoh.Session) -> list:
        """The ROS 2 side (options.ros2): the topic map, one FIFO channel per key expression it reads,
        the estimates' ROS publishers. ServerError (one line) for a map that does not load."""
        from fleetloc.datasets.ros2_topic_map import load_topic_map
        from fleetloc.transports.ros2.inbound import Ros2Inbound
        from fleetloc.transports.ros2.outbound import Ros2Outbound

        o = self.options
        try:
            tmap = load_topic_map(o.ros2_map) if o.ros2_map else None
        except (OSError, ValueError) as exc:
            raise ServerError(f"cannot use the ROS 2 topic map: {exc}") from exc
        self._ros2_in = Ros2Inbound(o.ros2_domain, tmap, o.ros2_distro)
        self._ros2_out = Ros2Outbound(s, o.ros2_domain, o.ros2_frame, o.ros2_distro)
        fifo = zenoh.handlers.FifoChannel
        return [("ros2", s.declare_subscriber(k, fifo(o.queue_size))) for k in self._ros2_in.subscriptions]

    def stop(self) -> None:
        """Apply what is buffered, publish, close the log and the session (also after a failure:
        `error` still says why the worker stopped)."""
        self._stop.set()
        if self._worker is not None:
            self._worker.join(timeout=30)
        self._close_zenoh()
        if self.wal is not None:
            self.wal.close()
            self.wal = None

    def _close_zenoh(self) -> None:
        """Undeclare everything (the liveliness token first: robots see the server leave) and close the
        session; idempotent, called by stop() and by a failing worker."""
        with self._zenoh_lock:
            entities, self._entities, self._channels = self._entities, [], []
            out, self._ros2_out = self._ros2_out, None
            if out is not None:
                out.close()
            for e in reversed(entities):
                try:
                    e.undeclare()
                except Exception:  # noqa: BLE001 - already gone with the session
                    pass
            session, self._session = self._session, None
            if session is not None:
                try:
                    session.close()
                except Exception:  # noqa: BLE001 - already closed
                    pass

    def __enter__(self) -> "FleetServer":
        return self if self._worker is not None else self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    def wait_idle(self, timeout_s: float = 10.0) -> bool:
        """Block until the inbound queue and the reorder buffer are empty (tests, the demo)."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline and not self.failed.is_set():
            if not self._pending and self.core.buffered == 0 and not self._busy:
                # two whole worker turns more: a step that popped the buffer may still be publishing,
                # and the turn after it swaps in the idle status snapshot (status())
                turn = self._turns
                while self._turns < turn + 2 and time.monotonic() < deadline and not self.failed.is_set():
                    time.sleep(0.01)
                if not self._pending and self.core.buffered == 0 and not self._busy:
                    return True
            time.sleep(0.02)
        return False

    _busy = False
    _pending = True
    _turns = 0

    # ------------------------------------------------------------------ Zenoh callback (snapshot queries)
    def _on_query(self, query: zenoh.Query) -> None:
        try:
            wanted = str(query.key_expr).rsplit("/", 1)[-1]
            latest = self.latest
            items = [e.to_dict() for r, e in sorted(latest.items()) if wanted in ("all", "**", "*", r)]
            query.reply(self.keys.snapshot_of(None if wanted in ("**", "*") else wanted),
                        json.dumps({"fleet": self.options.fleet, "estimates": items}))
        except Exception:  # noqa: BLE001
            self.stats.counts["callback_errors"] += 1

    # ------------------------------------------------------------------ the worker
    def _run(self) -> None:
        try:
            self._loop()
        except BaseException as exc:  # noqa: BLE001 - reported through `error`, never silently
            self._fail(f"{type(exc).__name__}: {exc}", exc)

    def _fail(self, why: str, exc: BaseException | None = None) -> None:
        """The worker cannot go on: record why, leave the fleet, set `failed` (see the module docstring)."""
        self.error = f"the estimator thread stopped: {one_line(why)}"
        log.warning("%s", self.error, exc_info=exc)
        self._close_zenoh()
        self.failed.set()

    def _loop(self) -> None:
        _name_os_thread("fleetloc-worker")
        period = 1.0 / self.options.rate_hz
        next_step = time.monotonic() + period
        while True:
            stopping = self._stop.is_set()
            got = self._drain()
            if time.monotonic() >= next_step or stopping:
                self._busy = True
                self._tick(drain=stopping)
                next_step = time.monotonic() + period
            self._busy = False
            self._publish_status(force=not got)
            self._turns += 1
            if self.failed.is_set():
                return
            if stopping and not got:
                return
            if not got:
                # nothing waiting: sleep until the next step. Estimates only change at steps, so draining
                # just before each step adds no estimate latency, and a wake-up per sample (~every 2 ms
                # under fleet load) cost more CPU than the samples' handling; Zenoh's FIFO channels hold
                # what arrives meanwhile. Acks and refusals wait up to one period (1 / rate_hz).
                time.sleep(max(0.0, next_step - time.monotonic()))

    def _drain(self, limit: int = 5000) -> int:
        """Handle what the channels hold (at most `limit` samples); returns how many were handled.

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
                self._busy = True
                n += 1
                try:
                    if what == "obs":
                        key = str(sample.key_expr)
                        if budget is None or budget.take(self._key_parts(key)[0], len(sample.payload), time.monotonic()):
                            self._handle_obs(key, sample.payload.to_bytes())
                        else:
                            self.stats.counts["over_budget"] += 1
                    elif what == "ros2":
                        self._drain_ros2(str(sub.key_expr), sample, budget)
                    elif what == "alive":
                        self._handle_alive(str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT)
                    elif self.wal is not None:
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
        self._pending = n > 0
        return n

    def _drain_ros2(self, owner: str, sample: zenoh.Sample, budget: RobotBudget | None) -> None:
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
        self._handle_ros2(route, payload.to_bytes(), None if att is None else att.to_bytes())

    def _handle_ros2(self, route, payload: bytes, attachment: bytes | None) -> None:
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
                return self._refuse(got.refusal, got.reason_class)
            counts["ros2_ignored"] += 1
            self.stats.reasons[got.reason_class] += 1
            if got.tell:
                self._put_refusal(got.refusal)
        elif isinstance(got, TruthSample):
            if self.wal is not None:
                self.wal.write_truth(self.keys.truth(got.robot),
                                     {"robot": got.robot, "stamp_ns": got.stamp_ns, "xyt": list(got.xyt)})
        else:
            self._admit(got, None, ack=False)

    def _handle_truth(self, key: str, payload: bytes) -> None:
        """Log a simulator's truth message once it checks out (wal.truth_of); anything else is counted
        (`truth_refused`), not logged line by line: a flood of bad truth must not flood the log."""
        try:
            record = truth_of(payload, self.keys.robot_of(key))
        except FleetlocError as exc:
            self.stats.counts["truth_refused"] += 1
            log.debug("truth on %s refused: %s", key, exc)
            return
        self.wal.write_truth(key, record)

    def _refuse_over_budget(self, now: float) -> None:
        """One retryable refusal per robot over its observation budget, at most once per notice period
        (the ack period), saying how many were refused since the last one: a refusal per dropped
        sample would answer a flood with a flood. It names no seq (nothing was decoded): the robot
        keeps its unacknowledged observations and sends them again later. Truth is dropped silently."""
        budget = self._budgets["obs"]
        for robot, count, since in budget.notices(now):
            during = f" in the last {since:.1f} s" if math.isfinite(since) else ""
            self._refuse(Refusal(robot, f"over budget: {count} observations refused{during}, past this robot's "
                                        f"{budget.level:.4g} obs/s now (at most {budget.rate_hz:g} per robot, "
                                        f"{budget.fleet_rate_hz:g} shared by the fleet) or {budget.bytes_per_s:g} "
                                        "B/s; send them again later", retryable=True), reason_class="over budget")
        self._budgets["truth"].notices(now)

    def _key_parts(self, key: str) -> tuple[str, str | None]:
        """(robot or "_unknown", kind or None) of an observation key, parsed once per key (a fleet has a
        few keys per robot); the cache is bounded (cleared past KEY_CACHE_MAX keys)."""
        parts = self._key_cache.get(key)
        if parts is None:
            if len(self._key_cache) >= KEY_CACHE_MAX:
                self._key_cache.clear()
            parts = self._key_cache[key] = (self.keys.robot_of(key) or "_unknown", self.keys.kind_of(key))
        return parts

    def _handle_obs(self, key: str, payload: bytes) -> None:
        key_robot, key_kind = self._key_parts(key)
        self.stats.counts["received"] += 1
        try:
            obs = codec.decode(payload)
        except FleetlocError as exc:
            return self._refuse(Refusal(key_robot, str(exc), key_kind, *refusals.sender_ids(payload)),
                                refusals.reason_class(exc))
        except Exception as exc:  # noqa: BLE001 - a decoder bug must not stop the server
            return self._refuse(Refusal(key_robot, f"undecodable payload ({type(exc).__name__}: {exc})",
                                        None, *refusals.sender_ids(payload)),
                                f"undecodable payload ({type(exc).__name__})")
        if obs.robot != key_robot:
            return self._refuse(Refusal(key_robot, f"robot {obs.robot!r} in the payload does not match the key's "
                                                   f"{key_robot!r}", obs.KIND, obs.boot_id, obs.seq))
        if obs.KIND != key_kind:
            return self._refuse(Refusal(key_robot, f"kind {obs.KIND!r} does not match the key {key!r}", obs.KIND,
                                        obs.boot_id, obs.seq))
        if obs.robot in RESERVED_IDS:
            return self._refuse(Refusal(key_robot, f"robot id {obs.robot!r} is reserved", obs.KIND, obs.boot_id,
                                        obs.seq))
        self._admit(obs, payload)

    def _admit(self, obs, payload: bytes | None, *, ack: bool = True) -> None:
        """FusionCore.admit, then (accepted) log -> accept, or refuse; `payload`: the JSON it was decoded
        from (None: encoded for the log); `ack`: acknowledge it (JSON robots wait for acks)."""
        verdict = self.core.admit(obs, time.time_ns())
        if isinstance(verdict, Refusal):
            return self._refuse(verdict)
        if verdict == "accept":
            if self.wal is not None:
                self.wal.write_observation(obs, payload=payload)
            self.core.accept(obs)
            self._last_data_wall = time.monotonic()
            if self._rerun is not None and obs.robot in self.latest and hasattr(obs, "target"):
                target = self.latest.get(obs.target)
                self._rerun.log_observation(obs, self.latest[obs.robot].xyt, target.xyt[:2] if target else None)
        else:
            self.stats.counts["duplicate"] += 1
        if ack:  # acked exactly: this seq is in the log (accepted and written, or a duplicate of a logged one)
            self._acks.setdefault((obs.robot, obs.boot_id), []).append(obs.seq)

    def _refuse(self, refusal: Refusal, reason_class: str | None = None) -> None:
        """Count a refusal by its reason class (`reason_class`, else derived from its reason: the
        counter's keys never grow with the values senders send) and send it, its reason bounded, to the
        robot of the key."""
        refusal = refusals.bound_refusal(refusal)
        self.stats.counts["rejected"] += 1
        self.stats.reasons[reason_class or refusals.reason_class(refusal.reason)] += 1
        self._put_refusal(refusal)

    def _put_refusal(self, refusal: Refusal) -> None:
        """Send a (bounded) refusal on the rejected key of its robot (`_unknown` for no valid id)."""
        robot = refusal.robot if ROBOT_ID_RE.match(refusal.robot or "") else "_unknown"
        try:
            self._session.put(self.keys.rejected(robot), json.dumps(refusals.bound_refusal(refusal).to_dict()))
        except Exception:  # noqa: BLE001 - the session may be closing
            self.stats.counts["publish_errors"] += 1

    def _handle_alive(self, key: str, present: bool) -> None:
        robot = self.keys.robot_of(key)
        if robot is None or robot in RESERVED_IDS:
            return
        if present:
            self.stale.discard(robot)
        else:
            self.stale.add(robot)
        if robot in self.latest:
            self._emit(dataclasses.replace(self.latest[robot], stale=not present))

    def _tick(self, drain: bool = False) -> None:
        idle = time.monotonic() - self._last_data_wall > self.options.idle_drain_s
        w = self.core.proposed_watermark(time.time_ns(), drain=drain or idle)
        if w is not None:
            if self.wal is not None:
                self.wal.write_control(STEP, watermark_ns=w)
            try:
                try:
                    self.core.step(w, publish=lambda robots: self._publish_all(robots=robots))
                except StepFailed as failed:
                    self._contain(failed)
                self._failed_steps = 0
            except Exception as exc:  # noqa: BLE001 - e.g. iSAM2 failing an update: count it, the next step
                # retries; max_failed_steps in a row mean it will not recover: stop (see the module docstring)
                self.stats.counts["internal_errors"] += 1
                self._failed_steps += 1
                if self._failed_steps >= self.options.max_failed_steps:
                    return self._fail(f"{self._failed_steps} estimator steps failed in a row, the last with "
                                      f"{type(exc).__name__}: {exc}", exc)
                log.exception("internal error in an estimator step")
        now = time.monotonic()
        if self._acks and (drain or now - self._acked_at >= self.options.ack_every_s):
            self._acked_at = now
            pending, self._acks = self._acks, {}
            for (robot, boot_id), seqs in pending.items():  # orjson: ~10x cheaper than json.dumps here
                msg, rest = ack_message(boot_id, self.core.logged_floor(robot, boot_id), seqs)
                self._put(self.keys.ack(robot), orjson.dumps(msg))
                if rest:  # more runs than one message holds: the next ack
                    self._acks[(robot, boot_id)] = rest

    def _contain(self, failed: StepFailed) -> None:
        """A step failed (estimator.containment): rebuild the core from the session's log, which meets
        the same failure at the same step, isolates the observation that causes it (bisection) and
        quarantines it; each one quarantined is refused to its robot (final), counted and recorded in
        the log, so a replay starts with it quarantined. A failure that does not recur on the rebuild
        quarantines nothing. Without a log there is nothing to rebuild from: the caller's failed-step
        path (counted; max_failed_steps in a row stop the server)."""
        if self.wal is None:
            raise failed.cause
        quarantine = self.core.quarantine

        def quarantined(step: StepFailed, new: set) -> None:
            for robot, boot_id, seq in sorted(new):
                self._refuse(Refusal(robot, quarantine.reasons[(robot, boot_id, seq)], None, boot_id, seq))
            self.stats.counts["quarantined"] += len(new)
            self._log_quarantine(step.watermark_ns, step.why, sorted(new))

        before = len(quarantine)
        session = next(s for s in read_sessions(self.options.log_dir, gap_s=self.options.session_gap_s,
                                                on_damage=ignore_damage) if s.index == self.session_index)
        self.core, _, _ = rebuild(session, self._make_core, quarantine, on_quarantine=quarantined)
        log.warning("an estimator step failed (%s): %d observation(s) quarantined and refused, the estimator "
                    "rebuilt from the log", failed.why, len(quarantine) - before)
        self._publish_all(refresh_frames=True)

    def _log_quarantine(self, watermark_ns: int, why: str, ids) -> None:
        """The quarantine record a replay of the log starts from (transports.sessions)."""
        self.wal.write_control(QUARANTINE, watermark_ns=watermark_ns, why=why, observations=[list(m) for m in ids])

    def _publish_all(self, robots=None, refresh_frames: bool = False, publish: bool = True) -> None:
        """Compute the estimates of `robots` (default all), store them as the latest, then publish them."""
        now = time.monotonic()
        latest = dict(self.latest)
        fresh = []
        for robot in sorted(self.core.robots if robots is None else robots):
            est = self._estimate(robot, latest.get(robot), now, refresh_frames)
            if est is not None:
                latest[robot] = est
                fresh.append(est)
        self.latest = latest
        if publish:
            self._emit_all(fresh)

    def _estimate(self, robot: str, old: RobotEstimate | None, now: float, refresh_frame: bool) -> RobotEstimate | None:
        """The robot's estimate now; ref_T_odom recomputed at most every frame_every_s [s] of `now`
        (monotonic clock), else the one of `old` kept."""
        frame_due = refresh_frame or now - self._frame_at.get(robot, -1e9) >= self.options.frame_every_s
        est = self.core.estimate(robot, with_frame=frame_due, stale=robot in self.stale, frame_of=old)
        if est is not None and frame_due:
            self._frame_at[robot] = now
        return est

    def _emit(self, est: RobotEstimate) -> None:
        """Store one estimate as the robot's latest and publish it."""
        self.latest = {**self.latest, est.robot: est}
        self._emit_all([est])

    def _emit_all(self, estimates: list[RobotEstimate]) -> None:
        """Publish the estimates back to back, then log them (when due) and hand them to rerun.

        All puts first, nothing in between: Zenoh's transmit task is woken by the first put and finds
        the others already queued (a put that has to wake a parked transmit task costs ~3x the CPU of
        one that does not), and the estimates go out before the log writes."""
        payloads = [estimate_json(est) for est in estimates]
        for est, payload in zip(estimates, payloads):
            self._put(self.keys.estimate(est.robot), payload, latest_wins=True)
        self.stats.counts["estimates"] += len(estimates)
        if self._ros2_out is not None:
            try:
                self.stats.counts["ros2_published"] += self._ros2_out.publish(estimates)
            except Exception:  # noqa: BLE001 - session closing
                self.stats.counts["publish_errors"] += 1
        for est, payload in zip(estimates, payloads):
            self._record(est, payload)

    def _record(self, est: RobotEstimate, payload: bytes) -> None:
        """Log a published estimate (at most log_estimates_hz per robot) and pass it to rerun."""
        now = time.monotonic()
        if self.wal is not None and now - self._logged_at.get(est.robot, -1e9) >= 1.0 / self.options.log_estimates_hz:
            self._logged_at[est.robot] = now
            self.wal.write_estimate(est, payload=payload)
        if self._rerun is not None:
            self._rerun.log_estimate(est)

    def _put(self, key: str, payload: str | bytes, *, latest_wins: bool = False) -> None:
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
            self.stats.counts["publish_errors"] += 1


def probe_writable(path: str | os.PathLike, *, file: bool = False) -> None:
    """Raise OSError (its strerror says why) unless `path` can be written, creating nothing: the
    existing file `path` opens for appending (with `file`), else a new file can be made in `path`
    (without `file`) or beside it (with `file`), or, where that folder does not exist yet, in the
    nearest existing parent it would be created in (which must be a directory)."""
    path = os.path.abspath(path)
    if file and os.path.exists(path):
        with open(path, "ab"):
            return
    folder = os.path.dirname(path) if file else path
    probe = folder
    while not os.path.exists(probe):
        parent = os.path.dirname(probe)
        if parent == probe:
            break
        probe = parent
    if not os.path.isdir(probe):
        raise NotADirectoryError(errno.ENOTDIR, "not a directory" if probe == folder else f"{probe} is not a directory")
    with tempfile.TemporaryFile(dir=probe):
        pass


def check_log_dir(directory: str) -> None:
    """Make sure the log can be written in `directory` (an existing directory, or one that can be
    created where the nearest existing parent is) without creating anything; ServerError (one line,
    naming the directory) otherwise."""
    try:
        probe_writable(directory)
    except OSError as exc:
        raise ServerError(f"cannot write the log directory {directory}: {exc.strerror or exc}") from exc


def robot_budgets(options: ServerOptions) -> dict[str, RobotBudget]:
    """The per-robot budgets of the observation and truth channels ({} when every limit is inf).
    Notices at most once per ack period (at least one step period, so a 0 ack period is not a
    notice per drain)."""
    def make() -> RobotBudget:
        return RobotBudget(options.robot_rate_hz, options.robot_bytes_per_s, max_bytes=codec.MAX_MESSAGE_BYTES,
                           notice_every_s=max(options.ack_every_s, 1.0 / options.rate_hz),
                           fleet_rate_hz=options.fleet_rate_hz)

    obs = make()
    return {} if obs.unlimited else {"obs": obs, "truth": make()}


def _name_os_thread(name: str) -> None:
    """Name the calling thread for the OS (Linux prctl PR_SET_NAME, 15 bytes), so per-thread CPU
    accounting (`fleetloc bench load`, top -H) tells the worker from Zenoh's threads; no-op elsewhere."""
    try:
        import ctypes

        ctypes.CDLL(None).prctl(15, name.encode()[:15], 0, 0, 0)
    except (OSError, AttributeError):
        pass
