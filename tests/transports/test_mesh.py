"""Partitioned fleets over a router mesh (docs/site.md): two Zenoh routers (processes, joined to
each other), one `FleetServer` per fleet on different routers, each fleet's robots on its own
router; one query of fleetloc/*/estimate/all from a client on either router sees both fleets'
robots, and no fleet's server ever sees the other's observations. Loopback, bounded."""

from __future__ import annotations

import json

import numpy as np

from live_helpers import NO_BUDGET, scene, wait_until
from fleetloc.estimator.shared_graph import GraphConfig
from fleetloc.tools.secure_router import plain_router_config, start_router
from fleetloc.transports.client import RobotClient
from fleetloc.transports.server import FleetServer, ServerOptions
from fleetloc.transports.site import site_estimates
from fleetloc.transports.streamer import robots_of, stream
from fleetloc.transports.zenoh_session import SessionOptions, free_tcp_endpoint, open_session


def test_one_query_on_either_router_sees_every_fleet_of_the_mesh(tmp_path):
    ep_a, ep_b = free_tcp_endpoint(), free_tcp_endpoint()
    (tmp_path / "a.json5").write_text(json.dumps(plain_router_config(ep_a)))
    (tmp_path / "b.json5").write_text(json.dumps(plain_router_config(ep_b, connect=(ep_a,))))  # the mesh link
    routers = [start_router(tmp_path / "a.json5", tmp_path / "a.out")]
    servers: list[FleetServer] = []
    clients: list[RobotClient] = []
    try:
        routers.append(start_router(tmp_path / "b.json5", tmp_path / "b.out"))
        fleets = {"north": (ep_a, scene(2, 4.0, seed=1)), "south": (ep_b, scene(3, 4.0, seed=2))}
        for fleet, (ep, sc) in fleets.items():
            cfg = GraphConfig(reference_robot="r0", reference_pose=sc.initial_poses["r0"])
            servers.append(FleetServer(ServerOptions(fleet=fleet, session=SessionOptions(mode="client", connect=(ep,)),
                                                     graph=cfg, log_dir=str(tmp_path / fleet), **NO_BUDGET)).start())
        for fleet, (ep, sc) in fleets.items():  # each fleet's robots on its own router; the same names
            cs = {r: RobotClient(fleet, r, connect=(ep,)) for r in robots_of(sc.observations)}
            clients += cs.values()
            stream(sc.observations, cs, speed=50.0)
            assert all(c.wait_acked(20.0) for c in cs.values()), fleet
        assert all(s.wait_idle(20.0) for s in servers)
        for srv, (fleet, (_, sc)) in zip(servers, fleets.items()):  # partitioned: only its own fleet's data
            assert srv.core.counts["accepted"] == len(sc.observations), fleet
            assert srv.core.robots == set(robots_of(sc.observations)), fleet
        for ep in (ep_a, ep_b):
            asker = open_session(SessionOptions(mode="client", connect=(ep,)))
            try:
                got = wait_until(lambda: _sees_all(asker, fleets), 10.0)
                seen = site_estimates(asker)
            finally:
                asker.close()
            assert got, (ep, {f: sorted(r) for f, r in seen.items()})
            for srv in servers:  # what the query returns is each server's own latest estimate
                fleet = srv.options.fleet
                for robot, est in srv.latest.items():
                    assert np.array_equal(seen[fleet][robot].xyt, est.xyt), (ep, fleet, robot)
    finally:
        for c in clients:
            c.close()
        for s in servers:
            s.stop()
        for r in routers:
            r.terminate()
            r.wait(30)


def _sees_all(session, fleets) -> bool:
    seen = site_estimates(session)
    return all(set(seen.get(f, {})) == set(robots_of(sc.observations)) for f, (_, sc) in fleets.items())
