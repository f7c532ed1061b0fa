"""TIERS multi-robot UWB dataset (PyFactorGraph text, `datasets.pyfg`) as a fleetloc replay source:
four robots A..D with mocap truth, odometry and UWB ranges to each other and to a fixed node L0.

    data = load_tiers("../shared/data/tiers_uwb_pyfg/tiers.pyfg", "relative")

What the file holds (PyFactorGraph's `parsing/parse_tiers_data.py`, checked on the data): vertex
k+1 of a robot is the mocap sample *nearest in time* to odometry message k; EDGE_SE2 k -> k+1 is
odom_{k-1}^-1 odom_k, stamped with message k's time. So the edge stamps are the odometry's own
clock (20 Hz, +-2 ms); a vertex stamp is up to half a mocap period (16 ms) off it, and up to 0.27 s
where the mocap dropped frames (two messages then share one frame: the vertices repeat a stamp).

Odometry: one Odometry (delta_xyt, delta_cov_3x3) per EDGE_SE2 between consecutive poses.
`clock="edge"` (default, `TiersNoise.clock`): edge k covers [stamp of edge k-1, its stamp], a
robot's first edge [stamp of its pose a, its stamp]; `clock="vertex"`: [stamp of pose a, stamp of
pose b]. Against the truth the edge clock's per-step residual is 2-4x smaller (A's heading 2.1 vs
9.2 mrad). A step of zero (or negative) length on the clock is composed into the next (a robot's
last into the previous): SE(2) composition with the covariances propagated
(factors.odometry.compose), counted in stats["merged_zero_length_steps"]. Each step is calibrated
and given cov = diag(density) dt, dt its length on the odometry's own clock (OdometryNoise).
Ranges: stamped with the EDGE_RANGE's own stamp (the measurement time; the poses it names may be
0.27 s away: fleetloc puts each robot's pose at the exact stamp by its odometry); observer = the
robot of the first name, target = the second (a robot, or the landmark L0; a landmark named first
is swapped to second); bias subtracted, sigma per pair (TiersNoise.range). A range outside either
robot's odometry span is dropped and counted.
Modes: `relative` = odometry + robot-robot ranges; `landmarks` = also the ranges to L0 and one
LandmarkPosition of L0 (sender "map", at start_ns, its VERTEX_XY, sd LANDMARK_SIGMA_M = 1 cm per
axis). In both the graph is given robot A's start only (reference_robot "A"): one fixed node cannot
fix the team's heading (a rotation about L0 is unobservable from ranges to it).
Truth: each robot's VERTEX_SE2 poses, a repeated stamp once, mocap glitches dropped (`clean_truth`:
robot D's rigid body flips for 1-4 frames at a time to a second solution 0.5-0.64 rad and ~7 cm
off, 11 frames; listed in stats["truth_glitches"]). initial_poses = truth at each robot's first odometry stamp.

Noise identification (`identify_noise`; tools/identify_tiers_noise.py writes datasets/noise/tiers.json,
the loader's default), the same model for every method:
* range: residual = range - |p_a(t) - p_b(t)|, the truth linear in (x, y) at the range's stamp
  (skipped in truth gaps > TRUTH_MAX_GAP_S); bias = median, sigma = 1.4826 MAD, per pair and per
  kind (robot-robot / robot-anchor). Per pair is used when a pair's sigma is more than
  PAIR_SIGNIFICANCE standard errors (1.166 sigma / sqrt(n), the MAD's) off its kind's: on TIERS the
  pairs span 0.036-0.052 m (up to 5 standard errors off) while the two kinds agree (0.044, 0.045).
* odometry, per robot: windows of W s (starting every W/2 at step ends): the composed odometry o and
  the truth's relative pose t over the same span, in the window start's body frame.
  Calibration (`mount_fit`, over MOUNT_WINDOW_S windows; complex numbers for the displacements):
  t_xy = k o_xy + (e^{i dtheta} - 1) n, k = s e^{-i yaw}, n = e^{-i yaw} m: the distance scale s and
  the pose (m, yaw) of the mocap body in the odometry's frame; the turn scale from t_dtheta =
  s_t o_dtheta over TURN_WINDOW_S windows (`turn_fit`). A term is applied when it is more than
  SIGNIFICANCE standard errors and MIN_CALIBRATION from identity: on TIERS s = 1.021-1.032 (the
  odometry is 2-3 % short), lever arms 1.6-6.2 cm, yaw -0.016..+0.056 rad (not D's), turn scale
  0.9975 on B only. Calibrated, the 10 s window xy residual falls from 3.3-7.8 cm to 0.8-1.9 cm.
  Density (`density_fit`): on the calibrated odometry, per component the robust variance
  v(W) = (1.4826 MAD(t - o))^2 over WINDOWS_S is fitted as v(W) = q W + c (non-negative weighted
  least squares): q the random-walk density [m^2/s, rad^2/s], c what does not grow with
  W (mocap noise, odometry-mocap timing: 3-5e-6 rad^2 in heading, which dominates v(1 s)).
The file's own odometry covariance (sd 1 cm, 1 cm, 5 mrad per 50 ms step) is 170-3000x the
identified variance; its range variances equal the per-pair rms of the residuals (the CORA
conversion calibrated the ranges and trimmed their outliers: no residual beyond 0.1 m).
"""

