"""`fleetloc replay LOG.mcap` (and the end of `fleetloc demo`): re-estimate a server log (tools.app.log_replay),
show and report it.

The log is replayed through FusionCore exactly as the server applied it ("isam2": the estimates the
server published); the baselines (and the batch solve) run on the same observations in stamp order,
given the true start poses from the logged ground truth, as in every fleetloc report.

A damaged log (transports.log_integrity: a middle file cut or missing, a checksum mismatch) is
replayed, not refused: replay is offline analysis of what is intact, and one warning line says what
was lost (the server, whose estimates robots rely on, refuses it unless --accept-damaged-log). The
log is read once more for that line, which costs far less than the replay itself.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np


def report_log(path: str, report_dir: str | None, *, methods: tuple[str, ...] = ("isam2", "batch", "ekf", "deadreckoning"),
               eval_hz: float = 1.0, progress=None, extra: dict | None = None, session: int | None = None):
    """Replay the log (tools.app.log_replay), say what it held, print the table, write the report;
    the LogReplay."""
    from fleetloc.tools.app.log_replay import links_start_ns, load_log_run, replay_log_run
    from fleetloc.tools.replay_cmd import print_links, print_table
    from fleetloc.tools.sources import warn_skipped

    damaged = _say_damage(path)
    loaded = load_log_run(path, session)
    run = loaded.run
    if run.stats["sessions"] > 1:
        print(f"fleetloc: note: {path} holds {run.stats['sessions']} sessions (each its own graph); replaying "
              f"session {run.stats['session']}{' (the last)' if session is None else ''}; --session N replays "
              f"another", file=sys.stderr)
    # a killed writer's torn last record: the rest is replayed, say so (a damaged file's cut: said above)
    torn = [t for t in run.stats["torn_files"] if t.split(":", 1)[0] not in damaged]
    warn_skipped(path, torn, what="torn file tail", hint="the rest is replayed")
    print(f"{path}: {len(run.observations)} observations, {run.duration_s:.0f} s, robots "
          f"{', '.join(sorted(run.core.robots))}; reference {run.reference_robot}; truth for "
          f"{len(run.truth)} robots", file=sys.stderr)
    replayed = replay_log_run(loaded, methods, eval_hz, progress)
    if replayed.baselines_skipped:
        print("no ground truth for every robot in the log: baselines (given true starts) skipped", file=sys.stderr)
    if not run.truth:
        for r in sorted(run.core.robots):
            e = run.core.estimate(r)
            print(f"  {r}: xyt {np.round(e.xyt, 3).tolist()} linked {e.linked}", file=sys.stderr)
        return replayed
    results, metrics, stamps = list(replayed.results), replayed.metrics, replayed.stamps
    print_table(results, metrics, run.duration_s)
    print_links(results, run.truth, links_start_ns(run))
    if report_dir:
        from fleetloc.transports.report import write_report

        given = {"isam2": run.reference_robot, "batch": run.reference_robot}
        info = {"start_poses_given": {r.name: given.get(r.name, "all robots") for r in results},
                "evaluated_at": f"every method at the {len(stamps)} stamps the server published estimates at",
                "isam2_wall_s": "re-running the server's FusionCore over the log offline, not the live server's time",
                "log": run.stats, **(extra or {})}
        write_report(report_dir, path, "live", run.duration_s, results, run.truth, metrics, info,
                     start_ns=links_start_ns(run))
        print(f"report written to {report_dir}/report.md", file=sys.stderr)
    return replayed


def _say_damage(path: str) -> set[str]:
    """One warning line if the log is damaged; one note line if some of its files have no checksums.
    Returns the names of the damaged files."""
    from fleetloc.transports.wal import damage_summary, has_log, scan_log

    if not has_log(path):
        return set()  # load_log says so
    stats = scan_log(path)
    if stats.damage:
        print(f"fleetloc: warning: {damage_summary(path, stats)}; the intact records are replayed", file=sys.stderr)
    if stats.unchecked:
        print(f"fleetloc: note: {path}: {len(stats.unchecked)} file(s) written before record checks (no checksums: "
              "damage in them cannot be found)", file=sys.stderr)
    return {Path(d.path).name for d in stats.damage}
