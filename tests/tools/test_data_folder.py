"""The full datasets the reports default to are found in the data folder ($FLEETLOC_DATA, else
./data), and a missing one is one line saying what it is, where it was looked for and where to get it."""

from __future__ import annotations

import shutil
from pathlib import Path

from fleetloc.tools.cli import main
from fleetloc.tools.commands import TIERS_PYFG, data_default

SAMPLE_TIERS = Path(__file__).resolve().parents[2] / "datasets" / "sample" / "tiers" / "tiers.pyfg"


def test_a_missing_default_dataset_says_what_and_where_to_get_it(tmp_path, monkeypatch, capsys) -> None:
    monkeypatch.setenv("FLEETLOC_DATA", str(tmp_path))
    assert main(["report", "tiers", "--report", str(tmp_path / "out"), "--no-progress"]) != 0
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    assert str(tmp_path / "tiers_uwb_pyfg" / "tiers.pyfg") in err
    assert "github.com/MarineRoboticsGroup/cora" in err and "sample:tiers" in err and "docs/datasets.md" in err


def test_the_data_folder_is_fleetloc_data_else_the_current_directory(tmp_path, monkeypatch) -> None:
    (tmp_path / "env" / "tiers_uwb_pyfg").mkdir(parents=True)
    shutil.copy(SAMPLE_TIERS, tmp_path / "env" / "tiers_uwb_pyfg" / "tiers.pyfg")
    monkeypatch.setenv("FLEETLOC_DATA", str(tmp_path / "env"))
    assert data_default(TIERS_PYFG) == str(tmp_path / "env" / "tiers_uwb_pyfg" / "tiers.pyfg")
    monkeypatch.delenv("FLEETLOC_DATA")
    (tmp_path / "cwd" / "data" / "tiers_uwb_pyfg").mkdir(parents=True)
    shutil.copy(SAMPLE_TIERS, tmp_path / "cwd" / "data" / "tiers_uwb_pyfg" / "tiers.pyfg")
    monkeypatch.chdir(tmp_path / "cwd")
    assert data_default(TIERS_PYFG) == str(Path("data") / "tiers_uwb_pyfg" / "tiers.pyfg")
