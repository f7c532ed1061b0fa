"""The leap-frog baseline in its own formation (seed 002 section VI-B, Fig. 19, Table III).

Three robots R1, R2, R3 in an equilateral triangle of side `spacing_m` (the paper's "initial
distance between robots is 160 cm"), the team travelling +x. Roles switch after each movement sequence:
the rearmost robot leaps to the front through the gap between the other two (which stand still): its
slot is its mirror image across the line through them, so the triangle keeps its 160 cm sides (a
slot one triangle height ahead of their midpoint shrinks the formation to 0.8 m sides after one
role change and to a few cm later: robots meet). Of two robots equally far behind, the one whose
leap keeps the team's centroid nearer the x axis moves (the triangle rolls over alternate sides, a
zigzag along +x). The leap takes `pairs` movement pairs ("a movement pair consists of go-straight
and turn motions"): a turn toward the slot and a go-forward of an equal share of the remaining
distance; then it turns to `heading_deg`. Robots are steered on their true poses (as in the hallway
runs). Every robot starts and ends its leaps facing `heading_deg` (30 deg): the formation's sides lie
at 90, 30 and -30 deg, so facing +x two robots would always have each other at +-90 deg, in the rig's
blind spots (a leap would then end in blind-spot steps that push the mover off its slot and break the
triangle); at 30 deg every side is at 0 or +-60 deg in the rig.

Bearings, `bearings="after_moves"` (default, the paper's protocol: "After each movement, we performed
the EKF localization using bearing-only measurements acquired from robots"; its LED detection is an
LED-on / LED-off difference image, which needs a still scene): after every movement (each pair, and
the final turn) the whole team stands `stand_s` and every robot takes one rig bearing of every other
robot its rig sees, at the middle of the stand. Blind spots (the rig's six 75 deg cameras leave two
15 deg gaps, bearing_rig): when a standing robot's rig does not see the mover after a movement, the
mover goes straight `blind_step_m` more and the team measures again, up to `max_blind_steps` times
(the paper: "implemented by adding additional go-straight motions inside the leap-frog algorithm";
the trigger is the missing detection, no ground truth). `bearings="continuous"`: every rig at
`bearing_hz` all the time, with `settle_s` standing after each sequence (not the paper's protocol).

Bearing noise: `bearing_noise="rig"` (default): the calibrated eq. (7) rig with 1 px column noise, as
on the paper's hardware (its calibration: 0.38 deg mean, 0.29 deg std error); `"gaussian"`: the
paper's own simulation ("a Gaussian noise with variance of one to each bearing", read as 1 deg^2):
the exact bearing + N(0, gaussian_sigma_deg^2), no calibration error, sigma_rad stated exactly.

The schedule lists every movement of the mover (each pair, blind-spot step and final turn) as its own
interval, so during the stands between them every robot is stationary (its bearings are taken).
The same robot model and odometry as the hallway runs.
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass

import numpy as np

from fleetloc.tools.experiments.homography_hallway import (T0_NS, HallwayRun, number_observations, rig_bearings,
                                                           sync_paths)
from fleetloc.datasets.scenarios.homography_motion import DiffDrive, MotionNoise, RobotPath
from fleetloc.estimator.baselines.bearing_rig import BearingRig, wrap
from fleetloc.factors import Bearing

BEARINGS = ("after_moves", "continuous")
BEARING_NOISE = ("rig", "gaussian")


@dataclass(frozen=True)
class LeapfrogConfig:
    length_m: float = 8.0
    spacing_m: float = 1.6
    pairs: int = 5
    bearing_hz: float = 1.0
    pixel_sigma_px: float = 1.0
    noise: MotionNoise = MotionNoise()
    settle_s: float = 5.0  # continuous mode: standing still after each movement sequence
    bearings: str = "after_moves"
    bearing_noise: str = "rig"
    gaussian_sigma_deg: float = 1.0
    stand_s: float = 1.0  # after_moves mode: the team stands this long after each movement [s]
    blind_step_m: float = 0.05
    max_blind_steps: int = 6
    heading_deg: float = 30.0

    def __post_init__(self) -> None:
        if self.bearings not in BEARINGS:
            raise ValueError(f"bearings={self.bearings!r}: one of {BEARINGS}")
        if self.bearing_noise not in BEARING_NOISE:
            raise ValueError(f"bearing_noise={self.bearing_noise!r}: one of {BEARING_NOISE}")
        if self.bearings == "continuous" and self.bearing_noise != "rig":
            raise ValueError("continuous bearings use the rig's noise model only")


def _bearing_set(paths: dict[str, RobotPath], rig: BearingRig, cfg: LeapfrogConfig, stamp_ns: int,
                 rng: np.random.Generator) -> list[Bearing]:
    """Every robot's bearing of every other robot its rig sees, at stamp_ns (everybody standing)."""
    poses = {n: tuple(p.poses_at(np.array([stamp_ns]))[0]) for n, p in paths.items()}
    sigma_g = math.radians(cfg.gaussian_sigma_deg)
    out = []
    for o in paths:
        for t in paths:
            if o == t:
                continue
            if cfg.bearing_noise == "rig":
                b, sigma = rig.measure(poses[o], poses[t][:2], rng, cfg.pixel_sigma_px), rig.sigma_rad
            else:
                b, sigma = rig.measure_gaussian(poses[o], poses[t][:2], rng, sigma_g), sigma_g
            if b is not None:
                out.append(Bearing(robot=o, target=t, stamp_ns=int(stamp_ns), bearing_rad=b, sigma_rad=sigma))
    return out


