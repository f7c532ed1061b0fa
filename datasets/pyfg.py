"""Reader of the PyFactorGraph text format (".pyfg", github.com/MarineRoboticsGroup/PyFactorGraph,
the input format of CORA): the 2-D rows, as plain arrays and frozen records, every bad row reported.

Rows (whitespace separated; stamps in seconds, lengths in m, angles in rad):

* ``VERTEX_SE2 t name x y theta``: a pose variable with its true value (in the TIERS file, the
  motion-capture truth at t).
* ``VERTEX_XY name x y``: a landmark (point) variable with its true position; no stamp.
* ``EDGE_SE2 t a b dx dy dtheta c11 c12 c13 c22 c23 c33``: a relative pose ``T_a^-1 T_b`` measured
  at t, with its **covariance** (not information, unlike g2o's EDGE_SE2) as the upper triangle read
  row by row over (x, y, theta) -- for a symmetric matrix the same sequence as the lower triangle
  column by column, which is what PyFactorGraph calls "column major".
* ``EDGE_RANGE t a b range v``: a distance between the positions of a and b, with its **variance**
  v [m^2] (not a standard deviation).

Where this was confirmed (read, not guessed): PyFactorGraph ``py_factor_graph/io/pyfg_text.py``
(commit 0a4537ea): the writer puts ``measure.covariance`` through
``convert_symmetric_matrix_to_list_column_major`` for EDGE_SE2 and ``range_measure.variance`` last
for EDGE_RANGE; the reader loads the six numbers with ``load_symmetric_matrix_column_major`` (in
``py_factor_graph/utils/data_utils.py``: for i in 0..2, for j in i..2: m[i, j] = m[j, i] = next
value) and takes ``stddev = sqrt(variance)`` of the range's last number. CORA ``src/pyfg_text_parser.cpp`` (commit b94571be) reads them the same
way (``readSymmetric``: the same i <= j loop, into ``cov``; ``RangeMeasurement{..., range, cov}``,
whose ``getPrecision()`` is ``1 / cov`` in CORA's ``Measurements.h``). Also in the TIERS conversion
(PyFactorGraph ``parsing/parse_tiers_data.py``) the odometry covariance is built from standard
deviations 0.01 m and 0.005 rad, and the file holds ``1e-4 0 0 1e-4 0 2.5e-5``: the squares.

Names: a pose name is letters then digits (``A100``); its robot is the letters (``A``), its index
the digits. Landmark names start with ``L`` (and pose names must not). Other row types of the format
(``VERTEX_SE3:QUAT``, ``VERTEX_SE2:PRIOR``, ``VERTEX_XY:PRIOR``, ``EDGE_SE2_XY``, ...) and unknown
ones are reported, not read.

Stamps: the decimal text is converted exactly to integer nanoseconds (datasets.mrclam.parse_stamp_ns).
A malformed row -- wrong column count, a non-number, NaN/inf, a bad name, a duplicate vertex, an edge
naming a vertex the file does not define, a negative range, a covariance or variance that is not
positive definite -- is skipped and recorded as a RowIssue (file, line, reason); reading never
raises for a row. Edges may come before the vertices they name (references are checked at the end).
"""

from __future__ import annotations

import logging
import math
import re
from dataclasses import dataclass, field
from decimal import InvalidOperation
from pathlib import Path

import numpy as np

from fleetloc.datasets.mrclam import parse_stamp_ns
from fleetloc.datasets.recorded import RowIssue
from fleetloc.factors.base import Mat3, Vec3, check_covariance
from fleetloc.factors.errors import ValidationError

log = logging.getLogger(__name__)

#: the row types read, with their number of whitespace-separated tokens (the type included)
COLUMNS = {"VERTEX_SE2": 6, "VERTEX_XY": 4, "EDGE_SE2": 13, "EDGE_RANGE": 6}
#: the format's other row types (PyFactorGraph pyfg_text.py): known, but not read here
UNSUPPORTED = ("VERTEX_SE3:QUAT", "VERTEX_SE2:PRIOR", "VERTEX_SE3:QUAT:PRIOR", "VERTEX_XYZ", "VERTEX_XY:PRIOR",
               "VERTEX_XYZ:PRIOR", "EDGE_SE3:QUAT", "EDGE_SE2_XY", "EDGE_SE3_XYZ")
