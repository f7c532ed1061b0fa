"""IslandManager on its own, over a real Timeline and Landmarks: measurements wait for odometry, an
island's link evidence, and the merge it emits (values moved by ref_T_odom, its factors, the held
measurements), without writing into a graph."""

from __future__ import annotations

from collections import Counter

import gtsam
import numpy as np

from fleetloc.estimator.backend import MarginalCache, isam2_params, make_backend
from fleetloc.estimator.bounded import FleetClock
from fleetloc.estimator.graph_config import GraphConfig
from fleetloc.estimator.island_manager import IslandManager
from fleetloc.estimator.keys import KeyRegistry
from fleetloc.estimator.landmarks import Landmarks
from fleetloc.estimator.pending import PendingUpdate
from fleetloc.estimator.timeline import Timeline
from fleetloc.factors import Odometry
from fleetloc.factors.range_bearing import RangeBearing
from fleetloc.factors.relative_pose import RelativePose

S = 1_000_000_000
PSD = ((1e-6, 0.0, 0.0), (0.0, 1e-6, 0.0), (0.0, 0.0, 1e-6))
PRIOR = gtsam.noiseModel.Diagonal.Sigmas(np.array([1e-3, 1e-3, 1e-3]))
COV = ((1e-4, 0.0, 0.0), (0.0, 1e-4, 0.0), (0.0, 0.0, 1e-4))
B_START = gtsam.Pose2(2.0, 1.0, 0.7)  # b's true start in the reference frame


def _parts(bounded: bool = False):
    cfg = GraphConfig(keyframe_s=1.0)
    backend = make_backend(None, isam2_params(0.1, 1, False, False), 0.0)
    pending, stats, keys, reads = PendingUpdate(), Counter(), KeyRegistry(), MarginalCache(backend)
    timeline = Timeline(cfg, keys, pending, reads, stats)
    landmarks = Landmarks(keys, pending, reads, None, stats)
    return timeline, IslandManager(cfg, timeline, landmarks, bounded, stats), stats


def _drive(timeline: Timeline, islands: IslandManager, until_s: int, from_s: int = 0, robots=("a", "b")) -> None:
    """a stands at the origin (linked, given start); b drives an arc from B_START (an island)."""
    for i in range(from_s, until_s):
        for r in robots:
            odo = Odometry(robot=r, boot_id="x", seq=i, start_ns=i * S, stamp_ns=(i + 1) * S,
                           twist=(0.0, 0.0, 0.0) if r == "a" else (0.8, 0.0, 0.3), twist_psd_3x3=PSD)
            taken = timeline.take_odometry(odo)
            if taken.first_key is not None and r == "a":
                timeline.start_linked(r, taken.first_key, gtsam.Pose2(), 0,
                                      gtsam.PriorFactorPose2(taken.first_key, gtsam.Pose2(), PRIOR))
            elif taken.first_key is not None:
                timeline.start_local(r, taken.first_key)
                islands.open(r)
            timeline.place_keyframes(odo)


def _b_at(t_s: float) -> gtsam.Pose2:
    return B_START.compose(gtsam.Pose2.Expmap(np.array([0.8, 0.0, 0.3]) * t_s))  # constant twist


def test_a_measurement_waits_for_the_odometry_of_both_robots_and_times_out_without_it():
    timeline, islands, stats = _parts()
    _drive(timeline, islands, 2)
    clock = FleetClock(S)
    z = RelativePose(robot="a", boot_id="x", seq=9, stamp_ns=3 * S, target="b", target_kind="robot",
                     pose_xyt=(1.0, 0.0, 0.0), cov_3x3=COV)
    lost = RelativePose(robot="a", boot_id="x", seq=10, stamp_ns=1 * S, target="c", target_kind="robot",
                        pose_xyt=(1.0, 0.0, 0.0), cov_3x3=COV)
    islands.wait(z)
    islands.wait(lost)
    assert islands.release(clock) == [] and islands.waiting_count == 2  # odometry ends at 2 s
    _drive(timeline, islands, 4, from_s=2)
    clock.note("a", 4 * S)
    ready = islands.release(clock, max_wait_ns=2 * S)  # c never sent odometry: a's clock is 3 s past it
    assert [obs for obs, _ in ready] == [z] and islands.waiting_count == 0 and stats["odometry_timeout"] == 1


def test_a_relative_pose_merges_the_island_by_its_frame():
    timeline, islands, stats = _parts()
    _drive(timeline, islands, 4)
    t = 3
    z = gtsam.Pose2().between(_b_at(t))  # a at the origin sees b exactly
    obs = RelativePose(robot="a", boot_id="x", seq=0, stamp_ns=t * S, target="b", target_kind="robot",
                       pose_xyt=(z.x(), z.y(), z.theta()), cov_3x3=COV)
    islands.hold(obs, ["b"])
    merge = islands.try_link("b", obs)
    assert merge is not None and merge.by == "relative pose" and merge.robot == "b" and "b" not in islands
    assert gtsam.Pose2(*merge.ref_T_odom).equals(B_START, 1e-6)
    values, factors = timeline.local_frame("b")  # still b's until the graph links the frame
    for key, value, stamp in merge.values:
        assert value.equals(B_START.compose(values[key]), 1e-6) and value.equals(_b_at(stamp / S), 1e-6)
    assert merge.segments == tuple(factors) and len(factors) == len(values) - 1
    assert merge.prior is None and merge.held == (obs,) and stats["islands_merged"] == 1


def test_points_align_the_island_once_enough_spread_out_correspondences_agree():
    timeline, islands, stats = _parts(bounded=True)
    _drive(timeline, islands, 10)
    merge = None
    for i in range(1, 10):
        q = gtsam.Pose2().transformTo(_b_at(i).translation())  # b's position in a's body frame
        obs = RangeBearing(robot="a", boot_id="x", seq=i, stamp_ns=i * S, target="b", target_kind="robot",
                           range_m=float(np.hypot(*q)), bearing_rad=float(np.arctan2(q[1], q[0])),
                           sigma_range_m=0.01, sigma_bearing_rad=0.001)
        islands.hold(obs, ["b"])
        merge = islands.try_link("b", obs)
        if merge is not None:
            break
    assert merge is not None and merge.by == "point alignment" and i >= GraphConfig().align_min_inliers
    assert gtsam.Pose2(*merge.ref_T_odom).equals(B_START, 1e-6)
    # bounded mode: a loose prior at the alignment on the island's oldest node
    assert merge.prior is not None and merge.prior.keys()[0] == timeline.tracks["b"].node_keys[0]
    assert stats["island_merge_priors"] == 1 and len(merge.held) == i


def test_a_replayed_measurement_goes_in_once():
    _, islands, _ = _parts()
    obs = RelativePose(robot="a", boot_id="x", seq=0, stamp_ns=S, target="b", target_kind="robot",
                       pose_xyt=(1.0, 0.0, 0.0), cov_3x3=COV)
    assert islands.first_replay(obs) and not islands.first_replay(obs)
    islands.forget(2 * S, {})  # older than the window: forgotten, so it would count as new again
    assert islands.first_replay(obs)
