"""Summary of `fleetloc report faults` (tools.report_faults): per source, mode and fault kind, each
method's ATE and pairwise RMSE, their growth against the clean run of the same source and mode
(faulted / clean - 1), what each method detected, and the issue's targets (isam2 growth <= +10 % and
no worse than the EKF's, batch <= +5 %).

`runs` maps "SOURCE/MODE/FAULT" ("clean" for the clean run) to {"source", "metrics" (method ->
estimator.metrics.evaluate output), "detections" (method -> detections()), "events" (the
datasets.faults.FaultEvent list injected)}.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

from fleetloc.transports.report import jsonable

#: the issue's targets: largest growth of ATE and pairwise RMSE per method, against the clean run
TARGETS = {"isam2": 0.10, "batch": 0.05}
#: the EKF baseline's counters that are detections (estimator.baselines.ekf_cl)
EKF_DETECTIONS = ("gated", "skipped")
#: the graph's counters that are detections besides its fault checks' own ("fault_*")
GRAPH_DETECTIONS = ("gated", "gate_lockout_release", "too_late")


def detections(result) -> dict:
    """What one method's run refused, by reason: {"counts": {reason: n}, "refusals": [...]} (the graph's
    fault checks list each refusal with its reason; batch re-solves the isam2 pass's factors, so its
    detections are that pass's)."""
    info = result.info or {}
    if "graph_stats" in info:
        stats = info["graph_stats"]
        counts = {k: int(v) for k, v in stats.items() if k in GRAPH_DETECTIONS or k.startswith("fault_")}
        clocks = [f"clock: {robot}'s stamps estimated {d:+.3f} s off the fleet's: applied"
                  for robot, d in sorted(info.get("clock_offsets_s", {}).items())]
        return {"counts": dict(sorted(counts.items())), "refusals": clocks + list(info.get("refusals", ())),
                "clock_offsets_s": dict(info.get("clock_offsets_s", {}))}
    if result.name == "batch":
        return {"counts": {}, "refusals": [], "note": "the isam2 pass's factors: its detections"}
    return {"counts": {k: int(info.get(k, 0)) for k in EKF_DETECTIONS}, "refusals": []}


def _growth(dirty, clean):
    return None if dirty is None or not clean else dirty / clean - 1.0


def summarize(runs: dict[str, dict]) -> dict:
    """Per "SOURCE/MODE/FAULT": every method's ATE, pairwise, their growth vs the clean run, its
    detections and their excess over the clean run, and the targets met (module docstring)."""
    out: dict[str, dict] = {}
    for key, run in runs.items():
        source, mode, fault = key.split("/")
        clean = runs.get(f"{source}/{mode}/clean")
        methods = {}
        for name, m in run["metrics"].items():
            c = clean["metrics"].get(name, {}) if clean else {}
            det = run["detections"].get(name, {})
            base = (clean["detections"].get(name, {}) if clean else {}).get("counts", {})
            counts = det.get("counts", {})
            methods[name] = {
                "ate_rmse_m": m.get("ate_rmse_m"), "pairwise_rmse_m": m.get("pairwise_rmse_m"),
                "ate_growth": _growth(m.get("ate_rmse_m"), c.get("ate_rmse_m")),
                "pairwise_growth": _growth(m.get("pairwise_rmse_m"), c.get("pairwise_rmse_m")),
                "detections": counts,
                "detections_beyond_clean": {k: v - base.get(k, 0) for k, v in counts.items() if v != base.get(k, 0)},
                "refusals": det.get("refusals", [])[:50]}
        out[key] = {"source": run["source"], "mode": mode, "fault": fault,
                    "events": [dataclasses.asdict(e) if dataclasses.is_dataclass(e) else e for e in run["events"]],
                    "methods": methods, "targets": _targets(methods) if fault != "clean" else {}}
    return out