from __future__ import annotations

import json
import logging
import math
from collections import Counter
from dataclasses import asdict, dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
from scipy.ndimage import median_filter
from scipy.optimize import nnls

from fleetloc.datasets.mrclam import MAP_SENDER, NS, RowIssue, interpolate_truth
from fleetloc.datasets.pyfg import PyfgGraph, RobotPoses, read_pyfg
from fleetloc.datasets.residuals import MAD_TO_SIGMA, relative_xyt, robust_stats, wrap
from fleetloc.estimator.types import Trajectory
from fleetloc.factors.base import Observation, as_matrix, diag
from fleetloc.factors.landmark_position import LandmarkPosition
from fleetloc.factors.odometry import Odometry, compose
from fleetloc.factors.range import Range

log = logging.getLogger(__name__)

MODES = ("relative", "landmarks")
CLOCKS = ("edge", "vertex")
REFERENCE_ROBOT = "A"
LANDMARK_SIGMA_M = 0.01
DEFAULT_JSON = "tiers.json"
#: mocap glitches (clean_truth): heading [rad] / position [m] this far off the running medians
GLITCH_WINDOW, POSITION_WINDOW, GLITCH_HEADING_RAD, GLITCH_POSITION_M = 41, 9, 0.1, 0.03
TRUTH_MAX_GAP_S = 0.3  # the mocap's longest gaps (0.53 s) are skipped; its usual 33-67 ms are bridged
WINDOWS_S = (1.0, 2.0, 5.0, 10.0)
MOUNT_WINDOW_S, TURN_WINDOW_S = 2.0, 10.0
#: a calibration term is applied when this many standard errors and this large
SIGNIFICANCE = 3.0
MIN_CALIBRATION = {"scale_forward": 0.002, "scale_turn": 0.001, "mount_yaw_rad": 0.001, "mount_xy_m": 0.002}
MIN_DENSITY = 1e-9
PAIR_SIGNIFICANCE = 3.0
MAD_SIGMA_SE = 1.166  # standard error of a 1.4826 MAD sigma of n Gaussian samples: 1.166 sigma / sqrt(n)
ODOMETRY_PERIOD_S = 0.05  # TIERS' odometry is 20 Hz


def pair_key(a: str, b: str) -> str:
    """The unordered pair of two ids, "A-B", "A-L0"."""
    return "-".join(sorted((a, b)))


@dataclass(frozen=True)
class RangeNoise:
    """range_true = range - bias_m + n, n ~ N(0, sigma_m^2)."""

    bias_m: float
    sigma_m: float


@dataclass(frozen=True)
class OdometryNoise:
    """One robot's odometry model: calibration and noise density.

    The mocap body (the truth) sits at M = (mount_xy_m, mount_yaw_rad) in the odometry's body frame,
    so the truth moves by M^-1 D M when the odometry moves by D = (p, theta); with the distance and
    turn scales, a step (dx, dy, dtheta) becomes theta' = scale_turn dtheta and
    p' = R(-yaw) (scale_forward p + (R(theta') - I) m): the step of the mocap body. (Conjugation
    composes: the calibrated steps compose to the calibrated motion over any span.)
    Its covariance over dt seconds is diag(density) dt, density (x [m^2/s], y [m^2/s], theta [rad^2/s]).
    """

    density: tuple[float, float, float]
    scale_forward: float = 1.0
    scale_turn: float = 1.0
    mount_yaw_rad: float = 0.0
    mount_xy_m: tuple[float, float] = (0.0, 0.0)

    def calibrate(self, d: tuple[float, float, float]) -> tuple[float, float, float]:
        th = self.scale_turn * d[2]
        c, s = math.cos(th), math.sin(th)
        mx, my = self.mount_xy_m
        px = self.scale_forward * d[0] + (c - 1) * mx - s * my
        py = self.scale_forward * d[1] + s * mx + (c - 1) * my
        ca, sa = math.cos(self.mount_yaw_rad), math.sin(self.mount_yaw_rad)
        return (ca * px + sa * py, -sa * px + ca * py, th)

    def cov(self, dt_s: float) -> np.ndarray:
        return np.diag(np.asarray(self.density, dtype=float) * dt_s)

    @classmethod
    def from_dict(cls, e: dict) -> "OdometryNoise":
        return cls(tuple(float(x) for x in e["density"]), float(e.get("scale_forward", 1.0)),
                   float(e.get("scale_turn", 1.0)), float(e.get("mount_yaw_rad", 0.0)),
                   tuple(float(x) for x in e.get("mount_xy_m", (0.0, 0.0))))


