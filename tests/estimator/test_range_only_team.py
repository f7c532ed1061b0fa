"""A team that only measures ranges (UWB) merges into one frame (estimator.range_bootstrap) and is
then localised by the shared graph: the simulated team of datasets.sim_team with each range-bearing
reduced to its range, the graph given r0's start only."""

from __future__ import annotations

import dataclasses

import pytest

from fleetloc.datasets.outliers import inject_outliers
from fleetloc.datasets.sim_team import SimNoise, ranges_only, simulate_team
from fleetloc.estimator.baselines.dead_reckoning import DeadReckoning
from fleetloc.estimator.graph_config import GraphConfig
from fleetloc.estimator.graph_methods import Isam2Method
from fleetloc.estimator.metrics import evaluate
from fleetloc.estimator.replay import eval_stamps, run_online


def _range_only_team(seed: int, outliers: float = 0.0):
    sc = simulate_team(4, 60.0, seed=seed, noise=SimNoise())
    obs = ranges_only(sc.observations, SimNoise().sigma_range_m)
    if outliers:
        obs, n = inject_outliers(obs, outliers, seed, sorted(sc.initial_poses))
        assert n > 0
    return dataclasses.replace(sc, observations=obs)


def _run(sc):
    robots, stamps = sorted(sc.initial_poses), eval_stamps(sc.start_ns, sc.end_ns, 1.0)
    method = Isam2Method(GraphConfig(reference_robot="r0", reference_pose=sc.initial_poses["r0"]))
    graph = evaluate(run_online(method, sc, stamps, robots)[0], sc.truth, eval_stamps_ns=stamps)
    dr = evaluate(run_online(DeadReckoning(sc.initial_poses), sc, stamps, robots)[0], sc.truth, eval_stamps_ns=stamps)
    return method.graph, graph, dr


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_a_range_only_team_merges_and_beats_dead_reckoning_from_one_known_start(seed):
    """Every robot links (measured: at 13-27 s of 60), the estimate is consistent (NEES 1.04-1.13)
    and beats dead reckoning that was given every start (ATE 0.24 m against 0.34-0.59 m)."""
    sc = _range_only_team(seed)
    graph, est, dr = _run(sc)
    assert graph.linked == set(sc.initial_poses) and graph.stats["islands_merged"] == 3
    assert est["coverage"] > 0.5
    assert 0.3 < est["nees"] < 3.0
    assert est["ate_rmse_m"] < dr["ate_rmse_m"] and est["pairwise_rmse_m"] < dr["pairwise_rmse_m"]


@pytest.mark.parametrize(("seed", "fraction"), [(2, 0.1), (1, 0.2), (3, 0.2)])
def test_misassociated_ranges_do_not_merge_a_robot_into_a_wrong_frame(seed, fraction):
    """A tenth or a fifth of the ranges name a wrong robot: every robot still links, and none is put
    metres off, as a wrong frame does. Without try_solve's confirmation these three runs each merged
    a robot with its heading about 3.7 rad off (the robot's ATE 3.9-4.6 m; clean, the team's is
    0.10-0.25 m). Measured with it over seeds 0-7 at both fractions: every island merges, every
    robot's ATE 0.17-0.39 m."""
    graph, dirty, _ = _run(_range_only_team(seed, outliers=fraction))
    assert graph.stats["islands_merged"] == 3
    assert max(v["ate_rmse_m"] for v in dirty["per_robot"].values()) < 0.6


def test_late_odometry_of_a_range_only_island_in_bounded_mode():
    """Bounded mode (lag 3 s): odometry of the islands' robots arriving 0.9 s late makes each island
    rebuild its ranges; those whose linked robot's nodes left the window are dropped, not read
    (they raised "stamp before its first odometry"); every island still merges."""
    from fleetloc.factors import Odometry

    for seed in (0, 2):
        sc = _range_only_team(seed)
        t0 = sc.start_ns
        late = [o for o in sc.observations if isinstance(o, Odometry) and o.robot != "r0"
                and 14e9 < o.stamp_ns - t0 < 16e9]
        held, stream, late_ids = sorted(late, key=lambda o: o.stamp_ns), [], set(map(id, late))
        for o in (o for o in sc.observations if id(o) not in late_ids):
            while held and held[0].stamp_ns + 0.9e9 <= o.stamp_ns:
                stream.append(held.pop(0))
            stream.append(o)
        sc = dataclasses.replace(sc, observations=stream + held)
        robots, stamps = sorted(sc.initial_poses), eval_stamps(sc.start_ns, sc.end_ns, 1.0)
        method = Isam2Method(GraphConfig(reference_robot="r0", reference_pose=sc.initial_poses["r0"], lag_s=3.0))
        est = evaluate(run_online(method, sc, stamps, robots)[0], sc.truth, eval_stamps_ns=stamps)
        assert method.graph.stats["islands_merged"] == 3 and method.graph.stats["segment_reintegrated"] > 0
        assert est["ate_rmse_m"] < 0.4
