"""FrameReads on its own over a Timeline and a real iSAM2: a pose read at a stamp and ref_T_odom, in
bounded mode through the anchor and frozen once it leaves the window."""

from __future__ import annotations

from collections import Counter

import gtsam
import numpy as np

from fleetloc.estimator.backend import MarginalCache, isam2_params, make_backend
from fleetloc.estimator.frames import FrameReads
from fleetloc.estimator.graph_config import GraphConfig
from fleetloc.estimator.keys import KeyRegistry
from fleetloc.estimator.pending import PendingUpdate
from fleetloc.estimator.timeline import Timeline
from fleetloc.estimator.track import pose_after_node
from fleetloc.factors import Odometry

S = 1_000_000_000
PSD = ((1e-4, 0.0, 0.0), (0.0, 1e-4, 0.0), (0.0, 0.0, 1e-4))
START = gtsam.Pose2(1.0, 2.0, 0.3)
SIGMAS = np.array([0.01, 0.01, 0.001])


def _linked_robot(seconds: int, lag_s: float | None = None):
    backend = make_backend(lag_s, isam2_params(0.1, 1, False, lag_s is not None), 0.0)
    pending, reads = PendingUpdate(), MarginalCache(backend)
    timeline = Timeline(GraphConfig(keyframe_s=1.0), KeyRegistry(), pending, reads, Counter())
    frames = FrameReads(timeline, pending, reads)
    for i in range(seconds):
        odo = Odometry(robot="a", boot_id="x", seq=i, start_ns=i * S, stamp_ns=(i + 1) * S, twist=(1.0, 0.0, 0.2),
                       twist_psd_3x3=PSD)
        taken = timeline.take_odometry(odo)
        if taken.first_key is not None:
            timeline.start_linked("a", taken.first_key, START, 0, gtsam.PriorFactorPose2(
                taken.first_key, START, gtsam.noiseModel.Diagonal.Sigmas(SIGMAS)))
        timeline.place_keyframes(odo)
        timeline.entered(pending.items())
        result = backend.update(pending.build(pending.stamps(), timeline.window_keep(), True),
                                frames.freeze_leaving)
        timeline.placed(pending.segments(result.indices))
        pending.clear()
        reads.changed()
        timeline.read_latest()
        timeline.forget(result.gone)
    return timeline, frames, backend


def test_a_pose_read_between_nodes_is_the_node_carried_by_the_odometry():
    timeline, frames, backend = _linked_robot(4)
    track = timeline.tracks["a"]
    t = int(2.4 * S)
    est = frames.read_pose("a", t, False, timeline.in_solver, backend.pose, backend.marginal)
    pose, cov = pose_after_node(track, 2, t, backend.pose(track.node_keys[2]), backend.marginal(track.node_keys[2]))
    assert est.pose.equals(pose, 0.0) and np.array_equal(est.cov, cov) and est.linked
    assert frames.read_pose("a", t, True, timeline.in_solver, backend.pose, None) is None  # no node at t
    assert frames.estimate("b", t) is None


def test_ref_T_odom_is_the_first_nodes_pose_and_frozen_when_it_leaves_the_window():
    timeline, frames, backend = _linked_robot(3)
    xyt, cov = frames.ref_T_odom("a")
    assert gtsam.Pose2(*xyt).equals(START, 1e-9)
    np.testing.assert_allclose(np.sqrt(np.diag(cov)), SIGMAS, rtol=1e-6)  # only the prior constrains it
    timeline, frames, backend = _linked_robot(12, lag_s=3.0)
    assert timeline.tracks["a"].node_stamps[0] > 0  # the first node left the window
    xyt, cov = frames.ref_T_odom("a")  # read while the smoother still had it
    assert gtsam.Pose2(*xyt).equals(START, 1e-9) and np.allclose(np.sqrt(np.diag(cov)), SIGMAS, rtol=1e-6)
