"""fleetloc's ROS 2 interfaces: the `fleetloc_msgs` message definitions shipped beside this module
(msg/fleetloc_msgs/msg/*.msg), registered in a rosbags typestore on top of a ROS 2 distribution's
standard messages, and the names and RIHS01 type hashes ROS 2 and rmw_zenoh use for them.

Why the hashes come from the .msg files through rosbags and are never written by hand: a ROS 2
package built from the same files (rosidl) computes the same REP-2016 hash from the same type
description, so its publishers' key expressions and fleetloc's match; a hand-kept constant would
drift the first time a comment-free field changes. (Comments do not enter the hash.)

Which standard-message definitions apply depends on the distribution: sensor_msgs/Range gained a
`variance` field in Jazzy, so a Foxy or Humble Range does not decode with Jazzy's definition.
Type hashes exist from Iron on (on Humble rmw_zenoh keys carry `TypeHashNotSupported`); for the
messages fleetloc uses they are the same in Jazzy and later stores.
"""

from __future__ import annotations

import functools
from importlib import resources

from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from rosbags.typesys.store import Typestore

#: the interface package fleetloc ships
PACKAGE = "fleetloc_msgs"

#: distributions by the name a topic map or an option gives (rosbags' stores)
DISTROS: dict[str, Stores] = {
    "foxy": Stores.ROS2_FOXY,
    "humble": Stores.ROS2_HUMBLE,
    "jazzy": Stores.ROS2_JAZZY,
}
#: the live side's default: the first LTS with type hashes and rmw_zenoh binaries
DEFAULT_DISTRO = "jazzy"

#: standard types fleetloc reads or writes
ODOMETRY = "nav_msgs/msg/Odometry"
POSE_STAMPED = "geometry_msgs/msg/PoseStamped"
POSE_WITH_COVARIANCE_STAMPED = "geometry_msgs/msg/PoseWithCovarianceStamped"
TF_MESSAGE = "tf2_msgs/msg/TFMessage"
SENSOR_RANGE = "sensor_msgs/msg/Range"


def msg_files() -> dict[str, str]:
    """Every fleetloc_msgs definition: ROS type name ("fleetloc_msgs/msg/Range") -> .msg text."""
    base = resources.files("fleetloc.transports.ros2") / "msg" / PACKAGE / "msg"
    return {f"{PACKAGE}/msg/{p.name[:-len('.msg')]}": p.read_text(encoding="utf-8")
            for p in sorted(base.iterdir(), key=lambda p: p.name) if p.name.endswith(".msg")}


def fleetloc_types() -> tuple[str, ...]:
    """The ROS type names of fleetloc_msgs, sorted."""
    return tuple(msg_files())


@functools.cache
def typestore(distro: str = DEFAULT_DISTRO) -> Typestore:
    """The distribution's standard messages plus fleetloc_msgs (cached: one store per distro, shared
    read-only by every caller). ValueError names the distributions known."""
    try:
        store = get_typestore(DISTROS[distro])
    except KeyError:
        raise ValueError(f"unknown ROS 2 distribution {distro!r}; known: {', '.join(DISTROS)}") from None
    types = {}
    for name, text in msg_files().items():
        types.update(get_types_from_msg(text, name))
    store.register(types)
    return store


def type_hash(msgtype: str, distro: str = DEFAULT_DISTRO) -> str:
    """The REP-2016 type hash `RIHS01_<64 hex>` of a type in the distro's store."""
    return typestore(distro).hash_rihs01(msgtype)


def dds_type_name(msgtype: str) -> str:
    """"pkg/msg/Name" -> "pkg::msg::dds_::Name_" (the DDS name rmw_zenoh puts in keys)."""
    pkg, sub, name = _split(msgtype)
    return f"{pkg}::{sub}::dds_::{name}_"


def ros_type_name(dds_name: str) -> str:
    """Inverse of dds_type_name; ValueError for a name not of that form."""
    parts = dds_name.split("::")
    if len(parts) != 4 or parts[2] != "dds_" or not parts[3].endswith("_") or not all(parts):
        raise ValueError(f"not a DDS type name of the form pkg::msg::dds_::Name_: {dds_name!r}")
    return f"{parts[0]}/{parts[1]}/{parts[3][:-1]}"


def _split(msgtype: str) -> tuple[str, str, str]:
    parts = msgtype.split("/")
    if len(parts) != 3 or not all(parts):
        raise ValueError(f"not a ROS type name of the form pkg/msg/Name: {msgtype!r}")
    return parts[0], parts[1], parts[2]
