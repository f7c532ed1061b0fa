"""`fleetloc report dmls` wiring: the parser and the summary arithmetic (the full run is the report itself)."""

from __future__ import annotations

import argparse

import pytest

from fleetloc.tools import report_dmls as R
from fleetloc.tools.experiments import dmls as D


def test_register_adds_the_dmls_report():
    parser = argparse.ArgumentParser()
    R.register(parser.add_subparsers(dest="kind", required=True))
    args = parser.parse_args(["dmls", "--report", "x", "--seed", "3", "--detector", "oracle", "--no-progress"])
    assert (args.report, args.seed, args.detector, args.no_progress, args.func) == ("x", 3, "oracle", True, R.run)
    with pytest.raises(SystemExit):
        parser.parse_args(["dmls", "--detector", "magic"])


def test_summary_counts_detections_errors_and_wrong_poses():
    truth = (1.0, 0.0, 0.0)

    class Ok:
        ok, status = True, "ok"

        def __init__(self, xyt):
            self.pose_xyt = xyt

    class No:
        ok, status, pose_xyt = False, "not_detected", None

    rows = [{"dmls": D.method_row(Ok((1.0, 0.01, 0.0349)), truth)},   # 2 deg off
            {"dmls": D.method_row(Ok((1.0, 0.0, -0.0698)), truth)},   # 4 deg off
            {"dmls": D.method_row(Ok((1.5, 0.0, 0.0)), truth)},       # 0.5 m off: wrong
            {"dmls": D.method_row(No(), truth)}]
    s = D.method_summary(rows, "dmls")
    assert s["dmls_detected"] == 3 and s["dmls_wrong_poses"] == 1
    assert s["dmls_mean_abs_heading_err_deg"] == pytest.approx((2.0 + 4.0 + 0.0) / 3, abs=0.01)