def _targets(methods: dict) -> dict:
    """Each target of the module docstring: met (True/False) or None when a number is missing."""
    def worst(name):
        g = [methods.get(name, {}).get(k) for k in ("ate_growth", "pairwise_growth")]
        return None if any(v is None for v in g) else max(g)

    iw, bw, ew = worst("isam2"), worst("batch"), worst("ekf")
    return {"isam2_within_10pct": None if iw is None else iw <= TARGETS["isam2"],
            "isam2_no_worse_than_ekf": None if iw is None or ew is None else iw <= max(ew, 0.0) + 1e-9,
            "batch_within_5pct": None if bw is None else bw <= TARGETS["batch"]}


def _pct(v) -> str:
    return "-" if v is None else f"{v:+.1%}"


def _m(v) -> str:
    return "-" if v is None else f"{v:.3f}"


def _det(d: dict) -> str:
    return ", ".join(f"{k} {v:+d}" for k, v in sorted(d.items())) or "none"


def _ok(v) -> str:
    return "-" if v is None else ("yes" if v else "**no**")


def markdown(summary: dict, seed: int, time_limit_s: float | None) -> str:
    lines = ["# fleetloc report faults", "",
             f"Faults injected at seed {seed} (datasets/faults.py, docs/faults.md)"
             + (f", first {time_limit_s:g} s of each source" if time_limit_s else "") + ". Growth: the faulted "
             "run's RMSE over the clean run's, minus one (ATE / pairwise). Detected: the refusals beyond the "
             "clean run's, by reason (batch re-solves the isam2 pass's factors, so it has its detections). "
             "Targets: isam2 <= +10 % and no worse than the EKF, batch <= +5 %.", "",
             "| source | mode | fault | isam2 ATE | isam2 growth ATE / pair | batch growth ATE / pair | "
             "ekf growth ATE / pair | isam2 detected | ekf detected | targets (isam2 10 %, <= ekf, batch 5 %) |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for key, row in summary.items():
        ms = row["methods"]

        def g(name):
            m = ms.get(name)
            return "-" if m is None else f"{_pct(m['ate_growth'])} / {_pct(m['pairwise_growth'])}"

        src = key.split("/")[0]
        if row["fault"] == "clean":
            det_i = _det(ms.get("isam2", {}).get("detections", {}))
            det_e = _det(ms.get("ekf", {}).get("detections", {}))
            t = "(clean run)"
        else:
            det_i = _det(ms.get("isam2", {}).get("detections_beyond_clean", {}))
            det_e = _det(ms.get("ekf", {}).get("detections_beyond_clean", {}))
            tg = row["targets"]
            t = " ".join(_ok(tg.get(k)) for k in ("isam2_within_10pct", "isam2_no_worse_than_ekf", "batch_within_5pct"))
        lines.append(f"| {src} | {row['mode']} | {row['fault']} | {_m(ms.get('isam2', {}).get('ate_rmse_m'))} | "
                     f"{g('isam2')} | {g('batch')} | {g('ekf')} | {det_i} | {det_e} | {t} |")
    lines += ["", "## Injected", ""]
    for key, row in summary.items():
        for e in row["events"]:
            lines.append(f"- {key}: {e['kind']} on {e['robot']} at {e['start_s']:.1f}-{e['end_s']:.1f} s, "
                         f"size {e['size']:g}, {e['count']} observations changed")
    refusals = [(key, r) for key, row in summary.items() for r in row["methods"].get("isam2", {}).get("refusals", [])[:5]]
    if refusals:
        lines += ["", "## What the graph refused (first 5 per run; summary.json has up to 50)", ""]
        lines += [f"- {key}: {r}" for key, r in refusals]
    return "\n".join(lines) + "\n"


def write_fault_summary(out_dir: str | Path, runs: dict[str, dict], *, seed: int, graph_overrides: dict,
                        time_limit_s: float | None) -> dict:
    """DIR/summary.json and DIR/summary.md of the runs (module docstring); returns the summary."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    summary = summarize(runs)
    doc = {"title": "fleetloc report faults", "seed": seed, "time_limit_s": time_limit_s,
           "graph_overrides": graph_overrides, "targets": TARGETS, "runs": summary}
    (out / "summary.json").write_text(json.dumps(jsonable(doc), indent=2) + "\n")
    (out / "summary.md").write_text(markdown(summary, seed, time_limit_s))
    return summary
