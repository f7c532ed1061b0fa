"""Contract and known-answer tests for every observation kind."""

from __future__ import annotations

import json
import math

import gtsam
import jsonschema
import numpy as np
import pytest

from fleetloc import factors as kinds
from fleetloc.factors import (Bearing, DecodeError, LandmarkPosition, Odometry, Range, RangeBearing, RelativePose,
                              RelativePosition, ValidationError)
from fleetloc.factors import codec
from fleetloc.factors.base import diag
from fleetloc.factors.odometry import compose, exp_xyt
from fixed_context import Ctx

OBS_POSE = gtsam.Pose2(1.0, -2.0, 0.7)
TGT_POSE = gtsam.Pose2(3.5, 0.5, -1.2)
LANDMARK = np.array([4.0, 1.0])


def _truth_point(target_kind: str) -> np.ndarray:
    return LANDMARK if target_kind == "landmark" else np.array([TGT_POSE.x(), TGT_POSE.y()])


def exact(kind: str, target_kind: str = "robot"):
    """An observation of each kind that is exactly right for OBS_POSE -> TGT_POSE / LANDMARK."""
    q = OBS_POSE.transformTo(_truth_point(target_kind))
    common = dict(robot="a", stamp_ns=100, seq=1, target="b" if target_kind == "robot" else "L1",
                  target_kind=target_kind)
    if kind == "range":
        return Range(**common, range_m=float(np.hypot(*q)), sigma_m=0.1)
    if kind == "bearing":
        return Bearing(**common, bearing_rad=math.atan2(q[1], q[0]), sigma_rad=0.01)
    if kind == "range_bearing":
        return RangeBearing(**common, range_m=float(np.hypot(*q)), bearing_rad=math.atan2(q[1], q[0]),
                            sigma_range_m=0.1, sigma_bearing_rad=0.01)
    if kind == "relative_position":
        return RelativePosition(**common, xy_m=(float(q[0]), float(q[1])), cov_2x2=((0.01, 0.002), (0.002, 0.02)))
    if kind == "relative_pose":
        z = OBS_POSE.between(TGT_POSE)
        return RelativePose(**common, pose_xyt=(z.x(), z.y(), z.theta()), cov_3x3=diag(0.05, 0.05, 0.02))
    raise KeyError(kind)


CASES = [(k, t) for k in ("range", "bearing", "range_bearing", "relative_position") for t in ("robot", "landmark")]
CASES += [("relative_pose", "robot")]


def _values(obs_pose=OBS_POSE, tgt_pose=TGT_POSE, landmark=LANDMARK) -> gtsam.Values:
    v = gtsam.Values()
    v.insert(1, obs_pose)
    v.insert(2, tgt_pose)
    v.insert(3, np.asarray(landmark, dtype=float))
    return v


ALL_OBS = [exact(k, t) for k, t in CASES] + [
    Odometry(robot="a", stamp_ns=200, start_ns=100, twist=(0.3, 0.0, 0.1), twist_psd_3x3=diag(0.01, 0.001, 0.02)),
    Odometry(robot="a", stamp_ns=200, start_ns=100, delta_xyt=(0.1, 0.0, 0.05), delta_cov_3x3=diag(0.01, 0.01, 0.01)),
    LandmarkPosition(robot="map", stamp_ns=0, landmark="L1", xy_m=(1.0, 2.0), cov_2x2=diag(0.001, 0.001)),
]


@pytest.mark.parametrize("obs", ALL_OBS, ids=lambda o: f"{o.KIND}-{getattr(o, 'target_kind', '')}")
def test_contract_json_round_trip_and_schema(obs):
    wire = codec.encode(obs)
    assert codec.decode(wire) == obs
    jsonschema.validate(json.loads(wire), codec.json_schema(obs.KIND))
    # the schema refuses what the decoder refuses: an unknown field
    bad = dict(json.loads(wire), extra_field=1)
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate(bad, codec.json_schema(obs.KIND))
    with pytest.raises(DecodeError, match="extra_field"):
        codec.from_dict(bad)


def test_every_kind_is_covered_by_the_contract_test():
    assert {o.KIND for o in ALL_OBS} == set(codec.KINDS)


