"""`fleetloc replay FILE.g2o`: batch and isam2 on a g2o pose graph (estimator.g2o_replay), its
malformed lines summarised, report.json, report.md and report.html."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from fleetloc.factors.errors import FleetlocError, clip, one_line
from fleetloc.tools.sources import warn_skipped
from fleetloc.transports.report_html import write_pages


def replay_g2o_command(args: argparse.Namespace) -> int:
    from fleetloc.datasets.g2o import MAX_LOGGED
    from fleetloc.estimator.g2o_replay import replay_g2o

    path = Path(args.source)
    if not path.is_file():
        raise FleetlocError(f"{args.source}: {'is a directory, not a .g2o file' if path.is_dir() else 'no such file'}")
    methods = tuple(m for m in (args.methods or ("isam2", "batch")) if m in ("batch", "isam2"))
    try:
        out = replay_g2o(args.source, methods=methods)
    except (OSError, UnicodeError, ValueError) as exc:
        msg = one_line(exc)
        raise FleetlocError(msg if args.source in msg else f"{args.source}: {msg}") from exc
    except (RuntimeError, IndexError) as exc:  # gtsam on a degenerate graph, e.g. one not connected
        raise FleetlocError(f"{args.source}: the solver failed on this pose graph ({type(exc).__name__}: "
                            f"{clip(one_line(exc))}); is every pose connected to the first? (-v: traceback)") from exc
    n = out["n_issues"]
    warn_skipped(args.source, [i.replace(args.source, path.name, 1) for i in out["issues"]], what="issue", count=n,
                 done=", malformed lines skipped", hint="-v lists all" if n <= MAX_LOGGED else f"-v lists the first {MAX_LOGGED}")
    print(json.dumps(out, indent=2, default=str))
    if args.report:
        Path(args.report, "report.json").write_text(json.dumps(out, indent=2, default=str))
        write_pages(args.report, _g2o_markdown(out))
        print(f"report written to {args.report}/report.md (and report.json, report.html)", file=sys.stderr)
    return 0


def _g2o_markdown(out: dict) -> str:
    """report.md of a .g2o replay: the graph, then each method's final error and time."""
    def g(v, spec=".6g"):
        return "-" if v is None else format(v, spec)

    lines = [f"# fleetloc replay: {out['source']}", "",
             f"{'3D' if out['is3d'] else '2D'} pose graph: {out['n_poses']} poses, {out['n_edges']} edges, "
             f"initial estimate from {out['init_kind']}; {out['n_issues']} issue(s) in the file (malformed lines "
             "skipped; `fleetloc -v replay` lists them).", "",
             "Errors are GTSAM's `graph.error` of the whole graph (0.5 * sum of squared whitened residuals); "
             f"initial error {g(out['initial_error'])}.", "",
             "| method | final error | wall [s] | iterations / updates |", "|---|---:|---:|---:|"]
    for name in ("batch", "isam2"):
        if name in out:
            m = out[name]
            steps = m.get("iterations", m.get("updates"))
            lines.append(f"| {name} | {g(m['final_error'])} | {g(m['wall_s'], '.2f')} | {g(steps, 'd')} |")
    return "\n".join(lines) + "\n"
