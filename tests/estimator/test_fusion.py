"""FusionCore admission details: missing seqs are counted, a landmark map is never too late."""

from __future__ import annotations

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
    assert "L" in core.graph._landmarks and core.graph.stats["too_late"] == 0


def test_an_internal_error_on_one_observation_is_counted_and_skipped(monkeypatch):
    """A bug that raises inside the graph for one observation must not stop the service (nor its
    recovery, which replays the same observation): it is counted, the rest is applied."""
    core = FusionCore(GraphConfig(reference_robot="a"))
    for seq in range(5):
        core.accept(_odo(seq))
    real = core.graph.process

    def flaky(obs):
        if obs.seq == 2:
            raise RuntimeError("a bug")
        real(obs)

    monkeypatch.setattr(core.graph, "process", flaky)
    core.step(core.newest_ns)
    assert core.counts["internal_errors"] == 1 and core.graph.tracks["a"].covered_until_ns == 5 * S
