"""render_log: a recorded MCAP log drawn into rerun (estimates, truth, measurement lines)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import rerun.chunk as rrc

from fleetloc.estimator.types import RobotEstimate
from fleetloc.factors.base import diag
from fleetloc.factors.errors import DecodeError
from fleetloc.factors.odometry import Odometry
from fleetloc.factors.range_bearing import RangeBearing
from fleetloc.transports.mcap_log import McapLog, ReadStats
from fleetloc.transports.rerun_log import render_log
from fleetloc.transports.rerun_sink import RerunSink

TRUTH_SCHEMA = {"type": "object"}


def _write_log(directory: Path) -> None:
    with McapLog(directory, "f") as log:
        # r1 measures r2 before any estimate exists: nothing to draw from yet
        rb = RangeBearing(robot="r1", target="r2", stamp_ns=100, range_m=2.0, bearing_rad=math.pi / 2,
                          sigma_range_m=0.1, sigma_bearing_rad=0.01)
        log.write_observation(rb)
        log.write_estimate(RobotEstimate.build("r1", 150, (1.0, 1.0, 0.0), diag(0.1, 0.1, 0.1), (0, 0, 0),
                                               linked=True))
        log.write_estimate(RobotEstimate.build("r2", 150, (9.0, 9.0, 0.0), None, None, linked=False))
        log.write_observation(Odometry(robot="r1", stamp_ns=200, start_ns=150, delta_xyt=(0.1, 0, 0),
                                       delta_cov_3x3=diag(0.01, 0.01, 0.01)))
        log.write_observation(RangeBearing(robot="r1", target="r2", stamp_ns=210, seq=1, range_m=2.0,
                                           bearing_rad=math.pi / 2, sigma_range_m=0.1, sigma_bearing_rad=0.01))
        for i in range(3):
            log.write_record("fleetloc/f/r1/truth", {"robot": "r1", "stamp_ns": 100 * i, "xyt": [0.1 * i, 1.0, 0.0]},
                             schema_name="fleetloc.truth", schema=TRUTH_SCHEMA)


def test_render_log_draws_estimates_truth_and_measurements(tmp_path: Path) -> None:
    _write_log(tmp_path / "log")
    path = tmp_path / "log.rrd"
    with RerunSink(str(path)) as sink:
        counts = render_log(tmp_path / "log", sink)
    assert counts == {"estimates": 2, "truth": 3, "measurements": 1, "undrawn_observations": 1}
    assert sink.unlinked_skipped == 1
    store = rrc.RrdReader(path).store()
    paths = set(store.schema().entity_paths())
    assert {"/world/estimate/r1/pose", "/world/truth/r1/pose", "/world/measurements/r1/r2"} <= paths
    line = None
    for chunk in store.stream().to_chunks():
        if str(chunk.entity_path) == "/world/measurements/r1/r2":
            line = chunk.to_record_batch().column("LineStrips3D:strips").to_pylist()[-1][0]
    # r1 at (1, 1) heading 0 sees r2 2 m to its left: the line ends at (1, 3)
    np.testing.assert_allclose(line, [[1.0, 1.0, 0.0], [1.0, 3.0, 0.0]], atol=1e-5)


def test_render_log_corrupt_truth_is_refused_or_counted(tmp_path: Path) -> None:
    with McapLog(tmp_path / "log", "f") as log:
        log.write_record("fleetloc/f/r1/truth", {"robot": "r1"}, schema_name="fleetloc.truth", schema=TRUTH_SCHEMA)
    with RerunSink(str(tmp_path / "a.rrd")) as sink:
        with pytest.raises(DecodeError, match="bad truth"):
            render_log(tmp_path / "log", sink)
        stats = ReadStats()
        assert render_log(tmp_path / "log", sink, strict=False, stats=stats)["truth"] == 0
        assert len(stats.skipped) == 1
