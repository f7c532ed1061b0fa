"""A seeded simulated team of differential-drive robots with ground truth.

Motion: each robot drives a smooth random path (forward speed v and turn rate w drawn per segment,
kept inside an arena by steering back toward the centre). Truth is integrated at `truth_hz` with the
exact constant-twist exponential map. Odometry reports the commanded twist over each interval
(1/odom_hz) corrupted by white noise of density (sigma_v, sigma_w) [m/s sqrt(s), rad/s sqrt(s)] — the
physical model fleetloc's odometry observations carry, so the stated `twist_psd_3x3` is the truth.
Measurements: range-bearing from each robot to every other robot and landmark within `max_range_m`
and `fov_rad`, at `meas_hz`, with Gaussian noise (sigma_range_m, sigma_bearing_rad); `ranges_only`
makes a UWB-like team of them (the same draws, the bearing dropped).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from fleetloc.estimator.types import Trajectory
from fleetloc.factors import LandmarkPosition, Observation, Odometry, Range, RangeBearing
from fleetloc.factors.base import diag
from fleetloc.factors.odometry import exp_xyt


@dataclass(frozen=True)
class SimNoise:
    sigma_v: float = 0.02  # m/s sqrt(s)
    sigma_vy: float = 0.002  # m/s sqrt(s), side slip
    sigma_w: float = 0.02  # rad/s sqrt(s)
    sigma_range_m: float = 0.05
    sigma_bearing_rad: float = 0.01


@dataclass
class SimScene:
    observations: list[Observation]
    truth: dict[str, Trajectory]
    initial_poses: dict[str, tuple[float, float, float]]
    landmarks: dict[str, tuple[float, float]] = field(default_factory=dict)
    start_ns: int = 0
    end_ns: int = 0
    #: the robot whose start pose a graph is given (the first one); None would mean the landmarks' frame
    reference_robot: str | None = "r0"
    #: what the replay and its report call the data, their statistics and the noise model the methods use
    source: str = "sim"
    stats: dict = field(default_factory=dict)
    noise_model: str = "exact (the simulator's own, SimNoise)"

    @property
    def duration_s(self) -> float:
        return (self.end_ns - self.start_ns) * 1e-9


def _compose(p: np.ndarray, d: tuple[float, float, float]) -> np.ndarray:
    c, s = math.cos(p[2]), math.sin(p[2])
    return np.array([p[0] + c * d[0] - s * d[1], p[1] + s * d[0] + c * d[1], p[2] + d[2]])


def simulate_team(n_robots: int = 3, duration_s: float = 60.0, odom_hz: float = 20.0, meas_hz: float = 2.0,
                  noise: SimNoise = SimNoise(), seed: int = 0, n_landmarks: int = 0, arena_m: float = 6.0,
                  max_range_m: float = 8.0, fov_rad: float = math.pi, start_ns: int = 1_000_000_000,
                  max_targets: int | None = None) -> SimScene:
    """Simulate `n_robots` named r0, r1, ...; landmarks named L0, L1, ... (with LandmarkPosition).

    max_targets: each robot measures at most this many visible targets per measurement tick (the
    nearest ones); None = all of them."""
    rng = np.random.default_rng(seed)
    robots = [f"r{i}" for i in range(n_robots)]
    dt_ns = int(round(1e9 / odom_hz))
    steps = int(duration_s * odom_hz)
    poses = {r: np.array([rng.uniform(-arena_m / 3, arena_m / 3), rng.uniform(-arena_m / 3, arena_m / 3),
                          rng.uniform(-math.pi, math.pi)]) for r in robots}
    initial = {r: tuple(map(float, poses[r])) for r in robots}
    landmarks = {f"L{i}": (float(rng.uniform(-arena_m, arena_m)), float(rng.uniform(-arena_m, arena_m)))
                 for i in range(n_landmarks)}
    psd = diag(noise.sigma_v, noise.sigma_vy, noise.sigma_w)
    obs: list[Observation] = [LandmarkPosition(robot="map", stamp_ns=start_ns, seq=i, landmark=name, xy_m=xy,
                                               cov_2x2=diag(1e-3, 1e-3))
                              for i, (name, xy) in enumerate(landmarks.items())]
    seq = {r: 0 for r in robots}
    truth = {r: [(start_ns, *poses[r])] for r in robots}
    cmd = {r: (0.0, 0.0) for r in robots}
    meas_every = max(1, int(round(odom_hz / meas_hz)))
    dt = dt_ns * 1e-9
    for k in range(steps):
        t0 = start_ns + k * dt_ns
        t1 = t0 + dt_ns
        for r in robots:
            p = poses[r]
            if k % int(odom_hz) == 0:  # a new command once a second
                v = rng.uniform(0.1, 0.4)
                w = rng.uniform(-0.4, 0.4)
                if np.hypot(p[0], p[1]) > arena_m * 0.7:  # steer back toward the centre
                    to_c = math.atan2(-p[1], -p[0]) - p[2]
                    w = 0.6 * math.atan2(math.sin(to_c), math.cos(to_c))
                cmd[r] = (v, w)
            v, w = cmd[r]
            poses[r] = _compose(p, exp_xyt(np.array([v, 0.0, w]) * dt))
            truth[r].append((t1, *poses[r]))
            meas = (v + rng.normal(0, noise.sigma_v / math.sqrt(dt)),
                    rng.normal(0, noise.sigma_vy / math.sqrt(dt)),
                    w + rng.normal(0, noise.sigma_w / math.sqrt(dt)))
            obs.append(Odometry(robot=r, stamp_ns=t1, start_ns=t0, seq=seq[r], twist=meas, twist_psd_3x3=psd))
            seq[r] += 1
        if (k + 1) % meas_every:
            continue
        for r in robots:
            targets = [(o, "robot", poses[o][:2]) for o in robots if o != r]
            targets += [(name, "landmark", np.array(xy)) for name, xy in landmarks.items()]
            visible = []
            for name, kind, xy in targets:
                d = xy - poses[r][:2]
                rng_m = float(np.hypot(*d))
                bearing = math.atan2(d[1], d[0]) - poses[r][2]
                bearing = math.atan2(math.sin(bearing), math.cos(bearing))
                if rng_m <= max_range_m and abs(bearing) <= fov_rad / 2:
                    visible.append((rng_m, name, kind, bearing))
            if max_targets is not None:
                visible.sort(key=lambda v: v[0])
            for rng_m, name, kind, bearing in visible[:max_targets]:
                obs.append(RangeBearing(
                    robot=r, stamp_ns=t1, seq=seq[r], target=name, target_kind=kind,
                    range_m=max(0.0, rng_m + rng.normal(0, noise.sigma_range_m)),
                    bearing_rad=bearing + rng.normal(0, noise.sigma_bearing_rad),
                    sigma_range_m=noise.sigma_range_m, sigma_bearing_rad=noise.sigma_bearing_rad))
                seq[r] += 1
    obs.sort(key=lambda o: o.stamp_ns)
    trajs = {r: Trajectory(np.array([t[0] for t in rows]), np.array([t[1:] for t in rows])) for r, rows in truth.items()}
    return SimScene(obs, trajs, initial, landmarks, start_ns, start_ns + steps * dt_ns)


def ranges_only(observations: list[Observation], sigma_m: float) -> list[Observation]:
    """Each RangeBearing reduced to a Range of the same draw (sd sigma_m [m]); the rest as they are."""
    return [Range(robot=o.robot, stamp_ns=o.stamp_ns, seq=o.seq, boot_id=o.boot_id, target=o.target,
                  target_kind=o.target_kind, range_m=o.range_m, sigma_m=sigma_m) if isinstance(o, RangeBearing) else o
            for o in observations]
