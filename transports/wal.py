"""The server's write-ahead log: what the MCAP log holds beyond observations, and how it is replayed.

The log directory (transports.mcap_log.McapLog) holds, in apply order, every accepted observation
and, before each FusionCore step, a control record `{"watermark_ns": W}` on CONTROL_TOPIC.
Replaying it (recovery on restart, `fleetloc replay LOG.mcap`, the demo's offline comparison) feeds
the observations to `FusionCore.accept` and steps at the logged watermarks: the same calls in the
same order as live, hence the same estimates.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path

from fleetloc.estimator.fusion import FusionCore
from fleetloc.estimator.shared_graph import GraphConfig
from fleetloc.factors import Observation, codec
from fleetloc.transports.mcap_log import McapLog
from fleetloc.transports.mcap_read import LogRecord, ReadStats, is_observation_record, log_files, read_log

CONTROL_TOPIC = "fleetloc/_control/step"
CONFIG_TOPIC = "fleetloc/_control/config"
CONFIG_SCHEMA = {"$schema": "https://json-schema.org/draft/2020-12/schema", "title": "fleetloc.config",
                 "type": "object", "properties": {"graph": {"type": "object"}, "auto_reference": {"type": "boolean"}},
                 "required": ["graph"]}
CONTROL_SCHEMA = {"$schema": "https://json-schema.org/draft/2020-12/schema", "title": "fleetloc.step",
                  "type": "object", "properties": {"watermark_ns": {"type": "integer"}},
                  "required": ["watermark_ns"]}
TRUTH_SCHEMA = {"$schema": "https://json-schema.org/draft/2020-12/schema", "title": "fleetloc.truth",
                "type": "object", "properties": {"robot": {"type": "string"}, "stamp_ns": {"type": "integer"},
                                                 "xyt": {"type": "array", "items": {"type": "number"}}},
                "required": ["robot", "stamp_ns", "xyt"]}


class Wal(McapLog):
    """McapLog plus the control and truth records the server writes."""

    def write_config(self, graph: GraphConfig, auto_reference: bool) -> None:
        """The estimator configuration this server runs with (a replay of the log uses it)."""
        self.write_record(CONFIG_TOPIC, {"graph": dataclasses.asdict(graph), "auto_reference": auto_reference},
                          schema_name="fleetloc.config", schema=CONFIG_SCHEMA)

    def write_json(self, topic: str, data: dict) -> None:
        if topic == CONTROL_TOPIC:
            self.write_record(topic, data, schema_name="fleetloc.step", schema=CONTROL_SCHEMA)
        else:
            self.write_record(topic, data, schema_name="fleetloc.truth", schema=TRUTH_SCHEMA)


def open_wal(directory: str | Path, fleet: str, *, max_bytes: int, max_age_s: float) -> Wal:
    return Wal(directory, fleet, max_bytes=max_bytes, max_age_s=max_age_s)


def read_config(source: str | Path) -> tuple[GraphConfig, bool] | None:
    """The (graph config, auto_reference) of the first server run recorded in the log, if any."""
    for rec in read_log(source):
        if rec.topic == CONFIG_TOPIC:
            d = rec.data["graph"]
            fields = {f.name for f in dataclasses.fields(GraphConfig)}
            kw = {k: _tuples(v) for k, v in d.items() if k in fields}
            return GraphConfig(**kw), bool(rec.data.get("auto_reference", False))
    return None


def _tuples(v):
    return tuple(_tuples(x) for x in v) if isinstance(v, list) else v


def has_log(directory: str | Path) -> bool:
    p = Path(directory)
    return p.is_file() or (p.is_dir() and bool(log_files(p)))


def wal_events(source: str | Path, stats: ReadStats | None = None) -> Iterator[Observation | int]:
    """The log's apply sequence: observations, and ints (the step watermarks) where the server stepped."""
    for rec in read_log(source, stats=stats):
        if rec.topic == CONTROL_TOPIC:
            yield int(rec.data["watermark_ns"])
        elif is_observation_record(rec):
            yield codec.from_dict(rec.data)


def apply_events(events: Iterable[Observation | int], core: FusionCore,
                 publish: Callable[[set[str]], None] | None = None) -> int:
    """Feed a log's apply sequence to `core` the way the server did: observations to accept, step
    watermarks to step (with `publish(robots)` at the point the server published, before any
    marginalisation). Returns the number of observations applied."""
    n = 0
    for event in events:
        if isinstance(event, int):
            core.step(event, publish=publish)
        else:
            core.accept(event)
            n += 1
    return n


def replay_wal(source: str | Path, core: FusionCore) -> int:
    """Rebuild `core` from a log (file or directory); returns the number of observations applied."""
    return apply_events(wal_events(source), core) if has_log(source) else 0


def truth_records(source: str | Path) -> Iterator[LogRecord]:
    """Ground-truth records a simulator published (topic fleetloc/<fleet>/<robot>/truth)."""
    for rec in read_log(source):
        if rec.topic.endswith("/truth"):
            yield rec
