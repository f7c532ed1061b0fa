"""PyFactorGraph reader (datasets.pyfg) on hand-written files, the TIERS loader and its noise
identification (datasets.tiers) on small synthetic data and on the real file."""

from __future__ import annotations

import dataclasses
import json
import math
import re
from collections import Counter
from pathlib import Path

import gtsam
import numpy as np
import pytest

from .close import assert_close
from fleetloc.datasets.pyfg import read_pyfg
from fleetloc.datasets.tiers import MODES, Step, load_tiers, merge_steps
from fleetloc.datasets.tiers_identify import _window_residuals, identify_noise, mount_fit
from fleetloc.datasets.tiers_noise import OdometryNoise, RangeNoise, TiersNoise, load_default
from fleetloc.estimator.metrics import truth_at
from fleetloc.estimator.types import Trajectory
from fleetloc.factors.base import diag
from fleetloc.factors.landmark_position import LandmarkPosition
from fleetloc.factors.odometry import Odometry, compose, compose_xyt
from fleetloc.factors.range import Range
from fleetloc.tools import identify_tiers_noise

TIERS = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "tiers_uwb_pyfg" / "tiers.pyfg"
needs_tiers = pytest.mark.skipif(not TIERS.is_file(), reason=f"TIERS pyfg file not found at {TIERS}")
NS = 10**9

GOOD = """\
# a comment, then every row kind
VERTEX_SE2 100.5 A2 1.0 0.5 0.1
VERTEX_SE2 100.0 A0 0.0 0.0 0.0
VERTEX_SE2 100.25 A1 0.5 0.2 0.05
VERTEX_SE2 1671300425.3106995 BC7 3.0 4.0 -1.5
VERTEX_SE2 1671300425.4106627 BC8 3.1 4.0 -1.5
VERTEX_XY L0 -0.45 1.04
EDGE_SE2 100.3 A0 A1 0.5 0.2 0.05 1e-4 1e-5 2e-6 2e-4 3e-6 2.5e-5
EDGE_SE2 100.55 A1 A2 0.5 0.3 0.05 1e-4 0.0 -0.0 1e-4 -0.0 2.5e-5
EDGE_RANGE 100.123456789 A1 BC7 3.9 0.0019596688115169425
EDGE_RANGE 100.4 A2 L0 1.8 0.001
"""


def _write(tmp_path: Path, text: str, name: str = "g.pyfg") -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


def test_reader_reads_every_row_kind(tmp_path):
    g = read_pyfg(_write(tmp_path, GOOD))
    assert g.issues == []
    assert sorted(g.robots) == ["A", "BC"]  # robot = the name's leading letters
    a = g.robots["A"]
    assert a.names == ("A0", "A1", "A2")  # index order, not file order
    assert a.stamps_ns.dtype == np.int64 and a.stamps_ns.tolist() == [100 * NS, 100 * NS + 250_000_000, 100 * NS + 500_000_000]
    np.testing.assert_array_equal(a.xyt[2], [1.0, 0.5, 0.1])
    assert g.robots["BC"].stamps_ns.tolist() == [1671300425310699500, 1671300425410662700]  # exact, no float rounding
    assert g.landmarks == {"L0": (-0.45, 1.04)}
    e = g.pose_edges[0]
    assert (e.a, e.b, e.stamp_ns, e.delta_xyt, e.line) == ("A0", "A1", 100_300_000_000, (0.5, 0.2, 0.05), 8)
    # c11 c12 c13 c22 c23 c33: the upper triangle row by row, a covariance
    assert e.cov_3x3 == ((1e-4, 1e-5, 2e-6), (1e-5, 2e-4, 3e-6), (2e-6, 3e-6, 2.5e-5))
    r = g.range_edges[0]
    assert (r.a, r.b, r.stamp_ns, r.range_m, r.variance_m2) == ("A1", "BC7", 100_123_456_789, 3.9, 0.0019596688115169425)
    assert g.range_edges[1].b == "L0" and g.robot_of("L0") is None and g.robot_of("BC8") == "BC"


