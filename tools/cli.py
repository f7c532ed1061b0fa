"""`fleetloc` command line: parse, wire, run (no algorithms here).

    fleetloc replay SOURCE [--mode relative|landmarks] [--methods isam2,batch,ekf,deadreckoning]
                           [--report DIR] [--inject-outliers F --seed N]
    fleetloc bench replay SOURCE --json OUT.json
    fleetloc bench batch [--datasets ...]

SOURCE is an MRCLAM dataset directory, `sample:mrclam6` (the embedded excerpt), a `sim:` team, a
.g2o file or a fleetloc server log (.mcap file or log directory).

Errors on bad input are one line `fleetloc: error: ...` with exit status 2 (argparse's own errors
too, see tools.commands.Parser); `-v` (before or after the command) adds the traceback and the
per-row warnings of the loaders.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from fleetloc.factors.errors import FleetlocError, clip, one_line
from fleetloc.tools.commands import (DATA_DEFAULT_HELP, MRCLAM_DS6, TIERS_PYFG, Parser, check_writable_file, finish_commands,
                                     fraction, non_negative_int, positive_float, positive_int, run_parsed)
from fleetloc.tools.replay_cmd import cmd_replay, cmd_report_comparison

EPILOG = """examples:
  fleetloc demo                                    # server + simulated team on loopback, then the report
  fleetloc serve & fleetloc simulate --robots 5 --speed 4 ; fleetloc replay fleetloc-log --report out/live
  fleetloc report dmls | homography | stereo | mrclam --report DIR
  fleetloc replay sample:mrclam6 --report out/sample
  fleetloc replay ../shared/data/mrclam/MRCLAM_Dataset6 --mode landmarks --report out/ds6-landmarks
  fleetloc replay ../shared/data/mrclam/MRCLAM_Dataset6 --inject-outliers 0.1 --seed 1 --report out/ds6-outliers
  fleetloc replay ../shared/data/posegraph_sesync/intel.g2o
  fleetloc replay "sim:robots=5,duration_s=120,seed=1" --methods isam2,isam2_known_starts,ekf  # exact noise model
  fleetloc replay "sim:robots=5,duration_s=120,seed=0,landmarks=4" --mode landmarks
  fleetloc replay "sim:robots=4,duration_s=60,ranges_only=1"   # a UWB-like team: robots link by ranges alone
  fleetloc replay ../shared/data/tiers_uwb_pyfg/tiers.pyfg --report out/tiers   # real UWB ranges (TIERS)
  fleetloc replay sample:tiers --mode landmarks                  # its first 60 s, embedded
  fleetloc bench replay ../shared/data/mrclam/MRCLAM_Dataset6 --json bench.json
