"""The server's write-ahead log: what the MCAP log holds beyond observations, and how it is replayed.

The log directory (transports.mcap_log.McapLog) holds, in apply order, every accepted observation
and, before each FusionCore step, a control record `{"version": 2, "watermark_ns": W}` on CONTROL_TOPIC
(transports.control_records.STEP).
Replaying it (recovery on restart, `fleetloc replay LOG.mcap`, the demo's offline comparison) feeds
the observations to `FusionCore.accept` and steps at the logged watermarks: the same calls in the
same order as live, hence the same estimates.

Damage (transports.log_integrity): recovery refuses a log that lost acknowledged observations
(DamagedLogError, one line: which file, what, how many records lost) unless `accept_damaged`, which
replays what is intact with one WARNING line saying what was lost. Damage that lost no observation
(a checksum-failed estimate record, say) is that warning line only. Files written without record
checks (by an older server) replay unchecked, with a note (INFO) that they have no checksums.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path

import orjson

from fleetloc.estimator.containment import apply_events  # noqa: F401 - the log's apply loop, re-exported
from fleetloc.estimator.fusion import FusionCore
from fleetloc.estimator.shared_graph import GraphConfig
from fleetloc.factors import Observation, codec
from fleetloc.factors.base import MAX_STAMP_NS
from fleetloc.factors.errors import DecodeError, FleetlocError
from fleetloc.transports.config_record import config_of, config_record
from fleetloc.transports.control_records import STEP, RecordKind
from fleetloc.transports.log_integrity import Damage, DamagedLogError, lost_text
from fleetloc.transports.mcap_log import McapLog
from fleetloc.transports.mcap_read import LogRecord, ReadStats, is_observation_record, log_files, read_log

log = logging.getLogger(__name__)
#: what every refusal of a damaged log ends with
ACCEPT_HINT = ("refusing to start on a log that lost acknowledged data (--accept-damaged-log starts anyway, with what "
               "is intact)")

CONTROL_TOPIC = STEP.topic
CONFIG_TOPIC = "fleetloc/_control/config"
CONFIG_SCHEMA = {"$schema": "https://json-schema.org/draft/2020-12/schema", "title": "fleetloc.config",
                 "type": "object", "properties": {"version": {"type": "integer", "minimum": 1},
                                                  "graph": {"type": "object"}, "auto_reference": {"type": "boolean"}},
                 "required": ["graph"]}
TRUTH_SCHEMA = {"$schema": "https://json-schema.org/draft/2020-12/schema", "title": "fleetloc.truth",
                "type": "object", "properties": {"robot": {"type": "string"}, "stamp_ns": {"type": "integer"},
                                                 "xyt": {"type": "array", "items": {"type": "number"}}},
                "required": ["robot", "stamp_ns", "xyt"]}


def truth_of(payload: bytes, robot: str | None) -> dict:
    """A simulator's truth message (TRUTH_SCHEMA, published by RobotClient.publish_truth for the robot
    of its key) as the record to log; DecodeError (one line) for anything else: not JSON (read with
    orjson, whose depth limit makes deep nesting an error, not a RecursionError), another robot's,
    a stamp that is no int64 ns, xyt not 3 finite numbers, other fields. Truth is only scored, never
    fused, but whatever is logged is replayed: so it is checked like an observation."""
    try:
        d = orjson.loads(payload)
    except Exception:  # noqa: BLE001 - whatever orjson refuses is not a truth message
        raise DecodeError("truth: not JSON") from None
    if not isinstance(d, dict) or set(d) != {"robot", "stamp_ns", "xyt"}:
        raise DecodeError("truth: must be an object with robot, stamp_ns and xyt only")
    stamp, xyt = d["stamp_ns"], d["xyt"]
    if d["robot"] != robot or robot is None:
        raise DecodeError("truth: robot does not match the key")
    if stamp.__class__ is not int or not 0 <= stamp <= MAX_STAMP_NS:
        raise DecodeError("truth: stamp_ns must be an integer in [0, 2^63-1]")
    if (not isinstance(xyt, list) or len(xyt) != 3
            or not all(v.__class__ in (int, float) and math.isfinite(v) for v in xyt)):
        raise DecodeError("truth: xyt must be 3 finite numbers")
    return {"robot": robot, "stamp_ns": stamp, "xyt": [float(v) for v in xyt]}


class Wal(McapLog):
    """McapLog plus the control and truth records the server writes."""

    def write_config(self, graph: GraphConfig, auto_reference: bool) -> None:
        """The estimator configuration this server runs with (a replay of the log uses it)."""
        self.write_record(CONFIG_TOPIC, config_record(graph, auto_reference), schema_name="fleetloc.config",
                          schema=CONFIG_SCHEMA)

    def write_control(self, kind: RecordKind, **fields) -> None:
        """A control record of `kind` (transports.control_records: step, session, quarantine), current version."""
        self.write_record(kind.topic, kind.record(**fields), schema_name=kind.schema_name, schema=kind.schema)

    def write_truth(self, topic: str, data: dict) -> None:
        """A simulator's truth record (truth_of) on its robot's truth topic."""
        self.write_record(topic, data, schema_name="fleetloc.truth", schema=TRUTH_SCHEMA)


def open_wal(directory: str | Path, fleet: str, *, max_bytes: int, max_age_s: float) -> Wal:
    return Wal(directory, fleet, max_bytes=max_bytes, max_age_s=max_age_s)


def read_config(source: str | Path) -> tuple[GraphConfig, bool] | None:
    """The (graph config, auto_reference) of the first server run recorded in the log, if any."""
    for rec in read_log(source):
        if rec.topic == CONFIG_TOPIC:
            return config_of(rec.data)
    return None


def has_log(directory: str | Path) -> bool:
    p = Path(directory)
    return p.is_file() or (p.is_dir() and bool(log_files(p)))


def wal_events(source: str | Path, stats: ReadStats | None = None,
               on_damage: Callable[[Damage], None] | None = None) -> Iterator[Observation | int]:
    """The log's apply sequence: observations, and ints (the step watermarks) where the server stepped.

    Damage goes to `on_damage` (which may raise to stop) and `stats.damage`; the intact records are
    the sequence either way (a checksum-failed record is never applied)."""
    return events_of(read_log(source, stats=stats, on_damage=on_damage or ignore_damage))


def events_of(records: Iterable[LogRecord], refused: list | None = None) -> Iterator[Observation | int]:
    """The apply sequence of log records: observations, and ints (the step watermarks). An observation
    record the codec refuses (logged by an older server with looser checks) raises, or, with
    `refused`, is appended to it as (record, reason) and skipped."""
    for rec in records:
        if rec.topic == CONTROL_TOPIC:
            yield int(STEP.read(rec.data)["watermark_ns"])
        elif is_observation_record(rec):
            try:
                obs = codec.from_dict(rec.data)
            except FleetlocError as exc:
                if refused is None:
                    raise
                refused.append((rec, str(exc)))
                continue
            yield obs


def ignore_damage(_: Damage) -> None:
    """on_damage that only lets stats.damage collect it (a read after the damage was decided on, or
    an offline replay of what is intact)."""


def replay_wal(source: str | Path, core: FusionCore, *, accept_damaged: bool = False,
               stats: ReadStats | None = None) -> int:
    """Rebuild `core` from a log (file or directory); returns the number of observations applied.

    A log that lost acknowledged observations raises DamagedLogError at the first such damage
    (`core` is then partly rebuilt: discard it) unless `accept_damaged`; what damage there was is
    one WARNING line at the end (see the module docstring). `stats` collects what the read met."""
    if not has_log(source):
        return 0
    stats = ReadStats() if stats is None else stats
    n = apply_events(wal_events(source, stats, on_damage=damage_policy(source, accept_damaged)), core)
    if stats.damage:
        log.warning("%s", damage_summary(source, stats, n))
    if stats.unchecked:
        log.info("%s: %d file(s) written before record checks: no checksums, damage in them cannot be found",
                 source, len(stats.unchecked))
    return n


def damage_policy(source: str | Path, accept_damaged: bool) -> Callable[[Damage], None]:
    """on_damage for a server's start: DamagedLogError (one line) at the first damage that lost
    acknowledged observations, unless `accept_damaged`; other damage is only collected."""
    def refuse(d: Damage) -> None:
        if d.lost_acknowledged and not accept_damaged:
            raise DamagedLogError(f"{source}: {d.line()}; {ACCEPT_HINT}")

    return refuse


def scan_log(source: str | Path) -> ReadStats:
    """Read the whole log once for what it met (damage, files without checksums), applying nothing."""
    stats = ReadStats()
    for _ in read_log(source, strict=False, stats=stats, on_damage=ignore_damage):
        pass
    return stats


def damage_summary(source: str | Path, stats: ReadStats, applied: int | None = None) -> str:
    """One line: the log's damage, what it lost in all, and what was applied (if given)."""
    damage = stats.damage
    known = [d for d in damage if d.lost_records is not None]
    records = None if len(known) < len(damage) else sum(d.lost_records for d in known)
    obs = None if any(d.lost_observations is None for d in damage) else sum(d.lost_observations for d in damage)
    first = damage[0].line() + (f"; and {len(damage) - 1} more" if len(damage) > 1 else "")
    kept = f"; replayed the intact {applied:,} observations" if applied is not None else ""
    return (f"{source}: damaged log ({len(damage)} problem{'s' if len(damage) != 1 else ''}, "
            f"{lost_text(records, obs)}{kept}): {first}")


def truth_records(source: str | Path) -> Iterator[LogRecord]:
    """Ground-truth records a simulator published (topic fleetloc/<fleet>/<robot>/truth)."""
    for rec in read_log(source):
        if rec.topic.endswith("/truth"):
            yield rec
