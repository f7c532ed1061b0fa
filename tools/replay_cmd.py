"""`fleetloc replay SOURCE`: which options a source takes, then the replay (tools.app.replay; a
.g2o pose graph: tools.replay_g2o, a server log: tools.replay_log) and what it shows: the source
line, the table of every method, how each robot joined the reference frame, the warnings, the
rerun recording and the report folder."""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys

from fleetloc.factors.errors import FleetlocError
from fleetloc.tools.commands import (EPILOG, check_writable_dir, check_writable_file, fraction, non_negative_int,
                                     positive_float, positive_int)
from fleetloc.tools.app.cluster import add_cluster_option
from fleetloc.tools.options import NOISE_PARAMS_HELP, add_graph_option, faults, methods, noise_params
from fleetloc.tools.progress import progress_bar
from fleetloc.tools.replay_g2o import replay_g2o_command
from fleetloc.tools.replay_logs import replay_logs_command
from fleetloc.tools.sources import source_kind


def register(subparsers) -> None:
    """Add `replay` to the fleetloc commands."""
    from fleetloc.estimator.replay import DEFAULT_METHODS

    r = subparsers.add_parser("replay", help="re-estimate a dataset offline with every method and compare",
                       formatter_class=argparse.RawDescriptionHelpFormatter, epilog=EPILOG)
    r.add_argument("source", help="MRCLAM directory, sample:mrclam6, a TIERS UWB .pyfg file (four robots, "
                                  "odometry and ranges only: robots link by range-only alignment; sample:tiers: "
                                  "its first 60 s, embedded), a .g2o pose "
                                  "graph, a fleetloc server log "
                                  "(.mcap file or log directory: re-estimated exactly as the server applied it), "
                                  "a folder of server logs (each replayed, one summary table; --cluster runs them "
                                  "as Dask tasks), "
                                  "or a simulated team with an exact noise model: sim: or sim:NAME=VALUE,... with "
                                  "robots (default 5), duration_s (120), seed (0), landmarks (4, --mode landmarks "
                                  "only), ranges_only (0; 1: ranges alone, a UWB-like team), e.g. "
                                  "sim:robots=5,duration_s=120,seed=0 (datasets/sim_source.py), or a rosbag2 folder "
                                  "(MCAP or sqlite3: the fleetloc ROS 2 topics, truth from /<robot>/ground_truth, "
                                  "or what --ros2-map names; docs/ros2.md)")
    r.add_argument("--mode", choices=("relative", "landmarks"), default=None,
                   help="relative: odometry + robot-robot measurements only; the graph methods are given the "
                        "reference robot's start (MRCLAM: robot1, sim: r0, TIERS: A), the baselines every start; "
                        "landmarks: also the landmark measurements and the surveyed landmarks, no start pose "
                        "given to the graph (TIERS: its one fixed UWB node L0, and still A's start: one node "
                        "cannot fix the heading) (default relative; not for a .g2o file or a server log, which "
                        "is replayed with its own reference robot)")
    r.add_argument("--methods", type=methods, default=None,
                   help=f"comma-separated, default {','.join(DEFAULT_METHODS)}; also isam2_known_starts "
                        "(isam2 handed every true start pose, like the baselines: an ablation) and ekf_body "
                        "(the classic body-frame EKF; ekf is the world-frame, invariant one); a .g2o file: "
                        "batch and/or isam2")
    r.add_argument("--report", metavar="DIR", help="write report.json, report.md, PNG plots and TUM files here "
                                                   "(a .g2o file: report.json and report.md; a folder of logs: "
                                                   "DIR/NAME/ per log and DIR/summary.md, summary.json, default "
                                                   "out/replay-FOLDER); created if missing")
    r.add_argument("--inject-outliers", type=fraction, default=None, metavar="FRACTION",
                   help="replace this fraction (0..1) of inter-robot/landmark measurements by misassociations "
                        "(default 0: none)")
    r.add_argument("--faults", type=faults, default=None, metavar="KIND[,KIND...]",
                   help="inject faults that look like good data, the same for every method: nearest (10%% of the "
                        "measurements misassociated to the nearest other robot/landmark), reflection (+0.3..1 m on "
                        "one observer's ranges for 20 s), clock (a robot's stamps 0.2 s off), kidnap (a 1 m jump "
                        "odometry does not see), dropout (a robot's measurements dead 60 s, then a burst of stale "
                        "ones); rates and sizes in docs/faults.md (default: none)")
    r.add_argument("--seed", type=non_negative_int, default=None,
                   help="seed of the outlier and fault injection (default 0; only with --inject-outliers or "
                        "--faults; a sim: team's own seed is sim:seed=N)")
    r.add_argument("--noise", choices=("correlated", "white"), default=None,
                   help="MRCLAM / TIERS noise model for every method, from --noise-params: 'white' = per-sample robust "
                        "sigmas; 'correlated' (default) = inflated for the identified time correlation of the "
                        "errors, which makes the covariances consistent (a sim: team has its own, exact one)")
    r.add_argument("--noise-params", type=noise_params, default=None, metavar="FILE.json", help=NOISE_PARAMS_HELP)
    r.add_argument("--eval-hz", type=positive_float, default=None,
                   help="evaluation (and iSAM2 update) rate in Hz (default 1)")
    r.add_argument("--time-limit", type=positive_float, default=None, metavar="S",
                   help="use only the first S seconds (default: all)")
    r.add_argument("--no-progress", action="store_true", help="no progress bars (default: shown on stderr)")
    r.add_argument("--session", type=positive_int, default=None, metavar="N",
                   help="a server log only: replay its session N (1, 2, ...; default the last). A session is one "
                        "shared graph: a server restarted on its log continues the last or opens a new one "
                        "(fleetloc serve --session)")
    r.add_argument("--ros2-map", metavar="MAP.yaml", default=None,
                   help="a rosbag2 source only: the topic map naming which topics carry what (e.g. "
                        "datasets/ros2_maps/tiers_shortbag.yaml; default the fleetloc convention)")
    add_graph_option(r)
    add_cluster_option(r, "a folder of logs only: replay its logs as dask.distributed tasks")
    r.add_argument("--rerun", metavar="FILE.rrd", help="write a rerun recording: trajectories, truth (and for a server "
                                                       "log: covariance ellipses, measurement lines, frames)")
    r.add_argument("--rerun-serve", action="store_true",
                   help="serve the rerun web viewer with the same recording and print its URL (default: off)")
    r.set_defaults(func=run)


