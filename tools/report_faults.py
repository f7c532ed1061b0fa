"""`fleetloc report faults`: faults that look like good data (datasets.faults, docs/faults.md) on
MRCLAM dataset 6 and TIERS, both modes: for each fault kind, every method's ATE and pairwise error
against the clean run of the same data, and what each method detected (counts by reason, and the
graph's refusals with their reasons). One report folder per run, as `fleetloc replay` writes, then
DIR/summary.md and DIR/summary.json (transports.fault_summary)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from fleetloc.datasets.faults import FAULT_KINDS
from fleetloc.tools.app.cluster import Task, add_cluster_option, run_tasks
from fleetloc.tools.app.replay import graph_config
from fleetloc.tools.commands import (DATA_DEFAULT_HELP, MRCLAM_DS6, TIERS_PYFG, check_writable_dir, data_default,
                                     non_negative_int, positive_float)
from fleetloc.tools.options import add_graph_option, faults, methods
from fleetloc.tools.progress import print_outputs, progress_bar

#: the methods a fault report compares: the graph online and re-solved, and the EKF baseline
FAULT_METHODS = ("isam2", "batch", "ekf")


def register(subparsers) -> None:
    """Add `faults` to the `fleetloc report` subcommands."""
    p = subparsers.add_parser("faults", help="faults that look like good data (nearest misassociations, reflections, "
                                             "clock offsets, kidnaps, dropouts) on MRCLAM 6 and TIERS: ATE and "
                                             "pairwise growth and what each method detected (DIR/summary.md, .json)",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--mrclam", metavar="SOURCE", default=None,
                   help=f"MRCLAM directory or sample:mrclam6 (default {MRCLAM_DS6}, {DATA_DEFAULT_HELP}); 'none' skips it")
    p.add_argument("--tiers", metavar="SOURCE", default=None,
                   help=f"TIERS .pyfg file or sample:tiers (default {TIERS_PYFG}); 'none' skips it")
    p.add_argument("--report", metavar="DIR", default="out/report-faults",
                   help="output folder (default %(default)s; one subfolder per source, mode and run)")
    p.add_argument("--faults", type=faults, default=FAULT_KINDS, metavar="KIND[,KIND...]",
                   help=f"the fault kinds, one run each (default all: {','.join(FAULT_KINDS)})")
    p.add_argument("--modes", default="relative,landmarks", help="comma-separated (default %(default)s)")
    p.add_argument("--methods", type=methods, default=FAULT_METHODS,
                   help=f"comma-separated (default {','.join(FAULT_METHODS)})")
    p.add_argument("--seed", type=non_negative_int, default=1, help="seed of the fault injection (default 1)")
    p.add_argument("--time-limit", type=positive_float, default=None, metavar="S",
                   help="use only the first S seconds of each source (default: all)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars (default: shown on stderr)")
    add_graph_option(p)
    add_cluster_option(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from fleetloc.transports.fault_summary import write_fault_summary

    check_writable_dir("--report", args.report)
    graph = dict(args.graph or ())
    graph_config(graph)  # the overrides together, refused before any run
    modes = [m.strip() for m in args.modes.split(",") if m.strip()]
    sources = {name: (given if given is not None else data_default(default))
               for name, given, default in (("mrclam", args.mrclam, MRCLAM_DS6), ("tiers", args.tiers, TIERS_PYFG))}
    on_cluster = args.cluster is not None
    tasks = []
    for name, source in sources.items():
        if source == "none":
            continue
        for mode in modes:
            for fault in ("clean",) + tuple(args.faults):
                options = dict(outliers=0.0, seed=args.seed, time_limit_s=args.time_limit, graph=graph,
                               progress=not args.no_progress and not on_cluster, warn=not tasks,
                               faults=() if fault == "clean" else (fault,))
                tasks.append(Task(f"{name}/{mode}/{fault}", fault_run,
                                  (source, mode, args.methods, f"{args.report}/{name}-{mode}-{fault}"), options))
    batch = run_tasks(tasks, args.cluster, progress=progress_bar(not args.no_progress, unit="task"))
    print_outputs(batch)
    runs = {task.label: row for task, row in zip(tasks, batch.values)}
    write_fault_summary(args.report, runs, seed=args.seed, graph_overrides=graph, time_limit_s=args.time_limit)
    print(Path(args.report, "summary.md").read_text())
    if on_cluster:
        print(f"fleetloc: {batch.line()}", file=sys.stderr)
    return 0


def fault_run(source: str, mode: str, methods: tuple[str, ...], report_dir: str, **options) -> dict:
    """One run of the report (a task: tools.app.cluster): `fleetloc replay` of `source` in `mode` with
    the fault of `options` (none: the clean run) writing `report_dir`; its summary entry."""
    from fleetloc.tools.replay_cmd import replay_and_report
    from fleetloc.transports.fault_summary import detections

    result = replay_and_report(source, mode, methods, report_dir, **options)
    return {"source": source, "metrics": result.metrics, "detections": {r.name: detections(r) for r in result.results},
            "events": list(result.source.fault_events)}
