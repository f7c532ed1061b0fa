"""ROS 2 messages <-> fleetloc observations and estimates.

Frames and units: fleetloc's planar poses are (x [m], y [m], theta [rad]); a ROS pose's yaw is read
from its quaternion (atan2(2(wz + xy), 1 - 2(y^2 + z^2)), roll and pitch ignored: the robots move on
a plane) and written as the rotation (0, 0, sin(theta/2), cos(theta/2)). Stamps are integer ns
(header.stamp = sec * 1e9 + nanosec).

**Measurements** (every kind but odometry) travel as fleetloc_msgs (interfaces): the same fields as
the kind's dataclass, each vector split into named components and each covariance row-major; the
observer is the robot whose namespace the topic is under, so it is not in the message.

**Odometry** travels as nav_msgs/msg/Odometry (`OdometryIncrements`): fleetloc uses its *pose*, as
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

**Estimates out** (`estimate_pose`, `estimate_tf`): a RobotEstimate as
geometry_msgs/PoseWithCovarianceStamped in the fleet's reference frame (`map`), its 6x6 covariance
from the graph's (x, y, theta) block rotated from GTSAM's body-frame tangent into the header frame
(position error R_theta [dx, dy]_body), z, roll and pitch 0 (fixed by the planar model); and
tf2_msgs/TFMessage `map` -> `<robot>/odom` = ref_T_odom.
"""

from __future__ import annotations

import functools
import math
import struct
from dataclasses import dataclass
from collections.abc import Iterator
from typing import Any

import numpy as np
from rosbags.serde import SerdeError

from fleetloc.estimator.types import RobotEstimate
from fleetloc.factors.base import Observation
from fleetloc.factors.bearing import Bearing
from fleetloc.factors.landmark_position import LandmarkPosition
from fleetloc.factors.odometry import Odometry, compose, exp_xyt
from fleetloc.factors.range import Range
from fleetloc.factors.range_bearing import RangeBearing
from fleetloc.factors.relative_pose import RelativePose
from fleetloc.factors.relative_position import RelativePosition
from fleetloc.transports.ros2 import interfaces as ifc

NS = 1_000_000_000
#: the reference frame's name in ROS (the fleet's frame: the reference robot's start, or the landmarks')
MAP_FRAME = "map"
#: odometry noise density (x [m/sqrt(s)], y [m/sqrt(s)], yaw [rad/sqrt(s)]) where a message carries no
#: covariance and the topic map gives none: cautious for a small differential-drive robot on a lab
#: floor (TIERS' TurtleBots measured 0.002 m/sqrt(s) and 0.0016 rad/sqrt(s), datasets/noise/tiers.json;
#: a nominal 10x that keeps odometry from overruling the measurements while it is not identified)
NOMINAL_ODOMETRY_DENSITY: tuple[float, float, float] = (0.02, 0.02, 0.02)
#: consecutive odometry messages further apart than this are not bridged (a dropout or a restart):
#: the next increment starts at the message after the gap
MAX_ODOMETRY_GAP_S = 1.0
TARGET_KINDS = ("robot", "landmark")  # index = fleetloc_msgs' TARGET_ROBOT, TARGET_LANDMARK


def odom_frame(robot: str) -> str:
    return f"{robot}/odom"


def base_frame(robot: str) -> str:
    return f"{robot}/base_link"


# ---- stamps and planar poses ------------------------------------------------------------------

def time_to_ns(t: Any) -> int:
    """builtin_interfaces/Time -> ns."""
    return int(t.sec) * NS + int(t.nanosec)


@dataclass(frozen=True)
class _Classes:
    """A typestore's message classes that every message here is built from, looked up once per store
    (an export builds ~100k messages: the store's dict lookups would cost more than the fields)."""

    Time: Any
    Header: Any
    Pose: Any
    Point: Any
    Quaternion: Any

    @staticmethod
    @functools.cache
    def of(store) -> "_Classes":
        t = store.types
        return _Classes(t["builtin_interfaces/msg/Time"], t["std_msgs/msg/Header"], t["geometry_msgs/msg/Pose"],
                        t["geometry_msgs/msg/Point"], t["geometry_msgs/msg/Quaternion"])


