"""Each measurement kind's innovation and Jacobians in closed form, at given poses.

The cooperative EKF's update (estimator.baselines.ekf_cl) and the graph's innovation gate
(estimator.gating) both linearise here, so the filter and the gate test a measurement on the same
terms. The graph's factors (factors/*.to_factors, GTSAM's own Jacobians) are the same models: a test
holds every kind here against its GTSAM factor's linearisation.

Observer pose T_o = (x, y, theta), target a robot pose T_t or a landmark point p_l, perturbations on
the right (GTSAM Pose2 tangent, body frame: T_true = T Exp(e)); q = R_o^T (p_t - p_o), r = |q|:
  dq/de_o = [[-1, 0, q_y], [0, -1, -q_x]],  dq/de_t = [R_o^T R_t, 0],  dq/dp_l = R_o^T
  RelativePosition  h = q                      dh/dq = I2              R = cov_2x2
  Range             h = r                      dh/dq = q^T / r         R = sigma_m^2
  Bearing           h = atan2(q_y, q_x)        dh/dq = [-q_y, q_x] / r^2,   R = sigma_rad^2
  RangeBearing      h = (bearing, range)       rows above stacked      R = diag(sigma_b^2, sigma_r^2)
  RelativePose      h = T_o^-1 T_t,  y = Log(h^-1 z),  H = J [-Ad(h^-1), I3] (J: Log's Jacobian at
                    z^-1 h, I3 at zero innovation),  R = cov_3x3
Innovation y = z - h(x), bearing components wrapped to (-pi, pi]. Units: m, rad.

The point kinds are computed in Python floats and turned into arrays once: numpy's per-call cost
dominates at 2 x 3 (the gate runs this for every measurement).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import gtsam
import numpy as np

from fleetloc.factors.base import Observation
from fleetloc.factors.bearing import Bearing
from fleetloc.factors.odometry import adjoint_inverse, xyt
from fleetloc.factors.range import Range
from fleetloc.factors.range_bearing import RangeBearing
from fleetloc.factors.relative_pose import RelativePose
from fleetloc.factors.relative_position import RelativePosition

Xyt = tuple[float, float, float]
#: the measurement kinds with a model here, and the dimension of each one's innovation
DIMENSION: dict[type, int] = {RangeBearing: 2, Range: 1, Bearing: 1, RelativePose: 3, RelativePosition: 2}
SUPPORTED = tuple(DIMENSION)

_MIN_RANGE_M = 1e-9


class DegenerateMeasurement(ValueError):
    """The measurement function is not differentiable here (target on top of the observer)."""


def wrap_angle(a: float) -> float:
    """a wrapped to (-pi, pi]."""
    return math.pi - (math.pi - a) % (2.0 * math.pi)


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


def _point_rows(obs: Observation, qx: float, qy: float) -> tuple[list[float], list[tuple[float, float]], np.ndarray]:
    """(y, rows of dh/dq, R) of the kinds that are functions of the target's position q in the observer."""
    if isinstance(obs, RelativePosition):
        return [obs.xy_m[0] - qx, obs.xy_m[1] - qy], [(1.0, 0.0), (0.0, 1.0)], np.asarray(obs.cov_2x2, dtype=float)
    r2 = qx * qx + qy * qy
    r = math.sqrt(r2)
    if not r > _MIN_RANGE_M:
        raise DegenerateMeasurement(f"target at {r} m from the observer")
    d_range = (qx / r, qy / r)
    d_bearing = (-qy / r2, qx / r2)
    if isinstance(obs, RangeBearing):
        y = [wrap_angle(obs.bearing_rad - math.atan2(qy, qx)), obs.range_m - r]
        return y, [d_bearing, d_range], np.diag([obs.sigma_bearing_rad**2, obs.sigma_range_m**2])
    if isinstance(obs, Range):
        return [obs.range_m - r], [d_range], np.array([[obs.sigma_m**2]])
    if isinstance(obs, Bearing):
        return [wrap_angle(obs.bearing_rad - math.atan2(qy, qx))], [d_bearing], np.array([[obs.sigma_rad**2]])
    raise TypeError(f"no measurement model for {type(obs).__name__}")


def _relative_pose(obs: RelativePose, observer: Xyt, target: Xyt) -> Linearized:
    """h = T_o^-1 T_t; y = Log(h^-1 z) = -Log(z^-1 h); H = J [-Ad(h^-1), I], J the Jacobian of Log at
    z^-1 h (the identity at zero innovation), as GTSAM's BetweenFactorPose2 linearises."""
    ho = gtsam.Pose2(*observer).between(gtsam.Pose2(*target))
    h = xyt(ho)
    off = gtsam.Pose2(*obs.pose_xyt).between(ho)  # z^-1 h
    y = -np.asarray(gtsam.Pose2.Logmap(off), dtype=float)
    H = gtsam.Pose2.LogmapDerivative(off) @ np.hstack([-adjoint_inverse(*h), np.eye(3)])
    return Linearized(y, H, np.asarray(obs.cov_3x3, dtype=float))


def linearize(obs: Observation, observer: Xyt, target: Xyt | np.ndarray) -> Linearized:
    """Innovation and Jacobians of a measurement at the observer's pose and the target's pose (robot
    target, (x, y, theta)) or position (landmark target, (x, y)); see the module docstring."""
    if isinstance(obs, RelativePose):
        return _relative_pose(obs, observer, target)
    c, s = math.cos(observer[2]), math.sin(observer[2])
    dx, dy = float(target[0]) - observer[0], float(target[1]) - observer[1]
    qx, qy = c * dx + s * dy, -s * dx + c * dy  # R_o^T (p_t - p_o)
    y, rows, R = _point_rows(obs, qx, qy)
    # (a, b) dq/de_o = (-a, -b, a q_y - b q_x)
    h_obs = [(-a, -b, a * qy - b * qx) for a, b in rows]
    if len(target) == 2:  # a landmark: (a, b) R_o^T
        return Linearized(np.array(y), np.array(h_obs), R, np.array([(a * c - b * s, a * s + b * c) for a, b in rows]))
    dth = float(target[2]) - observer[2]
    ct, st = math.cos(dth), math.sin(dth)  # R_o^T R_t = Rot(theta_t - theta_o)
    return Linearized(np.array(y), np.array([(*h, a * ct + b * st, -a * st + b * ct, 0.0)
                                             for h, (a, b) in zip(h_obs, rows)]), R)
