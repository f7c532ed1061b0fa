"""The solver side of the shared graph: a GraphUpdate is what one step hands over, a Backend applies
it and answers reads.

GraphUpdate is a value: the factors and variables added, the indices of the factors removed (an
odometry segment split by a new node), each new variable's stamp, the keys a fixed-lag window must
hold, and whether it may marginalise now. SharedGraph builds one per flush (estimator.pending) and
never calls the solver otherwise; a Backend turns it into the solver's own update call:

- Isam2Backend: gtsam.ISAM2, every variable kept (GraphConfig.lag_s None).
- FixedLagBackend: gtsam.IncrementalFixedLagSmoother through estimator.bounded.FixedLag, which
  predicts the keys each update marginalises; `leaving` is told before they go, so the graph reads
  what it keeps of them (ref_T_odom) while the solver still has them.
- RecordingBackend: another Backend with every call appended to a list, for the raw-gtsam
  benchmark (tools.bench_replay replays the list on a bare gtsam.ISAM2):
  ("update", graph, values, removed), ("read", key), ("cov", key), ("joint", keys).
"""

from __future__ import annotations

from collections.abc import Callable, Hashable, Mapping
from dataclasses import dataclass, field
from typing import Protocol

import gtsam
import numpy as np

from fleetloc.estimator.bounded import FixedLag

#: told, before a fixed-lag update marginalises, which held keys go now or soon (a predicate on keys)
Leaving = Callable[[Callable[[int], bool]], None]


@dataclass(frozen=True)
class GraphUpdate:
    """One solver update (module docstring).

    factors:     the new factors, in the order their indices come back (UpdateResult.indices)
    values:      initial values of the new variables
    remove:      indices of factors in the solver to remove
    stamps_ns:   new variable key -> its stamp on the solver's time [ns] (fixed-lag window)
    keep:        keys a fixed-lag window holds now even when older than the lag (re-stamped)
    marginalize: a fixed-lag update may marginalise when due (False: it holds every key this time)
    root:        keys (in the solver after this update) eliminated last, so that they share the
                 Bayes tree's root clique: each robot's newest node (module docstring of
                 estimator.fleet_marginals); empty: gtsam's default ordering
    """

    factors: gtsam.NonlinearFactorGraph = field(default_factory=gtsam.NonlinearFactorGraph)
    values: gtsam.Values = field(default_factory=gtsam.Values)
    remove: tuple[int, ...] = ()
    stamps_ns: Mapping[int, int] = field(default_factory=dict)
    keep: tuple[int, ...] = ()
    marginalize: bool = True
    root: tuple[int, ...] = ()

    @property
    def empty(self) -> bool:
        return self.factors.size() == 0 and not self.remove and self.values.size() == 0


@dataclass(frozen=True)
class UpdateResult:
    """What an update did: the new factors' indices in the solver (same order as
    GraphUpdate.factors), the keys it marginalised, and the stamp [ns, solver time] before which
    everything is gone (None: the backend keeps everything)."""

    indices: tuple[int, ...]
    gone: frozenset[int] = frozenset()
    horizon_ns: int | None = None


class Backend(Protocol):
    """A solver holding the shared graph's variables: updated by GraphUpdates, read per key."""

    #: whether updates marginalise old variables (fixed-lag): the graph then forgets them too
    marginalizes: bool

    def update(self, update: GraphUpdate, leaving: Leaving | None = None) -> UpdateResult:
        """Apply one update; `leaving` (fixed-lag only) is called before keys are marginalised."""

    def relinearize(self) -> None:
        """One update with no new factors: relinearise what is beyond the threshold."""

    def due(self) -> bool:
        """Whether an update would marginalise now (always False without a window)."""

    def pose(self, key: int) -> gtsam.Pose2:
        """The current estimate of a pose variable."""

    def point(self, key: int) -> np.ndarray:
        """The current estimate of a point variable (a landmark) [m]."""

    def marginal(self, key: int) -> np.ndarray:
        """The marginal covariance of a variable (its tangent space)."""

    def joint(self, keys: tuple[int, ...]) -> gtsam.JointMarginal:
        """The joint marginal covariance of `keys`."""

    def factors(self) -> gtsam.NonlinearFactorGraph:
        """Every factor the solver holds (removed ones left out)."""

    def params(self) -> gtsam.ISAM2Params:
        """The iSAM2 parameters the solver runs with."""