def ns_to_time(ns: int, store=None) -> Any:
    """ns -> builtin_interfaces/Time; ValueError beyond its int32 seconds (2038)."""
    sec, nanosec = _sec_nanosec(ns)
    return _Classes.of(store or ifc.typestore()).Time(sec=sec, nanosec=nanosec)


def header(stamp_ns: int, frame_id: str, store=None) -> Any:
    store = store or ifc.typestore()
    return _Classes.of(store).Header(stamp=ns_to_time(stamp_ns, store), frame_id=frame_id)


def yaw_of(q: Any) -> float:
    """Yaw [rad] of a geometry_msgs/Quaternion (z-y-x Euler angles)."""
    return math.atan2(2.0 * (q.w * q.z + q.x * q.y), 1.0 - 2.0 * (q.y * q.y + q.z * q.z))


def pose_xyt(pose: Any) -> tuple[float, float, float]:
    """(x, y, yaw) of a geometry_msgs/Pose."""
    return float(pose.position.x), float(pose.position.y), yaw_of(pose.orientation)


def planar_pose(xyt, store=None) -> Any:
    """geometry_msgs/Pose of (x, y, theta) at z = 0."""
    c = _Classes.of(store or ifc.typestore())
    x, y, th = (float(v) for v in xyt)
    return c.Pose(position=c.Point(x=x, y=y, z=0.0),
                  orientation=c.Quaternion(x=0.0, y=0.0, z=math.sin(th / 2), w=math.cos(th / 2)))


def _sec_nanosec(ns: int) -> tuple[int, int]:
    """ns -> (sec, nanosec) of builtin_interfaces/Time; ValueError beyond its int32 seconds (2038)."""
    sec, nanosec = divmod(int(ns), NS)
    if not -(2**31) <= sec < 2**31:
        raise ValueError(f"stamp {ns} ns does not fit builtin_interfaces/Time (int32 seconds)")
    return sec, nanosec


def set_stamp(hdr: Any, ns: int) -> None:
    """Write a stamp [ns] into a std_msgs/Header in place."""
    hdr.stamp.sec, hdr.stamp.nanosec = _sec_nanosec(ns)


def set_planar_pose(pose: Any, xyt) -> None:
    """Write (x, y, theta) into a geometry_msgs/Pose in place (z = 0, rotation about z)."""
    x, y, th = (float(v) for v in xyt)
    p, q = pose.position, pose.orientation
    p.x, p.y, p.z = x, y, 0.0
    q.x, q.y, q.z, q.w = 0.0, 0.0, math.sin(th / 2), math.cos(th / 2)


def truth_xyt(msgtype: str, msg: Any) -> tuple[float, float, float]:
    """Truth from geometry_msgs/PoseStamped or nav_msgs/Odometry (its pose); TypeError otherwise."""
    if msgtype == ifc.POSE_STAMPED:
        return pose_xyt(msg.pose)
    if msgtype == ifc.ODOMETRY:
        return pose_xyt(msg.pose.pose)
    raise TypeError(f"truth is a {ifc.POSE_STAMPED} or {ifc.ODOMETRY}, not {msgtype}")


def _planar_6x6(cov3) -> np.ndarray:
    """A 3x3 (x, y, yaw) covariance in ROS's 6x6 (x, y, z, roll, pitch, yaw) order."""
    out = np.zeros(36)
    out[list(_BLOCK)] = np.asarray(cov3, dtype=float).reshape(-1)
    return out.reshape(6, 6)


# ---- measurements <-> fleetloc_msgs -----------------------------------------------------------

@dataclass(frozen=True)
class _Kind:
    """How one kind maps onto its message: the id field (target or landmark), whether target_kind is
    in the message, the scalar fields copied by name, a vector field split into named components,
    and a covariance field (n x n) carried row-major in `covariance`."""

    cls: type[Observation]
    msgtype: str
    id_field: str = "target"
    has_target_kind: bool = True
    scalars: tuple[str, ...] = ()
    vector: tuple[str, tuple[str, ...]] | None = None
    matrix: tuple[str, int] | None = None


