"""The calibration's evidence, as results (no printing): MRCLAM and TIERS replayed by isam2, batch
and the EKF with the nominal, the self-calibrated and the truth-identified model, scored against the
truth (ATE, pairwise, NEES with its 95% band); the held-out check (calibrated on the first part of a
run, scored on the rest). `fleetloc calibrate` / `fleetloc report calibration` format these.

    study = calibration_study("../shared/data/mrclam/MRCLAM_Dataset6")
    for row in study.rows: ...

NEES is the mean over the scored (robot, stamp) samples of e^T P^-1 e / 3 (estimator.metrics), with
its 95% band for the run's length (estimator.nees: chi-square of the effective number of
independent samples, each robot's samples over their NEES series' autocorrelation time).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

from fleetloc.tools.calibration.engine import Calibration, calibrate_problem, problem_for

METHODS = ("isam2", "batch", "ekf")
MODES = ("relative", "landmarks")
MODELS = ("nominal", "self-calibrated", "truth-identified")
#: the targets a self-calibration is held to (docs/calibration.md)
RATIO_TARGET = 1.10
NEES_TARGET = (0.6, 1.6)


@dataclass(frozen=True)
class Score:
    """One method's scores: ATE and pairwise RMSE [m], NEES (mean per dof) and its 95% band."""

    method: str
    ate_m: float | None
    pairwise_m: float | None
    nees: float | None
    nees_band: tuple[float, float]


@dataclass(frozen=True)
class Row:
    """One (mode, model) replay: the scores of every method, and the calibration's wall time [s]
    (self-calibrated only)."""

    source: str
    mode: str
    model: str
    scores: tuple[Score, ...]
    calibration_s: float | None = None
    scored_from_s: float | None = None

    def score(self, method: str) -> Score:
        return next(s for s in self.scores if s.method == method)


@dataclass(frozen=True)
class Verdict:
    """A target, whether it holds, and the numbers."""

    target: str
    met: bool
    detail: str


@dataclass(frozen=True)
class Study:
    rows: tuple[Row, ...]
    verdicts: tuple[Verdict, ...]
    calibrations: dict = field(default_factory=dict)  # (mode) -> the self-calibrated model's JSON dict


def _load(source: str, mode: str, model: object):
    """The replay source with `model` (NoiseParams or a TIERS noise dict; None: the loader's default,
    mrclam_noise.default_for / tiers_noise.default_for) taken correlated, as `fleetloc replay
    --noise correlated` does."""
    s = str(source)
    if s.endswith(".pyfg") or s == "sample:tiers":
        from fleetloc.datasets.tiers import load_tiers
        from fleetloc.datasets.tiers_noise import TiersNoise

        if s == "sample:tiers":
            from importlib import resources

            s = str(resources.files("fleetloc.datasets") / "sample" / "tiers" / "tiers.pyfg")
        noise = None if model is None else TiersNoise.from_dict(model).correlated()
        return load_tiers(s, mode, noise=noise)
    from fleetloc.datasets.mrclam import load_mrclam

    return load_mrclam(s, mode, noise=None if model is None else model.correlated())


def score_model(source: str, mode: str, model: object, methods: tuple[str, ...] = METHODS,
                after_s: float | None = None) -> tuple[Score, ...]:
    """Replay `source` in `mode` with `model` (see _load) by `methods`; scores over the stamps after
    `after_s` [s from the start] (all without)."""
    from fleetloc.estimator.metrics import evaluate
    from fleetloc.estimator.replay import ReplayOptions, eval_stamps, replay

    data = _load(source, mode, model)
    stamps = eval_stamps(data.start_ns, data.end_ns, 1.0)
    cut = data.start_ns + round(after_s * 1e9) if after_s is not None else None
    if cut is not None:
        stamps = stamps[stamps > cut]
    out = []
    for res in replay(data, ReplayOptions(methods=methods)):
        trajs = res.trajectories if cut is None else {r: t.after(cut) for r, t in res.trajectories.items()}
        m = evaluate(trajs, data.truth, eval_stamps_ns=stamps)
        band = tuple(m["nees_band_95"]) if m["nees_band_95"] else (float("nan"), float("nan"))
        out.append(Score(res.name, m["ate_rmse_m"], m["pairwise_rmse_m"], m["nees"], band))
    return tuple(out)


def truth_identified(source: str) -> object | None:
    """The model identified against this source's own truth (datasets/noise/*.json), None if there is none."""
    from fleetloc.datasets.mrclam_noise import identified_for

    s = str(source)
    if s.endswith(".pyfg") or s == "sample:tiers":
        own = json.loads((resources.files("fleetloc.datasets") / "noise" / "tiers.json").read_text())
        return own if s == "sample:tiers" or Path(s).name == own.get("data_file") else None
    return identified_for(s)