@dataclass(frozen=True)
class TiersNoise:
    """The noise model every method is given (identified by `identify_noise`, kept in JSON)."""

    odometry: dict[str, OdometryNoise]
    range_per_pair: dict[str, RangeNoise]
    range_per_kind: dict[str, RangeNoise]  # "robot", "landmark": pairs without their own entry
    use_per_pair: bool = True
    clock: str = "edge"

    def range(self, a: str, b: str, kind: str) -> RangeNoise:
        key = pair_key(a, b)
        return self.range_per_pair[key] if self.use_per_pair and key in self.range_per_pair else self.range_per_kind[kind]

    def odometry_for(self, robot: str) -> OdometryNoise:
        """The robot's entry, else the largest density of all, uncalibrated."""
        if robot in self.odometry:
            return self.odometry[robot]
        return OdometryNoise(tuple(np.max([o.density for o in self.odometry.values()], axis=0).tolist()))

    @classmethod
    def from_dict(cls, d: dict) -> "TiersNoise":
        """From the JSON written by tools/identify_tiers_noise.py (its diagnostics are ignored)."""
        def ranges(entries: dict) -> dict[str, RangeNoise]:
            return {k: RangeNoise(float(e["bias_m"]), float(e["sigma_m"])) for k, e in entries.items()}

        odo = {r: OdometryNoise.from_dict(e) for r, e in d["odometry"]["per_robot"].items()}
        noise = cls(odo, ranges(d["range"]["per_pair"]), ranges(d["range"]["per_kind"]),
                    d["range"].get("used") == "per_pair", d.get("clock", "edge"))
        bad = [k for k, o in odo.items() if not all(math.isfinite(q) and q > 0 for q in o.density)]
        bad += [k for k, r in {**noise.range_per_pair, **noise.range_per_kind}.items() if not r.sigma_m > 0]
        if bad or noise.clock not in CLOCKS or not {"robot", "landmark"} <= set(noise.range_per_kind):
            raise ValueError(f"TIERS noise: invalid entries {bad or ''} clock {noise.clock!r} kinds "
                             f"{sorted(noise.range_per_kind)}")
        return noise

    @classmethod
    def load(cls, path: str | Path) -> "TiersNoise":
        try:
            return cls.from_dict(json.loads(Path(path).read_text()))
        except (OSError, KeyError, TypeError, json.JSONDecodeError) as exc:
            raise ValueError(f"{path}: not a TIERS noise JSON ({exc})") from None


def load_default() -> TiersNoise:
    """datasets/noise/tiers.json (identified on tiers.pyfg)."""
    return TiersNoise.from_dict(json.loads((resources.files("fleetloc.datasets") / "noise" / DEFAULT_JSON).read_text()))


@dataclass
class Step:
    """One odometry step: [start_ns, end_ns] on the chosen clock, delta (dx, dy, dtheta), its
    covariance, and its length on the odometry's own clock odom_dt_s [s]."""

    start_ns: int
    end_ns: int
    delta: tuple[float, float, float]
    cov: np.ndarray
    odom_dt_s: float


def clean_truth(poses: RobotPoses, steps: list[Step] | None = None, drop_glitches: bool = True
                ) -> tuple[Trajectory, list[str], int]:
    """(truth, names of the glitches dropped, repeated stamps): one sample per stamp (a repeat is
    the same mocap frame matched to two odometry messages), without the mocap glitches: a sample
    whose heading minus the odometry's integrated heading (`steps`, the robot's odometry: it turns
    to within a few mrad over seconds; 0 without) is more than GLITCH_HEADING_RAD off its running
    median over GLITCH_WINDOW samples (robust while fewer than half of them are flipped: D's
    flips come up to 7 in 14 frames), or, among the rest, whose position is more than
    GLITCH_POSITION_M off the running median of POSITION_WINDOW samples (x and y each)."""
    t, first = np.unique(poses.stamps_ns, return_index=True)
    xyt = poses.xyt[first].copy()
    bad = np.zeros(len(t), dtype=bool)
    if drop_glitches:
        d = np.unwrap(xyt[:, 2]) - odometry_heading(steps or [], t)
        bad = np.abs(d - median_filter(d, size=GLITCH_WINDOW, mode="nearest")) > GLITCH_HEADING_RAD
        ok = np.flatnonzero(~bad)
        med = [median_filter(xyt[ok, j], size=POSITION_WINDOW, mode="nearest") for j in (0, 1)]
        bad[ok[np.hypot(xyt[ok, 0] - med[0], xyt[ok, 1] - med[1]) > GLITCH_POSITION_M]] = True
    return Trajectory(t[~bad], xyt[~bad]), [poses.names[i] for i in first[bad]], len(poses.stamps_ns) - len(t)


def truth_of(graph: PyfgGraph, robot: str) -> tuple[Trajectory, list[str], int]:
    """clean_truth of a robot's poses against its odometry on the odometry's own (edge) clock."""
    return clean_truth(graph.robots[robot], odometry_steps(graph, robot, "edge")[0])


