"""Odometry: the sender's own motion over an interval [start_ns, stamp_ns].

Two equivalent forms (exactly one per message):
- a body twist (vx [m/s], vy [m/s], w [rad/s]) held constant over the interval, with the power spectral
  density of its white noise `twist_psd_3x3` [(m/s)^2 s, (rad/s)^2 s]: over dt the increment is
  Exp(twist * dt) with tangent covariance psd * dt;
- a delta pose (dx [m], dy [m], dtheta [rad]) in the start frame with its covariance `delta_cov_3x3`.
  dtheta is the turn made over the interval and is not wrapped: 3.3 rad is a turn of 3.3 rad (the
  same end pose as -2.98 rad, but the robot turned the long way), so its increment is the exact
  log with that angle (`log_xyt`), not GTSAM's Logmap, which wraps to (-pi, pi] and would put the
  robot's heading inside the interval up to 2 pi off.

Both become a tangent increment xi (GTSAM Pose2 coordinates) and covariance S over the interval;
a fraction f of the interval is (f xi, f S) (constant twist, white noise), which is how the graph
puts a node at any exact time. Composition of increments T_ac = T_ab T_bc propagates
S_ac = Ad(T_bc^-1) S_ab Ad(T_bc^-1)^T + S_bc (GTSAM's right-perturbation convention).

Its SPEC has no factors of its own (the graph integrates odometry between the nodes it needs,
`between_factor`), no measurement model and places nothing: it is the sender's motion, not a measurement.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import gtsam
import numpy as np

from fleetloc.factors import bounds
from fleetloc.factors.base import Mat3, Observation, Vec3, check_covariance, check_int, check_vector, doc
from fleetloc.factors.context import gaussian
from fleetloc.factors.errors import ValidationError
from fleetloc.factors.spec import KindSpec


@dataclass(frozen=True, kw_only=True)
class Odometry(Observation):
    KIND = "odometry"

    start_ns: int = doc("ns", "Start of the interval the motion covers (before stamp_ns, its end); consecutive "
                              "messages continue where the last ended.")
    twist: Vec3 | None = doc("m/s, m/s, rad/s", "Body velocity held constant over the interval: forward, "
                                                "leftward, counter-clockwise turn rate. Give either twist with "
                                                "twist_psd_3x3, or delta_xyt with delta_cov_3x3.", default=None)
    twist_psd_3x3: Mat3 | None = doc("m^2/s, m^2/s, rad^2/s", "Power spectral density of the twist's white noise "
                                     "(3 rows of 3, symmetric positive definite, order vx, vy, w): the motion's "
                                     "covariance over dt seconds is twist_psd_3x3 * dt.", default=None)
    delta_xyt: Vec3 | None = doc("m, m, rad", "The motion over the interval as a pose in the start pose's frame: "
                                              "forward, leftward and the turn made (not wrapped: 3.3 rad is a turn "
                                              "of 3.3 rad).", default=None)
    delta_cov_3x3: Mat3 | None = doc("m^2, m^2, rad^2", "Covariance of delta_xyt (3 rows of 3, symmetric positive "
                                     "definite) in GTSAM's Pose2 tangent order (x, y, theta).", default=None)

    def validate(self) -> None:
        check_int("start_ns", self.start_ns)
        if self.start_ns >= self.stamp_ns:
            raise ValidationError("start_ns", self.start_ns, f"must be before stamp_ns={self.stamp_ns}")
        has_twist, has_delta = self.twist is not None, self.delta_xyt is not None
        if has_twist == has_delta:
            raise ValidationError("twist", self.twist, "give exactly one of twist or delta_xyt")
        if has_twist:
            check_vector("twist", self.twist, 3)
            check_covariance("twist_psd_3x3", self.twist_psd_3x3, 3)
            bounds.check_values("twist", self.twist, bounds.TWIST_UNITS)
            bounds.check_covariance_bands("twist_psd_3x3", self.twist_psd_3x3, bounds.TWIST_PSD_UNITS)
            if self.delta_cov_3x3 is not None:
                raise ValidationError("delta_cov_3x3", self.delta_cov_3x3, "goes with delta_xyt, not twist")
        else:
            check_vector("delta_xyt", self.delta_xyt, 3)
            check_covariance("delta_cov_3x3", self.delta_cov_3x3, 3)
            bounds.check_values("delta_xyt", self.delta_xyt, bounds.POSE_UNITS)
            bounds.check_covariance_bands("delta_cov_3x3", self.delta_cov_3x3, bounds.TWIST_PSD_UNITS,
                                          over_s=self.duration_s)
            if self.twist_psd_3x3 is not None:
                raise ValidationError("twist_psd_3x3", self.twist_psd_3x3, "goes with twist, not delta_xyt")

    @property
    def duration_s(self) -> float:
        return (self.stamp_ns - self.start_ns) * 1e-9

    def increment(self) -> tuple[np.ndarray, np.ndarray]:
        """(xi, S): tangent increment over the whole interval and its 3x3 covariance."""
        if self.twist is not None:
            dt = self.duration_s
            return np.asarray(self.twist, dtype=float) * dt, np.asarray(self.twist_psd_3x3, dtype=float) * dt
        return np.asarray(log_xyt(*self.delta_xyt), dtype=float), np.asarray(self.delta_cov_3x3, dtype=float)


def log_xyt(x: float, y: float, theta: float) -> tuple[float, float, float]:
    """The constant twist * duration (vx, vy, w) whose exponential (exp_xyt) is the pose (x, y, theta),
    with w = theta as given (not wrapped): (vx, vy) = V(theta)^-1 (x, y), V = [[a, -b], [b, a]],
    a = sin(theta) / theta, b = (1 - cos(theta)) / theta. For |theta| <= pi this is GTSAM's
    Pose2.Logmap. At whole turns (theta = 2 pi k, k != 0) no constant twist moves the robot at all:
    then the wrapped Logmap is returned."""
    if abs(theta) < 1e-9:
        return float(x), float(y), float(theta)
    a, b = math.sin(theta) / theta, (1.0 - math.cos(theta)) / theta
    det = a * a + b * b
    if det < 1e-12:
        return tuple(float(v) for v in gtsam.Pose2.Logmap(gtsam.Pose2(x, y, theta)))
    return (a * x + b * y) / det, (-b * x + a * y) / det, float(theta)


def exp_xyt(xi: np.ndarray) -> tuple[float, float, float]:
    """Pose2 exponential map of a tangent (vx, vy, w), as (x, y, theta) without gtsam objects."""
    vx, vy, w = float(xi[0]), float(xi[1]), float(xi[2])
    if abs(w) < 1e-9:
        return vx, vy, w
    s, c = math.sin(w), math.cos(w)
    a, b = s / w, (1.0 - c) / w
    return a * vx - b * vy, b * vx + a * vy, w


def adjoint(x: float, y: float, th: float) -> np.ndarray:
    """Ad(T) for T = (x, y, th) in GTSAM's Pose2 coordinates (vx, vy, w): T Exp(e) = Exp(Ad(T) e) T."""
    c, s = math.cos(th), math.sin(th)
    return np.array([[c, -s, y], [s, c, -x], [0.0, 0.0, 1.0]])