_KINDS: dict[type[Observation], _Kind] = {k.cls: k for k in (
    _Kind(Range, "fleetloc_msgs/msg/Range", scalars=("range_m", "sigma_m")),
    _Kind(Bearing, "fleetloc_msgs/msg/Bearing", scalars=("bearing_rad", "sigma_rad")),
    _Kind(RangeBearing, "fleetloc_msgs/msg/RangeBearing",
          scalars=("range_m", "bearing_rad", "sigma_range_m", "sigma_bearing_rad")),
    _Kind(RelativePose, "fleetloc_msgs/msg/RelativePose", has_target_kind=False,
          vector=("pose_xyt", ("x_m", "y_m", "theta_rad")), matrix=("cov_3x3", 3)),
    _Kind(RelativePosition, "fleetloc_msgs/msg/RelativePosition", vector=("xy_m", ("x_m", "y_m")),
          matrix=("cov_2x2", 2)),
    _Kind(LandmarkPosition, "fleetloc_msgs/msg/LandmarkPosition", id_field="landmark", has_target_kind=False,
          vector=("xy_m", ("x_m", "y_m")), matrix=("cov_2x2", 2)),
)}
_BY_MSGTYPE: dict[str, _Kind] = {k.msgtype: k for k in _KINDS.values()}


def measurement_msgtype(cls: type[Observation]) -> str:
    """The fleetloc_msgs type of a measurement kind; KeyError for odometry (nav_msgs/Odometry)."""
    return _KINDS[cls].msgtype


def measurement_types() -> dict[str, type[Observation]]:
    """fleetloc_msgs type -> the kind it carries."""
    return {t: k.cls for t, k in _BY_MSGTYPE.items()}


def measurement_to_ros(obs: Observation, store=None) -> tuple[str, Any]:
    """(msgtype, message) of any kind but odometry; header frame: the observer's body frame (the
    reference frame for a landmark's position)."""
    store = store or ifc.typestore()
    k = _KINDS[type(obs)]
    kw: dict[str, Any] = {name: float(getattr(obs, name)) for name in k.scalars}
    kw[k.id_field] = getattr(obs, k.id_field)
    if k.has_target_kind:
        kw["target_kind"] = TARGET_KINDS.index(obs.target_kind)
    if k.vector:
        field, names = k.vector
        kw.update({n: float(v) for n, v in zip(names, getattr(obs, field))})
    if k.matrix:
        kw["covariance"] = np.asarray(getattr(obs, k.matrix[0]), dtype=np.float64).reshape(-1)
    frame = MAP_FRAME if k.cls is LandmarkPosition else base_frame(obs.robot)
    return k.msgtype, store.types[k.msgtype](header=header(obs.stamp_ns, frame, store), **kw)


def measurement_fields(msgtype: str, msg: Any) -> tuple[type[Observation], dict[str, Any]]:
    """A fleetloc_msgs message -> (kind, its fields) without robot, stamp_ns, seq and boot_id (the
    transport gives those: the namespace, the header stamp, the sender's numbering). KeyError for a
    type that is not fleetloc_msgs; ValueError for a target_kind that is neither."""
    k = _BY_MSGTYPE[msgtype]
    kw: dict[str, Any] = {name: float(getattr(msg, name)) for name in k.scalars}
    kw[k.id_field] = str(getattr(msg, k.id_field))
    if k.has_target_kind:
        tk = int(msg.target_kind)
        if not 0 <= tk < len(TARGET_KINDS):
            raise ValueError(f"target_kind {tk} is neither TARGET_ROBOT (0) nor TARGET_LANDMARK (1)")
        kw["target_kind"] = TARGET_KINDS[tk]
    if k.vector:
        field, names = k.vector
        kw[field] = tuple(float(getattr(msg, n)) for n in names)
    if k.matrix:
        field, n = k.matrix
        flat = [float(v) for v in msg.covariance]
        kw[field] = tuple(tuple(flat[i * n:(i + 1) * n]) for i in range(n))
    return k.cls, kw


# ---- odometry ---------------------------------------------------------------------------------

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


#: row-major indices of the (x, y, yaw) block in a 6x6 (x, y, z, roll, pitch, yaw) covariance
_BLOCK = (0, 1, 5, 6, 7, 11, 30, 31, 35)


