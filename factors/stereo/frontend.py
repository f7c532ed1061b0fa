"""The stereo front-end: one rectified pair in, named robot positions and graph observations out.

    pair -> check_pair -> recognise(left), recognise(right) -> localize_pair -> RobotNamer
         -> RelativePosition(robot=supervisor, target=<robot id>, xy_m=(forward, left), cov_2x2)

`robot_ids` maps the front-end's names (R0, R1, ...) to the ids the robots publish their odometry
under: the supervisor names robots by sight, the graph needs their ids. A name not in the map is
given to `identify(name, xy_m)` once, if set (e.g. a check-in at a known spot), else kept as the id.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from fleetloc.factors.base import as_matrix
from fleetloc.factors.relative_position import RelativePosition
from fleetloc.factors.stereo.geometry import StereoCalibration
from fleetloc.factors.stereo.localization import (LocalizationConfig, Localized, NotLocalized, StereoPairError,
                                                  check_pair, localize_pair)
from fleetloc.factors.stereo.model import RobotModel
from fleetloc.factors.stereo.recognition import Detection, recognise
from fleetloc.factors.stereo.tracking import RobotNamer


@dataclass(frozen=True)
class FrameResult:
    stamp_ns: int
    left: tuple[Detection, ...]
    right: tuple[Detection, ...]
    named: tuple[tuple[str, Localized], ...]
    not_localized: tuple[NotLocalized, ...]
    observations: tuple[RelativePosition, ...]


@dataclass
class StereoFrontend:
    model: RobotModel
    calib: StereoCalibration
    supervisor: str = "supervisor"
    config: LocalizationConfig = LocalizationConfig()
    namer: RobotNamer = field(default_factory=RobotNamer)
    robot_ids: dict[str, str] = field(default_factory=dict)
    identify: Callable[[str, tuple[float, float]], str] | None = None
    # its own (robot, boot_id) sequence: the supervisor's odometry publisher numbers its messages
    # independently, and (robot, boot_id, seq) must not collide (the graph drops duplicates)
    boot_id: str = "stereo"
    _seq: int = 0

    def process(self, stamp_ns: int, left: np.ndarray, right: np.ndarray) -> FrameResult:
        """Recognise, match, localize and name the robots of one pair (raises StereoPairError)."""
        check_pair(left, right, self.config)
        if left.shape[:2] != (self.calib.height, self.calib.width):
            raise StereoPairError(f"image {left.shape[1]}x{left.shape[0]} does not match the calibration "
                                  f"{self.calib.width}x{self.calib.height}")
        lefts, rights = recognise(left, self.model), recognise(right, self.model)
        results = localize_pair(lefts, rights, self.calib, self.config)
        placed = [r for r in results if isinstance(r, Localized)]
        names = self.namer.update(np.array([p.xy_m for p in placed]).reshape(-1, 2))
        obs = []
        for name, loc in zip(names, placed):
            if name not in self.robot_ids:
                self.robot_ids[name] = self.identify(name, loc.xy_m) if self.identify else name
            obs.append(RelativePosition(robot=self.supervisor, stamp_ns=stamp_ns, boot_id=self.boot_id, seq=self._seq,
                                        target=self.robot_ids[name], xy_m=loc.xy_m,
                                        cov_2x2=as_matrix(loc.cov_2x2)))
            self._seq += 1
        return FrameResult(stamp_ns, tuple(lefts), tuple(rights), tuple(zip(names, placed)),
                           tuple(r for r in results if isinstance(r, NotLocalized)), tuple(obs))

