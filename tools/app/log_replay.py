"""Re-estimating a fleetloc server log: `load_log_run` reads it (transports.log_source: the session
replayed through FusionCore exactly as the server applied it, "isam2" being the estimates the
server published), `replay_log_run` runs the other methods on the same observations in stamp order,
given the true start poses from the logged ground truth, and scores every method at the same stamps."""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class LoadedLog:
    """A server log read and re-run: `run` (transports.log_source.load_log's), `live` its isam2
    result (the server's own estimates) and `wall_s` what re-running its FusionCore took."""

    path: str
    run: object
    live: object
    wall_s: float


@dataclass(frozen=True)
class LogReplay:
    """Every method on a LoadedLog: `results` (isam2 first when asked for), `metrics` per method at
    `stamps` (those the server published estimates at, else the eval_hz grid), empty without
    truth; `baselines_skipped`: other methods were asked for but not every robot has truth."""

    loaded: LoadedLog
    results: tuple
    metrics: dict[str, dict]
    stamps: np.ndarray
    baselines_skipped: bool


def load_log_run(path: str, session: int | None = None) -> LoadedLog:
    """Read the log at `path` (its session `session`, default the last) and re-run it."""
    from fleetloc.estimator.types import MethodResult
    from fleetloc.transports.log_source import load_log

    t0 = time.perf_counter()
    run = load_log(path, session=session)
    wall = time.perf_counter() - t0
    live = MethodResult("isam2", run.live, wall, {"path": "FusionCore over the write-ahead log (= live)",
                                                  **run.stats, **_links(run)})
    return LoadedLog(path, run, live, wall)


def replay_log_run(loaded: LoadedLog, methods: tuple[str, ...], eval_hz: float = 1.0, progress=None) -> LogReplay:
    """The methods of `methods` on the log's observations (isam2: the server's own run), scored
    against the logged truth; `progress`: a tools.progress bar factory or None."""
    from fleetloc.estimator.metrics import evaluate
    from fleetloc.estimator.replay import ReplayOptions, eval_stamps, replay

    run = loaded.run
    results = [loaded.live] if "isam2" in methods else []
    others = tuple(m for m in methods if m != "isam2")
    robots = sorted(run.core.robots)
    have_truth = bool(run.truth) and all(r in run.initial_poses for r in robots)
    # every method is scored at the same stamps: those the server published estimates at (its steps),
    # or, with no live estimate in the log, the eval_hz grid
    published = [t.stamps_ns for t in run.live.values() if len(t)]
    stamps = np.unique(np.concatenate(published)) if published else eval_stamps(run.start_ns, run.end_ns, eval_hz)
    if others and have_truth:
        run.initial_poses = {r: run.initial_poses[r] for r in robots}
        results += replay(run, ReplayOptions(methods=others, eval_hz=eval_hz, progress=progress, stamps_ns=stamps))
    metrics = ({res.name: evaluate(res.trajectories, run.truth, eval_stamps_ns=stamps) for res in results}
               if run.truth else {})
    return LogReplay(loaded, tuple(results), metrics, stamps, bool(others) and not have_truth)


def _links(run) -> dict:
    """The live graph's links to the reference frame (estimator.links), as its info's `links`."""
    if run.core.graph is None:
        return {}
    from fleetloc.estimator.links import graph_links

    return {"links": graph_links(run.core.graph)}


def links_start_ns(run) -> int:
    """Link times count from the reference robot's first node, as `fleetloc serve` says them (the log's
    first observation is an odometry interval's end, later than that node)."""
    graph = run.core.graph
    if graph is None:
        return run.start_ns
    return getattr(graph.links().get(graph.config.reference_robot), "origin_ns", run.start_ns)
