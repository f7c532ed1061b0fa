"""Reading the write-ahead log back in durable order, tolerant of a killed writer.

Files are read sequentially with `mcap.stream_reader.StreamReader(f).records` (the seeking reader
needs a footer, which a killed writer never wrote). A file ends in one of three ways:
- a footer (closed properly);
- a torn tail: the last record was cut by a `kill -9` (or the file is empty or has half a magic):
  reading stops cleanly before it and `ReadStats.torn` notes (file, offset of the cut record);
- an unreadable record (bad opcode/length, foreign bytes): a corruption, see below.

Corruption policy: by default (`strict=True`) a corrupt record raises
`fleetloc.factors.errors.DecodeError` naming the file and the byte offset of the record; with
`strict=False` it is skipped and counted in `ReadStats.skipped` (for an unreadable MCAP record the
rest of that file is skipped, since the framing is lost). Corrupt means: a message on a JSON channel
whose payload is not JSON, a message on an unknown channel, an observation record that the codec
refuses, or one whose topic is not `fleetloc/<fleet>/<robot>/obs/<kind>` of its own robot and kind.
A torn tail is not corruption (it is the expected end of a killed writer's file). Messages on
non-JSON channels (somebody else's data in the file) are ignored and counted in `ReadStats.foreign`.
"""

from __future__ import annotations

import json
import re
import struct
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Iterator

from mcap.exceptions import McapError
from mcap.records import Channel, Message, Schema
from mcap.stream_reader import StreamReader
from mcap.well_known import MessageEncoding

from fleetloc.estimator.types import RobotEstimate
from fleetloc.factors import codec
from fleetloc.factors.base import Observation
from fleetloc.factors.errors import DecodeError, FleetlocError, ValidationError
from fleetloc.transports.zenoh_keys import FleetKeys

#: `<prefix>-<start_ns>-<n>.mcap`
FILE_RE = re.compile(r"^(?P<prefix>.+)-(?P<start_ns>\d+)-(?P<n>\d+)\.mcap$")
ESTIMATE_SCHEMA_NAME = "fleetloc.estimate"
OBS_SCHEMA_NAMES = frozenset(f"fleetloc.{k}" for k in codec.KINDS)
#: No fleetloc record comes near this; a larger length field is corruption, not a huge record.
RECORD_SIZE_LIMIT = 16 * 1024 * 1024
_MAGIC_LEN = 8
_RECORD_HEADER = 9  # opcode (1) + length (8)
_MESSAGE_HEADER = 22  # channel_id (2) + sequence (4) + log_time (8) + publish_time (8)


@dataclass(frozen=True)
class LogRecord:
    """One JSON message of the log: topic, MCAP log time [ns], decoded payload, where it was."""

    topic: str
    log_time_ns: int
    data: dict
    schema_name: str = ""
    path: str = ""
    offset: int = 0


@dataclass
class ReadStats:
    """What a read met (pass one in to collect it).

    files:   files opened
    records: JSON messages yielded by read_log
    torn:    (path, offset) of every file that ended in a torn record (killed writer)
    skipped: (path, offset, reason) of every corrupt record skipped with strict=False
    foreign: messages on non-JSON channels, ignored
    """

    files: int = 0
    records: int = 0
    torn: list[tuple[str, int]] = field(default_factory=list)
    skipped: list[tuple[str, int, str]] = field(default_factory=list)
    foreign: int = 0


class _Torn(Exception):
    """The file ended inside a record."""


class _ExactReader:
    """A binary file whose read(n) returns exactly n bytes or raises _Torn (StreamReader would
    otherwise hand back a short, silently truncated message payload)."""

    def __init__(self, fh: IO[bytes]) -> None:
        self._fh = fh
        self.pos = 0

    def read(self, n: int = -1) -> bytes:
        data = self._fh.read(n)
        self.pos += len(data)
        if n is not None and n >= 0 and len(data) < n:
            raise _Torn()
        return data


def log_files(directory: str | Path, prefix: str | None = None) -> list[Path]:
    """The log's files in durable order: sorted by (start_ns, n); files not named like a log are ignored."""
    found = []
    for p in Path(directory).iterdir():
        m = FILE_RE.match(p.name)
        if m and p.is_file() and (prefix is None or m["prefix"] == prefix):
            found.append(((int(m["start_ns"]), int(m["n"]), p.name), p))
    return [p for _, p in sorted(found)]


def _paths(source: str | Path, prefix: str | None) -> list[Path]:
    source = Path(source)
    if source.is_dir():
        return log_files(source, prefix)
    if source.is_file():
        return [source]
    raise FleetlocError(f"{source}: no such MCAP file or log directory")


def report_corrupt(stats: ReadStats, strict: bool, path: str | Path, offset: int, reason: str) -> None:
    """A corrupt record: raise DecodeError("<path> at byte <offset>: <reason>") if strict, else count it."""
    if strict:
        raise DecodeError(f"{path} at byte {offset}: {reason}")
    stats.skipped.append((str(path), offset, reason))


