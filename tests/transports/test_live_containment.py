"""A step the estimator fails, on a real server on 127.0.0.1: contained, not fatal.

No observation that passes the codec is known to break the graph (factors.bounds refuses the known
ones), so the failure is made, in the running core only: its graph raises on one range-bearing
measurement, as a bug would ("graph"), or its iSAM2 fails the update that holds one, as gtsam does on
an indeterminate system ("isam2"). The server must quarantine the suspects, refuse them to their
robots (final), record them in the log, rebuild its core from the log without them and go on; the
log then replays to the live estimates (the replay starts with the logged quarantine, since there
the failure is gone)."""

from __future__ import annotations

import numpy as np
import pytest

from live_helpers import clients, endpoint_of, final_xyt, scene, server, wait_until
from fleetloc.factors import Range, RangeBearing
from fleetloc.transports.log_source import load_log
from fleetloc.transports.sessions import read_sessions
from fleetloc.transports.streamer import robots_of, stream


class _FailingOnce:
    """iSAM2 whose first update holding a factor of `graph.pending_sources` matching `when` raises as
    gtsam does on an indeterminate system; everything else goes to the real one."""

    def __init__(self, graph, when) -> None:
        self._graph, self._real, self._when, self.failed = graph, graph.isam, when, []

    def update(self, *args):
        suspects = [m for m in self._graph.pending_sources if self._when(m)]
        if suspects and not self.failed:
            self.failed.extend(sorted(self._graph.pending_sources))
            raise RuntimeError("Indeterminate linear system detected while working near variable 42")
        return self._real.update(*args)

    def __getattr__(self, name):
        return getattr(self._real, name)


@pytest.mark.parametrize("where", ["graph", "isam2"])
def test_a_failing_step_is_quarantined_refused_logged_and_the_server_goes_on(tmp_path, where) -> None:
    sc = scene(n=3, duration_s=16.0, seed=1)
    robots = robots_of(sc.observations)
    obs = sorted(sc.observations, key=lambda o: o.stamp_ns)
    half = len(obs) // 2
    with server(tmp_path / "log", sc) as srv:
        cs = clients(endpoint_of(srv), robots)
        try:
            stream(obs[:half], cs, speed=50.0)
            assert all(c.wait_acked(20.0) for c in cs.values()) and srv.wait_idle(20.0)
            graph = srv.core.graph
            real = graph.process
            bad = []

            def buggy(o):  # the first measurement of r1 from here on makes the graph raise
                if not bad and o.robot == "r1" and isinstance(o, (Range, RangeBearing)):
                    bad.append(o.message_id)
                if bad and o.message_id == bad[0]:
                    raise RuntimeError("a bug in the graph")
                real(o)

            if where == "graph":
                graph.process = buggy
            else:  # iSAM2 fails the update: its suspects are that update's measurements
                graph.isam = failing = _FailingOnce(graph, lambda m: m[0] == "r1")
            stream(obs[half:], cs, speed=50.0)
            assert all(c.wait_acked(20.0) for c in cs.values()) and srv.wait_idle(20.0)
            assert not srv.failed.is_set(), srv.error
            if where == "isam2":
                bad = failing.failed
            assert bad and srv.core.graph is not graph  # rebuilt: a fresh graph
            for robot, _, seq in bad:
                assert wait_until(lambda: any(r.get("seq") == seq and "quarantined" in r["reason"]
                                              for r in cs[robot].rejections))
            live = final_xyt(srv.core, robots)
        finally:
            for c in cs.values():
                c.close()
    n = len(bad)
    assert srv.stats.counts["quarantined"] == n and set(srv.core.quarantine.reasons) == set(bad)
    # the rebuilt core took every other observation from the log, and skipped the quarantined ones
    assert srv.core.counts["accepted"] == len(obs) - n and srv.core.counts["quarantined"] == n
    (session,) = read_sessions(tmp_path / "log")
    assert set(session.quarantined) == set(bad)  # in the log, with why
    why = "a bug in the graph" if where == "graph" else "Indeterminate linear system"
    assert all(why in reason for reason in session.quarantined.values())
    run = load_log(tmp_path / "log")
    replayed = final_xyt(run.core, robots)
    for r in robots:
        assert np.array_equal(replayed[r], live[r]), r
