"""Summary of a multi-run comparison (`fleetloc report mrclam|tiers`): ratios to the EKF, outlier growth.

`runs` maps "MODE/clean" and "MODE/outliers" (the first outlier seed), and "MODE/outliers@SEED" for
every further seed, to the metrics of every method (estimator.metrics.evaluate output). Ratios are
method / ekf (< 1 is better); outlier growth is ATE with outliers over clean ATE minus one, per seed
(`outlier_ate_growth` at the first, `outlier_ate_growth_by_seed`, `outlier_ate_growth_worst`).
"""

from __future__ import annotations

import json
from pathlib import Path

from fleetloc.transports.report import jsonable
from fleetloc.transports.report_markdown import HEADING_BIAS_EXPLAINED, HEADING_BIAS_HEADER, heading_bias_cell
from fleetloc.transports.glossary import nees_cell
from fleetloc.transports.report_html import write_pages


def _ratio(a, b):
    return None if a is None or not b else a / b


def outlier_runs(seeds: tuple[int, ...]) -> list[tuple[int, str, str]]:
    """(seed, run label, report folder suffix) of each outlier run: the first seed keeps the plain
    "outliers" names that scripts read, every further one is "outliers@SEED" / "outliers-seedSEED"."""
    return [(s, "outliers", "outliers") if i == 0 else (s, f"outliers@{s}", f"outliers-seed{s}")
            for i, s in enumerate(seeds)]


def _growth(clean: dict, dirty: dict) -> dict[str, float]:
    return {name: (_ratio(dirty[name]["ate_rmse_m"], m["ate_rmse_m"]) or 1.0) - 1.0
            for name, m in clean.items() if name in dirty}


def summarize(runs: dict[str, dict], seeds: tuple[int, ...] = (1,)) -> dict:
    """Per mode: the runs' metrics, `vs_ekf` ratios and the outlier growth (module docstring);
    `seeds` in the order of the outlier runs ("outliers" is seeds[0])."""
    modes: dict[str, dict] = {}
    for key, metrics in runs.items():
        mode, label = key.split("/")
        modes.setdefault(mode, {})[label] = {name: {k: m.get(k) for k in ("ate_rmse_m", "pairwise_rmse_m", "nees", "nees_band_95",
                                                                           "heading_rmse_deg", "heading_bias_deg",
                                                                           "heading_bias_range_deg", "coverage")}
                                             for name, m in metrics.items()}
    for mode, entry in modes.items():
        clean = entry.get("clean", {})
        ekf = clean.get("ekf")
        if ekf:
            entry["vs_ekf"] = {name: {"ate": _ratio(m["ate_rmse_m"], ekf["ate_rmse_m"]),
                                      "pairwise": _ratio(m["pairwise_rmse_m"], ekf["pairwise_rmse_m"])}
                               for name, m in clean.items()}
        by_seed = {seed: _growth(clean, entry[label]) for seed, label, _ in outlier_runs(seeds) if label in entry}
        entry["outlier_ate_growth"] = by_seed.get(seeds[0], {})
        entry["outlier_ate_growth_by_seed"] = by_seed
        entry["outlier_ate_growth_worst"] = {name: max(g[name] for g in by_seed.values() if name in g)
                                             for name in entry["outlier_ate_growth"]}
    return modes


def _f(v, fmt="{:.3f}"):
    return "-" if v is None else fmt.format(v)


def _columns(per_seed: bool) -> list[str]:
    """What the columns of a mode's table are."""
    lines = ["", "Columns (every number but the growth is of the clean run):", "",
             "- `ATE [m]`: root mean square of the position error over every robot and evaluated stamp, in the "
             "reference frame without alignment.",
             "- `pairwise [m]`: the same of the error of each robot's position as seen from each other robot.",
             "- `NEES`: the errors against the method's own covariance, per degree of freedom (1 is ideal, above "
             "overconfident, below overcautious); in brackets the 95% band a consistent method's NEES falls in over this "
             "run (its effective number of independent samples: each robot's samples over the autocorrelation time "
             "of its NEES series, estimator/nees.py).",
             "- `ATE / ekf`, `pairwise / ekf`: the method's over ekf's (< 1 is better).",
             f"- {HEADING_BIAS_EXPLAINED}.",
             "- `ATE growth with outliers`: the ATE of the outlier run over the clean run's, minus one"
             + (" (at the first seed)." if per_seed else ".")]
    if per_seed:
        lines += ["- `growth, seeds ...`: the same at each seed; `worst`: the largest of them."]
    return lines


