"""GraphConfig's command-line overrides (estimator.graph_config.parse_override)."""

from __future__ import annotations

import pytest

from fleetloc.estimator.graph_config import GraphConfig, parse_override


def test_overrides_take_each_fields_type():
    cases = {"gate_cross_covariance=false": False, "robust=huber": "huber", "robust_k=2": 2.0,
             "gate_chi2=null": None, "relinearize_skip=3": 3, "lag_s=30": 30.0,
             "reference_sigma=[0.1, 0.1, 0.2]": (0.1, 0.1, 0.2), "fault_checks=[]": (),
             'fault_checks=["stale", "pairwise"]': ("stale", "pairwise")}
    for text, want in cases.items():
        name, value = parse_override(text)
        assert value == want and type(value) is type(want), text
        assert getattr(GraphConfig(**{name: value}), name) == want


@pytest.mark.parametrize("text, words", [
    ("robust_k=abc", "robust_k='abc': expected a number$"),
    ("relinearize_skip=1.5", "expected a whole number$"),
    ("gate_cross_covariance=1", "expected true or false$"),
    ("robust=null", "expected a string$"),
    ("gate_chi2=x", "gate_chi2='x': expected a number or null$"),
    ("robust_verified=3", "expected a string or null$"),
    ("reference_sigma=0", "reference_sigma='0': expected a list of 3 numbers [x, y, theta]$"),  # in words, not `Xyt`
    ("reference_sigma=null", "expected a list of 3 numbers [x, y, theta]$"),
    ("known_starts=[]", "NAME one of"),
    ("fault_checks=stale", "fault_checks='stale': expected a list of strings$"),  # the frame is the data's, not an option
    ("robust_k", "expected NAME=VALUE"),
])
def test_bad_overrides_name_the_field_and_value(text, words):
    with pytest.raises(ValueError, match=words.replace("[", r"\[")):
        parse_override(text)


@pytest.mark.parametrize("field, value, words", [
    ("keyframe_s", 0.0, "keyframe_s=0.0: must be > 0"),  # once hung the replay: no segment ever ended
    ("relinearize_skip", 0, "relinearize_skip=0: must be a whole number >= 1"),  # once a SIGFPE in iSAM2
    ("robust_k", -1.0, "robust_k=-1.0: must be > 0"),
    ("robust", "bogus", "robust='bogus': unknown robust kernel 'bogus' \\(known: none, huber, cauchy"),
    ("robust_verified", "hubber", "robust_verified='hubber': unknown robust kernel 'hubber'"),
    ("gate_chi2", 1.0, "gate_chi2=1.0: must be a probability"),
    ("lag_s", -1.0, "lag_s=-1.0: must be > 0"),
    ("lag_s", 1.5, "lag_s=1.5: must exceed twice keyframe_s"),
    ("window_s", float("nan"), "window_s=nan: must be a finite number"),
    ("reference_sigma", (0.1, 0.0, 0.1), "every sigma must be > 0"),
    ("reference_pose", (0.0, 0.0), "must be 3 finite numbers"),
    ("reference_robot", "", "must be a non-empty robot name"),
    ("align_min_inliers", 1, "align_min_inliers=1: must be a whole number >= 2"),
    ("align_min_inlier_fraction", 0.0, "must be in \\(0, 1\\]"),
    ("gate_lockout", -1, "gate_lockout=-1"),
])
def test_out_of_range_values_are_refused_naming_the_field_and_value(field, value, words):
    with pytest.raises(ValueError, match=words):
        GraphConfig(**{field: value})


def test_the_defaults_and_the_edges_of_each_range_are_accepted():
    GraphConfig()
    GraphConfig(window_s=0.0, max_wait_s=0.0, relinearize_threshold=0.0, marginalize_every_s=0.0, relinearize_skip=1,
                gate_lockout=0, gate_chi2=None, robust="none", robust_verified=None, gap_still_s=None,
                surveyed_landmark_sigma_m=None, align_min_inliers=2, align_min_inlier_fraction=1.0, lag_s=2.5)
