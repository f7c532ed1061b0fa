"""`sim:` replay sources (datasets.sim_source): options, modes, and a replay with its report."""

from __future__ import annotations

import json

import pytest

from fleetloc.datasets.sim_source import load_sim, parse_sim_source
from fleetloc.factors import LandmarkPosition, Range, RangeBearing
from fleetloc.tools.cli import main


def test_options_default_parse_and_name_the_bad_one():
    assert parse_sim_source("sim:") == ({"robots": 5, "duration_s": 120.0, "seed": 0, "landmarks": 4,
                                         "ranges_only": 0}, frozenset())
    opts, given = parse_sim_source("sim:robots=3, duration_s=12.5,seed=7")
    assert (opts["robots"], opts["duration_s"], opts["seed"]) == (3, 12.5, 7)
    assert given == {"robots", "duration_s", "seed"}
    for text, named in (("sim:robots=1", "robots=1"), ("sim:speed=2", "'speed=2'"), ("sim:seed=1.5", "seed='1.5'"),
                        ("sim:duration_s=-1", "duration_s=-1"), ("sim:landmarks=-2", "landmarks=-2"),
                        ("sim:robots", "'robots'"), ("sim:duration_s=10,duration_s=20", "duration_s=20: duration_s given twice"),
                        ("sim:seed=-1", "seed=-1: must be >= 0"), ("sim:duration_s=inf", "duration_s=inf"),
                        ("sim:ranges_only=2", "ranges_only=2: must be 0 or 1")):
        with pytest.raises(ValueError, match=named):
            parse_sim_source(text)


def test_modes_follow_the_mrclam_convention():
    """relative: no landmarks, the graph is given r0's start; landmarks: surveyed landmarks, no start."""
    rel = load_sim("sim:robots=3,duration_s=20", "relative")
    assert rel.reference_robot == "r0" and not rel.landmarks
    assert not any(isinstance(o, LandmarkPosition) or getattr(o, "target_kind", "robot") == "landmark"
                   for o in rel.observations)
    assert rel.source == "sim:robots=3,duration_s=20,seed=0,landmarks=0" and rel.duration_s == pytest.approx(20.0)
    lm = load_sim("sim:robots=3,duration_s=20,landmarks=2", "landmarks")
    assert lm.reference_robot is None and sorted(lm.landmarks) == ["L0", "L1"]
    assert sum(isinstance(o, LandmarkPosition) for o in lm.observations) == 2
    assert any(isinstance(o, RangeBearing) and o.target_kind == "landmark" for o in lm.observations)
    assert load_sim("sim:duration_s=60", "relative", time_limit_s=10.0).duration_s == pytest.approx(10.0)
    with pytest.raises(ValueError, match="relative mode has no landmarks"):
        load_sim("sim:landmarks=3", "relative")
    with pytest.raises(ValueError, match="at least one landmark"):
        load_sim("sim:landmarks=0", "landmarks")


def test_ranges_only_keeps_the_draws_and_drops_the_bearings():
    full = load_sim("sim:robots=3,duration_s=20,landmarks=2", "landmarks")
    uwb = load_sim("sim:robots=3,duration_s=20,landmarks=2,ranges_only=1", "landmarks")
    assert len(uwb.observations) == len(full.observations) and uwb.source.endswith(",ranges_only=1")
    pairs = [(a, b) for a, b in zip(full.observations, uwb.observations) if isinstance(a, RangeBearing)]
    assert pairs and not any(isinstance(b, RangeBearing) for b in uwb.observations)
    assert all(isinstance(b, Range) and (b.robot, b.target, b.stamp_ns, b.seq, b.range_m) ==
               (a.robot, a.target, a.stamp_ns, a.seq, a.range_m) and b.sigma_m == a.sigma_range_m for a, b in pairs)


def test_replay_of_a_simulated_team_writes_the_same_report(tmp_path):
    """The same replay and report as recorded data, with the simulator's noise stated in it."""
    assert main(["replay", "sim:robots=4,duration_s=60,seed=2", "--methods", "isam2,isam2_known_starts,ekf,deadreckoning",
                 "--report", str(tmp_path), "--no-progress"]) == 0
    rep = json.loads((tmp_path / "report.json").read_text())
    assert rep["source"] == "sim:robots=4,duration_s=60,seed=2,landmarks=0" and rep["mode"] == "relative"
    assert rep["extra"]["dataset_stats"]["simulated"]["noise"]["sigma_bearing_rad"] == 0.01
    assert rep["extra"]["noise_model"].startswith("exact")
    m = rep["methods"]
    for name in ("isam2", "isam2_known_starts", "ekf"):
        assert m[name]["ate_rmse_m"] < m["deadreckoning"]["ate_rmse_m"] / 2
        assert set(m[name]["per_robot"]) == {"r0", "r1", "r2", "r3"}
    assert main(["replay", "sim:seed=x"]) != 0
