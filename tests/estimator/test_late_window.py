"""The late window is per robot: one robot's clock far ahead (or one observation stamped near now among
data 48 min old) does not make the other robots' data late, in admission (FusionCore.admit) and in
the graph (SharedGraph.process, and the fixed-lag smoother's marginalisation in bounded mode); a
robot whose data runs behind the others is judged by its own newest stamp. Which refusals a client
may retry."""

from __future__ import annotations

import pytest

from fleetloc.estimator.fusion import FusionCore, Refusal
from fleetloc.estimator.shared_graph import GraphConfig, SharedGraph
from fleetloc.factors import Odometry, Range

S = 1_000_000_000
PSD = ((1e-4, 0.0, 0.0), (0.0, 1e-4, 0.0), (0.0, 0.0, 1e-4))
AHEAD_S = 48 * 60  # the far-ahead robot's stamps [s]


def _odo(robot: str, start_s: float, seq: int, dt_s: float = 1.0) -> Odometry:
    return Odometry(robot=robot, boot_id="b", seq=seq, start_ns=int(start_s * S), stamp_ns=int((start_s + dt_s) * S),
                    twist=(0.2, 0.0, 0.0), twist_psd_3x3=PSD)


def _range(robot: str, target: str, t_s: float, seq: int, range_m: float = 1.0) -> Range:
    return Range(robot=robot, boot_id="b", seq=seq, stamp_ns=int(t_s * S), target=target, target_kind="robot",
                 range_m=range_m, sigma_m=0.1)


# ---------------------------------------------------------------------------------------------- admission
def test_admission_judges_each_robot_by_its_own_newest_stamp():
    core = FusionCore(GraphConfig(reference_robot="a"))  # late window 30 s
    for seq in range(40):  # a: 0..40 s
        core.accept(_odo("a", seq, seq))
    core.accept(_odo("x", AHEAD_S, 0))  # one robot stamped 48 min later
    # a's next data, and a's data 20 s behind its own newest, are inside a's window
    assert core.admit(_odo("a", 40, 40)) == "accept"
    assert core.admit(_odo("a", 20.5, 41, dt_s=0.5)) == "accept"
    # a robot whose data runs 40 s behind a's: inside its own window
    for seq in range(5):
        assert core.admit(_odo("c", seq, seq)) == "accept"
        core.accept(_odo("c", seq, seq))
    # outside a's own window: refused for good (a's newest only grows)
    late = core.admit(_odo("a", 5, 42))
    assert isinstance(late, Refusal) and not late.retryable and "outside the 30 s window" in late.reason
    # a measurement of the far-ahead robot is judged by that robot's window too (the graph needs its
    # odometry at the stamp)
    of_x = core.admit(_range("a", "x", 40.5, 43))
    assert isinstance(of_x, Refusal) and not of_x.retryable
    # ... and by the observer's: c's range to a at c's present needs a's odometry 35 s back
    assert isinstance(core.admit(_range("c", "a", 4.5, 5)), Refusal)


def test_which_refusals_are_retryable():
    core = FusionCore(GraphConfig(reference_robot="a"), max_future_s=5.0, max_buffered=1)
    now = 1000 * S
    soon = core.admit(_odo("a", 1000 + 9, 0), now)  # 10 s ahead: the clock gets there within the window
    assert isinstance(soon, Refusal) and soon.retryable and "ahead of the server clock" in soon.reason
    far = core.admit(_odo("a", 1000 + 3600, 1), now)  # an hour ahead: final
    assert isinstance(far, Refusal) and not far.retryable
    core.accept(_odo("a", 990, 2))
    full = core.admit(_odo("a", 991, 3), now)
    assert isinstance(full, Refusal) and full.retryable and "reorder buffer full" in full.reason
    assert full.to_dict()["retryable"] is True


# ---------------------------------------------------------------------------------------------- the graph
def _feed(g: SharedGraph, observations, flush_every_s: float = 0.5) -> None:
    nxt = None
    for o in observations:
        if nxt is None:
            nxt = o.stamp_ns + int(flush_every_s * S)
        while o.stamp_ns > nxt:
            g.flush()
            nxt += int(flush_every_s * S)
        g.process(o)
    g.flush()


def _team(t0_s: float, t1_s: float, seq0: int, dt_s: float = 0.1):
    """a and b driving side by side 1 m apart (+x at 0.2 m/s), odometry every dt_s, stamp order."""
    out, seq, t = [], seq0, t0_s
    while t < t1_s - 1e-9:
        out += [_odo("a", t, seq, dt_s), _odo("b", t, seq, dt_s)]
        seq += 1
        t += dt_s
    return out, seq


@pytest.mark.parametrize("lag_s", [None, 20.0], ids=["unbounded", "bounded"])
def test_a_robot_far_ahead_does_not_make_the_others_data_late_in_the_graph(lag_s):
    # x linked too (its start given): its nodes go into the smoother, stamped 48 min ahead
    cfg = GraphConfig(reference_robot="a", known_starts=(("b", (0.0, 1.0, 0.0)), ("x", (0.0, -5.0, 0.0))),
                      lag_s=lag_s, marginalize_every_s=1.0)
    g = SharedGraph(cfg)
    first, seq = _team(0.0, 30.0, 0)
    _feed(g, first)
    # robot x: its own data, stamped 48 min ahead of a and b
    _feed(g, [_odo("x", AHEAD_S + k * 0.1, 1000 + k, 0.1) for k in range(30)])
    # a and b go on, with a range between them: all inside a's and b's own windows
    rest, seq = _team(30.0, 45.0, seq)
    rest.insert(len(rest) // 2, _range("a", "b", 37.0, 5000))
    _feed(g, rest)
    assert g.stats["too_late"] == 0 and g.stats["odometry_timeout"] == 0
    assert g.stats["factor_range"] == 1
    for r in ("a", "b"):
        track = g.tracks[r]
        assert track.node_stamps[-1] >= 44 * S
        est = g.estimate(r, 45 * S, with_cov=True)
        assert est is not None and est.linked
        assert abs(est.xyt[0] - 9.0) < 0.05 and abs(est.xyt[1] - (0.0 if r == "a" else 1.0)) < 0.05
    if lag_s is not None:
        # the smoother still marginalises on the fleet's clock (a and b), not on x's: their nodes of the
        # last lag_s are held, older ones went
        assert g.stats["marginalized"] > 0
        for r in ("a", "b"):
            pruned = g.tracks[r].pruned_until_ns
            assert pruned is not None and (45 - lag_s - 3) * S <= pruned <= (45 - lag_s + 2) * S, (r, pruned / S)
        # a's late data inside a's own window is still applied after x's far-ahead stamps
        before = g.stats["segment_split"]
        _feed(g, [_range("a", "b", 40.05, 5001)])
        assert g.stats["too_late"] == 0 and g.stats["factor_range"] == 2 and g.stats["segment_split"] > before
