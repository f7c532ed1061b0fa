"""Per-robot admission budget: token buckets per robot (observations, bytes) and a fleet-wide share.

Why: the server drains one Zenoh FIFO channel shared by every robot. A robot publishing at maximum
rate (congestion control BLOCK) keeps it full, every other robot's samples queue behind its own, and
what it gets accepted costs the estimator (decoding, the log, the graph) in proportion. The budget
bounds what one robot, and what all robots together, can make the server do; it is checked on the
key's robot id and the payload's length alone, before anything is decoded or copied, so a refused
sample costs ~1 us of the worker (the fast path in `take`), and 80,000 refused samples a second fit
beside a fleet (`fleetloc bench flood`).

Maths (per robot, two buckets refilled continuously on the monotonic clock, t in seconds, with
L = the level in force, min(rate_hz, the fleet's max-min level) below):

    obs(t)   = min(L * burst_s,                           obs(t0)   + L * (t - t0))
    bytes(t) = min(max(bytes_per_s * burst_s, max_bytes), bytes(t0) + bytes_per_s * (t - t0))

A sample of n bytes is admitted when obs >= 1 and bytes >= n, and then takes 1 and n from them; a
refused sample takes nothing (a robot over its budget gets exactly its rate through, however fast it
sends). So over any T seconds a robot gets at most L * (burst_s + T) observations and
bytes_per_s * (burst_s + T) + max_bytes bytes admitted; the bytes bucket holds at least one largest
message (`max_bytes`, the codec's limit), so any valid message can pass. A robot not tracked yet
starts with share_every_s * L + 1 observations, not a full bucket: ten flooders starting at once
would otherwise be ten bursts of estimator work at once (measured: p99 2.7 s); it fills up while the
robot sends below its rate.

Fleet share: every share_every_s the offered rates d_i of the robots (refused samples included) over
the window that ended give the max-min level of fleet_rate_hz (water_level: sum_i min(d_i, L) =
fleet_rate_hz, L = inf when everything fits). A robot asking for less than L is never limited; the
heavier ones get L each, and no robot less than min_rate_hz (DEFAULT_MIN_RATE_HZ, 50 obs/s): a fleet
of 100 real robots at 25 obs/s asks twice the fleet share and is not cut. Without it, N flooders would each get rate_hz, which the estimator cannot
absorb for N = 10 (measured: 10 x 260 obs/s admitted beside 20 robots at 25 obs/s, p99 1.6 s against
0.13 s calm); with it they share what the fleet leaves.

Defaults (DEFAULT_RATE_HZ, DEFAULT_BYTES_PER_S, DEFAULT_BURST_S, DEFAULT_FLEET_RATE_HZ) and why: a
real robot publishes 20-100 Hz of odometry plus tens of Hz of measurements, ~300-400 bytes each. The
heaviest streams the project replays are at `--speed 10`: MRCLAM ~240 obs/s per robot on average,
up to ~800 in one second, ~370 bytes each (~300 kB/s at the peak), 924 obs/s for the team (1,438 in
its busiest second); TIERS 1,165 obs/s for the team. 1000 obs/s and 1 MB/s per robot with a 1 s
burst, and 1,200 obs/s for the fleet, admit all of those without a single refusal
(tests/transports/test_budget.py replays both; the fleet share alone refuses TIERS below ~1,100),
10-50x a real robot per robot and 2.4x the 20-robot fleet of `fleetloc bench load`. The fleet figure
is what this 2-core server absorbs with the normal robots' latency holding beside 10 flooders
(bench flood, 20 s runs: 1,000 -> p99 1.1x calm, 1,500 -> 1.5-2.2x, 3,000 -> 12x); raise it
(`fleetloc serve --fleet-rate-hz`) on a bigger machine.

Memory: at most `max_robots` robots are tracked. Past that, robots idle for refill_s (their buckets
full: forgetting one makes it start again as a new robot, with no more than it had) are dropped
first, then the least recently seen (a dropped active robot starts again with a new robot's small
bucket: the price of bounded memory under many ids, which only an ACL on robot ids prevents).

Refusal notices: a refused sample is counted; `notices(now)` says, per robot, how many were refused
since its last notice, at most once per `notice_every_s`, so the refusals sent back never become a
flood of their own.
"""

from __future__ import annotations

import math