#: what a server log ignores: it is replayed with the server's own configuration
_LOG_IGNORES = (("--mode", "mode"), ("--inject-outliers", "inject_outliers"), ("--faults", "faults"),
                ("--seed", "seed"), ("--noise", "noise"), ("--noise-params", "noise_params"), ("--time-limit", "time_limit"),
                ("--graph", "graph"))
#: replay options (flag, dest) a source kind would ignore, and why: given, they are refused
_NOT_FOR = {
    "g2o": ((("--mode", "mode"), ("--inject-outliers", "inject_outliers"), ("--faults", "faults"), ("--seed", "seed"),
             ("--noise", "noise"),
             ("--noise-params", "noise_params"), ("--eval-hz", "eval_hz"), ("--time-limit", "time_limit"),
             ("--graph", "graph"), ("--rerun", "rerun"), ("--rerun-serve", "rerun_serve")),
            "a .g2o pose graph is solved whole by batch and isam2 (estimator/g2o_replay.py), with its own "
            "information matrices; only --methods batch,isam2 and --report apply"),
    "log": (_LOG_IGNORES, "a server log is re-estimated whole, exactly as the server applied it, with the server's "
                          "logged configuration"),
    "logs": ((*_LOG_IGNORES, ("--session", "session"), ("--rerun", "rerun"), ("--rerun-serve", "rerun_serve")),
             "each log of a folder of logs is re-estimated whole (its last session), as `fleetloc replay LOG` "
             "does, into its own report"),
    "sim": ((("--noise", "noise"), ("--noise-params", "noise_params")),
            "a sim: team is replayed with its own, exact noise model"),
    "rosbag2": ((("--mode", "mode"), ("--noise", "noise"), ("--noise-params", "noise_params")),
                "a rosbag2 folder is replayed with what its topics carry (their sigmas, or the --ros2-map's)"),
}
_WHAT = {"g2o": "a .g2o source", "log": "a server log", "logs": "a folder of logs", "sim": "a sim: source",
         "mrclam": "this source",
         "tiers": "a TIERS .pyfg file", "rosbag2": "a rosbag2 folder"}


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
    if kind != "rosbag2" and args.ros2_map is not None:
        raise FleetlocError(f"--ros2-map {args.ros2_map}: only for a rosbag2 folder, not {_WHAT[kind]}")
    if kind != "logs" and args.cluster is not None:
        raise FleetlocError(f"--cluster {args.cluster}: only for a folder of logs (one task each), not "
                            f"{_WHAT[kind]}, which is one replay")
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
        if kind in ("log", "logs") and "isam2_known_starts" in args.methods:
            raise FleetlocError(f"--methods {','.join(args.methods)}: isam2_known_starts is not for a server log "
                                "(its isam2 is the server's own run, given the reference robot's start)")
    if (kind in ("mrclam", "sim", "tiers", "rosbag2") and args.seed is not None and args.inject_outliers is None
            and args.faults is None):
        tip = f" (the simulated team's seed is sim:seed={args.seed})" if kind == "sim" else ""
        raise FleetlocError(f"--seed {args.seed}: seeds only --inject-outliers and --faults, neither given{tip}")


