"""The server's estimates out as ROS 2 topics over rmw_zenoh, so ROS 2 tools (RViz2, `ros2 topic echo`
with `RMW_IMPLEMENTATION=rmw_zenoh_cpp`) see them:

    /<robot>/fleetloc/pose   geometry_msgs/msg/PoseWithCovarianceStamped, frame `frame_id` (the
                             fleet's reference frame, `map`), for every linked robot
    /tf                      tf2_msgs/msg/TFMessage: `frame_id` -> `<robot>/odom` = ref_T_odom of
                             every linked robot of one publish, in one message

Messages: transports.ros2.convert (covariance rotated into the frame, z/roll/pitch 0). Each sample
carries rmw_zenoh's attachment (a per-publisher sequence number from 1, the source timestamp [ns],
the publisher's GID), and the node `/fleetloc` and each publisher announce themselves with rmw_zenoh
liveliness tokens (what `ros2 node list` / `ros2 topic list` read). Congestion control DROP: a slow
ROS subscriber never stalls the server, the next estimate supersedes a dropped one (as on the JSON
estimate keys). Robots whose ids are no ROS names (a `-`, a leading digit) get no pose topic
(counted in `skipped`); their transform is still on /tf, whose frame ids may hold any characters.
"""

from __future__ import annotations

import itertools
import re
import time
from dataclasses import dataclass
from typing import Any

import zenoh

from fleetloc.estimator.types import RobotEstimate
from fleetloc.transports.ros2 import convert, interfaces as ifc
from fleetloc.transports.ros2.rmw_zenoh import (NO_TYPE_HASH, PUBLISHER, Attachment, Node, QoS, TopicKey,
                                                  entity_gid, topic_key)

NODE_NAME = "fleetloc"
#: distributions whose rmw_zenoh keys carry no type hash
HASHLESS = frozenset({"foxy", "humble"})
#: a ROS topic name token (rcl: letters, digits, underscores, not starting with a digit)
_ROS_NAME = re.compile(r"[A-Za-z_][A-Za-z0-9_]*\Z")
TF_TOPIC = "/tf"


def pose_topic(robot: str) -> str:
    return f"/{robot}/fleetloc/pose"


@dataclass
class _Endpoint:
    """One declared publisher: its Zenoh publisher, liveliness token, GID and sequence counter."""

    publisher: zenoh.Publisher
    token: Any
    gid: bytes
    seq: itertools.count

    def put(self, payload: bytes) -> None:
        att = Attachment(next(self.seq), time.time_ns(), self.gid).encode()
        self.publisher.put(payload, attachment=att)


class Ros2Outbound:
    """Publishes estimates on one session (module docstring). Worker thread only.

    domain: ROS_DOMAIN_ID; frame_id: the reference frame's name; distro: which definitions and
    whether keys carry type hashes (Humble and Foxy: TypeHashNotSupported)."""

    def __init__(self, session: zenoh.Session, domain: int, frame_id: str = convert.MAP_FRAME,
                 distro: str = ifc.DEFAULT_DISTRO) -> None:
        self._session = session
        self.domain = domain
        self.frame_id = frame_id
        self._distro = distro
        self._store = ifc.typestore(distro)
        self._node = Node(domain, str(session.info.zid()), 0, "/", NODE_NAME)
        self._node_token = session.liveliness().declare_token(self._node.token())
        self._endpoints: dict[str, _Endpoint] = {}
        self._eids = itertools.count(1)
        # one message object per robot, filled in place for each estimate, and one serializer per type:
        # building a pose's dozen rosbags objects cost 4x serializing it (convert.CdrWriter)
        self._poses: dict[str, Any] = {}
        self._transforms: dict[str, Any] = {}
        self._tf = self._store.types[ifc.TF_MESSAGE](transforms=[])
        self._write_pose = convert.CdrWriter(ifc.POSE_WITH_COVARIANCE_STAMPED, self._store)
        self._write_tf = convert.CdrWriter(ifc.TF_MESSAGE, self._store)
        #: estimates of robots without a ROS-name id (no pose topic)
        self.skipped = 0

    def _key(self, topic: str, msgtype: str) -> TopicKey:
        return topic_key(self.domain, topic, msgtype, NO_TYPE_HASH if self._distro in HASHLESS else
                         ifc.type_hash(msgtype, self._distro))

    def _endpoint(self, topic: str, msgtype: str) -> _Endpoint:
        ep = self._endpoints.get(topic)
        if ep is None:
            key = self._key(topic, msgtype)
            liveliness = self._node.endpoint_token(next(self._eids), PUBLISHER, key, QoS(depth=10))
            # REMOTE: the server's own ROS subscriptions (`<domain>/*/fleetloc/**`) must not receive it
            pub = self._session.declare_publisher(key.keyexpr, congestion_control=zenoh.CongestionControl.DROP,
                                                  reliability=zenoh.Reliability.RELIABLE,
                                                  allowed_destination=zenoh.Locality.REMOTE)
            ep = self._endpoints[topic] = _Endpoint(pub, self._session.liveliness().declare_token(liveliness),
                                                    entity_gid(liveliness), itertools.count(1))
        return ep

    def publish(self, estimates: list[RobotEstimate]) -> int:
        """Put the linked robots' poses and one /tf message; returns the number of puts."""
        linked = [e for e in estimates if e.linked]
        if not linked:
            return 0
        puts = 0
        for est in linked:
            if _ROS_NAME.match(est.robot) is None:
                self.skipped += 1
                continue
            msg = self._poses.get(est.robot)
            if msg is None:
                msg = self._poses[est.robot] = convert.empty_pose_estimate(self.frame_id, self._store)
            self._endpoint(pose_topic(est.robot), ifc.POSE_WITH_COVARIANCE_STAMPED).put(
                self._write_pose(convert.fill_pose_estimate(msg, est)))
            puts += 1
        transforms = []
        for est in linked:
            if est.ref_T_odom_xyt is None:
                continue
            tr = self._transforms.get(est.robot)
            if tr is None:
                tr = self._transforms[est.robot] = convert.empty_transform(est.robot, self.frame_id, self._store)
            transforms.append(convert.fill_transform(tr, est))
        if transforms:
            self._tf.transforms = transforms
            self._endpoint(TF_TOPIC, ifc.TF_MESSAGE).put(self._write_tf(self._tf))
            puts += 1
        return puts

    def close(self) -> None:
        """Undeclare the publishers and the tokens (publishers' first: ROS sees them leave before the node)."""
        endpoints, self._endpoints = self._endpoints, {}
        for ep in endpoints.values():
            for e in (ep.token, ep.publisher):
                try:
                    e.undeclare()
                except Exception:  # noqa: BLE001 - already gone with the session
                    pass
        try:
            self._node_token.undeclare()
        except Exception:  # noqa: BLE001
            pass
