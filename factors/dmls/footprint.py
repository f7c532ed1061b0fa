"""Lethal-cell clusters in a costmap and a robot's centre from its known footprint.

A planar lidar marks the faces of a robot that it sees, so a robot's lethal cells are one connected
cluster (8-connectivity, `scipy.ndimage.label`) on the near side of its footprint. Its centre is found
by fitting the known footprint (a `Footprint` rectangle length x width, or a circle) to the cluster's
cell centres p_k seen from the sensor at s:

    minimise over (c, psi)   sum_k sdf(R(psi)^T (p_k - c))^2   (soft-L1 loss, scipy least_squares)

with sdf the signed distance to the footprint's outline; starts at the four yaws 0, 45, 90, 135 deg
with the centre behind the cluster along the silhouette's mid-bearing (plus a weak pull towards that
ray, LATERAL_WEIGHT, for the case of one face seen squarely), keeping only solutions whose
centre is farther from s than the cluster's mean range (the faces seen are the near ones). A cluster
that no footprint pose explains (residuals above the RMS_FACTOR / MAX_ABS_CELLS bounds, wider than the
footprint's diagonal plus one cell, or of fewer than MIN_CELLS cells) is not that robot: `fit_centre`
returns None. A lidar alone cannot always tell a bigger robot's corner from a smaller one: the
detector's class label and the handshake's checks carry the rest.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import ndimage
from scipy.optimize import least_squares

from fleetloc.factors.dmls.ros import LETHAL, CostmapLike, cell_centres, check_costmap
from fleetloc.factors.errors import ValidationError

#: Weight of the weak pull of the centre towards the silhouette's mid-bearing ray (per metre of
#: lateral offset, against residuals in metres): it decides only where the outline alone cannot,
#: e.g. one face seen squarely, which a longer face of the footprint could slide along.
LATERAL_WEIGHT = 0.3
#: Fewer lethal cells than this do not place a robot (a robot of >= 0.25 m seen within 4 m by a
#: 1-degree lidar marks at least 3 cells of 0.05 m; single cells are grazing returns or noise).
MIN_CELLS = 3
#: Acceptance of a fit: RMS signed distance <= RMS_FACTOR * sigma_c, sigma_c = sqrt(res^2/12 + sigma_r^2)
#: (a cell centre's quantization and the lidar's range noise), and no cell farther than
#: MAX_ABS_CELLS * res + 2 sigma_r from the outline. Measured on simulated scans (80 random poses,
#: 0.45-1.8 m, 0.05 m cells, sigma_r 0.01 m): the true robot's fits have RMS <= 2.35 cm (2.66 cm seen
#: once in the report's scenarios: hence 2 sigma_c = 3.5 cm) and max <= 4.9 cm; a bigger robot's corner
#: can pass too: the lidar alone cannot always tell, the detector's class label does.
RMS_FACTOR = 2.0
MAX_ABS_CELLS = 0.75


@dataclass(frozen=True)
class Footprint:
    """A robot's plan outline: a rectangle length_m (along its x) x width_m, or a circle if `circle`."""

    length_m: float
    width_m: float
    circle: bool = False

    def __post_init__(self) -> None:
        for n in ("length_m", "width_m"):
            v = getattr(self, n)
            if not (math.isfinite(v) and v > 0):
                raise ValidationError(f"Footprint.{n}", v, "must be finite and > 0")

    @property
    def diagonal_m(self) -> float:
        return self.length_m if self.circle else math.hypot(self.length_m, self.width_m)

    def sdf(self, q: np.ndarray) -> np.ndarray:
        """Signed distance [m] of (N, 2) points in the footprint's own frame to its outline."""
        if self.circle:
            return np.hypot(q[:, 0], q[:, 1]) - 0.5 * self.length_m
        d = np.abs(q) - np.array([0.5 * self.length_m, 0.5 * self.width_m])
        outside = np.hypot(np.maximum(d[:, 0], 0.0), np.maximum(d[:, 1], 0.0))
        inside = np.minimum(np.maximum(d[:, 0], d[:, 1]), 0.0)
        return outside + inside


@dataclass(frozen=True)
class Cluster:
    """One connected set of lethal cells: its (row, col) indices and cell-centre body coordinates."""

    label: int
    cells: np.ndarray  # (K, 2) int (i, j)
    points: np.ndarray  # (K, 2) float (x_fwd, y_left) [m]

    @property
    def extent_m(self) -> float:
        """Largest distance between two of its cell centres."""
        return _extent(self.points)


