"""Hot standby (transports.replication, docs/site.md): a `fleetloc serve --standby` primary killed
with SIGKILL mid-stream is replaced by its standby, which has the same graph, publishes the same
estimates and loses nothing; two primaries that meet leave one (the earlier); a standby with no
primary is the primary. Real servers, a real Zenoh router, on 127.0.0.1; every wait bounded."""

from __future__ import annotations

import argparse
import dataclasses
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from live_helpers import FLEET, NO_BUDGET, final_xyt, scene, wait_until
from fleetloc.estimator.shared_graph import GraphConfig
from fleetloc.factors.errors import ValidationError
from fleetloc.tools import serve
from fleetloc.transports.client import RobotClient
from fleetloc.transports.log_source import load_log
from fleetloc.transports.server import FleetServer, ServerError, ServerOptions
from fleetloc.transports.streamer import robots_of, stream
from fleetloc.transports.zenoh_session import SessionOptions, free_tcp_endpoint, open_session


def _router(*connect: str):
    ep = free_tcp_endpoint()
    return ep, open_session(SessionOptions(mode="router", listen=(ep,), connect=connect))


def _options(sc, router_ep: str, log_dir, **kw) -> ServerOptions:
    cfg = GraphConfig(reference_robot="r0", reference_pose=sc.initial_poses["r0"])
    return ServerOptions(fleet=FLEET, session=SessionOptions(mode="client", connect=(router_ep,)),
                         graph=cfg, log_dir=str(log_dir), standby=True, standby_wait_s=0.5, **{**NO_BUDGET, **kw})


def _serve_args(sc, router_ep: str, log_dir) -> list[str]:
    """`fleetloc serve --standby` options for this fleet and router (no budgets: the tests stream fast)."""
    ref = ",".join(f"{v:.17g}" for v in sc.initial_poses["r0"])
    return ["--standby", "--standby-wait-s", "0.5", "--fleet", FLEET, "--mode", "client", "--connect", router_ep, "--log-dir", str(log_dir), "--reference-robot", "r0", f"--reference-pose={ref}",
            "--status-every-s", "0", "--robot-rate-hz", "inf", "--robot-bytes-per-s", "inf", "--fleet-rate-hz", "inf"]


def _serve_process(sc, router_ep: str, log_dir, err) -> subprocess.Popen:
    """`fleetloc serve --standby` as its own process (the one killed)."""
    return subprocess.Popen([sys.executable, "-m", "fleetloc.tools.serve", *_serve_args(sc, router_ep, log_dir)],
                            stdout=subprocess.DEVNULL, stderr=open(err, "wb"))


def _serve_options(sc, router_ep: str, log_dir) -> ServerOptions:
    """The ServerOptions `fleetloc serve` makes of the same options (a standby runs the primary's)."""
    p = argparse.ArgumentParser()
    serve.register(p.add_subparsers(dest="command"))
    return serve.server_options(p.parse_args(["serve", *_serve_args(sc, router_ep, log_dir)]))


def _said(path, text: str, timeout_s: float = 30.0) -> bool:
    return wait_until(lambda: path.exists() and text in path.read_text(), timeout_s, every_s=0.05)


def test_a_killed_primary_is_replaced_by_its_standby_with_the_same_graph_and_nothing_lost(tmp_path):
    sc = scene(3, 12.0)
    robots = robots_of(sc.observations)
    router_ep, router = _router()
    primary = _serve_process(sc, router_ep, tmp_path / "primary", tmp_path / "primary.err")
    standby = cs = None
    try:
        assert _said(tmp_path / "primary.err", "this server is the primary"), (tmp_path / "primary.err").read_text()
        standby = FleetServer(_serve_options(sc, router_ep, tmp_path / "standby")).start()
        assert standby.role == "standby" and "following the primary" in standby.role_lines[-1]
        alive: list[str] = []
        watcher = open_session(SessionOptions(mode="client", connect=(router_ep,)))
        watcher.liveliness().declare_subscriber(f"fleetloc/{FLEET}/server/alive", lambda s: alive.append(str(s.kind)),
                                                history=True)
        after_kill: dict[str, object] = {}  # robot -> the first estimate received after the kill
        killed: list[float] = []

        def on_estimate(est) -> None:
            if killed:
                after_kill.setdefault(est.robot, est)

        cs = {r: RobotClient(FLEET, r, connect=(router_ep,), estimates_of="all", on_estimate=on_estimate)
              for r in robots}
        half, gap = len(sc.observations) // 2, len(sc.observations) * 6 // 10
        stream(sc.observations[:half], cs, speed=20.0)
        assert all(c.wait_acked(20.0) for c in cs.values())
        # the primary's last estimates, then SIGKILL: no clean stop, nothing flushed
        assert wait_until(lambda: all(cs["r0"].estimates.get(r) for r in robots), 10.0)
        time.sleep(1.5)  # idle: its reorder buffer applied (idle_drain_s 0.5 s) and published
        published = dict(cs["r0"].estimates)
        os.kill(primary.pid, signal.SIGKILL)
        killed.append(time.monotonic())
        # sent while no server answers: the standby holds them, the robots keep them unacknowledged
        stream(sc.observations[half:gap], cs, speed=1e6)
        assert wait_until(lambda: "took over as the primary" in standby.role_lines[-1], 5.0), standby.role_lines
        took = time.monotonic() - killed[0]
        assert standby.role == "primary"
        assert wait_until(lambda: set(after_kill) == set(robots), 5.0), after_kill
        for r in robots:  # its first estimates: the primary's graph, so the primary's last estimates
            first = after_kill[r]
            assert (first.stamp_ns, first.n_obs) == (published[r].stamp_ns, published[r].n_obs), r
            assert np.array_equal(first.xyt, published[r].xyt), r
        assert wait_until(lambda: all(c.wait_acked(0.1) for c in cs.values()), 20.0)
        assert sum(c.resends for c in cs.values()) > 0  # resent to the server that answers now
        assert alive == ["SampleKind.PUT", "SampleKind.DELETE", "SampleKind.PUT"]  # the robots saw the change
        stream(sc.observations[gap:], cs, speed=20.0)  # the same clients go on
        assert all(c.wait_acked(20.0) for c in cs.values())
        assert standby.wait_idle(20.0)
        assert standby.core.counts["accepted"] == len(sc.observations)  # nothing lost
        live = final_xyt(standby.core, robots)
        print(f"takeover {took:.3f} s")
        watcher.close()
    finally:
        for c in (cs or {}).values():
            c.close()
        if standby is not None:
            standby.stop()
        if primary.poll() is None:
            primary.kill()
        router.close()
    replayed = final_xyt(load_log(tmp_path / "standby").core, robots)  # its log replays to what it served
    for r in robots:
        assert np.array_equal(replayed[r], live[r]), r


