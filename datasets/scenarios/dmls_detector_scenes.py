"""Random Detector-camera scenes with ground-truth boxes, to train and evaluate the DMLS detector.

One scene = one seed: a room (walls, floor colour or tiles, light level and direction) seen by the
Detector robot's camera (height 0.15..0.60 m, pitch -3..15 deg down, HFOV 55..90 deg), with the
Pawn (most scenes, a third of them at the image edge; QR panels on none, one, two or all four of
its side faces), sometimes the adversary, a docking station, stairs, another
Detector-type robot, large furniture boxes of other colours and small clutter, at random poses,
mostly in front of the camera, some partly outside the view or hidden behind one another.

Ground truth per class (`CLASS_PREFIXES`) comes from `Render.mask` / `Render.bbox` (visible pixels
only, so a partly hidden robot's box is its visible part). Boxes are in continuous pixel edges:
inclusive pixel bounds (x0, y0, x1, y1) become (x0, y0, x1 + 1, y1 + 1). An object with fewer than
`MIN_VISIBLE_FRACTION` x (image pixels) visible pixels, or whose box is under `MIN_BOX_PX` pixels
on a side at the 160x120 model scale, is marked `ignore`: too little of it is in view to demand a
detection (an evaluation counts a detection on it neither right nor wrong).

Edge scenes (`make_scene(seed, edge_pawn=True)`, training only): the same recipe, but the Pawn is
always there and always straddles the left or right image border: its bearing from the camera is
hfov/2 + u with u ~ U(-0.05, atan(EDGE_PAWN_HALF_M / r)) rad at range r ~ U(0.45, 2.5) m, i.e. from
just inside the border to where only a sliver of its 0.25..0.30 m body is still in view (the
paper's Scenario 1 edge poses put its centre 0.13 rad outside the 31.1 deg half-FOV at 1.05 m).
Its box is the visible part, as for every object. They use their own seeds, EDGE_TRAIN_SEEDS.

Seeds: training uses TRAIN_SEEDS (edge scenes EDGE_TRAIN_SEEDS, a sub-range of it the ordinary
training/validation blocks do not reach), evaluation EVAL_SEEDS; TRAIN_SEEDS and EVAL_SEEDS are
disjoint. The default recipe (edge_pawn=False) is what EVAL_SEEDS render.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from fleetloc.datasets.scene import robots
from fleetloc.datasets.scene.camera import Camera, Render
from fleetloc.datasets.scene.world import Box, Material, World

#: Detector class -> name prefix of its primitives in the scene.
CLASS_PREFIXES = {"pawn": "pawn/", "adversary": "adversary/", "docking_station": "dock/"}
#: Version of the scene recipe (part of the training cache key: a new recipe must not reuse old renders).
SCENE_VERSION = 2
#: Seeds of the training scenes and of the held-out evaluation scenes (disjoint).
TRAIN_SEEDS = range(10_000, 60_000)
EVAL_SEEDS = range(900_000, 950_000)
#: Seeds of the edge-Pawn training scenes (inside TRAIN_SEEDS, above the ordinary training blocks).
EDGE_TRAIN_SEEDS = range(40_000, 60_000)
#: Half-width [m] of the Pawn used to bound how far outside the HFOV an edge Pawn's centre may lie.
EDGE_PAWN_HALF_M = 0.17
#: Visible pixels below this fraction of the image: the object is `ignore` (1/2000 ~ 38 px at 320x240).
MIN_VISIBLE_FRACTION = 1.0 / 2000.0
#: Boxes narrower or lower than this many pixels at the 160 px wide model scale are `ignore`.
MIN_BOX_PX = 4.0
#: Colours of the furniture distractors (none of the Pawn's blue, the adversary's red, the dock's yellow).
_FURNITURE_COLOURS = ("green", "purple", "cyan", "white", "black")
#: The other robots and features, in drawing order: (name, model, probability in a scene, range
#: min..max [m], clearance radius [m], bearing margin outside the HFOV [rad]).
_OTHERS = (("adversary", robots.adversary, 0.55, 0.6, 3.5, 0.33, 0.15),
           ("dock", robots.docking_station, 0.5, 0.6, 3.5, 0.28, 0.15),
           ("stairs", robots.stairs, 0.3, 1.2, 4.0, 0.6, 0.4),
           ("other", robots.detector, 0.3, 0.6, 3.5, 0.25, 0.15))


@dataclass(frozen=True)
class GroundTruthBox:
    """One object's visible box in pixel edges of the rendered image."""

    label: str
    x_min: float
    y_min: float
    x_max: float
    y_max: float
    visible_px: int
    ignore: bool