BAD_ROWS = {  # row -> what its issue says
    "VERTEX_SE2 100.75 A3 1.0 0.5": "expects 6 columns",
    "VERTEX_SE2 100.75 A4 1.0 zero 0.1": "could not convert",
    "VERTEX_SE2 100.75 A5 nan 0.5 0.1": "non-finite",
    "VERTEX_SE2 100.75 A6 1.0 inf 0.1": "non-finite",
    "VERTEX_SE2 nan A7 1.0 0.5 0.1": "non-finite stamp",
    "VERTEX_SE2 -3.0 A8 1.0 0.5 0.1": "negative stamp",
    "VERTEX_SE2 100.75 A0 1.0 0.5 0.1": "duplicate pose A0",
    "VERTEX_SE2 100.75 L9 1.0 0.5 0.1": "marks landmarks",
    "VERTEX_SE2 100.75 A-9 1.0 0.5 0.1": "letters followed by digits",
    "VERTEX_XY X1 1.0 2.0": "does not start with 'L'",
    "EDGE_SE2 100.6 A2 A99 0.1 0.0 0.0 1e-4 0 0 1e-4 0 1e-5": "unknown vertex A99",
    "EDGE_SE2 100.6 A1 A2 0.1 0.0 0.0 1e-4 0 0 -1e-4 0 1e-5": "not positive definite",
    "EDGE_SE2 100.6 A1 A2 0.1 0.0 0.0 1e-4 1e-3 0 1e-4 0 1e-5": "not positive definite",
    "EDGE_SE2 100.6 A1 A2 0.1 0.0 0.0 1e-4 0 0 1e-4 0": "expects 13 columns",
    "EDGE_RANGE 100.6 A1 L7 2.0 0.001": "unknown vertex L7",
    "EDGE_RANGE 100.6 A1 BC7 -0.5 0.001": "negative range",
    "EDGE_RANGE 100.6 A1 BC7 0.5 0.0": "variance 0.0 is not positive",
    "EDGE_RANGE 100.6 A1 A1 0.5 0.001": "joins A1 to itself",
    "VERTEX_SE2:PRIOR 100.0 A0 0 0 0 1 0 0 1 0 1": "is not read",
    "FACTOR_FOO 1 2 3": "unknown row type 'FACTOR_FOO'",
}


def test_reader_skips_and_reports_each_malformed_row_with_its_line(tmp_path):
    lines = GOOD.splitlines()
    n_good = len(lines)
    path = _write(tmp_path, "\n".join(lines + list(BAD_ROWS)) + "\n", "bad.pyfg")
    g = read_pyfg(path)
    assert len(g.issues) == len(BAD_ROWS)
    for k, (row, why) in enumerate(BAD_ROWS.items()):
        issue = g.issues[k]
        assert (issue.file, issue.line) == ("bad.pyfg", n_good + 1 + k), (row, issue)
        assert why in issue.reason, (row, issue.reason)
        assert str(issue).startswith(f"bad.pyfg:{n_good + 1 + k}: ")
    # the good rows are all kept, the bad ones all skipped
    assert read_pyfg(_write(tmp_path, GOOD)).robots["A"].names == g.robots["A"].names
    assert (len(g.pose_edges), len(g.range_edges), sorted(g.landmarks)) == (2, 2, ["L0"])


def test_reader_edges_before_their_vertices_and_file_errors(tmp_path):
    text = "EDGE_RANGE 1.5 A0 B0 2.0 0.01\nVERTEX_SE2 1.0 A0 0 0 0\nVERTEX_SE2 1.0 B0 2 0 0\n"
    g = read_pyfg(_write(tmp_path, text))
    assert g.issues == [] and len(g.range_edges) == 1
    with pytest.raises(ValueError, match="nope.pyfg: no such"):
        read_pyfg(tmp_path / "nope.pyfg")
    with pytest.raises(ValueError, match="empty.pyfg: no VERTEX_SE2"):
        read_pyfg(_write(tmp_path, "# only a comment\n\n", "empty.pyfg"))
    with pytest.raises(ValueError, match="unknown TIERS mode 'both'"):
        load_tiers(_write(tmp_path, GOOD), "both", noise=_noise())


def _noise(density=(1e-4, 4e-5, 9e-6), **odo) -> TiersNoise:
    rn = RangeNoise(0.01, 0.05)
    return TiersNoise({r: OdometryNoise(density, **odo) for r in ("A", "B")}, {}, {"robot": rn, "landmark": rn})


