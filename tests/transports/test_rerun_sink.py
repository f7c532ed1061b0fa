"""RerunSink: the .rrd file is written, loads with the rerun SDK, and holds the expected entities and values."""

from __future__ import annotations

import math
import socket
import subprocess
import sys
import urllib.request
from pathlib import Path

import gtsam
import numpy as np
import pytest
import rerun.chunk as rrc
from scipy.stats import chi2

from fleetloc.estimator.types import RobotEstimate, Trajectory
from fleetloc.factors.bearing import Bearing
from fleetloc.factors.errors import ValidationError
from fleetloc.factors.range import Range
from fleetloc.factors.range_bearing import RangeBearing
from fleetloc.factors.relative_pose import RelativePose
from fleetloc.factors.relative_position import RelativePosition
from fleetloc.transports.rerun_sink import RerunSink, ellipse_points, measurement_line, position_cov_in_ref

COV = ((0.09, 0.02, 0.001), (0.02, 0.01, 0.0), (0.001, 0.0, 0.004))


def _columns(path: Path) -> dict[str, dict[str, list]]:
    """entity path -> component column -> values (all chunks, in row order)."""
    out: dict[str, dict[str, list]] = {}
    for chunk in rrc.RrdReader(path).store().stream().to_chunks():
        batch = chunk.to_record_batch()
        cols = out.setdefault(str(chunk.entity_path), {})
        for name in batch.schema.names:
            if ":" not in name:  # row ids and time columns
                continue
            cols.setdefault(name, []).extend(batch.column(name).to_pylist())
    return out


def _run(path: Path, n: int = 25) -> RerunSink:
    sink = RerunSink(str(path), time_kind="duration", trail_chunk=10, recording_id="test")
    for i in range(n):
        t = i * 100_000_000
        xyt = (0.2 * i, 0.1 * i, 0.05 * i)
        sink.log_estimate(RobotEstimate.build("r1", t, xyt, COV, (1.0, 2.0, 0.5), linked=True))
        sink.log_estimate(RobotEstimate.build("r2", t, (5.0, 0.0, 0.0), None, None, linked=False))
        sink.log_truth("r1", t, (0.2 * i, 0.1 * i + 0.01, 0.05 * i))
        sink.log_measurement("r1", "r3", t, xyt[:2], (3.0, 3.0))
    sink.log_trajectory("r3", Trajectory(np.arange(4) * 10**8, [[0, 0, 0], [1, 0, 0], [2, 1, 0], [3, 1, 1]]))
    sink.close()
    return sink


def test_rrd_is_written_and_loads_with_the_expected_entities(tmp_path: Path) -> None:
    path = tmp_path / "run.rrd"
    sink = _run(path)
    sink.close()  # idempotent
    assert path.stat().st_size > 0 and sink.unlinked_skipped == 25
    store = rrc.RrdReader(path).store()
    paths = set(store.schema().entity_paths())
    for p in ["/world", "/world/estimate/r1/pose", "/world/estimate/r1/covariance", "/world/estimate/r1/frame",
              "/world/estimate/r1/odom_frame", "/world/estimate/r1/trajectory/0", "/world/estimate/r1/trajectory/2",
              "/world/truth/r1/pose", "/world/truth/r1/trajectory/0", "/world/measurements/r1/r3",
              "/world/truth/r3/track", "/world/truth/r3/full_track", "/plots/r1/sigma_xy_m"]:
        assert p in paths, p
    assert not any("/r2" in p for p in paths)  # unlinked: never drawn in the reference frame
    cols = _columns(path)
    poses = cols["/world/estimate/r1/pose"]
    expected = [[0.2 * i, 0.1 * i, 0.0] for i in range(25)]
    np.testing.assert_allclose([row[0] for row in poses["Points3D:positions"]], expected, atol=1e-5)  # float32
    # the trail pieces join: the concatenated last version of each piece is the whole trail
    trail = []
    for k in range(3):
        last = cols[f"/world/estimate/r1/trajectory/{k}"]["LineStrips3D:strips"][-1][0]
        trail.extend(last if not trail else last[1:])
    np.testing.assert_allclose(trail, expected, atol=1e-5)
    assert len(cols["/world/truth/r3/track"]["Points3D:positions"]) == 4
    # the .rrd verifies with the rerun CLI shipped in rerun-sdk (a hard dependency: never skipped)
    res = subprocess.run([sys.executable, "-m", "rerun", "rrd", "verify", str(path)], capture_output=True, text=True,
                         timeout=60, stdin=subprocess.DEVNULL)
    assert res.returncode == 0, f"`python -m rerun rrd verify` failed (exit {res.returncode}): {res.stderr[-2000:]}"


