"""`fleetloc bench cluster`: the same `fleetloc report mrclam|tiers` run in-process and with
--cluster, side by side: both wall times and their ratio, the CPU time each used and the cores it
had on average, and whether the two report folders hold the same results (every file but the wall
times: report.json and summary.json without `wall_s`, `realtime_factor` and `solve_s`; the plots,
TUM files and summary.md byte for byte; report.md and report.html are left out, their tables show
the wall times).

    fleetloc bench cluster --seeds 1,2 --cluster local:2 --json cluster.json
    fleetloc bench cluster sample:mrclam6 --time-limit 60 --methods isam2,ekf

Exit status 1 if the results differ. The ratio depends on the free cores: on a loaded machine the
workers get no more CPU than the one process did (the cores used say so; docs/cluster.md).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from dataclasses import asdict, dataclass
from pathlib import Path

from fleetloc.tools.app.cluster import cluster_option
from fleetloc.tools.commands import add_command, positive_float
from fleetloc.tools.options import methods, seeds

#: what differs between two runs of the same replay: how long it took
WALL_KEYS = frozenset({"wall_s", "realtime_factor", "solve_s"})
#: pages whose tables show the wall times
TIMED_PAGES = ("report.md", "report.html")


def without_wall(value):
    """A JSON value with every WALL_KEYS entry dropped, at any depth."""
    if isinstance(value, dict):
        return {k: without_wall(v) for k, v in value.items() if k not in WALL_KEYS}
    if isinstance(value, list):
        return [without_wall(v) for v in value]
    return value


def report_files(folder: str | Path, timed: tuple[str, ...] = TIMED_PAGES) -> dict[str, object]:
    """Every file of a report folder by relative path: JSON without its wall times, the rest as bytes;
    the `timed` pages left out."""
    found: dict[str, object] = {}
    for p in sorted(Path(folder).rglob("*")):
        if p.is_file() and p.name not in timed:
            found[str(p.relative_to(folder))] = (without_wall(json.loads(p.read_text())) if p.suffix == ".json"
                                                 else p.read_bytes())
    return found


@dataclass(frozen=True)
class ClusterBench:
    """The two runs of one report, in OUT/in-process and OUT/cluster (`out`): `command` (without
    --report and --cluster), their wall times [s],
    in_process_s / cluster_s as `ratio` (> 1: the cluster was faster), the CPU time each took [s]
    (this process and its worker processes) and the cores it had on average (CPU / wall: on a loaded
    machine, what the other jobs left it), `files` compared and whether
    they held the same results (`identical`), `differing`: the first few files that did not."""

    command: list[str]
    cluster: str
    out: str
    in_process_s: float
    cluster_s: float
    ratio: float
    in_process_cpu_s: float
    cluster_cpu_s: float
    in_process_cores: float
    cluster_cores: float
    files: int
    identical: bool
    differing: list[str]


def compare_runs(report: list[str], cluster: str, out: str | Path) -> ClusterBench:
    """Run `fleetloc REPORT...` into OUT/in-process, then with `--cluster cluster` into OUT/cluster."""
    from fleetloc.factors.errors import FleetlocError
    from fleetloc.tools.cli import main

    walls, cpus = {}, {}
    for name, extra in (("in-process", []), ("cluster", ["--cluster", cluster])):
        t0, c0 = time.perf_counter(), _cpu_s()
        if main([*report, "--report", str(Path(out, name)), *extra]) != 0:
            raise FleetlocError(f"fleetloc {' '.join(report)} {' '.join(extra)} failed (its error is above)")
        walls[name], cpus[name] = time.perf_counter() - t0, _cpu_s() - c0
    a, b = report_files(Path(out, "in-process")), report_files(Path(out, "cluster"))
    differing = sorted(k for k in a.keys() | b.keys() if a.get(k) != b.get(k))
    seq, on = walls["in-process"], walls["cluster"]
    return ClusterBench(report, cluster, str(out), seq, on, seq / on, cpus["in-process"], cpus["cluster"],
                        cpus["in-process"] / seq, cpus["cluster"] / on, len(a), not differing, differing[:5])


def _cpu_s() -> float:
    """CPU time [s] of this process and of its children that ended (a LocalCluster's worker processes
    are, once it is closed)."""
    import resource

    own, children = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + children.ru_utime + children.ru_stime


def build_parser(p: argparse.ArgumentParser | None = None) -> argparse.ArgumentParser:
    p = p or argparse.ArgumentParser(prog="fleetloc bench cluster", description=__doc__)
    p.add_argument("source", nargs="?", default=None, help="as for fleetloc report mrclam|tiers (default: its own)")
    p.add_argument("--kind", choices=("mrclam", "tiers"), default="mrclam", help="which report (default %(default)s)")
    p.add_argument("--cluster", type=cluster_option, default="local:2", help="as for the report (default %(default)s)")
    p.add_argument("--seeds", type=seeds, default=(1, 2), metavar="N,N,...", help="outlier seeds (default 1,2)")
    p.add_argument("--methods", type=methods, default=None, help="as for the report (default: its own)")
    p.add_argument("--time-limit", type=positive_float, default=None, metavar="S", help="only the first S seconds")
    p.add_argument("--out", metavar="DIR", default=None, help="where both reports go (default: a temporary folder)")
    p.add_argument("--json", metavar="FILE", default=None, help="write the result here")
    return p


def run(args: argparse.Namespace) -> int:
    report = ["report", args.kind, *([args.source] if args.source else []), "--seeds", ",".join(map(str, args.seeds)),
              "--no-progress"]
    if args.methods:
        report += ["--methods", ",".join(args.methods)]
    if args.time_limit is not None:
        report += ["--time-limit", f"{args.time_limit:g}"]
    with tempfile.TemporaryDirectory(prefix="fleetloc-bench-cluster-") as tmp:
        bench = compare_runs(report, args.cluster, args.out or tmp)
    print(f"fleetloc {' '.join(report)}: in-process {bench.in_process_s:.1f} s, --cluster {bench.cluster} "
          f"{bench.cluster_s:.1f} s: ratio {bench.ratio:.2f} (CPU {bench.in_process_cpu_s:.0f} s vs "
          f"{bench.cluster_cpu_s:.0f} s, cores used {bench.in_process_cores:.2f} vs {bench.cluster_cores:.2f}); results {'identical' if bench.identical else 'DIFFER'} "
          f"({bench.files} files compared{'' if bench.identical else ': ' + ', '.join(bench.differing)})")
    if args.json:
        Path(args.json).write_text(json.dumps(asdict(bench), indent=2) + "\n")
    return 0 if bench.identical else 1


def register(subparsers) -> None:
    add_command(subparsers, "cluster", "a report in-process and on --cluster: both wall times, their ratio, the "
                "results compared", __doc__, build_parser, run)


def main(argv: list[str] | None = None) -> int:
    return run(build_parser().parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
