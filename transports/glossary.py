"""The glossary of fleetloc's reports: what ATE, pairwise error, NEES, coverage, ... mean.

One source for docs/glossary.md (`python -m fleetloc.transports.glossary > docs/glossary.md`; a test
keeps the two equal) and for the glossary every report.html embeds (transports.report_html), so the
page a user reads beside a report says exactly what the docs say. A report adds the NEES band for
its own number of evaluated points (`nees_band`), which the docs cannot know.
"""

from __future__ import annotations

import sys

from fleetloc.estimator.metrics import HEADING_BIAS_WINDOW_S

#: (term, definition) in reading order; definitions are Markdown in the subset report_html converts
TERMS: tuple[tuple[str, str], ...] = (
    ("reference frame",
     "The frame every estimate and error is expressed in: the reference robot's odometry frame when one "
     "robot's start pose is given (`relative` mode), or the landmarks' frame when the landmark map is given "
     "(`landmarks` mode). Errors are computed in it without any alignment to the truth."),
    ("ATE (absolute trajectory error)",
     "RMSE of the position error, sqrt(mean |p_est - p_true|^2) [m], over every robot and evaluated stamp, "
     "without aligning the estimate to the truth first. It includes any rotation or shift of the whole "
     "team's estimate."),
    ("heading RMSE",
     "RMSE of the heading error wrap(theta_est - theta_true) [deg] over the same points as the ATE."),
    ("team heading bias",
     "The mean signed heading error over all robots [deg]: a rotation of the whole team's estimate, which "
     "robot-to-robot measurements cannot observe. Shown as `overall (min..max)`: the overall mean, then "
     f"the smallest and largest mean over consecutive {HEADING_BIAS_WINDOW_S:g} s windows of the run."),
    ("pairwise error",
     "RMSE [m] over every ordered pair of robots (i, j) and shared stamp of the error of robot j's position "
     "as seen from robot i (rotated into i's heading): |R_i^T (p_j - p_i)_est - R_i^T (p_j - p_i)_true|. "
     "It is what relative localization is for, and it does not see a common rotation or shift of the team."),
    ("NEES (normalised estimation error squared)",
     "How well a method's reported covariance matches its actual errors: the mean of e^T P^-1 e / 3 over "
     "evaluated stamps, e = Log(T_est^-1 T_true) the 3-DOF pose error and P the method's covariance. The "
     "ideal value is 1: below 1 the method is overcautious (its covariance too large), above 1 "
     "overconfident. For N independent points the mean lies, for a consistent method, in the 95% band "
     "chi2_0.025(3N) / 3N .. chi2_0.975(3N) / 3N (for one point 0.07..3.12, for 1000 points 0.95..1.05). "
     "Errors at consecutive stamps are correlated, so over a run the spread is wider than that band: the "
     "reports give each method's band for its run, (lo-hi) beside its NEES, with N the effective number of "
     "independent samples: each robot's samples over the autocorrelation time of its NEES series "
     "(estimator/nees.py). 10 or more is badly overconfident."),
    ("coverage",
     "The fraction of (robot, stamp) points with truth at which the method had an estimate linked to the "
     "reference frame. A robot that has not joined yet lowers coverage instead of being scored; the error "
     "figures are over the covered points only."),
    ("wall time and real-time factor",
     "Wall time [s] is what the method took on this machine. The real-time factor is the data's duration "
     "over the wall time: 48 means the method ran 48 times faster than the robots produced data (the "
     "console's `x RT`); below 1 it could not keep up live."),
    ("islands and links",
     "Every robot whose start is not given begins in its own island: its own odometry frame, unrelated to "
     "the reference frame. The first measurements that tie it to a robot already in the reference frame "
     "(one relative pose, or an alignment of several range-bearings, relative positions or ranges) link it: "
     "its island is merged into the shared graph. `linked at` is the data time that happened."),
    ("ref_T_odom",
     "A robot's odometry frame expressed in the reference frame (x [m], y [m], theta [deg]): where the robot "
     "started, as the graph estimates it, with the graph's 1-sigma. `a_T_b` maps b-coordinates into a."),
    ("3-sigma bound",
     "In the error plots: 3 sqrt(largest eigenvalue of the position covariance) [m], the radius a "
     "consistent estimate's position error stays within about 99% of the time."),
    ("methods",
     "`isam2`: the shared pose graph solved incrementally online, given one robot's start (or the landmark "
     "map). `batch`: the same graph re-solved at once at the end (Levenberg-Marquardt), the best the graph "
     "can do with hindsight. `isam2_known_starts`: isam2 given every robot's true start. `ekf`: the "
     "cooperative EKF on world-frame errors (the invariant EKF), given every robot's true start; the "
     "ratios are to it. `ekf_body`: the classic body-frame EKF, given them too. `deadreckoning`: odometry "
     "alone from the true starts, the floor every method must beat."),
    ("outliers (misassociations)",
     "`--inject-outliers F` replaces a fraction F of the inter-robot and landmark measurements by ones "
     "attributed to the wrong robot or landmark; `ATE growth` is the ATE with them over the clean run's, "
     "minus one."),
)


def nees_band(points: int, dof: int = 3, level: float = 0.95) -> tuple[float, float]:
    """The central `level` interval of the mean NEES per DOF of `points` independent points of a
    consistent estimator (estimator.nees.chi2_band)."""
    from fleetloc.estimator.nees import chi2_band

    return chi2_band(points, dof, level)


def nees_cell(m: dict) -> str:
    """A method's NEES with its 95% band for the run (evaluate's nees_band_95): "1.34 (0.85-1.21)";
    "-" without a NEES."""
    nees, band = m.get("nees"), m.get("nees_band_95")
    if nees is None:
        return "-"
    return f"{nees:.2f}" + (f" ({band[0]:.2f}-{band[1]:.2f})" if band else "")


def glossary_markdown(nees_points: int | None = None, heading: str = "# Glossary") -> str:
    """The glossary as Markdown: a heading, then one bold term and its definition per paragraph.
    `nees_points`: the report's number of evaluated points, whose NEES band is added."""
    lines = [heading, "",
             "What the numbers in fleetloc's reports (report.md, report.html, summary.md) and its console "
             "tables mean.", ""]
    for term, text in TERMS:
        if nees_points and term.startswith("NEES"):
            lo, hi = nees_band(nees_points)
            text += (f" In this report: N = {nees_points} points, band {lo:.2f}..{hi:.2f} if they were "
                     "independent.")
        lines += [f"**{term}**: {text}", ""]
    return "\n".join(lines)


if __name__ == "__main__":
    sys.stdout.write(glossary_markdown())
