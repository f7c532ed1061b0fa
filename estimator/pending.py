"""The next solver update while a step builds it: factors, variables, removals and the messages whose
factors it carries.

Nothing reaches the solver between flushes (one iSAM2 update per flush is the graph's cost model),
so whatever a step decides is queued here. A queued factor keeps its slot: an odometry segment split
again before the flush cancels its slot instead of reaching the solver (`cancel`). `build` turns the
queue into a GraphUpdate (estimator.backend); after the update the queue is cleared in one call.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator, Mapping

import gtsam
import numpy as np

from fleetloc.estimator.backend import GraphUpdate

#: an odometry segment: the keys of the two consecutive nodes it joins
Segment = tuple[int, int]
#: a measurement's message id (robot, boot_id, seq)
MessageId = tuple[str, str, int]


class PendingUpdate:
    """The queue of one solver update (module docstring)."""

    def __init__(self) -> None:
        self._factors: list[tuple[gtsam.NonlinearFactor, Segment | None] | None] = []
        self._remove: list[int] = []
        self._values: dict[int, gtsam.Pose2 | np.ndarray] = {}
        self._stamps: dict[int, int] = {}
        self._sources: set[MessageId] = set()

    # ------------------------------------------------------------------ factors
    def add_factor(self, factor: gtsam.NonlinearFactor, segment: Segment | None = None) -> int:
        """Queue a factor; returns its slot. `segment`: the odometry segment it is (reported back by
        `segments` with its solver index after the update)."""
        self._factors.append((factor, segment))
        return len(self._factors) - 1

    def add_factors(self, factors: Iterable[gtsam.NonlinearFactor], source: MessageId | None = None) -> None:
        """Queue a measurement's factors; `source` its message id (a suspect if the update fails)."""
        self._factors.extend((f, None) for f in factors)
        if source is not None:
            self._sources.add(source)

    def cancel(self, slot: int) -> None:
        """Withdraw a queued factor (its slot stays, empty)."""
        self._factors[slot] = None

    def remove(self, index: int) -> None:
        """Remove the factor at `index` in the solver with the update."""
        self._remove.append(index)

    # ------------------------------------------------------------------ values
    def put(self, key: int, value: gtsam.Pose2 | np.ndarray, stamp_ns: int | None = None) -> None:
        """Queue a new variable's initial value (stamp_ns: its stamp, given when it is first queued;
        a later put of the same key only re-values it, e.g. dead reckoning chained again)."""
        self._values[key] = value
        if stamp_ns is not None:
            self._stamps[key] = stamp_ns

    def get(self, key: int) -> gtsam.Pose2 | np.ndarray | None:
        return self._values.get(key)

    def __contains__(self, key: int) -> bool:
        return key in self._values

    def __iter__(self) -> Iterator[int]:
        return iter(self._values)

    def items(self) -> Iterable[tuple[int, gtsam.Pose2 | np.ndarray]]:
        return self._values.items()

    def stamps(self) -> Mapping[int, int]:
        """Queued variable -> its stamp [ns], in queueing order."""
        return self._stamps

    # ------------------------------------------------------------------ the update
    @property
    def sources(self) -> frozenset[MessageId]:
        return frozenset(self._sources)

    @property
    def factor_count(self) -> int:
        return sum(e is not None for e in self._factors)

    @property
    def value_count(self) -> int:
        return len(self._values)

    def has_work(self) -> bool:
        """Whether an update would change the solver (a queued factor or removal; values alone wait,
        as a variable enters the solver only with a factor on it)."""
        return bool(self._remove) or any(e is not None for e in self._factors)

    def build(self, stamps_ns: Mapping[int, int], keep: Iterable[int], marginalize: bool,
              root: Iterable[int] = ()) -> GraphUpdate:
        """The GraphUpdate of the queue, its variables stamped `stamps_ns` (the solver's time), `root`
        the keys to keep in the root clique (GraphUpdate.root)."""
        graph = gtsam.NonlinearFactorGraph()
        for entry in self._factors:
            if entry is not None:
                graph.add(entry[0])
        values = gtsam.Values()
        for key, v in self._values.items():
            insert(values, key, v)
        return GraphUpdate(graph, values, tuple(self._remove), stamps_ns, tuple(keep), marginalize, tuple(root))

    def segments(self, indices: Iterable[int]) -> Iterator[tuple[Segment, int]]:
        """(segment, solver index) of each queued segment factor, given the update's new indices."""
        for entry, index in zip((e for e in self._factors if e is not None), indices):
            if entry[1] is not None:
                yield entry[1], index

    def clear(self) -> None:
        self._factors.clear()
        self._remove = []
        self._values.clear()
        self._stamps.clear()
        self._sources.clear()


def insert(values: gtsam.Values, key: int, v: gtsam.Pose2 | np.ndarray) -> None:
    """Insert a pose or a point [m] into gtsam.Values."""
    if isinstance(v, gtsam.Pose2):
        values.insert(key, v)
    else:
        values.insert(key, np.asarray(v, dtype=float))