_BLOCK_INDEX = np.array(_BLOCK)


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
    msg.pose.covariance[list(_BLOCK)] = np.asarray(state.pose_cov).reshape(-1)
    tw = msg.twist.twist
    tw.linear.x, tw.linear.y, tw.angular.z = (float(v) for v in state.twist)
    msg.twist.covariance[list(_BLOCK)] = np.asarray(state.twist_cov).reshape(-1)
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


def pose_stamped_payloads(stamps_ns, xyt, frame_id: str, store=None) -> Iterator[tuple[int, bytes]]:
    """geometry_msgs/PoseStamped of planar poses (x [m], y [m], theta [rad]) in `frame_id`,
    serialized (CDR), one message filled in place (odometry_payloads says why)."""
    store = store or ifc.typestore()
    msg = store.types[ifc.POSE_STAMPED](header=header(0, frame_id, store), pose=planar_pose((0.0, 0.0, 0.0), store))
    for ns, pose in zip(stamps_ns, xyt):
        set_stamp(msg.header, ns)
        set_planar_pose(msg.pose, pose)
        yield ns, bytes(store.serialize_cdr(msg, ifc.POSE_STAMPED))


# ---- estimates out ----------------------------------------------------------------------------

def _rotated_block(est: RobotEstimate) -> list[float]:
    """The estimate's (x, y, theta) covariance rotated into the header frame, row-major (9 floats;
    zeros without one): C' = J C J^T, J = [[c, -s, 0], [s, c, 0], [0, 0, 1]] at theta, written out
    because numpy's per-call overhead on a 3x3 costs more than the 27 products."""
    if est.cov_3x3 is None:
        return [0.0] * 9
    (a, b, e), (_, d, f), (_, _, g) = est.cov_3x3  # symmetric: the upper triangle
    c, s = math.cos(est.xyt[2]), math.sin(est.xyt[2])
    xx = c * c * a - 2 * c * s * b + s * s * d
    yy = s * s * a + 2 * c * s * b + c * c * d
    xy = c * s * (a - d) + (c * c - s * s) * b
    xt, yt = c * e - s * f, s * e + c * f
    return [xx, xy, xt, xy, yy, yt, xt, yt, float(g)]


def empty_pose_estimate(frame_id: str = MAP_FRAME, store=None) -> Any:
    """A geometry_msgs/PoseWithCovarianceStamped in `frame_id` for fill_pose_estimate to write into."""
    store = store or ifc.typestore()
    return store.types[ifc.POSE_WITH_COVARIANCE_STAMPED](
        header=header(0, frame_id, store),
        pose=store.types["geometry_msgs/msg/PoseWithCovariance"](pose=planar_pose((0.0, 0.0, 0.0), store),
                                                                 covariance=np.zeros(36)))


def fill_pose_estimate(msg: Any, est: RobotEstimate) -> Any:
    """Write a robot's estimate into a PoseWithCovarianceStamped in place (its frame untouched):
    stamp, pose, and the covariance rotated into the frame (module docstring; 0 where the estimate
    has none, z, roll and pitch always 0)."""
    set_stamp(msg.header, est.stamp_ns)
    set_planar_pose(msg.pose.pose, est.xyt)
    msg.pose.covariance[list(_BLOCK)] = _rotated_block(est)
    return msg


def estimate_pose(est: RobotEstimate, frame_id: str = MAP_FRAME, store=None) -> Any:
    """geometry_msgs/PoseWithCovarianceStamped of a robot's estimate in `frame_id` (fill_pose_estimate)."""
    return fill_pose_estimate(empty_pose_estimate(frame_id, store), est)


def empty_transform(robot: str, frame_id: str = MAP_FRAME, store=None) -> Any:
    """A geometry_msgs/TransformStamped `frame_id` -> `<robot>/odom` for fill_transform to write into."""
    store = store or ifc.typestore()
    t = store.types
    v3, q = t["geometry_msgs/msg/Vector3"], t["geometry_msgs/msg/Quaternion"]
    return t["geometry_msgs/msg/TransformStamped"](
        header=header(0, frame_id, store), child_frame_id=odom_frame(robot),
        transform=t["geometry_msgs/msg/Transform"](translation=v3(x=0.0, y=0.0, z=0.0),
                                                   rotation=q(x=0.0, y=0.0, z=0.0, w=1.0)))