CHAIN = """\
VERTEX_SE2 10.00 A0 0 0 0
VERTEX_SE2 10.05 A1 0.05 0 0.1
VERTEX_SE2 10.05 A2 0.10 0 0.2
VERTEX_SE2 10.10 A3 0.15 0 0.3
VERTEX_SE2 10.15 A4 0.20 0 0.4
VERTEX_SE2 10.15 A5 0.25 0 0.5
VERTEX_SE2 10.00 B0 1 1 0
VERTEX_SE2 10.20 B1 1 1 0
VERTEX_XY L0 5 5
EDGE_SE2 10.04 A0 A1 0.05 0.00 0.1 1 0 0 1 0 1
EDGE_SE2 10.09 A1 A2 0.05 0.01 0.1 1 0 0 1 0 1
EDGE_SE2 10.14 A2 A3 0.05 0.02 0.1 1 0 0 1 0 1
EDGE_SE2 10.19 A3 A4 0.05 0.03 0.1 1 0 0 1 0 1
EDGE_SE2 10.24 A4 A5 0.05 0.04 0.1 1 0 0 1 0 1
EDGE_SE2 10.21 B0 B1 0.00 0.00 0.0 1 0 0 1 0 1
EDGE_RANGE 10.12 A2 B0 1.2 0.01
EDGE_RANGE 10.13 L0 A3 6.0 0.01
EDGE_RANGE 10.30 A2 B0 1.2 0.01
"""


def test_loader_clocks_and_zero_length_steps_composed(tmp_path):
    path = _write(tmp_path, CHAIN)
    noise = _noise()
    edge = load_tiers(path, "landmarks", noise=noise, clock="edge")
    odo = [o for o in edge.observations if isinstance(o, Odometry) and o.robot == "A"]
    # edge clock: [previous edge's stamp, this edge's stamp]; the first from its pose a's stamp
    assert [(o.start_ns, o.stamp_ns) for o in odo][:3] == [(10 * NS, 10_040_000_000), (10_040_000_000, 10_090_000_000),
                                                           (10_090_000_000, 10_140_000_000)]
    np.testing.assert_allclose(odo[1].delta_cov_3x3, np.diag(noise.odometry["A"].density) * 0.05, rtol=1e-9)
    assert edge.stats["merged_zero_length_steps"] == 0
    vertex = load_tiers(path, "landmarks", noise=noise, clock="vertex")
    odo = [o for o in vertex.observations if isinstance(o, Odometry) and o.robot == "A"]
    # A1 -> A2 has zero length on the vertex clock: composed into A2 -> A3; A4 -> A5 (the last) into A3 -> A4
    assert vertex.stats["merged_zero_length_steps"] == 2
    assert [(o.start_ns, o.stamp_ns) for o in odo] == [(10 * NS, 10_050_000_000), (10_050_000_000, 10_100_000_000),
                                                       (10_100_000_000, 10_150_000_000)]
    cov = np.diag(noise.odometry["A"].density) * 0.05  # each step over its own 50 ms (edge clock)
    want, want_cov = compose((0.05, 0.01, 0.1), cov, (0.05, 0.02, 0.1), cov)
    np.testing.assert_allclose(odo[1].delta_xyt, want, atol=1e-15)
    np.testing.assert_allclose(odo[1].delta_cov_3x3, want_cov, atol=1e-18)
    want, _ = compose((0.05, 0.03, 0.1), cov, (0.05, 0.04, 0.1), cov)
    np.testing.assert_allclose(odo[2].delta_xyt, want, atol=1e-15)
    # ranges: the measurement's own stamp, bias subtracted, landmark first swapped, outside B's odometry dropped
    ranges = [o for o in vertex.observations if isinstance(o, Range)]
    assert [(o.robot, o.target, o.target_kind, o.stamp_ns) for o in ranges] == [
        ("A", "B", "robot", 10_120_000_000), ("A", "L0", "landmark", 10_130_000_000)]
    assert ranges[0].range_m == pytest.approx(1.19) and ranges[0].sigma_m == 0.05
    assert vertex.stats["dropped_ranges_outside_odometry"] == 1
    assert next(o for o in vertex.observations if isinstance(o, LandmarkPosition)).cov_2x2 == diag(0.01, 0.01)
    assert vertex.initial_poses == {"A": (0.0, 0.0, 0.0), "B": (1.0, 1.0, 0.0)}
    assert vertex.reference_robot == "A"


