"""The kind registry: every kind's knowledge comes from its module's SPEC, and a new kind is one module.

The last test is docs/adding_a_kind.md done for real: a kind module that no file of fleetloc names
is found by the registry and is then decoded, validated, turned into factors, linearised, linked and
drawn by the unchanged codec, graph factors, measurement model, island linking and rerun sink.
"""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from pathlib import Path

import gtsam
import numpy as np
import pytest

import fleetloc.factors as kinds
from fleetloc.estimator import measurement_model
from fleetloc.estimator.islands import link_evidence
from fleetloc.estimator.range_bootstrap import RangeEvidence
from fleetloc.factors import Odometry, Range, codec, registry
from fleetloc.factors.base import Observation, diag
from fleetloc.factors.spec import KindSpec, MeasurementModel, TargetRange
from fleetloc.transports.rerun_sink import measurement_line
from fixed_context import Ctx

OBSERVER, TARGET = gtsam.Pose2(1.0, -2.0, 0.7), gtsam.Pose2(3.5, 0.5, -1.2)


def test_every_kind_is_declared_next_to_its_dataclass():
    for spec in registry.specs():
        assert spec.kind == spec.cls.KIND
        assert sys.modules[spec.cls.__module__].SPEC is spec


def test_the_consumers_read_the_registry():
    specs = registry.specs()
    assert list(codec.KINDS.items()) == [(s.kind, s.cls) for s in specs]
    assert measurement_model.DIMENSION == {s.cls: s.model.dimension for s in specs if s.model is not None}
    assert set(measurement_model.SUPPORTED) == {s.cls for s in specs if s.model is not None}
    assert [s.kind for s in specs if s.to_factors is None] == ["odometry"]
    assert {s.kind for s in specs if s.places is None} == {"odometry", "landmark_position"}


def test_the_range_kind_end_to_end():
    """The worked example of docs/adding_a_kind.md, one consumer at a time."""
    r = float(np.hypot(*OBSERVER.transformTo(TARGET.translation())))
    obs = Range(robot="a", target="b", stamp_ns=5, range_m=r, sigma_m=0.1)
    assert registry.spec_of(obs) is sys.modules["fleetloc.factors.range"].SPEC
    assert codec.decode(codec.encode(obs)) == obs
    (factor,) = kinds.to_factors(obs, Ctx())
    values = gtsam.Values()
    values.insert(1, OBSERVER)
    values.insert(2, TARGET)
    assert factor.error(values) == pytest.approx(0.0, abs=1e-12)
    lin = measurement_model.linearize(obs, (OBSERVER.x(), OBSERVER.y(), OBSERVER.theta()),
                                      (TARGET.x(), TARGET.y(), TARGET.theta()))
    assert lin.y.shape == (1,) and lin.y[0] == pytest.approx(0.0, abs=1e-12) and lin.H.shape == (1, 6)
    np.testing.assert_allclose(lin.H, factor.linearize(values).jacobian()[0] * 0.1, atol=1e-12)  # unwhitened
    evidence = link_evidence(obs, False, OBSERVER, TARGET)
    assert isinstance(evidence, RangeEvidence) and evidence.range_m == r
    _, end = measurement_line(obs, (OBSERVER.x(), OBSERVER.y(), OBSERVER.theta()), TARGET.translation())
    np.testing.assert_allclose(end, TARGET.translation(), atol=1e-12)


def test_a_kind_without_factors_or_a_model_says_so():
    odo = Odometry(robot="a", stamp_ns=2_000_000_000, start_ns=1_000_000_000, twist=(0.1, 0.0, 0.0),
                   twist_psd_3x3=diag(0.01, 0.01, 0.01))
    with pytest.raises(TypeError, match="odometry has no factors"):
        kinds.to_factors(odo, Ctx())
    with pytest.raises(TypeError, match="no measurement model for Odometry"):
        measurement_model.linearize(odo, (0.0, 0.0, 0.0), (1.0, 0.0, 0.0))
    assert measurement_line(odo, (0.0, 0.0, 0.0)) is None


def test_a_class_no_module_declares_is_refused():
    class Stray(Observation):
        KIND = "stray"

    with pytest.raises(TypeError, match="Stray is not an observation kind"):
        registry.spec_of(Stray(robot="a", stamp_ns=1))


def test_a_spec_states_one_measurement_form():
    with pytest.raises(TypeError, match="exactly one"):
        MeasurementModel(dimension=1)
    with pytest.raises(TypeError, match="exactly one"):
        MeasurementModel(dimension=1, of_point=print, of_poses=print)
    with pytest.raises(TypeError, match="Observation subclass"):
        KindSpec(cls=int, to_factors=None, model=None, places=None)
    assert TargetRange(2.0, 0.1).drawn_line((0.0, 0.0, 0.0), None) is None


