"""Replay/comparison report writer (`write_report`): report.json, report.md + report.html
(transports.report_markdown, transports.report_html), trajectories.png, robot_trajectories.png,
errors.png (transports.report_plots), tum/*.txt.

Inputs are the methods' results (per-robot trajectories at the evaluation stamps, in the reference
frame), the truth and the metrics of `fleetloc.estimator.metrics.evaluate` per method. No gtsam
types. JSON never holds NaN/inf: they are written as null.
"""

from __future__ import annotations

import json
import math
import re
from pathlib import Path
from typing import Any

import numpy as np

from fleetloc.estimator.links import score_links
from fleetloc.estimator.metrics import evaluate, truth_at
from fleetloc.estimator.types import MethodResult, Trajectory
from fleetloc.transports.report_html import write_pages
from fleetloc.transports.report_markdown import render_markdown
from fleetloc.transports.report_plots import BOUND_METHOD, MAX_TRUTH_GAP_S, plot_report
from fleetloc.transports.tum import write_tum


def jsonable(value: Any) -> Any:
    """Plain JSON types from numpy scalars/arrays, tuples, Paths; NaN and +-inf become None."""
    if isinstance(value, dict):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return jsonable(value.tolist())
    if isinstance(value, np.generic):
        return jsonable(value.item())
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if value is None or isinstance(value, (bool, int, str)):
        return value
    return str(value)


def _safe_name(name: str) -> str:
    """A file-name-safe version of a method or robot name."""
    return re.sub(r"[^A-Za-z0-9_.-]", "_", name)


def _robots(results: list[MethodResult], truth: dict[str, Trajectory]) -> list[str]:
    """Every robot with truth or with an estimate in some result, sorted."""
    return sorted(set(truth).union(*(r.trajectories for r in results)))


def _method_entry(result: MethodResult, metric: dict, duration_s: float, truth: dict[str, Trajectory],
                  start_ns: int) -> dict:
    """One `methods` entry: the metrics, wall time [s], realtime factor = duration_s / wall_s, info;
    a graph method's links to the reference frame (its info's `links`) scored against truth
    (estimator.links.score_links) as `links`."""
    rtf = duration_s / result.wall_s if result.wall_s > 0 else None
    info = dict(result.info)
    links = info.pop("links", None)
    entry = {**metric, "wall_s": result.wall_s, "realtime_factor": rtf, "info": info}
    if links is not None:
        entry["links"] = score_links(links, truth, start_ns)
    return entry


def _start_ns(results: list[MethodResult], truth: dict[str, Trajectory]) -> int:
    """The earliest stamp of any truth or estimate (0 if none)."""
    firsts = [int(t.stamps_ns.min()) for t in [*truth.values(), *(t for r in results for t in r.trajectories.values())]
              if len(t)]
    return min(firsts, default=0)


# ---------------------------------------------------------------- TUM files

def _write_tum_files(tum_dir: Path, results: list[MethodResult], truth: dict[str, Trajectory]) -> list[str]:
    """tum/<method>_<robot>.txt for every estimate and tum/truth_<robot>.txt at the evaluated stamps.

    The truth file holds truth interpolated at the union of the methods' stamps where truth is valid.
    TUM files of an earlier report in the same folder are removed first: `evo tum/*` must not mix runs.
    """
    tum_dir.mkdir(parents=True, exist_ok=True)
    for old in tum_dir.glob("*.txt"):
        old.unlink()
    written: list[str] = []
    for result in results:
        for robot, traj in sorted(result.trajectories.items()):
            name = f"{_safe_name(result.name)}_{_safe_name(robot)}.txt"
            write_tum(tum_dir / name, traj)
            written.append(f"tum/{name}")
    for robot, traj in sorted(truth.items()):
        stamps = [r.trajectories[robot].stamps_ns for r in results if robot in r.trajectories]
        if not stamps:
            continue
        union = np.unique(np.concatenate(stamps))
        xyt, valid = truth_at(traj, union, MAX_TRUTH_GAP_S)
        name = f"truth_{_safe_name(robot)}.txt"
        write_tum(tum_dir / name, Trajectory(union[valid], xyt[valid]))
        written.append(f"tum/{name}")
    return written


# ---------------------------------------------------------------- entry point

def write_report(out_dir: str | Path, source: str, mode: str, duration_s: float,
                 results: list[MethodResult], truth: dict[str, Trajectory],
                 metrics: dict[str, dict], extra: dict | None = None,
                 landmarks: dict[str, tuple[float, float]] | None = None, start_ns: int | None = None) -> dict:
    """Write report.json, report.md, report.html, trajectories.png, robot_trajectories.png, errors.png
    and tum/ into out_dir; return the report. `landmarks`: the surveyed landmarks the methods were given (drawn in
    trajectories.png); `start_ns`: the data's first stamp (link times count from it; default the
    earliest stamp of the truth and the estimates).

    report["methods"][NAME] holds the method's metrics (ate_rmse_m, heading_rmse_deg,
    pairwise_rmse_m, nees, per_robot, coverage, n_evaluated, ...), wall_s [s],
    realtime_factor = duration_s / wall_s (None if wall_s <= 0) and the method's info dict.
    A method missing from `metrics` is evaluated here with `evaluate(trajectories, truth)`.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    robots = _robots(results, truth)
    start = _start_ns(results, truth) if start_ns is None else start_ns
    methods = {r.name: _method_entry(r, metrics.get(r.name) or evaluate(r.trajectories, truth), duration_s,
                                     truth, start)
               for r in results}
    files = ["report.json", "report.md", "report.html", "trajectories.png", "robot_trajectories.png", "errors.png"]
    report: dict = {"source": source, "mode": mode, "duration_s": duration_s, "robots": robots,
                    "methods": methods, "extra": extra or {}, "files": files}
    report["files"] += _write_tum_files(out / "tum", results, truth)
    report = jsonable(report)
    plot_report(out, results, truth, robots, report, landmarks)
    (out / "report.json").write_text(json.dumps(report, indent=2, allow_nan=False) + "\n")
    points = nees_points(report["methods"])
    write_pages(out, render_markdown(report), nees_points=points)
    return report


def nees_points(methods: dict[str, dict]) -> int | None:
    """The number of evaluated points of the NEES the glossary gives a band for: BOUND_METHOD's
    (the graph's), else the first method's with a NEES."""
    with_nees = {name: m for name, m in methods.items() if m.get("nees") is not None}
    chosen = with_nees.get(BOUND_METHOD) or next(iter(with_nees.values()), None)
    return chosen.get("n_evaluated") if chosen else None
