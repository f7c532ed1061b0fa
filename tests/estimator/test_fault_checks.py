"""The fault checks beyond the gate (estimator.fault_checks, estimator.clock_offsets): each catches
its fault, injected deterministically (datasets.faults), on a real excerpt, and says what it refused
and why; on the clean excerpts they refuse (next to) nothing and the estimate is the one without them."""

from __future__ import annotations

import functools

import pytest

from fleetloc.estimator.fault_checks import DEFAULT_FAULT_CHECKS, FAULT_CHECKS
from fleetloc.tools.app.replay import load_replay, run_replay


@functools.lru_cache(maxsize=None)
def _run(source: str, mode: str, fault: str, seed: int = 1, checks: tuple[str, ...] = DEFAULT_FAULT_CHECKS):
    r = run_replay(source, mode, ("isam2",), faults=(fault,) if fault else (), seed=seed, warn=False,
                   graph={"fault_checks": checks})
    (res,) = r.results
    return r, res.info["graph_stats"], res.info["refusals"], res.info["clock_offsets_s"]


def _ids(refusals, check):
    return [line for line in refusals if f": {check}: " in line]


def test_stale_burst_after_a_dropout_is_refused():
    r, stats, refusals, _ = _run("sample:mrclam6", "landmarks", "dropout")
    (event,) = r.source.fault_events
    lines = _ids(refusals, "stale")
    mine = [line for line in lines if line.split()[1].startswith(f"{event.robot}->")]
    assert stats["fault_stale"] == len(lines) and mine and all("repeats exactly a value" in line for line in mine)
    assert len(mine) <= event.count  # of the dropped and re-sent ones
    assert len(lines) - len(mine) <= 1  # the clean excerpt's one exact repeat after a silence


def test_pairwise_consistency_refuses_nearest_misassociated_ranges():
    r, stats, refusals, _ = _run("sample:tiers", "relative", "nearest", checks=FAULT_CHECKS)  # off by default
    clean = {(o.robot, o.stamp_ns): o.target for o in load_replay("sample:tiers", "relative", warn=False).data.observations
             if hasattr(o, "target")}
    lines = _ids(refusals, "pairwise")
    assert stats["fault_pairwise"] > 50 and "beyond what their odometry moved" in lines[0]
    wrong = 0
    for line in lines:
        kind, pair, _, stamp = line.split()[:4]
        observer, target = pair.split("->")
        wrong += clean.get((observer, int(stamp.rstrip(":")))) != target
    assert wrong >= 0.7 * len(lines)  # what it refuses is mostly misassociated (112 of 142 here)


def test_bias_window_refuses_a_reflection_the_gate_lockout_would_let_in():
    r, stats, refusals, _ = _run("sample:tiers", "landmarks", "reflection")
    (event,) = r.source.fault_events
    lines = _ids(refusals, "bias")
    assert stats["fault_bias"] > 0.5 * event.count
    assert all(line.split()[1].startswith(f"{event.robot}->") and "a reflection" in line for line in lines)
    off, _, _, _ = _run("sample:tiers", "landmarks", "reflection", checks=())
    assert r.metrics["isam2"]["ate_rmse_m"] < 0.5 * off.metrics["isam2"]["ate_rmse_m"]


def test_clock_offset_is_found_and_applied():
    r, stats, refusals, found = _run("sample:tiers", "relative", "clock", seed=2)
    (event,) = r.source.fault_events
    assert stats["fault_clock"] == 1 and set(found) == {event.robot}
    assert found[event.robot] * event.size > 0 and 0.05 <= abs(found[event.robot]) <= 0.3  # its sign, its size
    off, _, _, _ = _run("sample:tiers", "relative", "clock", seed=2, checks=())
    assert r.metrics["isam2"]["pairwise_rmse_m"] < 0.8 * off.metrics["isam2"]["pairwise_rmse_m"]


def test_jump_loosens_the_kidnapped_robots_odometry():
    r, stats, refusals, _ = _run("sample:mrclam6", "relative", "kidnap")
    (event,) = r.source.fault_events
    (line,) = _ids(refusals, "jump")
    assert f"of {event.robot}'s last" in line and "one jump of" in line
    assert stats["segment_loosened"] >= 1
    off, _, _, _ = _run("sample:mrclam6", "relative", "kidnap", checks=())
    assert r.metrics["isam2"]["ate_rmse_m"] < off.metrics["isam2"]["ate_rmse_m"]


@pytest.mark.parametrize("source, mode", [("sample:tiers", "relative"), ("sample:mrclam6", "landmarks")])
def test_clean_data_is_left_as_it_was(source, mode):
    on, stats, refusals, found = _run(source, mode, "")
    off, _, _, _ = _run(source, mode, "", checks=())
    # at most one exact repeat after a silence (MRCLAM has one); nothing else refused, no clock moved
    assert not found and len(refusals) <= 1 and all(": stale: " in line for line in refusals)
    for key in ("ate_rmse_m", "pairwise_rmse_m"):
        assert on.metrics["isam2"][key] == pytest.approx(off.metrics["isam2"][key], rel=0.01)