@pytest.mark.parametrize("kind,target_kind", CASES)
def test_zero_error_at_truth(kind, target_kind):
    obs = exact(kind, target_kind)
    (factor,) = kinds.to_factors(obs, Ctx())
    assert factor.error(_values()) == pytest.approx(0.0, abs=1e-12)


@pytest.mark.parametrize("kind,target_kind", [c for c in CASES if c[0] in ("range_bearing", "relative_position",
                                                                            "relative_pose")])
def test_perturbed_pose_is_recovered(kind, target_kind):
    """The observer's pose, perturbed, comes back from the measurement plus priors on the rest."""
    obs = exact(kind, target_kind)
    graph = gtsam.NonlinearFactorGraph()
    graph.add(kinds.to_factors(obs, Ctx())[0])
    tight = gtsam.noiseModel.Isotropic.Sigma(3, 1e-4)
    graph.add(gtsam.PriorFactorPose2(2, TGT_POSE, tight))
    graph.add(gtsam.PriorFactorPoint2(3, LANDMARK, gtsam.noiseModel.Isotropic.Sigma(2, 1e-4)))
    # the measurement fixes 2 or 3 DOF of the observer; pin the rest by a weak prior at truth
    graph.add(gtsam.PriorFactorPose2(1, OBS_POSE, gtsam.noiseModel.Diagonal.Sigmas(np.array([10.0, 10.0, 0.001]))
                                     if kind != "relative_pose" else gtsam.noiseModel.Isotropic.Sigma(3, 100.0)))
    start = _values(obs_pose=OBS_POSE.compose(gtsam.Pose2(0.3, -0.2, 0.0 if kind != "relative_pose" else 0.1)))
    result = gtsam.LevenbergMarquardtOptimizer(graph, start).optimize()
    got = result.atPose2(1)
    assert np.allclose([got.x(), got.y(), got.theta()], [OBS_POSE.x(), OBS_POSE.y(), OBS_POSE.theta()], atol=1e-3)


@pytest.mark.parametrize("target_kind", ["robot", "landmark"])
def test_custom_factor_jacobians_match_finite_differences(target_kind):
    obs = exact("relative_position", target_kind)
    obs = RelativePosition(robot="a", stamp_ns=1, target=obs.target, target_kind=target_kind, xy_m=(0.3, -0.4),
                           cov_2x2=obs.cov_2x2)
    (factor,) = kinds.to_factors(obs, Ctx())
    values = _values()
    lin = factor.linearize(values)
    a, b = lin.jacobian()
    sigma_inv = np.linalg.cholesky(np.linalg.inv(np.asarray(obs.cov_2x2))).T  # whitening
    keys = [1, 2 if target_kind == "robot" else 3]
    eps = 1e-6
    for col, key in enumerate(keys):
        dim = 3 if key != 3 else 2
        numeric = np.zeros((2, dim))
        for d in range(dim):
            delta = np.zeros(dim)
            delta[d] = eps
            vp, vm = gtsam.Values(values), gtsam.Values(values)
            if key == 3:
                vp.update(3, LANDMARK + delta)
                vm.update(3, LANDMARK - delta)
            else:
                p = values.atPose2(key)
                vp.update(key, p.retract(delta))
                vm.update(key, p.retract(-delta))
            numeric[:, d] = (factor.unwhitenedError(vp) - factor.unwhitenedError(vm)) / (2 * eps)
        lo = sum(3 if k != 3 else 2 for k in keys[:col])
        analytic = np.linalg.solve(sigma_inv, a[:, lo:lo + dim])
        assert np.allclose(analytic, numeric, atol=1e-6), (key, analytic, numeric)


