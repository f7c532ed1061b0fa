"""report.md of a replay or comparison (`render_markdown`), from the report dict transports.report
builds: what was run, the comparison tables each with its columns explained under it, the links to
the reference frame, the plots, then an appendix of the methods' internal counters and the data's
statistics (folded away in report.html: transports.report_html folds "Appendix" sections).

Only presentation: every number is the report.json's, formatted.
"""

from __future__ import annotations

import json
import math
from typing import Any

from fleetloc.estimator.metrics import HEADING_BIAS_WINDOW_S
from fleetloc.transports.glossary import nees_cell

#: Reference method for the ratio table.
REFERENCE_METHOD = "ekf"
#: the column of heading_bias_cell
HEADING_BIAS_HEADER = "team heading bias [deg]"
#: what heading_bias_cell shows, for the text under a table with that column
HEADING_BIAS_EXPLAINED = (f"`{HEADING_BIAS_HEADER}`: the mean signed heading error over all robots, a rotation "
                          "of the whole team's estimate that robot-to-robot measurements cannot observe (the "
                          "pairwise error does not see it); in brackets the smallest and largest mean over "
                          f"{HEADING_BIAS_WINDOW_S:g} s windows")
#: an `extra` entry nested deeper than a mapping of values is data statistics: it goes to the appendix
_NESTED = (dict, list)


def fmt_cell(value: Any, digits: int = 3) -> str:
    """A table cell: numbers with `digits` decimals, None/NaN as an em dash."""
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "—"
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        return f"{value:.{digits}f}"
    return str(value)


def md_table(header: list[str], rows: list[list[str]]) -> list[str]:
    """Markdown table lines."""
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    return lines + ["| " + " | ".join(row) + " |" for row in rows]


def _columns(*explained: str) -> list[str]:
    """The lines under a table saying what its columns are, one bullet each."""
    return ["", "Columns:", "", *(f"- {text}." for text in explained)]


def _percent(fraction: Any) -> str:
    """A fraction as a percentage cell, a dash when missing."""
    return "—" if fraction is None else f"{100.0 * fraction:.1f} %"


def _ratio(value: Any, ref: Any) -> str:
    """value / ref with 2 decimals, a dash when either is missing or ref is 0."""
    if value is None or ref is None or ref == 0:
        return "—"
    return f"{value / ref:.2f}"


def _render_mapping(data: Any, indent: int = 0) -> list[str]:
    """Nested dicts as indented bullet lists; lists of scalars inline; anything else as JSON."""
    pad = "  " * indent
    if not isinstance(data, dict):
        return [f"{pad}- {json.dumps(data)}"]
    lines: list[str] = []
    for key, val in data.items():
        if isinstance(val, dict) and val:
            lines.append(f"{pad}- **{key}**:")
            lines.extend(_render_mapping(val, indent + 1))
        elif isinstance(val, (dict, list, tuple)):
            lines.append(f"{pad}- **{key}**: `{json.dumps(val)}`")
        else:
            lines.append(f"{pad}- **{key}**: {fmt_cell(val, 4) if val is None or isinstance(val, float) else val}")
    return lines


def heading_bias_cell(m: dict) -> str:
    """The team's mean heading error and its range over HEADING_BIAS_WINDOW_S windows
    (estimator.metrics), e.g. "+2.9 (-0.9..+7.1)"."""
    b, r = m.get("heading_bias_deg"), m.get("heading_bias_range_deg")
    if b is None:
        return "-"
    return f"{b:+.1f}" + (f" ({r[0]:+.1f}..{r[1]:+.1f})" if r else "")