def fill_transform(tr: Any, est: RobotEstimate) -> Any:
    """Write ref_T_odom (x [m], y [m], theta [rad]) of a linked estimate into a TransformStamped in
    place, at the estimate's stamp."""
    x, y, th = est.ref_T_odom_xyt
    set_stamp(tr.header, est.stamp_ns)
    v, q = tr.transform.translation, tr.transform.rotation
    v.x, v.y, v.z = float(x), float(y), 0.0
    q.x, q.y, q.z, q.w = 0.0, 0.0, math.sin(th / 2), math.cos(th / 2)
    return tr


def estimate_tf(est: RobotEstimate, frame_id: str = MAP_FRAME, store=None) -> Any | None:
    """tf2_msgs/TFMessage with one transform `frame_id` -> `<robot>/odom` = ref_T_odom at the
    estimate's stamp; None while the robot is not linked (no ref_T_odom)."""
    return estimates_tf([est], frame_id, store)


def estimates_tf(estimates: list[RobotEstimate], frame_id: str = MAP_FRAME, store=None) -> Any | None:
    """One tf2_msgs/TFMessage with `frame_id` -> `<robot>/odom` = ref_T_odom of every linked robot
    among `estimates`, each at its estimate's stamp (ROS's /tf carries many transforms per message);
    None when none is linked."""
    store = store or ifc.typestore()
    transforms = [fill_transform(empty_transform(e.robot, frame_id, store), e)
                  for e in estimates if e.ref_T_odom_xyt is not None]
    return store.types[ifc.TF_MESSAGE](transforms=transforms) if transforms else None


class CdrWriter:
    """Serializes messages of one type to CDR (little-endian, with the 4-byte encapsulation header)
    with rosbags' generated serializer for the type, looked up once, into a buffer reused while the
    size stays the same: Typestore.serialize_cdr looks the type up, allocates and copies per call,
    3x the cost of the serialization itself for a pose."""

    def __init__(self, msgtype: str, store=None) -> None:
        self._store = store or ifc.typestore()
        msgdef = self._store.get_msgdef(msgtype)
        self._size, self._write = msgdef.getsize_cdr, msgdef.serialize_cdr_le
        self._buf = bytearray()  # sized by the first message

    def __call__(self, msg: Any) -> bytes:
        """The message's CDR bytes (a copy: the buffer is written again by the next call)."""
        size = 4 + self._size(0, msg, self._store)
        if len(self._buf) != size:
            self._buf = bytearray(size)
            self._buf[1] = 1  # little-endian CDR: encapsulation 0x0001
        self._write(memoryview(self._buf)[4:], 0, msg, self._store)
        return bytes(self._buf)


class CdrReader:
    """Deserializes CDR payloads (with the 4-byte encapsulation header, either byte order) of one
    message type with rosbags' generated deserializers for the type, looked up once: what
    Typestore.deserialize_cdr does, without its per-call lookup. rosbags' SerdeError for a payload
    that is not the type's (short, garbled, too long)."""

    def __init__(self, msgtype: str, store=None) -> None:
        self._store = store or ifc.typestore()
        self.msgtype = msgtype
        msgdef = self._store.get_msgdef(msgtype)
        self._cls, self._le, self._be = msgdef.cls, msgdef.deserialize_cdr_le, msgdef.deserialize_cdr_be

    def __call__(self, raw: bytes) -> Any:
        if len(raw) < 4 or raw[0] != 0 or raw[1] > 1:
            raise SerdeError("Invalid or unsupported CDR encapsulation.")
        try:
            msg, pos = (self._le if raw[1] else self._be)(memoryview(raw)[4:], 0, self._cls, self._store)
        except (struct.error, UnicodeDecodeError, ValueError) as exc:
            raise SerdeError(f"Could not deserialize {self.msgtype!r}: {exc}") from exc
        if pos + 4 + 3 < len(raw):  # at most 3 bytes of padding after the message
            raise SerdeError(f"CDR message size mismatch for {self.msgtype!r}.")
        return msg