@pytest.mark.parametrize("make,field", [
    (lambda: Range(robot="a", stamp_ns=1, target="b", range_m=float("nan"), sigma_m=0.1), "range_m"),
    (lambda: Range(robot="a", stamp_ns=1, target="b", range_m=1.0, sigma_m=-0.1), "sigma_m"),
    (lambda: Range(robot="", stamp_ns=1, target="b", range_m=1.0, sigma_m=0.1), "robot"),
    (lambda: Range(robot="a", stamp_ns=1, target="a", range_m=1.0, sigma_m=0.1), "target"),
    (lambda: Bearing(robot="a", stamp_ns=1, target="b", bearing_rad=float("inf"), sigma_rad=0.1), "bearing_rad"),
    (lambda: RelativePose(robot="a", stamp_ns=1, target="b", pose_xyt=(0, 0, 0),
                          cov_3x3=((1, 0, 0), (0, -1, 0), (0, 0, 1))), "cov_3x3"),
    (lambda: RelativePosition(robot="a", stamp_ns=1, target="b", xy_m=(0, 0), cov_2x2=((1, 2), (0, 1))), "cov_2x2"),
    (lambda: Odometry(robot="a", stamp_ns=1, start_ns=5, twist=(0, 0, 0), twist_psd_3x3=diag(1, 1, 1)), "start_ns"),
    (lambda: Odometry(robot="a", stamp_ns=9, start_ns=5), "twist"),
    (lambda: LandmarkPosition(robot="map", stamp_ns=1, landmark="bad id!", xy_m=(0, 0), cov_2x2=diag(1, 1)), "landmark"),
    (lambda: RangeBearing(robot="a", stamp_ns=-1, target="b", range_m=1, bearing_rad=0, sigma_range_m=1,
                          sigma_bearing_rad=1), "stamp_ns"),
])
def test_validation_names_field_and_value(make, field):
    with pytest.raises(ValidationError) as info:
        make()
    assert info.value.field.startswith(field)
    assert field in str(info.value)


def test_decode_refuses_unknown_kind_and_garbage():
    with pytest.raises(DecodeError, match="unknown kind"):
        codec.decode(b'{"kind": "teleport", "schema_version": 1}')
    with pytest.raises(DecodeError, match="not JSON"):
        codec.decode(b"\xff\x00")
    with pytest.raises(DecodeError, match="larger than"):
        codec.decode(b" " * (codec.MAX_MESSAGE_BYTES + 1))
    with pytest.raises(ValidationError, match="range_m"):
        codec.decode(b'{"kind":"range","schema_version":1,"robot":"a","stamp_ns":1,"target":"b",'
                     b'"range_m":NaN,"sigma_m":0.1}')


def test_odometry_fraction_and_composition_match_gtsam():
    """exp_xyt equals Pose2.Expmap; composing two halves of a constant twist equals the whole."""
    xi = np.array([0.4, 0.05, 0.9])
    p = gtsam.Pose2.Expmap(xi)
    assert np.allclose(exp_xyt(xi), [p.x(), p.y(), p.theta()], atol=1e-12)
    half, s = exp_xyt(xi / 2), np.eye(3) * 0.01
    whole, cov = compose(half, s, half, s)
    assert np.allclose(whole, [p.x(), p.y(), p.theta()], atol=1e-12)
    # covariance transport agrees with GTSAM's adjoint
    adj = gtsam.Pose2(*half).inverse().AdjointMap()
    assert np.allclose(cov, adj @ s @ adj.T + s, atol=1e-12)


def test_adjoints_match_gtsam():
    """adjoint / adjoint_inverse equal Pose2.AdjointMap of T and T^-1, and T Exp(e) = Exp(Ad(T) e) T."""
    from fleetloc.factors.odometry import adjoint, adjoint_inverse

    t = (1.3, -0.4, 2.2)
    pose = gtsam.Pose2(*t)
    assert np.allclose(adjoint(*t), pose.AdjointMap(), atol=1e-12)
    assert np.allclose(adjoint_inverse(*t), pose.inverse().AdjointMap(), atol=1e-12)
    e = np.array([0.02, -0.01, 0.03])
    left = gtsam.Pose2.Expmap(adjoint(*t) @ e).compose(pose)
    right = pose.compose(gtsam.Pose2.Expmap(e))
    assert np.allclose(gtsam.Pose2.Logmap(left.between(right)), 0.0, atol=1e-12)


def test_an_id_with_a_trailing_newline_is_refused():
    """Python's `$` matches before a final newline: the id check must not let "r1\\n" through."""
    from fleetloc.factors.base import check_id
    from fleetloc.factors.errors import ValidationError

    check_id("robot", "r1")
    for bad in ("r1\n", "\nr1", "r 1", "", "x" * 65):
        with pytest.raises(ValidationError):
            check_id("robot", bad)