@dataclass(frozen=True, eq=False)
class DetectorScene:
    """A rendered scene: image (HxWx3 uint8 RGB), its ground truth and how it was made."""

    seed: int
    image: np.ndarray
    boxes: tuple[GroundTruthBox, ...]
    camera: Camera
    world: World
    render: Render


def ground_truth(render: Render, width: int, height: int) -> tuple[GroundTruthBox, ...]:
    """Visible boxes of every `CLASS_PREFIXES` object in `render` (see the module docstring)."""
    out = []
    scale = 160.0 / width
    for label, prefix in CLASS_PREFIXES.items():
        bb = render.bbox(prefix)
        if bb is None:
            continue
        n = int(render.mask(prefix).sum())
        x0, y0, x1, y1 = float(bb[0]), float(bb[1]), float(bb[2] + 1), float(bb[3] + 1)
        small = min(x1 - x0, y1 - y0) * scale < MIN_BOX_PX
        ignore = n < MIN_VISIBLE_FRACTION * width * height or small
        out.append(GroundTruthBox(label, x0, y0, x1, y1, n, ignore))
    return tuple(out)


def _free(xy: tuple[float, float], radius: float, placed: list[tuple[float, float, float]]) -> bool:
    return all(math.hypot(xy[0] - x, xy[1] - y) > radius + r + 0.05 for x, y, r in placed)


def _place_in_view(rng: np.random.Generator, cam_xyt: tuple[float, float, float], hfov: float,
                   r_min: float, r_max: float, radius: float, placed: list, *, margin: float = 0.15,
                   tries: int = 30, edge: bool = False) -> tuple[float, float] | None:
    """A floor point at range r_min..r_max whose bearing is inside the HFOV +- margin [rad]; with
    `edge`, within -0.08..+0.10 rad of the HFOV's left or right border."""
    for _ in range(tries):
        rng_m = rng.uniform(r_min, r_max)
        if edge:
            bearing = (1.0 if rng.random() < 0.5 else -1.0) * (hfov / 2 + rng.uniform(-0.08, 0.10))
        else:
            bearing = rng.uniform(-hfov / 2 - margin, hfov / 2 + margin)
        xy = (cam_xyt[0] + rng_m * math.cos(cam_xyt[2] + bearing), cam_xyt[1] + rng_m * math.sin(cam_xyt[2] + bearing))
        if _free(xy, radius, placed):
            placed.append((xy[0], xy[1], radius))
            return xy
    return None


def _place_at_edge(rng: np.random.Generator, cam_xyt: tuple[float, float, float], hfov: float,
                   r_min: float, r_max: float, radius: float, placed: list, tries: int = 30) -> tuple[float, float] | None:
    """A floor point at range r ~ U(r_min, r_max) [m] whose bearing is +-(hfov/2 + u), u ~
    U(-0.05, atan(EDGE_PAWN_HALF_M / r)) [rad]: an object there straddles the image's left/right border."""
    for _ in range(tries):
        rng_m = rng.uniform(r_min, r_max)
        u = rng.uniform(-0.05, math.atan(EDGE_PAWN_HALF_M / rng_m))
        bearing = (1.0 if rng.random() < 0.5 else -1.0) * (hfov / 2 + u)
        xy = (cam_xyt[0] + rng_m * math.cos(cam_xyt[2] + bearing), cam_xyt[1] + rng_m * math.sin(cam_xyt[2] + bearing))
        if _free(xy, radius, placed):
            placed.append((xy[0], xy[1], radius))
            return xy
    return None


def _pawn_qr(rng: np.random.Generator, seed: int) -> dict:
    """Keyword arguments of robots.pawn: no code, one on one side face, front and back, or a
    face-specific one on all four faces (as the DMLS scenarios' Pawn carries), 0.10..0.18 m wide."""
    u, side = rng.random(), float(rng.uniform(0.10, 0.18))
    if u < 0.25:
        return {}
    if u < 0.5:
        return {"qr_payload": f"pawn-{seed}", "qr_face": robots.SIDE_FACES[int(rng.integers(4))], "qr_side_m": side}
    if u < 0.65:
        return {"qr_payload": f"pawn-{seed}", "qr_face": "both", "qr_side_m": side}
    return {"qr_payload": {f: f"pawn-{seed}-{f}" for f in robots.SIDE_FACES}, "qr_side_m": side}


def _floor_texture(rng: np.random.Generator) -> np.ndarray | None:
    """None (plain floor) or a two-tone checker tile."""
    if rng.random() < 0.5:
        return None
    n = int(rng.integers(2, 9))
    a, b = rng.uniform(40, 200, 3), rng.uniform(40, 200, 3)
    ij = np.add.outer(np.arange(n), np.arange(n)) % 2
    tile = np.where(ij[..., None] == 0, a, b).astype(np.uint8)
    return np.kron(tile, np.ones((8, 8, 1), np.uint8))


