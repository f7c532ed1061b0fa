"""The robots and boots a FusionCore knows, in bounded memory: every structure keyed by them is too.

Why bounds: admission keeps a SeqWindow per (robot, boot_id) (duplicates and acks), the graph a
track per robot and per odometry boot (estimator.lives). A sender that invents robot ids or boot ids
would grow both without end, and one whose every odometry message has a new boot id would open a
graph track per message. So:
- at most `max_robots` robots (default 4096): a new robot beyond that is refused (final);
- per robot the `max_boots` newest boots are remembered (default 64); the oldest is forgotten with
  its SeqWindow (a resend of that boot is then judged by the late window, and the graph's own
  duplicate memory ignores what it already applied);
- a robot's odometry from a boot id it has not sent odometry from before (a reboot) is refused
  (final) when it starts before the last odometry of the robot's newest boot ends (two processes
  sending one robot's odometry at once), or is stamped less than `reboot_min_s` (default 2 s, data
  time) after that boot's first odometry (a reboot storm: no robot reboots that fast).
"""

from __future__ import annotations

from collections import OrderedDict

from fleetloc.factors import Observation, Odometry


class Boots:
    """See the module docstring. `check` (no state change) before `add` (after admission)."""

    def __init__(self, *, max_robots: int = 4096, max_boots: int = 64, reboot_min_s: float = 2.0) -> None:
        self.max_robots = max_robots
        self.max_boots = max_boots
        self.reboot_min_ns = int(reboot_min_s * 1e9)
        self._boots: dict[str, OrderedDict[str, None]] = {}  # robot -> its boots, oldest first
        #: robot -> its odometry boots, oldest first -> [first stamp, last stamp] [ns]
        self._odometry: dict[str, OrderedDict[str, list[int]]] = {}

    def check(self, obs: Observation) -> str | None:
        """Why `obs` must be refused (one line), or None."""
        boots = self._boots.get(obs.robot)
        if boots is None:
            if len(self._boots) >= self.max_robots:
                return f"robot {obs.robot!r} is new, and the server holds at most {self.max_robots} robots"
            return None
        if isinstance(obs, Odometry):
            odometry = self._odometry.get(obs.robot)
            if odometry and obs.boot_id not in odometry:
                newest = next(reversed(odometry))
                first, last = odometry[newest]
                if obs.start_ns < last:
                    return (f"boot_id {obs.boot_id!r} sends odometry from {obs.start_ns}, before boot "
                            f"{newest!r}'s odometry of {obs.robot} ends ({last}): two processes sending one "
                            f"robot's odometry?")
                if obs.stamp_ns < first + self.reboot_min_ns:
                    return (f"boot_id {obs.boot_id!r} sends odometry {(obs.stamp_ns - first) / 1e9:.3f} s after "
                            f"boot {newest!r} of {obs.robot} began: a robot reboots at most every "
                            f"{self.reboot_min_ns / 1e9:g} s")
        return None

    def boots_of(self, robot: str) -> list[str]:
        """The robot's remembered boot ids, oldest first."""
        return list(self._boots.get(robot, ()))

    def add(self, obs: Observation) -> list[tuple[str, str]]:
        """Note an accepted observation; returns the (robot, boot_id) forgotten to make room."""
        boots = self._boots.setdefault(obs.robot, OrderedDict())
        forgotten = []
        if obs.boot_id not in boots:
            boots[obs.boot_id] = None
            while len(boots) > self.max_boots:
                old, _ = boots.popitem(last=False)
                self._odometry.get(obs.robot, {}).pop(old, None)
                forgotten.append((obs.robot, old))
        if isinstance(obs, Odometry):
            odometry = self._odometry.setdefault(obs.robot, OrderedDict())
            span = odometry.get(obs.boot_id)
            if span is None:
                odometry[obs.boot_id] = [obs.stamp_ns, obs.stamp_ns]
            else:
                span[1] = max(span[1], obs.stamp_ns)
        return forgotten
