"""The shared graph as replay methods: `isam2` (online) and `batch` (Levenberg–Marquardt).

isam2: every observation goes to SharedGraph.process; at each evaluation stamp the graph makes one
iSAM2 update for everything since the previous one and is asked for each robot's pose with its
marginal covariance — exactly what a live user would have had at that moment.

batch: the same factors (every factor the isam2 pass left in iSAM2) and the initial guesses as they
entered iSAM2, solved offline by Levenberg–Marquardt; a robot's pose at a stamp is its last node
before it composed with the odometry after the node.
"""

from __future__ import annotations

import time

import gtsam
import numpy as np

from fleetloc.estimator.batch import solve_batch
from fleetloc.estimator.links import graph_links
from fleetloc.estimator.shared_graph import GraphConfig, SharedGraph
from fleetloc.estimator.types import PoseEstimate, Trajectory
from fleetloc.factors import Observation


class Isam2Method:
    """Online iSAM2 estimate through SharedGraph (implements estimator.types.Estimator)."""

    name = "isam2"

    def __init__(self, config: GraphConfig, with_cov: bool = True) -> None:
        self.graph = SharedGraph(config)
        self.with_cov = with_cov
        self._dirty = False

    def process(self, obs: Observation) -> None:
        self.graph.process(obs)
        self._dirty = True

    def estimate(self, robot: str, stamp_ns: int) -> PoseEstimate | None:
        if self._dirty:
            self.graph.flush()
            self._dirty = False
        return self.graph.estimate(robot, stamp_ns, with_cov=self.with_cov)

    def finish(self) -> None:
        self.graph.flush()
        self.graph.refine(2)  # so the final smoothed estimate is converged (used by `batch` too)

    @property
    def info(self) -> dict:
        return {"graph_stats": dict(self.graph.stats), "linked": sorted(self.graph.linked),
                "odometry": {r: {"gaps": t.gaps, "overlaps_refused": t.overlaps} for r, t in sorted(self.graph.tracks.items())},
                "links": graph_links(self.graph),
                "refusals": [r.line() for r in self.graph.faults.refusals] if self.graph.faults else [],
                "clock_offsets_s": dict(self.graph.faults.clocks.found) if self.graph.faults and self.graph.faults.clocks else {}}


def solve_batch_trajectories(graph: SharedGraph, eval_stamps: np.ndarray, robots: list[str],
                             max_iterations: int = 100,
                             start: gtsam.Values | None = None) -> tuple[dict[str, Trajectory], dict]:
    """LM over the graph's factors from its recorded initial guesses (or `start`); poses at the stamps."""
    t0 = time.perf_counter()
    factors = graph.factor_graph()
    initial = gtsam.Values(graph.initial if start is None else start)
    solved = solve_batch(factors, initial, max_iterations, relative_tol=1e-8, absolute_tol=1e-8)
    values = solved.values
    solve_s = time.perf_counter() - t0
    marginals, degenerate = _marginals(factors, values)
    trajs: dict[str, Trajectory] = {}
    failed = 0
    cov_cache: dict[int, np.ndarray] = {}

    def node_cov(key: int) -> np.ndarray:
        nonlocal failed
        if key not in cov_cache:
            try:
                cov_cache[key] = marginals.marginalCovariance(key)
            except RuntimeError:  # a near-indeterminate clique (seen with down-weighted outliers)
                cov_cache[key] = np.full((3, 3), np.nan)  # NEES skips non-finite covariances
                failed += 1
        return cov_cache[key]

    for robot in robots:
        if robot not in graph.linked or robot not in graph.tracks:
            continue
        estimates = [e for e in (graph.solution_at(robot, int(t), values, node_cov if marginals is not None else None)
                                 for t in eval_stamps) if e is not None]
        covs = [e.cov for e in estimates if e.cov is not None]
        trajs[robot] = Trajectory(np.array([e.stamp_ns for e in estimates], dtype=np.int64),
                                  np.array([e.xyt for e in estimates]).reshape(-1, 3),
                                  np.array(covs) if marginals is not None and covs else None)
    info = {"initial_error": solved.initial_error, "final_error": solved.final_error,
            "iterations": solved.iterations, "converged": solved.iterations < max_iterations,
            "solve_s": solve_s, "factors": factors.size(),
            "marginal_failures": failed if marginals is not None else "all",
            "marginal_degenerate_factors_left_out": degenerate}
    return trajs, info


#: a bearing-range factor whose two ends the solution puts closer than this [m] is left out of the
#: marginals when Cholesky refuses the full system (see _marginals)
MIN_MARGINAL_RANGE_M = 0.05


def _marginals(factors: gtsam.NonlinearFactorGraph, values: gtsam.Values) -> tuple[gtsam.Marginals | None, int]:
    """gtsam.Marginals at the solution, and how many degenerate factors it had to leave out.

    With down-weighted outliers an LM optimum can put a robot on top of its observer (seen on MRCLAM
    relative with 10% outliers: 12 um apart under a misassociated bearing-range). The bearing's
    Jacobian there is ~1/r = 1e5 and Cholesky refuses the whole system. The bearing of a robot at zero
    range is undefined (real robots are 0.2 m wide), so such factors (ends closer than
    MIN_MARGINAL_RANGE_M) are left out of the marginals, which are then computed from the rest.
    """
    try:
        return gtsam.Marginals(factors, values), 0
    except RuntimeError:
        pass
    kept, dropped = gtsam.NonlinearFactorGraph(), 0
    for i in range(factors.size()):
        f = factors.at(i)
        if isinstance(f, (gtsam.BearingRangeFactor2D, gtsam.BearingRangeFactorPose2)):
            a, b = f.keys()[0], f.keys()[1]
            to_robot = isinstance(f, gtsam.BearingRangeFactorPose2)
            target = values.atPose2(b).translation() if to_robot else values.atPoint2(b)
            if np.linalg.norm(values.atPose2(a).transformTo(np.asarray(target))) < MIN_MARGINAL_RANGE_M:
                dropped += 1
                continue
        kept.add(f)
    try:
        return gtsam.Marginals(kept, values), dropped
    except RuntimeError:
        return None, dropped
