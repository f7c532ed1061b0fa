"""RobotClient: what a robot process links to publish its observations and receive estimates.

    with RobotClient("lab", "r1", connect=("tcp/127.0.0.1:7447",)) as c:
        c.publish(Odometry(robot="r1", stamp_ns=..., start_ns=..., twist=..., twist_psd_3x3=...))
        c.estimates["r1"]          # the latest RobotEstimate the server published for r1

Delivery: observations go out RELIABLE with congestion control BLOCK (docs/architecture.md §8: DROP lost
most of a burst). Each gets this boot's `boot_id` and the next `seq`; it stays in an outbox until an
ack covers it (the server logged it: the contiguous floor, or a run the ack lists, transports.acks)
or a final refusal answers it. A retryable refusal (a full buffer, a robot over its budget, a stamp
the server clock has not reached yet) keeps it: it is sent again `retry_after_s` later, and so are
the gaps an ack shows (seqs below one it covers, lost on the way); one that no ack answered within the
ack timeout (the acks' measured delay, backing off while none come: transports.ack_timer) is sent
again too, so a server that is behind gets no resend storm. The whole outbox is published again
whenever the server's liveliness token (re)appears and by wait_acked(), so a server killed and
restarted loses nothing that a robot sent (duplicates are idempotent on the server). A robot started
before its router retries opening the session for `open_retry_s` (default 10 s), saying once that it
waits (`on_wait`, default: one line on stderr); then TransportError `no fleetloc server at ENDPOINT
(...)`. `server_alive` follows the server's liveliness token (None until it is first seen or missed).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import threading
import time
import uuid
from collections import OrderedDict, deque
from collections.abc import Callable

import zenoh

from fleetloc.estimator.types import RobotEstimate
from fleetloc.factors import Observation, codec
from fleetloc.factors.errors import ValidationError
from fleetloc.transports.ack_timer import AckTimer
from fleetloc.transports.acks import parse_ack
from fleetloc.transports.rpc import Responder, request
from fleetloc.transports.zenoh_keys import FleetKeys, check_robot_id
from fleetloc.transports.zenoh_session import (DEFAULT_ENDPOINT, SessionOptions, TransportError, open_session,
                                               stderr_notice)

log = logging.getLogger(__name__)


class RobotClient:
    """One robot's connection to the fleet (see the module docstring).

    estimates_of: "self" (default) receives this robot's estimate, "all" every robot's, None none
    on_estimate:  called (from a Zenoh thread: keep it short) with each RobotEstimate received
    match_wait_s: on a key's first publish, wait up to this long for a subscriber to be known
    open_retry_s: retry opening the session this long while nothing answers at the endpoint
    on_wait:      called once with a one-line message when that retrying starts (None: silent)
    """

    def __init__(self, fleet: str, robot: str, *, connect: tuple[str, ...] = (DEFAULT_ENDPOINT,),
                 session: SessionOptions | None = None, boot_id: str | None = None, open_retry_s: float = 10.0,
                 estimates_of: str | None = "self", on_estimate: Callable[[RobotEstimate], None] | None = None,
                 outbox_limit: int = 1_000_000, match_wait_s: float = 2.0, retry_after_s: float = 1.0,
                 on_wait: Callable[[str], None] | None = stderr_notice) -> None:
        check_robot_id("robot", robot)
        self.keys = FleetKeys(fleet)
        self.robot = robot
        self.boot_id = boot_id or uuid.uuid4().hex[:16]
        self.session = open_session(session or SessionOptions(mode="client", connect=connect), retry_s=open_retry_s,
                                    on_wait=on_wait)
        #: the server's liveliness token: True while seen, False once it went away, None not seen yet
        self.server_alive: bool | None = None
        self.estimates: dict[str, RobotEstimate] = {}
        self.rejections: deque[dict] = deque(maxlen=1000)
        #: the server's contiguous floor: every seq up to it is logged (transports.acks)
        self.acked_seq = -1
        self.resends = 0
        self.retry_after_s = retry_after_s
        #: the shortest wait [s] before an unacknowledged observation is sent again with no gap shown
        #: (acks come every ack_every_s, 0.2 s by default); the wait grows with the acks' measured
        #: delay and backs off while none come (transports.ack_timer: no resend storm on a slow server)
        self.ack_timeout_s = max(5.0 * retry_after_s, 3.0)
        self.ack_timer = AckTimer(self.ack_timeout_s)
        self._on_estimate = on_estimate
        self._seq = 0
        self._lock = threading.Lock()
        # seq -> (key, payload, when last sent [monotonic s]); seqs ascending (published in order)
        self._outbox: OrderedDict[int, tuple[str, bytes, float]] = OrderedDict()
        self._outbox_limit = outbox_limit
        self._covered = -1  # the highest seq an ack covered: outbox seqs below it are gaps
        self._retry: set[int] = set()  # refused as retryable, not answered since
        self._resent: set[int] = set()  # sent more than once: their acks give no delay sample (Karn)
        self._retry_all = False  # a retryable refusal naming no seq (over budget): everything not acked
        self._retry_timer: threading.Timer | None = None
        self._closed = False
        self.match_wait_s = match_wait_s
        self._pubs: dict[str, zenoh.Publisher] = {}
        s, k = self.session, self.keys
        self._entities = [
            s.liveliness().declare_token(k.alive(robot)),
            s.declare_subscriber(k.ack(robot), self._on_ack),
            s.declare_subscriber(k.rejected(robot), self._on_rejected),
            s.liveliness().declare_subscriber(k.server_alive, self._on_server_alive, history=True),
        ]
        if estimates_of is not None:
            key = k.all_estimates if estimates_of == "all" else k.estimate(robot)
            self._entities.append(s.declare_subscriber(key, self._on_estimate_sample))

    # ------------------------------------------------------------------ publishing
    def publish(self, obs: Observation) -> Observation:
        """Publish one observation of this robot; returns it with this boot's boot_id and seq."""
        if obs.robot != self.robot:
            raise ValidationError("robot", obs.robot, f"this client publishes for {self.robot!r} only")
        with self._lock:
            obs = dataclasses.replace(obs, boot_id=self.boot_id, seq=self._seq)
            self._seq += 1
            key = self.keys.obs(self.robot, obs.KIND)
            payload = codec.encode(obs)
            if len(self._outbox) >= self._outbox_limit:
                raise TransportError(f"{self.robot}: {len(self._outbox)} observations unacknowledged "
                                     f"(limit {self._outbox_limit}): is the server running?")
            self._outbox[obs.seq] = (key, payload, time.monotonic())
            self._publisher(key).put(payload)
        self._schedule_retry()  # a lost tail (nothing after it acked) is sent again after ack_timeout_s
        return obs

    def publish_truth(self, stamp_ns: int, xyt) -> None:
        """Ground truth (simulators only): logged by the server for scoring, never fused."""
        self._publisher(self.keys.truth(self.robot)).put(
            json.dumps({"robot": self.robot, "stamp_ns": int(stamp_ns), "xyt": [float(v) for v in xyt]}))

    def _publisher(self, key: str) -> zenoh.Publisher:
        pub = self._pubs.get(key)
        if pub is None:
            pub = self._pubs[key] = self.session.declare_publisher(
                key, congestion_control=zenoh.CongestionControl.BLOCK, reliability=zenoh.Reliability.RELIABLE)
            # a fresh client drops puts until it has heard of a matching subscriber: wait (bounded) for
            # the server's subscription to be known, so the first messages are not lost (acks would
            # resend observations, but truth and a short run's first data would be late)
            deadline = time.monotonic() + self.match_wait_s
            while not pub.matching_status.matching and time.monotonic() < deadline:
                time.sleep(0.005)
        return pub

    @property
    def unacked(self) -> int:
        return len(self._outbox)

    def unacked_seqs(self) -> frozenset[int]:
        """The seqs of the observations the server has not acknowledged yet (kept for resending)."""
        with self._lock:
            return frozenset(self._outbox)

    def resend_unacked(self) -> int:
        """Publish every unacknowledged observation again (idempotent on the server)."""
        with self._lock:
            pending = list(self._outbox.items())
            now = time.monotonic()
            for seq, (key, payload, _) in pending:
                self._publisher(key).put(payload)
                self._outbox[seq] = (key, payload, now)
            self._resent.update(seq for seq, _ in pending)
            self._retry.clear()
            self._retry_all = False
            self.resends += len(pending)
        return len(pending)

    def _resend_due(self) -> int:
        """Send again what is due (the retry timer): each gap below the highest seq an ack covered, each
        seq refused as retryable (every unacked one after a refusal naming none), if last sent at least
        retry_after_s ago (a gap younger than that may still be on its way), and anything unacked for
        ack_timeout_s (a lost tail: no later seq was acked to show the gap). Returns how many."""
        with self._lock:
            self._retry_timer = None
            if self._closed:
                return 0
            now = time.monotonic()
            timeout = self.ack_timer.timeout_s
            due = []
            overdue = False
            for seq, (key, payload, sent) in self._outbox.items():
                age = now - sent
                if seq >= self._covered and not self._retry_all and not self._retry and age < timeout:
                    break  # ascending: no gap, nothing retryable or overdue past here
                signalled = seq < self._covered or self._retry_all or seq in self._retry
                if (signalled and age >= self.retry_after_s) or age >= timeout:
                    due.append((seq, key, payload))
                    overdue = overdue or not signalled
            for seq, key, payload in due:
                self._publisher(key).put(payload)
                self._outbox[seq] = (key, payload, now)
                self._retry.discard(seq)
                self._resent.add(seq)
            if overdue:
                self.ack_timer.fired()
            self._retry_all = False
            self.resends += len(due)
            again = bool(self._retry) or bool(self._outbox)
        if again:  # not due yet: look again later
            self._schedule_retry()
        return len(due)

    def _schedule_retry(self) -> None:
        """Arm the retry timer (one at a time) to run _resend_due in retry_after_s."""
        with self._lock:
            if self._retry_timer is not None or self._closed:
                return
            self._retry_timer = t = threading.Timer(self.retry_after_s, self._resend_due)
            t.daemon = True
        t.start()

    def wait_acked(self, timeout_s: float = 10.0, resend_every_s: float = 2.0) -> bool:
        """Block until the server has logged everything published (resending now and then)."""
        deadline = time.monotonic() + timeout_s
        next_resend = time.monotonic() + resend_every_s
        while self._outbox:
            now = time.monotonic()
            if now >= deadline:
                return False
            if now >= next_resend:
                self.resend_unacked()
                next_resend = now + resend_every_s
            time.sleep(0.01)
        return True

    # ------------------------------------------------------------------ queries
    def snapshot(self, robot: str | None = None, timeout_s: float = 2.0) -> dict[str, RobotEstimate]:
        """Ask the server for its latest estimates (all robots, or one)."""
        out: dict[str, RobotEstimate] = {}
        for reply in self.session.get(self.keys.snapshot_of(robot), timeout=timeout_s):
            if reply.ok is None:
                continue
            for d in json.loads(reply.ok.payload.to_bytes())["estimates"]:
                est = RobotEstimate.from_dict(d)
                out[est.robot] = est
        return out

    # ------------------------------------------------------------------ robot-to-robot requests
    def serve(self, name: str, handler: Callable[[bytes], bytes]) -> Responder:
        """Answer requests on fleetloc/<fleet>/<this robot>/rpc/<name> (a Zenoh queryable; see transports.rpc).
        The handler runs on a Zenoh thread: lock shared state. Closed with the client."""
        responder = Responder(self.session, self.keys.rpc(self.robot, name), handler)
        self._entities.append(responder)
        return responder

    def request(self, peer: str, name: str, payload: bytes, *, timeout_s: float = 2.0) -> bytes:
        """Ask robot `peer`'s `name` service; raises NoResponder / RpcTimeout / RemoteError, never guesses."""
        return request(self.session, self.keys.rpc(peer, name), payload, timeout_s=timeout_s)

    # ------------------------------------------------------------------ callbacks
    def _on_ack(self, sample: zenoh.Sample) -> None:
        """Drop exactly what the ack covers (every seq up to its floor, and its runs); what stays below
        the highest covered seq is a gap: sent again when due (_resend_due)."""
        try:
            boot_id, floor, runs = parse_ack(json.loads(sample.payload.to_bytes()))
            if boot_id != self.boot_id:
                return
            with self._lock:
                box = self._outbox
                now = time.monotonic()
                oldest_sent: float | None = None  # the oldest observation sent once that this ack covers

                def drop(seq: int, sent: float) -> None:
                    nonlocal oldest_sent
                    self._retry.discard(seq)
                    if seq in self._resent:
                        self._resent.discard(seq)
                    elif oldest_sent is None or sent < oldest_sent:
                        oldest_sent = sent

                self.acked_seq = max(self.acked_seq, floor)
                while box and next(iter(box)) <= floor:
                    seq, (_, _, sent) = box.popitem(last=False)
                    drop(seq, sent)
                for lo, hi in runs:
                    seqs = range(lo, hi + 1) if hi - lo < len(box) else [s for s in box if lo <= s <= hi]
                    for s in seqs:
                        entry = box.pop(s, None)
                        if entry is not None:
                            drop(s, entry[2])
                if oldest_sent is not None:
                    self.ack_timer.sample(now - oldest_sent)
                self._covered = max(self._covered, floor, max((hi for _, hi in runs), default=-1))
                gaps = bool(box) and next(iter(box)) < self._covered
            if gaps:
                self._schedule_retry()
        except Exception:  # noqa: BLE001 - Zenoh swallows callback errors; log instead
            log.exception("bad ack")

    def _on_rejected(self, sample: zenoh.Sample) -> None:
        """A final refusal (resending the same payload gets the same answer) takes the seq out of the
        outbox, so a refused last observation does not hold wait_acked() until its timeout; a retryable
        one keeps it and sends it again retry_after_s later (one naming no seq, e.g. over budget: every
        observation not acknowledged by then)."""
        try:
            d = json.loads(sample.payload.to_bytes())
            self.rejections.append(d)
            if d.get("boot_id") not in (self.boot_id, None):
                return
            seq = d.get("seq")
            mine = isinstance(seq, int) and not isinstance(seq, bool) and d.get("boot_id") == self.boot_id
            if d.get("retryable") is True:
                with self._lock:
                    if mine:
                        if seq in self._outbox:
                            self._retry.add(seq)
                    elif seq is None:
                        self._retry_all = True
                self._schedule_retry()
            elif mine:
                with self._lock:
                    self._outbox.pop(seq, None)
                    self._retry.discard(seq)
                    self._resent.discard(seq)
        except Exception:  # noqa: BLE001
            log.exception("bad rejection message")

    def _on_server_alive(self, sample: zenoh.Sample) -> None:
        self.server_alive = sample.kind == zenoh.SampleKind.PUT
        if self.server_alive and self._outbox:
            threading.Thread(target=self.resend_unacked, daemon=True).start()

    def _on_estimate_sample(self, sample: zenoh.Sample) -> None:
        try:
            est = RobotEstimate.from_dict(json.loads(sample.payload.to_bytes()))
            self.estimates[est.robot] = est
            if self._on_estimate is not None:
                self._on_estimate(est)
        except Exception:  # noqa: BLE001
            log.exception("bad estimate message")

    def close(self) -> None:
        with self._lock:
            self._closed = True
            timer, self._retry_timer = self._retry_timer, None
        if timer is not None:
            timer.cancel()
        for e in reversed(self._entities):
            try:
                e.close() if isinstance(e, Responder) else e.undeclare()
            except Exception:  # noqa: BLE001 - already closed
                pass
        self.session.close()

    def __enter__(self) -> "RobotClient":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
