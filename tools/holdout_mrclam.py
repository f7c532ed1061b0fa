"""Held-out check of the MRCLAM noise identification: identify on the first part of a dataset only,
replay the whole dataset with those parameters and score the rest; beside it the same score with the
parameters identified on all of it (what `fleetloc report mrclam` uses).

    python -m fleetloc.tools.holdout_mrclam [DATASET_DIR] [--split-s 444] [--json OUT.json]

The committed parameters (datasets/noise/mrclam6.json) are identified on the whole of DS6 and scored
on it; the dataset holds no second run with truth to test them on. Splitting it in time is the
nearest honest check that the identified calibration (odometry scales, direction, actuator lag,
biases, sigmas) describes the robots rather than this one recording.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from fleetloc.datasets.mrclam import load_mrclam
from fleetloc.datasets.mrclam_identify import identify
from fleetloc.datasets.mrclam_noise import NoiseParams, load_default
from fleetloc.estimator.metrics import evaluate
from fleetloc.estimator.replay import ReplayOptions, eval_stamps, replay
from fleetloc.tools.commands import DATA_DEFAULT_HELP, MRCLAM_DS6, Parser, data_default, positive_float

METHODS = ("isam2", "batch", "ekf")


def score_after(dataset_dir: str, mode: str, params: NoiseParams, split_s: float) -> dict[str, dict]:
    """Replay the whole dataset with `params` (correlated model); metrics over stamps after split_s."""
    data = load_mrclam(dataset_dir, mode, noise=params.correlated())
    cut = data.start_ns + round(split_s * 1e9)
    stamps = eval_stamps(data.start_ns, data.end_ns, 1.0)
    out = {}
    for res in replay(data, ReplayOptions(methods=METHODS)):
        trajs = {robot: t.after(cut) for robot, t in res.trajectories.items()}
        m = evaluate(trajs, data.truth, eval_stamps_ns=stamps[stamps > cut])
        out[res.name] = {k: m[k] for k in ("ate_rmse_m", "pairwise_rmse_m", "nees")}
    return out


def main(argv: list[str] | None = None) -> int:
    ap = Parser(prog="python -m fleetloc.tools.holdout_mrclam", description=__doc__,
                formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("dataset_dir", nargs="?", default=None,
                    help=f"MRCLAM dataset directory (default {MRCLAM_DS6}, {DATA_DEFAULT_HELP})")
    ap.add_argument("--split-s", type=positive_float, default=444.0,
                    help="identify on the first SPLIT_S seconds, score after them (default: %(default)s, half of DS6)")
    ap.add_argument("--json", type=Path, help="also write the numbers here (default: printed only)")
    args = ap.parse_args(argv)
    args.dataset_dir = args.dataset_dir or data_default(MRCLAM_DS6)
    held_out, _ = identify(args.dataset_dir, until_s=args.split_s)
    result: dict = {"dataset": args.dataset_dir, "split_s": args.split_s,
                    "actuator_lag_s": {"first_part": held_out.actuator_lag_s, "all": load_default().actuator_lag_s},
                    "measurement_latency_s": {"first_part": held_out.measurement_latency_s,
                                              "all": load_default().measurement_latency_s},
                    "start_at_rest": {"first_part": list(held_out.start_at_rest), "all": list(load_default().start_at_rest)}}
    for mode in ("relative", "landmarks"):
        for label, params in (("params_from_first_part", held_out), ("params_from_all", load_default())):
            scores = result.setdefault(mode, {})[label] = score_after(args.dataset_dir, mode, params, args.split_s)
            ekf = scores["ekf"]
            cells = [f"{name} {s['ate_rmse_m']:.3f}/{s['pairwise_rmse_m']:.3f} "
                     f"({s['ate_rmse_m'] / ekf['ate_rmse_m']:.2f}x/{s['pairwise_rmse_m'] / ekf['pairwise_rmse_m']:.2f}x)"
                     for name, s in scores.items()]
            print(f"{mode:9} {label:22} after {args.split_s:g} s, ATE/pairwise m (/ekf): " + "  ".join(cells), flush=True)
    if args.json:
        args.json.write_text(json.dumps(result, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
