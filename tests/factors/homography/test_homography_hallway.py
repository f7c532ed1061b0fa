"""Hallway scenario modelling that the fused graph depends on: standing robots, step stamps, frames used.

- a standing robot's odometry is exact zero motion in the rate form (PSD STILL_RATE^2, whatever the
  chunking), and motion segments keep their own covariance plus the floor;
- each measure phase's RelativePose is stamped on the bearing clock while A and B stand still, so a
  standing robot's graph nodes sit at least half a bearing period apart;
- a phase's homography uses every correspondence by default (n_points=None).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from fleetloc.tools.experiments import homography_methods as methods
from fleetloc.tools.experiments.homography_hallway import (T0_NS, HallwayConfig, _still_stamp, simulate_hallway)
from fleetloc.datasets.scenarios.homography_motion import STILL_RATE, DiffDrive, MotionNoise, RobotPath
from fleetloc.estimator.track import Track
from fleetloc.factors import Bearing, RelativePose


@pytest.fixture(scope="module")
def short_run():
    return simulate_hallway(HallwayConfig(length_m=0.8, track_s=10.0), np.random.default_rng(5))


def test_standing_odometry_is_exact_zero_motion_in_the_rate_form():
    drive = DiffDrive(noise=MotionNoise())
    p = RobotPath("A", (0.0, 0.0, 0.0), T0_NS)
    drive.forward(p, 0.2, np.random.default_rng(0))
    drive.wait_until(p, p.t_ns + 7_500_000_000)  # 7.5 s standing: 8 chunks
    odo = p.odometry()
    moving, still = odo[0], odo[1:]
    assert len(still) == 8 and all(o.twist == (0.0, 0.0, 0.0) for o in still)
    assert all(np.allclose(o.twist_psd_3x3, np.diag(np.square(STILL_RATE))) for o in still)
    assert moving.delta_xyt is not None and moving.delta_cov_3x3[0][0] > 1e-5  # the motion's own covariance
    track = Track("A")
    for o in odo:
        track.add(o)
    t1 = still[0].start_ns
    for t0, t2 in ((t1, t1 + 7_500_000_000), (t1 + 123_456_789, t1 + 4_000_000_001)):
        delta, cov = track.integrate(t0, t2)
        assert delta == (0.0, 0.0, 0.0)  # the standing robot did not move
        assert np.allclose(np.diag(cov), np.square(STILL_RATE) * (t2 - t0) * 1e-9)  # sigma^2 grows with time only


def test_step_stamps_sit_on_the_bearing_clock_while_both_stand(short_run):
    run = short_run
    step = int(1e9 / HallwayConfig().bearing_hz)
    moves = {r: [(a, b) for a, b, m in run.schedule if m == r] for r in ("A", "B")}
    for s in run.steps:
        assert (s.stamp_ns - T0_NS - step // 2) % step == 0
        for r in ("A", "B"):  # neither camera robot moves at the stamp; each stands since its last move
            assert not any(a <= s.stamp_ns <= b for a, b in moves[r])
            since = max([b for _, b in moves[r] if b <= s.stamp_ns], default=T0_NS)
            p = run.paths[r]
            assert np.array_equal(p.poses_at(np.array([since]))[0], p.poses_at(np.array([s.stamp_ns]))[0])
    # the graph's node stamps of A and B (bearings, steps, keyframes) are then >= half a period apart
    stamps = {r: set() for r in ("A", "B")}
    for o in run.observations:
        if isinstance(o, (Bearing, RelativePose)):
            for r in (o.robot, o.target):
                if r in stamps:
                    stamps[r].add(o.stamp_ns)
    for r, st in stamps.items():
        st |= set(range(T0_NS, run.end_ns, 10_000_000_000))  # the fused graph's 10 s keyframes
        assert np.min(np.diff(sorted(st))) >= step // 2


def test_still_stamp_falls_back_when_the_robots_were_moving():
    step = 1_000_000_000
    t = T0_NS + 30 * step + 300_000_000
    assert _still_stamp(t, 1.0, T0_NS) == T0_NS + 29 * step + step // 2
    assert _still_stamp(t, 1.0, t - 100_000_000) == t  # they stopped after the last tick: the phase end
    assert _still_stamp(T0_NS + 100, 1.0, T0_NS) == T0_NS + 100


def test_every_correspondence_is_used_by_default(short_run):
    # 10 s at 40 fps: ~400 frames in camera a, most of them matched
    assert HallwayConfig().n_points is None
    assert max(s.n_correspondences for s in short_run.steps) > 250
    capped = simulate_hallway(HallwayConfig(length_m=0.8, track_s=10.0, n_points=100), np.random.default_rng(5))
    assert max(s.n_correspondences for s in capped.steps) == 100


#: seeds of the short run's Monte Carlo below (the `short_run` fixture's seed 5 first)
SIGMA_SEEDS = range(5, 13)


def test_fused_graph_on_a_noisy_run_is_consistent_with_its_sigma(short_run):
    """The tight standing-robot model keeps iSAM2 well posed (no indeterminate system) with bearings at
    any weight, and the graph's own final sigma covers its error.

    One run's error is one sample, so besides the per-run bound (never more than 4 sigma + 1 mm off)
    the sigma is held against the RMS error over 8 seeds: sigma = sqrt(trace P_xy) is the graph's
    expected RMS position error, so q = mean (err / sigma)^2 over seeds, robots and bearing weights is
    1 for a consistent graph. Measured over seeds 5-12: q = 1.93 (bearings at weight 1: 2.33, at 1/100:
    1.53: the graph is somewhat overconfident, more so with its bearings at full weight); over seeds 0-29: 1.50, every 8-seed block 0.89-2.12. Required 0.7 < q < 4 (RMS error /
    sigma between 0.84 and 2): a covariance inflated 4x (sigma 2x) gives q = 0.48 and fails, as does
    one understated 4x (q = 7.7)."""
    q = []
    for seed in SIGMA_SEEDS:
        run = short_run if seed == 5 else simulate_hallway(HallwayConfig(length_m=0.8, track_s=10.0),
                                                           np.random.default_rng(seed))
        for scale in (1.0, 100.0):
            out = methods.fused_graph(run, bearing_sigma_scale=scale)
            for r in ("A", "B"):
                err, sigma = out.err_m[r], out.info["final_sigma_m"][r]
                assert math.isfinite(err) and sigma > 0.0, (seed, scale, out.err_m, out.info)
                assert err < 4.0 * sigma + 1e-3, (seed, scale, out.err_m, out.info)
                q.append((err / sigma) ** 2)
    assert len(q) == 4 * len(SIGMA_SEEDS)
    assert 0.7 < np.mean(q) < 4.0, np.mean(q)
