"""ROS 2 odometry (nav_msgs/msg/Odometry) <-> fleetloc Odometry.

Odometry travels as nav_msgs/msg/Odometry (`OdometryIncrements`): fleetloc uses its *pose*, as
increments between consecutive messages, `delta = T_prev^-1 T_k` in the previous body frame over
[stamp_prev, stamp_k]: the driver's own integration of its wheels, which the instantaneous twist
only samples. One exception, the same motion written exactly: when the message's twist is the mean
body twist of that interval (Exp(twist dt) equals the pose increment to MEAN_TWIST_TOL, 1e-9 m and
rad, far below any real robot's acceleration over a period and far above the rounding of the poses),
the increment is that twist held over the interval (fleetloc's twist form): differencing two poses
metres from the odometry origin loses ~1e-13 of a centimetre step, the twist nothing, so a fleetloc
export (`odometry_messages`) reads back bit for bit. The increment's covariance: with the message's
twist covariance Sigma_twist (its x, y, yaw block) positive definite, it is read as the covariance
of the mean body twist over the interval, so the twist's PSD is Sigma_twist dt and S = Sigma_twist
dt^2; with it zero or unset (common: most drivers publish zeros), a density q [m/sqrt(s),
m/sqrt(s), rad/sqrt(s)] gives PSD diag(q^2) and S = diag(q^2) dt, q the topic map's per-topic
sigma or NOMINAL_ODOMETRY_DENSITY. The pose covariance is never used: a driver accumulates it
without bound and it says nothing about one step. The increment's heading change is wrapped to
(-pi, pi]: at odometry rates a robot turns far less than half a turn between two messages.
A topic map's `heading: twist` (`OdometryIncrements(heading_from_twist=True)`) is for drivers whose
pose orientation is frozen while the robot turns (the TIERS bag's /cali odometry): the heading is
then integrated from twist.angular.z (the mean of the two messages' rates over the interval, from
the first message's yaw) and the position increment rotated into that heading's body frame.
`odometry_messages` writes fleetloc Odometry as such messages: the pose integrated from the first
interval's start (identity there, one message at that stamp to anchor the first increment, the
heading wrapped to (-pi, pi] so the quaternion keeps its precision), the mean body twist over the
interval (a twist-form Odometry's own twist, bit for bit) and Sigma_twist = PSD / dt, so
`OdometryIncrements` reads back the same twist, exactly, and the same PSD to one rounding (PSD / dt
* dt: 2.4% of sample:mrclam6's PSD entries come back one unit in the last place off, as no float
Sigma_twist times dt gives them exactly).

Frames, stamps and planar poses as in transports.ros2.convert.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np

from fleetloc.factors.odometry import Odometry, compose, exp_xyt
from fleetloc.transports.ros2 import interfaces as ifc
from fleetloc.transports.ros2.convert import (NS, PLANAR_BLOCK, base_frame, header, odom_frame, planar_pose, pose_xyt,
                                              set_planar_pose, set_stamp)

#: odometry noise density (x [m/sqrt(s)], y [m/sqrt(s)], yaw [rad/sqrt(s)]) where a message carries no
#: covariance and the topic map gives none: cautious for a small differential-drive robot on a lab
#: floor (TIERS' TurtleBots measured 0.002 m/sqrt(s) and 0.0016 rad/sqrt(s), datasets/noise/tiers.json;
#: a nominal 10x that keeps odometry from overruling the measurements while it is not identified)
NOMINAL_ODOMETRY_DENSITY: tuple[float, float, float] = (0.02, 0.02, 0.02)
#: consecutive odometry messages further apart than this are not bridged (a dropout or a restart):
#: the next increment starts at the message after the gap
MAX_ODOMETRY_GAP_S = 1.0


@dataclass(frozen=True)
class Increment:
    """One odometry step read from two consecutive nav_msgs/Odometry: [start_ns, stamp_ns] and the
    motion over it in one of fleetloc's two Odometry forms (the module docstring says which): the
    pose form (dx [m], dy [m], dtheta [rad]) in the start body frame with its 3x3 covariance
    [m^2, rad^2], or the twist form (vx [m/s], vy [m/s], omega [rad/s]) held over the interval with
    its PSD [m^2/s, rad^2/s]."""

    start_ns: int
    stamp_ns: int
    delta_xyt: tuple[float, float, float] | None = None
    cov_3x3: tuple[tuple[float, float, float], ...] | None = None
    twist: tuple[float, float, float] | None = None
    twist_psd_3x3: tuple[tuple[float, float, float], ...] | None = None

    def fields(self) -> dict[str, Any]:
        """The fleetloc Odometry fields (without robot, stamp_ns, seq, boot_id)."""
        if self.twist is not None:
            return {"start_ns": self.start_ns, "twist": self.twist, "twist_psd_3x3": self.twist_psd_3x3}
        return {"start_ns": self.start_ns, "delta_xyt": self.delta_xyt, "delta_cov_3x3": self.cov_3x3}


#: a message's twist is the mean twist of the interval before it when Exp(twist dt) and the pose
#: increment agree to this [m, rad] per component (module docstring)
MEAN_TWIST_TOL = 1e-9


class OdometryIncrements:
    """Consecutive nav_msgs/Odometry of one topic -> increments (the module docstring's rule).

    density_xyt: the noise density used where a message's twist covariance is not positive definite
    (m/sqrt(s), m/sqrt(s), rad/sqrt(s)); max_gap_s: a longer silence is not bridged;
    heading_from_twist: the heading integrated from twist.angular.z, the pose's orientation ignored
    (for drivers that freeze it; the module docstring)."""

    def __init__(self, density_xyt: tuple[float, float, float] = NOMINAL_ODOMETRY_DENSITY,
                 max_gap_s: float = MAX_ODOMETRY_GAP_S, heading_from_twist: bool = False) -> None:
        self._q2 = tuple(float(q) ** 2 for q in density_xyt)
        self._max_gap_ns = int(max_gap_s * NS)
        self._heading_from_twist = heading_from_twist
        #: (stamp [ns], (x, y, heading), twist.angular.z) of the message the next increment starts at
        self._prev: tuple[int, tuple[float, float, float], float] | None = None
        #: messages that gave no increment: the first, repeated or backward stamps, after a gap
        self.skipped = {"first": 0, "same_or_backward_stamp": 0, "gap": 0}

    def feed(self, stamp_ns: int, msg: Any) -> Increment | None:
        tw = msg.twist.twist
        omega = float(tw.angular.z)
        pose = pose_xyt(msg.pose.pose)
        prev = self._prev
        if prev is not None and self._heading_from_twist and prev[0] < stamp_ns:
            # the heading integrated over the interval (trapezoid of the two rates), not the frozen pose's
            pose = (pose[0], pose[1], prev[1][2] + 0.5 * (prev[2] + omega) * (stamp_ns - prev[0]) / NS)
        self._prev = (stamp_ns, pose, omega)
        if prev is None:
            self.skipped["first"] += 1
            return None
        t0, p0, _ = prev
        if stamp_ns <= t0:
            self._prev = prev  # keep the earlier message as the start of the next increment
            self.skipped["same_or_backward_stamp"] += 1
            return None
        if stamp_ns - t0 > self._max_gap_ns:
            self.skipped["gap"] += 1
            return None
        dt = (stamp_ns - t0) / NS
        c, s = math.cos(p0[2]), math.sin(p0[2])
        dx, dy = pose[0] - p0[0], pose[1] - p0[1]
        dth = pose[2] - p0[2] if self._heading_from_twist else math.remainder(pose[2] - p0[2], 2 * math.pi)
        delta = (c * dx + s * dy, -s * dx + c * dy, dth)
        sigma = twist_block(msg.twist.covariance)
        if _positive_definite(sigma):
            psd = tuple(tuple(v * dt for v in row) for row in sigma)
        else:
            q2 = self._q2
            psd = ((q2[0], 0.0, 0.0), (0.0, q2[1], 0.0), (0.0, 0.0, q2[2]))
        twist = (float(tw.linear.x), float(tw.linear.y), omega)
        if not self._heading_from_twist and _is_mean_twist(twist, dt, delta):
            return Increment(t0, stamp_ns, twist=twist, twist_psd_3x3=psd)
        return Increment(t0, stamp_ns, delta, tuple(tuple(v * dt for v in row) for row in psd))


def _is_mean_twist(twist: tuple[float, float, float], dt: float, delta: tuple[float, float, float]) -> bool:
    """Whether Exp(twist dt) is the pose increment `delta` to MEAN_TWIST_TOL (heading mod 2 pi)."""
    x, y, th = exp_xyt((twist[0] * dt, twist[1] * dt, twist[2] * dt))
    return (abs(x - delta[0]) <= MEAN_TWIST_TOL and abs(y - delta[1]) <= MEAN_TWIST_TOL
            and abs(math.remainder(th - delta[2], 2 * math.pi)) <= MEAN_TWIST_TOL)


_BLOCK_INDEX = np.array(PLANAR_BLOCK)


def twist_block(cov6) -> tuple[tuple[float, float, float], ...]:
    """The (x, y, yaw) 3x3 block of a row-major 6x6 covariance (36 floats), as Python floats: read
    once per odometry message, so one gather and tolist() (numpy scalars, indexed one by one, cost
    5x that) and the rest in plain Python."""
    flat = np.asarray(cov6, dtype=float).reshape(-1)[_BLOCK_INDEX].tolist()
    return tuple(flat[0:3]), tuple(flat[3:6]), tuple(flat[6:9])


def _positive_definite(m) -> bool:
    """A symmetric 3x3 (tuples) with positive leading minors (Sylvester's criterion), all finite."""
    (a, b, c), (d, e, f), (g, h, i) = m
    if not a > 0:  # the common zero (unset) covariance, and NaN, end here
        return False
    if not math.isfinite(a + b + c + d + e + f + g + h + i):  # any inf or NaN makes the sum one (or huge ones)
        return False
    if not (math.isclose(b, d, rel_tol=1e-9, abs_tol=1e-15) and math.isclose(c, g, rel_tol=1e-9, abs_tol=1e-15)
            and math.isclose(f, h, rel_tol=1e-9, abs_tol=1e-15)):
        return False
    return a > 0 and a * e - b * d > 0 and a * (e * i - f * h) - b * (d * i - f * g) + c * (d * h - e * g) > 0


@dataclass(frozen=True)
class OdometryState:
    """What one nav_msgs/Odometry written from fleetloc Odometry holds (module docstring): the pose
    integrated since the first interval's start (x [m], y [m], theta [rad] in (-pi, pi]) and its
    3x3 covariance, and the mean body twist over the interval ending here (vx [m/s], vy [m/s],
    omega [rad/s]) and its covariance PSD / dt (zero for an anchor message, which ends no interval)."""

    stamp_ns: int
    pose: tuple[float, float, float]
    pose_cov: np.ndarray
    twist: tuple[float, float, float]
    twist_cov: np.ndarray


def odometry_states(odometry: list[Odometry]) -> Iterator[OdometryState]:
    """One robot's Odometry (in stamp order) -> the states of its messages: an anchor at the first
    interval's start and at every start that is not the previous stamp, then one per interval. A
    twist-form Odometry's twist is written as it is (the reader takes it back bit for bit); a pose
    form's as log(delta) / dt."""
    pose, pose_cov = (0.0, 0.0, 0.0), np.zeros((3, 3))
    last_ns: int | None = None
    for odo in odometry:
        if odo.start_ns != last_ns:
            yield OdometryState(odo.start_ns, pose, pose_cov, (0.0, 0.0, 0.0), np.zeros((3, 3)))
        xi, S = odo.increment()
        dt = odo.duration_s
        pose, pose_cov = compose(pose, pose_cov, exp_xyt(xi), S)
        pose = (pose[0], pose[1], math.remainder(pose[2], 2 * math.pi))
        if odo.twist is not None:
            twist, psd = tuple(float(v) for v in odo.twist), np.asarray(odo.twist_psd_3x3, dtype=float)
        else:
            twist, psd = tuple(float(v) / dt for v in xi), S / dt
        yield OdometryState(odo.stamp_ns, pose, pose_cov, twist, psd / dt)
        last_ns = odo.stamp_ns


def _odometry_message(robot: str, state: OdometryState, store) -> Any:
    t = store.types
    v3 = t["geometry_msgs/msg/Vector3"]
    msg = t[ifc.ODOMETRY](
        header=header(state.stamp_ns, odom_frame(robot), store), child_frame_id=base_frame(robot),
        pose=t["geometry_msgs/msg/PoseWithCovariance"](pose=planar_pose(state.pose, store), covariance=np.zeros(36)),
        twist=t["geometry_msgs/msg/TwistWithCovariance"](
            twist=t["geometry_msgs/msg/Twist"](linear=v3(x=0.0, y=0.0, z=0.0), angular=v3(x=0.0, y=0.0, z=0.0)),
            covariance=np.zeros(36)))
    return _fill_odometry(msg, state)


def _fill_odometry(msg: Any, state: OdometryState) -> Any:
    """Write `state` into a nav_msgs/Odometry in place (frames untouched)."""
    set_stamp(msg.header, state.stamp_ns)
    set_planar_pose(msg.pose.pose, state.pose)
    msg.pose.covariance[list(PLANAR_BLOCK)] = np.asarray(state.pose_cov).reshape(-1)
    tw = msg.twist.twist
    tw.linear.x, tw.linear.y, tw.angular.z = (float(v) for v in state.twist)
    msg.twist.covariance[list(PLANAR_BLOCK)] = np.asarray(state.twist_cov).reshape(-1)
    return msg


def odometry_messages(odometry: list[Odometry], store=None) -> list[tuple[int, Any]]:
    """One robot's Odometry (in stamp order) -> (stamp_ns, nav_msgs/Odometry), a message per
    odometry_states state (the module docstring says what each field holds). Frames `<robot>/odom`
    -> `<robot>/base_link`."""
    store = store or ifc.typestore()
    return [(st.stamp_ns, _odometry_message(o.robot, st, store)) for o, st in _with_robot(odometry)]


def odometry_payloads(odometry: list[Odometry], store=None) -> Iterator[tuple[int, bytes]]:
    """odometry_messages serialized (CDR), built by filling one message in place: an export writes
    tens of thousands, and building each message's dozen objects costs more than serializing it."""
    store = store or ifc.typestore()
    msg = None
    for o, st in _with_robot(odometry):
        msg = _odometry_message(o.robot, st, store) if msg is None else _fill_odometry(msg, st)
        yield st.stamp_ns, bytes(store.serialize_cdr(msg, ifc.ODOMETRY))


def _with_robot(odometry: list[Odometry]) -> Iterator[tuple[Odometry, OdometryState]]:
    if len({o.robot for o in odometry}) > 1:
        raise ValueError("odometry of one robot at a time")
    return ((odometry[0], st) for st in odometry_states(odometry)) if odometry else iter(())
