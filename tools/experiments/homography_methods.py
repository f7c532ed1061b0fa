"""The three hallway methods of the Table IV comparison, run on one simulated hallway run.

- "homography": the paper's proposed method, single steps chained by composition
  (factors.homography.chain) from A's given start; refused steps bridged by the mover's odometry;
- "leapfrog": the leap-frog bearing-only EKF (estimator.baselines.leapfrog_ekf) on the same run's
  odometry and bearings, stationary observers only, given all three true start poses (an EKF needs
  them; as the cooperative-EKF baseline convention);
- "fused": the shared iSAM2 graph (estimator.shared_graph) fed the same odometry, every bearing and
  the homography RelativePoses; given A's start (the reference) and C's (bearings alone cannot link
  C's island); B is linked by the first homography. `bearing_sigma_scale` as for the leap-frog EKF
  (the rig's systematic error repeats between robots that stand still; chosen on tuning runs).
  info["final_sigma_m"]: per robot, the RMS position error the graph itself expects at the end,
  sqrt(trace) of the position block of its marginal (what its inputs can support). A standing robot's
  nodes are tied by its zero-motion odometry (homography_motion.STILL_RATE, 3e-5 per sqrt(s)) and its
  nodes sit on the bearing clock (the steps' stamps too: homography_hallway._still_stamp), so it is
  nearly one pose over its whole stand while the graph stays well conditioned.
Both bearing users take a static pair's bearing once per still period (`static_bearings_once`).
Each returns the final poses of A and B at the run's end stamp; errors are against truth there.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from fleetloc.tools.experiments.homography_hallway import HallwayRun
from fleetloc.estimator.baselines.leapfrog_ekf import LeapfrogEKF
from fleetloc.estimator.shared_graph import GraphConfig, SharedGraph
from fleetloc.estimator.track import Track
from fleetloc.factors import Bearing, Odometry, RelativePose
from fleetloc.factors.homography.chain import chain_steps

Xyt = tuple[float, float, float]
ROBOTS = ("A", "B")


@dataclass(frozen=True)
class MethodOutcome:
    """final: robot -> estimated (x, y, theta) at the run's end;  err_m: robot -> position error [m]."""

    final: dict[str, Xyt]
    err_m: dict[str, float]
    info: dict


def _errors(run: HallwayRun, final: dict[str, Xyt]) -> dict[str, float]:
    out = {}
    for r, est in final.items():
        tx, ty, _ = run.truth(r, [run.end_ns])[0]
        out[r] = math.hypot(est[0] - tx, est[1] - ty)
    return out


def _odometry_tracks(run: HallwayRun) -> dict[str, Track]:
    tracks = {r: Track(r) for r in run.paths}
    for o in run.observations:
        if isinstance(o, Odometry):
            tracks[o.robot].add(o)
    return tracks


def _movers(run: HallwayRun) -> list[str | None]:
    """Who of A/B moved between consecutive measure steps (None before the first)."""
    moves = [(t0, m) for t0, _, m in run.schedule if m in ROBOTS]
    out: list[str | None] = [None]
    for prev, cur in zip(run.steps, run.steps[1:]):
        inside = [m for t0, m in moves if prev.stamp_ns <= t0 < cur.stamp_ns]
        if len(inside) != 1:
            raise ValueError(f"between steps at {prev.stamp_ns} and {cur.stamp_ns} {len(inside)} of A/B moved")
        out.append(inside[0])
    return out


def static_bearings_once(run: HallwayRun, observations: list) -> list:
    """Drop repeated bearings between two robots that both stood still since the pair's last kept
    bearing (by the role schedule the team knows): the rig's systematic error repeats exactly for a
    static geometry, so the repeats are not new information; bearings with a moving end are all kept."""
    import bisect

    moves: dict[str, list[tuple[int, int]]] = {}
    for t0, t1, m in run.schedule:
        moves.setdefault(m, []).append((t0, t1))
    ends = {r: [e for _, e in v] for r, v in moves.items()}

    def state(robot: str, t: int) -> tuple[bool, int]:
        iv = moves.get(robot, [])
        moving = any(a <= t <= b for a, b in iv)
        return moving, bisect.bisect_right(ends.get(robot, []), t)

    kept, seen = [], set()
    for o in observations:
        if isinstance(o, Bearing):
            (mo, eo), (mt, et) = state(o.robot, o.stamp_ns), state(o.target, o.stamp_ns)
            if not (mo or mt):
                key = (o.robot, o.target, eo, et)
                if key in seen:
                    continue
                seen.add(key)
        kept.append(o)
    return kept


