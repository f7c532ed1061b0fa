"""Pinhole camera and the numpy ray-casting renderer.

Camera frame: x right, y down, z forward (the optical axis). The camera sits at world (x, y, z),
its optical axis at heading `yaw` (about world +z) tilted DOWN by `pitch`. Pixel (col, row) has its
centre at (u, v) = (col, row) (the OpenCV convention), so u = fx * X/Z + cx, v = fy * Y/Z + cy.

Rendering: one ray per pixel centre, nearest hit over the floor plane z = 0 and every primitive
(each primitive is tested only on the pixels inside its projected bounding box), Lambert shading

    colour = albedo * light * (ambient + (1 - ambient) * max(0, n . l) * lit)

with l the unit vector towards the directional light and lit = 0 in hard shadow (a shadow ray from
the surface point hits another non-emissive object), emissive materials shown as their rgb as is,
the sky (no hit) as sky_rgb * light, then optional Gaussian pixel noise (sigma in 0..255 grey levels).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from functools import lru_cache

import numpy as np

from fleetloc.datasets.scene.raycast import floor_albedo, intersect, shadowed, surface
from fleetloc.datasets.scene.world import World
from fleetloc.factors.errors import ValidationError

_NEAR_M = 1e-3


@dataclass(frozen=True, eq=False)
class Render:
    """One rendered frame: image (HxWx3 uint8 RGB), depth (HxW metres along the optical axis, inf
    where nothing is hit), object_index (HxW int into `names`, -1 for the floor or nothing)."""

    image: np.ndarray
    depth: np.ndarray
    object_index: np.ndarray
    names: tuple[str, ...]

    def ids(self, prefix: str) -> np.ndarray:
        return np.array([k for k, n in enumerate(self.names) if n.startswith(prefix)], dtype=np.int64)

    def mask(self, prefix: str) -> np.ndarray:
        """HxW bool: pixels showing an object whose name starts with `prefix` (pass "pawn/" to
        select one robot: "pawn" also matches "pawn2/...")."""
        return np.isin(self.object_index, self.ids(prefix))

    def bbox(self, prefix: str) -> tuple[int, int, int, int] | None:
        """(x_min, y_min, x_max, y_max) inclusive pixel bounds of the visible pixels of `prefix`."""
        m = self.mask(prefix)
        if not m.any():
            return None
        cols = np.nonzero(m.any(axis=0))[0]
        rows = np.nonzero(m.any(axis=1))[0]
        return int(cols[0]), int(rows[0]), int(cols[-1]), int(rows[-1])

    @property
    def floor_mask(self) -> np.ndarray:
        """HxW bool: pixels showing the floor."""
        return (self.object_index < 0) & np.isfinite(self.depth)


@dataclass(frozen=True)
class Camera:
    """Pinhole camera (intrinsics in pixels, pose in world metres/radians; pitch > 0 looks down)."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    x: float
    y: float
    z: float
    yaw: float
    pitch: float = 0.0

    def __post_init__(self) -> None:
        for n in ("width", "height"):
            v = getattr(self, n)
            if not isinstance(v, (int, np.integer)) or v < 1:
                raise ValidationError(f"Camera.{n}", v, "must be a positive integer")
        for n in ("fx", "fy"):
            v = getattr(self, n)
            if not (math.isfinite(v) and v > 0):
                raise ValidationError(f"Camera.{n}", v, "focal length must be finite and > 0 (pixels)")
        for n in ("cx", "cy", "x", "y", "z", "yaw", "pitch"):
            if not math.isfinite(getattr(self, n)):
                raise ValidationError(f"Camera.{n}", getattr(self, n), "must be finite")
        if abs(self.pitch) >= math.pi / 2:
            raise ValidationError("Camera.pitch", self.pitch, "must be inside (-pi/2, pi/2)")

    @classmethod
    def from_hfov(cls, width: int, height: int, hfov_deg: float, x: float, y: float, z: float,
                  yaw: float, pitch: float = 0.0) -> "Camera":
        """Square pixels, principal point at the image centre, fx = (width / 2) / tan(hfov / 2)."""
        if not (0.0 < hfov_deg < 180.0):
            raise ValidationError("hfov_deg", hfov_deg, "must be in (0, 180) degrees")
        f = 0.5 * width / math.tan(math.radians(hfov_deg) / 2.0)
        return cls(width, height, f, f, (width - 1) / 2.0, (height - 1) / 2.0, x, y, z, yaw, pitch)

    @classmethod
    def looking_at(cls, width: int, height: int, hfov_deg: float, eye: tuple[float, float, float],
                   target: tuple[float, float, float]) -> "Camera":
        """from_hfov with yaw and pitch that put world point `target` on the optical axis."""
        d = np.asarray(target, float) - np.asarray(eye, float)
        if np.linalg.norm(d[:2]) < 1e-9:
            raise ValidationError("target", target, "must not be straight above or below the eye")
        yaw = math.atan2(d[1], d[0])
        pitch = math.atan2(-d[2], math.hypot(d[0], d[1]))
        return cls.from_hfov(width, height, hfov_deg, float(eye[0]), float(eye[1]), float(eye[2]), yaw, pitch)

    @classmethod
    def on_robot(cls, width: int, height: int, hfov_deg: float, xyt: tuple[float, float, float], *,
                 height_m: float, forward_m: float = 0.0, left_m: float = 0.0, pitch: float = 0.0) -> "Camera":
        """from_hfov for a camera mounted on a robot at xyt = (x, y, theta): optical centre at body
        (forward_m, left_m, height_m), looking along the body +x axis, tilted down by `pitch`."""
        x, y, th = (float(v) for v in xyt)
        c, s = math.cos(th), math.sin(th)
        return cls.from_hfov(width, height, hfov_deg, x + c * forward_m - s * left_m,
                             y + s * forward_m + c * left_m, height_m, th, pitch)

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def position(self) -> np.ndarray:
        return np.array([self.x, self.y, self.z])

    @property
    def world_R_cam(self) -> np.ndarray:
        """Columns: camera x (right), y (down), z (optical axis) in world coordinates."""
        cy_, sy_ = math.cos(self.yaw), math.sin(self.yaw)
        cp, sp = math.cos(self.pitch), math.sin(self.pitch)
        forward = np.array([cp * cy_, cp * sy_, -sp])
        left = np.array([-sy_, cy_, 0.0])
        up = np.array([sp * cy_, sp * sy_, cp])
        return np.stack([-left, -up, forward], axis=1)

    @property
    def world_T_cam(self) -> np.ndarray:
        T = np.eye(4)
        T[:3, :3] = self.world_R_cam
        T[:3, 3] = self.position
        return T

    def to_camera(self, points_w: np.ndarray) -> np.ndarray:
        """(N, 3) world points -> camera-frame coordinates."""
        p = np.asarray(points_w, float).reshape(-1, 3)
        return (p - self.position) @ self.world_R_cam

    def project(self, points_w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(N, 2) pixel coordinates (u, v) and (N,) depth along the optical axis; points with
        depth <= 0 (behind the camera) get NaN pixels."""
        pc = self.to_camera(points_w)
        depth = pc[:, 2]
        front = depth > 0
        z = np.where(front, depth, 1.0)
        uv = np.stack([self.fx * pc[:, 0] / z + self.cx, self.fy * pc[:, 1] / z + self.cy], axis=1)
        uv[~front] = np.nan
        return uv, depth

    def ray(self, u: float | np.ndarray, v: float | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World origin (3,) and unit direction(s) ((3,) or (N, 3)) of the ray through pixel (u, v)."""
        uu, vv = np.broadcast_arrays(np.asarray(u, float), np.asarray(v, float))
        dc = np.stack([(uu - self.cx) / self.fx, (vv - self.cy) / self.fy, np.ones_like(uu)], axis=-1)
        dw = dc @ self.world_R_cam.T
        return self.position, dw / np.linalg.norm(dw, axis=-1, keepdims=True)

    def render(self, world: World, *, rng: np.random.Generator | None = None,
               pixel_noise_sigma: float = 0.0, supersample: int = 1) -> Render:
        """Ray-cast `world` (see the module docstring and `render`); noise needs a seeded `rng`."""
        return render(self, world, rng=rng, pixel_noise_sigma=pixel_noise_sigma, supersample=supersample)


@lru_cache(maxsize=8)
def _pixel_directions(cam: Camera) -> np.ndarray:
    """(H, W, 3) world ray directions with unit optical-axis component (so ray t = depth)."""
    u = np.arange(cam.width, dtype=float)
    v = np.arange(cam.height, dtype=float)
    uu, vv = np.meshgrid(u, v)
    dc = np.stack([(uu - cam.cx) / cam.fx, (vv - cam.cy) / cam.fy, np.ones_like(uu)], axis=-1)
    d = dc @ cam.world_R_cam.T
    d.setflags(write=False)
    return d


def _screen_window(cam: Camera, corners_w: np.ndarray) -> tuple[int, int, int, int] | None:
    """Pixel rows/cols (r0, r1, c0, c1) that can see an object inside `corners_w`'s convex hull:
    the whole image if the hull reaches behind the camera, None if it is off-screen."""
    uv, depth = cam.project(corners_w)
    if np.all(depth <= _NEAR_M):
        return None
    if np.any(depth <= _NEAR_M):
        return 0, cam.height, 0, cam.width
    c0 = max(0, int(math.floor(uv[:, 0].min())) - 1)
    c1 = min(cam.width, int(math.ceil(uv[:, 0].max())) + 2)
    r0 = max(0, int(math.floor(uv[:, 1].min())) - 1)
    r1 = min(cam.height, int(math.ceil(uv[:, 1].max())) + 2)
    if c0 >= c1 or r0 >= r1:
        return None
    return r0, r1, c0, c1


def render(cam: Camera, world: World, *, rng: np.random.Generator | None = None,
           pixel_noise_sigma: float = 0.0, supersample: int = 1) -> Render:
    """Render `world` through `cam` (see the module docstring for the model). With supersample = k
    (odd, >= 1) each pixel's colour is the mean of k x k rays on a regular sub-pixel grid (soft,
    sub-pixel-accurate edges); depth and object_index stay those of the pixel-centre ray."""
    if not (math.isfinite(pixel_noise_sigma) and pixel_noise_sigma >= 0):
        raise ValidationError("pixel_noise_sigma", pixel_noise_sigma, "must be finite and >= 0")
    if pixel_noise_sigma > 0 and rng is None:
        raise ValidationError("rng", None, "pixel noise needs a seeded np.random.Generator")
    if not isinstance(supersample, (int, np.integer)) or supersample < 1 or supersample % 2 == 0:
        raise ValidationError("supersample", supersample, "must be an odd integer >= 1")
    k = int(supersample)
    if k == 1:
        colour, depth, index = _trace(cam, world)
    else:
        fine = replace(cam, width=cam.width * k, height=cam.height * k, fx=cam.fx * k, fy=cam.fy * k,
                       cx=(cam.cx + 0.5) * k - 0.5, cy=(cam.cy + 0.5) * k - 0.5)
        colour, depth, index = _trace(fine, world)
        colour = colour.reshape(cam.height, k, cam.width, k, 3).mean(axis=(1, 3))
        depth = depth[k // 2::k, k // 2::k].copy()
        index = index[k // 2::k, k // 2::k].copy()
    img = colour * 255.0
    if pixel_noise_sigma > 0:
        img = img + rng.normal(0.0, pixel_noise_sigma, img.shape)
    image = np.clip(np.rint(img), 0, 255).astype(np.uint8)
    names = tuple(o_.name for o_ in world.objects)
    return Render(image=image, depth=depth, object_index=index, names=names)


def _trace(cam: Camera, world: World) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Colour (HxWx3 float 0..1), depth and object index of the pixel-centre rays of `cam`."""
    H, W = cam.height, cam.width
    dirs = _pixel_directions(cam)
    o = cam.position
    depth = np.full((H, W), np.inf)
    index = np.full((H, W), -1, dtype=np.int64)
    for k, prim in enumerate(world.objects):
        win = _screen_window(cam, prim.corners())
        if win is None:
            continue
        r0, r1, c0, c1 = win
        t = intersect(prim, o, dirs[r0:r1, c0:c1].reshape(-1, 3)).reshape(r1 - r0, c1 - c0)
        sub_d, sub_i = depth[r0:r1, c0:c1], index[r0:r1, c0:c1]
        nearer = t < sub_d
        sub_d[nearer] = t[nearer]
        sub_i[nearer] = k
    if o[2] > 0:
        dz = dirs[..., 2]
        t_floor = np.where(dz < -1e-12, -o[2] / np.where(dz < -1e-12, dz, -1.0), np.inf)
        floor = t_floor < depth
        depth[floor] = t_floor[floor]
        index[floor] = -1

    colour = np.empty((H, W, 3))
    colour[...] = np.asarray(world.sky_rgb) * world.light
    hit = np.isfinite(depth)
    flat_idx = index[hit]
    p = o + depth[hit][:, None] * dirs[hit]
    normal = np.zeros_like(p)
    albedo = np.zeros_like(p)
    emissive = np.zeros(len(p), bool)
    on_floor = flat_idx < 0
    normal[on_floor, 2] = 1.0
    albedo[on_floor] = floor_albedo(world, p[on_floor])
    for k in np.unique(flat_idx[~on_floor]):
        sel = flat_idx == k
        prim = world.objects[k]
        normal[sel], albedo[sel] = surface(prim, p[sel])
        emissive[sel] = prim.material.emissive
    to_light = world.to_light_unit()
    cos_l = np.clip(normal @ to_light, 0.0, None)
    if world.shadows:
        test = (cos_l > 0) & ~emissive
        lit = np.ones(len(p))
        lit[test] = ~shadowed(world, p[test], normal[test], flat_idx[test])
        cos_l = cos_l * lit
    shade = world.light * (world.ambient + (1.0 - world.ambient) * cos_l)
    rgb = albedo * shade[:, None]
    rgb[emissive] = albedo[emissive]
    colour[hit] = rgb
    return colour, depth, index
