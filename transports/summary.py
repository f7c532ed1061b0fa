"""Summary of a multi-run comparison (`fleetloc report mrclam`): ratios to the EKF, outlier growth.

`runs` maps "MODE/clean" and "MODE/outliers" to the metrics of every method (estimator.metrics
.evaluate output). Ratios are method / ekf (< 1 is better); outlier growth is ATE with outliers over
clean ATE minus one.
"""

from __future__ import annotations

import json
from pathlib import Path

from fleetloc.transports.report import jsonable


def _ratio(a, b):
    return None if a is None or not b else a / b


def summarize(runs: dict[str, dict]) -> dict:
    modes: dict[str, dict] = {}
    for key, metrics in runs.items():
        mode, label = key.split("/")
        modes.setdefault(mode, {})[label] = {name: {k: m.get(k) for k in ("ate_rmse_m", "pairwise_rmse_m", "nees",
                                                                           "heading_rmse_deg", "coverage")}
                                             for name, m in metrics.items()}
    for mode, entry in modes.items():
        clean, dirty = entry.get("clean", {}), entry.get("outliers", {})
        ekf = clean.get("ekf")
        if ekf:
            entry["vs_ekf"] = {name: {"ate": _ratio(m["ate_rmse_m"], ekf["ate_rmse_m"]),
                                      "pairwise": _ratio(m["pairwise_rmse_m"], ekf["pairwise_rmse_m"])}
                               for name, m in clean.items()}
        entry["outlier_ate_growth"] = {name: (_ratio(dirty[name]["ate_rmse_m"], m["ate_rmse_m"]) or 1.0) - 1.0
                                       for name, m in clean.items() if name in dirty}
    return modes


def _f(v, fmt="{:.3f}"):
    return "-" if v is None else fmt.format(v)


def write_summary(out_dir: str | Path, source: str, noise: str, outliers: float, seed: int,
                  runs: dict[str, dict]) -> dict:
    """Write summary.json and summary.md into out_dir; return the summary."""
    modes = summarize(runs)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    summary = {"source": source, "noise_model": noise, "outliers": {"fraction": outliers, "seed": seed}, "modes": modes}
    (out / "summary.json").write_text(json.dumps(jsonable(summary), indent=2, allow_nan=False))
    lines = [f"# fleetloc report mrclam: {source}", "",
             f"Noise model `{noise}`; outlier runs replace {outliers:.0%} of the measurements by misassociations "
             f"(seed {seed}). Ratios are method / ekf on the clean run (< 1 is better).", ""]
    for mode, entry in modes.items():
        lines += [f"## {mode}", "", "| method | ATE [m] | pairwise [m] | NEES | ATE / ekf | pairwise / ekf | "
                  "ATE growth with outliers |", "|---|---|---|---|---|---|---|"]
        for name, m in entry.get("clean", {}).items():
            r = entry.get("vs_ekf", {}).get(name, {})
            g = entry["outlier_ate_growth"].get(name)
            lines.append(f"| {name} | {_f(m['ate_rmse_m'])} | {_f(m['pairwise_rmse_m'])} | {_f(m['nees'], '{:.2f}')} | "
                         f"{_f(r.get('ate'), '{:.2f}')} | {_f(r.get('pairwise'), '{:.2f}')} | "
                         f"{_f(None if g is None else 100 * g, '{:+.1f}%')} |")
        lines += ["", f"Per-run reports: `{mode}-clean/report.md`, `{mode}-outliers/report.md`.", ""]
    (out / "summary.md").write_text("\n".join(lines))
    return summary
