"""Any observation stream with its truth -> a rosbag2 folder (MCAP storage) with exactly the fleetloc
ROS 2 convention's topics, through rosbags' writer (CDR and the MCAP schemas are rosbags', never
hand-written):

| topic | type | what |
|---|---|---|
| `/<robot>/odom` | nav_msgs/msg/Odometry | the robot's odometry (transports.ros2.odometry) |
| `/<robot>/fleetloc/<kind>` | fleetloc_msgs/msg/<Kind> | every other kind, published by its observer |
| `/<robot>/ground_truth` | geometry_msgs/msg/PoseStamped | truth, frame `map` (scoring only) |

A landmark map's sender (`map` in fleetloc's datasets) is a namespace like any robot's. Each message
is stored at its own stamp (the bag's receive time = the header stamp), so the bag replays in the
order the observations happened. The reference robot, when the source has one, is kept in the
bag's metadata (custom_data `fleetloc.reference_robot`), since no topic carries it and the replay
needs it to put the graph's frame where the source had it; so are the run's start, the start poses
and the landmarks (ReplayFrame, `fleetloc.replay_frame`): a replay of the bag is then the replay of
the source, number for number.
"""

from __future__ import annotations

import itertools
import json
from collections import defaultdict
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from rosbags.rosbag2 import StoragePlugin, Writer

from fleetloc.estimator.types import Trajectory
from fleetloc.factors.base import Observation
from fleetloc.factors.odometry import Odometry
from fleetloc.transports.ros2 import convert, interfaces as ifc
from fleetloc.transports.ros2.odometry import odometry_payloads

#: a progress bar: wrap(iterable, label, total) -> the iterable (tools.progress.progress_bar)
Progress = Callable[[Iterable, str, int], Iterable]
#: the custom_data key holding the source's reference robot
REFERENCE_ROBOT_KEY = "fleetloc.reference_robot"
#: the custom_data key holding, as JSON, what else a replay of the source takes that no topic carries
#: (ReplayFrame): where its run starts, its start poses, its surveyed landmarks
REPLAY_FRAME_KEY = "fleetloc.replay_frame"


@dataclass(frozen=True)
class ReplayFrame:
    """What a source's replay takes besides observations and truth, kept in the bag so that replaying
    the bag replays the source: `start_ns` (the run's start: the evaluation grid is laid from it, and
    a loader may start it before the first observation, e.g. at the first truth sample),
    `initial_poses` (robot -> (x [m], y [m], theta [rad]): the baselines' given starts, exactly as the
    source gives them rather than re-interpolated from the truth topic) and `landmarks` (id -> (x, y)
    [m] in the reference frame: known positions the report draws)."""

    start_ns: int
    initial_poses: dict[str, tuple[float, float, float]]
    landmarks: dict[str, tuple[float, float]]

    def to_json(self) -> str:
        # repr-exact floats: json writes the shortest repr that reads back the same float
        return json.dumps({"start_ns": self.start_ns, "initial_poses": {r: list(map(float, p)) for r, p in
                                                                           self.initial_poses.items()},
                           "landmarks": {k: list(map(float, v)) for k, v in self.landmarks.items()}})

    @staticmethod
    def from_json(text: str) -> "ReplayFrame":
        """ValueError (naming what is wrong) for text that is not one."""
        try:
            d = json.loads(text)
            return ReplayFrame(int(d["start_ns"]), {str(r): tuple(float(v) for v in p) for r, p in
                                                    d["initial_poses"].items()},
                               {str(k): tuple(float(v) for v in xy) for k, xy in d["landmarks"].items()})
        except (ValueError, KeyError, TypeError, AttributeError) as exc:
            raise ValueError(f"custom_data {REPLAY_FRAME_KEY} is not a replay frame ({type(exc).__name__}: {exc})") \
                from None


def odometry_topic(robot: str) -> str:
    return f"/{robot}/odom"


def measurement_topic(robot: str, kind: str) -> str:
    return f"/{robot}/fleetloc/{kind}"


def truth_topic(robot: str) -> str:
    return f"/{robot}/ground_truth"


def write_rosbag2(out: str | Path, observations: list[Observation], truth: dict[str, Trajectory] | None = None,
                  reference_robot: str | None = None, distro: str = ifc.DEFAULT_DISTRO,
                  frame: ReplayFrame | None = None, progress: Progress | None = None) -> dict[str, int]:
    """Write the bag folder `out` (which must not exist: rosbags refuses to overwrite) and return the
    message count per topic. Observations need not be sorted; each robot's odometry is taken in
    stamp order. `frame`: kept in the bag's custom_data (REPLAY_FRAME_KEY) for a replay of it.
    `progress`: wrap(iterable, label, total) -> iterable (tools.progress), for the serializing and
    the writing."""
    store = ifc.typestore(distro)
    odometry: dict[str, list[Odometry]] = defaultdict(list)
    measurements = []
    for obs in observations:
        (odometry[obs.robot] if isinstance(obs, Odometry) else measurements).append(obs)
    n_truth = sum(len(t) for t in (truth or {}).values())
    # (stamp_ns, topic, msgtype, CDR): one row per message, serialized as it is made (odometry and
    # truth fill one message in place, odometry.odometry_payloads)
    made = itertools.chain(
        (_measurement_row(obs, store) for obs in measurements),
        *(_odometry_rows(robot, odos, store) for robot, odos in odometry.items()),
        *(_truth_rows(robot, traj, store) for robot, traj in (truth or {}).items()))
    rows = list(progress(made, "serializing", len(observations) + len(odometry) + n_truth) if progress else made)
    rows.sort(key=lambda r: r[0])  # stable: a topic's messages keep their order at equal stamps

    counts: dict[str, int] = defaultdict(int)
    with Writer(Path(out), version=Writer.VERSION_LATEST, storage_plugin=StoragePlugin.MCAP) as writer:
        if reference_robot is not None:
            writer.set_custom_data(REFERENCE_ROBOT_KEY, reference_robot)
        if frame is not None:
            writer.set_custom_data(REPLAY_FRAME_KEY, frame.to_json())
        connections: dict[str, Any] = {}
        for ns, topic, msgtype, raw in (progress(rows, "writing", len(rows)) if progress else rows):
            conn = connections.get(topic)
            if conn is None:
                conn = connections[topic] = writer.add_connection(topic, msgtype, typestore=store)
            writer.write(conn, ns, raw)
            counts[topic] += 1
    return dict(counts)


def _measurement_row(obs: Observation, store) -> tuple[int, str, str, bytes]:
    msgtype, msg = convert.measurement_to_ros(obs, store)
    return obs.stamp_ns, measurement_topic(obs.robot, obs.KIND), msgtype, bytes(store.serialize_cdr(msg, msgtype))


def _odometry_rows(robot: str, odos: list[Odometry], store) -> Iterator[tuple[int, str, str, bytes]]:
    topic = odometry_topic(robot)
    for ns, raw in odometry_payloads(sorted(odos, key=lambda o: o.stamp_ns), store):
        yield ns, topic, ifc.ODOMETRY, raw


def _truth_rows(robot: str, traj: Trajectory, store) -> Iterator[tuple[int, str, str, bytes]]:
    topic = truth_topic(robot)
    for ns, raw in convert.pose_stamped_payloads(traj.stamps_ns.tolist(), traj.xyt.tolist(), convert.MAP_FRAME, store):
        yield ns, topic, ifc.POSE_STAMPED, raw
