"""The server's import footprint: nothing heavy it does not use (its memory is a measured target)."""

from __future__ import annotations

import subprocess
import sys


def test_server_does_not_import_scipy_or_plotting():
    code = ("import sys, fleetloc.tools.serve, fleetloc.transports.server; "
            "print(sorted(m for m in ('scipy', 'matplotlib', 'torch', 'cv2') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=60)
    assert out.stdout.strip() == "[]", out.stdout


def test_the_gate_does_not_pull_in_scipy():
    """The innovation gate (on by default) takes its chi-square quantiles from estimator.gate, not
    scipy.stats (~60 MB in the server's resident memory)."""
    code = ("import sys; from fleetloc.datasets.sim_team import simulate_team; "
            "from fleetloc.estimator.shared_graph import GraphConfig, SharedGraph; "
            "sc = simulate_team(3, 10.0, seed=1); "
            "g = SharedGraph(GraphConfig(reference_robot='r0', reference_pose=sc.initial_poses['r0'])); "
            "[g.process(o) or (o.KIND != 'odometry' and g.flush()) for o in sc.observations]; "
            "print(g.stats['gate_verified'] > 0, 'scipy' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=60)
    assert out.stdout.strip() == "True False", out.stdout + out.stderr
