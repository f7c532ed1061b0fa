"""UTIAS MRCLAM loader (Leung et al., IJRR 2011): files -> time-ordered fleetloc observations + truth.

Files (whitespace separated, '#' comments, each `.dat` or `.dat.gz`): RobotN_Odometry (t v w),
RobotN_Measurement (t barcode range bearing), RobotN_Groundtruth (t x y theta, Vicon), Barcodes
(subject barcode), Landmark_Groundtruth (subject x y sd_x sd_y). Subjects 1-5 are "robot1".."robot5",
6-20 landmarks "L6".."L20". Measurements carry barcodes; unknown barcodes are dropped and counted.

Time: the decimal stamp string is converted exactly to integer nanoseconds.
Odometry: row k's (v, w) holds over [t_k, t_{k+1}]; it becomes Odometry(stamp_ns=t_{k+1},
start_ns=t_k, twist=(v, 0, w)). Runs of identical (v, w) are merged (lossless: a constant twist over
[a, b] then [b, c] composes to Exp(xi (c - a)) exactly) up to `max_odom_interval_s`; a raw interval
longer than that is split into equal parts, so a live consumer is never more than that behind.
Measurements: RangeBearing with the identified range and bearing biases subtracted (a sensor
calibration, the same for every method) and the identified sigmas.
A malformed row (column count, non-number, NaN/inf, non-increasing stamp) is reported as a RowIssue
(file, line, reason), logged as a warning and skipped.
"""

from __future__ import annotations

import gzip
import io
import logging
import math
import zlib
from collections import Counter
from dataclasses import dataclass, field, replace
from decimal import Decimal, InvalidOperation
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from fleetloc.datasets.actuator import interval_average
from fleetloc.datasets.mrclam_noise import NoiseParams, calibrate_twist, default_for
from fleetloc.datasets.recorded import Record, RecordedDataset, RowIssue, sequenced
from fleetloc.estimator.types import Trajectory
from fleetloc.factors.base import diag
from fleetloc.factors.landmark_position import LandmarkPosition
from fleetloc.factors.odometry import Odometry
from fleetloc.factors.range_bearing import RangeBearing

log = logging.getLogger(__name__)

MODES = ("relative", "landmarks")
SAMPLE_PREFIX = "sample:"
N_ROBOTS = 5
LANDMARK_SUBJECTS = range(6, 21)
MAP_SENDER = "map"
MIN_LANDMARK_SIGMA_M = 1e-3
NS = 10**9


def subject_name(subject: int) -> str:
    """MRCLAM subject number -> fleetloc id ("robot1".."robot5", "L6".."L20")."""
    return f"robot{subject}" if 1 <= subject <= N_ROBOTS else f"L{subject}"


def parse_stamp_ns(token: str) -> int:
    """Decimal seconds string -> integer nanoseconds, exactly (no float rounding)."""
    ip, dot, fp = token.partition(".")
    if ip.isdigit() and (not dot or (fp.isdigit() and len(fp) <= 9)):
        return int(ip) * NS + (int(fp.ljust(9, "0")) if fp else 0)
    d = Decimal(token)  # exponents, signs, > 9 decimals; raises InvalidOperation on garbage
    if not d.is_finite():
        raise ValueError(f"non-finite stamp {token!r}")
    ns = int((d * NS).to_integral_value())
    if ns < 0:
        raise ValueError(f"negative stamp {token!r}")
    return ns


def _open_text(base: Any, stem: str) -> tuple[io.TextIOBase, str]:
    """Open `stem`.dat or `stem`.dat.gz under a Path or importlib Traversable."""
    for suffix in (".dat", ".dat.gz"):
        f = base / f"{stem}{suffix}"
        if f.is_file():
            raw = f.open("rb")
            stream = gzip.open(raw) if suffix.endswith(".gz") else raw
            return io.TextIOWrapper(stream, encoding="utf-8", errors="replace"), f"{stem}{suffix}"
    raise FileNotFoundError(f"{base}: neither {stem}.dat nor {stem}.dat.gz")