def odometry_heading(steps: list[Step], stamps_ns: np.ndarray) -> np.ndarray:
    """The odometry's integrated heading change since its first step [rad] at stamps (linear within a
    step, held outside the steps); zeros without steps."""
    if not steps:
        return np.zeros(len(stamps_ns))
    bounds = np.array([steps[0].start_ns] + [s.end_ns for s in steps], dtype=np.int64)
    cum = np.r_[0.0, np.cumsum([s.delta[2] for s in steps])]
    return np.interp(stamps_ns.astype(float), bounds.astype(float), cum)


def odometry_steps(graph: PyfgGraph, robot: str, clock: str, noise: OdometryNoise | None = None
                   ) -> tuple[list[Step], Counter[str]]:
    """The robot's EDGE_SE2 rows between consecutive poses as Steps (module docstring), calibrated and
    with covariance by `noise` (None: raw deltas, zero covariance); other edges counted."""
    poses, counts = graph.robots[robot], Counter()
    row = poses.index()
    by_a: dict[int, Any] = {}
    for e in graph.pose_edges:
        if e.a not in row:
            continue
        if e.b not in row or row[e.b] != row[e.a] + 1:
            counts["skipped_non_odometry_edges"] += 1
        elif row[e.a] in by_a:
            counts["skipped_duplicate_odometry_edges"] += 1
        else:
            by_a[row[e.a]] = e
    steps: list[Step] = []
    prev = None
    for ia in sorted(by_a):
        e = by_a[ia]
        prev = prev if prev is not None and row[prev.b] == ia else None  # the edge that ends at this one's pose a
        own_start = prev.stamp_ns if prev is not None else int(poses.stamps_ns[ia])
        start, end = (own_start, e.stamp_ns) if clock == "edge" else (int(poses.stamps_ns[ia]), int(poses.stamps_ns[ia + 1]))
        dt = (e.stamp_ns - own_start) / NS
        if not dt > 0:  # a repeated or backward stamp: the odometry's nominal period
            dt = ODOMETRY_PERIOD_S
            counts["odometry_steps_without_own_interval"] += 1
        delta = e.delta_xyt if noise is None else noise.calibrate(e.delta_xyt)
        steps.append(Step(start, end, delta, np.zeros((3, 3)) if noise is None else noise.cov(dt), dt))
        prev = e
    return steps, counts


def merge_steps(steps: list[Step]) -> tuple[list[Step], int]:
    """Steps without a positive length composed into the next (a trailing run into the previous);
    a step starting before the previous one ends starts at that end. Returns (steps, merged)."""
    out: list[Step] = []
    pending: Step | None = None
    merged = 0
    for s in steps:
        if pending is not None:
            delta, cov = compose(pending.delta, pending.cov, s.delta, s.cov)
            s = Step(pending.start_ns, s.end_ns, delta, cov, pending.odom_dt_s + s.odom_dt_s)
        if out and s.start_ns < out[-1].end_ns:
            s.start_ns = out[-1].end_ns
        if s.end_ns > s.start_ns:
            out.append(s)
            pending = None
        else:
            pending, merged = s, merged + 1
    if pending is not None and out:
        last = out[-1]
        delta, cov = compose(last.delta, last.cov, pending.delta, pending.cov)
        out[-1] = Step(last.start_ns, last.end_ns, delta, cov, last.odom_dt_s + pending.odom_dt_s)
    return out, merged


@dataclass
class TiersDataset:
    """The TIERS file as a fleetloc observation stream with its truth (the fields MrclamDataset has).

    observations: sorted by (stamp_ns, kind rank [map, odometry, range], robot, seq)
    reference_robot: "A" in both modes (module docstring); landmarks: {"L0": (x, y)}
    """

    observations: list[Observation]
    truth: dict[str, Trajectory]
    initial_poses: dict[str, tuple[float, float, float]]
    reference_robot: str | None
    landmarks: dict[str, tuple[float, float]]
    start_ns: int
    end_ns: int
    duration_s: float
    stats: dict[str, Any]
    source: str
    mode: str
    noise: TiersNoise
    issues: list[RowIssue] = field(default_factory=list)
    noise_model: str = "identified (datasets/noise/tiers.json)"

    @property
    def robots(self) -> list[str]:
        return sorted(self.truth)


def range_ends(graph: PyfgGraph, a: str, b: str) -> tuple[str, str, str] | None:
    """(observer robot, target id, target kind) of a range between vertices a and b; a landmark named
    first is swapped to second; None for two poses of one robot or two landmarks."""
    ra, rb = graph.robot_of(a), graph.robot_of(b)
    if ra is None:
        ra, rb, a, b = rb, ra, b, a
    if ra is None or ra == rb:
        return None
    return (ra, rb, "robot") if rb is not None else (ra, b, "landmark")