def isam2_params(relinearize_threshold: float, relinearize_skip: int, partial_check: bool,
                 reuse_slots: bool) -> gtsam.ISAM2Params:
    """The graph's ISAM2Params. `partial_check`: check only the variables of the cliques an update
    touches (measured on MRCLAM landmarks mode: update cost 2.2 s instead of 4.0 s over the run).
    `reuse_slots`: new factors take the slots of removed and marginalised ones; without it, iSAM2's
    index-stable factor arrays grow by a slot per factor ever added (what bounds a fixed-lag run)."""
    params = gtsam.ISAM2Params()
    params.setRelinearizeThreshold(relinearize_threshold)
    params.relinearizeSkip = relinearize_skip
    params.enablePartialRelinearizationCheck = partial_check
    if reuse_slots:
        params.findUnusedFactorSlots = True
    return params


def root_params(update: GraphUpdate) -> gtsam.ISAM2UpdateParams:
    """The ISAM2UpdateParams of an update: its removed factors, and its `root` keys constrained to
    the last elimination group and marked for re-elimination. Marking matters after an update that
    ordered them otherwise (a marginalisation orders by time): iSAM2 reorders only the cliques it
    re-eliminates, so a root key left deep in the tree would stay there; marking one already in the
    root costs nothing (the root is re-eliminated by every update)."""
    params = gtsam.ISAM2UpdateParams()
    params.removeFactorIndices = list(update.remove)
    if update.root:
        groups, marked = gtsam.KeyGroupMap(), gtsam.KeyList()
        for key in update.root:
            groups.insert2(key, 1)
            marked.push_back(key)
        params.constrainedKeys = groups
        params.extraReelimKeys = marked
    return params


def _live_factors(fs: gtsam.NonlinearFactorGraph) -> gtsam.NonlinearFactorGraph:
    """The factors of a solver's index-stable array, without the empty slots of removed ones."""
    graph = gtsam.NonlinearFactorGraph()
    for i in range(fs.size()):
        if fs.exists(i):
            graph.add(fs.at(i))
    return graph


class _SolverReads:
    """The point reads both solvers answer alike (gtsam.ISAM2 and IncrementalFixedLagSmoother have
    the same calculateEstimate*/marginalCovariance): pose [m, rad], point [m], marginal (x, y, theta)."""

    solver: gtsam.ISAM2 | gtsam.IncrementalFixedLagSmoother

    def pose(self, key: int) -> gtsam.Pose2:
        return self.solver.calculateEstimatePose2(key)

    def point(self, key: int) -> np.ndarray:
        return np.asarray(self.solver.calculateEstimatePoint2(key))

    def marginal(self, key: int) -> np.ndarray:
        return self.solver.marginalCovariance(key)


class Isam2Backend(_SolverReads):
    """gtsam.ISAM2 keeping every variable."""

    marginalizes = False

    def __init__(self, params: gtsam.ISAM2Params) -> None:
        self.solver = gtsam.ISAM2(params)

    def update(self, update: GraphUpdate, leaving: Leaving | None = None) -> UpdateResult:
        result = self.solver.update(update.factors, update.values, root_params(update))
        return UpdateResult(tuple(result.getNewFactorsIndices()))

    def relinearize(self) -> None:
        self.solver.update()

    def due(self) -> bool:
        return False

    def joint(self, keys: tuple[int, ...]) -> gtsam.JointMarginal:
        return self.solver.jointMarginalCovariance(list(keys))

    def factors(self) -> gtsam.NonlinearFactorGraph:
        return _live_factors(self.solver.getFactorsUnsafe())

    def params(self) -> gtsam.ISAM2Params:
        return self.solver.params()


