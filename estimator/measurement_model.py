"""Each measurement kind's innovation and Jacobians in closed form, at given poses.

The cooperative EKF's update (estimator.baselines.ekf_cl) and the graph's innovation gate
(estimator.gating) both linearise here, so the filter and the gate test a measurement on the same
terms. The graph's factors (factors/*.to_factors, GTSAM's own Jacobians) are the same models: a test
holds every kind here against its GTSAM factor's linearisation.

A kind's own part is its spec's MeasurementModel (factors.spec), declared in the kind's module next
to its dataclass (`innovation` there states h, dh/dq and R): either h as a function of q alone
(`of_point`: ranges, bearings, positions) or of both poses (`of_poses`: a relative pose). What every
point kind shares, the chain rule through q, is done here once. Observer pose T_o = (x, y, theta),
target a robot pose T_t or a landmark point p_l, perturbations on the right (GTSAM Pose2 tangent,
body frame: T_true = T Exp(e)); q = R_o^T (p_t - p_o):
  dq/de_o = [[-1, 0, q_y], [0, -1, -q_x]],  dq/de_t = [R_o^T R_t, 0],  dq/dp_l = R_o^T
  H = (dh/dq) (dq/de_o, dq/de_t)  (robot target),   H = (dh/dq) dq/de_o, H_landmark = (dh/dq) R_o^T
Innovation y = z - h(x), bearing components wrapped to (-pi, pi]. Units: m, rad.

The point kinds are computed in Python floats and turned into arrays once: numpy's per-call cost
dominates at 2 x 3 (the gate runs this for every measurement).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from fleetloc.factors.base import Observation
from fleetloc.factors.registry import spec_of, specs
from fleetloc.factors.spec import DegenerateMeasurement, wrap_angle

__all__ = ["DIMENSION", "SUPPORTED", "DegenerateMeasurement", "Linearized", "linearize", "wrap_angle"]

Xyt = tuple[float, float, float]
#: the measurement kinds with a model (every kind whose spec has one), and each one's innovation dimension
DIMENSION: dict[type, int] = {spec.cls: spec.model.dimension for spec in specs() if spec.model is not None}
SUPPORTED = tuple(DIMENSION)


@dataclass(frozen=True)
class Linearized:
    """One measurement linearised at given poses.

    y: innovation (m,);  H: m x 3k Jacobian on the right perturbations of the involved robots (observer
    first, then the target robot);  R: m x m noise;  H_landmark: m x 2 on the landmark position, or None.
    """

    y: np.ndarray
    H: np.ndarray
    R: np.ndarray
    H_landmark: np.ndarray | None = None


def linearize(obs: Observation, observer: Xyt, target: Xyt | np.ndarray) -> Linearized:
    """Innovation and Jacobians of a measurement at the observer's pose and the target's pose (robot
    target, (x, y, theta)) or position (landmark target, (x, y)); see the module docstring. TypeError
    for a kind without a measurement model."""
    model = spec_of(obs).model
    if model is None:
        raise TypeError(f"no measurement model for {type(obs).__name__}")
    if model.of_poses is not None:
        return Linearized(*model.of_poses(obs, observer, target))
    c, s = math.cos(observer[2]), math.sin(observer[2])
    dx, dy = float(target[0]) - observer[0], float(target[1]) - observer[1]
    qx, qy = c * dx + s * dy, -s * dx + c * dy  # R_o^T (p_t - p_o)
    y, rows, R = model.of_point(obs, qx, qy)
    # (a, b) dq/de_o = (-a, -b, a q_y - b q_x)
    h_obs = [(-a, -b, a * qy - b * qx) for a, b in rows]
    if len(target) == 2:  # a landmark: (a, b) R_o^T
        return Linearized(np.array(y), np.array(h_obs), R, np.array([(a * c - b * s, a * s + b * c) for a, b in rows]))
    dth = float(target[2]) - observer[2]
    ct, st = math.cos(dth), math.sin(dth)  # R_o^T R_t = Rot(theta_t - theta_o)
    return Linearized(np.array(y), np.array([(*h, a * ct + b * st, -a * st + b * ct, 0.0)
                                             for h, (a, b) in zip(h_obs, rows)]), R)
