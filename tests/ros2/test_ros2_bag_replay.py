"""`fleetloc export rosbag2 SOURCE OUT && fleetloc replay OUT` gives the source's numbers (the issue's
must-show, on the first 60 s of sample:mrclam6 so it runs in a test's time; the whole sample is
in the closing note), through the CLI as a user types it; and the CLI's one-line errors."""

from __future__ import annotations

import json

import pytest

from fleetloc.tools.cli import main

METHODS = ("isam2", "batch", "ekf")


def _metrics(report_dir) -> dict:
    return json.loads((report_dir / "report.json").read_text())["methods"]


def test_exported_bag_replays_to_the_sources_numbers(tmp_path, capsys):
    bag, r, s = tmp_path / "bag", tmp_path / "r", tmp_path / "s"
    assert main(["export", "rosbag2", "sample:mrclam6", str(bag), "--time-limit", "60", "--no-progress"]) == 0
    assert main(["replay", str(bag), "--report", str(r), "--no-progress"]) == 0
    assert main(["replay", "sample:mrclam6", "--time-limit", "60", "--report", str(s), "--no-progress"]) == 0
    got, want = _metrics(r), _metrics(s)
    for m in METHODS:
        for k in ("ate_rmse_m", "pairwise_rmse_m"):
            # every number to 1e-6 m but the batch's ATE: its optimum is flat along the team's heading,
            # so one-ulp changes move it by 2-6e-6 m (the source's own PSDs as PSD / dt * dt: 1.8e-6 m),
            # and a nav_msgs/Odometry cannot give every PSD back exactly (its twist covariance is
            # PSD / dt: fewer floats than PSDs; docs/ros2.md, "Bags")
            tol = 1e-5 if (m, k) == ("batch", "ate_rmse_m") else 1e-6
            assert got[m][k] == pytest.approx(want[m][k], abs=tol), (m, k)
    assert "mode bag" in capsys.readouterr().err


@pytest.mark.parametrize("argv, says", [
    (["export", "rosbag2", "sample:nothing", "{out}"], "no embedded sample"),
    (["export", "rosbag2", "sample:mrclam6", "{exists}"], "exists"),
    (["replay", "sample:mrclam6", "--ros2-map", "x.yaml"], "only for a rosbag2 folder"),
    (["replay", "{bag}", "--mode", "landmarks"], "not for a rosbag2 folder"),
    (["replay", "{bag}", "--ros2-map", "{nomap}"], "--ros2-map"),
    (["serve", "--ros2-map", "x.yaml", "--no-log"], "only with --ros2"),
])
def test_one_line_errors(tmp_path, capsys, argv, says):
    bag = tmp_path / "bag"
    bag.mkdir()
    (bag / "metadata.yaml").write_text("rosbag2_bagfile_information: {}\n")
    paths = {"out": tmp_path / "out", "exists": tmp_path, "bag": bag, "nomap": tmp_path / "none.yaml"}
    assert main([a.format(**paths) for a in argv]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("fleetloc: error:") and says in err[0], err
