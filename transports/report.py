"""Replay/comparison report writer: report.json, report.md + report.html (transports.report_html),
trajectories.png, robot_trajectories.png, errors.png, tum/*.txt.

Inputs are the methods' results (per-robot trajectories at the evaluation stamps, in the reference
frame), the truth and the metrics of `fleetloc.estimator.metrics.evaluate` per method. numpy and
matplotlib (Agg) only; no gtsam types. JSON never holds NaN/inf: they are written as null.
"""

from __future__ import annotations

import json
import math
import re
from pathlib import Path
from typing import Any

import numpy as np

from fleetloc.estimator.links import score_links
from fleetloc.estimator.metrics import error_series, evaluate, truth_at
from fleetloc.estimator.types import MethodResult, Trajectory
from fleetloc.transports.report_html import write_pages
from fleetloc.transports.report_markdown import fmt_cell, render_markdown
from fleetloc.transports.tum import write_tum

#: Truth samples closer than this [s] are joined by a line; wider gaps break the line (as in metrics).
MAX_TRUTH_GAP_S = 0.1
#: At most this many points per plotted truth line (subsampled beyond; gaps are kept as breaks).
MAX_PLOT_POINTS = 4000
#: The method whose error grows without bound: the error plot's y axes are not scaled to it.
UNBOUNDED_METHOD = "deadreckoning"
#: The error plot's y axis also shows this percentile of the 3-sigma bound it draws (on TIERS the
#: bound is 2-8x the errors: scaled to the errors alone it was off every axis).
BOUND_AXIS_PERCENTILE = 95
#: trajectories.png names the landmarks when there are at most this many
LANDMARK_NAMES_MAX = 20
#: The method whose 3-sigma position bound the error plot draws (else the first with covariances).
BOUND_METHOD = "isam2"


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


# ---------------------------------------------------------------- plots

def _broken_line(stamps_ns: np.ndarray, xy: np.ndarray, max_gap_ns: float,
                 max_points: int = MAX_PLOT_POINTS) -> np.ndarray:
    """Points (K, D) subsampled to <= max_points, with NaN rows where the time gap exceeds max_gap_ns."""
    n = len(stamps_ns)
    if n == 0:
        return np.empty((0, xy.shape[1]))
    order = np.argsort(stamps_ns, kind="stable")
    stamps_ns, xy = stamps_ns[order], xy[order]
    gap_count = np.concatenate([[0], np.cumsum(np.diff(stamps_ns) > max_gap_ns)])
    idx = np.arange(0, n, max(1, math.ceil(n / max_points)))
    pts = xy[idx].astype(float)
    breaks = np.nonzero(np.diff(gap_count[idx]) > 0)[0] + 1
    return np.insert(pts, breaks, np.nan, axis=0)


def _estimate_gap_ns(stamps_ns: np.ndarray) -> float:
    """Gap [ns] beyond which an estimate line is broken: 5 x the median step (at least 1 s)."""
    if len(stamps_ns) < 2:
        return math.inf
    return max(1e9, 5.0 * float(np.median(np.diff(np.sort(stamps_ns)))))


def _xy_grid(n: int):
    """(fig, axes) for n equal-axes x-y subplots, three to a row."""
    import matplotlib.pyplot as plt

    ncols = min(3, max(1, n))
    nrows = math.ceil(max(1, n) / ncols)
    return plt.subplots(nrows, ncols, figsize=(5.2 * ncols, 5.0 * nrows), squeeze=False)


def _draw_xy(ax, traj: Trajectory, style: str, colour, max_gap_ns: float, **kw) -> None:
    """A trajectory's x-y line on `ax`, broken at time gaps wider than max_gap_ns."""
    line = _broken_line(traj.stamps_ns, traj.xyt[:, :2], max_gap_ns)
    ax.plot(line[:, 0], line[:, 1], style, color=colour, **kw)


