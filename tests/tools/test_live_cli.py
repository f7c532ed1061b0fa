"""`fleetloc demo` end to end (server + simulated team on loopback) and `fleetloc replay` of its log."""

from __future__ import annotations

import json
import math
import subprocess
import sys

from fleetloc.tools.cli import main


def test_demo_then_replay_of_its_log_give_the_same_report(tmp_path):
    out = tmp_path / "demo"
    rrd = tmp_path / "demo.rrd"
    assert main(["demo", "--duration-s", "10", "--speed", "10", "--report", str(out), "--rerun", str(rrd),
                 "--no-progress"]) == 0
    rep = json.loads((out / "report.json").read_text())
    assert set(rep["methods"]) == {"isam2", "batch", "ekf", "deadreckoning"}  # the replay report's layout
    for m in rep["methods"].values():
        assert math.isfinite(m["ate_rmse_m"]) and m["coverage"] > 0.9
    assert rep["methods"]["isam2"]["ate_rmse_m"] < 0.3  # a sane live estimate (10 s of data: no ranking claimed)
    assert rep["extra"]["demo"]["all_acknowledged"] is True
    assert rrd.stat().st_size > 10_000
    verify = subprocess.run([sys.executable, "-m", "rerun", "rrd", "verify", str(rrd)], capture_output=True, text=True)
    assert verify.returncode == 0, verify.stderr[-2000:]

    again = tmp_path / "again"
    assert main(["replay", str(out / "log"), "--report", str(again), "--methods", "isam2", "--no-progress"]) == 0
    rep2 = json.loads((again / "report.json").read_text())
    assert rep2["methods"]["isam2"]["ate_rmse_m"] == rep["methods"]["isam2"]["ate_rmse_m"]  # live == replay


def test_replay_of_a_missing_log_is_a_clear_error(tmp_path, capsys):
    assert main(["replay", str(tmp_path / "nothing.mcap")]) == 2
    assert "no fleetloc MCAP log" in capsys.readouterr().err
