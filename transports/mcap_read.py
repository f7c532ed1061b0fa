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

Integrity (`fleetloc.transports.log_integrity`): in a file with record checks a message is yielded
only once its Check record is read and matches, so a message whose check was cut is part of the
torn tail. What lost records (a checksum mismatch, a middle file cut or emptied, a missing file, an
unreadable record) is a `Damage` in `ReadStats.damage`, with how many records and observations went
with it, and is passed to `read_log(on_damage=...)`, which may raise to stop the read. A record
whose checksum fails is damage only, never a DecodeError (skipped, like the rest of what a damaged
file lost, so a replay goes on with what is intact); an unreadable record is damage, and without
on_damage also a corrupt record (the policy above: raised with strict). Files with no checks (written
by a fleetloc without them) are listed in `ReadStats.unchecked`: read by that policy alone, their
damage cannot be found.
"""

from __future__ import annotations

import json
import re
import struct
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Callable, Generator, Iterator

from mcap.exceptions import McapError
from mcap.reader import SeekingReader
from mcap.records import Channel, Header, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.well_known import MessageEncoding

from fleetloc.estimator.types import RobotEstimate
from fleetloc.factors import codec
from fleetloc.factors.base import Observation
from fleetloc.factors.errors import DecodeError, FleetlocError, ValidationError
from fleetloc.transports.log_integrity import (CHECK_OPCODE, CHECKS_LIBRARY_TAG, FILE_END_METADATA,
                                               FILE_START_METADATA, Damage, RecordCheck, SessionCheck, channel_seed,
                                               crc_matches, read_check)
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
_MESSAGE_HEAD = struct.Struct("<BQHIQQ")  # a Message record's bytes before its payload
_MESSAGE_OPCODE = 0x05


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
    damage:  what lost (or may have lost) records, with how many (log_integrity.Damage)
    checked: messages whose checksum matched
    unchecked: files with messages but no record checks (written before fleetloc had them)
    """

    files: int = 0
    records: int = 0
    torn: list[tuple[str, int]] = field(default_factory=list)
    skipped: list[tuple[str, int, str]] = field(default_factory=list)
    foreign: int = 0
    damage: list[Damage] = field(default_factory=list)
    checked: int = 0
    unchecked: list[str] = field(default_factory=list)

    @property
    def lost_acknowledged(self) -> bool:
        """Whether any damage lost (or may have lost) observations."""
        return any(d.lost_acknowledged for d in self.damage)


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


class _CheckingStreamReader(StreamReader):
    """StreamReader that also returns fleetloc's Check records (StreamReader skips unknown opcodes)."""

    def _read_record(self, opcode: int, length: int):
        if opcode == CHECK_OPCODE:
            return read_check(self._stream.read(length))  # struct.error if the length is not a Check's
        return super()._read_record(opcode, length)


@dataclass
class _FileEnd:
    """How one file's read ended: "footer", "torn" or "unreadable" (at `offset`, for `reason`)."""

    how: str = "torn"
    offset: int = 0
    reason: str = ""
    error: str = ""  # the exception class that made it unreadable
    header: bool = False  # its Header record was read whole
    checked: bool = False  # its Header says every message has a Check record
    messages: int = 0  # messages read whole (checked ones: with a matching Check)
    file_end: dict | None = None  # its FILE_END_METADATA, if read


