"""Foxglove well-known schemas (JSON encoding) for what fleetloc records, and the planar conversions.

Foxglove opens an MCAP channel as a 3D-panel type when its schema is named like one of its
well-known schemas (`foxglove.PoseInFrame`, `foxglove.FrameTransform`, ...) and the messages follow
that schema. The JSON Schemas below are the required subset of the ones Foxglove publishes
(https://github.com/foxglove/foxglove-sdk/tree/main/schemas/jsonschema), assembled from the same
building blocks (time, Vector3, Quaternion, Pose); optional fields fleetloc never fills are left out.

Planar poses: a Pose2 (x [m], y [m], theta [rad]) is the 3D pose at z = 0 rotated by theta about +z,
quaternion (x, y, z, w) = (0, 0, sin(theta/2), cos(theta/2)). A FrameTransform from parent to child
holds parent_T_child: the child frame's origin (translation) and orientation in the parent frame,
so a point p_child maps to p_parent = R p_child + t (Foxglove's convention, same as our a_T_b).
"""

from __future__ import annotations

import math
from typing import Any

POSE_IN_FRAME = "foxglove.PoseInFrame"
FRAME_TRANSFORM = "foxglove.FrameTransform"

_TIME = {
    "type": "object",
    "title": "time",
    "properties": {
        "sec": {"type": "integer", "minimum": 0},
        "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999},
    },
    "required": ["sec", "nsec"],
}


def _numbers(title: str, names: str) -> dict:
    return {"title": title, "type": "object",
            "properties": {n: {"type": "number"} for n in names}, "required": list(names)}


_VECTOR3 = _numbers("foxglove.Vector3", "xyz")
_QUATERNION = _numbers("foxglove.Quaternion", "xyzw")
_POSE = {"title": "foxglove.Pose", "type": "object",
         "properties": {"position": _VECTOR3, "orientation": _QUATERNION}, "required": ["position", "orientation"]}

#: JSON Schemas by Foxglove schema name (the MCAP schema record's name; encoding "jsonschema").
SCHEMAS: dict[str, dict] = {
    POSE_IN_FRAME: {
        "title": POSE_IN_FRAME,
        "description": "A timestamped pose for an object or reference frame in 3D space",
        "type": "object",
        "properties": {"timestamp": _TIME, "frame_id": {"type": "string"}, "pose": _POSE},
        "required": ["timestamp", "frame_id", "pose"],
    },
    FRAME_TRANSFORM: {
        "title": FRAME_TRANSFORM,
        "description": "A transform between two reference frames in 3D space (child pose in the parent frame)",
        "type": "object",
        "properties": {"timestamp": _TIME, "parent_frame_id": {"type": "string"},
                       "child_frame_id": {"type": "string"}, "translation": _VECTOR3, "rotation": _QUATERNION},
        "required": ["timestamp", "parent_frame_id", "child_frame_id", "translation", "rotation"],
    },
}


def time_msg(stamp_ns: int) -> dict[str, int]:
    """Foxglove `time` {sec, nsec} from integer nanoseconds (>= 0)."""
    if stamp_ns < 0:
        raise ValueError(f"stamp_ns={stamp_ns}: Foxglove time cannot be negative")
    sec, nsec = divmod(int(stamp_ns), 1_000_000_000)
    return {"sec": sec, "nsec": nsec}


def yaw_quaternion(theta_rad: float) -> dict[str, float]:
    """Unit quaternion (x, y, z, w) of a rotation by theta about +z."""
    half = 0.5 * float(theta_rad)
    return {"x": 0.0, "y": 0.0, "z": math.sin(half), "w": math.cos(half)}


def pose2_to_pose(xyt: tuple[float, float, float] | Any) -> dict[str, dict[str, float]]:
    """foxglove.Pose of a planar pose (x [m], y [m], theta [rad]) at z = 0."""
    x, y, theta = (float(v) for v in xyt)
    return {"position": {"x": x, "y": y, "z": 0.0}, "orientation": yaw_quaternion(theta)}


def pose_in_frame(stamp_ns: int, frame_id: str, xyt) -> dict:
    """foxglove.PoseInFrame: `frame_id`_T_body as a planar pose."""
    return {"timestamp": time_msg(stamp_ns), "frame_id": frame_id, "pose": pose2_to_pose(xyt)}


def frame_transform(stamp_ns: int, parent_frame_id: str, child_frame_id: str, parent_T_child_xyt) -> dict:
    """foxglove.FrameTransform holding parent_T_child (child origin and heading in the parent frame)."""
    pose = pose2_to_pose(parent_T_child_xyt)
    return {"timestamp": time_msg(stamp_ns), "parent_frame_id": parent_frame_id, "child_frame_id": child_frame_id,
            "translation": pose["position"], "rotation": pose["orientation"]}
