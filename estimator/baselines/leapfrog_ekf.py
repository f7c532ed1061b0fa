"""Leap-frog bearing-only EKF (Tully et al., as seed 002 section VI-B re-implemented it).

Three (or more) robots; at any time one moves and the others stand still. The stationary robots
measure bearings to the moving one (and to each other) with an omnidirectional camera rig
(bearing_rig.BearingRig); after a movement sequence the roles switch. The filter is the centralized
EKF over the whole team (CooperativeEKF, ekf_cl.py: joint state, odometry prediction with the
odometry's own covariance, bearing model h = atan2(q_y, q_x), Joseph update, chi-square gate); what
makes it leap-frog is which measurements it takes:

- only `Bearing` observations (no ranges, no relative poses);
- only from an observer that is stationary at the bearing's stamp under the role schedule
  (`schedule`: (t0_ns, t1_ns, mover) intervals; outside them every robot is stationary). A moving
  observer's bearing is refused (stats["moving_observer"]), as in the paper's leap-frog, where the
  two stationary robots localize the third;
- `targets="mover"`: only bearings OF the current mover (the robot of the latest movement interval
  begun at or before the stamp) by the other robots, the literal "two stationary robots localize
  the third moving robot" of the paper's description of Tully et al. (stats["not_of_mover"]); the
  default "any" also takes the standing robots' bearings of each other and the mover's own bearings
  while it stands between movements (more information, the stronger baseline);
- `bearing_sigma_scale` multiplies each bearing's sigma: the rig's bearings between robots that stand
  still repeat the same systematic (calibration) error, so consecutive bearings are not independent;
  the report picks the scale on tuning seeds, not on the evaluated runs.
"""

from __future__ import annotations

import bisect
import dataclasses

from fleetloc.estimator.baselines.base import Xyt
from fleetloc.estimator.baselines.ekf_cl import DEFAULT_GATE_CHI2, CooperativeEKF
from fleetloc.estimator.types import START_SIGMA
from fleetloc.factors.base import Observation
from fleetloc.factors.bearing import Bearing


class LeapfrogEKF(CooperativeEKF):
    """name = "leapfrog". schedule: sorted, non-overlapping (t0_ns, t1_ns, mover) movement intervals."""

    name = "leapfrog"

    def __init__(self, initial_poses: dict[str, Xyt], schedule: list[tuple[int, int, str]],
                 initial_sigma: Xyt = START_SIGMA, bearing_sigma_scale: float = 1.0,
                 gate_chi2: float | None = DEFAULT_GATE_CHI2, max_wait_s: float = 1.0, targets: str = "any") -> None:
        super().__init__(initial_poses, initial_sigma, gate_chi2, max_wait_s)
        if not bearing_sigma_scale > 0:
            raise ValueError(f"bearing_sigma_scale={bearing_sigma_scale!r}: must be > 0")
        if targets not in ("any", "mover"):
            raise ValueError(f"targets={targets!r}: 'any' or 'mover'")
        self._targets = targets
        self.stats["not_of_mover"] = 0
        self._schedule = sorted(schedule)
        self._starts = [s[0] for s in self._schedule]
        self._scale = float(bearing_sigma_scale)
        self.stats["moving_observer"] = 0

    def mover_at(self, stamp_ns: int) -> str | None:
        """The robot moving at stamp_ns under the schedule (None: everybody stands still)."""
        i = bisect.bisect_right(self._starts, stamp_ns) - 1
        if i >= 0:
            t0, t1, mover = self._schedule[i]
            if t0 <= stamp_ns <= t1:
                return mover
        return None

    def current_mover(self, stamp_ns: int) -> str | None:
        """The robot of the latest movement interval begun at or before stamp_ns (None before the first)."""
        i = bisect.bisect_right(self._starts, stamp_ns) - 1
        return self._schedule[i][2] if i >= 0 else None

    def _involves(self, obs: Observation) -> tuple[str, ...] | None:
        if not isinstance(obs, Bearing):
            self.stats["ignored_kind"] += 1
            return None
        if self.mover_at(obs.stamp_ns) == obs.robot:
            self.stats["moving_observer"] += 1
            return None
        if self._targets == "mover":
            mover = self.current_mover(obs.stamp_ns)
            if obs.target != mover or obs.robot == mover:
                self.stats["not_of_mover"] += 1
                return None
        return super()._involves(obs)

    def _apply(self, obs: Observation) -> None:
        if self._scale != 1.0:
            obs = dataclasses.replace(obs, sigma_rad=obs.sigma_rad * self._scale)
        super()._apply(obs)