def test_covariance_ellipse_is_the_position_block_rotated_into_the_reference_frame(tmp_path: Path) -> None:
    xyt = (1.0, -2.0, 1.1)
    c = position_cov_in_ref(xyt, COV)
    # independent check: sample GTSAM's Pose2 retraction pose * Exp(delta), delta ~ N(0, COV)
    rng = np.random.default_rng(3)
    pose = gtsam.Pose2(*xyt)
    small = np.asarray(COV) * 1e-2  # small so that first order holds
    deltas = rng.multivariate_normal(np.zeros(3), small, size=20000)
    pts = np.array([[p.x(), p.y()] for p in (pose.compose(gtsam.Pose2.Expmap(d)) for d in deltas)])
    np.testing.assert_allclose(np.cov(pts.T), position_cov_in_ref(xyt, small), rtol=0.05, atol=2e-6)
    ring = ellipse_points(xyt[:2], c, 0.95)
    d = ring - np.asarray(xyt[:2])
    m2 = np.einsum("ni,ij,nj->n", d, np.linalg.inv(c), d)
    np.testing.assert_allclose(m2, chi2.ppf(0.95, 2), rtol=1e-9)
    # and it is what the sink logged
    path = tmp_path / "e.rrd"
    with RerunSink(str(path), time_kind="duration") as sink:
        sink.log_estimate(RobotEstimate.build("a", 5, xyt, COV, None, linked=True))
    logged = np.array(_columns(path)["/world/estimate/a/covariance"]["LineStrips3D:strips"][0][0])
    np.testing.assert_allclose(logged[:, :2], ring, atol=1e-5)
    assert np.all(logged[:, 2] == 0.0)
    sigma = _columns(path)["/plots/a/sigma_xy_m"]["Scalars:scalars"][0][0]
    assert sigma == pytest.approx(math.sqrt(COV[0][0] + COV[1][1]))


def test_two_sinks_do_not_interfere_and_bad_arguments_are_refused(tmp_path: Path) -> None:
    a, b = RerunSink(str(tmp_path / "a.rrd")), RerunSink(str(tmp_path / "b.rrd"))
    a.log_estimate(RobotEstimate.build("qq1", 1_700_000_000_000_000_000, (0, 0, 0), linked=True))
    b.log_estimate(RobotEstimate.build("zz2", 1_700_000_000_000_000_000, (1, 0, 0), linked=True))
    a.close()
    b.close()
    pa = set(rrc.RrdReader(tmp_path / "a.rrd").store().schema().entity_paths())
    pb = set(rrc.RrdReader(tmp_path / "b.rrd").store().schema().entity_paths())
    assert "/world/estimate/qq1/pose" in pa and not any("zz2" in p for p in pa)
    assert "/world/estimate/zz2/pose" in pb and not any("qq1" in p for p in pb)
    with pytest.raises(RuntimeError):
        a.log_truth("qq1", 1, (0, 0, 0))
    # time_kind "auto": a Unix-epoch stamp makes a timestamp time line, simulated time from 0 a duration
    with RerunSink(str(tmp_path / "sim.rrd")) as sim:
        sim.log_truth("s", 250_000_000, (0, 0, 0))
    assert (a.time_kind, sim.time_kind) == ("timestamp", "duration")
    for name, arrow_type in (("a.rrd", "timestamp[ns]"), ("sim.rrd", "duration[ns]")):
        chunks = rrc.RrdReader(tmp_path / name).store().stream().to_chunks()
        types = {str(c.to_record_batch().schema.field("stamp").type) for c in chunks
                 if "stamp" in c.to_record_batch().schema.names}
        assert types == {arrow_type}
    with pytest.raises(ValidationError):
        RerunSink(None)
    with pytest.raises(ValidationError):
        RerunSink(str(tmp_path / "c.rrd"), time_kind="frames")
    with pytest.raises(ValidationError):
        RerunSink(str(tmp_path / "c.rrd"), ellipse_p=1.0)


