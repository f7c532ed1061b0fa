"""ROS 2 messages <-> fleetloc observations and estimates.

Frames and units: fleetloc's planar poses are (x [m], y [m], theta [rad]); a ROS pose's yaw is read
from its quaternion (atan2(2(wz + xy), 1 - 2(y^2 + z^2)), roll and pitch ignored: the robots move on
a plane) and written as the rotation (0, 0, sin(theta/2), cos(theta/2)). Stamps are integer ns
(header.stamp = sec * 1e9 + nanosec).

**Measurements** (every kind but odometry) travel as fleetloc_msgs (interfaces): the same fields as
the kind's dataclass, each vector split into named components and each covariance row-major; the
observer is the robot whose namespace the topic is under, so it is not in the message.

**Odometry** travels as nav_msgs/msg/Odometry: transports.ros2.odometry.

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
from fleetloc.factors.range import Range
from fleetloc.factors.range_bearing import RangeBearing
from fleetloc.factors.relative_pose import RelativePose
from fleetloc.factors.relative_position import RelativePosition
from fleetloc.transports.ros2 import interfaces as ifc

NS = 1_000_000_000
#: the reference frame's name in ROS (the fleet's frame: the reference robot's start, or the landmarks')
MAP_FRAME = "map"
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
    out[list(PLANAR_BLOCK)] = np.asarray(cov3, dtype=float).reshape(-1)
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


# ---- planar poses in ROS's 6x6 covariances ---------------------------------------------------

#: row-major indices of the (x, y, yaw) block in a 6x6 (x, y, z, roll, pitch, yaw) covariance
PLANAR_BLOCK = (0, 1, 5, 6, 7, 11, 30, 31, 35)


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
    msg.pose.covariance[list(PLANAR_BLOCK)] = _rotated_block(est)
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