def _finish_xy_grid(path: Path, fig, axes, n: int, titles: list[str], handles: list, title: str) -> None:
    """Label the first n subplots (x [m], y [m], equal axes, `titles`), hide the rest, put the legend
    below and `title` above, save to `path`."""
    import matplotlib.pyplot as plt

    for ax, name in zip(axes.flat, titles):
        ax.set_title(name)
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
        ax.set_aspect("equal", adjustable="datalim")
        ax.grid(True, alpha=0.3)
    for ax in list(axes.flat)[n:]:
        ax.set_visible(False)
    fig.legend(handles=handles, loc="lower center", ncol=min(len(handles), 8), frameon=False)
    fig.suptitle(title)
    fig.tight_layout(rect=(0, 0.06 if axes.shape[0] == 1 else 0.03, 1, 1))
    fig.savefig(path, dpi=100)
    plt.close(fig)


def _plot_trajectories(path: Path, results: list[MethodResult], truth: dict[str, Trajectory],
                       robots: list[str], report: dict, landmarks: dict[str, tuple[float, float]] | None = None) -> None:
    """One subplot per method: truth dashed, estimate solid, one colour per robot, equal axes; the
    surveyed landmarks the methods were given (if any) as black crosses, named when few."""
    import matplotlib.pyplot as plt

    fig, axes = _xy_grid(len(results))
    colours = {r: plt.cm.tab10(i % 10) for i, r in enumerate(robots)}
    for ax, result in zip(axes.flat, results):
        for name, (x, y) in (landmarks or {}).items():
            ax.plot(x, y, "k+", ms=7, mew=1.2)
            if len(landmarks) <= LANDMARK_NAMES_MAX:
                ax.annotate(name, (x, y), textcoords="offset points", xytext=(3, 3), fontsize="x-small")
        for robot in robots:
            if robot in truth:
                _draw_xy(ax, truth[robot], "--", colours[robot], MAX_TRUTH_GAP_S * 1e9, lw=1.0, alpha=0.8)
            est = result.trajectories.get(robot)
            if est is not None and len(est):
                _draw_xy(ax, est, "-", colours[robot], _estimate_gap_ns(est.stamps_ns), lw=1.4)
    titles = [f"{r.name}  (ATE {fmt_cell(report['methods'][r.name].get('ate_rmse_m'))} m)" for r in results]
    handles = [plt.Line2D([], [], color=colours[r], label=r) for r in robots]
    handles += [plt.Line2D([], [], color="k", ls="--", label="truth"),
                plt.Line2D([], [], color="k", ls="-", label="estimate")]
    if landmarks:
        handles.append(plt.Line2D([], [], color="k", ls="", marker="+", label="landmark (surveyed)"))
    _finish_xy_grid(path, fig, axes, len(results), titles, handles, _plot_title(report))


def _plot_robot_trajectories(path: Path, results: list[MethodResult], truth: dict[str, Trajectory],
                             robots: list[str], report: dict) -> None:
    """One subplot per robot: its truth (black, dashed) and every estimator's trajectory (one colour per
    method, as in errors.png; dead reckoning left out: it wanders off and would set the axes), equal
    axes. What a long run's all-robots figure cannot show: where each robot's estimates part."""
    import matplotlib.pyplot as plt

    shown = [(k, r) for k, r in enumerate(results) if r.name != UNBOUNDED_METHOD]
    fig, axes = _xy_grid(len(robots))
    for ax, robot in zip(axes.flat, robots):
        if robot in truth:
            _draw_xy(ax, truth[robot], "--", "k", MAX_TRUTH_GAP_S * 1e9, lw=1.0, alpha=0.8)
        for k, result in shown:
            est = result.trajectories.get(robot)
            if est is not None and len(est):
                _draw_xy(ax, est, "-", plt.cm.tab10(k % 10), _estimate_gap_ns(est.stamps_ns), lw=1.0)
    handles = [plt.Line2D([], [], color="k", ls="--", label="truth")]
    handles += [plt.Line2D([], [], color=plt.cm.tab10(k % 10), label=r.name) for k, r in shown]
    _finish_xy_grid(path, fig, axes, len(robots), list(robots), handles, f"{_plot_title(report)}: each robot")


