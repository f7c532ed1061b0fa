"""`fleetloc bench scale` end to end at a small scale: one live run per fleet size, the estimator alone
on each server log afterwards, the table, the JSON keys and the plot."""

from __future__ import annotations

import json

import pytest

from fleetloc.tools.bench_scale import COLUMNS, fleet_sizes, table
from fleetloc.tools.cli import main


def test_bench_scale_runs_each_fleet_size_and_separates_estimator_from_transport(tmp_path):
    out, png, md = tmp_path / "scale.json", tmp_path / "scale.png", tmp_path / "scale.md"
    assert main(["bench", "scale", "--robots", "3,2", "--duration-s", "4", "--publishers", "1", "--lag-s", "3",
                 "--json", str(out), "--plot", str(png), "--markdown", str(md)]) == 0
    res = json.loads(out.read_text())
    runs = res["runs"]
    assert [r["robots"] for r in runs] == [2, 3]  # sorted, one run each
    for r in runs:
        assert {k for k, _, _ in COLUMNS} <= set(r)
        assert r["sent"] > 0 and r["lost"] == 0 and r["received"] == r["sent"]
        # the estimator alone replayed the server's log: less CPU than the whole server, and the split adds up
        assert 0 < r["estimator_alone_cpu_s"] < r["server_cpu_s"]
        assert r["server_us_per_obs"] == pytest.approx(r["estimator_alone_us_per_obs"] + r["transport_us_per_obs"])
        assert r["rss_series_mb"] and r["estimate_hz"] > 0
    assert runs[0]["ratio_to_first"] == 1.0
    assert res["how"] and res["machine"]["cpus"] >= 1
    assert png.stat().st_size > 10_000
    assert md.read_text().count("\n") == 4 and md.read_text().startswith("| robots |")


def test_fleet_sizes_parse_and_refuse_in_one_line():
    assert fleet_sizes("100,10, 20,10") == [10, 20, 100]
    with pytest.raises(Exception, match="at least 2"):
        fleet_sizes("1,5")
    with pytest.raises(Exception, match="whole numbers"):
        fleet_sizes("ten")


def test_table_has_a_row_per_run_and_dashes_for_missing_values():
    row = {k: 1 for k, _, _ in COLUMNS} | {"p99_ms": None}
    text = table([row, row], markdown=True)
    assert text.splitlines()[0].startswith("| robots |") and len(text.splitlines()) == 4
    assert "| - |" in text


def test_profile_scale_times_the_estimators_phases_with_and_without_the_root_ordering():
    from fleetloc.tools.profile_scale import profile

    with_root = profile(3, 15.0, lag_s=4.0)
    assert with_root["linked"] >= 2 and with_root["cpu_us_per_obs"] > 0 and with_root["newest_in_root"]
    phases = with_root["phases"]
    assert phases["iSAM2 update"]["calls"] > 0 and "joint marginal (root)" in phases
    plain = profile(3, 15.0, lag_s=4.0, root=False)
    assert "joint marginal (root)" not in plain["phases"]
    # the estimates' covariances came from the root's joint (key by key only before two robots linked)
    one_by_one = phases.get("marginal key by key", {"calls": 0})["calls"]
    assert one_by_one * 5 < plain["phases"]["marginal key by key"]["calls"]
