"""Benchmark: does the batch LM solve of standard g2o pose graphs reach the optimum?

``python -m fleetloc.tools.bench_batch [--datasets manhattan intel ...] [--init given chordal]
[--json OUT] [--data-dir DIR] [--tol 1e-3]``

For each dataset and initialisation ("given": the file's VERTEX lines, or chained odometry when the
file has none; "chordal": LAGO / InitializePose3) we run ``solve_batch`` and compare its final
error E (GTSAM's 0.5 * sum of squared whitened residuals) with a reference optimum:

* ``gt``: LM started from the ground truth (M3500: the iSAM noise-free poses), when there is one;
* ``resolve``: LM restarted from the best solution with tight tolerances (1e-15, 500 iterations);
  if it moves the error by less than ``tol``, the solution is a stationary point of E.

The reference is the smallest of these; ``rel = (E - E_ref) / E_ref`` must be <= ``tol``.

Global optimality cross-check with SE-Sync's certified optimum f* (IJRR 2019, Tables 1-2):
SE-Sync minimises ``f = sum kappa ||R_j - R_i R_ij||_F^2 + tau ||t_j - t_i - R_i t_ij||^2`` with
(2D) ``kappa = I_33``, ``tau = 2 / tr(I_t^-1)`` (see ``datasets.g2o.sesync_weights``), not E; so
f(our solution) is a little above f*. For 2D we then minimise f itself from our solution
(sparse Levenberg-Marquardt, analytic Jacobian, first pose fixed): if that lands on f* (within tol), our
solution lies in the basin of the global optimum.
Exit status 1 if any batch solve misses its reference by more than ``tol``.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gtsam
import numpy as np
from scipy.sparse import coo_matrix, diags
from scipy.sparse.linalg import spsolve

from fleetloc.datasets.g2o import G2oEdge, PoseGraphProblem, load_g2o, load_isam_groundtruth, sesync_objective, sesync_weights
from fleetloc.estimator.batch import INIT_METHODS, initial_guess, solve_batch
from fleetloc.tools.commands import DATA_DEFAULT_HELP, DataDefault, data_default

REPO_ROOT = Path(__file__).resolve().parents[1]
SESYNC = DataDefault("posegraph_sesync", "the SE-Sync pose-graph benchmarks",
                     "data/ of github.com/david-m-rosen/SE-Sync", "a .g2o file of your own (fleetloc replay FILE.g2o)")
M3500_GT = "posegraph_isam_groundtruth/manhattanOlson3500_groundtruth.txt"


@dataclass(frozen=True)
class Spec:
    """A benchmark dataset: g2o path (relative to the data dir), optional ground truth, SE-Sync f*."""

    g2o: str
    groundtruth: str | None = None
    fstar: float | None = None


DATASETS: dict[str, Spec] = {
    "manhattan": Spec("posegraph_sesync/manhattan.g2o", M3500_GT, 6.432e3),
    "manhattanOlson3500": Spec("posegraph_isam_groundtruth/manhattanOlson3500.g2o", M3500_GT),
    "intel": Spec("posegraph_sesync/intel.g2o", None, 5.235e1),
    "CSAIL": Spec("posegraph_sesync/CSAIL.g2o", None, 3.170e1),
    "city10000": Spec("posegraph_sesync/city10000.g2o", None, 6.386e2),
    "city10000_isam": Spec("posegraph_isam_groundtruth/city10000.g2o", "posegraph_isam_groundtruth/city10000_groundtruth.txt"),
    "MIT": Spec("posegraph_sesync/MIT.g2o"),
    "ais2klinik": Spec("posegraph_sesync/ais2klinik.g2o", None, 1.885e2),
    "sphere2500": Spec("posegraph_sesync/sphere2500.g2o", None, 1.687e3),
    "torus3D": Spec("posegraph_sesync/torus3D.g2o", None, 2.423e4),
    "parking-garage": Spec("posegraph_sesync/parking-garage.g2o", None, 1.263e0),
}
DEFAULT_DATASETS = ("manhattan", "manhattanOlson3500", "intel")


def _rot2(theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return np.cos(theta), np.sin(theta)


def refine_sesync_2d(edges: list[G2oEdge], values: gtsam.Values, gauge: int) -> float:
    """Minimise SE-Sync's 2D objective f from ``values`` (pose ``gauge`` fixed); return the minimum f.

    Residuals per edge (their squares sum to f exactly; ||R(a) - R(b)||_F^2 = 2((ca-cb)^2+(sa-sb)^2)):
    ``sqrt(2 kappa) (cos a - cos b), sqrt(2 kappa) (sin a - sin b)`` with ``a = th_j``,
    ``b = th_i + th_ij``, and ``sqrt(tau) (t_j - t_i - R(th_i) t_ij)``.
    """
    ids = sorted(values.keys())
    col = {k: n for n, k in enumerate(ids)}
    n, m = len(ids), len(edges)
    i = np.array([col[e.i] for e in edges])
    j = np.array([col[e.j] for e in edges])
    zth = np.array([e.measured.theta() for e in edges])
    zt = np.array([[e.measured.x(), e.measured.y()] for e in edges])
    w = np.array([sesync_weights(e.information, False) for e in edges])
    sk, st = np.sqrt(2.0 * w[:, 0]), np.sqrt(w[:, 1])
    x0 = np.array([[values.atPose2(k).theta(), values.atPose2(k).x(), values.atPose2(k).y()] for k in ids])
    free = np.ones((n, 3), dtype=bool)
    free[col[gauge]] = False
    fixed = x0.copy()

    def unpack(v: np.ndarray) -> np.ndarray:
        x = fixed.copy()
        x[free] = v
        return x

    def residuals(v: np.ndarray) -> np.ndarray:
        x = unpack(v)
        ca, sa = _rot2(x[j, 0])
        cb, sb = _rot2(x[i, 0] + zth)
        ci, si = _rot2(x[i, 0])
        rt = np.stack([ci * zt[:, 0] - si * zt[:, 1], si * zt[:, 0] + ci * zt[:, 1]], axis=1)
        dt = x[j, 1:] - x[i, 1:] - rt
        return np.concatenate([sk * (ca - cb), sk * (sa - sb), st * dt[:, 0], st * dt[:, 1]])

    free_index = -np.ones((n, 3), dtype=int)
    free_index[free] = np.arange(int(free.sum()))

    def jacobian(v: np.ndarray) -> Any:
        x = unpack(v)
        ca, sa = _rot2(x[j, 0])
        cb, sb = _rot2(x[i, 0] + zth)
        ci, si = _rot2(x[i, 0])
        # d(R(th) t)/dth = (-s tx - c ty, c tx - s ty)
        drt = np.stack([-si * zt[:, 0] - ci * zt[:, 1], ci * zt[:, 0] - si * zt[:, 1]], axis=1)
        e = np.arange(m)
        blocks = [  # (residual row, pose index, component, value)
            (e, j, 0, -sk * sa), (e, i, 0, sk * sb),
            (e + m, j, 0, sk * ca), (e + m, i, 0, -sk * cb),
            (e + 2 * m, j, 1, st), (e + 2 * m, i, 1, -st), (e + 2 * m, i, 0, -st * drt[:, 0]),
            (e + 3 * m, j, 2, st), (e + 3 * m, i, 2, -st), (e + 3 * m, i, 0, -st * drt[:, 1]),
        ]
        rows, cols, vals = [], [], []
        for r, p, c, val in blocks:
            cidx = free_index[p, c]
            keep = cidx >= 0
            rows.append(r[keep]), cols.append(cidx[keep]), vals.append(np.broadcast_to(val, r.shape)[keep])
        return coo_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(4 * m, int(free.sum()))).tocsr()

    return _levenberg_marquardt(residuals, jacobian, x0[free])


def _levenberg_marquardt(residuals: Any, jacobian: Any, v: np.ndarray, max_iterations: int = 100, rtol: float = 1e-13) -> float:
    """Minimise ``sum r(v)^2`` by LM with sparse direct solves (``(J'J + lam diag J'J) dv = -J'r``); the minimum."""
    r = residuals(v)
    f, lam = float(r @ r), 1e-6
    for _ in range(max_iterations):
        jac = jacobian(v)
        hess, grad = (jac.T @ jac).tocsc(), jac.T @ r
        while lam < 1e12:
            dv = spsolve(hess + lam * diags(hess.diagonal()), -grad)
            r_new = residuals(v + dv)
            f_new = float(r_new @ r_new)
            if f_new < f:
                break
            lam *= 10.0
        else:
            return f
        v, r, decrease, f = v + dv, r_new, f - f_new, f_new
        lam = max(lam / 10.0, 1e-12)
        if decrease <= rtol * f:
            break
    return f


def _reference(problem: PoseGraphProblem, best: gtsam.Values, gt: gtsam.Values | None) -> dict[str, Any]:
    refs: dict[str, Any] = {}
    tight = dict(max_iterations=500, relative_tol=1e-15, absolute_tol=1e-15)
    if gt is not None:
        r = solve_batch(problem.graph, gt, **tight)
        refs["gt"] = {"initial_error": r.initial_error, "final_error": r.final_error, "iterations": r.iterations, "values": r.values}
    r = solve_batch(problem.graph, best, **tight)
    refs["resolve"] = {"initial_error": r.initial_error, "final_error": r.final_error, "iterations": r.iterations, "values": r.values}
    return refs


def bench_dataset(name: str, spec: Spec, data_dir: Path, inits: tuple[str, ...], tol: float) -> dict[str, Any]:
    """Solve one dataset from each initialisation, compute references and the SE-Sync cross-check."""
    t0 = time.perf_counter()
    problem = load_g2o(data_dir / spec.g2o)
    load_s = time.perf_counter() - t0
    gt = load_isam_groundtruth(data_dir / spec.groundtruth) if spec.groundtruth else None
    if gt is not None and set(gt.keys()) != set(problem.initial.keys()):
        raise ValueError(f"{name}: ground truth poses do not match the graph's")
    runs: dict[str, Any] = {}
    for init in inits:
        t1 = time.perf_counter()
        guess = initial_guess(problem.graph, problem.initial, problem.is3d, init)
        init_s = time.perf_counter() - t1
        res = solve_batch(problem.graph, guess)
        runs[init] = {"result": res, "init_s": init_s}
    best_init = min(runs, key=lambda k: runs[k]["result"].final_error)
    refs = _reference(problem, runs[best_init]["result"].values, gt)
    ref_kind = min(refs, key=lambda k: refs[k]["final_error"])
    ref_error = refs[ref_kind]["final_error"]
    out: dict[str, Any] = {
        "dataset": name, "source": problem.source, "is3d": problem.is3d, "poses": problem.n_poses,
        "edges": problem.n_edges, "issues": len(problem.issues), "init_kind": problem.init_kind, "load_s": load_s,
        "reference": {k: {kk: vv for kk, vv in v.items() if kk != "values"} for k, v in refs.items()},
        "reference_kind": ref_kind, "reference_error": ref_error, "runs": {},
    }
    if gt is not None:
        out["groundtruth_error"] = problem.graph.error(gt)
    for init, run in runs.items():
        res = run["result"]
        rel = (res.final_error - ref_error) / ref_error
        row = {"initial_error": res.initial_error, "final_error": res.final_error, "iterations": res.iterations,
               "solve_s": res.wall_s, "init_s": run["init_s"], "wall_s": res.wall_s + run["init_s"],
               "rel_diff": rel, "reaches_reference": bool(rel <= tol)}
        if spec.fstar is not None:
            f = sesync_objective(problem.edges, res.values, problem.is3d)
            row["sesync_f"], row["sesync_f_rel"] = f, (f - spec.fstar) / spec.fstar
            if not problem.is3d:
                fr = refine_sesync_2d(problem.edges, res.values, problem.gauge_key)
                row["sesync_f_refined"], row["sesync_f_refined_rel"] = fr, (fr - spec.fstar) / spec.fstar
        out["runs"][init] = row
    if spec.fstar is not None:
        out["fstar"] = spec.fstar
    return out


def _fmt(v: Any, spec: str) -> str:
    """``v`` formatted with ``spec`` ("W.Pg"), or a right-aligned "-" of width W when missing."""
    return "-".rjust(int(spec.split(".")[0])) if v is None else format(v, spec)


def print_table(results: list[dict[str, Any]]) -> None:
    """One row per (dataset, init): E are GTSAM 0.5*chi^2 (rel vs min(E_from_gt, E_resolve)); f are SE-Sync's."""
    head = (f"{'dataset':19s} {'init':7s} {'poses':>5s} {'edges':>5s} {'E_init':>10s} {'E_final':>11s} {'E_from_gt':>11s} "
            f"{'E_resolve':>11s} {'rel':>9s} {'it':>3s} {'wall_s':>6s}  {'f(ours)':>9s} {'f_refined':>9s} {'f*':>8s} "
            f"{'f_ref/f*-1':>10s}")
    print(head)
    print("-" * len(head))
    for r in results:
        for init, row in r["runs"].items():
            print(f"{r['dataset']:19s} {init:7s} {r['poses']:5d} {r['edges']:5d} {row['initial_error']:10.4g} "
                  f"{row['final_error']:11.6g} {_fmt(r['reference'].get('gt', {}).get('final_error'), '11.6g')} "
                  f"{r['reference']['resolve']['final_error']:11.6g} {row['rel_diff']:9.2e} "
                  f"{row['iterations']:3d} {row['wall_s']:6.2f}  {_fmt(row.get('sesync_f'), '9.5g')} "
                  f"{_fmt(row.get('sesync_f_refined'), '9.5g')} {_fmt(r.get('fstar'), '8.4g')} "
                  f"{_fmt(row.get('sesync_f_refined_rel'), '10.2e')}")


def build_parser(p: argparse.ArgumentParser | None = None) -> argparse.ArgumentParser:
    from fleetloc.tools.commands import Parser, positive_float

    p = p or Parser(prog="python -m fleetloc.tools.bench_batch", description=__doc__,
                    formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--datasets", nargs="+", default=list(DEFAULT_DATASETS), choices=sorted(DATASETS), metavar="NAME",
                   help=f"g2o pose graphs to solve, of {', '.join(sorted(DATASETS))} "
                        f"(default: {' '.join(DEFAULT_DATASETS)})")
    p.add_argument("--init", nargs="+", default=list(INIT_METHODS), choices=INIT_METHODS,
                   help=f"initial guesses to start LM from (default: {' '.join(INIT_METHODS)})")
    p.add_argument("--data-dir", type=Path, default=None,
                   help="folder holding posegraph_sesync/ and posegraph_isam_groundtruth/ (default: the data "
                        f"folder, {DATA_DEFAULT_HELP})")
    p.add_argument("--tol", type=positive_float, default=1e-3,
                   help="relative tolerance on the final error (default 1e-3 = 0.1%%)")
    p.add_argument("--json", type=Path, default=None, help="also write the results as JSON here")
    return p


def run(args: argparse.Namespace) -> int:
    from fleetloc.tools.commands import check_writable_file

    if args.json:
        check_writable_file("--json", args.json)
    data_dir = args.data_dir or Path(data_default(SESYNC)).parent
    results = [bench_dataset(n, DATASETS[n], data_dir, tuple(args.init), args.tol) for n in args.datasets]
    print_table(results)
    failed = [f"{r['dataset']}/{i}" for r in results for i, row in r["runs"].items() if not row["reaches_reference"]]
    if failed:
        print(f"\nMISSED the reference (tol {args.tol:.1%}): {', '.join(failed)}")
    else:
        print(f"\nall batch solves reach the reference within {args.tol:.1%}")
    if args.json:
        args.json.write_text(json.dumps({"tol": args.tol, "results": results}, indent=2))
    return 1 if failed else 0


def register(subparsers) -> None:
    from fleetloc.tools.commands import add_command

    add_command(subparsers, "batch", "batch LM on g2o pose graphs vs the optimum (and SE-Sync's certified f*)",
                __doc__, build_parser, run)


def main(argv: list[str] | None = None) -> int:
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    return run(build_parser().parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