def _lines(fh: io.TextIOBase, fname: str, issues: list[RowIssue]):
    """(line number, line) of a text file; a damaged compressed file (truncated, corrupt) ends at the
    last whole line before the damage, with one issue naming the line where it broke (the rows before
    it are kept; a line cut short, without its newline, is not read as a row)."""
    held: tuple[int, str] | None = None  # each line is passed on once the next one has been read
    try:
        for numbered in enumerate(fh, start=1):
            if held is not None:
                yield held
            held = numbered
    except (EOFError, OSError, zlib.error) as exc:  # gzip raises EOFError / BadGzipFile (an OSError)
        broke = 1
        if held is not None:
            broke = held[0] + 1 if held[1].endswith("\n") else held[0]
            if held[1].endswith("\n"):
                yield held
        issue = RowIssue(fname, broke, f"the file is damaged from here on, rows before kept ({exc})")
        log.warning("MRCLAM damaged file: %s", issue)
        issues.append(issue)
        return
    if held is not None:
        yield held


def read_table(base: Any, stem: str, ncols: int, issues: list[RowIssue], stamped: bool = True,
               unique_stamps: Counter[str] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(stamps_ns int64 (N,), values float (N, ncols - stamped)) of one file; bad rows -> issues.

    With `stamped` the first column is a time in seconds and a decreasing stamp is malformed. With
    `unique_stamps` (a Counter) a row repeating the previous stamp replaces it (the earlier row would
    hold for zero time; MRCLAM DS6 odometry has 23 such exact repeats) and is counted per file.
    """
    stamps: list[int] = []
    rows: list[list[float]] = []
    fh, fname = _open_text(base, stem)
    with fh:
        for lineno, line in _lines(fh, fname, issues):
            text = line.strip()
            if not text or text.startswith("#"):
                continue
            tok = text.split()
            try:
                if len(tok) != ncols:
                    raise ValueError(f"expected {ncols} columns, got {len(tok)}")
                vals = [float(x) for x in tok[int(stamped):]]
                if not all(math.isfinite(v) for v in vals):
                    raise ValueError("NaN or infinite value")
                if stamped:
                    ns = parse_stamp_ns(tok[0])
                    if stamps and ns < stamps[-1]:
                        raise ValueError(f"stamp {tok[0]} goes back in time")
            except (ValueError, InvalidOperation) as exc:
                issue = RowIssue(fname, lineno, f"{exc}: {text[:80]!r}")
                log.warning("MRCLAM malformed row skipped: %s", issue)
                issues.append(issue)
                continue
            if stamped and unique_stamps is not None and stamps and ns == stamps[-1]:
                unique_stamps[fname] += 1
                rows[-1] = vals
                continue
            if stamped:
                stamps.append(ns)
            rows.append(vals)
    return np.asarray(stamps, dtype=np.int64), np.asarray(rows, dtype=float).reshape(-1, ncols - int(stamped))


@dataclass
class RawRobot:
    """One robot's files as arrays: odometry (t, v, w), measurements (t, barcode, range, bearing), truth."""

    odom_ns: np.ndarray
    odom_vw: np.ndarray
    meas_ns: np.ndarray
    meas: np.ndarray
    truth: Trajectory


@dataclass
class RawMrclam:
    robots: dict[str, RawRobot]
    barcode_to_subject: dict[int, int]
    landmarks: dict[str, tuple[float, float, float, float]]  # id -> (x, y, sd_x, sd_y)
    issues: list[RowIssue]
    source: str
    repeated_stamps: dict[str, int] = field(default_factory=dict)  # file -> rows replaced by a repeat


def resolve_source(path_or_sample: str | Path) -> tuple[Any, str]:
    """A directory Path, or the embedded excerpt for "sample:<name>"."""
    s = str(path_or_sample)
    if s.startswith(SAMPLE_PREFIX):
        name = s[len(SAMPLE_PREFIX):]
        base = resources.files("fleetloc.datasets") / "sample" / name
        if not base.is_dir():
            raise FileNotFoundError(f"no embedded sample {name!r}")
        return base, s
    p = Path(path_or_sample)
    if not p.is_dir():
        raise FileNotFoundError(f"MRCLAM directory not found: {p}")
    return p, str(p.resolve())


def read_raw(path_or_sample: str | Path) -> RawMrclam:
    """Parse every file of one MRCLAM dataset (no interpretation beyond types and ordering)."""
    base, source = resolve_source(path_or_sample)
    issues: list[RowIssue] = []
    repeats: Counter[str] = Counter()
    _, bc = read_table(base, "Barcodes", 2, issues, stamped=False)
    barcode_to_subject = {int(b): int(s) for s, b in bc}
    _, lm = read_table(base, "Landmark_Groundtruth", 5, issues, stamped=False)
    landmarks = {subject_name(int(r[0])): (r[1], r[2], r[3], r[4]) for r in lm if int(r[0]) in LANDMARK_SUBJECTS}
    robots = {}
    for k in range(1, N_ROBOTS + 1):
        o_ns, o = read_table(base, f"Robot{k}_Odometry", 3, issues, unique_stamps=repeats)
        m_ns, m = read_table(base, f"Robot{k}_Measurement", 4, issues)
        g_ns, g = read_table(base, f"Robot{k}_Groundtruth", 4, issues, unique_stamps=repeats)
        robots[f"robot{k}"] = RawRobot(o_ns, o, m_ns, m, Trajectory(g_ns, g))
    return RawMrclam(robots, barcode_to_subject, landmarks, issues, source, dict(sorted(repeats.items())))


def truncate_raw(raw: RawMrclam, until_ns: int) -> RawMrclam:
    """The same dataset with every robot's rows (odometry, measurements, truth) up to `until_ns` only."""
    robots = {}
    for name, r in raw.robots.items():
        ko, km, kt = r.odom_ns <= until_ns, r.meas_ns <= until_ns, r.truth.stamps_ns <= until_ns
        robots[name] = RawRobot(r.odom_ns[ko], r.odom_vw[ko], r.meas_ns[km], r.meas[km],
                                Trajectory(r.truth.stamps_ns[kt], r.truth.xyt[kt]))
    return replace(raw, robots=robots)


def interpolate_truth(truth: Trajectory, stamps_ns: np.ndarray, max_gap_ns: int) -> tuple[np.ndarray, np.ndarray]:
    """Truth interpolated at stamps, valid only across gaps <= max_gap_ns (estimator.metrics.truth_at)."""
    from fleetloc.estimator.metrics import truth_at

    return truth_at(truth, np.asarray(stamps_ns, dtype=np.int64), max_gap_s=max_gap_ns * 1e-9)


def truth_valid_between(truth: Trajectory, ts: np.ndarray, te: np.ndarray,
                        max_gap_ns: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Truth at ts and te, and whether the truth has no gap > max_gap_ns anywhere in [ts, te]."""
    a, oka = interpolate_truth(truth, ts, max_gap_ns)
    b, okb = interpolate_truth(truth, te, max_gap_ns)
    t = truth.stamps_ns
    bad = np.concatenate([[0], np.cumsum(np.diff(t) > max_gap_ns)])  # bad gaps before sample j
    i0 = np.clip(np.searchsorted(t, ts, side="right") - 1, 0, len(t) - 1)
    i1 = np.clip(np.searchsorted(t, te, side="left"), 0, len(t) - 1)
    return a, b, oka & okb & (bad[i1] == bad[i0])


def odometry_intervals(stamps_ns: np.ndarray, vw: np.ndarray,
                       max_interval_ns: int) -> list[tuple[int, int, float, float]]:
    """(start_ns, end_ns, v, w) intervals: runs of equal (v, w) merged, none longer than max_interval_ns.

    Row k of (stamps_ns, vw) holds over [t_k, t_{k+1}]; the last row has no end and yields nothing.
    """
    out: list[tuple[int, int, float, float]] = []
    cur: list | None = None
    for k in range(len(stamps_ns) - 1):
        a, b = int(stamps_ns[k]), int(stamps_ns[k + 1])
        v, w = float(vw[k, 0]), float(vw[k, 1])
        if cur is not None and cur[2] == v and cur[3] == w and b - cur[0] <= max_interval_ns:
            cur[1] = b
            continue
        if cur is not None:
            out.append(tuple(cur))  # type: ignore[arg-type]
        n = -(-(b - a) // max_interval_ns)  # a raw interval longer than the cap: n equal parts
        cuts = [a + (b - a) * j // n for j in range(n + 1)]
        out.extend((cuts[j], cuts[j + 1], v, w) for j in range(n - 1))
        cur = [cuts[n - 1], b, v, w]
    if cur is not None:
        out.append(tuple(cur))  # type: ignore[arg-type]
    return out


@dataclass
class MrclamDataset(RecordedDataset):
    """One MRCLAM dataset (datasets.recorded.RecordedDataset): Vicon truth; reference_robot "robot1"
    in relative mode, None (the landmarks' frame) in landmarks mode; noise the NoiseParams used,
    described in noise_model."""

    noise: NoiseParams
    noise_model: str = "given"


_RANK = {LandmarkPosition: 0, Odometry: 1, RangeBearing: 2}


NOISE_MODELS = ("correlated", "white")


def load_mrclam(path_or_sample: str | Path, mode: str, noise: NoiseParams | None = None,
                time_limit_s: float | None = None, max_odom_interval_s: float = 0.25,
                noise_model: str = "correlated") -> MrclamDataset:
    """Load an MRCLAM directory (or "sample:mrclam6") in mode "relative" or "landmarks".

    relative:  odometry + robot-to-robot range-bearing; reference frame = robot1.
    landmarks: also landmark range-bearing and one LandmarkPosition per landmark (sender "map", at
               start_ns, sd floored at 1 mm); reference frame = the landmark (world) frame.
    time_limit_s keeps observations (and truth) with stamp <= start + time_limit_s.
    """
    if mode not in MODES:
        raise ValueError(f"unknown MRCLAM mode {mode!r}; allowed modes: {', '.join(MODES)}")
    if noise_model not in NOISE_MODELS:
        raise ValueError(f"unknown noise model {noise_model!r}; allowed: {', '.join(NOISE_MODELS)}")
    described = "given"
    if noise is None:  # the dataset's own identified model, else the nominal one; "correlated" inflates
        # it for time-correlated errors
        noise, described = default_for(path_or_sample)
        noise, described = (noise.correlated(), f"{described}, correlated") if noise_model == "correlated" else \
            (noise, f"{described}, {noise_model}")
    raw = read_raw(path_or_sample)
    shift = round(noise.measurement_latency_s * NS)  # measurements are stamped when the image was taken
    firsts = [int(r.odom_ns[0]) for r in raw.robots.values() if len(r.odom_ns)]
    firsts += [int(r.meas_ns[0]) - shift for r in raw.robots.values() if len(r.meas_ns)]
    if not firsts:
        raise ValueError(f"{raw.source}: no odometry or measurement rows")
    start_ns = min(firsts)
    limit_ns = start_ns + round(time_limit_s * NS) if time_limit_s is not None else None
    dropped: Counter[int] = Counter()
    counts: Counter[str] = Counter()
    recs: list[Record] = []

    def add(cls: type, robot: str, stamp: int, **kw: Any) -> None:
        if limit_ns is None or stamp <= limit_ns:
            recs.append((stamp, _RANK[cls], robot, len(recs), cls, kw))

    if mode == "landmarks":
        for lid, (x, y, sx, sy) in raw.landmarks.items():
            cov = diag(max(sx, MIN_LANDMARK_SIGMA_M), max(sy, MIN_LANDMARK_SIGMA_M))
            add(LandmarkPosition, MAP_SENDER, start_ns, landmark=lid, xy_m=(x, y), cov_2x2=cov)
    for name, r in raw.robots.items():
        # the identified calibration (mrclam_noise), the same for every method, applied row by row before
        # merging: equal raw rows stay equal, so the merge is the same
        calib = noise.calibration(name)
        vw = calibrate_twist(r.odom_vw, calib)
        c, s = math.cos(calib[3]), math.sin(calib[3])  # the direction the robot moves in, in its body frame
        counts["odometry_rows"] += len(r.odom_ns)
        # intervals where the command is constant; the twist of each is the robot's average actual
        # twist over it, the command through the actuator lag (datasets.actuator)
        spans = odometry_intervals(r.odom_ns, vw, round(max_odom_interval_s * NS))
        if spans and noise.actuator_lag_s > 0:
            starts, ends = np.array([x[0] for x in spans]), np.array([x[1] for x in spans])
            actual = interval_average(r.odom_ns, vw, noise.actuator_lag_s, starts, ends, noise.start_twist(name))
            spans = [(a, b, float(v), float(w)) for (a, b, _, _), (v, w) in zip(spans, actual)]
        for a, b, v, w in spans:
            add(Odometry, name, b, start_ns=a, twist=(v * c, v * s, w), twist_psd_3x3=noise.odometry_psd_3x3(w))
        for t, (barcode, rng, brg) in zip((r.meas_ns - shift).tolist(), r.meas):
            subject = raw.barcode_to_subject.get(int(barcode))
            if subject is None or barcode != int(barcode):
                dropped[int(barcode)] += 1
                continue
            target = subject_name(subject)
            kind = "robot" if target in raw.robots else "landmark"
            if target == name:
                counts["dropped_self_measurements"] += 1
                continue
            if kind == "landmark" and (mode == "relative" or target not in raw.landmarks):
                counts["skipped_landmark_measurements"] += 1
                continue
            m = noise.range_bearing(name, kind)
            corrected, bearing = m.correct(rng, brg)
            if not corrected >= 0:  # negative, or NaN: too far off a depth camera's axis
                counts["dropped_negative_range"] += 1
                continue
            add(RangeBearing, name, t, target=target, target_kind=kind, range_m=corrected, bearing_rad=bearing,
                sigma_range_m=m.sigma_range_m, sigma_bearing_rad=m.sigma_bearing_rad)
    observations = sequenced(recs, counts)
    truth = {}
    for name, r in raw.robots.items():
        keep = slice(None) if limit_ns is None else r.truth.stamps_ns <= limit_ns
        truth[name] = Trajectory(r.truth.stamps_ns[keep], r.truth.xyt[keep])
    initial: dict[str, tuple[float, float, float]] = {}
    for name, r in raw.robots.items():
        if not len(r.odom_ns):
            continue
        xyt, ok = interpolate_truth(r.truth, r.odom_ns[:1], int(0.1 * NS))
        if ok[0]:
            initial[name] = (float(xyt[0, 0]), float(xyt[0, 1]), float(xyt[0, 2]))
        else:
            log.warning("MRCLAM %s: no truth at its first odometry stamp; no initial pose", name)
    end_ns = max(o.stamp_ns for o in observations)
    stats: dict[str, Any] = dict(sorted(counts.items()))
    stats["observations"] = len(observations)
    stats["dropped_unknown_barcodes"] = dict(sorted(dropped.items()))
    stats["malformed_rows"] = [str(i) for i in raw.issues]
    stats["repeated_stamps"] = raw.repeated_stamps
    return MrclamDataset(observations, truth, initial, "robot1" if mode == "relative" else None,
                         {k: (v[0], v[1]) for k, v in raw.landmarks.items()}, start_ns, end_ns,
                         (end_ns - start_ns) / NS, stats, raw.source, mode, noise, list(raw.issues), described)
