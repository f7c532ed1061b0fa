"""Real servers on 127.0.0.1: a poison covariance is refused and stops nothing; two fleet sessions into one
log stay two graphs, live and on replay."""

from __future__ import annotations

import json
import time

import numpy as np
import pytest
from live_helpers import FLEET, clients, endpoint_of, final_xyt, scene, server, wait_until
from fleetloc.estimator.fusion import FusionCore
from fleetloc.estimator.shared_graph import GraphConfig
from fleetloc.factors import RelativePose
from fleetloc.factors.errors import FleetlocError
from fleetloc.transports.log_source import load_log
from fleetloc.transports.wal import CONTROL_TOPIC, Wal
from fleetloc.transports.sessions import read_sessions
from fleetloc.transports.streamer import robots_of, stream
from fleetloc.transports.zenoh_keys import FleetKeys
from fleetloc.transports.zenoh_session import SessionOptions, open_session


def _run_team(srv, sc) -> dict:
    robots = robots_of(sc.observations)
    cs = clients(endpoint_of(srv), robots)
    try:
        stream(sc.observations, cs, speed=50.0, truth=sc.truth)
        assert all(c.wait_acked(20.0) for c in cs.values())
        assert srv.wait_idle(20.0)
        return final_xyt(srv.core, robots)
    finally:
        for c in cs.values():
            c.close()


