"""The nominal model for data nobody calibrated: conservative sigmas and no per-robot constants.

It is what a team without motion capture has before `fleetloc calibrate` has run, and the
calibration's starting point. Every calibration term is at identity (scales 1, biases 0, no bearing
curve, Euclidean range, no latency, no actuator lag) and every sigma is a few times what the two
recorded teams here were measured to have (against their truth, datasets/noise/*.json), so that the
covariances are cautious rather than confident:

| quantity | nominal | MRCLAM DS6 identified | TIERS identified |
|---|---|---|---|
| odometry forward density [m/s sqrt(s)] | 0.03 | 0.011 | 0.003-0.006 |
| odometry sideways density [m/s sqrt(s)] | 0.01 | 0.0015 | 0.002-0.004 |
| odometry heading density [rad/s sqrt(s)] | 0.03 | 0.0023 (+ 0.094 rad/sqrt(rad) turned) | 0.002-0.008 |
| heading noise per angle turned [rad/sqrt(rad)] | 0.15 | 0.094 | - |
| bearing sigma [rad] | 0.05 | 0.0045-0.0089 (uncalibrated: biases to 0.024, edge bends to 0.019) | - |
| range sigma [m] | 0.25 | 0.011-0.050 (uncalibrated: 6-9% short at the image edge) | 0.036-0.052 |

No time-correlation inflation is applied on top (the sigmas already cover it: the identified models
inflate by 1.3-5x for it). The numbers are a choice, not a measurement: the point is that nothing
in them comes from one particular recording.
"""

from __future__ import annotations

from fleetloc.datasets.mrclam_noise import NoiseParams, RangeBearingNoise

#: (forward [m/s sqrt(s)], sideways [m/s sqrt(s)], heading [rad/s sqrt(s)], per angle turned [rad/sqrt(rad)])
NOMINAL_ODOMETRY = (0.03, 0.01, 0.03, 0.15)
NOMINAL_BEARING_RAD = 0.05
NOMINAL_RANGE_M = 0.25


def nominal_camera() -> RangeBearingNoise:
    return RangeBearingNoise(NOMINAL_RANGE_M, 0.0, NOMINAL_BEARING_RAD, 0.0)


def nominal_mrclam() -> NoiseParams:
    """The nominal range-bearing team model in the MRCLAM NoiseParams form (`--noise-params`)."""
    sv, svy, sw, st = NOMINAL_ODOMETRY
    return NoiseParams(sv, svy, sw, nominal_camera(), nominal_camera(), odom_turn_sigma=st,
                       report={"model": "nominal (datasets.nominal_noise): no calibration, conservative sigmas"})


def nominal_tiers_dict(robots: tuple[str, ...] = ("A", "B", "C", "D")) -> dict:
    """The nominal UWB team model as the TIERS noise JSON (datasets.tiers_noise.TiersNoise.from_dict)."""
    sv, svy, sw, _ = NOMINAL_ODOMETRY
    kind = {"bias_m": 0.0, "sigma_m": NOMINAL_RANGE_M, "correlation_inflation": 1.0}
    return {"clock": "edge", "method": "nominal (datasets.nominal_noise): no calibration, conservative sigmas",
            "range": {"used": "per_kind", "per_pair": {}, "per_kind": {"robot": dict(kind), "landmark": dict(kind)}},
            "odometry": {"per_robot": {r: {"density": [sv ** 2, svy ** 2, sw ** 2], "scale_forward": 1.0,
                                           "scale_turn": 1.0, "mount_yaw_rad": 0.0, "mount_xy_m": [0.0, 0.0]}
                                       for r in robots}}}
