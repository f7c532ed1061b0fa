"""Locating a robot in a costmap: the Detector's search in the RoS and the Pawn's search at distance d.

Detector side (`locate_in_ros`): the lethal clusters (factors.dmls.footprint) that have a cell in the
region of search are the candidates; the chosen one is the nearest along the box's central ray (the
smallest range, from the ray's origin, of its cells inside the RoS: a nearer object in the wedge
occludes a farther one, so the box shows the nearest), joined with the clusters within the footprint's
diagonal when the union still fits the footprint (a grazing face splits one robot's returns; a
neighbouring robot added to it would not fit). Its centre comes from the Pawn's footprint
(`centre="footprint"`), or, as the paper does, is the chosen cluster's nearest lethal cell
(`centre="cell"`), or the mean of its cells (`centre="centroid"`: for features, where the orientation
does not matter and a thin panel's footprint is poorly determined). With the pinhole wedge the chosen cluster's bearing interval must also match the
box's inside the field of view (`min_bearing_overlap`, intersection over union): a box around a
sliver of an occluded robot does not match the occluder's cluster, which spans far beyond it.

Pawn side (`locate_at_distance`): every cluster whose fitted centre (the Detector's footprint) lies at
|distance - d| <= tolerance; exactly one is the answer (fragments whose centres lie within half the
footprint's diagonal are one robot, refitted together), none is "not found", several "ambiguous".
Neither side ever guesses: each returns a `Located` or a `NotLocated(status, reason)`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from fleetloc.factors.dmls.footprint import Cluster, Footprint, fit_centre, lethal_clusters
from fleetloc.factors.dmls.ros import CostmapLike, LinearRoS, WedgeRoS, check_costmap

CENTRE_METHODS = ("footprint", "cell", "centroid")


@dataclass(frozen=True)
class Located:
    centre_xy: tuple[float, float]  # body frame of the costmap's robot [m]
    n_cells: int  # lethal cells of the chosen cluster
    n_candidates: int  # clusters that were considered
    fit_rms_m: float | None = None


@dataclass(frozen=True)
class NotLocated:
    status: str  # "empty_costmap" | "not_in_ros" | "no_fit" | "occluded" | "not_found" | "ambiguous"
    reason: str


def _centre(cluster: Cluster, footprint: Footprint, res: float, origin: np.ndarray, method: str):
    if method == "centroid":
        p = cluster.points.mean(axis=0)
        return (float(p[0]), float(p[1])), None
    if method == "cell":
        k = int(np.argmin(np.hypot(*(cluster.points - origin).T)))
        p = cluster.points[k]
        return (float(p[0]), float(p[1])), None
    fit = fit_centre(cluster.points, footprint, res, sensor_xy=(0.0, 0.0))
    if fit is None:
        return None, None
    return fit.centre_xy, fit.rms_m


def _join(clusters: list[Cluster]) -> Cluster:
    return Cluster(clusters[0].label, np.concatenate([c.cells for c in clusters]),
                   np.concatenate([c.points for c in clusters]))


def _near(a: Cluster, b: Cluster, reach_m: float) -> bool:
    d = a.points[:, None, :] - b.points[None, :, :]
    return bool(np.sqrt((d ** 2).sum(-1)).min() <= reach_m)


def _fit_with_fragments(seed: Cluster, others: list[Cluster], footprint: Footprint, res: float, method: str):
    """(cluster used, centre, rms): the seed joined with every cluster within the footprint's diagonal
    (a grazing face breaks one robot's returns into fragments) if that union fits the footprint, else
    the seed alone; (seed, None, None) if neither fits."""
    frags = [c for c in others if c is not seed and _near(seed, c, footprint.diagonal_m)]
    for cand in ([_join([seed] + frags)] if frags else []) + [seed]:
        c, rms = _centre(cand, footprint, res, np.zeros(2), method)
        if c is not None:
            return cand, c, rms
    return seed, None, None


def _bearing_interval(points: np.ndarray, origin: np.ndarray, half_cell_m: float) -> tuple[float, float]:
    rel = points - origin
    rng = np.hypot(rel[:, 0], rel[:, 1])
    b = np.arctan2(rel[:, 1], rel[:, 0])
    widen = np.arctan2(half_cell_m, np.maximum(rng, 1e-9))
    return float((b - widen).min()), float((b + widen).max())


def locate_in_ros(costmap: CostmapLike, ros: LinearRoS | WedgeRoS, xpix_min: float, xpix_max: float,
                  footprint: Footprint, *, centre: str = "footprint", min_bearing_overlap: float = 0.5) -> Located | NotLocated:
    """The Pawn's centre in the Detector's frame from the box's columns (module docstring)."""
    if centre not in CENTRE_METHODS:
        raise ValueError(f"centre={centre!r}: choose one of {CENTRE_METHODS}")
    cost = check_costmap(costmap)
    n, res = cost.shape[0], float(costmap.resolution_m)
    mask = ros.mask(n, res, xpix_min, xpix_max)
    clusters = lethal_clusters(costmap)
    if not clusters:
        return NotLocated("empty_costmap", "the costmap has no lethal cell")
    ray = ros.central_ray(n, res, xpix_min, xpix_max)
    origin = np.asarray(ray.origin_xy)
    cands = []
    for c in clusters:
        inside = mask[c.cells[:, 0], c.cells[:, 1]]
        if inside.any():
            cands.append((float(np.hypot(*(c.points[inside] - origin).T).min()), c))
    if not cands:
        return NotLocated("not_in_ros", f"no lethal cell in the region of search ({int(mask.sum())} cells)")
    cands.sort(key=lambda t: t[0])
    chosen, c, rms = _fit_with_fragments(cands[0][1], clusters, footprint, res, centre)
    if isinstance(ros, WedgeRoS):
        left, right = ros.bearings(xpix_min, xpix_max)
        lo, hi = _bearing_interval(chosen.points, origin, 0.5 * res)
        # a box cut by the image edge shows only the part in view: compare inside the field of view
        fov_left, fov_right = ros.bearings(0.0, float(ros.image_width_px))
        lo, hi = max(lo, fov_right), min(hi, fov_left)
        overlap = max(0.0, min(hi, left) - max(lo, right))
        union = max(hi, left) - min(lo, right)
        if union <= 0 or overlap / union < min_bearing_overlap:
            return NotLocated("occluded", f"the nearest cluster in the wedge spans {math.degrees(hi - lo):.1f} deg, "
                                          f"the box {math.degrees(left - right):.1f} deg (overlap {overlap / max(union, 1e-12):.2f}): "
                                          "the box does not show that object")
    if c is None:
        return NotLocated("no_fit", f"the nearest cluster ({len(chosen.cells)} cells, {chosen.extent_m:.2f} m wide) "
                                    "does not fit the robot's footprint")
    return Located(c, len(chosen.cells), len(cands), rms)


def locate_at_distance(costmap: CostmapLike, distance_m: float, tolerance_m: float, footprint: Footprint,
                       *, centre: str = "footprint") -> Located | NotLocated:
    """The observer's centre in this robot's frame: the one cluster at ~distance_m (module docstring)."""
    if centre not in CENTRE_METHODS:
        raise ValueError(f"centre={centre!r}: choose one of {CENTRE_METHODS}")
    cost = check_costmap(costmap)
    res = float(costmap.resolution_m)
    clusters = lethal_clusters(costmap)
    if not clusters:
        return NotLocated("not_found", "the costmap has no lethal cell")
    hits = []
    for seed in clusters:
        cl, c, rms = _fit_with_fragments(seed, clusters, footprint, res, centre)
        if c is not None and abs(math.hypot(*c) - distance_m) <= tolerance_m:
            hits.append((c, cl, rms))
    if not hits:
        return NotLocated("not_found", f"no obstacle with the robot's footprint at {distance_m:.2f} +- {tolerance_m:.2f} m "
                                       f"({len(clusters)} clusters, map {cost.shape[0] * res:.1f} m)")
    if len(hits) > 1:
        # fragments of one robot (a grazing face leaves gaps) give nearly the same centre: join them
        span = max(math.dist(a[0], b[0]) for a in hits for b in hits)
        if span > 0.5 * footprint.diagonal_m:
            return NotLocated("ambiguous", f"{len(hits)} obstacles with the robot's footprint at {distance_m:.2f} m "
                                           f"({span:.2f} m apart)")
        points = np.concatenate([h[1].points for h in hits])
        joined = Cluster(hits[0][1].label, np.concatenate([h[1].cells for h in hits]), points)
        c, rms = _centre(joined, footprint, res, np.zeros(2), centre)
        if c is None or abs(math.hypot(*c) - distance_m) > tolerance_m:
            return NotLocated("ambiguous", f"{len(hits)} fragments at {distance_m:.2f} m do not form one robot")
        return Located(c, len(points), len(clusters), rms)
    c, cl, rms = hits[0]
    return Located(c, len(cl.cells), len(clusters), rms)
