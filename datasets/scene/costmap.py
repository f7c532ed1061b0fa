"""Robot-centric, robot-aligned local costmap from lidar returns (cost 100 = lethal, as in DMLS).

Drawn like a map seen from above with the robot facing UP: row 0 is the farthest FORWARD row, rows
grow backwards; column 0 is the robot's far LEFT, columns grow to the RIGHT. With n cells a side and
resolution res, cell (i, j) covers body x_fwd in ((n/2 - i - 1) res, (n/2 - i) res] and y_left in
((n/2 - j - 1) res, (n/2 - j) res]; its centre is x_fwd = (n/2 - i - 0.5) res, y_left = (n/2 - j - 0.5) res.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from fleetloc.datasets.scene.lidar import lidar_scan
from fleetloc.datasets.scene.world import World
from fleetloc.factors.errors import ValidationError

LETHAL = 100
FREE = 0


@dataclass(frozen=True, eq=False)
class Costmap:
    """(n, n) uint8 costs (0 free, 100 lethal) at `resolution_m` metres per cell; see the module doc."""

    cost: np.ndarray
    resolution_m: float = 0.05

    def __post_init__(self) -> None:
        c = self.cost
        if not isinstance(c, np.ndarray) or c.ndim != 2 or c.shape[0] != c.shape[1] or c.shape[0] < 1:
            raise ValidationError("Costmap.cost", getattr(c, "shape", None), "must be a square (n, n) array")
        if c.dtype != np.uint8:
            raise ValidationError("Costmap.cost", c.dtype, "must be uint8")
        if not (math.isfinite(self.resolution_m) and self.resolution_m > 0):
            raise ValidationError("Costmap.resolution_m", self.resolution_m, "must be finite and > 0")

    @property
    def n(self) -> int:
        return int(self.cost.shape[0])

    @property
    def size_m(self) -> float:
        return self.n * self.resolution_m

    def cell_to_body(self, i: Any, j: Any) -> tuple[Any, Any]:
        """Centre (x_fwd, y_left) in metres of cell (i, j) (scalars or arrays)."""
        h = self.n / 2.0
        return (h - np.asarray(i) - 0.5) * self.resolution_m, (h - np.asarray(j) - 0.5) * self.resolution_m

    def in_window(self, x_fwd: Any, y_left: Any) -> Any:
        """Whether body points fall inside the map (half-open cells as in the module doc)."""
        i, j = self._cells(x_fwd, y_left)
        return (i >= 0) & (i < self.n) & (j >= 0) & (j < self.n)

    def _cells(self, x_fwd: Any, y_left: Any) -> tuple[np.ndarray, np.ndarray]:
        h = self.n / 2.0
        i = np.ceil(h - np.asarray(x_fwd, float) / self.resolution_m - 1.0)
        j = np.ceil(h - np.asarray(y_left, float) / self.resolution_m - 1.0)
        return i.astype(np.int64), j.astype(np.int64)

    def body_to_cell(self, x_fwd: Any, y_left: Any) -> tuple[Any, Any]:
        """The cell (i, j) holding body point (x_fwd, y_left) (ints for scalars, int arrays for
        arrays); ValidationError if a point is outside the window."""
        i, j = self._cells(x_fwd, y_left)
        inside = (i >= 0) & (i < self.n) & (j >= 0) & (j < self.n)
        if not np.all(inside):
            raise ValidationError("body point", (x_fwd, y_left), f"outside the {self.size_m:g} m costmap window")
        if i.ndim == 0:
            return int(i), int(j)
        return i, j

    def lethal_cells(self) -> np.ndarray:
        """(M, 2) int (i, j) of the lethal cells, row-major order."""
        return np.argwhere(self.cost >= LETHAL)

    def lethal_points_body(self) -> np.ndarray:
        """(M, 2) body (x_fwd, y_left) centres of the lethal cells."""
        ij = self.lethal_cells()
        x, y = self.cell_to_body(ij[:, 0], ij[:, 1])
        return np.stack([x, y], axis=1)


def local_costmap(ranges_m: np.ndarray, angles_rad: np.ndarray, *, size_m: float = 2.0,
                  resolution_m: float = 0.05) -> Costmap:
    """Lethal (100) at every finite lidar return (x = r cos a, y = r sin a in the body frame) inside
    the size_m x size_m window; everything else free (0)."""
    if not (math.isfinite(resolution_m) and resolution_m > 0):
        raise ValidationError("resolution_m", resolution_m, "must be finite and > 0")
    n = int(round(size_m / resolution_m))
    if n < 1 or abs(n * resolution_m - size_m) > 1e-6 * max(size_m, 1.0):
        raise ValidationError("size_m", size_m, f"must be a positive multiple of resolution_m={resolution_m}")
    r = np.asarray(ranges_m, float).ravel()
    a = np.asarray(angles_rad, float).ravel()
    if r.shape != a.shape:
        raise ValidationError("ranges_m", r.shape, f"must match angles_rad {a.shape}")
    cm = Costmap(np.zeros((n, n), np.uint8), resolution_m)
    ok = np.isfinite(r) & np.isfinite(a)
    x, y = r[ok] * np.cos(a[ok]), r[ok] * np.sin(a[ok])
    inside = cm.in_window(x, y)
    i, j = cm.body_to_cell(x[inside], y[inside])
    cm.cost[i, j] = LETHAL
    return cm


def costmap_at(world: World, xyt: Sequence[float], *, size_m: float = 2.0, resolution_m: float = 0.05,
               lidar_kwargs: Mapping[str, Any] | None = None, rng: np.random.Generator | None = None,
               exclude_prefix: str | None = None) -> Costmap:
    """The local costmap of a robot at xyt from its own lidar_scan (noise from `rng`, see lidar)."""
    kwargs = dict(lidar_kwargs or {})
    angles, ranges = lidar_scan(world, xyt, exclude_prefix=exclude_prefix, rng=rng, **kwargs)
    return local_costmap(ranges, angles, size_m=size_m, resolution_m=resolution_m)
