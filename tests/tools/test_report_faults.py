"""`fleetloc replay --faults` and `fleetloc report faults` on the embedded TIERS excerpt: the faulted
observations reach every method, the summary compares each fault with the clean run and lists what
each method detected."""

from __future__ import annotations

import json

import pytest

from fleetloc.tools.cli import main


def test_replay_faults_writes_what_was_injected(tmp_path, capsys):
    out = tmp_path / "rep"
    assert main(["replay", "sample:tiers", "--faults", "reflection,kidnap", "--seed", "2", "--methods", "isam2,ekf",
                 "--time-limit", "40", "--no-progress", "--report", str(out)]) == 0
    assert "faults reflection,kidnap injected (seed 2)" in capsys.readouterr().err
    faults = json.loads((out / "report.json").read_text())["extra"]["faults"]
    assert faults["kinds"] == ["reflection", "kidnap"] and faults["seed"] == 2
    assert {e["kind"] for e in faults["events"]} == {"reflection", "kidnap"}


def test_replay_faults_refuses_an_unknown_kind(capsys):
    with pytest.raises(SystemExit) as e:
        main(["replay", "sample:tiers", "--faults", "nearest,solar_flare"])
    assert e.value.code == 2
    assert "unknown kind solar_flare" in capsys.readouterr().err


def test_report_faults_summary(tmp_path):
    out = tmp_path / "faults"
    assert main(["report", "faults", "--mrclam", "none", "--tiers", "sample:tiers", "--faults", "nearest,dropout",
                 "--modes", "relative", "--time-limit", "40", "--no-progress", "--report", str(out)]) == 0
    summary = json.loads((out / "summary.json").read_text())
    runs = summary["runs"]
    assert set(runs) == {"tiers/relative/clean", "tiers/relative/nearest", "tiers/relative/dropout"}
    for key in ("tiers/relative/nearest", "tiers/relative/dropout"):
        row = runs[key]
        assert row["events"] and row["events"][0]["kind"] == row["fault"]
        assert set(row["methods"]) == {"isam2", "batch", "ekf"}
        for m in row["methods"].values():
            assert m["ate_growth"] is not None and m["pairwise_growth"] is not None
        assert set(row["targets"]) == {"isam2_within_10pct", "isam2_no_worse_than_ekf", "batch_within_5pct"}
    clean = runs["tiers/relative/clean"]["methods"]
    assert clean["isam2"]["ate_growth"] == 0.0  # the clean run against itself
    assert "ekf" in clean and "gated" in clean["ekf"]["detections"]
    md = (out / "summary.md").read_text()
    assert md.startswith("# fleetloc report faults") and "| tiers | relative | nearest |" in md
    assert (out / "tiers-relative-dropout" / "report.json").exists()
