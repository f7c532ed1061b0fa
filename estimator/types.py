"""Result types shared by the shared graph, the baselines, the metrics and the report.

Every estimator (iSAM2 graph, batch, EKF, dead reckoning, later the leap-frog EKF) implements
`Estimator`: it is fed the same observation stream in time order and asked, at evaluation stamps,
for each robot's pose in the reference frame as it knows it *at that moment* (online).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Protocol

import numpy as np

#: sd (x [m], y [m], theta [rad]) of a start pose that is given: the graph's prior on the reference
#: robot (and on every start with isam2_known_starts) and the initial covariance of the replay's
#: baselines (EKF, dead reckoning), one number for the methods compared. On TIERS (cm-level errors)
#: a tighter graph prior (1 mm, 1 mrad) made isam2 given every start 1.17x the EKF's ATE and its NEES
#: 2.56 against 1.39; with this one the two agree to the millimetre. On MRCLAM DS6 the choice moves
#: isam2's relative-mode NEES from 0.93 to 0.92 and nothing else at three digits.
START_SIGMA: tuple[float, float, float] = (0.01, 0.01, 0.01)

if TYPE_CHECKING:  # annotations only: keeps gtsam out of numpy-only users (report, TUM)
    import gtsam

    from fleetloc.factors.base import Observation


@dataclass(frozen=True)
class PoseEstimate:
    """One robot's pose in the reference frame at `stamp_ns`.

    xyt:   (x [m], y [m], theta [rad])
    cov:   3x3 covariance in GTSAM Pose2 tangent coordinates (body-frame x, y, theta), or None
    linked: False while the robot's frame is not yet tied to the reference frame (then xyt is in
            the robot's own odometry frame and is not comparable with truth)
    """

    stamp_ns: int
    xyt: tuple[float, float, float]
    cov: np.ndarray | None = None
    linked: bool = True
    #: the gtsam.Pose2 `xyt` was read from, when the estimator has one (SharedGraph.smoothed): its
    #: rotation is held as (cos, sin), which gtsam.Pose2(*xyt) recomputes from theta only to the last
    #: bit, so a caller composing poses (between, compose) takes this one for the solver's exact value
    pose: "gtsam.Pose2 | None" = field(default=None, compare=False, repr=False)


@dataclass
class Trajectory:
    """A robot's poses over time: stamps_ns (N,), xyt (N, 3), optional cov (N, 3, 3)."""

    stamps_ns: np.ndarray
    xyt: np.ndarray
    cov: np.ndarray | None = None

    def __post_init__(self) -> None:
        self.stamps_ns = np.asarray(self.stamps_ns, dtype=np.int64)
        self.xyt = np.asarray(self.xyt, dtype=float).reshape(-1, 3)
        if len(self.stamps_ns) != len(self.xyt):
            raise ValueError(f"stamps_ns has {len(self.stamps_ns)} rows but xyt has {len(self.xyt)}")
        if self.cov is not None:
            self.cov = np.asarray(self.cov, dtype=float).reshape(-1, 3, 3)

    def __len__(self) -> int:
        return len(self.stamps_ns)

    def after(self, t_ns: int) -> "Trajectory":
        """The rows stamped later than t_ns."""
        k = self.stamps_ns > t_ns
        return Trajectory(self.stamps_ns[k], self.xyt[k], None if self.cov is None else self.cov[k])

    @classmethod
    def from_estimates(cls, estimates: list[PoseEstimate]) -> "Trajectory":
        """Keep the linked estimates; cov is kept only when every kept estimate has one."""
        kept = [e for e in estimates if e.linked]
        covs = [e.cov for e in kept]
        cov = np.array(covs) if kept and all(c is not None for c in covs) else None
        return cls(np.array([e.stamp_ns for e in kept], dtype=np.int64),
                   np.array([e.xyt for e in kept], dtype=float).reshape(-1, 3), cov)


@dataclass
class MethodResult:
    """What one method produced on one source: per-robot trajectories at the evaluation stamps."""

    name: str
    trajectories: dict[str, Trajectory]
    wall_s: float
    info: dict = field(default_factory=dict)