def models_for(source: str, mode: str, calibration: Calibration) -> dict[str, object]:
    """The models of a source: nominal (datasets.nominal_noise), self-calibrated, and truth-identified
    where the source has its own (truth_identified)."""
    from fleetloc.datasets.nominal_noise import nominal_mrclam, nominal_tiers_dict

    tiers = str(source).endswith(".pyfg") or str(source) == "sample:tiers"
    nominal = nominal_tiers_dict(calibration.params["odometry"]["per_robot"].keys()) if tiers else nominal_mrclam()
    out = {"nominal": nominal, "self-calibrated": calibration.params}
    truth = truth_identified(source)
    return out if truth is None else {**out, "truth-identified": truth}


def calibration_study(source: str, modes: tuple[str, ...] = MODES, methods: tuple[str, ...] = METHODS,
                      models: tuple[str, ...] = MODELS) -> Study:
    """Per mode: calibrate (that mode's observations), then replay with each model (module docstring);
    the verdicts on the ratio and NEES targets."""
    rows, cals = [], {}
    for mode in modes:
        cal = calibrate_problem(problem_for(source, mode))
        cals[mode] = cal.to_dict()
        for name, model in models_for(source, mode, cal).items():
            if name in models:
                rows.append(Row(str(source), mode, name, score_model(source, mode, model, methods),
                                cal.seconds if name == "self-calibrated" else None))
    return Study(tuple(rows), verdicts(rows), cals)


def holdout_study(source: str, modes: tuple[str, ...] = MODES, methods: tuple[str, ...] = METHODS,
                  split: float = 0.5) -> Study:
    """Calibrate on the first `split` of the run, replay all of it, score the rest."""
    rows, cals = [], {}
    for mode in modes:
        whole = problem_for(source, mode)
        split_s = split * (whole.end_ns - whole.start_ns) * 1e-9
        cal = calibrate_problem(problem_for(source, mode, until_s=split_s))
        cals[mode] = cal.to_dict()
        rows.append(Row(str(source), mode, "self-calibrated (first part)",
                        score_model(source, mode, cal.params, methods, after_s=split_s), cal.seconds, split_s))
    return Study(tuple(rows), verdicts(rows), cals)


def verdicts(rows: list[Row]) -> tuple[Verdict, ...]:
    """Self-calibrated within RATIO_TARGET of truth-identified (ATE, pairwise) per fused method and
    mode; NEES of every self-calibrated row within NEES_TARGET."""
    out = []
    by = {(r.mode, r.model): r for r in rows}
    for r in rows:
        if not r.model.startswith("self-calibrated"):
            continue
        truth = by.get((r.mode, "truth-identified"))
        for s in r.scores:
            if truth is not None and s.ate_m is not None:
                t = truth.score(s.method)
                ra, rp = s.ate_m / t.ate_m, s.pairwise_m / t.pairwise_m
                out.append(Verdict(f"{r.mode} {s.method} ATE and pairwise <= {RATIO_TARGET}x truth-identified",
                                   ra <= RATIO_TARGET and rp <= RATIO_TARGET, f"ATE {ra:.2f}x, pairwise {rp:.2f}x"))
            if s.nees is not None:
                lo, hi = NEES_TARGET
                out.append(Verdict(f"{r.mode} {s.method} NEES in [{lo}, {hi}] ({r.model})", lo <= s.nees <= hi,
                                   f"NEES {s.nees:.2f} (95% band for the run {s.nees_band[0]:.2f}-{s.nees_band[1]:.2f})"))
    return tuple(out)


def study_json(study: Study) -> dict:
    """A Study as plain JSON."""
    return {"rows": [{"source": r.source, "mode": r.mode, "model": r.model, "calibration_s": r.calibration_s,
                      "scored_from_s": r.scored_from_s,
                      "scores": {s.method: {"ate_m": s.ate_m, "pairwise_m": s.pairwise_m, "nees": s.nees,
                                            "nees_band": list(s.nees_band)} for s in r.scores}} for r in study.rows],
            "verdicts": [{"target": v.target, "met": v.met, "detail": v.detail} for v in study.verdicts]}


def write_calibration(path: str | Path, calibration_dict: dict) -> None:
    """The JSON `--noise-params` takes (the same bytes for the same log)."""
    Path(path).write_text(json.dumps(calibration_dict, indent=1) + "\n")
