"""Benchmark: isam2 replay speed, side by side with a minimal hand-written gtsam loop.

    fleetloc bench replay SOURCE [--mode landmarks] [--json OUT.json]

1. fleetloc: the full isam2 replay (decode-free: observations already loaded) through SharedGraph,
   online estimate with covariance for every robot at every evaluation stamp, timed.
2. A recording pass captures every iSAM2 call that replay made (each update's new factors, values
   and removals; each latest-node read; each marginal covariance).
3. raw gtsam: a fresh ISAM2 with the same parameters replays exactly those calls in a plain loop
   (factors prebuilt: the strictest baseline — everything fleetloc does around iSAM2 counts as
   overhead), timed.
Runs alternate `repeats` times; the minimum of each is kept. Reported: realtime_factor =
duration_s / fleetloc wall, overhead_vs_raw_gtsam = fleetloc wall / raw wall.
"""

from __future__ import annotations

import time

import gtsam

from fleetloc.estimator.graph_methods import Isam2Method
from fleetloc.estimator.replay import eval_stamps, graph_config_for, run_online


def _raw_loop(calls: list, params: gtsam.ISAM2Params) -> float:
    isam = gtsam.ISAM2(params)
    t0 = time.perf_counter()
    for call in calls:
        if call[0] == "update":
            isam.update(call[1], call[2], call[3])
        elif call[0] == "read":
            isam.calculateEstimatePose2(call[1])
        else:
            isam.marginalCovariance(call[1])
    return time.perf_counter() - t0


def run_bench(source: str, mode: str = "landmarks", repeats: int = 3, eval_hz: float = 1.0) -> dict:
    from fleetloc.tools.cli import load_source

    data = load_source(source, mode)
    robots = sorted(data.initial_poses)
    stamps = eval_stamps(data.start_ns, data.end_ns, eval_hz)
    cfg = graph_config_for(data)
    recorder = Isam2Method(cfg)
    recorder.graph.recorder = calls = []
    run_online(recorder, data, stamps, robots)
    params = recorder.graph.isam.params()
    fleet, raw = [], []
    for _ in range(repeats):
        _, wall = run_online(Isam2Method(cfg), data, stamps, robots)
        fleet.append(wall)
        raw.append(_raw_loop(calls, params))
    updates = sum(c[0] == "update" for c in calls)
    return {"source": str(source), "mode": mode, "duration_s": data.duration_s, "observations": len(data.observations),
            "eval_hz": eval_hz, "isam2_updates": updates, "repeats": repeats,
            "fleetloc_wall_s": min(fleet), "raw_gtsam_wall_s": min(raw),
            "fleetloc_walls_s": fleet, "raw_gtsam_walls_s": raw,
            "realtime_factor": data.duration_s / min(fleet),
            "overhead_vs_raw_gtsam": min(fleet) / min(raw)}
