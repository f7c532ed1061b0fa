"""ROS message <-> fleetloc: every measurement kind through CDR exactly; odometry through
nav_msgs/Odometry as pose increments, or as the twist when it is the interval's mean twist (a
fleetloc export: bit for bit), or with the heading integrated from the twist (a frozen pose
orientation); covariance from the twist covariance, or the density where it is zero; estimates
as PoseWithCovarianceStamped (covariance rotated into the map frame) and TF."""

from __future__ import annotations

import math

import numpy as np
import pytest

from fleetloc.estimator.types import RobotEstimate
from fleetloc.factors import Bearing, LandmarkPosition, Odometry, Range, RangeBearing, RelativePose, RelativePosition
from fleetloc.factors.base import diag
from fleetloc.factors.odometry import compose_xyt, exp_xyt
from fleetloc.transports.ros2 import convert, interfaces, odometry

T0 = 1_700_000_000_123_456_789

MEASUREMENTS = [
    Range(robot="r1", stamp_ns=T0, seq=3, target="r2", range_m=2.5 + 1e-13, sigma_m=0.05),
    Range(robot="r1", stamp_ns=T0, target="L0", target_kind="landmark", range_m=1.0, sigma_m=0.1),
    Bearing(robot="r1", stamp_ns=T0 + 1, target="r3", bearing_rad=-0.3, sigma_rad=0.01),
    RangeBearing(robot="r2", stamp_ns=T0 + 2, target="L6", target_kind="landmark", range_m=6.92, bearing_rad=0.034,
                 sigma_range_m=0.026, sigma_bearing_rad=0.0094),
    RelativePose(robot="r2", stamp_ns=T0 + 3, target="r1", pose_xyt=(1.0, -0.5, 0.25),
                 cov_3x3=((0.01, 0.001, 0.0), (0.001, 0.02, 0.0), (0.0, 0.0, 0.003))),
    RelativePosition(robot="r3", stamp_ns=T0 + 4, target="r1", xy_m=(0.7, 0.1),
                     cov_2x2=((0.004, 0.0005), (0.0005, 0.003))),
    LandmarkPosition(robot="map", stamp_ns=T0, landmark="L6", xy_m=(0.588, -4.28), cov_2x2=diag(0.01, 0.01)),
]


@pytest.mark.parametrize("obs", MEASUREMENTS, ids=lambda o: o.KIND)
def test_measurement_round_trip_through_cdr_is_exact(obs):
    store = interfaces.typestore()
    msgtype, msg = convert.measurement_to_ros(obs, store)
    assert msgtype == convert.measurement_msgtype(type(obs))
    back = store.deserialize_cdr(bytes(store.serialize_cdr(msg, msgtype)), msgtype)
    assert convert.time_to_ns(back.header.stamp) == obs.stamp_ns
    cls, fields = convert.measurement_fields(msgtype, back)
    again = cls(robot=obs.robot, stamp_ns=convert.time_to_ns(back.header.stamp), seq=obs.seq, **fields)
    assert again == obs


def test_bad_target_kind_is_refused():
    store = interfaces.typestore()
    msgtype, msg = convert.measurement_to_ros(MEASUREMENTS[0], store)
    msg.target_kind = 7
    with pytest.raises(ValueError, match="target_kind"):
        convert.measurement_fields(msgtype, msg)


def _odometry(n: int = 50, dt_ns: int = 50_000_000) -> list[Odometry]:
    out, t = [], T0
    for k in range(n):
        twist = (0.3 + 0.01 * k, 0.002, 0.4 * math.sin(k / 7))
        psd = ((4e-4, 0.0, 0.0), (0.0, 4e-6, 0.0), (0.0, 0.0, 4e-4 * (1 + k / 10)))
        out.append(Odometry(robot="r1", stamp_ns=t + dt_ns, start_ns=t, seq=k, twist=twist, twist_psd_3x3=psd))
        t += dt_ns
    return out


def test_odometry_written_reads_back_as_the_same_twist_bit_for_bit():
    odo = _odometry()
    msgs = odometry.odometry_messages(odo)
    assert len(msgs) == len(odo) + 1 and msgs[0][0] == odo[0].start_ns  # one anchor message
    reader = odometry.OdometryIncrements()
    incs = [i for i in (reader.feed(ns, m) for ns, m in msgs) if i is not None]
    assert len(incs) == len(odo) and reader.skipped["first"] == 1
    for o, inc in zip(odo, incs):
        assert (inc.start_ns, inc.stamp_ns) == (o.start_ns, o.stamp_ns)
        assert inc.twist == o.twist and inc.delta_xyt is None  # the same floats, not close ones
        # PSD / dt * dt: one rounding, at most one unit in the last place
        assert np.allclose(inc.twist_psd_3x3, o.twist_psd_3x3, rtol=2.3e-16, atol=0)
        Odometry(robot="r1", stamp_ns=inc.stamp_ns, **inc.fields())  # a valid observation


