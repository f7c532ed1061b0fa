"""The ROS 2 wire of `fleetloc bench load --wire ros2`: a publisher process that sends its share of the
simulated team as ROS 2 robots running rmw_zenoh would (transports.ros2: nav_msgs/Odometry poses on
`0/<robot>/odom/...`, fleetloc_msgs on `0/<robot>/fleetloc/<kind>/...`, CDR payloads, the 33-byte
attachment, one publisher and GID per topic), paced on the wall clock like the JSON publishers.
Measurements are serialized before t0, odometry as it goes out (ros2_messages says why). There are
no acks on the ROS side: the put times of the observations are dumped when the last one is out (a
ROS message that starts an odometry chain, the first of each robot, is no observation and is not
counted)."""

from __future__ import annotations

import heapq
import os
import pickle
import time
from collections import defaultdict
from collections.abc import Iterator
from pathlib import Path

import numpy as np

#: the domain the bench's server and ROS publishers use
DOMAIN = 0
#: the server options a ROS 2 run adds
SERVE_ARGS = ("--ros2", "--ros2-domain", str(DOMAIN))


def ros2_messages(observations) -> tuple[dict[str, str], Iterator[tuple[int, str, str, bytes, bool]]]:
    """A team's observations as ROS 2 messages: (topic -> type, and an iterator of (stamp_ns, topic,
    type, CDR, is an observation) in stamp order). Odometry is serialized as the iterator goes (one
    message per robot filled in place: ~20 us each, what a RobotClient spends encoding its JSON), so a
    publisher is ready at once instead of serializing its whole share first (seconds on a loaded
    machine, which made it start late and send its backlog as a burst)."""
    from fleetloc.factors.odometry import Odometry
    from fleetloc.transports.ros2 import convert, interfaces as ifc
    from fleetloc.transports.ros2.export import measurement_topic, odometry_topic
    from fleetloc.transports.ros2.odometry import odometry_payloads

    store = ifc.typestore()
    measurements = []
    odometry = defaultdict(list)
    for o in observations:
        if isinstance(o, Odometry):
            odometry[o.robot].append(o)
        else:
            msgtype, msg = convert.measurement_to_ros(o, store)
            measurements.append((o.stamp_ns, measurement_topic(o.robot, o.KIND), msgtype,
                                 bytes(store.serialize_cdr(msg, msgtype)), True))
    measurements.sort(key=lambda r: r[0])

    def chain(robot: str, odos: list) -> Iterator[tuple[int, str, str, bytes, bool]]:
        odos.sort(key=lambda o: o.stamp_ns)
        starts = {o.start_ns for o in odos} - {o.stamp_ns for o in odos}  # anchors: a chain's first message
        topic = odometry_topic(robot)
        return ((ns, topic, ifc.ODOMETRY, raw, ns not in starts) for ns, raw in odometry_payloads(odos, store))

    topics = {**{odometry_topic(r): ifc.ODOMETRY for r in odometry}, **{t: mt for _, t, mt, _, _ in measurements}}
    return topics, heapq.merge(measurements, *(chain(r, odos) for r, odos in odometry.items()), key=lambda r: r[0])


def ros2_publisher_main(argv: list[str]) -> int:
    """Child process (argv as tools.bench_load.publisher_main's): publish this share of the robots as
    ROS 2 robots, then dump the put times of their observations."""
    import zenoh

    from fleetloc.transports.ros2 import interfaces as ifc
    from fleetloc.transports.ros2.rmw_zenoh import Attachment, topic_key
    from fleetloc.transports.zenoh_session import SessionOptions, open_session

    scene_path, share, t0, endpoint, out = argv
    i, n = map(int, share.split("/"))
    observations = pickle.loads(Path(scene_path).read_bytes())
    robots = sorted({o.robot for o in observations})[i::n]
    mine = set(robots)
    topics, messages = ros2_messages([o for o in observations if o.robot in mine])
    sessions = {r: open_session(SessionOptions(mode="client", connect=(endpoint,)), retry_s=30.0) for r in robots}
    pubs: dict[str, tuple] = {}
    for topic, msgtype in topics.items():
        robot = topic.split("/")[1]
        key = topic_key(DOMAIN, topic, msgtype, ifc.type_hash(msgtype)).keyexpr
        pubs[topic] = (robot, sessions[robot].declare_publisher(
            key, congestion_control=zenoh.CongestionControl.BLOCK, reliability=zenoh.Reliability.RELIABLE),
            os.urandom(16), [0])
    times: dict[str, list[int]] = {r: [] for r in robots}
    while time.time_ns() < int(t0):
        time.sleep(0.005)
    for stamp, topic, _, raw, is_obs in messages:
        wait = (stamp - time.time_ns()) * 1e-9
        if wait > 0:
            time.sleep(wait)
        robot, pub, gid, seq = pubs[topic]
        seq[0] += 1
        pub.put(raw, attachment=Attachment(seq[0], time.time_ns(), gid).encode())
        if is_obs:
            times[robot].append(time.time_ns())
    time.sleep(1.0)  # what is queued reaches the server before the sessions close
    for s in sessions.values():
        s.close()
    np.savez(out, **{r: np.array(v, dtype=np.int64) for r, v in times.items()})
    return 0
