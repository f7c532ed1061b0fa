"""The noise sigmas the calibration solve weights its residuals by, per variance component.

Odometry over a segment of T seconds that turns A = int |omega| dt radians has the tangent residual
covariance diag(s_v^2 T, s_vy^2 T, s_w^2 T + s_t^2 A) (datasets.mrclam_noise.NoiseParams.odometry_psd_3x3
integrated; TIERS: s_t = 0), one set per odometry pool (MRCLAM: every robot pooled, as NoiseParams has
one density; TIERS: per robot). A measurement group g has (s_bearing [rad], s_range [m]).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

ODOMETRY_COMPONENTS = ("v", "vy", "w", "turn")


@dataclass(frozen=True)
class Sigmas:
    """odometry[pool] = (s_v [m/s sqrt(s)], s_vy, s_w [rad/s sqrt(s)], s_turn [rad/sqrt(rad)]);
    robot_pool[k]: the pool of robot k; bearing[g] [rad], range[g] [m] per measurement group."""

    odometry: tuple[tuple[float, float, float, float], ...]
    robot_pool: tuple[int, ...]
    bearing: tuple[float, ...]
    range: tuple[float, ...]
    #: per group, the factor the solve weighs its range rows by on top of `range`: the time-correlation
    #: inflation (TIERS' dense, correlated UWB ranges would otherwise bend the trajectory to follow
    #: their slow errors, and the variance components would then blame the odometry); () = none
    range_inflation: tuple[float, ...] = ()

    def odometry_var(self, robot: int, dt_s: np.ndarray, turned_rad: np.ndarray) -> np.ndarray:
        """(n, 3) variances of robot `robot`'s segment residuals (module docstring)."""
        sv, svy, sw, st = self.odometry[self.robot_pool[robot]]
        return np.c_[sv ** 2 * dt_s, svy ** 2 * dt_s, sw ** 2 * dt_s + st ** 2 * turned_rad]

    def scaled_groups(self, bearing: np.ndarray, range_: np.ndarray) -> "Sigmas":
        return replace(self, bearing=tuple(float(x) for x in bearing), range=tuple(float(x) for x in range_))
