"""MRCLAM loader, noise identification and outlier injection, on the embedded sample and the full data."""

from __future__ import annotations

import gzip
from dataclasses import replace
import json
import logging
import math
from collections import Counter
from importlib import resources
from pathlib import Path

import numpy as np
import pytest

from .close import assert_close
from fleetloc.datasets.mrclam import (MODES, load_mrclam, odometry_intervals, parse_stamp_ns, read_raw)
from fleetloc.datasets.actuator import interval_average
from fleetloc.datasets.mrclam_identify import identify
from fleetloc.datasets.mrclam_noise import NoiseParams, load_default
from fleetloc.datasets.outliers import inject_outliers
from fleetloc.estimator.metrics import truth_at
from fleetloc.factors.base import TargetedObservation, diag
from fleetloc.factors.landmark_position import LandmarkPosition
from fleetloc.factors.odometry import Odometry, compose, exp_xyt
from fleetloc.factors.range_bearing import RangeBearing
from fleetloc.factors.relative_pose import RelativePose

FULL = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "mrclam" / "MRCLAM_Dataset6"
needs_full = pytest.mark.skipif(not FULL.is_dir(), reason=f"full MRCLAM DS6 not found at {FULL}")
SAMPLE_DIR = resources.files("fleetloc.datasets") / "sample" / "mrclam6"
ROBOTS = [f"robot{k}" for k in range(1, 6)]


def _sample_lines(name: str) -> list[str]:
    return gzip.decompress((SAMPLE_DIR / f"{name}.dat.gz").read_bytes()).decode().splitlines(keepends=True)


def _rows(name: str) -> np.ndarray:
    return np.array([[float(x) for x in ln.split()] for ln in _sample_lines(name) if ln.strip() and ln[0] != "#"])


@pytest.fixture(scope="module")
def sample() -> dict:
    return {m: load_mrclam("sample:mrclam6", m) for m in MODES}


def test_sample_loads_in_both_modes(sample: dict) -> None:
    known = {int(b) for _, b in _rows("Barcodes")}
    unknown = Counter(int(b) for k in range(1, 6) for b in _rows(f"Robot{k}_Measurement")[:, 1] if int(b) not in known)
    assert unknown, "the sample should contain some unknown barcodes"
    for mode, d in sample.items():
        stamps = [o.stamp_ns for o in d.observations]
        assert stamps == sorted(stamps)
        assert d.robots == ROBOTS and sorted(d.initial_poses) == ROBOTS
        assert len(d.landmarks) == 15 and set(d.landmarks) == {f"L{k}" for k in range(6, 21)}
        assert d.stats["dropped_unknown_barcodes"] == dict(unknown)
        assert d.start_ns == min(o.start_ns for o in d.observations if isinstance(o, Odometry)) <= stamps[0]
        assert d.end_ns == stamps[-1] and 200 < d.duration_s < 245
        for r in ROBOTS:  # seq strictly increasing per sender, in stream order
            seqs = [o.seq for o in d.observations if o.robot == r]
            assert seqs == list(range(len(seqs)))
        rb = [o for o in d.observations if isinstance(o, RangeBearing)]
        assert all(o.target != o.robot for o in rb)
        lm_rb = [o for o in rb if o.target_kind == "landmark"]
        maps = [o for o in d.observations if isinstance(o, LandmarkPosition)]
        if mode == "relative":
            assert d.reference_robot == "robot1" and not lm_rb and not maps
        else:
            assert d.reference_robot is None and len(maps) == 15 and lm_rb
            assert all(o.stamp_ns == d.start_ns and o.robot == "map" for o in maps)
            assert min(math.sqrt(o.cov_2x2[1][1]) for o in maps) >= 1e-3
    rel, lmk = sample["relative"], sample["landmarks"]
    assert rel.stats["range_bearing_robot"] == lmk.stats["range_bearing_robot"] > 100
    assert lmk.stats["range_bearing_landmark"] == rel.stats["skipped_landmark_measurements"]


def test_unknown_mode_is_a_clear_error() -> None:
    with pytest.raises(ValueError, match="relative, landmarks"):
        load_mrclam("sample:mrclam6", "slam")


def test_stamps_are_exact_nanoseconds() -> None:
    assert parse_stamp_ns("1248444187.156") == 1248444187_156000000
    assert parse_stamp_ns("1248444187.1") == 1248444187_100000000
    assert parse_stamp_ns("1.5e3") == 1500 * 10**9
    # float arithmetic is off by ~100 ns at these magnitudes; the decimal parser is exact
    assert int(float("1248444187.197") * 1e9) != 1248444187_197000000
    assert parse_stamp_ns("1248444187.197") == 1248444187_197000000


