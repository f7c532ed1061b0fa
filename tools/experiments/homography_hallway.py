"""Multi-step coordinated localization down a straight hallway (seed 002 section V-B, Table II).

Team: camera robots A and B and the LED robot C; all three also carry the leap-frog baseline's
bearing rig (estimator.baselines.bearing_rig) and an LED. Formation: A on the left (y = +lateral/2)
heading -angle/2, B on the right heading +angle/2 (relative heading = angle, each turned toward the
other), the rear one leap/2 behind the front one (baseline sqrt(lateral^2 + (leap/2)^2): 0.63 m by
default, inside the paper's 60-80 cm rule; 30 deg inside 30-40 deg). Each step:

1. measure: A and B stand still; C drives to the middle of their common FOV, then under the boundary
   controller (homography_tracking) for `track_s`; the two marker tracks (1 px noise, false blobs,
   sync error) give A_T_B (factors.homography) as a RelativePose A -> B at the end of the phase
   (stamped at the last tick of the bearing clock before it: `_still_stamp`), from every
   correspondence of the phase (`n_points` None; a number keeps at most that many, evenly in time:
   a cap of 1000 drops ~15% of the ~1150 a 30 s phase at 40 fps gives, and the heading accuracy
   they carry); a refused estimate makes C track again, up to `retries` times, as a
   real team would;
2. leap: the rear robot goes to its next slot (turn, go forward `leap_m`, turn back), the others stand
   still; then the next measure phase. Robots are steered on their TRUE poses (control is not what is
   evaluated; the paper steered from its estimates).
The run ends when both A and B have passed `length_m`.

Observations (one stream for every method; seq numbers per robot over all kinds):
- odometry of every motion (the commanded motion with the robot model's covariance, homography_motion)
  and zero-motion odometry while standing still (rate form, STILL_RATE = 3e-5 per sqrt(s): a standing
  robot is nearly one pose for the graph; 1e-5 left iSAM2 ill-conditioned on some runs with weak
  bearings, "indeterminate system");
- bearings at `bearing_hz` from every robot to every other robot its rig sees (1 px column noise,
  calibrated eq. (7) polynomial, sigma = the calibration RMS);
- the RelativePose A -> B of every measure phase that could be estimated (failures are listed).
`schedule` lists who moves when (for the leap-frog EKF's roles).
"""

from __future__ import annotations

import dataclasses
import math
from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from fleetloc.datasets.scenarios.homography_geometry import PairSetup, camera_footprint, intersect_convex
from fleetloc.datasets.scenarios.homography_motion import DiffDrive, MotionNoise, RobotPath
from fleetloc.datasets.scenarios.homography_tracking import CameraView, TrackingConfig, drive_boundary, marker_tracks
from fleetloc.estimator.baselines.bearing_rig import BearingRig, wrap
from fleetloc.estimator.types import Trajectory
from fleetloc.factors import Bearing, Observation, RelativePose
from fleetloc.factors.homography.estimate import HomographyConfig, HomographyError, estimate_relative_pose
from fleetloc.factors.homography.tracks import match_by_time

Xyt = tuple[float, float, float]
T0_NS = 1_000_000_000


@dataclass(frozen=True)
class HallwayConfig:
    length_m: float = 8.0
    lateral_m: float = 0.6
    leap_m: float = 0.4
    angle_deg: float = 30.0
    track_s: float = 30.0
    n_points: int | None = None
    retries: int = 2
    bearing_hz: float = 1.0
    pixel_sigma_px: float = 1.0
    false_blob_rate: float = 0.03
    sync_error_s: float = 0.0
    noise: MotionNoise = MotionNoise()
    setup: PairSetup = PairSetup()
    homography: HomographyConfig = HomographyConfig()


@dataclass(frozen=True)
class Step:
    """One measure phase: its end stamp, the A -> B estimate (None if refused) and the refusal reason."""

    stamp_ns: int
    relative_pose: RelativePose | None
    reason: str | None
    n_correspondences: int