def homography_chaining(run: HallwayRun) -> MethodOutcome:
    tracks = _odometry_tracks(run)

    def bridge(robot: str, t0: int, t1: int) -> Xyt:
        return tracks[robot].integrate(t0, t1)[0]

    z = [s.relative_pose.pose_xyt if s.relative_pose is not None else None for s in run.steps]
    res = chain_steps([s.stamp_ns for s in run.steps], z, _movers(run), run.start_poses["A"], bridge)
    final = {}
    for r, poses in (("A", res.a), ("B", res.b)):  # the robots stand still after the last step
        final[r] = tuple(float(v) for v in poses[-1])
    return MethodOutcome(final, _errors(run, final), {"bridged_steps": res.bridged})


#: the start poses' sigma (x [m], y [m], theta [rad]) for the leap-frog EKF and the fused graph alike:
#: given exactly, as to the chain (a 1 mrad heading alone is 4 mm at 4 m)
START_SIGMA = (1e-5, 1e-5, 1e-5)


def leapfrog(run: HallwayRun, bearing_sigma_scale: float = 1.0, static_once: bool = True) -> MethodOutcome:
    ekf = LeapfrogEKF(dict(run.start_poses), run.schedule, initial_sigma=START_SIGMA,
                      bearing_sigma_scale=bearing_sigma_scale, max_wait_s=120.0)
    for o in (static_bearings_once(run, run.observations) if static_once else run.observations):
        if not isinstance(o, RelativePose):
            ekf.process(o)
    ekf.finish()
    final = {r: ekf.estimate(r, run.end_ns).xyt for r in ROBOTS}
    return MethodOutcome(final, _errors(run, final), dict(ekf.stats))


def fused_graph(run: HallwayRun, use_bearings: bool = True, bearing_sigma_scale: float = 1.0, flush_every: int = 400,
                robust: str = "huber", robust_k: float = 2.0, static_once: bool = True) -> MethodOutcome:
    # Huber, not the graph's default Cauchy(1.5): on a 9.2 m run new nodes start from odometry, the
    # redescending kernel then discounted correct homography factors and settled 8.1 cm off (Huber(2):
    # 1.5 cm, the chain 0.8 cm); the front-end already refuses degenerate estimates.
    # The start poses are given exactly (START_SIGMA, the leap-frog EKF's too); relinearize every update at mm / mrad changes: the default 0.05 threshold (tuned for MRCLAM's
    # decimetre errors) leaves iSAM2 centimetres from the optimum here (measured: 5.9 cm vs the batch
    # optimum's 3.9 cm on one 3 m run)
    cfg = GraphConfig(reference_robot="A", reference_pose=run.start_poses["A"],
                      known_starts=(("C", run.start_poses["C"]),), keyframe_s=10.0, window_s=600.0, max_wait_s=120.0,
                      reference_sigma=START_SIGMA, robust=robust, robust_k=robust_k,
                      relinearize_threshold=1e-3, relinearize_skip=1)
    graph = SharedGraph(cfg)
    n = 0
    for o in (static_bearings_once(run, run.observations) if static_once else run.observations):
        if isinstance(o, Bearing):
            if not use_bearings:
                continue
            if bearing_sigma_scale != 1.0:
                o = dataclasses.replace(o, sigma_rad=o.sigma_rad * bearing_sigma_scale)
        graph.process(o)
        n += 1
        if isinstance(o, RelativePose) or n % flush_every == 0:
            graph.flush()
    graph.flush()
    graph.refine(3)  # let iSAM2 finish relinearizing at the end (the batch solve would)
    final, sigma = {}, {}
    for r in ROBOTS:
        est = graph.smoothed(r, run.end_ns, with_cov=True)  # fresh, after the extra updates
        if est is None:
            final[r], sigma[r] = (math.nan,) * 3, math.nan
            continue
        final[r] = est.xyt
        sigma[r] = float(math.sqrt(np.trace(est.cov[:2, :2])))  # RMS position error the graph itself expects [m]
    info = {k: int(v) for k, v in graph.diagnostics().stats.items()}
    info["final_sigma_m"] = sigma
    return MethodOutcome(final, _errors(run, final), info)


def error_rate_pct(run: HallwayRun, outcome: MethodOutcome) -> dict[str, float]:
    """Per robot: final position error / its true path length, in percent."""
    return {r: 100.0 * outcome.err_m[r] / max(1e-9, run.path_length_m(r)) for r in outcome.err_m}


def mean_rate(run: HallwayRun, outcome: MethodOutcome) -> float:
    return float(np.mean(list(error_rate_pct(run, outcome).values())))
