"""The plots of a replay report (`plot_report`): trajectories.png, robot_trajectories.png, errors.png.

What they are for is showing where the methods differ, so:
- error axes are scaled to the estimators' errors, never to dead reckoning (its error grows without
  bound) nor to a 3-sigma bound (on TIERS and MRCLAM the graph's is 2-8x the errors): what does not
  fit is clipped at the top of the axis and said in the panel ("... above: up to 2.40 m");
- where estimates overlap they stay visible: each method is drawn wider and lighter than the one
  drawn after it, so a line under another shows as its border, and each robot's panel names every
  method's ATE for that robot;
- grids have no empty panels (a spare slot holds the legend);
- every figure's title names the run: its source, what was run and any outliers injected.

numpy and matplotlib (Agg) only; no gtsam types.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from fleetloc.estimator.metrics import error_series
from fleetloc.estimator.types import MethodResult, Trajectory

#: Truth samples closer than this [s] are joined by a line; wider gaps break the line (as in metrics).
MAX_TRUTH_GAP_S = 0.1
#: At most this many points per plotted line (subsampled beyond; gaps are kept as breaks).
MAX_PLOT_POINTS = 4000
#: The method whose error grows without bound: the error plot's y axes are not scaled to it.
UNBOUNDED_METHOD = "deadreckoning"
#: trajectories.png names the landmarks when there are at most this many
LANDMARK_NAMES_MAX = 20
#: The method whose 3-sigma position bound the error plot draws (else the first with covariances).
BOUND_METHOD = "isam2"
#: an error axis reaches this factor above the largest error it is scaled to
AXIS_HEADROOM = 1.1
#: line width [pt] of the last-drawn (topmost) estimate; each earlier one is LAYER_STEP wider, the
#: first at most MAX_EXTRA_WIDTH wider (six methods would otherwise be drawn 7.5 pt wide)
TOP_LINE_WIDTH, LAYER_STEP, MAX_EXTRA_WIDTH = 1.0, 1.3, 3.0
#: how a run's mode reads in a title
MODE_NAMES = {"live": "server log re-estimated"}
#: last path parts that do not name a run by themselves (a server's log folder): the parent is added
GENERIC_NAMES = ("log", "wal", "fleetloc-log")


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


def run_title(report: dict) -> str:
    """What the figures show: the source (its last path part, with its parent when that alone is a
    generic folder name like "log"), what was run, and the outliers injected if any."""
    parts = Path(str(report["source"]).rstrip("/")).parts
    name = "/".join(parts[-2:]) if len(parts) > 1 and parts[-1] in GENERIC_NAMES else (parts[-1] if parts else "")
    what = [MODE_NAMES.get(report["mode"], f"{report['mode']} mode")]
    outliers = (report.get("extra") or {}).get("outliers") or {}
    if outliers.get("fraction"):
        what.append(f"{outliers['fraction']:.0%} outliers, seed {outliers.get('seed')}")
    return f"{name or report['source']} ({', '.join(what)})"


def _layer_width(k: int, n: int) -> float:
    """Line width of the k-th of n methods drawn in order: the first widest, the last TOP_LINE_WIDTH."""
    step = min(LAYER_STEP, MAX_EXTRA_WIDTH / (n - 1)) if n > 1 else 0.0
    return TOP_LINE_WIDTH + step * (n - 1 - k)


def _layer_alpha(k: int, n: int) -> float:
    """Opacity of the k-th of n methods: wider lines lighter, so the ones drawn over them show."""
    return 1.0 if k == n - 1 else 0.55


def _colour(k: int):
    import matplotlib.pyplot as plt

    return plt.cm.tab10(k % 10)


def _grid(n: int, panel_w: float = 5.2, panel_h: float = 5.0):
    """(fig, axes, spare) for n x-y panels: three to a row unless two leave fewer empty slots; `spare`
    is the first unused slot (for the legend) or None; any other unused slot is removed."""
    import matplotlib.pyplot as plt

    n = max(1, n)
    spare3, spare2 = -n % 3, -n % 2
    ncols = 1 if n == 1 else 3 if spare3 <= max(spare2, 1) else 2
    nrows = math.ceil(n / ncols)
    fig, axes = plt.subplots(nrows, ncols, figsize=(panel_w * ncols, panel_h * nrows), squeeze=False)
    unused = list(axes.flat)[n:]
    for ax in unused[1:]:
        fig.delaxes(ax)
    spare = unused[0] if unused else None
    if spare is not None:
        spare.axis("off")
    return fig, list(axes.flat)[:n], spare


def _draw_xy(ax, traj: Trajectory, style: str, colour, max_gap_ns: float, **kw) -> None:
    """A trajectory's x-y line on `ax`, broken at time gaps wider than max_gap_ns."""
    line = _broken_line(traj.stamps_ns, traj.xyt[:, :2], max_gap_ns)
    ax.plot(line[:, 0], line[:, 1], style, color=colour, **kw)


