"""Seed 001 in simulation: a supervisor's stereo head watching small cylindrical robots, with truth.

World frame = the supervisor's body frame: the supervisor stands still at the origin facing +x, its
left camera `height_m` above the origin, tilted down by `tilt_deg`; the right camera is the left one
shifted by `baseline_m` along the left camera's x axis (a rectified pair). Defaults are those of a
small commercial stereo head (Videre-like: 9 cm baseline, 640x480, 60 deg horizontal field of view).

Noise (the same for every method and experiment; stated in the report):
- pixel noise: Gaussian, `pixel_sigma` grey levels, independent per pixel, channel and image;
- calibration error: the supervisor's StereoCalibration differs from the rendering truth by a
  baseline error, a focal-length error and a tilt error drawn once per seed (N(0, sigma) each);
- disparity noise is not injected: it is what pixel noise and pixel quantisation of the silhouettes
  produce (the report measures it);
- actuation: each command segment is realised with a relative speed and turn-rate error
  N(0, `actuation_sigma`), so the true path differs from run to run;
- encoders: a differential-drive small robot whose wheel radii are off by a per-run scale error
  N(0, `wheel_scale_sigma`) (drift: a systematic heading and distance error) plus white wheel-speed
  noise of density `wheel_sigma` [m/s sqrt(s)]; odometry reports the nominal-geometry twist with the
  psd of the white part only.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from fleetloc.datasets.scene.camera import Camera, Render
from fleetloc.datasets.scene.stereo import StereoRig
from fleetloc.datasets.scene.robots import COLOURS, SMALL_ROBOT_HEIGHT_M, clutter, small_robot
from fleetloc.datasets.scene.world import Box, Cylinder, Material, Sphere, World
from fleetloc.factors.base import diag
from fleetloc.factors.odometry import Odometry, compose_xyt, exp_xyt
from fleetloc.factors.stereo.geometry import StereoCalibration

ROBOT_COLOUR = "red"
# the seed's 0.6 m x 1 m test area, centred on the head's centre line (y = -baseline/2) and far
# enough that a robot anywhere in it is inside both cameras' views
AREA_FORWARD_M = (0.8, 1.8)   # the 1 m side
AREA_LEFT_M = (-0.345, 0.255)  # the 0.6 m side


@dataclass(frozen=True)
class StereoHead:
    width: int = 640
    height: int = 480
    hfov_deg: float = 60.0
    baseline_m: float = 0.09
    height_m: float = 0.5
    tilt_deg: float = 30.0

    def rig(self) -> StereoRig:
        """The true rectified rig (scene.StereoRig)."""
        left = Camera.from_hfov(self.width, self.height, self.hfov_deg, 0.0, 0.0, self.height_m, 0.0,
                                math.radians(self.tilt_deg))
        return StereoRig(left, self.baseline_m)

    def calibration(self, baseline_err: float = 0.0, focal_err: float = 0.0, tilt_err_rad: float = 0.0) -> StereoCalibration:
        """What the supervisor believes, off by the given relative/absolute errors."""
        left = self.rig().left
        return StereoCalibration(self.width, self.height, left.fx * (1 + focal_err), left.fy * (1 + focal_err),
                                 left.cx, left.cy, self.baseline_m * (1 + baseline_err), self.height_m,
                                 math.radians(self.tilt_deg) + tilt_err_rad)


@dataclass(frozen=True)
class StereoNoise:
    pixel_sigma: float = 2.0            # grey levels (8-bit)
    baseline_err_sigma: float = 0.005   # relative
    focal_err_sigma: float = 0.003      # relative
    tilt_err_sigma_deg: float = 0.3
    wheel_sigma: float = 0.003          # m/s sqrt(s), white wheel-speed noise density
    wheel_scale_sigma: float = 0.01     # relative wheel-radius error per robot and run (drift)
    wheel_base_m: float = 0.08
    actuation_sigma: float = 0.02       # relative error of the realised v and w per command segment

    def draw_calibration_error(self, rng: np.random.Generator) -> dict[str, float]:
        return {"baseline_err": float(rng.normal(0, self.baseline_err_sigma)),
                "focal_err": float(rng.normal(0, self.focal_err_sigma)),
                "tilt_err_rad": float(math.radians(rng.normal(0, self.tilt_err_sigma_deg)))}


def render_pair(head: StereoHead, world: World, rng: np.random.Generator | None, pixel_sigma: float) -> tuple[Render, Render]:
    """Left and right renders (independent pixel noise)."""
    return head.rig().render_pair(world, rng=rng, pixel_noise_sigma=pixel_sigma)


def robot(name: str, xyt) -> tuple:
    return small_robot(name, xyt, colour=ROBOT_COLOUR)


def learning_set(head: StereoHead, rng: np.random.Generator, n: int = 30, pixel_sigma: float = 2.0,
                 n_background: int = 10) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """`n` left images of the sample robot at random poses (forward 0.5..1.8 m, inside the view) on
    the fixed empty floor, and `n_background` frames of that floor alone (for the subtraction)."""
    left = head.rig().left
    empty = World()
    backgrounds = [left.render(empty, rng=rng, pixel_noise_sigma=pixel_sigma).image for _ in range(n_background)]
    images = []
    while len(images) < n:
        f = rng.uniform(0.5, 1.8)
        half = 0.8 * f * math.tan(math.radians(head.hfov_deg) / 2) - 0.08
        xyt = (f, rng.uniform(-half, half), rng.uniform(-math.pi, math.pi))
        r = left.render(World(objects=robot("sample", xyt)), rng=rng, pixel_noise_sigma=pixel_sigma)
        box = r.bbox("sample")
        if box is None or box[0] <= 1 or box[1] <= 1 or box[2] >= head.width - 2 or box[3] >= head.height - 2:
            continue
        images.append(r.image)
    return images, backgrounds


def known_positions() -> np.ndarray:
    """The 50 known positions (5 across x 10 along) over the 0.6 m x 1 m area, in driving order
    (boustrophedon), as (forward, left) [m]."""
    fwd = np.linspace(*AREA_FORWARD_M, 10)
    left = np.linspace(*AREA_LEFT_M, 5)
    rows = [[(f, l) for l in (left if i % 2 == 0 else left[::-1])] for i, f in enumerate(fwd)]
    return np.array([p for row in rows for p in row])


def same_colour_distractors(rng: np.random.Generator, area: tuple[float, float, float, float]) -> tuple:
    """Objects of the robot's colour but other shapes: a box, a sphere and a tall post."""
    mat = Material(COLOURS[ROBOT_COLOUR])
    x = lambda: float(rng.uniform(area[0], area[2]))  # noqa: E731
    y = lambda: float(rng.uniform(area[1], area[3]))  # noqa: E731
    return (Box("same/box", x(), y(), float(rng.uniform(-1, 1)), 0.16, 0.05, 0.05, mat),
            Sphere("same/ball", x(), y(), 0.035, 0.035, mat),
            Cylinder("same/post", x(), y(), 0.02, 0.20, mat))


