"""What one observation kind declares about itself (`KindSpec`), and the shared maths it declares it with.

A kind's module holds its frozen dataclass and, next to it, `SPEC = KindSpec(...)`; factors.registry
finds every SPEC (docs/adding_a_kind.md). Each field is one thing the rest of fleetloc needs to know
of the kind, so no consumer branches on the observation's class:

- cls:        the Observation dataclass; `cls.KIND` is the wire name (factors.codec derives the JSON
              message and its schema from the dataclass fields) and the dataclass validates itself.
- to_factors: (obs, FactorContext) -> the GTSAM factors of one observation; None for a kind the graph
              does not take as factors of its own (odometry: integrated between nodes).
- model:      the measurement's innovation and Jacobians in closed form (a MeasurementModel,
              linearised by estimator.measurement_model for the EKF and the innovation gate); None
              for a kind that is not a measurement between an observer and its target.
- places:     obs -> what the measurement says of its target in the observer's body frame (a
              Placement: its pose, its position, its distance or its direction); None when nothing
              (odometry, a landmark prior). The island manager links an unlinked robot by it
              (estimator.islands.link_evidence) and the rerun sink draws it (Placement.drawn_line).

Why placements rather than one callable per consumer: linking and drawing ask the same question (where
is the target, seen from the observer) and there are only four answers, each with one linking
geometry (a frame, a point correspondence, a range; a direction places nothing); a new kind picks one
and both consumers follow without an edit.

Conventions: poses (x [m], y [m], theta [rad]), q = R_o^T (p_t - p_o) the target's position [m] in the
observer's body frame, r = |q|, bearings in rad wrapped to (-pi, pi] where they are differences.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Generic, TypeVar

import gtsam
import numpy as np

from fleetloc.factors.base import Observation
from fleetloc.factors.context import FactorContext

O = TypeVar("O", bound=Observation)
Xyt = tuple[float, float, float]
#: (y, rows of dh/dq, R) of a measurement that is a function of q alone: innovation y (m,), one
#: (dh_i/dq_x, dh_i/dq_y) row per component [1/m or 1], noise covariance R (m x m) in y's units squared
PointTerms = tuple[list[float], list[tuple[float, float]], np.ndarray]
#: (y, H, R) of a measurement of both poses: y (m,), H (m x 6) on the observer's then the target's
#: right perturbations, R (m x m)
PoseTerms = tuple[np.ndarray, np.ndarray, np.ndarray]

#: below this range [m] a bearing (and the range's direction) is not differentiable
MIN_RANGE_M = 1e-9


class DegenerateMeasurement(ValueError):
    """The measurement function is not differentiable here (target on top of the observer)."""


def wrap_angle(a: float) -> float:
    """a [rad] wrapped to (-pi, pi]."""
    return math.pi - (math.pi - a) % (2.0 * math.pi)


def polar_rows(qx: float, qy: float) -> tuple[float, tuple[float, float], tuple[float, float]]:
    """(r, dr/dq, dbearing/dq) at q = (qx, qy) [m]: r = |q|, dr/dq = q^T / r, dbearing/dq = [-q_y, q_x] / r^2.
    Raises DegenerateMeasurement when r <= MIN_RANGE_M (the bearing is undefined there)."""
    r2 = qx * qx + qy * qy
    r = math.sqrt(r2)
    if not r > MIN_RANGE_M:
        raise DegenerateMeasurement(f"target at {r} m from the observer")
    return r, (qx / r, qy / r), (-qy / r2, qx / r2)


@dataclass(frozen=True, kw_only=True)
class MeasurementModel:
    """h(x) of a measurement between an observer and its target, in exactly one of two forms:

    of_point(obs, qx, qy) -> PointTerms: h depends on the target's position q in the observer's frame
        only (ranges, bearings, positions); estimator.measurement_model applies the chain rule through
        q to the poses (or the landmark's position), the same for every such kind.
    of_poses(obs, observer_xyt, target_xyt) -> PoseTerms: h depends on both poses (a relative pose).

    dimension: m, the number of innovation components.
    """

    dimension: int
    of_point: Callable[[Any, float, float], PointTerms] | None = None
    of_poses: Callable[[Any, Xyt, Xyt], PoseTerms] | None = None

    def __post_init__(self) -> None:
        if (self.of_point is None) == (self.of_poses is None):
            raise TypeError("a MeasurementModel gives exactly one of of_point or of_poses")
        if self.dimension < 1:
            raise TypeError(f"a MeasurementModel's dimension must be >= 1, not {self.dimension}")


def in_reference(observer_xyt: Xyt, local_xy: np.ndarray) -> np.ndarray:
    """p = t_o + R(theta_o) local_xy [m]: a point of the observer's body frame in the frame of its pose."""
    c, s = math.cos(float(observer_xyt[2])), math.sin(float(observer_xyt[2]))
    return np.asarray(observer_xyt[:2], dtype=float) + np.array([[c, -s], [s, c]]) @ local_xy


Line = tuple[np.ndarray, np.ndarray]


@dataclass(frozen=True)
class TargetPose:
    """The target robot's whole pose in the observer's body frame, obs_T_target = (x [m], y [m], theta [rad])."""

    xyt: Xyt

    def drawn_line(self, observer_xyt: Xyt, target_xy: np.ndarray | None = None) -> Line | None:
        """From the observer to the target's position as measured (observer_xyt in the drawing frame)."""
        return _from_observer(observer_xyt, np.asarray(self.xyt[:2], dtype=float))


@dataclass(frozen=True)
class TargetPoint:
    """The target's position q [m] in the observer's body frame."""

    xy: np.ndarray

    def drawn_line(self, observer_xyt: Xyt, target_xy: np.ndarray | None = None) -> Line | None:
        """From the observer to the measured position."""
        return _from_observer(observer_xyt, self.xy)


@dataclass(frozen=True)
class TargetRange:
    """Only the target's distance range_m [m] from the observer, with its sd sigma_m [m]."""

    range_m: float
    sigma_m: float

    def drawn_line(self, observer_xyt: Xyt, target_xy: np.ndarray | None = None) -> Line | None:
        """range_m along the direction to `target_xy` (the target's current position); None when that
        is unknown or on the observer: a range alone has no direction to draw."""
        if target_xy is None:
            return None
        o = np.asarray(observer_xyt[:2], dtype=float)
        d = np.asarray(target_xy, dtype=float) - o
        n = float(np.linalg.norm(d))
        return (o, o + self.range_m * d / n) if n > 0 else None


@dataclass(frozen=True)
class TargetDirection:
    """Only the direction bearing_rad [rad] to the target in the observer's body frame."""

    bearing_rad: float

    def drawn_line(self, observer_xyt: Xyt, target_xy: np.ndarray | None = None) -> Line | None:
        """Along the bearing, as far as `target_xy` (1 m when unknown: a bearing has no length)."""
        o = np.asarray(observer_xyt[:2], dtype=float)
        dist = 1.0 if target_xy is None else float(np.linalg.norm(np.asarray(target_xy, dtype=float) - o))
        return _from_observer(observer_xyt, dist * np.array([math.cos(self.bearing_rad), math.sin(self.bearing_rad)]))


def _from_observer(observer_xyt: Xyt, local_xy: np.ndarray) -> Line:
    return np.asarray(observer_xyt[:2], dtype=float), in_reference(observer_xyt, local_xy)


Placement = TargetPose | TargetPoint | TargetRange | TargetDirection


@dataclass(frozen=True, kw_only=True)
class KindSpec(Generic[O]):
    """Everything fleetloc knows of one observation kind (module docstring: what each field means).

    Every field is given explicitly (None where the kind has no such part), so a new kind states what
    it leaves out."""

    cls: type[O]
    to_factors: Callable[[O, FactorContext], list[gtsam.NonlinearFactor]] | None
    model: MeasurementModel | None
    places: Callable[[O], Placement] | None

    def __post_init__(self) -> None:
        if not (isinstance(self.cls, type) and issubclass(self.cls, Observation) and self.cls.KIND):
            raise TypeError(f"KindSpec.cls must be an Observation subclass with a KIND, not {self.cls!r}")

    @property
    def kind(self) -> str:
        """The wire name (the JSON message's "kind")."""
        return self.cls.KIND
