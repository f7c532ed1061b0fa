"""`fleetloc report homography`: the seed-002 numbers (coordinated localization by planar homography vs
the leap-frog bearing-only EKF) on simulated data with ground truth: the command's parser, the
report's Markdown and plots (the runs are fleetloc.tools.experiments.homography).

    fleetloc report homography --report DIR [--seed N] [--runs N] [--hallway-runs N] [--no-progress]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from fleetloc.tools.commands import non_negative_int, positive_int
from fleetloc.tools.progress import progress_bar
from fleetloc.transports.report import jsonable
from fleetloc.transports.report_html import write_pages


def run(args: argparse.Namespace) -> int:
    from fleetloc.tools.experiments.homography import HomographySettings, run_homography

    settings = HomographySettings(seed=args.seed, runs=args.runs, trajectory_runs=args.trajectory_runs,
                                  hallway_runs=args.hallway_runs, uncalibrated=not args.no_uncalibrated,
                                  leapfrog_trials=args.leapfrog_trials, render_frames=args.render_frames)
    out = Path(args.report)
    out.mkdir(parents=True, exist_ok=True)
    study = run_homography(settings, progress=progress_bar(not args.no_progress, unit="run"))
    (out / "report.json").write_text(json.dumps(jsonable(study.report), indent=2))
    _plots(out, study.report, study.runs)
    md = render(study.report)
    write_pages(out, md)
    print(md)
    print(f"report written to {out}/report.md", file=sys.stderr)
    return 0


def _f(v, d=2) -> str:
    return "—" if v is None else f"{v:.{d}f}"


def render(r: dict) -> str:
    ss, tr, sy, h = r["single_step"], r["trajectory_study_detail"], r["sync_sweep"], r["hallway"]
    lines = ["# fleetloc report: homography (seed 002)", "", f"Seed {r['seed']}. Noise: {r['noise']}.", "",
             "## Single step (Fig. 9): mean position error of B in A's frame [cm]", "",
             "Ours = RANSAC + decomposition (normal choice, metric scale) + planar Sampson refinement; "
             "decomposition = the paper's estimator alone. In brackets: runs refused after 2 re-tracks / first "
             "attempts refused (a degenerate controller track: C stuck along one edge).", ""]
    angles = sorted({int(k.split("_")[1]) for k in ss})
    lines += ["| baseline \\ angle | " + " | ".join(f"{a} deg" for a in angles) + " |",
              "|---" * (len(angles) + 1) + "|"]
    for d in sorted({int(k.split("_")[0]) for k in ss}):
        cells = []
        for a in angles:
            e = ss[f"{d}_{a}"]
            cells.append(f"{_f(e['mean_err_cm'])} / {_f(e['decomposition_mean_err_cm'])} "
                         f"({e['refused']}/{e['first_refused']})")
        lines.append(f"| {d} cm (ours / decomposition) | " + " | ".join(cells) + " |")
    lines += ["", f"## Trajectory study (Figs. 2-3): |d_est - d_true| [cm], {tr['config']}", "",
              "| points | mean | std | refused |", "|---|---|---|---|"]
    for k in ("boundary", "uniform", "random"):
        lines.append(f"| {k} | {_f(tr[k]['mean_err_cm'], 3)} | {_f(tr[k]['std_err_cm'], 3)} | {tr[k]['refused']} |")
    lines += ["", "## Time-sync sweep (70 cm, 30 deg, C at 20 cm/s)", "",
              "| sync error [s] | mean error [cm] | refused after re-tracks / first attempts |", "|---|---|---|"]
    lines += [f"| {k} | {_f(v['mean_err_cm'], 3)} | {v['refused']} / {v['first_refused']} |" for k, v in sy.items()]
    if r.get("rendered_mser"):
        m = r["rendered_mser"]
        lines += ["", "## MSER on rendered frames (datasets.scene renderer, 2 grey levels of pixel noise)", "",
                  f"{m['detections']} detections in {m['frames']} frame pairs ({m['missed']} missed): LED centroid "
                  f"error mean {_f(m['mean_px_err'], 3)} px, max {_f(m['max_px_err'], 3)} px; homography from these "
                  f"{m['frames']} rendered correspondences: {_f(m.get('homography_err_cm'), 3)} cm."]
    lines += ["", "## Hallway runs (Tables II and IV): final position error / path length", "",
              "| run | length A, B [m] | steps (failed) | homography [cm] (%) | leap-frog EKF [cm] (%) | fused graph [cm] (%) |",
              "|---|---|---|---|---|---|"]
    for row in h["runs"]:
        cells = []
        for m in ("homography", "leapfrog", "fused"):
            e, p = row[m]["err_cm"], row[m]["error_rate_pct"]
            cells.append(f"A {_f(e['A'])} ({_f(p['A'], 3)}), B {_f(e['B'])} ({_f(p['B'], 3)})")
        pl = row["path_length_m"]
        lines.append(f"| {row['run']} | {pl['A']:.2f}, {pl['B']:.2f} | {row['steps']} ({row['failed_steps']}) | "
                     + " | ".join(cells) + " |")
    lines += ["", "| method | mean error rate [%] | worst run [%] | paper [%] |", "|---|---|---|---|",
              f"| homography chaining (proposed) | {_f(h['homography_error_rate_pct'], 3)} | "
              f"{_f(h['homography_error_rate_pct_max'], 3)} | 0.20-0.37 |",
              f"| leap-frog EKF | {_f(h['leapfrog_error_rate_pct'], 3)} | {_f(h['leapfrog_error_rate_pct_max'], 3)} | 5.6 |",
              f"| fused shared graph | {_f(h['fused_error_rate_pct'], 3)} | {_f(h['fused_error_rate_pct_max'], 3)} | — |",
              "", "The fused graph's own marginal at the end expects an RMS error rate of "
              f"{_f(h.get('fused_expected_rms_error_rate_pct'), 3)}% (sqrt of the mean of sigma^2 / length^2 over runs "
              "and robots; a mean |error| is about 0.89x an RMS): the homography steps' heading errors add up, "
              "and bearings and odometry carry little heading information beside them.",
              "", "On the hallway runs the leap-frog EKF takes every standing robot's 1 Hz bearings, of the moving "
              "robot too (more than the paper's after-each-movement protocol, which the native-formation runs below "
              "follow), with the same calibrated odometry as the other methods.",
              "", *_uncalibrated_lines(r.get("hallway_uncalibrated_odometry")),
              "", *_leapfrog_native_lines(r["leapfrog_native"]),
              "", f"Bearing sigma scale chosen on tuning runs: {h['tuning']['chosen']} "
              f"(mean final error [m] per scale: {json.dumps(h['tuning']['mean_final_err_m'])}).", "",
              "![single step](single_step.png) ![trajectory study](trajectory_study.png) ![sync](sync_sweep.png) "
              "![hallway](hallway.png)", "", f"Wall time [s]: {json.dumps({k: round(v, 1) for k, v in r['wall_s'].items()})}"]
    return "\n".join(lines) + "\n"


def _uncalibrated_lines(u: dict | None) -> list[str]:
    """Table IV again with odometry that does not know the biases (every method alike)."""
    if not u:
        return []
    return ["The same runs with odometry that reports the bare command (the 0.8 cm go-forward and 1% turn "
            "biases left in its noise, for every method; bearing scales tuned again): mean error rate "
            f"homography chaining {_f(u['homography_error_rate_pct'], 3)}%, leap-frog EKF "
            f"{_f(u['leapfrog_error_rate_pct'], 3)}%, fused graph {_f(u['fused_error_rate_pct'], 3)}% "
            f"(worst runs {_f(u['homography_error_rate_pct_max'], 3)} / {_f(u['leapfrog_error_rate_pct_max'], 3)} / "
            f"{_f(u['fused_error_rate_pct_max'], 3)}%). Bearings cannot observe scale, so the leap-frog EKF's "
            "error follows the odometry's uncorrected bias; the homography steps carry metric scale."]


def _leapfrog_native_lines(n: dict) -> list[str]:
    """Table III: the leap-frog EKF in its own formation, three variants (homography_studies.leapfrog_native)."""
    def row(label: str, v: dict) -> str:
        errs = ", ".join(f"{k} {e:.1f}" for k, e in v["mean_err_cm"].items())
        return f"| {label} | {errs} | {v['mean_path_m']:.1f} | {_f(v['error_rate_pct'], 2)} |"

    lines = [f"Leap-frog EKF in its own formation (Table III): 160 cm triangle, 5 movement pairs per role change, "
             f"bearings after each movement (the paper's protocol), {n['trials']} trials until every robot passed "
             f"{n['length_m']} m; {n['per_trial'].get('blind_steps', 0):.1f} blind-spot steps per trial.", "",
             "| variant | mean final error per robot [cm] | mean path [m] | error rate [%] |", "|---|---|---|---|",
             row("physical rig (eq. 7, 1 px), calibrated odometry, every standing robot's bearings", n)]
    if "paper_sim_noise" in n:
        lines.append(row("paper's simulated bearings (1 deg Gaussian), otherwise the same", n["paper_sim_noise"]))
    if "paper_sim_literal" in n:
        lines.append(row("1 deg bearings, only the standing pair's bearings of the mover, odometry without the "
                         "0.8 cm bias calibration", n["paper_sim_literal"]))
    lines += ["| paper's simulation (Table III) | R1 18.8, R2 22.9, R3 14.8 | — | — |",
              "| paper's hardware (Table IV; robots 46.3, 58.6, 34 cm in the text) | 46.3 (mean) | 8.27 | 5.6 |"]
    return lines


def _plots(out: Path, r: dict, runs: list) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ss = r["single_step"]
    ds = sorted({int(k.split("_")[0]) for k in ss})
    angs = sorted({int(k.split("_")[1]) for k in ss})
    grid = np.array([[ss[f"{d}_{a}"]["mean_err_cm"] if ss[f"{d}_{a}"]["mean_err_cm"] is not None else np.nan
                      for a in angs] for d in ds], dtype=float)
    fig, ax = plt.subplots(figsize=(5, 4))
    im = ax.imshow(grid, cmap="viridis", origin="lower")
    ax.set_xticks(range(len(angs)), [f"{a}" for a in angs])
    ax.set_yticks(range(len(ds)), [f"{d}" for d in ds])
    ax.set_xlabel("angle [deg]")
    ax.set_ylabel("baseline [cm]")
    for i in range(len(ds)):
        for j in range(len(angs)):
            ax.text(j, i, "—" if np.isnan(grid[i, j]) else f"{grid[i, j]:.2f}", ha="center", va="center", color="w")
    fig.colorbar(im, label="mean error [cm]")
    ax.set_title("single step (ours)")
    fig.tight_layout()
    fig.savefig(out / "single_step.png", dpi=100)
    plt.close(fig)

    tr = r["trajectory_study_detail"]
    kinds = ["boundary", "uniform", "random"]
    fig, ax = plt.subplots(figsize=(4, 3))
    ax.bar(kinds, [tr[k]["mean_err_cm"] for k in kinds], yerr=[tr[k]["std_err_cm"] for k in kinds], capsize=4)
    ax.set_ylabel("|d_est - d_true| [cm]")
    fig.tight_layout()
    fig.savefig(out / "trajectory_study.png", dpi=100)
    plt.close(fig)

    sy = r["sync_sweep"]
    fig, ax = plt.subplots(figsize=(4, 3))
    ax.plot([float(k) for k in sy], [v["mean_err_cm"] for v in sy.values()], "o-")
    ax.axhline(1.0, color="grey", ls=":")
    ax.set_xlabel("sync error [s]")
    ax.set_ylabel("mean error [cm]")
    fig.tight_layout()
    fig.savefig(out / "sync_sweep.png", dpi=100)
    plt.close(fig)

    if runs:
        run = runs[0]
        fig, ax = plt.subplots(figsize=(9, 3))
        for name, colour in (("A", "tab:blue"), ("B", "tab:orange"), ("C", "tab:green")):
            stamps = np.arange(run.paths[name].segments[0].t0_ns, run.end_ns, 200_000_000)
            xy = run.truth(name, stamps)
            ax.plot(xy[:, 0], xy[:, 1], color=colour, lw=0.8 if name == "C" else 1.5, label=f"{name} truth")
        ax.set_aspect("equal")
        ax.legend(loc="upper left", fontsize=7)
        ax.set_title("hallway run 0 (C: the LED robot under the boundary controller)")
        fig.tight_layout()
        fig.savefig(out / "hallway.png", dpi=100)
        plt.close(fig)


def register(subparsers) -> None:
    """Add `homography` to the `fleetloc report` subcommands."""
    p = subparsers.add_parser(
        "homography", help="seed 002: planar-homography coordinated localization vs the leap-frog EKF (simulated)",
        description=("Single-step study (20 cases, Fig. 9), trajectory study (boundary / uniform / random, "
                     "Figs. 2-3), time-sync sweep, and hallway runs comparing single-step homography chaining, "
                     "the leap-frog bearing-only EKF and the fused shared graph (Tables II and IV). "
                     "Writes DIR/report.json, report.md, report.html and PNG plots. The default took 4-8 minutes here; "
                     "--runs / --trajectory-runs / --hallway-runs scale it (the paper used 500 runs)."))
    p.add_argument("--report", metavar="DIR", default="out/report-homography",
                   help="output folder (default %(default)s)")
    p.add_argument("--seed", type=non_negative_int, default=0, help="changes every noise draw (default 0)")
    p.add_argument("--runs", type=positive_int, default=100,
                   help="runs per single-step case and per sync value (default 100; paper: 500)")
    p.add_argument("--trajectory-runs", type=positive_int, default=500,
                   help="runs per trajectory kind (default 500; paper: 500)")
    p.add_argument("--hallway-runs", type=positive_int, default=5,
                   help="hallway runs (default 5; team goes 7.2-8.8 m: paths of 7.5-9.3 m)")
    p.add_argument("--no-uncalibrated", action="store_true",
                   help="skip the hallway runs again with odometry that does not know its biases (~1.5 min; default: run them)")
    p.add_argument("--leapfrog-trials", type=positive_int, default=20,
                   help="trials of the leap-frog EKF in its own 160 cm formation (default 20; Table III; paper: 100)")
    p.add_argument("--render-frames", type=non_negative_int, default=40,
                   help="rendered frames per camera for the MSER check on the scene renderer (0: skip; default 40)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars (default: shown on stderr)")
    p.set_defaults(func=run)


def main(argv: list[str] | None = None) -> int:
    from fleetloc.tools.commands import standalone

    return standalone(register, "fleetloc report", argv)


if __name__ == "__main__":
    raise SystemExit(main())