def _finish_grid(path: Path, fig, axes: list, spare, titles: list[str], handles: list, title: str) -> None:
    """Label the panels (x [m], y [m], equal axes, `titles`), put the legend in the spare slot (or
    below the grid), `title` above, save to `path`."""
    import matplotlib.pyplot as plt

    for ax, name in zip(axes, titles):
        ax.set_title(name, fontsize="medium")
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
        ax.set_aspect("equal", adjustable="datalim")
        ax.grid(True, alpha=0.3)
    fig.suptitle(title, fontsize="x-large")
    if spare is not None:
        spare.legend(handles=handles, loc="center", frameon=False, fontsize="large")
        fig.tight_layout()
    else:
        fig.legend(handles=handles, loc="lower center", ncol=min(len(handles), 8), frameon=False)
        fig.tight_layout(rect=(0, 0.06 if len(axes) <= 3 else 0.03, 1, 1))
    fig.savefig(path, dpi=100)
    plt.close(fig)


def _plot_trajectories(path: Path, results: list[MethodResult], truth: dict[str, Trajectory],
                       robots: list[str], report: dict, landmarks: dict[str, tuple[float, float]] | None) -> None:
    """One panel per method: truth dashed, estimate solid, one colour per robot, equal axes; the
    surveyed landmarks the methods were given (if any) as black crosses, named when few."""
    import matplotlib.pyplot as plt

    fig, axes, spare = _grid(len(results))
    colours = {r: _colour(i) for i, r in enumerate(robots)}
    for ax, result in zip(axes, results):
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
    titles = [f"{r.name}  (ATE {_metres(report['methods'][r.name].get('ate_rmse_m'))})" for r in results]
    handles = [plt.Line2D([], [], color=colours[r], label=r) for r in robots]
    handles += [plt.Line2D([], [], color="k", ls="--", label="truth"),
                plt.Line2D([], [], color="k", ls="-", label="estimate")]
    if landmarks:
        handles.append(plt.Line2D([], [], color="k", ls="", marker="+", label="landmark (surveyed)"))
    _finish_grid(path, fig, axes, spare, titles, handles, f"{run_title(report)}: every robot, per method")


def _metres(value: float | None) -> str:
    return "-" if value is None else f"{value:.3f} m"


def _plot_robot_trajectories(path: Path, results: list[MethodResult], truth: dict[str, Trajectory],
                             robots: list[str], report: dict) -> None:
    """One panel per robot: its truth (black, dashed) and every estimator's trajectory, one colour per
    method as in errors.png, each drawn wider and lighter than the next so overlapping ones stay
    visible; the panel's title gives each method's ATE for that robot. Dead reckoning is left out:
    it wanders off and would set the axes."""
    import matplotlib.pyplot as plt

    shown = [(k, r) for k, r in enumerate(results) if r.name != UNBOUNDED_METHOD]
    fig, axes, spare = _grid(len(robots))
    titles = []
    for ax, robot in zip(axes, robots):
        if robot in truth:
            _draw_xy(ax, truth[robot], "--", "k", MAX_TRUTH_GAP_S * 1e9, lw=1.0, alpha=0.8, zorder=5)
        for layer, (k, result) in enumerate(shown):
            est = result.trajectories.get(robot)
            if est is not None and len(est):
                _draw_xy(ax, est, "-", _colour(k), _estimate_gap_ns(est.stamps_ns),
                         lw=_layer_width(layer, len(shown)), alpha=_layer_alpha(layer, len(shown)))
        ates = [f"{r.name} {_per_robot_ate(report, r.name, robot)}" for _, r in shown]
        titles.append(f"{robot}\nATE [m]: " + ", ".join(ates))
    handles = [plt.Line2D([], [], color="k", ls="--", label="truth")]
    handles += [plt.Line2D([], [], color=_colour(k), lw=_layer_width(layer, len(shown)),
                           alpha=_layer_alpha(layer, len(shown)), label=r.name) for layer, (k, r) in enumerate(shown)]
    _finish_grid(path, fig, axes, spare, titles, handles, f"{run_title(report)}: each robot, every method")


