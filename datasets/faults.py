"""Fault injection: faults that look like good data (docs/faults.md), a pure function of the
observations, the fault kinds and a seed (plus the scene's truth and landmark map, which only
`nearest` reads, to know which wrong target a detector would confuse).

Each kind, its rate and its size (the numbers are module constants, documented in docs/faults.md):

| kind | what is changed | rate / size |
|---|---|---|
| `nearest` | a measurement's target id replaced by the other robot or landmark nearest the true target (by truth at its stamp); values untouched | NEAREST_FRACTION (10 %) of the inter-robot/landmark measurements |
| `reflection` | one observer's ranges (range, range_bearing) + U(0.3, 1.0) m for REFLECTION_S (20 s) | one episode per EPISODE_EVERY_S (300 s) of data, at least one |
| `clock` | every stamp of one robot (odometry start_ns too) shifted by +-CLOCK_OFFSET_S (0.2 s) | one robot, the whole run |
| `kidnap` | one odometry message of one robot carries a KIDNAP_M (1 m) translation the robot did not make | one per EPISODE_EVERY_S of data, at least one |
| `dropout` | one robot's measurements dropped for DROPOUT_S (60 s); at its end the STALE_S (5 s) of measurements before it are re-sent stamped as new, over one second | one per EPISODE_EVERY_S of data, at least one |

A kidnap moves the robot's odometry frame against the world by 1 m at one instant: whether the robot
was carried and its odometry saw nothing, or its odometry integrated a jump the robot did not make, the
estimator sees the same thing (its odometry is 1 m off the other robots' measurements from then on).
On real data only the second can be made without moving the truth, so that is what is injected.

Determinism: kind k draws from numpy's Generator seeded with (seed, index of k in FAULT_KINDS), so a
kind's faults do not depend on which other kinds are injected with it. Episodes fall in the middle 80 %
of the run (a robot has linked, and there is data after the fault to see its effect). The list comes
back stamp-sorted (a clock offset reorders it), with what was done per kind.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from fleetloc.factors import Odometry
from fleetloc.factors.base import Observation, TargetedObservation
from fleetloc.factors.errors import FleetlocError
from fleetloc.factors.odometry import exp_xyt
from fleetloc.factors.relative_pose import RelativePose

FAULT_KINDS = ("nearest", "reflection", "clock", "kidnap", "dropout")
NEAREST_FRACTION = 0.10
REFLECTION_S, REFLECTION_M = 20.0, (0.3, 1.0)
CLOCK_OFFSET_S = 0.2
KIDNAP_M = 1.0
DROPOUT_S, STALE_S, BURST_S = 60.0, 5.0, 1.0
EPISODE_EVERY_S = 300.0


@dataclass(frozen=True)
class FaultEvent:
    """One injected fault: its `kind`, the `robot` it hits (the observer, the robot whose clock or
    odometry is wrong), when (`start_s`, `end_s` after the first stamp), its `size` (m, s or a count)
    and `count`: the observations it changed."""

    kind: str
    robot: str
    start_s: float
    end_s: float
    size: float
    count: int


def parse_faults(text: str) -> tuple[str, ...]:
    """`--faults KIND[,KIND...]` -> the kinds in FAULT_KINDS order; FleetlocError on an unknown one."""
    given = [k.strip() for k in text.split(",") if k.strip()]
    unknown = [k for k in given if k not in FAULT_KINDS]
    if unknown or not given:
        raise FleetlocError(f"--faults {text}: unknown kind {', '.join(unknown) or '(none)'} "
                            f"(known: {', '.join(FAULT_KINDS)})")
    return tuple(k for k in FAULT_KINDS if k in given)


def inject_faults(observations: Sequence[Observation], kinds: Sequence[str], seed: int, *,
                  truth: Mapping[str, object] | None = None,
                  landmarks: Mapping[str, Sequence[float]] | None = None) -> tuple[list[Observation], list[FaultEvent]]:
    """The observations with the faults of `kinds` injected (module docstring), stamp-sorted, and the
    events injected. `truth`: robot -> Trajectory (stamps_ns, xyt), needed by `nearest`; `landmarks`:
    id -> (x, y, ...) of the landmarks a measurement may be confused with (pass them in landmarks mode)."""
    out = list(observations)
    events: list[FaultEvent] = []
    if not out:
        return out, events
    for kind in parse_faults(",".join(kinds)):
        rng = np.random.default_rng([seed, FAULT_KINDS.index(kind)])
        out, new = _INJECT[kind](out, rng, truth or {}, dict(landmarks or {}))
        events += new
    out.sort(key=lambda o: o.stamp_ns)  # stable: equal stamps keep their order
    return out, events


# ---------------------------------------------------------------- helpers
def _span(obs: list[Observation]) -> tuple[int, int]:
    stamps = [o.stamp_ns for o in obs if not _is_map(o)]
    return min(stamps), max(stamps)


def _is_map(o: Observation) -> bool:
    return o.robot == "map" or type(o).__name__ == "LandmarkPosition"


def _episodes(obs: list[Observation]) -> int:
    t0, t1 = _span(obs)
    return max(1, int((t1 - t0) * 1e-9 // EPISODE_EVERY_S))


def _start_in_middle(obs: list[Observation], rng: np.random.Generator, length_s: float) -> int:
    """A start stamp [ns] in the middle 80 % of the run leaving `length_s` after it where possible."""
    t0, t1 = _span(obs)
    lo, hi = t0 + 0.1 * (t1 - t0), t1 - 0.1 * (t1 - t0) - length_s * 1e9
    return int(lo if hi <= lo else rng.uniform(lo, hi))


def _robots(obs: list[Observation]) -> list[str]:
    return sorted({o.robot for o in obs if isinstance(o, Odometry)})


def _measurers(obs: list[Observation]) -> list[str]:
    return sorted({o.robot for o in obs if isinstance(o, TargetedObservation)})


def _event(kind: str, robot: str, t0: int, a_ns: int, b_ns: int, size: float, count: int) -> FaultEvent:
    return FaultEvent(kind, robot, round((a_ns - t0) * 1e-9, 3), round((b_ns - t0) * 1e-9, 3), round(size, 4), count)


def _position(truth: Mapping[str, object], robot: str, stamp_ns: int) -> np.ndarray | None:
    traj = truth.get(robot)
    if traj is None or len(traj) == 0:
        return None
    s = traj.stamps_ns
    if stamp_ns < s[0] or stamp_ns > s[-1]:
        return None
    return np.array([np.interp(stamp_ns, s, traj.xyt[:, 0]), np.interp(stamp_ns, s, traj.xyt[:, 1])])


# ---------------------------------------------------------------- kinds
def _nearest(obs, rng, truth, landmarks):
    """NEAREST_FRACTION of the targeted measurements relabelled to the nearest other candidate."""
    idx = [i for i, o in enumerate(obs) if isinstance(o, TargetedObservation)]
    robots = _robots(obs)
    chosen = sorted(rng.choice(len(idx), size=int(round(NEAREST_FRACTION * len(idx))), replace=False).tolist()) if idx else []
    t0 = _span(obs)[0]
    count = 0
    for j in chosen:
        o = obs[idx[j]]
        here = (np.asarray(landmarks[o.target][:2], float) if o.target_kind == "landmark" and o.target in landmarks
                else _position(truth, o.target, o.stamp_ns))
        if here is None:
            continue
        best, best_d = None, math.inf
        pool = [(r, "robot") for r in robots if r not in (o.robot, o.target)]
        if not isinstance(o, RelativePose):
            pool += [(lm, "landmark") for lm in landmarks if lm != o.target]
        for cand, kind in pool:
            p = np.asarray(landmarks[cand][:2], float) if kind == "landmark" else _position(truth, cand, o.stamp_ns)
            if p is not None and (d := float(np.hypot(*(p - here)))) < best_d:
                best, best_d = (cand, kind), d
        if best is not None:
            obs[idx[j]] = dataclasses.replace(o, target=best[0], target_kind=best[1])
            count += 1
    t1 = _span(obs)[1]
    return obs, [_event("nearest", "*", t0, t0, t1, NEAREST_FRACTION, count)] if count else []


def _reflection(obs, rng, truth, landmarks):
    """Episodes of one observer's ranges biased by U(REFLECTION_M) for REFLECTION_S."""
    t0 = _span(obs)[0]
    observers = [r for r in _measurers(obs) if any(hasattr(o, "range_m") and o.robot == r for o in obs)]
    events = []
    for _ in range(_episodes(obs) if observers else 0):
        robot = observers[int(rng.integers(len(observers)))]
        a = _start_in_middle(obs, rng, REFLECTION_S)
        b = a + int(REFLECTION_S * 1e9)
        bias = float(rng.uniform(*REFLECTION_M))
        n = 0
        for i, o in enumerate(obs):
            if o.robot == robot and hasattr(o, "range_m") and a <= o.stamp_ns < b:
                obs[i] = dataclasses.replace(o, range_m=o.range_m + bias)
                n += 1
        events.append(_event("reflection", robot, t0, a, b, bias, n))
    return obs, events


