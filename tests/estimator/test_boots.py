"""Robots and boots in bounded memory (estimator.boots), as FusionCore admission applies them."""

from __future__ import annotations

from fleetloc.estimator.fusion import FusionCore, Refusal
from fleetloc.estimator.shared_graph import GraphConfig
from fleetloc.factors import Odometry, Range
from fleetloc.factors.base import diag

S = 1_000_000_000
PSD = diag(0.02, 0.002, 0.02)


def odo(robot: str, boot: str, t_s: float, seq: int = 0) -> Odometry:
    t = int(t_s * S)
    return Odometry(robot=robot, boot_id=boot, seq=seq, start_ns=t - S // 20, stamp_ns=t, twist=(0.3, 0.0, 0.0),
                    twist_psd_3x3=PSD)


def admit_accept(core: FusionCore, obs):
    verdict = core.admit(obs)
    if verdict == "accept":
        core.accept(obs)
    return verdict


def test_a_new_robot_beyond_max_robots_is_refused_finally() -> None:
    core = FusionCore(GraphConfig(reference_robot="r0"))
    core.boots.max_robots = 3
    assert [admit_accept(core, odo(f"r{i}", "b", 1.0)) for i in range(3)] == ["accept"] * 3
    verdict = admit_accept(core, odo("r3", "b", 1.0))
    assert isinstance(verdict, Refusal) and "at most 3 robots" in verdict.reason and not verdict.retryable
    assert admit_accept(core, odo("r1", "b", 1.1, seq=1)) == "accept"  # known robots go on


def test_a_robot_rebooting_faster_than_reboot_min_s_is_refused_and_a_real_reboot_is_not() -> None:
    core = FusionCore(GraphConfig(reference_robot="r0"))
    assert admit_accept(core, odo("r0", "boot1", 1.0)) == "accept"
    fast = admit_accept(core, odo("r0", "boot2", 1.5))
    assert isinstance(fast, Refusal) and "reboots at most every 2 s" in fast.reason
    assert admit_accept(core, odo("r0", "boot1", 1.6, seq=1)) == "accept"  # its own boot: not a reboot
    assert admit_accept(core, odo("r0", "boot1", 3.2, seq=2)) == "accept"
    overlap = admit_accept(core, odo("r0", "boot9", 3.0))  # while boot1 still sends: a second process
    assert isinstance(overlap, Refusal) and "two processes" in overlap.reason
    assert admit_accept(core, Range(robot="r0", boot_id="camera", stamp_ns=int(1.7 * S), target="r1",
                                    range_m=2.0, sigma_m=0.1)) == "accept"  # another process: no odometry
    assert admit_accept(core, odo("r0", "boot3", 3.5)) == "accept"  # after boot1 ended, 2.5 s after it began


def test_only_the_newest_boots_of_a_robot_are_remembered() -> None:
    core = FusionCore(GraphConfig(reference_robot="r0"))
    core.boots.max_boots = 4
    for k in range(10):  # ten boots, each rebooting 3 s after the last
        assert admit_accept(core, odo("r0", f"b{k}", 1.0 + 3 * k)) == "accept"
    assert core.boots.boots_of("r0") == ["b6", "b7", "b8", "b9"] and core.senders == 4
