"""A robot's lives: each boot whose odometry the graph receives is a track of its own.

Why: a robot that reboots restarts its odometry frame ("odometry from zero") and may have been
carried while it was down; merged into the old track, the new boot's odometry would pretend that
the motion across the reboot is known. So the graph gets a new track for it, never merged into the
old one: the first boot's track keeps the robot's name (a fleet that never reboots is unchanged),
the k-th later boot is `<robot>~<k>`, a name no robot can have on the wire (`~` is not in
ROBOT_ID_RE), so no robot's data can land on another's track. The graph bounds the new track by
the old one's last estimate (estimator.starts: unknown motion over the reboot gap), so a linked
robot stays linked, with the gap's uncertainty, and the measurements tighten it again.

Routing, deterministic in apply order (so a replay of the log routes as live did):
- odometry goes to the life of its (robot, boot_id); a boot id not seen before, of a robot that has
  a life, opens the next life, starting at that odometry's start stamp;
- a measurement's observer: the life of its (robot, boot_id) if that boot sent odometry (another
  process of the robot, e.g. a camera node, has a boot id of its own and no odometry), else the
  robot's life that had started at the stamp; a target robot: its life that had started at the stamp.
Estimates are of the robot's newest life; robot names outside this module are the robots' own.
"""

from __future__ import annotations

import copy
from bisect import bisect_right

from fleetloc.factors import Observation, Odometry
from fleetloc.factors.base import TargetedObservation

SEPARATOR = "~"


def robot_of(track_id: str) -> str:
    """The robot a graph track belongs to."""
    return track_id.split(SEPARATOR, 1)[0]


class Lives:
    """Which graph track each (robot, boot) and each (robot, stamp) is on (see the module docstring)."""

    def __init__(self) -> None:
        self._of_boot: dict[tuple[str, str], str] = {}  # (robot, boot_id) -> track id
        self._starts: dict[str, list[int]] = {}  # robot -> start stamps of its lives, ascending
        self._ids: dict[str, list[str]] = {}  # robot -> its lives' track ids, in the same order
        #: new track id -> the track it continues (estimator.starts bridges them), filled as lives open
        self.previous: dict[str, str] = {}

    def current(self, robot: str) -> str:
        """The track id of the robot's newest life (its name when it never rebooted)."""
        ids = self._ids.get(robot)
        return ids[-1] if ids else robot

    def route(self, obs: Observation) -> Observation:
        """`obs` with its robot and target named by the tracks they are on (the same object when
        both are the robots' first lives)."""
        if isinstance(obs, Odometry):
            robot = self._odometry_life(obs)
        else:
            robot = self._of_boot.get((obs.robot, obs.boot_id)) or self._life_at(obs.robot, obs.stamp_ns)
        target = None
        if isinstance(obs, TargetedObservation) and obs.target_kind == "robot":
            target = self._life_at(obs.target, obs.stamp_ns)
        if robot == obs.robot and (target is None or target == obs.target):
            return obs
        routed = copy.copy(obs)  # no __post_init__: a track id is not a wire id, on purpose
        object.__setattr__(routed, "robot", robot)
        if target is not None:
            object.__setattr__(routed, "target", target)
        return routed

    def _odometry_life(self, odo: Odometry) -> str:
        key = (odo.robot, odo.boot_id)
        life = self._of_boot.get(key)
        if life is not None:
            return life
        ids = self._ids.setdefault(odo.robot, [])
        life = odo.robot if not ids else f"{odo.robot}{SEPARATOR}{len(ids)}"
        if ids:
            self.previous[life] = ids[-1]
        ids.append(life)
        starts = self._starts.setdefault(odo.robot, [])
        starts.append(max(odo.start_ns, starts[-1]) if starts else odo.start_ns)  # ascending, for _life_at
        self._of_boot[key] = life
        return life

    def _life_at(self, robot: str, stamp_ns: int) -> str:
        ids = self._ids.get(robot)
        if not ids:
            return robot
        return ids[max(bisect_right(self._starts[robot], stamp_ns) - 1, 0)]
