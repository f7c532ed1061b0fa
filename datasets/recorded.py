"""What a recorded dataset is once loaded (MRCLAM, TIERS): the replay source's fields
(estimator.replay.ReplaySource) and the rows its reader skipped."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from fleetloc.estimator.types import Trajectory
from fleetloc.factors.base import Observation


@dataclass(frozen=True)
class RowIssue:
    """A skipped input row: file name, 1-based line number, why."""

    file: str
    line: int
    reason: str

    def __str__(self) -> str:
        return f"{self.file}:{self.line}: {self.reason}"


@dataclass
class RecordedDataset:
    """A dataset as a fleetloc observation stream with its ground truth.

    observations: sorted by (stamp_ns, kind rank [map, odometry, measurement], robot, seq)
    truth: per robot; initial_poses: truth at each robot's first odometry stamp
    reference_robot: the robot whose start the graph is given (the frame the estimate is expressed
    in), or None = the landmarks' (world) frame
    noise: the noise model every method was given (the loader's kind); stats: counts, skipped rows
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
    noise: Any
    issues: list[RowIssue] = field(default_factory=list)

    @property
    def robots(self) -> list[str]:
        return sorted(self.truth)
