"""tools.app.replay: a replay as a value, printing nothing; the replay command shows that value."""

from __future__ import annotations

import dataclasses

import pytest

from fleetloc.tools.app.replay import ReplayResult, run_replay

SOURCE = "sim:robots=3,duration_s=20,seed=2"
METHODS = ("isam2", "deadreckoning")


def test_run_replay_returns_every_method_scored_and_prints_nothing(capsys):
    result = run_replay(SOURCE, "relative", METHODS, outliers=0.1, seed=3)
    out, err = capsys.readouterr()
    assert (out, err) == ("", "")
    assert isinstance(result, ReplayResult) and result.scored
    assert [r.name for r in result.results] == list(METHODS) and set(result.metrics) == set(METHODS)
    assert result.source.n_injected > 0 and result.source.mode == "relative"
    assert len(result.stamps) > 0 and result.eval_hz == 1.0
    with pytest.raises(dataclasses.FrozenInstanceError):
        result.metrics = {}  # type: ignore[misc]


def test_the_replay_command_prints_the_same_metrics_it_is_given(capsys):
    from fleetloc.tools.replay_cmd import replay_and_report

    shown = replay_and_report(SOURCE, "relative", METHODS, None, progress=False)
    out, err = capsys.readouterr()
    assert shown.metrics == run_replay(SOURCE, "relative", METHODS).metrics
    assert out.splitlines()[0].startswith("method") and all(m in out for m in METHODS)
    assert err.startswith("sim:robots=3") and ": mode relative, " in err.splitlines()[0]
