"""Calibration problems from fleetloc observations: a fleetloc server log (`fleetloc calibrate
LOG_DIR`, so that a team calibrates from its own first session) and a simulated team
(tools.calibration.sim_errors), both lists of Odometry and RangeBearing messages.

Odometry: each robot's messages in start order, as piecewise-constant body twists (a delta_xyt
message as its tangent over the interval, factors.odometry.log_xyt); a gap between one message's
end and the next's start is taken as no motion, as the graph takes it. Range-bearing: one group per
(observer, target kind), its bearing bias and scale and its range bias free (the camera structure is
then chosen on the residuals, engine.select_structure), the range Euclidean. The map is what the
LandmarkPosition messages gave the graph (landmarks mode); in relative mode the reference robot's
start is the origin (a rigid motion of the whole problem changes no calibration parameter).

Nothing here reads truth: a log's truth records are not observations.
"""

from __future__ import annotations

import math
from collections import defaultdict
from pathlib import Path

import numpy as np

from fleetloc.factors import LandmarkPosition, Observation, Odometry, RangeBearing
from fleetloc.factors.errors import FleetlocError
from fleetloc.factors.odometry import log_xyt
from fleetloc.tools.calibration.problem import Measurements, OdometryStream, Param, Problem, group_params
from fleetloc.tools.calibration.sources import MODES, ORIGIN, odometry_params

#: a group's terms estimated from a range-bearing log (the others held: engine.select_structure
#: would drop them on residuals anyway, and a Euclidean range has no axis)
LOG_GROUP_TERMS = ("bearing_c0", "bearing_c1", "range_bias")
HELD_LATENCY = "held at 0: a server log's observations are stamped by the robots at capture"


def _twist(o: Odometry) -> tuple[float, float, float]:
    """The message's body twist: its twist, or its delta's tangent over the interval."""
    return tuple(o.twist) if o.twist is not None else tuple(v / o.duration_s for v in log_xyt(*o.delta_xyt))


def _reading(o: RangeBearing) -> tuple[float, float]:
    return o.range_m, o.bearing_rad


def odometry_streams(odometry: list[Odometry], twist_of=_twist) -> tuple[OdometryStream, ...]:
    """Each robot's messages as an OdometryStream of twists (module docstring); `twist_of(message)`
    the twist each reports (default its own)."""
    by_robot: dict[str, list[Odometry]] = defaultdict(list)
    for o in odometry:
        by_robot[o.robot].append(o)
    out = []
    for robot in sorted(by_robot):
        rows = sorted(by_robot[robot], key=lambda o: o.start_ns)
        stamps, twists = [rows[0].start_ns], []
        for o in rows:
            if o.start_ns < stamps[-1]:  # overlapping (a resent or reordered interval): keep the first
                continue
            if o.start_ns > stamps[-1]:
                stamps.append(o.start_ns)
                twists.append((0.0, 0.0, 0.0))
            twists.append(twist_of(o))
            stamps.append(o.stamp_ns)
        if len(twists) >= 2:
            out.append(OdometryStream(robot, np.array(stamps, dtype=np.int64), np.array(twists, dtype=float),
                                      np.ones(len(twists))))
    return tuple(out)