#: the counters of the methods' info (SharedGraph.stats, the EKF baselines' stats, the batch solve,
#: the server log's replay), for the report's reader
COUNTERS = {
    "updates": "iSAM2 updates (one per evaluation stamp with new factors)",
    "segment_split": "odometry segments split by a new node at a measurement's exact stamp",
    "segment_reintegrated": "segments integrated again because late odometry arrived inside them",
    "no_odometry_at_stamp": "measurements before their robot's first odometry (no pose to attach them to): dropped",
    "odometry_before_first_node": "odometry before the robot's first node: not needed, dropped",
    "keyframes_skipped_in_gaps": "keyframe nodes not created inside odometry gaps",
    "odometry_timeout": "measurements dropped after waiting max_wait_s for odometry that never came",
    "islands_merged": "robots whose own frame was aligned and merged into the reference frame",
    "island_merge_priors": "bounded mode: merged islands given a loose prior from their alignment (gauge)",
    "landmark_copies": "measurements of a surveyed landmark, each to its own copy of it (GraphConfig)",
    "factor_KIND": "measurement factors added, per observation kind",
    "gate_verified": "measurements that passed a tight innovation gate (added without a robust kernel)",
    "gated": "measurements refused by the innovation gate (chi-square test)",
    "gate_lockout_release": "measurements taken anyway after gate_lockout refusals in a row of one observer",
    "duplicate": "observations seen before (same robot, boot_id and seq): ignored",
    "too_late": "observations older than the late window: ignored",
    "unknown_landmark": "measurements of a landmark with no known position: ignored",
    "odometry": "odometry intervals integrated",
    "odometry_stale": "odometry intervals already covered by earlier ones: ignored",
    "applied": "measurements applied as EKF updates",
    "skipped": "measurements skipped for a degenerate geometry or a non-finite innovation",
    "ignored_robot": "observations of a robot the filter does not hold",
    "ignored_kind": "observations of a kind the method does not use",
    "late": "measurements later than max_wait_s: applied at the robot's current state",
    "forced": "measurements applied before all their odometry had arrived (after max_wait_s)",
    "gaps": "breaks in a robot's odometry longer than gap_still_s (unknown motion bridged by a random walk)",
    "overlaps_refused": "odometry intervals overlapping one already integrated: refused",
    "initial_error": "the batch graph's error (0.5 x sum of squared whitened residuals) at its initial guess",
    "final_error": "the batch graph's error at its solution",
    "iterations": "Levenberg-Marquardt iterations",
    "solve_s": "seconds the batch solve took",
    "marginal_failures": "stamps whose covariance could not be computed (left out of NEES)",
    "marginal_degenerate_factors_left_out": "factors left out of the covariances for a degenerate geometry",
    "torn_tail": "log files whose last record was cut (a killed writer): the rest was replayed",
    "seq_missing": "per robot, messages whose seq never reached the log",
    "refused_on_replay": "logged observations the replay refused",
    "quarantined": "observations the server quarantined after a failed update (left out)",
}


def _links_section(methods: dict[str, dict]) -> list[str]:
    """The graph methods' links to the reference frame (estimator.links), one row per method and robot."""
    rows = []
    for name, m in methods.items():
        for robot, link in (m.get("links") or {}).items():  # score_links: in the order they joined
            x, y, th = link["ref_T_odom"]
            sigma = link.get("sigma")
            rows.append([name, robot, fmt_cell(link.get("linked_at_s"), 1), link.get("by") or "-",
                         f"{x:.3f}, {y:.3f}, {math.degrees(th):.2f}",
                         "-" if sigma is None else f"{sigma[0]:.3f}, {sigma[1]:.3f}, {math.degrees(sigma[2]):.2f}",
                         fmt_cell(link.get("error_m")), fmt_cell(link.get("error_deg"), 2), fmt_cell(link.get("nees"), 2)])
    if not rows:
        return []
    return ["", "## Links to the reference frame", "",
            "When and how each robot joined the reference frame, in the order they joined, and where the graph "
            "put its odometry frame.", "",
            *md_table(["method", "robot", "linked at [s]", "by", "ref_T_odom x, y [m], theta [deg]",
                       "1-sigma x, y [m], theta [deg]", "error [m]", "error [deg]", "NEES"], rows),
            *_columns("`linked at [s]`: the data time, from the start, its link completed (a given start's: its "
                      "first node)",
                      "`by`: `start given` (the reference robot's, or every robot's for isam2_known_starts), "
                      "`relative pose` (one measurement of its whole pose), `point alignment` (several "
                      "range-bearings or relative positions, estimator/bootstrap.py) or `range alignment` (ranges "
                      "alone, estimator/range_bootstrap.py)",
                      "`ref_T_odom`: the robot's odometry frame in the reference frame (its pose at its first "
                      "node) as the graph had it at the end of the run, or in bounded mode when that node left "
                      "the window; `1-sigma`: the graph's standard deviations of it",
                      "`error [m]`, `error [deg]`: ref_T_odom against truth (a given start moves too, as the data "
                      "pull it)",
                      "`NEES`: that error against the 1-sigma, per degree of freedom (1 is ideal; one draw per "
                      "robot, so a rough check)")]


