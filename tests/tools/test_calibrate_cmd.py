"""`fleetloc calibrate`: the embedded excerpt's first 30 s calibrated from its observations alone,
written as a noise file that `fleetloc replay --noise-params` takes, with what it could not identify said."""

from __future__ import annotations

import json

from fleetloc.datasets.mrclam_noise import NoiseParams
from fleetloc.tools.cli import main


def test_calibrate_writes_what_replay_takes(tmp_path, capsys) -> None:
    out = tmp_path / "calib.json"
    assert main(["calibrate", "sample:mrclam6", "--until-s", "30", "--out", str(out)]) == 0
    err = capsys.readouterr().err
    params = NoiseParams.from_dict(json.loads(out.read_text()))
    assert 0 < params.odom_sigma_v < 1 and 0 < params.robot_target.sigma_range_m < 1
    assert "parameters applied" in err and "not identified" in err and str(out) in err
    assert main(["replay", "sample:mrclam6", "--time-limit", "30", "--methods", "ekf", "--noise-params", str(out),
                 "--no-progress"]) == 0
    assert "ekf" in capsys.readouterr().out


def test_a_bad_until_is_one_line(tmp_path, capsys) -> None:
    assert main(["calibrate", "sample:mrclam6", "--until-s", "-1", "--out", str(tmp_path / "c.json")]) != 0
    assert "--until-s -1.0: must be > 0 seconds" in capsys.readouterr().err


def test_calibrate_a_pyfg_file_by_its_path(tmp_path, capsys) -> None:
    """A .pyfg file is a TIERS team, not a server log (a log may be one .mcap file, so a file path alone
    does not say which): the TIERS noise JSON comes out."""
    import shutil
    from importlib import resources

    from fleetloc.datasets.tiers_noise import TiersNoise

    pyfg = tmp_path / "team.pyfg"
    shutil.copy(str(resources.files("fleetloc.datasets") / "sample" / "tiers" / "tiers.pyfg"), pyfg)
    out = tmp_path / "calib.json"
    assert main(["calibrate", str(pyfg), "--mode", "relative", "--until-s", "30", "--out", str(out)]) == 0
    assert set(TiersNoise.from_dict(json.loads(out.read_text())).odometry) == {"A", "B", "C", "D"}
