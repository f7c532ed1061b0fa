"""FleetServer: Zenoh in, write-ahead log, FusionCore, estimates out (docs/architecture.md §3-§4).

Threads: one worker thread owns the FusionCore (and so gtsam). It is made of three components:

    transports.intake.Intake        drains the Zenoh FIFO channels (no per-sample Python callback;
                                    Zenoh swallows callback exceptions anyway): decode + validate,
                                    admit or refuse, log the accepted, collect their acks
    transports.publisher.Publisher  estimates (computed, published, logged), acks and refusals out
    transports.front.PrimaryFront   the snapshot queryable and the server token (a primary's only)
    this module                     the worker loop, the lifecycle, recovery, containment, roles

Every `1/rate_hz` seconds the worker steps the core to the watermark (logged first, so a replay of
the log steps at the same points), publishes the estimates that changed (computed and encoded first,
then put back to back, then logged: a burst of puts wakes Zenoh's transmit task once, not once per
put) and answers snapshot queries from the latest published ones. On start it rebuilds its state from
the log directory (recovery after a crash: what was acknowledged was logged before the ack): it
continues the log's last session or opens a new one (transports.sessions, `session_mode`), and says
which in `session_line`.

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

A replicated server (options.standby, docs/site.md) is the fleet's primary or a hot standby
(transports.replication): a standby declares no front (transports.front), applies the primary's
log stream (transports.standby) instead of stepping on its own, and takes over when the primary's
token vanishes; a primary that meets an earlier one steps down. Each change is one line in
`role_lines`.

ServerOptions, ServerError and the log directory checks live in transports.server_options and are
re-exported here.
"""

from __future__ import annotations

import logging
import math
import threading
import time

import zenoh

from fleetloc.estimator.containment import Quarantine, StepFailed
from fleetloc.estimator.fusion import FusionCore, Refusal
from fleetloc.estimator.types import RobotEstimate
from fleetloc.factors.errors import one_line
from fleetloc.transports.control_records import QUARANTINE, SESSION, STEP
from fleetloc.transports.front import PrimaryFront
from fleetloc.transports.intake import Intake
from fleetloc.transports.publisher import Publisher
from fleetloc.transports.recovery import rebuild, recover
from fleetloc.transports.refusals import ServerStats
from fleetloc.transports.replication import Replication
from fleetloc.transports.server_options import (ServerError, ServerOptions, check_log_dir, probe_writable,  # noqa: F401
                                                robot_budgets)
from fleetloc.transports.ros2 import open_sides
from fleetloc.transports.server_status import ServerStatus, snapshot
from fleetloc.transports.sessions import read_sessions
from fleetloc.transports.wal import ignore_damage, open_wal
from fleetloc.transports.zenoh_keys import FleetKeys
from fleetloc.transports.pacing import StepPacer
from fleetloc.transports.zenoh_session import open_session

__all__ = ["FleetServer", "ServerError", "ServerOptions", "check_log_dir", "probe_writable", "robot_budgets"]

