"""The argparse types and options of the commands that run the estimation methods (`fleetloc
replay`, `fleetloc report mrclam|tiers`): --methods, --graph NAME=VALUE (checked together once
parsed), --seeds and a --noise-params file checked by reading it."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from fleetloc.factors.errors import clip, one_line

NOISE_PARAMS_HELP = ("the MRCLAM calibration and noise parameters (NoiseParams JSON, as `fleetloc calibrate` or "
                     "`python -m fleetloc.tools.identify_mrclam_noise DATASET --out FILE.json` writes); for a .pyfg "
                     "file the TIERS noise model (the same tools write it). Default: the dataset's own model "
                     "identified against its truth where there is one (Dataset 6 and sample:mrclam6: "
                     "datasets/noise/mrclam6.json; tiers.pyfg: datasets/noise/tiers.json), else the nominal model "
                     "(conservative sigmas, no calibration: docs/calibration.md)")


def methods(text: str) -> tuple[str, ...]:
    """--methods: comma-separated names of estimator.replay.METHODS, at least one."""
    from fleetloc.estimator.replay import METHODS

    names = tuple(m.strip() for m in text.split(",") if m.strip())
    unknown = [m for m in names if m not in METHODS]
    if unknown or not names:
        raise argparse.ArgumentTypeError(f"unknown method(s) {unknown}; choose from {', '.join(METHODS)}")
    return names


def graph_option(text: str) -> tuple[str, object]:
    """NAME=VALUE of one GraphConfig field, its name and type checked by parse_override (ValueError
    naming the field and the value); the values' ranges, which may depend on each other (lag_s on
    keyframe_s), are checked together once all are parsed (_graph_values)."""
    from fleetloc.estimator.graph_config import parse_override

    try:
        return parse_override(text)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def graph_values(args: argparse.Namespace) -> str | None:
    """The --graph overrides together must make a GraphConfig: the error (`argument --graph: ...`) or None."""
    from fleetloc.estimator.graph_config import GraphConfig

    if not getattr(args, "graph", None):
        return None
    try:
        GraphConfig(**dict(args.graph))
    except ValueError as e:
        return f"argument --graph: {e}"
    return None


def add_graph_option(parser: argparse.ArgumentParser) -> None:
    """--graph NAME=VALUE (repeatable), for every command that runs the graph methods."""
    parser.checks.append(graph_values)
    parser.add_argument("--graph", type=graph_option, action="append", metavar="NAME=VALUE",
                        help="change a GraphConfig field for the graph methods, e.g. gate_cross_covariance=false "
                             "or robust_k=2 (repeatable; VALUE is JSON or a plain string; default: none changed; "
                             "estimator/graph_config.py says what each field does and what it was measured to do)")


def faults(text: str) -> tuple[str, ...]:
    """`--faults KIND[,KIND...]` (datasets.faults.FAULT_KINDS), in their documented order."""
    from fleetloc.datasets.faults import parse_faults
    from fleetloc.factors.errors import FleetlocError

    try:
        return parse_faults(text)
    except FleetlocError as e:
        raise argparse.ArgumentTypeError(str(e).removeprefix(f"--faults {text}: ")) from None


def seeds(text: str) -> tuple[int, ...]:
    """A comma-separated list of distinct non-negative integer seeds."""
    try:
        seeds = tuple(int(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"--seeds {text!r}: integers separated by commas, e.g. 1,2,3") from None
    if not seeds or len(set(seeds)) != len(seeds) or min(seeds) < 0:
        raise argparse.ArgumentTypeError(f"--seeds {text!r}: one or more distinct integers >= 0, e.g. 1,2,3")
    return seeds


def noise_params(text: str) -> str:
    """A noise JSON file, checked by reading it as what it holds: a TIERS noise model (`python -m
    fleetloc.tools.identify_tiers_noise --out`: "range" and "odometry" entries) or else an MRCLAM
    NoiseParams (`python -m fleetloc.tools.identify_mrclam_noise --out`); load_source tells which the
    source needs. The path."""
    from fleetloc.datasets.mrclam_noise import NoiseParams
    from fleetloc.datasets.tiers_noise import TiersNoise

    try:
        d = json.loads(Path(text).read_text())
    except (OSError, ValueError) as e:
        raise argparse.ArgumentTypeError(f"{text}: not a readable JSON file ({type(e).__name__}: {clip(one_line(e))})") from None
    tiers = isinstance(d, dict) and isinstance(d.get("range"), dict) and "per_pair" in d["range"]
    kind, load = ("a TIERS noise", TiersNoise.load) if tiers else ("an MRCLAM NoiseParams", NoiseParams.load)
    try:
        load(text)
    except (OSError, ValueError, KeyError, TypeError, AttributeError) as e:
        msg = clip(one_line(e)).removeprefix(f"{text}: ")
        raise argparse.ArgumentTypeError(f"{text}: not {kind} JSON ({type(e).__name__}: {msg})") from None
    return text
