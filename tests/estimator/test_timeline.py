"""Timeline on its own: tracks, nodes and segments over a real iSAM2 backend, updated the way the
graph's flush does (pending -> GraphUpdate -> backend -> the timeline told what went in)."""

from __future__ import annotations

from collections import Counter

import gtsam
import numpy as np
import pytest

from fleetloc.estimator.backend import MarginalCache, isam2_params, make_backend
from fleetloc.estimator.graph_config import GraphConfig
from fleetloc.estimator.keys import KeyRegistry
from fleetloc.estimator.pending import PendingUpdate
from fleetloc.estimator.timeline import Timeline
from fleetloc.factors import Odometry

S = 1_000_000_000
PSD = ((1e-4, 0.0, 0.0), (0.0, 1e-4, 0.0), (0.0, 0.0, 1e-4))
PRIOR = gtsam.noiseModel.Diagonal.Sigmas(np.array([1e-3, 1e-3, 1e-3]))


def _odo(robot: str, t0_s: float, t1_s: float, seq: int, v: float = 1.0, w: float = 0.1) -> Odometry:
    return Odometry(robot=robot, boot_id="b", seq=seq, start_ns=int(t0_s * S), stamp_ns=int(t1_s * S),
                    twist=(v, 0.0, w), twist_psd_3x3=PSD)


class _Graph:
    """A Timeline with its pending update and backend, flushed as SharedGraph.flush does."""

    def __init__(self, lag_s: float | None = None, **cfg) -> None:
        self.config = GraphConfig(keyframe_s=1.0, lag_s=lag_s, **cfg)
        params = isam2_params(0.1, 1, False, reuse_slots=lag_s is not None)
        self.backend = make_backend(lag_s, params, 0.0)
        self.pending, self.stats = PendingUpdate(), Counter()
        self.timeline = Timeline(self.config, KeyRegistry(), self.pending, MarginalCache(self.backend), self.stats)

    def take(self, odo: Odometry, start: bool = True) -> None:
        taken = self.timeline.take_odometry(odo)
        if taken is not None and taken.first_key is not None:
            if start:
                key = taken.first_key
                self.timeline.start_linked(odo.robot, key, gtsam.Pose2(), odo.start_ns,
                                           gtsam.PriorFactorPose2(key, gtsam.Pose2(), PRIOR))
            else:
                self.timeline.start_local(odo.robot, taken.first_key)
        if taken is not None:
            self.timeline.place_keyframes(odo)

    def flush(self):
        p = self.pending
        self.timeline.entered(p.items())
        result = self.backend.update(p.build(p.stamps(), self.timeline.window_keep(), True))
        self.timeline.placed(p.segments(result.indices))
        p.clear()
        self.timeline.read_latest()
        self.timeline.forget(result.gone)
        if result.horizon_ns is not None:
            self.timeline.prune_local(result.horizon_ns, {})
        return result


def _dead_reckoned(track, t_ns: int) -> gtsam.Pose2:
    delta, _ = track.integrate(track.node_stamps[0], t_ns)
    return gtsam.Pose2(*delta)


def test_keyframes_sit_on_a_grid_and_a_measurement_stamp_splits_a_segment_in_the_solver():
    g = _Graph()
    for i in range(4):
        g.take(_odo("a", i, i + 1, i))
    track = g.timeline.tracks["a"]
    assert track.node_stamps == [0, S, 2 * S, 3 * S, 4 * S]
    g.flush()
    assert g.timeline.footprint()["segments"] == 4 and g.backend.factors().size() == 5  # prior + 4
    key = g.timeline.ensure_node("a", int(2.5 * S))  # between two nodes already in iSAM2
    assert g.stats["segment_split"] == 1 and g.pending.has_work()
    # its value is dead reckoning from the node before it, at that node's current value
    expect = g.timeline.value(track.node_keys[2]).compose(gtsam.Pose2(*track.integrate(2 * S, int(2.5 * S))[0]))
    assert g.timeline.value(key).equals(expect, 1e-12)
    g.flush()
    assert g.backend.factors().size() == 6  # the split factor removed, two in its place
    assert g.timeline.in_solver(key)
    # no other information than the odometry: the solution is the dead reckoning
    assert g.backend.pose(key).equals(_dead_reckoned(track, int(2.5 * S)), 1e-9)


