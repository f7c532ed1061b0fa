"""`fleetloc` command line: parse, wire, run (no algorithms here).

    fleetloc replay SOURCE [--mode relative|landmarks] [--methods isam2,batch,ekf,deadreckoning]
                           [--report DIR] [--inject-outliers F --seed N]
    fleetloc bench replay SOURCE --json OUT.json
    fleetloc bench batch [--datasets ...]

SOURCE is an MRCLAM dataset directory, `sample:mrclam6` (the embedded excerpt), or a .g2o file.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

from fleetloc.factors.errors import FleetlocError

EPILOG = """examples:
  fleetloc demo                                    # server + simulated team on loopback, then the report
  fleetloc serve & fleetloc simulate --robots 5 --speed 4 ; fleetloc replay fleetloc-log --report out/live
  fleetloc report dmls | homography | stereo | mrclam --report DIR
  fleetloc replay sample:mrclam6 --report out/sample
  fleetloc replay ../shared/data/mrclam/MRCLAM_Dataset6 --mode landmarks --report out/ds6-landmarks
  fleetloc replay ../shared/data/mrclam/MRCLAM_Dataset6 --inject-outliers 0.1 --seed 1 --report out/ds6-outliers
  fleetloc replay ../shared/data/posegraph_sesync/intel.g2o
  fleetloc replay "sim:robots=5,duration_s=120,seed=1" --methods isam2,isam2_known_starts,ekf  # exact noise model
  fleetloc bench replay ../shared/data/mrclam/MRCLAM_Dataset6 --json bench.json
