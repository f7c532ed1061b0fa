"""GraphConfig's command-line overrides (estimator.graph_config.parse_override)."""

from __future__ import annotations

import pytest

from fleetloc.estimator.graph_config import GraphConfig, parse_override


def test_overrides_take_each_fields_type():
    cases = {"gate_cross_covariance=false": False, "robust=huber": "huber", "robust_k=2": 2.0,
             "gate_chi2=null": None, "relinearize_skip=3": 3, "lag_s=30": 30.0,
             "reference_sigma=[0.1, 0.1, 0.2]": (0.1, 0.1, 0.2)}
    for text, want in cases.items():
        name, value = parse_override(text)
        assert value == want and type(value) is type(want), text
        assert getattr(GraphConfig(**{name: value}), name) == want


@pytest.mark.parametrize("text, words", [
    ("robust_k=abc", "robust_k='abc': expected float"),
    ("relinearize_skip=1.5", "expected int"),
    ("gate_cross_covariance=1", "expected bool"),
    ("robust=null", "expected str"),
    ("known_starts=[]", "NAME one of"),  # the frame is the data's, not an option
    ("robust_k", "expected NAME=VALUE"),
])
def test_bad_overrides_name_the_field_and_value(text, words):
    with pytest.raises(ValueError, match=words.replace("[", r"\[")):
        parse_override(text)
