"""The self-calibration problem: what the observations alone give (no truth), as arrays.

A problem is each robot's odometry as piecewise-constant body twists, the exteroceptive
measurements (range-bearing or range) with who observed what and when, the known landmark map
(landmarks mode only), the reference robot whose start the graph is given (relative mode), and the
calibration parameters with their nominal values. `tools.calibration.sources` builds one from
an MRCLAM directory, a TIERS .pyfg file or a simulated team; `tools.calibration.solver` solves it.

Parameter names: "<robot>.<name>" for odometry terms, "<group>.<name>" for a measurement group
(MRCLAM: "<observer>/<kind>", TIERS: the pair "A-B"), "latency_s" for the camera latency.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

#: odometry models: "twist" (MRCLAM, sim: forward, turn, turn_bias_radps on the commanded twist) and
#: "mount" (TIERS: scale_forward, scale_turn and the mocap body's lever arm mount_x/mount_y)
ODOMETRY_MODELS = ("twist", "mount")
ODOMETRY_TERMS = {"twist": ("forward", "turn", "turn_bias_radps"),
                  "mount": ("scale_forward", "scale_turn", "mount_x_m", "mount_y_m")}
#: a measurement group's terms: bearing residual = c0 + c1 b + c2 b^2 + c3 b^3 (b the measured
#: bearing), measured range = range_bias + r (range_a cos b' + range_b sin b') for a depth camera
#: (b' the corrected bearing), range_bias + range_a r otherwise
GROUP_TERMS = ("bearing_c0", "bearing_c1", "bearing_c2", "bearing_c3", "range_bias", "range_a", "range_b")


@dataclass(frozen=True)
class OdometryStream:
    """One robot's odometry: row k's raw body twist (v_x [m/s], v_y [m/s], omega [rad/s]) holds over
    [stamps_ns[k], stamps_ns[k+1]]; `moving` is the share of the row the robot was commanded to move
    (the turn-rate bias acts only then; 1 where there is no such notion)."""

    robot: str
    stamps_ns: np.ndarray
    twist: np.ndarray
    moving: np.ndarray
    #: MRCLAM: the commanded (v, w) of every row (the last included) and whether the actuator is at
    #: rest at the first one; `rows(lag)` passes them through the actuator lag (datasets.actuator)
    command: np.ndarray | None = None
    at_rest: bool = False
    _cache: dict = field(default_factory=dict, compare=False, repr=False)

    @property
    def dt_s(self) -> np.ndarray:
        return np.diff(self.stamps_ns).astype(float) * 1e-9

    def rows(self, lag_s: float) -> tuple[np.ndarray, np.ndarray]:
        """(twist (N, 3), moving (N,)) of the rows behind a first-order actuator lag of lag_s [s]
        (the lag is linear, so calibrating after it equals calibrating the commands before it)."""
        if self.command is None or lag_s <= 0:
            return self.twist, self.moving
        key = round(float(lag_s), 9)
        if key not in self._cache:
            from fleetloc.tools.calibration.lag import lagged_rows_fast

            y0 = np.zeros(2) if self.at_rest else None
            vw = lagged_rows_fast(self.stamps_ns, self.command, lag_s, y0)
            mv = (self.command[:, 0] != 0) | (self.command[:, 1] != 0)
            m = lagged_rows_fast(self.stamps_ns, np.c_[mv, mv].astype(float), lag_s, y0)[:, 0]
            if len(self._cache) > 8:
                self._cache.clear()
            self._cache[key] = (np.c_[vw[:-1, 0], np.zeros(len(vw) - 1), vw[:-1, 1]], np.clip(m[:-1], 0.0, 1.0))
        return self._cache[key]


@dataclass(frozen=True)
class Measurements:
    """M measurements: observer robot index, target robot index (-1: a landmark at landmark_xy),
    kind 0 robot / 1 landmark, the logged stamp [ns], range [m], bearing [rad] (NaN: a range-only
    sensor), group index (whose sensor model applies) and a target code (one per distinct target,
    for the time correlation of one observer's residuals of one target)."""

    observer: np.ndarray
    target: np.ndarray
    landmark_xy: np.ndarray
    kind: np.ndarray
    stamp_ns: np.ndarray
    range_m: np.ndarray
    bearing_rad: np.ndarray
    group: np.ndarray
    target_code: np.ndarray

    def __len__(self) -> int:
        return len(self.stamp_ns)

    def subset(self, keep: np.ndarray) -> "Measurements":
        return Measurements(*(getattr(self, f)[keep] for f in self.__dataclass_fields__))  # type: ignore[arg-type]

    @property
    def has_bearing(self) -> bool:
        return bool(np.isfinite(self.bearing_rad).any())


@dataclass(frozen=True)
class Param:
    """One calibration parameter: its nominal value (kept when the data do not determine it), the sd
    of the weak prior that keeps an unobserved one at nominal, and whether it is estimated at all
    (False: held at nominal, with the reason in `why_fixed`)."""

    name: str
    nominal: float
    prior_sigma: float
    free: bool = True
    why_fixed: str = ""


@dataclass(frozen=True)
class Problem:
    """Everything the calibration uses (module docstring). `reference_pose`: the start pose of
    `reference_robot` the graph is given (relative mode: the origin; a rigid motion of the whole
    problem changes no calibration parameter), None when the landmarks fix the frame.
    `depth_range[g]`: whether group g's range is a depth along an optical axis (MRCLAM's cameras).
    `scale_gauge`: the range-scale terms whose mean is held at nominal (relative mode with range
    scales free: there a similarity scaling of the team, the odometry distance scales and every
    range scale together changes no measurement, so the data cannot fix it)."""

    source: str
    mode: str
    robots: tuple[str, ...]
    odometry: tuple[OdometryStream, ...]
    odometry_model: str
    measurements: Measurements
    groups: tuple[str, ...]
    group_kind: tuple[str, ...]
    depth_range: tuple[bool, ...]
    params: tuple[Param, ...]
    reference_robot: str | None
    reference_pose: tuple[float, float, float] | None
    landmarks: dict[str, tuple[float, float]] = field(default_factory=dict)
    scale_gauge: tuple[str, ...] = ()
    info: dict = field(default_factory=dict)

    def index(self) -> dict[str, int]:
        return {p.name: i for i, p in enumerate(self.params)}

    @property
    def start_ns(self) -> int:
        return min(int(o.stamps_ns[0]) for o in self.odometry)

    @property
    def end_ns(self) -> int:
        return max(int(o.stamps_ns[-1]) for o in self.odometry)


def group_params(group: str, depth: bool, has_bearing: bool, free_terms: tuple[str, ...],
                 gauge_scale: bool = False) -> list[Param]:
    """The parameters of one measurement group, free where named in `free_terms`."""
    nominal = {"bearing_c0": 0.0, "bearing_c1": 0.0, "bearing_c2": 0.0, "bearing_c3": 0.0,
               "range_bias": 0.0, "range_a": 1.0, "range_b": 0.0}
    prior = {"bearing_c0": 0.2, "bearing_c1": 0.3, "bearing_c2": 0.5, "bearing_c3": 1.0,
             "range_bias": 0.5, "range_a": 0.3, "range_b": 0.3}
    out = []
    for term in GROUP_TERMS:
        free = term in free_terms
        why = ""
        if term.startswith("bearing") and not has_bearing:
            free, why = False, "range-only sensor"
        if term == "range_b" and not depth:
            free, why = False, "Euclidean range: no optical axis"
        out.append(Param(f"{group}.{term}", nominal[term], prior[term], free, why if not free else ""))
    return out