"""


def _progress(enabled: bool):
    if not enabled:
        return None
    from tqdm import tqdm

    def wrap(iterable, label: str, total: int):
        return tqdm(iterable, desc=f"{label:>13}", total=total, unit="obs", unit_scale=True, leave=False,
                    mininterval=0.5, file=sys.stderr)

    return wrap


def _methods(text: str) -> tuple[str, ...]:
    from fleetloc.estimator.replay import METHODS

    names = tuple(m.strip() for m in text.split(",") if m.strip())
    unknown = [m for m in names if m not in METHODS]
    if unknown or not names:
        raise argparse.ArgumentTypeError(f"unknown method(s) {unknown}; choose from {', '.join(METHODS)}")
    return names


def _graph_option(text: str) -> tuple[str, object]:
    from fleetloc.estimator.graph_config import parse_override

    try:
        return parse_override(text)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def _graph_overrides(pairs: list[tuple[str, object]] | None) -> dict[str, object]:
    return dict(pairs or ())


def _add_graph_option(parser: argparse.ArgumentParser) -> None:
    """--graph NAME=VALUE (repeatable), for every command that runs the graph methods."""
    parser.add_argument("--graph", type=_graph_option, action="append", metavar="NAME=VALUE",
                        help="change a GraphConfig field for the graph methods, e.g. gate_cross_covariance=false "
                             "or robust_k=2 (repeatable; VALUE is JSON or a plain string; "
                             "estimator/graph_config.py says what each field does and what it was measured to do)")


def _seeds(text: str) -> tuple[int, ...]:
    """A comma-separated list of distinct integer seeds."""
    try:
        seeds = tuple(int(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"--seeds {text!r}: integers separated by commas, e.g. 1,2,3") from None
    if not seeds or len(set(seeds)) != len(seeds):
        raise argparse.ArgumentTypeError(f"--seeds {text!r}: one or more distinct integers, e.g. 1,2,3")
    return seeds


def load_source(source: str, mode: str, time_limit_s: float | None = None, noise_model: str = "correlated"):
    """An MRCLAM directory, `sample:mrclam6` or a `sim:` team -> a replay source
    (estimator.replay.ReplaySource)."""
    from fleetloc.datasets.mrclam import load_mrclam
    from fleetloc.datasets.sim_source import is_sim_source, load_sim

    if is_sim_source(source):
        try:
            return load_sim(source, mode, time_limit_s)
        except ValueError as e:
            raise FleetlocError(str(e)) from None
    path = Path(source)
    if source.startswith("sample:") or (path.is_dir() and (any(path.glob("Barcodes.dat*")))):
        return load_mrclam(source, mode, time_limit_s=time_limit_s, noise_model=noise_model)
    if path.is_dir():
        raise FleetlocError(f"{source}: not an MRCLAM dataset directory (no Barcodes.dat)")
    if not path.exists():
        raise FleetlocError(f"{source}: no such file or directory (or use sample:mrclam6, or sim: for a simulated team)")
    raise FleetlocError(f"{source}: unsupported source type {path.suffix or '(none)'}; "
                        "expected an MRCLAM directory, sample:mrclam6, sim:[OPTIONS] or a .g2o file")


def cmd_replay(args: argparse.Namespace) -> int:
    if args.source.endswith(".g2o"):
        return _replay_g2o(args)
    from fleetloc.transports.wal import has_log

    if args.source.endswith(".mcap") or (Path(args.source).is_dir() and has_log(args.source)):
        from fleetloc.tools.replay_log import report_log

        methods = tuple(m for m in args.methods if m != "isam2_known_starts")
        report_log(args.source, args.report, methods=methods, eval_hz=args.eval_hz,
                   progress=_progress(not args.no_progress))
        if args.rerun or args.rerun_serve:
            from fleetloc.transports.rerun_log import render_log
            from fleetloc.transports.rerun_sink import RerunSink

            sink = RerunSink(args.rerun, serve=args.rerun_serve)
            drawn = render_log(args.source, sink)
            sink.close()
            print(f"rerun: {drawn} -> {args.rerun or sink.viewer_url}", file=sys.stderr)
        return 0
    run_replay(args.source, args.mode, args.methods, args.report, noise=args.noise, eval_hz=args.eval_hz,
               outliers=args.inject_outliers, seed=args.seed, time_limit_s=args.time_limit,
               progress=not args.no_progress, rerun=args.rerun, rerun_serve=args.rerun_serve,
               graph=_graph_overrides(args.graph))
    return 0


def run_replay(source: str, mode: str, methods: tuple[str, ...], report_dir: str | None, *, noise: str = "correlated",
               eval_hz: float = 1.0, outliers: float = 0.0, seed: int = 0, time_limit_s: float | None = None,
               progress: bool = True, rerun: str | None = None, rerun_serve: bool = False,
               graph: dict[str, object] | None = None) -> dict[str, dict]:
    """Load, (optionally) inject outliers, replay every method, print the table, write the report.
    `graph`: GraphConfig fields to change for isam2 / batch / isam2_known_starts (the defaults else).

    Returns the metrics per method (what report.json holds per method, without timing)."""
    from fleetloc.datasets.outliers import inject_outliers
    from fleetloc.estimator.metrics import evaluate
    from fleetloc.estimator.replay import ReplayOptions, eval_stamps, replay

    data = load_source(source, mode, time_limit_s, noise)
    n_injected = 0
    if outliers:
        landmarks = sorted(data.landmarks) if mode == "landmarks" else []
        data.observations, n_injected = inject_outliers(data.observations, outliers, seed,
                                                        sorted(data.initial_poses), landmarks)
    noise = getattr(data, "noise_model", noise)  # a simulated team's is its own, exact one
    print(f"{data.source}: mode {mode}, noise {noise}, {data.duration_s:.0f} s, {len(data.observations)} observations"
          + (f", {n_injected} outliers injected (seed {seed})" if outliers else ""), file=sys.stderr)
    from fleetloc.estimator.graph_config import GraphConfig

    config = GraphConfig(**graph) if graph else None
    results = replay(data, ReplayOptions(methods=methods, eval_hz=eval_hz, graph=config, progress=_progress(progress)))
    stamps = eval_stamps(data.start_ns, data.end_ns, eval_hz)
    metrics = {r.name: evaluate(r.trajectories, data.truth, eval_stamps_ns=stamps) for r in results}
    _print_table(results, metrics, data.duration_s)
    if rerun or rerun_serve:
        from fleetloc.transports.rerun_sink import RerunSink

        sink = RerunSink(rerun, serve=rerun_serve)
        for robot, traj in data.truth.items():
            sink.log_trajectory(robot, traj, source="truth")
        for res in results:
            for robot, traj in res.trajectories.items():
                sink.log_trajectory(robot, traj, source=res.name)
        sink.close()
    if report_dir:
        from fleetloc.transports.report import write_report

        graph_given = data.reference_robot or "none (the landmarks' frame is the reference)"
        extra = {"start_poses_given": {"isam2": graph_given, "batch": graph_given, "isam2_known_starts": "all robots",
                                       "ekf": "all robots", "ekf_body": "all robots", "deadreckoning": "all robots"},
                 "dataset_stats": getattr(data, "stats", {}), "eval_hz": eval_hz, "noise_model": noise,
                 "outliers": {"fraction": outliers, "seed": seed, "injected": n_injected},
                 "graph_overrides": dict(graph or {})}
        write_report(report_dir, data.source, mode, data.duration_s, results, data.truth, metrics, extra)
        print(f"report written to {report_dir}/report.md", file=sys.stderr)
    return metrics


def cmd_report_mrclam(args: argparse.Namespace) -> int:
    from fleetloc.transports.summary import outlier_runs, write_summary

    seeds = args.seeds or (args.seed,)
    graph = _graph_overrides(args.graph)
    runs: dict[str, dict] = {}
    for mode in ("relative", "landmarks"):
        # (run label, folder, outlier fraction, seed)
        plan = [("clean", "clean", 0.0, seeds[0])]
        plan += [(label, folder, args.inject_outliers, s) for s, label, folder in outlier_runs(seeds)]
        for label, folder, fraction, seed in plan:
            runs[f"{mode}/{label}"] = run_replay(
                args.source, mode, args.methods, f"{args.report}/{mode}-{folder}", noise=args.noise,
                outliers=fraction, seed=seed, time_limit_s=args.time_limit, progress=not args.no_progress,
                graph=graph)
    write_summary(args.report, args.source, args.noise, args.inject_outliers, seeds, runs, graph_overrides=graph)
    print(Path(args.report, "summary.md").read_text())
    return 0


def _print_table(results, metrics, duration_s: float) -> None:
    print(f"{'method':<20}{'ATE [m]':>9}{'head [deg]':>11}{'pair [m]':>10}{'NEES':>8}{'cover':>7}{'wall [s]':>10}{'x RT':>8}")
    for r in results:
        m = metrics[r.name]

        def f(v, d=3):
            return "-" if v is None else f"{v:.{d}f}"

        print(f"{r.name:<20}{f(m['ate_rmse_m']):>9}{f(m['heading_rmse_deg'], 2):>11}{f(m['pairwise_rmse_m']):>10}"
              f"{f(m['nees'], 2):>8}{f(m['coverage'], 2):>7}{r.wall_s:>10.2f}{duration_s / max(r.wall_s, 1e-9):>8.0f}")


def _replay_g2o(args: argparse.Namespace) -> int:
    from fleetloc.estimator.g2o_replay import replay_g2o

    methods = tuple(m for m in args.methods if m in ("batch", "isam2")) or ("batch",)
    out = replay_g2o(args.source, methods=methods)
    print(json.dumps(out, indent=2, default=str))
    if args.report:
        Path(args.report).mkdir(parents=True, exist_ok=True)
        (Path(args.report) / "report.json").write_text(json.dumps(out, indent=2, default=str))
    return 0


def cmd_bench_replay(args: argparse.Namespace) -> int:
    from fleetloc.tools.bench_replay import run_bench

    out = run_bench(args.source, args.mode, repeats=args.repeats, eval_hz=args.eval_hz)
    print(json.dumps(out, indent=2))
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=2))
    return 0


def cmd_bench_batch(args: argparse.Namespace) -> int:
    from fleetloc.tools import bench_batch

    return bench_batch.main(args.rest)


def cmd_schema(args: argparse.Namespace) -> int:
    from fleetloc.factors.codec import KINDS, json_schema

    if not args.kind:
        print("\n".join(KINDS))
        return 0
    if args.kind not in KINDS:
        raise FleetlocError(f"unknown kind {args.kind!r}; known: {', '.join(KINDS)}")
    print(json.dumps(json_schema(args.kind), indent=2))
    return 0


def build_parser() -> argparse.ArgumentParser:
    from fleetloc.estimator.replay import DEFAULT_METHODS

    p = argparse.ArgumentParser(prog="fleetloc", description=(
        "fleetloc fuses what robots observe of themselves and each other (odometry, ranges, bearings, "
        "relative poses, landmarks) into one shared GTSAM pose graph solved incrementally with iSAM2, and "
        "compares it with the classic baselines on the same data."),
                                formatter_class=argparse.RawDescriptionHelpFormatter, epilog=EPILOG)
    p.add_argument("-v", "--verbose", action="store_true", help="log warnings about skipped rows etc.")
    sub = p.add_subparsers(dest="command", required=True)

    r = sub.add_parser("replay", help="re-estimate a dataset offline with every method and compare",
                       formatter_class=argparse.RawDescriptionHelpFormatter, epilog=EPILOG)
    r.add_argument("source", help="MRCLAM directory, sample:mrclam6, a .g2o pose graph, a fleetloc server log "
                                  "(.mcap file or log directory: re-estimated exactly as the server applied it), "
                                  "or a simulated team with an exact noise model: sim: or "
                                  "sim:robots=5,duration_s=120,seed=0,landmarks=4 (datasets/sim_source.py)")
    r.add_argument("--mode", choices=("relative", "landmarks"), default="relative",
                   help="relative: odometry + robot-robot only, robot1's start known; landmarks: also "
                        "landmark measurements with known landmarks, no start pose known (default relative)")
    r.add_argument("--methods", type=_methods, default=DEFAULT_METHODS,
                   help=f"comma-separated, default {','.join(DEFAULT_METHODS)}; also isam2_known_starts "
                        "(isam2 handed every true start pose, like the baselines: an ablation) and ekf_body "
                        "(the classic body-frame EKF; ekf is the world-frame, invariant one)")
    r.add_argument("--report", metavar="DIR", help="write report.json, report.md, PNG plots and TUM files here")
    r.add_argument("--inject-outliers", type=float, default=0.0, metavar="FRACTION",
                   help="replace this fraction of inter-robot/landmark measurements by misassociations")
    r.add_argument("--seed", type=int, default=0, help="seed of the outlier injection (default 0)")
    r.add_argument("--noise", choices=("correlated", "white"), default="correlated",
                   help="noise model identified from the data for every method: 'white' = per-sample robust "
                        "sigmas; 'correlated' (default) = inflated for the identified time correlation of the "
                        "errors, which makes the covariances consistent (MRCLAM; a sim: team has its own)")
    r.add_argument("--eval-hz", type=float, default=1.0, help="evaluation (and iSAM2 update) rate, default 1 Hz")
    r.add_argument("--time-limit", type=float, default=None, metavar="S", help="use only the first S seconds")
    r.add_argument("--no-progress", action="store_true", help="no progress bars")
    _add_graph_option(r)
    r.add_argument("--rerun", metavar="FILE.rrd", help="write a rerun recording: trajectories, truth (and for a server "
                                                       "log: covariance ellipses, measurement lines, frames)")
    r.add_argument("--rerun-serve", action="store_true", help="serve the rerun web viewer (prints its URL)")
    r.set_defaults(func=cmd_replay)

    rp = sub.add_parser("report", help="accuracy comparison reports (each reproduces a set of claimed numbers)")
    rsub = rp.add_subparsers(dest="report_kind", required=True)
    rm = rsub.add_parser("mrclam", help="both MRCLAM modes, clean and with misassociations: every method, "
                                        "ratios to the EKF, outlier growth (DIR/summary.md, DIR/summary.json)")
    rm.add_argument("source", nargs="?", default="../shared/data/mrclam/MRCLAM_Dataset6",
                    help="MRCLAM directory or sample:mrclam6 (default ../shared/data/mrclam/MRCLAM_Dataset6)")
    rm.add_argument("--report", metavar="DIR", default="out/report-mrclam", help="output folder")
    rm.add_argument("--methods", type=_methods, default=DEFAULT_METHODS + ("isam2_known_starts", "ekf_body"),
                    help="comma-separated (default: %(default)s); ratios are to ekf, the world-frame EKF, "
                         "and ekf_body is the classic body-frame one")
    rm.add_argument("--noise", choices=("correlated", "white"), default="correlated")
    rm.add_argument("--inject-outliers", type=float, default=0.1, metavar="FRACTION")
    seeding = rm.add_mutually_exclusive_group()
    seeding.add_argument("--seed", type=int, default=1, help="seed of the outlier run (default 1)")
    seeding.add_argument("--seeds", type=_seeds, default=None, metavar="N,N,...",
                    help="outlier runs at each of these seeds (replaces --seed): the summary shows the ATE "
                         "growth at each and the worst")
    rm.add_argument("--time-limit", type=float, default=None, metavar="S", help="use only the first S seconds")
    rm.add_argument("--no-progress", action="store_true")
    _add_graph_option(rm)
    rm.set_defaults(func=cmd_report_mrclam)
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
    br = bsub.add_parser("replay", help="isam2 replay speed: real-time factor and overhead vs a raw gtsam loop")
    br.add_argument("source")
    br.add_argument("--mode", choices=("relative", "landmarks"), default="landmarks")
    br.add_argument("--json", metavar="OUT.json")
    br.add_argument("--repeats", type=int, default=3)
    br.add_argument("--eval-hz", type=float, default=1.0)
    br.set_defaults(func=cmd_bench_replay)
    from fleetloc.tools import bench_graph, bench_load

    bench_load.register(bsub)
    bench_graph.register(bsub)
    bb = bsub.add_parser("batch", help="batch LM on g2o pose graphs vs the optimum (see --help of bench_batch)")
    bb.add_argument("rest", nargs=argparse.REMAINDER)
    bb.set_defaults(func=cmd_bench_batch)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.WARNING if args.verbose else logging.ERROR, format="%(levelname)s %(message)s")
    try:
        return args.func(args)
    except FleetlocError as exc:
        print(f"fleetloc: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
