"""`fleetloc report calibration` end to end on the embedded TIERS excerpt (one mode, one method):
the three models' rows, the ratio row, the verdicts, and the self-calibrated model as a file
`--noise-params` takes."""

from __future__ import annotations

import json
import re

from fleetloc.datasets.tiers_noise import TiersNoise
from fleetloc.tools.cli import main


def test_report_calibration_on_the_tiers_excerpt(tmp_path, capsys) -> None:
    out = tmp_path / "rc"
    assert main(["report", "calibration", "--sources", "tiers", "--tiers", "sample:tiers", "--modes", "relative",
                 "--methods", "ekf", "--no-holdout", "--report", str(out), "--no-progress"]) == 0
    md = (out / "calibration.md").read_text()
    assert capsys.readouterr().out.strip() == md.strip()
    for model in ("nominal", "self-calibrated", "truth-identified", "x truth"):
        assert re.search(rf"^\| relative \| {model} \| ", md, re.M), model
    # ATE / pairwise / NEES (band) in every model cell
    assert re.search(r"\| relative \| nominal \| \d\.\d{3} / \d\.\d{3} / \d+\.\d\d \(\d\.\d\d-\d\.\d\d\) \|", md)
    assert "ekf ATE and pairwise <= 1.1x truth-identified" in md
    data = json.loads((out / "calibration.json").read_text())
    rows = data["tiers"]["rows"]
    assert [r["model"] for r in rows] == ["nominal", "self-calibrated", "truth-identified"]
    ekf = rows[2]["scores"]["ekf"]
    assert ekf["ate_m"] > 0 and ekf["nees_band"][0] < 1 < ekf["nees_band"][1]
    TiersNoise.from_dict(json.loads((out / "calib-tiers-relative.json").read_text()))
