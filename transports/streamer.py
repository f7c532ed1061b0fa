"""Publishing a recorded or simulated observation stream into a live fleet, paced in (scaled) time.

Each robot id in the stream gets its own RobotClient (its own Zenoh session, as separate robots
would have). An observation stamped t is published when the wall clock has advanced
(t - t_start) / speed since the start; ground truth, when given, is published on the robots' truth
topics at `truth_hz` (the server logs it so a run can be scored later; it is never fused).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass


from fleetloc.estimator.types import Trajectory
from fleetloc.factors import Observation
from fleetloc.transports.client import RobotClient


@dataclass(frozen=True)
class StreamResult:
    """How many observations were published, over how long [s] of wall time."""

    published: int
    wall_s: float


def truth_events(truth: dict[str, Trajectory], hz: float) -> list[tuple[int, str, tuple[float, float, float]]]:
    """(stamp_ns, robot, xyt) samples of each truth trajectory at about `hz`, stamp-sorted."""
    out = []
    for robot, tr in truth.items():
        if len(tr) == 0:
            continue
        step = max(1, int(round(len(tr) / max(1.0, (tr.stamps_ns[-1] - tr.stamps_ns[0]) * 1e-9 * hz))))
        for i in range(0, len(tr), step):
            out.append((int(tr.stamps_ns[i]), robot, tuple(float(v) for v in tr.xyt[i])))
    out.sort(key=lambda e: e[0])
    return out


def stream(observations: list[Observation], clients: dict[str, RobotClient], *, speed: float = 1.0,
           truth: dict[str, Trajectory] | None = None, truth_hz: float = 20.0,
           progress: Callable[[Iterable, str, int], Iterable] | None = None,
           t0_wall_ns: int | None = None,
           on_publish: Callable[[Observation, int], None] | None = None) -> StreamResult:
    """Publish `observations` (stamp-sorted) through `clients[obs.robot]`; returns what was sent.

    t0_wall_ns: the wall-clock time (time.time_ns) at which the first stamp is due (several
                publisher processes pace one stream together); default: now
    on_publish: called with each published observation (with its seq) and the wall time [ns] of its put
    """
    if not observations:
        return StreamResult(0, 0.0)
    t_data0 = observations[0].stamp_ns
    truths = truth_events(truth, truth_hz) if truth else []
    ti = 0
    wall0 = time.perf_counter() + (0.0 if t0_wall_ns is None else (t0_wall_ns - time.time_ns()) * 1e-9)
    n = 0
    items: Iterable = observations
    if progress is not None:
        items = progress(items, "publish", len(observations))
    for obs in items:
        due = (obs.stamp_ns - t_data0) * 1e-9 / speed
        wait = due - (time.perf_counter() - wall0)
        if wait > 0:
            time.sleep(wait)
        while ti < len(truths) and truths[ti][0] <= obs.stamp_ns:
            stamp, robot, xyt = truths[ti]
            if robot in clients:
                clients[robot].publish_truth(stamp, xyt)
            ti += 1
        sent = clients[obs.robot].publish(obs)
        if on_publish is not None:
            on_publish(sent, time.time_ns())
        n += 1
    return StreamResult(n, time.perf_counter() - wall0)


def robots_of(observations: list[Observation]) -> list[str]:
    return sorted({o.robot for o in observations})