def _read_file(path: Path, strict: bool, stats: ReadStats) -> Iterator[LogRecord]:
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    with open(path, "rb") as fh:
        src = _ExactReader(fh)
        records = StreamReader(src, record_size_limit=RECORD_SIZE_LIMIT).records
        good_end = 0  # end of the last record read whole
        while True:
            try:
                rec = next(records)
            except StopIteration:
                return
            except _Torn:
                stats.torn.append((str(path), good_end))
                return
            except (McapError, struct.error, ValueError, UnicodeDecodeError) as exc:
                reason = f"unreadable MCAP record ({type(exc).__name__}: {exc})"
                report_corrupt(stats, strict, path, good_end, reason)
                return
            good_end = max(src.pos, _MAGIC_LEN)
            if isinstance(rec, Schema):
                schemas[rec.id] = rec
            elif isinstance(rec, Channel):
                channels[rec.id] = rec
            elif isinstance(rec, Message):
                offset = src.pos - _RECORD_HEADER - _MESSAGE_HEADER - len(rec.data)
                ch = channels.get(rec.channel_id)
                if ch is None:
                    report_corrupt(stats, strict, path, offset, f"message on unknown channel {rec.channel_id}")
                    continue
                if ch.message_encoding != MessageEncoding.JSON:
                    stats.foreign += 1
                    continue
                try:
                    data = json.loads(rec.data)
                except (UnicodeDecodeError, json.JSONDecodeError) as exc:
                    report_corrupt(stats, strict, path, offset, f"topic {ch.topic}: payload is not JSON ({exc})")
                    continue
                schema = schemas.get(ch.schema_id)
                stats.records += 1
                yield LogRecord(ch.topic, rec.log_time, data, schema.name if schema else "", str(path), offset)


def read_log(source: str | Path, *, strict: bool = True, stats: ReadStats | None = None,
             prefix: str | None = None) -> Iterator[LogRecord]:
    """Every JSON message of an MCAP file, or of a log directory's files in durable order.

    source: one .mcap file, or a directory of `<prefix>-<start_ns>-<n>.mcap` files (only `prefix`'s if given)
    strict: raise DecodeError on a corrupt record (default) or skip and count it in `stats`
    """
    stats = ReadStats() if stats is None else stats
    for path in _paths(source, prefix):
        stats.files += 1
        yield from _read_file(path, strict, stats)


def is_observation_record(rec: LogRecord) -> bool:
    """Observation records: an observation kind's schema, or an `.../obs/<kind>` topic."""
    parts = rec.topic.split("/")
    return rec.schema_name in OBS_SCHEMA_NAMES or (len(parts) == 5 and parts[3] == "obs")


def read_observations(source: str | Path, *, strict: bool = True, stats: ReadStats | None = None,
                      prefix: str | None = None, fleet: str | None = None) -> Iterator[Observation]:
    """The logged observations in durable (= apply) order, decoded and validated by factors.codec.

    Estimate and Foxglove records are skipped; `fleet` keeps only that fleet's topics. A record the
    codec refuses, or whose topic is not its own robot's and kind's key, is corrupt (see the module
    docstring for strict / skip).
    """
    stats = ReadStats() if stats is None else stats
    for rec in read_log(source, strict=strict, stats=stats, prefix=prefix):
        if not is_observation_record(rec) or (fleet is not None and _fleet_of(rec.topic) != fleet):
            continue
        obs = observation_or_skip(rec, strict, stats)
        if obs is not None:
            yield obs


def _fleet_of(topic: str) -> str:
    parts = topic.split("/")
    return parts[1] if len(parts) > 1 else ""


def observation_of(rec: LogRecord) -> Observation:
    """Decode and validate an observation record; DecodeError("<file> at byte <offset>: <reason>") if
    the codec refuses it or its topic is not `fleetloc/<fleet>/<robot>/obs/<kind>` of its robot and kind."""
    where = f"{rec.path} at byte {rec.offset}"
    try:
        obs = codec.from_dict(rec.data)
        expected = FleetKeys(_fleet_of(rec.topic)).obs(obs.robot, obs.KIND)
    except (DecodeError, ValidationError, ValueError) as exc:
        raise DecodeError(f"{where}: topic {rec.topic}: {exc}") from None
    if rec.topic != expected:
        raise DecodeError(f"{where}: topic {rec.topic} does not match the observation (expected {expected})")
    return obs


def observation_or_skip(rec: LogRecord, strict: bool, stats: ReadStats) -> Observation | None:
    """`observation_of(rec)`; a corrupt record raises (strict) or is counted in stats.skipped (None)."""
    try:
        return observation_of(rec)
    except DecodeError as exc:
        if strict:
            raise
        stats.skipped.append((rec.path, rec.offset, str(exc)))
        return None


def read_estimates(source: str | Path, *, strict: bool = True, stats: ReadStats | None = None,
                   prefix: str | None = None) -> Iterator[tuple[int, RobotEstimate]]:
    """The logged estimates as (log_time_ns, RobotEstimate), in log order."""
    stats = ReadStats() if stats is None else stats
    for rec in read_log(source, strict=strict, stats=stats, prefix=prefix):
        est = estimate_or_skip(rec, strict, stats) if rec.schema_name == ESTIMATE_SCHEMA_NAME else None
        if est is not None:
            yield rec.log_time_ns, est


def estimate_or_skip(rec: LogRecord, strict: bool, stats: ReadStats) -> RobotEstimate | None:
    """The RobotEstimate of an estimate record; a malformed one raises DecodeError (strict) or is counted."""
    try:
        return RobotEstimate.from_dict(rec.data)
    except (KeyError, TypeError, ValueError) as exc:
        report_corrupt(stats, strict, rec.path, rec.offset, f"topic {rec.topic}: bad estimate ({exc!r})")
        return None
