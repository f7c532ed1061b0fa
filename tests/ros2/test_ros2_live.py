"""`fleetloc serve --ros2` on loopback against ROS 2 robots written from the rmw_zenoh wire format
alone (its docs/design.md): raw zenoh-python puts on `<domain>/<topic>/<DDS type>/<RIHS01 hash>`,
CDR made by rosbags' serializer from a typestore this test builds itself (not fleetloc's converter
or interfaces), attachments made by zenoh-ext's serializer (not fleetloc's rmw_zenoh.Attachment);
an independent raw subscriber decodes the PoseWithCovarianceStamped and TFMessage the server puts
back and checks them against the server's estimates. Then the bad input of the ROS side: refused or
ignored with a reason on the rejected key and a count, nothing else lost, the server running."""

from __future__ import annotations

import json
import math
import os
import sys
import threading
import time
from pathlib import Path

import gtsam
import numpy as np
import pytest
import zenoh
import zenoh.ext as ze
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "transports"))
from live_helpers import FLEET, endpoint_of, scene, server, wait_until  # noqa: E402

from fleetloc.factors.odometry import Odometry  # noqa: E402
from fleetloc.factors.range_bearing import RangeBearing  # noqa: E402
from fleetloc.transports.zenoh_session import SessionOptions, open_session  # noqa: E402

DOMAIN = 3
MSG_DIR = Path(__file__).resolve().parents[2] / "transports" / "ros2" / "msg" / "fleetloc_msgs" / "msg"


def _store():
    store = get_typestore(Stores.ROS2_JAZZY)
    for f in sorted(MSG_DIR.glob("*.msg")):
        store.register(get_types_from_msg(f.read_text(), f"fleetloc_msgs/msg/{f.stem}"))
    return store


STORE = _store()
T = STORE.types


def data_key(topic: str, msgtype: str, type_hash: str | None = None) -> str:
    """rmw_zenoh's data key, from its design doc: <domain>/<topic>/<pkg>::msg::dds_::<Name>_/<hash>."""
    pkg, _, name = msgtype.split("/")
    return f"{DOMAIN}/{topic.strip('/')}/{pkg}::msg::dds_::{name}_/{type_hash or STORE.hash_rihs01(msgtype)}"


def attachment(seq: int, gid: bytes) -> bytes:
    """rmw_zenoh's attachment: zenoh-serialized (int64 seq, int64 source timestamp [ns], 16-byte GID)."""
    return ze.z_serialize((ze.Int64(seq), ze.Int64(time.time_ns()), gid)).to_bytes()


def stamp(ns: int):
    return T["builtin_interfaces/msg/Time"](sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)


def header(ns: int, frame: str):
    return T["std_msgs/msg/Header"](stamp=stamp(ns), frame_id=frame)


def odometry_msg(ns: int, robot: str, pose: gtsam.Pose2, twist_cov_3x3: np.ndarray):
    """nav_msgs/Odometry with the pose integrated so far and the twist covariance's x, y, yaw block."""
    cov = np.zeros((6, 6))
    cov[np.ix_([0, 1, 5], [0, 1, 5])] = twist_cov_3x3
    th = pose.theta()
    g = "geometry_msgs/msg/"
    return T["nav_msgs/msg/Odometry"](
        header=header(ns, f"{robot}/odom"), child_frame_id=f"{robot}/base_link",
        pose=T[g + "PoseWithCovariance"](pose=T[g + "Pose"](
            position=T[g + "Point"](x=pose.x(), y=pose.y(), z=0.0),
            orientation=T[g + "Quaternion"](x=0.0, y=0.0, z=math.sin(th / 2), w=math.cos(th / 2))),
            covariance=np.zeros(36)),
        twist=T[g + "TwistWithCovariance"](twist=T[g + "Twist"](
            linear=T[g + "Vector3"](x=0.0, y=0.0, z=0.0), angular=T[g + "Vector3"](x=0.0, y=0.0, z=0.0)),
            covariance=cov.reshape(-1)))


