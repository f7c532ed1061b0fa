"""Seed 002 robot model: a differential-drive robot restricted to go-forward and turn motions.

Paper eqs. (3)-(5): going forward (v_r = v_l, w = 0) the robot moves v dt along its heading, plus
alpha1 (position) and alpha2 (heading) noise; turning in place (v_r = -v_l, v = 0) its heading
changes by (w + alpha4) dt, plus alpha3 (position). The noise and bias terms, from the paper's
odometry experiments (Fig. 6) where it gives numbers and stated assumptions where it does not:

- forward: along-track error bias 0.8 cm per go-forward motion at 20 cm/s (the paper's measured
  bias, the same for 5-20 cm moves: a start/stop overshoot), std 0.3 cm + 1% of the distance;
  across-track std 0.2 cm (alpha1); heading std 0.3 deg per motion (alpha2);
- turn: position std 0.1 cm (alpha3); heading error (alpha4) mean 1% of the turn, std 0.3 deg at
  >= 2 deg/s, growing as (2 deg/s) / w below (the paper's large variance of slow turns).

Odometry reports the commanded motion ((s, 0, 0) or (0, 0, phi) in its start frame) corrected by the
identified biases (+0.8 cm per go-forward motion, +1% of a turn), with the covariance of the noise
terms (`calibrated=True`, default: the paper identified these terms for its model). With
calibrated=False it reports the bare command and adds bias^2 to the variance (a bias that adds up
coherently over many motions, which no per-motion covariance describes). The same odometry goes to
every method. A stationary robot reports zero motion (in chunks, so every estimator's time coverage
advances) with a covariance that grows with the standing time only, STILL_RATE^2 x dt (the twist
form: zero twist, PSD STILL_RATE^2, so however the graph splits the stand at its nodes the total is
the same): a robot that stands still does not move (the simulator's wait is exact), so consecutive
nodes of a standing robot must be tied almost rigidly. 3e-5 per sqrt(s) is 0.2 mrad over a 45 s stand
(8% of a homography step's heading variance); 1e-4 per 1 s chunk (0.7 mrad over 45 s) doubles the
chain's modelled heading variance (the fused graph's marginal expects 0.35% where it errs 0.22%);
1e-5 per sqrt(s) makes iSAM2 report an indeterminate system on runs whose bearings are
weighted down (a near-rigid chain beside weak information). Motion segments get a floor of
MOTION_FLOOR_SIGMA (a noise-free run's covariance must stay positive definite).

The true motion is a list of `Segment`s (t0, t1, true start and end pose); poses at any time are
interpolated linearly inside a segment (forward: along the line, turn: the heading).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from fleetloc.factors import Odometry

Xyt = tuple[float, float, float]

#: Standard deviation rate (m / sqrt(s), rad / sqrt(s)) of the zero-motion odometry of a stationary robot.
STILL_RATE = (3e-5, 3e-5, 3e-5)
STILL_PSD = tuple(tuple(float(v) for v in row) for row in np.diag(np.square(STILL_RATE)))
#: Standard deviation (m, rad) added to every motion segment's odometry covariance.
MOTION_FLOOR_SIGMA = (1e-4, 1e-4, 1e-4)


@dataclass(frozen=True)
class MotionNoise:
    forward_bias_m: float = 0.008
    forward_sigma_m: float = 0.003
    forward_sigma_frac: float = 0.01
    lateral_sigma_m: float = 0.002
    heading_sigma_rad: float = math.radians(0.3)
    turn_pos_sigma_m: float = 0.001
    turn_bias_frac: float = 0.01
    turn_sigma_rad: float = math.radians(0.3)
    slow_turn_rate: float = math.radians(2.0)
    #: the odometry knows the identified biases (reports commanded + bias, covariance of the noise only);
    #: False: it reports the commanded motion and covers the bias in its variance
    calibrated: bool = True

    def forward_odometry(self, dist_m: float) -> tuple[tuple[float, float, float], np.ndarray]:
        sigma = self.forward_sigma_m + self.forward_sigma_frac * abs(dist_m)
        if self.calibrated:
            return (dist_m + self.forward_bias_m, 0.0, 0.0), np.diag([sigma**2, self.lateral_sigma_m**2,
                                                                        self.heading_sigma_rad**2])
        along = math.hypot(sigma, self.forward_bias_m)
        return (dist_m, 0.0, 0.0), np.diag([along**2, self.lateral_sigma_m**2, self.heading_sigma_rad**2])

    def turn_sigma(self, rate: float) -> float:
        return self.turn_sigma_rad * max(1.0, self.slow_turn_rate / max(abs(rate), 1e-6))

    def turn_odometry(self, angle: float, rate: float) -> tuple[tuple[float, float, float], np.ndarray]:
        p2 = self.turn_pos_sigma_m**2
        if self.calibrated:
            return (0.0, 0.0, angle * (1.0 + self.turn_bias_frac)), np.diag([p2, p2, self.turn_sigma(rate) ** 2])
        th = math.hypot(self.turn_sigma(rate), self.turn_bias_frac * angle)
        return (0.0, 0.0, angle), np.diag([p2, p2, th**2])


@dataclass(frozen=True)
class Segment:
    """One motion of one robot: true poses at t0_ns and t1_ns, the odometry it reports."""

    t0_ns: int
    t1_ns: int
    start: Xyt
    end: Xyt
    odom_delta: Xyt
    odom_cov: np.ndarray
    #: standing still (DiffDrive.wait): exact zero motion, odometry covariance STILL_RATE^2 x duration
    still: bool = False


@dataclass
class RobotPath:
    """A robot's true motion as segments (contiguous in time) and its odometry messages."""

    name: str
    pose: Xyt
    t_ns: int
    segments: list[Segment] = field(default_factory=list)

    def add(self, seg: Segment) -> None:
        self.segments.append(seg)
        self.pose, self.t_ns = seg.end, seg.t1_ns

    def poses_at(self, stamps_ns: np.ndarray) -> np.ndarray:
        """(N, 3) true poses at the stamps (before the first segment: its start; after: the last pose)."""
        stamps_ns = np.asarray(stamps_ns, dtype=np.int64)
        if not self.segments:
            return np.tile(np.asarray(self.pose, float), (len(stamps_ns), 1))
        t0 = np.array([s.t0_ns for s in self.segments])
        i = np.clip(np.searchsorted(t0, stamps_ns, side="right") - 1, 0, len(self.segments) - 1)
        out = np.empty((len(stamps_ns), 3))
        for k in np.unique(i):
            s = self.segments[k]
            m = i == k
            f = np.clip((stamps_ns[m] - s.t0_ns) / max(1, s.t1_ns - s.t0_ns), 0.0, 1.0)[:, None]
            a, b = np.asarray(s.start), np.asarray(s.end)
            out[m] = a + f * (b - a)
        return out

    def odometry(self, seq0: int = 0, boot_id: str = "0") -> list[Odometry]:
        """One Odometry per segment (motion covariance floored at MOTION_FLOOR_SIGMA, so noise-free runs
        stay valid; a still segment is sent in the twist form: zero twist, PSD STILL_RATE^2).

        A turn of |phi| >= pi (a half turn plus the calibrated 1% bias) is sent in the twist form
        (0, 0, phi / dt) with PSD S / dt, not as a delta pose: a delta pose only fixes the end pose
        modulo 2 pi, and its increment Logmap(delta) = (0, 0, phi -+ 2 pi) would make every estimator
        interpolate the turn the wrong way round inside the interval (up to 2 pi (1 - f) off at
        fraction f, so every bearing taken by the turning robot became a gross outlier). Every other
        segment (|phi| < pi, where Logmap is exact) keeps the delta form."""
        floor = np.diag(np.square(MOTION_FLOOR_SIGMA))
        out = []
        for i, s in enumerate(self.segments):
            common = dict(robot=self.name, stamp_ns=s.t1_ns, start_ns=s.t0_ns, seq=seq0 + i, boot_id=boot_id)
            if s.still:  # the rate form: zero twist, PSD STILL_RATE^2 (any split of the stand is exact)
                out.append(Odometry(**common, twist=(0.0, 0.0, 0.0), twist_psd_3x3=STILL_PSD))
                continue
            cov = np.maximum(s.odom_cov, 0) + floor
            dx, dy, dth = (float(v) for v in s.odom_delta)
            if abs(dth) >= math.pi:
                if dx != 0.0 or dy != 0.0:
                    raise ValueError(f"{self.name}: a segment turning {dth:.3f} rad must be a turn in place")
                dt = (s.t1_ns - s.t0_ns) * 1e-9
                out.append(Odometry(**common, twist=(0.0, 0.0, dth / dt),
                                    twist_psd_3x3=tuple(tuple(float(v) / dt for v in row) for row in cov)))
            else:
                out.append(Odometry(**common, delta_xyt=(dx, dy, dth),
                                    delta_cov_3x3=tuple(tuple(float(v) for v in row) for row in cov)))
        return out