def load_tiers(path: str | Path, mode: str, noise: TiersNoise | None = None, time_limit_s: float | None = None,
               clock: str | None = None) -> TiersDataset:
    """Load the TIERS .pyfg file in mode "relative" or "landmarks" (module docstring). `noise`: the
    identified model (default datasets/noise/tiers.json); `clock`: "edge" or "vertex" (default the
    noise model's); time_limit_s keeps observations (and truth) stamped <= start + time_limit_s."""
    if mode not in MODES:
        raise ValueError(f"unknown TIERS mode {mode!r}; allowed modes: {', '.join(MODES)}")
    noise = noise or load_default()
    clock = clock or noise.clock
    if clock not in CLOCKS:
        raise ValueError(f"unknown TIERS odometry clock {clock!r}; allowed: {', '.join(CLOCKS)}")
    graph = read_pyfg(path)
    counts: Counter[str] = Counter()
    recs: list[tuple[int, int, str, int, Any, dict]] = []  # (stamp, rank, robot, order, constructor, kwargs)
    spans: dict[str, tuple[int, int]] = {}
    for robot in graph.robots:
        steps, c = odometry_steps(graph, robot, clock, noise.odometry_for(robot))
        counts.update(c)
        steps, merged = merge_steps(steps)
        counts["merged_zero_length_steps"] += merged
        for s in steps:
            recs.append((s.end_ns, 1, robot, len(recs), _odometry, {"start_ns": s.start_ns, "delta_xyt": s.delta, "cov": s.cov}))
        if steps:
            spans[robot] = (steps[0].start_ns, steps[-1].end_ns)
    for e in graph.range_edges:
        ends = range_ends(graph, e.a, e.b)
        if ends is None:
            counts["dropped_ranges_not_robot_to_other"] += 1
            continue
        observer, target, kind = ends
        if kind == "landmark" and mode == "relative":
            counts["skipped_landmark_ranges"] += 1
            continue
        if any(r not in spans or not spans[r][0] <= e.stamp_ns <= spans[r][1] for r in {observer, target} & set(graph.robots)):
            counts["dropped_ranges_outside_odometry"] += 1
            continue
        m = noise.range(observer, target, kind)
        if e.range_m - m.bias_m < 0:
            counts["dropped_negative_corrected_range"] += 1
            continue
        recs.append((e.stamp_ns, 2, observer, len(recs), Range, dict(target=target, target_kind=kind,
                                                                      range_m=e.range_m - m.bias_m, sigma_m=m.sigma_m)))
    if not recs:
        raise ValueError(f"{graph.source}: no odometry or range rows")
    start_ns = min(min(s for s, _ in spans.values()) if spans else math.inf, min(r[0] for r in recs))
    limit_ns = start_ns + round(time_limit_s * NS) if time_limit_s is not None else None
    recs = [r for r in recs if limit_ns is None or r[0] <= limit_ns]
    if mode == "landmarks":
        for lid, xy in graph.landmarks.items():
            recs.append((start_ns, 0, MAP_SENDER, len(recs), LandmarkPosition,
                         dict(landmark=lid, xy_m=xy, cov_2x2=diag(LANDMARK_SIGMA_M, LANDMARK_SIGMA_M))))
    observations = _sequenced(recs, counts)
    if not any(o.KIND != LandmarkPosition.KIND for o in observations):
        raise ValueError(f"{graph.source}: no observations within time_limit_s={time_limit_s}")
    truth, glitches, repeats, initial = {}, {}, {}, {}
    for robot in graph.robots:
        full, glitches[robot], repeats[robot] = truth_of(graph, robot)
        keep = slice(None) if limit_ns is None else full.stamps_ns <= limit_ns
        truth[robot] = Trajectory(full.stamps_ns[keep], full.xyt[keep])
        if robot in spans:
            xyt, ok = interpolate_truth(full, np.array([spans[robot][0]]), round(TRUTH_MAX_GAP_S * NS))
            if ok[0]:
                initial[robot] = tuple(float(v) for v in xyt[0])
            else:
                log.warning("TIERS %s: no truth at its first odometry stamp; no initial pose", robot)
    end_ns = max(o.stamp_ns for o in observations)
    stats: dict[str, Any] = dict(sorted(counts.items()))
    stats.update(observations=len(observations), odometry_clock=clock, malformed_rows=[str(i) for i in graph.issues],
                 truth_glitches={r: g for r, g in glitches.items() if g}, truth_repeated_stamps=repeats)
    return TiersDataset(observations, truth, initial, REFERENCE_ROBOT, dict(graph.landmarks), start_ns, end_ns,
                        (end_ns - start_ns) / NS, stats, graph.source, mode, noise, list(graph.issues))


def _odometry(**kw: Any) -> Odometry:
    """An Odometry observation from a Step's fields (cov as the tuple matrix)."""
    cov = kw.pop("cov")
    return Odometry(delta_xyt=tuple(float(v) for v in kw.pop("delta_xyt")), delta_cov_3x3=as_matrix(cov), **kw)


