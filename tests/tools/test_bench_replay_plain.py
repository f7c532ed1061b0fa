"""The benchmark's second baseline (tools.bench_replay): the hand-written loop rebuilds, from plain
data, exactly the factors fleetloc gave iSAM2 — same types, keys and error at the same values."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from fleetloc.estimator.graph_methods import Isam2Method
from fleetloc.estimator.replay import eval_stamps, graph_config_for, run_online
from fleetloc.tools.bench_replay import (KERNELS, FactorSpec, _noise_spec, _raw_loop_building_factors, factor_spec,
                                         to_plain)
from fleetloc.tools.sources import load_source


def _recorded(mode: str) -> tuple[list, gtsam.ISAM2]:
    data = load_source("sample:mrclam6", mode)
    method = Isam2Method(graph_config_for(data))
    method.graph.recorder = calls = []
    run_online(method, data, eval_stamps(data.start_ns, data.end_ns, 1.0), sorted(data.initial_poses))
    return calls, method.graph.isam


@pytest.mark.parametrize("mode", ["landmarks", "relative"])
def test_rebuilt_factors_are_the_recorded_ones(mode):
    calls, isam = _recorded(mode)
    plain = to_plain(calls)
    assert plain.prebuilt_fallback == 0 and plain.factors > 1000
    initial = gtsam.Values()  # every variable at its initial guess, and at iSAM2's final estimate
    for call in calls:
        if call[0] == "update":
            initial.insert(call[2])
    points = [initial, isam.calculateEstimate()]
    robust = 0
    for call, rebuilt in zip(calls, plain.calls):
        if call[0] != "update":
            assert rebuilt == call
            continue
        graph, specs = call[1], rebuilt[1]
        assert len(specs) == graph.size() and rebuilt[3] == call[3]
        for i, spec in enumerate(specs):
            f, g = graph.at(i), spec.build()
            assert type(g) is type(f) and list(g.keys()) == list(f.keys())
            robust += spec.noise.robust is not None
            for values in points:
                assert g.error(values) == pytest.approx(f.error(values), rel=1e-9, abs=1e-12)
        assert [k for k, _, _ in rebuilt[2]] == list(call[2].keys())
        for key, is_pose, v in rebuilt[2]:
            want = call[2].atPose2(key) if is_pose else call[2].atVector(key)
            got = gtsam.Pose2(*v) if is_pose else np.array(v)
            assert (got.equals(want, 1e-12) if is_pose else np.array_equal(got, want))  # theta -> Rot2: to rounding
    assert robust > 0  # the robust kernel is part of what was rebuilt


@pytest.mark.parametrize("name", sorted(KERNELS))
def test_robust_kernels_round_trip(name):
    base = gtsam.noiseModel.Gaussian.Covariance(np.array([[0.04, 0.01], [0.01, 0.09]]))
    spec = _noise_spec(gtsam.noiseModel.Robust.Create(KERNELS[name].Create(2.5), base))
    assert spec.robust == (name, 2.5) and np.allclose(spec.cov, base.covariance(), rtol=1e-12)


def test_a_factor_without_plain_form_is_kept_prebuilt_and_counted():
    noise = gtsam.noiseModel.Isotropic.Sigma(2, 0.1)

    def error(this: gtsam.CustomFactor, values: gtsam.Values, jacobians: list | None) -> np.ndarray:
        if jacobians is not None:
            jacobians[0] = np.eye(2)
        return values.atPoint2(1) - 1.0

    custom = gtsam.CustomFactor(noise, [1], error)
    assert factor_spec(custom) is None
    graph = gtsam.NonlinearFactorGraph()
    graph.add(custom)
    graph.add(gtsam.BetweenFactorPoint2(1, 2, np.array([1.0, 0.0]), noise))  # not known to the plain form either
    values = gtsam.Values()
    values.insert(1, np.array([0.5, 0.0]))
    values.insert(2, np.array([1.5, 0.0]))
    plain = to_plain([("update", graph, values, [])])
    assert plain.prebuilt_fallback == 2 and plain.fallback_kinds == ("BetweenFactorPoint2", "CustomFactor")
    assert not any(isinstance(s, FactorSpec) for s in plain.calls[0][1])
    assert _raw_loop_building_factors(plain, gtsam.ISAM2Params()) > 0  # the prebuilt ones go in as they are


def test_bench_reports_both_baselines():
    """run_bench's JSON: the strict baseline (overhead_vs_raw_gtsam), and the building-factors one next to it."""
    from fleetloc.tools.bench_replay import run_bench

    out = run_bench("sample:mrclam6", "landmarks", repeats=1)
    assert out["overhead_vs_raw_gtsam"] == pytest.approx(out["fleetloc_wall_s"] / out["raw_gtsam_wall_s"])
    building = out["raw_gtsam_building_factors_wall_s"]
    assert out["overhead_vs_raw_gtsam_building_factors"] == pytest.approx(out["fleetloc_wall_s"] / building)
    assert len(out["raw_gtsam_building_factors_walls_s"]) == 1 and building > 0
    assert out["factors"] > 1000 and out["factors_prebuilt_fallback"] == 0
    assert out["factors_prebuilt_fallback_kinds"] == []
