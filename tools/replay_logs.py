"""`fleetloc replay FOLDER` where FOLDER holds several fleetloc server logs: each log re-estimated
as `fleetloc replay LOG` does (tools.replay_log), one task each (tools.app.cluster: in-process or
on a Dask cluster with --cluster), then one summary table of all of them, printed and written to
DIR/summary.md, DIR/summary.json (and summary.html), every log's own report in DIR/NAME/.

A folder of logs is a folder with no log file of its own (named PREFIX-START_NS-N.mcap, as `fleetloc
serve --log-dir` writes them: such a folder is one log, as before) whose entries include logs: log
folders, or single .mcap log files; its other entries are not replayed (one note line names them).
A folder holding both log files and log folders is refused: which was meant cannot be told.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from fleetloc.factors.errors import FleetlocError

#: the summary's columns of each method
SUMMARY_METRICS = ("ate_rmse_m", "pairwise_rmse_m")


def logs_in(folder: str | Path) -> list[Path]:
    """The logs a folder of logs holds (module docstring), sorted by name; [] when `folder` is not one
    (a file, a log itself, a rosbag2 or any other folder without logs in it)."""
    from fleetloc.datasets.rosbag2 import is_rosbag2
    from fleetloc.transports.mcap_read import FILE_RE
    from fleetloc.transports.wal import has_log

    p = Path(folder)
    if not p.is_dir() or is_rosbag2(p):
        return []
    folders = sorted(e for e in p.iterdir() if e.is_dir() and not is_rosbag2(e) and has_log(e))
    if has_log(p):  # its own files, named like a log's: it is one log (what the server writes)
        if folders:
            raise FleetlocError(f"{folder}: holds log files and log folders ({folders[0].name}, ...): give one "
                                "log folder, or a folder whose entries are all logs, not both")
        return []
    files = sorted(e for e in p.iterdir() if e.is_file() and e.suffix == ".mcap" and not FILE_RE.match(e.name))
    return sorted(folders + files)


def log_names(logs: list[Path]) -> list[str]:
    """Each log's name in the summary and its report subfolder: a folder's name, a file's stem (the
    full file names when two stems are alike, e.g. a.mcap beside a folder a)."""
    stems = [log.name if log.is_dir() else log.stem for log in logs]
    return stems if len(set(stems)) == len(stems) else [log.name for log in logs]


def replay_log_row(path: str, report_dir: str, methods: tuple[str, ...], eval_hz: float, progress: bool) -> dict:
    """One log of the folder (a task: tools.app.cluster): `fleetloc replay LOG --report report_dir`;
    its summary row: duration [s], observations, robots and per method the ATE and pairwise RMSE
    [m] and the replay's wall time `wall_s` [s] (None: not scored, no truth in the log)."""
    from fleetloc.tools.progress import progress_bar
    from fleetloc.tools.replay_log import report_log

    replayed = report_log(path, report_dir, methods=methods, eval_hz=eval_hz, progress=progress_bar(progress))
    run = replayed.loaded.run
    rows = {r.name: {**{k: replayed.metrics.get(r.name, {}).get(k) for k in SUMMARY_METRICS}, "wall_s": r.wall_s}
            for r in replayed.results}
    return {"duration_s": run.duration_s, "observations": len(run.observations), "robots": sorted(run.core.robots),
            "truth": sorted(run.truth), "methods": rows}


def replay_logs_command(args, methods: tuple[str, ...], eval_hz: float) -> int:
    """`fleetloc replay FOLDER`: every log of the folder, then the summary (module docstring)."""
    from fleetloc.tools.app.cluster import Task, run_tasks
    from fleetloc.tools.commands import check_writable_dir
    from fleetloc.tools.progress import print_outputs, progress_bar

    folder = Path(args.source)
    logs = logs_in(folder)
    names = log_names(logs)
    others = sorted(e.name for e in folder.iterdir() if e not in logs)
    if others:
        print(f"fleetloc: note: {folder}: {len(others)} entr{'ies' if len(others) > 1 else 'y'} not a log, not "
              f"replayed: {', '.join(others[:5])}{', ...' if len(others) > 5 else ''}", file=sys.stderr)
    out = Path(args.report or f"out/replay-{folder.resolve().name}")
    check_writable_dir("--report", out)
    progress = not args.no_progress and args.cluster is None
    tasks = [Task(name, replay_log_row, (str(log), str(out / name), methods, eval_hz, progress))
             for name, log in zip(names, logs)]
    batch = run_tasks(tasks, args.cluster, progress=progress_bar(not args.no_progress, unit="task"))
    print_outputs(batch)
    summary = {"folder": str(folder), "methods": list(methods), "eval_hz": eval_hz,
               "logs": {name: {"path": str(log), **row} for name, log, row in zip(names, logs, batch.values)}}
    markdown = summary_markdown(summary)
    write_summary(out, summary, markdown)
    print(markdown)
    if args.cluster is not None:
        print(f"fleetloc: {batch.line()}", file=sys.stderr)
    print(f"summary written to {out}/summary.md", file=sys.stderr)
    return 0


def summary_markdown(summary: dict) -> str:
    """The summary table: one row per log, each method's ATE / pairwise RMSE [m], the replay's time."""
    def f(v, fmt="{:.3f}"):
        return "-" if v is None else fmt.format(v)

    methods = summary["methods"]
    lines = [f"# fleetloc replay {summary['folder']}: {len(summary['logs'])} logs", "",
             "Each log re-estimated as `fleetloc replay LOG` does (isam2: the server's own estimates); every "
             "method scored against the logged truth at the stamps the server published at. Per method: "
             "ATE / pairwise RMSE [m]; `replay [s]`: the wall time of all its methods.", "",
             "| log | duration [s] | observations | robots | " + " | ".join(methods) + " | replay [s] |",
             "|---|---|---|---|" + "---|" * len(methods) + "---|"]
    for name, row in summary["logs"].items():
        cells = []
        for m in methods:
            entry = row["methods"].get(m)
            cells.append("-" if entry is None else f"{f(entry['ate_rmse_m'])} / {f(entry['pairwise_rmse_m'])}")
        wall = sum(e["wall_s"] for e in row["methods"].values())
        lines.append(f"| [{name}]({name}/report.md) | {row['duration_s']:.0f} | {row['observations']} | "
                     f"{len(row['robots'])} | " + " | ".join(cells) + f" | {wall:.2f} |")
    untruthed = [name for name, row in summary["logs"].items() if not row["truth"]]
    if untruthed:
        lines += ["", f"No ground truth in {', '.join(untruthed)}: not scored."]
    lines += [""]
    return "\n".join(lines)


def write_summary(out: Path, summary: dict, markdown: str) -> None:
    from fleetloc.transports.report import jsonable
    from fleetloc.transports.report_html import write_pages

    out.mkdir(parents=True, exist_ok=True)
    (out / "summary.json").write_text(json.dumps(jsonable(summary), indent=2, allow_nan=False) + "\n")
    write_pages(out, markdown, stem="summary")
