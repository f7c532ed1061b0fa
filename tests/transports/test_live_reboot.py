"""A robot reboots mid-run against a real server on 127.0.0.1: a new boot id, seqs from 0, a second of
odometry lost. It gets a track of its own bridged to its last pose (estimator.lives), is linked again,
the other robots' estimates are unaffected, and the log replays to the live estimates."""

from __future__ import annotations

import numpy as np
import pytest

from live_helpers import FLEET, clients, endpoint_of, final_xyt, scene, server, wait_until
from fleetloc.estimator.fusion import FusionCore
from fleetloc.estimator.shared_graph import GraphConfig
from fleetloc.factors import Odometry
from fleetloc.transports.client import RobotClient
from fleetloc.transports.log_source import load_log
from fleetloc.transports.streamer import robots_of, stream


def _offline(sc, observations) -> FusionCore:
    core = FusionCore(GraphConfig(reference_robot="r0", reference_pose=sc.initial_poses["r0"]))
    last = None
    for o in sorted(observations, key=lambda o: o.stamp_ns):
        core.accept(o)
        if last is None or o.stamp_ns > last + 50_000_000:
            last = o.stamp_ns
            core.step(last)
    core.step(max(o.stamp_ns for o in observations))
    return core


@pytest.mark.parametrize("seed, linked_by, margin_m", [(4, "reboot", 0.1), (6, "point alignment", 0.5)],
                         ids=["linked-before-bridged", "island-before-relinked"])
def test_a_robot_reboots_and_is_linked_again_without_disturbing_the_others(tmp_path, seed, linked_by,
                                                                          margin_m) -> None:
    """seed 4: r1 is linked at 1.4 s, so its new track is bridged to its last pose; seed 6: r1 is still an
    island at the reboot (the team links at 15.9 s), so both its tracks link by measurements. The
    others' errors may grow by `margin_m` over the run without a reboot: r1's lost second and its split
    island are information the others no longer have (offline: r2 0.08 -> 0.10 m bridged, 0.06 -> 0.36 m
    when r2's only way into the reference frame was through r1's island; 0.41 m seen live). Bridging
    inside an island (the new track joining the old one's island) would keep that information: not
    done, the island case is linked again by measurements only."""
    sc = scene(n=3, duration_s=20.0, seed=seed)
    robots = robots_of(sc.observations)
    obs = sorted(sc.observations, key=lambda o: o.stamp_ns)
    reboot_ns = obs[0].stamp_ns + 10 * 10**9
    before = [o for o in obs if o.stamp_ns <= reboot_ns]
    lost = lambda o: o.robot == "r1" and isinstance(o, Odometry) and reboot_ns < o.stamp_ns <= reboot_ns + 10**9  # noqa: E731
    after = [o for o in obs if o.stamp_ns > reboot_ns and not lost(o)]
    with server(tmp_path / "log", sc) as srv:
        cs = clients(endpoint_of(srv), robots)
        try:
            stream(before, cs, speed=50.0)
            assert cs["r1"].wait_acked(20.0)
            old_boot = cs["r1"].boot_id
            cs["r1"].close()
            cs["r1"] = RobotClient(FLEET, "r1", connect=(endpoint_of(srv),))  # the reboot: a new boot id
            assert cs["r1"].boot_id != old_boot
            stream(after, cs, speed=50.0)
            assert all(c.wait_acked(20.0) for c in cs.values())
            assert srv.wait_idle(20.0) and not srv.failed.is_set(), srv.error
            assert wait_until(lambda: srv.latest.get("r1") is not None and srv.latest["r1"].stamp_ns > reboot_ns)
            live = final_xyt(srv.core, robots)
            est = srv.core.estimate("r1")
        finally:
            for c in cs.values():
                c.close()
    graph = srv.core.graph
    assert "r1~1" in graph.tracks and graph.linked_by["r1~1"][1] == linked_by  # a track of its own
    # linked again, sane: within 0.5 m of truth (the new track has only what was measured after the
    # reboot, 0.07 / 0.32 m offline for the two seeds against 0.05 / 0.09 m without a reboot)
    assert est.linked and np.hypot(*(np.array(est.xyt[:2]) - sc.truth["r1"].xyt[-1][:2])) < 0.5
    # its odometry frame restarted at the reboot: the new frame's origin is where the robot was then
    # (it drove ~0.3 m in the lost second), not its start
    frame = np.array(srv.core.estimate("r1", with_frame=True).ref_T_odom_xyt[:2])
    at_reboot = sc.truth["r1"].xyt[np.searchsorted(sc.truth["r1"].stamps_ns, reboot_ns + 10**9)][:2]
    start = np.array(sc.initial_poses["r1"][:2])
    assert np.hypot(*(frame - at_reboot)) < 0.5 < np.hypot(*(frame - start)), (frame, at_reboot, start)
    clean = _offline(sc, sc.observations)  # the same team, no reboot, on one graph
    for r in ("r0", "r2"):  # the others: linked and as good as without the reboot, up to margin_m
        err = np.hypot(*(live[r][:2] - sc.truth[r].xyt[-1][:2]))
        clean_err = np.hypot(*(np.array(clean.estimate(r).xyt[:2]) - sc.truth[r].xyt[-1][:2]))
        assert srv.core.estimate(r).linked and err < clean_err + margin_m, (r, err, clean_err)
    replayed = final_xyt(load_log(tmp_path / "log").core, robots)
    for r in robots:  # live == replay, the reboot included
        assert np.array_equal(replayed[r], live[r]), r