def test_a_twist_that_is_not_the_intervals_mean_gives_pose_increments():
    """A real driver's twist is the instantaneous velocity: off the interval's mean by more than
    MEAN_TWIST_TOL, so the increment is the pose's (as exact as the poses allow)."""
    odo = _odometry()
    msgs = odometry.odometry_messages(odo)
    for _, m in msgs:
        m.twist.twist.linear.x += 2e-9 / 0.05 * 2  # 4e-9 m over the 50 ms interval: not the mean
    reader = odometry.OdometryIncrements()
    incs = [i for i in (reader.feed(ns, m) for ns, m in msgs) if i is not None]
    for o, inc in zip(odo, incs):
        xi, S = o.increment()
        assert inc.twist is None
        assert np.allclose(inc.delta_xyt, exp_xyt(xi), atol=1e-12, rtol=0)
        assert np.allclose(inc.cov_3x3, S, rtol=1e-12, atol=0)
        Odometry(robot="r1", stamp_ns=inc.stamp_ns, **inc.fields())


def test_heading_from_twist_integrates_angular_z_under_a_frozen_orientation():
    """A driver that turns its twist but not its pose's orientation (the TIERS bag's /cali odometry):
    with heading_from_twist the heading is the integral of angular.z (trapezoid) and the position
    increments are rotated into it, so the increments are the robot's true body-frame motion."""
    store = interfaces.typestore()
    dt, v, w, n = 0.05, 0.3, 0.4, 40
    true = [(0.0, 0.0, 0.0)]
    for _ in range(n):
        true.append(compose_xyt(true[-1], exp_xyt((v * dt, 0.0, w * dt))))
    msgs = odometry.odometry_messages([Odometry(robot="r1", stamp_ns=T0 + (k + 1) * 50_000_000,
                                               start_ns=T0 + k * 50_000_000, twist=(v, 0.0, w),
                                               twist_psd_3x3=diag(1e-4, 1e-4, 1e-4)) for k in range(n)], store)
    for _, m in msgs:  # frozen orientation, as the driver publishes it; the twist as a driver's (instantaneous)
        convert.set_planar_pose(m.pose.pose, (m.pose.pose.position.x, m.pose.pose.position.y, 0.0))
        m.twist.twist.linear.x, m.twist.twist.angular.z = v, w
    plain = odometry.OdometryIncrements()
    frozen = [i for i in (plain.feed(ns, m) for ns, m in msgs) if i is not None]
    assert all(i.delta_xyt[2] == 0.0 for i in frozen)  # read as poses: no turn at all, the turn as sideways motion
    reader = odometry.OdometryIncrements(heading_from_twist=True)
    incs = [i for i in (reader.feed(ns, m) for ns, m in msgs) if i is not None]
    assert len(incs) == n
    pose = (0.0, 0.0, 0.0)
    for inc in incs:
        assert inc.twist is None and inc.delta_xyt[2] == pytest.approx(w * dt, abs=1e-15)
        assert inc.delta_xyt[0] == pytest.approx(exp_xyt((v * dt, 0.0, w * dt))[0], abs=1e-12)
        assert inc.delta_xyt[1] == pytest.approx(exp_xyt((v * dt, 0.0, w * dt))[1], abs=1e-12)
        pose = compose_xyt(pose, inc.delta_xyt)
    assert pose == pytest.approx(true[-1], abs=1e-9)


def test_zero_covariance_takes_the_density_and_gaps_are_not_bridged():
    store = interfaces.typestore()
    odo = _odometry(3)
    msgs = odometry.odometry_messages(odo, store)
    for _, m in msgs:
        m.twist.covariance = np.zeros(36)
    late = odometry.odometry_messages([Odometry(robot="r1", stamp_ns=odo[-1].stamp_ns + 3 * convert.NS,
                                               start_ns=odo[-1].stamp_ns + 2 * convert.NS, twist=(0.1, 0.0, 0.0),
                                               twist_psd_3x3=diag(0.01, 0.01, 0.01))], store)
    reader = odometry.OdometryIncrements(density_xyt=(0.1, 0.2, 0.3), max_gap_s=1.0)
    incs = [reader.feed(ns, m) for ns, m in msgs + late]
    assert incs[1].twist_psd_3x3 == diag(0.1, 0.2, 0.3)  # the density as the PSD (diag of sigmas)
    fresh = odometry.OdometryIncrements(density_xyt=(0.1, 0.2, 0.3))
    fresh.feed(*msgs[1])
    msgs[2][1].twist.twist.linear.x += 1.0  # not the mean twist: a pose increment, the density over dt
    inc = fresh.feed(*msgs[2])
    assert inc.twist is None and np.allclose(np.diag(inc.cov_3x3), np.square([0.1, 0.2, 0.3]) * 0.05, rtol=1e-12)
    assert incs[4] is None and reader.skipped["gap"] == 1  # 2 s of silence
    assert incs[5] is not None and incs[5].start_ns == odo[-1].stamp_ns + 2 * convert.NS
    assert reader.feed(incs[5].stamp_ns, late[-1][1]) is None and reader.skipped["same_or_backward_stamp"] == 1