def _at(pose: Xyt, dx: float, dy: float, dth: float) -> Xyt:
    c, s = math.cos(pose[2]), math.sin(pose[2])
    return (pose[0] + c * dx - s * dy, pose[1] + s * dx + c * dy, pose[2] + dth)


@dataclass(frozen=True)
class DiffDrive:
    """speed_mps: go-forward speed (the paper's 20 cm/s); turn_rate: turning rate [rad/s]."""

    speed_mps: float = 0.20
    turn_rate: float = math.radians(20.0)
    noise: MotionNoise = MotionNoise()

    def forward(self, path: RobotPath, dist_m: float, rng: np.random.Generator) -> Segment:
        """Go forward dist_m (>= 0): eq. (4) with the noise/bias above."""
        n = self.noise
        along = dist_m + n.forward_bias_m + rng.normal(0.0, n.forward_sigma_m + n.forward_sigma_frac * dist_m)
        end = _at(path.pose, along, rng.normal(0.0, n.lateral_sigma_m), rng.normal(0.0, n.heading_sigma_rad))
        dur = int(round(max(dist_m, 1e-3) / self.speed_mps * 1e9))
        seg = Segment(path.t_ns, path.t_ns + dur, path.pose, end, *n.forward_odometry(dist_m))
        path.add(seg)
        return seg

    def turn(self, path: RobotPath, angle: float, rng: np.random.Generator, rate: float | None = None) -> Segment:
        """Turn in place by angle [rad] at rate [rad/s]: eq. (5)."""
        n = self.noise
        rate = self.turn_rate if rate is None else rate
        err = n.turn_bias_frac * angle + rng.normal(0.0, n.turn_sigma(rate))
        s = n.turn_pos_sigma_m
        end = (path.pose[0] + rng.normal(0.0, s), path.pose[1] + rng.normal(0.0, s), path.pose[2] + angle + err)
        dur = int(round(max(abs(angle), 1e-3) / abs(rate) * 1e9))
        seg = Segment(path.t_ns, path.t_ns + dur, path.pose, end, *n.turn_odometry(angle, rate))
        path.add(seg)
        return seg

    def wait(self, path: RobotPath, duration_ns: int) -> Segment:
        """Stand still (exactly) for duration_ns; odometry reports zero motion."""
        seg = Segment(path.t_ns, path.t_ns + int(duration_ns), path.pose, path.pose, (0.0, 0.0, 0.0),
                      np.zeros((3, 3)), still=True)
        path.add(seg)
        return seg

    def wait_until(self, path: RobotPath, t_ns: int, chunk_ns: int = 1_000_000_000) -> None:
        """Stand still until t_ns, reported as zero-motion odometry in chunks of chunk_ns."""
        while path.t_ns < t_ns:
            self.wait(path, min(chunk_ns, t_ns - path.t_ns))
