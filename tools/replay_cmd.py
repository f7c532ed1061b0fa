"""`fleetloc replay SOURCE` and `fleetloc report mrclam`: which options a source takes, loading,
outlier injection, every method, the table, the report."""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

from fleetloc.factors.errors import FleetlocError
from fleetloc.tools.commands import MRCLAM_DS6, TIERS_PYFG, check_writable_dir, check_writable_file, data_default
from fleetloc.tools.progress import progress_bar
from fleetloc.tools.replay_g2o import replay_g2o_command
from fleetloc.tools.sources import load_source, source_kind


def _graph_overrides(pairs: list[tuple[str, object]] | None) -> dict[str, object]:
    return dict(pairs or ())


def _graph_config(graph: dict[str, object] | None):
    """The GraphConfig of the --graph overrides (None: the defaults); a bad value is GraphConfig's
    ValidationError naming the field and the value (the CLI checked them together when parsing)."""
    from fleetloc.estimator.graph_config import GraphConfig

    return GraphConfig(**graph) if graph else None


#: replay options (flag, dest) a source kind would ignore, and why: given, they are refused
_NOT_FOR = {
    "g2o": ((("--mode", "mode"), ("--inject-outliers", "inject_outliers"), ("--seed", "seed"), ("--noise", "noise"),
             ("--noise-params", "noise_params"), ("--eval-hz", "eval_hz"), ("--time-limit", "time_limit"),
             ("--graph", "graph"), ("--rerun", "rerun"), ("--rerun-serve", "rerun_serve")),
            "a .g2o pose graph is solved whole by batch and isam2 (estimator/g2o_replay.py), with its own "
            "information matrices; only --methods batch,isam2 and --report apply"),
    "log": ((("--mode", "mode"), ("--inject-outliers", "inject_outliers"), ("--seed", "seed"), ("--noise", "noise"),
             ("--noise-params", "noise_params"), ("--time-limit", "time_limit"), ("--graph", "graph")),
            "a server log is re-estimated whole, exactly as the server applied it, with the server's logged "
            "configuration"),
    "sim": ((("--noise", "noise"), ("--noise-params", "noise_params")),
            "a sim: team is replayed with its own, exact noise model"),
}
_WHAT = {"g2o": "a .g2o source", "log": "a server log", "sim": "a sim: source", "mrclam": "this source",
         "tiers": "a TIERS .pyfg file"}


def _given(args: argparse.Namespace, dest: str) -> bool:
    value = getattr(args, dest, None)
    return value is not None and value is not False


def _shown(value: object) -> str:
    if isinstance(value, list):  # --graph pairs
        return " ".join(f"{k}={json.dumps(v) if not isinstance(v, str) else v}" for k, v in value)
    if isinstance(value, tuple):
        return ",".join(map(str, value))
    if isinstance(value, float):
        return f"{value:g}"
    return "" if value is True else str(value)


def _refuse_ignored(args: argparse.Namespace, kind: str) -> None:
    """Options this kind of source would silently ignore are an error naming them."""
    flags, why = _NOT_FOR.get(kind, ((), ""))
    for flag, dest in flags:
        if _given(args, dest):
            shown = _shown(getattr(args, dest))
            raise FleetlocError(f"{flag}{' ' + shown if shown else ''}: not for {_WHAT[kind]}: {why}")
    if args.methods is not None:
        if kind == "g2o":
            other = [m for m in args.methods if m not in ("batch", "isam2")]
            if other:
                raise FleetlocError(f"--methods {','.join(args.methods)}: a .g2o pose graph runs only batch and "
                                    f"isam2, not {', '.join(other)}")
        if kind == "log" and "isam2_known_starts" in args.methods:
            raise FleetlocError(f"--methods {','.join(args.methods)}: isam2_known_starts is not for a server log "
                                "(its isam2 is the server's own run, given the reference robot's start)")
    if kind in ("mrclam", "sim", "tiers") and args.seed is not None and args.inject_outliers is None:
        tip = f" (the simulated team's seed is sim:seed={args.seed})" if kind == "sim" else ""
        raise FleetlocError(f"--seed {args.seed}: seeds only --inject-outliers, which is not given{tip}")


