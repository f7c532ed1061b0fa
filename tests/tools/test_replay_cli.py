"""`fleetloc replay` smoke test on the embedded sample: real files, finite numbers, beats dead reckoning."""

from __future__ import annotations

import json
import math

import pytest

from fleetloc.tools.cli import main


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    out = tmp_path_factory.mktemp("replay")
    assert main(["replay", "sample:mrclam6", "--mode", "landmarks", "--report", str(out), "--no-progress",
                 "--time-limit", "120"]) == 0
    return out, json.loads((out / "report.json").read_text())


def test_report_has_the_documented_keys_and_finite_numbers(report):
    out, rep = report
    assert rep["source"] == "sample:mrclam6" and rep["mode"] == "landmarks" and rep["duration_s"] > 100
    assert set(rep["methods"]) == {"isam2", "batch", "ekf", "deadreckoning"}
    for name, m in rep["methods"].items():
        for key in ("ate_rmse_m", "heading_rmse_deg", "pairwise_rmse_m", "nees", "wall_s", "realtime_factor"):
            assert isinstance(m[key], float) and math.isfinite(m[key]), (name, key, m[key])
        assert set(m["per_robot"]) == {f"robot{i}" for i in range(1, 6)}
        assert all(math.isfinite(v["ate_rmse_m"]) for v in m["per_robot"].values())
    for f in ("report.md", "trajectories.png", "errors.png", "tum/isam2_robot1.txt", "tum/truth_robot1.txt"):
        assert (out / f).stat().st_size > 0, f


def test_graph_methods_beat_dead_reckoning(report):
    _, rep = report
    dr = rep["methods"]["deadreckoning"]
    for name in ("isam2", "batch", "ekf"):
        assert rep["methods"][name]["ate_rmse_m"] < dr["ate_rmse_m"] / 2
        assert rep["methods"][name]["pairwise_rmse_m"] < dr["pairwise_rmse_m"]


def test_bad_source_is_a_clear_error(tmp_path, capsys):
    assert main(["replay", str(tmp_path / "nope")]) == 2
    assert "no such file" in capsys.readouterr().err
    assert main(["replay", str(tmp_path)]) == 2
    assert "not an MRCLAM dataset" in capsys.readouterr().err


