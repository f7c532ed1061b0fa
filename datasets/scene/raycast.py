"""Vectorised ray/primitive intersection and surface lookup (numpy), shared by the camera and the
shadow rays.

A ray is o + t * d with t > 0 in units of |d| (d need not be unit: the camera passes directions whose
optical-axis component is 1, so t is the depth along the optical axis). `o` is one (3,) origin for
every ray or an (N, 3) array; `d` is (N, 3). Misses are t = inf.
"""

from __future__ import annotations

import math

import numpy as np

from fleetloc.datasets.scene.world import Box, Cylinder, Primitive, Sphere, World

T_EPS = 1e-7      # smallest accepted ray parameter (in units of |d|)
_TINY = 1e-15


def intersect(prim: Primitive, o: np.ndarray, d: np.ndarray) -> np.ndarray:
    """(N,) nearest ray parameter t > T_EPS where the ray enters `prim`, inf where it misses."""
    if isinstance(prim, Box):
        return _intersect_box(prim, o, d)
    if isinstance(prim, Cylinder):
        return _intersect_cylinder(prim, o, d)
    return _intersect_sphere(prim, o, d)


def _intersect_box(b: Box, o: np.ndarray, d: np.ndarray) -> np.ndarray:
    """Slab test in the box frame: t_near = max over axes of the entry, t_far = min of the exits."""
    R = b.world_R_body
    h = b.half_extents
    ob = (o - b.centre) @ R            # R^T (o - c), row-wise
    db = d @ R
    db = np.where(np.abs(db) < _TINY, _TINY, db)
    inv = 1.0 / db
    t1 = (-h - ob) * inv
    t2 = (h - ob) * inv
    t_near = np.minimum(t1, t2).max(axis=-1)
    t_far = np.maximum(t1, t2).min(axis=-1)
    hit = (t_near <= t_far) & (t_near > T_EPS)
    return np.where(hit, t_near, np.inf)


def _intersect_cylinder(c: Cylinder, o: np.ndarray, d: np.ndarray) -> np.ndarray:
    """Side: |(o + t d - axis)_xy|^2 = r^2 with z inside [z0, z1]; caps: z = z0 or z1 inside r."""
    ox = o[..., 0] - c.x
    oy = o[..., 1] - c.y
    oz = o[..., 2]
    dx, dy, dz = d[:, 0], d[:, 1], d[:, 2]
    z0, z1, r2 = c.z0, c.z0 + c.height, c.radius**2
    a = dx * dx + dy * dy
    b = 2.0 * (ox * dx + oy * dy)
    cc = ox * ox + oy * oy - r2
    disc = b * b - 4.0 * a * cc
    ok = (disc >= 0.0) & (a > _TINY)
    sq = np.sqrt(np.where(ok, disc, 0.0))
    two_a = np.where(ok, 2.0 * a, 1.0)
    best = np.full(d.shape[0], np.inf)
    for t in ((-b - sq) / two_a, (-b + sq) / two_a):
        z = oz + t * dz
        valid = ok & (t > T_EPS) & (z >= z0) & (z <= z1)
        best = np.where(valid & (t < best), t, best)
    dz_safe = np.where(np.abs(dz) < _TINY, _TINY, dz)
    for zc in (z0, z1):
        t = (zc - oz) / dz_safe
        px, py = ox + t * dx, oy + t * dy
        valid = (np.abs(dz) >= _TINY) & (t > T_EPS) & (px * px + py * py <= r2)
        best = np.where(valid & (t < best), t, best)
    return best


def _intersect_sphere(s: Sphere, o: np.ndarray, d: np.ndarray) -> np.ndarray:
    """|o + t d - c|^2 = r^2: the smaller root if in front of the origin, else the larger."""
    oc = np.broadcast_to(o - s.centre, d.shape)
    a = np.einsum("ij,ij->i", d, d)
    b = 2.0 * np.einsum("ij,ij->i", oc, d)
    cc = np.einsum("ij,ij->i", oc, oc) - s.radius**2
    disc = b * b - 4.0 * a * cc
    ok = disc >= 0.0
    sq = np.sqrt(np.where(ok, disc, 0.0))
    t0 = (-b - sq) / (2.0 * a)
    t1 = (-b + sq) / (2.0 * a)
    t = np.where(t0 > T_EPS, t0, t1)
    return np.where(ok & (t > T_EPS), t, np.inf)


