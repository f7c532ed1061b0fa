"""One robot's odometry samples and the graph nodes placed on its timeline.

Odometry arrives as intervals [start_ns, end_ns] with a tangent increment xi and covariance S
(factors.odometry.Odometry.increment), kept as rates xi/dt and S/dt. `integrate(t0, t1)` composes
the exact pieces of every interval overlapping [t0, t1] (a piece of duration d is (d xi/dt, d S/dt):
constant twist, white noise), so a node can sit at any exact stamp. A short gap between intervals
(counted in `gaps`: a dropped message, clock jitter) continues the interval before it, its twist and
covariance rate held, as beyond the last interval. A gap longer than `gap_still_ns`, when
`gap_cov_rate` is set, is unknown motion: the robot may have stopped or driven on while it was
silent (a dropped link, a restarted process), a zero-mean random walk whose covariance grows as
gap_cov_rate * duration (additive over a split gap, like every other piece). Standing still with
the odometry's own noise instead would be a confident wrong factor: a robot driving through a
0.95 s dropout put the whole fleet 2 m off.

Composition of pieces T_0n = T_1 ... T_n propagates S <- Ad(T_k^-1) S Ad(T_k^-1)^T + S_k
(factors.odometry.compose), whose closed form is

    S_0n = Ad(P_n^-1) [ sum_k Ad(P_k) S_k Ad(P_k)^T ] Ad(P_n^-1)^T,   P_k = T_1 ... T_k,

and for pieces measured in any fixed frame G (P_k = G_0^-1 G_k) the G_0 cancels: the sum is a
difference of prefix sums W(b) - W(a) of Ad(G_k) S_k Ad(G_k)^T over the track. So the track keeps, at
every interval boundary, the dead-reckoned pose G in a fixed frame (its block's, see below) and W;
an integration is O(log n) (two bisections, two partial pieces) instead of one step per interval.
Prefixes are computed lazily, once per interval, and dropped from an interval inserted out of order
onward, so in-order and out-of-order arrival give bit-identical results. Positions enter Ad, so W
would grow with the square of the distance driven and W(b) - W(a) would lose digits on a long
track: the prefixes restart from the identity every BLOCK intervals (a block's frame is the end of
the block before it), and an integration across blocks composes its per-block parts
(factors.odometry.compose) -- rare, as node-to-node integrations are short.
Covariances are kept as the six distinct entries (a, b, d, e, f, g) of [[a, b, d], [b, e, f], [d, f, g]].
Results are memoised until the odometry changes (`revision` counts the changes): between two odometry
messages a measurement's gate, the node it then gets and the segment that node splits ask for the same
spans; the memoised covariances are read-only.
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass, field

import gtsam
import numpy as np

from fleetloc.factors.odometry import Odometry, adjoint_inverse, compose, compose_xyt

Xyt = tuple[float, float, float]
Sym3 = tuple[float, float, float, float, float, float]  # a, b, d, e, f, g of a symmetric 3x3
#: pose (x, y, theta) and W (Sym3) at a point of the track
State = tuple[float, float, float, float, float, float, float, float, float]
IDENTITY: Xyt = (0.0, 0.0, 0.0)
_ORIGIN: State = (0.0,) * 9
#: intervals per prefix block (~50 s at 20 Hz: within a block the positions stay small)
BLOCK = 1024
#: integrate results memoised at most (between odometry messages a few spans are asked for)
MEMO_MAX = 256


@dataclass
class Track:
    robot: str
    starts: list[int] = field(default_factory=list)
    ends: list[int] = field(default_factory=list)
    rates: list[Xyt] = field(default_factory=list)  # xi / duration [m/s, m/s, rad/s]
    cov_rates: list[Sym3] = field(default_factory=list)  # S / duration [m^2/s, rad^2/s]
    node_stamps: list[int] = field(default_factory=list)
    node_keys: list[int] = field(default_factory=list)
    overlaps: int = 0  # intervals refused for overlapping a known one
    #: a gap longer than this [ns] is unknown motion with covariance rate gap_cov_rate [m^2/s, rad^2/s]
    #: (a 3x3 matrix or Sym3; None: every gap continues the interval before it)
    gap_still_ns: int = 0
    gap_cov_rate: Sym3 | np.ndarray | None = None
    #: bounded mode: the stamp of the oldest node kept once older ones were forgotten (None: none were)
    pruned_until_ns: int | None = None
    #: (twist, covariance rate) of the forgotten gap before the first interval kept (None: none forgotten)
    _lead_gap: tuple[Xyt, Sym3] | None = field(default=None, repr=False, compare=False)
    #: prefix states at the start (after the gap before it) and end of intervals 0 .. len-1
    _ps: list[State] = field(default_factory=list, repr=False, compare=False)
    _pe: list[State] = field(default_factory=list, repr=False, compare=False)
    _base: int = field(default=0, repr=False, compare=False)  # intervals forgotten: index i is block (i + _base) // BLOCK
    #: bumped whenever the odometry changes (integrate's results may then differ: caches check it)
    revision: int = field(default=0, compare=False)
    #: integrate's results since the odometry last changed, (t0, t1) -> (pose, read-only cov or None):
    #: a measurement's gate, the node it then gets and the segment that node splits integrate the
    #: same spans, between two odometry messages
    _memo: dict[tuple[int, int], tuple[Xyt, np.ndarray | None]] = field(default_factory=dict, repr=False,
                                                                         compare=False)

    def __post_init__(self) -> None:
        if self.gap_cov_rate is not None:
            self.gap_cov_rate = sym3(self.gap_cov_rate)
        self.cov_rates = [sym3(c) for c in self.cov_rates]

    # -- odometry -------------------------------------------------------------------------------
    @property
    def gaps(self) -> int:
        """Gaps between the intervals held now (odometry that fills one later removes it)."""
        return sum(self.starts[i] > self.ends[i - 1] for i in range(1, len(self.starts)))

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
        if odo.twist is not None:  # the common case, without numpy: the rates are the twist and PSD
            rate, cov_rate = odo.twist, _psd_sym3(odo.twist_psd_3x3)
        else:
            xi, cov = odo.increment()
            dt = odo.duration_s
            rate, cov_rate = (xi[0] / dt, xi[1] / dt, xi[2] / dt), sym3(cov / dt)
        if i < len(self._pe):
            del self._ps[i:], self._pe[i:]
        self._changed()
        self.starts.insert(i, odo.start_ns)
        self.ends.insert(i, odo.stamp_ns)
        self.rates.insert(i, rate)
        self.cov_rates.insert(i, cov_rate)
        return True

    def integrate(self, t0: int, t1: int, with_cov: bool = True) -> tuple[Xyt, np.ndarray | None]:
        """Relative pose T_{t0}^{-1} T_{t1} from odometry and its tangent covariance (t0 <= t1;
        None unless `with_cov`; read-only: the result is memoised until the odometry changes).

        Before the first interval the robot stands still; beyond the last one the last twist is
        held (extrapolation, for online queries).
        """
        hit = self._memo.get((t0, t1))
        if hit is not None and (hit[1] is not None or not with_cov):
            return hit if with_cov else (hit[0], None)
        pose, cov = self._integrate(t0, t1, with_cov)
        if cov is not None:
            cov.flags.writeable = False  # shared by every caller of the same span
        if len(self._memo) >= MEMO_MAX:
            self._memo.clear()
        self._memo[(t0, t1)] = pose, cov
        return pose, cov

    def _changed(self) -> None:
        """The odometry changed: drop the memoised integrations."""
        self._memo.clear()
        self.revision += 1

    def _integrate(self, t0: int, t1: int, with_cov: bool) -> tuple[Xyt, np.ndarray | None]:
        """integrate() without the memo."""
        if t1 < t0:
            raise ValueError(f"{self.robot}: integrate({t0}, {t1}) runs backwards")
        if t1 == t0 or not self.starts:
            return IDENTITY, np.zeros((3, 3)) if with_cov else None
        starts, ends, n = self.starts, self.ends, len(self.starts)
        i = bisect.bisect_right(ends, t0)  # t0 lies in [start, end) of: interval i or the gap before it
        j = bisect.bisect_left(ends, t1)  # t1 lies in (start, end] of: interval j or the gap before it
        if i == n:  # both beyond the last interval: one extrapolated piece
            return _piece(self.rates[-1], self.cov_rates[-1], (t1 - t0) * 1e-9, with_cov)
        in_gap0, in_gap1 = t0 < starts[i], j == n or t1 <= starts[j]
        if i == j and in_gap0 == in_gap1:  # one piece of one interval or one gap
            rate, cr = self._gap_model(i) if in_gap0 else (self.rates[i], self.cov_rates[i])
            return _piece(rate, cr, (t1 - t0) * 1e-9, with_cov)
        base = self._base
        first_b, last_b = (i + base) // BLOCK, (min(j, n - 1) + base) // BLOCK
        if first_b != last_b:  # compose the parts in each block
            cuts = [ends[(b + 1) * BLOCK - base - 1] for b in range(first_b, last_b)]
            parts = [self._integrate(a, b, with_cov) for a, b in zip([t0, *cuts], [*cuts, t1])]
            pose, cov = parts[0]
            for p, c in parts[1:]:
                pose, cov = compose(pose, cov, p, c) if with_cov else (compose_xyt(pose, p), None)
            return pose, cov
        self._extend(min(j, n - 1))
        # the t0 side: G0 = G(t0); Wa = W at the segment's end less the part of its piece before t0
        if in_gap0:
            end = self._ps[i]
            rate, cr = self._gap_model(i)
            g0 = _advance_pose(end, rate, (t0 - starts[i]) * 1e-9)  # back from the gap's end
            left = starts[i] - t0
        else:
            s = self._ps[i]
            end = self._pe[i]
            g0 = s if t0 == starts[i] else _advance_pose(s, self.rates[i], (t0 - starts[i]) * 1e-9)
            cr, left = self.cov_rates[i], ends[i] - t0
        # the t1 side: the segment's start state and the piece from there to t1
        if j == n:
            s1, rate1, cr1, d1 = self._pe[-1], self.rates[-1], self.cov_rates[-1], t1 - ends[-1]
        elif in_gap1:
            rate1, cr1 = self._gap_model(j)
            s1, d1 = self._block_state_before(j), t1 - ends[j - 1]
        else:
            s1, rate1, cr1, d1 = self._ps[j], self.rates[j], self.cov_rates[j], t1 - starts[j]
        g1 = _advance_pose(s1, rate1, d1 * 1e-9)
        pose = _between(g0, g1)
        if not with_cov:
            return pose, None
        if not in_gap0 and t0 == starts[i]:
            wa = s[3:]
        else:
            wa = _sub(end[3:], _congruence(math.cos(end[2]), math.sin(end[2]), end[0], end[1], _scale(cr, left * 1e-9)))
        w = _sub(s1[3:], wa)
        c, sn = math.cos(g1[2]), math.sin(g1[2])
        tx, ty = -(c * g1[0] + sn * g1[1]), -(-sn * g1[0] + c * g1[1])  # Ad(G1^-1) = Ad(R^T, -R^T t)
        a, b, d, e, f, g = _congruence(c, -sn, tx, ty, w)
        q = _scale(cr1, d1 * 1e-9)
        a, b, d, e, f, g = a + q[0], b + q[1], d + q[2], e + q[3], f + q[4], g + q[5]
        return pose, np.array([[a, b, d], [b, e, f], [d, f, g]])

    def _block_state_before(self, i: int) -> State:
        """The state at the end of interval i - 1 in the frame of interval i's block."""
        return _ORIGIN if (i + self._base) % BLOCK == 0 else self._pe[i - 1]

    def _extend(self, k: int) -> None:
        """Compute the prefix states of intervals up to k (those before are kept)."""
        ps, pe = self._ps, self._pe
        for i in range(len(pe), k + 1):
            if i == 0:
                s = _ORIGIN
            else:
                s = prev = self._block_state_before(i)
                gap = (self.starts[i] - self.ends[i - 1]) * 1e-9
                if gap:
                    rate, cr = self._gap_model(i)
                    s = _add_noise(_advance_pose(prev, rate, gap), prev, _scale(cr, gap))
            dt = (self.ends[i] - self.starts[i]) * 1e-9
            end = _advance_pose(s, self.rates[i], dt)
            ps.append(s)
            pe.append(_add_noise(end, s, _scale(self.cov_rates[i], dt)))

    def _gap_model(self, i: int) -> tuple[Xyt, Sym3]:
        """(twist, covariance rate) of the gap before interval i (see the module docstring); before
        the first interval, unless a forgotten gap is known there, the robot stands still."""
        if i == 0:
            return self._lead_gap if self._lead_gap is not None else (IDENTITY, self.cov_rates[0])
        if self.gap_cov_rate is not None and self.starts[i] - self.ends[i - 1] > self.gap_still_ns:
            return IDENTITY, self.gap_cov_rate
        return self.rates[i - 1], self.cov_rates[i - 1]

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
        t = self.node_stamps[0]
        self.pruned_until_ns = t
        j = min(bisect.bisect_right(self.ends, t), len(self.ends) - 1)  # keep the latest interval
        if j > 0:
            self._lead_gap = self._gap_model(j) if self.starts[j] > self.ends[j - 1] else None
            del self.starts[:j], self.ends[:j], self.rates[:j], self.cov_rates[:j]
            del self._ps[:j], self._pe[:j]
            self._base += j
            self._changed()

    def latest_node_before(self, t_ns: int) -> int | None:
        """Index of the last node at or before t_ns."""
        i = bisect.bisect_right(self.node_stamps, t_ns) - 1
        return i if i >= 0 else None


