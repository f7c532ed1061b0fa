"""Calibration problems from the observations alone: an MRCLAM directory (or `sample:mrclam6`), a
TIERS .pyfg file (or `sample:tiers`), a simulated team (tools.calibration.sim_errors).

Nothing here reads a truth file's values. MRCLAM: the odometry, measurement and barcode files, and
in landmarks mode the surveyed landmark map (Landmark_Groundtruth: the map the graph is given);
datasets.mrclam.read_raw parses the Groundtruth files too, but no value of them is used. TIERS: the
odometry edges (their stamps and deltas; a vertex's stamp is where a robot's first edge starts),
the ranges and, in landmarks mode, L0's position and robot A's start, both given to the graph.
In relative mode the reference robot's start is the origin: a rigid motion of the whole problem
changes no calibration parameter, so the calibration does not depend on the start pose at all.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from fleetloc.datasets.mrclam import RawMrclam, read_raw, subject_name, truncate_raw
from fleetloc.datasets.mrclam_noise import commanded_to_move
from fleetloc.tools.calibration.problem import (ODOMETRY_TERMS, Measurements, OdometryStream, Param, Problem,
                                                    group_params)
from fleetloc.estimator.metrics import se2_log

MODES = ("relative", "landmarks")
ORIGIN = (0.0, 0.0, 0.0)
#: odometry priors: (nominal, sd) per term; wide, so that the data decide wherever they can
ODOMETRY_PRIOR = {"forward": (1.0, 0.3), "turn": (1.0, 0.3), "turn_bias_radps": (0.0, 0.05),
                  "scale_forward": (1.0, 0.3), "scale_turn": (1.0, 0.3), "mount_x_m": (0.0, 0.2), "mount_y_m": (0.0, 0.2)}
LATENCY_PRIOR_S = 0.1
#: the actuator lag starts at a typical wheel-speed loop's time constant, free to move (datasets.actuator)
ACTUATOR_LAG_NOMINAL_S, ACTUATOR_LAG_PRIOR_S = 0.1, 0.3
#: a measurement this far off a depth camera's axis has no usable range (datasets.mrclam_noise.MIN_DEPTH_COS)
MAX_BEARING_RAD = math.acos(0.1)


def odometry_params(robots: tuple[str, ...], model: str, fixed: dict[str, str] | None = None) -> list[Param]:
    out = []
    for r in robots:
        for term in ODOMETRY_TERMS[model]:
            nominal, sd = ODOMETRY_PRIOR[term]
            why = (fixed or {}).get(term, "")
            out.append(Param(f"{r}.{term}", nominal, sd, not why, why))
    return out


def mrclam_streams(raw: RawMrclam, at_rest: tuple[str, ...] = ()) -> tuple[OdometryStream, ...]:
    """Each robot's commanded (v, 0, w) rows, with the commands kept for the actuator lag
    (OdometryStream.rows) and whether each row is commanded to move."""
    out = []
    for name, r in sorted(raw.robots.items()):
        if len(r.odom_ns) < 3:
            continue
        vw = r.odom_vw
        moving = commanded_to_move(vw).astype(float)
        out.append(OdometryStream(name, r.odom_ns.copy(), np.c_[vw[:-1, 0], np.zeros(len(vw) - 1), vw[:-1, 1]],
                                  moving[:-1], command=vw.copy(), at_rest=name in at_rest))
    return tuple(out)


def mrclam_measurements(raw: RawMrclam, robots: tuple[str, ...], mode: str) -> tuple[Measurements, tuple[str, ...], tuple[str, ...]]:
    """Range-bearing rows with known barcodes (not self, landmarks only in landmarks mode and only
    those on the map), one group per (observer, target kind)."""
    rows = []
    groups: dict[tuple[str, str], int] = {}
    index = {r: i for i, r in enumerate(robots)}
    for name in robots:
        r = raw.robots[name]
        for t, (barcode, rng, brg) in zip(r.meas_ns.tolist(), r.meas):
            subject = raw.barcode_to_subject.get(int(barcode))
            if subject is None or barcode != int(barcode):
                continue
            target = subject_name(subject)
            if target == name or abs(brg) > MAX_BEARING_RAD or not rng > 0:
                continue
            if target in index:
                kind, ti, xy, code = "robot", index[target], (math.nan, math.nan), index[target]
            elif mode == "landmarks" and target in raw.landmarks:
                kind, ti, xy, code = "landmark", -1, raw.landmarks[target][:2], 100 + subject
            else:
                continue
            g = groups.setdefault((name, kind), len(groups))
            rows.append((index[name], ti, xy[0], xy[1], kind == "landmark", t, rng, brg, g, code))
    # groups numbered in sorted order, so that the parameter list does not depend on the file order
    order = sorted(groups)
    renum = {groups[k]: i for i, k in enumerate(order)}
    a = np.array([r[:5] for r in rows], dtype=float).reshape(-1, 5)
    meas = Measurements(a[:, 0].astype(np.int64), a[:, 1].astype(np.int64), a[:, 2:4], a[:, 4].astype(np.int64),
                        np.array([r[5] for r in rows], dtype=np.int64), np.array([r[6] for r in rows]),
                        np.array([r[7] for r in rows]), np.array([renum[r[8]] for r in rows], dtype=np.int64),
                        np.array([r[9] for r in rows], dtype=np.int64))
    order_ix = np.lexsort((meas.stamp_ns, meas.observer))
    return meas.subset(order_ix), tuple(f"{o}/{k}" for o, k in order), tuple(k for _, k in order)


def mrclam_problem(source: str | Path, mode: str, *, at_rest: tuple[str, ...] = (),
                   until_s: float | None = None, from_s: float | None = None, raw: RawMrclam | None = None,
                   free_latency: bool = True) -> Problem:
    """The calibration problem of an MRCLAM dataset (module docstring): per robot forward, turn and
    turn_bias_radps; per (observer, kind) the bearing cubic and the depth range model; the camera
    latency. `until_s` / `from_s`: only that part of the run [s from its first odometry stamp]."""
    if mode not in MODES:
        raise ValueError(f"unknown mode {mode!r}; allowed: {', '.join(MODES)}")
    raw = raw or read_raw(source)
    start = min(int(r.odom_ns[0]) for r in raw.robots.values() if len(r.odom_ns))
    if until_s is not None:
        raw = truncate_raw(raw, start + round(until_s * 1e9))
    if from_s is not None:
        raw = _drop_before(raw, start + round(from_s * 1e9))
    streams = mrclam_streams(raw, at_rest)
    robots = tuple(s.robot for s in streams)
    meas, groups, kinds = mrclam_measurements(raw, robots, mode)
    params = odometry_params(robots, "twist")
    for g in groups:
        params += group_params(g, True, True, ("bearing_c0", "bearing_c1", "bearing_c2", "bearing_c3",
                                                "range_bias", "range_a", "range_b"))
    params.append(Param("latency_s", 0.0, LATENCY_PRIOR_S, free_latency, "" if free_latency else "held"))
    params.append(Param("actuator_lag_s", ACTUATOR_LAG_NOMINAL_S, ACTUATOR_LAG_PRIOR_S))
    gauge = tuple(f"{g}.range_a" for g in groups) if mode == "relative" else ()
    ref = robots[0] if mode == "relative" else None
    landmarks = {k: (float(v[0]), float(v[1])) for k, v in raw.landmarks.items()} if mode == "landmarks" else {}
    return Problem(Path(str(raw.source)).name, mode, robots, streams, "twist", meas, groups, kinds,
                   tuple(True for _ in groups), tuple(params), ref, ORIGIN if ref else None, landmarks, gauge,
                   info={"at_rest": list(at_rest)})


def _drop_before(raw: RawMrclam, from_ns: int) -> RawMrclam:
    from dataclasses import replace

    from fleetloc.datasets.mrclam import RawRobot

    robots = {}
    for name, r in raw.robots.items():
        ko, km = r.odom_ns >= from_ns, r.meas_ns >= from_ns
        robots[name] = RawRobot(r.odom_ns[ko], r.odom_vw[ko], r.meas_ns[km], r.meas[km], r.truth)
    return replace(raw, robots=robots)


def tiers_problem(path: str | Path, mode: str, *, until_s: float | None = None, from_s: float | None = None) -> Problem:
    """The calibration problem of the TIERS file (module docstring): per robot distance and turn
    scale and the mocap body's lever arm; per pair the range bias (TIERS' noise model has no range
    scale: the file's ranges are calibrated, datasets.tiers_identify)."""
    from fleetloc.datasets.pyfg import read_pyfg
    from fleetloc.datasets.tiers import REFERENCE_ROBOT, merge_steps, odometry_steps, range_ends
    from fleetloc.datasets.tiers_noise import pair_key

    if mode not in MODES:
        raise ValueError(f"unknown mode {mode!r}; allowed: {', '.join(MODES)}")
    graph = read_pyfg(path)
    streams = []
    for robot in sorted(graph.robots):
        steps, _ = odometry_steps(graph, robot, "edge")
        steps, _ = merge_steps(steps)
        if len(steps) < 2:
            continue
        stamps, twists = [steps[0].start_ns], []
        for s in steps:
            if s.start_ns > stamps[-1]:  # a gap in the odometry: unknown motion taken as none
                stamps.append(s.start_ns)
                twists.append((0.0, 0.0, 0.0))
            stamps.append(s.end_ns)
            twists.append(tuple(se2_log(np.array([s.delta]))[0] / ((s.end_ns - s.start_ns) * 1e-9)))
        streams.append(OdometryStream(robot, np.array(stamps, dtype=np.int64), np.array(twists), np.ones(len(twists))))
    t0 = min(int(s.stamps_ns[0]) for s in streams)
    lo = t0 + round(from_s * 1e9) if from_s is not None else None
    hi = t0 + round(until_s * 1e9) if until_s is not None else None
    streams = [_clip_stream(s, lo, hi) for s in streams]
    robots = tuple(s.robot for s in streams)
    index = {r: i for i, r in enumerate(robots)}
    rows, pairs = [], {}
    for e in graph.range_edges:
        ends = range_ends(graph, e.a, e.b)
        if ends is None:
            continue
        observer, target, kind = ends
        if observer not in index or (kind == "robot" and target not in index):
            continue
        if kind == "landmark" and mode == "relative":
            continue
        if (lo is not None and e.stamp_ns < lo) or (hi is not None and e.stamp_ns > hi):
            continue
        key = pair_key(observer, target)
        pairs.setdefault(key, kind)
        xy = graph.landmarks[target] if kind == "landmark" else (math.nan, math.nan)
        rows.append((index[observer], index.get(target, -1), xy[0], xy[1], kind == "landmark", e.stamp_ns, e.range_m,
                     key, index.get(target, 100)))
    keys = tuple(sorted(pairs))
    gi = {k: i for i, k in enumerate(keys)}
    a = np.array([r[:5] for r in rows], dtype=float).reshape(-1, 5)
    meas = Measurements(a[:, 0].astype(np.int64), a[:, 1].astype(np.int64), a[:, 2:4], a[:, 4].astype(np.int64),
                        np.array([r[5] for r in rows], dtype=np.int64), np.array([r[6] for r in rows]),
                        np.full(len(rows), math.nan), np.array([gi[r[7]] for r in rows], dtype=np.int64),
                        np.array([r[8] for r in rows], dtype=np.int64))
    meas = meas.subset(np.lexsort((meas.stamp_ns, meas.observer)))
    params = odometry_params(robots, "mount")
    for k in keys:
        params += group_params(k, False, False, ("range_bias",))
    params = [p if not p.name.endswith(".range_a") else
              Param(p.name, p.nominal, p.prior_sigma, False, "TIERS' noise model has no range scale") for p in params]
    ref_pose = ORIGIN
    if mode == "landmarks":  # the graph is given A's start beside L0 (datasets.tiers): its pose matters here
        from fleetloc.datasets.tiers import load_tiers

        ref_pose = tuple(load_tiers(path, "landmarks").initial_poses[REFERENCE_ROBOT])
    landmarks = {k: (float(v[0]), float(v[1])) for k, v in graph.landmarks.items()} if mode == "landmarks" else {}
    return Problem(Path(str(path)).name, mode, robots, tuple(streams), "mount", meas, keys,
                   tuple(pairs[k] for k in keys), tuple(False for _ in keys), tuple(params), REFERENCE_ROBOT,
                   ref_pose, landmarks)


def _clip_stream(s: OdometryStream, lo: int | None, hi: int | None) -> OdometryStream:
    keep = np.ones(len(s.stamps_ns), dtype=bool)
    if lo is not None:
        keep &= s.stamps_ns >= lo
    if hi is not None:
        keep &= s.stamps_ns <= hi
    idx = np.flatnonzero(keep)
    rows = idx[:-1]
    return OdometryStream(s.robot, s.stamps_ns[idx], s.twist[rows], s.moving[rows])