def write_summary(out_dir: str | Path, source: str, noise: str, outliers: float, seeds: tuple[int, ...],
                  runs: dict[str, dict], graph_overrides: dict | None = None,
                  title: str = "fleetloc report mrclam", time_limit_s: float | None = None) -> dict:
    """Write summary.json, summary.md and summary.html into out_dir; return the summary. `seeds`: those of the
    outlier runs, in their order (see summarize); `graph_overrides`: GraphConfig fields changed;
    `title`: the command that made it (summary.md's heading); `time_limit_s`: only the first seconds
    of the data were used (None: all)."""
    modes = summarize(runs, seeds)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    overrides = dict(graph_overrides or {})
    summary = {"source": source, "noise_model": noise,
               "outliers": {"fraction": outliers, "seed": seeds[0], "seeds": list(seeds)},
               "graph_overrides": overrides, "time_limit_s": time_limit_s, "modes": modes}
    (out / "summary.json").write_text(json.dumps(jsonable(summary), indent=2, allow_nan=False))
    seed_text = f"seed {seeds[0]}" if len(seeds) == 1 else f"seeds {', '.join(map(str, seeds))}"
    lines = [f"# {title}: {source}", "",
             f"Noise model `{noise}`; outlier runs replace {outliers:.0%} of the measurements by misassociations "
             f"({seed_text}). `ekf` is the cooperative EKF on world-frame errors (the invariant EKF), "
             "`ekf_body` the classic body-frame one; both are given every robot's true start pose, and so is "
             "`isam2_known_starts`. The glossary of the terms is in summary.html beside this file.", ""]
    if time_limit_s is not None:
        lines += [f"Only the first {time_limit_s:g} s of the data were used (--time-limit).", ""]
    if overrides:
        lines += ["Graph options changed from the defaults: "
                  + ", ".join(f"`{k}={v}`" for k, v in sorted(overrides.items())) + ".", ""]
    per_seed = len(seeds) > 1
    for mode, entry in modes.items():
        head = f"ATE growth with outliers (seed {seeds[0]})" if per_seed else "ATE growth with outliers"
        extra = f" | growth, seeds {' / '.join(map(str, seeds))} | worst" if per_seed else ""
        lines += [f"## {mode}", "", f"| method | ATE [m] | pairwise [m] | NEES | ATE / ekf | pairwise / ekf | "
                  f"{HEADING_BIAS_HEADER} | {head}{extra} |",
                  "|---|---|---|---|---|---|---|---|" + ("---|---|" if per_seed else "")]
        pct = lambda g: _f(None if g is None else 100 * g, "{:+.1f}%")  # noqa: E731
        for name, m in entry.get("clean", {}).items():
            r = entry.get("vs_ekf", {}).get(name, {})
            row = (f"| {name} | {_f(m['ate_rmse_m'])} | {_f(m['pairwise_rmse_m'])} | {nees_cell(m)} | "
                   f"{_f(r.get('ate'), '{:.2f}')} | {_f(r.get('pairwise'), '{:.2f}')} | {heading_bias_cell(m)} | "
                   f"{pct(entry['outlier_ate_growth'].get(name))} |")
            if per_seed:
                by_seed = entry["outlier_ate_growth_by_seed"]
                row += (f" {' / '.join(pct(by_seed.get(s, {}).get(name)) for s in seeds)} | "
                        f"{pct(entry['outlier_ate_growth_worst'].get(name))} |")
            lines.append(row)
        if mode == next(iter(modes)):  # every mode's table has these columns: said once, under the first
            lines += _columns(per_seed)
        runs_md = [f"{mode}-{folder}/report.md" for folder in ("clean", *(f for _, _, f in outlier_runs(seeds)))]
        lines += ["", "Per-run reports: " + ", ".join(f"[{p}]({p})" for p in runs_md) + ".", ""]
    write_pages(out, "\n".join(lines), stem="summary")
    return summary