def _sequenced(recs: list[tuple[int, int, str, int, Any, dict]], counts: Counter[str]) -> list[Observation]:
    """Records sorted by (stamp, rank, robot, order) -> observations with per-robot seq; counted by kind."""
    recs.sort(key=lambda r: r[:4])
    seq: Counter[str] = Counter()
    out: list[Observation] = []
    for stamp, _, robot, _, make, kw in recs:
        obs = make(robot=robot, stamp_ns=stamp, seq=seq[robot], **kw)
        seq[robot] += 1
        out.append(obs)
        counts[obs.KIND + ("_" + kw["target_kind"] if obs.KIND == "range" else "")] += 1
    return out


# ---------------------------------------------------------------- identification (module docstring)

def range_residuals(graph: PyfgGraph, truth: dict[str, Trajectory]) -> dict[str, dict[str, Any]]:
    """pair key -> {"kind", "t": stamps [ns], "res": range - truth distance [m], "var": the file's
    variances [m^2]}, in time order; ranges where a truth has a gap > TRUTH_MAX_GAP_S left out."""
    rows: dict[str, list[tuple[int, float, float]]] = {}
    kinds: dict[str, str] = {}
    gap = round(TRUTH_MAX_GAP_S * NS)
    for e in graph.range_edges:
        ends = range_ends(graph, e.a, e.b)
        if ends is None:
            continue
        observer, target, kind = ends
        pa, ok = interpolate_truth(truth[observer], np.array([e.stamp_ns]), gap)
        if kind == "robot":
            pb, okb = interpolate_truth(truth[target], np.array([e.stamp_ns]), gap)
            ok = ok & okb
        else:
            pb = np.array([graph.landmarks[target] + (0.0,)])
        if ok[0]:
            key = pair_key(observer, target)
            kinds[key] = kind
            rows.setdefault(key, []).append((e.stamp_ns, e.range_m - float(np.hypot(*(pa[0, :2] - pb[0, :2]))), e.variance_m2))
    out = {}
    for key, r in sorted(rows.items()):
        r.sort()
        out[key] = {"kind": kinds[key], "t": np.array([x[0] for x in r], dtype=np.int64),
                    "res": np.array([x[1] for x in r]), "var": np.array([x[2] for x in r])}
    return out


def lag1_correlation(t_ns: np.ndarray, e: np.ndarray, max_dt_s: float = 0.5) -> float:
    """Correlation of consecutive residuals of one pair (at most max_dt_s apart)."""
    k = np.flatnonzero(np.diff(t_ns) <= max_dt_s * NS)
    return float(np.corrcoef(e[k], e[k + 1])[0, 1]) if len(k) > 2 else math.nan


def identify_ranges(graph: PyfgGraph, truth: dict[str, Trajectory]) -> dict[str, Any]:
    """The range report: per pair and per kind n, bias_m (median), sigma_m (1.4826 MAD), the rms
    about the bias, the largest |residual|, the file's sd, the lag-1 correlation of consecutive
    residuals and its AR(1) sigma inflation sqrt((1 + rho) / (1 - rho)) (reported, not applied);
    z of each pair's sigma against its kind's [standard errors] and which is used."""
    res = range_residuals(graph, truth)

    def entry(e: np.ndarray, var: np.ndarray, rho: float) -> dict[str, Any]:
        s = robust_stats(e)
        return {"n": s["n"], "bias_m": s["bias"], "sigma_m": s["sigma"],
                "rms_about_bias_m": float(np.sqrt(np.mean((e - s["bias"]) ** 2))),
                "max_abs_m": float(np.max(np.abs(e - s["bias"]))), "file_sigma_m": float(np.sqrt(np.median(var))),
                "lag1_rho": rho, "ar1_inflation": math.sqrt((1 + rho) / (1 - rho)) if abs(rho) < 1 else math.nan}

    per_pair = {k: entry(d["res"], d["var"], lag1_correlation(d["t"], d["res"] - np.median(d["res"])))
                for k, d in res.items()}
    per_kind = {}
    for kind in ("robot", "landmark"):
        ks = [k for k, d in res.items() if d["kind"] == kind]
        if ks:  # the kind's correlation: the mean of its pairs'
            per_kind[kind] = entry(np.concatenate([res[k]["res"] for k in ks]), np.concatenate([res[k]["var"] for k in ks]),
                                   float(np.mean([per_pair[k]["lag1_rho"] for k in ks])))
    z = {k: (e["sigma_m"] - per_kind[res[k]["kind"]]["sigma_m"]) / (MAD_SIGMA_SE * e["sigma_m"] / math.sqrt(e["n"]))
         for k, e in per_pair.items()}
    used = "per_pair" if any(abs(v) > PAIR_SIGNIFICANCE for v in z.values()) else "per_kind"
    return {"used": used, "per_pair": per_pair, "per_kind": per_kind, "z_pair_vs_kind": z}