SERVE_CHILD = r"""
import socket, sys, urllib.request
from fleetloc.estimator.types import RobotEstimate
from fleetloc.transports.rerun_sink import RerunSink
grpc_port, web_port, path = int(sys.argv[1]), int(sys.argv[2]), sys.argv[3]
sink = RerunSink(path, serve=True, grpc_port=grpc_port, web_port=web_port)
sink.log_estimate(RobotEstimate.build("r1", 10**18, (1, 2, 3), linked=True))
s = socket.create_connection(("127.0.0.1", grpc_port), timeout=5); s.close()
print(urllib.request.urlopen(f"http://127.0.0.1:{web_port}/", timeout=10).status)
print(sink.viewer_url)
sink.close()
"""


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_serve_hosts_grpc_and_the_web_viewer_and_still_writes_the_file(tmp_path: Path) -> None:
    grpc_port, web_port = _free_port(), _free_port()
    path = tmp_path / "served.rrd"
    res = subprocess.run([sys.executable, "-c", SERVE_CHILD, str(grpc_port), str(web_port), str(path)],
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    status, url = res.stdout.split()[:2]
    assert status == "200" and url.startswith(f"http://127.0.0.1:{web_port}/?url=rerun%2Bhttp")
    assert "/world/estimate/r1/pose" in rrc.RrdReader(path).store().schema().entity_paths()
    with pytest.raises(urllib.error.URLError):  # the child is gone, and its servers with it
        urllib.request.urlopen(f"http://127.0.0.1:{web_port}/", timeout=2)


def test_measurement_lines_end_where_an_exact_measurement_puts_the_target(tmp_path: Path) -> None:
    observer, target = gtsam.Pose2(1.0, -2.0, 0.7), gtsam.Pose2(3.5, 0.5, -1.2)
    obs_xyt = (observer.x(), observer.y(), observer.theta())
    tgt_xy = np.array([target.x(), target.y()])
    q = observer.transformTo(tgt_xy)  # target in the observer's body frame
    z = observer.between(target)
    c = dict(robot="a", target="b", stamp_ns=7)
    cases = [
        (RangeBearing(**c, range_m=float(np.hypot(*q)), bearing_rad=math.atan2(q[1], q[0]), sigma_range_m=0.1,
                      sigma_bearing_rad=0.01), None),
        (RelativePosition(**c, xy_m=(float(q[0]), float(q[1])), cov_2x2=((0.01, 0.0), (0.0, 0.01))), None),
        (RelativePose(**c, pose_xyt=(z.x(), z.y(), z.theta()), cov_3x3=((0.01, 0, 0), (0, 0.01, 0), (0, 0, 0.02))),
         None),
        (Bearing(**c, bearing_rad=math.atan2(q[1], q[0]), sigma_rad=0.01), tgt_xy),
        (Range(**c, range_m=float(np.hypot(*q)), sigma_m=0.1), tgt_xy + 0.0),
    ]
    for obs, known in cases:
        start, end = measurement_line(obs, obs_xyt, known)
        np.testing.assert_allclose(start, obs_xyt[:2], atol=1e-12)
        np.testing.assert_allclose(end, tgt_xy, atol=1e-9, err_msg=obs.KIND)
    # a range 10% short is drawn 10% short toward the target; unknown target: nothing to draw
    short = Range(**c, range_m=0.9 * float(np.hypot(*q)), sigma_m=0.1)
    _, end = measurement_line(short, obs_xyt, tgt_xy)
    np.testing.assert_allclose(end, np.asarray(obs_xyt[:2]) + 0.9 * (tgt_xy - obs_xyt[:2]), atol=1e-9)
    assert measurement_line(short, obs_xyt, None) is None
    path = tmp_path / "m.rrd"
    with RerunSink(str(path), time_kind="duration") as sink:
        assert sink.log_observation(cases[0][0], obs_xyt)
        assert not sink.log_observation(short, obs_xyt)
    strip = _columns(path)["/world/measurements/a/b"]["LineStrips3D:strips"]
    assert len(strip) == 1
    np.testing.assert_allclose(np.array(strip[0][0])[1, :2], tgt_xy, atol=1e-5)