log = logging.getLogger(__name__)
#: how often the worker swaps in a new status snapshot while samples keep arriving [s]; an idle
#: worker swaps one in before each sleep, so the snapshot is exact whenever the server is idle
STATUS_EVERY_S = 0.05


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
        self.publisher = Publisher(self.keys, frame_every_s=options.frame_every_s,
                                   log_estimates_hz=options.log_estimates_hz, counts=self.stats.counts, rerun=rerun)
        self.intake = Intake(options, self.keys, self.stats, self.publisher, rerun=rerun)
        self._stop = threading.Event()
        self._worker: threading.Thread | None = None
        self._session: zenoh.Session | None = None
        self._entities: list = []
        self._front: PrimaryFront | None = None  # what only the primary declares (transports.front)
        #: "primary" or, for a replicated server (options.standby), "standby"
        self.role = "primary"
        #: one line per change of role of a replicated server (took over, stepped down, follows ...)
        self.role_lines: list[str] = []
        self._replication: Replication | None = None
        self._stream_w: int | None = None  # the watermark of the step being made, until it is on the log stream
        self._failed_steps = 0
        self._zenoh_lock = threading.Lock()
        self.wal = None
        self.recovered = 0
        #: why the worker stopped on its own (one line), None while it runs or after a clean stop
        self.error: str | None = None
        #: set when the worker stopped on its own (see `error`)
        self.failed = threading.Event()
        #: the step schedule: the estimate rate, lowered under overload (transports.pacing)
        self.pacer = StepPacer(options.rate_hz)
        self._status = snapshot(self.stats.counts, self.core, self.stale, self.pacer.pace())
        self._status_at = -math.inf

    @property
    def latest(self) -> dict[str, RobotEstimate]:
        """robot -> the latest estimate published (a dict swapped whole: safe to read from any thread)."""
        return self.publisher.latest

    @property
    def stale(self) -> set[str]:
        """Robots whose liveliness token is gone."""
        return self.intake.stale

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
            self._status = snapshot(self.stats.counts, self.core, self.stale, self.pacer.pace())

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
        primary = None  # a replicated server: the rank of the primary found, which it follows
        if o.log_dir:
            check_log_dir(o.log_dir)  # before anything else: a log that cannot be written is no service
        if o.standby:
            self._session = open_session(o.session)
            self._replication = Replication(self._session, self.keys,
                                            (o.graph, o.auto_reference and o.graph.reference_robot is None))
            primary = self._replication.find_primary(o.standby_wait_s)
        if o.log_dir:  # a standby starts a new session: its graph is the primary's, from its log stream
            got = recover(o.log_dir, self._make_core, mode="new" if primary else o.session_mode, gap_s=o.session_gap_s,
                          accept_damaged=o.accept_damaged_log, now_ns=time.time_ns(),
                          config=(self.core.config, self.core.graph is None))
            self.core, self.recovered, self.session_index = got.core, got.observations, got.session
            self.session_line = f"{o.log_dir}: {got.line}"
            log.warning("%s", self.session_line)
            if self.recovered:
                self.publisher.publish_all(self.core, self.stale, refresh_frames=True, publish=False)
        if self._session is None:
            self._session = open_session(o.session)
        s = self._session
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
        self.intake.attach_log(self.wal)
        ros2_in = ros2_out = None
        if o.ros2:
            ros2_in, ros2_out = open_sides(s, o)
        self.publisher.attach(s, self.wal, ros2_out)
        self._entities = self.intake.subscribe(s, ros2_in, ros2_in.subscriptions if ros2_in else ())
        if primary is not None:
            self._follow_primary(primary, fresh=False)
        else:
            self._lead()
            if self._replication is not None:
                self._say(f"no primary of fleet {o.fleet!r} answered in {o.standby_wait_s:g} s: this server is the "
                          f"primary ({self._replication.rank})")
                if self.recovered:
                    self._replication.history.extend(self._log_session().events(on_damage=ignore_damage))
            if ros2_in is not None:  # the map's anchors, before the worker owns the core (a standby's come
                for obs in ros2_in.anchors(time.time_ns()):  # on the primary's log stream)
                    self.intake.admit(self.core, obs, None, ack=False)
        self._publish_status(force=True)  # what recovery rebuilt, before the worker owns the core
        self._worker = threading.Thread(target=self._run, name="fleetloc-server", daemon=True)
        self._worker.start()
        return self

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
            self._undeclare_primary()
            if self._replication is not None:
                self._replication.close()
            entities, self._entities = self._entities, []
            self.intake.unsubscribe()
            self.publisher.detach()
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

    # ------------------------------------------------------------------ roles (transports.replication)
    def _lead(self) -> None:
        """Serve the fleet as its primary (transports.front), and for a replicated server declare its
        primary token and open its log stream."""
        if self._replication is not None:
            self.intake.attach_stream(self._replication.lead(time.time_ns()))
        self._front = PrimaryFront(self._session, self.keys, self.publisher, self.stats.counts)
        self.role = "primary"

    def _undeclare_primary(self) -> None:
        front, self._front = self._front, None
        if front is not None:
            front.close()
        self.intake.attach_stream(None)

    def _follow_primary(self, rank: str, *, fresh: bool) -> None:
        """Be a standby of the primary `rank`: nothing published, its log stream applied (_follow)."""
        self._undeclare_primary()
        self._replication.follow(rank, fresh=fresh)
        self.role = "standby"
        self._say(f"standby of fleet {self.options.fleet!r}: following the primary {rank}'s log stream")

    def _follow(self) -> int:
        """Apply the primary's events received since the last turn, as a replay of its log would, to
        this core and this log; returns how many."""
        n = 0
        for event, payload in self._replication.follower.events():
            if isinstance(event, int):
                if self.wal is not None:
                    self.wal.write_control(STEP, watermark_ns=event)
                self._step(event, publish=False)
            else:
                if self.wal is not None:
                    self.wal.write_observation(event, payload=payload)
                self.core.accept(event)
            n += 1
        return n

    def _replicate(self) -> None:
        """Carry out what the fleet's tokens call for (transports.replication.Replication.decide)."""
        d = self._replication.decide()
        if d is None:
            return
        if d.action == "take over":
            return self._take_over()
        if d.action == "step down":
            self._say(f"another primary of fleet {self.options.fleet!r} ranks first ({d.rank} < "
                      f"{self._replication.rank}: it became primary earlier): this server steps down to standby")
            self.intake.flush_acks(self.core, time.monotonic(), force=True)
        self._restart_session()
        self._follow_primary(d.rank, fresh=True)

    def _take_over(self) -> None:
        """The primary followed left and none is there: apply the rest of its stream, serve (the server
        token: robots resend what is unacknowledged), publish the graph as it stands, then admit what
        the robots sent that the primary never streamed."""
        t0 = time.monotonic()
        followed = self._replication.follower.rank
        applied = self._follow()
        held = self._replication.follower.release()
        self._lead()
        self.publisher.publish_all(self.core, self.stale, refresh_frames=True)  # the graph as the primary left it
        for key, payload in held:  # into the reorder buffer: the next step applies them
            self.intake.handle_obs(self.core, key, payload)
        self._say(f"took over as the primary of fleet {self.options.fleet!r} ({followed} left) in "
                  f"{(time.monotonic() - t0) * 1e3:.0f} ms: {applied} streamed events applied, {len(held)} held "
                  "observations admitted")

    def _restart_session(self) -> None:
        """A new graph (this server will follow another primary's): a new core and a new session of
        the log."""
        self.core = self._make_core(Quarantine())
        self.publisher.forget()
        if self.wal is not None:
            self.session_index += 1
            self.wal.write_control(SESSION, session=self.session_index, mode="new")
            self.wal.write_config(self.core.config, self.core.graph is None)

    def _log_session(self):
        """The session of the log this server runs (transports.sessions.Session), read again."""
        o = self.options
        return next(s for s in read_sessions(o.log_dir, gap_s=o.session_gap_s, on_damage=ignore_damage)
                    if s.index == self.session_index)

    def _say(self, line: str) -> None:
        self.role_lines.append(line)
        log.info("%s", line)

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
        pacer = self.pacer
        while True:
            stopping = self._stop.is_set()
            self._busy = True
            if self.role == "standby":
                got = self.intake.drain(self.core, hold=self._replication.follower.hold) + self._follow()
            else:
                got = self.intake.drain(self.core)
            self._pending = got > 0
            if self._replication is not None and not stopping:
                self._replicate()
            if self.role == "primary" and (pacer.due(time.monotonic()) or stopping):
                self._busy = True
                started = time.monotonic()
                self._tick(drain=stopping)
                pacer.stepped(started, time.monotonic(), time.time_ns(), self.core.applied_ns)
            elif self.role == "primary":
                # acks say what is logged, not what is applied: they go out every ack_every_s even when
                # the pacer spaces the steps a second apart (robots resend what stays unacknowledged)
                self.intake.flush_acks(self.core, time.monotonic())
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
                now = time.monotonic()
                time.sleep(max(0.0, pacer.next_at(now) - now))

    def _tick(self, drain: bool = False) -> None:
        idle = self.intake.idle(time.monotonic())
        w = self.core.proposed_watermark(time.time_ns(), drain=drain or idle)
        if w is not None:
            if self.wal is not None:
                self.wal.write_control(STEP, watermark_ns=w)
            stream = self._replication.stream if self._replication is not None else None
            self._stream_w = w if stream is not None else None
            self._step(w, publish=True)
            if self._stream_w is not None:  # a step contained before it published: streamed all the same
                stream.step(w)  # (the standby meets the same failure and contains it the same way)
                self._stream_w = None
        self.intake.flush_acks(self.core, time.monotonic(), force=drain)

    def _step(self, watermark_ns: int, *, publish: bool) -> None:
        """Step the core (publishing the estimates it changed, unless not `publish`: a standby), a
        failed step contained."""
        try:
            try:
                self.core.step(watermark_ns, publish=self._publish_step if publish else None)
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

    def _publish_step(self, robots) -> None:
        """FusionCore.step's publish callback: the estimates of the robots the step changed, and in the
        same burst of puts (before their log writes) the step on the log stream: a standby that takes
        over from a primary killed at any point of a step publishes the state that primary last
        published (the step's marginalisation, after this, is part of the step on both)."""
        self.publisher.publish_all(self.core, self.stale, robots=robots,
                                   after_puts=self._stream_step if self._stream_w is not None else None)

    def _stream_step(self) -> None:
        self._replication.stream.step(self._stream_w)
        self._stream_w = None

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
            for robot, boot_id, seq in sorted(new) if self.role == "primary" else ():  # a standby's primary tells
                self.intake.refuse(Refusal(robot, quarantine.reasons[(robot, boot_id, seq)], None, boot_id, seq))
            self.stats.counts["quarantined"] += len(new)
            self._log_quarantine(step.watermark_ns, step.why, sorted(new))

        before = len(quarantine)
        self.core, _, _ = rebuild(self._log_session(), self._make_core, quarantine, on_quarantine=quarantined)
        log.warning("an estimator step failed (%s): %d observation(s) quarantined and refused, the estimator "
                    "rebuilt from the log", failed.why, len(quarantine) - before)
        self.publisher.publish_all(self.core, self.stale, refresh_frames=True, publish=self.role == "primary")

    def _log_quarantine(self, watermark_ns: int, why: str, ids) -> None:
        """The quarantine record a replay of the log starts from (transports.sessions)."""
        self.wal.write_control(QUARANTINE, watermark_ns=watermark_ns, why=why, observations=[list(m) for m in ids])


def _name_os_thread(name: str) -> None:
    """Name the calling thread for the OS (Linux prctl PR_SET_NAME, 15 bytes), so per-thread CPU
    accounting (`fleetloc bench load`, top -H) tells the worker from Zenoh's threads; no-op elsewhere."""
    try:
        import ctypes

        ctypes.CDLL(None).prctl(15, name.encode()[:15], 0, 0, 0)
    except (OSError, AttributeError):
        pass