def _check_outputs(args: argparse.Namespace) -> None:
    """Outputs that cannot be written are an error now, before any method runs."""
    if getattr(args, "report", None):
        check_writable_dir("--report", args.report)
    if getattr(args, "rerun", None):
        check_writable_file("--rerun", args.rerun)


def cmd_replay(args: argparse.Namespace) -> int:
    from fleetloc.estimator.replay import DEFAULT_METHODS

    kind = source_kind(args.source)
    _refuse_ignored(args, kind)
    _check_outputs(args)
    if kind == "g2o":
        return replay_g2o_command(args)
    methods = args.methods or DEFAULT_METHODS
    eval_hz = 1.0 if args.eval_hz is None else args.eval_hz
    if kind == "log":
        return _replay_log(args, methods, eval_hz)
    run_replay(args.source, args.mode or "relative", methods, args.report, noise=args.noise or "correlated",
               eval_hz=eval_hz, outliers=args.inject_outliers or 0.0, seed=args.seed or 0,
               time_limit_s=args.time_limit, progress=not args.no_progress, rerun=args.rerun,
               rerun_serve=args.rerun_serve, graph=_graph_overrides(args.graph), noise_params=args.noise_params)
    return 0


def _replay_log(args: argparse.Namespace, methods: tuple[str, ...], eval_hz: float) -> int:
    from fleetloc.tools.replay_log import report_log

    report_log(args.source, args.report, methods=methods, eval_hz=eval_hz, progress=progress_bar(not args.no_progress),
               session=getattr(args, "session", None))
    if args.rerun or args.rerun_serve:
        from fleetloc.transports.rerun_log import render_log
        from fleetloc.transports.rerun_sink import RerunSink

        sink = RerunSink(args.rerun, serve=args.rerun_serve)
        drawn = render_log(args.source, sink)
        sink.close()
        print(f"rerun: {drawn} -> {args.rerun or sink.viewer_url}", file=sys.stderr)
    return 0


