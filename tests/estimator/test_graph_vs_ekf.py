"""The online graph against the EKF where the noise model is exactly right (simulated team).

With the same information (every start pose given) and the data drawn from the very noise model both
use, the online iSAM2 estimate and the invariant EKF approximate the same posterior, so neither should
lead. A regression in the graph's online path (time association, gate, node placement, the estimate
carried from the latest node) shows up here as a lost ratio; on MRCLAM, where the model is only
identified, the two differ by a few percent either way.
"""

from __future__ import annotations

import numpy as np

from fleetloc.datasets.sim_team import SimNoise, simulate_team
from fleetloc.estimator.baselines.ekf_cl import CooperativeEKF
from fleetloc.estimator.graph_config import GraphConfig
from fleetloc.estimator.graph_methods import Isam2Method
from fleetloc.estimator.metrics import evaluate
from fleetloc.estimator.replay import eval_stamps, run_online


def test_online_graph_is_level_with_the_ekf_on_a_correct_model():
    """Five robots, four landmarks, 120 s, four seeds: isam2 given every start within 2% of the EKF's
    ATE and pairwise RMSE (RMS over the seeds; measured 0.999x / 0.997x over eight seeds)."""
    errors = {"ekf": [], "isam2": []}
    for seed in range(4):
        sc = simulate_team(5, 120.0, seed=seed, noise=SimNoise(), n_landmarks=4)
        robots = sorted(sc.initial_poses)
        stamps = eval_stamps(sc.start_ns, sc.end_ns, 1.0)
        cfg = GraphConfig(reference_robot="r0", reference_pose=sc.initial_poses["r0"],
                          known_starts=tuple(sorted((r, tuple(p)) for r, p in sc.initial_poses.items())))
        for name, method in (("ekf", CooperativeEKF(sc.initial_poses, error_frame="world")), ("isam2", Isam2Method(cfg))):
            r = evaluate(run_online(method, sc, stamps, robots)[0], sc.truth, eval_stamps_ns=stamps)
            assert r["coverage"] == 1.0
            errors[name].append((r["ate_rmse_m"], r["pairwise_rmse_m"]))
    ekf, graph = (np.sqrt((np.array(errors[n]) ** 2).mean(axis=0)) for n in ("ekf", "isam2"))
    assert ekf[0] < 0.05 and ekf[1] < 0.1  # both far better than dead reckoning (metres here)
    ratio = graph / ekf
    assert np.all(ratio <= 1.02), ratio