def make_scene(seed: int, *, width: int = 320, height: int = 240, pixel_noise_sigma: float | None = None,
               edge_pawn: bool = False) -> DetectorScene:
    """Build and render the scene of `seed` (deterministic); `edge_pawn`: an edge scene (module docstring)."""
    rng = np.random.default_rng(seed)
    hfov = math.radians(rng.uniform(55.0, 90.0))
    cam_xyt = (0.0, 0.0, 0.0)
    placed: list[tuple[float, float, float]] = [(0.0, 0.0, 0.3)]  # the Detector itself
    objects: list = []
    if edge_pawn:
        xy = _place_at_edge(rng, cam_xyt, hfov, 0.45, 2.5, 0.2, placed)
        if xy is not None:
            objects += robots.pawn("pawn", (*xy, rng.uniform(-math.pi, math.pi)), **_pawn_qr(rng, seed))
    elif rng.random() < 0.85:
        # a third of the Pawns at the left/right image edge, partly out of view (the paper's
        # Scenario 1/2 edge poses, which the DMLS must still detect)
        edge = rng.random() < 0.33
        xy = _place_in_view(rng, cam_xyt, hfov, 0.45, 3.0, 0.2, placed, edge=edge)
        if xy is not None:
            objects += robots.pawn("pawn", (*xy, rng.uniform(-math.pi, math.pi)), **_pawn_qr(rng, seed))
    for name, model, prob, r_min, r_max, radius, margin in _OTHERS:
        if rng.random() < prob:
            xy = _place_in_view(rng, cam_xyt, hfov, r_min, r_max, radius, placed, margin=margin)
            if xy is not None:
                objects += model(name, (*xy, rng.uniform(-math.pi, math.pi)))
    for k in range(int(rng.integers(0, 4))):
        size = rng.uniform([0.15, 0.15, 0.1], [0.8, 0.8, 0.9])
        xy = _place_in_view(rng, cam_xyt, hfov, 0.8, 4.5, 0.5 * math.hypot(size[0], size[1]), placed, margin=0.5)
        if xy is not None:
            colour = robots.COLOURS[_FURNITURE_COLOURS[int(rng.integers(len(_FURNITURE_COLOURS)))]]
            objects.append(Box(f"furniture/{k}", *xy, rng.uniform(-math.pi, math.pi), *size, Material(colour)))
    # small clutter on free floor in front of the camera
    n_clutter = int(rng.integers(0, 9))
    if n_clutter:
        for obj in robots.clutter(rng, n_clutter, (0.3, -2.5, 4.5, 2.5)):
            if _free((obj.x, obj.y), 0.08, placed):
                placed.append((obj.x, obj.y, 0.08))
                objects.append(obj)
    # room walls around the Detector (the far wall 3.5..6 m ahead), random colour
    depth, half = rng.uniform(3.5, 6.0), rng.uniform(2.0, 4.0)
    wall_rgb = tuple(float(c) for c in rng.uniform(0.3, 0.95, 3))
    wall_h = rng.uniform(0.4, 2.0)
    corners = [(depth, -half), (depth, half), (-1.5, half), (-1.5, -half)]
    for k in range(4):
        (x0, y0), (x1, y1) = corners[k], corners[(k + 1) % 4]
        objects.append(replace(robots.wall(f"wall/{k}", x0, y0, x1, y1, height=wall_h), material=Material(wall_rgb)))
    light_dir = (rng.uniform(-0.6, 0.6), rng.uniform(-0.6, 0.6), -1.0)
    world = World(objects=tuple(objects), floor_rgb=tuple(float(c) for c in rng.uniform(0.25, 0.75, 3)),
                  floor_texture=_floor_texture(rng), light=float(rng.uniform(0.35, 1.4)), light_dir=light_dir,
                  shadows=bool(rng.random() < 0.7), sky_rgb=wall_rgb, ambient=float(rng.uniform(0.3, 0.6)))
    cam = Camera.from_hfov(width, height, math.degrees(hfov), cam_xyt[0], cam_xyt[1], rng.uniform(0.15, 0.6),
                           cam_xyt[2], pitch=math.radians(rng.uniform(-3.0, 15.0)))
    sigma = float(rng.uniform(0.0, 6.0)) if pixel_noise_sigma is None else pixel_noise_sigma
    render = cam.render(world, rng=rng, pixel_noise_sigma=sigma)
    return DetectorScene(seed, render.image, ground_truth(render, width, height), cam, world, render)