def run_replay(source: str, mode: str, methods: tuple[str, ...], report_dir: str | None, *, noise: str = "correlated",
               eval_hz: float = 1.0, outliers: float = 0.0, seed: int = 0, time_limit_s: float | None = None,
               progress: bool = True, rerun: str | None = None, rerun_serve: bool = False,
               graph: dict[str, object] | None = None, warn: bool = True,
               noise_params: str | None = None) -> dict[str, dict]:
    """Load, (optionally) inject outliers, replay every method, print the table, write the report.
    `graph`: GraphConfig fields to change for isam2 / batch / isam2_known_starts (the defaults else).
    `warn`: print the one-line warning about the rows the loader skipped. `noise_params`: an MRCLAM
    NoiseParams JSON file instead of DS6's (datasets/noise/mrclam6.json).

    Returns the metrics per method (what report.json holds per method, without timing)."""
    from fleetloc.datasets.outliers import inject_outliers
    from fleetloc.estimator.metrics import evaluate
    from fleetloc.estimator.replay import ReplayOptions, eval_stamps, replay

    config = _graph_config(graph)
    data = load_source(source, mode, time_limit_s, noise, warn=warn, noise_params=noise_params)
    n_injected = 0
    if outliers:
        landmarks = sorted(data.landmarks) if mode == "landmarks" else []
        data.observations, n_injected = inject_outliers(data.observations, outliers, seed,
                                                        sorted(data.initial_poses), landmarks)
    # a simulated team's model is its own, exact one; a dataset's is named by its loader, or is the
    # --noise-params file taken --noise correlated or white
    noise = f"{noise} ({noise_params})" if noise_params else getattr(data, "noise_model", noise)
    print(f"{data.source}: mode {mode}, noise {noise}, {data.duration_s:.0f} s, {len(data.observations)} observations"
          + (f", {n_injected} outliers injected (seed {seed})" if outliers else ""), file=sys.stderr)
    results = replay(data, ReplayOptions(methods=methods, eval_hz=eval_hz, graph=config, progress=progress_bar(progress)))
    stamps = eval_stamps(data.start_ns, data.end_ns, eval_hz)
    metrics = {r.name: evaluate(r.trajectories, data.truth, eval_stamps_ns=stamps) for r in results}
    print_table(results, metrics, data.duration_s)
    print_links(results, data.truth, data.start_ns)
    _warn_batch(results)
    if metrics and all(m.get("ate_rmse_m") is None for m in metrics.values()):
        print(f"fleetloc: warning: nothing could be scored: {len(stamps)} evaluation stamp(s) in "
              f"{data.duration_s:.1f} s at --eval-hz {eval_hz:g} (a longer --time-limit or a higher --eval-hz "
              "gives more)", file=sys.stderr)
    if rerun or rerun_serve:
        from fleetloc.transports.rerun_sink import RerunSink

        sink = RerunSink(rerun, serve=rerun_serve)
        for robot, traj in data.truth.items():
            sink.log_trajectory(robot, traj, source="truth")
        for res in results:
            for robot, traj in res.trajectories.items():
                sink.log_trajectory(robot, traj, source=res.name)
        sink.close()
        print(f"rerun: {len(results)} methods and the truth -> {rerun or sink.viewer_url}", file=sys.stderr)
    if report_dir:
        from fleetloc.transports.report import write_report

        graph_given = data.reference_robot or "none (the landmarks' frame is the reference)"
        given = {"isam2": graph_given, "batch": graph_given}
        extra = {"start_poses_given": {r.name: given.get(r.name, "all robots") for r in results},
                 "dataset_stats": getattr(data, "stats", {}), "eval_hz": eval_hz, "noise_model": noise,
                 "outliers": {"fraction": outliers, "seed": seed, "injected": n_injected},
                 "graph_overrides": dict(graph or {})}
        write_report(report_dir, data.source, mode, data.duration_s, results, data.truth, metrics, extra,
                     landmarks=getattr(data, "landmarks", None) if mode == "landmarks" else None,
                     start_ns=data.start_ns)
        print(f"report written to {report_dir}/report.md", file=sys.stderr)
    return metrics


def _warn_batch(results) -> None:
    """One warning line each when the batch re-solve covered only a bounded window or stopped at its
    iteration limit (its row in the table is then not the whole run's converged MAP)."""
    for r in results:
        if r.name != "batch":
            continue
        if r.info.get("window_only"):
            print(f"fleetloc: warning: batch re-solved only the window: {r.info['window_only']} (run it without "
                  "--graph lag_s for the whole run)", file=sys.stderr)
        if r.info.get("converged") is False:
            print(f"fleetloc: warning: batch stopped at its {r.info['iterations']}-iteration limit before "
                  "converging", file=sys.stderr)


#: `fleetloc report KIND`: the source each comparison report defaults to
REPORT_SOURCES = {"mrclam": MRCLAM_DS6, "tiers": TIERS_PYFG}