POSE_NAME_RE = re.compile(r"^([A-Za-z]+)([0-9]+)\Z")
LANDMARK_PREFIX = "L"


@dataclass(frozen=True)
class PoseEdge:
    """EDGE_SE2: the relative pose T_a^-1 T_b = delta_xyt [m, m, rad] measured at stamp_ns, with
    covariance cov_3x3 over (x, y, theta); `line` is its 1-based line number."""

    stamp_ns: int
    a: str
    b: str
    delta_xyt: Vec3
    cov_3x3: Mat3
    line: int


@dataclass(frozen=True)
class RangeEdge:
    """EDGE_RANGE: |p_a - p_b| = range_m measured at stamp_ns, with variance variance_m2 [m^2]."""

    stamp_ns: int
    a: str
    b: str
    range_m: float
    variance_m2: float
    line: int


@dataclass
class RobotPoses:
    """One robot's VERTEX_SE2 rows in index order: names, stamps_ns (int64, N) and xyt (N, 3)."""

    names: tuple[str, ...]
    stamps_ns: np.ndarray
    xyt: np.ndarray

    def index(self) -> dict[str, int]:
        """name -> row."""
        return {n: i for i, n in enumerate(self.names)}


@dataclass
class PyfgGraph:
    """A parsed .pyfg file: robots (robot -> RobotPoses), landmarks (name -> (x, y) [m]), the
    EDGE_SE2 and EDGE_RANGE rows in file order, the issues of the rows skipped, the file's path."""

    robots: dict[str, RobotPoses]
    landmarks: dict[str, tuple[float, float]]
    pose_edges: list[PoseEdge]
    range_edges: list[RangeEdge]
    issues: list[RowIssue] = field(default_factory=list)
    source: str = ""

    def robot_of(self, name: str) -> str | None:
        """The robot of a pose name (None for a landmark or an unknown name)."""
        m = POSE_NAME_RE.match(name)
        return m.group(1) if m and m.group(1) in self.robots and not name.startswith(LANDMARK_PREFIX) else None


def pose_name_parts(name: str) -> tuple[str, int]:
    """A pose name -> (robot, index); ValueError if it is not letters then digits or starts with L."""
    m = POSE_NAME_RE.match(name)
    if not m:
        raise ValueError(f"pose name {name!r} is not letters followed by digits")
    if name.startswith(LANDMARK_PREFIX):
        raise ValueError(f"pose name {name!r} starts with {LANDMARK_PREFIX!r}, which marks landmarks")
    return m.group(1), int(m.group(2))


def _numbers(tokens: list[str]) -> list[float]:
    """Finite floats of tokens; ValueError naming the first bad one."""
    out = []
    for t in tokens:
        v = float(t)  # ValueError on a non-number
        if not math.isfinite(v):
            raise ValueError(f"non-finite value {t!r}")
        out.append(v)
    return out


def upper_to_matrix(c: list[float]) -> Mat3:
    """(c11, c12, c13, c22, c23, c33) -> the symmetric 3x3 matrix as row tuples."""
    c11, c12, c13, c22, c23, c33 = c
    return ((c11, c12, c13), (c12, c22, c23), (c13, c23, c33))


