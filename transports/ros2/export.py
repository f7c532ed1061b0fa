"""Any observation stream with its truth -> a rosbag2 folder (MCAP storage) with exactly the fleetloc
ROS 2 convention's topics, through rosbags' writer (CDR and the MCAP schemas are rosbags', never
hand-written):

| topic | type | what |
|---|---|---|
| `/<robot>/odom` | nav_msgs/msg/Odometry | the robot's odometry (convert.odometry_messages) |
| `/<robot>/fleetloc/<kind>` | fleetloc_msgs/msg/<Kind> | every other kind, published by its observer |
| `/<robot>/ground_truth` | geometry_msgs/msg/PoseStamped | truth, frame `map` (scoring only) |

A landmark map's sender (`map` in fleetloc's datasets) is a namespace like any robot's. Each message
is stored at its own stamp (the bag's receive time = the header stamp), so the bag replays in the
order the observations happened. The reference robot, when the source has one, is kept in the
bag's metadata (custom_data `fleetloc.reference_robot`), since no topic carries it and the replay
needs it to put the graph's frame where the source had it.
"""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path
from typing import Any

from rosbags.rosbag2 import StoragePlugin, Writer

from fleetloc.estimator.types import Trajectory
from fleetloc.factors.base import Observation
from fleetloc.factors.odometry import Odometry
from fleetloc.transports.ros2 import convert, interfaces as ifc

#: the custom_data key holding the source's reference robot
REFERENCE_ROBOT_KEY = "fleetloc.reference_robot"


def odometry_topic(robot: str) -> str:
    return f"/{robot}/odom"


def measurement_topic(robot: str, kind: str) -> str:
    return f"/{robot}/fleetloc/{kind}"


def truth_topic(robot: str) -> str:
    return f"/{robot}/ground_truth"


def write_rosbag2(out: str | Path, observations: list[Observation], truth: dict[str, Trajectory] | None = None,
                  reference_robot: str | None = None, distro: str = ifc.DEFAULT_DISTRO) -> dict[str, int]:
    """Write the bag folder `out` (which must not exist: rosbags refuses to overwrite) and return the
    message count per topic. Observations need not be sorted; each robot's odometry is taken in
    stamp order."""
    store = ifc.typestore(distro)
    stamped: list[tuple[int, str, str, Any]] = []  # (stamp_ns, topic, msgtype, message)
    odometry: dict[str, list[Odometry]] = defaultdict(list)
    for obs in observations:
        if isinstance(obs, Odometry):
            odometry[obs.robot].append(obs)
        else:
            msgtype, msg = convert.measurement_to_ros(obs, store)
            stamped.append((obs.stamp_ns, measurement_topic(obs.robot, obs.KIND), msgtype, msg))
    for robot, odos in odometry.items():
        odos.sort(key=lambda o: o.stamp_ns)
        stamped += [(ns, odometry_topic(robot), ifc.ODOMETRY, m) for ns, m in convert.odometry_messages(odos, store)]
    pose_stamped = store.types[ifc.POSE_STAMPED]
    for robot, traj in (truth or {}).items():
        for ns, xyt in zip(traj.stamps_ns.tolist(), traj.xyt.tolist()):
            msg = pose_stamped(header=convert.header(ns, convert.MAP_FRAME, store), pose=convert.planar_pose(xyt, store))
            stamped.append((ns, truth_topic(robot), ifc.POSE_STAMPED, msg))
    stamped.sort(key=lambda r: r[0])  # stable: a topic's messages keep their order at equal stamps

    counts: dict[str, int] = defaultdict(int)
    with Writer(Path(out), version=Writer.VERSION_LATEST, storage_plugin=StoragePlugin.MCAP) as writer:
        if reference_robot is not None:
            writer.set_custom_data(REFERENCE_ROBOT_KEY, reference_robot)
        connections: dict[str, Any] = {}
        for ns, topic, msgtype, msg in stamped:
            conn = connections.get(topic)
            if conn is None:
                conn = connections[topic] = writer.add_connection(topic, msgtype, typestore=store)
            writer.write(conn, ns, bytes(store.serialize_cdr(msg, msgtype)))
            counts[topic] += 1
    return dict(counts)