def cmd_report_comparison(args: argparse.Namespace) -> int:
    """`fleetloc report mrclam|tiers`: both modes of one team, clean and with misassociations."""
    from fleetloc.transports.summary import outlier_runs, write_summary

    source = args.source or data_default(REPORT_SOURCES[args.report_kind])
    _check_report_source(source, args.report_kind)
    check_writable_dir("--report", args.report)
    seeds = args.seeds or (args.seed,)
    graph = _graph_overrides(args.graph)
    _graph_config(graph)
    runs: dict[str, dict] = {}
    for mode in ("relative", "landmarks"):
        # (run label, folder, outlier fraction, seed)
        plan = [("clean", "clean", 0.0, seeds[0])]
        plan += [(label, folder, args.inject_outliers, s) for s, label, folder in outlier_runs(seeds)]
        for label, folder, fraction_, seed in plan:
            runs[f"{mode}/{label}"] = run_replay(
                source, mode, args.methods, f"{args.report}/{mode}-{folder}", noise=args.noise,
                outliers=fraction_, seed=seed, time_limit_s=args.time_limit, progress=not args.no_progress,
                graph=graph, warn=not runs, noise_params=args.noise_params)  # the same files: skipped rows said once
    noise = f"{args.noise} ({args.noise_params})" if args.noise_params else args.noise
    write_summary(args.report, source, noise, args.inject_outliers, seeds, runs, graph_overrides=graph,
                  title=f"fleetloc report {args.report_kind}", time_limit_s=args.time_limit)
    print(Path(args.report, "summary.md").read_text())
    return 0


def _check_report_source(source: str, report_kind: str) -> None:
    """Before anything is written: `source` exists and is the data of `fleetloc report report_kind`
    (a .pyfg or sample:tiers for tiers, an MRCLAM folder or sample:mrclam6 for mrclam); FleetlocError
    naming the source and, for the other report's data, the command to use."""
    embedded = source.startswith("sample:")
    if not embedded and not Path(source).exists():
        raise FleetlocError(f"{source}: no such file or directory")
    kind = source_kind(source)
    if kind == "mrclam" and not embedded and not Path(source, "Barcodes.dat").is_file():
        kind = "unknown"  # what load_source refuses as "not an MRCLAM dataset directory"
    if kind == report_kind:
        return
    if kind in REPORT_SOURCES:
        raise FleetlocError(f"{source} is {kind.upper()} data: use `fleetloc report {kind}`")
    wanted = "a TIERS .pyfg file or sample:tiers" if report_kind == "tiers" else "an MRCLAM dataset folder or sample:mrclam6"
    raise FleetlocError(f"{source}: not {wanted}")


def print_links(results, truth, start_ns: int) -> None:
    """One line per graph method with links (estimator.links): when each robot joined the reference
    frame (in the order they joined) and, with truth, its ref_T_odom's error (position m / heading deg)."""
    from fleetloc.estimator.links import score_links

    for r in results:
        links = r.info.get("links")
        if not links or all(link["by"] == "start given" for link in links.values()):
            continue
        parts = []
        for robot, link in score_links(links, truth, start_ns).items():  # in the order they joined
            if link["by"] == "start given":
                parts.append(f"{robot} start given")
                continue
            part = f"{robot} at {link['linked_at_s']:.1f} s by {link['by']}"
            if link["error_m"] is not None:
                part += f", start frame off {link['error_m']:.3f} m / {link['error_deg']:+.1f} deg"
                if link["sigma"] is not None:
                    part += f" (1-sigma {math.hypot(*link['sigma'][:2]):.3f} m / {math.degrees(link['sigma'][2]):.1f} deg)"
            parts.append(part)
        print(f"{r.name} joined the reference frame: " + "; ".join(parts))


def print_table(results, metrics, duration_s: float) -> None:
    print(f"{'method':<20}{'ATE [m]':>9}{'head [deg]':>11}{'pair [m]':>10}{'NEES':>8}{'cover':>7}{'wall [s]':>10}{'x RT':>8}")
    for r in results:
        m = metrics[r.name]

        def f(v, d=3):
            return "-" if v is None else f"{v:.{d}f}"

        print(f"{r.name:<20}{f(m['ate_rmse_m']):>9}{f(m['heading_rmse_deg'], 2):>11}{f(m['pairwise_rmse_m']):>10}"
              f"{f(m['nees'], 2):>8}{f(m['coverage'], 2):>7}{r.wall_s:>10.2f}{duration_s / max(r.wall_s, 1e-9):>8.0f}")
