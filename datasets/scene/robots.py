"""Robot and feature models: each function returns primitives at a 2D pose xyt = (x, y, theta),
with names prefixed by `name` + "/" (e.g. "pawn/body", "pawn/qr") so masks group by robot.

Sizes in metres. A robot's body frame: origin at the centre of its footprint on the floor,
+x forward, +y left, z up.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import cv2
import numpy as np

from fleetloc.datasets.scene.world import Box, Cylinder, Material, Primitive, Sphere
from fleetloc.factors.errors import ValidationError

PAWN_SIZE_M = (0.30, 0.25, 0.20)          # length (x), width (y), height (z)
PAWN_QR_SIDE_M = 0.15                     # side of the QR code's module area on the face
DETECTOR_SIZE_M = (0.35, 0.30, 0.22)
ADVERSARY_SIZE_M = (0.50, 0.40, 0.32)
SMALL_ROBOT_RADIUS_M = 0.05
SMALL_ROBOT_HEIGHT_M = 0.06

PAWN_RGB = (0.15, 0.35, 0.80)
DETECTOR_RGB = (0.35, 0.35, 0.38)
ADVERSARY_RGB = (0.80, 0.15, 0.10)
DOCK_RGB = (0.95, 0.80, 0.10)
STAIRS_RGB = (0.60, 0.45, 0.30)
WALL_RGB = (0.85, 0.83, 0.78)

#: colours of the small stereo robots (and the palette clutter draws from)
COLOURS: dict[str, tuple[float, float, float]] = {
    "red": (0.85, 0.10, 0.10),
    "green": (0.10, 0.70, 0.20),
    "blue": (0.10, 0.25, 0.85),
    "yellow": (0.90, 0.85, 0.10),
    "orange": (0.95, 0.50, 0.05),
    "purple": (0.55, 0.15, 0.70),
    "cyan": (0.10, 0.75, 0.80),
    "white": (0.92, 0.92, 0.92),
    "black": (0.08, 0.08, 0.08),
}

_QR_PX_PER_MODULE = 8


def _check_xyt(xyt: Sequence[float]) -> tuple[float, float, float]:
    if len(xyt) != 3 or not all(math.isfinite(float(v)) for v in xyt):
        raise ValidationError("xyt", xyt, "must be three finite numbers (x_m, y_m, theta_rad)")
    return float(xyt[0]), float(xyt[1]), float(xyt[2])


def body_to_world(xyt: Sequence[float], points_b: np.ndarray) -> np.ndarray:
    """(N, 3) or (N, 2) body points -> world points for a robot at xyt (z unchanged)."""
    x, y, th = _check_xyt(xyt)
    p = np.array(points_b, float, copy=True, ndmin=2)
    c, s = math.cos(th), math.sin(th)
    bx, by = p[:, 0].copy(), p[:, 1].copy()
    p[:, 0] = x + c * bx - s * by
    p[:, 1] = y + s * bx + c * by
    return p


def _at(xyt: tuple[float, float, float], bx: float, by: float) -> tuple[float, float]:
    p = body_to_world(xyt, np.array([[bx, by]]))
    return float(p[0, 0]), float(p[0, 1])


def qr_code_image(payload: str) -> np.ndarray:
    """The QR code of `payload` (cv2.QRCodeEncoder) as a uint8 grey image of its modules only (no
    quiet zone), _QR_PX_PER_MODULE pixels per module."""
    if not payload:
        raise ValidationError("qr_payload", payload, "must be a non-empty string")
    code = cv2.QRCodeEncoder.create().encode(payload)
    rows, cols = np.nonzero(code == 0)
    code = code[rows.min():rows.max() + 1, cols.min():cols.max() + 1]
    return cv2.resize(code, None, fx=_QR_PX_PER_MODULE, fy=_QR_PX_PER_MODULE, interpolation=cv2.INTER_NEAREST)


SIDE_FACES: tuple[str, ...] = ("front", "back", "left", "right")


def qr_panel_texture(payload: str, face_w_m: float, face_h_m: float,
                     side_m: float = PAWN_QR_SIDE_M) -> tuple[np.ndarray, tuple[float, float, float, float]]:
    """A face texture for a face_w_m x face_h_m face: white, the QR code of `payload` centred,
    `side_m` wide; and the code's module area (u0, v0, u1, v1) in face uv (0..1)."""
    if not (0 < side_m <= min(face_w_m, face_h_m)):
        raise ValidationError("side_m", side_m, f"must be > 0 and fit the {face_w_m} x {face_h_m} m face")
    code = qr_code_image(payload)
    side_px = code.shape[0]
    px_per_m = side_px / side_m
    w_px, h_px = int(round(face_w_m * px_per_m)), int(round(face_h_m * px_per_m))
    tex = np.full((h_px, w_px, 3), 255, np.uint8)
    c0, r0 = (w_px - side_px) // 2, (h_px - side_px) // 2
    tex[r0:r0 + side_px, c0:c0 + side_px] = code[..., None]
    return tex, (c0 / w_px, r0 / h_px, (c0 + side_px) / w_px, (r0 + side_px) / h_px)