#: a kind no file of fleetloc names: a two-way time-of-flight radio (round trip t = 2 |q| / c + n,
#: n ~ N(0, sigma_s^2)), written as docs/adding_a_kind.md says
TWO_WAY_RANGE = '''
"""Round-trip time of flight to a robot or landmark: t = 2 |q| / C + n, n ~ N(0, sigma_s^2) [s]."""

from __future__ import annotations

from dataclasses import dataclass

import gtsam
import numpy as np

from fleetloc.factors.base import TargetedObservation, check_finite
from fleetloc.factors.context import FactorContext, target_key
from fleetloc.factors.errors import ValidationError
from fleetloc.factors.spec import KindSpec, MeasurementModel, PointTerms, TargetRange, polar_rows

C_M_PER_S = 299_792_458.0


@dataclass(frozen=True, kw_only=True)
class TwoWayRange(TargetedObservation):
    KIND = "two_way_range"

    tof_s: float
    sigma_s: float

    def validate(self) -> None:
        check_finite("tof_s", self.tof_s)
        if self.tof_s < 0:
            raise ValidationError("tof_s", self.tof_s, "must be >= 0")
        check_finite("sigma_s", self.sigma_s, positive=True)


def to_factors(obs: TwoWayRange, ctx: FactorContext) -> list[gtsam.NonlinearFactor]:
    noise = ctx.robust(gtsam.noiseModel.Isotropic.Sigma(1, 0.5 * C_M_PER_S * obs.sigma_s))
    a = ctx.pose_key(obs.robot, obs.stamp_ns)
    b = target_key(ctx, obs.target, obs.target_kind, obs.stamp_ns)
    cls = gtsam.RangeFactor2D if obs.target_kind == "landmark" else gtsam.RangeFactorPose2
    return [cls(a, b, 0.5 * C_M_PER_S * obs.tof_s, noise)]


def innovation(obs: TwoWayRange, qx: float, qy: float) -> PointTerms:
    r, (dx, dy), _ = polar_rows(qx, qy)
    k = 2.0 / C_M_PER_S
    return [obs.tof_s - k * r], [(k * dx, k * dy)], np.array([[obs.sigma_s**2]])


def places(obs: TwoWayRange) -> TargetRange:
    return TargetRange(0.5 * C_M_PER_S * obs.tof_s, 0.5 * C_M_PER_S * obs.sigma_s)


SPEC = KindSpec(cls=TwoWayRange, to_factors=to_factors, model=MeasurementModel(dimension=1, of_point=innovation),
                places=places)
'''

#: run in a fresh interpreter: the kind's directory joins the fleetloc.factors package's __path__
#: before anything reads the registry (what a second directory of the package would be), and the
#: test process's own registry stays as it is
USE_IT = '''
import json, sys
import gtsam, numpy as np
import fleetloc.factors as kinds
kinds.__path__.append(sys.argv[1])
from fleetloc.factors import ValidationError, codec
from fleetloc.estimator import measurement_model
from fleetloc.estimator.islands import link_evidence
from fleetloc.transports.rerun_sink import measurement_line

o, t = gtsam.Pose2(1.0, -2.0, 0.7), gtsam.Pose2(3.5, 0.5, -1.2)
r = float(np.hypot(*o.transformTo(t.translation())))
tof = 2.0 * r / 299_792_458.0
obs = codec.decode(json.dumps({"kind": "two_way_range", "schema_version": 1, "robot": "a", "target": "b",
                               "stamp_ns": 5, "tof_s": tof, "sigma_s": 1e-9}))
out = {"kind": type(obs).__name__, "schema": sorted(codec.json_schema("two_way_range")["required"])}
try:
    codec.from_dict(dict(codec.to_dict(obs), tof_s=-1.0))
except ValidationError as exc:
    out["refused"] = exc.field
(factor,) = kinds.to_factors(obs, type("Ctx", (), {"pose_key": lambda s, r, t: {"a": 1, "b": 2}[r],
                                                   "robust": lambda s, n: n})())
values = gtsam.Values()
values.insert(1, o)
values.insert(2, t)
out["factor_error"] = factor.error(values)
lin = measurement_model.linearize(obs, (o.x(), o.y(), o.theta()), (t.x(), t.y(), t.theta()))
out["y_s"], out["H_shape"] = float(lin.y[0]), list(lin.H.shape)
# the model's Jacobian is the range factor's, scaled from metres to seconds (2 / c) and unwhitened
out["H_vs_factor"] = float(np.max(np.abs(lin.H - factor.linearize(values).jacobian()[0] * 1e-9)))
out["dimension"] = measurement_model.DIMENSION[type(obs)]
out["link_range_m"] = link_evidence(obs, False, o, t).range_m - r
out["drawn_end_m"] = float(np.max(np.abs(measurement_line(obs, (o.x(), o.y(), o.theta()), t.translation())[1]
                                         - t.translation())))
print(json.dumps(out))
'''


def test_a_new_kind_is_one_module(tmp_path: Path):
    (tmp_path / "two_way_range.py").write_text(textwrap.dedent(TWO_WAY_RANGE))
    run = subprocess.run([sys.executable, "-c", USE_IT, str(tmp_path)], capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr
    out = json.loads(run.stdout)
    assert out["kind"] == "TwoWayRange" and out["refused"] == "tof_s"
    assert out["schema"] == sorted(["kind", "schema_version", "robot", "stamp_ns", "target", "tof_s", "sigma_s"])
    assert out["factor_error"] == pytest.approx(0.0, abs=1e-12)
    assert out["y_s"] == pytest.approx(0.0, abs=1e-18) and out["H_shape"] == [1, 6] and out["dimension"] == 1
    assert out["H_vs_factor"] < 1e-15
    assert out["link_range_m"] == pytest.approx(0.0, abs=1e-9) and out["drawn_end_m"] < 1e-9