def observations_problem(name: str, mode: str, observations: list[Observation], *,
                         reference_robot: str | None = None, free_terms: tuple[str, ...] = LOG_GROUP_TERMS,
                         fixed_why: str = "", twist_of=_twist, reading_of=_reading) -> Problem:
    """The calibration problem of `observations` (module docstring). `reference_robot` (relative
    mode): whose start is the origin, default the first robot in sorted order. `free_terms`: the
    group terms estimated; the others held, with `fixed_why` as the reason where given.
    `twist_of(odometry)` and `reading_of(range_bearing) -> (range, bearing)`: what each message
    reports (default its own values; the simulated teams miscalibrate them, sim_errors)."""
    if mode not in MODES:
        raise ValueError(f"unknown mode {mode!r}; allowed: {', '.join(MODES)}")
    streams = odometry_streams([o for o in observations if isinstance(o, Odometry)], twist_of)
    robots = tuple(s.robot for s in streams)
    if len(robots) < 2:
        raise FleetlocError(f"{name}: odometry of {len(robots)} robot(s): a team calibration needs at least two")
    landmarks = {o.landmark: (float(o.xy_m[0]), float(o.xy_m[1])) for o in observations
                 if isinstance(o, LandmarkPosition)} if mode == "landmarks" else {}
    if mode == "landmarks" and not landmarks:
        raise FleetlocError(f"{name}: no landmark map (LandmarkPosition messages) for --mode landmarks; use --mode relative")
    index = {r: i for i, r in enumerate(robots)}
    lm_code = {k: 100 + i for i, k in enumerate(sorted(landmarks))}
    rows, groups = [], {}
    for o in observations:
        if not isinstance(o, RangeBearing) or o.robot not in index:
            continue
        if o.target_kind == "robot" and o.target not in index:
            continue
        if o.target_kind == "landmark" and o.target not in landmarks:
            continue
        g = groups.setdefault((o.robot, o.target_kind), len(groups))
        is_lm = o.target_kind == "landmark"
        xy = landmarks[o.target] if is_lm else (math.nan, math.nan)
        rng, brg = reading_of(o)
        rows.append((index[o.robot], -1 if is_lm else index[o.target], xy[0], xy[1], is_lm, o.stamp_ns, rng, brg, g,
                     lm_code[o.target] if is_lm else index[o.target]))
    if not rows:
        raise FleetlocError(f"{name}: no range-bearing measurements between the robots"
                            + (" or of the map's landmarks" if mode == "landmarks" else "")
                            + ": nothing to calibrate against")
    order = sorted(groups)
    renum = {groups[k]: i for i, k in enumerate(order)}
    a = np.array([r[:5] for r in rows], dtype=float)
    meas = Measurements(a[:, 0].astype(np.int64), a[:, 1].astype(np.int64), a[:, 2:4], a[:, 4].astype(np.int64),
                        np.array([r[5] for r in rows], dtype=np.int64), np.array([r[6] for r in rows]),
                        np.array([r[7] for r in rows]), np.array([renum[r[8]] for r in rows], dtype=np.int64),
                        np.array([r[9] for r in rows], dtype=np.int64))
    meas = meas.subset(np.lexsort((meas.stamp_ns, meas.observer)))
    gnames = tuple(f"{o}/{k}" for o, k in order)
    params = odometry_params(robots, "twist")
    for gname in gnames:
        for p in group_params(gname, False, True, free_terms):
            params.append(p if p.free or p.why_fixed or not fixed_why else Param(p.name, p.nominal, p.prior_sigma,
                                                                               False, fixed_why))
    params.append(Param("latency_s", 0.0, 0.1, False, fixed_why or HELD_LATENCY))
    ref = (reference_robot if reference_robot in index else robots[0]) if mode == "relative" else None
    return Problem(name, mode, robots, streams, "twist", meas, gnames, tuple(k for _, k in order),
                   tuple(False for _ in order), tuple(params), ref, ORIGIN if ref else None, landmarks)


def log_problem(path: str | Path, mode: str, *, until_s: float | None = None, from_s: float | None = None) -> Problem:
    """The calibration problem of a fleetloc server log's last session (module docstring);
    `until_s` / `from_s`: only that part [s from its first odometry start]."""
    from fleetloc.transports.sessions import read_sessions
    from fleetloc.transports.wal import ignore_damage

    sessions = read_sessions(path, on_damage=ignore_damage)
    if not sessions:
        raise FleetlocError(f"{path}: the log holds no observations")
    session = sessions[-1]
    obs = [e for e in session.events(on_damage=ignore_damage) if not isinstance(e, int)]
    odo = [o for o in obs if isinstance(o, Odometry)]
    if not odo:
        raise FleetlocError(f"{path}: no odometry in the log's last session (session {session.index})")
    t0 = min(o.start_ns for o in odo)
    lo = t0 + round(from_s * 1e9) if from_s is not None else None
    hi = t0 + round(until_s * 1e9) if until_s is not None else None
    obs = [o for o in obs if isinstance(o, LandmarkPosition)
           or ((lo is None or o.stamp_ns >= lo) and (hi is None or o.stamp_ns <= hi))]
    config = session.config
    ref = config[0].reference_robot if config is not None else None
    first = next(o.robot for o in obs if isinstance(o, Odometry)) if ref is None else ref
    return observations_problem(f"{Path(path).name} (session {session.index})", mode, obs, reference_robot=first)