def _read_file(path: Path, strict: bool, stats: ReadStats, session: SessionCheck,
               route_damage: bool) -> Generator[LogRecord, None, _FileEnd]:
    """One file's JSON messages; returns how the file ended. Checked messages are held until their
    Check record is read and matches (see the module docstring)."""
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    seeds: dict[int, int] = {}  # channel id -> log_integrity.channel_seed
    end = _FileEnd()

    def bad(what: str) -> None:  # a checksum problem: damage (counted), never a DecodeError
        session.suspect(str(path), what, always=True)

    with open(path, "rb") as fh:
        src = _ExactReader(fh)
        records = _CheckingStreamReader(src, record_size_limit=RECORD_SIZE_LIMIT).records
        good_end = 0  # end of the last record read whole
        pending: tuple[Message, int] | None = None  # a checked message waiting for its Check record
        while True:
            try:
                rec = next(records)
            except StopIteration:
                end.how = "footer"
                return end
            except _Torn:
                end.how, end.offset = "torn", pending[1] if pending else good_end
                stats.torn.append((str(path), end.offset))
                return end
            except (McapError, struct.error, ValueError, UnicodeDecodeError) as exc:
                end.how, end.offset, end.error = "unreadable", good_end, type(exc).__name__
                end.reason = f"unreadable MCAP record ({type(exc).__name__}: {exc})"
                if not route_damage:
                    report_corrupt(stats, strict, path, good_end, end.reason)
                return end
            good_end = max(src.pos, _MAGIC_LEN)
            if pending is not None and not isinstance(rec, RecordCheck):
                bad(f"the message at byte {pending[1]} has no checksum record")
                pending = None
            if isinstance(rec, Header):
                end.header, end.checked = True, CHECKS_LIBRARY_TAG in rec.library
            elif isinstance(rec, Schema):
                schemas[rec.id] = rec
            elif isinstance(rec, Channel):
                channels[rec.id] = rec
            elif isinstance(rec, Message):
                offset = src.pos - _RECORD_HEADER - _MESSAGE_HEADER - len(rec.data)
                if end.checked:
                    pending = (rec, offset)
                    continue
                end.messages += 1
                out = _message(rec, offset, path, channels, schemas, strict, stats)
                if out is not None:
                    yield out
            elif isinstance(rec, RecordCheck):
                if pending is None:
                    bad(f"a checksum record with no message before it, ending at byte {good_end}")
                    continue
                msg, offset = pending
                pending = None
                head = _MESSAGE_HEAD.pack(_MESSAGE_OPCODE, _MESSAGE_HEADER + len(msg.data), msg.channel_id,
                                          msg.sequence, msg.log_time, msg.publish_time)
                seed = seeds.get(msg.channel_id)
                if seed is None:
                    ch = channels.get(msg.channel_id)
                    schema = schemas.get(ch.schema_id) if ch is not None else None
                    seed = seeds[msg.channel_id] = channel_seed(ch.topic, schema.name if schema else "") if ch else 0
                if not crc_matches(seed, head, msg.data, rec):
                    bad(f"checksum mismatch in the record at byte {offset}")
                    continue
                session.intact(str(path), rec)
                stats.checked += 1
                end.messages += 1
                out = _message(msg, offset, path, channels, schemas, strict, stats)
                if out is not None:
                    yield out
            elif isinstance(rec, Metadata) and rec.name in (FILE_START_METADATA, FILE_END_METADATA):
                if rec.name == FILE_END_METADATA:
                    end.file_end = dict(rec.metadata)
                _counts_boundary(session, path, rec.metadata)


def _counts_boundary(session: SessionCheck, path: Path, counts: dict) -> None:
    """The counts of a file start or end Metadata record, as a boundary of the session's count
    (ignored if malformed)."""
    try:
        session.boundary(str(path), int(counts["records"]), int(counts["observations"]))
    except (KeyError, TypeError, ValueError):
        pass


def _message(rec: Message, offset: int, path: Path, channels: dict[int, Channel], schemas: dict[int, Schema],
             strict: bool, stats: ReadStats) -> LogRecord | None:
    """The LogRecord of a message read whole (None: foreign, or corrupt and skipped)."""
    ch = channels.get(rec.channel_id)
    if ch is None:
        report_corrupt(stats, strict, path, offset, f"message on unknown channel {rec.channel_id}")
        return None
    if ch.message_encoding != MessageEncoding.JSON:
        stats.foreign += 1
        return None
    try:
        data = json.loads(rec.data)
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        report_corrupt(stats, strict, path, offset, f"topic {ch.topic}: payload is not JSON ({exc})")
        return None
    schema = schemas.get(ch.schema_id)
    stats.records += 1
    return LogRecord(ch.topic, rec.log_time, data, schema.name if schema else "", str(path), offset)


def _summary_file_end(path: Path) -> dict | None:
    """The FILE_END_METADATA of a file, found through its footer and summary (for a file whose data
    section cannot be read to the end); None if it has none or they cannot be read either."""
    try:
        with open(path, "rb") as fh:
            reader = SeekingReader(fh, record_size_limit=RECORD_SIZE_LIMIT)
            if reader.get_summary() is None:
                return None
            for meta in reader.iter_metadata():
                if meta.name == FILE_END_METADATA:
                    return dict(meta.metadata)
    except (McapError, struct.error, ValueError, UnicodeDecodeError, OSError, StopIteration, EOFError):
        return None
    return None


