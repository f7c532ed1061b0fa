"""The DMLS paper's experiments (seed 000, section 5) as simulated scenes with ground truth.

Frames: the Detector stands at the world origin facing +x, so its body frame is the world frame and
the paper's "Detector map-frame" coordinates are world coordinates. A case places the Pawn at
(x, y, phi) and optionally the Adversary robot.

Rig (stated, the same for every method): the Detector's camera is an 800 x 600 pinhole (the paper's
PS_H x PS_V) with the Raspberry Pi camera v2's 62.2 deg horizontal field of view, mounted on the
Detector's camera head at body (0.18, 0, 0.245) m looking forward, no tilt. Both robots' costmaps come
from their own 360-beam lidar at 0.15 m height (datasets.scene.lidar), 4 m x 4 m at 0.05 m cells (the
paper's 2 m map cannot hold Scenario 2's Pawn at 1.40 m forward, 0.80 m aside).

Noise (physical, stated; `Noise`): lidar range sigma 0.01 m per beam, costmap quantization at the
resolution; the camera image is the render through a Gaussian lens PSF (sigma 0.7 px) plus sensor
noise sigma 2 grey levels (`camera_image`); the oracle detector adds N(0, 2 px) to each box edge (the
real CNN has its own jitter). Every method sees the same image and costmaps.

The Pawn carries QR codes on its four side faces (payload "fleetloc:pawn:<face>", 0.15 m code on
a white panel filling the face), so the QR baseline can see a code at every heading, as in the paper.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import cv2
import numpy as np

from fleetloc.datasets.scene import robots
from fleetloc.datasets.scene.camera import Camera, Render
from fleetloc.datasets.scene.costmap import Costmap, costmap_at
from fleetloc.datasets.scene.world import Cylinder, Material, World
from fleetloc.datasets.scenarios.dmls_detector_scenes import CLASS_PREFIXES
from fleetloc.factors.dmls.footprint import Footprint
from fleetloc.factors.dmls.ros import LinearRoS, WedgeRoS, calibrate_linear
from fleetloc.factors.errors import ValidationError

IMAGE_W, IMAGE_H = 800, 600
HFOV_DEG = 62.2
CAM_BODY = (0.18, 0.0, 0.245)  # camera position on the Detector [m]
COSTMAP_SIZE_M = 4.0
RESOLUTION_M = 0.05
LIDAR_Z_M = 0.15
QR_FACES = {"front": 0.0, "left": math.pi / 2, "back": math.pi, "right": -math.pi / 2}  # outward normal yaw
QR_SIDE_M = robots.PAWN_QR_SIDE_M

PAWN_FOOTPRINT = Footprint(robots.PAWN_SIZE_M[0], robots.PAWN_SIZE_M[1])
DETECTOR_FOOTPRINT = Footprint(robots.DETECTOR_SIZE_M[0], robots.DETECTOR_SIZE_M[1])
DOCK_PANEL_FOOTPRINT = Footprint(0.05, 0.40)  # what the lidar sees of the docking station (its back panel)


@dataclass(frozen=True)
class Noise:
    lidar_sigma_m: float = 0.01
    pixel_sigma: float = 2.0  # grey levels
    optics_blur_sigma_px: float = 0.7  # Gaussian lens PSF (the ray caster itself is aliased, one ray a pixel)
    box_edge_sigma_px: float = 2.0  # oracle detector only


@dataclass(frozen=True)
class Case:
    """One sub-experiment: the Pawn's true pose in the Detector's frame, an optional Adversary."""

    scenario: str
    pawn_xyt: tuple[float, float, float]
    adversary_xyt: tuple[float, float, float] | None = None
    extra: tuple = field(default=(), compare=False)  # more primitives (features)

    @property
    def label(self) -> str:
        x, y, t = self.pawn_xyt
        return f"({x:.2f}, {y:.2f}) {math.degrees(t):.0f} deg"


def _deg(a: float) -> float:
    return math.radians(a)


def _grid(scenario: str, x: float, ys: tuple[float, ...]) -> list[Case]:
    # the paper's order: per position, headings 180, -90, 90, 0 (Tables 1 and 2)
    return [Case(scenario, (x, y, _deg(h))) for y in ys for h in (180.0, -90.0, 90.0, 0.0)]


def scenarios() -> dict[str, list[Case]]:
    """Scenarios 1, 2, 3.1-3.3 and 4 (Tables 1-6 of the paper)."""
    s4 = [0, 30, 45, 60, 90, 120, 135, 150, 180, 210, 225, 240, 270, 300, 315, 330]
    return {
        "1": _grid("1", 1.00, (0.65, 0.25, -0.25, -0.65)),
        "2": _grid("2", 1.40, (0.80, 0.25, -0.25, -0.75)),
        "3.1": [Case("3.1", (1.00, -0.25, math.pi), (1.00, 0.25, 0.0))],
        "3.2": [Case("3.2", (1.00, -0.25, math.pi), (1.50, 0.00, 0.0))],
        "3.3": [Case("3.3", (1.00, -0.25, math.pi), (0.50, -0.25, 0.0))],
        # Table 5 prints the Pawn at (1.00, 1.00) next to the Detector at (1.00, 0.00); the text says
        # "placed at d = 1.00 m in the x-axis from the Detector": (1.00, 0.00) relative
        "4": [Case("4", (1.00, 0.00, _deg(h))) for h in s4],
    }


def qr_payload(face: str) -> str:
    return f"fleetloc:pawn:{face}"


def pawn_with_qr(name: str, xyt: tuple[float, float, float]) -> tuple:
    """The scene's Pawn with a face-specific QR code on each of its four side faces."""
    body = robots.pawn(name, xyt)[0]
    length, width, height = robots.PAWN_SIZE_M
    tex = {}
    for face in QR_FACES:
        w = width if face in ("front", "back") else length
        tex[face] = robots.qr_panel_texture(qr_payload(face), w, height, QR_SIDE_M)[0]
    return (replace(body, face_textures=tex),)


