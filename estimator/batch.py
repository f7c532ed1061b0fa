"""Batch solve of any GTSAM factor graph with Levenberg-Marquardt, plus chordal initialisation.

This is fleetloc's ``batch`` method (docs/architecture.md §5.10: the factors iSAM2 holds, solved by
Levenberg-Marquardt as the reference for the incremental result), and the g2o benchmark solver.

Error convention (GTSAM): ``E(x) = graph.error(x) = 0.5 * sum_k ||r_k(x)||^2_{Sigma_k}``, i.e.
half the sum of squared whitened residuals (dimensionless; chi^2 / 2).

Initialisation (``initial_guess``): LM is a local method. For planar pose graphs GTSAM's LAGO
(linear approximation for graph optimisation: orientations from the cycle basis, then a linear
solve for positions) and for 3D ``InitializePose3`` (chordal relaxation of the rotations, then one
Gauss-Newton step) give an estimate close to the global optimum without any odometry guess.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass

import gtsam
import numpy as np

log = logging.getLogger(__name__)

INIT_METHODS = ("given", "chordal")


@dataclass(frozen=True)
class BatchResult:
    """Outcome of ``solve_batch``: errors are GTSAM's 0.5*chi^2, ``wall_s`` in seconds."""

    values: gtsam.Values
    initial_error: float
    final_error: float
    iterations: int
    wall_s: float


def solve_batch(
    graph: gtsam.NonlinearFactorGraph,
    initial: gtsam.Values,
    max_iterations: int = 100,
    relative_tol: float = 1e-10,
    absolute_tol: float = 1e-10,
    verbose: bool = False,
) -> BatchResult:
    """Minimise ``graph.error`` from ``initial`` with ``gtsam.LevenbergMarquardtOptimizer``.

    Stops when the error decrease is below ``relative_tol`` (relative) or ``absolute_tol``
    (absolute), or after ``max_iterations``. ``wall_s`` times only the optimisation.
    """
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(max_iterations)
    params.setRelativeErrorTol(relative_tol)
    params.setAbsoluteErrorTol(absolute_tol)
    if verbose:
        params.setVerbosityLM("SUMMARY")
    initial_error = graph.error(initial)
    t0 = time.perf_counter()
    optimizer = gtsam.LevenbergMarquardtOptimizer(graph, initial, params)
    values = optimizer.optimize()
    wall = time.perf_counter() - t0
    return BatchResult(values, initial_error, graph.error(values), optimizer.iterations(), wall)


def _covariance_diagonal(factor: gtsam.NonlinearFactor) -> np.ndarray:
    """Variances of a Gaussian factor's noise model: diag(Lambda^-1)."""
    model = factor.noiseModel()
    return np.diag(np.linalg.inv(model.information()))


def _diagonal_pose2_graph(graph: gtsam.NonlinearFactorGraph) -> gtsam.NonlinearFactorGraph:
    """Pose2 between/prior factors of ``graph`` with diagonal noise (LAGO accepts only diagonal models).

    Only used to compute an initial guess; dropping the off-diagonal terms changes the guess, not the
    problem that is then solved.
    """
    out = gtsam.NonlinearFactorGraph()
    has_prior = False
    first_key: int | None = None
    for k in range(graph.size()):
        f = graph.at(k)
        if f is None:
            continue
        if isinstance(f, gtsam.BetweenFactorPose2):
            noise = gtsam.noiseModel.Diagonal.Variances(_covariance_diagonal(f))
            out.add(gtsam.BetweenFactorPose2(f.keys()[0], f.keys()[1], f.measured(), noise))
            first_key = min(f.keys()) if first_key is None else min(first_key, *f.keys())
        elif isinstance(f, gtsam.PriorFactorPose2):
            noise = gtsam.noiseModel.Diagonal.Variances(_covariance_diagonal(f))
            out.add(gtsam.PriorFactorPose2(f.keys()[0], f.prior(), noise))
            has_prior = True
    if not has_prior and first_key is not None:
        out.add(gtsam.PriorFactorPose2(first_key, gtsam.Pose2(), gtsam.noiseModel.Isotropic.Sigma(3, 1e-4)))
    return out


def chordal_initial(graph: gtsam.NonlinearFactorGraph, is3d: bool) -> gtsam.Values:
    """Initial guess independent of any odometry: LAGO (2D) or ``InitializePose3`` chordal (3D).

    2D uses the odometric path (i, i+1) as spanning tree when it exists, else a minimum spanning
    tree. The graph must contain only pose factors (Between/Prior Pose2 or Pose3).
    """
    if is3d:
        return gtsam.InitializePose3.initialize(graph)
    diag = _diagonal_pose2_graph(graph)
    try:
        return gtsam.lago.initialize(diag, True)
    except (RuntimeError, IndexError, ValueError) as exc:
        log.info("lago odometric-path initialisation failed (%s); using a spanning tree", exc)
        return gtsam.lago.initialize(diag, False)


def initial_guess(graph: gtsam.NonlinearFactorGraph, given: gtsam.Values, is3d: bool, method: str) -> gtsam.Values:
    """``method`` in INIT_METHODS: "given" returns ``given``; "chordal" calls ``chordal_initial``."""
    if method == "given":
        return given
    if method == "chordal":
        return chordal_initial(graph, is3d)
    raise ValueError(f"unknown initialisation {method!r}; expected one of {INIT_METHODS}")