def test_report_mrclam_summarises_both_modes(tmp_path):
    out = tmp_path / "rep"
    assert main(["report", "mrclam", "sample:mrclam6", "--report", str(out), "--time-limit", "60", "--no-progress",
                 "--methods", "isam2,ekf"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    for mode in ("relative", "landmarks"):
        entry = summary["modes"][mode]
        assert entry["vs_ekf"]["ekf"] == {"ate": 1.0, "pairwise": 1.0}
        ratio = entry["clean"]["isam2"]["ate_rmse_m"] / entry["clean"]["ekf"]["ate_rmse_m"]
        assert entry["vs_ekf"]["isam2"]["ate"] == pytest.approx(ratio)
        growth = entry["outliers"]["isam2"]["ate_rmse_m"] / entry["clean"]["isam2"]["ate_rmse_m"] - 1
        assert entry["outlier_ate_growth"]["isam2"] == pytest.approx(growth)
        assert (out / f"{mode}-outliers" / "report.json").exists()
    assert "## landmarks" in (out / "summary.md").read_text()


def test_report_tiers_is_the_same_comparison_on_the_uwb_team(tmp_path, capsys):
    """`fleetloc report tiers`: both modes of the TIERS team (here its embedded first 60 s, 30 s of it),
    clean and with misassociated ranges; the other kind's data is refused with the command to use."""
    out = tmp_path / "rep"
    assert main(["report", "tiers", "sample:tiers", "--report", str(out), "--time-limit", "30", "--no-progress",
                 "--methods", "isam2,ekf"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["source"] == "sample:tiers" and set(summary["modes"]) == {"relative", "landmarks"}
    for mode in ("relative", "landmarks"):
        assert (out / f"{mode}-outliers" / "report.json").exists()
        assert summary["modes"][mode]["outlier_ate_growth"]["ekf"] is not None
    assert (out / "summary.md").read_text().startswith("# fleetloc report tiers: sample:tiers")
    assert "Only the first 30 s of the data were used" in (out / "summary.md").read_text()
    assert summary["time_limit_s"] == 30.0
    capsys.readouterr()
    refused = tmp_path / "refused"
    assert main(["report", "tiers", "sample:mrclam6", "--report", str(refused)]) == 2
    assert "sample:mrclam6 is MRCLAM data: use `fleetloc report mrclam`" in capsys.readouterr().err
    assert main(["report", "tiers", str(tmp_path), "--report", str(refused)]) == 2
    assert f"{tmp_path}: not a TIERS .pyfg file or sample:tiers" in capsys.readouterr().err
    assert main(["report", "mrclam", str(tmp_path / "none"), "--report", str(refused)]) == 2
    assert "no such file or directory" in capsys.readouterr().err
    assert not refused.exists()  # refused before anything is written


def test_report_mrclam_over_several_seeds(tmp_path, capsys):
    """--seeds: one outlier run per seed, the growth at each and the worst; the first seed's run is
    the one `outlier_ate_growth` (what scripts read) and the plain folder names refer to."""
    out = tmp_path / "rep"
    assert main(["report", "mrclam", "sample:mrclam6", "--report", str(out), "--time-limit", "40", "--no-progress",
                 "--methods", "isam2,ekf", "--seeds", "3,5"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["outliers"]["seeds"] == [3, 5] and summary["outliers"]["seed"] == 3
    for mode in ("relative", "landmarks"):
        entry = summary["modes"][mode]
        clean = entry["clean"]["isam2"]["ate_rmse_m"]
        growth = {s: entry[label]["isam2"]["ate_rmse_m"] / clean - 1 for s, label in ((3, "outliers"), (5, "outliers@5"))}
        assert entry["outlier_ate_growth"]["isam2"] == pytest.approx(growth[3])
        assert entry["outlier_ate_growth_by_seed"]["5"]["isam2"] == pytest.approx(growth[5])
        assert entry["outlier_ate_growth_worst"]["isam2"] == pytest.approx(max(growth.values()))
        assert (out / f"{mode}-outliers-seed5" / "report.json").exists()
    assert "growth, seeds 3 / 5" in (out / "summary.md").read_text()
    capsys.readouterr()
    with pytest.raises(SystemExit):
        main(["report", "mrclam", "sample:mrclam6", "--seeds", "1,1"])
    assert "distinct integers" in capsys.readouterr().err


def test_bench_replay_writes_the_documented_keys(tmp_path):
    """Machine-readable output (what users' scripts read); speed itself is not asserted here."""
    out = tmp_path / "bench.json"
    assert main(["bench", "replay", "sample:mrclam6", "--mode", "relative", "--repeats", "1",
                 "--json", str(out)]) == 0
    bench = json.loads(out.read_text())
    for key in ("realtime_factor", "overhead_vs_raw_gtsam", "fleetloc_wall_s", "raw_gtsam_wall_s"):
        assert isinstance(bench[key], float) and math.isfinite(bench[key]) and bench[key] > 0, key
    assert bench["isam2_updates"] > 100
    assert bench["realtime_factor"] == pytest.approx(bench["duration_s"] / bench["fleetloc_wall_s"])


def test_graph_options_change_the_graph_and_are_recorded(tmp_path, capsys):
    """--graph NAME=VALUE changes a GraphConfig field for the graph methods (here the gate's cross
    covariances, off: fewer measurements verified) and report.json records it; a bad name or value
    is a clear error naming it."""
    runs = {}
    for label, extra in (("default", []), ("blockdiag", ["--graph", "gate_cross_covariance=false"])):
        out = tmp_path / label
        assert main(["replay", "sample:mrclam6", "--mode", "relative", "--methods", "isam2", "--time-limit", "120",
                     "--no-progress", "--report", str(out), *extra]) == 0
        runs[label] = json.loads((out / "report.json").read_text())
    assert runs["blockdiag"]["extra"]["graph_overrides"] == {"gate_cross_covariance": False}
    assert runs["default"]["extra"]["graph_overrides"] == {}
    verified = {k: r["methods"]["isam2"]["info"]["graph_stats"].get("gate_verified", 0) for k, r in runs.items()}
    assert verified["default"] > verified["blockdiag"]
    capsys.readouterr()
    for bad, words in (("robust_k=abc", "robust_k"), ("no_such_knob=1", "gate_cross_covariance"),
                       ("reference_robot=robot2", "expected NAME=VALUE")):
        with pytest.raises(SystemExit):
            main(["replay", "sample:mrclam6", "--graph", bad])
        assert words in capsys.readouterr().err, bad

