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

The noise model every method is given: datasets.tiers_noise (identified by datasets.tiers_identify;
`tools/identify_tiers_noise.py` writes datasets/noise/tiers.json, the loader's default).
"""

from __future__ import annotations

import dataclasses
import logging
import math
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from scipy.ndimage import median_filter

from fleetloc.datasets.mrclam import MAP_SENDER, NS, interpolate_truth
from fleetloc.datasets.pyfg import PyfgGraph, RobotPoses, read_pyfg
from fleetloc.datasets.recorded import Record, RecordedDataset, sequenced
from fleetloc.datasets.tiers_noise import CLOCKS, OdometryNoise, TiersNoise, default_for
from fleetloc.estimator.types import Trajectory
from fleetloc.factors.base import Observation, as_matrix, diag
from fleetloc.factors.landmark_position import LandmarkPosition
from fleetloc.factors.odometry import Odometry, compose
from fleetloc.factors.range import Range

log = logging.getLogger(__name__)

MODES = ("relative", "landmarks")
#: "correlated": range sigmas inflated for their time correlation (TiersNoise.correlated); "white": as identified
NOISE_MODELS = ("correlated", "white")
REFERENCE_ROBOT = "A"
LANDMARK_SIGMA_M = 0.01
#: mocap glitches (clean_truth): heading [rad] / position [m] this far off the running medians
GLITCH_WINDOW, POSITION_WINDOW, GLITCH_HEADING_RAD, GLITCH_POSITION_M = 41, 9, 0.1, 0.03
TRUTH_MAX_GAP_S = 0.3  # the mocap's longest gaps (0.53 s) are skipped; its usual 33-67 ms are bridged
ODOMETRY_PERIOD_S = 0.05  # TIERS' odometry is 20 Hz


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
            s = dataclasses.replace(s, start_ns=out[-1].end_ns)  # (the caller's Step is left as it was)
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
class TiersDataset(RecordedDataset):
    """The TIERS file (datasets.recorded.RecordedDataset): reference_robot "A" in both modes (module
    docstring); landmarks {"L0": (x, y)}; noise the TiersNoise used, described in noise_model."""

    noise: TiersNoise
    noise_model: str = "identified (datasets/noise/tiers.json), correlated"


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
               clock: str | None = None, noise_model: str = "correlated") -> TiersDataset:
    """Load the TIERS .pyfg file in mode "relative" or "landmarks" (module docstring). `noise`: the
    model to use as it is (default: the file's own identified model, datasets/noise/tiers.json for
    tiers.pyfg, else the nominal one: tiers_noise.default_for; its range sigmas inflated for their
    time correlation with noise_model "correlated", as identified with "white"); `clock`: "edge" or
    "vertex" (default the noise model's); time_limit_s keeps observations (and truth) stamped
    <= start + time_limit_s."""
    if mode not in MODES:
        raise ValueError(f"unknown TIERS mode {mode!r}; allowed modes: {', '.join(MODES)}")
    if noise_model not in NOISE_MODELS:
        raise ValueError(f"unknown noise model {noise_model!r}; allowed: {', '.join(NOISE_MODELS)}")
    graph = read_pyfg(path)
    described = "given"
    if noise is None:  # the file's own identified model, else the nominal one (tiers_noise.default_for)
        noise, described = default_for(path, tuple(sorted(graph.robots)))
        noise, described = noise.correlated() if noise_model == "correlated" else noise, f"{described}, {noise_model}"
    clock = clock or noise.clock
    if clock not in CLOCKS:
        raise ValueError(f"unknown TIERS odometry clock {clock!r}; allowed: {', '.join(CLOCKS)}")
    counts: Counter[str] = Counter()
    recs: list[Record] = []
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
    observations = sequenced(recs, counts)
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
                 truth_glitches={r: g for r, g in glitches.items() if g}, truth_repeated_stamps=repeats,
                 warnings=_coverage_warnings(graph, spans, truth, observations))
    if REFERENCE_ROBOT not in initial:  # the graph is given this robot's start (module docstring)
        why = "is not in the file" if REFERENCE_ROBOT not in graph.robots else "has no truth at its first odometry stamp"
        raise ValueError(f"{graph.source}: robot {REFERENCE_ROBOT}, whose start the graph is given (TIERS's "
                         f"reference robot), {why}; robots here: {', '.join(sorted(graph.robots)) or 'none'}")
    return TiersDataset(observations, truth, initial, REFERENCE_ROBOT, dict(graph.landmarks), start_ns, end_ns,
                        (end_ns - start_ns) / NS, stats, graph.source, mode, noise, list(graph.issues), described)


def _coverage_warnings(graph: PyfgGraph, spans: dict[str, tuple[int, int]], truth: dict[str, Trajectory],
                       observations: list[Observation]) -> list[str]:
    """What a cut file looks like (it holds its vertices, then the odometry, then the ranges, so a
    truncation drops the ranges first): no ranges at all, or a robot whose odometry covers less than
    half of its truth."""
    out = []
    if not any(isinstance(o, Range) for o in observations):
        out.append(f"{graph.source}: no EDGE_RANGE rows kept: nothing links the robots (a truncated file?)")
    for robot, t in sorted(truth.items()):
        if len(t) < 2:
            continue
        span = spans.get(robot, (0, 0))
        covered, whole = (span[1] - span[0]) / NS, (int(t.stamps_ns[-1]) - int(t.stamps_ns[0])) / NS
        if covered < 0.5 * whole:
            out.append(f"{graph.source}: robot {robot}'s odometry covers {covered:.1f} s of its {whole:.1f} s of "
                       "truth (a truncated file?)")
    return out


def _odometry(**kw: Any) -> Odometry:
    """An Odometry observation from a Step's fields (cov as the tuple matrix)."""
    cov = kw.pop("cov")
    return Odometry(delta_xyt=tuple(float(v) for v in kw.pop("delta_xyt")), delta_cov_3x3=as_matrix(cov), **kw)