def _check_outputs(args: argparse.Namespace) -> None:
    """Outputs that cannot be written are an error now, before any method runs."""
    if getattr(args, "report", None):
        check_writable_dir("--report", args.report)
    if getattr(args, "rerun", None):
        check_writable_file("--rerun", args.rerun)


def run(args: argparse.Namespace) -> int:
    from fleetloc.estimator.replay import DEFAULT_METHODS

    kind = source_kind(args.source)
    _refuse_ignored(args, kind)
    _check_outputs(args)
    if kind == "g2o":
        return replay_g2o_command(args)
    chosen = args.methods or DEFAULT_METHODS
    eval_hz = 1.0 if args.eval_hz is None else args.eval_hz
    if kind == "log":
        return _replay_log(args, chosen, eval_hz)
    if kind == "logs":
        return replay_logs_command(args, chosen, eval_hz)
    replay_and_report(args.source, args.mode or ("bag" if kind == "rosbag2" else "relative"), chosen, args.report,
                      noise=args.noise or ("the bag's sigmas" if kind == "rosbag2" else "correlated"), eval_hz=eval_hz, outliers=args.inject_outliers or 0.0,
                      seed=args.seed or 0, time_limit_s=args.time_limit, progress=not args.no_progress,
                      rerun=args.rerun, rerun_serve=args.rerun_serve, graph=dict(args.graph or ()),
                      noise_params=args.noise_params, ros2_map=args.ros2_map, faults=args.faults or ())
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


def replay_and_report(source: str, mode: str, methods: tuple[str, ...], report_dir: str | None, *,
                      noise: str = "correlated", eval_hz: float = 1.0, outliers: float = 0.0, seed: int = 0,
                      time_limit_s: float | None = None, progress: bool = True, rerun: str | None = None,
                      rerun_serve: bool = False, graph: dict[str, object] | None = None, warn: bool = True,
                      noise_params: str | None = None, ros2_map: str | None = None, faults: tuple[str, ...] = ()):
    """Load (tools.app.replay.load_replay), say what was loaded, replay every method, print the
    table, the links and the warnings, write the rerun recording and the report (report_dir); the
    ReplayResult. `warn`: the loader's warning line about the rows it skipped."""
    from fleetloc.tools.app.replay import load_replay, replay_loaded

    loaded = load_replay(source, mode, noise=noise, time_limit_s=time_limit_s, outliers=outliers, seed=seed,
                         warn=warn, noise_params=noise_params, ros2_map=ros2_map, faults=faults)
    data = loaded.data
    print(f"{data.source}: mode {mode}, noise {loaded.noise}, {data.duration_s:.0f} s, {len(data.observations)} "
          "observations" + (f", {loaded.n_injected} outliers injected (seed {seed})" if outliers else "")
          + (f", faults {','.join(faults)} injected (seed {seed}): {len(loaded.fault_events)} events" if faults else ""),
          file=sys.stderr)
    result = replay_loaded(loaded, methods, eval_hz=eval_hz, graph=graph, progress=progress_bar(progress))
    print_table(result.results, result.metrics, data.duration_s)
    print_links(result.results, data.truth, data.start_ns)
    _warn_batch(result.results)
    if not result.scored:
        print(f"fleetloc: warning: nothing could be scored: {len(result.stamps)} evaluation stamp(s) in "
              f"{data.duration_s:.1f} s at --eval-hz {eval_hz:g} (a longer --time-limit or a higher --eval-hz "
              "gives more)", file=sys.stderr)
    if rerun or rerun_serve:
        _write_rerun(result, rerun, rerun_serve)
    if report_dir:
        _write_report(result, report_dir)
        print(f"report written to {report_dir}/report.md", file=sys.stderr)
    return result