def _window_residuals(steps: list[Step], truth: Trajectory, window_s: float) -> dict[str, np.ndarray]:
    """Over windows of >= window_s starting every window_s / 2 at step boundaries: the truth's
    relative pose (t) and the composed odometry's (o), in the window start's body frame, dtheta
    unwrapped along the odometry, and the windows' lengths W [s]; windows without truth skipped."""
    bounds = np.array([steps[0].start_ns] + [s.end_ns for s in steps], dtype=np.int64)
    pose, poses = (0.0, 0.0, 0.0), [(0.0, 0.0, 0.0)]
    zero = np.zeros((3, 3))
    for s in steps:
        pose = compose(pose, zero, s.delta, zero)[0]
        poses.append(pose)
    g = np.array(poses)
    i0 = np.searchsorted(bounds, np.arange(bounds[0], bounds[-1], round(window_s * NS / 2)))
    i1 = np.searchsorted(bounds, bounds[i0] + round(window_s * NS))
    keep = i1 < len(bounds)
    i0, i1 = i0[keep], i1[keep]
    gap = round(TRUTH_MAX_GAP_S * NS)
    ta, oka = interpolate_truth(truth, bounds[i0], gap)
    tb, okb = interpolate_truth(truth, bounds[i1], gap)
    ok = oka & okb
    o = relative_xyt(g[i0[ok]], g[i1[ok]])
    o[:, 2] = g[i1[ok], 2] - g[i0[ok], 2]
    t = relative_xyt(ta[ok], tb[ok])
    t[:, 2] = o[:, 2] + wrap(t[:, 2] - o[:, 2])
    return {"t": t, "o": o, "W": (bounds[i1[ok]] - bounds[i0[ok]]) / NS}


def mount_fit(w: dict[str, np.ndarray]) -> dict[str, Any]:
    """Least squares over windows of the mocap body's motion from the odometry's (OdometryNoise):
    in complex numbers t = k p + (e^{i dtheta} - 1) n, with t, p the truth's and the odometry's
    displacement, k = scale_forward e^{-i yaw}, n = e^{-i yaw} m; standard errors x sqrt(2) (the
    windows overlap by half)."""
    t, o = w["t"], w["o"]
    p, e = o[:, 0] + 1j * o[:, 1], np.exp(1j * o[:, 2]) - 1
    a = np.r_[np.c_[p.real, -p.imag, e.real, -e.imag], np.c_[p.imag, p.real, e.imag, e.real]]
    y = np.r_[t[:, 0], t[:, 1]]
    coef, *_ = np.linalg.lstsq(a, y, rcond=None)
    cov = 2 * np.linalg.inv(a.T @ a) * float(np.sum((y - a @ coef) ** 2)) / max(len(y) - 4, 1)
    k, n = complex(coef[0], coef[1]), complex(coef[2], coef[3])
    yaw = -float(np.angle(k))
    m = np.exp(1j * yaw) * n
    se_k, se_n = math.sqrt(max(cov[0, 0], cov[1, 1])), math.sqrt(max(cov[2, 2], cov[3, 3]))
    return {"n": len(t), "scale_forward": abs(k), "scale_forward_se": se_k, "mount_yaw_rad": yaw,
            "mount_yaw_rad_se": se_k / abs(k), "mount_xy_m": [m.real, m.imag], "mount_xy_m_se": se_n}


def turn_fit(w: dict[str, np.ndarray]) -> dict[str, float]:
    """Least squares over windows of t_dtheta = scale_turn o_dtheta, standard error x sqrt(2); and the
    mean of what it leaves per second (a turn-rate bias would show there; on robots that mostly turn
    one way the two are nearly the same regressor, so the bias is only reported)."""
    o, t = w["o"][:, 2], w["t"][:, 2]
    s = float(np.sum(o * t) / np.sum(o * o))
    r = t - s * o
    return {"n": len(o), "scale_turn": s, "scale_turn_se": math.sqrt(2 * np.sum(r**2) / max(len(o) - 1, 1) / np.sum(o * o)),
            "residual_turn_rate_radps": float(np.sum(r) / np.sum(w["W"]))}


def calibration(fit: dict[str, Any]) -> tuple[OdometryNoise, dict[str, bool]]:
    """The fitted calibration terms that are significant (> SIGNIFICANCE standard errors and larger
    than MIN_CALIBRATION), the others left at identity; and which were applied."""
    dev = {"scale_forward": fit["scale_forward"] - 1, "scale_turn": fit["scale_turn"] - 1,
           "mount_yaw_rad": fit["mount_yaw_rad"], "mount_xy_m": math.hypot(*fit["mount_xy_m"])}
    on = {k: abs(v) > max(SIGNIFICANCE * fit[k + "_se"], MIN_CALIBRATION[k]) for k, v in dev.items()}
    return OdometryNoise((1.0, 1.0, 1.0), fit["scale_forward"] if on["scale_forward"] else 1.0,
                         fit["scale_turn"] if on["scale_turn"] else 1.0,
                         fit["mount_yaw_rad"] if on["mount_yaw_rad"] else 0.0,
                         tuple(fit["mount_xy_m"]) if on["mount_xy_m"] else (0.0, 0.0)), on


