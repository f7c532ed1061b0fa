"""Stereo relative positions and the small robots' odometry in the SharedGraph.

The supervisor is the graph's reference robot (its pose given, its odometry the stand-still it
reports); each small robot starts in its own island and is merged once its stereo positions pin its
odometry frame (estimator.bootstrap). Observations are fed in stamp order, with one iSAM2 update per
stereo frame. Two estimates per stereo observation:
- online: the graph's estimate right after that frame's update (causal);
- smoothed: the final iSAM2 estimate of the node at that stamp (every frame and all odometry).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fleetloc.estimator.shared_graph import GraphConfig, SharedGraph
from fleetloc.factors import Observation, Odometry, RelativePosition

#: Stereo positions are centimetre-accurate: a robot's island may link on a shorter spread and a
#: tighter inlier gate than the range-bearing defaults.
STEREO_GRAPH = dict(align_min_inliers=4, align_min_spread_m=0.2, align_inlier_m=0.05)


@dataclass(frozen=True)
class FusedPositions:
    """Per (target, stamp_ns) of each stereo observation: the graph's position in the reference frame."""

    keys: tuple[tuple[str, int], ...]
    online: np.ndarray      # (N, 2), NaN where the robot was not linked yet
    smoothed: np.ndarray    # (N, 2), NaN where the robot never linked
    stats: dict


def fuse(observations: list[Observation], supervisor: str, supervisor_xyt=(0.0, 0.0, 0.0),
         config: GraphConfig | None = None) -> FusedPositions:
    """Run odometry + RelativePosition observations through a SharedGraph (see module docstring)."""
    cfg = config or GraphConfig(reference_robot=supervisor, reference_pose=tuple(supervisor_xyt), **STEREO_GRAPH)
    graph = SharedGraph(cfg)
    order = sorted(range(len(observations)), key=lambda i: (observations[i].stamp_ns, not isinstance(observations[i], Odometry)))
    keys, online = [], []
    pending: list[RelativePosition] = []

    def settle() -> None:
        graph.flush()
        for obs in pending:
            est = graph.estimate(obs.target, obs.stamp_ns)
            online.append(est.xyt[:2] if est is not None and est.linked else (np.nan, np.nan))
        pending.clear()

    for i in order:
        obs = observations[i]
        if pending and obs.stamp_ns > pending[-1].stamp_ns:
            settle()
        graph.process(obs)
        if isinstance(obs, RelativePosition):
            keys.append((obs.target, obs.stamp_ns))
            pending.append(obs)
    settle()
    smoothed = []
    for target, stamp in keys:
        est = graph.smoothed(target, stamp, exact=True)
        smoothed.append(est.xyt[:2] if est is not None else (np.nan, np.nan))
    return FusedPositions(tuple(keys), np.array(online, float).reshape(-1, 2), np.array(smoothed, float).reshape(-1, 2),
                          dict(graph.diagnostics().stats))