def mirror(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The mirror image of point p across the line through a and b."""
    u = (b - a) / np.linalg.norm(b - a)
    foot = a + u * float((p - a) @ u)
    return 2.0 * foot - p


def _next_leap(team: list[RobotPath], tie_m: float = 0.2) -> tuple[RobotPath, tuple[float, float]]:
    """(mover, its slot): the rearmost robot (robots within tie_m of it in x count as equally far
    behind; of those, the one whose leap leaves the team centroid nearest y = 0), mirrored across
    the line through the other two."""
    xmin = min(p.pose[0] for p in team)
    best = None
    for m in (p for p in team if p.pose[0] <= xmin + tie_m):
        a, b = (np.asarray(o.pose[:2]) for o in team if o is not m)
        slot = mirror(np.asarray(m.pose[:2]), a, b)
        cy = abs(float(slot[1] + a[1] + b[1]) / 3.0)
        if best is None or cy < best[0] - 1e-9:
            best = (cy, m, (float(slot[0]), float(slot[1])))
    return best[1], best[2]


def simulate_leapfrog(cfg: LeapfrogConfig, rng: np.random.Generator, rig: BearingRig | None = None) -> HallwayRun:
    """One leap-frog run until every robot has passed length_m; a HallwayRun without homography steps.
    stats: moves (role changes), bearing_sets, blind_steps (extra go-straights), blind_unresolved."""
    rig = rig or BearingRig.calibrated(rng, pixel_sigma_px=cfg.pixel_sigma_px)
    drive = DiffDrive(noise=cfg.noise)
    s, h = cfg.spacing_m, cfg.spacing_m * math.sqrt(3.0) / 2.0
    psi = math.radians(cfg.heading_deg)
    paths = {"R1": RobotPath("R1", (0.0, s / 2, psi), T0_NS), "R2": RobotPath("R2", (0.0, -s / 2, psi), T0_NS),
             "R3": RobotPath("R3", (-h, 0.0, psi), T0_NS)}
    team = list(paths.values())
    schedule: list[tuple[int, int, str]] = []
    bearings: list[Bearing] = []
    stats: Counter = Counter()
    stand_ns = int(round(cfg.stand_s * 1e9))

    def measure(mover: RobotPath, others: list[RobotPath]) -> bool:
        """Stand, take the bearing set; True if every standing robot saw the mover."""
        t0 = sync_paths(team, drive)
        for p in team:
            drive.wait(p, stand_ns)
        got = _bearing_set(paths, rig, cfg, t0 + stand_ns // 2, rng)
        bearings.extend(got)
        stats["bearing_sets"] += 1
        seen = {b.robot for b in got if b.target == mover.name}
        return all(o.name in seen for o in others)

    def move(mover: RobotPath, others: list[RobotPath], motion) -> None:
        t0 = mover.t_ns
        motion()
        schedule.append((t0, mover.t_ns, mover.name))
        if cfg.bearings == "continuous":
            return
        for _ in range(cfg.max_blind_steps):
            if measure(mover, others):
                return
            stats["blind_steps"] += 1
            t1 = mover.t_ns
            drive.forward(mover, cfg.blind_step_m, rng)
            schedule.append((t1, mover.t_ns, mover.name))
        if not measure(mover, others):
            stats["blind_unresolved"] += 1

    while min(p.pose[0] for p in team) < cfg.length_m:
        mover, target = _next_leap(team)
        others = [p for p in team if p is not mover]
        t_seq, n0 = mover.t_ns, len(schedule)
        for k in range(cfg.pairs):  # movement pairs: turn toward the slot, go an equal share forward
            def pair(k=k) -> None:
                dx, dy = target[0] - mover.pose[0], target[1] - mover.pose[1]
                turn = wrap(math.atan2(dy, dx) - mover.pose[2])
                if abs(turn) > 1e-4:
                    drive.turn(mover, turn, rng)
                drive.forward(mover, math.hypot(dx, dy) / (cfg.pairs - k), rng)
            move(mover, others, pair)
        turn = wrap(psi - mover.pose[2])
        if abs(turn) > 1e-4:
            move(mover, others, lambda: drive.turn(mover, turn, rng))
        if cfg.bearings == "continuous":  # one interval per sequence, then the team settles
            del schedule[n0:]
            schedule.append((t_seq, mover.t_ns, mover.name))
            sync_paths(team, drive)
            drive.wait(mover, int(cfg.settle_s * 1e9))
        stats["moves"] += 1
    end = sync_paths(team, drive)
    obs = [o for p in team for o in p.odometry()]
    obs += rig_bearings(paths, rig, cfg, rng, T0_NS, end) if cfg.bearings == "continuous" else bearings
    numbered = number_observations(obs)
    starts = {n: p.segments[0].start for n, p in paths.items()}
    return HallwayRun(paths, numbered, [], schedule, rig, starts, end, stats)