def _keys(mapping: Any) -> set[str]:
    """Every key of a nested mapping."""
    if not isinstance(mapping, dict):
        return set()
    return set(mapping) | {k for v in mapping.values() for k in _keys(v)}


def _is_flat(value: Any) -> bool:
    """A value the set-up section shows inline: a scalar, or a mapping of scalars."""
    if isinstance(value, dict):
        return not any(isinstance(v, _NESTED) and v for v in value.values())
    return not isinstance(value, _NESTED) or not value


def _inline(value: Any) -> str:
    """A set-up value on one line: a mapping as `k: v; k: v`, an empty one as "none"."""
    if isinstance(value, dict):
        return "; ".join(f"{k}: {_inline(v)}" for k, v in value.items()) or "none"
    if isinstance(value, list):
        return ", ".join(map(str, value)) or "none"
    return fmt_cell(value, 4) if value is None or isinstance(value, float) else str(value)


def _comparison(methods: dict[str, dict]) -> list[str]:
    """The comparison table and its columns."""
    rows = [[name, fmt_cell(m.get("ate_rmse_m")), fmt_cell(m.get("heading_rmse_deg"), 2), heading_bias_cell(m),
             fmt_cell(m.get("pairwise_rmse_m")), nees_cell(m), _percent(m.get("coverage")),
             fmt_cell(m.get("wall_s"), 2), fmt_cell(m.get("realtime_factor"), 1)]
            for name, m in methods.items()]
    band = ("; in brackets its 95% band for this run: where a consistent method's NEES falls, for the run's "
            "effective number of independent samples (each robot's samples over the autocorrelation time of its "
            "NEES series, estimator/nees.py)")
    return ["## Comparison", "",
            *md_table(["method", "ATE RMSE [m]", "heading RMSE [deg]", HEADING_BIAS_HEADER, "pairwise RMSE [m]", "NEES",
                       "coverage", "wall [s]", "realtime factor"], rows),
            *_columns("`ATE RMSE [m]`: root mean square of the position error over every robot and evaluated stamp",
                      "`heading RMSE [deg]`: the same of the heading error",
                      HEADING_BIAS_EXPLAINED,
                      "`pairwise RMSE [m]`: the error of each robot's position as seen from each other robot (in "
                      "that robot's heading): what relative localization is for",
                      "`NEES`: the errors measured against the method's own covariance, per degree of freedom: 1 "
                      f"is ideal, above 1 overconfident, below overcautious{band}",
                      "`coverage`: the share of (robot, stamp) points with truth at which the method had an estimate "
                      "in the reference frame (a robot not yet linked is not scored); the errors are over these",
                      "`wall [s]`: the method's compute time on this machine; `realtime factor`: the data's "
                      "duration over it (48: 48 times faster than the robots produced the data)")]


