"""`fleetloc report stereo`: the seed-001 experiments in simulation (fleetloc.tools.experiments.stereo_experiments).

    fleetloc report stereo --report DIR [--seed N] [--quick] [--sensitivity] [--no-progress] [--save-model STEM]

Writes DIR/report.json (recognition_rate, false_detections_per_image, single_shot_mean_err_pct,
single_shot_std_err_pct, fused_mean_err_pct, trajectory_runs[{vision_err_pct, fused_err_pct, ...}],
and the details), DIR/report.md and report.html (our numbers next to the paper's), the learnt model
(DIR/model.npz + .json) and plots: fig10_recognition.png, fig11_errors.png, fig12_trajectory.png,
fig9_three_robots.png.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from fleetloc.tools.commands import non_negative_int
from fleetloc.tools.experiments.stereo import PAPER


def run_report(out_dir: str | Path, seed: int = 0, quick: bool = False, progress: bool = True,
               save_model_stem: str | None = None, with_sensitivity: bool = False) -> dict:
    """Run the experiments (experiments.stereo.run_stereo) and write the model, report.json, the
    plots and report.md into `out_dir` (the model also to `save_model_stem`); the report."""
    from fleetloc.factors.stereo.model import save_model
    from fleetloc.tools.experiments.stereo import run_stereo
    from fleetloc.transports.report import jsonable
    from fleetloc.transports.report_html import write_pages

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    study = run_stereo(seed, quick=quick, progress=progress, with_sensitivity=with_sensitivity)
    save_model(study.model, out / "model", study.provenance)
    if save_model_stem:
        save_model(study.model, save_model_stem, study.provenance)
    report = study.report
    (out / "report.json").write_text(json.dumps(jsonable(report), indent=2))
    _plots(out, report["sweep"], report["positions"], study.runs, study.frames, study.runner)
    write_pages(out, render_markdown(report))
    return report


def _plots(out: Path, sweep: dict, positions: dict, runs: list[dict], frames: list, runner) -> None:
    import cv2
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.5))
    tilts = sorted({c["tilt_deg"] for c in sweep["cells"]})
    lights = sorted({c["light"] for c in sweep["cells"]})
    for k, tilt in enumerate(tilts):
        rates = [next(c["recognised"] / c["instances"] for c in sweep["cells"] if c["tilt_deg"] == tilt and c["light"] == li)
                 for li in lights]
        ax.bar(np.arange(len(lights)) + 0.25 * (k - 1), rates, 0.25, label=f"tilt {tilt:.0f} deg")
    ax.set_xticks(range(len(lights)), [f"L={li}" for li in lights])
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("recognised instances")
    _finish(plt, fig, ax, "Fig. 10: recognition over poses, tilt and lighting", out / "fig10_recognition.png")

    fig, ax = plt.subplots(figsize=(7, 3.5))
    idx = np.arange(1, len(positions["single_shot_err_pct"]) + 1)
    ax.plot(idx, positions["single_shot_err_pct"], "o-", ms=3, label="stereo, single shot")
    ax.plot(idx, positions["single_shot_sgbm_err_pct"], "x:", ms=3, label="stereo, SGBM disparity (ablation)")
    ax.plot(idx, positions["fused_err_pct"], "s-", ms=3, label="fused graph (stereo + odometry)")
    ax.axhline(4.4, color="grey", ls="--", lw=1, label="paper mean 4.4%")
    ax.set_xlabel("position i")
    ax.set_ylabel("E_i [%]")
    _finish(plt, fig, ax, "Fig. 11: relative position errors at the 50 known positions", out / "fig11_errors.png")

    tr = runs[0]["trajectory"]
    fig, ax = plt.subplots(figsize=(5, 5))
    for key, style in (("truth", "k-"), ("encoder", "r--"), ("vision", "b.")):
        xy = np.asarray(tr[key]).reshape(-1, 2)
        ax.plot(xy[:, 1], xy[:, 0], style, label=key, ms=4)
    fz = np.asarray(tr["fused"]).reshape(-1, 2)
    ax.plot(fz[:, 1], fz[:, 0], "g+", label="fused", ms=5)
    ax.set_xlabel("left [m]")
    ax.set_ylabel("forward [m]")
    ax.invert_xaxis()
    ax.set_aspect("equal")
    _finish(plt, fig, ax, "Fig. 12: rectangular path, run 1", out / "fig12_trajectory.png")

    if frames:
        res, _, image = frames[len(frames) // 2]
        img = cv2.cvtColor(image, cv2.COLOR_RGB2BGR)
        calib = runner.head.calibration(**runner.calib_error)
        for name, loc in res.named:
            uv, _ = calib.project(np.array([[*loc.xy_m, 0.0]]))
            cv2.circle(img, tuple(int(round(c)) for c in uv[0]), 4, (255, 255, 255), -1)
            a = np.linspace(0, 2 * np.pi, 60)
            ring = np.column_stack([loc.xy_m[0] + loc.radius_m * np.cos(a), loc.xy_m[1] + loc.radius_m * np.sin(a),
                                    np.zeros_like(a)])
            ring_uv, _ = calib.project(ring)  # the minimum enclosing circle on the floor (Fig. 8)
            cv2.polylines(img, [np.round(ring_uv).astype(np.int32).reshape(-1, 1, 2)], True, (255, 255, 0), 1)
            cv2.putText(img, name, (loc.left.x0, max(12, loc.left.y0 - 4)), cv2.FONT_HERSHEY_SIMPLEX, 0.6,
                        (255, 255, 255), 2)
        cv2.imwrite(str(out / "fig9_three_robots.png"), img)


def _finish(plt, fig, ax, title: str, path: Path) -> None:
    ax.legend(fontsize=8)
    ax.set_title(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _f(v, digits: int = 2) -> str:
    return "—" if v is None or (isinstance(v, float) and not np.isfinite(v)) else f"{v:.{digits}f}"


def render_markdown(r: dict) -> str:
    s, c, p, t = r["sweep"], r["clutter"], r["positions"], r["three_robots"]
    n = r["noise"]
    cal = r["calibration_error_drawn"]
    lines = [
        f"# Seed 001 — model-based stereo localization (simulation, seed {r['seed']}{', quick' if r['quick'] else ''})",
        "",
        "## Noise (the same for every method)",
        f"- pixel noise {n['pixel_sigma']} grey levels (Gaussian, per pixel and channel, both images)",
        f"- calibration error drawn for this seed: baseline {100 * cal['baseline_err']:+.2f}% "
        f"(sigma {100 * n['baseline_err_sigma']}%), focal {100 * cal['focal_err']:+.2f}% (sigma {100 * n['focal_err_sigma']}%), "
        f"tilt {np.degrees(cal['tilt_err_rad']):+.2f} deg (sigma {n['tilt_err_sigma_deg']} deg)",
        f"- disparity noise (measured, not injected): fitted minus true edge disparity "
        f"{_f(p['disparity_err_mean_px'])} +- {_f(p['disparity_err_std_px'])} px",
        f"- encoders: wheel scale error sigma {100 * n['wheel_scale_sigma']}% per run, white wheel-speed noise "
        f"{n['wheel_sigma']} m/s sqrt(s), wheel base {n['wheel_base_m']} m; actuation error {100 * n['actuation_sigma']}% "
        "of v and w per command segment",
        "",
        "## Results next to the paper",
        "| quantity | this simulation | paper |",
        "|---|---|---|",
        f"| recognition rate, sweep ({s['instances']} instances: tilts x light down to 0.2) | "
        f"{100 * s['recognition_rate']:.1f}% | 97% |",
        f"| recognition rate among clutter ({c['images']} images) | {100 * c['recognition_rate']:.1f}% | — |",
        f"| false detections per image, clutter (recognition stage) | {_f(c['false_detections_per_image'], 3)} "
        f"({c['false_detections']}, of them {c['false_detections_on_same_colour_objects']} on same-colour objects) | not stated |",
        f"| false localizations (after the 3D size check), {c['pairs']} pairs | {c['false_localizations']} | — |",
        f"| single-shot E_i over 50 positions, mean (std) | {_f(p['single_shot_mean_err_pct'])}% "
        f"({_f(p['single_shot_std_err_pct'])}%), {p['localized']}/50 localized | 4.4% (3.4%) |",
        f"| single-shot E_i with SGBM disparities (ablation) | {_f(p['single_shot_sgbm_mean_err_pct'])}% "
        f"({_f(p['single_shot_sgbm_std_err_pct'])}%), {p['sgbm_localized']} localized | — |",
        f"| same, noise-free images, no calibration error | {_f(r['positions_noise_free']['single_shot_mean_err_pct'])}% "
        f"({_f(r['positions_noise_free']['single_shot_std_err_pct'])}%) | — |",
        f"| fused graph (stereo + odometry, smoothed) E_i mean (std) | {_f(p['fused_mean_err_pct'])}% "
        f"({_f(p['fused_std_err_pct'])}%) | — (target <= 2%) |",
        f"| fused graph online (causal) E_i mean | {_f(p['fused_online_mean_err_pct'])}% ({p['fused_online_linked']} linked) | — |",
        f"| single-shot NEES (2 dof, ideal 2) | {_f(p['single_shot_nees_mean'])} | — |",
        f"| rectified pairs refused as not rectified (all experiments) | {r['refused_pairs']} | — |",
        "",
        "## Table 1: rectangular path, 5 runs (E_j %)",
        "| run | vision vs encoder (paper's eq. 7) | paper | vision vs truth | encoder vs truth | fused vs truth | fused online |",
        "|---|---|---|---|---|---|---|",
    ]
    for k, run in enumerate(r["trajectory_runs"]):
        pe = f"{PAPER['table1_vision_vs_encoder_err_pct'][k]} ({PAPER['table1_vision_vs_encoder_std_pct'][k]})" if k < 5 else "—"
        lines.append(f"| {run['run']} | {_f(run['vision_vs_encoder_err_pct'])} ({_f(run['vision_vs_encoder_std_pct'])}) | {pe} | "
                     f"{_f(run['vision_err_pct'])} | {_f(run['encoder_err_pct'])} | {_f(run['fused_err_pct'])} | "
                     f"{_f(run['fused_online_err_pct'])} |")
    if r.get("noise_sensitivity"):
        lines += ["", "## Noise sensitivity (single shot at the 50 positions, one frame each; pixel noise and "
                  "calibration-error sigmas x factor)", "| factor | pixel sigma | E_i mean (std) | localized | fused |",
                  "|---|---|---|---|---|"]
        lines += [f"| {x['factor']:g} | {x['pixel_sigma']:g} | {_f(x['single_shot_mean_err_pct'])}% "
                  f"({_f(x['single_shot_std_err_pct'])}%) | {x['localized']}/50 | {_f(x['fused_mean_err_pct'])}% |"
                  for x in r["noise_sensitivity"]]
    lines += [
        "",
        f"## Three robots at once (Fig. 9): {t['localized']}/{t['robot_frames']} robot-frames localized, names "
        f"{'kept' if t['names_consistent'] else 'NOT kept'} ({t['names']}), E_i mean {_f(t['mean_err_pct'])}%, "
        f"fused {_f(t['fused_mean_err_pct'])}%",
        "",
        "## Method notes",
        f"- disparity: {r['disparity_method']}; position = centre of cv2.minEnclosingCircle of the plane points",
        f"- model: {r['model']['n_images']} images, K = {r['model']['k']}; T_SDF {_f(r['model']['t_sdf'], 3)}, "
        f"T_hue {_f(r['model']['t_hue'], 3)}, T_satur {_f(r['model']['t_satur'], 3)} (1.5 x the largest "
        "leave-one-out nearest-neighbour distance of the learning set)",
        "- E = 100 |p_est - p_true| / |p_true|, positions in the supervisor frame (origin on the floor below the "
        "left camera)",
        "",
        "## Plots",
        "",
        "![recognition](fig10_recognition.png)",
        "",
        "fig10_recognition.png: the share of robot instances recognised, per lighting level, one bar per camera tilt.",
        "",
        "![errors](fig11_errors.png)",
        "",
        "fig11_errors.png: relative position error E_i at each of the 50 known positions: single-shot stereo, "
        "the SGBM-disparity ablation and the fused graph, against the paper's mean.",
        "",
        "![trajectory](fig12_trajectory.png)",
        "",
        "fig12_trajectory.png: run 1's rectangular path: truth, encoder odometry, single-shot vision and the fused graph.",
        "",
        "![three robots](fig9_three_robots.png)",
        "",
        "fig9_three_robots.png: one supervisor image with each recognised robot's name and its enclosing circle on "
        "the floor.",
    ]
    return "\n".join(lines) + "\n"


def run(args: argparse.Namespace) -> int:
    report = run_report(args.report, seed=args.seed, quick=args.quick, progress=not args.no_progress,
                        save_model_stem=args.save_model, with_sensitivity=args.sensitivity)
    print(Path(args.report, "report.md").read_text())
    return 0 if report else 1


def register(subparsers) -> None:
    """Add `stereo` to the `fleetloc report` subcommands."""
    p = subparsers.add_parser(
        "stereo", help="seed 001: model-based stereo localization of small robots (recognition sweep, 50 known "
                       "positions, 5 rectangular runs, three robots, clutter; stereo alone and fused with odometry)",
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--report", metavar="DIR", default="out/report-stereo", help="output folder (default %(default)s)")
    p.add_argument("--seed", type=non_negative_int, default=0,
                   help="seed of every noise draw (pixel, calibration, encoders; default 0)")
    p.add_argument("--quick", action="store_true", help="a small version of every experiment (for a smoke test)")
    p.add_argument("--save-model", metavar="STEM", help="also write the learnt model to STEM.npz / STEM.json")
    p.add_argument("--sensitivity", action="store_true",
                   help="also the single-shot error with pixel noise and calibration error x3 and x10")
    p.add_argument("--no-progress", action="store_true", help="no progress bars (default: shown on stderr)")
    p.set_defaults(func=run)


def main(argv: list[str] | None = None) -> int:
    from fleetloc.tools.commands import standalone

    return standalone(register, "fleetloc report", argv)


if __name__ == "__main__":
    sys.exit(main())