class FixedLagBackend(_SolverReads):
    """The fixed-lag smoother (estimator.bounded.FixedLag): variables older than lag_s are
    marginalised, at most every `every_s` of data; the factors include the marginals left by them."""

    marginalizes = True

    def __init__(self, lag_s: float, params: gtsam.ISAM2Params, every_s: float) -> None:
        self.window = FixedLag(lag_s, params, every_s)
        self.solver = self.window.smoother

    def update(self, update: GraphUpdate, leaving: Leaving | None = None) -> UpdateResult:
        window = self.window
        ts, gone = window.plan(dict(update.stamps_ns), update.keep, update.marginalize)
        gone_set = frozenset(gone)
        if leaving is not None:
            # what leaves now or within the next marginalisation (+1 s of margin): the first marginal
            # that deep in the Bayes tree costs tens of ms, the next ones ~0.1 ms, so every key going
            # soon is read in the same update
            leaving(lambda k: k in gone_set or window.goes_within(k, window.every_s + 1.0))
        indices = window.update(update.factors, update.values, root_params(update), ts, gone)
        return UpdateResult(tuple(indices), gone_set, window.horizon_ns)

    def relinearize(self) -> None:
        self.solver.update()  # the smoother's lag is "never" between FixedLag's own updates

    def due(self) -> bool:
        return self.window.is_due()

    def joint(self, keys: tuple[int, ...]) -> gtsam.JointMarginal:
        return self.solver.getISAM2().jointMarginalCovariance(list(keys))

    def factors(self) -> gtsam.NonlinearFactorGraph:
        return _live_factors(self.solver.getFactors())

    def params(self) -> gtsam.ISAM2Params:
        return self.solver.getISAM2().params()


class RecordingBackend:
    """`inner` with its calls appended to `calls` (module docstring) before each is made. Point
    reads are not recorded: the benchmark's replay loop reads poses and marginals only."""

    def __init__(self, inner: Backend, calls: list) -> None:
        self.inner, self.calls = inner, calls
        self.marginalizes = inner.marginalizes
        self.solver = inner.solver

    def update(self, update: GraphUpdate, leaving: Leaving | None = None) -> UpdateResult:
        self.calls.append(("update", update.factors, update.values, list(update.remove)))
        return self.inner.update(update, leaving)

    def relinearize(self) -> None:
        self.calls.append(("update", gtsam.NonlinearFactorGraph(), gtsam.Values(), []))
        self.inner.relinearize()

    def due(self) -> bool:
        return self.inner.due()

    def pose(self, key: int) -> gtsam.Pose2:
        self.calls.append(("read", key))
        return self.inner.pose(key)

    def point(self, key: int) -> np.ndarray:
        return self.inner.point(key)

    def marginal(self, key: int) -> np.ndarray:
        self.calls.append(("cov", key))
        return self.inner.marginal(key)

    def joint(self, keys: tuple[int, ...]) -> gtsam.JointMarginal:
        self.calls.append(("joint", keys))
        return self.inner.joint(keys)

    def factors(self) -> gtsam.NonlinearFactorGraph:
        return self.inner.factors()

    def params(self) -> gtsam.ISAM2Params:
        return self.inner.params()


def make_backend(lag_s: float | None, params: gtsam.ISAM2Params, every_s: float) -> Backend:
    """The fixed-lag backend when `lag_s` is set, else plain iSAM2."""
    return Isam2Backend(params) if lag_s is None else FixedLagBackend(lag_s, params, every_s)


