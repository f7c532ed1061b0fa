"""Outlier injection: misassociate a fraction of the targeted measurements.

A misassociation (the observer's detector names the wrong robot or landmark) keeps the measured
values and replaces the target id with a wrong one, which is the hard outlier for a factor graph:
the factor is self-consistent but ties the wrong variables together.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np

from fleetloc.factors.base import Observation, TargetedObservation
from fleetloc.factors.relative_pose import RelativePose


def inject_outliers(observations: Sequence[Observation], fraction: float, seed: int,
                    robots: Sequence[str], landmarks: Sequence[str] = ()) -> tuple[list[Observation], int]:
    """Replace round(fraction * n) of the n targeted observations' targets with wrong ids.

    The wrong id is uniform over the known `robots` other than the observer and the true target,
    plus the `landmarks` other than the true target (pass landmarks for landmark measurements or
    in landmarks mode; a RelativePose only ever gets a robot). target_kind follows the new id.
    Measurement values are untouched; the order of the list is kept. Deterministic given `seed`
    (numpy Generator). Returns (new list, number injected).
    """
    if not 0.0 <= fraction <= 1.0:
        raise ValueError(f"fraction must be in [0, 1], got {fraction}")
    robot_ids, landmark_ids = sorted(set(robots)), sorted(set(landmarks))
    idx = [i for i, o in enumerate(observations) if isinstance(o, TargetedObservation)]
    n = int(round(fraction * len(idx)))
    rng = np.random.default_rng(seed)
    chosen = sorted(rng.choice(len(idx), size=n, replace=False).tolist()) if n else []
    out = list(observations)
    for j in chosen:
        obs = out[idx[j]]
        assert isinstance(obs, TargetedObservation)
        pool = [(r, "robot") for r in robot_ids if r not in (obs.robot, obs.target)]
        if not isinstance(obs, RelativePose):
            pool += [(lm, "landmark") for lm in landmark_ids if lm != obs.target]
        if not pool:
            raise ValueError(f"no wrong target available for {obs.robot}->{obs.target}: give more robots/landmarks")
        target, kind = pool[int(rng.integers(len(pool)))]
        out[idx[j]] = dataclasses.replace(obs, target=target, target_kind=kind)
    return out, n