#: observations per second per robot (see the module docstring for why)
DEFAULT_RATE_HZ = 1000.0
#: payload bytes per second per robot
DEFAULT_BYTES_PER_S = 1_000_000.0
#: seconds of the rate a robot may send at once (the buckets' depth)
DEFAULT_BURST_S = 1.0
#: robots whose buckets are kept at once
DEFAULT_MAX_ROBOTS = 4096
#: observations per second the whole fleet gets admitted while robots ask for more (the max-min share)
DEFAULT_FLEET_RATE_HZ = 1200.0
#: observations per second every robot gets whatever the fleet share says: a real robot sends 20-100 Hz
#: of odometry plus tens of Hz of measurements, so a fleet of 100 robots at 25 obs/s (2,500 obs/s,
#: above the fleet share) is never cut; the share only cuts the robots asking for more than this
DEFAULT_MIN_RATE_HZ = 50.0


def water_level(demands: list[float], capacity: float) -> float:
    """The max-min fair level L of `capacity` among `demands` (rates): sum(min(d, L)) = capacity, so
    every demand below L is met in full and the others get L each; inf when the demands fit."""
    ds = sorted(demands)
    remaining = capacity
    for i, d in enumerate(ds):
        share = remaining / (len(ds) - i)
        if d > share:
            return share
        remaining -= d
    return math.inf