def _write_rerun(result, rerun: str | None, serve: bool) -> None:
    """The truth and every method's trajectories as a rerun recording (and/or its served viewer)."""
    from fleetloc.transports.rerun_sink import RerunSink

    sink = RerunSink(rerun, serve=serve)
    for robot, traj in result.source.data.truth.items():
        sink.log_trajectory(robot, traj, source="truth")
    for res in result.results:
        for robot, traj in res.trajectories.items():
            sink.log_trajectory(robot, traj, source=res.name)
    sink.close()
    print(f"rerun: {len(result.results)} methods and the truth -> {rerun or sink.viewer_url}", file=sys.stderr)


def _write_report(result, report_dir: str) -> None:
    """report.json, report.md, the plots and tum/ (transports.report) of a ReplayResult, with what
    each method was given and how the run was set up."""
    from fleetloc.transports.report import write_report

    loaded, data = result.source, result.source.data
    graph_given = data.reference_robot or "none (the landmarks' frame is the reference)"
    given = {"isam2": graph_given, "batch": graph_given}
    extra = {"start_poses_given": {r.name: given.get(r.name, "all robots") for r in result.results},
             "dataset_stats": getattr(data, "stats", {}), "eval_hz": result.eval_hz, "noise_model": loaded.noise,
             "outliers": {"fraction": loaded.outliers, "seed": loaded.seed, "injected": loaded.n_injected},
             "faults": {"kinds": list(loaded.faults), "seed": loaded.seed,
                        "events": [dataclasses.asdict(e) for e in loaded.fault_events]},
             "graph_overrides": dict(result.graph)}
    write_report(report_dir, data.source, loaded.mode, data.duration_s, list(result.results), data.truth,
                 result.metrics, extra, landmarks=getattr(data, "landmarks", None) if loaded.mode == "landmarks" else None,
                 start_ns=data.start_ns)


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


#: the line under print_table's table: what its short column names mean (docs/glossary.md has the rest)
TABLE_LEGEND = ("ATE, head(ing), pair(wise): RMS errors; NEES: 1 is consistent; cover: share of (robot, stamp) "
                "points scored; x RT: times faster than real time (docs/glossary.md)")


def print_table(results, metrics, duration_s: float) -> None:
    print(f"{'method':<20}{'ATE [m]':>9}{'head [deg]':>11}{'pair [m]':>10}{'NEES':>8}{'cover':>7}{'wall [s]':>10}{'x RT':>8}")
    for r in results:
        m = metrics[r.name]

        def f(v, d=3):
            return "-" if v is None else f"{v:.{d}f}"

        print(f"{r.name:<20}{f(m['ate_rmse_m']):>9}{f(m['heading_rmse_deg'], 2):>11}{f(m['pairwise_rmse_m']):>10}"
              f"{f(m['nees'], 2):>8}{f(m['coverage'], 2):>7}{r.wall_s:>10.2f}{duration_s / max(r.wall_s, 1e-9):>8.0f}")
    print(TABLE_LEGEND)
