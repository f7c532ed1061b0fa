"""Replay a g2o pose graph through fleetloc's solvers: batch LM and incremental iSAM2.

``batch``: all factors at once, ``solve_batch`` from an initial guess (default ``"chordal"``:
LAGO for 2D / chordal InitializePose3 for 3D, see ``estimator.batch``; ``"given"`` uses the file's
VERTEX lines or the chained odometry). Measured (tools/bench_batch.py): on intel and both M3500
copies both guesses reach the same optimum; on torus3D only the chordal guess does (given: 29950
after 100 iterations vs 12118), on ais2klinik the given guess needs > 100 iterations; hence chordal
is the default. On MIT both stop at 385.1 while iSAM2 reaches 20.68 (LM from it: 20.60), so LM
there ends in a local minimum from either guess.

``isam2``: poses in ascending id order; for pose k, one ``ISAM2.update`` with every edge (i, j)
whose later end is k (so both ends are known), the gauge prior with the first pose, and the new
value ``x_k = x_{k-1} * z_{k-1,k}`` composed onto iSAM2's *current* estimate of x_{k-1} (or,
without that edge, onto any earlier pose it has an edge to). After the last pose a few extra
``update()`` calls let relinearisation settle. Works for Pose2 and Pose3 (tests cover 2D).

Errors are GTSAM's ``graph.error`` (0.5 * sum of squared whitened residuals) of the full graph.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any, Sequence

import gtsam

from fleetloc.datasets.g2o import MAX_LOGGED, G2oEdge, PoseGraphProblem, load_g2o
from fleetloc.estimator.batch import initial_guess, solve_batch

METHODS = ("batch", "isam2")


def _isam2_params(relinearize_threshold: float, relinearize_skip: int, factorization: str) -> gtsam.ISAM2Params:
    params = gtsam.ISAM2Params()
    params.setRelinearizeThreshold(relinearize_threshold)
    params.relinearizeSkip = relinearize_skip
    params.setFactorization(factorization)
    return params


def _guess(k: int, edges_into_k: list[G2oEdge], estimate_of: Any, identity: Any) -> Any:
    """Initial value of pose k from the odometry edge (k-1, k), else any edge to an earlier pose."""
    best = None
    for e in edges_into_k:
        other = e.i if e.j == k else e.j
        z = e.measured if e.j == k else e.measured.inverse()
        if other == k - 1:
            return estimate_of(other).compose(z)
        if best is None:
            best = (other, z)
    if best is None:
        return identity
    return estimate_of(best[0]).compose(best[1])


def solve_isam2(
    problem: PoseGraphProblem, relinearize_threshold: float = 0.01, relinearize_skip: int = 1, final_updates: int = 3
) -> dict[str, Any]:
    """Incremental solve (see module docstring). Returns values, final_error, wall_s, updates, factorization.

    Cholesky first; if iSAM2 reports an indeterminate system (SE-Sync's manhattan.g2o does, near
    pose 695, whose loop closures have condition numbers ~1e4), the whole replay is restarted with
    QR (a failed update leaves its factors inside iSAM2, so it cannot simply be retried).
    ``relinearize_threshold`` is on the tangent-space delta (rad / m).
    """
    try:
        return _replay_isam2(problem, relinearize_threshold, relinearize_skip, final_updates, "CHOLESKY")
    except RuntimeError as exc:
        out = _replay_isam2(problem, relinearize_threshold, relinearize_skip, final_updates, "QR")
        out["cholesky_failure"] = " ".join(str(exc).split())[:120]
        return out


def _replay_isam2(
    problem: PoseGraphProblem, relinearize_threshold: float, relinearize_skip: int, final_updates: int, factorization: str
) -> dict[str, Any]:
    is3d = problem.is3d
    identity = gtsam.Pose3() if is3d else gtsam.Pose2()
    ids = sorted(problem.initial.keys())
    rank = {k: n for n, k in enumerate(ids)}
    # problem.graph holds the edges' factors in edge order, then the gauge prior (build_graph)
    by_later: dict[int, list[tuple[int, G2oEdge]]] = {}
    for n, e in enumerate(problem.edges):
        later = e.i if rank[e.i] > rank[e.j] else e.j
        by_later.setdefault(later, []).append((n, e))
    prior_index = len(problem.edges)

    isam = gtsam.ISAM2(_isam2_params(relinearize_threshold, relinearize_skip, factorization))
    t0 = time.perf_counter()
    estimate_pose = isam.calculateEstimatePose3 if is3d else isam.calculateEstimatePose2
    updates = 0
    for k in ids:
        factors = gtsam.NonlinearFactorGraph()
        values = gtsam.Values()
        mine = by_later.get(k, [])
        for n, _ in mine:
            factors.add(problem.graph.at(n))
        if k == problem.gauge_key:
            factors.add(problem.graph.at(prior_index))
            values.insert(k, problem.initial.atPose3(k) if is3d else problem.initial.atPose2(k))
        else:
            values.insert(k, _guess(k, [e for _, e in mine], estimate_pose, identity))
        isam.update(factors, values)
        updates += 1
    for _ in range(final_updates):
        isam.update()
        updates += 1
    estimate = isam.calculateEstimate()
    wall = time.perf_counter() - t0
    return {
        "values": estimate,
        "final_error": problem.graph.error(estimate),
        "wall_s": wall,
        "updates": updates,
        "factorization": factorization,
    }


def replay_g2o(
    path: str | Path, methods: Sequence[str] = METHODS, init: str = "chordal", max_iterations: int = 100
) -> dict[str, Any]:
    """Solve the g2o file at ``path`` with each of ``methods``; JSON-friendly summary.

    Returns ``{"source", "is3d", "n_poses", "n_edges", "n_issues", "issues" (the first
    datasets.g2o.MAX_LOGGED of them: "file:line: why"), "init_kind", "initial_error",
    <method>: {"final_error", "wall_s", ["iterations", "init", "init_error", "init_s"] (batch) or
    ["updates"] (isam2)}}``; errors as GTSAM ``graph.error``, times in seconds.
    """
    unknown = set(methods) - set(METHODS)
    if unknown:
        raise ValueError(f"unknown methods {sorted(unknown)}; expected a subset of {METHODS}")
    problem = load_g2o(path)
    out: dict[str, Any] = {
        "source": problem.source,
        "is3d": problem.is3d,
        "n_poses": problem.n_poses,
        "n_edges": problem.n_edges,
        "n_issues": len(problem.issues),
        "issues": problem.issues[:MAX_LOGGED],
        "init_kind": problem.init_kind,
        "initial_error": problem.graph.error(problem.initial),
    }
    if "batch" in methods:
        t0 = time.perf_counter()
        guess = initial_guess(problem.graph, problem.initial, problem.is3d, init)
        init_s = time.perf_counter() - t0
        res = solve_batch(problem.graph, guess, max_iterations=max_iterations)
        out["batch"] = {
            "final_error": res.final_error,
            "wall_s": res.wall_s + init_s,
            "iterations": res.iterations,
            "init": init,
            "init_error": res.initial_error,
            "init_s": init_s,
        }
    if "isam2" in methods:
        res2 = solve_isam2(problem)
        out["isam2"] = {k: v for k, v in res2.items() if k != "values"}
    return out
