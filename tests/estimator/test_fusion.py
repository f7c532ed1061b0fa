"""FusionCore admission details: missing seqs are counted, a landmark map is never too late."""

from __future__ import annotations

import pytest

from fleetloc.estimator.containment import Quarantine, StepFailed, apply_events, replay_contained
from fleetloc.estimator.fusion import FusionCore, SeqWindow
from fleetloc.estimator.shared_graph import GraphConfig
from fleetloc.factors import LandmarkPosition, Odometry

S = 1_000_000_000
PSD = ((1e-4, 0.0, 0.0), (0.0, 1e-4, 0.0), (0.0, 0.0, 1e-4))


def _odo(seq: int, boot: str = "b0") -> Odometry:
    return Odometry(robot="a", boot_id=boot, seq=seq, start_ns=seq * S, stamp_ns=(seq + 1) * S, twist=(0.1, 0.0, 0.0),
                    twist_psd_3x3=PSD)


def test_missing_seqs_are_counted_until_a_resend_fills_them():
    w = SeqWindow()
    for seq in (0, 1, 2, 5, 6, 9):
        w.add(seq)
    assert w.missing == 4  # 3, 4, 7, 8
    w.add(3)
    w.add(4)
    assert w.missing == 2 and w.floor == 6
    core = FusionCore(GraphConfig(reference_robot="a"))
    for seq in (0, 1, 4):
        assert core.admit(_odo(seq)) == "accept"
        core.accept(_odo(seq))
    core.accept(_odo(0, boot="b1"))  # a new boot starts its own count
    assert core.seq_missing() == {"a": 2}


def test_a_landmark_map_is_admitted_however_old_its_stamp():
    core = FusionCore(GraphConfig(reference_robot="a"))
    for seq in range(40):
        core.accept(_odo(seq))
    late_map = LandmarkPosition(robot="map", seq=0, stamp_ns=S, landmark="L", xy_m=(1.0, 2.0),
                                cov_2x2=((1e-6, 0.0), (0.0, 1e-6)))
    old_odo = _odo(0, boot="b9")
    assert core.admit(late_map) == "accept" and core.admit(old_odo) != "accept"  # 30 s window
    core.accept(late_map)
    assert core.newest_ns == 40 * S  # the map moves no clock
    core.step(core.newest_ns)
    assert "L" in core.graph.landmarks and core.graph.stats["too_late"] == 0


def test_an_internal_error_on_one_observation_is_contained_and_the_rest_applied():
    """A bug that raises inside the graph for one observation must not stop the service (nor its
    recovery, which replays the same observation): the step names it (StepFailed), containment
    quarantines it and rebuilds the core, and the rest is applied."""
    events = [_odo(seq) for seq in range(5)] + [5 * S]

    def make(quarantine):
        core = FusionCore(GraphConfig(reference_robot="a"), quarantine=quarantine)
        real = core.graph.process

        def flaky(obs):
            if obs.seq == 2:
                raise RuntimeError("a bug")
            real(obs)

        core.graph.process = flaky
        return core

    with pytest.raises(StepFailed) as failed:
        apply_events(events, make(Quarantine()))
    assert failed.value.suspects == {("a", "b0", 2)} and "a bug" in failed.value.why
    quarantine = Quarantine()
    core, _ = replay_contained(lambda: events, make, quarantine)
    assert set(quarantine.reasons) == {("a", "b0", 2)} and core.counts["quarantined"] == 1
    assert core.graph.tracks["a"].covered_until_ns == 5 * S  # a gap where seq 2 was, the rest applied


def _ticks(robot: str, offset_ns: int, until_ns: int, period_ns: int = S // 20) -> list[Odometry]:
    """20 Hz odometry of `robot` driving at 0.3 m/s, its ticks `offset_ns` after whole periods."""
    out, t, seq = [], offset_ns, 0
    while t + period_ns <= until_ns:
        out.append(Odometry(robot=robot, seq=seq, start_ns=t, stamp_ns=t + period_ns, twist=(0.3, 0.0, 0.0),
                            twist_psd_3x3=PSD))
        t, seq = t + period_ns, seq + 1
    return out


def test_after_a_step_every_robot_is_estimated_at_one_instant():
    """Robots whose odometry ticks at different times (TIERS's) are published at the fleet's newest
    applied stamp, carried there by their last twist, so relative positions are of one instant; a
    robot whose odometry ends more than common_stamp_s earlier keeps its own newest stamp."""
    cfg = GraphConfig(reference_robot="a", known_starts=(("b", (0.0, 1.0, 0.0)), ("c", (0.0, 2.0, 0.0))))
    core = FusionCore(cfg, common_stamp_s=0.25)
    for obs in sorted(_ticks("a", 0, 10 * S) + _ticks("b", 13_000_000, 10 * S) + _ticks("c", 0, 9 * S),
                      key=lambda o: o.stamp_ns):
        core.accept(obs)
    core.step(core.newest_ns)
    a, b, c = (core.estimate(r) for r in "abc")
    assert a.stamp_ns == b.stamp_ns == core.applied_ns == 10 * S  # b's odometry ended 37 ms before
    assert core.graph.tracks["b"].covered_until_ns == 10 * S - 37_000_000
    # b started 13 ms late and was carried the 37 ms by its twist: 0.3 m/s x 9.987 s (2.985 m at its own stamp)
    assert abs(a.xyt[0] - 3.0) < 1e-9 and abs(b.xyt[0] - 0.3 * 9.987) < 1e-9
    assert c.stamp_ns == 9 * S  # 1 s behind: not carried 1 s on
    assert FusionCore(cfg, common_stamp_s=0.0).common_stamp_ns == 0
