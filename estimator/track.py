"""One robot's odometry samples and the graph nodes placed on its timeline.

Odometry arrives as intervals [start_ns, end_ns] with a tangent increment xi and covariance S
(factors.odometry.Odometry.increment), kept as rates xi/dt and S/dt. `integrate(t0, t1)` composes
the exact pieces of every interval overlapping [t0, t1] (a piece of duration d is (d xi/dt, d S/dt):
constant twist, white noise), so a node can sit at any exact stamp. Integrations from the same
start resume where the previous one left off (the same arithmetic, remembered per start). A gap between intervals (counted
in `gaps`) counts as standing still with the covariance rate of the interval after it, unless it is
longer than `gap_still_ns` and `gap_cov_rate` is set: the robot may have moved while it was silent
(a dropped link, a restarted process), so the gap is unknown motion, a zero-mean random walk whose
covariance grows as gap_cov_rate * duration (additive over a split gap, like every other piece).

The covariance of the composition T_0n = T_1 ... T_n follows the recursion of
factors.odometry.compose, evaluated in plain floats (`chain_state`; the per-piece numpy 3x3 products
dominated replay time).
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass, field

import numpy as np

from fleetloc.factors.odometry import Odometry, exp_xyt

Xyt = tuple[float, float, float]
IDENTITY: Xyt = (0.0, 0.0, 0.0)
#: integrations from this many distinct start stamps are remembered (Track.integrate): the gate reads
#: from the last node in iSAM2, new nodes from the newest node, estimates from the latest node
_MEMO_SLOTS = 4


@dataclass
class Track:
    robot: str
    starts: list[int] = field(default_factory=list)
    ends: list[int] = field(default_factory=list)
    rates: list[tuple[float, float, float]] = field(default_factory=list)  # xi / duration [unit / s]
    cov_rates: list[np.ndarray] = field(default_factory=list)  # S / duration [unit^2 / s]
    node_stamps: list[int] = field(default_factory=list)
    node_keys: list[int] = field(default_factory=list)
    gaps: int = 0
    overlaps: int = 0
    #: a gap longer than this [ns] is unknown motion with covariance rate gap_cov_rate [m^2/s, rad^2/s]
    #: (None: every gap is standing still)
    gap_still_ns: int = 0
    gap_cov_rate: np.ndarray | None = None
    #: bounded mode: the stamp of the oldest node kept once older ones were forgotten (None: none were)
    pruned_until_ns: int | None = None
    #: t0 -> (t, chain state at t) of the last integrations with covariance from t0 (see integrate);
    #: dropped when odometry before t arrives or is forgotten
    _memo: dict[int, tuple] = field(default_factory=dict, repr=False, compare=False)

    # -- odometry -------------------------------------------------------------------------------
    @property
    def first_ns(self) -> int | None:
        return self.starts[0] if self.starts else None

    @property
    def covered_until_ns(self) -> int | None:
        """End of the latest odometry interval (the robot's motion is known up to here)."""
        return self.ends[-1] if self.ends else None

    def add(self, odo: Odometry) -> bool:
        """Insert an interval in time order; refuse one that overlaps a known interval."""
        i = bisect.bisect_left(self.starts, odo.start_ns)
        if (i > 0 and self.ends[i - 1] > odo.start_ns) or (i < len(self.starts) and self.starts[i] < odo.stamp_ns):
            self.overlaps += 1
            return False
        if i > 0 and self.ends[i - 1] < odo.start_ns:
            self.gaps += 1
        if self._memo:
            for t0 in [t0 for t0, (t, _) in self._memo.items() if odo.start_ns < t]:
                del self._memo[t0]
        if odo.twist is not None:  # the common case, without numpy: the rates are the twist and PSD
            rate, cov_rate = odo.twist, _psd_array(odo.twist_psd_3x3)
        else:
            xi, cov = odo.increment()
            dt = odo.duration_s
            rate, cov_rate = (xi[0] / dt, xi[1] / dt, xi[2] / dt), cov / dt
        self.starts.insert(i, odo.start_ns)
        self.ends.insert(i, odo.stamp_ns)
        self.rates.insert(i, rate)
        self.cov_rates.insert(i, cov_rate)
        return True

    def integrate(self, t0: int, t1: int, with_cov: bool = True) -> tuple[Xyt, np.ndarray | None]:
        """Relative pose T_{t0}^{-1} T_{t1} from odometry and its tangent covariance (t0 <= t1;
        None unless `with_cov`: the pose alone is about half the work).

        Beyond the last interval the last twist is held (extrapolation, for online queries).
        """
        if t1 <= t0 or not self.starts:
            return IDENTITY, np.zeros((3, 3)) if with_cov else None
        pieces: list[tuple[float, tuple[float, float, float], np.ndarray]] = []  # (seconds, rate, cov rate)
        t, state = t0, None
        memo = self._memo.get(t0) if with_cov else None
        if memo is not None and memo[0] <= t1:
            t, state = memo  # resume at the last boundary the previous integration from t0 passed
        i = bisect.bisect_right(self.ends, t)
        n = len(self.starts)
        last_start = t
        while t < t1:
            last_start = t
            if i >= n:  # extrapolate with the last twist
                pieces.append(((t1 - t) * 1e-9, self.rates[-1], self.cov_rates[-1]))
                break
            s, e = self.starts[i], self.ends[i]
            if t < s:  # gap: standing still, or unknown motion if it is long
                stop = min(s, t1)
                pieces.append(((stop - t) * 1e-9, IDENTITY, self._gap_cov_rate(i)))
            else:
                stop = min(e, t1)
                pieces.append(((stop - t) * 1e-9, self.rates[i], self.cov_rates[i]))
                i += 1
            t = stop
        if not with_cov:
            return chain_pose(pieces), None
        if not pieces:  # resumed exactly at t1
            return _result(state)
        # remember the state at the start of the last piece: a later integration from t0 to a t1
        # beyond it repeats the same pieces up to there, so resuming gives the same arithmetic
        boundary = chain_state(pieces[:-1], state)
        if t0 not in self._memo and len(self._memo) >= _MEMO_SLOTS:
            del self._memo[next(iter(self._memo))]  # the oldest start
        self._memo[t0] = (last_start, boundary)
        return _result(chain_state(pieces[-1:], boundary))

    def _gap_cov_rate(self, i: int) -> np.ndarray:
        """Covariance rate of the gap before interval i (see the module docstring)."""
        if self.gap_cov_rate is not None and i > 0 and self.starts[i] - self.ends[i - 1] > self.gap_still_ns:
            return self.gap_cov_rate
        return self.cov_rates[i]

    # -- nodes ----------------------------------------------------------------------------------
    def node_at(self, t_ns: int) -> int | None:
        i = bisect.bisect_left(self.node_stamps, t_ns)
        if i < len(self.node_stamps) and self.node_stamps[i] == t_ns:
            return self.node_keys[i]
        return None

    def neighbours(self, t_ns: int) -> tuple[int | None, int | None]:
        """Indices of the nodes just before and just after t_ns (no node at t_ns)."""
        i = bisect.bisect_left(self.node_stamps, t_ns)
        return (i - 1 if i > 0 else None), (i if i < len(self.node_stamps) else None)

    def insert_node(self, t_ns: int, key: int) -> None:
        i = bisect.bisect_left(self.node_stamps, t_ns)
        self.node_stamps.insert(i, t_ns)
        self.node_keys.insert(i, key)

    def forget_nodes(self, m: int) -> None:
        """Forget the m oldest nodes and the odometry that ends at or before the oldest node kept
        (integrate() from a kept node never reads it). At least one node is kept."""
        m = min(m, len(self.node_keys) - 1)
        if m <= 0:
            return
        del self.node_stamps[:m], self.node_keys[:m]
        self._memo.clear()
        t = self.node_stamps[0]
        self.pruned_until_ns = t
        j = min(bisect.bisect_right(self.ends, t), len(self.ends) - 1)  # keep the latest interval
        if j > 0:
            del self.starts[:j], self.ends[:j], self.rates[:j], self.cov_rates[:j]

    def latest_node_before(self, t_ns: int) -> int | None:
        """Index of the last node at or before t_ns."""
        i = bisect.bisect_right(self.node_stamps, t_ns) - 1
        return i if i >= 0 else None


_PSD_CACHE: dict[int, tuple[object, np.ndarray]] = {}


def _psd_array(psd) -> np.ndarray:
    """The PSD tuple as an array, shared between the many intervals that carry the same tuple object."""
    hit = _PSD_CACHE.get(id(psd))
    if hit is not None and hit[0] is psd:
        return hit[1]
    arr = np.asarray(psd, dtype=float)
    if len(_PSD_CACHE) > 1024:
        _PSD_CACHE.clear()
    _PSD_CACHE[id(psd)] = (psd, arr)
    return arr


def chain_pose(pieces: list[tuple[float, tuple[float, float, float], np.ndarray]]) -> Xyt:
    """The pose part of chain_state() alone (the same arithmetic)."""
    x = y = th = 0.0
    for dt, r, _ in pieces:
        px, py, pth = exp_xyt((r[0] * dt, r[1] * dt, r[2] * dt))
        c, s_ = math.cos(th), math.sin(th)
        x, y, th = x + c * px - s_ * py, y + s_ * px + c * py, th + pth
    return x, y, th


State = tuple[float, float, float, float, float, float, float, float, float]  # x, y, th, S's a b d e f g


def _result(state: State | None) -> tuple[Xyt, np.ndarray]:
    if state is None:
        return IDENTITY, np.zeros((3, 3))
    x, y, th, a, b, d, e, f, g = state
    return (x, y, th), np.array([[a, b, d], [b, e, f], [d, f, g]])


def chain_state(pieces: list[tuple[float, tuple[float, float, float], np.ndarray]],
                state: State | None = None) -> State:
    """Compose constant-twist pieces (seconds, rate, cov rate) onto `state` (x, y, theta and the six
    distinct entries of the symmetric covariance; None: the identity with zero covariance).

    The recursion S <- Ad(T_k^-1) S Ad(T_k^-1)^T + S_k (factors.odometry.compose), in plain floats:
    for the few pieces a node-to-node integration has, several times cheaper than numpy's per-call
    overhead."""
    x, y, th, a, b, d, e, f, g = state if state is not None else (0.0,) * 9  # S = [[a, b, d], [b, e, f], [d, f, g]]
    for dt, r, cr in pieces:
        px, py, pth = exp_xyt((r[0] * dt, r[1] * dt, r[2] * dt))
        c, s_ = math.cos(th), math.sin(th)
        x, y, th = x + c * px - s_ * py, y + s_ * px + c * py, th + pth
        # A = Ad(T_k^-1) = [[p, q, u], [-q, p, v], [0, 0, 1]] (factors.odometry.adjoint_inverse)
        p, q = math.cos(pth), math.sin(pth)
        u = -(-q * px + p * py)
        v = p * px + q * py
        r00, r01, r02 = p * a + q * b + u * d, p * b + q * e + u * f, p * d + q * f + u * g
        r10, r11, r12 = -q * a + p * b + v * d, -q * b + p * e + v * f, -q * d + p * f + v * g
        a, b, d = r00 * p + r01 * q + r02 * u, -r00 * q + r01 * p + r02 * v, r02
        e, f = -r10 * q + r11 * p + r12 * v, r12
        a += cr[0, 0] * dt
        b += cr[0, 1] * dt
        d += cr[0, 2] * dt
        e += cr[1, 1] * dt
        f += cr[1, 2] * dt
        g += cr[2, 2] * dt
    return x, y, th, a, b, d, e, f, g
