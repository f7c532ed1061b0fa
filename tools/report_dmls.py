"""`fleetloc report dmls`: the DMLS paper's experiments (seed 000) in simulation, DMLS vs the QR baseline.

Wiring only (the algorithms are in factors.dmls, the scenes in datasets.scenarios.dmls):
- Scenarios 1, 2, 3.1-3.3, 4: per case, render the Detector's camera and both robots' costmaps,
  detect (the shipped CNN when its model exists, else the oracle box; `--detector`), run DMLS with the
  handshake over two real Zenoh peers on 127.0.0.1 (the Pawn serves a queryable), the paper-literal
  variant (linear calibrated RoS, nearest lethal cell), and the QR baseline on the same image.
- Fused: `--sequences` short missions of 10 handshakes with odometry in between, fused in the shared
  iSAM2 graph (the Detector is the reference robot); the graph's relative pose at every handshake vs
  the single shots; then a docking station the Detector sees is delivered into the Pawn's frames.
Writes DIR/report.json, DIR/report.md, DIR/report.html and DIR/heading_errors.png.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from fleetloc.tools.commands import non_negative_int, positive_int
from fleetloc.tools.experiments.dmls import PAPER


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "dmls", help="DMLS (CNN box + costmap + handshake) vs QR-code pose on the paper's scenarios, plus the fused graph",
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--report", metavar="DIR", default="out/report-dmls", help="output folder (default %(default)s)")
    p.add_argument("--seed", type=non_negative_int, default=0,
                   help="scene noise seed (lidar, pixels, box edges, odometry; default 0)")
    p.add_argument("--detector", choices=("auto", "cnn", "oracle"), default="auto",
                   help="box source: the shipped ONNX CNN, the renderer's truth box + N(0, 2 px) edges, or auto "
                        "(the CNN when factors/dmls/models/dmls_detector.onnx exists)")
    p.add_argument("--sequences", type=positive_int, default=20,
                   help="fused-graph missions of 10 handshakes (default 20; the README's results table has what "
                        "seed 0 gives)")
    p.add_argument("--transport", choices=("zenoh", "inprocess"), default="zenoh",
                   help="handshake over Zenoh peers on 127.0.0.1 (default) or a direct call")
    p.add_argument("--no-oracle", action="store_true",
                   help="with the CNN, skip the second pass over the same scenes with the oracle box (default: both passes)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars (default: shown on stderr)")
    p.set_defaults(func=run)


def _f(v, digits: int = 2) -> str:
    return "–" if v is None else f"{v:.{digits}f}"


def _phi(row: dict) -> str:
    return "–" if row["phi_deg"] is None else f"{row['phi_deg']:.1f}°"


def _markdown(report: dict, rows: dict) -> str:
    out = ["# DMLS vs QR-code pose estimation (seed 000), simulated", "",
           f"Command: `{report['command']}`  ", f"Detector: **{report['detector']['source']}**; handshake over "
           f"**{report['transport']}**; noise: {report['noise']}", "",
           "DMLS = pinhole-wedge RoS + nearest cluster + centre from the footprint + handshake + atan2 heading; "
           "DMLS-paper = the paper's calibrated linear RoS and nearest lethal cell on both sides; "
           "QR = OpenCV QRCodeDetector + solvePnP (IPPE square). Mean = mean |heading error| over the detected "
           "poses, variance of |error| (deg²); a pose > 0.2 m or 20° off is wrong.", "",
           "## Summary next to the paper", "",
           "| scenario | poses | DMLS det. | DMLS mean | DMLS var | paper DMLS | QR det. | QR mean | QR var | paper QR | DMLS-paper det. / mean | wrong |",
           "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for name, s in report["scenarios"].items():
        p = PAPER.get(name, {})
        out.append(f"| {name} | {s['poses']} | {s['dmls_detected']} | {_f(s['dmls_mean_abs_heading_err_deg'])} | "
                   f"{_f(s['dmls_heading_err_var_deg2'])} | {p.get('dmls_detected', '–')} / {_f(p.get('dmls_mean'))} / {_f(p.get('dmls_var'))} | "
                   f"{s['qr_detected']} | {_f(s['qr_mean_abs_heading_err_deg'])} | {_f(s['qr_heading_err_var_deg2'])} | "
                   f"{p.get('qr_detected', '–')} / {_f(p.get('qr_mean'))} / {_f(p.get('qr_var'))} | "
                   f"{s['dmls_paper_detected']} / {_f(s['dmls_paper_mean_abs_heading_err_deg'])} | {s['wrong_poses']} |")
    fu = report["fused"]
    out += ["", "## Fused graph (shared iSAM2) vs single shots", "",
            f"{fu['missions']} missions × {fu['handshakes_per_mission']} handshakes with odometry in between "
            f"(the Pawn wanders 0.9–1.4 m ahead, turning up to ±45° a step; the Detector turns up to ±10°).", "",
            "| estimate | mean abs heading error [deg] | mean position error [m] | poses |", "|---|---|---|---|",
            f"| single-shot DMLS (mean NEES {_f(fu['single_shot_mean_nees'])}, 3 = consistent) | {_f(fu['single_shot_mean_abs_heading_err_deg'])} | {_f(fu['single_shot_position_err_m'], 3)} | {fu['single_shot_detected']} |",
            f"| fused graph, every handshake | {_f(fu['mean_abs_heading_err_deg'])} | {_f(fu['position_err_m'], 3)} | {fu['evaluated_poses']} |",
            f"| fused graph, last handshake | {_f(fu['last_handshake_mean_abs_heading_err_deg'])} | {_f(fu['last_handshake_position_err_m'], 3)} | {fu['missions']} |",
            "", f"Docking station shared into the Pawn's odometry frame in {fu['feature_shared']} of {fu['missions']} "
            f"missions: mean error {_f(fu['feature_pawn_odom_err_m'], 3)} m (its body frame: {_f(fu['feature_pawn_body_err_m'], 3)} m).", "",
            "![heading errors](heading_errors.png)", "",
            "heading_errors.png: |heading error| at each scenario pose, one bar per method (left), and its "
            "histogram over the fused-graph missions, single shots against the fused graph (right).", ""]
    if report.get("oracle"):
        o = report["oracle"]
        out += ["## The same scenes with the oracle box (truth box + N(0, 2 px) edges)", "",
                "| scenario | DMLS det. | DMLS mean | QR det. | QR mean | wrong |", "|---|---|---|---|---|---|"]
        for name, s in o["scenarios"].items():
            out.append(f"| {name} | {s['dmls_detected']}/{s['poses']} | {_f(s['dmls_mean_abs_heading_err_deg'])} | "
                       f"{s['qr_detected']}/{s['poses']} | {_f(s['qr_mean_abs_heading_err_deg'])} | {s['wrong_poses']} |")
        of = o["fused"]
        out += ["", f"Fused with the oracle box: {_f(of['mean_abs_heading_err_deg'])} deg, {_f(of['position_err_m'], 3)} m "
                f"(single shots {_f(of['single_shot_mean_abs_heading_err_deg'])} deg, {_f(of['single_shot_position_err_m'], 3)} m, "
                f"{of['single_shot_detected']} of {of['missions'] * of['handshakes_per_mission']}).", ""]
    det = report["detector"]
    out += ["## Detector on these renders", "", f"source {det['source']}: recall {_f(det['recall'], 3)}, precision "
            f"{_f(det['precision'], 3)} (pawn class, IoU ≥ 0.5)", ""]
    titles = {"1": "Table 1 — Scenario 1 (d = 1.00 m)", "2": "Table 2 — Scenario 2 (d = 1.40 m)",
              "3.1": "Table 4 — Scenario 3.1", "3.2": "Table 4 — Scenario 3.2", "3.3": "Scenario 3.3 (Pawn hidden)",
              "4": "Table 6 — Scenario 4 (360°)"}
    for name, rs in rows.items():
        s = report["scenarios"][name]
        out += [f"## {titles.get(name, name)}", "", "| Pawn pos | Lab φ | DMLS φ | QR φ | DMLS-paper φ | DMLS status | QR status |",
                "|---|---|---|---|---|---|---|"]
        for r in rs:
            x, y, _ = r["pawn_xyt"]
            out.append(f"| ({x:.2f} m, {y:.2f} m) | {r['lab_phi_deg']:.0f}° | {_phi(r['dmls'])} | {_phi(r['qr'])} | "
                       f"{_phi(r['dmls_paper'])} | {r['dmls']['status']} | {r['qr']['status']} |")
        out += [f"| Mean | | {_f(s['dmls_mean_abs_heading_err_deg'])} | {_f(s['qr_mean_abs_heading_err_deg'])} | "
                f"{_f(s['dmls_paper_mean_abs_heading_err_deg'])} | | |",
                f"| Variance | | {_f(s['dmls_heading_err_var_deg2'])} | {_f(s['qr_heading_err_var_deg2'])} | "
                f"{_f(s['dmls_paper_heading_err_var_deg2'])} | | |",
                f"| Detections | | {s['dmls_detected']}/{s['poses']} | {s['qr_detected']}/{s['poses']} | "
                f"{s['dmls_paper_detected']}/{s['poses']} | | |", ""]
    return "\n".join(out) + "\n"


def _plot(path: Path, rows: dict, missions: list) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(12, 4))
    ax = axes[0]
    labels, k = [], 0
    for name, rs in rows.items():
        for r in rs:
            for m, off, col in (("dmls", -0.25, "tab:blue"), ("qr", 0.0, "tab:orange"), ("dmls_paper", 0.25, "tab:green")):
                e = r[m]["heading_err_deg"]
                if e is not None:
                    ax.bar(k + off, abs(e), width=0.25, color=col)
            labels.append(name)
            k += 1
    ax.set_xticks(range(k), labels, rotation=90, fontsize=6)
    ax.set_ylabel("|heading error| [deg]")
    ax.set_title("per case: DMLS (blue), QR (orange), DMLS-paper (green); gaps = not detected")
    ax = axes[1]
    single = np.abs([e[0] for m in missions for e in m["single"]])
    fused = np.abs([e[0] for m in missions for e in m["fused"]])
    bins = np.linspace(0, max(4.0, float(single.max(initial=0)) + 0.5), 20)
    ax.hist(single, bins=bins, alpha=0.6, label="single-shot DMLS")
    ax.hist(fused, bins=bins, alpha=0.6, label="fused graph")
    ax.set_xlabel("|heading error| [deg]")
    ax.legend()
    ax.set_title("fused-graph missions")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def run(args: argparse.Namespace) -> int:
    import json

    from fleetloc.tools.experiments.dmls import run_dmls
    from fleetloc.transports.report import jsonable
    from fleetloc.transports.report_html import write_pages

    study = run_dmls(args.seed, args.detector, args.sequences, args.transport, with_oracle=not args.no_oracle,
                     progress=not args.no_progress)
    pawn = study.tallies.get("pawn")
    report = {
        "command": f"fleetloc report dmls --report {args.report} --seed {args.seed} --detector {args.detector} "
                   f"--sequences {args.sequences} --transport {args.transport}",
        "seed": study.seed, "transport": study.transport, "noise": study.noise,
        "scenarios": study.scenarios, "fused": study.fused,
        "detector": {"source": study.detector, "recall": pawn.recall if pawn else None,
                     "precision": pawn.precision if pawn else None,
                     "per_class": {k: v.summary() for k, v in study.tallies.items()}},
        "oracle": study.oracle,
        "linear_ros_calibration": {"j_min": study.linear.j_min, "j_max": study.linear.j_max, "npc": study.linear.npc},
        "paper": PAPER, "wall_s": study.wall_s,
        "cases": study.cases, "missions": study.missions,
    }
    out = Path(args.report)
    out.mkdir(parents=True, exist_ok=True)
    (out / "report.json").write_text(json.dumps(jsonable(report), indent=1))
    _plot(out / "heading_errors.png", study.cases, study.missions)
    md = _markdown(report, study.cases)
    write_pages(out, md)
    print(md.split("## Detector")[0])
    print(f"report written to {out}/report.md", file=sys.stderr)
    return 0


def main(argv: list[str] | None = None) -> int:
    from fleetloc.tools.commands import standalone

    return standalone(register, "fleetloc report", argv)


if __name__ == "__main__":
    sys.exit(main())