def _plot_title(report: dict) -> str:
    """What the figures show: the source (its last path part) and the mode."""
    return f"{Path(str(report['source']).rstrip('/')).name or report['source']} ({report['mode']})"


def position_sigma_bound(traj: Trajectory, k: float = 3.0) -> np.ndarray | None:
    """k sqrt(largest eigenvalue of the position covariance) [m] per stamp (None without covariances):
    the radius a consistent estimate's position error stays within along its worst axis (k = 3: 99%
    of a 1D error, 98.9% of a 2D one inside the circle of that radius). The body-frame (x, y) block
    of a Pose2 tangent covariance has the eigenvalues of the world-frame one (a rotation)."""
    if traj.cov is None or not len(traj):
        return None
    pxy = traj.cov[:, :2, :2]
    half_trace, det = 0.5 * (pxy[:, 0, 0] + pxy[:, 1, 1]), pxy[:, 0, 0] * pxy[:, 1, 1] - pxy[:, 0, 1] ** 2
    lam = half_trace + np.sqrt(np.maximum(half_trace ** 2 - det, 0.0))
    return k * np.sqrt(np.maximum(lam, 0.0))


def error_axis_top(errors: dict[str, np.ndarray]) -> tuple[float | None, bool]:
    """(top of an error plot's y axis [m], whether UNBOUNDED_METHOD's line is cut there) for
    {method: errors [m]}: 1.1x the largest error of the methods other than UNBOUNDED_METHOD; None
    (matplotlib's own) when only that one has errors."""
    tops = {name: float(np.nanmax(e)) for name, e in errors.items() if len(e) and np.isfinite(e).any()}
    bounded = [v for name, v in tops.items() if name != UNBOUNDED_METHOD]
    if not bounded or max(bounded) <= 0:
        return None, False
    top = 1.1 * max(bounded)
    return top, tops.get(UNBOUNDED_METHOD, 0.0) > top


