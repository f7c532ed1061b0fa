"""Draw a recorded MCAP log (a server's write-ahead log, or any file McapLog wrote) with a RerunSink.

In log order: every logged estimate is drawn (`RerunSink.log_estimate`), every ground-truth record
(`fleetloc/<fleet>/<robot>/truth`, `{"robot", "stamp_ns", "xyt"}`) with `log_truth`, and every
inter-robot or landmark observation as a measurement line from its observer's latest linked logged
estimate to where the measurement puts the target (`log_observation`; the target's latest estimate
gives ranges and bearings their direction/length). Observations whose observer has no linked
estimate yet are not drawn (counted). This is what `--rerun FILE.rrd` adds to a replay of a log.
"""

from __future__ import annotations

from pathlib import Path

from fleetloc.transports.mcap_read import (ESTIMATE_SCHEMA_NAME, ReadStats, estimate_or_skip,
                                           is_observation_record, observation_or_skip, read_log, report_corrupt)
from fleetloc.transports.rerun_sink import RerunSink


def is_truth_topic(topic: str) -> bool:
    """`fleetloc/<fleet>/<robot>/truth`."""
    parts = topic.split("/")
    return len(parts) == 4 and parts[0] == "fleetloc" and parts[3] == "truth"


def render_log(source: str | Path, sink: RerunSink, *, strict: bool = True,
               stats: ReadStats | None = None) -> dict[str, int]:
    """Draw `source` (an .mcap file or a log directory) into `sink`; returns what was drawn:
    {"estimates", "truth", "measurements", "undrawn_observations"}. Corrupt records follow
    `mcap_read`'s policy (strict raises DecodeError, else they are skipped and counted in stats)."""
    stats = ReadStats() if stats is None else stats
    latest: dict[str, tuple[float, float, float]] = {}
    counts = {"estimates": 0, "truth": 0, "measurements": 0, "undrawn_observations": 0}
    for rec in read_log(source, strict=strict, stats=stats):
        if rec.schema_name == ESTIMATE_SCHEMA_NAME:
            est = estimate_or_skip(rec, strict, stats)
            if est is None:
                continue
            sink.log_estimate(est)
            counts["estimates"] += 1
            if est.linked:
                latest[est.robot] = est.xyt
        elif is_truth_topic(rec.topic):
            try:
                robot, stamp_ns, xyt = str(rec.data["robot"]), int(rec.data["stamp_ns"]), rec.data["xyt"]
                sink.log_truth(robot, stamp_ns, xyt)
            except (KeyError, TypeError, ValueError, IndexError) as exc:
                report_corrupt(stats, strict, rec.path, rec.offset, f"topic {rec.topic}: bad truth ({exc!r})")
                continue
            counts["truth"] += 1
        elif is_observation_record(rec):
            obs = observation_or_skip(rec, strict, stats)
            target = getattr(obs, "target", None)
            if target is None:
                continue  # odometry, landmark positions, skipped corrupt records: no line
            observer = latest.get(obs.robot)
            target_xyt = latest.get(target)
            drawn = observer is not None and sink.log_observation(
                obs, observer, None if target_xyt is None else target_xyt[:2])
            counts["measurements" if drawn else "undrawn_observations"] += 1
    return counts
