"""Values the shared graph hands to other threads and modules: immutable, so a reader (the server's
CLI thread, a status page) holds a consistent copy while the estimator thread goes on changing the
graph.

LinkInfo is one robot's tie to the reference frame (estimator.links reports it with ref_T_odom and
its covariance); GraphDiagnostics is the graph's bookkeeping at one moment: counters, what iSAM2
holds, which robots are still islands and what waits.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from types import MappingProxyType

#: how a robot's frame was tied to the reference frame (SharedGraph: a given start, a reboot bridged to
#: the robot's previous life, or an island merged by one of the alignments)
LINK_KINDS = ("start given", "reboot", "relative pose", "point alignment", "range alignment")


@dataclass(frozen=True)
class LinkInfo:
    """How and when `robot` joined the reference frame.

    linked_at_ns: the data time of the link [ns]: the newest stamp the graph had seen when the
                  alignment completed, or the robot's first node's stamp when its start was given
                  or it was bridged across a reboot
    by:           one of LINK_KINDS
    origin_ns:    the stamp of the robot's first node [ns]: where its odometry frame is (ref_T_odom)
    """

    robot: str
    linked_at_ns: int
    by: str
    origin_ns: int


@dataclass(frozen=True)
class GraphDiagnostics:
    """The graph's bookkeeping at one moment (SharedGraph.diagnostics).

    stats:            the graph's counters (read-only view of a copy: "updates", "gated", ...)
    variables:        variables in iSAM2 (poses and landmarks inserted, minus those marginalised)
    robots:           robots with odometry, sorted
    linked:           robots in the reference frame
    islands:          robots still in their own odometry frame, waiting for an alignment
    held:             measurements the islands hold for their merge
    waiting:          measurements waiting for the odometry of a robot they involve to cover them
    pending_factors:  factors queued for the next iSAM2 update
    pending_values:   variables queued for the next iSAM2 update
    bounded:          fixed-lag mode (GraphConfig.lag_s set)
    footprint:        what the Python side holds, each cut to the window in bounded mode: "nodes",
                      "odometry" (intervals), "guesses" (node values kept), "segments", "initial"
                      (initial values), "dedup" (message ids remembered), "nodes_created" (ever)
    """

    stats: Mapping[str, int]
    variables: int
    robots: tuple[str, ...]
    linked: frozenset[str]
    islands: frozenset[str]
    held: int
    waiting: int
    pending_factors: int
    pending_values: int
    bounded: bool
    footprint: Mapping[str, int] = field(default_factory=dict)

    @staticmethod
    def frozen_counts(counts: Mapping[str, int]) -> Mapping[str, int]:
        """A read-only copy of `counts` (a Counter the graph goes on incrementing)."""
        return MappingProxyType({k: int(v) for k, v in counts.items()})