def test_malformed_rows_are_reported_with_line_numbers_and_skipped(tmp_path: Path, caplog) -> None:
    for f in SAMPLE_DIR.iterdir():
        (tmp_path / f.name).write_bytes(f.read_bytes())
    lines = _sample_lines("Robot2_Measurement")
    (tmp_path / "Robot2_Measurement.dat.gz").unlink()
    bad = {10: "1248444200.000 \t 14 \t garbage \t 0.1\n", 12: "1248444200.000 \t 14 \t nan \t 0.1\n",
           14: "1248444200.000 \t 14\n"}
    for lineno in sorted(bad):  # insert so that each bad row ends up at its 1-based line number
        lines.insert(lineno - 1, bad[lineno])
    (tmp_path / "Robot2_Measurement.dat").write_text("".join(lines))
    with caplog.at_level(logging.WARNING):
        d = load_mrclam(tmp_path, "landmarks")
    got = {(i.file, i.line) for i in d.issues}
    assert got == {("Robot2_Measurement.dat", n) for n in bad}
    assert len(d.stats["malformed_rows"]) == 3 and "Robot2_Measurement.dat:10" in d.stats["malformed_rows"][0]
    assert sum("Robot2_Measurement.dat:12" in r.getMessage() for r in caplog.records) == 1
    clean = load_mrclam("sample:mrclam6", "landmarks")
    assert len(d.observations) == len(clean.observations)