"""
NOISE_PARAMS_HELP = ("the MRCLAM calibration and noise parameters (NoiseParams JSON, as `python -m "
                     "fleetloc.tools.identify_mrclam_noise DATASET --out FILE.json` writes; default: the ones "
                     "identified on Dataset 6, datasets/noise/mrclam6.json, which another dataset's robots need not "
                     "share); for a .pyfg file the TIERS noise model (`python -m fleetloc.tools.identify_tiers_noise "
                     "--out FILE.json`; default datasets/noise/tiers.json)")


def _methods(text: str) -> tuple[str, ...]:
    from fleetloc.estimator.replay import METHODS

    names = tuple(m.strip() for m in text.split(",") if m.strip())
    unknown = [m for m in names if m not in METHODS]
    if unknown or not names:
        raise argparse.ArgumentTypeError(f"unknown method(s) {unknown}; choose from {', '.join(METHODS)}")
    return names


def _graph_option(text: str) -> tuple[str, object]:
    """NAME=VALUE of one GraphConfig field, its name and type checked by parse_override (ValueError
    naming the field and the value); the values' ranges, which may depend on each other (lag_s on
    keyframe_s), are checked together once all are parsed (_graph_values)."""
    from fleetloc.estimator.graph_config import parse_override

    try:
        return parse_override(text)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def _graph_values(args: argparse.Namespace) -> str | None:
    """The --graph overrides together must make a GraphConfig: the error (`argument --graph: ...`) or None."""
    from fleetloc.estimator.graph_config import GraphConfig

    if not getattr(args, "graph", None):
        return None
    try:
        GraphConfig(**dict(args.graph))
    except ValueError as e:
        return f"argument --graph: {e}"
    return None


def _add_graph_option(parser: argparse.ArgumentParser) -> None:
    """--graph NAME=VALUE (repeatable), for every command that runs the graph methods."""
    parser.checks.append(_graph_values)
    parser.add_argument("--graph", type=_graph_option, action="append", metavar="NAME=VALUE",
                        help="change a GraphConfig field for the graph methods, e.g. gate_cross_covariance=false "
                             "or robust_k=2 (repeatable; VALUE is JSON or a plain string; default: none changed; "
                             "estimator/graph_config.py says what each field does and what it was measured to do)")


def _seeds(text: str) -> tuple[int, ...]:
    """A comma-separated list of distinct non-negative integer seeds."""
    try:
        seeds = tuple(int(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"--seeds {text!r}: integers separated by commas, e.g. 1,2,3") from None
    if not seeds or len(set(seeds)) != len(seeds) or min(seeds) < 0:
        raise argparse.ArgumentTypeError(f"--seeds {text!r}: one or more distinct integers >= 0, e.g. 1,2,3")
    return seeds


def _noise_params(text: str) -> str:
    """A noise JSON file, checked by reading it as what it holds: a TIERS noise model (`python -m
    fleetloc.tools.identify_tiers_noise --out`: "range" and "odometry" entries) or else an MRCLAM
    NoiseParams (`python -m fleetloc.tools.identify_mrclam_noise --out`); load_source tells which the
    source needs. The path."""
    import json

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


def cmd_bench_replay(args: argparse.Namespace) -> int:
    from fleetloc.tools.bench_replay import run_bench

    if args.json:
        check_writable_file("--json", args.json)
    out = run_bench(args.source, args.mode, repeats=args.repeats, eval_hz=args.eval_hz)
    print(json.dumps(out, indent=2))
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=2))
    return 0


def cmd_schema(args: argparse.Namespace) -> int:
    from fleetloc.factors.codec import KINDS, json_schema

    if not args.kind:
        print("\n".join(KINDS))
        return 0
    if args.kind not in KINDS:
        raise FleetlocError(f"unknown kind {args.kind!r}; known: {', '.join(KINDS)}")
    print(json.dumps(json_schema(args.kind), indent=2))
    return 0


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return f"fleetloc {version('fleetloc')}"
    except PackageNotFoundError:
        return "fleetloc (version unknown: not installed)"


def _add_comparison_options(p: argparse.ArgumentParser, default_report: str) -> None:
    """The options of `fleetloc report mrclam` and `fleetloc report tiers` (one command, two sources)."""
    from fleetloc.estimator.replay import DEFAULT_METHODS

    p.add_argument("--report", metavar="DIR", default=default_report,
                   help="output folder (default %(default)s; one subfolder per mode and run)")
    report_methods = DEFAULT_METHODS + ("isam2_known_starts", "ekf_body")
    p.add_argument("--methods", type=_methods, default=report_methods,
                   help=f"comma-separated (default: {', '.join(report_methods)}); ratios are to ekf, the "
                        "world-frame EKF, and ekf_body is the classic body-frame one")
    p.add_argument("--noise", choices=("correlated", "white"), default="correlated",
                   help="noise model, as for replay (default %(default)s)")
    p.add_argument("--noise-params", type=_noise_params, default=None, metavar="FILE.json", help=NOISE_PARAMS_HELP)
    p.add_argument("--inject-outliers", type=fraction, default=0.1, metavar="FRACTION",
                   help="fraction (0..1) of inter-robot/landmark measurements misassociated in the outlier runs "
                         "(default %(default)s)")
    seeding = p.add_mutually_exclusive_group()
    seeding.add_argument("--seed", type=non_negative_int, default=1, help="seed of the outlier run (default 1)")
    seeding.add_argument("--seeds", type=_seeds, default=None, metavar="N,N,...",
                         help="outlier runs at each of these seeds (replaces --seed): the summary shows the ATE "
                              "growth at each and the worst")
    p.add_argument("--time-limit", type=positive_float, default=None, metavar="S",
                   help="use only the first S seconds (default: all)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars (default: shown on stderr)")
    _add_graph_option(p)
    p.set_defaults(func=cmd_report_comparison)


def build_parser() -> argparse.ArgumentParser:
    from fleetloc.estimator.replay import DEFAULT_METHODS

    p = Parser(prog="fleetloc", description=(
        "fleetloc fuses what robots observe of themselves and each other (odometry, ranges, bearings, "
        "relative poses, landmarks) into one shared GTSAM pose graph solved incrementally with iSAM2, and "
        "compares it with the classic baselines on the same data."),
               formatter_class=argparse.RawDescriptionHelpFormatter, epilog=EPILOG)
    p.add_argument("-v", "--verbose", action="store_true",
                   help="warnings about skipped rows etc. one a line, and the traceback of an error "
                        "(also accepted after the command)")
    p.add_argument("--version", action="version", version=_version())
    sub = p.add_subparsers(dest="command", required=True)

    r = sub.add_parser("replay", help="re-estimate a dataset offline with every method and compare",
                       formatter_class=argparse.RawDescriptionHelpFormatter, epilog=EPILOG)
    r.add_argument("source", help="MRCLAM directory, sample:mrclam6, a TIERS UWB .pyfg file (four robots, "
                                  "odometry and ranges only: robots link by range-only alignment; sample:tiers: "
                                  "its first 60 s, embedded), a .g2o pose "
                                  "graph, a fleetloc server log "
                                  "(.mcap file or log directory: re-estimated exactly as the server applied it), "
                                  "or a simulated team with an exact noise model: sim: or sim:NAME=VALUE,... with "
                                  "robots (default 5), duration_s (120), seed (0), landmarks (4, --mode landmarks "
                                  "only), ranges_only (0; 1: ranges alone, a UWB-like team), e.g. "
                                  "sim:robots=5,duration_s=120,seed=0 (datasets/sim_source.py)")
    r.add_argument("--mode", choices=("relative", "landmarks"), default=None,
                   help="relative: odometry + robot-robot measurements only; the graph methods are given the "
                        "reference robot's start (MRCLAM: robot1, sim: r0, TIERS: A), the baselines every start; "
                        "landmarks: also the landmark measurements and the surveyed landmarks, no start pose "
                        "given to the graph (TIERS: its one fixed UWB node L0, and still A's start: one node "
                        "cannot fix the heading) (default relative; not for a .g2o file or a server log, which "
                        "is replayed with its own reference robot)")
    r.add_argument("--methods", type=_methods, default=None,
                   help=f"comma-separated, default {','.join(DEFAULT_METHODS)}; also isam2_known_starts "
                        "(isam2 handed every true start pose, like the baselines: an ablation) and ekf_body "
                        "(the classic body-frame EKF; ekf is the world-frame, invariant one); a .g2o file: "
                        "batch and/or isam2")
    r.add_argument("--report", metavar="DIR", help="write report.json, report.md, PNG plots and TUM files here "
                                                   "(a .g2o file: report.json and report.md); created if missing")
    r.add_argument("--inject-outliers", type=fraction, default=None, metavar="FRACTION",
                   help="replace this fraction (0..1) of inter-robot/landmark measurements by misassociations "
                        "(default 0: none)")
    r.add_argument("--seed", type=non_negative_int, default=None,
                   help="seed of the outlier injection (default 0; only with --inject-outliers; a sim: team's "
                        "own seed is sim:seed=N)")
    r.add_argument("--noise", choices=("correlated", "white"), default=None,
                   help="MRCLAM / TIERS noise model for every method, from --noise-params: 'white' = per-sample robust "
                        "sigmas; 'correlated' (default) = inflated for the identified time correlation of the "
                        "errors, which makes the covariances consistent (a sim: team has its own, exact one)")
    r.add_argument("--noise-params", type=_noise_params, default=None, metavar="FILE.json", help=NOISE_PARAMS_HELP)
    r.add_argument("--eval-hz", type=positive_float, default=None,
                   help="evaluation (and iSAM2 update) rate in Hz (default 1)")
    r.add_argument("--time-limit", type=positive_float, default=None, metavar="S",
                   help="use only the first S seconds (default: all)")
    r.add_argument("--no-progress", action="store_true", help="no progress bars (default: shown on stderr)")
    r.add_argument("--session", type=positive_int, default=None, metavar="N",
                   help="a server log only: replay its session N (1, 2, ...; default the last). A session is one "
                        "shared graph: a server restarted on its log continues the last or opens a new one "
                        "(fleetloc serve --session)")
    _add_graph_option(r)
    r.add_argument("--rerun", metavar="FILE.rrd", help="write a rerun recording: trajectories, truth (and for a server "
                                                       "log: covariance ellipses, measurement lines, frames)")
    r.add_argument("--rerun-serve", action="store_true",
                   help="serve the rerun web viewer with the same recording and print its URL (default: off)")
    r.set_defaults(func=cmd_replay)

    rp = sub.add_parser("report", help="accuracy comparison reports (each reproduces a set of claimed numbers)")
    rsub = rp.add_subparsers(dest="report_kind", required=True)
    rm = rsub.add_parser("mrclam", help="both MRCLAM modes, clean and with misassociations: every method, "
                                        "ratios to the EKF, outlier growth (DIR/summary.md, DIR/summary.json)")
    rm.add_argument("source", nargs="?", default=None,
                    help=f"MRCLAM directory or sample:mrclam6 (default {MRCLAM_DS6}, {DATA_DEFAULT_HELP})")
    _add_comparison_options(rm, "out/report-mrclam")
    rt = rsub.add_parser("tiers", help="both TIERS UWB modes, clean and with misassociated ranges: every method, "
                                       "ratios to the EKF, outlier growth (DIR/summary.md, DIR/summary.json)")
    rt.add_argument("source", nargs="?", default=None,
                    help=f"a TIERS .pyfg file or sample:tiers (its first 60 s, embedded) (default {TIERS_PYFG}, "
                         f"{DATA_DEFAULT_HELP})")
    _add_comparison_options(rt, "out/report-tiers")
    from fleetloc.tools import report_dmls, report_homography, report_stereo

    report_dmls.register(rsub)
    report_homography.register(rsub)
    report_stereo.register(rsub)

    from fleetloc.tools import demo, serve, simulate

    from fleetloc.tools import eval_detector, make_certs, secure_router, train_detector

    serve.register(sub)
    simulate.register(sub)
    demo.register(sub)
    secure_router.register(sub)
    make_certs.register(sub)
    train_detector.register(sub)
    eval_detector.register(sub)
    sc = sub.add_parser("schema", help="print the JSON Schema of an observation kind (what robots publish)")
    sc.add_argument("kind", nargs="?", help="kind (default: list the kinds)")
    sc.set_defaults(func=cmd_schema)

    b = sub.add_parser("bench", help="speed benchmarks (side by side with a baseline, reported as ratios)")
    bsub = b.add_subparsers(dest="bench", required=True)
    br = bsub.add_parser("replay", help="isam2 replay speed: real-time factor and overhead vs a raw gtsam loop",
                         description="isam2 replay speed of SOURCE: fleetloc's replay against the same iSAM2 calls "
                                     "in a plain gtsam loop (tools/bench_replay.py says how); prints the JSON")
    br.add_argument("source", help="MRCLAM directory, sample:mrclam6 or a sim: team (as for replay)")
    br.add_argument("--mode", choices=("relative", "landmarks"), default="landmarks",
                    help="as for replay (default %(default)s)")
    br.add_argument("--json", metavar="OUT.json", help="also write the results here")
    br.add_argument("--repeats", type=positive_int, default=3,
                    help="timed runs of each side, alternating; the minimum is kept (default %(default)s)")
    br.add_argument("--eval-hz", type=positive_float, default=1.0,
                    help="evaluation (and iSAM2 update) rate in Hz (default %(default)s)")
    br.set_defaults(func=cmd_bench_replay)
    from fleetloc.tools import bench_batch, bench_flood, bench_graph, bench_load

    bench_load.register(bsub)
    bench_flood.register(bsub)
    bench_graph.register(bsub)
    bench_batch.register(bsub)
    finish_commands(p)
    return p


def main(argv: list[str] | None = None) -> int:
    return run_parsed(build_parser().parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
