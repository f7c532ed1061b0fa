"""What a recorded dataset is once loaded (MRCLAM, TIERS): the replay source's fields
(estimator.replay.ReplaySource) and the rows its reader skipped."""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable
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


#: a loader's record of one observation to make: (stamp_ns, kind rank, robot, order, make, kwargs)
Record = tuple[int, int, str, int, Callable[..., Observation], dict[str, Any]]


def sequenced(recs: list[Record], counts: Counter[str]) -> list[Observation]:
    """The records sorted by (stamp, kind rank, robot, order), made into observations with per-robot
    seq numbers (make(robot=, stamp_ns=, seq=, **kwargs)); each counted by kind, and by target
    kind too where it has one ("range_bearing_robot", "range_landmark")."""
    recs.sort(key=lambda r: r[:4])
    seq: Counter[str] = Counter()
    out: list[Observation] = []
    for stamp, _, robot, _, make, kw in recs:
        obs = make(robot=robot, stamp_ns=stamp, seq=seq[robot], **kw)
        seq[robot] += 1
        out.append(obs)
        counts[obs.KIND + (f"_{kw['target_kind']}" if "target_kind" in kw else "")] += 1
    return out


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