def ros_stream(observations) -> list[tuple[int, str, str, object]]:
    """(stamp, topic, type, message) of a team's observations as ROS robots publish them: odometry
    as the integrated pose (one message at the first interval's start), range-bearing as
    fleetloc_msgs/RangeBearing under the observer's namespace."""
    out, pose, last = [], {}, {}
    for o in sorted(observations, key=lambda o: o.stamp_ns):
        if isinstance(o, Odometry):
            xi, S = o.increment()
            if o.robot not in pose:
                pose[o.robot] = gtsam.Pose2()
                out.append((o.start_ns, f"/{o.robot}/odom", "nav_msgs/msg/Odometry",
                            odometry_msg(o.start_ns, o.robot, pose[o.robot], np.zeros((3, 3)))))
            assert last.get(o.robot, o.start_ns) == o.start_ns  # contiguous: each message ends the interval
            pose[o.robot] = pose[o.robot].compose(gtsam.Pose2.Expmap(np.asarray(xi)))
            dt = (o.stamp_ns - o.start_ns) * 1e-9
            out.append((o.stamp_ns, f"/{o.robot}/odom", "nav_msgs/msg/Odometry",
                        odometry_msg(o.stamp_ns, o.robot, pose[o.robot], np.asarray(S) / dt ** 2)))
            last[o.robot] = o.stamp_ns
        elif isinstance(o, RangeBearing):
            msg = T["fleetloc_msgs/msg/RangeBearing"](
                header=header(o.stamp_ns, f"{o.robot}/base_link"), target=o.target, target_kind=0,
                range_m=o.range_m, bearing_rad=o.bearing_rad, sigma_range_m=o.sigma_range_m,
                sigma_bearing_rad=o.sigma_bearing_rad)
            out.append((o.stamp_ns, f"/{o.robot}/fleetloc/range_bearing", "fleetloc_msgs/msg/RangeBearing", msg))
    return out


class RosSide:
    """ROS robots (one publisher and GID per topic) and a ROS listener, on one raw client session."""

    def __init__(self, endpoint: str) -> None:
        self.session = open_session(SessionOptions(mode="client", connect=(endpoint,)))
        self.pubs: dict[str, tuple[zenoh.Publisher, bytes, list[int]]] = {}
        self.got: dict[str, list[tuple[bytes, bytes | None]]] = {}  # data key -> [(payload, attachment)]
        self.rejected: list[dict] = []
        self._lock = threading.Lock()
        self._subs = [self.session.declare_subscriber(f"{DOMAIN}/**", self._on_data),
                      self.session.declare_subscriber(f"fleetloc/{FLEET}/*/rejected", self._on_rejected)]

    def _on_data(self, s: zenoh.Sample) -> None:
        with self._lock:
            att = s.attachment
            self.got.setdefault(str(s.key_expr), []).append((s.payload.to_bytes(), None if att is None else att.to_bytes()))

    def _on_rejected(self, s: zenoh.Sample) -> None:
        with self._lock:
            self.rejected.append(json.loads(s.payload.to_bytes()))

    def put(self, key: str, payload: bytes, *, with_attachment: bool = True) -> None:
        if key not in self.pubs:
            pub = self.session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK,
                                                 reliability=zenoh.Reliability.RELIABLE)
            self.pubs[key] = (pub, os.urandom(16), [0])
        pub, gid, seq = self.pubs[key]
        seq[0] += 1
        if with_attachment:
            pub.put(payload, attachment=attachment(seq[0], gid))
        else:
            pub.put(payload)

    def publish(self, stream) -> None:
        for i, (_, topic, msgtype, msg) in enumerate(stream):
            self.put(data_key(topic, msgtype), bytes(STORE.serialize_cdr(msg, msgtype)))
            if i % 50 == 49:
                time.sleep(0.01)

    def all(self, topic: str, msgtype: str) -> list:
        """[(message, attachment)] received on the topic, in arrival order."""
        with self._lock:
            got = list(self.got.get(data_key(topic, msgtype), ()))
        return [(STORE.deserialize_cdr(p, msgtype), a) for p, a in got]

    def latest(self, topic: str, msgtype: str):
        got = self.all(topic, msgtype)
        return got[-1] if got else None

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()
        self.session.close()


@pytest.fixture(scope="module")
def live(tmp_path_factory):
    sc = scene(n=3, duration_s=10.0)
    # frame_every_s 0: every estimate carries ref_T_odom (the run lasts less than the default 1 s)
    srv = server(tmp_path_factory.mktemp("ros2") / "log", sc, ros2=True, ros2_domain=DOMAIN, frame_every_s=0.0)
    ros = RosSide(endpoint_of(srv))
    time.sleep(0.3)  # the subscriptions reach the server
    ros.publish(ros_stream(sc.observations))
    assert srv.wait_idle(30.0)
    yield sc, srv, ros
    ros.close()
    srv.stop()


def yaw(q) -> float:
    return math.atan2(2 * (q.w * q.z + q.x * q.y), 1 - 2 * (q.y * q.y + q.z * q.z))