def _clock(obs, rng, truth, landmarks):
    """One robot's every stamp off by +-CLOCK_OFFSET_S (a bad NTP sync)."""
    t0, t1 = _span(obs)
    robots = _robots(obs)
    robot = robots[int(rng.integers(len(robots)))]
    shift = int(round(CLOCK_OFFSET_S * 1e9)) * (1 if rng.random() < 0.5 else -1)
    n = 0
    for i, o in enumerate(obs):
        if o.robot != robot:
            continue
        changes = {"stamp_ns": max(o.stamp_ns + shift, 1)}
        if isinstance(o, Odometry):
            changes["start_ns"] = max(o.start_ns + shift, 0)
        obs[i] = dataclasses.replace(o, **changes)
        n += 1
    return obs, [_event("clock", robot, t0, t0, t1, shift * 1e-9, n)]


def _kidnap(obs, rng, truth, landmarks):
    """One odometry message per episode carries an unseen KIDNAP_M translation in a random direction."""
    t0 = _span(obs)[0]
    robots = _robots(obs)
    events = []
    for _ in range(_episodes(obs)):
        robot = robots[int(rng.integers(len(robots)))]
        at = _start_in_middle(obs, rng, 0.0)
        heading = float(rng.uniform(-math.pi, math.pi))
        i = next((i for i, o in enumerate(obs) if isinstance(o, Odometry) and o.robot == robot and o.stamp_ns >= at), None)
        if i is None:
            continue
        obs[i] = _jumped(obs[i], KIDNAP_M * math.cos(heading), KIDNAP_M * math.sin(heading))
        events.append(_event("kidnap", robot, t0, obs[i].stamp_ns, obs[i].stamp_ns, KIDNAP_M, 1))
    return obs, events