def test_calibration_is_the_conjugation_by_the_mount():
    o = OdometryNoise((1e-6,) * 3, scale_forward=1.03, mount_yaw_rad=0.05, mount_xy_m=(0.045, -0.02))
    m = gtsam.Pose2(0.045, -0.02, 0.05)
    for d in [(0.1, 0.0, 0.0), (0.0, 0.0, 0.7), (0.2, -0.01, -0.3)]:
        want = m.inverse().compose(gtsam.Pose2(1.03 * d[0], 1.03 * d[1], d[2])).compose(m)
        np.testing.assert_allclose(o.calibrate(d), (want.x(), want.y(), want.theta()), atol=1e-12)
    # a homomorphism: the calibrated steps compose to the calibrated composition
    a, b = (0.2, 0.01, 0.3), (0.1, -0.02, -0.5)
    np.testing.assert_allclose(o.calibrate(compose_xyt(a, b)), compose_xyt(o.calibrate(a), o.calibrate(b)), atol=1e-12)


def test_mount_fit_recovers_a_known_mount_and_scale():
    rng = np.random.default_rng(3)
    true = OdometryNoise((1.0,) * 3, scale_forward=1.025, mount_yaw_rad=-0.03, mount_xy_m=(0.04, 0.035))
    steps, pose, poses = [], (1.0, 2.0, 0.3), []
    t = 0
    for k in range(2000):  # 100 s at 20 Hz, forward 0.2 m/s and a wandering turn rate
        d = (0.01, 0.0, 0.05 * math.sin(k / 40.0) + 0.01 * rng.standard_normal())
        steps.append(Step(t, t + NS // 20, d, np.zeros((3, 3)), 0.05))
        poses.append(pose)
        pose = compose_xyt(pose, true.calibrate(d))
        t += NS // 20
    poses.append(pose)
    truth = Trajectory(np.arange(len(poses), dtype=np.int64) * (NS // 20), np.array(poses))
    fit = mount_fit(_window_residuals(steps, truth, 2.0))
    assert fit["scale_forward"] == pytest.approx(1.025, abs=1e-6)
    assert fit["mount_yaw_rad"] == pytest.approx(-0.03, abs=1e-6)
    np.testing.assert_allclose(fit["mount_xy_m"], (0.04, 0.035), atol=1e-6)


def test_merge_steps_clips_overlaps_and_keeps_a_lone_zero_step():
    z = np.zeros((3, 3))
    out, merged = merge_steps([Step(0, 10, (1.0, 0, 0), z, 0.05), Step(5, 20, (1.0, 0, 0), z, 0.05)])
    assert [(s.start_ns, s.end_ns) for s in out] == [(0, 10), (10, 20)] and merged == 0
    out, merged = merge_steps([Step(5, 5, (1.0, 0, 0), z, 0.05)])
    assert out == [] and merged == 1


@pytest.fixture(scope="module")
def tiers():
    if not TIERS.is_file():
        pytest.skip(f"TIERS pyfg file not found at {TIERS}")
    return {mode: load_tiers(TIERS, mode, noise_model="white") for mode in MODES}  # the sigmas as identified


@needs_tiers
def test_real_file_counts_per_mode(tiers):
    kinds = {}
    for mode, d in tiers.items():
        assert d.robots == ["A", "B", "C", "D"] and d.reference_robot == "A" and d.mode == mode
        kinds[mode] = Counter(o.KIND + (f"_{o.target_kind}" if isinstance(o, Range) else "") for o in d.observations)
        assert kinds[mode]["odometry"] == 4 * 2441 == d.stats["odometry"]  # one per EDGE_SE2, none merged (edge clock)
        assert d.stats["merged_zero_length_steps"] == 0 and d.stats["malformed_rows"] == []
        assert 110 < d.duration_s < 125 and d.landmarks == {"L0": (-0.45365739942811395, 1.0412147360554351)}
    rel, lm = tiers["relative"], tiers["landmarks"]
    assert kinds["relative"]["range_robot"] + rel.stats["dropped_ranges_outside_odometry"] == 4713
    assert rel.stats["skipped_landmark_ranges"] == 3076 and kinds["relative"]["range_landmark"] == 0
    assert kinds["relative"]["landmark_position"] == 0 and kinds["relative"]["range_robot"] > 4700
    assert kinds["landmarks"]["range_robot"] == kinds["relative"]["range_robot"]
    assert kinds["landmarks"]["range_robot"] + kinds["landmarks"]["range_landmark"] + lm.stats[
        "dropped_ranges_outside_odometry"] == 7789 and kinds["landmarks"]["range_landmark"] > 3060
    lp = [o for o in lm.observations if isinstance(o, LandmarkPosition)]
    assert len(lp) == 1 and lp[0].robot == "map" and lp[0].stamp_ns == lm.start_ns and lp[0].cov_2x2 == diag(0.01, 0.01)


@needs_tiers
def test_real_file_observations_are_valid_and_ordered(tiers):
    d = tiers["landmarks"]
    rank = {LandmarkPosition: 0, Odometry: 1, Range: 2}
    keys = [(o.stamp_ns, rank[type(o)], o.robot, o.seq) for o in d.observations]
    assert keys == sorted(keys)
    seqs: dict[str, list[int]] = {}
    for o in d.observations:
        o.validate()  # raises if invalid (construction already validated)
        seqs.setdefault(o.robot, []).append(o.seq)
    assert all(s == list(range(len(s))) for s in seqs.values())
    for r in d.robots:
        odo = [o for o in d.observations if isinstance(o, Odometry) and o.robot == r]
        assert all(b.start_ns == a.stamp_ns for a, b in zip(odo, odo[1:]))  # contiguous, no overlap
        assert d.initial_poses[r] == pytest.approx(tuple(truth_at(d.truth[r], np.array([odo[0].start_ns]))[0][0]))
    assert d.start_ns == min(o.stamp_ns if not isinstance(o, Odometry) else o.start_ns for o in d.observations)
    assert d.end_ns == d.observations[-1].stamp_ns


@needs_tiers
def test_real_file_range_residuals_match_the_identified_sigma(tiers):
    d = tiers["landmarks"]
    res: dict[tuple[str, str], list[float]] = {}
    sig: dict[tuple[str, str], float] = {}
    for o in d.observations:
        if not isinstance(o, Range):
            continue
        pa, ok = truth_at(d.truth[o.robot], np.array([o.stamp_ns]), 0.3)
        pb = truth_at(d.truth[o.target], np.array([o.stamp_ns]), 0.3)[0] if o.target_kind == "robot" \
            else np.array([d.landmarks[o.target] + (0.0,)])
        if ok[0] and np.isfinite(pb).all():
            res.setdefault((o.robot, o.target), []).append(o.range_m - math.dist(pa[0, :2], pb[0, :2]))
            sig[(o.robot, o.target)] = o.sigma_m
    assert len(res) == 10  # 6 robot pairs + 4 robots to L0
    for pair, e in res.items():
        rms = math.sqrt(np.mean(np.square(e)))
        assert 0.7 < rms / sig[pair] < 1.1, (pair, rms, sig[pair])  # MAD sigma of a trimmed distribution: rms ~0.88x
        assert abs(np.median(e)) < 0.005, pair  # the bias is subtracted


@needs_tiers
def test_the_default_noise_model_inflates_each_range_sigma_by_its_pairs_correlation(tiers):
    """noise_model "correlated" (the default): each pair's sigma times its correlation inflation
    (tiers_noise), the same observations otherwise; the identified inflations are 2.75-4.15."""
    white = {(o.robot, o.target, o.stamp_ns): o for o in tiers["landmarks"].observations if isinstance(o, Range)}
    noise = load_default()
    factors = set()
    for o in load_tiers(TIERS, "landmarks").observations:
        if isinstance(o, Range):
            w = white.pop((o.robot, o.target, o.stamp_ns))
            f = noise.range(o.robot, o.target, o.target_kind).inflation
            assert o.range_m == w.range_m and o.sigma_m == pytest.approx(w.sigma_m * f, rel=1e-12)
            factors.add(round(f, 6))
    assert not white and len(factors) == 10 and 2.7 < min(factors) and max(factors) < 4.3
    with pytest.raises(ValueError, match="unknown noise model 'pink'"):
        load_tiers(TIERS, "landmarks", noise_model="pink")


def _dead_reckoning_errors(d, robot: str, horizon_s: float = 10.0) -> np.ndarray:
    """Position errors [m] of the odometry composed from the true pose over windows of horizon_s."""
    odo = [o for o in d.observations if isinstance(o, Odometry) and o.robot == robot]
    errs = []
    for k0 in range(0, len(odo) - 250, 20):
        start, ok0 = truth_at(d.truth[robot], np.array([odo[k0].start_ns]), 0.3)
        k, pose = k0, tuple(start[0])
        while odo[k].stamp_ns < odo[k0].start_ns + horizon_s * NS:
            pose = compose_xyt(pose, odo[k].delta_xyt)
            k += 1
        end, ok1 = truth_at(d.truth[robot], np.array([odo[k - 1].stamp_ns]), 0.3)
        if ok0[0] and ok1[0]:
            errs.append(math.dist(pose[:2], end[0, :2]))
    return np.array(errs)


@needs_tiers
def test_real_file_dead_reckoning_stays_near_the_truth_over_10_s(tiers):
    d = tiers["relative"]
    uncalibrated = load_tiers(TIERS, "relative", noise=dataclasses.replace(load_default(), odometry={
        r: OdometryNoise(o.density) for r, o in load_default().odometry.items()}))
    for r in d.robots:
        e, e0 = _dead_reckoning_errors(d, r), _dead_reckoning_errors(uncalibrated, r)
        assert len(e) > 80
        assert np.median(e) < 0.03 and e.max() < 0.15, (r, np.median(e), e.max())
        assert np.median(e) < np.median(e0), r  # the identified calibration helps every robot


@needs_tiers
def test_real_file_vertex_clock_merges_the_repeated_vertex_stamps(tiers):
    d = load_tiers(TIERS, "relative", clock="vertex")
    g = read_pyfg(TIERS)
    repeats = sum(int(np.sum(np.diff(p.stamps_ns) == 0)) for p in g.robots.values())
    assert repeats == 66 and d.stats["merged_zero_length_steps"] == repeats
    odo = [o for o in d.observations if isinstance(o, Odometry)]
    assert len(odo) == 4 * 2441 - repeats and all(o.stamp_ns > o.start_ns for o in odo)
    # the composed motion is the same: each robot's odometry sums to the same total turn on both clocks
    def turns(data) -> Counter[str]:
        return Counter({r: sum(o.delta_xyt[2] for o in data.observations if isinstance(o, Odometry) and o.robot == r)
                        for r in data.robots})

    assert turns(d) == pytest.approx(turns(tiers["relative"]), abs=1e-9)


@needs_tiers
def test_real_file_time_limit_and_truth_glitches(tiers):
    d = load_tiers(TIERS, "landmarks", time_limit_s=30.0)
    full = tiers["landmarks"]
    assert d.start_ns == full.start_ns and d.end_ns <= d.start_ns + 30 * NS and d.duration_s > 29
    assert all(o.stamp_ns <= d.start_ns + 30 * NS for o in d.observations)
    assert 0.2 * len(full.observations) < len(d.observations) < 0.3 * len(full.observations)
    assert all(t.stamps_ns[-1] <= d.start_ns + 30 * NS for t in d.truth.values())
    # robot D's mocap flips are dropped from its truth; what is left turns smoothly
    assert set(full.stats["truth_glitches"]) == {"D"} and len(full.stats["truth_glitches"]["D"]) == 11
    step = np.abs(np.diff(np.unwrap(full.truth["D"].xyt[:, 2])))
    assert step.max() < 0.2  # the flips were 0.5-0.64 rad
    raw = read_pyfg(TIERS).robots["D"]
    assert np.abs(np.diff(np.unwrap(raw.xyt[:, 2]))).max() > 0.5  # (they were there)


@needs_tiers
def test_shipped_noise_json_is_the_identification_of_the_file(tmp_path):
    noise, report = identify_noise(TIERS)
    assert_close(noise, load_default())  # to floating-point noise (tests/datasets/close.py)
    assert report["range"]["used"] == "per_pair"
    assert all(0.03 < e["sigma_m"] < 0.06 and abs(e["bias_m"]) < 0.005 for e in report["range"]["per_pair"].values())
    for r, o in report["odometry"]["per_robot"].items():
        assert 1.01 < o["scale_forward"] < 1.04 and o["applied"]["mount_xy_m"], r
        assert all(1e-8 < q < 1e-4 for q in o["density"]), r
    d = report["odometry"]["per_robot"]["D"]["step_residual_sd"]
    assert d["vertex_clock_raw_truth"][2] > 5 * d["vertex_clock"][2]  # D's heading residual is its mocap's glitches
    out = tmp_path / "tiers.json"
    assert identify_tiers_noise.main([str(TIERS), "--out", str(out)]) == 0
    assert TiersNoise.load(out) == noise and json.loads(out.read_text())["data_file"] == "tiers.pyfg"


def test_a_pyfg_file_without_robot_a_is_one_clear_error(tmp_path):
    path = tmp_path / "xy.pyfg"
    path.write_text("VERTEX_SE2 1.0 X0 0 0 0\nVERTEX_SE2 1.05 X1 0.01 0 0\n"
                    "EDGE_SE2 1.05 X0 X1 0.01 0 0 1e-4 0 0 1e-4 0 1e-4\n")
    with pytest.raises(ValueError, match="robot A, whose start the graph is given .* is not in the file; robots here: X"):
        load_tiers(path, "relative", noise=_noise())


def test_correlation_inflation_is_that_of_the_variance_of_a_mean():
    """sqrt(1 + 2 c q / (1 - q)) against the brute-force variance of the mean of n correlated
    residuals, c e^(-|dt| / tau) off the diagonal, n large; no correlation: no inflation."""
    from fleetloc.datasets.tiers_identify import correlation_inflation

    c, tau, rate, n = 0.5, 1.6, 6.0, 3000
    k = np.arange(n)
    cov = np.where(k[:, None] == k[None, :], 1.0, c * np.exp(-np.abs(k[:, None] - k[None, :]) / (rate * tau)))
    assert correlation_inflation(c, tau, rate) ** 2 == pytest.approx(cov.sum() / n, rel=0.01)
    assert correlation_inflation(0.0, tau, rate) == 1.0


@pytest.mark.parametrize(("entry", "value", "said"), [
    (("range", "per_pair", "A-B", "sigma_m"), -0.05, "range.per_pair.A-B.sigma_m=-0.05: must be > 0"),
    (("range", "per_pair", "A-B", "bias_m"), float("nan"), "range.per_pair.A-B.bias_m=nan: must be finite"),
    (("range", "per_kind", "robot", "correlation_inflation"), -3, "range.per_kind.robot.correlation_inflation=-3: must be >= 1"),
    (("odometry", "per_robot", "B", "density"), [1e-6, 0.0, 1e-6], "odometry.per_robot.B.density[y]=0.0: must be > 0"),
])
def test_a_bad_entry_of_a_noise_json_is_named(tmp_path, entry, value, said):
    """Not blamed on the dataset (a NaN bias surfaced as the .pyfg's 'range_m=nan')."""
    d = json.loads((Path(__file__).resolve().parents[2] / "datasets" / "noise" / "tiers.json").read_text())
    node = d
    for k in entry[:-1]:
        node = node[k]
    node[entry[-1]] = value
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps(d))
    with pytest.raises(ValueError, match=re.escape(f"bad.json: {said}")):
        TiersNoise.load(bad)


@needs_tiers
def test_a_cut_file_is_said_to_look_cut(tmp_path, tiers):
    """The file holds its vertices, then the odometry, then the ranges: cut at 70 % it has no ranges
    and one robot's odometry ends early; the loader says both (the whole file: nothing)."""
    cut = tmp_path / "cut.pyfg"
    data = TIERS.read_bytes()
    cut.write_bytes(data[: int(0.7 * len(data))])
    warnings = load_tiers(cut, "relative", noise_model="white").stats["warnings"]
    assert any("no EDGE_RANGE rows kept" in w for w in warnings)
    assert any("robot D's odometry covers" in w for w in warnings), warnings
    assert tiers["relative"].stats["warnings"] == []


def test_tool_help_and_bad_noise_json(tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        identify_tiers_noise.main(["--help"])
    assert exc.value.code == 0 and "--out" in capsys.readouterr().out
    bad = tmp_path / "bad.json"
    bad.write_text('{"odometry": {}}')
    with pytest.raises(ValueError, match="bad.json: not a TIERS noise JSON"):
        TiersNoise.load(bad)
    bad.write_text('{"odometry": {"per_robot": []}, "range": {}}')  # wrong types: still one ValueError
    with pytest.raises(ValueError, match="bad.json: not a TIERS noise JSON"):
        TiersNoise.load(bad)


def test_replay_of_the_embedded_excerpt_links_every_robot_by_ranges_alone(tmp_path, capsys):
    """`fleetloc replay sample:tiers` (the file's first 60 s, shipped: runs without ../shared): the
    graph is given A's start only, and B, C, D join it by range-only alignment
    (estimator.range_bootstrap); measured: isam2 0.037 m ATE, 0.047 m pairwise, every robot linked
    ~17 s in (the whole file: 0.028 / 0.044 m). Over these 60 s dead reckoning, given every true start
    and the calibrated odometry, is at 0.042 m pairwise (the whole file: 0.057): the graph's 17 s
    without B, C and D's frames cost more than the ranges gain in so short a run, so the check that
    the ranges help is the EKF's (0.038 m, given the same starts as dead reckoning)."""
    from fleetloc.tools.cli import main

    assert main(["replay", "sample:tiers", "--methods", "isam2,ekf,deadreckoning", "--report", str(tmp_path),
                 "--no-progress"]) == 0
    rep = json.loads((tmp_path / "report.json").read_text())
    assert rep["source"] == "sample:tiers" and rep["mode"] == "relative" and "correlated" in rep["extra"]["noise_model"]
    isam2 = rep["methods"]["isam2"]
    assert isam2["info"]["graph_stats"]["islands_merged"] == 3 and isam2["info"]["linked"] == ["A", "B", "C", "D"]
    assert set(isam2["per_robot"]) == {"A", "B", "C", "D"} and isam2["coverage"] > 0.7  # 0.80: A alone to ~17 s
    assert isam2["ate_rmse_m"] < 0.1 and isam2["pairwise_rmse_m"] < 0.1
    assert rep["methods"]["ekf"]["pairwise_rmse_m"] < rep["methods"]["deadreckoning"]["pairwise_rmse_m"]
    assert 0.3 < isam2["nees"] < 3
    # when and how each joined (measured 16.7 s, ref_T_odom 2-4 cm off), in report.json and on stdout
    links = isam2["links"]
    assert links["A"]["by"] == "start given"
    for r in ("B", "C", "D"):
        assert links[r]["by"] == "range alignment" and 5.0 < links[r]["linked_at_s"] < 30.0, links[r]
        assert links[r]["error_m"] < 0.1 and abs(links[r]["error_deg"]) < 3.0, links[r]
    joined = [ln for ln in capsys.readouterr().out.splitlines() if ln.startswith("isam2 joined the reference frame: ")]
    assert len(joined) == 1 and joined[0].startswith("isam2 joined the reference frame: A start given; B at ")
    assert joined[0].count("by range alignment, start frame off ") == 3 and " (1-sigma " in joined[0], joined


def test_the_embedded_excerpt_is_the_files_first_60_s_with_the_anchor(tmp_path):
    from fleetloc.tools import make_tiers_sample
    from fleetloc.tools.sources import load_source

    d = load_source("sample:tiers", "landmarks", warn=False)
    assert d.source == "sample:tiers" and d.robots == ["A", "B", "C", "D"] and d.landmarks == {"L0": pytest.approx((-0.4537, 1.0412), abs=1e-4)}
    assert d.duration_s == pytest.approx(60.0, abs=0.5) and d.stats["malformed_rows"] == []
    assert d.stats["range_landmark"] > 1000 and d.stats["range_robot"] > 1000
    if TIERS.is_file():  # reproducible from the file
        shipped = make_tiers_sample.DEFAULT_OUT.read_text().splitlines(keepends=True)
        assert [line for line in shipped if not line.startswith("#")] == make_tiers_sample.excerpt(
            TIERS.read_text().splitlines(keepends=True), 60.0)

def test_a_pyfg_file_nobody_identified_gets_the_nominal_model(tmp_path) -> None:
    import shutil
    from importlib import resources

    from fleetloc.datasets.tiers_noise import load_default

    sample = resources.files("fleetloc.datasets") / "sample" / "tiers" / "tiers.pyfg"
    assert load_tiers(str(sample), "relative").noise == load_default().correlated()
    other = tmp_path / "another_team.pyfg"
    shutil.copy(str(sample), other)
    data = load_tiers(other, "relative")
    assert data.noise_model.startswith("nominal")
    assert all(o.scale_forward == 1.0 and o.mount_xy_m == (0.0, 0.0) for o in data.noise.odometry.values())
    assert data.noise.range_per_pair == {} and data.noise.range_per_kind["robot"].bias_m == 0.0
