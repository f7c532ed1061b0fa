"""tools.bench_graph: the load benchmark's JSON on a small team, every mode side by side."""

from __future__ import annotations

import json

import pytest

from fleetloc.tools import bench_graph


def test_bench_graph_writes_both_modes(tmp_path):
    out = tmp_path / "bench.json"
    args = ["--robots", "4", "--duration-s", "30", "--lag-s", "5", "--sample-s", "5", "--warmup-s", "15",
            "--in-process", "--json", str(out)]
    assert bench_graph.main(args) == 0
    data = json.loads(out.read_text())
    assert set(data["modes"]) == {"default", "bounded", "deferred"}
    d, b, q = data["modes"]["default"], data["modes"]["bounded"], data["modes"]["deferred"]
    for r in (d, b, q):
        for key in ("p50_ms", "p99_ms", "throughput_obs_s", "rss_start_mb", "rss_end_mb", "cpu_p99_ms",
                    "realtime_factor", "ate_rmse_m", "isam2_variables_end"):
            assert r[key] is not None and r[key] >= 0, key
        assert r["p50_ms"] <= r["p99_ms"] <= r["max_ms"]
        assert r["observations"] > 4 * 30 * 20  # every odometry sample and the measurements
        assert r["coverage"] > 0.9
    # 4 robots x 1 measurement per tick at 5 Hz: nodes at 5 Hz per robot; the bounded graph keeps
    # about lag_s + marginalize_every_s of them, the default all 30 s
    assert b["isam2_variables_end"] < 0.4 * d["isam2_variables_end"]
    assert b["graph_stats"]["marginalized"] > 0 and "marginalized" not in d["graph_stats"]
    assert abs(b["ate_rmse_m"] - d["ate_rmse_m"]) < 0.05 and abs(q["ate_rmse_m"] - b["ate_rmse_m"]) < 0.05
    # deferred: the marginalisations ran in marginalize() calls, outside the batches
    assert q["marginalize_calls"] > 0 and q["graph_stats"]["marginalized"] > 0
    assert b["marginalize_calls"] == 0 and b["marginalize_max_ms"] is None
    assert [s["data_s"] for s in b["samples"]][:3] == pytest.approx([0.05, 5.0, 10.0])
