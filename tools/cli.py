"""`fleetloc` command line: the commands assembled in the order `fleetloc --help` lists them; each
command's parser and what it runs are in its own module (register(subparsers) adds the parser,
its func runs the parsed arguments), the application functions in tools.app and tools.experiments.

    fleetloc replay SOURCE [--mode relative|landmarks] [--methods isam2,batch,ekf,deadreckoning]
                           [--report DIR] [--inject-outliers F --seed N]
    fleetloc bench replay SOURCE --json OUT.json
    fleetloc bench batch [--datasets ...]

SOURCE is an MRCLAM directory, `sample:mrclam6` (the embedded excerpt), a `sim:` team, a
.g2o file or a fleetloc server log (.mcap file or log directory).

Errors on bad input are one line `fleetloc: error: ...` with exit status 2 (argparse's own errors
too, see tools.commands.Parser); `-v` (before or after the command) adds the traceback and the
per-row warnings of the loaders.
"""

from __future__ import annotations

import argparse
import sys

from fleetloc.tools.commands import EPILOG, Parser, finish_commands, run_parsed

__all__ = ["EPILOG", "build_parser", "main"]


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return f"fleetloc {version('fleetloc')}"
    except PackageNotFoundError:
        return "fleetloc (version unknown: not installed)"


def build_parser() -> argparse.ArgumentParser:
    from fleetloc.tools import (bench_batch, bench_cluster, bench_failover, bench_flood, bench_graph, bench_load,
                                bench_replay, bench_scale, calibrate_cmd, demo, eval_detector, export_cmd, make_certs, replay_cmd,
                                report_calibration, report_cmd, report_dmls, report_faults, report_homography,
                                report_stereo, schema_cmd, secure_router, serve, simulate, train_detector)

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
    replay_cmd.register(sub)
    reports = sub.add_parser("report", help="accuracy comparison reports (each reproduces a set of claimed numbers)")
    report_kinds = reports.add_subparsers(dest="report_kind", required=True)
    for module in (report_cmd, report_dmls, report_homography, report_stereo, report_faults, report_calibration):
        module.register(report_kinds)
    for module in (serve, simulate, demo, calibrate_cmd, export_cmd, secure_router, make_certs, train_detector,
                   eval_detector, schema_cmd):
        module.register(sub)
    bench = sub.add_parser("bench", help="speed benchmarks (side by side with a baseline, reported as ratios)")
    benches = bench.add_subparsers(dest="bench", required=True)
    for module in (bench_replay, bench_load, bench_flood, bench_failover, bench_graph, bench_batch, bench_scale,
                   bench_cluster):
        module.register(benches)
    finish_commands(p)
    return p


def main(argv: list[str] | None = None) -> int:
    return run_parsed(build_parser().parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