class _Reader:
    """The state of one pass over a file: what was read so far and the issues."""

    def __init__(self, fname: str) -> None:
        self.fname = fname
        self.poses: dict[str, tuple[str, int, int, tuple[float, float, float]]] = {}  # name -> robot, index, ns, xyt
        self.landmarks: dict[str, tuple[float, float]] = {}
        self.pose_edges: list[PoseEdge] = []
        self.range_edges: list[RangeEdge] = []
        self.issues: list[RowIssue] = []

    def issue(self, line: int, reason: str, text: str) -> None:
        issue = RowIssue(self.fname, line, f"{reason}: {text[:80]!r}")
        log.warning("pyfg malformed row skipped: %s", issue)
        self.issues.append(issue)

    def row(self, lineno: int, tok: list[str]) -> None:
        """Parse one row into the collections; raises ValueError / InvalidOperation if malformed."""
        kind = tok[0]
        if kind not in COLUMNS:
            raise ValueError(f"row type {kind} is not read (PyFactorGraph 2-D rows only)" if kind in UNSUPPORTED
                             else f"unknown row type {kind!r}")
        if len(tok) != COLUMNS[kind]:
            raise ValueError(f"{kind} expects {COLUMNS[kind]} columns, got {len(tok)}")
        if kind == "VERTEX_XY":
            name = tok[1]
            if not name.startswith(LANDMARK_PREFIX):
                raise ValueError(f"landmark name {name!r} does not start with {LANDMARK_PREFIX!r}")
            if name in self.landmarks:
                raise ValueError(f"duplicate landmark {name}")
            x, y = _numbers(tok[2:])
            self.landmarks[name] = (x, y)
            return
        ns = parse_stamp_ns(tok[1])
        if kind == "VERTEX_SE2":
            name = tok[2]
            robot, index = pose_name_parts(name)
            if name in self.poses:
                raise ValueError(f"duplicate pose {name}")
            x, y, th = _numbers(tok[3:])
            self.poses[name] = (robot, index, ns, (x, y, th))
        elif kind == "EDGE_SE2":
            vals = _numbers(tok[4:])
            cov = upper_to_matrix(vals[3:])
            try:
                check_covariance("covariance", cov, 3)
            except ValidationError:
                raise ValueError("EDGE_SE2 covariance is not positive definite") from None
            self.pose_edges.append(PoseEdge(ns, tok[2], tok[3], (vals[0], vals[1], vals[2]), cov, lineno))
        else:  # EDGE_RANGE
            rng, var = _numbers(tok[4:])
            if rng < 0:
                raise ValueError(f"negative range {rng}")
            if not var > 0:
                raise ValueError(f"range variance {var} is not positive")
            self.range_edges.append(RangeEdge(ns, tok[2], tok[3], rng, var, lineno))

    def drop_dangling(self, lines: dict[int, str]) -> None:
        """Skip (and report) the edges naming a vertex the file does not define: poses for EDGE_SE2,
        poses or landmarks for EDGE_RANGE."""
        def known(edges, ok):
            kept = []
            for e in edges:
                missing = [n for n in (e.a, e.b) if not ok(n)]
                if missing or e.a == e.b:
                    why = f"names unknown vertex {missing[0]}" if missing else f"joins {e.a} to itself"
                    self.issue(e.line, f"{lines[e.line].split()[0]} {why}", lines[e.line])
                else:
                    kept.append(e)
            return kept

        self.pose_edges = known(self.pose_edges, lambda n: n in self.poses)
        self.range_edges = known(self.range_edges, lambda n: n in self.poses or n in self.landmarks)

    def robots(self) -> dict[str, RobotPoses]:
        by_robot: dict[str, list[tuple[int, str, int, tuple[float, float, float]]]] = {}
        for name, (robot, index, ns, xyt) in self.poses.items():
            by_robot.setdefault(robot, []).append((index, name, ns, xyt))
        out = {}
        for robot, rows in sorted(by_robot.items()):
            rows.sort()
            out[robot] = RobotPoses(tuple(r[1] for r in rows), np.array([r[2] for r in rows], dtype=np.int64),
                                    np.array([r[3] for r in rows], dtype=float).reshape(-1, 3))
        return out


def read_pyfg(path: str | Path) -> PyfgGraph:
    """Parse a .pyfg text file (module docstring). Malformed rows are skipped into `issues`; a missing
    or unreadable file, or one without a single VERTEX_SE2 row, is a ValueError naming the file."""
    p = Path(path)
    if not p.is_file():
        raise ValueError(f"{p}: {'a directory, not a' if p.is_dir() else 'no such'} PyFactorGraph file")
    reader = _Reader(p.name)
    lines: dict[int, str] = {}
    try:
        with p.open(encoding="utf-8", errors="replace") as fh:
            for lineno, line in enumerate(fh, start=1):
                text = line.strip()
                if not text or text.startswith("#"):
                    continue
                lines[lineno] = text
                try:
                    reader.row(lineno, text.split())
                except (ValueError, InvalidOperation) as exc:
                    reader.issue(lineno, str(exc) or type(exc).__name__, text)
    except OSError as exc:
        raise ValueError(f"{p}: cannot read ({exc})") from None
    if not reader.poses:
        raise ValueError(f"{p}: no VERTEX_SE2 rows (empty or not a PyFactorGraph 2-D file)")
    reader.drop_dangling(lines)
    reader.issues.sort(key=lambda i: i.line)
    return PyfgGraph(reader.robots(), reader.landmarks, reader.pose_edges, reader.range_edges, reader.issues,
                     str(p.resolve()))