def sym3(m) -> Sym3:
    """The six distinct entries (a, b, d, e, f, g) of a symmetric 3x3 (matrix, nested sequence or Sym3)."""
    if len(m) == 6:
        return tuple(float(v) for v in m)
    return (float(m[0][0]), float(m[0][1]), float(m[0][2]), float(m[1][1]), float(m[1][2]), float(m[2][2]))


_LAST_PSD: list = [None, None]  # (PSD tuple object, its sym3)


def _psd_sym3(psd) -> Sym3:
    """sym3 of the PSD tuple, reused while consecutive intervals carry the same tuple object (a
    constant noise model); a turn-dependent one (datasets.mrclam) differs per interval."""
    if psd is _LAST_PSD[0]:
        return _LAST_PSD[1]
    out = sym3(psd)
    _LAST_PSD[0], _LAST_PSD[1] = psd, out
    return out


def _scale(m: Sym3, k: float) -> Sym3:
    return m[0] * k, m[1] * k, m[2] * k, m[3] * k, m[4] * k, m[5] * k


def _sub(m: Sym3, n: Sym3) -> Sym3:
    return m[0] - n[0], m[1] - n[1], m[2] - n[2], m[3] - n[3], m[4] - n[4], m[5] - n[5]


def _congruence(c: float, s: float, x: float, y: float, q: Sym3) -> Sym3:
    """A Q A^T for A = Ad(R, t) = [[c, -s, y], [s, c, -x], [0, 0, 1]] (GTSAM Pose2 coordinates)."""
    qa, qb, qd, qe, qf, qg = q
    u0, u1, u2 = c * qa - s * qb + y * qd, c * qb - s * qe + y * qf, c * qd - s * qf + y * qg
    v0, v1, v2 = s * qa + c * qb - x * qd, s * qb + c * qe - x * qf, s * qd + c * qf - x * qg
    return (c * u0 - s * u1 + y * u2, s * u0 + c * u1 - x * u2, u2,
            s * v0 + c * v1 - x * v2, v2, qg)