def _appendix(methods: dict[str, dict], extra: dict) -> list[str]:
    """The methods' internal counters (the log's once) and the data's statistics, with what each counter counts."""
    infos = {name: m["info"] for name, m in methods.items() if m.get("info")}
    log = extra.get("log") if isinstance(extra.get("log"), dict) else None
    if log:  # a server log's replay: its isam2 info repeats the log's counters, shown once below
        infos = {name: ({k: v for k, v in info.items() if k not in log} | {"log": "the log's counters, below"}
                        if all(info.get(k) == v for k, v in log.items()) else info)
                 for name, info in infos.items()}
    data = {k: v for k, v in extra.items() if not _is_flat(v)}
    if not infos and not data:
        return []
    lines = ["", "## Appendix: counters and data", "",
             "What each method counted while it ran and what the data held: for checking a run, not for "
             "comparing methods."]
    if infos:
        lines += ["", "### Method counters", "", *_render_mapping(infos)]
    if data:
        lines += ["", "### Data and log", "", *_render_mapping(data)]
    used = sorted(k for k in COUNTERS if any(k in _keys(i) for i in [*infos.values(), data]))
    used += sorted({k for i in infos.values() for k in _keys(i) if k.startswith("factor_")})[:1]
    if used:
        lines += ["", "What the counters count:", ""]
        lines += [f"- `{k}`: {COUNTERS.get(k, COUNTERS['factor_KIND'])}" for k in used]
    return lines


def render_markdown(report: dict) -> str:
    """The human-readable report of a (JSON-ready) report dict: set-up, comparison (each NEES with
    its band for the run, evaluate's nees_band_95), ratios to REFERENCE_METHOD, per-robot ATE,
    links, plots, appendix."""
    methods: dict[str, dict] = report["methods"]
    extra = report.get("extra") or {}
    lines = [f"# fleetloc report: {report['source']}", "",
             f"Mode `{report['mode']}`, {fmt_cell(report['duration_s'], 1)} s of data, robots "
             f"{', '.join(report['robots'])}. Every error is in the reference frame, without aligning the estimate "
             "to the truth; report.html beside this file has the glossary of the terms.", ""]
    setup = {k: v for k, v in extra.items() if _is_flat(v)}
    if setup:
        lines += ["Set-up:", "", *(f"- `{k}`: {_inline(v)}" for k, v in setup.items()), ""]
    lines += _comparison(methods)
    ref = methods.get(REFERENCE_METHOD)
    if ref is not None:
        lines += ["", f"## Relative to `{REFERENCE_METHOD}` (ratio < 1 is better)", ""]
        lines += md_table(["method", f"ATE / {REFERENCE_METHOD}", f"pairwise / {REFERENCE_METHOD}"],
                          [[name, _ratio(m.get("ate_rmse_m"), ref.get("ate_rmse_m")),
                            _ratio(m.get("pairwise_rmse_m"), ref.get("pairwise_rmse_m"))]
                           for name, m in methods.items()])
        lines += _columns(f"`ATE / {REFERENCE_METHOD}`, `pairwise / {REFERENCE_METHOD}`: the method's ATE and pairwise "
                          f"RMSE over {REFERENCE_METHOD}'s (the cooperative EKF, given every robot's true start)")
    lines += ["", "## Per-robot ATE RMSE [m]", ""]
    per_rows = []
    for robot in report["robots"]:
        cells = [robot]
        for m in methods.values():
            pr = m.get("per_robot", {}).get(robot, {})
            cells.append(f"{fmt_cell(pr.get('ate_rmse_m'))} ({pr.get('n', 0)})")
        per_rows.append(cells)
    lines += md_table(["robot", *methods], per_rows)
    lines += _columns("one per method: the robot's ATE RMSE [m], and in brackets the number of stamps it was scored "
                      "at (fewer than the others: it joined the reference frame later, or its truth has gaps)")
    lines += _links_section(methods)
    lines += ["", "## Plots", "", "![trajectories](trajectories.png)", "",
              "trajectories.png: each method's estimate of every robot (solid) over the truth (dashed), one "
              "colour per robot.", "",
              "![robot trajectories](robot_trajectories.png)", "",
              "robot_trajectories.png: each robot's truth and every estimate, one colour per method.", "",
              "![errors](errors.png)", "",
              "errors.png: each robot's position error over time, one colour per method, with the graph's "
              "3-sigma bound dotted.", "",
              "TUM files for `evo` are in [tum/](tum/)."]
    lines += _appendix(methods, extra)
    return "\n".join(lines) + "\n"
