"""The live service against real Zenoh peers on 127.0.0.1: delivery, estimates, live == replay, faults."""

from __future__ import annotations

import dataclasses
import threading
import time

import numpy as np
import pytest

from live_helpers import FLEET, clients, endpoint_of, final_xyt, scene, server, wait_until
from fleetloc.estimator.fusion import FusionCore
from fleetloc.estimator.shared_graph import GraphConfig
from fleetloc.factors import codec
from fleetloc.transports.client import RobotClient
from fleetloc.transports.log_source import load_log
from fleetloc.transports.streamer import robots_of, stream
from fleetloc.transports.zenoh_session import free_tcp_endpoint


@pytest.mark.parametrize("graph", [{}, {"lag_s": 4.0, "marginalize_every_s": 1.0}], ids=["exact", "bounded"])
def test_stream_is_acknowledged_estimated_and_replays_identically(tmp_path, graph):
    sc = scene()
    robots = robots_of(sc.observations)
    with server(tmp_path / "log", sc, graph=graph) as srv:
        cs = clients(endpoint_of(srv), robots, estimates_of="all")
        try:
            stream(sc.observations, cs, speed=50.0, truth=sc.truth)
            assert all(c.wait_acked(20.0) for c in cs.values())
            assert srv.wait_idle(20.0)
            assert wait_until(lambda: set(cs["r1"].estimates) == set(robots))
            snap = cs["r2"].snapshot()
            live = final_xyt(srv.core, robots)
        finally:
            for c in cs.values():
                c.close()
    assert srv.core.counts["accepted"] == len(sc.observations)
    if graph:
        assert srv.core.graph.stats["marginalized"] > 0  # the bounded path really ran
    assert set(snap) == set(robots) and all(e.linked for e in snap.values())
    for r in robots:  # what a robot receives is the server's estimate
        assert np.allclose(snap[r].xyt, live[r], atol=1e-9)
        truth_end = sc.truth[r].xyt[-1]
        assert np.hypot(*(live[r][:2] - truth_end[:2])) < 0.5  # and it is a sane one
    run = load_log(tmp_path / "log")  # live == replay: the same calls in the same order
    replayed = final_xyt(run.core, robots)
    for r in robots:
        assert np.array_equal(replayed[r], live[r]), r
    assert len(run.truth) == len(robots)
    # the log's truth is put in the reference frame by r0's given start (sc's truth is already in it):
    # unchanged, also when bounded mode has forgotten r0's first node (it was anchored on the oldest
    # node kept, a smoothed estimate: on TIERS 1 cm off)
    for r in robots:
        got = run.truth[r]
        want = sc.truth[r].xyt[np.searchsorted(sc.truth[r].stamps_ns, got.stamps_ns)]
        assert np.allclose(got.xyt, want, atol=1e-9), r


def _core(sc, **graph):
    return FusionCore(GraphConfig(reference_robot="r0", reference_pose=sc.initial_poses["r0"], **graph))


def _feed(core, observations, step_every_ns=50_000_000):
    next_step = None
    for o in observations:
        assert core.admit(o) == "accept"
        core.accept(o)
        if next_step is None:
            next_step = o.stamp_ns + step_every_ns
        if core.newest_ns >= next_step:
            w = core.proposed_watermark()
            if w is not None:
                core.step(w)
            next_step += step_every_ns
    core.step(core.newest_ns)


def test_out_of_order_within_the_window_gives_the_in_order_estimate():
    """The late stream builds the same graph (segments split where late measurements belong); with
    iSAM2 relinearizing every variable that moved, the estimates agree to < 1 mm. (With the default
    lazy relinearization, threshold 0.05, the late robot differed by ~3 cm, about 0.3 sigma: the
    linearization points differ, not the graph.)"""
    sc = scene(duration_s=10.0)
    robots = robots_of(sc.observations)
    exact = dict(relinearize_threshold=0.001, relinearize_skip=1)
    ordered = _core(sc, **exact)
    _feed(ordered, sc.observations)
    # robot r1's whole stream arrives 0.8 s late (far beyond the 50 ms reorder buffer)
    late = sorted(sc.observations, key=lambda o: o.stamp_ns + (800_000_000 if o.robot == "r1" else 0))
    shuffled = _core(sc, **exact)
    _feed(shuffled, late)
    assert shuffled.graph.stats["segment_split"] > 0  # the late path really was exercised
    assert ordered.graph.stats["factor_range_bearing"] == shuffled.graph.stats["factor_range_bearing"]
    a, b = final_xyt(ordered, robots), final_xyt(shuffled, robots)
    for r in robots:
        assert np.allclose(a[r], b[r], atol=1e-3), (r, a[r], b[r])


def test_duplicates_are_idempotent(tmp_path):
    sc = scene(duration_s=6.0)
    robots = robots_of(sc.observations)
    with server(None, sc) as srv:
        cs = clients(endpoint_of(srv), robots)
        try:
            stream(sc.observations, cs, speed=100.0)
            assert all(c.wait_acked(20.0) for c in cs.values()) and srv.wait_idle(20.0)
            before = final_xyt(srv.core, robots)
            n = sum(c.resend_unacked() for c in cs.values())  # everything acked: nothing to resend
            assert n == 0
            again = [dataclasses.replace(o, boot_id=cs[o.robot].boot_id) for o in sc.observations]
            seqs = {r: 0 for r in robots}
            for o in again:  # same robot, boot_id and seq as the first time
                o = dataclasses.replace(o, seq=seqs[o.robot])
                seqs[o.robot] += 1
                cs[o.robot]._publisher(cs[o.robot].keys.obs(o.robot, o.KIND)).put(codec.encode(o))
            assert wait_until(lambda: srv.stats.counts["duplicate"] >= len(again), 20.0)
            assert srv.wait_idle(10.0)
            after = final_xyt(srv.core, robots)
        finally:
            for c in cs.values():
                c.close()
    assert srv.core.counts["accepted"] == len(sc.observations)
    for r in robots:
        assert np.array_equal(before[r], after[r])


