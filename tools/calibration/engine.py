"""`calibrate(source, mode)`: every noise model identified from the observations alone.

    params, report = calibrate("../shared/data/mrclam/MRCLAM_Dataset6", "landmarks")
    Path("calib.json").write_text(json.dumps(params.to_dict(), indent=1))

The steps (docs/calibration.md): the problem (tools.calibration.sources); a starting point over
growing horizons (initial); the joint robust solve of poses and calibration parameters (solver),
alternated with variance-component estimation of the sigmas (vce) until they settle; for MRCLAM the
camera model's structure (bearing degree, depth range) chosen on the residuals by the rules of the
truth-based identification (datasets.mrclam_camera_fit.camera_model); the time-correlation
inflation from the residuals' autocorrelation (correlation); the standard errors and which
parameters the data determine (significance); and the noise JSON `--noise-params` takes (output).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from fleetloc.tools.calibration.initial import initial_solution
from fleetloc.tools.calibration.noise_state import Sigmas
from fleetloc.tools.calibration.problem import Problem
from fleetloc.tools.calibration.gauss_newton import optimise, schur_solve
from fleetloc.tools.calibration.rows import rows_at
from fleetloc.tools.calibration.solver import Evaluator, Solution
from fleetloc.tools.calibration import vce

VCE_ITERATIONS = 4
VCE_TOL = 0.03  # sigmas moving less than this (relative) have settled
SOLVE_ITERATIONS = 8
VCE_SOLVE_ITERATIONS = 3
START_ODOMETRY_FACTOR = 0.1


@dataclass(frozen=True)
class Fit:
    """A converged solve: the evaluator (problem + sigmas), the solution and how it went."""

    ev: Evaluator
    sol: Solution
    vce: tuple[dict, ...]
    seconds: float


def nominal_sigmas(problem: Problem) -> Sigmas:
    """The conservative starting sigmas (datasets.nominal_noise's model)."""
    from fleetloc.datasets.nominal_noise import NOMINAL_ODOMETRY, NOMINAL_BEARING_RAD, NOMINAL_RANGE_M

    pooled = problem.odometry_model == "twist"
    n = len(problem.robots)
    odo = (NOMINAL_ODOMETRY,) if pooled else tuple(NOMINAL_ODOMETRY[:3] + (0.0,) for _ in range(n))
    return Sigmas(odo, tuple(0 if pooled else k for k in range(n)), (NOMINAL_BEARING_RAD,) * len(problem.groups),
                  (NOMINAL_RANGE_M,) * len(problem.groups))


def vce_round(ev: Evaluator, sol: Solution, seed: int = 0) -> tuple[Sigmas, list[vce.ComponentUpdate]]:
    lin = ev.linearise(sol)
    _, _, factor = schur_solve(lin)
    pr = vce.probe(lin, factor, seed=seed)
    rows = rows_at(ev, sol)
    return vce.update(ev.sigmas, lin, rows.raw, rows.sigma, pr, ev.problem.odometry_model == "twist",
                      rows.turned_rad, rows.dt_s, ev.problem.groups, len(ev.sigmas.odometry))


def fit(problem: Problem, sigmas: Sigmas | None = None, start: Solution | None = None,
        vce_iterations: int = VCE_ITERATIONS) -> Fit:
    """Solve `problem` from nominal sigmas (or `sigmas`), with VCE rounds until the sigmas settle."""
    t0 = time.perf_counter()
    ev = Evaluator(problem, sigmas or nominal_sigmas(problem))
    theta = np.array([p.nominal for p in problem.params])
    sol = initial_solution(ev, theta) if start is None else start
    sol, _ = optimise(ev, sol, SOLVE_ITERATIONS)
    if problem.odometry_model == "mount" and not ev.sigmas.range_inflation:
        # UWB ranges come dense and correlated in time: weighed as independent, they pull the
        # trajectory along their slow errors and the variance components then read the bend as
        # odometry noise (TIERS: a fixed point 5-10 cm off the truth). Their correlation is read on
        # this first, stiff solution (odometry at START_ODOMETRY_FACTOR of nominal), which cannot
        # follow slow range errors, and the solve weighs each pair by it from here on.
        from fleetloc.tools.calibration.correlation import uwb_factors

        factors, _ = uwb_factors(ev, rows_at(ev, sol), ev.linearise(sol))
        ev = Evaluator(problem, replace(ev.sigmas, range_inflation=tuple(float(factors.get(g, 1.0)) for g in problem.groups)))
        sol, _ = optimise(ev, sol, SOLVE_ITERATIONS)
    history = []
    for i in range(vce_iterations):
        new, comps = vce_round(ev, sol, seed=i)
        history.append({c.name: {"sigma": c.sigma, "factor": c.factor, "rows": c.rows, "redundancy": c.redundancy}
                        for c in comps})
        ev = Evaluator(problem, new)
        sol, _ = optimise(ev, sol, VCE_SOLVE_ITERATIONS)
        if all(abs(c.factor - 1) < VCE_TOL for c in comps if np.isfinite(c.factor)):
            break
    return Fit(ev, sol, tuple(history), time.perf_counter() - t0)


def problem_for(source: str, mode: str, *, until_s: float | None = None, from_s: float | None = None) -> Problem:
    """The calibration problem of an MRCLAM directory / `sample:mrclam6`, a TIERS .pyfg file /
    `sample:tiers` (calibration.sources), or a fleetloc server log (calibration.observations)."""
    from fleetloc.tools.calibration.sources import mrclam_problem, tiers_problem
    from fleetloc.transports.wal import has_log

    s = str(source)
    if s.endswith(".pyfg") or s == "sample:tiers":
        if s == "sample:tiers":
            from importlib import resources

            s = str(resources.files("fleetloc.datasets") / "sample" / "tiers" / "tiers.pyfg")
        return tiers_problem(s, mode, until_s=until_s, from_s=from_s)
    if not s.startswith("sample:") and has_log(s):  # a log directory or .mcap file
        from fleetloc.tools.calibration.observations import log_problem

        return log_problem(s, mode, until_s=until_s, from_s=from_s)
    return mrclam_problem(s, mode, until_s=until_s, from_s=from_s)


def select_structure(fitted: Fit) -> tuple[Problem, dict]:
    """MRCLAM: which camera terms each group keeps, by datasets.mrclam_camera_fit.camera_model's rules
    (a bearing line where it cuts the robust bearing sigma by 10%, a cubic by 10% more, the depth
    range where it cuts the range sigma by 10%) on the residuals against the solution's poses; the
    terms dropped are fixed at nominal. TIERS: unchanged."""
    from fleetloc.datasets.mrclam_camera_fit import camera_model
    from fleetloc.tools.calibration.problem import Param

    ev, sol = fitted.ev, fitted.sol
    p = ev.problem
    if p.odometry_model != "twist" or not p.measurements.has_bearing:
        return p, {}
    m = p.measurements
    drs = ev.dead_reckoning(sol.theta)
    sel = ev.active_measurements(sol)
    _, _, _, _, q = ev.measurement_geometry(sol, sol.theta, drs, sel)
    idx = np.flatnonzero(sel)
    bm = m.bearing_rad[idx]
    rows_all = np.c_[m.range_m[idx], m.range_m[idx] - np.hypot(q[:, 0], q[:, 1]),
                     np.angle(np.exp(1j * (bm - np.arctan2(q[:, 1], q[:, 0])))),
                     (m.stamp_ns[idx] - p.start_ns) * 1e-9, m.target_code[idx], bm]
    drop: dict[str, str] = {}
    chosen = {}
    for g, name in enumerate(p.groups):
        rows = rows_all[m.group[idx] == g]
        if len(rows) < 30:
            continue
        model, rep, _ = camera_model(rows)
        chosen[name] = {"bearing_scale": model.bearing_scale != 0.0, "bearing_curve": model.bearing_curve != (0.0, 0.0),
                        "range_is_depth": model.range_is_depth}
        if model.bearing_scale == 0.0 and model.bearing_curve == (0.0, 0.0):
            drop[f"{name}.bearing_c1"] = "no bearing scale: a line cuts the bearing sigma by less than 10%"
        if model.bearing_curve == (0.0, 0.0):
            for t in ("bearing_c2", "bearing_c3"):
                drop[f"{name}.{t}"] = "no bent bearing response: a cubic cuts the bearing sigma by less than 10% more"
        if not model.range_is_depth:
            for t in ("range_a", "range_b"):
                drop[f"{name}.{t}"] = "Euclidean range: the depth model cuts the range sigma by less than 10%"
    params = tuple(Param(q_.name, q_.nominal, q_.prior_sigma, False, drop[q_.name]) if q_.name in drop and q_.free else q_
                   for q_ in p.params)
    depth = tuple(chosen.get(n, {}).get("range_is_depth", True) for n in p.groups)
    gauge = tuple(n for n in p.scale_gauge if n not in drop)
    return replace(p, params=params, depth_range=depth, scale_gauge=gauge), chosen


@dataclass(frozen=True)
class Calibration:
    """calibrate's full result: the output model (NoiseParams, or the TIERS noise dict), the report,
    every parameter's verdict, the final sigmas and inflation, and the wall time [s]."""

    params: object
    report: dict
    estimates: tuple
    sigmas: Sigmas
    inflation: object
    seconds: float

    def to_dict(self) -> dict:
        return self.params.to_dict() if hasattr(self.params, "to_dict") else self.params


def _refit(fitted: Fit, problem: Problem, iterations: int = SOLVE_ITERATIONS) -> Fit:
    """`fitted`'s solution re-solved on `problem` (some parameters now fixed at nominal)."""
    sol = fitted.sol.copy()
    for i, p in enumerate(problem.params):
        if not p.free:
            sol.theta[i] = p.nominal
    ev = Evaluator(problem, fitted.ev.sigmas)
    sol, _ = optimise(ev, sol, iterations)
    return Fit(ev, sol, fitted.vce, fitted.seconds)


def calibrate_problem(problem: Problem) -> Calibration:
    """The calibration of a built problem (module docstring)."""
    from fleetloc.tools.calibration.blas_threads import single_blas_thread

    with single_blas_thread():
        return _calibrate_problem(problem)


def _calibrate_problem(problem: Problem) -> Calibration:
    from fleetloc.tools.calibration import correlation, significance
    from fleetloc.tools.calibration.output import to_noise_params, to_tiers_dict

    t0 = time.perf_counter()
    fitted = fit(problem)
    structure: dict = {}
    if problem.odometry_model == "twist":
        reduced, structure = select_structure(fitted)
        fitted = _refit(fitted, reduced)
        new, _ = vce_round(fitted.ev, fitted.sol, seed=99)  # the sigmas of the reduced model
        fitted = Fit(Evaluator(reduced, new), fitted.sol, fitted.vce, fitted.seconds)
        fitted = _refit(fitted, reduced, VCE_SOLVE_ITERATIONS)
    ev, sol = fitted.ev, fitted.sol
    lin = ev.linearise(sol)
    _, _, factor = schur_solve(lin)
    pr = vce.probe(lin, factor, seed=7)
    rows = rows_at(ev, sol)
    infl_rep: dict = {}
    if problem.odometry_model == "twist":
        odo_f, dens, infl_rep["odometry"] = correlation.odometry_factors(ev, rows, lin, pr)
        meas_f, infl_rep["range_bearing"] = correlation.measurement_factors(ev, rows, lin, pr)
        infl = correlation.Inflation({**odo_f, **meas_f}, dens, infl_rep)
    else:
        uwb, infl_rep["ranges"] = correlation.uwb_factors(ev, rows, lin)
        infl = correlation.Inflation(uwb, {}, infl_rep)
    se = significance.standard_errors(ev, sol, correlation.row_factors(ev, rows, infl.factors))
    estimates = significance.judge(ev, sol.theta, se)
    unapplied = {e.name for e in estimates if not e.applied and ev.problem.params[ev.pindex[e.name]].free}
    if unapplied:  # the others re-solved with those at nominal, as the output model will have them
        from fleetloc.tools.calibration.problem import Param

        why = {e.name: e.why for e in estimates}
        final = replace(ev.problem, params=tuple(Param(q.name, q.nominal, q.prior_sigma, False, why[q.name])
                                                 if q.name in unapplied else q for q in ev.problem.params))
        fitted = _refit(fitted, final, VCE_SOLVE_ITERATIONS)
        ev, sol = fitted.ev, fitted.sol
        estimates = tuple(replace(e, value=float(sol.theta[i])) if e.applied else e for i, e in enumerate(estimates))
    m = problem.measurements
    counts = np.bincount(m.group[ev.active_measurements(sol)], minlength=len(problem.groups))
    report = {"source": problem.source, "mode": problem.mode, "method": "self-calibration (fleetloc.tools.calibration): "
              "joint robust solve of poses and calibration, variance components, residual autocorrelation",
              "parameters": {e.name: {"value": e.value, "se": e.se, "nominal": e.nominal, "applied": e.applied,
                                      **({"why": e.why} if e.why else {})} for e in estimates},
              "not_identified": {e.name: e.why for e in estimates if e.why.startswith("not identified")},
              "sigmas": {"odometry": [list(o) for o in ev.sigmas.odometry],
                         "bearing_rad": dict(zip(problem.groups, ev.sigmas.bearing)),
                         "range_m": dict(zip(problem.groups, ev.sigmas.range))},
              "vce_history": list(fitted.vce), "camera_structure": structure, "inflation": infl_rep,
              "measurements_used": dict(zip(problem.groups, counts.tolist())),
              "robots_placed": dict(zip(problem.robots, sol.placed.tolist()))}
    report = _json_safe(report)
    out = (to_noise_params if problem.odometry_model == "twist" else to_tiers_dict)(
        problem, estimates, ev.sigmas, infl, counts, report)
    return Calibration(out, report, estimates, ev.sigmas, infl, time.perf_counter() - t0)


def calibrate(source: str, mode: str = "landmarks", *, until_s: float | None = None,
              from_s: float | None = None) -> tuple[object, dict]:
    """(the noise model `--noise-params` takes, the report): MRCLAM -> NoiseParams (write
    `params.to_json()`), TIERS -> the TIERS noise dict (write json.dumps). `until_s` / `from_s`:
    only that part of the run [s from its first odometry stamp]. Reads no truth (calibration.sources)."""
    cal = calibrate_problem(problem_for(source, mode, until_s=until_s, from_s=from_s))
    return cal.params, cal.report


def _json_safe(x):
    """NaN / inf -> None and numpy scalars -> floats, recursively: the report is strict JSON and
    the same bytes on every run."""
    if isinstance(x, dict):
        return {str(k): _json_safe(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_json_safe(v) for v in x]
    if isinstance(x, (bool, np.bool_)):
        return bool(x)
    if isinstance(x, (int, np.integer)):
        return int(x)
    if isinstance(x, (float, np.floating)):
        v = float(x)
        return v if np.isfinite(v) else None
    return x
