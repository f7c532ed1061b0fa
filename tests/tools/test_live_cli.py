"""`fleetloc demo` end to end (server + simulated team on loopback) and `fleetloc replay` of its log."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np

from fleetloc.tools.cli import main
from fleetloc.transports.log_source import load_log
from fleetloc.transports.mcap_log import read_estimates


def test_demo_reports_what_the_server_published_and_replay_reproduces_it(tmp_path):
    """The demo's "isam2" row scores load_log(LOG).live, the log's write-ahead events replayed through
    FusionCore; every linked estimate the server published and logged (at most 1 Hz per robot of wall
    time: the reference robot's first one always, ~5 here) must be one of those, bit for bit (stamp,
    pose, covariance). `fleetloc replay LOG` then gives the same numbers: that is the same load_log
    path again, so it checks the replay command on a demo log, not live against replay."""
    out = tmp_path / "demo"
    rrd = tmp_path / "demo.rrd"
    assert main(["demo", "--duration-s", "10", "--speed", "10", "--report", str(out), "--rerun", str(rrd),
                 "--no-progress"]) == 0
    rep = json.loads((out / "report.json").read_text())
    assert set(rep["methods"]) == {"isam2", "batch", "ekf", "deadreckoning"}  # the replay report's layout
    n = {name: m["n_evaluated"] for name, m in rep["methods"].items()}
    for name, m in rep["methods"].items():
        assert math.isfinite(m["ate_rmse_m"]), name
        # every method is scored at the same stamps (those the server published at); isam2 has no
        # linked estimate of r1..r3 before their first link, 2.5-3.3 s into the 10 s run
        assert m["coverage"] > (0.7 if name == "isam2" else 0.99), (name, m["coverage"])
    assert n["batch"] == n["ekf"] == n["deadreckoning"] >= n["isam2"] > 0.7 * n["ekf"], n
    assert rep["methods"]["isam2"]["ate_rmse_m"] < 0.3  # a sane live estimate (10 s of data: no ranking claimed)
    # the live graph's links: r0's start given at 0 s (link times count from its first node, as serve
    # says them), the others aligned 2.5-3.3 s in
    links = rep["methods"]["isam2"]["links"]
    assert set(links) == {"r0", "r1", "r2", "r3"} and links["r0"]["by"] == "start given"
    assert links["r0"]["linked_at_s"] == 0.0
    for r in ("r1", "r2", "r3"):
        assert links[r]["by"] == "point alignment" and 1.0 < links[r]["linked_at_s"] < 6.0, links[r]
        assert links[r]["error_m"] < 0.3, links[r]
    assert rep["extra"]["demo"]["all_acknowledged"] is True
    assert rrd.stat().st_size > 10_000
    verify = subprocess.run([sys.executable, "-m", "rerun", "rrd", "verify", str(rrd)], capture_output=True, text=True)
    assert verify.returncode == 0, verify.stderr[-2000:]

    live = load_log(out / "log").live
    published = [e for _, e in read_estimates(out / "log") if e.linked]
    assert published and set(live) == {"r0", "r1", "r2", "r3"}
    for e in published:
        tr = live[e.robot]
        same = [i for i in np.nonzero(tr.stamps_ns == e.stamp_ns)[0]
                if tuple(tr.xyt[i]) == e.xyt and np.array_equal(tr.cov[i], np.array(e.cov_3x3))]
        assert same, (e, tr.stamps_ns[-3:], tr.xyt[-3:])

    again = tmp_path / "again"
    assert main(["replay", str(out / "log"), "--report", str(again), "--methods", "isam2", "--no-progress"]) == 0
    rep2 = json.loads((again / "report.json").read_text())
    assert rep2["methods"]["isam2"]["ate_rmse_m"] == rep["methods"]["isam2"]["ate_rmse_m"]


def test_replay_of_a_missing_log_is_a_clear_error(tmp_path, capsys):
    assert main(["replay", str(tmp_path / "nothing.mcap")]) == 2
    assert "no fleetloc MCAP log" in capsys.readouterr().err
