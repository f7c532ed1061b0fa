"""Benchmark: isam2 replay speed, side by side with two minimal hand-written gtsam loops.

    fleetloc bench replay SOURCE [--mode landmarks] [--json OUT.json]

1. fleetloc: the full isam2 replay (decode-free: observations already loaded) through SharedGraph,
   online estimate with covariance for every robot at every evaluation stamp, timed.
2. A recording pass captures every iSAM2 call that replay made (each update's new factors, values
   and removals; each latest-node read; each marginal and joint marginal covariance).
3. raw gtsam: a fresh ISAM2 with the same parameters replays exactly those calls in a plain loop
   (factors prebuilt: the strictest baseline — everything fleetloc does around iSAM2 counts as
   overhead), timed.
4. raw gtsam building factors: the loop a person would write by hand over the same factors, given
   each update as plain data (factor type, keys, measured values as numbers, sigmas or covariance
   as numpy, robust kernel name and k; initial values as numbers): inside the timed loop it builds
   the noise models, factors, NonlinearFactorGraph and Values before each isam.update, then makes
   the same reads and marginals. A factor type with no plain form here (a CustomFactor, whose error
   is a Python function) stays the prebuilt object: counted in `factors_prebuilt_fallback`.
Runs alternate `repeats` times; the minimum of each is kept. Reported: realtime_factor =
duration_s / fleetloc wall, overhead_vs_raw_gtsam = fleetloc wall / raw wall,
overhead_vs_raw_gtsam_building_factors = fleetloc wall / (4.)'s wall.
"""

from __future__ import annotations

import re
import time
from collections.abc import Callable
from dataclasses import dataclass

import gtsam
import numpy as np

from fleetloc.estimator.graph_config import ROBUST_KERNELS
from fleetloc.estimator.graph_methods import Isam2Method
from fleetloc.estimator.replay import eval_stamps, graph_config_for, run_online
from fleetloc.factors.odometry import xyt

#: robust kernels by name (GraphConfig's names) and their gtsam classes
KERNELS: dict[str, type] = {name: getattr(gtsam.noiseModel.mEstimator, cls) for name, cls in ROBUST_KERNELS.items()}


@dataclass(frozen=True)
class NoiseSpec:
    """A noise model as plain data: `sigmas` (n,) of a diagonal one, or `cov` (n, n) of a full
    Gaussian; `robust` = (kernel name, k in whitened units) when it is wrapped in a robust kernel."""

    sigmas: np.ndarray | None = None
    cov: np.ndarray | None = None
    robust: tuple[str, float] | None = None

    def build(self) -> gtsam.noiseModel.Base:
        base = (gtsam.noiseModel.Diagonal.Sigmas(self.sigmas) if self.sigmas is not None
                else gtsam.noiseModel.Gaussian.Covariance(self.cov))
        if self.robust is None:
            return base
        name, k = self.robust
        return gtsam.noiseModel.Robust.Create(KERNELS[name].Create(k), base)


@dataclass(frozen=True)
class FactorSpec:
    """A factor as plain data: gtsam class name, keys, measured value as numbers (a pose (x [m],
    y [m], theta [rad]), a point (x, y) [m], (bearing [rad], range [m]), (range,) or (bearing,))."""

    kind: str
    keys: tuple[int, ...]
    measured: tuple[float, ...]
    noise: NoiseSpec

    def build(self) -> gtsam.NonlinearFactor:
        return _BUILD[self.kind](self.keys, self.measured, self.noise.build())


def _bearing_range(cls: type) -> Callable:
    return lambda k, m, n: cls(k[0], k[1], gtsam.Rot2(m[0]), m[1], n)


def _bearing(cls: type) -> Callable:
    return lambda k, m, n: cls(k[0], k[1], gtsam.Rot2(m[0]), n)


def _range(cls: type) -> Callable:
    return lambda k, m, n: cls(k[0], k[1], m[0], n)


#: gtsam class name -> build(keys, measured, noise model); the hand-written loop's constructor calls
_BUILD: dict[str, Callable] = {
    "BetweenFactorPose2": lambda k, m, n: gtsam.BetweenFactorPose2(k[0], k[1], gtsam.Pose2(*m), n),
    "PriorFactorPose2": lambda k, m, n: gtsam.PriorFactorPose2(k[0], gtsam.Pose2(*m), n),
    "PriorFactorPoint2": lambda k, m, n: gtsam.PriorFactorPoint2(k[0], np.array(m), n),
    "BearingRangeFactor2D": _bearing_range(gtsam.BearingRangeFactor2D),
    "BearingRangeFactorPose2": _bearing_range(gtsam.BearingRangeFactorPose2),
    "BearingFactor2D": _bearing(gtsam.BearingFactor2D),
    "BearingFactorPose2": _bearing(gtsam.BearingFactorPose2),
    "RangeFactor2D": _range(gtsam.RangeFactor2D),
    "RangeFactorPose2": _range(gtsam.RangeFactorPose2),
}



