"""Replay: drive every method over the same observation stream and collect online estimates.

A source is anything with `observations` (stamp-sorted), `truth` (robot -> Trajectory),
`initial_poses`, `start_ns`, `end_ns` and, for the graph, `reference_robot` (None: the reference
frame is the landmarks' frame). Methods run one after the other over the whole stream, each timed on
its own. At each evaluation stamp (a regular grid at `eval_hz`) every method is asked for every
robot's pose given only what it had processed up to that stamp.
"""

from __future__ import annotations

import time
from dataclasses import replace
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from fleetloc.estimator.graph_methods import Isam2Method, solve_batch_trajectories
from fleetloc.estimator.shared_graph import GraphConfig
from fleetloc.estimator.types import Estimator, MethodResult, PoseEstimate, Trajectory
from fleetloc.factors import Observation

DEFAULT_METHODS = ("isam2", "batch", "ekf", "deadreckoning")
#: not run by default: isam2 handed every robot's true start pose, as the baselines are (an ablation
#: separating what the method does from what it is told)
EXTRA_METHODS = ("isam2_known_starts", "ekf_body")
METHODS = DEFAULT_METHODS + EXTRA_METHODS


class ReplaySource(Protocol):
    observations: list[Observation]
    truth: dict[str, Trajectory]
    initial_poses: dict[str, tuple[float, float, float]]
    start_ns: int
    end_ns: int
    reference_robot: str | None


@dataclass
class ReplayOptions:
    methods: tuple[str, ...] = DEFAULT_METHODS
    eval_hz: float = 1.0
    graph: GraphConfig | None = None
    progress: Callable[[Iterable, str, int], Iterable] | None = None  # (iterable, label, total) -> iterable
    extra: dict = field(default_factory=dict)
    #: evaluation stamps [ns] instead of the eval_hz grid (a server log: the stamps the server published at)
    stamps_ns: np.ndarray | None = None


def eval_stamps(start_ns: int, end_ns: int, hz: float) -> np.ndarray:
    step = int(round(1e9 / hz))
    return np.arange(start_ns + step, end_ns + 1, step, dtype=np.int64)


def graph_config_for(source: ReplaySource, base: GraphConfig | None = None) -> GraphConfig:
    """The graph's frame setup: the reference robot's given initial pose, or the landmarks' frame."""
    cfg = base or GraphConfig()
    ref = source.reference_robot
    if ref is None:
        return replace(cfg, reference_robot=None)
    return replace(cfg, reference_robot=ref, reference_pose=tuple(source.initial_poses[ref]))


def make_baseline(name: str, source: ReplaySource) -> Estimator:
    """Baselines get every robot's true initial pose (the cooperative-localization convention)."""
    from fleetloc.estimator.baselines.dead_reckoning import DeadReckoning
    from fleetloc.estimator.baselines.ekf_cl import CooperativeEKF

    if name == "ekf":
        return CooperativeEKF(source.initial_poses, error_frame="world")
    if name == "ekf_body":
        ekf = CooperativeEKF(source.initial_poses, error_frame="body")
        ekf.name = name  # its progress bar's label
        return ekf
    if name == "deadreckoning":
        return DeadReckoning(source.initial_poses)
    raise ValueError(f"unknown method {name!r} (known: {', '.join(METHODS)})")


def run_online(method: Estimator, source: ReplaySource, stamps: np.ndarray, robots: list[str],
               progress=None) -> tuple[dict[str, Trajectory], float]:
    """Feed the stream; at each evaluation stamp ask for every robot. Returns (trajectories, wall_s)."""
    per_robot: dict[str, list[PoseEstimate]] = {r: [] for r in robots}
    obs_iter: Iterable = source.observations
    if progress is not None:
        obs_iter = progress(obs_iter, method.name, len(source.observations))
    k, n = 0, len(stamps)
    t0 = time.perf_counter()
    for obs in obs_iter:
        while k < n and obs.stamp_ns > stamps[k]:
            _query(method, robots, int(stamps[k]), per_robot)
            k += 1
        method.process(obs)
    while k < n:
        _query(method, robots, int(stamps[k]), per_robot)
        k += 1
    method.finish()
    wall = time.perf_counter() - t0
    return {r: Trajectory.from_estimates(v) for r, v in per_robot.items()}, wall


def _query(method: Estimator, robots: list[str], t: int, out: dict[str, list[PoseEstimate]]) -> None:
    for r in robots:
        e = method.estimate(r, t)
        if e is not None:
            out[r].append(e)


def replay(source: ReplaySource, options: ReplayOptions) -> list[MethodResult]:
    """Run the requested methods; `batch` reuses the factors the isam2 pass built."""
    robots = sorted(source.initial_poses)
    stamps = (eval_stamps(source.start_ns, source.end_ns, options.eval_hz) if options.stamps_ns is None
              else np.asarray(options.stamps_ns, dtype=np.int64))
    results: list[MethodResult] = []
    isam: Isam2Method | None = None
    isam_wall = 0.0
    for name in options.methods:
        if name in ("isam2", "batch") and isam is None:
            isam = Isam2Method(graph_config_for(source, options.graph))
            trajs, isam_wall = run_online(isam, source, stamps, robots, options.progress)
            if "isam2" in options.methods:
                results.append(MethodResult("isam2", trajs, isam_wall, isam.info))
        if name == "batch":
            trajs, info = solve_batch_trajectories(isam.graph, stamps, robots)
            info["note"] = "factors and initial guesses built by the isam2 pass; wall_s = that pass + LM"
            if isam.graph.config.lag_s is not None:
                info["window_only"] = (f"bounded mode (lag_s={isam.graph.config.lag_s:g}): the smoother's factors, "
                                       "the last lag_s seconds with the marginals of what left them as priors")
            results.append(MethodResult("batch", trajs, isam_wall + info["solve_s"], info))
        elif name == "isam2_known_starts":
            cfg = replace(graph_config_for(source, options.graph),
                          known_starts=tuple(sorted((r, tuple(p)) for r, p in source.initial_poses.items())))
            method = Isam2Method(cfg)
            method.name = name
            trajs, wall = run_online(method, source, stamps, robots, options.progress)
            results.append(MethodResult(name, trajs, wall, method.info))
        elif name not in ("isam2", "batch"):
            method = make_baseline(name, source)
            trajs, wall = run_online(method, source, stamps, robots, options.progress)
            results.append(MethodResult(name, trajs, wall, dict(getattr(method, "stats", {}))))
    order = {n: i for i, n in enumerate(options.methods)}
    return sorted(results, key=lambda r: order[r.name])