def adjoint_inverse(x: float, y: float, th: float) -> np.ndarray:
    """Ad(T^-1) for T = (x, y, th) in GTSAM's Pose2 coordinates (vx, vy, w)."""
    c, s = math.cos(th), math.sin(th)
    # T^-1 = (R^T, -R^T t); Ad(R, t) = [[R, [t_y, -t_x]^T], [0, 1]]
    tx, ty = -(c * x + s * y), -(-s * x + c * y)
    return np.array([[c, s, ty], [-s, c, -tx], [0.0, 0.0, 1.0]])


def xyt(p: gtsam.Pose2) -> tuple[float, float, float]:
    """A gtsam Pose2 as (x [m], y [m], theta [rad])."""
    return (p.x(), p.y(), p.theta())


def compose_xyt(a: tuple[float, float, float], b: tuple[float, float, float]) -> tuple[float, float, float]:
    """T_a T_b for poses (x, y, theta) (theta left unwrapped)."""
    c, s = math.cos(a[2]), math.sin(a[2])
    return (a[0] + c * b[0] - s * b[1], a[1] + s * b[0] + c * b[1], a[2] + b[2])


def compose(a: tuple[float, float, float], a_cov: np.ndarray,
            b: tuple[float, float, float], b_cov: np.ndarray) -> tuple[tuple[float, float, float], np.ndarray]:
    """T_ac = T_ab T_bc with covariance Ad(T_bc^-1) S_ab Ad(T_bc^-1)^T + S_bc."""
    adj = adjoint_inverse(*b)
    return compose_xyt(a, b), adj @ a_cov @ adj.T + b_cov


def between_factor(key_a: int, key_b: int, delta: tuple[float, float, float],
                   cov: np.ndarray, min_sigma: float = 1e-6) -> gtsam.BetweenFactorPose2:
    """The integrated odometry between two nodes as one BetweenFactorPose2, its covariance floored by
    min_sigma^2 I (min_sigma in the units of each coordinate, m or rad)."""
    cov = np.asarray(cov, dtype=float) + _floor(min_sigma)
    return gtsam.BetweenFactorPose2(key_a, key_b, gtsam.Pose2(*delta), gaussian(cov))


@functools.cache
def _floor(min_sigma: float) -> np.ndarray:
    """min_sigma^2 I (3x3, read-only: shared by every factor), built once per min_sigma."""
    floor = np.eye(3) * min_sigma**2
    floor.flags.writeable = False
    return floor


SPEC = KindSpec(cls=Odometry, to_factors=None, model=None, places=None)