def _bearing_range_measured(f) -> tuple[float, float]:
    m = f.measured()
    return (m.bearing().theta(), m.range())


#: gtsam class name -> measured value of a factor as numbers (the inverse of _BUILD's use of them)
_MEASURED: dict[str, Callable] = {
    "BetweenFactorPose2": lambda f: xyt(f.measured()),
    "PriorFactorPose2": lambda f: xyt(f.prior()),
    "PriorFactorPoint2": lambda f: tuple(float(v) for v in f.prior()),
    "BearingRangeFactor2D": _bearing_range_measured,
    "BearingRangeFactorPose2": _bearing_range_measured,
    "BearingFactor2D": lambda f: (f.measured().theta(),),
    "BearingFactorPose2": lambda f: (f.measured().theta(),),
    "RangeFactor2D": lambda f: (float(f.measured()),),
    "RangeFactorPose2": lambda f: (float(f.measured()),),
}

_FLOAT = re.compile(r"[-+]?\d\.\d+e[-+]\d+")


def _kernel_spec(est) -> tuple[str, float] | None:
    """(name, k) of an mEstimator, or None if not recognised. gtsam's Python API has no accessor for
    k: it is the first number of the kernel's serialisation, checked by rebuilding the kernel and
    comparing its weights."""
    name = next((n for n, cls in KERNELS.items() if type(est) is cls), None)
    found = _FLOAT.search(est.serialize())
    if name is None or found is None:
        return None
    k = float(found.group())
    rebuilt = KERNELS[name].Create(k)
    if any(rebuilt.weight(e) != est.weight(e) for e in (0.1, 0.7, 1.3, 2.9, 7.0)):
        return None
    return name, k


def _noise_spec(model) -> NoiseSpec | None:
    """A noise model as plain data, or None if it has no plain form here."""
    robust = None
    if isinstance(model, gtsam.noiseModel.Robust):
        robust = _kernel_spec(model.robust())
        if robust is None:
            return None
        model = model.noise()
    if isinstance(model, gtsam.noiseModel.Diagonal):  # Isotropic and Unit too
        return NoiseSpec(sigmas=np.array(model.sigmas(), dtype=float), robust=robust)
    if isinstance(model, gtsam.noiseModel.Gaussian):
        return NoiseSpec(cov=np.array(model.covariance(), dtype=float), robust=robust)
    return None


def factor_spec(factor: gtsam.NonlinearFactor) -> FactorSpec | None:
    """The factor as plain data (FactorSpec), or None for a type with no plain form here."""
    kind = type(factor).__name__
    measured = _MEASURED.get(kind)
    noise = _noise_spec(factor.noiseModel()) if measured is not None else None
    if noise is None:
        return None
    return FactorSpec(kind, tuple(factor.keys()), measured(factor), noise)


def _value_spec(values: gtsam.Values, key: int) -> tuple[int, bool, tuple[float, ...]]:
    """(key, is a pose, numbers): a Pose2's (x, y, theta) or a vector's entries."""
    try:
        return key, True, xyt(values.atPose2(key))
    except RuntimeError:  # not a Pose2: a Point2, stored as a vector
        return key, False, tuple(float(v) for v in values.atVector(key))


@dataclass
class PlainCalls:
    """The recorded iSAM2 calls with every update's factors and values as plain data.

    calls: ("update", factors, values, removed) with factors a list of FactorSpec (or, for a type
    with no plain form, the prebuilt factor) and values a list of _value_spec tuples;
    ("read", key); ("cov", key); ("joint", keys)."""

    calls: list
    factors: int = 0
    prebuilt_fallback: int = 0
    fallback_kinds: tuple[str, ...] = ()


def to_plain(calls: list) -> PlainCalls:
    """Convert recorded calls (SharedGraph.recorder) to plain data (see PlainCalls)."""
    out, n, fallback, kinds = [], 0, 0, set()
    for call in calls:
        if call[0] != "update":
            out.append(call)
            continue
        _, graph, values, removed = call
        factors = []
        for i in range(graph.size()):
            f = graph.at(i)
            spec = factor_spec(f)
            if spec is None:
                fallback += 1
                kinds.add(type(f).__name__)
            factors.append(spec if spec is not None else f)
        n += len(factors)
        out.append(("update", factors, [_value_spec(values, k) for k in values.keys()], list(removed)))
    return PlainCalls(out, n, fallback, tuple(sorted(kinds)))


