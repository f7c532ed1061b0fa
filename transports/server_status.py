"""What a running server is doing, as one immutable value other threads can read.

The server's worker thread owns the estimator (FusionCore, SharedGraph, iSAM2) and its counters: it
mutates them at every sample and every step. A reader on another thread (the `fleetloc serve` status
line, the link announcements, `fleetloc demo`) that read those objects directly would see counts
from different instants in one line (received read before a burst, accepted after it), and would
call into the estimator while the worker changes it. So the worker builds a `ServerStatus` from its
own objects at the end of each loop turn and swaps it in by one reference assignment; a reader only
ever holds a complete snapshot of one instant, which never changes under it.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from types import MappingProxyType

from fleetloc.estimator.fault_checks import FAULT_CHECKS
from fleetloc.estimator.graph_types import LinkInfo
from fleetloc.estimator.lives import SEPARATOR, robot_of
from fleetloc.transports.pacing import Pace

#: the server's counters a status line shows, in its order, beside the core's `accepted`
SHOWN = ("received", "rejected", "duplicate")
#: counters shown only once non-zero (what protected the server: budgets, containment, truth)
SHOWN_WHEN_NONZERO = ("over_budget", "quarantined", "truth_refused")
#: the graph's fault checks' counters (estimator.fault_checks: what they refused, jumps re-seeded,
#: clock offsets applied), shown together once one is non-zero
FAULT_COUNTS = tuple(f"fault_{check}" for check in FAULT_CHECKS)


@dataclass(frozen=True)
class ServerStatus:
    """The server at one instant (see the module docstring).

    counts: the server's counters (transports.refusals.ServerStats), `accepted`, the observations
    the core took in, and the graph's fault checks' counts (FAULT_COUNTS); robots / linked: robot names known / whose newest life is in the reference
    frame; stale: robots whose presence token is gone; buffered: observations waiting for the next
    step's watermark; links: every graph track's link (SharedGraph.links: a reboot's track is
    `<robot>~k`) in data-time order; origin_ns: the data time link announcements count from (the
    reference robot's first node, or the earliest linked robot's in the landmarks' frame; None before
    any link); reference_robot: the configured reference robot, if any; pace: the step schedule
    (transports.pacing: the estimate rate asked and stepped, the estimates' data age, whether the
    server lowered its rate because it is behind).
    """

    counts: Mapping[str, int]
    robots: frozenset[str]
    linked: frozenset[str]
    stale: frozenset[str]
    buffered: int
    links: tuple[LinkInfo, ...]
    origin_ns: int | None
    reference_robot: str | None
    pace: Pace | None = None

    def count(self, name: str) -> int:
        return int(self.counts.get(name, 0))


def snapshot(counts: Mapping[str, int], core, stale: Iterable[str], pace: Pace | None = None) -> ServerStatus:
    """The status of a server whose counters are `counts` and whose estimator is `core` (a
    FusionCore). Only the thread that owns `core` may call this: it reads the core's live state."""
    graph = core.graph
    links: tuple[LinkInfo, ...] = ()
    origin_ns = reference = None
    if graph is not None:
        reference = graph.config.reference_robot
        links = tuple(sorted(graph.links().values(), key=lambda e: (e.linked_at_ns, e.robot)))
        origins = {e.robot: e.origin_ns for e in links}
        origin_ns = origins.get(reference, min(origins.values(), default=None))
    all_counts = dict(counts)
    all_counts["accepted"] = int(core.counts["accepted"])
    if graph is not None:
        all_counts.update({name: int(graph.stats.get(name, 0)) for name in FAULT_COUNTS})
    return ServerStatus(MappingProxyType(all_counts), frozenset(core.robots), frozenset(core.linked_robots()),
                        frozenset(stale), int(core.buffered), links, origin_ns, reference, pace)


def status_line(s: ServerStatus) -> str:
    """One status line: what came in, what the graph holds (linked: robots in the reference frame;
    the others are islands still waiting for their alignment), and what protected it: over budget
    (dropped past a robot's budget, the robot told: transports.budget), quarantined (observations an
    estimator step failed on: estimator.containment), truth refused, each shown once non-zero, and
    what the graph's fault checks did (faults: stale, pairwise, ambiguous, bias refused; jump, tracks
    re-seeded; clock, offsets applied: estimator.fault_checks), once one is non-zero; then the step
    rate and the estimates' data age, "BEHIND: ..." with the rate stepped of the rate asked when the
    server lowered its own rate (transports.pacing)."""
    line = (f"received {s.count('received')} accepted {s.count('accepted')} rejected {s.count('rejected')} "
            f"duplicate {s.count('duplicate')} robots {len(s.robots)} linked {len(s.linked)} "
            f"stale {len(s.stale)} buffered {s.buffered}")
    extra = [f"{name.replace('_', ' ')} {s.count(name)}" for name in SHOWN_WHEN_NONZERO if s.count(name)]
    faults = [f"{name.removeprefix('fault_')} {s.count(name)}" for name in FAULT_COUNTS if s.count(name)]
    if faults:
        extra.append("faults " + " ".join(faults))
    if s.pace is not None:
        extra.append(s.pace.line())
    return " ".join([line, *extra])


def link_lines(s: ServerStatus, announced: set[str]) -> list[str]:
    """One line for each track that joined the reference frame and is not in `announced` yet (adds
    it): by what, at which data time [s after `origin_ns`]. A reboot's track `<robot>~k` is named as
    the robot after its reboot k (estimator.lives)."""
    lines = []
    for e in s.links:
        if e.robot in announced:
            continue
        announced.add(e.robot)
        if e.robot == s.reference_robot:
            lines.append(f"robot {e.robot} sets the reference frame (its start is the reference pose)")
            continue
        when = f" at data time {(e.linked_at_ns - s.origin_ns) * 1e-9:.1f} s" if s.origin_ns is not None else ""
        name = e.robot if SEPARATOR not in e.robot else (
            f"{robot_of(e.robot)} (after its reboot {e.robot.rsplit(SEPARATOR, 1)[1]})")
        lines.append(f"robot {name} joined the reference frame ({e.by}){when}")
    return lines