def test_a_truncated_compressed_file_keeps_its_rows_and_reports_where_it_broke(tmp_path: Path) -> None:
    """A .dat.gz cut off mid-stream (a partial copy) is a damaged file, not a crash: the rows read
    before the damage are kept and one issue names the file and the line where it broke."""
    for f in SAMPLE_DIR.iterdir():
        (tmp_path / f.name).write_bytes(f.read_bytes())
    damaged = tmp_path / "Robot2_Odometry.dat.gz"
    blob = damaged.read_bytes()
    damaged.write_bytes(blob[: len(blob) // 2])
    full = read_raw("sample:mrclam6").robots["robot2"]
    raw = read_raw(tmp_path)
    got = raw.robots["robot2"]
    issue = [i for i in raw.issues if i.file == "Robot2_Odometry.dat.gz"]
    assert len(issue) == 1 and "damaged" in issue[0].reason
    assert 0 < len(got.odom_ns) < len(full.odom_ns)
    np.testing.assert_array_equal(got.odom_ns, full.odom_ns[: len(got.odom_ns)])
    # the broken line is the one after the last line read (the file's comment lines count too)
    assert issue[0].line > len(got.odom_ns)
    assert len(load_mrclam(tmp_path, "relative").observations) > 0


def _integrate(intervals) -> tuple[float, float, float]:
    pose, cov = (0.0, 0.0, 0.0), np.zeros((3, 3))
    for a, b, v, w in intervals:
        pose, cov = compose(pose, cov, exp_xyt(np.array([v, 0.0, w]) * ((b - a) * 1e-9)), np.zeros((3, 3)))
    return pose


def test_odometry_merging_is_lossless_and_bounded(sample: dict) -> None:
    raw = read_raw("sample:mrclam6").robots["robot3"]
    t, vw = raw.odom_ns, raw.odom_vw
    unmerged = [(int(t[k]), int(t[k + 1]), vw[k, 0], vw[k, 1]) for k in range(len(t) - 1)]
    cap = 250_000_000
    merged = odometry_intervals(t, vw, cap)
    assert len(merged) < len(unmerged) / 2
    assert all(b - a <= cap for a, b, _, _ in merged)
    assert all(merged[i][1] == merged[i + 1][0] for i in range(len(merged) - 1))
    assert merged[0][0] == t[0] and merged[-1][1] == t[-1]
    np.testing.assert_allclose(_integrate(merged), _integrate(unmerged), atol=1e-9, rtol=0)
    # a gap longer than the cap is split into equal parts holding the same twist
    parts = odometry_intervals(np.array([0, 600_000_000, 700_000_000]), np.array([[1.0, 0.5], [1.0, 0.5], [0, 0]]), cap)
    assert [(a, b) for a, b, _, _ in parts] == [(0, 200_000_000), (200_000_000, 400_000_000),
                                                (400_000_000, 600_000_000), (600_000_000, 700_000_000)]
    # the loaded observations carry exactly these intervals
    obs = [o for o in sample["relative"].observations if isinstance(o, Odometry) and o.robot == "robot3"]
    # ... with the identified (forward, turn, turn bias while moving, direction) calibration applied,
    # and each interval's twist the average of the calibrated command through the actuator lag
    params = load_default()
    forward, turn, bias, direction = params.calibration("robot3")
    assert forward != 1.0 and turn != 1.0 and bias != 0.0 and direction != 0.0 and params.actuator_lag_s > 0
    calibrated = np.c_[vw[:, 0] * forward, vw[:, 1] * turn + np.where((vw[:, 0] != 0) | (vw[:, 1] != 0), bias, 0.0)]
    spans = np.array([(a, b) for a, b, _, _ in merged])
    # robot3 starts at rest: the lag starts from a zero twist, not from its first command
    assert params.start_twist("robot3") is not None
    actual = interval_average(t, calibrated, params.actuator_lag_s, spans[:, 0], spans[:, 1], params.start_twist("robot3"))
    c, s = math.cos(direction), math.sin(direction)
    expected = [(a, b, v * c, v * s, w) for (a, b), (v, w) in zip(spans.tolist(), actual)]
    got = [(o.start_ns, o.stamp_ns, *o.twist) for o in obs]
    assert [g[:2] for g in got] == [e[:2] for e in expected]
    np.testing.assert_allclose([g[2:] for g in got], [e[2:] for e in expected], rtol=0, atol=1e-15)
    # the lag changes the twists: a command change is followed, not jumped to
    unlagged = interval_average(t, calibrated, 0.0, spans[:, 0], spans[:, 1])
    assert np.abs(actual - unlagged).max() > 0.05
    # the default noise model is the correlation-inflated one
    c = load_default().correlated()
    assert all(o.twist_psd_3x3 == c.odometry_psd_3x3(o.twist[2]) for o in obs)
    assert len({o.twist_psd_3x3 for o in obs}) > 10  # the heading noise follows the turn rate


def test_measurements_are_stamped_when_their_image_was_taken(sample: dict) -> None:
    """Each range-bearing's stamp is its logged stamp less the identified camera latency (33 ms)."""
    noise = load_default()
    assert 0.025 < noise.measurement_latency_s < 0.045
    shift = round(noise.measurement_latency_s * 1e9)
    logged = read_raw("sample:mrclam6").robots["robot2"].meas_ns
    got = [o.stamp_ns for o in sample["landmarks"].observations if isinstance(o, RangeBearing) and o.robot == "robot2"]
    assert len(got) > 100 and set(got) <= set((logged - shift).tolist())
    assert not set(got) & set(logged.tolist())


def test_bearings_are_calibrated_unbiased_against_the_sample_truth(sample: dict) -> None:
    """The camera's bearing calibration (NoiseParams.range_bearing(...).true_bearing) leaves no bias
    against Vicon: per observer and target kind, the median of z - (atan2(p_t - p_o) - theta_o) over the
    sample (|residual| < 0.1 rad: the rest are misassociations) is under 2.5 mrad, over all bearings
    and at the image edges (|z| > 0.3 rad). Measured: at most 1.7 mrad (1.8 at the edges); uncalibrated
    up to 10.3 mrad (robot4 on landmarks), and 3.3-6.7 mrad at the edges."""
    d = sample["landmarks"]
    res: dict[tuple[str, str], list[tuple[float, float]]] = {}
    for o in d.observations:
        if not isinstance(o, RangeBearing):
            continue
        p, ok = truth_at(d.truth[o.robot], np.array([o.stamp_ns]))
        if o.target_kind == "robot":
            q, ok_t = truth_at(d.truth[o.target], np.array([o.stamp_ns]))
            ok, target = ok & ok_t, q[0, :2]
        else:
            target = np.array(d.landmarks[o.target])
        if ok[0]:
            dx, dy = target - p[0, :2]
            res.setdefault((o.robot, o.target_kind), []).append(
                (o.bearing_rad, math.remainder(o.bearing_rad - math.atan2(dy, dx) + p[0, 2], 2 * math.pi)))
    assert len(res) == 2 * len(ROBOTS)
    for key, rows in res.items():
        z, e = np.array(rows).T
        inlier = np.abs(e) < 0.1
        assert abs(np.median(e[inlier])) < 0.0025, key
        assert abs(np.median(e[inlier & (np.abs(z) > 0.3)])) < 0.0025, key


def test_a_repeated_odometry_stamp_keeps_the_later_row() -> None:
    """A row repeating the previous row's stamp replaces it (the earlier command would hold for zero
    time) and is counted per file: each robot's odometry is its rows with only the last of each stamp
    kept. The sample holds 8 such repeats, 2 of them with another command than the row they replace."""
    raw = read_raw("sample:mrclam6")
    replaced_other_command = 0
    for k in range(1, 6):
        last: dict[int, tuple[float, float]] = {}  # insertion order = stamp order; a repeat overwrites
        rows = [ln.split() for ln in _sample_lines(f"Robot{k}_Odometry") if ln.strip() and ln[0] != "#"]
        for stamp, v, w in rows:
            ns = parse_stamp_ns(stamp)
            replaced_other_command += ns in last and last[ns] != (float(v), float(w))
            last[ns] = (float(v), float(w))
        r = raw.robots[f"robot{k}"]
        assert r.odom_ns.tolist() == list(last)
        np.testing.assert_array_equal(r.odom_vw, np.array(list(last.values())))
        assert raw.repeated_stamps.get(f"Robot{k}_Odometry.dat.gz", 0) == len(rows) - len(last)
    assert sum(raw.repeated_stamps.values()) == 8 and replaced_other_command == 2


def test_correlated_model_inflates_each_sigma_by_its_identified_factor() -> None:
    white = load_default()
    f = dict(white.inflation)
    assert set(f) == {"odometry_v", "odometry_vy", "odometry_w", "odometry_turn", "robot_range", "robot_bearing",
                      "landmark_range", "landmark_bearing"}
    # MRCLAM's errors are positively correlated in time, but for the heading error per angle turned
    assert all(v >= 1.0 for k, v in f.items() if k != "odometry_turn") and 0.8 < f["odometry_turn"] < 1.25
    c = white.correlated()
    assert c.odom_sigma_w == pytest.approx(white.odom_sigma_w * f["odometry_w"])
    assert c.odom_turn_sigma == pytest.approx(white.odom_turn_sigma * f["odometry_turn"]) and c.odom_turn_sigma > 0
    for (o, k, m_w), (_, _, m_c) in zip(white.per_observer, c.per_observer):
        assert m_c.sigma_range_m == pytest.approx(m_w.sigma_range_m * f[f"{k}_range"])
        assert m_c.sigma_bearing_rad == pytest.approx(m_w.sigma_bearing_rad * f[f"{k}_bearing"])
        assert m_c.range_bias_m == m_w.range_bias_m
    assert c.correlated() == c  # applied once
    rel = load_mrclam("sample:mrclam6", "relative", time_limit_s=30, noise_model="white")
    rb = next(o for o in rel.observations if o.KIND == "range_bearing")
    assert rb.sigma_range_m == pytest.approx(white.range_bearing(rb.robot, "robot").sigma_range_m)
    with pytest.raises(ValueError, match="noise model"):
        load_mrclam("sample:mrclam6", "relative", noise_model="pink")


def test_time_limit(sample: dict) -> None:
    d = load_mrclam("sample:mrclam6", "relative", time_limit_s=30.0)
    assert d.end_ns <= d.start_ns + 30 * 10**9 and d.end_ns > d.start_ns + 29 * 10**9
    assert all(tr.stamps_ns[-1] <= d.start_ns + 30 * 10**9 for tr in d.truth.values())
    assert d.observations == sample["relative"].observations[:len(d.observations)]


def test_heading_noise_grows_with_the_angle_turned_known_answer() -> None:
    """odometry_psd_3x3(w) = diag(sv^2, svy^2, sw^2 + turn^2 |w|); _heading_model recovers (sw, turn)
    from windows with var(dtheta) = sw^2 T + turn^2 A, and a per-term inflation from the long windows."""
    from fleetloc.datasets.mrclam_odometry_fit import _heading_model

    p = replace(load_default(), odom_sigma_v=0.01, odom_sigma_vy=0.002, odom_sigma_w=0.003, odom_turn_sigma=0.1)
    assert np.allclose(p.odometry_psd_3x3(-0.5), np.diag([1e-4, 4e-6, 9e-6 + 0.01 * 0.5]))
    assert np.allclose(p.odometry_psd_3x3(), np.diag([1e-4, 4e-6, 9e-6]))
    rng = np.random.default_rng(5)
    sw, turn, sw10 = 0.003, 0.1, 0.009  # the long windows: straight-line error 3x, turning error as white
    heading = {}
    for T, s0 in ((2.0, sw), (10.0, sw10)):
        a = np.abs(rng.normal(0, 0.3 * T / 2, 6000)) * (rng.uniform(size=6000) < 0.6)
        heading[T] = (rng.normal(0, 1, a.size) * np.sqrt(s0 ** 2 * T + turn ** 2 * a), a)
    got_w, got_turn, inflation, rep = _heading_model(heading)
    assert got_w == pytest.approx(sw, rel=0.1) and got_turn == pytest.approx(turn, rel=0.1)
    assert inflation["odometry_w"] == pytest.approx(3.0, rel=0.15)
    assert inflation["odometry_turn"] == pytest.approx(1.0, rel=0.15)
    assert 0.85 < rep["whitened_sd_straight"] < 1.15 and 0.85 < rep["whitened_sd_turning"] < 1.15


def test_depth_camera_range_known_answer() -> None:
    """A camera that reports depth along an axis: measured = bias + scale r cos(b - axis);
    true_range inverts it, and range_depth_fit recovers (bias, scale, axis) from noisy rows."""
    from fleetloc.datasets.mrclam_camera_fit import range_depth_fit
    from fleetloc.datasets.mrclam_noise import RangeBearingNoise

    bias, scale, axis = 0.05, 1.02, -0.04
    m = RangeBearingNoise(0.02, bias, 0.01, 0.0, range_is_depth=True, range_scale=scale, range_axis_rad=axis)
    rng = np.random.default_rng(3)
    r, b = rng.uniform(0.5, 6.0, 4000), rng.uniform(-0.6, 0.6, 4000)
    measured = bias + scale * r * np.cos(b - axis)
    assert [m.true_range(x, y) for x, y in zip(measured[:50], b[:50])] == pytest.approx(r[:50], abs=1e-12)
    assert math.isnan(m.true_range(2.0, 1.6))  # beyond the usable field of view
    assert RangeBearingNoise(0.02, bias, 0.01, 0.0).true_range(2.0, 0.5) == pytest.approx(2.0 - bias)
    noisy = measured + rng.normal(0, 0.01, r.size)
    noisy[::50] += 1.5  # gross outliers
    rows = np.c_[noisy, noisy - r, np.zeros((r.size, 3)), b]
    fit = range_depth_fit(rows, b)
    assert fit == pytest.approx((bias, scale, axis), abs=2e-3)
    with pytest.raises(ValueError, match="range_scale"):
        RangeBearingNoise(0.02, 0.0, 0.01, 0.0, range_scale=0.0)


def test_camera_latency_known_answer() -> None:
    """Two robots turning in front of a landmark, each camera reading the bearing 40 ms before its
    stamp, with its own bias (+0.01 / -0.02 rad), sigma 0.005 rad and 2% gross outliers:
    measurement_latency recovers the common 40 ms and both biases; with no latency it finds none."""
    from fleetloc.datasets.mrclam import RawMrclam, RawRobot
    from fleetloc.datasets.mrclam_camera_fit import measurement_latency
    from fleetloc.estimator.types import Trajectory

    t = np.arange(0.0, 120.0, 0.01)
    rng = np.random.default_rng(4)
    stamps = np.arange(1.0, 119.0, 0.2)
    biases = {"robot1": 0.01, "robot2": -0.02}
    for latency in (0.04, 0.0):
        robots = {}
        for k, (name, bias) in enumerate(biases.items()):
            # turns at up to 0.18 rad/s (robot2 out of phase), 0.3 m circles around the origin
            xyt = np.c_[0.3 * np.cos(0.05 * t + k), 0.3 * np.sin(0.05 * t + k), 0.6 * np.sin(0.3 * t + 2 * k)]
            taken = stamps - latency
            x, y, th = (np.interp(taken, t, xyt[:, j]) for j in range(3))
            bearing = np.arctan2(-y, 3.0 - x) - th + bias + rng.normal(0, 0.005, stamps.size)
            bearing[::50] += 0.05
            meas = np.c_[np.full(stamps.size, 60.0), np.hypot(3.0 - x, y), bearing]
            robots[name] = RawRobot(np.array([0]), np.zeros((1, 2)), (stamps * 1e9).astype(np.int64), meas,
                                    Trajectory((t * 1e9).astype(np.int64), xyt))
        raw = RawMrclam(robots, {60: 6}, {"L6": (3.0, 0.0, 0.001, 0.001)}, [], "synthetic")
        got, rep = measurement_latency(raw)
        assert got == pytest.approx(latency, abs=0.004), rep
        assert rep["bearing_bias_rad"] == pytest.approx(biases, abs=0.001), rep
        assert rep["per_observer_s"] == pytest.approx({r: latency for r in biases}, abs=0.006), rep


def test_bent_bearing_response_known_answer() -> None:
    """A camera whose bearing residual is 0.01 - 0.02 b - 0.06 b^2 - 0.03 b^3 (sigma 4 mrad, 2% gross):
    the camera model takes the cubic, recovers it, and true_bearing inverts it; a straight response
    keeps no curve."""
    from fleetloc.datasets.mrclam_camera_fit import camera_model
    from fleetloc.datasets.mrclam_noise import RangeBearingNoise

    rng = np.random.default_rng(5)
    b = rng.uniform(-0.6, 0.6, 5000)
    truth_range = rng.uniform(0.5, 5.0, b.size)
    for coef in ((0.01, -0.02, -0.06, -0.03), (0.01, 0.0, 0.0, 0.0)):
        e = np.polynomial.polynomial.polyval(b, coef) + rng.normal(0, 0.004, b.size)
        e[::50] += 0.08
        rows = np.c_[truth_range + 0.01, np.full(b.size, 0.01), e, np.arange(b.size) * 0.1, np.full(b.size, 6.0), b]
        model, rep, _ = camera_model(rows)
        if coef[2]:
            assert model.bearing_curve == pytest.approx(coef[2:], abs=0.01), rep
            assert (model.bearing_bias_rad, model.bearing_scale) == pytest.approx(coef[:2], abs=0.002)
            assert model.sigma_bearing_rad == pytest.approx(0.004, rel=0.1)
        else:
            assert model.bearing_curve == (0.0, 0.0) and model.bearing_scale == 0.0
    m = RangeBearingNoise(0.02, 0.0, 0.004, 0.01, bearing_scale=-0.02, bearing_curve=(-0.06, -0.03))
    x = np.array([-0.5, 0.0, 0.3])
    assert [m.true_bearing(v) for v in x] == pytest.approx(x - np.polynomial.polynomial.polyval(x, (0.01, -0.02, -0.06, -0.03)))
    with pytest.raises(ValueError, match="bearing_curve"):
        RangeBearingNoise(0.02, 0.0, 0.004, 0.0, bearing_curve=(0.1,))


def test_noise_params_json_roundtrip() -> None:
    p = load_default()
    q = NoiseParams.from_json(p.to_json())
    assert q == p and q.report == p.report
    assert p.range_bearing("robot4", "landmark") != p.range_bearing("robot1", "landmark")
    assert p.range_bearing("robot9", "robot") == p.robot_target
    bad = {**p.to_dict(), "measurement_latency_s": float("nan")}
    with pytest.raises(ValueError, match="measurement_latency_s=nan"):
        NoiseParams.from_dict(bad)


def test_outlier_injection(sample: dict) -> None:
    d = sample["landmarks"]
    obs = d.observations
    n = sum(isinstance(o, TargetedObservation) for o in obs)
    out, k = inject_outliers(obs, 0.1, seed=7, robots=d.robots, landmarks=list(d.landmarks))
    assert k == round(0.1 * n) and len(out) == len(obs)
    changed = [(a, b) for a, b in zip(obs, out) if a != b]
    assert len(changed) == k
    for a, b in changed:
        assert isinstance(b, RangeBearing) and b.target != a.target and b.target != b.robot
        assert (b.range_m, b.bearing_rad, b.stamp_ns, b.seq) == (a.range_m, a.bearing_rad, a.stamp_ns, a.seq)
        assert b.target_kind == ("robot" if b.target in d.robots else "landmark")
    kinds = Counter(b.target_kind for _, b in changed)
    assert kinds["robot"] > 0 and kinds["landmark"] > 0
    again, _ = inject_outliers(obs, 0.1, seed=7, robots=d.robots, landmarks=list(d.landmarks))
    other, _ = inject_outliers(obs, 0.1, seed=8, robots=d.robots, landmarks=list(d.landmarks))
    assert again == out and other != out
    rel = sample["relative"].observations
    out_rel, k_rel = inject_outliers(rel, 0.25, seed=1, robots=ROBOTS)
    assert k_rel == round(0.25 * sum(isinstance(o, RangeBearing) for o in rel))
    assert all(o.target in ROBOTS for o in out_rel if isinstance(o, RangeBearing))
    rp = RelativePose(robot="robot1", stamp_ns=1, target="robot2", pose_xyt=(1.0, 0.0, 0.0), cov_3x3=diag(1, 1, 1))
    (swapped,), _ = inject_outliers([rp], 1.0, seed=0, robots=ROBOTS, landmarks=["L6"])
    assert swapped.target in {"robot3", "robot4", "robot5"}


# ---- full dataset ---------------------------------------------------------------------------

@pytest.fixture(scope="module")
def full():
    return load_mrclam(FULL, "relative")


@needs_full
def test_full_truth_and_initial_poses(full) -> None:
    odo_end = max(o.stamp_ns for o in full.observations if isinstance(o, Odometry) and o.robot == "robot1")
    gap_s = (odo_end - full.truth["robot1"].stamps_ns[-1]) * 1e-9
    assert 100 < gap_s < 150
    for k in range(1, 6):
        g = np.loadtxt(FULL / f"Robot{k}_Groundtruth.dat", comments="#")
        t0 = np.loadtxt(FULL / f"Robot{k}_Odometry.dat", comments="#", skiprows=4, max_rows=1)[0]
        x0 = full.initial_poses[f"robot{k}"]
        np.testing.assert_allclose(x0[:2], [np.interp(t0, g[:, 0], g[:, 1]), np.interp(t0, g[:, 0], g[:, 2])], atol=1e-6)
        first = next(o for o in full.observations if isinstance(o, Odometry) and o.robot == f"robot{k}")
        assert first.start_ns == parse_stamp_ns(f"{t0:.3f}")
    assert full.stats["dropped_unknown_barcodes"] == {34: 2, 43: 1, 50: 3}
    assert full.stats["malformed_rows"] == []


@needs_full
def test_full_identification_and_bias_correction(full) -> None:
    params, report = identify(FULL)
    for m in [params.robot_target, params.landmark_target] + [m for _, _, m in params.per_observer]:
        assert 0.005 < m.sigma_range_m < 0.2 and -0.05 < m.range_bias_m < 0.15
        assert 0.001 < m.sigma_bearing_rad < 0.05
    # every camera reports depth along its axis: the depth model cuts the range sigma 4-9x
    for _, _, m in params.per_observer:
        assert m.range_is_depth and 0.98 < m.range_scale < 1.1 and abs(m.range_axis_rad) < 0.06
    for k, r in report["range_bearing"].items():
        assert r["depth_sigma_range_m"] < 0.5 * r["constant_bias_sigma_range_m"], k
    assert 0.0 <= report["range_bearing"]["all/landmark"]["gross_range_fraction"] < 0.05
    win = report["odometry"]["windows"]
    # the heading noise model fits straight and turning windows alike at 2 s and at 10 s; a white
    # density alone is 2.6x overconfident in turns and 2.6x overcautious on straight stretches
    hm = report["odometry"]["heading_model"]
    for k in ("whitened_sd_straight", "whitened_sd_turning", "correlated_whitened_sd_straight",
              "correlated_whitened_sd_turning"):
        assert 0.8 < hm[k] < 1.25, (k, hm[k])
    assert hm["white_only_sd_turning"] > 2 and hm["white_only_sd_straight"] < 0.5
    assert 0.001 < params.odom_sigma_v < 0.05 and 0.001 < params.odom_sigma_w < 0.1
    assert win["2s"]["density_v"] >= win["0.5s"]["density_v"]  # not white: the longer window is the safe one
    committed = json.loads((resources.files("fleetloc.datasets") / "noise" / "mrclam6.json").read_text())
    assert_close(params, NoiseParams.from_dict(committed))  # the committed JSON is what the data gives
    # every camera lags its stamp alike (each observer's own fit within 5 ms of the pooled 33 ms), and
    # the camera models fitted when the images were taken have tighter bearings than at the stamps:
    # by 2-16% for 9 of the 10 cameras x target kinds (8% on average for robot targets, where both
    # ends move, 5% for landmarks); robot2's landmark bearings are level (+0.4%)
    lat = report["measurement_latency"]
    assert 0.025 < params.measurement_latency_s < 0.045 and len(lat["per_observer_s"]) == 5
    assert all(abs(v - params.measurement_latency_s) < 0.005 for v in lat["per_observer_s"].values()), lat
    at_stamps, at_rep = identify(FULL, latency_s=0.0)
    assert at_stamps.measurement_latency_s == 0.0 == at_rep["measurement_latency"]["applied_s"]
    ratio = np.array([params.range_bearing(o, k).sigma_bearing_rad / at_stamps.range_bearing(o, k).sigma_bearing_rad
                      for o, k, _ in params.per_observer])
    assert (ratio < 0.98).sum() >= 8 and ratio.max() < 1.01 and ratio.mean() < 0.95, ratio
    # independent check of the loader's corrections, on every measurement of landmarks mode (robot and
    # landmark targets): range residuals have ~zero median, and so do the bearings across the image.
    # Bearings: within 6 mrad in every 0.2 rad bin (robot3 sees landmarks 5.4 mrad off at its edge: a
    # bend the model leaves, as the cubic cut its sigma by only 7%), within 3.5 mrad for the five
    # cameras whose response is bent (robots 1 and 2, robot 5 seeing robots; modelled as a bias and
    # scale only, robots 1 and 2 are 7-19 mrad off at the edges)
    bent = {(o, k) for o, k, m in params.per_observer if m.bearing_curve != (0.0, 0.0)}
    assert bent == {("robot1", "landmark"), ("robot1", "robot"), ("robot2", "landmark"), ("robot2", "robot"),
                    ("robot5", "robot")}, bent
    truth = {r: np.loadtxt(FULL / f"Robot{r[-1]}_Groundtruth.dat", comments="#") for r in ROBOTS}
    with_landmarks = load_mrclam(FULL, "landmarks")
    res: dict[str, list[float]] = {}
    bearing_res: dict[tuple[str, str], list[tuple[float, float]]] = {}
    for o in with_landmarks.observations:
        if not isinstance(o, RangeBearing):
            continue
        t = o.stamp_ns * 1e-9
        a = truth[o.robot]
        if not a[0, 0] <= t <= a[-1, 0]:
            continue  # robot1's truth ends early
        if o.target_kind == "robot":
            b = truth[o.target]
            if not b[0, 0] <= t <= b[-1, 0]:
                continue
            target = [np.interp(t, b[:, 0], b[:, j]) for j in (1, 2)]
        else:
            target = with_landmarks.landmarks[o.target]
        d = [target[j] - np.interp(t, a[:, 0], a[:, j + 1]) for j in (0, 1)]
        th = np.interp(t, a[:, 0], np.unwrap(a[:, 3]))
        res.setdefault(o.robot, []).append((o.range_m - math.hypot(*d), abs(o.bearing_rad)))
        e = math.remainder(o.bearing_rad - (math.atan2(d[1], d[0]) - th), 2 * math.pi)
        bearing_res.setdefault((o.robot, o.target_kind), []).append((o.bearing_rad, e))
    assert len(bearing_res) == 10
    for key, rows in bearing_res.items():
        b, e = np.array(rows).T
        for lo in np.arange(-0.6, 0.6, 0.2):
            sel = (b >= lo) & (b < lo + 0.2) & (np.abs(e) < 0.1)
            if sel.sum() > 20:
                assert abs(np.median(e[sel])) < (0.0035 if key in bent else 0.006), (key, lo, np.median(e[sel]))
    for r, rows in res.items():
        e, b = np.array(rows).T
        assert abs(np.median(e)) < 0.005, r
        # and unbiased across the image: uncorrected, the edges (|bearing| > 0.4 rad) read 6-9% short
        # of the centre (< 0.2 rad), 0.2-0.5 m at 3-6 m
        assert abs(np.median(e[b > 0.4]) - np.median(e[b < 0.2])) < 0.02, r


@needs_full
def test_full_calibration_makes_the_integrated_motion_unbiased() -> None:
    """Independent of the fit's algebra: over the whole run, the calibrated commands' distance summed
    over 2 s windows matches the truth's within 1% per robot (a median-ratio scale is 2-5% long), their
    net turn is within 0.3 rad of the truth's (the raw commands: 0.8-4.5 rad), and
    on straight stretches they move in the truth's direction within 0.3 deg (the median over 2 s
    windows; uncorrected the robots drift sideways at -0.95 to +0.54 deg)."""
    from fleetloc.datasets.mrclam import read_raw, truth_valid_between
    from fleetloc.datasets.mrclam_noise import calibrate_twist
    from fleetloc.datasets.mrclam_odometry_fit import commanded_poses
    from fleetloc.datasets.residuals import relative_xyt

    raw, noise = read_raw(FULL), load_default()
    for name, r in raw.robots.items():
        vw = calibrate_twist(r.odom_vw, noise.calibration(name))
        step = 2 * 10**9
        ts = np.arange(int(r.odom_ns[0]), min(int(r.odom_ns[-1]), int(r.truth.stamps_ns[-1])) - step, step)
        a, b, ok = truth_valid_between(r.truth, ts, ts + step, 10**8)
        tr = relative_xyt(a[ok], b[ok])
        d = noise.calibration(name)[3]
        cmd = relative_xyt(commanded_poses(r.odom_ns, vw, ts[ok], d), commanded_poses(r.odom_ns, vw, ts[ok] + step, d))
        assert tr[:, 0].sum() / cmd[:, 0].sum() == pytest.approx(1.0, abs=0.01), name
        assert abs(tr[:, 2].sum() - cmd[:, 2].sum()) < 0.3, name
        straight = (tr[:, 0] > 0.03) & (np.abs(tr[:, 2]) < 0.05)
        drift = np.arctan2(tr[straight, 1], tr[straight, 0]) - np.arctan2(cmd[straight, 1], cmd[straight, 0])
        assert abs(math.degrees(np.median(drift))) < 0.3, name


@needs_full
def test_full_start_state_from_rest() -> None:
    """The start states identified (robots 1, 3, 4 at rest at their first command, robots 2 and 5
    not), and independently of the test's costs: robot1's first turn (-0.398 rad/s commanded from
    its first row) integrated from rest is within 1.5 deg of the truth's heading at 0.5, 1 and 1.5 s
    (0.5 deg from 1 s on), where integrating from the first command (the lag's other start state) is
    4.7-5.3 deg ahead: in relative mode that error rotates the whole team's estimate."""
    from fleetloc.datasets.actuator import lagged_rows
    from fleetloc.datasets.mrclam import interpolate_truth
    from fleetloc.datasets.mrclam_noise import calibrate_twist
    from fleetloc.datasets.mrclam_odometry_fit import commanded_poses

    noise = load_default()
    assert noise.start_at_rest == ("robot1", "robot3", "robot4")
    r = read_raw(FULL).robots["robot1"]
    cal = noise.calibration("robot1")
    q = r.odom_ns[0] + np.array([500, 1000, 1500]) * 10**6
    truth, ok = interpolate_truth(r.truth, np.r_[r.odom_ns[:1], q], 10**8)
    assert ok.all()
    turned = truth[1:, 2] - truth[0, 2]
    errs = {}
    for label, y0 in (("rest", np.zeros(2)), ("command", None)):
        vw = lagged_rows(r.odom_ns, calibrate_twist(r.odom_vw, cal), noise.actuator_lag_s, y0)
        errs[label] = np.degrees(np.abs(commanded_poses(r.odom_ns, vw, q, cal[3])[:, 2] - turned))
    assert errs["rest"].max() < 1.5 and errs["rest"][1:].max() < 0.5, errs
    assert errs["command"].min() > 4.5, errs


def test_truncated_identification_uses_only_the_first_part() -> None:
    """identify(until_s) (the held-out check, tools/holdout_mrclam) sees only rows up to the cut."""
    from fleetloc.datasets.mrclam import truncate_raw

    raw = read_raw("sample:mrclam6")
    start = min(int(r.odom_ns[0]) for r in raw.robots.values())
    cut = start + 60 * 10**9
    short = truncate_raw(raw, cut)
    for name, r in short.robots.items():
        whole = raw.robots[name]
        assert 0 < len(r.odom_ns) < len(whole.odom_ns) and r.odom_ns.max() <= cut < whole.odom_ns.max()
        assert len(r.meas_ns) < len(whole.meas_ns) and r.truth.stamps_ns.max() <= cut
        np.testing.assert_array_equal(r.odom_vw, whole.odom_vw[: len(r.odom_ns)])
    first, _ = identify("sample:mrclam6", until_s=60)
    whole_params, _ = identify("sample:mrclam6")
    assert first.odom_scale != whole_params.odom_scale  # other data, other fit
    assert all(0.8 < f < 1.1 and 0.8 < t < 1.1 for _, f, t, _, _ in first.odom_scale)


def test_a_dataset_nobody_identified_gets_the_nominal_model_not_dataset_6s(tmp_path) -> None:
    """Dataset 6's truth-identified model (per-robot scales, bent bearings, latency) is the default
    for Dataset 6 and its excerpt only; another recording (here the same files under another
    dataset's name) gets the nominal model: identity calibration and conservative sigmas."""
    import shutil
    from importlib import resources

    from fleetloc.datasets.mrclam_noise import identified_for, load_default
    from fleetloc.datasets.nominal_noise import nominal_mrclam

    assert load_mrclam("sample:mrclam6", "relative").noise == load_default().correlated()
    assert "identified on MRCLAM_Dataset6" in load_mrclam("sample:mrclam6", "relative").noise_model
    other = tmp_path / "MRCLAM_Dataset3"
    shutil.copytree(str(resources.files("fleetloc.datasets") / "sample" / "mrclam6"), other)
    assert identified_for(other) is None
    data = load_mrclam(other, "relative")
    assert data.noise == nominal_mrclam() and data.noise_model.startswith("nominal")
    assert data.noise.odom_scale == () and data.noise.measurement_latency_s == 0.0
    assert data.noise.robot_target.sigma_bearing_rad > 5 * load_default().robot_target.sigma_bearing_rad