def test_late_odometry_reintegrates_the_gap_and_rechains_an_unlinked_robots_values():
    g = _Graph(gap_still_s=None)
    g.take(_odo("b", 0, 1, 0), start=False)
    g.take(_odo("b", 2, 3, 2), start=False)  # 1 s silent: a gap the segment 1-2 continues across
    g.timeline.ensure_node("b", int(2.5 * S))
    taken = g.timeline.take_odometry(_odo("b", 1, 2, 1, v=3.0))  # the gap's odometry, late and faster
    assert taken is not None and taken.rechained and g.stats["segment_reintegrated"] >= 1
    track = g.timeline.tracks["b"]
    values, factors = g.timeline.local_frame("b")
    for key, stamp in zip(track.node_keys, track.node_stamps):  # every value chained again
        assert values[key].equals(_dead_reckoned(track, stamp), 1e-9), stamp
    # one standing factor per segment, joining consecutive nodes (the split and re-integrated ones gone)
    assert len(factors) == len(track.node_keys) - 1
    assert {seg for _, seg in factors} == set(zip(track.node_keys, track.node_keys[1:]))


def test_a_local_frame_linked_enters_the_solver_transformed():
    g = _Graph()
    g.take(_odo("a", 0, 3, 0))
    for i in range(3):
        g.take(_odo("b", i, i + 1, i), start=False)
    g.flush()
    assert g.backend.factors().size() == 1 + 3  # a's prior and segments only: b is not in the solver
    ref_T_odom = gtsam.Pose2(2.0, -1.0, 0.5)
    values, factors = g.timeline.local_frame("b")
    stamps = dict(zip(g.timeline.tracks["b"].node_keys, g.timeline.tracks["b"].node_stamps))
    moved = [(k, ref_T_odom.compose(v), stamps[k]) for k, v in values.items()]
    first = moved[0][0]
    g.timeline.link_frame("b", moved, factors)
    g.pending.add_factor(gtsam.PriorFactorPose2(first, moved[0][1], PRIOR))
    g.flush()
    assert "b" in g.timeline.linked and g.backend.factors().size() == 4 + 1 + 3
    for key, value, _ in moved:
        assert g.backend.pose(key).equals(value, 1e-6)


@pytest.mark.parametrize("lag_s", [4.0])
def test_bounded_mode_cuts_a_local_frame_to_the_window_and_anchors_it(lag_s):
    g = _Graph(lag_s=lag_s)
    for i in range(30):
        g.take(_odo("a", i, i + 1, i))
        g.take(_odo("b", i, i + 1, i), start=False)
        g.flush()
    track = g.timeline.tracks["b"]
    n_values, n_slots = g.timeline.local_size("b")
    assert n_values == len(track.node_keys) <= lag_s + 2 and n_slots <= 2 * n_values + 16
    key, odom_T_key, cov = g.timeline.anchor_of("b")
    assert key == track.node_keys[0] and track.node_stamps[0] > 20 * S
    # the anchor is the oldest node kept, at its dead-reckoned pose in b's odometry frame, and the
    # covariance of that dead reckoning grows with the distance travelled
    values, _ = g.timeline.local_frame("b")
    assert odom_T_key.equals(values[key], 0.0)
    assert np.all(np.linalg.eigvalsh(cov) > 0) and cov[0, 0] > 20 * PSD[0][0]
    # the linked robot's nodes left with the smoother's window
    assert len(g.timeline.tracks["a"].node_keys) <= lag_s + 3
