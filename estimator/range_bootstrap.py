"""Frame alignment from ranges alone: merging an unlinked robot that only measures distances (UWB).

A range places no point (estimator.bootstrap needs point correspondences), but many of them fix the
frame: the island robot, at positions p_k in its own odometry frame, measured ranges r_k to points
q_k known in the reference frame (a linked robot's position at the stamp, or a landmark). The
alignment ref_T_odom = (R(theta), t) must satisfy |R p_k + t - q_k| = r_k for every k.

Solve. The positions are taken about their centroid c (p'_k = p_k - c), so that the translation
solved for, t' = t + R c, is where the island's centroid lies in the reference frame and its
uncertainty is the island's own, not the heading's lever arm to a far-away odometry origin; the
points q_k are taken about theirs (d) too, so that coordinates far from the origin lose no digits
in r^2 below. For a fixed theta, with u_k = R p'_k - (q_k - d),

    r_k^2 = |t'|^2 + 2 u_k^T t' + |u_k|^2,

linear in (t', s = |t'|^2) when s is left free (the usual linearised trilateration): one 3-unknown
least squares per theta (normal equations, over at most PROFILE_RANGES of the ranges). Over a grid
of theta (every GRID_DEG degrees) each such t' is refined by Gauss-Newton on the truncated cost
C(theta) = sum_k min(e_k^2, inlier_m^2), e_k = |t' + u_k| - r_k; the lowest local minima of the
profile C(theta) are then refined by Gauss-Newton on (x, y, theta) over their inliers
(|e_k| < inlier_m), and the lowest refined one is the frame.

Accept. A frame is accepted only when the ranges determine it:
- at least `min_ranges` ranges and `min_inlier_fraction` of them inliers;
- its covariance s^2 (J^T J)^-1 gives the centroid's position an sd of at most `max_position_sd_m`
  and the heading at most `max_heading_sd_rad`: one observer standing still leaves the rotation
  about it free, and J^T J singular (this is what refuses it). The scale s is the larger of the
  inliers' RMS residual (corrected for the 3 fitted parameters, sqrt(n / (n - 3))) and the ranges'
  own median sigma: the fit can look tighter than the ranges are (on TIERS the residual RMS at
  acceptance was 0.02-0.04 m against sigmas of 0.05-0.10 m, and the frames were 2 sd off);
- no other local minimum of C(theta) more than AMBIGUOUS_DEG away is nearly as good: its cost must
  exceed the best's by at least `min_alternative_delta` s^2 (a likelihood-ratio margin, 4 sigma by
  default). Ranges are blind to a reflection, and a nearly collinear geometry leaves a second,
  mirror-like frame that is locally well determined.
Held ranges. At most `max_ranges` are held, so a solve's cost stays bounded; beyond that the one
dropped is the oldest of the most crowded (p_odom, q_ref) cell of `cell_m` (RangeAligner.add), not the
oldest overall: the heading is fixed by the baseline the island drove, and a window of the latest
ranges forgets it (UWB's ~35 ranges/s fill 200 in 6 s).
Misassociated ranges are outliers of the truncated cost; the inlier fraction keeps a wrong frame
that explains only some of them out. With few ranges a wrong frame can still fit all of them (one
outlier among 15 ranges on a simulated team did): the graph therefore takes a frame only when two
consecutive solves agree (try_solve), and waits for more ranges than a point alignment needs.
numpy has what this needs (batched normal equations and solves); no library offers range-only
alignment of a rigid frame, so it is written here.
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from fleetloc.estimator.bootstrap import Xyt, apply

#: theta grid step of the profile [deg]
GRID_DEG = 2.0
#: a local minimum of the profile at least this far from the best [deg] is an alternative frame
AMBIGUOUS_DEG = 10.0
#: Gauss-Newton iterations on t' per theta (the profile), then on the full frame
PROFILE_ITERATIONS = 4
GN_ITERATIONS = 6
#: ranges the profile uses at most (evenly spaced over those held; the refinements use all)
PROFILE_RANGES = 60
#: profile minima refined beside the lowest
MAX_ALTERNATIVES = 4


@dataclass(frozen=True)
class RangeEvidence:
    """One range between the island robot and a point known in the reference frame: q_ref [m] (the
    other end, reference frame), p_odom [m] (the island robot, its odometry frame), range_m [m] and
    its sd sigma_m [m]."""

    q_ref: np.ndarray
    p_odom: np.ndarray
    range_m: float
    sigma_m: float


@dataclass
class RangeAligner:
    """Collects RangeEvidence of one island and solves for ref_T_odom (module docstring)."""

    min_ranges: int = 15  # ranges before a first solve, and inliers a frame needs at least
    min_inlier_fraction: float = 0.6  # of the ranges held
    inlier_m: float = 0.25  # |residual| of an inlier [m]; also the truncation of the cost
    max_position_sd_m: float = 0.1  # of the island's centroid, per axis [m]
    max_heading_sd_rad: float = math.radians(3.0)
    min_alternative_delta: float = 16.0  # cost margin of the best over another minimum [s^2 units]
    max_ranges: int = 200  # held at most; beyond it the most redundant one goes (`add`)
    #: cell size of the geometry the thinning compares [m]: two ranges whose both ends are within it
    #: of each other's say nearly the same thing (the ranges' sigmas are 0.05-0.3 m)
    cell_m: float = 0.1
    #: a solve costs a few ms: `due` asks for one every this many ranges
    solve_every: int = 5
    evidence: list[RangeEvidence] = field(default_factory=list)  # held, in arrival order
    added: int = 0  # ranges added since the last clear (held or thinned out)
    _last: Xyt | None = field(default=None, repr=False)  # the previous due solve's frame (try_solve)
    _cells: dict[tuple[int, int, int, int], list[int]] = field(default_factory=dict, repr=False)
    _order: list[int] = field(default_factory=list, repr=False)  # arrival number of each held range

    def add(self, e: RangeEvidence) -> None:
        """Hold `e`; beyond max_ranges, drop the oldest range of the most crowded geometry cell.

        The heading's sd is about sigma / (L sqrt(n)), L the spread of the island's positions: what
        fixes the rotation is the baseline the robot drove, so the evidence must span its whole path
        (keeping the latest max_ranges only, a robot at UWB's ~35 ranges/s held its last 6 s: 0.23 m
        of a 1.0 x 2.0 m track on TIERS, and its heading sd stayed above the limit). A cell is the
        pair (p_odom, q_ref) quantised to cell_m, (floor(p / cell_m), floor(q / cell_m)); the one
        with the most ranges is where more say least, and among equally crowded cells the one whose
        oldest range is oldest gives way (so a robot whose every range is new geometry keeps its
        latest ones). The cost stays bounded, max_ranges held and O(max_ranges) per add, and until
        max_ranges have come nothing is dropped."""
        key = (math.floor(e.p_odom[0] / self.cell_m), math.floor(e.p_odom[1] / self.cell_m),
               math.floor(e.q_ref[0] / self.cell_m), math.floor(e.q_ref[1] / self.cell_m))
        self.evidence.append(e)
        self._order.append(self.added)
        self._cells.setdefault(key, []).append(self.added)
        self.added += 1
        if len(self.evidence) <= self.max_ranges:
            return
        crowded = max(self._cells, key=lambda k: (len(self._cells[k]), -self._cells[k][0]))
        members = self._cells[crowded]
        gone = members.pop(0)
        if not members:
            del self._cells[crowded]
        i = bisect.bisect_left(self._order, gone)
        del self._order[i], self.evidence[i]

    def due(self) -> bool:
        """A solve is worth trying now: min_ranges have come, then every solve_every-th range."""
        return self.added >= self.min_ranges and (self.added - self.min_ranges) % self.solve_every == 0

    def clear(self) -> None:
        self.evidence.clear()
        self._cells.clear()
        self._order.clear()
        self.added = 0
        self._last = None

    def try_solve(self) -> Xyt | None:
        """What the graph calls after each add: when due, solve, and return the frame only if the
        previous due solve found the same one (the island's centroid within inlier_m / 2, the heading
        within 2 max_heading_sd_rad). A wrong frame that happens to fit a few ranges (a
        misassociation among them, a poor geometry) moves as more come in; the true one stays."""
        if not self.due():
            return None
        found, last = self.solve(), self._last
        self._last = found
        if found is None or last is None:
            return None
        c = np.mean([e.p_odom for e in self.evidence], axis=0)
        moved = np.hypot(*(apply(found, c[None]) - apply(last, c[None]))[0])
        turned = abs(math.remainder(found[2] - last[2], 2 * math.pi))
        return found if moved <= self.inlier_m / 2 and turned <= 2 * self.max_heading_sd_rad else None

    def solve(self) -> Xyt | None:
        """ref_T_odom (x [m], y [m], theta [rad]) once the ranges determine it, else None."""
        n = len(self.evidence)
        if n < max(self.min_ranges, 4):
            return None
        q = np.array([e.q_ref for e in self.evidence], dtype=float)
        p = np.array([e.p_odom for e in self.evidence], dtype=float)
        r = np.array([e.range_m for e in self.evidence], dtype=float)
        c, d = p.mean(axis=0), q.mean(axis=0)
        fit = solve_frame(p - c, q - d, r, self.inlier_m)
        if fit is None or fit.inliers.sum() < max(self.min_ranges, self.min_inlier_fraction * n):
            return None
        m = int(fit.inliers.sum())
        scale = max(fit.rms_m * math.sqrt(m / max(m - 3, 1)), float(np.median([e.sigma_m for e in self.evidence])))
        s2 = scale ** 2
        cov = fit.cov_unit * s2
        if (math.sqrt(max(cov[0, 0], cov[1, 1])) > self.max_position_sd_m
                or math.sqrt(cov[2, 2]) > self.max_heading_sd_rad):
            return None
        if fit.alternative_cost is not None and (fit.alternative_cost - fit.cost) / s2 < self.min_alternative_delta:
            return None
        tx, ty, th = fit.frame  # maps p - c onto q - d: the odometry origin goes to t' + d - R c
        origin = apply((tx + d[0], ty + d[1], th), -c[None])[0]
        return float(origin[0]), float(origin[1]), th


def _rotate(theta: np.ndarray, p: np.ndarray) -> np.ndarray:
    """(m, n, 2): the points p (n, 2) rotated by each angle of theta (m,)."""
    ct, st = np.cos(theta)[:, None], np.sin(theta)[:, None]
    return np.stack([ct * p[:, 0] - st * p[:, 1], st * p[:, 0] + ct * p[:, 1]], axis=-1)


def _profile(p: np.ndarray, q: np.ndarray, r: np.ndarray, theta: np.ndarray,
             inlier_m: float) -> tuple[np.ndarray, np.ndarray]:
    """(t' (m, 2), truncated cost (m,)) of the best translation at each theta (module docstring)."""
    u = _rotate(theta, p) - q  # (m, n, 2)
    a = np.concatenate([2.0 * u, np.ones(u.shape[:2] + (1,))], axis=-1)  # (m, n, 3)
    b = r ** 2 - np.einsum("mni,mni->mn", u, u)
    ata = np.einsum("mni,mnj->mij", a, a) + 1e-9 * np.eye(3)
    t = np.linalg.solve(ata, np.einsum("mni,mn->mi", a, b)[..., None])[:, :2, 0]
    for _ in range(PROFILE_ITERATIONS):
        d = t[:, None, :] + u
        dist = np.maximum(np.linalg.norm(d, axis=-1), 1e-9)
        e = dist - r
        w = (np.abs(e) < inlier_m).astype(float)
        j = d / dist[..., None]  # de/dt'
        wj = w[..., None] * j
        h = np.einsum("mni,mnj->mij", wj, j) + 1e-9 * np.eye(2)
        g = np.einsum("mni,mn->mi", wj, e)
        t = t - np.linalg.solve(h, g[..., None])[..., 0]
    e = np.linalg.norm(t[:, None, :] + u, axis=-1) - r
    return t, np.minimum(e ** 2, inlier_m ** 2).sum(axis=1)


def _residuals(p: np.ndarray, q: np.ndarray, r: np.ndarray, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(e (n,), J (n, 3)): e_k = |R p_k + t - q_k| - r_k at the frame x = (t, theta), and de/dx."""
    ct, st = math.cos(x[2]), math.sin(x[2])
    rp = np.stack([ct * p[:, 0] - st * p[:, 1], st * p[:, 0] + ct * p[:, 1]], axis=-1)
    d = rp + x[:2] - q
    dist = np.maximum(np.linalg.norm(d, axis=1), 1e-9)
    unit = d / dist[:, None]
    # d(R p)/dtheta = (-(R p)_y, (R p)_x)
    return dist - r, np.column_stack([unit, unit[:, 0] * -rp[:, 1] + unit[:, 1] * rp[:, 0]])


def _refine(p: np.ndarray, q: np.ndarray, r: np.ndarray, x: np.ndarray,
            inlier_m: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Gauss-Newton on (x, y, theta) over the inliers: (frame, its residuals e (n,), J^T J (3, 3) of
    its inliers), all at the final frame."""
    for _ in range(GN_ITERATIONS):
        e, j = _residuals(p, q, r, x)
        w = np.abs(e) < inlier_m
        x = x - np.linalg.lstsq(j[w].T @ j[w], j[w].T @ e[w], rcond=None)[0]
    e, j = _residuals(p, q, r, x)
    w = np.abs(e) < inlier_m
    return x, e, j[w].T @ j[w]


class FrameFit(NamedTuple):
    """solve_frame's answer: frame (x, y, theta) mapping the points onto their ranges; cost, its
    truncated cost; alternative_cost, the lowest other minimum's (None: none); inliers (n,) mask;
    cov_unit, (J^T J)^-1 at unit residual scale (inf where singular); rms_m, the inliers' RMS [m]."""

    frame: Xyt
    cost: float
    alternative_cost: float | None
    inliers: np.ndarray
    cov_unit: np.ndarray
    rms_m: float


def solve_frame(p: np.ndarray, q: np.ndarray, r: np.ndarray, inlier_m: float) -> FrameFit | None:
    """The best frame mapping the points p (n, 2) to ranges r from q (n, 2) (module docstring), or
    None if no range is an inlier at any theta."""
    theta = np.radians(np.arange(-180.0, 180.0, GRID_DEG))
    sub = np.unique(np.linspace(0, len(r) - 1, min(len(r), PROFILE_RANGES)).round().astype(int))
    t, profile = _profile(p[sub], q[sub], r[sub], theta, inlier_m)
    # the lowest local minima of the circular profile, each refined (a grid point's cost can exceed
    # its minimum's by much: 1 deg at a 3 m lever arm is 5 cm a range); the lowest refined one wins
    local = np.flatnonzero((profile <= np.roll(profile, 1)) & (profile <= np.roll(profile, -1)))
    found: list[tuple[float, np.ndarray, np.ndarray, np.ndarray]] = []
    for i in local[np.argsort(profile[local])][:MAX_ALTERNATIVES + 1]:
        x, e, jtj = _refine(p, q, r, np.array([t[i, 0], t[i, 1], theta[i]]), inlier_m)
        x[2] = math.remainder(x[2], 2 * math.pi)
        found.append((float(np.minimum(e ** 2, inlier_m ** 2).sum()), x, e, jtj))
    found.sort(key=lambda f: f[0])
    cost, x, e, jtj = found[0]
    inliers = np.abs(e) < inlier_m
    if not inliers.any():
        return None
    away = [c for c, xa, _, _ in found[1:] if abs(math.remainder(xa[2] - x[2], 2 * math.pi)) > math.radians(AMBIGUOUS_DEG)]
    try:
        cov = np.linalg.inv(jtj) if np.linalg.cond(jtj) < 1e12 else np.full((3, 3), np.inf)
    except np.linalg.LinAlgError:
        cov = np.full((3, 3), np.inf)
    return FrameFit((float(x[0]), float(x[1]), float(x[2])), cost, min(away) if away else None, inliers, cov,
                    float(np.sqrt(np.mean(e[inliers] ** 2))))