def _pawn_face_size(face: str) -> tuple[float, float]:
    if face not in SIDE_FACES:
        raise ValidationError("face", face, f"must be one of {SIDE_FACES}")
    length, width, height = PAWN_SIZE_M
    return (width if face in ("front", "back") else length), height


def pawn_qr_corners_body(qr_payload: str, face: str = "front", side_m: float = PAWN_QR_SIDE_M) -> np.ndarray:
    """(4, 3) corners of the Pawn's QR module area on `face` in the Pawn body frame, ordered
    top-left, top-right, bottom-right, bottom-left as seen by a viewer facing that face (the order
    cv2.QRCodeDetector returns for an upright code). For solvePnP ground truth."""
    face_w, height = _pawn_face_size(face)
    _, (u0, v0, u1, v1) = qr_panel_texture(qr_payload, face_w, height, side_m)
    hx, hy = PAWN_SIZE_M[0] / 2, PAWN_SIZE_M[1] / 2
    across = {   # face -> body (x, y) of face coordinate u (u to the viewer's right)
        "front": lambda u: (hx, (2 * u - 1) * hy), "back": lambda u: (-hx, (1 - 2 * u) * hy),
        "left": lambda u: ((1 - 2 * u) * hx, hy), "right": lambda u: ((2 * u - 1) * hx, -hy),
    }[face]
    return np.array([[*across(u), height * (1 - v)] for u, v in [(u0, v0), (u1, v0), (u1, v1), (u0, v1)]])


def pawn(name: str, xyt: Sequence[float], qr_payload: str | Mapping[str, str] | None = None,
         qr_face: str = "front", qr_side_m: float = PAWN_QR_SIDE_M) -> tuple[Primitive, ...]:
    """The Pawn: a blue box robot PAWN_SIZE_M. With a `qr_payload` string, a QR code (qr_side_m) on
    a white panel filling its `qr_face` ("front", "back", "left", "right" or "both" = front and
    back); with a mapping face -> payload, a face-specific code on each face it names."""
    pose = _check_xyt(xyt)
    if isinstance(qr_payload, Mapping):
        payloads = dict(qr_payload)
    elif qr_payload is not None:
        if qr_face not in SIDE_FACES + ("both",):
            raise ValidationError("qr_face", qr_face, f"must be one of {SIDE_FACES + ('both',)}")
        payloads = {f: qr_payload for f in (("front", "back") if qr_face == "both" else (qr_face,))}
    else:
        payloads = {}
    faces = {}
    for f, text in payloads.items():
        faces[f] = qr_panel_texture(text, *_pawn_face_size(f), qr_side_m)[0]
    length, width, height = PAWN_SIZE_M
    body = Box(f"{name}/body", pose[0], pose[1], pose[2], length, width, height, Material(PAWN_RGB),
               face_textures=faces)
    return (body,)


