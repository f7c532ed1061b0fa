"""Standard g2o pose graphs (SE-Sync / iSAM benchmarks) as GTSAM problems.

Why our own parser instead of ``gtsam.readG2o``: ``readG2o`` aborts (or silently mis-reads) on a
malformed line, cannot tell us *which* line was bad, and gives files without VERTEX lines an
all-identity initial estimate. Parsing the four tags ourselves is ~100 lines, reports every bad line
with its number, and builds exactly the factors ``readG2o`` would build (the tests check that the
graph error agrees with ``readG2o``'s graph on the same values).

Formats (angles in rad, lengths in the file's unit, in practice m):

* ``VERTEX_SE2 id x y theta``
* ``EDGE_SE2 i j dx dy dtheta I11 I12 I13 I22 I23 I33``  (information, upper triangle, over
  (x, y, theta), the same order as GTSAM's Pose2 tangent space)
* ``VERTEX_SE3:QUAT id x y z qx qy qz qw``
* ``EDGE_SE3:QUAT i j dx dy dz qx qy qz qw`` + 21 upper-triangle information entries over
  (x, y, z, rx, ry, rz); GTSAM's Pose3 tangent is (rotation, translation), so the blocks are
  swapped, exactly as ``readG2o`` does (the rotational block is used as-is, like readG2o and SE-Sync).

An edge ``(i, j, z, Lambda)`` becomes ``BetweenFactor(i, j, z)`` with
``Gaussian.Information(Lambda)``: error ``0.5 * ||Log(z^-1 x_i^-1 x_j)||^2_Lambda``.
A tight prior on the lowest pose id fixes the gauge.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Union

import gtsam
import numpy as np

log = logging.getLogger(__name__)

Pose = Union[gtsam.Pose2, gtsam.Pose3]

#: tag -> (number of numeric tokens after the tag, is3d)
_TAGS: dict[str, tuple[int, bool]] = {
    "VERTEX_SE2": (4, False),
    "EDGE_SE2": (11, False),
    "VERTEX_SE3:QUAT": (8, True),
    "EDGE_SE3:QUAT": (30, True),
}
MAX_LOGGED = 20  #: issues logged individually per file; the rest only counted (cubicle.g2o has 5021)
GAUGE_SIGMA = 1e-4  #: sigma (m and rad) of the gauge prior on the first pose


@dataclass(frozen=True)
class G2oEdge:
    """One relative-pose measurement ``z = x_i^-1 x_j`` with information ``information`` (GTSAM order)."""

    i: int
    j: int
    measured: Pose
    information: np.ndarray
    line_no: int


@dataclass
class PoseGraphProblem:
    """A loaded pose graph: factors (edges + gauge prior), initial estimate and bookkeeping."""

    graph: gtsam.NonlinearFactorGraph
    initial: gtsam.Values
    is3d: bool
    n_poses: int
    n_edges: int
    source: str
    issues: list[str] = field(default_factory=list)
    edges: list[G2oEdge] = field(default_factory=list)
    init_kind: str = "vertices"  #: "vertices" (from the file) or "chained" (composed edges)
    gauge_key: int = 0


def _issue(issues: list[str], source: str, line_no: int, msg: str) -> None:
    """Record an issue; the first MAX_LOGGED per file are also logged (all are kept in ``issues``)."""
    text = f"{source}:{line_no}: {msg}"
    issues.append(text)
    if len(issues) <= MAX_LOGGED:
        log.warning("g2o: %s", text)


def _numbers(tokens: list[str], count: int) -> list[float]:
    """The ``count`` numeric tokens after the tag; ValueError if the count is wrong or not finite."""
    if len(tokens) - 1 != count:
        raise ValueError(f"expected {count} values after {tokens[0]}, got {len(tokens) - 1}")
    vals = [float(t) for t in tokens[1:]]
    if not all(math.isfinite(v) for v in vals):
        raise ValueError("non-finite value")
    return vals


def _index(v: float) -> int:
    if v != int(v) or v < 0:
        raise ValueError(f"bad pose id {v!r}")
    return int(v)


def _upper_to_sym(upper: list[float], n: int) -> np.ndarray:
    m = np.zeros((n, n))
    m[np.triu_indices(n)] = upper
    return m + np.triu(m, 1).T


def _pose3(vals: list[float]) -> gtsam.Pose3:
    x, y, z, qx, qy, qz, qw = vals
    norm = math.sqrt(qx * qx + qy * qy + qz * qz + qw * qw)
    if norm < 1e-9:
        raise ValueError("zero quaternion")
    rot = gtsam.Rot3.Quaternion(qw / norm, qx / norm, qy / norm, qz / norm)
    return gtsam.Pose3(rot, np.array([x, y, z]))


def _parse_line(tag: str, vals: list[float], line_no: int) -> tuple[str, object]:
    """Vertex -> ("v", (id, pose)); edge -> ("e", G2oEdge). ValueError when invalid."""
    if tag == "VERTEX_SE2":
        return "v", (_index(vals[0]), gtsam.Pose2(vals[1], vals[2], vals[3]))
    if tag == "VERTEX_SE3:QUAT":
        return "v", (_index(vals[0]), _pose3(vals[1:8]))
    i, j = _index(vals[0]), _index(vals[1])
    if i == j:
        raise ValueError(f"self-loop edge {i}->{j}")
    if tag == "EDGE_SE2":
        z: Pose = gtsam.Pose2(vals[2], vals[3], vals[4])
        info = _upper_to_sym(vals[5:11], 3)
    else:
        z = _pose3(vals[2:9])
        g2o_info = _upper_to_sym(vals[9:30], 6)  # (t, r) order
        perm = [3, 4, 5, 0, 1, 2]  # -> GTSAM (r, t)
        info = g2o_info[np.ix_(perm, perm)]
    if np.linalg.eigvalsh(info)[0] <= 0.0:
        raise ValueError("information matrix is not positive definite")
    return "e", G2oEdge(i, j, z, info, line_no)


def parse_g2o(path: str | Path) -> tuple[dict[int, Pose], list[G2oEdge], bool, list[str]]:
    """Tolerant parse: (vertices by id, edges, is3d, issues). Bad lines are reported and skipped.

    The dimension is decided by the first recognised tag; lines of the other dimension, unknown
    tags, wrong token counts, non-numbers/NaN/inf, bad ids, duplicate vertices and non-positive-
    definite information matrices are issues (with line numbers), never exceptions.
    (Of the staged SE-Sync files only cubicle.g2o has such lines: 5021 of its 16869 edges carry an
    indefinite information matrix and are skipped.)
    """
    source = str(path)
    vertices: dict[int, Pose] = {}
    edges: list[G2oEdge] = []
    issues: list[str] = []
    is3d: bool | None = None
    with open(path, encoding="utf-8", errors="replace") as fh:
        for line_no, line in enumerate(fh, start=1):
            tokens = line.split()
            if not tokens or tokens[0].startswith("#"):
                continue
            tag = tokens[0]
            if tag not in _TAGS:
                _issue(issues, source, line_no, f"unsupported tag {tag!r}")
                continue
            count, tag3d = _TAGS[tag]
            if is3d is None:
                is3d = tag3d
            if tag3d != is3d:
                _issue(issues, source, line_no, f"{tag} in a {'3D' if is3d else '2D'} file")
                continue
            try:
                kind, item = _parse_line(tag, _numbers(tokens, count), line_no)
            except ValueError as exc:
                _issue(issues, source, line_no, str(exc))
                continue
            if kind == "e":
                edges.append(item)  # type: ignore[arg-type]
            else:
                idx, pose = item  # type: ignore[misc]
                if idx in vertices:
                    _issue(issues, source, line_no, f"duplicate vertex {idx} (kept the first)")
                else:
                    vertices[idx] = pose
    if len(issues) > MAX_LOGGED:
        log.warning("g2o: %s: %d issues in all (only the first %d logged)", source, len(issues), MAX_LOGGED)
    return vertices, edges, bool(is3d), issues


def chain_initial(
    edges: list[G2oEdge], ids: list[int], known: dict[int, Pose] | None = None, is3d: bool = False
) -> tuple[gtsam.Values, list[int]]:
    """Initial estimate by composing edges in id order: ``x_k = x_{k-1} * z_{k-1,k}``.

    Poses in ``known`` are kept. For each other id k (ascending) the edge (k-1, k) is used, else
    (k, k-1) inverted, else any edge to an already-placed pose; the first pose starts at identity.
    Returns (values, ids that had no such edge and were placed at identity).
    """
    placed: dict[int, Pose] = dict(known or {})
    by_pair = {(e.i, e.j): e.measured for e in edges}
    into: dict[int, list[G2oEdge]] = {}
    for e in edges:
        into.setdefault(e.j, []).append(e)
        into.setdefault(e.i, []).append(e)
    identity: Pose = gtsam.Pose3() if is3d else gtsam.Pose2()
    orphans: list[int] = []
    prev: int | None = None
    for k in ids:
        if k in placed:
            prev = k
            continue
        pose: Pose | None = None
        if prev is not None and (prev, k) in by_pair:
            pose = placed[prev].compose(by_pair[(prev, k)])
        elif prev is not None and (k, prev) in by_pair:
            pose = placed[prev].compose(by_pair[(k, prev)].inverse())
        else:
            for e in into.get(k, []):
                other = e.i if e.j == k else e.j
                if other in placed:
                    z = e.measured if e.j == k else e.measured.inverse()
                    pose = placed[other].compose(z)
                    break
        if pose is None:
            pose = identity
            if prev is not None:
                orphans.append(k)
        placed[k] = pose
        prev = k
    values = gtsam.Values()
    for k in ids:
        values.insert(k, placed[k])
    return values, orphans


def build_graph(edges: list[G2oEdge], gauge_key: int, gauge_pose: Pose, is3d: bool) -> gtsam.NonlinearFactorGraph:
    """BetweenFactors with Gaussian information noise, plus a tight prior (GAUGE_SIGMA) on the gauge."""
    graph = gtsam.NonlinearFactorGraph()
    between = gtsam.BetweenFactorPose3 if is3d else gtsam.BetweenFactorPose2
    prior = gtsam.PriorFactorPose3 if is3d else gtsam.PriorFactorPose2
    for e in edges:
        graph.add(between(e.i, e.j, e.measured, gtsam.noiseModel.Gaussian.Information(e.information)))
    graph.add(prior(gauge_key, gauge_pose, gtsam.noiseModel.Isotropic.Sigma(6 if is3d else 3, GAUGE_SIGMA)))
    return graph


def load_g2o(path: str | Path) -> PoseGraphProblem:
    """Load a 2D or 3D g2o pose graph (see module docstring). Never raises on bad lines."""
    vertices, edges, is3d, issues = parse_g2o(path)
    source = str(path)
    ids = sorted(set(vertices) | {e.i for e in edges} | {e.j for e in edges})
    if not ids:
        why = f" ({len(issues)} lines skipped, the first: {issues[0]})" if issues else ""
        raise ValueError(f"{source}: no usable vertices or edges{why}")
    if vertices:  # a file with VERTEX lines should declare every pose; chaining is for files without any
        seen: set[int] = set()
        for e in edges:
            for k in (e.i, e.j):
                if k not in vertices and k not in seen:
                    seen.add(k)
                    _issue(issues, source, e.line_no, f"edge {e.i}->{e.j}: pose {k} has no VERTEX line "
                           "(placed by chaining the edges)")
    known = {k: vertices[k] for k in ids if k in vertices}
    initial, orphans = chain_initial(edges, ids, known, is3d)
    for k in orphans:
        _issue(issues, source, 0, f"pose {k} has no vertex and no edge to an earlier pose: identity")
    init_kind = "vertices" if len(known) == len(ids) else ("chained" if not known else "vertices+chained")
    gauge = ids[0]
    gauge_pose = initial.atPose3(gauge) if is3d else initial.atPose2(gauge)
    graph = build_graph(edges, gauge, gauge_pose, is3d)
    return PoseGraphProblem(graph, initial, is3d, len(ids), len(edges), source, issues, edges, init_kind, gauge)


def load_isam_groundtruth(path: str | Path) -> gtsam.Values:
    """Ground-truth absolute Pose2s from an iSAM/TORO ``*_groundtruth.txt`` file.

    Lines ``EDGE2 i j dx dy dtheta I11 I12 I22 I33 I13 I23`` hold noise-free relative poses; the
    absolute poses are ``x_0 = identity``, ``x_{i+1} = x_i * z_{i,i+1}`` (only the consecutive edges
    are used; their information entries are ignored, they are not needed and some are singular).
    Malformed lines are logged and skipped; a gap in the chain raises ValueError.
    """
    steps: dict[int, gtsam.Pose2] = {}
    for line_no, line in enumerate(Path(path).read_text().splitlines(), start=1):
        tokens = line.split()
        if not tokens or tokens[0] != "EDGE2":
            continue
        try:
            vals = _numbers(tokens, 11)
            i, j = _index(vals[0]), _index(vals[1])
        except ValueError as exc:
            log.warning("groundtruth %s:%d: %s", path, line_no, exc)
            continue
        if j == i + 1:
            steps[i] = gtsam.Pose2(vals[2], vals[3], vals[4])
    values = gtsam.Values()
    pose = gtsam.Pose2()
    values.insert(0, pose)
    for i in range(len(steps)):
        if i not in steps:
            raise ValueError(f"{path}: ground truth chain has no edge {i}->{i + 1}")
        pose = pose.compose(steps[i])
        values.insert(i + 1, pose)
    return values


def groundtruth_path_for(g2o_path: str | Path) -> Path | None:
    """``<stem>_groundtruth.txt`` next to the .g2o file or in a ``groundtruth/`` subfolder, if present."""
    p = Path(g2o_path)
    for cand in (p.with_name(p.stem + "_groundtruth.txt"), p.parent / "groundtruth" / (p.stem + "_groundtruth.txt")):
        if cand.exists():
            return cand
    return None


def load_g2o_with_groundtruth(g2o_path: str | Path) -> tuple[PoseGraphProblem, gtsam.Values]:
    """The pairing used for manhattanOlson3500 / city10000: the .g2o (own VERTEX init) + its ground truth.

    The ground truth's pose ids must be exactly the graph's pose ids (ValueError otherwise).
    """
    problem = load_g2o(g2o_path)
    gt_path = groundtruth_path_for(g2o_path)
    if gt_path is None:
        raise FileNotFoundError(f"no *_groundtruth.txt for {g2o_path}")
    gt = load_isam_groundtruth(gt_path)
    if set(gt.keys()) != set(problem.initial.keys()):
        raise ValueError(f"{gt_path}: {gt.size()} ground-truth poses do not match {problem.n_poses} graph poses")
    return problem, gt


def sesync_weights(information: np.ndarray, is3d: bool) -> tuple[float, float]:
    """SE-Sync's (kappa, tau) for one edge, as in SE-Sync's ``read_g2o_file`` (SESync_utils.cpp).

    With the information in GTSAM order (rotation block ``I_R``, translation block ``I_t``):
    2D: ``kappa = I_theta`` (the (theta, theta) entry), ``tau = 2 / tr(I_t^-1)``;
    3D: ``kappa = 3 / (2 tr(I_R^-1))``, ``tau = 3 / tr(I_t^-1)``.
    """
    if is3d:
        rot, tra = information[:3, :3], information[3:, 3:]
        return 3.0 / (2.0 * np.trace(np.linalg.inv(rot))), 3.0 / np.trace(np.linalg.inv(tra))
    return float(information[2, 2]), 2.0 / np.trace(np.linalg.inv(information[:2, :2]))


def sesync_objective(edges: list[G2oEdge], values: gtsam.Values, is3d: bool) -> float:
    """SE-Sync's objective ``f = sum kappa ||R_j - R_i R_ij||_F^2 + tau ||t_j - t_i - R_i t_ij||^2``.

    Evaluated at ``values`` (no 1/2 factor; comparable with the published optimum f*). It is not
    GTSAM's error: it weights rotations with the isotropic kappa on the chordal distance.
    """
    at = values.atPose3 if is3d else values.atPose2
    total = 0.0
    for e in edges:
        xi, xj = at(e.i), at(e.j)
        kappa, tau = sesync_weights(e.information, is3d)
        ri, rj, rij = xi.rotation().matrix(), xj.rotation().matrix(), e.measured.rotation().matrix()
        dt = xj.translation() - xi.translation() - ri @ e.measured.translation()
        total += kappa * float(np.sum((rj - ri @ rij) ** 2)) + tau * float(dt @ dt)
    return total
