"""Shared helpers of the live-service tests: a real server on a free loopback port and a small team."""

from __future__ import annotations

import math
import time

import numpy as np

from fleetloc.datasets.sim_team import simulate_team
from fleetloc.estimator.shared_graph import GraphConfig
from fleetloc.transports.client import RobotClient
from fleetloc.transports.server import FleetServer, ServerOptions
from fleetloc.transports.zenoh_session import SessionOptions, on_free_port

FLEET = "t"


def scene(n: int = 3, duration_s: float = 12.0, seed: int = 1):
    return simulate_team(n, duration_s, seed=seed, start_ns=time.time_ns() - int((duration_s + 5) * 1e9))


#: the live tests stream at 50x real time (a 3-robot team is ~1,300 obs/s per robot then), past the
#: per-robot and fleet budgets a real fleet never reaches: off unless a test sets them
#: (tests/transports/test_live_flood.py does; the budget's maths: tests/transports/test_budget.py)
NO_BUDGET = {"robot_rate_hz": math.inf, "robot_bytes_per_s": math.inf, "fleet_rate_hz": math.inf}


def server(log_dir, sc, endpoint: str | None = None, graph: dict | None = None, **kw) -> FleetServer:
    cfg = GraphConfig(reference_robot="r0", reference_pose=sc.initial_poses["r0"], **(graph or {}))
    kw = {**NO_BUDGET, **kw}

    def build(ep: str) -> FleetServer:
        return FleetServer(ServerOptions(fleet=FLEET, session=SessionOptions(listen=(ep,)), graph=cfg,
                                         log_dir=str(log_dir) if log_dir else None, **kw)).start()

    return build(endpoint) if endpoint else on_free_port(build)


def endpoint_of(srv: FleetServer) -> str:
    return srv.options.session.listen[0]


def clients(endpoint: str, robots, **kw) -> dict[str, RobotClient]:
    return {r: RobotClient(FLEET, r, connect=(endpoint,), open_retry_s=10.0, **kw) for r in robots}


def wait_until(cond, timeout_s: float = 10.0, every_s: float = 0.02) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(every_s)
    return cond()


def final_xyt(core, robots) -> dict[str, np.ndarray]:
    return {r: np.array(core.estimate(r, with_cov=False).xyt) for r in robots}