def detector(name: str, xyt: Sequence[float]) -> tuple[Primitive, ...]:
    """The observing robot: a grey box body, a lidar puck on top and a camera head at the front."""
    pose = _check_xyt(xyt)
    length, width, height = DETECTOR_SIZE_M
    body = Box(f"{name}/body", pose[0], pose[1], pose[2], length, width, height, Material(DETECTOR_RGB))
    lx, ly = _at(pose, -0.05, 0.0)
    puck = Cylinder(f"{name}/lidar", lx, ly, 0.05, 0.05, Material((0.1, 0.1, 0.1)), z0=height)
    hx, hy = _at(pose, length / 2 - 0.03, 0.0)
    head = Box(f"{name}/camera", hx, hy, pose[2], 0.05, 0.08, 0.05, Material((0.05, 0.05, 0.05)), z0=height)
    return body, puck, head


def adversary(name: str, xyt: Sequence[float]) -> tuple[Primitive, ...]:
    """A robot bigger than the Pawn (ADVERSARY_SIZE_M), red, with a dark top cover."""
    pose = _check_xyt(xyt)
    length, width, height = ADVERSARY_SIZE_M
    body = Box(f"{name}/body", pose[0], pose[1], pose[2], length, width, height, Material(ADVERSARY_RGB))
    top = Box(f"{name}/top", pose[0], pose[1], pose[2], length * 0.6, width * 0.6, 0.04,
              Material((0.2, 0.05, 0.05)), z0=height)
    return body, top


def small_robot(name: str, xyt: Sequence[float], colour: str = "red") -> tuple[Primitive, ...]:
    """A small cylinder robot (SMALL_ROBOT_RADIUS_M, SMALL_ROBOT_HEIGHT_M) of one of COLOURS."""
    pose = _check_xyt(xyt)
    if colour not in COLOURS:
        raise ValidationError("colour", colour, f"must be one of {sorted(COLOURS)}")
    return (Cylinder(f"{name}/body", pose[0], pose[1], SMALL_ROBOT_RADIUS_M, SMALL_ROBOT_HEIGHT_M,
                     Material(COLOURS[colour])),)


def led_robot(name: str, xyt: Sequence[float], led_height_m: float = 0.30, *, led_on: bool = True,
              led_rgb: tuple[float, float, float] = (1.0, 1.0, 0.85), led_radius_m: float = 0.02) -> tuple[Primitive, ...]:
    """A moving robot (grey cylinder base) with a mast and an LED sphere whose centre is at
    `led_height_m`; emissive when `led_on`, a dull grey bulb otherwise."""
    pose = _check_xyt(xyt)
    base_h = 0.10
    if not (led_height_m - led_radius_m > base_h):
        raise ValidationError("led_height_m", led_height_m, f"must exceed the base height {base_h} + the LED radius")
    base = Cylinder(f"{name}/base", pose[0], pose[1], 0.12, base_h, Material((0.4, 0.4, 0.42)))
    mast = Cylinder(f"{name}/mast", pose[0], pose[1], 0.008, led_height_m - led_radius_m - base_h,
                    Material((0.2, 0.2, 0.2)), z0=base_h)
    bulb = Material(led_rgb, emissive=True) if led_on else Material((0.3, 0.3, 0.3))
    led = Sphere(f"{name}/led", pose[0], pose[1], led_height_m, led_radius_m, bulb)
    return base, mast, led


def docking_station(name: str, xyt: Sequence[float]) -> tuple[Primitive, ...]:
    """A yellow docking station: a floor plate (0.30 x 0.40 x 0.02) and a back panel (0.30 high)
    at its -x end; a robot docks driving towards -x."""
    pose = _check_xyt(xyt)
    plate = Box(f"{name}/plate", pose[0], pose[1], pose[2], 0.30, 0.40, 0.02, Material(DOCK_RGB))
    bx, by = _at(pose, -0.15 - 0.025, 0.0)
    panel = Box(f"{name}/panel", bx, by, pose[2], 0.05, 0.40, 0.30, Material(DOCK_RGB))
    cx, cy = _at(pose, -0.15 + 0.002, 0.0)
    contact = Box(f"{name}/contacts", cx, cy, pose[2], 0.004, 0.12, 0.04, Material((0.7, 0.7, 0.7)), z0=0.08)
    return plate, panel, contact


