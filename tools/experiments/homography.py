"""The seed-002 studies (coordinated localization by planar homography vs the leap-frog bearing-only
EKF) on simulated data with ground truth, as one run (`run_homography`; `fleetloc report homography`
formats and writes its result). The studies themselves are in homography_studies.
"""

from __future__ import annotations

import time
from dataclasses import dataclass


PAPER = {
    "single_step": "mean error <= 1 cm at 60-80 cm baselines except (80, 0) and (80, 10); higher at 100-120 cm "
                   "and small angles (Fig. 9)",
    "trajectory_study": "boundary < uniform, random (Fig. 3)",
    "hallway_proposed_error_rate_pct": [0.20, 0.37], "hallway_leapfrog_error_rate_pct": 5.6,
    "sync": "error < 1 cm up to 0.05 s sync error, growing beyond",
}
NOISE = ("1 px Gaussian pixel noise on every marker/LED detection (both methods' cameras), 3% false blobs "
         "per frame, clocks synchronised unless swept; robot model: go-forward bias +0.8 cm per motion "
         "(calibrated in the odometry), along-track sigma 0.3 cm + 1%, lateral 0.2 cm, heading 0.3 deg per "
         "forward motion; turns: 1% bias (calibrated), 0.3 deg sigma (growing below 2 deg/s), 0.1 cm position; "
         "a standing robot reports zero motion with 3e-5 m, rad per sqrt(s) (it does not move)")

@dataclass(frozen=True)
class HomographySettings:
    """How much of each study to run (the command's options): runs per single-step case and sync
    value, per trajectory kind, hallway runs, the hallway again with uncalibrated odometry, trials of
    the leap-frog EKF in its own formation, rendered frames per camera for the MSER check (0: none)."""

    seed: int = 0
    runs: int = 100
    trajectory_runs: int = 500
    hallway_runs: int = 5
    uncalibrated: bool = True
    leapfrog_trials: int = 20
    render_frames: int = 40


@dataclass(frozen=True)
class HomographyStudy:
    """`report`: every study's numbers, the settings and wall times (what report.json holds);
    `runs`: the hallway runs themselves (their truth is plotted)."""

    report: dict
    runs: list


def run_homography(settings: HomographySettings, progress=None) -> HomographyStudy:
    """Every study of the report at `settings` (`progress`: a tools.progress bar factory or None);
    each study's wall time in report["wall_s"]."""
    from fleetloc.tools.experiments import homography_studies as studies

    t0 = time.time()
    walls = {}
    report: dict = {"seed": settings.seed, "noise": NOISE, "paper": PAPER}
    t = time.time()
    detail = studies.trajectory_study(settings.trajectory_runs, settings.seed, progress=progress)
    report["trajectory_study"] = {k: detail[k]["mean_err_cm"] for k in ("boundary", "uniform", "random")}
    report["trajectory_study_detail"] = detail
    walls["trajectory_study"] = time.time() - t
    t = time.time()
    report["single_step"] = studies.single_step(settings.runs, settings.seed, progress=progress)
    walls["single_step"] = time.time() - t
    t = time.time()
    report["sync_sweep"] = studies.sync_sweep(settings.runs, settings.seed, progress=progress)
    walls["sync_sweep"] = time.time() - t
    t = time.time()
    if settings.render_frames > 0:
        report["rendered_mser"] = studies.rendered_check(settings.render_frames, settings.seed)
    walls["rendered_mser"] = time.time() - t
    t = time.time()
    tuning = studies.tune_scales(settings.seed, progress=progress)
    hall, runs = studies.hallway(settings.hallway_runs, settings.seed, scales=tuning["chosen"], progress=progress)
    hall["tuning"] = tuning
    report["hallway"] = hall
    walls["hallway"] = time.time() - t
    t = time.time()
    if settings.uncalibrated:
        report["hallway_uncalibrated_odometry"] = _uncalibrated_hallway(settings, progress)
        walls["hallway_uncalibrated_odometry"] = time.time() - t
    t = time.time()
    report["leapfrog_native"] = studies.leapfrog_native(settings.leapfrog_trials, settings.seed,
                                                        scale=tuning["chosen"]["leapfrog"], progress=progress)
    walls["leapfrog_native"] = time.time() - t
    report["settings"] = {"single_step_runs_per_case": settings.runs, "trajectory_runs": settings.trajectory_runs,
                          "sync_runs": settings.runs, "hallway_runs": settings.hallway_runs,
                          "render_frames": settings.render_frames, "leapfrog_trials": settings.leapfrog_trials}
    report["wall_s"] = {**walls, "total": time.time() - t0}
    return HomographyStudy(report, runs)


def _uncalibrated_hallway(settings: HomographySettings, progress) -> dict:
    """The same hallway runs (same seeds) with odometry that reports the bare command, the paper's
    go-forward and turn biases left in its noise (homography_motion, calibrated=False), for every
    method; bearing scales tuned again on tuning runs with that odometry."""
    from fleetloc.tools.experiments import homography_studies as studies
    from fleetloc.datasets.scenarios.homography_motion import MotionNoise

    noise = MotionNoise(calibrated=False)
    tuning = studies.tune_scales(settings.seed, progress=progress, noise=noise)
    hall, _ = studies.hallway(settings.hallway_runs, settings.seed, scales=tuning["chosen"], progress=progress, noise=noise)
    hall["tuning"] = tuning
    return hall
