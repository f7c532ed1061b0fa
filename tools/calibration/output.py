"""The calibration as the noise JSON `--noise-params` takes: MRCLAM's NoiseParams
(datasets.mrclam_noise) or the TIERS noise dict (datasets.tiers_noise.TiersNoise.from_dict).

Every term comes from an `Estimate` (significance): its value where applied, its nominal value
otherwise. Sigmas are the variance components (vce) at the white window (correlation.Inflation
.window_density for the odometry); the inflation entries are correlation's. A component the log
could not estimate (too few residuals) keeps its nominal sigma (datasets.nominal_noise).
"""

from __future__ import annotations

import math

import numpy as np

from fleetloc.datasets.mrclam_noise import NoiseParams, RangeBearingNoise
from fleetloc.tools.calibration.correlation import Inflation
from fleetloc.tools.calibration.noise_state import Sigmas
from fleetloc.tools.calibration.problem import Problem
from fleetloc.tools.calibration.significance import Estimate

#: inflation entries NoiseParams.correlated() needs; one the log could not measure is 1 (none)
MRCLAM_INFLATION_KEYS = ("odometry_v", "odometry_vy", "odometry_w", "odometry_turn", "robot_range", "robot_bearing",
                         "landmark_range", "landmark_bearing")


def _values(estimates: tuple[Estimate, ...]) -> dict[str, float]:
    return {e.name: e.used for e in estimates}


def group_model(problem: Problem, g: int, v: dict[str, float], sig: Sigmas, n: int) -> RangeBearingNoise:
    """Group g's RangeBearingNoise: bearing residual c0 + c1 b + c2 b^2 + c3 b^3, depth range
    bias + scale r cos(b - axis) with (scale cos axis, scale sin axis) = (range_a, range_b)."""
    name = problem.groups[g]
    a, b = v[f"{name}.range_a"], v[f"{name}.range_b"]
    depth = problem.depth_range[g] and (a != 1.0 or b != 0.0)
    return RangeBearingNoise(sig.range[g], v[f"{name}.range_bias"], sig.bearing[g], v[f"{name}.bearing_c0"], n=n,
                             bearing_scale=v[f"{name}.bearing_c1"],
                             bearing_curve=(v[f"{name}.bearing_c2"], v[f"{name}.bearing_c3"]),
                             range_is_depth=bool(depth), range_scale=math.hypot(a, b) if depth else 1.0,
                             range_axis_rad=math.atan2(b, a) if depth else 0.0)


def pooled_model(models: list[tuple[RangeBearingNoise, int]]) -> RangeBearingNoise:
    """For an observer without its own entry: no calibration, the largest sigmas of the team's."""
    from fleetloc.datasets.nominal_noise import nominal_camera

    if not models:
        return nominal_camera()
    return RangeBearingNoise(max(m.sigma_range_m for m, _ in models), 0.0, max(m.sigma_bearing_rad for m, _ in models), 0.0,
                             n=sum(n for _, n in models))


def to_noise_params(problem: Problem, estimates: tuple[Estimate, ...], sig: Sigmas, infl: Inflation,
                    counts: np.ndarray, report: dict) -> NoiseParams:
    """MRCLAM NoiseParams of a twist-model calibration (module docstring)."""
    v = _values(estimates)
    per, by_kind = [], {"robot": [], "landmark": []}
    for g, name in enumerate(problem.groups):
        observer, kind = name.split("/")
        model = group_model(problem, g, v, sig, int(counts[g]))
        per.append((observer, kind, model))
        by_kind[kind].append((model, int(counts[g])))
    sv, svy, sw, st = sig.odometry[0]
    d = infl.window_density
    odom_scale = tuple((r, v[f"{r}.forward"], v[f"{r}.turn"], v[f"{r}.turn_bias_radps"], 0.0) for r in problem.robots)
    inflation = {k: float(infl.factors.get(k, 1.0)) for k in MRCLAM_INFLATION_KEYS}
    return NoiseParams(sv * d.get("v", 1.0), svy * d.get("vy", 1.0), sw * d.get("w", 1.0), pooled_model(by_kind["robot"]),
                       pooled_model(by_kind["landmark"]), tuple(per), odom_scale, tuple(sorted(inflation.items())),
                       actuator_lag_s=max(v.get("actuator_lag_s", 0.0), 0.0), odom_turn_sigma=st * d.get("turn", 1.0),
                       start_at_rest=tuple(problem.info.get("at_rest", ())),
                       measurement_latency_s=v.get("latency_s", 0.0), report=report)


def to_tiers_dict(problem: Problem, estimates: tuple[Estimate, ...], sig: Sigmas, infl: Inflation,
                  counts: np.ndarray, report: dict) -> dict:
    """The TIERS noise JSON of a mount-model calibration: per robot density (s^2 per axis, the
    random-walk density of datasets.tiers_identify.density_fit), calibration; per pair range bias,
    sigma and correlation inflation (per kind: the pooled sigma, no bias)."""
    v = _values(estimates)
    per_robot = {}
    for k, r in enumerate(problem.robots):
        sv, svy, sw, _ = sig.odometry[sig.robot_pool[k]]
        per_robot[r] = {"density": [sv ** 2, svy ** 2, sw ** 2], "scale_forward": v[f"{r}.scale_forward"],
                        "scale_turn": v[f"{r}.scale_turn"], "mount_yaw_rad": 0.0,
                        "mount_xy_m": [v[f"{r}.mount_x_m"], v[f"{r}.mount_y_m"]]}
    per_pair, kinds = {}, {"robot": [], "landmark": []}
    for g, key in enumerate(problem.groups):
        entry = {"n": int(counts[g]), "bias_m": v[f"{key}.range_bias"], "sigma_m": sig.range[g],
                 "correlation_inflation": float(infl.factors.get(key, 1.0))}
        per_pair[key] = entry
        kinds[problem.group_kind[g]].append(entry)
    per_kind = {}
    for kind, entries in kinds.items():
        from fleetloc.datasets.nominal_noise import NOMINAL_RANGE_M

        if entries:
            w = np.array([e["n"] for e in entries], dtype=float)
            s = math.sqrt(float(np.sum(w * np.array([e["sigma_m"] for e in entries]) ** 2) / w.sum()))
            per_kind[kind] = {"n": int(w.sum()), "bias_m": 0.0, "sigma_m": s,
                              "correlation_inflation": max(e["correlation_inflation"] for e in entries)}
        else:
            per_kind[kind] = {"n": 0, "bias_m": 0.0, "sigma_m": NOMINAL_RANGE_M, "correlation_inflation": 1.0}
    return {"data_file": problem.source, "clock": "edge",
            "method": "self-calibration from the observations alone (fleetloc.tools.calibration)",
            "range": {"used": "per_pair", "per_pair": per_pair, "per_kind": per_kind},
            "odometry": {"per_robot": per_robot}, "report": report}
