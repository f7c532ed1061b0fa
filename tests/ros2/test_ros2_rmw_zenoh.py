"""The rmw_zenoh wire format against rmw_zenoh's docs/design.md examples, and the attachment against
zenoh-ext's own serializer (an encoder that is not fleetloc's)."""

from __future__ import annotations

import pytest
import zenoh
import zenoh.ext as ze

from fleetloc.transports.ros2 import rmw_zenoh as rz
from fleetloc.transports.ros2.interfaces import type_hash

STRING_HASH = "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18"
ADD_TWO_INTS_HASH = "RIHS01_e118de6bf5eeb66a2491b5bda11202e7b68f198d6f67922cf30364858239c81a"


def test_data_keys_of_the_design_doc():
    assert rz.topic_key(0, "/chatter", "std_msgs/msg/String", STRING_HASH).keyexpr == (
        "0/chatter/std_msgs::msg::dds_::String_/" + STRING_HASH)
    key = "0/robot1/chatter/std_msgs::msg::dds_::String_/" + STRING_HASH
    parsed = rz.parse_topic_key(key)
    assert parsed == rz.TopicKey(0, "/robot1/chatter", "std_msgs/msg/String", STRING_HASH)
    assert parsed.keyexpr == key
    srv = rz.parse_topic_key("2/add_two_ints/example_interfaces::srv::dds_::AddTwoInts_/" + ADD_TWO_INTS_HASH)
    assert (srv.domain, srv.topic, srv.msgtype) == (2, "/add_two_ints", "example_interfaces/srv/AddTwoInts")


def test_our_hash_in_a_key():
    h = type_hash("nav_msgs/msg/Odometry")
    k = rz.topic_key(0, "/robot1/odom", "nav_msgs/msg/Odometry", h)
    assert k.keyexpr == f"0/robot1/odom/nav_msgs::msg::dds_::Odometry_/{h}"
    assert rz.topic_subscription(0, "/robot1/odom", "nav_msgs/msg/Odometry") == (
        "0/robot1/odom/nav_msgs::msg::dds_::Odometry_/*")
    humble = rz.parse_topic_key(f"0/robot1/odom/nav_msgs::msg::dds_::Odometry_/{rz.NO_TYPE_HASH}")
    assert humble.type_hash == rz.NO_TYPE_HASH


@pytest.mark.parametrize("bad", ["", "0/chatter", "x/chatter/std_msgs::msg::dds_::String_/h",
                                 "0/chatter/std_msgs/String/h", "999/chatter/std_msgs::msg::dds_::String_/h",
                                 "0//chatter/std_msgs::msg::dds_::String_/h"])
def test_bad_data_keys(bad):
    with pytest.raises(ValueError):
        rz.parse_topic_key(bad)


def test_liveliness_tokens_of_the_design_doc():
    listener = rz.Node(2, "aac3178e146ba6f1fc6e6a4085e77f21", 0, "/", "listener")
    assert listener.token() == "@ros2_lv/2/aac3178e146ba6f1fc6e6a4085e77f21/0/0/NN/%/%/listener"
    chatter = rz.topic_key(2, "/chatter", "std_msgs/msg/String", STRING_HASH)
    sub = listener.endpoint_token(10, rz.SUBSCRIPTION, chatter, rz.QoS(depth=10))
    assert sub == ("@ros2_lv/2/aac3178e146ba6f1fc6e6a4085e77f21/0/10/MS/%/%/listener/%chatter/"
                   "std_msgs::msg::dds_::String_/" + STRING_HASH + "/::,10:,:,:,,")
    talker = rz.Node(2, "8b20917502ee955ac4476e0266340d5c", 0, "/", "talker")
    pub = talker.endpoint_token(10, rz.PUBLISHER, chatter, rz.QoS(depth=7))
    assert pub == ("@ros2_lv/2/8b20917502ee955ac4476e0266340d5c/0/10/MP/%/%/talker/%chatter/"
                   "std_msgs::msg::dds_::String_/" + STRING_HASH + "/::,7:,:,:,,")
    parsed = rz.parse_token(pub)
    assert parsed.node == talker and parsed.eid == 10 and parsed.kind == rz.PUBLISHER
    assert parsed.topic == chatter and parsed.qos == "::,7:,:,:,,"
    assert rz.parse_token(listener.token()) == rz.Token(listener, 0, rz.NODE)


def test_namespaced_node_mangles_slashes():
    node = rz.Node(0, "ab12", 3, "/robot1", "fleetloc")
    key = rz.topic_key(0, "/robot1/fleetloc/pose", "geometry_msgs/msg/PoseWithCovarianceStamped", "RIHS01_x")
    tok = node.endpoint_token(4, rz.PUBLISHER, key, rz.QoS(reliability=2, depth=10))
    assert tok == ("@ros2_lv/0/ab12/3/4/MP/%/%robot1/fleetloc/%robot1%fleetloc%pose/"
                   "geometry_msgs::msg::dds_::PoseWithCovarianceStamped_/RIHS01_x/2::,10:,:,:,,")
    assert rz.parse_token(tok).node.namespace == "/robot1"
    assert rz.QoS().keyexpr() == "::,:,:,:,,"
    with pytest.raises(ValueError):
        rz.parse_token("@ros2_lv/0/ab12/3/4/XX/%/%robot1/fleetloc")
    with pytest.raises(ValueError):
        node.endpoint_token(4, rz.NODE, key)


def test_attachment_is_33_bytes_as_zenoh_serializes_it():
    gid = bytes(range(16))
    att = rz.Attachment(seq=5, source_timestamp_ns=1_700_000_000_123_456_789, gid=gid)
    raw = att.encode()
    assert len(raw) == rz.ATTACHMENT_SIZE == 33
    independent = ze.z_serialize((ze.Int64(5), ze.Int64(1_700_000_000_123_456_789), gid)).to_bytes()
    assert raw == independent
    assert rz.decode_attachment(independent) == att
    assert ze.z_deserialize(tuple[ze.Int64, ze.Int64, bytes], zenoh.ZBytes(raw)) == (5, 1_700_000_000_123_456_789, gid)


@pytest.mark.parametrize("raw", [None, b"", b"\x00" * 32, b"\x00" * 16 + b"\x0f" + b"\x00" * 16])
def test_bad_attachments(raw):
    with pytest.raises(ValueError):
        rz.decode_attachment(raw)


def test_gids_are_16_bytes_and_per_entity():
    a, b = rz.entity_gid("@ros2_lv/0/z/0/1/MP/x"), rz.entity_gid("@ros2_lv/0/z/0/2/MP/x")
    assert len(a) == len(b) == 16 and a != b and a == rz.entity_gid("@ros2_lv/0/z/0/1/MP/x")