class Estimator(Protocol):
    """What the replay runner drives. Observations arrive in stamp order (ties in stream order)."""

    name: str

    def process(self, obs: "Observation") -> None:
        """Take one observation (odometry, inter-robot or landmark measurement, landmark prior)."""

    def estimate(self, robot: str, stamp_ns: int) -> PoseEstimate | None:
        """The robot's pose at `stamp_ns` given everything processed so far (None if unknown)."""

    def finish(self) -> None:
        """Called once after the last observation (a batch method solves here)."""


def _mat3(m) -> tuple[tuple[float, float, float], ...] | None:
    """A 3x3 matrix as a tuple of row tuples of Python floats (tolist: a third of a per-item loop)."""
    return None if m is None else tuple(map(tuple, np.asarray(m, float).reshape(3, 3).tolist()))


@dataclass(frozen=True)
class RobotEstimate:
    """One robot's state as the shared graph knows it: what the server publishes and logs.

    xyt:              pose (x [m], y [m], theta [rad]) in the reference frame (the robot's own odometry
                      frame while `linked` is False)
    cov_3x3:          its covariance in GTSAM Pose2 tangent coordinates (body x, y, theta), or None
    ref_T_odom_xyt:   the robot's odometry frame in the reference frame (None until linked)
    ref_T_odom_cov_3x3: covariance of ref_T_odom, or None
    linked:           the robot's frame is tied to the reference robot's by some measurement
    stale:            the robot's liveliness token vanished (no fresh data; the estimate is its last)
    n_obs:            observations from this robot applied so far
    """

    robot: str
    stamp_ns: int
    xyt: tuple[float, float, float]
    cov_3x3: tuple[tuple[float, float, float], ...] | None = None
    ref_T_odom_xyt: tuple[float, float, float] | None = None
    ref_T_odom_cov_3x3: tuple[tuple[float, float, float], ...] | None = None
    linked: bool = False
    stale: bool = False
    n_obs: int = 0

    @classmethod
    def build(cls, robot: str, stamp_ns: int, xyt, cov=None, ref_T_odom=None, ref_T_odom_cov=None,
              linked: bool = False, stale: bool = False, n_obs: int = 0) -> "RobotEstimate":
        """Construct from numpy arrays (converted to plain tuples so the message stays immutable)."""
        return cls(robot=robot, stamp_ns=int(stamp_ns), xyt=tuple(float(v) for v in xyt), cov_3x3=_mat3(cov),
                   ref_T_odom_xyt=None if ref_T_odom is None else tuple(float(v) for v in ref_T_odom),
                   ref_T_odom_cov_3x3=_mat3(ref_T_odom_cov), linked=bool(linked), stale=bool(stale),
                   n_obs=int(n_obs))

    def to_dict(self) -> dict:
        """Plain JSON-able dict (the wire and log form, with `kind: "estimate"`)."""
        return {"kind": "estimate", "schema_version": 1, "robot": self.robot, "stamp_ns": self.stamp_ns,
                "xyt": list(self.xyt), "cov_3x3": None if self.cov_3x3 is None else [list(r) for r in self.cov_3x3],
                "ref_T_odom_xyt": None if self.ref_T_odom_xyt is None else list(self.ref_T_odom_xyt),
                "ref_T_odom_cov_3x3": (None if self.ref_T_odom_cov_3x3 is None
                                       else [list(r) for r in self.ref_T_odom_cov_3x3]),
                "linked": self.linked, "stale": self.stale, "n_obs": self.n_obs}

    @classmethod
    def from_dict(cls, d: dict) -> "RobotEstimate":
        """Inverse of `to_dict` (raises KeyError/TypeError/ValueError on a malformed dict)."""
        return cls.build(d["robot"], d["stamp_ns"], d["xyt"], d.get("cov_3x3"), d.get("ref_T_odom_xyt"),
                         d.get("ref_T_odom_cov_3x3"), d.get("linked", False), d.get("stale", False),
                         d.get("n_obs", 0))