class RobotBudget:
    """Token buckets per robot (module docstring). Not thread-safe: the server's worker owns it.

    rate_hz, bytes_per_s: sustained budget per robot (math.inf: no limit on that one)
    fleet_rate_hz:  observations per second for all robots together while some ask for more: every
                    share_every_s the robots' offered rates d_i (refused samples included) give the
                    max-min level L (water_level), and each robot's rate is min(rate_hz, max(L,
                    min_rate_hz)) until the next one (math.inf: no fleet limit)
    min_rate_hz:    the rate no fleet share cuts a robot below (a fleet of many real robots is not
                    throttled; invented robot ids can then exceed the fleet share, which only an ACL
                    on robot ids prevents)
    burst_s:        depth of both buckets in seconds of their rate
    max_bytes:      the bytes bucket holds at least this much (the largest valid message)
    notice_every_s: at most one refusal notice per robot this often
    max_robots:     robots tracked at once (bounded memory, see the module docstring)
    """

    __slots__ = ("rate_hz", "bytes_per_s", "burst_s", "obs_cap", "bytes_cap", "notice_every_s", "max_robots",
                 "refill_s", "fleet_rate_hz", "min_rate_hz", "share_every_s", "level", "level_cap", "_share_t", "_next_share",
                 "_state", "_owed", "refused")

    def __init__(self, rate_hz: float = DEFAULT_RATE_HZ, bytes_per_s: float = DEFAULT_BYTES_PER_S, *,
                 burst_s: float = DEFAULT_BURST_S, max_bytes: int = 64 * 1024, notice_every_s: float = 0.2,
                 max_robots: int = DEFAULT_MAX_ROBOTS, fleet_rate_hz: float = DEFAULT_FLEET_RATE_HZ,
                 share_every_s: float = 0.1, min_rate_hz: float = DEFAULT_MIN_RATE_HZ) -> None:
        for name, v in (("rate_hz", rate_hz), ("bytes_per_s", bytes_per_s), ("burst_s", burst_s),
                        ("fleet_rate_hz", fleet_rate_hz), ("share_every_s", share_every_s),
                        ("min_rate_hz", min_rate_hz)):
            if not (isinstance(v, (int, float)) and v > 0):  # NaN fails too
                raise ValueError(f"{name}={v!r}: must be a number > 0")
        if not (isinstance(max_robots, int) and max_robots >= 2):
            raise ValueError(f"max_robots={max_robots!r}: must be a whole number >= 2")
        self.rate_hz, self.bytes_per_s, self.burst_s = float(rate_hz), float(bytes_per_s), float(burst_s)
        self.obs_cap = max(1.0, self.rate_hz * self.burst_s)
        self.bytes_cap = max(self.bytes_per_s * self.burst_s, float(max_bytes))
        self.notice_every_s = notice_every_s
        self.max_robots = max_robots
        #: seconds after which an idle robot's buckets are both full again (0 for an unlimited one)
        self.refill_s = max(self.obs_cap / self.rate_hz if math.isfinite(self.rate_hz) else 0.0,
                            self.bytes_cap / self.bytes_per_s if math.isfinite(self.bytes_per_s) else 0.0)
        self.fleet_rate_hz, self.share_every_s = float(fleet_rate_hz), float(share_every_s)
        self.min_rate_hz = min(float(min_rate_hz), self.rate_hz)
        #: the observation rate [1/s] each robot gets now, min(rate_hz, the fleet's max-min level)
        self.level = self.rate_hz
        self.level_cap = self.obs_cap
        self._share_t: float | None = None  # start of the window the offered rates are counted over
        self._next_share = math.inf
        #: robot -> [obs tokens, byte tokens, last refill time, refused since last notice, last notice time,
        #:           samples offered in this share window, time before which it has no observation token]
        self._state: dict[str, list] = {}
        #: robots with refusals not yet noticed (insertion-ordered set)
        self._owed: dict[str, None] = {}
        #: samples refused in total
        self.refused = 0

    @property
    def unlimited(self) -> bool:
        """True when nothing is limited, per robot or for the fleet (the server then skips the check)."""
        return math.isinf(self.rate_hz) and math.isinf(self.bytes_per_s) and math.isinf(self.fleet_rate_hz)

    def __len__(self) -> int:
        return len(self._state)

    def take(self, robot: str, nbytes: int, now: float) -> bool:
        """Admit one sample of `nbytes` bytes of `robot` at monotonic time `now` [s]: True (within the
        budget; the tokens are taken) or False (over it; counted for the robot's next notice).

        Fast path for a flooder: a refused robot's state records when its next observation token is
        due; until then a sample is refused on one comparison (~1 us: at 100,000 samples/s this is
        what the server spends on a flood)."""
        st = self._state.get(robot)
        if st is not None and now < st[6]:
            st[5] += 1
            st[3] += 1
            self.refused += 1
            if st[3] == 1:
                self._owed[robot] = None
            return False
        if now >= self._next_share:
            self._reshare(now)
        if st is None:
            if len(self._state) >= self.max_robots:
                self._shrink(now)
            st = self._state[robot] = [self.level * self.share_every_s + 1.0, self.bytes_cap, now, 0, -math.inf, 0, now]
            if self._share_t is None and math.isfinite(self.fleet_rate_hz):
                self._share_t, self._next_share = now, now + self.share_every_s
        else:
            dt = now - st[2]
            if dt > 0:
                tokens = st[0] + self.level * dt
                st[0] = tokens if tokens < self.level_cap else self.level_cap
                tokens = st[1] + self.bytes_per_s * dt
                st[1] = tokens if tokens < self.bytes_cap else self.bytes_cap
                st[2] = now
        st[5] += 1
        if st[0] >= 1.0 and st[1] >= nbytes:
            st[0] -= 1.0
            st[1] -= nbytes
            return True
        if st[0] < 1.0:
            st[6] = now + (1.0 - st[0]) / self.level
        st[3] += 1
        self.refused += 1
        self._owed[robot] = None
        return False

    def notices(self, now: float) -> list[tuple[str, int, float]]:
        """(robot, refused since its last notice, seconds since that notice or inf) for each robot owed
        one whose last notice is at least notice_every_s old; those counts are reset."""
        if now >= self._next_share:  # also here: a fleet of flooders alone never reaches take's slow path
            self._reshare(now)
        out = []
        for robot in list(self._owed):
            st = self._state.get(robot)
            if st is None:  # forgotten meanwhile (_shrink)
                del self._owed[robot]
                continue
            since = now - st[4]
            if since >= self.notice_every_s:
                out.append((robot, st[3], since))
                st[3], st[4] = 0, now
                del self._owed[robot]
        return out

    def _reshare(self, now: float) -> None:
        """New level from the offered rates of the window that ends now (module docstring); O(n log n)
        in the robots tracked, once per share_every_s."""
        window = now - self._share_t
        demands = []
        for st in self._state.values():
            if st[5]:
                demands.append(st[5] / window)
                st[5] = 0
        self.level = max(1.0, self.min_rate_hz, min(self.rate_hz, water_level(demands, self.fleet_rate_hz)))
        self.level_cap = max(1.0, self.level * self.burst_s)
        self._share_t, self._next_share = now, now + self.share_every_s

    def _shrink(self, now: float) -> None:
        """Forget robots down to half of max_robots: first those whose buckets have refilled (idle for
        refill_s: forgetting one makes it start again as a new robot, with no more than it had) and
        who are owed no notice, then the least recently seen (a robot sending all along keeps its
        empty bucket). O(n log n) once per max_robots / 2 new ids. Seen = its last refill, or the
        end of its last refusal's wait (the fast path updates nothing else)."""
        keep = self.max_robots // 2
        state = self._state
        for robot in [r for r, st in state.items()
                      if now - max(st[2], st[6]) >= self.refill_s and r not in self._owed]:
            del state[robot]
        excess = len(state) - keep
        if excess > 0:
            for robot in sorted(state, key=lambda r: max(state[r][2], state[r][6]))[:excess]:
                del state[robot]
                self._owed.pop(robot, None)
