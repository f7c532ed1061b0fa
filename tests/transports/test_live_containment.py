"""A step the estimator fails, on a real server on 127.0.0.1: contained, not fatal.

No observation that passes the codec is known to break the graph (factors.bounds refuses the known
ones), so the failure is made, for one chosen range-bearing measurement X of r1 in the second half of
the stream, as a bug would make it:
- "graph": SharedGraph.process raises on X (every graph of the process: the failure recurs when the
  server rebuilds, as a real one does, gtsam being deterministic);
- "isam2": the update that holds X's factor fails as gtsam does on an indeterminate system (the
  update then holds other measurements too: the rebuild must isolate X among them);
- "once": only the running graph fails on X (a failure that does not recur on the rebuild).
The server must quarantine exactly X (none for "once"), refuse it to r1 (final), record it in the
log, rebuild its core from the log and go on; the log then replays to the live estimates, with the
failure gone (the replay starts with the logged quarantine)."""

from __future__ import annotations

import numpy as np
import pytest

from live_helpers import clients, endpoint_of, final_xyt, scene, server, wait_until
from fleetloc.estimator.shared_graph import SharedGraph
from fleetloc.factors import RangeBearing
from fleetloc.transports.log_source import load_log
from fleetloc.transports.sessions import read_sessions
from fleetloc.transports.streamer import robots_of, stream

WHY = {"graph": "a bug in the graph", "isam2": "Indeterminate linear system", "once": "a bug in the graph"}


@pytest.mark.parametrize("where", ["graph", "isam2", "once"])
def test_a_failing_step_is_isolated_quarantined_refused_logged_and_the_server_goes_on(tmp_path, monkeypatch,
                                                                                     where) -> None:
    sc = scene(n=3, duration_s=16.0, seed=1)
    robots = robots_of(sc.observations)
    obs = sorted(sc.observations, key=lambda o: o.stamp_ns)
    half = len(obs) // 2
    target = next(o for o in obs[half:] if o.robot == "r1" and isinstance(o, RangeBearing))
    seq = sum(o.robot == "r1" for o in obs[:obs.index(target)])  # the client numbers r1's messages in order
    with server(tmp_path / "log", sc) as srv:
        cs = clients(endpoint_of(srv), robots)
        x = ("r1", cs["r1"].boot_id, seq)
        try:
            stream(obs[:half], cs, speed=50.0)
            assert all(c.wait_acked(20.0) for c in cs.values()) and srv.wait_idle(20.0)
            graph = srv.core.graph
            process, flush = SharedGraph.process, SharedGraph.flush

            def failing_process(self, o):
                if o.message_id == x and (where == "graph" or self is graph):
                    raise RuntimeError(WHY["graph"])
                process(self, o)

            def failing_flush(self, marginalize=True):
                if x in self.pending_sources:
                    raise RuntimeError(WHY["isam2"] + " while working near variable 42")
                flush(self, marginalize)

            if where == "isam2":
                monkeypatch.setattr(SharedGraph, "flush", failing_flush)
            else:
                monkeypatch.setattr(SharedGraph, "process", failing_process)
            stream(obs[half:], cs, speed=50.0)
            assert all(c.wait_acked(20.0) for c in cs.values()) and srv.wait_idle(20.0)
            assert not srv.failed.is_set(), srv.error
            assert srv.core.graph is not graph  # rebuilt: a fresh graph
            if where != "once":
                assert wait_until(lambda: any(r.get("seq") == seq and "quarantined" in r["reason"]
                                              and not r["retryable"] for r in cs["r1"].rejections))
            live = final_xyt(srv.core, robots)
        finally:
            for c in cs.values():
                c.close()
    monkeypatch.undo()  # the bug is gone: the replay below runs the real graph
    quarantined = set() if where == "once" else {x}
    assert set(srv.core.quarantine.reasons) == quarantined and srv.stats.counts["quarantined"] == len(quarantined)
    # the rebuilt core took every other observation from the log
    assert srv.core.counts["accepted"] == len(obs) - len(quarantined)
    assert srv.core.counts["quarantined"] == len(quarantined)
    (session,) = read_sessions(tmp_path / "log")
    assert set(session.quarantined) == quarantined  # in the log, with why
    assert all(WHY[where] in reason for reason in session.quarantined.values())
    replayed = final_xyt(load_log(tmp_path / "log").core, robots)
    for r in robots:
        assert np.array_equal(replayed[r], live[r]), r