def clutter_world(rng: np.random.Generator, robot_xyt, n_clutter: int = 8, light: float = 1.0,
                  same_colour: bool = True) -> World:
    """The robot among other-colour clutter (and same-colour other-shape distractors). Nothing is
    placed within 0.2 m of the robot or in its viewing corridor (bearing from the head within the
    robot's angular half-width + 0.12 m): occlusion is a known failure (the seed's too), not the
    clutter test."""
    area = (0.5, -0.55, 2.0, 0.55)
    rb, rd = math.atan2(robot_xyt[1], robot_xyt[0]), math.hypot(robot_xyt[0], robot_xyt[1])

    def clear(o) -> bool:
        db = math.atan2(o.y, o.x) - rb
        corridor = abs(math.atan2(math.sin(db), math.cos(db))) < math.atan2(0.17, rd)
        return math.hypot(o.x - robot_xyt[0], o.y - robot_xyt[1]) > 0.2 and not corridor

    objs = []
    while len(objs) < n_clutter:
        cand = clutter(rng, 1, area, prefix=f"clutter{len(objs)}", exclude_colours=(ROBOT_COLOUR, "orange"))[0]
        if clear(cand):
            objs.append(cand)
    if same_colour:
        objs += [o for o in same_colour_distractors(rng, area) if clear(o)]
    return World(objects=robot("r0", robot_xyt) + tuple(objs), light=light)


# ---------------------------------------------------------------------- motion and encoders
@dataclass
class Drive:
    """One small robot's drive: truth at every odometry stamp, odometry, encoder dead reckoning."""

    name: str
    stamps_ns: np.ndarray
    truth_xyt: np.ndarray
    odometry: list[Odometry]
    encoder_xyt: np.ndarray


def rectangle_commands(corners: np.ndarray, v: float = 0.1, w: float = 0.5) -> list[tuple[float, float, float]]:
    """(duration_s, v, w) segments driving the closed polygon `corners` (turning in place at each)."""
    cmds = []
    heading = math.atan2(corners[1, 1] - corners[0, 1], corners[1, 0] - corners[0, 0])
    n = len(corners)
    for i in range(n):
        a, b = corners[i], corners[(i + 1) % n]
        seg_heading = math.atan2(b[1] - a[1], b[0] - a[0])
        turn = math.atan2(math.sin(seg_heading - heading), math.cos(seg_heading - heading))
        if abs(turn) > 1e-9:
            cmds.append((abs(turn) / w, 0.0, math.copysign(w, turn)))
        cmds.append((float(np.hypot(*(b - a))) / v, v, 0.0))
        heading = seg_heading
    return cmds