def _jumped(o: Odometry, dx: float, dy: float) -> Odometry:
    """The message as a delta pose whose translation carries (dx, dy) [m, start frame] more: a jump
    cannot be a twist (1 m over one 10 ms interval is beyond the 100 m/s bound)."""
    xi, cov = o.increment()
    x, y, th = exp_xyt(xi) if o.twist is not None else o.delta_xyt
    return dataclasses.replace(o, twist=None, twist_psd_3x3=None, delta_xyt=(float(x + dx), float(y + dy), float(th)),
                               delta_cov_3x3=tuple(tuple(float(v) for v in row) for row in cov))


def _dropout(obs, rng, truth, landmarks):
    """One robot's measurements dead for DROPOUT_S, then the STALE_S before it re-sent as new."""
    t0 = _span(obs)[0]
    measurers = _measurers(obs)
    events = []
    for _ in range(_episodes(obs) if measurers else 0):
        robot = measurers[int(rng.integers(len(measurers)))]
        a = _start_in_middle(obs, rng, DROPOUT_S)
        b = a + int(DROPOUT_S * 1e9)
        mine = [i for i, o in enumerate(obs) if o.robot == robot and isinstance(o, TargetedObservation)]
        dead = [i for i in mine if a <= obs[i].stamp_ns < b]
        stale = [obs[i] for i in mine if a - STALE_S * 1e9 <= obs[i].stamp_ns < a]
        # the burst reuses the dropped messages' seqs: (robot, boot_id, seq) stays unique
        seqs = [obs[i].seq for i in dead]
        burst = []
        for k, o in enumerate(stale[:len(seqs)]):
            stamp = b + int(k * BURST_S * 1e9 / max(len(stale), 1))
            burst.append(dataclasses.replace(o, stamp_ns=stamp, seq=seqs[k]))
        drop = set(dead)
        obs = [o for i, o in enumerate(obs) if i not in drop] + burst
        events.append(_event("dropout", robot, t0, a, b, DROPOUT_S, len(dead) + len(burst)))
    return obs, events


_INJECT = {"nearest": _nearest, "reflection": _reflection, "clock": _clock, "kidnap": _kidnap, "dropout": _dropout}
