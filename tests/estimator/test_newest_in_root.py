"""GraphConfig.newest_in_root: each robot's newest node kept in the Bayes tree's root clique, and the
estimates' and the gate's marginals of those nodes read as blocks of ONE joint marginal per update
(estimator.backend.MarginalCache), equal to what the solver answers key by key."""

from __future__ import annotations

import numpy as np
import pytest

from fleetloc.datasets.sim_team import simulate_team
from fleetloc.estimator.fusion import FusionCore
from fleetloc.estimator.shared_graph import GraphConfig, SharedGraph


def _team_graph(lag_s: float | None, newest_in_root: bool, robots: int = 5, seconds: float = 20.0):
    sc = simulate_team(robots, seconds, meas_hz=5.0, max_targets=1, seed=3)
    g = SharedGraph(GraphConfig(reference_robot="r0", reference_pose=sc.initial_poses["r0"], lag_s=lag_s,
                                newest_in_root=newest_in_root))
    return sc, g


@pytest.mark.parametrize("lag_s", [None, 6.0])
def test_newest_marginals_are_blocks_of_one_joint_equal_to_the_solvers(lag_s):
    sc, g = _team_graph(lag_s, True)
    calls: list = []
    g.recorder = calls
    g.apply(sc.observations, flush_every_ns=200_000_000)
    if lag_s is not None:
        g.marginalize()  # a marginalisation orders by time; the newest nodes are brought back to the root
    assert g.linked == set(sc.initial_poses)
    del calls[:]
    newest = {r: g.tracks[r].node_keys[-1] for r in sorted(g.linked)}
    estimates = {r: g.estimate(r, g.tracks[r].node_stamps[-1], with_cov=True) for r in newest}
    # one joint of every robot's newest node, no marginal read key by key
    assert [c for c in calls if c[0] in ("cov", "joint")] == [("joint", tuple(sorted(newest.values())))]
    solver = g.isam if lag_s is None else g.isam.getISAM2()
    for r, key in newest.items():
        np.testing.assert_allclose(estimates[r].cov, solver.marginalCovariance(key), rtol=1e-9, atol=1e-15)
    a, b = sorted(newest.values())[:2]
    np.testing.assert_allclose(g.covariances.joint((a, b)).at(a, b), solver.jointMarginalCovariance([a, b]).at(a, b),
                               rtol=1e-9, atol=1e-15)


def test_a_node_outside_the_root_is_read_on_its_own_and_a_late_stamp_is_not_carried_for_the_gate():
    sc, g = _team_graph(None, True, robots=3, seconds=10.0)
    g.apply(sc.observations, flush_every_ns=200_000_000)
    track = g.tracks["r1"]
    old = track.node_keys[-3]
    np.testing.assert_allclose(g.covariances.marginal(old), g.isam.marginalCovariance(old), rtol=1e-12)
    assert g.covariances.carried_pose("r1", track.node_stamps[-1] + 1000).key == track.node_keys[-1]
    assert g.covariances.carried_pose("r1", track.node_stamps[-3]) is None  # late: the gate leaves it untested


def test_estimates_with_and_without_the_root_ordering_agree_within_a_fraction_of_their_sigma():
    """The ordering changes only the order of elimination (and so which variables iSAM2's partial
    relinearisation check visits): the estimates are the same within a small fraction of a sigma."""
    out = {}
    for flag in (False, True):
        sc, g = _team_graph(8.0, flag)
        core = FusionCore(g.config)
        for o in sc.observations:
            core.accept(o)
        t = sc.observations[0].stamp_ns
        while core.buffered:
            t += 40_000_000
            core.step(t)
        out[flag] = {r: core.estimate(r) for r in sorted(sc.initial_poses)}
    for r, a in out[False].items():
        b = out[True][r]
        sigma = np.sqrt(np.diag(np.asarray(a.cov_3x3)))
        assert np.all(np.abs(np.subtract(a.xyt, b.xyt)) <= 0.2 * sigma), r
        np.testing.assert_allclose(b.cov_3x3, a.cov_3x3, rtol=0.2)


def test_the_gate_takes_a_pair_outside_the_root_as_independent_instead_of_a_joint_through_it():
    sc, g = _team_graph(None, True, robots=3, seconds=10.0)
    g.apply(sc.observations, flush_every_ns=200_000_000)
    newest = sorted(g.tracks[r].node_keys[-1] for r in ("r0", "r1"))
    assert g.covariances.joint(tuple(newest)) is not None
    old = tuple(sorted((g.tracks["r0"].node_keys[-4], newest[1])))
    assert g.covariances.joint(old) is None
    # without the root ordering every joint is the solver's
    sc, plain = _team_graph(None, False, robots=3, seconds=10.0)
    plain.apply(sc.observations, flush_every_ns=200_000_000)
    a, b = plain.tracks["r0"].node_keys[-4], plain.tracks["r1"].node_keys[-1]
    assert plain.covariances.joint(tuple(sorted((a, b)))) is not None