class MarginalCache:
    """The solver's reads between updates, for every part of the graph: marginals read since the
    solver last changed are kept until it changes again (`changed()`): a marginal costs ~0.1 ms, more
    than the rest of an estimate, and estimates and the gate ask for the same latest nodes many times
    between updates. The same array object comes back for a key until then. Values derived from
    those marginals (the gate's carried covariances, estimator.covariances) are kept here too
    (`recall`/`remember`), so that one call drops everything read from the old estimate.

    `backend` can be swapped (`rebind`, the benchmark recorder wrapping the solver): every part
    holding this object then reads through the new one.

    Root keys (`changed(root=...)`, each robot's newest node, which the update kept in the Bayes
    tree's root clique: GraphUpdate.root): the first marginal or joint asked of one of them reads
    ONE joint marginal of all of them, the dense inverse of the root clique's information (a 3N x
    3N problem for N robots), and every later read of any of them, alone or as a pair for the gate,
    is a block of it. A marginal read one key at a time costs the dense work on its path to the
    root and none of it is shared between keys, so N of them an update cost N x O(N^3)."""

    def __init__(self, backend: Backend) -> None:
        self.backend = backend
        self._covs: dict[int, np.ndarray] = {}
        self._joints: dict[tuple[int, ...], gtsam.JointMarginal] = {}
        self._derived: dict[Hashable, object] = {}
        self._root: frozenset[int] = frozenset()
        self._root_keys: tuple[int, ...] = ()
        self._root_joint: gtsam.JointMarginal | None = None

    def rebind(self, backend: Backend) -> None:
        """Read through `backend` from now on (nothing read before is kept)."""
        self.backend = backend
        self.changed()

    def pose(self, key: int) -> gtsam.Pose2:
        """The solver's current estimate of a pose (not cached: a pose read is cheap)."""
        return self.backend.pose(key)

    def point(self, key: int) -> np.ndarray:
        """The solver's current estimate of a point [m] (not cached)."""
        return self.backend.point(key)

    def fresh_marginal(self, key: int) -> np.ndarray:
        """A marginal read from the solver now, bypassing the cache (a read made once per update:
        caching it would only hold memory)."""
        return self.backend.marginal(key)

    def marginal(self, key: int) -> np.ndarray:
        cov = self._covs.get(key)
        if cov is None:
            root = self._fleet_joint(key)
            cov = self._covs[key] = root.at(key, key) if root is not None else self.backend.marginal(key)
        return cov

    def joint(self, keys: tuple[int, ...]) -> gtsam.JointMarginal:
        """The joint marginal of `keys`: the root keys' one when it holds them all (its blocks are
        read with .at(a, b) alike)."""
        joint = self._joints.get(keys)
        if joint is None:
            root = self._fleet_joint(*keys)
            joint = self._joints[keys] = root if root is not None else self.backend.joint(keys)
        return joint

    def in_root(self, keys: tuple[int, ...]) -> bool:
        """Whether every key is a root key (their joint is a block of the root's)."""
        return len(self._root_keys) >= 2 and self._root.issuperset(keys)

    def _fleet_joint(self, *keys: int) -> gtsam.JointMarginal | None:
        """The joint marginal of every root key, read once per update, when `keys` are all root
        keys (and there are at least two of them); else None."""
        if not self.in_root(keys):
            return None
        if self._root_joint is None:
            self._root_joint = self.backend.joint(self._root_keys)
        return self._root_joint

    def recall(self, key: Hashable) -> object | None:
        """A value remembered since the solver last changed, or None."""
        return self._derived.get(key)

    def remember(self, key: Hashable, value: object) -> None:
        """Keep a value computed from this estimate's marginals until the solver changes."""
        self._derived[key] = value

    def changed(self, root: tuple[int, ...] = ()) -> None:
        """The solver changed: forget every read; `root` the keys it now holds in its root clique."""
        self._covs.clear()
        self._joints.clear()
        self._derived.clear()
        self._root_keys, self._root, self._root_joint = tuple(sorted(root)), frozenset(root), None