def _add_noise(at: State, w: State, q: Sym3) -> State:
    """(pose of `at`, W of `w` + Ad(G) Q Ad(G)^T with G the pose of `at`)."""
    x, y, th = at[0], at[1], at[2]
    m = _congruence(math.cos(th), math.sin(th), x, y, q)
    return (x, y, th, w[3] + m[0], w[4] + m[1], w[5] + m[2], w[6] + m[3], w[7] + m[4], w[8] + m[5])


def _advance_pose(s: State | Xyt, rate: Xyt, dt: float) -> Xyt:
    """G Exp(rate * dt) (constant twist for dt seconds from pose G)."""
    vx, vy, w = rate[0] * dt, rate[1] * dt, rate[2] * dt
    if abs(w) < 1e-9:
        px, py = vx, vy
    else:
        sw, cw = math.sin(w), math.cos(w)
        a, b = sw / w, (1.0 - cw) / w
        px, py = a * vx - b * vy, b * vx + a * vy
    c, sn = math.cos(s[2]), math.sin(s[2])
    return s[0] + c * px - sn * py, s[1] + sn * px + c * py, s[2] + w


def _between(a: Xyt, b: Xyt) -> Xyt:
    """T_a^-1 T_b (theta left unwrapped)."""
    c, s = math.cos(a[2]), math.sin(a[2])
    dx, dy = b[0] - a[0], b[1] - a[1]
    return c * dx + s * dy, -s * dx + c * dy, b[2] - a[2]


