"""Physical bands of sigmas, covariances and values (factors.bounds): refused at decode, with the reason."""

from __future__ import annotations

import json

import pytest

from fleetloc.factors import codec
from fleetloc.factors.bounds import SIGMA_BANDS
from fleetloc.factors.errors import FleetlocError


def relative_pose(cov, pose=(1.0, 0.5, 0.1)) -> bytes:
    return json.dumps({"kind": "relative_pose", "schema_version": 1, "robot": "r0", "stamp_ns": 10**9,
                       "boot_id": "x", "seq": 0, "target": "r1", "target_kind": "robot", "pose_xyt": list(pose),
                       "cov_3x3": cov}).encode()


def diag3(a, b, c):
    return [[a, 0.0, 0.0], [0.0, b, 0.0], [0.0, 0.0, c]]


@pytest.mark.parametrize("v", [1e-300, 1e-12])
def test_the_reported_poison_covariance_is_refused_naming_the_band(v) -> None:
    with pytest.raises(FleetlocError, match=r"cov_3x3\[0\]\[0\]=1e-(300|12): sigma \S+ m must be in \[1e-05, 10000\] m"):
        codec.decode(relative_pose(diag3(v, v, v)))


def test_a_covariance_inside_the_bands_decodes() -> None:
    lo_m, lo_rad = SIGMA_BANDS["m"][0], SIGMA_BANDS["rad"][0]
    obs = codec.decode(relative_pose(diag3(lo_m ** 2, 0.01, lo_rad ** 2)))
    assert obs.cov_3x3[0][0] == lo_m ** 2


def test_heading_sigma_below_its_floor_is_refused() -> None:
    with pytest.raises(FleetlocError, match=r"cov_3x3\[2\]\[2\].*rad"):
        codec.decode(relative_pose(diag3(0.01, 0.01, 1e-14)))


def test_nearly_parallel_rows_are_refused_as_nearly_singular() -> None:
    c = 0.01 * (1 - 1e-9)  # correlation 1 - 1e-9: positive definite, condition ~1e9
    with pytest.raises(FleetlocError, match="nearly singular"):
        codec.decode(relative_pose([[0.01, c, 0.0], [c, 0.01, 0.0], [0.0, 0.0, 0.01]]))


def test_a_value_beyond_its_ceiling_is_refused() -> None:
    with pytest.raises(FleetlocError, match=r"pose_xyt\[0\].*<= 1e\+06 m"):
        codec.decode(relative_pose(diag3(0.01, 0.01, 0.01), pose=(1e300, 0.0, 0.0)))


@pytest.mark.parametrize("kind, fields, bad", [
    ("range", {"target": "r1", "range_m": 2.0, "sigma_m": 1e-9}, "sigma_m"),
    ("bearing", {"target": "r1", "bearing_rad": 0.2, "sigma_rad": 1e-9}, "sigma_rad"),
    ("range_bearing", {"target": "r1", "range_m": 2.0, "bearing_rad": 0.1, "sigma_range_m": 0.1,
                       "sigma_bearing_rad": 50.0}, "sigma_bearing_rad"),
    ("relative_position", {"target": "r1", "xy_m": [1.0, 2.0], "cov_2x2": [[1e-20, 0.0], [0.0, 0.01]]}, "cov_2x2"),
    ("landmark_position", {"landmark": "L1", "xy_m": [1.0, 2.0], "cov_2x2": [[1e10, 0.0], [0.0, 0.01]]}, "cov_2x2"),
    ("odometry", {"start_ns": 5 * 10**8, "twist": [0.2, 0.0, 0.1],
                  "twist_psd_3x3": diag3(1e-20, 1e-4, 1e-4)}, "twist_psd_3x3"),
    ("odometry", {"start_ns": 5 * 10**8, "twist": [1e4, 0.0, 0.1], "twist_psd_3x3": diag3(1e-4, 1e-4, 1e-4)},
     "twist"),
])
def test_every_kind_checks_its_bands(kind, fields, bad) -> None:
    payload = json.dumps({"kind": kind, "schema_version": 1, "robot": "r0", "stamp_ns": 10**9, **fields})
    with pytest.raises(FleetlocError, match=bad):
        codec.decode(payload.encode())


@pytest.mark.parametrize("sigma_m, ok", [(5e-5, True), (1e-6, True), (1e-9, False)])
def test_odometry_increments_are_checked_as_densities_over_their_interval(sigma_m, ok) -> None:
    """A 10 ms step: a good wheel (5e-5 m, 5e-4 m/sqrt(s)) and a robot standing still (1e-6 m, 1e-5
    m/sqrt(s)) pass; 1e-9 m (1e-8 m/sqrt(s)) is below the linear density floor."""
    var = sigma_m ** 2
    payload = json.dumps({"kind": "odometry", "schema_version": 1, "robot": "r0", "stamp_ns": 10**9,
                          "start_ns": 10**9 - 10**7, "delta_xyt": [0.005, 0.0, 0.0],
                          "delta_cov_3x3": diag3(var, var, 1e-8)}).encode()
    if ok:
        assert codec.decode(payload).delta_cov_3x3[0][0] == var
    else:
        with pytest.raises(FleetlocError, match=r"delta_cov_3x3\[0\]\[0\].*m/sqrt\(s\) over 0.01 s"):
            codec.decode(payload)
