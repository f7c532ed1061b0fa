"""The calibration reads no truth: scrambling a dataset's Vicon truth files gives the same bytes.

The robots' Groundtruth files of a copy of the embedded excerpt are replaced by a random walk; the
landmark map (Landmark_Groundtruth) is kept, as it is the surveyed map the graph is given in
landmarks mode (in relative mode it is not read either). The first CALIBRATION_S seconds keep it fast.
"""

from __future__ import annotations

import gzip
import json
import shutil
from importlib import resources
from pathlib import Path

import numpy as np

from fleetloc.tools.calibration.engine import calibrate_problem, problem_for

CALIBRATION_S = 60.0


def _scramble(dst: Path) -> None:
    rng = np.random.default_rng(3)
    for f in sorted(dst.glob("Robot*_Groundtruth.dat.gz")):
        lines = gzip.open(f, "rt").read().splitlines()
        out = []
        for line in lines:
            if line.startswith("#") or not line.strip():
                out.append(line)
                continue
            t, x, y, th = line.split()
            out.append(f"{t} {float(x) + rng.normal(0, 2):.6f} {float(y) + rng.normal(0, 2):.6f} {rng.uniform(-3, 3):.6f}")
        with gzip.open(f, "wt") as fh:
            fh.write("\n".join(out) + "\n")


def _calib_bytes(source: str, mode: str) -> str:
    return json.dumps(calibrate_problem(problem_for(source, mode, until_s=CALIBRATION_S)).to_dict(), indent=1)


def test_scrambled_truth_gives_byte_identical_calibration(tmp_path: Path) -> None:
    src = resources.files("fleetloc.datasets") / "sample" / "mrclam6"
    dst = tmp_path / "mrclam6"
    shutil.copytree(str(src), dst)
    _scramble(dst)
    assert gzip.open(dst / "Robot1_Groundtruth.dat.gz", "rt").read() != gzip.open(src / "Robot1_Groundtruth.dat.gz", "rt").read()
    original = _calib_bytes(str(src), "landmarks").replace(str(src), "")
    scrambled = _calib_bytes(str(dst), "landmarks").replace(str(dst), "")
    assert original == scrambled