def _piece(rate: Xyt, cr: Sym3, dt: float, with_cov: bool) -> tuple[Xyt, np.ndarray | None]:
    """One constant-twist piece: Exp(rate * dt) with covariance cr * dt."""
    pose = _advance_pose(IDENTITY, rate, dt)
    if not with_cov:
        return pose, None
    a, b, d, e, f, g = _scale(cr, dt)
    return pose, np.array([[a, b, d], [b, e, f], [d, f, g]])


def pose_after_node(track: Track, i: int, stamp_ns: int, node: gtsam.Pose2,
                    node_cov: np.ndarray | None) -> tuple[gtsam.Pose2, np.ndarray | None]:
    """Node i of `track` (pose `node`, covariance `node_cov`) composed with the odometry from its stamp
    to stamp_ns: T = T_i D, covariance Ad(D^-1) P_i Ad(D^-1)^T + S_D (None without node_cov)."""
    if node_cov is None:
        delta, _ = track.integrate(track.node_stamps[i], stamp_ns, with_cov=False)
        return node.compose(gtsam.Pose2(*delta)), None
    delta, _, cov = carry_covariance(track, i, stamp_ns, node_cov)
    return node.compose(gtsam.Pose2(*delta)), cov


def carry_covariance(track: Track, i: int, stamp_ns: int,
                     node_cov: np.ndarray) -> tuple[Xyt, np.ndarray, np.ndarray]:
    """(D, Ad(D^-1), covariance) of node i of `track` carried by the odometry D from its stamp to
    stamp_ns: an error d_i of the node maps to Ad(D^-1) d_i at stamp_ns, so the covariance is
    Ad(D^-1) P_i Ad(D^-1)^T + S_D (S_D the odometry's own, independent of everything else)."""
    delta, dcov = track.integrate(track.node_stamps[i], stamp_ns)
    adj = adjoint_inverse(*delta)
    return delta, adj, adj @ node_cov @ adj.T + dcov
