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
    rows: list[tuple[int, str, str, bytes]] = []  # (stamp_ns, topic, msgtype, CDR)
    odometry: dict[str, list[Odometry]] = defaultdict(list)
    for obs in observations:
        if isinstance(obs, Odometry):
            odometry[obs.robot].append(obs)
        else:
            msgtype, msg = convert.measurement_to_ros(obs, store)
            rows.append((obs.stamp_ns, measurement_topic(obs.robot, obs.KIND), msgtype,
                         bytes(store.serialize_cdr(msg, msgtype))))
    for robot, odos in odometry.items():
        odos.sort(key=lambda o: o.stamp_ns)
        topic = odometry_topic(robot)
        rows += [(ns, topic, ifc.ODOMETRY, raw) for ns, raw in convert.odometry_payloads(odos, store)]
    for robot, traj in (truth or {}).items():
        topic = truth_topic(robot)
        rows += [(ns, topic, ifc.POSE_STAMPED, raw) for ns, raw in convert.pose_stamped_payloads(
            traj.stamps_ns.tolist(), traj.xyt.tolist(), convert.MAP_FRAME, store)]
    rows.sort(key=lambda r: r[0])  # stable: a topic's messages keep their order at equal stamps

    counts: dict[str, int] = defaultdict(int)
    with Writer(Path(out), version=Writer.VERSION_LATEST, storage_plugin=StoragePlugin.MCAP) as writer:
        if reference_robot is not None:
            writer.set_custom_data(REFERENCE_ROBOT_KEY, reference_robot)
        connections: dict[str, Any] = {}
        for ns, topic, msgtype, raw in rows:
            conn = connections.get(topic)
            if conn is None:
                conn = connections[topic] = writer.add_connection(topic, msgtype, typestore=store)
            writer.write(conn, ns, raw)
            counts[topic] += 1
    return dict(counts)
