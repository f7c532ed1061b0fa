"""TrackStarts on its own: a first node at a given start, a rebooted robot's new track bridged to its
previous life, or an island."""

from __future__ import annotations

from collections import Counter

import gtsam
import numpy as np

from fleetloc.estimator.backend import MarginalCache, isam2_params, make_backend
from fleetloc.estimator.graph_config import GraphConfig
from fleetloc.estimator.island_manager import IslandManager
from fleetloc.estimator.keys import KeyRegistry
from fleetloc.estimator.landmarks import Landmarks
from fleetloc.estimator.pending import PendingUpdate
from fleetloc.estimator.starts import REBOOT_MIN_GAP_S, TrackStarts
from fleetloc.estimator.timeline import Timeline
from fleetloc.factors import Odometry

S = 1_000_000_000
PSD = ((1e-4, 0.0, 0.0), (0.0, 1e-4, 0.0), (0.0, 0.0, 1e-4))


def _parts(**cfg):
    config = GraphConfig(reference_robot="r0", reference_pose=(1.0, 0.0, 0.0), keyframe_s=1.0, **cfg)
    backend = make_backend(None, isam2_params(0.1, 1, False, False), 0.0)
    pending, stats, keys, reads = PendingUpdate(), Counter(), KeyRegistry(), MarginalCache(backend)
    timeline = Timeline(config, keys, pending, reads, stats)
    islands = IslandManager(config, timeline, Landmarks(keys, pending, reads, None, stats), False, stats)
    return TrackStarts(config, timeline, islands, lambda noise: noise, stats), timeline, islands, pending


def _first(starts: TrackStarts, timeline: Timeline, robot: str, t0_s: float) -> tuple[str | None, int]:
    odo = Odometry(robot=robot, boot_id="x", seq=0, start_ns=int(t0_s * S), stamp_ns=int((t0_s + 1) * S),
                   twist=(0.5, 0.0, 0.0), twist_psd_3x3=PSD)
    key = timeline.take_odometry(odo).first_key
    by = starts.place(robot, key, odo.start_ns)
    timeline.place_keyframes(odo)
    return by, key


def test_the_reference_robot_starts_at_its_pose_and_another_robot_as_an_island():
    starts, timeline, islands, pending = _parts()
    by, key = _first(starts, timeline, "r0", 0.0)
    assert by == "start given" and "r0" in timeline.linked and pending.get(key).equals(gtsam.Pose2(1, 0, 0), 0.0)
    by, key = _first(starts, timeline, "r1", 0.0)
    assert by is None and "r1" in islands and "r1" not in timeline.linked


def test_a_reboot_is_bridged_with_the_gaps_unknown_motion():
    starts, timeline, islands, pending = _parts()
    _first(starts, timeline, "r0", 0.0)
    starts.continues("r0-1", "r0")
    by, key = _first(starts, timeline, "r0-1", 1.5)  # 0.5 s after the old track's odometry ended
    assert by == "reboot" and "r0-1" in timeline.linked and starts.stats["reboots_bridged"] == 1
    bridge = pending.build(pending.stamps(), (), True).factors.at(pending.factor_count - 2)
    # zero motion from the old track's last pose, sigma = rate * sqrt(max(dt, REBOOT_MIN_GAP_S))
    cfg = starts.config
    sigmas = np.sqrt(max(0.5, REBOOT_MIN_GAP_S)) * np.array([cfg.gap_sigma_xy, cfg.gap_sigma_xy, cfg.gap_sigma_theta])
    np.testing.assert_allclose(bridge.noiseModel().sigmas(), sigmas, rtol=1e-12)
    assert bridge.measured().equals(gtsam.Pose2(), 0.0) and bridge.keys()[1] == key
    # a gap longer than the late window bounds nothing: the new life starts as an island
    starts.continues("r0-2", "r0-1")
    assert _first(starts, timeline, "r0-2", 1.5 + 2 * cfg.late_window_s)[0] is None