def density_fit(table: list[tuple[float, np.ndarray, int]]) -> tuple[np.ndarray, np.ndarray]:
    """(q, c) per component of v(W) = q W + c, q, c >= 0, from rows (W [s], v (3,), n windows): least
    squares in relative error, each row weighted by sqrt(n) (a variance of n samples is good to
    ~sqrt(2 / n) of itself)."""
    ws, v, n = (np.array([row[i] for row in table], dtype=float) for i in range(3))
    q, c = np.zeros(3), np.zeros(3)
    for j in range(3):
        w = np.sqrt(n) / v[:, j]
        (q[j], c[j]), _ = nnls(np.c_[ws, np.ones_like(ws)] * w[:, None], w * v[:, j])
    return q, c


def step_residual_sd(steps: list[Step], truth: Trajectory) -> list[float]:
    """sd of truth-minus-odometry over single steps (x, y [m], wrapped theta [rad]), truth interpolated
    at each step's ends (at the vertex stamps themselves with the vertex clock)."""
    gap = round(TRUTH_MAX_GAP_S * NS)
    a, oka = interpolate_truth(truth, np.array([s.start_ns for s in steps]), gap)
    b, okb = interpolate_truth(truth, np.array([s.end_ns for s in steps]), gap)
    e = relative_xyt(a, b) - np.array([s.delta for s in steps])
    e[:, 2] = wrap(e[:, 2])
    return np.std(e[oka & okb], axis=0).tolist()


def identify_odometry(graph: PyfgGraph, truth: dict[str, Trajectory], robot: str, clock: str
                      ) -> tuple[OdometryNoise, dict]:
    """One robot's calibration and densities (module docstring) with the report of how."""
    raw, _ = odometry_steps(graph, robot, clock)
    fit = {**mount_fit(_window_residuals(raw, truth[robot], MOUNT_WINDOW_S)),
           **turn_fit(_window_residuals(raw, truth[robot], TURN_WINDOW_S))}
    calib, applied = calibration(fit)
    steps = [Step(s.start_ns, s.end_ns, calib.calibrate(s.delta), s.cov, s.odom_dt_s) for s in raw]
    table, windows = [], {}
    for W in WINDOWS_S:
        w = _window_residuals(steps, truth[robot], W)
        e = w["t"] - w["o"]
        var = (MAD_TO_SIGMA * np.median(np.abs(e - np.median(e, axis=0)), axis=0)) ** 2
        table.append((float(np.mean(w["W"])), var, len(e)))  # the windows' mean length (>= W: they end at a step)
        w0 = _window_residuals(raw, truth[robot], W)
        windows[f"{W:g}s"] = {"n": len(e), "var_over_W": (var / np.mean(w["W"])).tolist(),
                              "rms_xy_m": float(np.sqrt(np.mean(e[:, :2] ** 2))),
                              "rms_xy_uncalibrated_m": float(np.sqrt(np.mean((w0["t"][:, :2] - w0["o"][:, :2]) ** 2)))}
    q, c = density_fit(table)
    noise = OdometryNoise(tuple(np.maximum(q, MIN_DENSITY).tolist()), calib.scale_forward, calib.scale_turn,
                          calib.mount_yaw_rad, calib.mount_xy_m)
    return noise, {**asdict(noise), "fit": fit, "applied": applied, "endpoint_var": c.tolist(), "windows": windows,
                   "step_residual_sd_calibrated": step_residual_sd(steps, truth[robot])}


def step_diagnostics(graph: PyfgGraph, robot: str, truth: Trajectory) -> dict[str, list[float]]:
    """Per-step residual sd (x, y, theta) of the raw odometry on each clock, against the truth with
    and without its glitches (what makes robot D's per-step heading residual 6x the others')."""
    raw_truth = clean_truth(graph.robots[robot], drop_glitches=False)[0]
    vertex, edge = (odometry_steps(graph, robot, c)[0] for c in CLOCKS[::-1])
    return {"vertex_clock_raw_truth": step_residual_sd(vertex, raw_truth),
            "vertex_clock": step_residual_sd(vertex, truth), "edge_clock": step_residual_sd(edge, truth)}


def identify_noise(path: str | Path, clock: str = "edge") -> tuple[TiersNoise, dict]:
    """The TIERS noise model from the file against its truth, and the JSON-able report (the loader
    reads the report's "range" / "odometry" / "clock" entries back with TiersNoise.from_dict)."""
    graph = read_pyfg(path)
    truth = {r: truth_of(graph, r)[0] for r in graph.robots}
    odo = {r: identify_odometry(graph, truth, r, clock) for r in graph.robots}
    for r, (_, rep_r) in odo.items():
        rep_r["step_residual_sd"] = step_diagnostics(graph, r, truth[r])
    report = {"data_file": Path(path).name, "clock": clock,
              "range": identify_ranges(graph, truth),
              "odometry": {"per_robot": {r: v[1] for r, v in odo.items()}},
              "malformed_rows": [str(i) for i in graph.issues]}
    return TiersNoise.from_dict(report), report
