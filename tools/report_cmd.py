"""`fleetloc report mrclam` and `fleetloc report tiers`: both modes of one team, clean and with
misassociations, every method replayed and reported as `fleetloc replay` does (one report folder
per run), then the summary of all runs: ratios to the EKF and the outlier growth."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from fleetloc.factors.errors import FleetlocError
from fleetloc.tools.app.cluster import Task, add_cluster_option, run_tasks
from fleetloc.tools.app.replay import graph_config
from fleetloc.tools.commands import (DATA_DEFAULT_HELP, MRCLAM_DS6, TIERS_PYFG, check_writable_dir, data_default,
                                     fraction, non_negative_int, positive_float)
from fleetloc.tools.options import NOISE_PARAMS_HELP, add_graph_option, methods, noise_params, seeds
from fleetloc.tools.progress import print_outputs, progress_bar
from fleetloc.tools.replay_cmd import replay_and_report
from fleetloc.tools.sources import source_kind


def register(subparsers) -> None:
    """Add `mrclam` and `tiers` to the `fleetloc report` subcommands."""
    rm = subparsers.add_parser("mrclam", help="both MRCLAM modes, clean and with misassociations: every method, "
                                              "ratios to the EKF, outlier growth (DIR/summary.md, DIR/summary.json)")
    rm.add_argument("source", nargs="?", default=None,
                    help=f"MRCLAM directory or sample:mrclam6 (default {MRCLAM_DS6}, {DATA_DEFAULT_HELP})")
    _add_options(rm, "out/report-mrclam")
    rt = subparsers.add_parser("tiers", help="both TIERS UWB modes, clean and with misassociated ranges: every method, "
                                             "ratios to the EKF, outlier growth (DIR/summary.md, DIR/summary.json)")
    rt.add_argument("source", nargs="?", default=None,
                    help=f"a TIERS .pyfg file or sample:tiers (its first 60 s, embedded) (default {TIERS_PYFG}, "
                         f"{DATA_DEFAULT_HELP})")
    _add_options(rt, "out/report-tiers")


def _add_options(p: argparse.ArgumentParser, default_report: str) -> None:
    """The options of `fleetloc report mrclam` and `fleetloc report tiers` (one command, two sources)."""
    from fleetloc.estimator.replay import DEFAULT_METHODS

    p.add_argument("--report", metavar="DIR", default=default_report,
                   help="output folder (default %(default)s; one subfolder per mode and run)")
    report_methods = DEFAULT_METHODS + ("isam2_known_starts", "ekf_body")
    p.add_argument("--methods", type=methods, default=report_methods,
                   help=f"comma-separated (default: {', '.join(report_methods)}); ratios are to ekf, the "
                        "world-frame EKF, and ekf_body is the classic body-frame one")
    p.add_argument("--noise", choices=("correlated", "white"), default="correlated",
                   help="noise model, as for replay (default %(default)s)")
    p.add_argument("--noise-params", type=noise_params, default=None, metavar="FILE.json", help=NOISE_PARAMS_HELP)
    p.add_argument("--inject-outliers", type=fraction, default=0.1, metavar="FRACTION",
                   help="fraction (0..1) of inter-robot/landmark measurements misassociated in the outlier runs "
                         "(default %(default)s)")
    seeding = p.add_mutually_exclusive_group()
    seeding.add_argument("--seed", type=non_negative_int, default=1, help="seed of the outlier run (default 1)")
    seeding.add_argument("--seeds", type=seeds, default=None, metavar="N,N,...",
                         help="outlier runs at each of these seeds (replaces --seed): the summary shows the ATE "
                              "growth at each and the worst")
    p.add_argument("--time-limit", type=positive_float, default=None, metavar="S",
                   help="use only the first S seconds (default: all)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars (default: shown on stderr)")
    add_graph_option(p)
    add_cluster_option(p)
    p.set_defaults(func=run)


#: `fleetloc report KIND`: the source each comparison report defaults to
REPORT_SOURCES = {"mrclam": MRCLAM_DS6, "tiers": TIERS_PYFG}


def run(args: argparse.Namespace) -> int:
    """`fleetloc report mrclam|tiers`: both modes of one team, clean and with misassociations."""
    from fleetloc.transports.summary import outlier_runs, write_summary

    source = args.source or data_default(REPORT_SOURCES[args.report_kind])
    _check_report_source(source, args.report_kind)
    check_writable_dir("--report", args.report)
    drawn = args.seeds or (args.seed,)
    graph = dict(args.graph or ())
    graph_config(graph)  # the overrides together, refused before any run
    on_cluster = args.cluster is not None
    tasks = []
    for mode in ("relative", "landmarks"):
        # (run label, folder, outlier fraction, seed)
        plan = [("clean", "clean", 0.0, drawn[0])]
        plan += [(label, folder, args.inject_outliers, s) for s, label, folder in outlier_runs(drawn)]
        for label, folder, fraction_, seed in plan:
            options = dict(noise=args.noise, outliers=fraction_, seed=seed, time_limit_s=args.time_limit,
                           progress=not args.no_progress and not on_cluster, graph=graph,
                           warn=not tasks, noise_params=args.noise_params)  # the same files: skipped rows said once
            tasks.append(Task(f"{mode}/{label}", replay_metrics,
                              (source, mode, args.methods, f"{args.report}/{mode}-{folder}"), options))
    batch = run_tasks(tasks, args.cluster, progress=progress_bar(not args.no_progress, unit="task"))
    print_outputs(batch)
    runs = {task.label: metrics for task, metrics in zip(tasks, batch.values)}
    noise = f"{args.noise} ({args.noise_params})" if args.noise_params else args.noise
    write_summary(args.report, source, noise, args.inject_outliers, drawn, runs, graph_overrides=graph,
                  title=f"fleetloc report {args.report_kind}", time_limit_s=args.time_limit)
    print(Path(args.report, "summary.md").read_text())
    if on_cluster:
        print(f"fleetloc: {batch.line()}", file=sys.stderr)
    return 0


def replay_metrics(source: str, mode: str, methods: tuple[str, ...], report_dir: str, **options) -> dict:
    """One run of the report (a task: tools.app.cluster): `fleetloc replay` of `source` in `mode`
    writing `report_dir`; every method's metrics."""
    return replay_and_report(source, mode, methods, report_dir, **options).metrics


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