def _sessions(paths: list[Path]) -> list[list[Path]]:
    """The files grouped by session (one writer: the same `<prefix>-<start_ns>`), in durable order."""
    groups: dict[tuple[str, str], list[Path]] = {}
    for p in paths:
        m = FILE_RE.match(p.name)
        groups.setdefault((m["prefix"], m["start_ns"]) if m else ("", p.name), []).append(p)
    return list(groups.values())


def _file_n(path: Path) -> int | None:
    m = FILE_RE.match(path.name)
    return int(m["n"]) if m else None


def _sibling(path: Path, n: int) -> Path:
    """File number n of `path`'s session."""
    m = FILE_RE.match(path.name)
    return path.with_name(f"{m['prefix']}-{m['start_ns']}-{n:06d}.mcap")


def _read_session(files: list[Path], whole: bool, strict: bool, stats: ReadStats, route_damage: bool,
                  emit: Callable[[Damage], None]) -> Iterator[LogRecord]:
    """One session's files in order, its damage counted (`whole`: the files are a log directory's, so
    a missing file number or a missing next file is damage; else just the files given)."""
    first_n = _file_n(files[0])
    session = SessionCheck(known_start=whole or first_n == 0)
    expected = 0 if whole and first_n is not None else None
    for i, path in enumerate(files):
        n = _file_n(path)
        if expected is not None and n is not None and n > expected:
            more = n - expected - 1
            what = "missing" + (f", and the {more} file(s) after it" if more else "")
            session.suspect(str(_sibling(path, expected)), what, always=True)
        expected = None if n is None else n + 1
        stats.files += 1
        end = yield from _read_file(path, strict, stats, session, route_damage)
        last = i == len(files) - 1
        if not end.header:
            size = path.stat().st_size
            what = ("is empty" if size == 0 else f"is unreadable from its start ({end.error})"
                    if end.how == "unreadable" else f"is cut inside its header ({size} bytes)")
            session.suspect(str(path), what, always=True)
        elif end.how == "torn" and not last and end.checked:  # a failed write's file, or a cut one: the counts say
            session.suspect(str(path), f"ends without its footer (cut at byte {end.offset})")
        elif end.how == "unreadable":
            session.suspect(str(path), f"unreadable record at byte {end.offset} ({end.error}), and all after it",
                            always=True)
            file_end = _summary_file_end(path) if end.checked else None
            if file_end is not None:
                end.file_end = file_end
                _counts_boundary(session, path, file_end)
        if last and whole and n is not None and end.file_end and end.file_end.get("next") == "rolled":
            session.suspect(str(_sibling(path, n + 1)), "missing (the file before it rolled over to it)", always=True)
        if end.header and not end.checked and end.messages:
            stats.unchecked.append(str(path))
        for d in session.take():
            emit(d)
    session.finish()
    for d in session.take():
        emit(d)


def read_log(source: str | Path, *, strict: bool = True, stats: ReadStats | None = None,
             prefix: str | None = None, on_damage: Callable[[Damage], None] | None = None) -> Iterator[LogRecord]:
    """Every JSON message of an MCAP file, or of a log directory's files in durable order.

    source:    one .mcap file, or a directory of `<prefix>-<start_ns>-<n>.mcap` files (only `prefix`'s if given)
    strict:    raise DecodeError on a corrupt record (default) or skip and count it in `stats`
    on_damage: called with each Damage as it is counted (after it is added to stats.damage); it may
               raise to stop the read. Given, record-level damage is not also a corrupt record.
    """
    stats = ReadStats() if stats is None else stats
    whole = Path(source).is_dir()

    def emit(d: Damage) -> None:
        stats.damage.append(d)
        if on_damage is not None:
            on_damage(d)

    for files in _sessions(_paths(source, prefix)):
        yield from _read_session(files, whole, strict, stats, on_damage is not None, emit)


def is_obs_topic(topic: str) -> bool:
    """`fleetloc/<fleet>/<robot>/obs/<kind>`: an observation's topic."""
    parts = topic.split("/")
    return len(parts) == 5 and parts[3] == "obs"


def is_observation_record(rec: LogRecord) -> bool:
    """Observation records: an observation kind's schema, or an `.../obs/<kind>` topic."""
    return rec.schema_name in OBS_SCHEMA_NAMES or is_obs_topic(rec.topic)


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