def sample_texture(tex: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Nearest-texel lookup: u, v in [0, 1] (u to the right, v down) -> (N, 3) albedo in 0..1."""
    h, w = tex.shape[:2]
    col = np.clip((u * w).astype(np.int64), 0, w - 1)
    row = np.clip((v * h).astype(np.int64), 0, h - 1)
    return tex[row, col].astype(np.float64) / 255.0


def _box_surface(b: Box, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    R, h = b.world_R_body, b.half_extents
    pb = (p - b.centre) @ R
    q = pb / h
    axis = np.argmax(np.abs(q), axis=1)
    sign = np.sign(q[np.arange(len(q)), axis])
    nb = np.zeros_like(pb)
    nb[np.arange(len(q)), axis] = sign
    normal = nb @ R.T
    albedo = np.broadcast_to(np.asarray(b.material.rgb, float), p.shape).copy()
    x, y, z = pb[:, 0], pb[:, 1], pb[:, 2]
    hx, hy, hz = h
    v_side = (hz - z) / (2 * hz)
    faces = {   # face -> (selector, u, v): u to the right, v down, seen from outside
        "front": ((axis == 0) & (sign > 0), (y + hy) / (2 * hy), v_side),
        "back": ((axis == 0) & (sign < 0), (hy - y) / (2 * hy), v_side),
        "left": ((axis == 1) & (sign > 0), (hx - x) / (2 * hx), v_side),
        "right": ((axis == 1) & (sign < 0), (x + hx) / (2 * hx), v_side),
        "top": ((axis == 2) & (sign > 0), (hy - y) / (2 * hy), (hx - x) / (2 * hx)),
        "bottom": ((axis == 2) & (sign < 0), (y + hy) / (2 * hy), (hx - x) / (2 * hx)),
    }
    for face, (sel, u, v) in faces.items():
        tex = b.face_textures.get(face, b.material.texture)
        if tex is not None and np.any(sel):
            albedo[sel] = sample_texture(tex, u[sel], v[sel])
    return normal, albedo


def _cylinder_surface(c: Cylinder, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    dx, dy = p[:, 0] - c.x, p[:, 1] - c.y
    rho = np.hypot(dx, dy)
    z0, z1 = c.z0, c.z0 + c.height
    dist = np.stack([np.abs(rho - c.radius), np.abs(p[:, 2] - z1), np.abs(p[:, 2] - z0)], axis=1)
    part = np.argmin(dist, axis=1)           # 0 side, 1 top cap, 2 bottom cap
    normal = np.zeros_like(p)
    side = part == 0
    rho_safe = np.where(rho > 0, rho, 1.0)
    normal[side, 0] = dx[side] / rho_safe[side]
    normal[side, 1] = dy[side] / rho_safe[side]
    normal[part == 1, 2] = 1.0
    normal[part == 2, 2] = -1.0
    albedo = np.broadcast_to(np.asarray(c.material.rgb, float), p.shape).copy()
    tex = c.material.texture
    if tex is not None and np.any(side):
        u = np.mod(np.arctan2(dy[side], dx[side]), 2 * math.pi) / (2 * math.pi)
        v = (z1 - p[side, 2]) / c.height
        albedo[side] = sample_texture(tex, u, v)
    return normal, albedo


def _sphere_surface(s: Sphere, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    normal = (p - s.centre) / s.radius
    albedo = np.broadcast_to(np.asarray(s.material.rgb, float), p.shape).copy()
    if s.material.texture is not None:
        u = np.mod(np.arctan2(normal[:, 1], normal[:, 0]), 2 * math.pi) / (2 * math.pi)
        v = np.arccos(np.clip(normal[:, 2], -1.0, 1.0)) / math.pi
        albedo = sample_texture(s.material.texture, u, v)
    return normal, albedo


def surface(prim: Primitive, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit outward normals (N, 3) and albedo (N, 3, 0..1) of `prim` at surface points p (N, 3)."""
    if isinstance(prim, Box):
        return _box_surface(prim, p)
    if isinstance(prim, Cylinder):
        return _cylinder_surface(prim, p)
    return _sphere_surface(prim, p)


def floor_albedo(world: World, p: np.ndarray) -> np.ndarray:
    """(N, 3) floor albedo at floor points p: `floor_rgb`, or the texture tiled every floor_tile_m
    (u along world +x, v along world -y, one repeat per tile)."""
    if world.floor_texture is None:
        return np.broadcast_to(np.asarray(world.floor_rgb, float), p.shape).copy()
    u = np.mod(p[:, 0] / world.floor_tile_m, 1.0)
    v = np.mod(-p[:, 1] / world.floor_tile_m, 1.0)
    return sample_texture(world.floor_texture, u, v)


def shadowed(world: World, p: np.ndarray, normal: np.ndarray, own: np.ndarray) -> np.ndarray:
    """(N,) bool: the ray from p towards the light hits a non-emissive object other than `own`
    (index into world.objects, -1 for the floor). Convex primitives cannot shadow themselves on
    faces that face the light, so the own object is skipped. Candidates are culled in the plane
    normal to the light by each object's bounding sphere before the exact test."""
    to_light = world.to_light_unit()
    e1 = np.cross(to_light, [0.0, 0.0, 1.0] if abs(to_light[2]) < 0.9 else [1.0, 0.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(to_light, e1)
    basis = np.stack([e1, e2, to_light], axis=1)
    pp = p @ basis
    origin = p + 1e-6 * normal
    out = np.zeros(len(p), bool)
    for j, prim in enumerate(world.objects):
        if prim.material.emissive:
            continue
        cc = prim.centre @ basis
        rad = prim.bounding_radius()
        cand = ((pp[:, 0] - cc[0]) ** 2 + (pp[:, 1] - cc[1]) ** 2 < rad * rad) & (pp[:, 2] < cc[2] + rad)
        cand &= (own != j) & ~out
        idx = np.nonzero(cand)[0]
        if idx.size:
            t = intersect(prim, origin[idx], np.broadcast_to(to_light, (idx.size, 3)))
            out[idx[np.isfinite(t)]] = True
    return out
