"""The leap-frog baseline in its own formation (seed 002 section VI-B, Fig. 19, Table III).

Three robots R1, R2, R3 in a triangle of side `spacing_m` (the paper's 160 cm), the team heading +x.
Roles switch after each movement sequence: the rearmost robot moves to the front slot (one spacing
ahead of the middle of the other two, which stand still) in `pairs` movement pairs, each a turn
toward the slot and a go-forward of an equal share of the distance, then turns to +x; the two
stationary robots take rig bearings to it (and every robot to every other, as in the hallway runs).
The same robot model, odometry, bearing rig (1 px column noise) and bearing rate as the hallway runs.
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass

import numpy as np

from fleetloc.datasets.scenarios.homography_hallway import (T0_NS, HallwayRun, number_observations, rig_bearings,
                                                           sync_paths)
from fleetloc.datasets.scenarios.homography_motion import DiffDrive, MotionNoise, RobotPath
from fleetloc.estimator.baselines.bearing_rig import BearingRig, wrap


@dataclass(frozen=True)
class LeapfrogConfig:
    length_m: float = 8.0
    spacing_m: float = 1.6
    pairs: int = 5
    bearing_hz: float = 1.0
    pixel_sigma_px: float = 1.0
    noise: MotionNoise = MotionNoise()
    settle_s: float = 5.0  # standing still after each movement sequence (bearings between stationary robots)


def simulate_leapfrog(cfg: LeapfrogConfig, rng: np.random.Generator, rig: BearingRig | None = None) -> HallwayRun:
    """One leap-frog run until every robot has passed length_m; a HallwayRun without homography steps."""
    rig = rig or BearingRig.calibrated(rng, pixel_sigma_px=cfg.pixel_sigma_px)
    drive = DiffDrive(noise=cfg.noise)
    s, h = cfg.spacing_m, cfg.spacing_m * math.sqrt(3.0) / 2.0
    paths = {"R1": RobotPath("R1", (0.0, s / 2, 0.0), T0_NS), "R2": RobotPath("R2", (0.0, -s / 2, 0.0), T0_NS),
             "R3": RobotPath("R3", (-h, 0.0, 0.0), T0_NS)}
    schedule = []
    while min(p.pose[0] for p in paths.values()) < cfg.length_m:
        order = sorted(paths.values(), key=lambda p: p.pose[0])
        mover, others = order[0], order[1:]
        mid = np.mean([o.pose[:2] for o in others], axis=0)
        target = (float(mid[0] + h), float(mid[1]))
        t0 = mover.t_ns
        for k in range(cfg.pairs):  # movement pairs: turn toward the slot, go an equal share forward
            dx, dy = target[0] - mover.pose[0], target[1] - mover.pose[1]
            turn = wrap(math.atan2(dy, dx) - mover.pose[2])
            if abs(turn) > 1e-4:
                drive.turn(mover, turn, rng)
            drive.forward(mover, math.hypot(dx, dy) / (cfg.pairs - k), rng)
        turn = wrap(-mover.pose[2])
        if abs(turn) > 1e-4:
            drive.turn(mover, turn, rng)
        schedule.append((t0, mover.t_ns, mover.name))
        sync_paths(list(paths.values()), drive)
        drive.wait(mover, int(cfg.settle_s * 1e9))
        end = sync_paths(list(paths.values()), drive)
    obs = [o for p in paths.values() for o in p.odometry()]
    obs += rig_bearings(paths, rig, cfg, rng, T0_NS, end)
    numbered = number_observations(obs)
    starts = {n: p.segments[0].start for n, p in paths.items()}
    return HallwayRun(paths, numbered, [], schedule, rig, starts, end, Counter(moves=len(schedule)))
