"""Acks cover only what the server logged, and the client keeps and sends again everything else (a real
server and clients on loopback, transports.acks):

- a sender whose seqs have a gap (messages lost on the way) is acked up to the gap and for the runs
  above it, never for the gap; the client keeps the gap and sends it again; everything ends logged;
- a retryable refusal (a stamp the server clock has not reached yet) stays in the outbox and is sent
  again until it is accepted.
"""

from __future__ import annotations

import dataclasses
import json
import threading
import time

from live_helpers import FLEET, clients, endpoint_of, scene, server, wait_until
from fleetloc.estimator.fusion import FusionCore
from fleetloc.factors import Odometry, codec
from fleetloc.transports.client import RobotClient
from fleetloc.transports.wal import replay_wal

LOST = {5, 6, 7, 20}  # seqs the "network" loses on their first send


class _LossyClient(RobotClient):
    """A RobotClient whose first send of the seqs in LOST never leaves it (a message lost on the way,
    as a publisher dropping on congestion loses it); resends go out."""

    def publish(self, obs):
        if self._seq not in LOST:
            return super().publish(obs)
        with self._lock:
            obs = dataclasses.replace(obs, boot_id=self.boot_id, seq=self._seq)
            self._seq += 1
            self._outbox[obs.seq] = (self.keys.obs(self.robot, obs.KIND), codec.encode(obs), time.monotonic())
        return obs


def _r0_odometry(sc, n: int) -> list[Odometry]:
    return [o for o in sc.observations if o.robot == "r0" and isinstance(o, Odometry)][:n]


def _covers(ack: dict, seq: int) -> bool:
    return ack["seq"] >= seq or any(lo <= seq <= hi for lo, hi in ack.get("ranges", []))


def _acks_of(c: RobotClient) -> tuple[list[dict], object]:
    """Every ack message the server sends to c's robot, as received by a second subscriber on c's
    session (returned too: it listens while referenced, and closes with the session)."""
    got: list[dict] = []
    lock = threading.Lock()

    def on(sample):
        with lock:
            got.append(json.loads(sample.payload.to_bytes()))

    return got, c.session.declare_subscriber(c.keys.ack(c.robot), on)


def test_a_gap_is_never_acked_and_the_client_resends_it(tmp_path):
    sc = scene(n=1, duration_s=6.0)
    odo = _r0_odometry(sc, 30)
    with server(tmp_path / "log", sc) as srv:
        # the gap is sent again 4 s after an ack showed it: time to look at the outbox before
        c = _LossyClient(FLEET, "r0", connect=(endpoint_of(srv),), open_retry_s=10.0, retry_after_s=4.0)
        try:
            acks, _listening = _acks_of(c)
            # the server's liveliness token first: its arrival resends the whole outbox (a server restart)
            assert wait_until(lambda: c.server_alive, 10.0)
            for o in odo:
                c.publish(o)
            # the server logged 0-4, 8-19 and 21-29; the acks say so and no more
            assert wait_until(lambda: srv.core.counts["accepted"] == len(odo) - len(LOST), 10.0), \
                (srv.core.counts, srv.stats.counts, list(c.rejections)[:3])
            assert wait_until(lambda: any(_covers(a, len(odo) - 1) for a in list(acks)), 5.0)
            for a in list(acks):
                assert a["boot_id"] == c.boot_id and not any(_covers(a, s) for s in LOST), a
            assert c.acked_seq == 4 and sorted(c.unacked_seqs()) == sorted(LOST), sorted(c.unacked_seqs())
            assert srv.core.logged_floor("r0", c.boot_id) == 4
            # the client sends the gap again by itself (its retry timer), and all is logged
            assert wait_until(lambda: c.unacked == 0, 15.0), sorted(c.unacked_seqs())
            assert srv.core.logged_floor("r0", c.boot_id) == len(odo) - 1
            assert c.acked_seq == len(odo) - 1
            assert srv.stats.counts["duplicate"] == 0  # only the gap was sent again
        finally:
            c.close()
    # and the log holds every one of them once
    core = FusionCore(srv.core.config)
    replay_wal(str(tmp_path / "log"), core)
    assert core.logged_floor("r0", c.boot_id) == len(odo) - 1 and core.counts["accepted"] == len(odo)


def test_wait_acked_resends_the_gap(tmp_path):
    sc = scene(n=1, duration_s=6.0)
    odo = _r0_odometry(sc, 25)
    with server(None, sc) as srv:
        c = _LossyClient(FLEET, "r0", connect=(endpoint_of(srv),), open_retry_s=10.0, retry_after_s=60.0)
        try:
            assert wait_until(lambda: c.server_alive, 10.0)
            for o in odo:
                c.publish(o)
            assert wait_until(lambda: srv.core.counts["accepted"] == len(odo) - len(LOST), 10.0), \
                srv.core.counts
            time.sleep(0.5)  # the acks of all that (every 0.2 s)
            assert c.unacked == len(LOST)  # the ack of 24 did not take the gap with it
            assert c.wait_acked(10.0, resend_every_s=0.3)
            assert srv.core.logged_floor("r0", c.boot_id) == len(odo) - 1
        finally:
            c.close()


def test_a_retryable_refusal_is_sent_again_and_accepted_later():
    sc = scene(n=1, duration_s=6.0)
    odo = _r0_odometry(sc, 10)
    with server(None, sc, max_future_s=1.0) as srv:
        c = clients(endpoint_of(srv), ["r0"], retry_after_s=0.3)["r0"]
        try:
            for o in odo:
                c.publish(o)
            # stamped 2.5 s ahead of the server clock (limit 1 s): refused, retryable, until the clock
            # gets there
            t = time.time_ns() + 2_500_000_000
            ahead = c.publish(Odometry(robot="r0", start_ns=t - 50_000_000, stamp_ns=t, twist=(0.1, 0.0, 0.0),
                                       twist_psd_3x3=((1e-4, 0, 0), (0, 1e-4, 0), (0, 0, 1e-4))))
            assert wait_until(lambda: any(r.get("seq") == ahead.seq for r in c.rejections), 5.0)
            refusal = next(r for r in c.rejections if r.get("seq") == ahead.seq)
            assert refusal["retryable"] is True and "ahead of the server clock" in refusal["reason"]
            assert ahead.seq in c.unacked_seqs()  # kept, not dropped
            assert wait_until(lambda: c.unacked == 0, 15.0), sorted(c.unacked_seqs())
            assert srv.core.logged_floor("r0", c.boot_id) == ahead.seq
            assert c.resends >= 1
        finally:
            c.close()
