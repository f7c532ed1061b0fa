"""The simulated world: materials, the three primitives (Box, Cylinder, Sphere) and the World.

Frame: x, y on the floor, z up, metres; yaw in radians about +z, counter-clockwise from +x.
A Box's body frame has +x along its length ("front" face at +x), +y to its left, +z up.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from types import MappingProxyType
from typing import Union

import numpy as np

from fleetloc.factors.errors import ValidationError

FACES: tuple[str, ...] = ("front", "back", "left", "right", "top", "bottom")


def _check_rgb(field_name: str, rgb: tuple[float, float, float]) -> None:
    if len(rgb) != 3 or not all(math.isfinite(c) and 0.0 <= c <= 1.0 for c in rgb):
        raise ValidationError(field_name, rgb, "must be three finite values in [0, 1]")


def _check_texture(field_name: str, tex: np.ndarray | None) -> None:
    if tex is None:
        return
    if not isinstance(tex, np.ndarray) or tex.ndim != 3 or tex.shape[2] != 3 or tex.dtype != np.uint8:
        shape = getattr(tex, "shape", None)
        raise ValidationError(field_name, shape, "texture must be an HxWx3 uint8 RGB array")
    if tex.shape[0] < 1 or tex.shape[1] < 1:
        raise ValidationError(field_name, tex.shape, "texture must not be empty")


def _check_positive(field_name: str, value: float) -> None:
    if not (math.isfinite(value) and value > 0.0):
        raise ValidationError(field_name, value, "must be finite and > 0")


def _check_finite(field_name: str, *values: float) -> None:
    for v in values:
        if not math.isfinite(v):
            raise ValidationError(field_name, v, "must be finite")


@dataclass(frozen=True)
class Material:
    """Surface appearance: albedo `rgb` in 0..1, an optional HxWx3 uint8 `texture` that replaces the
    albedo over the primitive (Box: every face without its own face texture; Cylinder: wrapped round
    the side, u = angle / 2pi from the +x direction counter-clockwise, v downwards; Sphere: equirect-
    angular), and `emissive` (LEDs: the colour is shown as is, independent of light, casting no shadow)."""

    rgb: tuple[float, float, float]
    texture: np.ndarray | None = field(default=None, compare=False)
    emissive: bool = False

    def __post_init__(self) -> None:
        _check_rgb("Material.rgb", self.rgb)
        _check_texture("Material.texture", self.texture)


@dataclass(frozen=True)
class Box:
    """An oriented box standing on height z0: centre of its base at (x, y, z0), body +x at `yaw`.

    `face_textures` keys are "front" (+x body face), "back", "left" (+y), "right", "top"; each image
    fills its face, u to the right and v downwards for a viewer looking at the face from outside
    ("top" is seen from above with the front up in the image: u along body -y, v along body -x)."""

    name: str
    x: float
    y: float
    yaw: float
    length: float
    width: float
    height: float
    material: Material
    z0: float = 0.0
    face_textures: Mapping[str, np.ndarray] = field(default_factory=dict, compare=False)

    def __post_init__(self) -> None:
        _check_finite(f"Box({self.name}).pose", self.x, self.y, self.yaw, self.z0)
        for n in ("length", "width", "height"):
            _check_positive(f"Box({self.name}).{n}", getattr(self, n))
        for k, tex in self.face_textures.items():
            if k not in FACES:
                raise ValidationError(f"Box({self.name}).face_textures", k, f"face must be one of {FACES}")
            _check_texture(f"Box({self.name}).face_textures[{k}]", tex)
        object.__setattr__(self, "face_textures", MappingProxyType(dict(self.face_textures)))

    @property
    def centre(self) -> np.ndarray:
        return np.array([self.x, self.y, self.z0 + 0.5 * self.height])

    @property
    def half_extents(self) -> np.ndarray:
        return 0.5 * np.array([self.length, self.width, self.height])

    @property
    def world_R_body(self) -> np.ndarray:
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])

    def corners(self) -> np.ndarray:
        """(8, 3) world coordinates of the corners."""
        signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], float)
        return self.centre + (signs * self.half_extents) @ self.world_R_body.T

    def bounding_radius(self) -> float:
        return float(np.linalg.norm(self.half_extents))

    def z_range(self) -> tuple[float, float]:
        return self.z0, self.z0 + self.height


@dataclass(frozen=True)
class Cylinder:
    """A vertical cylinder standing on z0, axis through (x, y)."""

    name: str
    x: float
    y: float
    radius: float
    height: float
    material: Material
    z0: float = 0.0

    def __post_init__(self) -> None:
        _check_finite(f"Cylinder({self.name}).pose", self.x, self.y, self.z0)
        _check_positive(f"Cylinder({self.name}).radius", self.radius)
        _check_positive(f"Cylinder({self.name}).height", self.height)

    @property
    def centre(self) -> np.ndarray:
        return np.array([self.x, self.y, self.z0 + 0.5 * self.height])

    def corners(self) -> np.ndarray:
        r, z0, z1 = self.radius, self.z0, self.z0 + self.height
        return np.array([[self.x + sx * r, self.y + sy * r, z] for sx in (-1, 1) for sy in (-1, 1) for z in (z0, z1)])

    def bounding_radius(self) -> float:
        return math.hypot(self.radius, 0.5 * self.height)

    def z_range(self) -> tuple[float, float]:
        return self.z0, self.z0 + self.height


@dataclass(frozen=True)
class Sphere:
    """A sphere of `radius` centred at (x, y, z)."""

    name: str
    x: float
    y: float
    z: float
    radius: float
    material: Material

    def __post_init__(self) -> None:
        _check_finite(f"Sphere({self.name}).centre", self.x, self.y, self.z)
        _check_positive(f"Sphere({self.name}).radius", self.radius)

    @property
    def centre(self) -> np.ndarray:
        return np.array([self.x, self.y, self.z])

    def corners(self) -> np.ndarray:
        r = self.radius
        return np.array([[self.x + sx * r, self.y + sy * r, self.z + sz * r]
                         for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])

    def bounding_radius(self) -> float:
        return self.radius

    def z_range(self) -> tuple[float, float]:
        return self.z - self.radius, self.z + self.radius


Primitive = Union[Box, Cylinder, Sphere]


@dataclass(frozen=True)
class Footprint:
    """What a planar sensor sees of one object: a convex polygon (`polygon`, (K, 2) world x, y,
    counter-clockwise) or a circle (`circle` = (cx, cy, r)), over heights z_min..z_max."""

    name: str
    z_min: float
    z_max: float
    polygon: np.ndarray | None = field(default=None, compare=False)
    circle: tuple[float, float, float] | None = None


@dataclass(frozen=True)
class World:
    """Objects on the floor plane z = 0, the floor's colour or tiled texture (`floor_tile_m` metres
    per texture repeat), the sky colour seen where nothing is hit, and the lighting: level `light`
    (1.0 nominal; it scales every non-emissive colour), a directional light travelling along
    `light_dir` (world frame, need not be unit), hard shadows when `shadows`."""

    objects: tuple[Primitive, ...] = ()
    floor_rgb: tuple[float, float, float] = (0.55, 0.55, 0.5)
    floor_texture: np.ndarray | None = field(default=None, compare=False)
    light: float = 1.0
    light_dir: tuple[float, float, float] = (0.3, 0.2, -1.0)
    shadows: bool = True
    floor_tile_m: float = 1.0
    sky_rgb: tuple[float, float, float] = (0.75, 0.78, 0.82)
    ambient: float = 0.45

    def __post_init__(self) -> None:
        object.__setattr__(self, "objects", tuple(self.objects))
        for o in self.objects:
            if not isinstance(o, (Box, Cylinder, Sphere)):
                raise ValidationError("World.objects", type(o).__name__, "must be Box, Cylinder or Sphere")
        names = [o.name for o in self.objects]
        if len(set(names)) != len(names):
            dup = sorted({n for n in names if names.count(n) > 1})
            raise ValidationError("World.objects", dup, "object names must be unique")
        _check_rgb("World.floor_rgb", self.floor_rgb)
        _check_rgb("World.sky_rgb", self.sky_rgb)
        _check_texture("World.floor_texture", self.floor_texture)
        if not (math.isfinite(self.light) and self.light >= 0.0):
            raise ValidationError("World.light", self.light, "must be finite and >= 0")
        if not (0.0 <= self.ambient <= 1.0):
            raise ValidationError("World.ambient", self.ambient, "must be in [0, 1]")
        _check_positive("World.floor_tile_m", self.floor_tile_m)
        d = np.asarray(self.light_dir, float)
        if d.shape != (3,) or not np.all(np.isfinite(d)) or np.linalg.norm(d) < 1e-9:
            raise ValidationError("World.light_dir", self.light_dir, "must be a finite non-zero 3-vector")

    def with_objects(self, *extra: Primitive | tuple[Primitive, ...]) -> "World":
        """A copy with more objects; accepts primitives and tuples of primitives (robot models)."""
        flat: list[Primitive] = []
        for e in extra:
            flat.extend(e if isinstance(e, (tuple, list)) else (e,))
        return replace(self, objects=self.objects + tuple(flat))

    def with_light(self, light: float) -> "World":
        return replace(self, light=light)

    def to_light_unit(self) -> np.ndarray:
        """Unit vector from a surface towards the light (minus the travel direction)."""
        d = -np.asarray(self.light_dir, float)
        return d / np.linalg.norm(d)

    def footprints(self, z_m: float | None = None, exclude_prefix: str | None = None) -> list[Footprint]:
        """Plan-view outlines of the objects. With `z_m`, only the objects whose vertical extent holds
        z_m, as cross-sections at that height (a sphere's circle shrinks to sqrt(r^2 - dz^2)).
        `exclude_prefix` drops objects whose name starts with it (a scanner's own body)."""
        out: list[Footprint] = []
        for o in self.objects:
            if exclude_prefix is not None and o.name.startswith(exclude_prefix):
                continue
            z0, z1 = o.z_range()
            if z_m is not None and not (z0 <= z_m <= z1):
                continue
            if isinstance(o, Box):
                poly = o.corners()[[0, 4, 6, 2], :2]   # (-,-), (+,-), (+,+), (-,+) at the bottom: CCW
                out.append(Footprint(o.name, z0, z1, polygon=poly))
            elif isinstance(o, Cylinder):
                out.append(Footprint(o.name, z0, z1, circle=(o.x, o.y, o.radius)))
            else:
                r = o.radius if z_m is None else math.sqrt(max(o.radius**2 - (z_m - o.z) ** 2, 0.0))
                out.append(Footprint(o.name, z0, z1, circle=(o.x, o.y, r)))
        return out
