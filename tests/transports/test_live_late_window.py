"""The late window is per robot, on a real server on loopback: a team whose data is stamped 48 min ago
keeps being accepted after another robot sent one observation stamped now (a fleet-wide window would
make every one of them "outside the 30 s window"), in the default graph and in bounded mode (lag_s,
the serve default)."""

from __future__ import annotations

import dataclasses
import time

import pytest

from live_helpers import clients, endpoint_of, scene, server, wait_until
from fleetloc.factors import Odometry
from fleetloc.transports.streamer import robots_of

BEHIND_NS = 48 * 60 * 10**9


# rx's start given: its node stamped now goes into the graph (in bounded mode, into the smoother)
RX_START = {"known_starts": (("rx", (0.0, -5.0, 0.0)),)}


@pytest.mark.parametrize("graph", [RX_START, {**RX_START, "lag_s": 60.0, "marginalize_every_s": 0.0}],
                         ids=["unbounded", "bounded"])
def test_one_robot_stamped_now_does_not_refuse_a_team_48_min_behind(graph):
    sc = scene(n=2, duration_s=8.0)
    team = [dataclasses.replace(o, stamp_ns=o.stamp_ns - BEHIND_NS,
                                **({"start_ns": o.start_ns - BEHIND_NS} if isinstance(o, Odometry) else {}))
            for o in sc.observations]
    robots = robots_of(team)
    half = len(team) // 2
    now_odo = next(o for o in sc.observations if o.robot == "r0" and isinstance(o, Odometry))
    with server(None, sc, graph=graph) as srv:
        cs = clients(endpoint_of(srv), robots + ["rx"])
        try:
            for o in team[:half]:
                cs[o.robot].publish(o)
            assert all(cs[r].wait_acked(20.0) for r in robots)
            rx = dataclasses.replace(now_odo, robot="rx")
            cs["rx"].publish(rx)  # one observation stamped near now
            assert cs["rx"].wait_acked(10.0)
            # the rest with the measurements 3 s late (inside each robot's window), paced so that server
            # steps fall in between, while rx's odometry goes on (20 ms of it every 10 team observations).
            # (That rx's clock does not drive bounded mode's marginalisation is shown by
            # tests/estimator/test_late_window.py, where the steps are placed exactly.)
            rest = sorted(team[half:], key=lambda o: o.stamp_ns + (0 if isinstance(o, Odometry) else 3 * 10**9))
            for i, o in enumerate(rest):
                cs[o.robot].publish(o)
                if i % 10 == 0:
                    rx = dataclasses.replace(rx, start_ns=rx.stamp_ns, stamp_ns=rx.stamp_ns + 20_000_000)
                    cs["rx"].publish(rx)
                    time.sleep(0.06)  # a server step (25 Hz) in between: the late ones are late
            assert all(cs[r].wait_acked(20.0) for r in robots)
            assert srv.wait_idle(20.0)
            refused = {r: list(cs[r].rejections) for r in robots if cs[r].rejections}
            assert not refused, {r: v[:2] for r, v in refused.items()}
            assert cs["rx"].wait_acked(10.0) and srv.wait_idle(10.0)
            assert srv.core.counts["accepted"] == len(team) + 1 + (len(rest) + 9) // 10
            stats = srv.core.graph.stats
            assert stats["too_late"] == 0 and stats["factor_range_bearing"] > 0, stats
            assert wait_until(lambda: all(r in srv.latest for r in robots), 5.0)
            end = max(o.stamp_ns for o in team if o.robot == "r0")
            assert srv.latest["r0"].stamp_ns >= end - 10**9  # r0's track went on to the end of its data
        finally:
            for c in cs.values():
                c.close()
