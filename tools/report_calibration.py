"""`fleetloc report calibration`: the self-calibration against the truth-identified models, on
MRCLAM dataset 6 and TIERS, both modes, isam2 / batch / ekf side by side.

Per source and mode: calibrate on that mode's observations (`fleetloc calibrate`, no truth read),
then replay the whole run with each model (all methods get the same one): the nominal model (no
calibration, conservative sigmas: datasets/nominal_noise.py), the self-calibrated one, and the one
identified against the source's own truth (datasets/noise/*.json). Scored against the truth: ATE and
pairwise RMSE [m], NEES per DOF with its 95% band for the run (estimator/nees.py). Then the held-out
check: calibrated on the first half of the run, the whole run replayed, scored on the second half.
The verdicts are the issue's targets: self-calibrated ATE and pairwise within 1.10x of the
truth-identified, NEES in [0.6, 1.6] (tools/calibration/evidence.py).

Writes DIR/calibration.md, DIR/calibration.json (every number) and DIR/calib-SOURCE-MODE.json (the
self-calibrated models, what --noise-params takes). The full run replays DS6 (888 s) eight times
per mode: tens of minutes on a loaded 2-core machine; --sources and --modes pick a part.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np

from fleetloc.factors.errors import clip, one_line
from fleetloc.tools.commands import DATA_DEFAULT_HELP, MRCLAM_DS6, TIERS_PYFG, check_writable_dir, data_default
from fleetloc.tools.progress import progress_bar

SOURCES = {"mrclam": MRCLAM_DS6, "tiers": TIERS_PYFG}
MODES = ("relative", "landmarks")


def _names(allowed: tuple[str, ...], what: str):
    def parse(text: str) -> tuple[str, ...]:
        names = tuple(v.strip() for v in text.split(",") if v.strip())
        bad = [n for n in names if n not in allowed]
        if not names or bad:
            raise argparse.ArgumentTypeError(f"{what} {text!r}: comma-separated, from {', '.join(allowed)}")
        return names
    return parse


def register(subparsers) -> None:
    """Add `calibration` to the `fleetloc report` subcommands."""
    from fleetloc.tools.calibration.evidence import METHODS

    p = subparsers.add_parser("calibration", help="self-calibrated vs nominal vs truth-identified models on MRCLAM DS6 "
                                                  "and TIERS: ATE, pairwise, NEES and the held-out half",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--mrclam", default=None, metavar="DIR",
                   help=f"MRCLAM directory (default {MRCLAM_DS6}, {DATA_DEFAULT_HELP}) or sample:mrclam6")
    p.add_argument("--tiers", default=None, metavar="FILE.pyfg",
                   help=f"TIERS .pyfg file (default {TIERS_PYFG}, {DATA_DEFAULT_HELP}) or sample:tiers")
    p.add_argument("--sources", type=_names(tuple(SOURCES), "--sources"), default=tuple(SOURCES),
                   help="which sources (default mrclam,tiers)")
    p.add_argument("--modes", type=_names(MODES, "--modes"), default=MODES, help="which modes (default relative,landmarks)")
    p.add_argument("--methods", type=_names(METHODS, "--methods"), default=METHODS,
                   help=f"which methods (default {','.join(METHODS)})")
    p.add_argument("--no-holdout", action="store_true", help="skip the first-half-calibrated, second-half-scored check")
    p.add_argument("--report", metavar="DIR", default="out/report-calibration", help="output folder (default %(default)s)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar (default: shown on stderr)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from fleetloc.tools.calibration.evidence import Study, calibration_study, holdout_study, verdicts

    check_writable_dir("--report", args.report)
    out = Path(args.report)
    out.mkdir(parents=True, exist_ok=True)
    sources = {k: getattr(args, k) or data_default(SOURCES[k]) for k in args.sources}
    steps = [(k, mode, kind) for k in sources for mode in args.modes
             for kind in (("study",) if args.no_holdout else ("study", "holdout"))]
    wrap = progress_bar(not args.no_progress, unit="step")
    studies: dict[str, dict[str, list]] = {k: {"rows": [], "holdout": []} for k in sources}
    calibrations: dict[str, dict] = {}
    failed: dict[str, list[str]] = {k: [] for k in sources}
    for k, mode, kind in (wrap(steps, "calibration", len(steps)) if wrap else steps):
        try:
            if kind == "study":
                s = calibration_study(sources[k], (mode,), args.methods)
                studies[k]["rows"] += s.rows
                calibrations[f"{k}-{mode}"] = s.calibrations[mode]
            else:
                studies[k]["holdout"] += holdout_study(sources[k], (mode,), args.methods).rows
        except (RuntimeError, ValueError, np.linalg.LinAlgError) as exc:  # an estimator failing on a model is a
            # result (said in the report), not a reason to lose the other steps' numbers
            failed[k].append(f"{mode} {'held-out check' if kind == 'holdout' else 'study'}: {type(exc).__name__}: "
                             f"{clip(one_line(exc))}")
    results = {}
    for k, parts in studies.items():
        rows = parts["rows"] + parts["holdout"]
        results[k] = Study(tuple(rows), verdicts(parts["rows"]) + verdicts(parts["holdout"]))
    for name, model in calibrations.items():
        (out / f"calib-{name}.json").write_text(json.dumps(model, indent=1) + "\n")
    md = render(sources, results, args.methods, failed)
    (out / "calibration.md").write_text(md)
    from fleetloc.tools.calibration.evidence import study_json
    from fleetloc.transports.report import jsonable

    every = {k: {"source": sources[k], **study_json(s), "failed": failed[k]} for k, s in results.items()}
    (out / "calibration.json").write_text(json.dumps(jsonable(every), indent=1, allow_nan=False) + "\n")
    print(md)
    return 0


def _cell(s) -> str:
    def f(v, fmt="{:.3f}"):
        return "-" if v is None or not math.isfinite(v) else fmt.format(v)
    band = "" if not all(math.isfinite(b) for b in s.nees_band) else f" ({s.nees_band[0]:.2f}-{s.nees_band[1]:.2f})"
    return f"{f(s.ate_m)} / {f(s.pairwise_m)} / {f(s.nees, '{:.2f}')}{band}"


def render(sources: dict[str, str], results: dict, methods: tuple[str, ...], failed: dict[str, list[str]]) -> str:
    """The Markdown tables: per source, mode x model rows, each method's ATE / pairwise / NEES (band);
    the steps that failed, with why."""
    lines = ["# fleetloc report calibration", "",
             "Self-calibrated (`fleetloc calibrate`, from the observations alone) against the nominal model and the "
             "model identified against the source's own truth; every method replays the same model. Cells: ATE RMSE "
             "[m] / pairwise RMSE [m] / NEES per DOF (its 95% band for the run: chi-square of the effective number of "
             "independent samples, estimator/nees.py). `x truth`: self-calibrated over truth-identified (ATE / "
             "pairwise). `held out`: calibrated on the first half, scored on the second.", ""]
    head = "| mode | model | " + " | ".join(methods) + " |"
    for k, study in results.items():
        lines += [f"## {k}: {sources[k]}", "", head, "|---|---|" + "---|" * len(methods)]
        by = {}
        for r in study.rows:
            by[(r.mode, r.model)] = r
        for mode in dict.fromkeys(r.mode for r in study.rows):
            for model in ("nominal", "self-calibrated", "truth-identified"):
                r = by.get((mode, model))
                if r is not None:
                    lines.append(f"| {mode} | {model} | " + " | ".join(_cell(r.score(m)) for m in methods) + " |")
            self_, truth = by.get((mode, "self-calibrated")), by.get((mode, "truth-identified"))
            if self_ and truth:
                ratio = []
                for m in methods:
                    a, b = self_.score(m), truth.score(m)
                    ratio.append(f"{a.ate_m / b.ate_m:.2f} / {a.pairwise_m / b.pairwise_m:.2f}"
                                 if a.ate_m and b.ate_m and a.pairwise_m and b.pairwise_m else "-")
                lines.append(f"| {mode} | x truth | " + " | ".join(ratio) + " |")
            held = by.get((mode, "self-calibrated (first part)"))
            if held:
                lines.append(f"| {mode} | held out (from {held.scored_from_s:.0f} s) | "
                             + " | ".join(_cell(held.score(m)) for m in methods) + " |")
        secs = [f"{r.mode} {r.calibration_s:.0f} s" for r in study.rows if r.model == "self-calibrated" and r.calibration_s]
        lines += ["", "Calibration wall time (whole run): " + ", ".join(secs) + ".", "", "Targets:", ""]
        lines += [f"- {'met' if v.met else '**missed**'}: {v.target}: {v.detail}" for v in study.verdicts]
        lines += [f"- **failed**: {why}" for why in failed.get(k, [])]
        lines.append("")
    return "\n".join(lines)