def test_the_reported_poison_covariance_is_refused_and_the_server_and_its_log_go_on(tmp_path) -> None:
    sc = scene(n=3, duration_s=20.0, seed=5)
    robots = robots_of(sc.observations)
    t15 = min(o.stamp_ns for o in sc.observations) + 15 * 10**9
    payload = json.dumps({"kind": "relative_pose", "schema_version": 1, "robot": "r0", "stamp_ns": t15,
                          "boot_id": "x", "seq": 0, "target": "r1", "target_kind": "robot",
                          "pose_xyt": [1, 0.5, 0.1], "cov_3x3": [[1e-300, 0, 0], [0, 1e-300, 0], [0, 0, 1e-300]]})
    with server(tmp_path / "log", sc) as srv:
        cs = clients(endpoint_of(srv), robots)
        raw = open_session(SessionOptions(mode="client", connect=(endpoint_of(srv),)))
        try:
            refusals = []
            sub = raw.declare_subscriber(FleetKeys(FLEET).rejected("r0"), lambda s: refusals.append(
                json.loads(s.payload.to_bytes())))
            stream(sc.observations[: len(sc.observations) // 2], cs, speed=50.0)
            raw.put(FleetKeys(FLEET).obs("r0", "relative_pose"), payload)
            stream(sc.observations[len(sc.observations) // 2:], cs, speed=50.0)
            assert all(c.wait_acked(20.0) for c in cs.values())
            assert srv.wait_idle(20.0) and not srv.failed.is_set(), srv.error
            assert wait_until(lambda: any(r.get("boot_id") == "x" for r in refusals))
            sub.undeclare()
            live = final_xyt(srv.core, robots)
        finally:
            raw.close()
            for c in cs.values():
                c.close()
    poison = next(r for r in refusals if r.get("boot_id") == "x")
    assert poison["reason"].startswith("cov_3x3[0][0]=1e-300: sigma 1e-150 m must be in [1e-05, 10000] m"), poison
    assert not poison["retryable"]
    assert srv.stats.counts["internal_errors"] == 0 and srv.core.counts["accepted"] == len(sc.observations)
    with server(tmp_path / "log", sc) as again:  # a restart on the log recovers, no traceback
        assert again.recovered == len(sc.observations) and "continuing session 1" in again.session_line
        np.testing.assert_array_equal(np.array([final_xyt(again.core, robots)[r] for r in robots]),
                                      np.array([live[r] for r in robots]))


def test_two_fleet_sessions_into_one_log_are_two_graphs_live_and_on_replay(tmp_path) -> None:
    log_dir = tmp_path / "log"
    first = scene(n=3, duration_s=12.0, seed=1)
    with server(log_dir, first, session_gap_s=0.5) as a:
        live_a = _run_team(a, first)
        assert a.session_index == 1
    time.sleep(1.0)  # longer than session_gap_s: the fleet was restarted, not the server after a crash
    # the same robot names, new boots, back at their start poses, newer stamps: a restarted fleet
    second = scene(n=3, duration_s=12.0, seed=2)
    with server(log_dir, second, session_gap_s=0.5) as b:
        assert b.session_index == 2 and b.recovered == 0, b.session_line
        assert "new session 2" in b.session_line and "session 1 stay" in b.session_line
        live_b = _run_team(b, second)
        assert not b.failed.is_set() and b.stats.counts["internal_errors"] == 0
    robots = robots_of(second.observations)
    alone = FusionCore(GraphConfig(reference_robot="r0", reference_pose=second.initial_poses["r0"]))
    for o in sorted(second.observations, key=lambda o: o.stamp_ns):  # the second fleet on a graph of its own
        alone.accept(o)
    alone.step(max(o.stamp_ns for o in second.observations))
    for r in robots:  # the second fleet's estimates are its own graph's, up to live step timing (merged
        # into the first fleet's graph they are metres off)
        assert np.hypot(*(live_b[r][:2] - np.array(alone.estimate(r).xyt[:2]))) < 0.2, r
    sessions = read_sessions(log_dir)
    assert [(s.index, s.observations) for s in sessions] == [(1, len(first.observations)),
                                                              (2, len(second.observations))]
    for k, live in ((1, live_a), (2, live_b)):  # replay reproduces each session bit for bit
        run = load_log(log_dir, session=k)
        assert run.stats["sessions"] == 2 and run.stats["session"] == k
        replayed = final_xyt(run.core, robots)
        for r in robots:
            assert np.array_equal(replayed[r], live[r]), (k, r)


def test_session_modes_and_a_changed_configuration(tmp_path) -> None:
    """--session new within the gap opens one; auto with other estimator options opens one (a replay
    uses the session's first options); --session continue with other options is refused in one line."""
    log_dir = tmp_path / "log"
    sc = scene(n=2, duration_s=6.0, seed=3)
    with server(log_dir, sc) as a:
        _run_team(a, sc)
    with server(log_dir, sc, session_mode="new") as b:  # within the 60 s gap, but told
        assert b.session_index == 2 and b.recovered == 0 and "--session new" in b.session_line
    with server(log_dir, sc) as c:  # auto, same options, a fresh log: continues session 2 (empty)
        assert c.session_index == 2 and "continuing session 2" in c.session_line
    with server(log_dir, sc, graph={"keyframe_s": 0.5}) as d:  # auto, other options: a new session
        assert d.session_index == 3, d.session_line
        assert "estimator options differ from session 2's (keyframe_s 1.0 -> 0.5)" in d.session_line
    with pytest.raises(FleetlocError, match=r"--session continue: session 3 of the log began with other "
                                            r"estimator options \(keyframe_s 0.5 -> 1.0\)"):
        server(log_dir, sc, session_mode="continue")


def _older_step(wal: Wal, watermark_ns: int) -> None:
    """A step record as servers wrote it before control records had versions (version 1)."""
    wal.write_record(CONTROL_TOPIC, {"watermark_ns": watermark_ns}, schema_name="fleetloc.step", schema={})


def _unchecked(cls, d: dict):
    """An observation of `d`'s fields built without its checks (as an older server's codec passed it)."""
    obs = object.__new__(cls)
    obs.__dict__.update({k: tuple(map(tuple, v)) if k.startswith("cov") else tuple(v) if isinstance(v, list) else v
                         for k, v in d.items() if k not in ("kind", "schema_version")})
    return obs


def test_a_log_from_an_older_server_with_an_observation_now_out_of_band_recovers(tmp_path) -> None:
    """A log written by a server without factors.bounds may hold a diag(1e-300) relative pose (such a
    server accepted and logged it, then failed every step on recovery): a server recovers the log's
    other observations, says how many it skipped, and replay agrees."""
    sc = scene(n=3, duration_s=10.0, seed=5)
    obs = sorted(sc.observations, key=lambda o: o.stamp_ns)
    poison = json.dumps({"kind": "relative_pose", "schema_version": 1, "robot": "r0", "stamp_ns": obs[100].stamp_ns,
                         "boot_id": "x", "seq": 0, "target": "r1", "target_kind": "robot", "pose_xyt": [1, 0.5, 0.1],
                         "cov_3x3": [[1e-300, 0, 0], [0, 1e-300, 0], [0, 0, 1e-300]]}).encode()
    log_dir = tmp_path / "log"
    with Wal(log_dir, FLEET) as wal:  # what the older server wrote: the observations and its steps
        for i, o in enumerate(obs):
            wal.write_observation(o)
            if i == 100:  # on r0's relative_pose topic, as the older server logged it
                wal.write_observation(_unchecked(RelativePose, json.loads(poison)), payload=poison)
            if i % 20 == 19:
                _older_step(wal, o.stamp_ns)
        _older_step(wal, obs[-1].stamp_ns)
    with server(log_dir, sc, session_mode="continue") as srv:
        assert srv.recovered == len(obs) and not srv.failed.is_set()
        assert "1 logged observation(s) now refused by the codec were skipped" in srv.session_line
        live = final_xyt(srv.core, robots_of(obs))
    run = load_log(log_dir)
    assert run.stats["refused_on_replay"] == 1
    for r in robots_of(obs):
        assert np.array_equal(final_xyt(run.core, [r])[r], live[r]), r
