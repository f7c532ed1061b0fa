"""Measure a detector's recall and precision (IoU >= 0.5, per class) on freshly rendered held-out scenes.

    python -m fleetloc.tools.eval_detector --scenes 300 --report out/detector-eval [--update-model-json]

Scenes: `datasets.scenarios.dmls_detector_scenes.make_scene` for seeds EVAL_SEEDS.start + seed * n
.. + n (disjoint from the training seeds; `--seed` picks another block), rendered at 320x240. Matching:
`factors.dmls.detector_eval` (greedy by score, VOC style; barely visible objects are `ignore`).
Writes DIR/report.json ({"model", "score_threshold", "iou_min", "seeds", "recall", "precision",
"per_class": {label: {tp, fp, fn, recall, precision, mean_iou, x_min_err, x_max_err}}, "curve",
"paper_poses": {scenario: {poses, pawn_visible, detected, wrong}}}),
DIR/report.md, DIR/report.html and DIR/pr_curve.png. With --update-model-json the numbers go into the json beside
the shipped model. onnxruntime only (no torch).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from fleetloc.datasets.scenarios.dmls_detector_scenes import CLASS_PREFIXES, EVAL_SEEDS, make_scene
from fleetloc.factors.dmls.detector import DEFAULT_MODEL, OnnxDetector
from fleetloc.factors.dmls.detector_eval import ClassTally, match_image
from fleetloc.factors.errors import ValidationError
from fleetloc.tools.commands import check_writable_dir, fraction, non_negative_int, number, positive_int
from fleetloc.transports.report import jsonable
from fleetloc.transports.report_markdown import fmt_cell, md_table
from fleetloc.transports.report_html import write_pages

LABELS = tuple(CLASS_PREFIXES)


def eval_seeds(n: int, seed: int = 0) -> range:
    """Block `seed` of n held-out seeds inside EVAL_SEEDS."""
    start = EVAL_SEEDS.start + seed * n
    if n < 1 or seed < 0 or start + n > EVAL_SEEDS.stop:
        raise ValidationError("seed", seed, f"block of {n} scenes must lie inside EVAL_SEEDS {EVAL_SEEDS}")
    return range(start, start + n)


def evaluate(model_path: str | Path, seeds: range, *, thresholds: list[float], iou_min: float = 0.5,
             render_wh: tuple[int, int] = (320, 240), progress: bool = False) -> dict[float, dict[str, dict]]:
    """{threshold: {label: ClassTally.summary(), "all": pooled}} over the scenes of `seeds`.

    The detector runs once at the lowest threshold; higher ones filter its detections by score
    (the same as running at that threshold: NMS only lets a box suppress lower-scored ones).
    """
    return evaluate_blocks(model_path, [(seeds, False)], thresholds=thresholds, iou_min=iou_min,
                           render_wh=render_wh, progress=progress)


def evaluate_blocks(model_path: str | Path, blocks: list[tuple[range, bool]], *, thresholds: list[float],
                    iou_min: float = 0.5, render_wh: tuple[int, int] = (320, 240),
                    progress: bool = False) -> dict[float, dict[str, dict]]:
    """`evaluate` over several (seeds, edge_pawn) blocks pooled (edge_pawn: make_scene's Pawn straddling
    an image edge; the detector's training script validates on both kinds)."""
    from tqdm import tqdm

    det = OnnxDetector(model_path, score_threshold=min(thresholds))
    tallies: dict[float, dict[str, ClassTally]] = {t: {} for t in thresholds}
    scenes = [(seed, edge) for seeds, edge in blocks for seed in seeds]
    for seed, edge in tqdm(scenes, desc="eval", disable=not progress, file=sys.stderr, mininterval=2):
        scene = make_scene(seed, width=render_wh[0], height=render_wh[1], edge_pawn=edge)
        found = det.detect(scene.image)
        for t in thresholds:
            match_image([d for d in found if d.score >= t], scene.boxes, LABELS, tallies[t], iou_min)
    out = {}
    for t, by_label in tallies.items():
        pooled = ClassTally(tp=sum(c.tp for c in by_label.values()), fp=sum(c.fp for c in by_label.values()),
                            fn=sum(c.fn for c in by_label.values()))
        out[t] = {**{k: v.summary() for k, v in by_label.items()}, "all": pooled.summary()}
    return out


def paper_poses(model_path: str | Path, score_threshold: float, seed: int = 0) -> dict[str, dict]:
    """Pawn detection at the poses of the paper's scenarios (datasets.scenarios.dmls: 800x600 camera,
    HFOV 62.2 deg, QR codes on all four Pawn faces, lens blur + sensor noise of its `Noise()`).

    Per scenario: poses, Pawn visible (any pixel), detected (a pawn box with IoU >= 0.5 against the
    visible box), wrong (every other pawn box: on no visible Pawn, a duplicate, or IoU < 0.5; in 3.3
    the Pawn is hidden, so any pawn box there is wrong).
    """
    import fleetloc.datasets.scenarios.dmls as S
    from fleetloc.datasets.scenarios.dmls_detector_scenes import ground_truth

    det = OnnxDetector(model_path, score_threshold=score_threshold)
    cam, rng = S.camera_at(), np.random.default_rng(seed)
    out = {}
    for name, cases in S.scenarios().items():
        row = {"poses": len(cases), "pawn_visible": 0, "detected": 0, "wrong": 0}
        for case in cases:
            render = cam.render(S.world_of(case))
            truth = [b for b in ground_truth(render, S.IMAGE_W, S.IMAGE_H) if b.label == "pawn"]
            pawns = [d for d in det.detect(S.camera_image(render.image, S.Noise(), rng)) if d.label == "pawn"]
            hits = [d for d in pawns if truth and d.iou((truth[0].x_min, truth[0].y_min, truth[0].x_max, truth[0].y_max)) >= 0.5]
            row["pawn_visible"] += bool(truth)
            row["detected"] += bool(hits)
            row["wrong"] += len(pawns) - min(len(hits), 1)
        out[name] = row
    return out


def _plot(path: Path, curve: dict[float, dict], chosen: float) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 4))
    for label in LABELS:
        pts = [(v[label]["recall"], v[label]["precision"]) for v in curve.values()
               if v[label]["recall"] is not None and v[label]["precision"] is not None]
        if pts:
            ax.plot(*zip(*pts), marker=".", label=label)
        at = curve[chosen][label]
        if at["recall"] is not None and at["precision"] is not None:
            ax.plot(at["recall"], at["precision"], "k+", ms=10)
    ax.set_xlabel("recall (IoU >= 0.5)")
    ax.set_ylabel("precision")
    ax.set_title(f"held-out scenes; + = threshold {chosen}")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def run(args: argparse.Namespace) -> int:
    model = Path(args.model)
    if not model.is_file():
        raise FileNotFoundError(f"--model {args.model}: no such file")
    if args.report:
        check_writable_dir("--report", args.report)
    side = json.loads(model.with_suffix(".json").read_text()) if model.with_suffix(".json").is_file() else {}
    chosen = args.score_threshold if args.score_threshold is not None else float(side.get("score_threshold", 0.5))
    thresholds = sorted({round(t, 2) for t in np.arange(0.1, 0.91, 0.05)} | {chosen})
    seeds = eval_seeds(args.scenes, args.seed)
    t0 = time.time()
    curve = evaluate(model, seeds, thresholds=thresholds, iou_min=args.iou_min, progress=args.progress)
    at = curve[chosen]
    poses = paper_poses(model, chosen, args.seed)
    report = {"model": str(model), "score_threshold": chosen, "iou_min": args.iou_min,
              "seeds": [seeds.start, seeds.stop], "scenes": len(seeds),
              "recall": at["all"]["recall"], "precision": at["all"]["precision"],
              "per_class": {k: at[k] for k in LABELS}, "paper_poses": poses, "wall_s": time.time() - t0,
              "curve": {str(t): {k: {"recall": v[k]["recall"], "precision": v[k]["precision"]} for k in LABELS}
                        for t, v in curve.items()},
              "command": "python -m fleetloc.tools.eval_detector " + " ".join(sys.argv[1:])}
    rows = [[k, str(at[k]["tp"]), str(at[k]["fp"]), str(at[k]["fn"]), fmt_cell(at[k]["recall"]),
             fmt_cell(at[k]["precision"]), fmt_cell(at[k]["mean_iou"]), fmt_cell(at[k]["x_min_err"]["mean_abs_px"], 2),
             fmt_cell(at[k]["x_max_err"]["mean_abs_px"], 2)] for k in (*LABELS, "all")]
    table = md_table(["class", "TP", "FP", "FN", "recall", "precision", "mean IoU", "|dx_min| px", "|dx_max| px"], rows)
    pose_table = md_table(["paper scenario", "poses", "pawn visible", "pawn detected", "other pawn boxes"],
                        [[k, str(v["poses"]), str(v["pawn_visible"]), str(v["detected"]), str(v["wrong"])]
                         for k, v in poses.items()])
    print("\n".join(table + [""] + pose_table))
    if args.report:
        out = Path(args.report)
        out.mkdir(parents=True, exist_ok=True)
        (out / "report.json").write_text(json.dumps(jsonable(report), indent=2) + "\n")
        _plot(out / "pr_curve.png", curve, chosen)
        md = [f"# Detector evaluation: {model.name}", "",
              f"{len(seeds)} held-out scenes (seeds {seeds.start}..{seeds.stop - 1}, 320x240), score threshold "
              f"{chosen}, IoU >= {args.iou_min}. Edge errors are mean |detected - true| box edge over true "
              "positives, in pixels of the 320x240 image.", "", *table, "", "![pr curve](pr_curve.png)", "",
              "Pawn detection at the paper's scenario poses (800x600, lens blur and sensor noise as in "
              "`datasets.scenarios.dmls`; in 3.3 the Pawn is hidden behind the adversary):", "", *pose_table, "",
              f"Reproduce: `{report['command']}`"]
        write_pages(out, "\n".join(md) + "\n")
    if args.update_model_json:
        side["evaluation"] = jsonable({k: report[k] for k in ("score_threshold", "iou_min", "seeds", "scenes",
                                                              "recall", "precision", "per_class", "paper_poses")})
        side["evaluation"]["command"] = report["command"]
        model.with_suffix(".json").write_text(json.dumps(side, indent=2) + "\n")
    return 0


