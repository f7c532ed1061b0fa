"""The server's status snapshot (transports.server_status) read from another thread than the worker,
as `fleetloc serve` prints it, against a real server and team on 127.0.0.1."""

from __future__ import annotations

import threading

import pytest

from live_helpers import clients, endpoint_of, scene, server
from fleetloc.transports.server_status import link_lines, status_line
from fleetloc.transports.streamer import robots_of, stream


def _consistent(s) -> list[str]:
    """What a status of one instant cannot show: more accepted than received, a linked robot the
    server does not know, a link announced for no robot."""
    bad = []
    if s.count("accepted") > s.count("received"):
        bad.append(f"accepted {s.count('accepted')} > received {s.count('received')}")
    if not s.linked <= s.robots:
        bad.append(f"linked {sorted(s.linked - s.robots)} not among the robots")
    if any(e.robot.split("~")[0] not in s.robots for e in s.links):
        bad.append("a link of an unknown robot")
    return bad


def test_status_is_one_instant_and_never_changes_under_the_reader(tmp_path):
    sc = scene(duration_s=8.0)
    robots = robots_of(sc.observations)
    half = len(sc.observations) // 2
    seen, torn, stop = [], [], threading.Event()

    with server(None, sc) as srv:
        def reader() -> None:  # the CLI thread of `fleetloc serve`: polls while the worker works
            while not stop.is_set():
                s = srv.status()
                seen.append(s)
                torn.extend(_consistent(s))
                status_line(s), link_lines(s, set())

        t = threading.Thread(target=reader, daemon=True)
        t.start()
        cs = clients(endpoint_of(srv), robots, estimates_of=None)
        try:
            stream(sc.observations[:half], cs, speed=50.0)
            assert all(c.wait_acked(20.0) for c in cs.values()) and srv.wait_idle(20.0)
            first = srv.status()
            kept = (dict(first.counts), first.robots, first.linked, first.links, first.buffered)
            stream(sc.observations[half:], cs, speed=50.0)
            assert all(c.wait_acked(20.0) for c in cs.values()) and srv.wait_idle(20.0)
            last = srv.status()
        finally:
            stop.set()
            t.join(5.0)
            for c in cs.values():
                c.close()

    # exact once idle: what the worker counted, not what it counted a moment before
    assert first.count("received") == first.count("accepted") == half
    assert last.count("received") == last.count("accepted") == len(sc.observations)
    assert last.linked == set(robots) and {e.robot for e in last.links} == set(robots)
    # a snapshot taken before the second half still says what it said: nothing mutates it
    assert (dict(first.counts), first.robots, first.linked, first.links, first.buffered) == kept
    with pytest.raises(TypeError):
        first.counts["received"] = 0  # read-only view
    # every snapshot the reader took while the worker ran is of one instant, and time only goes on
    assert len(seen) > 10 and not torn, torn[:3]
    received = [s.count("received") for s in seen]
    assert received == sorted(received)
    lines = link_lines(last, set())
    assert any("sets the reference frame" in line for line in lines)
    assert sum("joined the reference frame" in line for line in lines) == len(robots) - 1


def test_status_line_counts_the_fault_checks_refusals(tmp_path):
    """The live server runs the graph's fault checks (estimator.fault_checks, on by default) and its
    status line counts what they did: misassociations to the nearest other robot, injected into a
    real team's stream, are refused by the pairwise range test (turned on: it is off by default) and
    counted."""
    from fleetloc.estimator.fault_checks import FAULT_CHECKS
    from fleetloc.datasets.faults import inject_faults

    sc = scene(n=4, duration_s=30.0)
    faulted, events = inject_faults(sc.observations, ("nearest",), 1, truth=sc.truth)
    assert events and events[0].count > 5
    with server(None, sc, graph={"fault_checks": FAULT_CHECKS}) as srv:
        cs = clients(endpoint_of(srv), robots_of(faulted), estimates_of=None)
        try:
            stream(faulted, cs, speed=50.0)
            assert all(c.wait_acked(20.0) for c in cs.values()) and srv.wait_idle(20.0)
            s = srv.status()
        finally:
            for c in cs.values():
                c.close()
    refused = s.count("fault_pairwise") + s.count("fault_ambiguous")
    assert 0 < refused <= events[0].count + 5
    assert " faults " in status_line(s) and f"pairwise {s.count('fault_pairwise')}" in status_line(s)