def _per_robot_ate(report: dict, method: str, robot: str) -> str:
    value = report["methods"][method].get("per_robot", {}).get(robot, {}).get("ate_rmse_m")
    return "-" if value is None else f"{value:.3f}"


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
    {method: errors [m]}: AXIS_HEADROOM x the largest error of the methods other than
    UNBOUNDED_METHOD; None (matplotlib's own) when only that one has errors."""
    tops = {name: float(np.nanmax(e)) for name, e in errors.items() if len(e) and np.isfinite(e).any()}
    bounded = [v for name, v in tops.items() if name != UNBOUNDED_METHOD]
    if not bounded or max(bounded) <= 0:
        return None, False
    top = AXIS_HEADROOM * max(bounded)
    return top, tops.get(UNBOUNDED_METHOD, 0.0) > top


def _bound_method(results: list[MethodResult]) -> int | None:
    """The index of the method whose 3-sigma bound errors.png draws: BOUND_METHOD, else the first
    bounded method with covariances."""
    named = next((k for k, r in enumerate(results) if r.name == BOUND_METHOD), None)
    if named is not None:
        return named
    return next((k for k, r in enumerate(results) if r.name != UNBOUNDED_METHOD
                 and any(t.cov is not None for t in r.trajectories.values())), None)


def _plot_errors(path: Path, results: list[MethodResult], truth: dict[str, Trajectory],
                 robots: list[str], t0_ns: int, report: dict) -> None:
    """Position error [m] over time [s since t0], one panel per robot, one line per method (drawn in
    layers as in robot_trajectories.png), the graph's 3-sigma bound dotted. Each y axis is scaled to
    the estimators' errors (error_axis_top); a dead-reckoning line or a bound above it leaves the
    axis at the top, and the panel says what went above and how far."""
    import matplotlib.pyplot as plt

    robots = [r for r in robots if r in truth] or robots
    fig, axes = plt.subplots(len(robots), 1, figsize=(10, 1.4 + 2.1 * len(robots)), sharex=True, squeeze=False)
    banded = _bound_method(results)
    n = len(results)
    for ax, robot in zip(axes[:, 0], robots):
        errors: dict[str, np.ndarray] = {}
        curves: list[tuple[int, np.ndarray]] = []
        bound_line = None
        for k, result in enumerate(results):
            est = result.trajectories.get(robot)
            if est is None or robot not in truth or len(est) == 0:
                continue
            stamps, err = error_series(est, truth[robot], MAX_TRUTH_GAP_S)
            errors[result.name] = err
            curves.append((k, _broken_line(stamps, np.column_stack([(stamps - t0_ns) / 1e9, err]),
                                           _estimate_gap_ns(stamps))))
            bound = position_sigma_bound(est) if k == banded else None
            if bound is not None:
                bound_line = _broken_line(est.stamps_ns, np.column_stack([(est.stamps_ns - t0_ns) / 1e9, bound]),
                                          _estimate_gap_ns(est.stamps_ns))
        top, _ = error_axis_top(errors)
        above = []
        for k, line in curves:
            ax.plot(line[:, 0], line[:, 1], color=_colour(k), lw=_layer_width(k, n),
                    alpha=_layer_alpha(k, n))
            peak = _peak_above(line[:, 1], top)
            if peak is not None:
                above.append(f"{results[k].name} (up to {peak:.2f} m)")
        if bound_line is not None:
            ax.plot(bound_line[:, 0], bound_line[:, 1], ":", color=_colour(banded), lw=1.4)
            peak = _peak_above(bound_line[:, 1], top)
            if peak is not None:
                share = float(np.mean(bound_line[np.isfinite(bound_line[:, 1]), 1] > top))
                above.append(f"{results[banded].name}'s 3-sigma bound ({share:.0%} of the time, up to {peak:.2f} m)")
        if above:  # above the panel, not in it: a box inside would hide the curves under it
            ax.set_title("above the axis: " + ", ".join(above), loc="left", fontsize="small", pad=3)
        ax.set_ylim(0, top)
        ax.set_ylabel(f"{robot}\nerror [m]")
        ax.grid(True, alpha=0.3)
    handles = [plt.Line2D([], [], color=_colour(k), lw=_layer_width(k, n), alpha=_layer_alpha(k, n), label=r.name)
               for k, r in enumerate(results)]
    if banded is not None:
        handles.append(plt.Line2D([], [], color=_colour(banded), ls=":", lw=1.4,
                                  label=f"{results[banded].name} 3-sigma bound (worst axis)"))
    height_in = fig.get_figheight()
    axes[-1, 0].set_xlabel("time [s]")
    fig.tight_layout(rect=(0, 0, 1, 1 - 0.75 / height_in))
    fig.suptitle(f"{run_title(report)}: position error |p_est - p_true| (reference frame, no alignment)",
                 y=1 - 0.08 / height_in, va="top")
    fig.legend(handles=handles, loc="upper center", bbox_to_anchor=(0.5, 1 - 0.38 / height_in),
               ncol=min(len(handles), 6), frameon=False, fontsize="small")
    fig.savefig(path, dpi=100)
    plt.close(fig)


def _peak_above(values: np.ndarray, top: float | None) -> float | None:
    """The largest finite value when some exceed `top`, else None."""
    finite = values[np.isfinite(values)]
    if top is None or not len(finite) or finite.max() <= top:
        return None
    return float(finite.max())


def plot_report(out: Path, results: list[MethodResult], truth: dict[str, Trajectory], robots: list[str],
                report: dict, landmarks: dict[str, tuple[float, float]] | None = None) -> None:
    """trajectories.png, robot_trajectories.png and errors.png of a report into `out` (times in
    errors.png from the earliest estimate)."""
    import matplotlib

    matplotlib.use("Agg")
    starts = [int(t.stamps_ns.min()) for r in results for t in r.trajectories.values() if len(t)]
    t0_ns = min(starts, default=0)
    _plot_trajectories(out / "trajectories.png", results, truth, robots, report, landmarks)
    _plot_robot_trajectories(out / "robot_trajectories.png", results, truth, robots, report)
    _plot_errors(out / "errors.png", results, truth, robots, t0_ns, report)
