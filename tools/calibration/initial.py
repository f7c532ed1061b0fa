"""A starting point for the calibration solve, without any start pose the graph is not given.

The reference robot (relative mode) starts at its given pose; every other robot's odometry frame is
found as the graph finds it (docs/architecture.md §5.4): point correspondences from range-bearing
measurements (estimator.bootstrap.Aligner: RANSAC + Kabsch), or ranges to placed points for a
range-only sensor (estimator.range_bootstrap.RangeAligner). Only a robot's earliest
ALIGN_POINTS correspondences are used, while its dead reckoning has not drifted yet.

Then the problem is solved over growing horizons (HORIZONS_S, then the whole run): each stage starts
the nodes it adds from the last solved node by the current dead reckoning, so a long uncalibrated
odometry drift never has to be undone by one Gauss-Newton step, and robots are placed as soon as the
measurements so far tie them to something already placed.
"""

from __future__ import annotations

import numpy as np

from fleetloc.estimator.bootstrap import Aligner, apply
from fleetloc.tools.calibration.odometry_model import DeadReckoning, compose, relative
from fleetloc.tools.calibration.gauss_newton import optimise
from fleetloc.tools.calibration.solver import Evaluator, Solution
from fleetloc.estimator.range_bootstrap import RangeAligner, RangeEvidence

HORIZONS_S = (30.0, 120.0, 480.0)
ALIGN_POINTS = 40
STAGE_ITERATIONS = 4


def pose_at(ev: Evaluator, sol: Solution, drs: list[DeadReckoning], robot: int, stamps_ns: np.ndarray) -> np.ndarray:
    """A placed robot's pose at stamps: its nearest node carried by the dead reckoning."""
    nodes = ev.nodes[robot]
    i = np.clip(np.searchsorted(nodes, stamps_ns), 1, len(nodes) - 1)
    i = np.where(np.abs(nodes[i] - stamps_ns) < np.abs(stamps_ns - nodes[i - 1]), i, i - 1)
    d = relative(drs[robot].at(nodes[i]), drs[robot].at(stamps_ns))
    return compose(sol.poses[robot][i], d)


def _place(ev: Evaluator, sol: Solution, drs: list[DeadReckoning], j: int) -> tuple[float, float, float] | None:
    """ref_T_odom of robot j from the measurements within the horizon, or None (module docstring)."""
    m = ev.problem.measurements
    ok = ev.in_span & (m.stamp_ns <= sol.horizon_ns)
    mine = ok & (m.observer == j) & ((m.target < 0) | sol.placed[np.maximum(m.target, 0)])
    seen = ok & (m.target == j) & sol.placed[m.observer]
    idx = np.sort(np.concatenate([np.flatnonzero(mine), np.flatnonzero(seen)]))[:ALIGN_POINTS * 3]
    if len(idx) < 5:
        return None
    t = m.stamp_ns[idx]
    own = drs[j].at(t)
    ref = np.zeros((len(idx), 2))
    other = np.where(m.observer[idx] == j, m.target[idx], m.observer[idx])
    ref[:] = m.landmark_xy[idx]
    for k in np.unique(other[other >= 0]):
        s = other == k
        ref[s] = pose_at(ev, sol, drs, int(k), t[s])[:, :2]
    if not m.has_bearing:
        ra = RangeAligner()
        for i, row in enumerate(idx):
            ra.add(RangeEvidence(ref[i], own[i, :2], float(m.range_m[row]), 0.1))
        return ra.solve()
    al = Aligner(max_points=ALIGN_POINTS)
    count = 0
    for i, row in enumerate(idx):
        q = m.range_m[row] * np.array([np.cos(m.bearing_rad[row]), np.sin(m.bearing_rad[row])])
        if m.observer[row] == j:  # j sees a placed point: that point in j's odometry frame
            p_odom = apply(tuple(own[i]), q[None])[0]
            p_ref = ref[i]
        else:  # a placed robot sees j
            p_ref = apply(tuple(pose_at(ev, sol, drs, int(m.observer[row]), t[i:i + 1])[0]), q[None])[0]
            p_odom = own[i, :2]
        al.add(p_ref, p_odom)
        count += 1
        if count >= ALIGN_POINTS:
            break
    return al.solve()


def initial_solution(ev: Evaluator, theta: np.ndarray) -> Solution:
    """Solve the problem stage by stage over growing horizons (module docstring)."""
    p = ev.problem
    n = len(p.robots)
    start, end = p.start_ns, p.end_ns
    poses = [np.zeros((len(t), 3)) for t in ev.nodes]
    sol = Solution(poses, theta.copy(), np.zeros(n, dtype=bool), start)
    if ev.ref >= 0 and p.reference_pose is not None:
        drs = ev.dead_reckoning(theta)
        sol.poses[ev.ref] = compose(np.tile(p.reference_pose, (len(ev.nodes[ev.ref]), 1)), drs[ev.ref].at(ev.nodes[ev.ref]))
        sol.placed[ev.ref] = True
    solved = [0] * n
    horizons = [h for h in HORIZONS_S if start + h * 1e9 < end] + [None]
    for h in horizons:
        sol.horizon_ns = end if h is None else start + round(h * 1e9)
        drs = ev.dead_reckoning(sol.theta)
        for k in range(n):  # extend the solved nodes by dead reckoning
            if sol.placed[k] and 0 < solved[k] < len(ev.nodes[k]):
                last = solved[k] - 1
                d = relative(drs[k].at(ev.nodes[k][last:last + 1]).repeat(len(ev.nodes[k]) - last, 0),
                             drs[k].at(ev.nodes[k][last:]))
                sol.poses[k][last:] = compose(np.tile(sol.poses[k][last], (len(d), 1)), d)
        changed = True
        while changed:  # placing one robot can tie another to it
            changed = False
            for k in range(n):
                if sol.placed[k]:
                    continue
                frame = _place(ev, sol, drs, k)
                if frame is not None:
                    sol.poses[k] = compose(np.tile(frame, (len(ev.nodes[k]), 1)), drs[k].at(ev.nodes[k]))
                    sol.placed[k] = True
                    changed = True
        if sol.placed.any():
            sol, _ = optimise(ev, sol, STAGE_ITERATIONS if h is not None else 3)
        solved = ev.active_nodes(sol)
    return sol