def test_a_standby_that_finds_no_primary_is_the_primary_and_serves(tmp_path):
    sc = scene(2, 4.0)
    router_ep, router = _router()
    try:
        with FleetServer(_options(sc, router_ep, tmp_path / "log")).start() as srv:
            assert srv.role == "primary"
            assert srv.role_lines == [f"no primary of fleet {FLEET!r} answered in 0.5 s: this server is the primary "
                                      f"({srv._replication.rank})"]  # noqa: SLF001 - the rank it declared
            cs = {r: RobotClient(FLEET, r, connect=(router_ep,)) for r in robots_of(sc.observations)}
            try:
                stream(sc.observations, cs, speed=50.0)
                assert all(c.wait_acked(20.0) for c in cs.values())  # it acknowledges: it is the fleet's server
            finally:
                for c in cs.values():
                    c.close()
            assert srv.wait_idle(10.0) and srv.core.counts["accepted"] == len(sc.observations)
    finally:
        router.close()


def test_two_primaries_that_meet_leave_the_earlier_one_and_the_other_follows_it(tmp_path):
    """Two primaries of one fleet on two routers that do not know each other; a third router joins
    them: the one that became primary later steps down (one line), then follows the other's graph."""
    sc = scene(2, 4.0)
    ep1, r1 = _router()
    ep2, r2 = _router()
    first = second = bridge = None
    try:
        first = FleetServer(_options(sc, ep1, tmp_path / "first")).start()
        cs = {r: RobotClient(FLEET, r, connect=(ep1,)) for r in robots_of(sc.observations)}
        try:
            stream(sc.observations, cs, speed=50.0)
            assert all(c.wait_acked(20.0) for c in cs.values())
        finally:
            for c in cs.values():
                c.close()
        assert first.wait_idle(10.0)
        second = FleetServer(_options(sc, ep2, tmp_path / "second")).start()
        assert first.role == second.role == "primary"
        _, bridge = _router(ep1, ep2)
        assert wait_until(lambda: second.role == "standby", 10.0), second.role_lines
        line = second.role_lines[1]
        assert line.startswith(f"another primary of fleet {FLEET!r} ranks first") and "steps down to standby" in line
        assert first._replication.rank in line  # noqa: SLF001 - the winner it names
        assert "following the primary" in second.role_lines[2]
        assert first.role == "primary" and len(first.role_lines) == 1  # the earlier one never moved
        # the one that stepped down now holds the winner's graph, from its log stream's history
        assert wait_until(lambda: second.core.counts["accepted"] == first.core.counts["accepted"], 10.0)
        robots = robots_of(sc.observations)
        want = final_xyt(first.core, robots)
        assert wait_until(lambda: second.core.counts["steps"] == first.core.counts["steps"], 5.0)
        got = final_xyt(second.core, robots)
        for r in robots:
            assert np.array_equal(got[r], want[r]), r
    finally:
        for s in (second, first):
            if s is not None:
                s.stop()
        for r in (bridge, r2, r1):
            if r is not None:
                r.close()


def test_a_standby_with_other_estimator_options_is_refused_in_one_line(tmp_path):
    """Its graph would not be the primary's: it says which options differ, and nothing starts."""
    sc = scene(2, 4.0)
    router_ep, router = _router()
    try:
        with FleetServer(_options(sc, router_ep, tmp_path / "primary")).start() as primary:
            other = _options(sc, router_ep, tmp_path / "standby")
            other = dataclasses.replace(other, graph=dataclasses.replace(other.graph, lag_s=30.0))
            with pytest.raises(ServerError) as exc:
                FleetServer(other).start()
            msg = str(exc.value)
            assert "\n" not in msg and f"the primary {primary._replication.rank} runs other estimator " in msg  # noqa: SLF001
            assert "lag_s None -> 30.0" in msg and "start the standby with the primary's options" in msg
    finally:
        router.close()


def test_a_standby_of_ros2_robots_is_refused_in_one_line():
    """A standby holds what JSON robots send for a takeover; ROS 2 samples it would not: refused."""
    with pytest.raises(ValidationError) as exc:
        ServerOptions(standby=True, ros2=True)
    assert str(exc.value) == "standby=True: not with ros2: a hot standby follows JSON robots only"
