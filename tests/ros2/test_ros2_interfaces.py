"""fleetloc_msgs: every kind's message registered in the typestore, its RIHS01 hash computed from the
shipped .msg file (pinned: a changed definition changes the hash a ROS 2 package built from it would
compute, so the change must be deliberate), and a CDR round trip of each message."""

from __future__ import annotations

import re

import numpy as np
import pytest

from fleetloc.transports.ros2 import interfaces

#: the hashes rosidl would compute from the shipped files (REP-2016); change only with the .msg file
PINNED = {
    "fleetloc_msgs/msg/Bearing": "RIHS01_6570e369f0deea06ef1202117b844abd72f8302fdcc345c3495b653eb6086f2b",
    "fleetloc_msgs/msg/LandmarkPosition": "RIHS01_0c3c75cf1f3657e9ffd89e8c2991dd389a47c336e161b62c2a1552cfa6e4678c",
    "fleetloc_msgs/msg/Range": "RIHS01_e016c044d1d41d8f823845778cd069942bc8482659ee300dc79b51c59d9708f4",
    "fleetloc_msgs/msg/RangeBearing": "RIHS01_c6462e63bad5f8d148df7e16571b452afc758ad1f9dd1196d9599790702e3ba3",
    "fleetloc_msgs/msg/RelativePose": "RIHS01_5454b62a7747d2dcf8cde290ffb03b97f6647ea99380a952ba2bc4883ece0c31",
    "fleetloc_msgs/msg/RelativePosition": "RIHS01_802b955fc8ef4b392bbff57edfe6da62014638c189027381916a32540dfa6f44",
}


def test_one_message_per_kind_without_a_standard_message():
    from fleetloc.factors.registry import specs

    kinds = {s.kind for s in specs()} - {"odometry"}  # odometry is nav_msgs/Odometry
    camel = {"".join(w.title() for w in k.split("_")) for k in kinds}
    assert {t.rsplit("/", 1)[1] for t in interfaces.fleetloc_types()} == camel


def test_each_definition_starts_with_a_header():
    for name, text in interfaces.msg_files().items():
        fields = [ln.split("#")[0].strip() for ln in text.splitlines()]
        fields = [f for f in fields if f and "=" not in f]  # constants are not fields
        assert fields[0] == "std_msgs/Header header", name


def test_hashes_are_pinned_and_of_rihs01_form():
    for name in interfaces.fleetloc_types():
        h = interfaces.type_hash(name)
        assert re.fullmatch(r"RIHS01_[0-9a-f]{64}", h)
        assert h == PINNED[name], name
        assert interfaces.type_hash(name, "humble") == h  # std_msgs/Header is the same in every distro


def test_standard_hash_matches_rmw_zenoh_design_example():
    # docs/design.md of rmw_zenoh: 0/chatter/std_msgs::msg::dds_::String_/RIHS01_df668c74...
    assert interfaces.type_hash("std_msgs/msg/String") == (
        "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18")


def test_dds_names():
    assert interfaces.dds_type_name("nav_msgs/msg/Odometry") == "nav_msgs::msg::dds_::Odometry_"
    assert interfaces.ros_type_name("fleetloc_msgs::msg::dds_::Range_") == "fleetloc_msgs/msg/Range"
    for bad in ("nav_msgs::msg::Odometry", "a::b::dds_::C", "::msg::dds_::X_"):
        with pytest.raises(ValueError):
            interfaces.ros_type_name(bad)
    with pytest.raises(ValueError):
        interfaces.typestore("kinetic")


def _sample(store, msgtype: str):
    """A message of msgtype with every field set to a distinct value."""
    Header, Time = store.types["std_msgs/msg/Header"], store.types["builtin_interfaces/msg/Time"]
    cls = store.types[msgtype]
    kw = {}
    for i, (name, (nodetype, spec)) in enumerate(store.fielddefs[msgtype][1]):
        if name == "header":
            kw[name] = Header(stamp=Time(sec=1700000000, nanosec=123456789), frame_id="r1/base_link")
        elif spec == "string" or spec == ("string", 0):
            kw[name] = "robot_2"
        elif isinstance(spec, tuple) and spec[0] == "uint8":
            kw[name] = 1
        elif isinstance(spec, tuple) and isinstance(spec[0], tuple):  # float64[N]
            kw[name] = np.arange(spec[1], dtype=np.float64) + 0.25
        else:
            kw[name] = 0.1 * (i + 1)
    return cls(**kw)


@pytest.mark.parametrize("msgtype", sorted(PINNED))
def test_cdr_round_trip(msgtype):
    store = interfaces.typestore()
    msg = _sample(store, msgtype)
    raw = bytes(store.serialize_cdr(msg, msgtype))
    assert raw[:4] == b"\x00\x01\x00\x00"  # CDR little-endian encapsulation header
    back = store.deserialize_cdr(raw, msgtype)
    for name, _ in store.fielddefs[msgtype][1]:
        a, b = getattr(msg, name), getattr(back, name)
        if isinstance(a, np.ndarray):
            assert np.array_equal(a, b)
        else:
            assert a == b, name