def stairs(name: str, xyt: Sequence[float], n_steps: int = 3, step_depth_m: float = 0.25,
           step_height_m: float = 0.10, width_m: float = 0.80) -> tuple[Primitive, ...]:
    """A flight of `n_steps` steps rising along body +x from xyt (first step's front edge at xyt)."""
    pose = _check_xyt(xyt)
    if n_steps < 1:
        raise ValidationError("n_steps", n_steps, "must be >= 1")
    steps = []
    for k in range(n_steps):
        sx, sy = _at(pose, (k + 0.5) * step_depth_m, 0.0)
        steps.append(Box(f"{name}/step{k}", sx, sy, pose[2], step_depth_m, width_m, (k + 1) * step_height_m,
                         Material(STAIRS_RGB)))
    return tuple(steps)


def wall(name: str, x0: float, y0: float, x1: float, y1: float, height: float = 0.5,
         thickness_m: float = 0.05) -> Box:
    """A wall whose centre line runs from (x0, y0) to (x1, y1)."""
    length = math.hypot(x1 - x0, y1 - y0)
    if not length > 0:
        raise ValidationError("wall", (x0, y0, x1, y1), "end points must differ")
    return Box(name, (x0 + x1) / 2, (y0 + y1) / 2, math.atan2(y1 - y0, x1 - x0), length, thickness_m, height,
               Material(WALL_RGB))


def stripe_texture(rng: np.random.Generator, rgb_a: tuple[float, float, float],
                   rgb_b: tuple[float, float, float], size_px: int = 32) -> np.ndarray:
    """A size_px square texture of 2..6 stripes (or a checker) alternating two colours."""
    n = int(rng.integers(2, 7))
    k = (np.arange(size_px) * n // size_px) % 2
    pattern = [k[None, :] + 0 * k[:, None], k[:, None] + 0 * k[None, :], (k[None, :] + k[:, None]) % 2][int(rng.integers(3))]
    a, b = (np.asarray(c, float) * 255 for c in (rgb_a, rgb_b))
    return np.where(pattern[..., None] == 1, a, b).round().astype(np.uint8)


def clutter(rng: np.random.Generator, n: int, area: Sequence[float], *, prefix: str = "clutter",
            exclude_colours: Sequence[str] = (), textured_fraction: float = 0.0) -> tuple[Primitive, ...]:
    """`n` distractors (boxes, cylinders, spheres 4..15 cm) uniformly placed in area = (x_min,
    y_min, x_max, y_max), coloured from COLOURS minus `exclude_colours`; named prefix/0, prefix/1...
    A `textured_fraction` of them get a stripe/checker texture of two palette colours (the random
    stream is unchanged when it is 0)."""
    if not (0.0 <= textured_fraction <= 1.0):
        raise ValidationError("textured_fraction", textured_fraction, "must be in [0, 1]")
    if len(area) != 4 or not (area[0] < area[2] and area[1] < area[3]):
        raise ValidationError("area", area, "must be (x_min, y_min, x_max, y_max) with min < max")
    palette = [c for c in COLOURS if c not in set(exclude_colours)]
    if not palette:
        raise ValidationError("exclude_colours", exclude_colours, "leaves no colour")
    out: list[Primitive] = []
    for i in range(n):
        x, y = rng.uniform(area[0], area[2]), rng.uniform(area[1], area[3])
        mat = Material(COLOURS[palette[int(rng.integers(len(palette)))]])
        kind = int(rng.integers(3))
        size = rng.uniform(0.04, 0.15, size=3)
        nm = f"{prefix}/{i}"
        if textured_fraction > 0 and rng.uniform() < textured_fraction:
            other = COLOURS[palette[int(rng.integers(len(palette)))]]
            mat = Material(mat.rgb, texture=stripe_texture(rng, mat.rgb, other))
        if kind == 0:
            out.append(Box(nm, x, y, rng.uniform(-math.pi, math.pi), *size, mat))
        elif kind == 1:
            out.append(Cylinder(nm, x, y, size[0] / 2, size[1], mat))
        else:
            out.append(Sphere(nm, x, y, size[0] / 2, size[0] / 2, mat))
    return tuple(out)
