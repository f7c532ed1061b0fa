"""The log's config record: versioned, migrated explicitly, and strict about what it does not know.

Why: a replay of a log must run the estimator the live server ran, so the server logs its
GraphConfig (`{"version": V, "graph": {...}, "auto_reference": bool}` on wal.CONFIG_TOPIC). A reader
that dropped the fields it does not know, or filled the ones missing with today's defaults, would
replay an old log with other options after any rename, without a word. So:
- every record says its `version` (a record without one is version 1, the format before versions,
  whose fields are exactly GraphConfig's as of version 2);
- an older version is brought to the current one by MIGRATIONS, one step per version, each saying
  what changed (a field renamed, a field added with the value the old code behaved as);
- a field the current GraphConfig does not have, a version newer than this code's, or a value the
  config refuses, is a ConfigRecordError (one line), never a silent default.
When GraphConfig changes, bump CONFIG_VERSION and add the migration from the previous version.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

from fleetloc.estimator.graph_config import GraphConfig
from fleetloc.transports.control_records import ControlRecordError, migrate, same_fields

CONFIG_VERSION = 5


class ConfigRecordError(ControlRecordError):
    """A log's config record this code cannot read faithfully (one line: which field, which version)."""


def _graph_field_added(name: str, value) -> Callable[[dict], dict]:
    """The migration of a version whose GraphConfig lacked the field `name`: the value the server of
    that version behaved as."""
    def migration(data: dict) -> dict:
        graph = data.get("graph")
        return {**data, "graph": {**graph, name: value}} if isinstance(graph, dict) else dict(data)
    return migration


#: version -> the migration of a record of that version to the next version's form
MIGRATIONS: dict[int, Callable[[dict], dict]] = {
    1: same_fields,  # 1 had GraphConfig's fields of 2 exactly
    2: _graph_field_added("input_noise", None),  # 3 added --noise-params applied on input: a 2 server applied none
    3: _graph_field_added("newest_in_root", False),  # 4 added it: a 3 server ran gtsam's default ordering
    4: _graph_field_added("fault_checks", []),  # 5 added the fault checks: a 4 server ran none
}


def config_record(graph: GraphConfig, auto_reference: bool) -> dict:
    """The record a server writes for the configuration it runs with."""
    return {"version": CONFIG_VERSION, "graph": dataclasses.asdict(graph), "auto_reference": auto_reference}


def config_of(data: dict) -> tuple[GraphConfig, bool]:
    """(graph config, auto_reference) of a config record of any version up to CONFIG_VERSION."""
    data = migrate("config", data, CONFIG_VERSION, MIGRATIONS, ConfigRecordError)
    unknown = sorted(set(data) - {"graph", "auto_reference"})
    if unknown:
        raise ConfigRecordError(f"config record (version {CONFIG_VERSION}): unknown field(s) {', '.join(unknown)}")
    graph = data.get("graph")
    if not isinstance(graph, dict):
        raise ConfigRecordError("config record: no graph configuration in it")
    known = {f.name for f in dataclasses.fields(GraphConfig)}
    unknown = sorted(set(graph) - known)
    if unknown:
        raise ConfigRecordError(f"config record (version {CONFIG_VERSION}): unknown graph option(s) "
                                f"{', '.join(unknown)}: a log written with options this fleetloc does not have")
    missing = sorted(known - set(graph))
    if missing:
        raise ConfigRecordError(f"config record (version {CONFIG_VERSION}): graph option(s) {', '.join(missing)} "
                                f"missing: the record is incomplete")
    return GraphConfig(**{k: _tuples(v) for k, v in graph.items()}), bool(data.get("auto_reference", False))


def _tuples(v):
    """JSON arrays back to the tuples GraphConfig holds."""
    return tuple(_tuples(x) for x in v) if isinstance(v, list) else v