@dataclass
class HallwayRun:
    paths: dict[str, RobotPath]
    observations: list[Observation]
    steps: list[Step]
    schedule: list[tuple[int, int, str]]
    rig: BearingRig
    start_poses: dict[str, Xyt]
    end_ns: int
    stats: Counter = field(default_factory=Counter)

    def truth(self, robot: str, stamps_ns: np.ndarray) -> np.ndarray:
        return self.paths[robot].poses_at(np.asarray(stamps_ns, dtype=np.int64))

    def truth_trajectory(self, robot: str, hz: float = 2.0) -> Trajectory:
        stamps = np.arange(T0_NS, self.end_ns + 1, int(1e9 / hz), dtype=np.int64)
        return Trajectory(stamps, self.truth(robot, stamps))

    def path_length_m(self, robot: str) -> float:
        return float(sum(math.hypot(s.end[0] - s.start[0], s.end[1] - s.start[1]) for s in self.paths[robot].segments))


def _go_to(path: RobotPath, xy: tuple[float, float], heading: float, drive: DiffDrive, rng: np.random.Generator) -> None:
    """Turn toward xy, go forward to it, turn to `heading` (steered on the true pose)."""
    dx, dy = xy[0] - path.pose[0], xy[1] - path.pose[1]
    dist = math.hypot(dx, dy)
    if dist > 1e-3:
        turn = wrap(math.atan2(dy, dx) - path.pose[2])
        if abs(turn) > 1e-4:
            drive.turn(path, turn, rng)
        drive.forward(path, dist, rng)
    turn = wrap(heading - path.pose[2])
    if abs(turn) > 1e-4:
        drive.turn(path, turn, rng)


def _last_motion_end(path: RobotPath) -> int:
    """End stamp of the robot's last motion (its start stamp if it never moved)."""
    moved = [seg.t1_ns for seg in path.segments if not seg.still]
    return moved[-1] if moved else (path.segments[0].t0_ns if path.segments else path.t_ns)