def register(subparsers) -> None:
    p = subparsers.add_parser("eval-detector", help="recall/precision of a detector on held-out rendered scenes",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--model", default=str(DEFAULT_MODEL), help="ONNX model (default: the shipped one)")
    p.add_argument("--scenes", type=positive_int, default=300, help="held-out scenes to render (default 300)")
    p.add_argument("--seed", type=non_negative_int, default=0, help="which block of held-out seeds (default 0)")
    p.add_argument("--score-threshold", type=fraction, default=None,
                   help="detection score threshold in [0, 1] (default: the model json's)")
    p.add_argument("--iou-min", type=number(float, gt=0, le=1), default=0.5,
                   help="IoU with the true box for a detection to count, in (0, 1] (default 0.5)")
    p.add_argument("--report", default=None, metavar="DIR",
                   help="write DIR/report.json, report.md, report.html, pr_curve.png (default: print only)")
    p.add_argument("--update-model-json", action="store_true", help="store the numbers in the model's json")
    p.add_argument("--no-progress", dest="progress", action="store_false",
                   help="no progress bar (default: shown on stderr)")
    p.set_defaults(func=run)


def main(argv: list[str] | None = None) -> int:
    from fleetloc.tools.commands import standalone

    return standalone(register, "python -m fleetloc.tools.eval_detector",
                      ["eval-detector", *(sys.argv[1:] if argv is None else argv)])


if __name__ == "__main__":
    sys.exit(main())
