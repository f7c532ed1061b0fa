"""A recorded server log (MCAP file or log directory) as a replay source, re-estimated the live way.

`load_log(path)` replays one session of the write-ahead log (transports.sessions; default the last)
through FusionCore exactly as the server applied it, failed steps contained as the server contained
them (estimator.containment), and records, after every step, the estimate of each robot that changed:
the same estimates the server published live. It also returns the observations in stamp order and
the logged ground truth (if a simulator published it), so the baselines can run on the same data
and everything can be scored (the `fleetloc replay LOG.mcap` and `fleetloc demo` reports).

Truth frame: truth is published in the simulator's world frame; the graph's reference frame is the
reference robot's start pose. Truth is mapped by the rigid transform that puts the reference robot's
true pose at its first odometry stamp on the graph's estimate of that first node.
"""

from __future__ import annotations

from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from fleetloc.estimator.fusion import FusionCore
from fleetloc.estimator.input_calibration import InputCalibration
from fleetloc.estimator.metrics import truth_at
from fleetloc.estimator.shared_graph import GraphConfig
from fleetloc.estimator.types import PoseEstimate, Trajectory
from fleetloc.factors import Observation, Odometry
from fleetloc.factors.errors import FleetlocError
from fleetloc.factors.odometry import compose_xyt
from fleetloc.transports.mcap_read import ReadStats
from fleetloc.estimator.containment import Quarantine, replay_contained
from fleetloc.transports.sessions import Session, read_sessions
from fleetloc.transports.wal import has_log, ignore_damage


@dataclass
class LogRun:
    """What a log holds, replayed (a ReplaySource for estimator.replay plus the live-path result)."""

    source: str
    core: FusionCore
    live: dict[str, Trajectory]
    observations: list[Observation]
    truth: dict[str, Trajectory]
    initial_poses: dict[str, tuple[float, float, float]]
    start_ns: int
    end_ns: int
    reference_robot: str | None
    stats: dict = field(default_factory=dict)

    @property
    def duration_s(self) -> float:
        return (self.end_ns - self.start_ns) * 1e-9


def session_count(path: str | Path) -> int:
    """How many sessions the log holds (transports.sessions)."""
    return len(read_sessions(path)) if has_log(path) else 0


def load_log(path: str | Path, graph: GraphConfig | None = None, *, auto_reference: bool = True,
             session: int | None = None) -> LogRun:
    """Replay one session of the log the live way (see the module docstring; default its last), with
    the server's logged configuration of that session unless `graph` is given. A step that fails is
    contained as the server contained it (estimator.containment)."""
    if not has_log(path):
        raise FleetlocError(f"{path}: no fleetloc MCAP log here (expected a .mcap file or a log directory)")
    stats = ReadStats()
    sessions = read_sessions(path, stats=stats, on_damage=ignore_damage)  # said by the caller (replay_log)
    if not sessions:
        raise FleetlocError(f"{path}: the log holds no observations")
    if session is not None and not 1 <= session <= len(sessions):
        raise FleetlocError(f"{path}: no session {session} (the log holds {len(sessions)})")
    chosen = sessions[-1 if session is None else session - 1]
    logged = chosen.config
    if graph is None and logged is not None:
        cfg, auto = logged
    else:
        cfg, auto = graph or GraphConfig(), auto_reference
    live: dict[str, list[PoseEstimate]] = defaultdict(list)
    refused: list = []
    events = list(chosen.events(on_damage=ignore_damage, refused=refused))
    observations = [e for e in events if not isinstance(e, int)]

    def publisher(core: FusionCore):
        live.clear()  # a rebuild after a failed step starts over

        def published(robots: set[str]) -> None:  # what the server published after this step
            for robot in sorted(robots):
                est = core.estimate(robot, with_cov=True)
                if est is not None and est.linked:
                    live[robot].append(PoseEstimate(est.stamp_ns, est.xyt, np.array(est.cov_3x3), True))
        return published

    quarantine = Quarantine(dict(chosen.quarantined))  # what the server quarantined live
    core, _ = replay_contained(lambda: events, lambda q: FusionCore(cfg, quarantine=q,
                                                                    auto_reference=auto and cfg.reference_robot is None),
                               quarantine, publish_for=publisher)
    if not observations:
        raise FleetlocError(f"{path}: session {chosen.index} of the log holds no observations")
    observations = [o for o in observations if o.message_id not in quarantine]
    if cfg.input_noise:  # the baselines get what the server's core got: the logged --noise-params model applied
        calibration = InputCalibration.from_json(cfg.input_noise)
        observations = [c for c in map(calibration.apply, observations) if c is not None]
    observations.sort(key=lambda o: o.stamp_ns)
    reference = core.config.reference_robot
    truth = _truth_in_reference_frame(chosen, core, reference)
    first = {}
    for o in observations:
        if isinstance(o, Odometry) and o.robot not in first:
            first[o.robot] = o.start_ns
    initial = {}
    for r, t0 in first.items():
        if r in truth:
            p, ok = truth_at(truth[r], np.array([t0]), max_gap_s=1.0)
            if ok[0]:
                initial[r] = tuple(float(v) for v in p[0])
    return LogRun(str(path), core, {r: Trajectory.from_estimates(v) for r, v in live.items()}, observations, truth,
                  initial, observations[0].stamp_ns, observations[-1].stamp_ns, reference,
                  {"files": stats.files, "records": stats.records, "observations": len(observations),
                   "torn_tail": len(stats.torn), "server_counts": dict(core.counts),
                   "torn_files": [f"{Path(p).name}: last record cut at byte {offset} (a killed writer)"
                                  for p, offset in stats.torn],
                   "seq_missing": core.seq_missing(), "sessions": len(sessions), "session": chosen.index,
                   "refused_on_replay": len(refused), "quarantined": len(quarantine)})


def _truth_in_reference_frame(session: Session, core: FusionCore, reference: str | None) -> dict[str, Trajectory]:
    rows: dict[str, list[tuple[int, float, float, float]]] = defaultdict(list)
    for rec in session.records(on_damage=ignore_damage):
        if not rec.topic.endswith("/truth"):
            continue
        d = rec.data
        rows[d["robot"]].append((int(d["stamp_ns"]), *map(float, d["xyt"])))
    truth = {}
    for r, v in rows.items():
        v.sort()
        # stamps kept as int64: ns since the epoch do not fit a float64 exactly
        truth[r] = Trajectory(np.array([row[0] for row in v], dtype=np.int64), np.array([row[1:] for row in v]))
    if not truth or reference is None or reference not in truth or core.graph is None:
        return truth
    # the reference frame is where the reference robot's start is the given reference pose (the
    # prior on its first node): ref_T_world = ref_T_start * inverse(world_T_start), with the truth at
    # that first stamp (kept by the graph when bounded mode has forgotten the node itself)
    t0 = getattr(core.graph.links().get(reference), "origin_ns", None)
    if t0 is None or reference != core.config.reference_robot:
        return truth
    world_ref0, ok = truth_at(truth[reference], np.array([t0]), max_gap_s=1.0)
    if not ok[0]:
        return truth
    x, y, th = world_ref0[0]
    c, s = np.cos(th), np.sin(th)
    inv = (-(c * x + s * y), -(-s * x + c * y), -th)
    ref_T_world = compose_xyt(tuple(core.config.reference_pose), inv)
    return {r: Trajectory(t.stamps_ns, np.array([compose_xyt(ref_T_world, p) for p in t.xyt])) for r, t in truth.items()}