def _still_stamp(t_ns: int, bearing_hz: float, still_since_ns: int) -> int:
    """The stamp of a measure phase's RelativePose: the last tick of the rig's bearing clock
    (T0 + (k + 1/2) / bearing_hz, rig_bearings) at or before t_ns, if both camera robots already stood
    still then (else t_ns itself). A and B stand still for the whole phase, so A_T_B holds at any
    instant of it; on the bearing clock the graph's nodes of a standing robot sit >= 1 / (2 bearing_hz)
    apart, never a few microseconds (a node pair that close, tied by the standing robot's odometry,
    is a near-rigid link that makes iSAM2's elimination ill-conditioned)."""
    step = int(round(1e9 / bearing_hz))
    first = T0_NS + step // 2
    if t_ns < first:
        return t_ns
    tick = first + ((t_ns - first) // step) * step
    return tick if tick >= still_since_ns else t_ns


def sync_paths(paths: list[RobotPath], drive: DiffDrive) -> int:
    t = max(p.t_ns for p in paths)
    for p in paths:
        drive.wait_until(p, t)
    return t


def simulate_hallway(cfg: HallwayConfig, rng: np.random.Generator, rig: BearingRig | None = None) -> HallwayRun:
    """One hallway run (module doc). rig: a calibrated rig (default: calibrated here from rng)."""
    rig = rig or BearingRig.calibrated(rng, pixel_sigma_px=cfg.pixel_sigma_px)
    drive = DiffDrive(noise=cfg.noise)
    half = math.radians(cfg.angle_deg) / 2.0
    slots = {"A": (cfg.lateral_m / 2.0, -half), "B": (-cfg.lateral_m / 2.0, half)}
    a = RobotPath("A", (0.0, slots["A"][0], slots["A"][1]), T0_NS)
    b = RobotPath("B", (-cfg.leap_m / 2.0, slots["B"][0], slots["B"][1]), T0_NS)
    setup, z = cfg.setup, cfg.setup.marker_height_m
    tcfg = TrackingConfig(duration_s=cfg.track_s, pixel_sigma_px=cfg.pixel_sigma_px,
                          false_blob_rate=cfg.false_blob_rate, sync_error_s=cfg.sync_error_s)
    c = None
    steps, schedule, stats = [], [], Counter()
    while True:
        views = [CameraView.of(setup, a.pose), CameraView.of(setup, b.pose)]
        fov = intersect_convex(*(camera_footprint(setup.camera, p.pose, z, setup.margin_px, setup.max_range_m)
                                 for p in (a, b)))
        centre = fov.mean(axis=0)
        if c is None:
            c = RobotPath("C", (float(centre[0]), float(centre[1]), 0.0), T0_NS)
        for attempt in range(1 + cfg.retries):  # a refused estimate: C tracks again from the middle
            t_move = c.t_ns
            _go_to(c, (float(centre[0]), float(centre[1])), float(rng.uniform(-math.pi, math.pi)), drive, rng)
            t_track = c.t_ns
            stats.update(drive_boundary(c, views, z, drive, tcfg, rng))
            schedule.append((t_move, c.t_ns, "C"))
            ta, tb = marker_tracks(c, views, z, t_track, c.t_ns, tcfg, rng)
            corr = match_by_time(ta, tb)
            corr = corr if cfg.n_points is None else corr.subsample(cfg.n_points)
            t_meas = sync_paths([a, b, c], drive)
            t_obs = _still_stamp(t_meas, cfg.bearing_hz, max(_last_motion_end(a), _last_motion_end(b)))
            try:
                res = estimate_relative_pose(corr.uv_a, corr.uv_b, setup.camera, setup.camera, z, cfg.homography, rng)
                steps.append(Step(t_obs, res.observation("A", "B", t_obs), None, len(corr)))
                break
            except HomographyError as err:
                stats["homography_refused"] += 1
                if attempt == cfg.retries:
                    steps.append(Step(t_obs, None, err.reason, len(corr)))
                    stats["homography_failed"] += 1
        if min(a.pose[0], b.pose[0]) >= cfg.length_m:
            break
        mover, fixed = (a, b) if a.pose[0] < b.pose[0] else (b, a)
        t0 = mover.t_ns
        _go_to(mover, (fixed.pose[0] + cfg.leap_m / 2.0, slots[mover.name][0]), slots[mover.name][1], drive, rng)
        schedule.append((t0, mover.t_ns, mover.name))
        sync_paths([a, b, c], drive)
    paths = {"A": a, "B": b, "C": c}
    obs: list[Observation] = [o for p in paths.values() for o in p.odometry()]
    obs += rig_bearings(paths, rig, cfg, rng, T0_NS, t_meas)
    obs += [s.relative_pose for s in steps if s.relative_pose is not None]
    numbered = number_observations(obs)
    starts = {name: p.segments[0].start for name, p in paths.items()}
    return HallwayRun(paths, numbered, steps, schedule, rig, starts, t_meas, stats)


def number_observations(obs: list[Observation]) -> list[Observation]:
    """The observations in stamp order with seq numbers per robot over all kinds (0, 1, ...)."""
    seq: Counter = Counter()
    numbered = []
    for o in sorted(obs, key=lambda o: o.stamp_ns):
        numbered.append(dataclasses.replace(o, seq=seq[o.robot]))
        seq[o.robot] += 1
    return numbered


def rig_bearings(paths: dict[str, RobotPath], rig: BearingRig, cfg: HallwayConfig, rng: np.random.Generator,
              t0_ns: int, t1_ns: int) -> list[Bearing]:
    """Every robot's rig bearings to every other robot at bearing_hz (blind spots give none)."""
    step = int(round(1e9 / cfg.bearing_hz))
    stamps = np.arange(t0_ns + step // 2, t1_ns, step, dtype=np.int64)
    poses = {n: p.poses_at(stamps) for n, p in paths.items()}
    out = []
    for i, t in enumerate(stamps):
        for o in paths:
            for tgt in paths:
                if o == tgt:
                    continue
                b = rig.measure(tuple(poses[o][i]), poses[tgt][i][:2], rng, cfg.pixel_sigma_px)
                if b is not None:
                    out.append(Bearing(robot=o, target=tgt, stamp_ns=int(t), bearing_rad=b, sigma_rad=rig.sigma_rad))
    return out