def drive(name: str, start_xyt, commands, noise: StereoNoise, rng: np.random.Generator, *,
          start_ns: int = 1_000_000_000, odom_hz: float = 20.0) -> Drive:
    """Simulate `commands` ((duration_s, v, w) each) with the encoder model of StereoNoise."""
    dt_ns = int(round(1e9 / odom_hz))
    dt = dt_ns * 1e-9
    b = noise.wheel_base_m
    scale_l, scale_r = 1 + rng.normal(0, noise.wheel_scale_sigma), 1 + rng.normal(0, noise.wheel_scale_sigma)
    sv, sw = noise.wheel_sigma / math.sqrt(2), noise.wheel_sigma * math.sqrt(2) / b
    psd = diag(sv, 1e-3, sw)
    pose, enc = np.array(start_xyt, float), np.array(start_xyt, float)
    stamps, truth, encoder, odo = [start_ns], [pose.copy()], [enc.copy()], []
    t = start_ns
    for duration, v_cmd, w_cmd in commands:
        # the motors do not realise the command exactly (truth differs from run to run)
        v = v_cmd * (1 + rng.normal(0, noise.actuation_sigma))
        w = w_cmd * (1 + rng.normal(0, noise.actuation_sigma))
        for _ in range(max(1, int(round(duration / dt)))):
            pose = _compose(pose, exp_xyt(np.array([v, 0.0, w]) * dt))
            vl = (v - w * b / 2) * scale_l + rng.normal(0, noise.wheel_sigma / math.sqrt(dt))
            vr = (v + w * b / 2) * scale_r + rng.normal(0, noise.wheel_sigma / math.sqrt(dt))
            meas = ((vl + vr) / 2, 0.0, (vr - vl) / b)
            enc = _compose(enc, exp_xyt(np.array(meas) * dt))
            odo.append(Odometry(robot=name, stamp_ns=t + dt_ns, start_ns=t, seq=len(odo), twist=meas, twist_psd_3x3=psd))
            t += dt_ns
            stamps.append(t)
            truth.append(pose.copy())
            encoder.append(enc.copy())
    return Drive(name, np.array(stamps, np.int64), np.array(truth), odo, np.array(encoder))


def stand_still(name: str, start_ns: int, end_ns: int, odom_hz: float = 20.0) -> list[Odometry]:
    """Odometry of the stationary supervisor (zero twist, tight psd) covering [start_ns, end_ns]."""
    dt_ns = int(round(1e9 / odom_hz))
    psd = diag(1e-4, 1e-4, 1e-4)
    return [Odometry(robot=name, stamp_ns=t + dt_ns, start_ns=t, seq=i, twist=(0.0, 0.0, 0.0), twist_psd_3x3=psd)
            for i, t in enumerate(range(start_ns, end_ns, dt_ns))]


def tour_commands(points: np.ndarray, start_xyt, dwell_s: float, v: float = 0.1, w: float = 0.8
                  ) -> tuple[list[tuple[float, float, float]], list[tuple[float, float]]]:
    """Commands visiting `points` in order from `start_xyt`, stopping `dwell_s` at each, and the
    (t0_s, t1_s) dwell windows."""
    cmds, dwell, t = [], [], 0.0
    pos, heading = np.array(start_xyt[:2], float), float(start_xyt[2])
    for p in points:
        d = np.asarray(p, float) - pos
        if np.hypot(*d) > 1e-9:
            seg = math.atan2(d[1], d[0])
            turn = math.atan2(math.sin(seg - heading), math.cos(seg - heading))
            if abs(turn) > 1e-9:
                cmds.append((abs(turn) / w, 0.0, math.copysign(w, turn)))
                t += abs(turn) / w
            cmds.append((float(np.hypot(*d)) / v, v, 0.0))
            t += float(np.hypot(*d)) / v
            heading, pos = seg, np.asarray(p, float)
        cmds.append((dwell_s, 0.0, 0.0))
        dwell.append((t, t + dwell_s))
        t += dwell_s
    return cmds, dwell


def pose_at(d: Drive, stamp_ns: int) -> np.ndarray:
    """Truth pose at the odometry sample nearest `stamp_ns`."""
    return d.truth_xyt[int(np.argmin(np.abs(d.stamps_ns - stamp_ns)))]


def _compose(p: np.ndarray, d: tuple[float, float, float]) -> np.ndarray:
    return np.array(compose_xyt(tuple(p), d))


__all__ = ["AREA_FORWARD_M", "AREA_LEFT_M", "Drive", "ROBOT_COLOUR", "SMALL_ROBOT_HEIGHT_M", "StereoHead", "StereoNoise",
           "clutter_world", "drive", "known_positions", "learning_set", "pose_at", "rectangle_commands", "render_pair",
           "robot", "same_colour_distractors", "stand_still", "tour_commands"]