def test_estimate_pose_rotates_the_covariance_into_the_map_frame():
    cov = ((0.04, 0.0, 0.0), (0.0, 0.01, 0.0), (0.0, 0.0, 0.0009))  # 0.2 m along the body x
    est = RobotEstimate.build("r1", T0, (1.0, 2.0, math.pi / 2), cov, ref_T_odom=(0.5, -1.0, 0.3), linked=True)
    msg = convert.estimate_pose(est)
    assert msg.header.frame_id == "map" and convert.time_to_ns(msg.header.stamp) == T0
    assert convert.pose_xyt(msg.pose.pose) == pytest.approx((1.0, 2.0, math.pi / 2))
    c6 = msg.pose.covariance.reshape(6, 6)
    assert c6[0, 0] == pytest.approx(0.01) and c6[1, 1] == pytest.approx(0.04)  # body x is map y at 90 deg
    assert c6[5, 5] == pytest.approx(0.0009) and c6[2, 2] == 0.0
    tf = convert.estimate_tf(est).transforms[0]
    assert (tf.header.frame_id, tf.child_frame_id) == ("map", "r1/odom")
    assert (tf.transform.translation.x, tf.transform.translation.y) == (0.5, -1.0)
    assert convert.yaw_of(tf.transform.rotation) == pytest.approx(0.3)
    assert convert.estimate_tf(RobotEstimate.build("r2", T0, (0, 0, 0))) is None


def test_truth_from_pose_stamped_and_odometry():
    store = interfaces.typestore()
    t = store.types
    ps = t[interfaces.POSE_STAMPED](header=convert.header(T0, "world", store), pose=convert.planar_pose((1, 2, -2.5)))
    assert convert.truth_xyt(interfaces.POSE_STAMPED, ps) == pytest.approx((1, 2, -2.5))
    with pytest.raises(TypeError):
        convert.truth_xyt("std_msgs/msg/String", ps)


def test_messages_filled_in_place_serialize_as_freshly_built_ones():
    """The server's outbound reuses one message per robot and one CDR buffer per type: each
    estimate's bytes equal those of a message built for it alone (rosbags' own serializer)."""
    store = interfaces.typestore()
    write_pose = convert.CdrWriter(interfaces.POSE_WITH_COVARIANCE_STAMPED, store)
    write_tf = convert.CdrWriter(interfaces.TF_MESSAGE, store)
    msg, tf = convert.empty_pose_estimate("map", store), store.types[interfaces.TF_MESSAGE](transforms=[])
    transforms: dict[str, object] = {}
    cov = ((0.04, 0.003, 0.001), (0.003, 0.01, -0.002), (0.001, -0.002, 0.0009))
    for k, robots in enumerate((["r1"], ["r1", "r22"], ["r22"])):  # the /tf message grows and shrinks
        ests = [RobotEstimate.build(r, T0 + k, (1.0 + k, -2.0, 0.4 * k - 1.0), cov if k != 1 else None,
                                    ref_T_odom=(0.5 * k, -1.0, 0.3), linked=True) for r in robots]
        for est in ests:
            fresh = bytes(store.serialize_cdr(convert.estimate_pose(est, "map", store),
                                              interfaces.POSE_WITH_COVARIANCE_STAMPED))
            assert write_pose(convert.fill_pose_estimate(msg, est)) == fresh
        tf.transforms = [convert.fill_transform(transforms.setdefault(e.robot, convert.empty_transform(e.robot)), e)
                         for e in ests]
        assert write_tf(tf) == bytes(store.serialize_cdr(convert.estimates_tf(ests, "map", store),
                                                         interfaces.TF_MESSAGE))


def test_the_cached_reader_decodes_as_the_typestore_and_refuses_what_it_refuses():
    from rosbags.serde import SerdeError

    store = interfaces.typestore()
    est = RobotEstimate.build("r1", T0, (1.0, 2.0, 0.3), ((0.04, 0.0, 0.0), (0.0, 0.01, 0.0), (0.0, 0.0, 0.0009)),
                              linked=True)
    raw = bytes(store.serialize_cdr(convert.estimate_pose(est), interfaces.POSE_WITH_COVARIANCE_STAMPED))
    read = convert.CdrReader(interfaces.POSE_WITH_COVARIANCE_STAMPED, store)
    got = read(raw)
    assert convert.pose_xyt(got.pose.pose) == pytest.approx((1.0, 2.0, 0.3))
    assert np.array_equal(got.pose.covariance, store.deserialize_cdr(raw, interfaces.POSE_WITH_COVARIANCE_STAMPED)
                          .pose.covariance)
    for bad in (raw[:3], b"\x07\x01" + raw[2:], raw[:40], raw + bytes(16)):
        with pytest.raises(SerdeError):
            store.deserialize_cdr(bad, interfaces.POSE_WITH_COVARIANCE_STAMPED)
        with pytest.raises(SerdeError):
            read(bad)