def _raw_loop(calls: list, params: gtsam.ISAM2Params) -> float:
    isam = gtsam.ISAM2(params)
    t0 = time.perf_counter()
    for call in calls:
        if call[0] == "update":
            isam.update(call[1], call[2], call[3])
        elif call[0] == "read":
            isam.calculateEstimatePose2(call[1])
        elif call[0] == "joint":
            isam.jointMarginalCovariance(list(call[1]))
        else:
            isam.marginalCovariance(call[1])
    return time.perf_counter() - t0


def _raw_loop_building_factors(plain: PlainCalls, params: gtsam.ISAM2Params) -> float:
    """The hand-written loop over plain data: builds each update's factors and values, timed."""
    isam = gtsam.ISAM2(params)
    t0 = time.perf_counter()
    for call in plain.calls:
        if call[0] == "update":
            graph = gtsam.NonlinearFactorGraph()
            for spec in call[1]:
                graph.add(spec.build() if isinstance(spec, FactorSpec) else spec)
            values = gtsam.Values()
            for key, is_pose, v in call[2]:
                values.insert(key, gtsam.Pose2(*v) if is_pose else np.array(v))
            isam.update(graph, values, call[3])
        elif call[0] == "read":
            isam.calculateEstimatePose2(call[1])
        elif call[0] == "joint":
            isam.jointMarginalCovariance(list(call[1]))
        else:
            isam.marginalCovariance(call[1])
    return time.perf_counter() - t0


def run_bench(source: str, mode: str = "landmarks", repeats: int = 3, eval_hz: float = 1.0) -> dict:
    from fleetloc.tools.sources import load_source

    data = load_source(source, mode)
    robots = sorted(data.initial_poses)
    stamps = eval_stamps(data.start_ns, data.end_ns, eval_hz)
    cfg = graph_config_for(data)
    recorder = Isam2Method(cfg)
    recorder.graph.recorder = calls = []
    run_online(recorder, data, stamps, robots)
    params = recorder.graph.isam.params()
    plain = to_plain(calls)
    fleet, raw, building = [], [], []
    for _ in range(repeats):
        _, wall = run_online(Isam2Method(cfg), data, stamps, robots)
        fleet.append(wall)
        raw.append(_raw_loop(calls, params))
        building.append(_raw_loop_building_factors(plain, params))
    updates = sum(c[0] == "update" for c in calls)
    return {"source": str(source), "mode": mode, "duration_s": data.duration_s, "observations": len(data.observations),
            "eval_hz": eval_hz, "isam2_updates": updates, "repeats": repeats,
            "fleetloc_wall_s": min(fleet), "raw_gtsam_wall_s": min(raw),
            "fleetloc_walls_s": fleet, "raw_gtsam_walls_s": raw,
            "realtime_factor": data.duration_s / min(fleet),
            "overhead_vs_raw_gtsam": min(fleet) / min(raw),
            "raw_gtsam_building_factors_wall_s": min(building),
            "raw_gtsam_building_factors_walls_s": building,
            "overhead_vs_raw_gtsam_building_factors": min(fleet) / min(building),
            "factors": plain.factors, "factors_prebuilt_fallback": plain.prebuilt_fallback,
            "factors_prebuilt_fallback_kinds": list(plain.fallback_kinds)}


def register(subparsers) -> None:
    """Add `replay` to the `fleetloc bench` subcommands."""
    from fleetloc.tools.commands import positive_float, positive_int

    br = subparsers.add_parser("replay", help="isam2 replay speed: real-time factor and overhead vs a raw gtsam loop",
                               description="isam2 replay speed of SOURCE: fleetloc's replay against the same iSAM2 "
                                           "calls in a plain gtsam loop (tools/bench_replay.py says how); prints the JSON")
    br.add_argument("source", help="MRCLAM directory, sample:mrclam6 or a sim: team (as for replay)")
    br.add_argument("--mode", choices=("relative", "landmarks"), default="landmarks",
                    help="as for replay (default %(default)s)")
    br.add_argument("--json", metavar="OUT.json", help="also write the results here")
    br.add_argument("--repeats", type=positive_int, default=3,
                    help="timed runs of each side, alternating; the minimum is kept (default %(default)s)")
    br.add_argument("--eval-hz", type=positive_float, default=1.0,
                    help="evaluation (and iSAM2 update) rate in Hz (default %(default)s)")
    br.set_defaults(func=run)


def run(args) -> int:
    """`fleetloc bench replay`: the benchmark's JSON on stdout (and in --json)."""
    import json
    from pathlib import Path

    from fleetloc.tools.commands import check_writable_file

    if args.json:
        check_writable_file("--json", args.json)
    out = run_bench(args.source, args.mode, repeats=args.repeats, eval_hz=args.eval_hz)
    print(json.dumps(out, indent=2))
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=2))
    return 0