def test_ros_robots_are_fused_and_get_pose_and_tf_back(live):
    sc, srv, ros = live
    n_odom = sum(isinstance(o, Odometry) for o in sc.observations)
    n_meas = sum(isinstance(o, RangeBearing) for o in sc.observations)
    counts = srv.status().counts
    assert counts.get("rejected", 0) == 0 and counts["ros2_odometry_first"] == 3, (srv.stats.reasons, ros.rejected[:3])
    assert srv.core.counts["accepted"] == n_odom + n_meas  # every increment and measurement
    linked = {r: e for r, e in srv.latest.items() if e.linked}
    assert len(linked) >= 2, srv.latest
    assert wait_until(lambda: all(ros.latest(f"/{r}/fleetloc/pose", "geometry_msgs/msg/PoseWithCovarianceStamped")
                                  for r in linked), 5.0)
    for r, est in linked.items():
        msg, att = ros.latest(f"/{r}/fleetloc/pose", "geometry_msgs/msg/PoseWithCovarianceStamped")
        assert msg.header.frame_id == "map"
        assert msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec == est.stamp_ns
        p = msg.pose.pose
        assert np.allclose([p.position.x, p.position.y], est.xyt[:2], atol=1e-12)
        assert abs(math.remainder(yaw(p.orientation) - est.xyt[2], 2 * math.pi)) < 1e-9
        cov = msg.pose.covariance.reshape(6, 6)
        c3 = np.asarray(est.cov_3x3)
        # the x, y block rotated into map: its trace and determinant are the body-frame block's
        assert cov[0, 0] + cov[1, 1] == pytest.approx(c3[0, 0] + c3[1, 1], rel=1e-9)
        assert np.linalg.det(cov[:2, :2]) == pytest.approx(np.linalg.det(c3[:2, :2]), rel=1e-6)
        assert cov[5, 5] == pytest.approx(c3[2, 2], rel=1e-12) and cov[2, 2] == 0.0
        seq, _, gid = ze.z_deserialize(tuple[ze.Int64, ze.Int64, bytes], zenoh.ZBytes(att))
        assert seq >= 1 and len(gid) == 16
    tfs = ros.all("/tf", "tf2_msgs/msg/TFMessage")
    assert tfs and all(att is not None and len(att) == 33 for _, att in tfs)
    by_child = {t.child_frame_id: t for tf, _ in tfs for t in tf.transforms}  # each robot's latest
    for r, est in linked.items():
        t = by_child.get(f"{r}/odom")
        assert t is not None, (r, est, sorted(by_child), len(tfs))
        assert t.header.frame_id == "map"
        assert np.allclose([t.transform.translation.x, t.transform.translation.y], est.ref_T_odom_xyt[:2], atol=1e-12)
        assert abs(math.remainder(yaw(t.transform.rotation) - est.ref_T_odom_xyt[2], 2 * math.pi)) < 1e-9


def test_ros_graph_tools_see_the_node_and_its_publishers(live):
    _, _, ros = live
    keys = [str(r.ok.key_expr) for r in ros.session.liveliness().get(f"@ros2_lv/{DOMAIN}/**", timeout=5.0) if r.ok]
    assert any(k.endswith("/NN/%/%/fleetloc") for k in keys), keys
    assert any("/MP/%/%/fleetloc/%r0%fleetloc%pose/geometry_msgs::msg::dds_::PoseWithCovarianceStamped_/RIHS01_" in k
               for k in keys), keys
    assert any("/MP/%/%/fleetloc/%tf/tf2_msgs::msg::dds_::TFMessage_/RIHS01_" in k for k in keys), keys


def _range_bearing(ns: int):
    return T["fleetloc_msgs/msg/RangeBearing"](header=header(ns, "r0/base_link"), target="r1", target_kind=0,
                                               range_m=1.0, bearing_rad=0.1, sigma_range_m=0.05,
                                               sigma_bearing_rad=0.01)


