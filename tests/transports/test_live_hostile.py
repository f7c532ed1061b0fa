"""A live server on loopback fed a simulated team interleaved with 20,000 hostile payloads (deep
nesting, distinct bad values, 40 KB values, garbage bytes, future stamps, forged robots, oversized),
published raw on the fleet's observation keys, against the same team without them. The server stays
up, every hostile payload is refused by validation (no internal error), its refusal counter keeps a
bounded number of keys, RSS stays bounded, and the valid observations' log and estimates are those
of the run without the garbage."""

from __future__ import annotations

import json
import random
import threading
import time

import numpy as np
import zenoh

from live_helpers import FLEET, clients, endpoint_of, final_xyt, scene, server, wait_until
from fleetloc.estimator.fusion import FusionCore
from fleetloc.factors import codec
from fleetloc.factors.base import Observation
from fleetloc.transports import refusals
from fleetloc.transports.mcap_read import read_observations
from fleetloc.transports.streamer import robots_of, stream
from fleetloc.transports.wal import replay_wal
from fleetloc.transports.zenoh_keys import FleetKeys
from fleetloc.transports.zenoh_session import SessionOptions, open_session

KEYS = FleetKeys(FLEET)
N_HOSTILE = 20_000
#: hostile payloads put before the team starts: the allocators' high-water mark of a burst of them
N_WARMUP = 10_000
#: RSS growth allowed from after the warm-up to after the 20,000 hostile payloads and the team [MB].
#: Nothing is kept per payload (the refusal counter is bounded, checked below by its keys), so what
#: RSS adds is transient: the samples Zenoh queued while the worker was behind (at most queue_size of
#: them, here up to all 20,000 at ~1.3 KB, copied on the way) and what the allocators keep of that
#: high-water mark: 26 to 99 MB measured on a loaded 2-core machine (the clean run: +6 MB). The bound
#: is above that spread; three 20,000-payload bursts on one session measured +53, +18, +0 MB: a plateau.
RSS_GROWTH_MAX_MB = 150.0


def _rss_mb() -> float:
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    raise AssertionError("no VmRSS in /proc/self/status")


def hostile(sc, n: int, seed: int = 21) -> list[tuple[str, bytes]]:
    """`n` (key, payload) pairs that must all be refused, each of a distinct bad value where it has
    one (a server keying anything by the value grows with n)."""
    rng = random.Random(seed)
    templates = [codec.to_dict(o) for o in sc.observations[:50]]
    out = []
    for i in range(n):
        t = dict(rng.choice(templates), boot_id=f"hostile{i}", seq=i)
        if i % 4:  # most on ids of robots that are not in the team (each with its own budget)
            t["robot"] = f"h{i % 16}"
            if t.get("target") == t["robot"]:
                t["target"] = "r0"
        key = KEYS.obs(t["robot"], t["kind"])
        how = i % 12
        if how == 0:
            payload = b"[" * 990 + b"]" * 990  # 2 KB of nested empty arrays: deep, and no observation
        elif how == 1:
            payload = b"[" * 1000 + json.dumps(t).encode() + b"]" * 1000
        elif how == 2:
            payload = json.dumps(dict(t, seq=-1 - i)).encode()
        elif how == 3:
            payload = json.dumps(dict(t, stamp_ns=f"t{i}")).encode()
        elif how == 4:
            payload = json.dumps(dict(t, robot=f"bad id {i}")).encode()
        elif how == 5:
            payload = json.dumps(dict(t, boot_id="b" * (40_000 if i % 240 == 5 else 200) + str(i))).encode()
        elif how == 6:
            payload = b"\x00" + bytes(rng.randrange(256) for _ in range(rng.randrange(1, 200)))
        elif how == 7:
            payload = json.dumps(dict(t, stamp_ns=time.time_ns() + 3600 * 10**9 + i)).encode()
        elif how == 8:
            payload = json.dumps(dict(t, stamp_ns=2**63 + i)).encode()  # beyond int64 nanoseconds
        elif how == 9:
            other = "r1" if t["robot"] == "r0" else "r0"
            payload = json.dumps(t).encode()
            key = KEYS.obs(other, t["kind"])  # another robot's key: forged
        elif how == 10:
            payload = json.dumps(dict(t, **{f"x{i}": 1})).encode()
        else:
            payload = json.dumps(dict(t, kind=f"k{i}" + "\u00e9" * rng.randrange(50))).encode() \
                if i % 240 else b" " * (codec.MAX_MESSAGE_BYTES + 1)
        out.append((key, payload))
    return out


class RawPublisher:
    """A plain Zenoh session putting raw payloads (BLOCK: none dropped on the way), one session for
    the whole run (each new session costs the process its own native buffers)."""

    def __init__(self, endpoint: str) -> None:
        self.session = open_session(SessionOptions(mode="client", connect=(endpoint,)))
        self._pubs: dict[str, zenoh.Publisher] = {}

    def put_all(self, items: list[tuple[str, bytes]]) -> None:
        for key, payload in items:
            pub = self._pubs.get(key)
            if pub is None:
                pub = self._pubs[key] = self.session.declare_publisher(
                    key, congestion_control=zenoh.CongestionControl.BLOCK, reliability=zenoh.Reliability.RELIABLE)
            pub.put(payload)

    def close(self) -> None:
        self.session.close()


