"""`fleetloc bench load` end to end at a small scale: the JSON keys users' scripts read, nothing lost."""

from __future__ import annotations

import json

from fleetloc.tools.bench_load import KEYS, latencies_ms
from fleetloc.tools.cli import main

import numpy as np


def test_bench_load_writes_the_documented_keys_and_loses_nothing(tmp_path):
    out = tmp_path / "load.json"
    assert main(["bench", "load", "--robots", "3", "--duration-s", "4", "--publishers", "1", "--lag-s", "3",
                 "--json", str(out)]) == 0
    res = json.loads(out.read_text())
    assert set(KEYS) <= set(res)
    assert res["sent"] > 0 and res["received"] == res["sent"] and res["lost"] == 0
    assert 0 < res["p50_ms"] <= res["p99_ms"] < 5000
    assert res["overhead_vs_inprocess"] > 0 and res["rss_end_mb"] > 0
    assert 0 < res["rss_start_mb"] <= res["rss_peak_mb"] and res["rss_load_end_mb"] <= res["rss_peak_mb"]
    # the side-by-side baseline took the same observations and stepped like the server
    assert res["inprocess_accepted"] == res["sent"] and res["inprocess_steps"] > 0


def test_latency_is_the_first_estimate_that_includes_the_observation():
    published = {"a": np.array([100, 200, 300], dtype=np.int64) * 10**6}
    # (robot, n_obs, receive time): obs 0 included at 150 ms, obs 1 and 2 at 320 ms
    estimates = [("a", 1, 150 * 10**6), ("a", 1, 250 * 10**6), ("a", 3, 320 * 10**6)]
    assert latencies_ms(published, estimates).tolist() == [50.0, 120.0, 20.0]
