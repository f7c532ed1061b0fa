"""Fairness under a flood, with a real server on 127.0.0.1: a robot publishing valid odometry as fast
as it can beside a paced team. The team loses nothing and has every observation accepted, the
flooder gets its budget through and retryable refusals (a few summarising notices, not one per
sample), and the server's memory stays bounded. Correctness only: the latency ratio is the bench's
(`fleetloc bench flood`)."""

from __future__ import annotations

import json
import os
import re
import threading
import time

import zenoh

from live_helpers import FLEET, clients, endpoint_of, scene, server, wait_until
from fleetloc.tools.bench_flood import flood_payload
from fleetloc.transports.budget import DEFAULT_BYTES_PER_S, DEFAULT_FLEET_RATE_HZ
from fleetloc.transports.streamer import robots_of, stream
from fleetloc.transports.zenoh_keys import FleetKeys
from fleetloc.transports.zenoh_session import SessionOptions, open_session

#: the server's per-robot budget in this test. A paced robot here sends ~90 obs/s, and a robot the
#: server has not seen starts with 0.1 s of its rate (transports.budget): at 400 obs/s that covers
#: the first 0.45 s of a paced robot, so a worker that starts draining it a few tenths of a second
#: late on a loaded 2-core machine does not refuse it. The flooder sends over 40x this.
RATE_HZ = 400.0
FLOOD_S = 4.0


def _rss_mb() -> float:
    with open(f"/proc/{os.getpid()}/status") as f:
        return next(int(line.split()[1]) for line in f if line.startswith("VmRSS:")) / 1024.0


def _flood(endpoint: str, robot: str, start_ns: int, stop: threading.Event, out: dict) -> None:
    """Put valid odometry of `robot` (stamps from start_ns, 1 us apart) until `stop` or FLOOD_S, as
    fast as this thread can; out["sent"] = how many."""
    session = open_session(SessionOptions(mode="client", connect=(endpoint,)), retry_s=10.0)
    try:
        pub = session.declare_publisher(FleetKeys(FLEET).obs(robot, "odometry"),
                                        congestion_control=zenoh.CongestionControl.BLOCK,
                                        reliability=zenoh.Reliability.RELIABLE)
        wait_until(lambda: pub.matching_status.matching, 5.0)
        template, seq, end = flood_payload(robot), 0, time.monotonic() + FLOOD_S
        while not stop.is_set() and time.monotonic() < end and seq < 2_000_000:
            for _ in range(100):
                t = start_ns + 1000 * (seq + 1)
                pub.put(template % (t, seq, t - 1000))
                seq += 1
        out["sent"] = seq
    finally:
        session.close()


def test_a_flooding_robot_cannot_starve_the_others(tmp_path):
    sc = scene(3, duration_s=12.0)
    robots = robots_of(sc.observations)
    with server(tmp_path / "log", sc, robot_rate_hz=RATE_HZ, robot_bytes_per_s=DEFAULT_BYTES_PER_S,
                fleet_rate_hz=DEFAULT_FLEET_RATE_HZ) as srv:  # the server's budgets (live_helpers turns them off)
        ep = endpoint_of(srv)
        notices: list[dict] = []
        watcher = open_session(SessionOptions(mode="client", connect=(ep,)), retry_s=10.0)
        sub = watcher.declare_subscriber(FleetKeys(FLEET).rejected("flood"),
                                         lambda s: notices.append(json.loads(s.payload.to_bytes())))
        cs = clients(ep, robots)
        rss0 = _rss_mb()
        stop, flood = threading.Event(), {}
        flooder = threading.Thread(target=_flood, args=(ep, "flood", sc.observations[0].stamp_ns, stop, flood))
        try:
            flooder.start()
            time.sleep(0.5)  # the flood is on before the team starts
            t0 = time.monotonic()
            stream(sc.observations, cs, speed=4.0)  # 12 s of data in 3 s, beside the flood
            assert all(c.wait_acked(30.0) for c in cs.values())
            flooder.join(FLOOD_S + 10)
            flood_s = time.monotonic() - t0 + 0.5
            assert srv.wait_idle(30.0)
            assert wait_until(lambda: len(notices) > 0 and srv.stats.counts["over_budget"] > 0, 5.0)
            rss1 = _rss_mb()
            latest = dict(srv.latest)
        finally:
            stop.set()
            flooder.join(10)
            for c in cs.values():
                c.close()
            sub.undeclare()
            watcher.close()
    # the team: nothing refused, every observation accepted and in its robot's estimate
    for r in robots:
        mine = sum(o.robot == r for o in sc.observations)
        assert not cs[r].rejections, (r, list(cs[r].rejections)[:2])
        assert latest[r].n_obs == mine, (r, latest[r].n_obs, mine)
    assert srv.core.counts["accepted"] == len(sc.observations) + latest["flood"].n_obs
    # the flooder: it sent far past its budget, got its budget through (burst + rate x time) and no more
    assert flood["sent"] > 10 * RATE_HZ * FLOOD_S
    assert 0 < latest["flood"].n_obs <= RATE_HZ * (2.0 + flood_s + 1.0)
    refused = srv.stats.counts["over_budget"]
    assert refused >= flood["sent"] - latest["flood"].n_obs - 100  # dropped before decoding, none silently lost
    # ... and was told, retryable, in a few summarising notices (at most one per ack period, 0.2 s)
    assert all(n["retryable"] and n["robot"] == "flood" and n["seq"] is None for n in notices)
    assert 1 <= len(notices) <= (flood_s + 5.0) / 0.2
    told = sum(int(re.match(r"over budget: (\d+) observations refused", n["reason"]).group(1)) for n in notices)
    assert 0 < told <= refused
    assert srv.stats.counts["internal_errors"] == 0 and srv.stats.counts["errors"] == 0
    # memory: the flood's samples were dropped as they came, not queued or kept (RSS of this process,
    # which holds the server, the team and the flooder)
    assert rss1 - rss0 < 150, (rss0, rss1)