def test_stale_robot_is_marked_and_resumes_with_a_new_boot(tmp_path):
    sc = scene(n=2, duration_s=10.0)
    half = sc.observations[0].stamp_ns + 5_000_000_000
    first = [o for o in sc.observations if o.stamp_ns <= half]
    second = [o for o in sc.observations if o.stamp_ns > half]
    with server(None, sc) as srv:
        ep = endpoint_of(srv)
        watcher = RobotClient(FLEET, "watcher", connect=(ep,), estimates_of="all")
        cs = clients(ep, ["r0", "r1"])
        try:
            stream(first, cs, speed=100.0)
            assert all(c.wait_acked(20.0) for c in cs.values())
            cs["r1"].close()  # robot r1's process dies: its liveliness token vanishes
            assert wait_until(lambda: "r1" in srv.stale)
            assert wait_until(lambda: watcher.estimates.get("r1") is not None and watcher.estimates["r1"].stale)
            old_boot = cs["r1"].boot_id
            cs["r1"] = RobotClient(FLEET, "r1", connect=(ep,))  # restarted: new boot_id, seq from 0
            assert cs["r1"].boot_id != old_boot
            assert wait_until(lambda: "r1" not in srv.stale)
            stream(second, cs, speed=100.0)
            assert all(c.wait_acked(20.0) for c in cs.values()) and srv.wait_idle(20.0)
            est = srv.core.estimate("r1")
        finally:
            watcher.close()
            for c in cs.values():
                c.close()
    assert srv.core.counts["accepted"] == len(sc.observations)  # the new boot's seq 0.. are not duplicates
    assert est.linked and not est.stale
    assert np.hypot(*(np.array(est.xyt[:2]) - sc.truth["r1"].xyt[-1][:2])) < 0.5


def test_robot_started_before_the_server_retries_and_connects(tmp_path):
    sc = scene(n=2, duration_s=4.0)
    ep = free_tcp_endpoint()
    holder: dict = {}

    def start_robot():
        holder["client"] = RobotClient(FLEET, "r1", connect=(ep,), open_retry_s=20.0)

    t = threading.Thread(target=start_robot)
    t.start()
    time.sleep(1.0)
    assert "client" not in holder  # still retrying: nothing listens yet
    with server(None, sc, endpoint=ep) as srv:
        t.join(20.0)
        c = holder["client"]
        try:
            for o in [o for o in sc.observations if o.robot == "r1"][:20]:
                c.publish(o)
            assert c.wait_acked(10.0)
        finally:
            c.close()
    assert srv.core.counts["accepted"] == 20


def test_robot_to_robot_request_response(tmp_path):
    """The client's request/response helper (a Zenoh queryable on the answering robot), as the DMLS
    handshake uses it; with no such service the answer is an explicit error, never a guess."""
    from fleetloc.transports.rpc import NoResponder, RpcTimeout

    sc = scene(n=2, duration_s=2.0)
    with server(None, sc) as srv:
        ep = endpoint_of(srv)
        pawn, detector = RobotClient(FLEET, "pawn", connect=(ep,)), RobotClient(FLEET, "det", connect=(ep,))
        try:
            pawn.serve("handshake", lambda b: b"d=" + b)
            assert wait_until(lambda: _answer(detector) == b"d=1.40", 5.0)
            with pytest.raises((NoResponder, RpcTimeout)):
                detector.request("pawn", "no-such-service", b"", timeout_s=0.5)
        finally:
            pawn.close()
            detector.close()


def _answer(client):
    from fleetloc.transports.rpc import RpcError

    try:
        return client.request("pawn", "handshake", b"1.40", timeout_s=0.5)
    except RpcError:
        return None


def test_a_uwb_team_links_live_by_ranges_alone(tmp_path):
    """Robots that only measure ranges (sim_team.ranges_only) join r0's frame in the live server as in
    a replay (estimator.range_bootstrap), and what it published replays identically."""
    from fleetloc.datasets.sim_team import SimNoise, ranges_only

    sc = scene(n=4, duration_s=40.0, seed=2)
    sc.observations = ranges_only(sc.observations, SimNoise().sigma_range_m)
    robots = robots_of(sc.observations)
    with server(tmp_path / "log", sc) as srv:
        cs = clients(endpoint_of(srv), robots)
        try:
            stream(sc.observations, cs, speed=50.0, truth=sc.truth)
            assert all(c.wait_acked(20.0) for c in cs.values())
            assert srv.wait_idle(20.0)
            live = final_xyt(srv.core, robots)
        finally:
            for c in cs.values():
                c.close()
    graph = srv.core.graph
    assert graph.linked == set(robots) and graph.stats["islands_merged"] == 3
    for r in robots:
        assert np.hypot(*(live[r][:2] - sc.truth[r].xyt[-1][:2])) < 0.5, r
    replayed = final_xyt(load_log(tmp_path / "log").core, robots)
    assert all(np.array_equal(replayed[r], live[r]) for r in robots)