def _handled(srv) -> int:
    """Observation samples the server took off its channel: handled, or dropped over a budget."""
    return srv.stats.counts["received"] + srv.stats.counts.get("over_budget", 0)


def run(tmp_path, sc, warmup: list[tuple[str, bytes]], garbage: list[tuple[str, bytes]]):
    """Serve `sc` on a fresh server, `warmup` put before the team starts and `garbage` while it
    streams: its live estimates, stats, RSS growth [MB] over the streaming, log directory and config."""
    log_dir = tmp_path / ("hostile" if garbage else "clean")
    srv = server(log_dir, sc)
    robots = robots_of(sc.observations)
    raw = RawPublisher(endpoint_of(srv))
    try:
        cs = clients(endpoint_of(srv), robots)
        raw.put_all(warmup)
        assert wait_until(lambda: _handled(srv) >= len(warmup), 60.0) and srv.wait_idle(20.0)
        rss0 = _rss_mb()
        sender = threading.Thread(target=raw.put_all, args=(garbage,), daemon=True)
        sender.start()
        stream(sc.observations, cs, speed=4.0)
        sender.join(60.0)
        assert not sender.is_alive()
        assert all(c.wait_acked(60.0) for c in cs.values())
        assert wait_until(lambda: _handled(srv) >= len(sc.observations) + len(warmup) + len(garbage), 60.0)
        assert srv.wait_idle(20.0)
        rss1 = _rss_mb()
        for c in cs.values():
            c.close()
        assert not srv.failed.is_set() and srv.error is None, srv.error
        live = final_xyt(srv.core, robots)
        stats = (dict(srv.stats.counts), dict(srv.stats.reasons))
        cfg = srv.core.config
    finally:
        raw.close()
        srv.stop()
    return live, stats, rss1 - rss0, log_dir, cfg


def _content(obs: Observation) -> str:
    """An observation without its boot id (each run's clients boot anew; their seqs are the same)."""
    d = codec.to_dict(obs)
    d.pop("boot_id")
    return json.dumps(d, sort_keys=True)


def _fused(observations: list[Observation], cfg) -> dict[str, np.ndarray]:
    """The observations fused in one deterministic order and one step (stamp, robot, seq)."""
    core = FusionCore(cfg)
    for o in sorted(observations, key=lambda o: (o.stamp_ns, o.robot, o.seq)):
        core.accept(o)
    core.step(max(o.stamp_ns for o in observations))
    return final_xyt(core, sorted({o.robot for o in observations if o.robot in core.robots}))


def test_20000_hostile_payloads_change_nothing_and_keep_memory_bounded(tmp_path):
    sc = scene(n=3, duration_s=6.0)
    garbage = hostile(sc, N_WARMUP + N_HOSTILE)
    warmup, garbage = garbage[:N_WARMUP], garbage[N_WARMUP:]
    assert len(garbage) >= 20_000
    clean_live, (clean_counts, _), clean_growth, clean_log, cfg = run(tmp_path, sc, [], [])
    print(f"clean run: RSS +{clean_growth:.1f} MB")
    live, (counts, reasons), rss_growth, log_dir, _ = run(tmp_path, sc, warmup, garbage)
    print(f"hostile run: RSS +{rss_growth:.1f} MB over {len(garbage)} payloads past the warm-up; {counts}; "
          f"{len(reasons)} reason classes: {reasons}")

    # up, and every hostile payload refused by validation or admission (or dropped over its robot's
    # budget), not by an internal error
    assert counts.get("internal_errors", 0) == 0 and counts.get("errors", 0) == 0, counts
    assert counts["rejected"] >= counts["received"] - len(sc.observations) - counts.get("duplicate", 0), counts
    # bounded bookkeeping: a few dozen reason classes for 30,000 distinct bad values
    assert refusals.OTHER not in reasons and len(reasons) < 50, sorted(reasons)
    assert sum(reasons.values()) == counts["rejected"]
    assert rss_growth < RSS_GROWTH_MAX_MB, f"RSS grew {rss_growth:.1f} MB over {len(garbage)} hostile payloads"

    # the log holds exactly the valid observations of the clean run, nothing of the garbage ...
    clean_obs, obs = list(read_observations(clean_log)), list(read_observations(log_dir))
    assert sorted(map(_content, obs)) == sorted(map(_content, clean_obs))
    assert len(obs) == len(sc.observations)
    # ... so fused alike they give bit-identical estimates (live step timing differs between runs, so
    # the live estimates are compared through their logs) ...
    a, b = _fused(clean_obs, cfg), _fused(obs, cfg)
    assert a.keys() == b.keys() == clean_live.keys() and all(np.array_equal(a[r], b[r]) for r in a)
    # ... and the hostile run's log replays to its live estimates: nothing reached the estimator that
    # the log does not hold
    replayed = FusionCore(cfg)
    assert replay_wal(log_dir, replayed) == len(sc.observations)
    again = final_xyt(replayed, live.keys())
    assert all(np.array_equal(again[r], live[r]) for r in live)