def _plot_errors(path: Path, results: list[MethodResult], truth: dict[str, Trajectory],
                 robots: list[str], t0_ns: int, title: str) -> None:
    """Position error [m] over time [s since t0], one subplot per robot, one line per method.

    Each y axis is scaled to the estimators (every method but dead reckoning, whose error grows
    without bound and would flatten the differences that matter): up to 1.1x their largest error,
    or of the drawn 3-sigma bound's BOUND_AXIS_PERCENTILE percentile if higher; dead reckoning's line
    is clipped there (its legend entry says so)."""
    import matplotlib.pyplot as plt

    robots = [r for r in robots if r in truth] or robots
    fig, axes = plt.subplots(len(robots), 1, figsize=(10, 1.2 + 2.0 * len(robots)),
                             sharex=True, squeeze=False)
    clipped = False
    # the 3-sigma bound of one method with covariances (the graph's when it is there), dotted
    banded = next((k for k, r in enumerate(results) if r.name == BOUND_METHOD), None)
    if banded is None:
        banded = next((k for k, r in enumerate(results) if any(t.cov is not None for t in r.trajectories.values())
                       and r.name != UNBOUNDED_METHOD), None)
    for ax, robot in zip(axes[:, 0], robots):
        errors: dict[str, np.ndarray] = {}
        bound_top = 0.0
        for k, result in enumerate(results):
            est = result.trajectories.get(robot)
            if est is None or robot not in truth or len(est) == 0:
                continue
            stamps, err = error_series(est, truth[robot], MAX_TRUTH_GAP_S)
            errors[result.name] = err
            line = _broken_line(stamps, np.column_stack([(stamps - t0_ns) / 1e9, err]),
                                _estimate_gap_ns(stamps))
            ax.plot(line[:, 0], line[:, 1], color=plt.cm.tab10(k % 10), lw=1.0)
            bound = position_sigma_bound(est) if k == banded else None
            if bound is not None:
                line = _broken_line(est.stamps_ns, np.column_stack([(est.stamps_ns - t0_ns) / 1e9, bound]),
                                    _estimate_gap_ns(est.stamps_ns))
                ax.plot(line[:, 0], line[:, 1], ":", color=plt.cm.tab10(k % 10), lw=1.0)
                if np.isfinite(bound).any():  # on the axis too (its rare peaks, e.g. at a merge, may clip)
                    bound_top = float(np.nanpercentile(bound, BOUND_AXIS_PERCENTILE))
        top, cut = error_axis_top(errors)
        if top is not None and bound_top > top / 1.1:
            top = 1.1 * bound_top
            unbounded = errors.get(UNBOUNDED_METHOD)
            cut = unbounded is not None and np.isfinite(unbounded).any() and float(np.nanmax(unbounded)) > top
        clipped |= cut
        ax.set_ylim(0, top)
        ax.set_ylabel(f"{robot}\nerror [m]")
        ax.grid(True, alpha=0.3)
    handles = [plt.Line2D([], [], color=plt.cm.tab10(k % 10),
                          label=f"{r.name} (clipped)" if clipped and r.name == UNBOUNDED_METHOD else r.name)
               for k, r in enumerate(results)]
    if banded is not None:
        handles.append(plt.Line2D([], [], color=plt.cm.tab10(banded % 10), ls=":",
                                  label=f"{results[banded].name} 3-sigma bound (worst axis)"))
    height_in = fig.get_figheight()
    axes[-1, 0].set_xlabel("time [s]")
    fig.tight_layout(rect=(0, 0, 1, 1 - 0.65 / height_in))
    fig.suptitle(f"position error |p_est - p_true| (reference frame, no alignment): {title}",
                 y=1 - 0.08 / height_in, va="top")
    fig.legend(handles=handles, loc="upper center", bbox_to_anchor=(0.5, 1 - 0.35 / height_in),
               ncol=min(len(handles), 6), frameon=False, fontsize="small")
    fig.savefig(path, dpi=100)
    plt.close(fig)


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
    import matplotlib

    matplotlib.use("Agg")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    robots = _robots(results, truth)
    start = _start_ns(results, truth) if start_ns is None else start_ns
    methods = {r.name: _method_entry(r, metrics.get(r.name) or evaluate(r.trajectories, truth), duration_s,
                                     truth, start)
               for r in results}
    files = ["report.json", "report.md", "trajectories.png", "robot_trajectories.png", "errors.png"]
    report: dict = {"source": source, "mode": mode, "duration_s": duration_s, "robots": robots,
                    "methods": methods, "extra": extra or {}, "files": files}
    report["files"] += _write_tum_files(out / "tum", results, truth)
    report = jsonable(report)
    starts = [int(t.stamps_ns.min()) for r in results for t in r.trajectories.values() if len(t)]
    t0_ns = min(starts, default=0)
    _plot_trajectories(out / "trajectories.png", results, truth, robots, report, landmarks)
    _plot_robot_trajectories(out / "robot_trajectories.png", results, truth, robots, report)
    _plot_errors(out / "errors.png", results, truth, robots, t0_ns, _plot_title(report))
    (out / "report.json").write_text(json.dumps(report, indent=2, allow_nan=False) + "\n")
    points = nees_points(report["methods"])
    write_pages(out, render_markdown(report, points), nees_points=points)
    return report


def nees_points(methods: dict[str, dict]) -> int | None:
    """The number of evaluated points of the NEES the glossary gives a band for: BOUND_METHOD's
    (the graph's), else the first method's with a NEES."""
    with_nees = {name: m for name, m in methods.items() if m.get("nees") is not None}
    chosen = with_nees.get(BOUND_METHOD) or next(iter(with_nees.values()), None)
    return chosen.get("n_evaluated") if chosen else None
