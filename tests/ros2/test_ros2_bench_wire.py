"""The ROS 2 wire of `fleetloc bench load --wire ros2` (tools/bench_ros2.py): the messages a publisher
sends for its share are every observation once, in stamp order, on the topics it declared, and
decode through the server's ROS input (transports.ros2.inbound) back into the same observations."""

from __future__ import annotations

import os

from fleetloc.datasets.sim_team import simulate_team
from fleetloc.factors.odometry import Odometry
from fleetloc.tools.bench_ros2 import DOMAIN, ros2_messages
from fleetloc.transports.ros2 import interfaces as ifc
from fleetloc.transports.ros2.inbound import Ros2Inbound
from fleetloc.transports.ros2.rmw_zenoh import Attachment, topic_key


def test_the_publishers_messages_decode_into_the_team_observations():
    scene = simulate_team(3, 6.0, odom_hz=20.0, meas_hz=5.0, max_targets=1, seed=1, arena_m=6.0)
    topics, messages = ros2_messages(scene.observations)
    messages = list(messages)
    stamps = [m[0] for m in messages]
    assert stamps == sorted(stamps)
    assert {m[1] for m in messages} == set(topics) and all(topics[m[1]] == m[2] for m in messages)
    assert sum(m[4] for m in messages) == len(scene.observations)  # the anchors are no observations
    inbound, gids, seq, got = Ros2Inbound(DOMAIN), {}, {}, []
    for stamp, topic, msgtype, raw, is_obs in messages:
        seq[topic] = seq.get(topic, 0) + 1
        att = Attachment(seq[topic], stamp, gids.setdefault(topic, os.urandom(16))).encode()
        obs = inbound.receive(inbound.route(topic_key(DOMAIN, topic, msgtype, ifc.type_hash(msgtype)).keyexpr), raw, att)
        assert (obs is not None) == is_obs, (topic, obs)
        if obs is not None:
            got.append(obs)
    key = lambda o: (o.stamp_ns, o.robot, o.KIND)  # noqa: E731
    want = sorted(scene.observations, key=key)
    got.sort(key=key)
    assert [key(o) for o in got] == [key(o) for o in want]
    for a, b in zip(want, got):
        if isinstance(a, Odometry):  # the mean twist, bit for bit (transports.ros2.odometry)
            assert b.twist == a.twist and b.start_ns == a.start_ns
