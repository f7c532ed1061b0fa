"""The seed-001 experiments (model-based stereo localization of small robots) in simulation, as one
run (`run_stereo`; `fleetloc report stereo` formats and writes its result). The experiments
themselves are in stereo_experiments.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass

#: the paper's numbers next to which the report sets ours
PAPER = {"recognition_rate": 0.97, "single_shot_mean_err_pct": 4.4, "single_shot_std_err_pct": 3.4,
         "table1_vision_vs_encoder_err_pct": [6.6, 5.7, 6.1, 4.5, 4.9],
         "table1_vision_vs_encoder_std_pct": [5.2, 5.6, 5.9, 6.0, 5.0]}


def sensitivity(runner, seed: int, factors=(3.0, 10.0)) -> list[dict]:
    """Single-shot E_i at the 50 positions (one frame each) with pixel noise and calibration-error
    sigmas multiplied by each factor (same model): how the error scales with the noise level."""
    from dataclasses import replace

    from fleetloc.tools.experiments.stereo_experiments import Runner

    out = []
    for f in factors:
        n = runner.noise
        noise = replace(n, pixel_sigma=n.pixel_sigma * f, baseline_err_sigma=n.baseline_err_sigma * f,
                        focal_err_sigma=n.focal_err_sigma * f, tilt_err_sigma_deg=n.tilt_err_sigma_deg * f)
        r = Runner(seed, runner.head, noise, replace(runner.config, frames_per_position=1), runner.progress)
        r.model = runner.model
        p = r.positions()
        out.append({"factor": f, "pixel_sigma": noise.pixel_sigma, "calibration_error_drawn": r.calib_error,
                    "single_shot_mean_err_pct": p["single_shot_mean_err_pct"],
                    "single_shot_std_err_pct": p["single_shot_std_err_pct"], "localized": p["localized"],
                    "fused_mean_err_pct": p["fused_mean_err_pct"], "refused_pairs": r.refused_pairs})
    return out


@dataclass(frozen=True)
class StereoStudy:
    """`report`: every experiment's numbers and settings (what report.json holds); `model`: the
    learnt robot model and `provenance` what it was learnt from; `runs`: the rectangular runs with
    their trajectories; `frames`: the three-robot frames (result, truth, image); `runner`: the
    experiments' runner (its stereo head and the calibration error it drew)."""

    report: dict
    model: object
    provenance: dict
    runs: list
    frames: list
    runner: object


def run_stereo(seed: int = 0, quick: bool = False, progress: bool = True, with_sensitivity: bool = False) -> StereoStudy:
    """Every experiment at `seed` (`quick`: a small version of each, for a smoke test); with
    `with_sensitivity` also the single shots at x3 and x10 the noise. Progress bars on stderr if `progress`."""
    from fleetloc.tools.experiments.stereo_experiments import ExperimentConfig, Runner
    from fleetloc.tools.progress import progress_bar

    cfg = ExperimentConfig()
    if quick:
        cfg = ExperimentConfig(sweep_poses=1, clutter_scenes=4, frames_per_position=1, runs=1, three_robot_frames=8)
    runner = Runner(seed, config=cfg, progress=progress_bar(progress, unit="case"))
    t0 = time.perf_counter()
    model = runner.learn()
    prov = {"seed": seed, "head": asdict(runner.head), "noise": asdict(runner.noise), "n_images": cfg.n_learning}
    sweep = runner.sweep()
    clutter = runner.clutter()
    positions = runner.positions()
    noise_free = runner.positions(noisy=False)
    runs = runner.runs()
    three = runner.three_robots()
    frames = three.pop("_frames")
    sens = sensitivity(runner, seed) if with_sensitivity else []
    report = {
        "recognition_rate": sweep["recognition_rate"],
        "false_detections_per_image": clutter["false_detections_per_image"],
        "single_shot_mean_err_pct": positions["single_shot_mean_err_pct"],
        "single_shot_std_err_pct": positions["single_shot_std_err_pct"],
        "fused_mean_err_pct": positions["fused_mean_err_pct"],
        "trajectory_runs": [{k: v for k, v in r.items() if k != "trajectory"} for r in runs],
        "paper": PAPER,
        "seed": seed, "quick": quick, "wall_s": time.perf_counter() - t0,
        "noise": asdict(runner.noise), "calibration_error_drawn": runner.calib_error, "head": asdict(runner.head),
        "model": {"n_images": model.n_images, "k": model.hue_space.k, "hue_mean": model.hue_mean,
                  "hue_std": model.hue_std, "sat_mean": model.sat_mean, "sat_std": model.sat_std,
                  "t_sdf": model.t_sdf, "t_hue": model.t_hue, "t_satur": model.t_satur},
        "localization_config": asdict(runner.loc_config),
        "disparity_method": "silhouette edges per row, robust quadratic fit d(u, v) (factors.stereo.localization)",
        "sweep": sweep, "clutter": clutter, "positions": positions,
        "positions_noise_free": {k: v for k, v in noise_free.items() if k not in ("positions",)},
        "three_robots": three, "noise_sensitivity": sens, "refused_pairs": runner.refused_pairs,
    }
    return StereoStudy(report, model, prov, runs, frames, runner)
