"""Each robot's link to the reference frame, as the graph reports it and as truth scores it.

A robot's odometry frame is its pose at its first node (the frame its dead reckoning starts from, at
stamp `origin_ns`); ref_T_odom is that frame in the reference frame, an output of the graph with its
marginal covariance P (GTSAM's Pose2 body tangent, like every covariance here). `graph_links` lists,
per robot: when it linked (the newest stamp the graph had seen when its alignment completed, or its
first node's when its start was given), by what ("start given", "relative pose", "point alignment",
"range alignment"), ref_T_odom and its 1-sigma.

`score_links` compares that with truth: the true ref_T_odom is the robot's true pose at `origin_ns`
(truth is in the reference frame: a dataset's reference start is its true pose, a live log's truth
is mapped there by transports.log_source), and with e = Log(ref_T_odom_est^-1 ref_T_odom_true):
error_m = |t_est - t_true|, error_deg = wrap(theta_est - theta_true), nees = e^T P^-1 e / 3 (per
degree of freedom, like the report's NEES; one draw, so only a gross value means much).
"""

from __future__ import annotations

import math

import numpy as np

from fleetloc.estimator.metrics import nees_per_dof, truth_at, wrap_angle
from fleetloc.estimator.types import Trajectory

#: truth may be interpolated across at most this gap [s] at a robot's origin stamp
TRUTH_GAP_S = 1.0


def graph_links(graph) -> dict[str, dict]:
    """{robot: {linked_at_ns, by, origin_ns, ref_T_odom [x m, y m, theta rad], sigma [m, m, rad] or
    None}} for every linked robot of a SharedGraph (module docstring)."""
    out: dict[str, dict] = {}
    links = graph.links()
    for robot in sorted(graph.linked):
        frame, link = graph.ref_T_odom(robot), links.get(robot)
        if frame is None or link is None:
            continue
        pose, cov = frame
        sigma = None if cov is None else [float(math.sqrt(max(v, 0.0))) for v in np.diag(cov)]
        out[robot] = {"linked_at_ns": link.linked_at_ns, "by": link.by, "origin_ns": link.origin_ns,
                      "ref_T_odom": [float(v) for v in pose], "sigma": sigma,
                      "cov": None if cov is None else np.asarray(cov, dtype=float).tolist()}
    return out


def score_links(links: dict[str, dict], truth: dict[str, Trajectory], start_ns: int) -> dict[str, dict]:
    """Each link of `graph_links` with linked_at_s (since start_ns) and, where truth covers the
    robot's origin stamp, error_m, error_deg and nees (module docstring; None without truth or
    covariance), in the order the robots joined (ties by name). The full covariance is dropped: sigma
    stays."""
    scored: dict[str, dict] = {}
    for robot, link in sorted(links.items(), key=lambda kv: (kv[1]["linked_at_ns"], kv[0])):
        entry = {k: v for k, v in link.items() if k != "cov"}
        entry["linked_at_s"] = (link["linked_at_ns"] - start_ns) * 1e-9
        entry.update(error_m=None, error_deg=None, nees=None)
        if robot in truth:
            true_xyt, ok = truth_at(truth[robot], np.array([link["origin_ns"]]), max_gap_s=TRUTH_GAP_S)
            if ok[0]:
                est = np.array(link["ref_T_odom"], dtype=float)
                entry["error_m"] = float(np.hypot(*(est[:2] - true_xyt[0, :2])))
                entry["error_deg"] = float(np.degrees(wrap_angle(est[2] - true_xyt[0, 2])))
                if link.get("cov") is not None:
                    one = Trajectory(np.array([link["origin_ns"]]), est[None, :], np.array([link["cov"]]))
                    terms = nees_per_dof(one, true_xyt, np.array([True]))
                    entry["nees"] = float(terms[0]) if len(terms) else None
        scored[robot] = entry
    return scored
