"""Measurements waiting for odometry coverage, indexed by the robot they wait for.

A measurement can become a factor only once the odometry of every robot it involves covers its stamp
(estimator.island_manager). Scanning every waiting measurement after every observation costs
O(waiting) per observation: with a fleet whose odometry arrives in bursts (a server behind, robots
linking at the start) thousands wait and the scan dominated a 100-robot server's steps (21 s of 24 s
in one measured replay). Here each measurement waits in a heap (by stamp) of the FIRST robot whose
odometry does not cover it yet; only that robot's odometry can release it, so after an observation
only the heap of the robot it advanced is looked at, and only its covered top. A released
measurement that another of its robots still blocks moves to that robot's heap.

The set released by each call, and its order (arrival order), are what the full scan gave.
"""

from __future__ import annotations

import heapq
from collections.abc import Callable, Iterable, Mapping

from fleetloc.estimator.track import Track
from fleetloc.factors import Observation

#: a waiting measurement: (observation, the robots whose odometry it needs)
Entry = tuple[Observation, list[str]]


class Waiting:
    """The measurements waiting for coverage (module docstring)."""

    def __init__(self) -> None:
        self._fresh: list[tuple[int, Entry]] = []  # (arrival, entry) not yet placed in a heap
        self._blocked: dict[str, list[tuple[int, int, Entry]]] = {}  # robot -> heap of (stamp, arrival, entry)
        self._arrivals = 0
        self._count = 0

    def __len__(self) -> int:
        return self._count

    def add(self, obs: Observation) -> None:
        self._fresh.append((self._arrivals, (obs, obs.robots())))
        self._arrivals += 1
        self._count += 1

    def release(self, tracks: Mapping[str, Track], advanced: Iterable[str] | None = None) -> list[Entry]:
        """The waiting measurements now covered, in arrival order. `advanced`: the robots whose
        odometry moved since the last call (None: any robot may have)."""
        ready: list[tuple[int, Entry]] = []
        candidates, self._fresh = self._fresh, []
        for robot in (list(self._blocked) if advanced is None else advanced):
            heap = self._blocked.get(robot)
            track = tracks.get(robot)
            if not heap or track is None:
                continue
            end = track.ends[-1]
            while heap and heap[0][0] <= end:
                _, arrival, entry = heapq.heappop(heap)
                candidates.append((arrival, entry))
            if not heap:
                del self._blocked[robot]
        for arrival, entry in candidates:
            obs, robots = entry
            blocker = next((r for r in robots if r not in tracks or tracks[r].ends[-1] < obs.stamp_ns), None)
            if blocker is None:
                ready.append((arrival, entry))
            else:
                heapq.heappush(self._blocked.setdefault(blocker, []), (obs.stamp_ns, arrival, entry))
        self._count -= len(ready)
        ready.sort(key=lambda a: a[0])
        return [entry for _, entry in ready]

    def drop(self, expired: Callable[[Entry], bool]) -> int:
        """Forget the waiting measurements `expired` says are (a full pass); returns how many."""
        dropped = 0
        for robot in list(self._blocked):
            kept = [item for item in self._blocked[robot] if not expired(item[2])]
            dropped += len(self._blocked[robot]) - len(kept)
            if kept:
                heapq.heapify(kept)
                self._blocked[robot] = kept
            else:
                del self._blocked[robot]
        kept_fresh = [item for item in self._fresh if not expired(item[1])]
        dropped += len(self._fresh) - len(kept_fresh)
        self._fresh = kept_fresh
        self._count -= dropped
        return dropped
