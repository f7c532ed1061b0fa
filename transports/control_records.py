"""The log's control records (step, session, quarantine): versioned, migrated explicitly, strict.

A replay of a log is only equal to what the server did live if it reads every control record as the
server meant it. A reader that ignored a field it does not know, or took a default for one that is
missing, would after any change of a record's form replay an old log differently, without a word.
So every control record carries its `version`, as the config record does (transports.config_record):
- a record without `version` is version 1: the form written before records had versions, whose
  fields are exactly those of version 2 (so migrating it changes nothing but the number);
- an older version is brought to the current one by its kind's migrations, one step per version;
- a version newer than this code's, a field the current version does not have, or a field it needs
  that is missing, is a ControlRecordError (one line naming the record, the field and the version).
When a record's form changes: bump its kind's `version` and add the migration from the previous one.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from functools import cached_property
from types import MappingProxyType

from fleetloc.factors.errors import FleetlocError


class ControlRecordError(FleetlocError):
    """A log record this code cannot read faithfully (one line: which record, field and version)."""


Migration = Callable[[dict], dict]


def same_fields(data: dict) -> dict:
    """The migration from version 1 (no `version` key) to 2: the fields were already those of 2."""
    return dict(data)


def migrate(name: str, data: dict, current: int, migrations: Mapping[int, Migration],
            error: type[ControlRecordError] = ControlRecordError) -> dict:
    """`data` (a record of kind `name` of any version up to `current`) in the current version's
    form, without its `version` key; `error` (a ControlRecordError) for a version this code cannot read."""
    version = data.get("version", 1)
    if isinstance(version, bool) or not isinstance(version, int) or version < 1:
        raise error(f"{name} record version={version!r}: must be a whole number >= 1")
    if version > current:
        raise error(f"{name} record version {version} was written by a newer fleetloc (this one "
                                 f"reads up to {current}): replay it with that version")
    data = {k: v for k, v in data.items() if k != "version"}
    while version < current:
        data = migrations[version](data)
        version += 1
    return data


@dataclass(frozen=True)
class RecordKind:
    """One kind of control record: its log topic, current version, fields and schema.

    required/optional: the field names of the current version (besides `version`); schema: the
    JSON Schema stored with the record in the MCAP file (for Foxglove and other readers)."""

    name: str
    topic: str
    version: int
    required: frozenset[str]
    properties: Mapping[str, dict]
    optional: frozenset[str] = frozenset()
    migrations: Mapping[int, Migration] = field(default_factory=lambda: MappingProxyType({}))

    @property
    def schema_name(self) -> str:
        return f"fleetloc.{self.name}"

    @cached_property
    def schema(self) -> dict:
        """Built once per kind: the step record is written at every estimator step."""
        return {"$schema": "https://json-schema.org/draft/2020-12/schema", "title": self.schema_name,
                "type": "object", "properties": {"version": {"const": self.version}, **self.properties},
                "required": ["version", *sorted(self.required)]}

    def record(self, **fields) -> dict:
        """The record to write (current version); a field the kind does not have is a programming error."""
        extra = set(fields) - self.required - self.optional
        missing = self.required - set(fields)
        if extra or missing:
            raise ValueError(f"{self.name} record: fields {sorted(extra)} unknown, {sorted(missing)} missing")
        return {"version": self.version, **fields}

    def read(self, data: dict) -> dict:
        """The fields of a logged record (any version up to the current), checked (module docstring)."""
        if not isinstance(data, dict):
            raise ControlRecordError(f"{self.name} record: not a JSON object")
        data = migrate(self.name, data, self.version, self.migrations)
        unknown = sorted(set(data) - self.required - self.optional)
        if unknown:
            raise ControlRecordError(f"{self.name} record (version {self.version}): unknown field(s) "
                                     f"{', '.join(unknown)}: a log written by a fleetloc this one does not know")
        missing = sorted(self.required - set(data))
        if missing:
            raise ControlRecordError(f"{self.name} record (version {self.version}): field(s) {', '.join(missing)} "
                                     f"missing: the record is incomplete")
        return data


_V1 = MappingProxyType({1: same_fields})

#: before each FusionCore step: the watermark the step applies up to [ns]
STEP = RecordKind("step", "fleetloc/_control/step", 2, frozenset({"watermark_ns"}),
                  {"watermark_ns": {"type": "integer"}}, migrations=_V1)
#: at each server start, before its config record: the session it runs and whether it continues it
SESSION = RecordKind("session", "fleetloc/_control/session", 2, frozenset({"session", "mode"}),
                     {"session": {"type": "integer", "minimum": 1}, "mode": {"enum": ["new", "continue"]}},
                     migrations=_V1)
#: observations a step failed on (estimator.containment), as [robot, boot_id, seq], and why
QUARANTINE = RecordKind("quarantine", "fleetloc/_control/quarantine", 2,
                        frozenset({"watermark_ns", "why", "observations"}),
                        {"watermark_ns": {"type": "integer"}, "why": {"type": "string"},
                         "observations": {"type": "array"}}, migrations=_V1)