@pytest.mark.parametrize("case, reason", [
    ("undecodable", "does not decode"),
    ("hash", "type hash"),
    ("no_attachment", "no attachment"),
    ("unknown_topic", "no topic of this name"),
])
def test_bad_ros_input_is_refused_or_ignored_with_a_reason(live, case, reason):
    sc, srv, ros = live
    before = (dict(srv.core.counts), {r: e.xyt for r, e in srv.latest.items()})
    status0 = srv.status().counts
    n_rejected = len(ros.rejected)
    rb = "fleetloc_msgs/msg/RangeBearing"
    good = bytes(STORE.serialize_cdr(_range_bearing(sc.observations[-1].stamp_ns), rb))
    if case == "undecodable":
        ros.put(data_key("/r0/fleetloc/range_bearing", rb), b"\x00\x01\x00\x00garbage")
    elif case == "hash":
        ros.put(data_key("/r0/fleetloc/range_bearing", rb, "RIHS01_" + "0" * 64), good)
    elif case == "no_attachment":
        ros.put(data_key("/r0/fleetloc/range_bearing", rb), good, with_attachment=False)
    else:
        for _ in range(3):  # told once, counted each time
            ros.put(data_key("/r0/fleetloc/nonsense", "std_msgs/msg/String"),
                    bytes(STORE.serialize_cdr(T["std_msgs/msg/String"](data="hi"), "std_msgs/msg/String")))
    assert wait_until(lambda: len(ros.rejected) > n_rejected, 5.0)
    assert srv.wait_idle(10.0)
    time.sleep(0.2)
    new = ros.rejected[n_rejected:]
    assert len(new) == 1 and reason in new[0]["reason"] and new[0]["robot"] == "r0", new
    counts = srv.status().counts
    if case == "unknown_topic":
        assert counts["ros2_ignored"] - status0.get("ros2_ignored", 0) == 3
    else:
        assert counts["rejected"] - status0.get("rejected", 0) == 1
    assert not srv.failed.is_set()
    assert (dict(srv.core.counts), {r: e.xyt for r, e in srv.latest.items()}) == before  # nothing else changed


def test_after_bad_input_a_good_measurement_is_still_accepted(live):
    sc, srv, ros = live
    accepted = srv.core.counts["accepted"]
    rb = "fleetloc_msgs/msg/RangeBearing"
    ros.put(data_key("/r0/fleetloc/range_bearing", rb),
            bytes(STORE.serialize_cdr(_range_bearing(sc.observations[-1].stamp_ns), rb)))
    assert wait_until(lambda: srv.core.counts["accepted"] == accepted + 1, 5.0)


def publisher_token(zid: str, eid: int, namespace: str, node: str, topic: str, msgtype: str) -> str:
    """rmw_zenoh's liveliness key of a publisher, from its design doc: @ros2_lv/<domain>/<zid>/<nid>/
    <eid>/MP/<enclave>/<namespace>/<node>/<topic>/<DDS type>/<hash>/<qos>, every `/` in a name as `%`."""
    pkg, _, name = msgtype.split("/")
    return (f"@ros2_lv/{DOMAIN}/{zid}/0/{eid}/MP/%/{namespace.replace('/', '%')}/{node}/{topic.replace('/', '%')}/"
            f"{pkg}::msg::dds_::{name}_/{STORE.hash_rihs01(msgtype)}/::,10:,:,:,,")


def test_a_ros_robot_is_stale_when_its_last_publisher_token_vanishes(live):
    """r1's odometry node and camera node announce their publishers; the robot stays present while
    either token lives, goes stale (and its estimate says so) when the last one vanishes, and is
    present again when a publisher comes back; r0, whose publishers announce nothing, never changes;
    a token of a topic fleetloc does not read changes nothing."""
    _, srv, _ = live
    node = open_session(SessionOptions(mode="client", connect=(endpoint_of(srv),)))
    try:
        zid = str(node.info.zid())
        tokens = [node.liveliness().declare_token(publisher_token(zid, 10, "/r1", "odom_node", "/r1/odom",
                                                                  "nav_msgs/msg/Odometry")),
                  node.liveliness().declare_token(publisher_token(zid, 11, "/r1", "camera", "/r1/fleetloc/range_bearing",
                                                                  "fleetloc_msgs/msg/RangeBearing"))]
        other = node.liveliness().declare_token(publisher_token(zid, 12, "/r2", "cam", "/r2/image", "std_msgs/msg/String"))
        time.sleep(0.5)
        assert not srv.stale
        tokens[0].undeclare()
        time.sleep(0.5)
        assert not srv.stale  # the camera's publisher still announces r1
        tokens[1].undeclare()
        assert wait_until(lambda: "r1" in srv.stale, 5.0), srv.stale
        assert wait_until(lambda: srv.latest["r1"].stale, 5.0)
        assert srv.stale == {"r1"} and not srv.latest["r0"].stale
        other.undeclare()
        back = node.liveliness().declare_token(publisher_token(zid, 13, "/r1", "odom_node", "/r1/odom",
                                                               "nav_msgs/msg/Odometry"))
        assert wait_until(lambda: not srv.stale and not srv.latest["r1"].stale, 5.0)
    finally:
        node.close()  # a crashed robot: its session's tokens go with it
    assert wait_until(lambda: "r1" in srv.stale, 10.0)
