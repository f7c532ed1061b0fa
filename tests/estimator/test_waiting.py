"""estimator.waiting: measurements waiting for odometry coverage, indexed by the robot they wait for,
release exactly what a scan of every waiting measurement released, in the same (arrival) order."""

from __future__ import annotations

import random
from dataclasses import dataclass, field

from fleetloc.estimator.waiting import Waiting


@dataclass
class _Track:
    ends: list[int] = field(default_factory=lambda: [0])


@dataclass(frozen=True)
class _Meas:
    robot: str
    target: str
    stamp_ns: int
    seq: int

    def robots(self) -> list[str]:
        return [self.robot, self.target]


def _scan(waiting: list, tracks: dict) -> tuple[list, list]:
    """What IslandManager.release did before estimator.waiting: every entry looked at."""
    ready, still = [], []
    for obs in waiting:
        (ready if all(r in tracks and tracks[r].ends[-1] >= obs.stamp_ns for r in obs.robots()) else still).append(obs)
    return ready, still


def test_indexed_release_equals_the_full_scan_through_random_odometry_arrivals():
    rng = random.Random(7)
    robots = [f"r{i}" for i in range(8)]
    tracks: dict[str, _Track] = {}
    indexed, naive = Waiting(), []
    seq = 0
    for _ in range(3000):
        if rng.random() < 0.4:  # a measurement between two robots at a stamp near the fleet's newest
            a, b = rng.sample(robots, 2)
            obs = _Meas(a, b, rng.randrange(0, 2000), seq)
            seq += 1
            indexed.add(obs)
            naive.append(obs)
            advanced: tuple[str, ...] = ()
        else:  # one robot's odometry moves on (its first one creates its track)
            r = rng.choice(robots)
            track = tracks.setdefault(r, _Track())
            track.ends.append(track.ends[-1] + rng.randrange(0, 60))
            advanced = (r,)
        got = [e[0] for e in indexed.release(tracks, advanced)]
        want, naive = _scan(naive, tracks)
        assert got == want
        assert len(indexed) == len(naive)
    # a full pass (no robot named) and dropping by a predicate agree too
    assert [e[0] for e in indexed.release(tracks, None)] == _scan(naive, tracks)[0] == []
    dropped = indexed.drop(lambda e: e[0].stamp_ns < 1000)
    assert dropped == sum(o.stamp_ns < 1000 for o in naive) and len(indexed) == len(naive) - dropped