def camera_at(detector_xyt: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> Camera:
    """The Detector's camera for the Detector at `detector_xyt` (world)."""
    x, y, th = detector_xyt
    c, s = math.cos(th), math.sin(th)
    bx, by, bz = CAM_BODY
    return Camera.from_hfov(IMAGE_W, IMAGE_H, HFOV_DEG, x + c * bx - s * by, y + s * bx + c * by, bz, th)


def wedge_ros(margin_rad: float = 0.0) -> WedgeRoS:
    cam = camera_at()
    return WedgeRoS(cam.fx, cam.cx, IMAGE_W, CAM_BODY[0], CAM_BODY[1], 0.0, margin_rad)


def world_of(case: Case, detector_xyt=(0.0, 0.0, 0.0), pawn_world_xyt=None) -> World:
    objs = [robots.detector("detector", detector_xyt), pawn_with_qr("pawn", pawn_world_xyt or case.pawn_xyt)]
    if case.adversary_xyt is not None:
        objs.append(robots.adversary("adversary", case.adversary_xyt))
    objs.extend(case.extra)
    return World().with_objects(*objs)


def costmap_of(world: World, xyt, who: str, noise: Noise, rng: np.random.Generator) -> Costmap:
    return costmap_at(world, xyt, size_m=COSTMAP_SIZE_M, resolution_m=RESOLUTION_M, exclude_prefix=f"{who}/",
                      lidar_kwargs={"z_m": LIDAR_Z_M, "sigma_m": noise.lidar_sigma_m}, rng=rng)


@dataclass(frozen=True, eq=False)
class Sensed:
    """What both robots sense in one case: the Detector's image (with its ground-truth render) and
    both robots' costmaps."""

    render: Render
    detector_costmap: Costmap
    pawn_costmap: Costmap


def sense(world: World, detector_xyt, pawn_xyt, noise: Noise, rng: np.random.Generator) -> Sensed:
    cam = camera_at(detector_xyt)
    render = cam.render(world)
    render = replace(render, image=camera_image(render.image, noise, rng))
    return Sensed(render, costmap_of(world, detector_xyt, "detector", noise, rng),
                  costmap_of(world, pawn_xyt, "pawn", noise, rng))


def camera_image(ideal: np.ndarray, noise: Noise, rng: np.random.Generator) -> np.ndarray:
    """What the camera records of an ideal render: the lens PSF (Gaussian blur), then sensor noise."""
    img = ideal.astype(np.float64)
    if noise.optics_blur_sigma_px > 0:
        img = cv2.GaussianBlur(img, (0, 0), noise.optics_blur_sigma_px)
    img += rng.normal(0.0, noise.pixel_sigma, img.shape)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def calibrate_linear_ros(distance_m: float = 1.0, noise: Noise = Noise(), seed: int = 0) -> LinearRoS:
    """The paper's calibration in simulation: a thin post (radius 3 cm) at `distance_m` ahead of the
    camera on the left image edge, then on the right edge, in an empty area; j'_min, j'_max from the
    Detector's costmaps (factors.dmls.ros.calibrate_linear)."""
    rng = np.random.default_rng(seed)
    cam = camera_at()
    maps = []
    for u in (0.0, IMAGE_W - 1.0):
        bearing = math.atan((cam.cx - u) / cam.fx)
        px = CAM_BODY[0] + distance_m * math.cos(bearing)
        py = distance_m * math.tan(bearing)
        post = Cylinder("post", px, py, 0.03, 0.5, Material((0.2, 0.6, 0.2)))
        world = World().with_objects(robots.detector("detector", (0.0, 0.0, 0.0)), post)
        maps.append(costmap_of(world, (0.0, 0.0, 0.0), "detector", noise, rng))
    return calibrate_linear(maps[0], maps[1], IMAGE_W, calibration_distance_m=distance_m)


class OracleDetector:
    """A stand-in for the CNN: the renderer's ground-truth box of each labelled robot with N(0, sigma)
    pixel noise on every edge, clipped to the image; a robot showing fewer than `min_pixels` pixels
    is not detected. Implements factors.dmls.detector.Detector's `detect(image)` for one render."""

    LABELS = CLASS_PREFIXES

    def __init__(self, render: Render, rng: np.random.Generator, edge_sigma_px: float = 2.0, min_pixels: int = 150):
        self.render = render
        self.rng = rng
        self.edge_sigma_px = edge_sigma_px
        self.min_pixels = min_pixels

    def detect(self, image: np.ndarray):
        from fleetloc.factors.dmls.detector import Detection

        if image.shape != self.render.image.shape:
            raise ValidationError("image", image.shape, f"the oracle serves one render of shape {self.render.image.shape}")
        h, w = image.shape[:2]
        out = []
        for label, prefix in self.LABELS.items():
            if int(self.render.mask(prefix).sum()) < self.min_pixels:
                continue
            x0, y0, x1, y1 = self.render.bbox(prefix)
            e = self.rng.normal(0.0, self.edge_sigma_px, 4)
            x0, x1 = np.clip([x0 + e[0], x1 + 1 + e[2]], 0, w)
            y0, y1 = np.clip([y0 + e[1], y1 + 1 + e[3]], 0, h)
            if x1 - x0 >= 2 and y1 - y0 >= 2:
                out.append(Detection(float(x0), float(y0), float(x1), float(y1), label, 1.0))
        return out


def qr_target():
    """The Pawn's QR layout for factors.dmls.qr (faces' outward yaws and distances from the centre)."""
    from fleetloc.factors.dmls.qr import QrTarget

    length, width, _ = robots.PAWN_SIZE_M
    offsets = {"front": length / 2, "back": length / 2, "left": width / 2, "right": width / 2}
    return QrTarget(QR_SIDE_M, dict(QR_FACES), offsets)


# ---------------------------------------------------------------- the fused-graph sequence
@dataclass(frozen=True)
class OdometryNoise:
    """Wheel odometry + gyro of a small ground robot, per move: sigma_xy = a_m + b * distance,
    sigma_theta = c_rad + d * |turn| (independent per axis)."""

    a_m: float = 0.005
    b: float = 0.02
    c_rad: float = 0.002
    d: float = 0.01

    def cov(self, delta_xyt) -> tuple:
        dist = math.hypot(delta_xyt[0], delta_xyt[1])
        sxy = self.a_m + self.b * dist
        st = self.c_rad + self.d * abs(delta_xyt[2])
        return ((sxy ** 2, 0.0, 0.0), (0.0, sxy ** 2, 0.0), (0.0, 0.0, st ** 2))


@dataclass(frozen=True)
class Sequence:
    """A short mission: handshake k at stamps_ns[k] with both robots' true world poses; the
    Detector's odometry frame is the world (it is the reference robot), the Pawn's is its pose at 0."""

    stamps_ns: tuple[int, ...]
    detector_xyt: tuple[tuple[float, float, float], ...]
    pawn_xyt: tuple[tuple[float, float, float], ...]
    feature_stamp_ns: int
    feature_detector_xyt: tuple[float, float, float]
    dock_xyt: tuple[float, float, float]
    dock_centre_xy: tuple[float, float]  # the docking station's panel centre (what is shared)


def make_sequence(rng: np.random.Generator, n: int = 10, step_s: float = 2.0) -> Sequence:
    """The Pawn wanders in front of the Detector (x 0.9..1.4 m, y -0.35..0.35 m, heading a random walk
    of up to +-45 deg per step), the Detector turns in place by up to +-10 deg; one handshake per step.
    After the last one the Detector turns 70 deg left and sees a docking station the Pawn cannot."""
    det, paw = [], []
    heading = float(rng.uniform(-math.pi, math.pi))
    for _ in range(n):
        heading = math.remainder(heading + float(rng.uniform(-math.pi / 4, math.pi / 4)), 2 * math.pi)
        paw.append((float(rng.uniform(0.9, 1.4)), float(rng.uniform(-0.35, 0.35)), heading))
        det.append((0.0, 0.0, float(rng.uniform(-0.17, 0.17))))
    stamps = tuple(int(round((k + 1) * step_s * 1e9)) for k in range(n))
    dock = (0.55, 1.6, -math.pi / 2)
    # the back panel's centre: body (-0.175, 0) of the docking station (datasets.scene.robots)
    panel = (dock[0] - 0.175 * math.cos(dock[2]), dock[1] - 0.175 * math.sin(dock[2]))
    return Sequence(stamps, tuple(det), tuple(paw), stamps[-1] + int(round(step_s * 1e9)),
                    (0.0, 0.0, math.radians(70.0)), dock, panel)


def sequence_world(seq: Sequence, k: int | None) -> World:
    """The world at handshake k (None: at the feature detection, the Pawn at its last pose)."""
    det = seq.detector_xyt[k] if k is not None else seq.feature_detector_xyt
    paw = seq.pawn_xyt[k if k is not None else -1]
    return World().with_objects(robots.detector("detector", det), pawn_with_qr("pawn", paw),
                                robots.docking_station("dock", seq.dock_xyt))


def sequence_odometry(seq: Sequence, robot: str, noise: OdometryNoise, rng: np.random.Generator) -> list:
    """One delta-pose Odometry per step for `robot` ("detector" or "pawn"): [0, t_0] standing still,
    then from each handshake pose to the next, then to the feature time; truth delta + N(0, cov)."""
    from fleetloc.factors import Odometry

    poses = seq.detector_xyt if robot == "detector" else seq.pawn_xyt
    last = seq.feature_detector_xyt if robot == "detector" else seq.pawn_xyt[-1]
    chain = [poses[0]] + list(poses) + [last]
    stamps = [0] + list(seq.stamps_ns) + [seq.feature_stamp_ns]
    out = []
    for k in range(len(stamps) - 1):
        a, b = chain[k], chain[k + 1]
        c, s = math.cos(a[2]), math.sin(a[2])
        dx, dy = b[0] - a[0], b[1] - a[1]
        delta = (c * dx + s * dy, -s * dx + c * dy, math.remainder(b[2] - a[2], 2 * math.pi))
        cov = noise.cov(delta)
        e = rng.multivariate_normal(np.zeros(3), np.asarray(cov))
        out.append(Odometry(robot=robot, stamp_ns=stamps[k + 1], start_ns=stamps[k], seq=k,
                            delta_xyt=tuple(float(v) for v in np.asarray(delta) + e), delta_cov_3x3=cov))
    return out