def lethal_clusters(costmap: CostmapLike, merge_gap_cells: int = 0) -> list[Cluster]:
    """Clusters of lethal cells (cost 100), largest first: 8-connected after bridging gaps of up to
    `merge_gap_cells` free cells (a binary dilation by merge_gap_cells // 2 before labelling; the
    clusters hold only the lethal cells). A lidar's beams spread apart where they graze a face, so one
    robot's returns can come in pieces a cell or two apart; bridging them can also join two robots
    standing close, so the default is plain 8-connectivity and the callers join fragments whose fitted
    centres coincide (factors.dmls.locate)."""
    cost = check_costmap(costmap)
    lethal = cost >= LETHAL
    grown = ndimage.binary_dilation(lethal, iterations=merge_gap_cells // 2) if merge_gap_cells >= 2 else lethal
    labels, n = ndimage.label(grown, structure=np.ones((3, 3), dtype=int))
    labels = np.where(lethal, labels, 0)
    x, y = cell_centres(cost.shape[0], float(costmap.resolution_m))
    out = []
    for k in range(1, n + 1):
        ii, jj = np.nonzero(labels == k)
        if len(ii) == 0:
            continue
        out.append(Cluster(k, np.stack([ii, jj], axis=1), np.stack([x[ii, jj], y[ii, jj]], axis=1)))
    out.sort(key=lambda c: -len(c.cells))
    return out


@dataclass(frozen=True)
class CentreFit:
    centre_xy: tuple[float, float]  # body frame [m]
    yaw_rad: float  # the footprint's yaw (ambiguous by its symmetry: only informative)
    rms_m: float  # RMS signed distance of the cells to the fitted outline


def fit_centre(points: np.ndarray, footprint: Footprint, resolution_m: float,
               sensor_xy: tuple[float, float] = (0.0, 0.0), max_rms_m: float | None = None,
               min_cells: int = MIN_CELLS, sigma_range_m: float = 0.01) -> CentreFit | None:
    """The footprint's centre that best explains the cluster's cells (module docstring), or None."""
    p = np.asarray(points, dtype=float).reshape(-1, 2)
    if len(p) < min_cells:
        return None
    if len(p) > 1 and _extent(p) > footprint.diagonal_m + resolution_m:
        return None
    s = np.asarray(sensor_xy, dtype=float)
    rel = p - s
    rng = np.hypot(rel[:, 0], rel[:, 1])
    bearings = np.arctan2(rel[:, 1], rel[:, 0])
    ref = bearings[np.argmin(rng)]
    db = np.angle(np.exp(1j * (bearings - ref)))
    mid = ref + 0.5 * (db.min() + db.max())
    u = np.array([math.cos(mid), math.sin(mid)])
    depth0 = 0.25 * (footprint.length_m + footprint.width_m)
    c0 = s + u * (float(rng.mean()) + depth0)
    sigma_c = math.sqrt(resolution_m ** 2 / 12.0 + sigma_range_m ** 2)
    tol = max_rms_m if max_rms_m is not None else RMS_FACTOR * sigma_c
    max_abs = MAX_ABS_CELLS * resolution_m + 2.0 * sigma_range_m
    best: CentreFit | None = None
    yaws = (0.0,) if footprint.circle else (0.0, math.pi / 4, math.pi / 2, 3 * math.pi / 4)
    for yaw0 in yaws:
        def residual(v: np.ndarray) -> np.ndarray:
            c, sn = math.cos(v[2]), math.sin(v[2])
            q = (p - v[:2]) @ np.array([[c, -sn], [sn, c]])
            lateral = (v[0] - s[0]) * -u[1] + (v[1] - s[1]) * u[0]
            return np.append(footprint.sdf(q), LATERAL_WEIGHT * lateral)

        sol = least_squares(residual, np.array([c0[0], c0[1], yaw0]), loss="soft_l1", f_scale=resolution_m,
                            x_scale=np.array([resolution_m, resolution_m, 0.1]))
        centre = sol.x[:2]
        if np.hypot(*(centre - s)) <= rng.mean():
            continue
        res = residual(sol.x)[:-1]
        rms = float(np.sqrt(np.mean(res ** 2)))
        if max_rms_m is None and float(np.abs(res).max()) > max_abs:
            continue
        if best is None or rms < best.rms_m:
            best = CentreFit((float(centre[0]), float(centre[1])), float(sol.x[2]), rms)
    if best is None or best.rms_m > tol:
        return None
    return best


def _extent(p: np.ndarray) -> float:
    if len(p) < 2:
        return 0.0
    d = p[:, None, :] - p[None, :, :]
    return float(np.sqrt((d ** 2).sum(-1)).max())
